//! The water-tank session of the thesis' ultrasound temporal calibration, simulated: a
//! tracked ultrasound probe moves up and down over a water tank, and the tank bottom is a
//! bright line in the ultrasound image whose depth follows the probe's height.
//!
//! The video lags the probe's true motion by a chosen latency: the frame stamped `t`
//! shows the tank as it was at `t - latency`, so a temporal calibration of the video
//! against the tracker should find `lag_s = latency`.
//!
//! The images are B-mode-like: a sector-shaped field of view, a bright near field, speckle
//! (multiplicative Rayleigh noise), the bottom line with a slight slope, and a fainter
//! reverberation of it at twice its depth.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal, Uniform};

/// What the simulated session looks like.
#[derive(Debug, Clone, PartialEq)]
pub struct WaterTank {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Axial pixel size, mm per row.
    pub spacing_mm: f64,
    /// Depth of the tank bottom below the transducer with the probe at mid height, mm.
    pub bottom_depth_mm: f64,
    /// Video frames per second.
    pub fps: f64,
    /// Tracker samples per second.
    pub tracker_hz: f64,
    /// How much later the video shows the motion than it happened, s.
    pub latency_s: f64,
    /// Standard deviation of the tracker's position noise, mm.
    pub tracker_noise_mm: f64,
    /// Standard deviation of the jitter of both streams' time stamps, s.
    pub stamp_jitter_s: f64,
    /// Seed of every random draw.
    pub seed: u64,
}

impl Default for WaterTank {
    /// PAL-sized video at 25 fps, a 60 Hz tracker, 40 ms of video latency.
    fn default() -> Self {
        Self {
            width: 720,
            height: 576,
            spacing_mm: 0.2,
            bottom_depth_mm: 60.0,
            fps: 25.0,
            tracker_hz: 60.0,
            latency_s: 0.040,
            tracker_noise_mm: 0.1,
            stamp_jitter_s: 0.0005,
            seed: 1,
        }
    }
}

/// One tracker sample: the probe's pose in the tracker frame at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeSample {
    /// Time stamp, s.
    pub t_s: f64,
    /// `ProbeToTracker`.
    pub tracker_from_probe: Isometry3<f64>,
}

impl WaterTank {
    /// The probe's height above its mid position at time `t_s`, mm: quasi-periodic
    /// vertical motion (two incommensurate sines, 0.35 Hz dominant), as a hand or robot
    /// moving the probe up and down over the tank does.
    pub fn probe_height_mm(t_s: f64) -> f64 {
        use std::f64::consts::TAU;
        10.0 * (TAU * 0.35 * t_s).sin() + 4.0 * (TAU * 0.83 * t_s + 1.0).sin()
    }

    /// Depth of the tank bottom in the image at time `t_s` of the probe's motion, in rows
    /// (sub-pixel) at the image's horizontal middle.
    pub fn bottom_row(&self, t_s: f64) -> f64 {
        // The probe rising moves the bottom deeper into the image.
        (self.bottom_depth_mm + Self::probe_height_mm(t_s)) / self.spacing_mm
    }

    /// The tracker samples of `duration_s` seconds.
    pub fn tracker_samples(&self, duration_s: f64) -> Vec<ProbeSample> {
        let mut rng = StdRng::seed_from_u64(self.seed);
        let noise = Normal::new(0.0, self.tracker_noise_mm.max(1e-12)).expect("finite sigma");
        let jitter = Normal::new(0.0, self.stamp_jitter_s.max(1e-12)).expect("finite sigma");
        // The probe points down (-z of the tracker) from 1.2 m in front of the tracker and
        // moves along the tracker's y axis, slightly tilted.
        let axis = Vector3::new(0.05, 1.0, 0.02).normalize();
        let rotation = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.1, 0.2);
        let rest = Vector3::new(30.0, -40.0, -1200.0);
        let count = (duration_s * self.tracker_hz).floor() as usize;
        (0..count)
            .map(|k| {
                let t_true = k as f64 / self.tracker_hz;
                let position = rest
                    + axis * Self::probe_height_mm(t_true)
                    + Vector3::new(
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                        noise.sample(&mut rng),
                    );
                ProbeSample {
                    t_s: t_true + jitter.sample(&mut rng),
                    tracker_from_probe: Isometry3::from_parts(
                        Translation3::from(position),
                        rotation,
                    ),
                }
            })
            .collect()
    }

    /// The time stamps of the video frames of `duration_s` seconds: frame k is captured at
    /// `k / fps` and stamped with jitter around that.
    pub fn frame_times_s(&self, duration_s: f64) -> Vec<f64> {
        let mut rng = StdRng::seed_from_u64(self.seed ^ 0x5eed);
        let jitter = Normal::new(0.0, self.stamp_jitter_s.max(1e-12)).expect("finite sigma");
        let count = (duration_s * self.fps).floor() as usize;
        (0..count)
            .map(|k| k as f64 / self.fps + jitter.sample(&mut rng))
            .collect()
    }

    /// Renders video frame `index` into `out` (gray, `width * height` bytes, rows top to
    /// bottom): captured at `index / fps`, it shows the tank as it was `latency_s` before.
    ///
    /// # Panics
    /// If `out` does not have `width * height` bytes.
    pub fn render(&self, index: u64, out: &mut [u8]) {
        let t_s = index as f64 / self.fps;
        let (w, h) = (self.width as usize, self.height as usize);
        assert_eq!(out.len(), w * h, "frame buffer size");
        let mut rng =
            StdRng::seed_from_u64(self.seed.wrapping_mul(0x9e37_79b9).wrapping_add(index));
        let depth = self.bottom_row(t_s - self.latency_s);
        let slope = 0.03;
        let middle = w as f64 / 2.0;
        let near_field = h as f64 * 0.06;
        // Multiplicative speckle, Rayleigh-distributed with mean 1, drawn from a table of
        // its quantiles (the exact draw per pixel costs a logarithm and a square root).
        let speckle: Vec<f32> = (0..SPECKLE_TABLE)
            .map(|i| {
                let u = (i as f64 + 0.5) / SPECKLE_TABLE as f64;
                ((-2.0 * u.ln()).sqrt() * 0.798) as f32
            })
            .collect();
        let draw = Uniform::new(0, SPECKLE_TABLE).expect("non-empty table");
        for (y, row) in out.chunks_exact_mut(w).enumerate() {
            let yf = y as f64;
            // The sector: narrow at the transducer (top), widening with depth.
            let half_width = middle * (0.35 + 0.65 * yf / h as f64);
            let background = 18.0 + 110.0 * (-yf / near_field).exp();
            // Rows this far from the line (or its echo) get nothing from it.
            let near_line = (yf - depth).abs() < 12.0 + slope * middle
                || (yf - 2.0 * depth).abs() < 14.0 + 2.0 * slope * middle;
            for (x, pixel) in row.iter_mut().enumerate() {
                let xf = x as f64;
                if (xf - middle).abs() > half_width {
                    *pixel = 0;
                    continue;
                }
                let mut value = background;
                if near_line {
                    let line_row = depth + slope * (xf - middle);
                    value += 190.0 * gaussian(yf - line_row, 2.5)
                        + 55.0 * gaussian(yf - 2.0 * line_row, 3.0);
                }
                let value = value as f32 * speckle[draw.sample(&mut rng)];
                *pixel = value.clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// Entries of the speckle quantile table.
const SPECKLE_TABLE: usize = 4096;

fn gaussian(offset: f64, sigma: f64) -> f64 {
    (-0.5 * (offset / sigma).powi(2)).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bottom_is_the_brightest_band_at_its_depth() {
        let tank = WaterTank {
            width: 160,
            height: 400,
            ..WaterTank::default()
        };
        let mut frame = vec![0u8; 160 * 400];
        tank.render(25, &mut frame);
        let expected = tank.bottom_row(1.0 - tank.latency_s);
        // Mean brightness of each row over the middle columns; the brightest row below the
        // near field is the line.
        let row_mean = |y: usize| -> f64 {
            frame[y * 160 + 60..y * 160 + 100]
                .iter()
                .map(|&v| f64::from(v))
                .sum::<f64>()
                / 40.0
        };
        let brightest = (40..400)
            .max_by(|&a, &b| row_mean(a).total_cmp(&row_mean(b)))
            .unwrap();
        assert!(
            (brightest as f64 - expected).abs() <= 2.0,
            "{brightest} vs {expected}"
        );
    }

    #[test]
    fn streams_are_reproducible_and_have_their_rates() {
        let tank = WaterTank::default();
        let a = tank.tracker_samples(2.0);
        assert_eq!(a.len(), 120);
        assert_eq!(a, tank.tracker_samples(2.0));
        assert_eq!(tank.frame_times_s(2.0).len(), 50);
    }
}
