//! The deployment file as written: serde structures with source spans, before any check.

use serde::Deserialize;
use toml::Spanned;

use crate::{DeviceKind, EstimatorKind, NdiReply, PixelFormat, TrajectoryKind};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct File {
    pub engine: Option<Engine>,
    #[serde(default)]
    pub devices: Vec<Device>,
    #[serde(default)]
    pub tools: Vec<Tool>,
    pub scene: Option<Scene>,
    #[serde(default)]
    pub robot_loops: Vec<RobotLoop>,
    pub igtl: Option<Igtl>,
    pub bridge: Option<Bridge>,
    pub display: Option<Display>,
    pub monitor: Option<Monitor>,
    pub recorder: Option<Recorder>,
    pub supervision: Option<Supervision>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recorder {
    pub enabled: Option<bool>,
    pub dir: Spanned<String>,
    pub services: Option<Vec<Spanned<String>>>,
    pub compression: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Supervision {
    pub hung_after_ms: Option<Spanned<f64>>,
    pub restart_backoff_ms: Option<Spanned<f64>>,
    pub restart_backoff_max_ms: Option<Spanned<f64>>,
    pub stop_on_exit: Option<Vec<Spanned<String>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Monitor {
    pub enabled: Option<bool>,
    pub report_dir: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Display {
    pub enabled: Option<bool>,
    pub rate_hz: Option<Spanned<f64>>,
    pub target_mm: Option<Spanned<Vec<f64>>>,
    pub volume_min_mm: Option<Spanned<Vec<f64>>>,
    pub volume_max_mm: Option<Spanned<Vec<f64>>>,
    pub trail_s: Option<Spanned<f64>>,
    pub image: Option<Spanned<String>>,
    pub registration: Option<Spanned<String>>,
    pub window: Option<Spanned<f64>>,
    pub level: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Igtl {
    pub bind: Option<Spanned<String>>,
    pub port: Option<Spanned<i64>>,
    pub rate_hz: Option<Spanned<f64>>,
    pub max_clients: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bridge {
    pub enabled: Option<bool>,
    pub name: Spanned<String>,
    pub mode: Option<Spanned<String>>,
    pub listen: Option<Vec<Spanned<String>>>,
    pub connect: Option<Vec<Spanned<String>>>,
    pub export: Option<Vec<Spanned<String>>>,
    pub import: Option<Vec<Spanned<String>>>,
    pub clock_exchange_hz: Option<Spanned<f64>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Engine {
    pub rate_hz: Option<Spanned<f64>>,
    pub valid_for_ms: Option<Spanned<f64>>,
    pub estimator: Option<EstimatorKind>,
    pub stats_rate_hz: Option<Spanned<f64>>,
    pub process_accel_mm_s2: Option<Spanned<f64>>,
    pub process_angular_accel_deg_s2: Option<Spanned<f64>>,
    pub realtime: Option<Realtime>,
    pub filter: Option<Filter>,
    pub imu: Option<ImuFusion>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuFusion {
    pub gyro_noise_deg_s_rt_hz: Option<Spanned<f64>>,
    pub accel_noise_ug_rt_hz: Option<Spanned<f64>>,
    pub gyro_bias_instability_deg_h: Option<Spanned<f64>>,
    pub accel_bias_instability_ug: Option<Spanned<f64>>,
    pub gyro_bias_sigma_deg_s: Option<Spanned<f64>>,
    pub accel_bias_sigma_mg: Option<Spanned<f64>>,
    pub scale_factor: Option<Spanned<f64>>,
    pub timeout_ms: Option<Spanned<f64>>,
    pub valid_error_mm: Option<Spanned<f64>>,
    pub valid_error_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Filter {
    pub marker_gate: Option<Spanned<f64>>,
    pub pose_gate: Option<Spanned<f64>>,
    pub optical_timeout_ms: Option<Spanned<f64>>,
    pub initial_velocity_sigma_mm_s: Option<Spanned<f64>>,
    pub initial_angular_velocity_sigma_rad_s: Option<Spanned<f64>>,
    pub reset_position_sigma_mm: Option<Spanned<f64>>,
    pub reset_after_rejected_frames: Option<Spanned<i64>>,
    pub rigid_rms_tolerance: Option<Spanned<f64>>,
    pub discrepancy_tau_s: Option<Spanned<f64>>,
    pub distortion_gain: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Realtime {
    pub cpu: Option<Spanned<i64>>,
    pub fifo_priority: Option<Spanned<i64>>,
    pub lock_memory: Option<bool>,
    pub cpu_dma_latency_us: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Device {
    pub name: Spanned<String>,
    pub kind: Spanned<DeviceKind>,
    pub driver: Spanned<DriverName>,
    pub marker_sigma_mm: Option<Spanned<PerAxis>>,
    pub generator_tool: Option<Spanned<String>>,
    pub rate_hz: Option<Spanned<f64>>,
    pub latency_ms: Option<Spanned<f64>>,
    pub silent_after_ms: Option<Spanned<f64>>,
    pub sim: Option<SimDevice>,
    pub ndi: Option<NdiDevice>,
    pub us: Option<UsDevice>,
    pub xsens: Option<XsensDevice>,
}

/// One number for every axis, or one per axis `[x, y, z]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(
    untagged,
    expecting = "marker_sigma_mm: one number or three [x, y, z], mm"
)]
pub enum PerAxis {
    One(f64),
    Each(Vec<f64>),
}

/// Which driver process reads a device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriverName {
    Sim,
    Ndi,
    Us,
    Xsens,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XsensDevice {
    pub port: Spanned<String>,
    pub baud: Option<Spanned<i64>>,
    pub orientation: Option<bool>,
    pub reply_timeout_ms: Option<Spanned<f64>>,
    pub realtime: Option<Realtime>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UsDevice {
    pub source: Spanned<String>,
    pub width: Option<Spanned<i64>>,
    pub height: Option<Spanned<i64>>,
    pub format: Option<PixelFormat>,
    #[serde(rename = "loop")]
    pub looped: Option<bool>,
    pub spacing_mm: Option<Spanned<Vec<f64>>>,
    pub realtime: Option<Realtime>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NdiDevice {
    pub port: Option<Spanned<String>>,
    pub baud: Option<Spanned<i64>>,
    pub host: Option<Spanned<String>>,
    pub tcp_port: Option<Spanned<i64>>,
    pub reply: Option<NdiReply>,
    pub marker_positions: Option<bool>,
    pub reply_timeout_ms: Option<Spanned<f64>>,
    pub realtime: Option<Realtime>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimDevice {
    pub noise_mm: Option<Spanned<Vec<f64>>>,
    pub noise_deg: Option<Spanned<f64>>,
    pub clock_drift_ppm: Option<Spanned<f64>>,
    pub model: Option<Spanned<String>>,
    pub errors: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tool {
    pub name: Spanned<String>,
    pub optical_device: Option<Spanned<String>>,
    pub markers_mm: Option<Spanned<Vec<Vec<f64>>>>,
    pub marker_sigma_mm: Option<Spanned<PerAxis>>,
    pub em_device: Option<Spanned<String>>,
    pub em_sensor: Option<Spanned<String>>,
    pub em_dof: Option<Spanned<i64>>,
    pub em_calibration: Option<EmCalibration>,
    pub rom: Option<Spanned<String>>,
    pub tip_mm: Option<Spanned<Vec<f64>>>,
    pub em_only_valid_ms: Option<Spanned<f64>>,
    pub serial: Option<Spanned<String>>,
    pub port_location: Option<Spanned<String>>,
    pub em_serial: Option<Spanned<String>>,
    pub em_port_location: Option<Spanned<String>>,
    pub imu_device: Option<Spanned<String>>,
    pub imu_calibration: Option<ImuCalibration>,
    pub reference: Option<Spanned<String>>,
    pub process_accel_mm_s2: Option<Spanned<f64>>,
    pub process_angular_accel_deg_s2: Option<Spanned<f64>>,
    pub ultrasound: Option<ToolUltrasound>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolUltrasound {
    pub device: Spanned<String>,
    pub probe_from_image: Pose,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuCalibration {
    pub file: Spanned<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmCalibration {
    pub file: Option<Spanned<String>>,
    pub tool_from_coil: Option<Pose>,
    pub optical_from_em: Option<Pose>,
    pub generator_from_em: Option<Pose>,
    pub em_sigma_mm: Option<Spanned<f64>>,
    pub em_sigma_deg: Option<Spanned<f64>>,
    pub calibration_sigma_mm: Option<Spanned<f64>>,
    pub calibration_sigma_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub seed: Option<u64>,
    pub truth_rate_hz: Option<Spanned<f64>>,
    pub optical_from_em: Option<Pose>,
    pub distortion: Option<Distortion>,
    #[serde(default)]
    pub tools: Vec<SceneTool>,
    #[serde(default)]
    pub occlusions: Vec<Occlusion>,
    #[serde(default)]
    pub camera_moves: Vec<CameraMove>,
    #[serde(default)]
    pub generator_moves: Vec<CameraMove>,
    pub phantom: Option<Phantom>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phantom {
    pub reference: Spanned<String>,
    pub reference_from_model: Pose,
    pub spacing_mm: Option<Spanned<f64>>,
    pub registration_fle_mm: Option<Spanned<f64>>,
    pub volume: Option<Spanned<String>>,
    pub model_points: Option<Spanned<String>>,
    pub registration: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMove {
    pub start_s: Spanned<f64>,
    pub duration_s: Option<Spanned<f64>>,
    pub position_mm: Spanned<Vec<f64>>,
    pub rotation_deg: Option<Spanned<Vec<f64>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub position_mm: Spanned<Vec<f64>>,
    pub orientation_wxyz: Spanned<Vec<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    pub center_mm: Spanned<Vec<f64>>,
    pub radius_mm: Spanned<f64>,
    pub offset_mm: Spanned<Vec<f64>>,
    pub rotation_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneTool {
    pub tool: Spanned<String>,
    pub trajectory: TrajectoryKind,
    pub period_s: Option<Spanned<f64>>,
    pub amplitude_mm: Option<Spanned<f64>>,
    pub center_mm: Option<Spanned<Vec<f64>>>,
    pub rotation_amplitude_deg: Option<Spanned<f64>>,
    pub tool_from_coil: Option<Pose>,
    pub tool_from_imu: Option<Pose>,
    pub tip_mm: Option<Spanned<Vec<f64>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Occlusion {
    pub tool: Spanned<String>,
    pub start_s: Spanned<f64>,
    pub duration_s: Spanned<f64>,
    pub every_s: Option<Spanned<f64>>,
    pub hidden: Spanned<Hidden>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
pub enum Hidden {
    Markers(Vec<i64>),
    Word(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotLoop {
    pub name: Option<Spanned<String>>,
    pub tool: Spanned<String>,
    pub rate_hz: Option<Spanned<f64>>,
    pub phase_us: Option<Spanned<f64>>,
    pub realtime: Option<Realtime>,
    pub accept: Option<Vec<Spanned<String>>>,
}
