//! Ground-truth motion along the thesis' trajectory classes.
//!
//! Each class is a smooth function of time (C1 or better, so velocities are defined) giving
//! the tool's position around a centre and its orientation as a bounded oscillation about
//! a mean orientation. Freehand-like: every class also moves a little in depth.

use std::f64::consts::PI;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use posebus_config::{SceneTool, TrajectoryKind};
use rand::{RngExt, SeedableRng};

/// Step of the central differences that give velocities, s.
const DIFF_STEP_S: f64 = 1e-4;
/// How long the velocity step of [`TrajectoryKind::VelocityStep`] takes to reach its
/// velocity (and to stop), s.
const STEP_RAMP_S: f64 = 0.02;

/// The true state of a tool at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// Pose of the tool in the optical tracker frame.
    pub tracker_from_tool: Isometry3<f64>,
    /// Linear velocity of the tool origin, tracker frame, mm/s.
    pub velocity_mm_s: Vector3<f64>,
    /// Angular velocity, tool frame, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
}

/// One tool's trajectory.
#[derive(Debug, Clone)]
pub struct Trajectory {
    kind: TrajectoryKind,
    omega: f64,
    amplitude_mm: f64,
    center_mm: Vector3<f64>,
    rotation_amplitude_rad: f64,
    /// For `Random`: per axis, (amplitude fraction, angular frequency, phase) of 4 sinusoids.
    random_terms: [[(f64, f64, f64); 4]; 3],
    /// For `Stations`: the seed of the station poses.
    station_seed: u64,
    /// For `Pivot`: the tip in the tool frame, mm.
    tip_mm: Vector3<f64>,
}

impl Trajectory {
    /// The trajectory of a scene tool; `seed` fixes the random class's shape.
    pub fn new(tool: &SceneTool, seed: u64) -> Self {
        let omega = 2.0 * PI / tool.period_s;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut random_terms = [[(0.0, 0.0, 0.0); 4]; 3];
        for axis in &mut random_terms {
            for term in axis.iter_mut() {
                // Frequencies between 0.5x and 3x the base rate; amplitudes sum to about 1.
                *term = (
                    rng.random_range(0.1..0.4),
                    omega * rng.random_range(0.5..3.0),
                    rng.random_range(0.0..2.0 * PI),
                );
            }
        }
        Self {
            kind: tool.trajectory,
            omega,
            amplitude_mm: tool.amplitude_mm,
            center_mm: Vector3::from(tool.center_mm),
            rotation_amplitude_rad: tool.rotation_amplitude_rad,
            random_terms,
            station_seed: rng.random(),
            tip_mm: Vector3::from(tool.tip_mm),
        }
    }

    /// Position of the tool origin at `t_s` for the periodic classes, tracker frame, mm.
    fn position_at(&self, t_s: f64) -> Vector3<f64> {
        let (a, w) = (self.amplitude_mm, self.omega);
        let phase = w * t_s;
        let offset = match self.kind {
            TrajectoryKind::Arcs => {
                let theta = PI / 3.0 * phase.sin();
                Vector3::new(a * theta.sin(), a * (1.0 - theta.cos()) - 0.25 * a, 0.0)
            }
            TrajectoryKind::Circles => Vector3::new(a * phase.cos(), a * phase.sin(), 0.0),
            TrajectoryKind::CurveLines => {
                let s = phase.sin();
                Vector3::new(a * s, 0.4 * a * (PI * s).sin(), 0.0)
            }
            TrajectoryKind::StraightLines => {
                Vector3::new(1.0, 0.5, 0.2).normalize() * (a * phase.sin())
            }
            TrajectoryKind::EightShaped => {
                Vector3::new(a * phase.sin(), 0.5 * a * (2.0 * phase).sin(), 0.0)
            }
            TrajectoryKind::Random => Vector3::from_fn(|axis, _| {
                self.random_terms[axis]
                    .iter()
                    .map(|(amp, freq, ph)| a * amp * (freq * t_s + ph).sin())
                    .sum::<f64>()
            }),
            TrajectoryKind::Rectangles => rectangle(a, (t_s * w / (2.0 * PI)).rem_euclid(1.0)),
            TrajectoryKind::Sinusoids => {
                let x = a * phase.sin();
                Vector3::new(x, 0.3 * a * (3.0 * PI * x / a.max(1e-9)).sin(), 0.0)
            }
            TrajectoryKind::VelocityStep => {
                let period = 2.0 * PI / w;
                Vector3::new(velocity_step(a, period, t_s.rem_euclid(period)), 0.0, 0.0)
            }
            TrajectoryKind::Tremor => {
                // No drift in depth: the tremor alone.
                return self.center_mm
                    + a * Vector3::new(
                        phase.sin(),
                        0.6 * (phase + 1.0).sin(),
                        0.3 * (phase + 2.0).sin(),
                    );
            }
            // Their poses come from `pose_at` directly.
            TrajectoryKind::Stations | TrajectoryKind::Pivot => {
                return self.pose_at(t_s).translation.vector;
            }
        };
        // Every class also drifts a little in depth, as a hand does.
        let depth = Vector3::new(0.0, 0.0, 0.1 * a * (0.5 * phase + 1.0).sin());
        let depth = if matches!(
            self.kind,
            TrajectoryKind::Random | TrajectoryKind::VelocityStep
        ) {
            Vector3::zeros()
        } else {
            depth
        };
        self.center_mm + offset + depth
    }

    /// Orientation of the tool at `t_s` for the periodic classes: a bounded oscillation
    /// about the mean orientation (tool z axis towards the optical tracker).
    fn orientation_at(&self, t_s: f64) -> UnitQuaternion<f64> {
        if self.kind == TrajectoryKind::VelocityStep {
            // A jolt of the position alone.
            return UnitQuaternion::identity();
        }
        let (r, w) = (self.rotation_amplitude_rad, self.omega);
        let rotvec = Vector3::new(
            r * (w * t_s).sin(),
            0.7 * r * (1.3 * w * t_s + 1.0).sin(),
            0.5 * r * (0.7 * w * t_s + 2.0).sin(),
        );
        UnitQuaternion::from_scaled_axis(rotvec)
    }

    /// Pose at `t_s`.
    pub fn pose_at(&self, t_s: f64) -> Isometry3<f64> {
        match self.kind {
            TrajectoryKind::Stations => self.station_pose(t_s),
            TrajectoryKind::Pivot => {
                // A cone swept about the tip, which stays at the centre.
                let (r, w) = (self.rotation_amplitude_rad, self.omega);
                let rotvec = Vector3::new(
                    r * (w * t_s).cos(),
                    r * (w * t_s).sin(),
                    0.3 * r * (2.3 * w * t_s).sin(),
                );
                let orientation = UnitQuaternion::from_scaled_axis(rotvec);
                Isometry3::from_parts(
                    Translation3::from(self.center_mm - orientation * self.tip_mm),
                    orientation,
                )
            }
            _ => Isometry3::from_parts(
                Translation3::from(self.position_at(t_s)),
                self.orientation_at(t_s),
            ),
        }
    }

    /// Calibration stations: still at station `k` for the first 60 % of period `k`, then a
    /// smooth move to station `k + 1`.
    fn station_pose(&self, t_s: f64) -> Isometry3<f64> {
        let period = 2.0 * PI / self.omega;
        let k = (t_s / period).floor().max(0.0) as u64;
        let phase = (t_s / period - k as f64).clamp(0.0, 1.0);
        let (from, to) = (self.station(k), self.station(k + 1));
        let u = ((phase - 0.6) / 0.4).clamp(0.0, 1.0);
        let s = u * u * (3.0 - 2.0 * u);
        let position = from.translation.vector.lerp(&to.translation.vector, s);
        Isometry3::from_parts(
            Translation3::from(position),
            from.rotation.slerp(&to.rotation, s),
        )
    }

    /// Station `k`: a seeded position within the amplitude around the centre and an
    /// orientation up to the rotation amplitude from the mean, about a varied axis.
    fn station(&self, k: u64) -> Isometry3<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(
            self.station_seed ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let a = self.amplitude_mm;
        let offset = Vector3::new(
            rng.random_range(-a..=a),
            rng.random_range(-a..=a),
            0.5 * rng.random_range(-a..=a),
        );
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let angle = rng.random_range(0.5..=1.0) * self.rotation_amplitude_rad;
        let rotation = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
        Isometry3::from_parts(Translation3::from(self.center_mm + offset), rotation)
    }

    /// Pose and velocities at `t_s` (velocities by central differences).
    pub fn motion_at(&self, t_s: f64) -> Motion {
        let h = DIFF_STEP_S;
        let (before, after) = (self.pose_at(t_s - h), self.pose_at(t_s + h));
        let velocity = (after.translation.vector - before.translation.vector) / (2.0 * h);
        let angular = (before.rotation.inverse() * after.rotation).scaled_axis() / (2.0 * h);
        Motion {
            tracker_from_tool: self.pose_at(t_s),
            velocity_mm_s: velocity,
            angular_velocity_rad_s: angular,
        }
    }
}

/// The position along the step's axis `tau` into a period of [`TrajectoryKind::VelocityStep`]:
/// still at 0 for half the period; a quarter period at a constant velocity that carries it
/// to `a`, reached and left in [`STEP_RAMP_S`] (a smoothstep of the velocity, integrated in
/// closed form); a smoothstep back to 0 over the last quarter.
fn velocity_step(a: f64, period: f64, tau: f64) -> f64 {
    let (quarter, d) = (period / 4.0, STEP_RAMP_S.min(period / 16.0));
    // The integral of smoothstep(s / d) from 0 to s.
    let ramp = |s: f64| {
        if s <= 0.0 {
            0.0
        } else if s < d {
            let x = s / d;
            d * (x * x * x - 0.5 * x * x * x * x)
        } else {
            s - 0.5 * d
        }
    };
    let v = a / (quarter - d);
    if tau < 2.0 * quarter {
        0.0
    } else if tau < 3.0 * quarter {
        let u = tau - 2.0 * quarter;
        v * (ramp(u) - ramp(u - (quarter - d)))
    } else {
        let u = ((tau - 3.0 * quarter) / quarter).clamp(0.0, 1.0);
        a * (1.0 - u * u * (3.0 - 2.0 * u))
    }
}

/// A 2a x a rectangle traversed once per unit of `u`, each edge with a smooth start and stop
/// (velocity zero at the corners, as a hand slows there).
fn rectangle(a: f64, u: f64) -> Vector3<f64> {
    let corners = [(-a, -0.5 * a), (a, -0.5 * a), (a, 0.5 * a), (-a, 0.5 * a)];
    let edge = ((u * 4.0) as usize).min(3);
    let local = u * 4.0 - edge as f64;
    let s = local * local * (3.0 - 2.0 * local);
    let (x0, y0) = corners[edge];
    let (x1, y1) = corners[(edge + 1) % 4];
    Vector3::new(x0 + (x1 - x0) * s, y0 + (y1 - y0) * s, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_config::PoseConfig;

    fn tool(kind: TrajectoryKind) -> SceneTool {
        SceneTool {
            tool: "t".into(),
            trajectory: kind,
            period_s: 4.0,
            amplitude_mm: 100.0,
            center_mm: [0.0, 0.0, -1500.0],
            rotation_amplitude_rad: 0.2,
            tool_from_coil: PoseConfig::IDENTITY,
            tool_from_imu: PoseConfig::IDENTITY,
            tip_mm: [0.0, -100.0, 0.0],
        }
    }

    #[test]
    fn every_class_stays_bounded_and_moves() {
        for (kind, name) in TrajectoryKind::ALL {
            let t = Trajectory::new(&tool(kind), 3);
            let mut max_offset: f64 = 0.0;
            let mut travelled = 0.0;
            let mut last = t.position_at(0.0);
            for i in 1..=4000 {
                let p = t.position_at(i as f64 * 0.002);
                max_offset = max_offset.max((p - Vector3::new(0.0, 0.0, -1500.0)).norm());
                travelled += (p - last).norm();
                last = p;
            }
            assert!(
                max_offset < 200.0,
                "{name} stays near its centre ({max_offset} mm)"
            );
            assert!(travelled > 50.0, "{name} moves ({travelled} mm in 8 s)");
        }
    }

    #[test]
    fn velocities_match_the_motion() {
        for (kind, name) in TrajectoryKind::ALL {
            let t = Trajectory::new(&tool(kind), 3);
            let dt = 1e-3;
            for i in 0..50 {
                let ts = 0.37 + i as f64 * 0.081;
                let m = t.motion_at(ts);
                let (now, next) = (t.pose_at(ts), t.pose_at(ts + dt));
                let step = (next.translation.vector - now.translation.vector) / dt;
                assert!(
                    (m.velocity_mm_s - step).norm() < 2.0 + 0.02 * step.norm(),
                    "{name} at {ts}"
                );
                let rot = now.rotation.inverse() * next.rotation;
                assert!(
                    (m.angular_velocity_rad_s - rot.scaled_axis() / dt).norm() < 0.05,
                    "{name} at {ts}"
                );
            }
        }
    }

    #[test]
    fn stations_hold_still_then_move_to_a_different_orientation() {
        let mut t = tool(TrajectoryKind::Stations);
        t.rotation_amplitude_rad = 0.6;
        let traj = Trajectory::new(&t, 5);
        // Period 4 s: still from 0 to 2.4 s, moving from 2.4 s to 4 s.
        let still = traj.motion_at(1.0);
        assert!(still.velocity_mm_s.norm() < 1e-6 && still.angular_velocity_rad_s.norm() < 1e-6);
        assert!(traj.motion_at(3.2).velocity_mm_s.norm() > 1.0);
        let (a, b) = (traj.pose_at(1.0), traj.pose_at(5.0));
        assert!(
            a.rotation.angle_to(&b.rotation) > 0.05,
            "consecutive stations differ"
        );
    }

    #[test]
    fn a_pivoting_tool_keeps_its_tip_at_the_centre() {
        let mut t = tool(TrajectoryKind::Pivot);
        t.rotation_amplitude_rad = 0.4;
        let traj = Trajectory::new(&t, 1);
        for i in 0..50 {
            let pose = traj.pose_at(i as f64 * 0.13);
            let tip = pose * nalgebra::Point3::from(Vector3::from(t.tip_mm));
            assert!((tip.coords - Vector3::from(t.center_mm)).norm() < 1e-9);
        }
    }

    #[test]
    fn a_velocity_step_is_still_then_sudden_then_steady() {
        let t = Trajectory::new(&tool(TrajectoryKind::VelocityStep), 1);
        // Period 4 s: still until 2 s, at speed from 2.02 s to 2.98 s, back by 4 s.
        assert!(t.motion_at(1.0).velocity_mm_s.norm() < 1e-6);
        let steady = 100.0 / (1.0 - STEP_RAMP_S);
        let moving = t.motion_at(2.5).velocity_mm_s;
        assert!(
            (moving.x - steady).abs() < 1e-3 && moving.yz().norm() < 1e-9,
            "{moving}"
        );
        // The step: from still to full speed within the ramp.
        assert!(t.motion_at(2.0).velocity_mm_s.norm() < 1.0);
        assert!((t.motion_at(2.0 + STEP_RAMP_S).velocity_mm_s.x - steady).abs() < 1.0);
        let at = |s: f64| t.pose_at(s).translation.vector.x;
        assert!((at(3.0) - 100.0).abs() < 1e-9 && at(4.0).abs() < 1e-9 && at(1.5).abs() < 1e-9);
    }

    #[test]
    fn rectangles_stop_at_corners() {
        let t = Trajectory::new(&tool(TrajectoryKind::Rectangles), 1);
        let corner = t.motion_at(1.0); // a quarter period: the second corner
        assert!(corner.velocity_mm_s.xy().norm() < 1.0);
    }
}
