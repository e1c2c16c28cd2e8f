//! What an inertial measurement unit on a simulated tool measures.
//!
//! The truth: the IMU rides on its tool at `tool_from_imu`; its angular velocity is the
//! tool's, expressed in the IMU frame, and its specific force is the acceleration of the
//! IMU's origin minus gravity, expressed in the IMU frame (at rest it reads `+g` upwards).
//! The acceleration comes from second central differences of the trajectory, so a lever
//! arm adds its centripetal and tangential terms by itself.
//!
//! The errors ([`ImuErrorModel`]): per axis, `(1 + scale) * truth + bias + noise`, with
//! white noise of the stated density, a bias drawn at turn-on that then walks (its spread
//! over 100 s is the in-run bias instability) and a fixed scale factor error.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use posebus_config::ImuErrorModel;
use posebus_shm_schema::STANDARD_GRAVITY_MM_S2;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use crate::trajectory::Trajectory;

/// Gravity in the optical tracker's frame, mm/s^2: the simulated tracker stands upright
/// with its y axis pointing up.
pub const GRAVITY_TRACKER_MM_S2: Vector3<f64> = Vector3::new(0.0, -STANDARD_GRAVITY_MM_S2, 0.0);

/// Step of the central differences that give the IMU's acceleration, s.
const ACCEL_STEP_S: f64 = 1e-3;

/// The time the bias instability is quoted over (the walk's spread after it), s.
const BIAS_INSTABILITY_TIME_S: f64 = 100.0;

/// What an IMU measures at one instant, in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Angular velocity, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
    /// Specific force (acceleration minus gravity), mm/s^2.
    pub specific_force_mm_s2: Vector3<f64>,
    /// The orientation increment since the previous reading (the device's delta-q).
    pub delta_q: UnitQuaternion<f64>,
    /// The velocity increment since the previous reading (the device's delta-v), mm/s.
    pub delta_v_mm_s: Vector3<f64>,
    /// The IMU's orientation in the tracker frame (true: the device's own estimate would be
    /// in its local earth frame).
    pub tracker_from_imu: UnitQuaternion<f64>,
}

/// The true motion of an IMU mounted on a tool.
pub fn true_reading(
    trajectory: &Trajectory,
    tool_from_imu: &Isometry3<f64>,
    t_s: f64,
    interval_s: f64,
) -> ImuReading {
    let imu_pose = |t: f64| trajectory.pose_at(t) * tool_from_imu;
    let h = ACCEL_STEP_S;
    let (before, now, after) = (imu_pose(t_s - h), imu_pose(t_s), imu_pose(t_s + h));
    let acceleration = (after.translation.vector - 2.0 * now.translation.vector
        + before.translation.vector)
        / (h * h);
    let tool_rate = trajectory.motion_at(t_s).angular_velocity_rad_s;
    let rate = tool_from_imu.rotation.inverse() * tool_rate;
    let force = now.rotation.inverse() * (acceleration - GRAVITY_TRACKER_MM_S2);
    let previous = imu_pose(t_s - interval_s);
    ImuReading {
        angular_velocity_rad_s: rate,
        specific_force_mm_s2: force,
        delta_q: previous.rotation.inverse() * now.rotation,
        delta_v_mm_s: force * interval_s,
        tracker_from_imu: now.rotation,
    }
}

/// The errors of one IMU, with their state (the walking biases).
#[derive(Debug)]
pub struct ImuErrors {
    model: ImuErrorModel,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    gyro_scale: Vector3<f64>,
    accel_scale: Vector3<f64>,
    rng: StdRng,
}

impl ImuErrors {
    /// A unit just turned on: its turn-on biases and scale factors drawn from `seed`.
    pub fn new(model: ImuErrorModel, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut draw = |sigma: f64| Vector3::from_fn(|_, _| sigma * normal(&mut rng));
        let gyro_bias = draw(model.gyro_turn_on_bias_rad_s);
        let accel_bias = draw(model.accel_turn_on_bias_mm_s2);
        let gyro_scale = draw(model.scale_factor);
        let accel_scale = draw(model.scale_factor);
        Self {
            model,
            gyro_bias,
            accel_bias,
            gyro_scale,
            accel_scale,
            rng,
        }
    }

    /// The gyroscope's bias now, rad/s.
    pub fn gyro_bias(&self) -> Vector3<f64> {
        self.gyro_bias
    }

    /// The accelerometer's bias now, mm/s^2.
    pub fn accel_bias(&self) -> Vector3<f64> {
        self.accel_bias
    }

    /// Turns the truth of one sample `interval_s` after the previous into what the unit
    /// reads, and walks the biases by the interval.
    pub fn measure(&mut self, truth: &ImuReading, interval_s: f64) -> ImuReading {
        let m = self.model;
        let walk = (interval_s / BIAS_INSTABILITY_TIME_S).sqrt();
        let sample_rate = 1.0 / interval_s;
        let gyro_noise = m.gyro_noise_rad_s_rt_hz * sample_rate.sqrt();
        let accel_noise = m.accel_noise_mm_s2_rt_hz * sample_rate.sqrt();
        for k in 0..3 {
            self.gyro_bias[k] += m.gyro_bias_instability_rad_s * walk * normal(&mut self.rng);
            self.accel_bias[k] += m.accel_bias_instability_mm_s2 * walk * normal(&mut self.rng);
        }
        let mut noise = |sigma: f64| Vector3::from_fn(|_, _| sigma * normal(&mut self.rng));
        let rate_error = self.gyro_scale.component_mul(&truth.angular_velocity_rad_s)
            + self.gyro_bias
            + noise(gyro_noise);
        let force_error = self.accel_scale.component_mul(&truth.specific_force_mm_s2)
            + self.accel_bias
            + noise(accel_noise);
        ImuReading {
            angular_velocity_rad_s: truth.angular_velocity_rad_s + rate_error,
            specific_force_mm_s2: truth.specific_force_mm_s2 + force_error,
            // The increments carry the errors integrated over the interval.
            delta_q: truth.delta_q * UnitQuaternion::from_scaled_axis(rate_error * interval_s),
            delta_v_mm_s: truth.delta_v_mm_s + force_error * interval_s,
            tracker_from_imu: truth.tracker_from_imu,
        }
    }
}

fn normal(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use posebus_config::{PoseConfig, SceneTool, TrajectoryKind};

    fn trajectory(kind: TrajectoryKind, amplitude_mm: f64, rotation_rad: f64) -> Trajectory {
        Trajectory::new(
            &SceneTool {
                tool: "t".into(),
                trajectory: kind,
                period_s: 4.0,
                amplitude_mm,
                center_mm: [0.0, 0.0, -1500.0],
                rotation_amplitude_rad: rotation_rad,
                tool_from_coil: PoseConfig::IDENTITY,
                tool_from_imu: PoseConfig::IDENTITY,
                tip_mm: [0.0; 3],
            },
            1,
        )
    }

    #[test]
    fn a_still_imu_reads_gravity_upwards_and_no_rotation() {
        let still = trajectory(TrajectoryKind::Circles, 0.0, 0.0);
        let mount = Isometry3::from_parts(
            Translation3::new(10.0, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        let r = true_reading(&still, &mount, 1.0, 0.0025);
        assert!(r.angular_velocity_rad_s.norm() < 1e-9);
        // The IMU's x axis is the tracker's y (up): gravity reads +g along x.
        let expected = Vector3::new(STANDARD_GRAVITY_MM_S2, 0.0, 0.0);
        assert!((r.specific_force_mm_s2 - expected).norm() < 1e-3, "{r:?}");
    }

    #[test]
    fn integrating_the_readings_follows_the_trajectory() {
        // Strapdown integration of perfect readings at 1 kHz reproduces the IMU's pose.
        let t = trajectory(TrajectoryKind::EightShaped, 100.0, 0.3);
        let mount = Isometry3::from_parts(
            Translation3::new(0.0, 30.0, -15.0),
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
        );
        let dt = 1e-3;
        let start = t.pose_at(0.5) * mount;
        let h = ACCEL_STEP_S;
        let velocity = ((t.pose_at(0.5 + h) * mount).translation.vector
            - (t.pose_at(0.5 - h) * mount).translation.vector)
            / (2.0 * h);
        let (mut q, mut p, mut v) = (start.rotation, start.translation.vector, velocity);
        for k in 1..=1000 {
            let r = true_reading(&t, &mount, 0.5 + k as f64 * dt, dt);
            let previous_q = q;
            q *= r.delta_q;
            // Trapezoid on the specific force, with gravity added back.
            let a_before = previous_q * (r.specific_force_mm_s2) + GRAVITY_TRACKER_MM_S2;
            let a = q * r.specific_force_mm_s2 + GRAVITY_TRACKER_MM_S2;
            p += v * dt + 0.5 * a_before * dt * dt;
            v += 0.5 * (a_before + a) * dt;
        }
        let end = t.pose_at(1.5) * mount;
        assert!(
            q.angle_to(&end.rotation) < 1e-6,
            "{}",
            q.angle_to(&end.rotation)
        );
        assert!(
            (p - end.translation.vector).norm() < 1.0,
            "{} mm after 1 s",
            (p - end.translation.vector).norm()
        );
    }

    #[test]
    fn the_noise_and_bias_walk_have_the_stated_spread() {
        let model = ImuErrorModel::MTI_300;
        let still = true_reading(
            &trajectory(TrajectoryKind::Circles, 0.0, 0.0),
            &Isometry3::identity(),
            0.0,
            1e-3,
        );
        let mut errors = ImuErrors::new(model, 7);
        let start_bias = errors.gyro_bias();
        let n = 20_000;
        let mut sum_sq = 0.0;
        for _ in 0..n {
            let r = errors.measure(&still, 1e-3);
            let e = r.angular_velocity_rad_s - errors.gyro_bias();
            sum_sq += e.norm_squared() / 3.0;
        }
        let sigma = (sum_sq / f64::from(n)).sqrt();
        let expected = model.gyro_noise_rad_s_rt_hz * 1000f64.sqrt();
        assert!(
            (sigma / expected - 1.0).abs() < 0.05,
            "{sigma} vs {expected}"
        );
        // 20 s of walk: well below the turn-on bias, well above nothing.
        let walked = (errors.gyro_bias() - start_bias).norm();
        assert!(walked > 0.0 && walked < 5.0 * model.gyro_bias_instability_rad_s);
        let perfect = ImuErrors::new(ImuErrorModel::NONE, 7).measure(&still, 1e-3);
        assert_eq!(perfect, still);
    }
}
