//! The video's signal: the depth of a bright, roughly horizontal line in an ultrasound
//! image (the bottom of a water tank), found on vertical scanlines and fitted robustly.
//!
//! On each of [`LineParams::scanlines`] evenly spaced columns of the region of interest
//! the profile (a few neighbouring columns averaged, then smoothed along the column) is
//! searched for the line: its brightest sample, then the centre of gravity of the
//! contiguous samples above half the peak's height over the scanline's median. What real
//! ultrasound adds is handled so:
//! - speckle: the averaging and smoothing, and the robust fit across scanlines;
//! - a bright near field at the top: a peak whose half-height run reaches the top of the
//!   scanline is not a line, and the search goes on below it (plus an optional fixed
//!   margin, [`LineParams::near_field_margin_px`]);
//! - reverberation (fainter copies of the line deeper down): the brightest peak wins;
//! - dark regions and scanlines outside the imaged sector: too little contrast, skipped.
//!
//! The scanline peaks are fitted by RANSAC over every pair of peaks (deterministic), then
//! least squares on the inliers.

use super::TemporalError;

/// The most scanlines [`detect_line`] samples (its RANSAC tries every pair of them).
pub const MAX_SCANLINES: usize = 256;

/// A borrowed 8-bit gray image, row-major: pixel `(x, y)` is `pixels[y * stride + x]`.
#[derive(Debug, Clone, Copy)]
pub struct GrayImage<'a> {
    width: usize,
    height: usize,
    stride: usize,
    pixels: &'a [u8],
}

impl<'a> GrayImage<'a> {
    /// An image over `pixels`, checked: `stride >= width` and every row inside the buffer
    /// (the last row need not be padded).
    ///
    /// ```
    /// use posebus_math::calibration::temporal::GrayImage;
    /// let pixels = vec![0u8; 64 * 48];
    /// assert!(GrayImage::new(64, 48, 64, &pixels).is_ok());
    /// assert!(GrayImage::new(64, 49, 64, &pixels).is_err());
    /// ```
    ///
    /// # Errors
    /// [`TemporalError::ImageLayout`].
    pub fn new(
        width: usize,
        height: usize,
        stride: usize,
        pixels: &'a [u8],
    ) -> Result<Self, TemporalError> {
        let needed = match height {
            0 => Some(0),
            h => stride
                .checked_mul(h - 1)
                .and_then(|rows| rows.checked_add(width)),
        };
        if stride < width || needed.is_none_or(|n| n > pixels.len()) {
            return Err(TemporalError::ImageLayout {
                width,
                height,
                stride,
                len: pixels.len(),
            });
        }
        Ok(Self {
            width,
            height,
            stride,
            pixels,
        })
    }

    /// Width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, px.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row `y` (`width` pixels). Panics if `y >= height`.
    fn row(&self, y: usize) -> &'a [u8] {
        &self.pixels[y * self.stride..y * self.stride + self.width]
    }
}

/// A region of interest, px: columns `x..x + width`, rows `y..y + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roi {
    /// First column.
    pub x: usize,
    /// First row.
    pub y: usize,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl Roi {
    /// The whole image.
    pub fn whole(image: &GrayImage<'_>) -> Self {
        Self {
            x: 0,
            y: 0,
            width: image.width,
            height: image.height,
        }
    }

    /// Whether the region is non-empty and inside `image` (check it once at setup:
    /// [`detect_line`] finds no line in a region that does not fit).
    pub fn fits(&self, image: &GrayImage<'_>) -> bool {
        self.width > 0
            && self.height > 0
            && self
                .x
                .checked_add(self.width)
                .is_some_and(|e| e <= image.width)
            && self
                .y
                .checked_add(self.height)
                .is_some_and(|e| e <= image.height)
    }

    /// The column in the middle of the region, px.
    pub fn middle_x(&self) -> f64 {
        self.x as f64 + (self.width as f64 - 1.0) / 2.0
    }
}

/// Parameters of [`detect_line`]. The defaults suit 8-bit B-mode images of a water tank.
#[derive(Debug, Clone, PartialEq)]
pub struct LineParams {
    /// Vertical scanlines sampled, evenly spaced over the region. Default 40.
    pub scanlines: usize,
    /// Neighbouring columns averaged on each side of a scanline. Default 2 (5 columns).
    pub scanline_half_width_px: usize,
    /// Standard deviation of the Gaussian smoothing along a scanline, px (0: none).
    /// Default 2.0.
    pub smoothing_sigma_px: f64,
    /// Rows at the top of the region never searched (the probe's near field), px.
    /// Default 0: the search already skips a bright band touching the top.
    pub near_field_margin_px: usize,
    /// The peak must stand at least this many gray levels above the scanline's median.
    /// Default 5 (real water-tank images are black with faint lines when the probe is far).
    pub min_contrast: f64,
    /// ... and at least this many times the scanline's noise level above it (the robust
    /// standard deviation `1.4826 MAD` of the smoothed scanline). Default 6.
    pub min_snr: f64,
    /// A scanline peak within this vertical distance of the line is an inlier, px.
    /// Default 2.0.
    pub inlier_tolerance_px: f64,
    /// Steepest line considered, rows per column. Default 0.7 (35 degrees).
    pub max_slope: f64,
    /// Scanlines that must agree for a line. Default 8.
    pub min_inliers: usize,
}

impl Default for LineParams {
    fn default() -> Self {
        Self {
            scanlines: 40,
            scanline_half_width_px: 2,
            smoothing_sigma_px: 2.0,
            near_field_margin_px: 0,
            min_contrast: 5.0,
            min_snr: 6.0,
            inlier_tolerance_px: 2.0,
            max_slope: 0.7,
            min_inliers: 8,
        }
    }
}

impl LineParams {
    /// Checks every parameter's range ([`detect_line`] finds no line with bad ones).
    ///
    /// # Errors
    /// [`TemporalError::InvalidOption`] naming the first bad parameter.
    pub fn validate(&self) -> Result<(), TemporalError> {
        let invalid = |option, why| Err(TemporalError::InvalidOption { option, why });
        if !(2..=MAX_SCANLINES).contains(&self.scanlines) {
            return invalid("scanlines", "2 to 256");
        }
        if !(self.smoothing_sigma_px.is_finite() && (0.0..=50.0).contains(&self.smoothing_sigma_px))
        {
            return invalid("smoothing_sigma_px", "0 to 50 px");
        }
        if !(self.min_contrast.is_finite() && self.min_contrast > 0.0) {
            return invalid("min_contrast", "positive gray levels");
        }
        if !(self.min_snr.is_finite() && self.min_snr >= 0.0) {
            return invalid("min_snr", "zero or positive");
        }
        if !(self.inlier_tolerance_px.is_finite() && self.inlier_tolerance_px > 0.0) {
            return invalid("inlier_tolerance_px", "positive px");
        }
        if !(self.max_slope.is_finite() && self.max_slope >= 0.0) {
            return invalid("max_slope", "zero or positive");
        }
        if !(2..=self.scanlines).contains(&self.min_inliers) {
            return invalid("min_inliers", "2 to scanlines");
        }
        Ok(())
    }
}

/// A line found by [`detect_line`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// The line's row at the region's middle column ([`Roi::middle_x`]), px from the
    /// image's top row (not the region's).
    pub depth_px: f64,
    /// Rows per column (positive: deeper to the right).
    pub slope: f64,
    /// Scanlines whose peak lies on the line.
    pub inliers: usize,
    /// Scanlines where a peak was found at all.
    pub peaks: usize,
    /// RMS vertical distance of the inlier peaks to the line, px.
    pub rms_px: f64,
    /// Fraction of the sampled scanlines that agree with the line, `[0, 1]`.
    pub quality: f64,
}

/// Finds the bright line in `roi` (the whole image if `None`).
///
/// Returns `None` when fewer than [`LineParams::min_inliers`] scanlines agree on a line
/// (blank or noisy frames, the line out of view), when the region does not fit the image,
/// or when `params` are out of range ([`LineParams::validate`]).
///
/// ```
/// use posebus_math::calibration::temporal::{GrayImage, LineParams, detect_line};
/// let (w, h) = (200, 150);
/// let pixels: Vec<u8> = (0..w * h)
///     .map(|i: usize| if (i / w).abs_diff(90) <= 1 { 200 } else { 10 })
///     .collect();
/// let image = GrayImage::new(w, h, w, &pixels).unwrap();
/// let line = detect_line(image, None, &LineParams::default()).unwrap();
/// assert!((line.depth_px - 90.0).abs() < 0.1 && line.slope.abs() < 0.01);
/// ```
pub fn detect_line(image: GrayImage<'_>, roi: Option<Roi>, params: &LineParams) -> Option<LineFit> {
    let roi = roi.unwrap_or_else(|| Roi::whole(&image));
    if params.validate().is_err() || !roi.fits(&image) {
        return None;
    }
    let top = roi.y.saturating_add(params.near_field_margin_px);
    let bottom = roi.y + roi.height;
    if bottom.saturating_sub(top) < 3 {
        return None;
    }
    let kernel = gaussian_kernel(params.smoothing_sigma_px);
    let mut profile = vec![0.0; bottom - top];
    let mut smoothed = vec![0.0; bottom - top];
    let mut scratch = Vec::with_capacity(bottom - top);
    let mut peaks = Vec::with_capacity(params.scanlines);
    for k in 0..params.scanlines {
        let column =
            roi.x + ((k as f64 + 0.5) * roi.width as f64 / params.scanlines as f64) as usize;
        let from = column
            .saturating_sub(params.scanline_half_width_px)
            .max(roi.x);
        let to = column
            .saturating_add(params.scanline_half_width_px)
            .min(roi.x + roi.width - 1);
        for (value, y) in profile.iter_mut().zip(top..bottom) {
            let row = &image.row(y)[from..=to];
            *value = row.iter().map(|&p| f64::from(p)).sum::<f64>() / row.len() as f64;
        }
        smooth(&profile, &kernel, &mut smoothed);
        if let Some(row) = scanline_peak(&smoothed, &mut scratch, params) {
            peaks.push((column as f64, top as f64 + row));
        }
    }
    let (depth_px, slope, inliers, rms_px) = fit_line(&peaks, roi.middle_x(), params)?;
    Some(LineFit {
        depth_px,
        slope,
        inliers,
        peaks: peaks.len(),
        rms_px,
        quality: inliers as f64 / params.scanlines as f64,
    })
}

/// A normalized Gaussian truncated at 3 sigma (`[1.0]` for no smoothing).
fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let radius = (3.0 * sigma).ceil() as usize;
    if radius == 0 {
        return vec![1.0];
    }
    let weights: Vec<f64> = (0..=2 * radius)
        .map(|i| {
            let d = i as f64 - radius as f64;
            (-d * d / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let total: f64 = weights.iter().sum();
    weights.into_iter().map(|w| w / total).collect()
}

/// `input` convolved with the (odd, symmetric) `kernel`; at the ends the weights inside
/// are renormalized so that the ends are not darkened.
fn smooth(input: &[f64], kernel: &[f64], output: &mut [f64]) {
    let radius = kernel.len() / 2;
    for (i, out) in output.iter_mut().enumerate() {
        let from = i.saturating_sub(radius);
        let to = (i + radius).min(input.len() - 1);
        let (mut sum, mut weight) = (0.0, 0.0);
        for (j, value) in input.iter().enumerate().take(to + 1).skip(from) {
            let w = kernel[j + radius - i];
            sum += w * value;
            weight += w;
        }
        *out = sum / weight;
    }
}

/// The line's sub-pixel row on one smoothed scanline profile, or `None`.
///
/// The brightest sample (if it stands out of the background by the contrast and noise
/// thresholds of `params`), then the contiguous run of samples above half its height over
/// the profile's median (the background); the centre of gravity of that run, weighted by
/// the height above the half-height threshold. A run that reaches the start of the
/// searched part is the near field (or its decaying tail): the search goes on below it.
/// A run cut by the profile's end would give a biased centre: no peak.
fn scanline_peak(profile: &[f64], scratch: &mut Vec<f64>, params: &LineParams) -> Option<f64> {
    let background = median(profile.iter().copied(), scratch);
    let deviation = median(profile.iter().map(|v| (v - background).abs()), scratch);
    let min_contrast = params.min_contrast.max(params.min_snr * 1.4826 * deviation);
    let mut start = 0;
    while start < profile.len() {
        let (peak_at, peak) = profile[start..]
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(i, &v)| (start + i, v))?;
        let contrast = peak - background;
        if contrast < min_contrast {
            return None;
        }
        let threshold = background + 0.5 * contrast;
        let mut run_start = peak_at;
        while run_start > start && profile[run_start - 1] >= threshold {
            run_start -= 1;
        }
        let mut run_end = peak_at;
        while run_end + 1 < profile.len() && profile[run_end + 1] >= threshold {
            run_end += 1;
        }
        if run_start == start {
            start = run_end + 1;
            continue;
        }
        if run_end + 1 == profile.len() {
            return None;
        }
        let (mut moment, mut mass) = (0.0, 0.0);
        for (i, &value) in profile.iter().enumerate().take(run_end + 1).skip(run_start) {
            let weight = value - threshold;
            moment += weight * i as f64;
            mass += weight;
        }
        // A one-sample plateau at the threshold has no mass: its centre is the peak.
        return Some(if mass > 0.0 {
            moment / mass
        } else {
            peak_at as f64
        });
    }
    None
}

/// The median of `values` (the upper one of an even count), `scratch` its workspace.
fn median(values: impl IntoIterator<Item = f64>, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(values);
    if scratch.is_empty() {
        return f64::NAN;
    }
    let middle = scratch.len() / 2;
    *scratch.select_nth_unstable_by(middle, f64::total_cmp).1
}

/// RANSAC over every pair of peaks `(column, row)`, then least squares on the inliers
/// (twice: the least-squares line may gain or lose inliers). Returns the row at
/// `middle_x`, the slope, the inlier count and their RMS distance.
fn fit_line(
    peaks: &[(f64, f64)],
    middle_x: f64,
    params: &LineParams,
) -> Option<(f64, f64, usize, f64)> {
    let tolerance = params.inlier_tolerance_px;
    let distance =
        |(x, y): (f64, f64), row: f64, slope: f64| (y - row - slope * (x - middle_x)).abs();
    // (inliers, sum of inlier distances): more inliers win, then the tighter set.
    let mut best: Option<(usize, f64, f64, f64)> = None;
    for (i, &a) in peaks.iter().enumerate() {
        for &b in &peaks[i + 1..] {
            if a.0 == b.0 {
                continue;
            }
            let slope = (b.1 - a.1) / (b.0 - a.0);
            if slope.abs() > params.max_slope {
                continue;
            }
            let row = a.1 + slope * (middle_x - a.0);
            let (count, spread) = peaks
                .iter()
                .map(|&p| distance(p, row, slope))
                .filter(|&d| d <= tolerance)
                .fold((0, 0.0), |(n, s), d| (n + 1, s + d));
            let better = best.is_none_or(|(n, s, _, _)| count > n || (count == n && spread < s));
            if better {
                best = Some((count, spread, row, slope));
            }
        }
    }
    let (_, _, mut row, mut slope) = best?;
    for _ in 0..2 {
        let inliers: Vec<(f64, f64)> = peaks
            .iter()
            .copied()
            .filter(|&p| distance(p, row, slope) <= tolerance)
            .collect();
        (row, slope) = least_squares(&inliers, middle_x)?;
    }
    let residuals: Vec<f64> = peaks
        .iter()
        .map(|&p| distance(p, row, slope))
        .filter(|&d| d <= tolerance)
        .collect();
    if residuals.len() < params.min_inliers {
        return None;
    }
    let rms = (residuals.iter().map(|d| d * d).sum::<f64>() / residuals.len() as f64).sqrt();
    Some((row, slope, residuals.len(), rms))
}

/// The least-squares line `row + slope (x - middle_x)` through `points`, or `None` when
/// they do not span two columns.
fn least_squares(points: &[(f64, f64)], middle_x: f64) -> Option<(f64, f64)> {
    let n = points.len() as f64;
    let mean_x = points.iter().map(|p| p.0).sum::<f64>() / n;
    let mean_y = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mean_x).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mean_x) * (p.1 - mean_y)).sum();
    if sxx <= 0.0 || !sxx.is_finite() {
        return None;
    }
    let slope = sxy / sxx;
    Some((mean_y + slope * (middle_x - mean_x), slope))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::Noise;

    /// A synthetic water-tank B-mode frame.
    #[derive(Clone, Copy)]
    struct Scene {
        width: usize,
        height: usize,
        /// The line's row at the middle column, px.
        depth_px: f64,
        slope: f64,
        /// Peak brightness of the line and of its reverberation at twice its depth.
        line: f64,
        reverberation: f64,
        /// Brightness of the near-field band at the top.
        near_field: f64,
        /// Dark background (water), before speckle.
        background: f64,
        /// Black outside a fan-shaped sector (a curvilinear probe).
        sector: bool,
        seed: u64,
    }

    const TANK: Scene = Scene {
        width: 400,
        height: 480,
        depth_px: 180.0,
        slope: 0.0,
        line: 190.0,
        reverberation: 90.0,
        near_field: 230.0,
        background: 12.0,
        sector: true,
        seed: 1,
    };

    /// Renders `scene` into rows of `stride` bytes (padding filled with 255 so that a
    /// detector reading it would be caught).
    fn render(scene: Scene, stride: usize) -> Vec<u8> {
        let mut noise = Noise::new(scene.seed);
        let mut pixels = vec![255u8; stride * scene.height];
        let middle = (scene.width as f64 - 1.0) / 2.0;
        let apex = (middle, -0.25 * scene.height as f64);
        let half_angle = 35f64.to_radians();
        let bump = |d: f64, sigma: f64| (-d * d / (2.0 * sigma * sigma)).exp();
        for y in 0..scene.height {
            for x in 0..scene.width {
                let (xf, yf) = (x as f64, y as f64);
                let inside = (xf - apex.0).atan2(yf - apex.1).abs() <= half_angle;
                let value = if scene.sector && !inside {
                    0.0
                } else {
                    let row = scene.depth_px + scene.slope * (xf - middle);
                    let near = if yf < 20.0 {
                        1.0
                    } else {
                        (-(yf - 20.0) / 6.0).exp()
                    };
                    let echo = scene.background
                        + scene.line * bump(yf - row, 2.5)
                        + scene.reverberation * bump(yf - 2.0 * row, 3.0)
                        + scene.near_field * near;
                    // Fully developed speckle: Rayleigh-distributed, unit mean.
                    let speckle = (noise.normal().powi(2) + noise.normal().powi(2)).sqrt()
                        / std::f64::consts::FRAC_PI_2.sqrt();
                    echo * speckle + 3.0 * noise.normal()
                };
                pixels[y * stride + x] = value.round().clamp(0.0, 255.0) as u8;
            }
        }
        pixels
    }

    fn detect(scene: Scene, roi: Option<Roi>) -> Option<LineFit> {
        let pixels = render(scene, scene.width);
        let image = GrayImage::new(scene.width, scene.height, scene.width, &pixels).unwrap();
        detect_line(image, roi, &LineParams::default())
    }

    #[test]
    fn finds_the_tank_bottom_within_a_pixel() {
        for (depth_px, slope, seed) in [
            (180.0, 0.0, 1),
            (150.3, 0.12, 2),
            (212.7, -0.2, 3),
            (118.4, 0.3, 4),
            (90.0, -0.05, 5),
        ] {
            let scene = Scene {
                depth_px,
                slope,
                seed,
                ..TANK
            };
            let found = detect(scene, None).unwrap();
            assert!(
                (found.depth_px - depth_px).abs() < 0.5 && (found.slope - slope).abs() < 0.01,
                "{depth_px} px, slope {slope}: {found:?}"
            );
            // Where the line leaves the sector a scanline may find its reverberation: an
            // outlier.
            assert!(
                found.inliers >= 20 && found.peaks >= found.inliers,
                "{found:?}"
            );
            assert!(found.rms_px < 1.0 && found.quality > 0.5, "{found:?}");
        }
    }

    #[test]
    fn a_region_of_interest_reports_the_depth_at_its_middle() {
        let scene = Scene {
            depth_px: 160.0,
            slope: 0.15,
            ..TANK
        };
        let roi = Roi {
            x: 120,
            y: 40,
            width: 120,
            height: 400,
        };
        let found = detect(scene, Some(roi)).unwrap();
        let truth = 160.0 + 0.15 * (roi.middle_x() - 199.5);
        assert!((found.depth_px - truth).abs() < 1.0, "{truth}: {found:?}");
        // A margin past the near field changes nothing.
        let pixels = render(scene, scene.width);
        let image = GrayImage::new(scene.width, scene.height, scene.width, &pixels).unwrap();
        let params = LineParams {
            near_field_margin_px: 40,
            ..LineParams::default()
        };
        let with_margin = detect_line(image, Some(roi), &params).unwrap();
        assert!(
            (with_margin.depth_px - truth).abs() < 1.0,
            "{with_margin:?}"
        );
    }

    #[test]
    fn row_padding_is_never_read() {
        let scene = Scene {
            depth_px: 171.2,
            slope: -0.1,
            sector: false,
            ..TANK
        };
        let tight = render(scene, scene.width);
        let padded = render(scene, scene.width + 13);
        let params = LineParams::default();
        let a = detect_line(
            GrayImage::new(400, 480, 400, &tight).unwrap(),
            None,
            &params,
        );
        let b = detect_line(
            GrayImage::new(400, 480, 413, &padded).unwrap(),
            None,
            &params,
        );
        assert_eq!(a, b);
        assert!((a.unwrap().depth_px - 171.2).abs() < 1.0);
    }

    #[test]
    fn blank_noisy_or_line_free_frames_have_no_line() {
        let params = LineParams::default();
        let black = vec![0u8; 400 * 480];
        let gray = vec![128u8; 400 * 480];
        for pixels in [&black, &gray] {
            let image = GrayImage::new(400, 480, 400, pixels).unwrap();
            assert_eq!(detect_line(image, None, &params), None);
        }
        // Speckle alone, speckle with a near field, and strong Gaussian noise.
        let speckle = Scene {
            line: 0.0,
            reverberation: 0.0,
            near_field: 0.0,
            background: 60.0,
            ..TANK
        };
        let near_field_only = Scene {
            line: 0.0,
            reverberation: 0.0,
            ..TANK
        };
        for (k, scene) in [speckle, near_field_only].into_iter().enumerate() {
            for seed in 0..4 {
                let scene = Scene { seed, ..scene };
                assert_eq!(detect(scene, None), None, "scene {k}, seed {seed}");
            }
        }
        let mut noise = Noise::new(9);
        let noisy: Vec<u8> = (0..400 * 480)
            .map(|_| (100.0 + 40.0 * noise.normal()).clamp(0.0, 255.0) as u8)
            .collect();
        assert_eq!(
            detect_line(
                GrayImage::new(400, 480, 400, &noisy).unwrap(),
                None,
                &params
            ),
            None
        );
    }

    #[test]
    fn bad_layouts_regions_and_params_are_refused() {
        let pixels = vec![0u8; 100];
        assert!(GrayImage::new(10, 10, 10, &pixels).is_ok());
        assert!(GrayImage::new(10, 10, 11, &pixels).is_err());
        assert!(GrayImage::new(11, 10, 10, &pixels).is_err());
        assert!(GrayImage::new(10, 3, usize::MAX, &pixels).is_err());
        assert!(GrayImage::new(0, 0, 0, &[]).is_ok());
        let scene = TANK;
        let frame = render(scene, scene.width);
        let image = GrayImage::new(400, 480, 400, &frame).unwrap();
        for roi in [
            Roi {
                x: 300,
                y: 0,
                width: 101,
                height: 10,
            },
            Roi {
                x: 0,
                y: 0,
                width: 0,
                height: 10,
            },
            Roi {
                x: usize::MAX,
                y: 0,
                width: 2,
                height: 10,
            },
        ] {
            assert!(!roi.fits(&image));
            assert_eq!(detect_line(image, Some(roi), &LineParams::default()), None);
        }
        let empty = GrayImage::new(0, 0, 0, &[]).unwrap();
        assert_eq!(detect_line(empty, None, &LineParams::default()), None);
        for params in [
            LineParams {
                scanlines: 1,
                ..LineParams::default()
            },
            LineParams {
                scanlines: 1000,
                ..LineParams::default()
            },
            LineParams {
                smoothing_sigma_px: f64::NAN,
                ..LineParams::default()
            },
            LineParams {
                min_contrast: 0.0,
                ..LineParams::default()
            },
            LineParams {
                inlier_tolerance_px: -1.0,
                ..LineParams::default()
            },
            LineParams {
                min_inliers: 41,
                ..LineParams::default()
            },
        ] {
            assert!(params.validate().is_err(), "{params:?}");
            assert_eq!(detect_line(image, None, &params), None);
        }
        // Huge but valid widths and margins: no overflow, no line.
        let params = LineParams {
            near_field_margin_px: usize::MAX,
            ..LineParams::default()
        };
        assert_eq!(detect_line(image, None, &params), None);
        let params = LineParams {
            scanline_half_width_px: usize::MAX,
            ..LineParams::default()
        };
        assert!(detect_line(image, None, &params).is_some_and(|l| l.slope.abs() < 0.01));
    }

    #[test]
    fn a_peak_is_the_centre_of_gravity_above_half_height() {
        let (mut scratch, params) = (Vec::new(), LineParams::default());
        // Background 10; a symmetric line at 30 and a fainter copy at 60.
        let mut profile = vec![10.0; 100];
        for (i, v) in [
            (28, 60.0),
            (29, 150.0),
            (30, 200.0),
            (31, 150.0),
            (32, 60.0),
        ] {
            profile[i] = v;
            profile[i + 30] = v * 0.5;
        }
        assert_eq!(scanline_peak(&profile, &mut scratch, &params), Some(30.0));
        // A bright band touching the top is skipped.
        profile[..6].fill(250.0);
        assert_eq!(scanline_peak(&profile, &mut scratch, &params), Some(30.0));
        // A line cut by the bottom is not measured.
        let mut cut = vec![10.0; 50];
        cut[48..].fill(200.0);
        assert_eq!(scanline_peak(&cut, &mut scratch, &params), None);
        assert_eq!(scanline_peak(&[10.0; 50], &mut scratch, &params), None);
    }
}
