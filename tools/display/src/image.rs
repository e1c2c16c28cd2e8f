//! The patient's image: a 3-D volume registered to a reference tool, and its slices
//! through the tool tip.
//!
//! The volume's frame (the model frame, LPS: +x the patient's left, +y posterior, +z
//! superior) is turned into the display's *screen frame* `S = (x, z, -y)`, so that the
//! three views of [`crate::layout`] show the radiological planes: axial (the patient's left
//! to the right of the screen, anterior up), coronal (left to the right, superior up) and
//! sagittal (anterior to the right, superior up). A tool's pose relative to the reference
//! is carried into the image by the registration: `p_model = model_from_reference *
//! reference_from_tool * tip`.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Vector3};
use opencv::core::{Mat, Scalar};
use opencv::prelude::*;
use posebus_config::DisplayImage;
use posebus_config::registration_file::RegistrationFile;
use posebus_math::geometry::isometry_from_parts;
use posebus_seqfile::volume::Volume;

use crate::layout::{Layout, View};

/// The rotation from the model frame (LPS) to the screen frame: `S = (x, z, -y)`.
pub fn screen_from_model() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, //
        0.0, 0.0, 1.0, //
        0.0, -1.0, 0.0,
    ))
}

/// The title of a view of the image: the plane, and the patient's directions on screen.
pub fn title(view: View) -> &'static str {
    match view {
        View::Axial => "axial (L right, A up)",
        View::Coronal => "coronal (L right, S up)",
        View::Sagittal => "sagittal (A right, S up)",
    }
}

/// Where a view's slice lies, in words: its plane's model-frame coordinate (`z = 12.0 mm`).
pub fn plane_words(view: View, through_screen: [f64; 3]) -> String {
    let model = screen_from_model().inverse() * Vector3::from(through_screen);
    let (axis, value) = match view {
        View::Axial => ("z", model.z),
        View::Coronal => ("y", model.y),
        View::Sagittal => ("x", model.x),
    };
    format!("{axis} = {value:.1} mm")
}

/// A volume, the registration placing it, and the grey-level window it is shown with.
pub struct PatientImage {
    /// The volume.
    pub volume: Volume,
    /// The registration file.
    pub registration: RegistrationFile,
    /// `p_model = model_from_reference * p_reference`.
    pub model_from_reference: Isometry3<f64>,
    /// The width of the grey-level window.
    pub window: f64,
    /// The value shown mid-grey.
    pub level: f64,
}

impl PatientImage {
    /// Reads the volume and the registration `image` names; the window and level are
    /// `image`'s, or the volume's 1st to 99th percentile.
    ///
    /// # Errors
    /// What is wrong with either file, naming it.
    pub fn load(image: &DisplayImage) -> Result<PatientImage, String> {
        let volume = Volume::read(&image.volume)
            .map_err(|e| format!("the image {}: {e}", image.volume.display()))?;
        let registration =
            RegistrationFile::load(&image.registration).map_err(|e| e.to_string())?;
        Ok(PatientImage::new(
            volume,
            registration,
            image.window,
            image.level,
        ))
    }

    /// An image from its parts (`window`, `level`: as in [`load`](Self::load)).
    pub fn new(
        volume: Volume,
        registration: RegistrationFile,
        window: Option<f64>,
        level: Option<f64>,
    ) -> PatientImage {
        // The volume's range is looked at only for what the settings leave open.
        let range = || (volume.percentile(0.01), volume.percentile(0.99));
        let (window, level) = match (window, level) {
            (Some(window), Some(level)) => (window, level),
            _ => {
                let (low, high) = range();
                (
                    window.unwrap_or_else(|| f64::from(high - low).max(1.0)),
                    level.unwrap_or_else(|| f64::from(low + high) / 2.0),
                )
            }
        };
        let p = &registration.reference_from_model;
        let reference_from_model = isometry_from_parts(&p.position_mm, &p.orientation_wxyz);
        PatientImage {
            window,
            level,
            volume,
            registration,
            model_from_reference: reference_from_model.inverse(),
        }
    }

    /// Whether both files exist (the simulator writes them when it starts).
    pub fn files_exist(image: &DisplayImage) -> bool {
        Path::new(&image.volume).exists() && Path::new(&image.registration).exists()
    }

    /// The layout of the display for this image: the views span its box in the screen
    /// frame.
    pub fn layout(&self) -> Layout {
        let (min, max) = self.volume.bounds_mm();
        let s = screen_from_model();
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for corner in 0..8 {
            let p = Vector3::from_fn(|r, _| {
                if corner & (1 << r) == 0 {
                    min[r]
                } else {
                    max[r]
                }
            });
            let q = s * p;
            for r in 0..3 {
                lo[r] = lo[r].min(q[r]);
                hi[r] = hi[r].max(q[r]);
            }
        }
        for r in 0..3 {
            // A view at least 1 mm across, as the layout expects.
            hi[r] = hi[r].max(lo[r] + 1.0);
        }
        Layout::new(lo, hi)
    }

    /// A point relative to the reference, in the screen frame.
    pub fn screen_of_reference_point(&self, p_reference: [f64; 3]) -> [f64; 3] {
        let model = self.model_from_reference * Point3::from(p_reference);
        self.screen_of_model_point(model.into())
    }

    /// A model-frame point in the screen frame.
    pub fn screen_of_model_point(&self, p_model: [f64; 3]) -> [f64; 3] {
        (screen_from_model() * Vector3::from(p_model)).into()
    }

    /// The grey level of a voxel value, through the window.
    pub fn grey(&self, value: f32) -> u8 {
        let t = (f64::from(value) - (self.level - self.window / 2.0)) / self.window;
        // Rounded by adding a half before truncating (no libm call in the per-pixel path).
        (t.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
    }

    /// The slice a view shows through the screen-frame point `through` (its coordinate on
    /// the axis the view does not show), as a BGR image covering the view's plot:
    /// trilinear samples of the volume through the window, black outside the volume.
    ///
    /// Where a voxel spans several pixels, the volume is sampled once per block of pixels
    /// about a voxel wide and the samples are interpolated up (OpenCV's bilinear resize):
    /// the image holds nothing finer, and the display keeps up with a moving tool.
    ///
    /// # Errors
    /// OpenCV's, if the image cannot be allocated.
    pub fn slice(&self, layout: &Layout, view: View, through: [f64; 3]) -> opencv::Result<Mat> {
        let plot = layout.plot(view);
        let (width, height) = (plot.width.max(1), plot.height.max(1));
        let voxel = self
            .volume
            .spacing_mm()
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        let block = ((layout.px_per_mm(view) * voxel).floor() as i32).clamp(1, 16);
        let (columns, rows) = ((width + block - 1) / block, (height + block - 1) / block);
        let mut samples = Mat::new_rows_cols_with_default(
            rows,
            columns,
            opencv::core::CV_8UC1,
            Scalar::all(0.0),
        )?;
        let (h, v) = view.axes();
        let fixed = 3 - h - v;
        let model_from_screen = screen_from_model().inverse();
        // The voxel index is affine in the pixel: find it at one pixel and its steps.
        let index_at = |x: f64, y: f64| {
            let [sh, sv] = layout.unproject(view, [x, y]);
            let mut s = [0.0; 3];
            s[h] = sh;
            s[v] = sv;
            s[fixed] = through[fixed];
            let model = model_from_screen * Vector3::from(s);
            Vector3::from(self.volume.index_of(model.into()))
        };
        // Sample (i, j) at the centre of its block of pixels.
        let b = f64::from(block);
        let (x0, y0) = (f64::from(plot.x) + b / 2.0, f64::from(plot.y) + b / 2.0);
        let start = index_at(x0, y0);
        let step_x = index_at(x0 + b, y0) - start;
        let step_y = index_at(x0, y0 + b) - start;
        let bytes = samples.data_bytes_mut()?;
        for (row, pixels) in bytes.chunks_exact_mut(columns as usize).enumerate() {
            let mut index = start + step_y * row as f64;
            for pixel in pixels {
                if let Some(value) = self.volume.value_at_index(index.into()) {
                    *pixel = self.grey(value);
                }
                index += step_x;
            }
        }
        let grey = if block == 1 {
            samples
        } else {
            // Each sample's centre lands on its block's centre when the samples are scaled
            // up by exactly `block`; the plot is the top-left part of that.
            let mut scaled = Mat::default();
            opencv::imgproc::resize(
                &samples,
                &mut scaled,
                opencv::core::Size::new(columns * block, rows * block),
                0.0,
                0.0,
                opencv::imgproc::INTER_LINEAR,
            )?;
            Mat::roi(&scaled, opencv::core::Rect::new(0, 0, width, height))?.try_clone()?
        };
        let mut image = Mat::default();
        opencv::imgproc::cvt_color_def(&grey, &mut image, opencv::imgproc::COLOR_GRAY2BGR)?;
        Ok(image)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_config::registration_file::FilePose;

    /// A 21 x 11 x 31 volume, 2 mm voxels, centred on the origin: its value is its x
    /// coordinate, except a bright voxel at (10, -4, 20) mm.
    fn ramp_image(reference_from_model: FilePose) -> PatientImage {
        let size = [21, 11, 31];
        let origin = [-20.0, -10.0, -30.0];
        let mut voxels = Vec::new();
        for k in 0..size[2] {
            for j in 0..size[1] {
                for i in 0..size[0] {
                    let x = origin[0] + 2.0 * i as f64;
                    let bright = (i, j, k) == (15, 3, 25);
                    voxels.push(if bright { 1000.0 } else { x as f32 });
                    let _ = (j, k);
                }
            }
        }
        let volume = Volume::new(size, [2.0; 3], origin, voxels).unwrap();
        let registration = RegistrationFile {
            reference: "patient".into(),
            fre_mm: 0.5,
            landmarks: 4,
            reference_from_model,
        };
        PatientImage::new(volume, registration, Some(40.0), Some(0.0))
    }

    #[test]
    fn the_views_show_the_radiological_planes() {
        let s = screen_from_model();
        // Left (+x) is to the right in the axial and coronal views, anterior (-y) up in the
        // axial view and to the right in the sagittal one, superior (+z) up.
        let shown = |view: View, p: [f64; 3]| {
            let q = s * Vector3::from(p);
            let (h, v) = view.axes();
            [q[h], q[v]]
        };
        assert_eq!(shown(View::Axial, [1.0, 0.0, 0.0]), [1.0, 0.0]);
        assert_eq!(shown(View::Axial, [0.0, -1.0, 0.0]), [0.0, 1.0]);
        assert_eq!(shown(View::Coronal, [0.0, 0.0, 1.0]), [0.0, 1.0]);
        assert_eq!(shown(View::Sagittal, [0.0, -1.0, 0.0]), [1.0, 0.0]);
        assert_eq!(shown(View::Sagittal, [0.0, 0.0, 1.0]), [0.0, 1.0]);
        assert!((s.matrix().determinant() - 1.0).abs() < 1e-12, "a rotation");
    }

    #[test]
    fn a_slice_shows_the_volume_where_the_layout_projects_it() {
        let image = ramp_image(FilePose {
            position_mm: [5.0, 6.0, 7.0],
            orientation_wxyz: [
                std::f64::consts::FRAC_1_SQRT_2,
                0.0,
                0.0,
                std::f64::consts::FRAC_1_SQRT_2,
            ],
        });
        let layout = image.layout();
        let bright_model = [10.0, -4.0, 20.0];
        let bright = image.screen_of_model_point(bright_model);
        for view in View::ALL {
            let slice = image.slice(&layout, view, bright).unwrap();
            let plot = layout.plot(view);
            assert_eq!((slice.cols(), slice.rows()), (plot.width, plot.height));
            let [x, y] = layout.project(view, bright);
            let (col, row) = (
                (x - f64::from(plot.x)) as i32,
                (y - f64::from(plot.y)) as i32,
            );
            let at = |c: i32, r: i32| slice.at_2d::<opencv::core::Vec3b>(r, c).unwrap()[0];
            assert_eq!(
                at(col, row),
                255,
                "{view:?}: the bright voxel at its projection"
            );
            // Away from it (over 4 mm: beyond the bright voxel's reach) the grey follows x
            // through the window (level 0, width 40).
            let far = [x - 50.0, y];
            let [sh, sv] = layout.unproject(view, far);
            let (h, v) = view.axes();
            let mut s = bright;
            s[h] = sh;
            s[v] = sv;
            let expected = image.grey(s[0] as f32); // S.x is the model's x
            let seen = at(col - 50, row);
            assert!(
                (i32::from(seen) - i32::from(expected)).abs() <= 3,
                "{view:?}: {seen} where {expected}"
            );
        }
        // A point relative to the reference lands on the model point the registration
        // says.
        let reference_from_model = image.model_from_reference.inverse();
        let in_reference = reference_from_model * Point3::from(bright_model);
        let back = image.screen_of_reference_point(in_reference.into());
        assert!((Vector3::from(back) - Vector3::from(bright)).norm() < 1e-9);
    }

    #[test]
    fn the_window_maps_values_to_grey() {
        let image = ramp_image(FilePose {
            position_mm: [0.0; 3],
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        assert_eq!(image.grey(-20.0), 0);
        assert_eq!(image.grey(0.0), 128);
        assert_eq!(image.grey(25.0), 255);
        // Without a window, the 1st to 99th percentile.
        let (volume, registration) = (image.volume.clone(), image.registration.clone());
        let auto = PatientImage::new(volume, registration, None, None);
        assert!((auto.level - 0.0).abs() < 1.0, "{}", auto.level);
        assert!((auto.window - 40.0).abs() < 2.0, "{}", auto.window);
    }
}
