//! The simulated scene: the deployment's tools moving along the thesis' trajectory classes
//! ([`trajectory`]), seen by models of the simulated devices: an optical tracker (marker
//! geometry, per-axis noise, occlusion schedules hiding 1..all markers) and an EM tracker
//! (the coil on the same tool, noise, an optional static distortion field).
//!
//! The scene knows nothing of channels, processes or wire protocols: a device model turns
//! the truth at an instant into what that device would measure (an IMU on a tool: [`imu`]), and [`frames`] puts a
//! measurement into the schema's sample slots as a driver would. The simulator process
//! (`posebus-sim`) publishes them or speaks a device's wire protocol with them; the
//! evaluation, the benchmarks and the tests use the scene without any of that.
#![deny(missing_docs)]

pub mod frames;
pub mod imu;
pub mod trajectory;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use posebus_config::{
    CameraMove, Deployment, DeviceKind, Distortion, Driver, Occlusion, PoseConfig, SimDevice,
};
use posebus_math::MAX_MARKERS;
use posebus_math::geometry::{fit_rigid, isometry_from_parts};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use crate::imu::{ImuErrors, ImuReading};
use crate::trajectory::{Motion, Trajectory};

/// One simulated tool.
#[derive(Debug, Clone)]
pub struct SimTool {
    /// Its name.
    pub name: String,
    /// Marker geometry, tool frame, mm.
    pub markers_mm: Vec<Vector3<f64>>,
    /// Its motion (`None`: the scene does not move it, it is never seen).
    pub trajectory: Option<Trajectory>,
    /// Pose of its EM coil in the tool frame (X).
    pub tool_from_coil: Isometry3<f64>,
    /// Its optical device (`None`: an EM-only tool).
    pub optical_device: Option<String>,
    /// Its EM device and sensor name.
    pub em: Option<(String, String)>,
    /// Its EM sensor is a 5-DoF coil: the EM tracker measures its position and axis and
    /// reports no roll (see [`without_roll`]).
    pub five_dof: bool,
    /// Its IMU device, if one is mounted on it.
    pub imu_device: Option<String>,
    /// Where the IMU sits on the tool: the pose of its sensor frame in the tool frame.
    pub tool_from_imu: Isometry3<f64>,
}

/// What an optical tracker measures of one tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolMarkers {
    /// Index of the tool in [`Scene::tools`].
    pub tool: usize,
    /// Number of markers of the tool.
    pub marker_count: usize,
    /// Measured marker positions, tracker frame, mm (slot `i` valid if bit `i` of `visible`).
    pub markers_mm: [Vector3<f64>; MAX_MARKERS],
    /// Bit `i`: marker `i` seen.
    pub visible: u32,
    /// The device's own fit of the visible markers and its RMS residual, when at least three
    /// are visible.
    pub device_pose: Option<(Isometry3<f64>, f64)>,
}

/// What an EM tracker measures of one coil.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoilPose {
    /// Index of the tool in [`Scene::tools`].
    pub tool: usize,
    /// Pose of the coil in the EM tracker frame.
    pub tracker_from_sensor: Isometry3<f64>,
    /// The device's quality value (RMS error, mm).
    pub error_rms_mm: f64,
    /// A 5-DoF sensor: the rotation carries no roll ([`without_roll`]).
    pub five_dof: bool,
}

/// A simulated device: its model and its random stream.
#[derive(Debug)]
pub struct SimDeviceModel {
    /// Name in the deployment.
    pub name: String,
    /// What it measures.
    pub kind: DeviceKind,
    /// Nominal frame rate, Hz.
    pub rate_hz: f64,
    /// Delay between a measurement and its arrival, ns.
    pub latency_ns: u64,
    /// Whether the simulator publishes its frames directly (`driver = "sim"`), rather than
    /// emulating the device for its real driver.
    pub direct: bool,
    /// The noise and clock model.
    pub model: SimDevice,
    rng: StdRng,
    /// An IMU's errors and their state.
    imu: Option<ImuErrors>,
}

impl SimDeviceModel {
    /// Host time between two frames, ns: the nominal period, shortened when the device's
    /// clock runs fast (`clock_drift_ppm > 0`).
    pub fn frame_period_ns(&self) -> f64 {
        1e9 / self.rate_hz / (1.0 + self.model.clock_drift_ppm * 1e-6)
    }

    /// Independent zero-mean Gaussian noise with standard deviation `sigma[i]` on axis `i`.
    fn noise(&mut self, sigma: [f64; 3]) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            let unit: f64 = StandardNormal.sample(&mut self.rng);
            sigma[i] * unit
        })
    }
}

/// The whole simulated scene of a deployment.
#[derive(Debug)]
pub struct Scene {
    /// The tools, in deployment order.
    pub tools: Vec<SimTool>,
    /// The simulated devices.
    pub devices: Vec<SimDeviceModel>,
    occlusions: Vec<Occlusion>,
    camera_moves: Vec<CameraMove>,
    generator_moves: Vec<CameraMove>,
    /// The tool on the EM field generator (an EM device's `generator_tool`): it moves with it.
    generator_tool: Option<usize>,
    optical_from_em: Isometry3<f64>,
    distortion: Option<Distortion>,
    /// Rate of the ground-truth channel, Hz.
    pub truth_rate_hz: f64,
}

/// Why a deployment cannot be simulated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NoScene;

impl std::fmt::Display for NoScene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "the deployment has no [scene] section")
    }
}

impl std::error::Error for NoScene {}

fn pose(p: &PoseConfig) -> Isometry3<f64> {
    isometry_from_parts(&p.position_mm, &p.orientation_wxyz)
}

impl Scene {
    /// The scene of a deployment: every tool, and every device whose driver is the simulator.
    ///
    /// # Errors
    /// [`NoScene`] when the deployment has no scene.
    pub fn new(deployment: &Deployment) -> Result<Self, NoScene> {
        let scene = deployment.scene.as_ref().ok_or(NoScene)?;
        let tools = deployment
            .tools
            .iter()
            .enumerate()
            .map(|(i, tool)| {
                let scene_tool = scene.tools.iter().find(|s| s.tool == tool.name);
                SimTool {
                    name: tool.name.clone(),
                    markers_mm: tool.markers_mm.iter().map(|m| Vector3::from(*m)).collect(),
                    trajectory: scene_tool
                        .map(|s| Trajectory::new(s, scene.seed.wrapping_add(1000 + i as u64))),
                    tool_from_coil: scene_tool
                        .map(|s| pose(&s.tool_from_coil))
                        .unwrap_or_else(Isometry3::identity),
                    optical_device: tool.optical_device.clone(),
                    em: tool
                        .em
                        .as_ref()
                        .map(|e| (e.device.clone(), e.sensor.clone())),
                    five_dof: tool.em.as_ref().is_some_and(|e| e.five_dof),
                    imu_device: tool.imu_device.clone(),
                    tool_from_imu: scene_tool
                        .map(|s| pose(&s.tool_from_imu))
                        .unwrap_or_else(Isometry3::identity),
                }
            })
            .collect();
        // Every device the simulator plays: published directly or emulated on its wire.
        let devices = deployment
            .devices
            .iter()
            .enumerate()
            .filter_map(|(i, d)| {
                let model = d.sim.as_ref()?;
                Some(SimDeviceModel {
                    name: d.name.clone(),
                    kind: d.kind,
                    rate_hz: d.rate_hz,
                    latency_ns: d.latency_ns,
                    direct: matches!(d.driver, Driver::Sim),
                    model: model.clone(),
                    rng: StdRng::seed_from_u64(scene.seed.wrapping_mul(31).wrapping_add(i as u64)),
                    imu: model.imu_errors.map(|errors| {
                        ImuErrors::new(errors, scene.seed.wrapping_mul(37).wrapping_add(i as u64))
                    }),
                })
            })
            .collect();
        Ok(Self {
            tools,
            devices,
            occlusions: scene.occlusions.clone(),
            camera_moves: scene.camera_moves.clone(),
            generator_moves: scene.generator_moves.clone(),
            generator_tool: deployment
                .devices
                .iter()
                .find_map(|d| d.generator_tool.as_ref())
                .and_then(|g| deployment.tools.iter().position(|t| &t.name == g)),
            optical_from_em: pose(&scene.optical_from_em),
            distortion: scene.distortion,
            truth_rate_hz: scene.truth_rate_hz,
        })
    }

    /// The true motion of tool `tool` at scene time `t_s` in the optical tracker's frame,
    /// if the scene moves it (the tracker's own moves included).
    pub fn truth(&self, tool: usize, t_s: f64) -> Option<Motion> {
        let room = self.room_truth(tool, t_s)?;
        if self.camera_moves.is_empty() {
            return Some(room);
        }
        // tracker_from_tool = room_from_tracker^-1 room_from_tool; while the tracker glides,
        // its own motion (by central differences) adds to the velocities.
        let h = 1e-4;
        let camera = self.room_from_tracker(t_s);
        let (before, after) = (
            self.room_from_tracker(t_s - h),
            self.room_from_tracker(t_s + h),
        );
        let tracker_from_tool = camera.inverse() * room.tracker_from_tool;
        let origin = Point3::from(room.tracker_from_tool.translation.vector);
        let camera_drift =
            ((after.inverse() * origin).coords - (before.inverse() * origin).coords) / (2.0 * h);
        let camera_rate_room =
            (after.rotation * before.rotation.inverse()).scaled_axis() / (2.0 * h);
        Some(Motion {
            tracker_from_tool,
            velocity_mm_s: camera.rotation.inverse() * room.velocity_mm_s + camera_drift,
            angular_velocity_rad_s: room.angular_velocity_rad_s
                - room.tracker_from_tool.rotation.inverse() * camera_rate_room,
        })
    }

    /// The motion of tool `tool` in the room (the optical tracker's frame before any move).
    /// The field generator's own tool moves with the generator.
    fn room_truth(&self, tool: usize, t_s: f64) -> Option<Motion> {
        let trajectory = self.tools[tool].trajectory.as_ref()?;
        if self.generator_tool != Some(tool) || self.generator_moves.is_empty() {
            return Some(trajectory.motion_at(t_s));
        }
        // Carried from the generator's first place to where it is now.
        let pose =
            |t: f64| self.room_from_em(t) * self.optical_from_em.inverse() * trajectory.pose_at(t);
        let h = 1e-4;
        let (before, after) = (pose(t_s - h), pose(t_s + h));
        Some(Motion {
            tracker_from_tool: pose(t_s),
            velocity_mm_s: (after.translation.vector - before.translation.vector) / (2.0 * h),
            angular_velocity_rad_s: (before.rotation.inverse() * after.rotation).scaled_axis()
                / (2.0 * h),
        })
    }

    /// Where the optical tracker is at `t_s`, in the room (its frame before any move).
    pub fn room_from_tracker(&self, t_s: f64) -> Isometry3<f64> {
        glide(&self.camera_moves, t_s)
    }

    /// Where the EM field generator is at `t_s`, in the room.
    pub fn room_from_em(&self, t_s: f64) -> Isometry3<f64> {
        self.optical_from_em * glide(&self.generator_moves, t_s)
    }

    /// The tool IMU device `device` rides on, if the scene moves one.
    pub fn imu_tool(&self, device: usize) -> Option<usize> {
        let name = &self.devices[device].name;
        self.tools
            .iter()
            .position(|t| t.imu_device.as_ref() == Some(name) && t.trajectory.is_some())
    }

    /// What IMU device `device` reads at `t_s`, `interval_s` after its previous sample
    /// (`None` when it rides on no moving tool, or the device is not an IMU).
    pub fn measure_imu(&mut self, device: usize, t_s: f64, interval_s: f64) -> Option<ImuReading> {
        let tool = &self.tools[self.imu_tool(device)?];
        let truth = imu::true_reading(
            tool.trajectory.as_ref()?,
            &tool.tool_from_imu,
            t_s,
            interval_s,
        );
        Some(
            self.devices[device]
                .imu
                .as_mut()?
                .measure(&truth, interval_s),
        )
    }

    /// The biases of IMU device `device` now: gyroscope (rad/s) and accelerometer (mm/s^2).
    pub fn imu_biases(&self, device: usize) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let errors = self.devices[device].imu.as_ref()?;
        Some((errors.gyro_bias(), errors.accel_bias()))
    }

    /// Markers of tool `tool` hidden by the occlusion schedule at `t_s`.
    pub fn hidden_markers(&self, tool: usize, t_s: f64) -> u32 {
        self.occlusions
            .iter()
            .filter(|o| o.tool_index == tool && o.active_at(t_s))
            .fold(0, |mask, o| mask | o.hidden_mask)
    }

    /// The true pose of tool `tool`'s coil in the EM tracker frame at `t_s`.
    pub fn true_coil_pose(&self, tool: usize, t_s: f64) -> Option<Isometry3<f64>> {
        // The field generator stands in the room (the camera's moves do not move it; its own
        // moves do).
        let truth = self.room_truth(tool, t_s)?;
        Some(
            self.room_from_em(t_s).inverse()
                * truth.tracker_from_tool
                * self.tools[tool].tool_from_coil,
        )
    }

    /// What optical device `device` measures of every tool it sees at `t_s`. Calls `emit`
    /// once per tool (allocation-free for the caller).
    pub fn measure_optical(&mut self, device: usize, t_s: f64, mut emit: impl FnMut(ToolMarkers)) {
        for tool in 0..self.tools.len() {
            if self.tools[tool].optical_device.as_deref() != Some(&self.devices[device].name) {
                continue;
            }
            let count = self.tools[tool].markers_mm.len();
            let mut markers = [Vector3::zeros(); MAX_MARKERS];
            let mut visible = 0;
            if let Some(truth) = self.truth(tool, t_s) {
                visible = ((1u32 << count) - 1) & !self.hidden_markers(tool, t_s);
                let sigma = self.devices[device].model.noise_mm;
                for (i, slot) in markers.iter_mut().enumerate().take(count) {
                    let exact =
                        truth.tracker_from_tool * Point3::from(self.tools[tool].markers_mm[i]);
                    *slot = exact.coords + self.devices[device].noise(sigma);
                }
            }
            let device_pose = fit_rigid(&self.tools[tool].markers_mm, &markers[..count], visible)
                .ok()
                .map(|fit| (fit.tracker_from_tool, fit.rms_mm));
            emit(ToolMarkers {
                tool,
                marker_count: count,
                markers_mm: markers,
                visible,
                device_pose,
            });
        }
    }

    /// What EM device `device` measures of every coil it tracks at `t_s`.
    pub fn measure_em(&mut self, device: usize, t_s: f64, mut emit: impl FnMut(CoilPose)) {
        for tool in 0..self.tools.len() {
            let tracked = self.tools[tool]
                .em
                .as_ref()
                .is_some_and(|(d, _)| *d == self.devices[device].name);
            if !tracked {
                continue;
            }
            let Some(exact) = self.true_coil_pose(tool, t_s) else {
                continue;
            };
            let (distorted, extra_error) = self.distort(&exact);
            let dev = &mut self.devices[device];
            let sigma = dev.model.noise_mm;
            let position_noise = dev.noise(sigma);
            let rotation_noise = dev.noise([dev.model.noise_rad; 3]);
            let mut measured = Isometry3::from_parts(
                Translation3::from(distorted.translation.vector + position_noise),
                distorted.rotation * UnitQuaternion::from_scaled_axis(rotation_noise),
            );
            if self.tools[tool].five_dof {
                measured.rotation = without_roll(&measured.rotation);
            }
            let nominal = (sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]).sqrt();
            emit(CoilPose {
                tool,
                tracker_from_sensor: measured,
                error_rms_mm: nominal + extra_error,
                five_dof: self.tools[tool].five_dof,
            });
        }
    }

    /// Applies the scene's static distortion field (if any) to a true EM pose.
    fn distort(&self, exact: &Isometry3<f64>) -> (Isometry3<f64>, f64) {
        match &self.distortion {
            Some(d) => distort(d, exact),
            None => (*exact, 0.0),
        }
    }
}

/// Where `moves` have carried a frame by `t_s`, in its frame before the first: each glides
/// linearly (position and rotation vector) over its duration, after the ones before it.
fn glide(moves: &[CameraMove], t_s: f64) -> Isometry3<f64> {
    let mut pose = Isometry3::identity();
    for m in moves {
        if t_s <= m.start_s {
            break;
        }
        let done = if m.duration_s > 0.0 {
            ((t_s - m.start_s) / m.duration_s).min(1.0)
        } else {
            1.0
        };
        pose *= Isometry3::new(
            Vector3::from(m.position_mm) * done,
            Vector3::from(m.rotation_rad) * done,
        );
    }
    pose
}

/// What a 5-DoF sensor reports of its orientation: only its z axis (the coil's axis) is
/// measured, so the rotation reported is the smallest one that carries the tracker's z axis
/// onto the sensor's, with no roll about it. (Our reading of the Aurora's convention; the
/// fusion ignores the roll a 5-DoF sensor reports, whatever it is.)
pub fn without_roll(rotation: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let axis = rotation * Vector3::z();
    UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
        // Pointing straight down -z: any half turn about an axis in the xy plane.
        UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI)
    })
}

/// Applies a static distortion field to a true EM pose (EM frame); also returns how much the
/// device's own error indicator rises there (a fraction of the offset).
pub fn distort(d: &Distortion, exact: &Isometry3<f64>) -> (Isometry3<f64>, f64) {
    let p = exact.translation.vector;
    let offset = Vector3::from(d.offset_mm);
    let weight = (-(p - Vector3::from(d.center_mm)).norm_squared()
        / (2.0 * d.radius_mm * d.radius_mm))
        .exp();
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::z() * (d.rotation_rad * weight));
    let distorted = Isometry3::from_parts(
        Translation3::from(p + offset * weight),
        rotation * exact.rotation,
    );
    (distorted, 0.3 * weight * offset.norm())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deployment() -> Deployment {
        Deployment::embedded_default()
    }

    /// While the camera glides, the truth's velocities are the derivatives of its poses in
    /// the moving tracker frame, and the EM coil (the generator stands in the room) and the
    /// IMU do not see the move.
    #[test]
    fn a_camera_move_moves_the_optical_truth_and_its_velocities_follow() {
        let mut deployment = deployment();
        let still = Scene::new(&deployment).unwrap();
        deployment.scene.as_mut().unwrap().camera_moves = vec![CameraMove {
            start_s: 1.0,
            duration_s: 0.5,
            position_mm: [40.0, -20.0, 10.0],
            rotation_rad: [0.0, 0.05, 0.02],
        }];
        let moved = Scene::new(&deployment).unwrap();
        let t = 1.25;
        let (a, b) = (moved.truth(0, t).unwrap(), still.truth(0, t).unwrap());
        let expected = moved.room_from_tracker(t).inverse() * b.tracker_from_tool;
        assert!((a.tracker_from_tool.to_homogeneous() - expected.to_homogeneous()).norm() < 1e-9);
        let h = 1e-3;
        let (before, after) = (
            moved.truth(0, t - h).unwrap().tracker_from_tool,
            moved.truth(0, t + h).unwrap().tracker_from_tool,
        );
        let velocity = (after.translation.vector - before.translation.vector) / (2.0 * h);
        assert!((velocity - a.velocity_mm_s).norm() < 0.01 * velocity.norm().max(1.0));
        let rate = (before.rotation.inverse() * after.rotation).scaled_axis() / (2.0 * h);
        assert!(
            (rate - a.angular_velocity_rad_s).norm() < 1e-3,
            "{rate} {}",
            a.angular_velocity_rad_s
        );
        // After the move: shifted for good; the coil's pose in the EM frame is not.
        let after_move = moved.room_from_tracker(3.0);
        assert!((after_move.translation.vector - Vector3::new(40.0, -20.0, 10.0)).norm() < 1e-9);
        assert_eq!(moved.true_coil_pose(0, 3.0), still.true_coil_pose(0, 3.0));
    }

    /// A generator move carries the EM frame, and the generator's own tool with it; the
    /// optical tracker does not see the other tools move.
    #[test]
    fn a_generator_move_carries_the_em_frame_and_the_generator_s_tool() {
        let mut deployment = deployment();
        let still = Scene::new(&deployment).unwrap();
        let shift = CameraMove {
            start_s: 1.0,
            duration_s: 0.5,
            position_mm: [30.0, -20.0, 10.0],
            rotation_rad: [0.035, 0.0, 0.026],
        };
        deployment.scene.as_mut().unwrap().generator_moves = vec![shift];
        let moved = Scene::new(&deployment).unwrap();
        let t = 3.0;
        // The pointer stays where it is in the room; its coil's EM pose is seen from the
        // moved generator.
        assert_eq!(moved.truth(0, t), still.truth(0, t));
        let carried = Isometry3::new(
            Vector3::from(shift.position_mm),
            Vector3::from(shift.rotation_rad),
        );
        let expected = carried.inverse() * still.true_coil_pose(0, t).unwrap();
        let found = moved.true_coil_pose(0, t).unwrap();
        assert!((found.to_homogeneous() - expected.to_homogeneous()).norm() < 1e-9);
        // Made the generator's tool, it rides on the generator: its EM-frame pose is as if
        // nothing had moved.
        for d in &mut deployment.devices {
            if d.kind == DeviceKind::Em {
                d.generator_tool = Some("pointer".into());
            }
        }
        let riding = Scene::new(&deployment).unwrap();
        let in_em =
            |s: &Scene| s.room_from_em(t).inverse() * s.room_truth(0, t).unwrap().tracker_from_tool;
        assert!((in_em(&riding).to_homogeneous() - in_em(&still).to_homogeneous()).norm() < 1e-9);
    }

    #[test]
    fn optical_markers_follow_the_truth_within_the_noise() {
        let mut scene = Scene::new(&deployment()).unwrap();
        let optical = scene
            .devices
            .iter()
            .position(|d| d.kind == DeviceKind::Optical)
            .unwrap();
        let mut seen = Vec::new();
        scene.measure_optical(optical, 1.0, |m| seen.push(m));
        assert_eq!(seen.len(), 2, "the pointer and the patient reference");
        let m = seen[0];
        assert_eq!(m.visible, 0b1111, "nothing hidden at t = 1 s");
        let truth = scene.truth(0, 1.0).unwrap().tracker_from_tool;
        for i in 0..4 {
            let exact = truth * Point3::from(scene.tools[0].markers_mm[i]);
            assert!(
                (m.markers_mm[i] - exact.coords).norm() < 2.5,
                "within 5 sigma"
            );
        }
        let (fit, rms) = m.device_pose.unwrap();
        assert!((fit.translation.vector - truth.translation.vector).norm() < 2.0 && rms < 2.0);
    }

    #[test]
    fn occlusions_hide_the_scheduled_markers() {
        let mut scene = Scene::new(&deployment()).unwrap();
        let optical = scene
            .devices
            .iter()
            .position(|d| d.kind == DeviceKind::Optical)
            .unwrap();
        // The pointer's frame (the patient reference is never hidden).
        let mut at = |t: f64| {
            let mut out = Vec::new();
            scene.measure_optical(optical, t, |m| out.push(m));
            assert_eq!(out[1].visible, 0b1111);
            out[0]
        };
        assert_eq!(at(4.5).visible, 0b0111, "marker 3 hidden from 4 s to 5 s");
        let all_hidden = at(7.1);
        assert_eq!(all_hidden.visible, 0);
        assert!(all_hidden.device_pose.is_none());
        assert_eq!(at(14.5).visible, 0b0111, "the schedule repeats every 10 s");
    }

    #[test]
    fn em_sees_the_coil_through_the_calibration_chain() {
        let mut scene = Scene::new(&deployment()).unwrap();
        let em = scene
            .devices
            .iter()
            .position(|d| d.kind == DeviceKind::Em)
            .unwrap();
        let mut seen = Vec::new();
        scene.measure_em(em, 2.0, |c| seen.push(c));
        let coil = seen[0];
        let exact = scene.true_coil_pose(0, 2.0).unwrap();
        assert!(
            (coil.tracker_from_sensor.translation.vector - exact.translation.vector).norm() < 3.0
        );
        // The chain: optical_from_em * coil * coil_from_tool = the tool pose.
        let tool = scene.optical_from_em * exact * scene.tools[0].tool_from_coil.inverse();
        let truth = scene.truth(0, 2.0).unwrap().tracker_from_tool;
        assert!((tool.translation.vector - truth.translation.vector).norm() < 1e-9);
    }

    #[test]
    fn a_five_dof_sensor_reports_its_axis_and_no_roll() {
        let text = posebus_config::DEFAULT_DEPLOYMENT.replace(
            "em_sensor = \"pointer-coil\"",
            "em_sensor = \"pointer-coil\"\nem_dof = 5",
        );
        let mut scene = Scene::new(&Deployment::from_toml(&text, "t").unwrap()).unwrap();
        let em = scene
            .devices
            .iter()
            .position(|d| d.kind == DeviceKind::Em)
            .unwrap();
        let mut seen = Vec::new();
        scene.measure_em(em, 2.0, |c| seen.push(c));
        let coil = seen[0];
        assert!(coil.five_dof);
        let exact = scene.true_coil_pose(0, 2.0).unwrap();
        let measured = coil.tracker_from_sensor.rotation;
        assert!((measured * Vector3::z()).angle(&(exact.rotation * Vector3::z())) < 0.03);
        // No roll: the rotation is the smallest carrying z onto the axis.
        assert!(measured.angle_to(&without_roll(&measured)) < 1e-12);
        assert!(
            without_roll(&exact.rotation).angle_to(&exact.rotation) > 1e-3,
            "the true pose has a roll"
        );
    }

    #[test]
    fn distortion_shifts_em_poses_near_its_centre_only() {
        let text = posebus_config::DEFAULT_DEPLOYMENT.replacen(
            "[[scene.tools]]",
            "distortion = { center_mm = [0, 0, -300], radius_mm = 80, offset_mm = [10, 0, 0] }\n\n[[scene.tools]]",
            1,
        );
        let scene = Scene::new(&Deployment::from_toml(&text, "t").unwrap()).unwrap();
        let near = Isometry3::translation(0.0, 0.0, -300.0);
        let far = Isometry3::translation(0.0, 0.0, -1000.0);
        assert!((scene.distort(&near).0.translation.vector.x - 10.0).abs() < 1e-9);
        assert!(scene.distort(&far).0.translation.vector.x.abs() < 1e-6);
    }
}
