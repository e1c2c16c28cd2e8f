//! Simulated recordings for the evaluation: the thesis' hybrid pointer (three markers and a
//! 6-DoF coil) moved along one trajectory class, sampled by both trackers at the same rate.
//!
//! Every algorithm sees exactly the same noisy samples. The filters use a calibration
//! (X, Y) that differs from the true one by a small, seeded error, as a real calibration does.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use posebus_config::{Distortion, PoseConfig, SceneTool, TrajectoryKind};
use posebus_math::MAX_MARKERS;
use posebus_scene::distort;
use posebus_scene::trajectory::Trajectory;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// The thesis' class mix of experiment 1 (30 trajectories).
pub const THESIS_CLASSES: [(TrajectoryKind, usize); 8] = [
    (TrajectoryKind::Arcs, 3),
    (TrajectoryKind::Circles, 3),
    (TrajectoryKind::CurveLines, 7),
    (TrajectoryKind::StraightLines, 5),
    (TrajectoryKind::EightShaped, 3),
    (TrajectoryKind::Random, 3),
    (TrajectoryKind::Rectangles, 3),
    (TrajectoryKind::Sinusoids, 3),
];

/// The key of a class in results (`curve_lines`, ...).
pub fn class_key(kind: TrajectoryKind) -> String {
    kind.as_str().replace('-', "_")
}

/// What is simulated, and how noisy.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Setup {
    /// Marker positions in the tool frame, mm.
    pub geometry_mm: Vec<[f64; 3]>,
    /// True X: tool <- coil.
    pub tool_from_coil: PoseConfig,
    /// True Y: optical tracker <- EM field generator.
    pub optical_from_em: PoseConfig,
    /// Size of the calibration error in the X and Y the filters use (each), mm.
    pub calibration_error_mm: f64,
    /// Size of the calibration error (each), degrees.
    pub calibration_error_deg: f64,
    /// Optical noise per marker and axis (x, y, z of the tracker frame), mm.
    pub optical_sigma_mm: [f64; 3],
    /// EM position noise per axis, mm.
    pub em_sigma_mm: f64,
    /// EM rotation noise per axis, degrees.
    pub em_sigma_deg: f64,
    /// Sampling rate of both trackers, Hz.
    pub rate_hz: f64,
    /// Duration of a recording, s.
    pub duration_s: f64,
    /// Centre of the motion, optical tracker frame, mm.
    pub center_mm: [f64; 3],
    /// A static EM distortion field (experiment 2), EM frame.
    #[serde(skip)]
    pub distortion: Option<Distortion>,
}

impl Setup {
    /// Experiment 1 of the thesis: 30 s at 10 Hz, Polaris- and Aurora-class noise.
    pub fn thesis() -> Self {
        Self {
            geometry_mm: vec![[0.0, 0.0, 0.0], [-20.0, 55.0, 0.0], [25.0, 95.0, 0.0]],
            tool_from_coil: PoseConfig {
                position_mm: [5.0, 30.0, -8.0],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            optical_from_em: PoseConfig {
                position_mm: [0.0, 0.0, -1200.0],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            calibration_error_mm: 0.3,
            calibration_error_deg: 0.2,
            // 3-D RMS 0.30 mm per marker, worse in depth (Polaris Vicra/Spectra class).
            optical_sigma_mm: [0.12, 0.12, 0.25],
            // 3-D RMS 0.61 mm and 0.3 degrees (Aurora 6-DoF class).
            em_sigma_mm: 0.35,
            em_sigma_deg: 0.17,
            rate_hz: 10.0,
            duration_s: 30.0,
            center_mm: [0.0, 0.0, -1500.0],
            distortion: None,
        }
    }

    /// Number of samples of a recording.
    pub fn samples(&self) -> usize {
        (self.duration_s * self.rate_hz).round() as usize
    }

    /// The marker geometry as vectors.
    pub fn geometry(&self) -> Vec<Vector3<f64>> {
        self.geometry_mm.iter().map(|m| Vector3::from(*m)).collect()
    }

    /// The per-axis marker noise as one isotropic value (their RMS), for the filters.
    pub fn marker_sigma_mm(&self) -> f64 {
        (self.optical_sigma_mm.iter().map(|s| s * s).sum::<f64>() / 3.0).sqrt()
    }
}

/// One sample of both trackers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time of the sample, ns since the start.
    pub t_ns: u64,
    /// The true tool pose (optical frame).
    pub truth: Isometry3<f64>,
    /// Measured markers (optical frame, mm), all of them (occlusion is applied later).
    pub markers_mm: [Vector3<f64>; MAX_MARKERS],
    /// Measured coil pose in the EM frame (noise and distortion included).
    pub coil: Isometry3<f64>,
    /// The EM device's quality value, mm.
    pub em_error_rms_mm: f64,
}

/// One recorded trajectory.
#[derive(Debug, Clone)]
pub struct Recording {
    /// Its trajectory class.
    pub class: TrajectoryKind,
    /// The samples.
    pub samples: Vec<Sample>,
    /// The X the filters use (true X with the calibration error).
    pub calibrated_x: Isometry3<f64>,
    /// The Y the filters use.
    pub calibrated_y: Isometry3<f64>,
}

/// A configured pose as a rigid transform.
pub(crate) fn pose_of(p: &PoseConfig) -> Isometry3<f64> {
    posebus_math::geometry::isometry_from_parts(&p.position_mm, &p.orientation_wxyz)
}

/// A standard normal sample.
pub(crate) fn gaussian(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

fn random_direction(rng: &mut StdRng) -> Vector3<f64> {
    let v = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng));
    v / v.norm().max(1e-12)
}

/// `pose` moved by a rigid error of exactly `mm` and `deg` in random directions.
pub(crate) fn perturbed(
    pose: &Isometry3<f64>,
    mm: f64,
    deg: f64,
    rng: &mut StdRng,
) -> Isometry3<f64> {
    let error = Isometry3::from_parts(
        Translation3::from(random_direction(rng) * mm),
        UnitQuaternion::from_scaled_axis(random_direction(rng) * deg.to_radians()),
    );
    pose * error
}

/// Records trajectory `index` of class `class`: its shape, the noise and the calibration
/// error all follow from `seed` and `index`.
pub fn record(setup: &Setup, class: TrajectoryKind, index: usize, seed: u64) -> Recording {
    let mut rng = StdRng::seed_from_u64(
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(index as u64),
    );
    let center = Vector3::from(setup.center_mm)
        + Vector3::new(
            rng.random_range(-30.0..30.0),
            rng.random_range(-30.0..30.0),
            rng.random_range(-30.0..30.0),
        );
    let tool = SceneTool {
        tool: "pointer".into(),
        trajectory: class,
        period_s: rng.random_range(4.0..8.0),
        amplitude_mm: rng.random_range(40.0..100.0),
        center_mm: center.into(),
        rotation_amplitude_rad: rng.random_range(8.0f64..20.0).to_radians(),
        tool_from_coil: setup.tool_from_coil,
        tool_from_imu: PoseConfig::IDENTITY,
        tip_mm: [0.0, -100.0, 0.0],
    };
    let trajectory = Trajectory::new(&tool, rng.random());
    let phase = rng.random_range(0.0..tool.period_s);
    let (x, y) = (
        pose_of(&setup.tool_from_coil),
        pose_of(&setup.optical_from_em),
    );
    let calibrated_x = perturbed(
        &x,
        setup.calibration_error_mm,
        setup.calibration_error_deg,
        &mut rng,
    );
    let calibrated_y = perturbed(
        &y,
        setup.calibration_error_mm,
        setup.calibration_error_deg,
        &mut rng,
    );
    let geometry = setup.geometry();
    let nominal_em_error = setup.em_sigma_mm * 3f64.sqrt();
    let samples = (0..setup.samples())
        .map(|k| {
            let t_s = k as f64 / setup.rate_hz;
            let truth = trajectory.pose_at(phase + t_s);
            let mut markers = [Vector3::zeros(); MAX_MARKERS];
            for (slot, m) in markers.iter_mut().zip(&geometry) {
                let noise =
                    Vector3::from_fn(|axis, _| setup.optical_sigma_mm[axis] * gaussian(&mut rng));
                *slot = (truth * Point3::from(*m)).coords + noise;
            }
            let exact_coil = y.inverse() * truth * x;
            let (coil, extra_error) = match &setup.distortion {
                Some(d) => distort(d, &exact_coil),
                None => (exact_coil, 0.0),
            };
            let position_noise = Vector3::from_fn(|_, _| setup.em_sigma_mm * gaussian(&mut rng));
            let rotation_noise =
                Vector3::from_fn(|_, _| setup.em_sigma_deg.to_radians() * gaussian(&mut rng));
            let coil = Isometry3::from_parts(
                Translation3::from(coil.translation.vector + position_noise),
                coil.rotation * UnitQuaternion::from_scaled_axis(rotation_noise),
            );
            Sample {
                t_ns: (t_s * 1e9).round() as u64,
                truth,
                markers_mm: markers,
                coil,
                em_error_rms_mm: nominal_em_error + extra_error,
            }
        })
        .collect();
    Recording {
        class,
        samples,
        calibrated_x,
        calibrated_y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recordings_are_deterministic_and_noisy_as_stated() {
        let setup = Setup::thesis();
        let a = record(&setup, TrajectoryKind::Circles, 1, 7);
        let b = record(&setup, TrajectoryKind::Circles, 1, 7);
        assert_eq!(a.samples, b.samples);
        assert_eq!(a.samples.len(), 300);
        let geometry = setup.geometry();
        let mut sq = [0.0; 3];
        for s in &a.samples {
            let exact = (s.truth * Point3::from(geometry[1])).coords;
            for axis in 0..3 {
                sq[axis] += (s.markers_mm[1][axis] - exact[axis]).powi(2);
            }
        }
        for (axis, (sum, sigma)) in sq.iter().zip(setup.optical_sigma_mm).enumerate() {
            let rms = (sum / 300.0).sqrt();
            assert!((rms / sigma - 1.0).abs() < 0.2, "axis {axis}: {rms}");
        }
        let error = a.calibrated_x.inverse() * pose_of(&setup.tool_from_coil);
        assert!((error.translation.vector.norm() - 0.3).abs() < 1e-9);
    }
}
