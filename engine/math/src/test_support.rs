//! Shared helpers of the math tests: a tool geometry, synthetic motion and noisy markers.

use nalgebra::{Isometry3, Point3, SMatrix, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use crate::MAX_MARKERS;
use crate::estimator::{MeasurementStamp, OpticalObservation};
use crate::state::ToolState;
use crate::ukf::ProcessNoise;

/// A four-marker pointer, tool frame, mm.
pub fn pointer() -> [Vector3<f64>; 4] {
    [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(0.0, 50.0, 0.0),
        Vector3::new(25.0, 100.0, 0.0),
        Vector3::new(-25.0, 135.0, 10.0),
    ]
}

/// A seeded Gaussian source.
pub struct Noise(StdRng);

impl Noise {
    pub fn new(seed: u64) -> Self {
        Self(StdRng::seed_from_u64(seed))
    }

    pub fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.0)
    }

    pub fn vector(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.normal(), self.normal(), self.normal()) * sigma
    }
}

/// The markers of `geometry` at `pose`, with isotropic noise `sigma`, those in `visible`.
pub fn observe(
    geometry: &[Vector3<f64>],
    pose: &Isometry3<f64>,
    t_ns: u64,
    visible: u32,
    sigma: f64,
    noise: &mut Noise,
) -> OpticalObservation {
    let mut markers = [Vector3::zeros(); MAX_MARKERS];
    for (slot, m) in markers.iter_mut().zip(geometry) {
        *slot = (pose * Point3::from(*m)).coords + noise.vector(sigma);
    }
    OpticalObservation {
        stamp: MeasurementStamp::at(t_ns),
        markers_mm: markers,
        visible,
        device_pose: None,
    }
}

/// A smooth freehand-like motion: a figure eight with a wobbling orientation.
pub fn smooth_pose(t_s: f64) -> Isometry3<f64> {
    let w = 2.0 * std::f64::consts::PI / 6.0;
    let p = Vector3::new(
        80.0 * (w * t_s).sin(),
        40.0 * (2.0 * w * t_s).sin(),
        -1500.0 + 20.0 * (0.5 * w * t_s).sin(),
    );
    let r = Vector3::new(
        0.2 * (w * t_s).sin(),
        0.15 * (1.3 * w * t_s + 1.0).sin(),
        0.1 * (0.7 * w * t_s).sin(),
    );
    Isometry3::from_parts(Translation3::from(p), UnitQuaternion::from_scaled_axis(r))
}

/// One step of the exact discretization of the white-acceleration model: the true state
/// moves as the filter's process model says, with noise drawn from its own `Q`.
pub fn model_step(x: &ToolState, dt: f64, process: &ProcessNoise, noise: &mut Noise) -> ToolState {
    let mut next = x.predict(dt);
    for (density, position_like) in [
        (process.accel_mm_s2, true),
        (process.angular_accel_rad_s2, false),
    ] {
        let q = SMatrix::<f64, 2, 2>::new(dt.powi(3) / 3.0, dt.powi(2) / 2.0, dt.powi(2) / 2.0, dt)
            * density.powi(2);
        let l = q.cholesky().expect("Q block is positive definite").l();
        for axis in 0..3 {
            let draw = l * nalgebra::Vector2::new(noise.normal(), noise.normal());
            if position_like {
                next.position_mm[axis] += draw[0];
                next.velocity_mm_s[axis] += draw[1];
            } else {
                let mut small = Vector3::zeros();
                small[axis] = draw[0];
                next.orientation *= UnitQuaternion::from_scaled_axis(small);
                next.angular_velocity_rad_s[axis] += draw[1];
            }
        }
    }
    next
}
