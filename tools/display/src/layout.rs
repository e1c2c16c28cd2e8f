//! Where everything goes on the display, and how tracker-frame millimetres become pixels.
//!
//! The canvas is [`CANVAS_WIDTH`] x [`CANVAS_HEIGHT`] pixels: a banner across the top (a
//! warning when a tool is not tracked, or what the display is waiting for), a 2 x 2 grid of
//! cells on the left (axial, coronal and sagittal views of the tracker volume, and the
//! ultrasound image), and a status panel on the right. Each view shows two axes of the
//! tracker frame at one scale (millimetres are square on screen), the volume's face centred
//! in its cell. Pure functions only: the drawing lives in [`crate::render`].

use nalgebra::{Isometry3, Point3, Vector3};
use posebus_math::geometry::isometry_from_parts;
use posebus_shm_schema::Pose;

/// Width of the canvas, pixels.
pub const CANVAS_WIDTH: i32 = 1280;
/// Height of the canvas, pixels.
pub const CANVAS_HEIGHT: i32 = 800;
/// Height of the banner across the top, pixels.
pub const BANNER_HEIGHT: i32 = 56;
/// Width of the grid of views (the status panel takes the rest), pixels.
const GRID_WIDTH: i32 = 960;
/// Height of a view's title line, pixels.
const TITLE_HEIGHT: i32 = 24;
/// Space kept free around a view's plot, pixels.
const MARGIN: i32 = 8;

/// An axis-aligned rectangle of canvas pixels (`x`, `y`: top-left corner).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelRect {
    /// Left edge.
    pub x: i32,
    /// Top edge.
    pub y: i32,
    /// Width.
    pub width: i32,
    /// Height.
    pub height: i32,
}

impl PixelRect {
    /// Whether the pixel `(x, y)` lies inside.
    pub fn contains(&self, x: i32, y: i32) -> bool {
        x >= self.x && x < self.x + self.width && y >= self.y && y < self.y + self.height
    }

    /// The rectangle shrunk by `by` pixels on every side.
    fn inset(&self, by: i32) -> Self {
        Self {
            x: self.x + by,
            y: self.y + by,
            width: (self.width - 2 * by).max(1),
            height: (self.height - 2 * by).max(1),
        }
    }
}

/// One of the three orthogonal views of the tracker volume.
///
/// The views are named as for a patient lying along the tracker's y axis, facing the
/// tracker: looking along y (axial), along z (coronal: the tracker's own view), along x
/// (sagittal).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// Tracker x to the right, tracker z upwards.
    Axial,
    /// Tracker x to the right, tracker y upwards.
    Coronal,
    /// Tracker z to the right, tracker y upwards.
    Sagittal,
}

impl View {
    /// The three views, in the order they are laid out.
    pub const ALL: [View; 3] = [View::Axial, View::Coronal, View::Sagittal];

    /// The title shown above the view.
    pub fn title(self) -> &'static str {
        match self {
            View::Axial => "axial (x right, z up)",
            View::Coronal => "coronal (x right, y up)",
            View::Sagittal => "sagittal (z right, y up)",
        }
    }

    /// The tracker axes shown: (to the right, upwards), 0 = x, 1 = y, 2 = z.
    pub fn axes(self) -> (usize, usize) {
        match self {
            View::Axial => (0, 2),
            View::Coronal => (0, 1),
            View::Sagittal => (2, 1),
        }
    }

    fn index(self) -> usize {
        match self {
            View::Axial => 0,
            View::Coronal => 1,
            View::Sagittal => 2,
        }
    }
}

/// How one view maps millimetres to pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Placement {
    cell: PixelRect,
    /// Canvas pixel of the volume corner with the smallest shown coordinates (bottom left).
    origin_px: [f64; 2],
    px_per_mm: f64,
}

/// The layout of the canvas for one tracker volume.
///
/// ```
/// use posebus_display::layout::{Layout, View};
/// let layout = Layout::new([-100.0, -100.0, -1600.0], [100.0, 100.0, -1400.0]);
/// // The volume's centre projects to the centre of each view's plot.
/// let plot = layout.plot(View::Coronal);
/// let [x, y] = layout.project(View::Coronal, [0.0, 0.0, -1500.0]);
/// assert!((x - (plot.x as f64 + plot.width as f64 / 2.0)).abs() < 1.0);
/// assert!((y - (plot.y as f64 + plot.height as f64 / 2.0)).abs() < 1.0);
/// // Up on screen is +y in the coronal view.
/// assert!(layout.project(View::Coronal, [0.0, 50.0, -1500.0])[1] < y);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    volume_min_mm: [f64; 3],
    volume_max_mm: [f64; 3],
    views: [Placement; 3],
    /// The cell of the ultrasound image.
    pub ultrasound: PixelRect,
    /// The status panel on the right.
    pub panel: PixelRect,
    /// The banner across the top.
    pub banner: PixelRect,
}

impl Layout {
    /// The layout for the box `volume_min_mm`..`volume_max_mm` of the tracker frame (each
    /// side at least 1 mm, as the configuration guarantees).
    pub fn new(volume_min_mm: [f64; 3], volume_max_mm: [f64; 3]) -> Self {
        let cell_width = GRID_WIDTH / 2;
        let cell_height = (CANVAS_HEIGHT - BANNER_HEIGHT) / 2;
        let cell = |column: i32, row: i32| PixelRect {
            x: column * cell_width,
            y: BANNER_HEIGHT + row * cell_height,
            width: cell_width,
            height: cell_height,
        };
        let place = |view: View, cell: PixelRect| {
            let (h, v) = view.axes();
            let range = [
                (volume_max_mm[h] - volume_min_mm[h]).max(1.0),
                (volume_max_mm[v] - volume_min_mm[v]).max(1.0),
            ];
            let inner = PixelRect {
                y: cell.y + TITLE_HEIGHT,
                height: cell.height - TITLE_HEIGHT,
                ..cell
            }
            .inset(MARGIN);
            let px_per_mm =
                (f64::from(inner.width) / range[0]).min(f64::from(inner.height) / range[1]);
            let (w, hgt) = (range[0] * px_per_mm, range[1] * px_per_mm);
            let left = f64::from(inner.x) + (f64::from(inner.width) - w) / 2.0;
            let top = f64::from(inner.y) + (f64::from(inner.height) - hgt) / 2.0;
            Placement {
                cell,
                origin_px: [left, top + hgt],
                px_per_mm,
            }
        };
        Self {
            volume_min_mm,
            volume_max_mm,
            views: [
                place(View::Axial, cell(0, 0)),
                place(View::Coronal, cell(1, 0)),
                place(View::Sagittal, cell(0, 1)),
            ],
            ultrasound: cell(1, 1),
            panel: PixelRect {
                x: GRID_WIDTH,
                y: BANNER_HEIGHT,
                width: CANVAS_WIDTH - GRID_WIDTH,
                height: CANVAS_HEIGHT - BANNER_HEIGHT,
            },
            banner: PixelRect {
                x: 0,
                y: 0,
                width: CANVAS_WIDTH,
                height: BANNER_HEIGHT,
            },
        }
    }

    /// The layout of a deployment's `[display]` settings.
    pub fn for_display(display: &posebus_config::NavigationDisplay) -> Self {
        Self::new(display.volume_min_mm, display.volume_max_mm)
    }

    /// The whole cell of a view (title and plot).
    pub fn cell(&self, view: View) -> PixelRect {
        self.views[view.index()].cell
    }

    /// The pixels covered by the volume's face in a view.
    pub fn plot(&self, view: View) -> PixelRect {
        let p = &self.views[view.index()];
        let (h, v) = view.axes();
        let w = (self.volume_max_mm[h] - self.volume_min_mm[h]) * p.px_per_mm;
        let hgt = (self.volume_max_mm[v] - self.volume_min_mm[v]) * p.px_per_mm;
        PixelRect {
            x: p.origin_px[0].round() as i32,
            y: (p.origin_px[1] - hgt).round() as i32,
            width: w.round() as i32,
            height: hgt.round() as i32,
        }
    }

    /// The scale of a view, pixels per millimetre.
    pub fn px_per_mm(&self, view: View) -> f64 {
        self.views[view.index()].px_per_mm
    }

    /// Where the tracker-frame point `point_mm` appears in a view: canvas pixel `[x, y]`
    /// (x to the right, y downwards, fractional). Points outside the volume project
    /// outside the view's plot.
    pub fn project(&self, view: View, point_mm: [f64; 3]) -> [f64; 2] {
        let p = &self.views[view.index()];
        let (h, v) = view.axes();
        [
            p.origin_px[0] + (point_mm[h] - self.volume_min_mm[h]) * p.px_per_mm,
            p.origin_px[1] - (point_mm[v] - self.volume_min_mm[v]) * p.px_per_mm,
        ]
    }

    /// The inverse of [`project`](Self::project): the coordinates a view shows (to the
    /// right, upwards) at the canvas pixel `px`.
    pub fn unproject(&self, view: View, px: [f64; 2]) -> [f64; 2] {
        let p = &self.views[view.index()];
        let (h, v) = view.axes();
        [
            self.volume_min_mm[h] + (px[0] - p.origin_px[0]) / p.px_per_mm,
            self.volume_min_mm[v] + (p.origin_px[1] - px[1]) / p.px_per_mm,
        ]
    }

    /// [`project`](Self::project) rounded to a pixel (clamped far outside the canvas for
    /// absurd coordinates, so drawing never overflows).
    pub fn project_px(&self, view: View, point_mm: [f64; 3]) -> (i32, i32) {
        let [x, y] = self.project(view, point_mm);
        let clamp = |v: f64| v.round().clamp(-100_000.0, 100_000.0) as i32;
        (clamp(x), clamp(y))
    }

    /// Whether a tracker-frame point lies inside the volume.
    pub fn in_volume(&self, point_mm: [f64; 3]) -> bool {
        (0..3).all(|k| point_mm[k] >= self.volume_min_mm[k] && point_mm[k] <= self.volume_max_mm[k])
    }

    /// The spacing of the grid drawn in a view, mm: a round step giving at most 12 lines
    /// along the view's longer side.
    pub fn grid_step_mm(&self, view: View) -> f64 {
        let (h, v) = view.axes();
        let range = (self.volume_max_mm[h] - self.volume_min_mm[h])
            .max(self.volume_max_mm[v] - self.volume_min_mm[v]);
        grid_step_mm(range)
    }

    /// The grid lines of a view: tracker coordinates along the horizontal axis, then along
    /// the vertical axis (multiples of [`grid_step_mm`](Self::grid_step_mm) inside the volume).
    pub fn grid_lines(&self, view: View) -> (Vec<f64>, Vec<f64>) {
        let step = self.grid_step_mm(view);
        let (h, v) = view.axes();
        let along = |axis: usize| {
            let first = (self.volume_min_mm[axis] / step).ceil() as i64;
            let last = (self.volume_max_mm[axis] / step).floor() as i64;
            (first..=last).map(|k| k as f64 * step).collect()
        };
        (along(h), along(v))
    }
}

/// A round grid step for a view spanning `range_mm`: at most 12 lines.
pub fn grid_step_mm(range_mm: f64) -> f64 {
    const STEPS: [f64; 8] = [10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0];
    STEPS
        .iter()
        .copied()
        .find(|s| range_mm / s <= 12.0)
        .unwrap_or(5000.0)
}

/// A schema pose as a rigid transform (tracker <- tool).
fn isometry(pose: &Pose) -> Isometry3<f64> {
    isometry_from_parts(&pose.position_mm, &pose.orientation_wxyz)
}

/// The tool's tip in the tracker frame: `tip_tool_mm` (the pivot calibration, tool frame)
/// carried by the pose, or the tool's origin when the tip is not calibrated.
///
/// ```
/// use posebus_display::layout::tip_mm;
/// use posebus_shm_schema::Pose;
/// // Turned 90 degrees about z: the tool's -y points along the tracker's +x.
/// let h = std::f64::consts::FRAC_1_SQRT_2;
/// let pose = Pose { position_mm: [10.0, 0.0, -1500.0], orientation_wxyz: [h, 0.0, 0.0, h] };
/// let tip = tip_mm(&pose, Some([0.0, -100.0, 0.0]));
/// assert!((tip[0] - 110.0).abs() < 1e-9 && tip[1].abs() < 1e-9);
/// assert_eq!(tip_mm(&pose, None), [10.0, 0.0, -1500.0]);
/// ```
pub fn tip_mm(pose: &Pose, tip_tool_mm: Option<[f64; 3]>) -> [f64; 3] {
    match tip_tool_mm {
        Some(tip) => (isometry(pose) * Point3::from(tip)).coords.into(),
        None => pose.position_mm,
    }
}

/// The far end of the short line drawn for the tool's axis, tracker frame: `length_mm`
/// from the tip back along the shaft (towards the tool's origin) when the tip is
/// calibrated and away from the origin, else along the tool's z axis from its origin.
pub fn axis_end_mm(pose: &Pose, tip_tool_mm: Option<[f64; 3]>, length_mm: f64) -> [f64; 3] {
    let tool_from_tracker = isometry(pose);
    let (start, direction) = match tip_tool_mm {
        Some(tip) if Vector3::from(tip).norm() > 1e-6 => {
            let tip = Vector3::from(tip);
            (tip, -tip.normalize())
        }
        _ => (Vector3::zeros(), Vector3::z()),
    };
    (tool_from_tracker * Point3::from(start + direction * length_mm))
        .coords
        .into()
}

/// Euclidean distance between two points, mm.
pub fn distance_mm(a: [f64; 3], b: [f64; 3]) -> f64 {
    (Vector3::from(a) - Vector3::from(b)).norm()
}

/// The largest rectangle with the aspect ratio `width`:`height` centred in `into` (for
/// the ultrasound image); `None` for an empty image.
pub fn fit(width: u32, height: u32, into: PixelRect) -> Option<PixelRect> {
    if width == 0 || height == 0 || into.width <= 0 || into.height <= 0 {
        return None;
    }
    let scale =
        (f64::from(into.width) / f64::from(width)).min(f64::from(into.height) / f64::from(height));
    let w = ((f64::from(width) * scale).floor() as i32).clamp(1, into.width);
    let h = ((f64::from(height) * scale).floor() as i32).clamp(1, into.height);
    Some(PixelRect {
        x: into.x + (into.width - w) / 2,
        y: into.y + (into.height - h) / 2,
        width: w,
        height: h,
    })
}

/// The area of the ultrasound cell below its title line, where the image is fitted.
pub fn image_area(cell: PixelRect) -> PixelRect {
    PixelRect {
        y: cell.y + TITLE_HEIGHT,
        height: cell.height - TITLE_HEIGHT,
        ..cell
    }
    .inset(MARGIN)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> Layout {
        Layout::new([-250.0, -250.0, -1750.0], [250.0, 250.0, -1250.0])
    }

    #[test]
    fn the_volume_corners_project_to_the_plot_corners_in_every_view() {
        let layout = layout();
        for view in View::ALL {
            let plot = layout.plot(view);
            let cell = layout.cell(view);
            assert!(plot.x >= cell.x && plot.x + plot.width <= cell.x + cell.width);
            assert!(plot.y >= cell.y && plot.y + plot.height <= cell.y + cell.height);
            let [x0, y0] = layout.project(view, [-250.0, -250.0, -1750.0]);
            let [x1, y1] = layout.project(view, [250.0, 250.0, -1250.0]);
            // Minimum corner at the bottom left, maximum at the top right.
            assert!((x0 - f64::from(plot.x)).abs() <= 1.0, "{view:?}");
            assert!(
                (y0 - f64::from(plot.y + plot.height)).abs() <= 1.0,
                "{view:?}"
            );
            assert!(
                (x1 - f64::from(plot.x + plot.width)).abs() <= 1.0,
                "{view:?}"
            );
            assert!((y1 - f64::from(plot.y)).abs() <= 1.0, "{view:?}");
        }
    }

    #[test]
    fn each_view_shows_its_own_two_axes_at_one_scale() {
        let layout = layout();
        let base = [0.0, 0.0, -1500.0];
        for view in View::ALL {
            let (h, v) = view.axes();
            let s = layout.px_per_mm(view);
            let [x, y] = layout.project(view, base);
            let mut along_h = base;
            along_h[h] += 10.0;
            let mut along_v = base;
            along_v[v] += 10.0;
            let hidden = 3 - h - v;
            let mut along_hidden = base;
            along_hidden[hidden] += 10.0;
            let [xh, yh] = layout.project(view, along_h);
            assert!((xh - x - 10.0 * s).abs() < 1e-9 && (yh - y).abs() < 1e-9);
            let [xv, yv] = layout.project(view, along_v);
            assert!((xv - x).abs() < 1e-9 && (y - yv - 10.0 * s).abs() < 1e-9);
            assert_eq!(
                layout.project(view, along_hidden),
                [x, y],
                "depth is not shown"
            );
        }
    }

    #[test]
    fn the_views_do_not_overlap_each_other_the_image_or_the_panel() {
        let layout = layout();
        let mut cells: Vec<PixelRect> = View::ALL.iter().map(|v| layout.cell(*v)).collect();
        cells.extend([layout.ultrasound, layout.panel, layout.banner]);
        for (i, a) in cells.iter().enumerate() {
            assert!(a.x >= 0 && a.y >= 0);
            assert!(a.x + a.width <= CANVAS_WIDTH && a.y + a.height <= CANVAS_HEIGHT);
            for b in &cells[i + 1..] {
                let apart = a.x + a.width <= b.x
                    || b.x + b.width <= a.x
                    || a.y + a.height <= b.y
                    || b.y + b.height <= a.y;
                assert!(apart, "{a:?} overlaps {b:?}");
            }
        }
    }

    #[test]
    fn a_long_thin_volume_keeps_millimetres_square() {
        let layout = Layout::new([-1000.0, -50.0, -1600.0], [1000.0, 50.0, -1400.0]);
        let plot = layout.plot(View::Coronal);
        let ratio = f64::from(plot.width) / f64::from(plot.height);
        assert!((ratio - 20.0).abs() < 1.0, "{plot:?}");
    }

    #[test]
    fn absurd_points_are_clamped_not_overflowed() {
        let layout = layout();
        let (x, _) = layout.project_px(View::Axial, [1e300, -1e300, 0.0]);
        assert_eq!(x, 100_000);
        let (_, y) = layout.project_px(View::Coronal, [0.0, f64::MAX, 0.0]);
        assert_eq!(y, -100_000);
        assert!(!layout.in_volume([1e300, 0.0, -1500.0]));
        assert!(layout.in_volume([0.0, 0.0, -1500.0]));
    }

    #[test]
    fn grid_steps_are_round_and_few() {
        assert_eq!(grid_step_mm(500.0), 50.0);
        assert_eq!(grid_step_mm(1450.0), 200.0);
        assert_eq!(grid_step_mm(100.0), 10.0);
        let (h, v) = layout().grid_lines(View::Axial);
        assert_eq!(h.len(), 11);
        assert_eq!(v.first(), Some(&-1750.0));
    }

    #[test]
    fn the_axis_runs_back_along_the_shaft_from_the_tip() {
        let pose = Pose {
            position_mm: [0.0, 0.0, -1500.0],
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        let end = axis_end_mm(&pose, Some([0.0, -100.0, 0.0]), 40.0);
        assert!(distance_mm(end, [0.0, -60.0, -1500.0]) < 1e-9);
        let z = axis_end_mm(&pose, None, 40.0);
        assert!(distance_mm(z, [0.0, 0.0, -1460.0]) < 1e-9);
    }

    #[test]
    fn an_image_is_fitted_with_its_aspect_ratio() {
        let into = PixelRect {
            x: 10,
            y: 20,
            width: 400,
            height: 300,
        };
        let r = fit(720, 576, into).unwrap();
        assert_eq!((r.width, r.height), (375, 300));
        assert_eq!((r.x, r.y), (22, 20));
        assert_eq!(fit(0, 576, into), None);
        let tall = fit(10, 8000, into).unwrap();
        assert!(tall.width >= 1 && tall.height == 300);
    }
}
