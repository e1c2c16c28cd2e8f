/* posebus shared-memory schema: sample layouts shared with Rust processes.
 * Units: millimetres, radians, nanoseconds of CLOCK_MONOTONIC; quaternions (w, x, y, z).
 * iceoryx2 type names: "posebus.<Type>.v<SCHEMA_VERSION>" (see POSEBUS_TYPE_NAME_* below). */

#ifndef POSEBUS_SCHEMA_H
#define POSEBUS_SCHEMA_H

/* Generated from the posebus-shm-schema crate by cbindgen. Do not edit: run
   POSEBUS_UPDATE_HEADER=1 cargo test -p posebus-shm-schema --test c_header */

#include <stdint.h>

// Version of the sample layouts. It is part of every iceoryx2 type name (`...v4`), so
// processes built against different layouts refuse to share a service, and recordings of
// another version are recognized and refused. Version 2 added the provenance of samples
// and fused poses; version 3 the IMU's sample, the `UNCERTAIN` status bit and room for 20
// inputs in the engine's statistics; version 4 the pose relative to a reference tool in
// every fused pose.
#define POSEBUS_SCHEMA_VERSION 4

// Maximum number of tools in one optical frame, and of fused tools in a deployment.
#define POSEBUS_MAX_TOOLS 16

// Maximum number of markers of one tool (NDI passive tool definitions use 3 to 6).
#define POSEBUS_MAX_MARKERS_PER_TOOL 8

// Maximum number of stray markers (markers not assigned to a tool) in one optical frame.
#define POSEBUS_MAX_STRAY_MARKERS 32

// Maximum number of sensors (coils) in one EM frame.
#define POSEBUS_MAX_EM_SENSORS 16

// Maximum number of input channels the fusion engine fuses and reports statistics for (one
// optical and one EM tracker and an IMU on each of [`MAX_TOOLS`] tools, plus two).
#define POSEBUS_MAX_INPUTS 20

// Length of a [`Name`] in bytes (UTF-8, NUL-padded, at most this many bytes).
#define POSEBUS_NAME_LEN 32

// Length of the free-text detail of a [`Health`] sample in bytes (UTF-8, NUL-padded).
#define POSEBUS_HEALTH_DETAIL_LEN 96

// Number of buckets of a [`LatencyHistogram`].
#define POSEBUS_HISTOGRAM_BUCKETS 512

// Largest coordinate magnitude accepted in a sample, in millimetres (100 m). Anything
// beyond is a corrupt value, not a measurement.
#define POSEBUS_MAX_COORDINATE_MM 100000.0

// Largest deviation of a quaternion's norm from 1 accepted in a sample.
#define POSEBUS_UNIT_QUATERNION_TOLERANCE 1e-3

// A real device, read by its driver.
#define PosebusLIVE (1 << 0)

// An emulated device (`posebus-sim` playing it on a pseudo-terminal), read by the
// driver as if it were real.
#define PosebusEMULATED (1 << 1)

// Made up by a simulator (the scene's frames published directly, a synthetic video).
#define PosebusSIMULATED (1 << 2)

// A recording played back (its times moved to now).
#define PosebusREPLAY (1 << 3)

// Number of entries of [`ReferencePose::covariance`]: 6 x 6 (position, rotation).
#define POSEBUS_POSE_COVARIANCE_LEN 36

// Dimension of the tangent-space state whose covariance [`FusedPose::covariance`] holds:
// position (3), velocity (3), rotation vector (3), angular velocity (3).
#define POSEBUS_STATE_DIM 12

// Number of entries of [`FusedPose::covariance`] (`STATE_DIM * STATE_DIM`; a plain literal
// so the C header can name it).
#define POSEBUS_COVARIANCE_LEN 144

// The pose's predicted error exceeds the deployment's bound (a pose of a tool with an
// IMU, through an occlusion: three standard deviations of its position or orientation error beyond
// `[engine.imu] valid_error_mm` or `valid_error_deg`): not valid, however fresh its
// newest measurement.
#define PosebusUNCERTAIN (1 << 13)

// Standard gravity, mm/s^2 (the unit IMUs quote their accelerometers' noise in: g).
#define POSEBUS_STANDARD_GRAVITY_MM_S2 9806.65

// Largest angular rate accepted in a sample, rad/s (about 5700 deg/s, beyond any MEMS
// gyroscope's range).
#define POSEBUS_MAX_ANGULAR_RATE_RAD_S 100.0

// Largest specific force accepted in a sample, mm/s^2 (100 g, beyond any navigation
// accelerometer's range).
#define POSEBUS_MAX_SPECIFIC_FORCE_MM_S2 (100.0 * POSEBUS_STANDARD_GRAVITY_MM_S2)

// The largest frame side a header may announce, pixels (8K video).
#define POSEBUS_MAX_IMAGE_SIDE 8192

// The life-cycle states of a posebus process (the values of [`Health::state`]).
enum PosebusHealthState
#if defined(__cplusplus) || __STDC_VERSION__ >= 202311L
  : uint32_t
#endif // defined(__cplusplus) || __STDC_VERSION__ >= 202311L
 {
  // Starting up: reading configuration, opening channels.
  POSEBUS_HEALTH_STATE_STARTING = 0,
  // Opening its device (serial port, video source) or waiting for its inputs.
  POSEBUS_HEALTH_STATE_CONNECTING = 1,
  // Configuring the device (tools, rates).
  POSEBUS_HEALTH_STATE_CONFIGURING = 2,
  // Running normally: acquiring and publishing.
  POSEBUS_HEALTH_STATE_STREAMING = 3,
  // A fault stopped acquisition; the process will try to recover.
  POSEBUS_HEALTH_STATE_FAULTED = 4,
  // Reconnecting after a fault, with back-off.
  POSEBUS_HEALTH_STATE_RECONNECTING = 5,
  // Shutting down cleanly.
  POSEBUS_HEALTH_STATE_STOPPING = 6,
};
#ifndef __cplusplus
#if __STDC_VERSION__ >= 202311L
typedef enum PosebusHealthState PosebusHealthState;
#else
typedef uint32_t PosebusHealthState;
#endif // __STDC_VERSION__ >= 202311L
#endif // __cplusplus

// A short UTF-8 name (tool, device, process), NUL-padded to [`NAME_LEN`] bytes.
//
// # Example
// ```
// use posebus_shm_schema::Name;
// let name = Name::new("pointer").unwrap();
// assert_eq!(name.as_str(), Some("pointer"));
// assert!(Name::new("a name that is far too long to fit in 32 bytes").is_err());
// ```
typedef struct PosebusName {
  // The UTF-8 bytes, followed by NUL bytes up to the end.
  uint8_t bytes[POSEBUS_NAME_LEN];
} PosebusName;

// A rigid transform: a position in millimetres and a unit quaternion `(w, x, y, z)`.
//
// As a field named `a_from_b` it maps coordinates of frame `b` into frame `a`:
// `p_a = R(q) * p_b + position_mm`.
typedef struct PosebusPose {
  // Translation in millimetres.
  double position_mm[3];
  // Unit quaternion `(w, x, y, z)`.
  double orientation_wxyz[4];
} PosebusPose;

// The time stamps and counters every stream sample carries (see "Time" in DESIGN.md).
//
// All times are nanoseconds of the host's `CLOCK_MONOTONIC`.
typedef struct PosebusStamp {
  // Per-channel sequence number: 0 for the first sample a publisher sends, +1 for each
  // next one. A gap means samples were lost; a smaller number means the publisher restarted.
  uint64_t seq;
  // Best estimate of when the physical measurement happened (device frame counter through
  // a jitter filter, minus the device latency found by temporal calibration).
  uint64_t t_meas_ns;
  // When the driver read the bytes of this sample from the device.
  uint64_t t_arrival_ns;
  // When the sample was handed to shared memory.
  uint64_t t_publish_ns;
  // The device's own frame counter, unwrapped to 64 bits (0 if the device has none).
  uint64_t device_frame;
  // Where the sample comes from: exactly one [`provenance`] bit.
  uint32_t provenance;
  // Zero (keeps the layout 8-byte aligned; reserved for later use).
  uint32_t reserved;
} PosebusStamp;

// One tool as seen by an optical tracker in one frame.
//
// Marker `i` is marker `i` of the tool's geometry (its definition file), so a consumer can
// pair measured and model points without a search.
typedef struct PosebusOpticalTool {
  // The device's pose of the tool (valid if `flags` has [`tool_flags::TRANSFORM_VALID`]).
  struct PosebusPose tracker_from_tool;
  // The device's fit residual for that pose, in millimetres.
  double rms_error_mm;
  // Measured marker positions in the tracker frame, in millimetres; slot `i` is meaningful
  // only if bit `i` of `marker_visible` is set.
  double markers_mm[POSEBUS_MAX_MARKERS_PER_TOOL][3];
  // The tool's name (as in the deployment file).
  struct PosebusName name;
  // The device's port handle for the tool (0 if none).
  uint32_t port_handle;
  // The device's raw port status bits (NDI), 0 if none.
  uint32_t port_status;
  // [`tool_flags`] bits.
  uint32_t flags;
  // Number of markers of the tool's geometry that this sample reports (slots in use).
  uint32_t marker_count;
  // Bit `i` set: marker `i` was seen and `markers_mm[i]` holds its position.
  uint32_t marker_visible;
  // Bit `i` set: marker `i` is outside the characterized measurement volume.
  uint32_t marker_out_of_volume;
} PosebusOpticalTool;

// One frame of an optical tracker (service `posebus/<device>/frames`).
//
// # Example
// ```
// use posebus_shm_schema::{Name, OpticalFrame, OpticalTool};
// let mut frame = OpticalFrame::EMPTY;
// let mut tool = OpticalTool::EMPTY;
// tool.name = Name::new("pointer").unwrap();
// tool.marker_count = 3;
// tool.marker_visible = 0b101; // markers 0 and 2 seen
// frame.tools[0] = tool;
// frame.tool_count = 1;
// assert_eq!(frame.tools().len(), 1);
// assert_eq!(frame.tools()[0].visible_count(), 2);
// ```
typedef struct PosebusOpticalFrame {
  // Time stamps and counters.
  struct PosebusStamp stamp;
  // The tools; the first `tool_count` slots are in use.
  struct PosebusOpticalTool tools[POSEBUS_MAX_TOOLS];
  // Markers not assigned to any tool, tracker frame, millimetres; the first
  // `stray_count` slots are in use.
  double stray_markers_mm[POSEBUS_MAX_STRAY_MARKERS][3];
  // The device's name (as in the deployment file).
  struct PosebusName device;
  // Number of tool slots in use.
  uint32_t tool_count;
  // Number of stray marker slots in use.
  uint32_t stray_count;
  // The device's raw system status bits (NDI), 0 if none.
  uint32_t system_status;
  // Reserved, zero.
  uint32_t reserved;
} PosebusOpticalFrame;

// One EM sensor (coil) in one frame.
typedef struct PosebusEmSensor {
  // Pose of the coil in the EM tracker (field generator) frame, if `flags` has
  // [`em_flags::POSE_VALID`].
  struct PosebusPose tracker_from_sensor;
  // The device's quality value: RMS error of the pose fit in millimetres (NDI Aurora
  // reports it as "error"); larger means less trustworthy.
  double error_rms_mm;
  // The sensor's name (as in the deployment file).
  struct PosebusName name;
  // The device's port handle (0 if none).
  uint32_t port_handle;
  // The device's raw port status bits (NDI), 0 if none.
  uint32_t port_status;
  // [`em_flags`] bits.
  uint32_t flags;
  // Reserved, zero.
  uint32_t reserved;
} PosebusEmSensor;

// One frame of an EM tracker (service `posebus/<device>/frames`).
//
// # Example
// ```
// use posebus_shm_schema::{EmFrame, EmSensor, Name, em_flags};
// let mut frame = EmFrame::EMPTY;
// frame.sensors[0] = EmSensor { name: Name::new("coil").unwrap(), flags: em_flags::POSE_VALID, ..EmSensor::EMPTY };
// frame.sensor_count = 1;
// assert_eq!(frame.sensors().len(), 1);
// ```
typedef struct PosebusEmFrame {
  // Time stamps and counters.
  struct PosebusStamp stamp;
  // The sensors; the first `sensor_count` slots are in use.
  struct PosebusEmSensor sensors[POSEBUS_MAX_EM_SENSORS];
  // The device's name (as in the deployment file).
  struct PosebusName device;
  // Number of sensor slots in use.
  uint32_t sensor_count;
  // The device's raw system status bits (NDI), 0 if none.
  uint32_t system_status;
} PosebusEmFrame;

// The tool's pose relative to its reference tool (`reference = "patient"` in the
// deployment): what a navigation system shows, unchanged when the camera moves.
//
// Both poses are the fusion's estimates at the same tick; the relative pose is valid only
// while both are, and [`status`](Self::status) says which of the two limits it.
typedef struct PosebusReferencePose {
  // The reference tool's name (empty: the tool has no reference).
  struct PosebusName reference;
  // The tool in the reference's frame: `tracker_from_reference^-1 * tracker_from_tool`.
  struct PosebusPose reference_from_tool;
  // Covariance of its error `[dp (mm, reference frame), dtheta (rad, tool frame)]`, 6 x 6
  // row-major: the tool's and the reference's errors combined, taken as independent.
  double covariance[POSEBUS_POSE_COVARIANCE_LEN];
  // The older of the two poses' newest measurement times: the relative pose is as fresh
  // as its staler half (0 if either has none).
  uint64_t t_meas_ns;
  // 1 if it was valid when published (both poses valid), else 0.
  uint32_t valid;
  // [`reference_status`] bits (0 when valid).
  uint32_t status;
} PosebusReferencePose;

// The fused pose of one tool at one tick of the fusion loop.
//
// # Example
// ```
// use posebus_shm_schema::{FusedPose, status};
// let mut pose = FusedPose::EMPTY;
// pose.status = status::FULL_OPTICAL;
// pose.valid = 1;
// pose.t_meas_ns = 1_000_000_000;
// pose.valid_for_ns = 50_000_000; // K = 50 ms
// assert!(pose.is_valid_at(1_020_000_000));
// assert!(!pose.is_valid_at(1_060_000_000)); // older than K now: not usable
// ```
typedef struct PosebusFusedPose {
  // Sequence number of this tool's output: +1 per tick, no gaps while the engine runs.
  uint64_t seq;
  // The time the pose describes (the tick time once the estimate is predicted to it, or
  // the measurement time for an estimator that does not predict).
  uint64_t t_pose_ns;
  // The scheduled deadline of the tick that produced this pose (strictly increasing).
  uint64_t t_tick_ns;
  // When the pose was handed to shared memory.
  uint64_t t_publish_ns;
  // Measurement time of the newest measurement used (0 if none).
  uint64_t t_meas_ns;
  // Arrival time of that measurement at its driver (0 if none).
  uint64_t t_arrival_ns;
  // Device frame counter of that measurement (0 if none).
  uint64_t device_frame;
  // `t_tick_ns - t_meas_ns` when the pose was produced (0 if no measurement).
  uint64_t measurement_age_ns;
  // The validity bound K: the pose is valid while its newest measurement is younger.
  uint64_t valid_for_ns;
  // The tool's pose in the tracker frame.
  struct PosebusPose tracker_from_tool;
  // Linear velocity of the tool origin in the tracker frame, mm/s.
  double velocity_mm_s[3];
  // Angular velocity in the tool (body) frame, rad/s.
  double angular_velocity_rad_s[3];
  // Covariance of the tangent-space error `[dp (mm), dv (mm/s), dtheta (rad, body
  // frame), dw (rad/s)]`, 12 x 12 row-major.
  double covariance[POSEBUS_COVARIANCE_LEN];
  // Magnitude of the online optical-EM discrepancy (translation, mm): a live EM
  // distortion indicator; 0 when no EM data is fused.
  double em_discrepancy_mm;
  // Magnitude of the online optical-EM discrepancy (rotation, rad); 0 when no EM data.
  double em_discrepancy_rad;
  // The tool's name (as in the deployment file).
  struct PosebusName tool;
  // [`status`] bits.
  uint32_t status;
  // Number of optical markers used in the newest update.
  uint32_t markers_used;
  // Number of markers of the tool's geometry.
  uint32_t markers_total;
  // 1 if the pose was valid when published (initialized and its newest measurement
  // younger than `valid_for_ns` at the tick), else 0.
  uint32_t valid;
  // [`provenance`](crate::provenance) bits of the inputs the pose comes from (0 before
  // any input). Only `LIVE` alone is data of a device watching a patient.
  uint32_t provenance;
  // Zero (keeps the layout 8-byte aligned; reserved for later use).
  uint32_t reserved;
  // The tool relative to its reference tool, when it names one.
  struct PosebusReferencePose reference;
} PosebusFusedPose;

// Counts of durations in log-linear buckets (see the module documentation).
typedef struct PosebusLatencyHistogram {
  // Number of recorded values per bucket.
  uint64_t counts[POSEBUS_HISTOGRAM_BUCKETS];
} PosebusLatencyHistogram;

// Counters of one input channel of the engine.
typedef struct PosebusInputStats {
  // Samples received and accepted.
  uint64_t received;
  // Samples rejected by validation (NaN, out of range, bad counts...).
  uint64_t rejected;
  // Samples missing according to the sequence numbers (lost in transit).
  uint64_t lost;
  // Times the publisher's sequence restarted (a driver restart).
  uint64_t restarts;
  // Samples dropped because their measurement time was older than what was already fused.
  uint64_t out_of_order;
  // Measurement time of the newest accepted sample (0 if none).
  uint64_t last_t_meas_ns;
  // Number of publishers connected to the channel when the statistics were taken.
  uint32_t publishers;
  // Reserved, zero.
  uint32_t reserved;
  // The channel's service name, truncated to fit (e.g. `posebus/optical/frames`).
  struct PosebusName service;
} PosebusInputStats;

// Counters of one tool's estimator.
typedef struct PosebusToolStats {
  // Measurements fused (optical frames and EM poses).
  uint64_t fused;
  // Visible markers rejected by their gate (outliers).
  uint64_t markers_rejected;
  // EM poses rejected by their gate.
  uint64_t em_rejected;
  // Measurements older than the estimator's history, rejected.
  uint64_t too_old;
  // Measurements that arrived late and were fused by rewinding and replaying.
  uint64_t replays;
  // Re-initializations after the filter diverged.
  uint64_t resets;
  // The tool's name.
  struct PosebusName tool;
} PosebusToolStats;

// Statistics of the fusion loop, published a few times per second.
//
// Deadline bookkeeping: every period either runs one tick or is counted in
// `skipped_periods` (when the loop woke up after the next deadline had already passed, it
// runs the newest due tick only; it never emits two outputs for one stamp). So
// `ticks + skipped_periods` is the number of periods since the loop started.
typedef struct PosebusEngineStats {
  // Sequence number of this statistics sample.
  uint64_t seq;
  // When the statistics were published.
  uint64_t t_publish_ns;
  // The first deadline of the loop.
  uint64_t t_start_ns;
  // The loop period.
  uint64_t period_ns;
  // Ticks executed.
  uint64_t ticks;
  // Periods skipped because the loop woke up too late to run them in time.
  uint64_t skipped_periods;
  // Ticks whose work ended after the next deadline.
  uint64_t overruns;
  // Wake-up lateness of the newest tick (wake-up time minus deadline).
  uint64_t lateness_last_ns;
  // Largest wake-up lateness since start.
  uint64_t lateness_max_ns;
  // Work time of the newest tick (drain, fuse, publish).
  uint64_t compute_last_ns;
  // Largest work time since start.
  uint64_t compute_max_ns;
  // Poses published (all tools).
  uint64_t poses_published;
  // Wake-up lateness of every tick since start.
  struct PosebusLatencyHistogram lateness;
  // Work time of every tick since start.
  struct PosebusLatencyHistogram compute;
  // Per-input counters; the first `input_count` are in use.
  struct PosebusInputStats inputs[POSEBUS_MAX_INPUTS];
  // Per-tool estimator counters; the first `tool_count` are in use.
  struct PosebusToolStats tools[POSEBUS_MAX_TOOLS];
  // Number of input slots in use.
  uint32_t input_count;
  // Number of tools fused.
  uint32_t tool_count;
  // [`rt_flags`] bits.
  uint32_t rt_flags;
  // CPU the loop is pinned to (-1 if not pinned).
  int32_t cpu;
  // `SCHED_FIFO` priority (0 if not real-time).
  int32_t priority;
  // Reserved, zero.
  uint32_t reserved;
} PosebusEngineStats;

// One health report of a process.
//
// # Example
// ```
// use posebus_shm_schema::{Health, HealthState};
// let mut health = Health::EMPTY;
// health.set_state(HealthState::Streaming);
// health.set_detail("3 tools, 60 Hz");
// assert_eq!(health.state(), Some(HealthState::Streaming));
// assert_eq!(health.detail(), "3 tools, 60 Hz");
// ```
typedef struct PosebusHealth {
  // Sequence number of this report.
  uint64_t seq;
  // When the report was published.
  uint64_t t_publish_ns;
  // When the process started.
  uint64_t t_start_ns;
  // Samples the process has published (its main output).
  uint64_t published;
  // Input samples or device replies it rejected (validation, CRC, garbage).
  uint64_t rejected;
  // Errors it recovered from.
  uint64_t errors;
  // Reconnections to its device or inputs.
  uint64_t reconnects;
  // The process name (e.g. `fusion`, `sim`, `ndi-optical`).
  struct PosebusName process;
  // Free text: the newest notable event (UTF-8, NUL-padded).
  uint8_t detail[POSEBUS_HEALTH_DETAIL_LEN];
  // Operating-system process id.
  uint32_t pid;
  // A [`HealthState`] value.
  uint32_t state;
} PosebusHealth;

// The true state of one simulated tool at one instant.
typedef struct PosebusTruthTool {
  // True pose of the tool in the optical tracker frame.
  struct PosebusPose tracker_from_tool;
  // True linear velocity of the tool origin, tracker frame, mm/s.
  double velocity_mm_s[3];
  // True angular velocity, tool (body) frame, rad/s.
  double angular_velocity_rad_s[3];
  // The tool's name.
  struct PosebusName name;
  // Bit `i` set: the occlusion schedule hides marker `i` at this instant.
  uint32_t hidden_markers;
  // Reserved, zero.
  uint32_t reserved;
} PosebusTruthTool;

// The true state of every simulated tool at `stamp.t_meas_ns`.
typedef struct PosebusTruthFrame {
  // Time stamps; `t_meas_ns` is the instant described, `device_frame` the simulator step.
  struct PosebusStamp stamp;
  // The tools; the first `tool_count` slots are in use.
  struct PosebusTruthTool tools[POSEBUS_MAX_TOOLS];
  // Number of tool slots in use.
  uint32_t tool_count;
  // Reserved, zero.
  uint32_t reserved;
} PosebusTruthFrame;

// The header of one ultrasound frame (service `posebus/<device>/frames`, payload `[u8]`).
//
// The payload holds `height` rows of `stride_bytes` bytes each; a row's first
// `width * bytes_per_pixel` bytes are pixels.
//
// # Example
// ```
// use posebus_shm_schema::{Name, UsFrameHeader, pixel_format};
// let mut header = UsFrameHeader::EMPTY;
// header.device = Name::new("us").unwrap();
// header.width = 720;
// header.height = 576;
// header.stride_bytes = 720;
// header.format = pixel_format::GRAY8;
// assert_eq!(header.payload_len(), Some(720 * 576));
// ```
typedef struct PosebusUsFrameHeader {
  // Time stamps and counters. `t_arrival_ns` is the host clock right after the grab;
  // `t_meas_ns` is the capture time (the device's own stamp where it has one on this
  // host's clock, else the arrival) minus the video latency (calibrated);
  // `device_frame` counts the frames the source delivered, so a gap in it is a frame
  // the driver lost.
  struct PosebusStamp stamp;
  // Pixel spacing (x along a row, y down the columns), mm; 0 when not calibrated.
  double spacing_mm[2];
  // Frames the driver knows were lost before this one, since it started.
  uint64_t dropped_total;
  // The device's name (as in the deployment file).
  struct PosebusName device;
  // Width, pixels.
  uint32_t width;
  // Height, pixels (rows).
  uint32_t height;
  // Bytes from one row to the next (at least `width * bytes_per_pixel`).
  uint32_t stride_bytes;
  // A [`pixel_format`] value.
  uint32_t format;
} PosebusUsFrameHeader;

// One IMU sample (service `posebus/<device>/samples`).
//
// Every vector is in the IMU's sensor frame. `stamp.t_meas_ns` is the host time of the
// sample (its device time through the driver's clock filter, minus the device latency);
// `stamp.device_frame` is the device's packet counter, unwrapped.
//
// # Example
// ```
// use posebus_shm_schema::{ImuSample, Name, Stamp, imu_flags, provenance};
// let mut sample = ImuSample::EMPTY;
// sample.stamp = Stamp { t_meas_ns: 1, t_arrival_ns: 2, t_publish_ns: 3, provenance: provenance::LIVE, ..Stamp::ZERO };
// sample.device = Name::new("imu").unwrap();
// sample.angular_velocity_rad_s = [0.0, 0.0, 0.1];
// sample.specific_force_mm_s2 = [0.0, 0.0, 9806.65];
// sample.flags = imu_flags::RATE_VALID | imu_flags::ACCELERATION_VALID;
// assert!(sample.validate().is_ok());
// sample.angular_velocity_rad_s[0] = f64::NAN;
// assert!(sample.validate().is_err());
// ```
typedef struct PosebusImuSample {
  // Time stamps and counters.
  struct PosebusStamp stamp;
  // Angular velocity, rad/s (valid with [`imu_flags::RATE_VALID`]).
  double angular_velocity_rad_s[3];
  // Specific force (acceleration minus gravity), mm/s^2 (valid with
  // [`imu_flags::ACCELERATION_VALID`]).
  double specific_force_mm_s2[3];
  // Orientation increment over the interval since the previous device sample, unit
  // quaternion `(w, x, y, z)` (valid with [`imu_flags::DELTA_VALID`]).
  double delta_q_wxyz[4];
  // Velocity increment (of the specific force) over the same interval, mm/s.
  double delta_v_mm_s[3];
  // The device's own orientation estimate: its local earth frame from the sensor frame,
  // unit quaternion `(w, x, y, z)` (valid with [`imu_flags::ORIENTATION_VALID`]).
  double orientation_wxyz[4];
  // The device's own time of the sample, ns since its clock started (the MTi's
  // 10 kHz sample time, unwrapped): the clock the driver's filter maps to host time.
  uint64_t device_time_ns;
  // The device's name (as in the deployment file).
  struct PosebusName device;
  // The device's raw status word (Xsens: bit 0 self-test, bit 1 filter valid, bits 8 to
  // 13 clipping), 0 if none.
  uint32_t status_word;
  // [`imu_flags`] bits.
  uint32_t flags;
} PosebusImuSample;

// The offset and drift of a remote deployment's clock against this host's, from
// four-timestamp exchanges (NTP's: the local send and receive times, the remote receive
// and reply times) filtered over many exchanges.
typedef struct PosebusPeerClock {
  // Sequence number of this estimate.
  uint64_t seq;
  // When it was published (local clock).
  uint64_t t_publish_ns;
  // The local time at which [`offset_ns`](Self::offset_ns) holds.
  uint64_t t_estimate_ns;
  // When the newest exchange was answered (local clock; 0 if none yet).
  uint64_t t_last_exchange_ns;
  // The remote clock minus the local clock at `t_estimate_ns`, ns: a remote stamp `r`
  // is the local time `r - offset` (corrected for the drift since `t_estimate_ns`).
  int64_t offset_ns;
  // A hard bound on the offset's error, ns: each exchange's one-way delays are unknown
  // but not negative, so its offset is within half its round trip of the truth; the bound
  // carries those half round trips through the fit.
  uint64_t offset_bound_ns;
  // The offset's standard deviation from the fit's residuals, ns.
  double offset_sigma_ns;
  // How fast the remote clock gains on the local one, ms per minute (the thesis' unit;
  // 1 ms/min is 16.7 ppm); positive: the remote clock runs fast.
  double drift_ms_per_min;
  // The drift's standard deviation from the fit's residuals, ms per minute.
  double drift_sigma_ms_per_min;
  // A hard bound on the drift's error, ms per minute (the half round trips carried
  // through the fit's slope, as for the offset).
  double drift_bound_ms_per_min;
  // The smallest round trip of the exchanges in the fit, ns.
  uint64_t min_round_trip_ns;
  // Exchanges answered since the bridge started.
  uint64_t exchanges;
  // Exchanges that got no answer in time since the bridge started.
  uint64_t lost_exchanges;
  // Exchanges in the fit (the faster half of the window's round trips).
  uint32_t exchanges_used;
  // [`peer_clock_flags`] bits.
  uint32_t flags;
  // The remote deployment's name.
  struct PosebusName peer;
} PosebusPeerClock;

/* Flag bits (the Rust modules tool_flags, em_flags, imu_flags, status, reference_status,
   provenance, rt_flags, peer_clock_flags). */
#define POSEBUS_TOOL_FLAG_TRANSFORM_VALID 0x1u
#define POSEBUS_TOOL_FLAG_MISSING 0x2u
#define POSEBUS_TOOL_FLAG_DISABLED 0x4u
#define POSEBUS_TOOL_FLAG_OUT_OF_VOLUME 0x8u
#define POSEBUS_TOOL_FLAG_PARTIALLY_OUT_OF_VOLUME 0x10u
#define POSEBUS_EM_FLAG_POSE_VALID 0x1u
#define POSEBUS_EM_FLAG_MISSING 0x2u
#define POSEBUS_EM_FLAG_DISABLED 0x4u
#define POSEBUS_EM_FLAG_OUT_OF_VOLUME 0x8u
#define POSEBUS_EM_FLAG_PARTIALLY_OUT_OF_VOLUME 0x10u
#define POSEBUS_EM_FLAG_FIVE_DOF 0x20u
#define POSEBUS_IMU_FLAG_RATE_VALID 0x1u
#define POSEBUS_IMU_FLAG_ACCELERATION_VALID 0x2u
#define POSEBUS_IMU_FLAG_DELTA_VALID 0x4u
#define POSEBUS_IMU_FLAG_ORIENTATION_VALID 0x8u
#define POSEBUS_IMU_FLAG_CLIPPED 0x10u
#define POSEBUS_IMU_FLAG_HIGH_RATE 0x20u
#define POSEBUS_STATUS_FULL_OPTICAL 0x1u
#define POSEBUS_STATUS_PARTIAL_OPTICAL 0x2u
#define POSEBUS_STATUS_EM_AIDED 0x4u
#define POSEBUS_STATUS_IMU_AIDED 0x8u
#define POSEBUS_STATUS_PREDICTED_ONLY 0x10u
#define POSEBUS_STATUS_NOT_INITIALIZED 0x20u
#define POSEBUS_STATUS_STALE 0x40u
#define POSEBUS_STATUS_OUTLIER_REJECTED 0x80u
#define POSEBUS_STATUS_FILTER_RESET 0x100u
#define POSEBUS_STATUS_OPTICAL_LOST 0x200u
#define POSEBUS_STATUS_EM_LOST 0x400u
#define POSEBUS_STATUS_EM_ONLY 0x800u
#define POSEBUS_STATUS_FIVE_DOF 0x1000u
#define POSEBUS_STATUS_UNCERTAIN 0x2000u
#define POSEBUS_REFERENCE_STATUS_NO_REFERENCE 0x1u
#define POSEBUS_REFERENCE_STATUS_TOOL_INVALID 0x2u
#define POSEBUS_REFERENCE_STATUS_REFERENCE_INVALID 0x4u
#define POSEBUS_PROVENANCE_LIVE 0x1u
#define POSEBUS_PROVENANCE_EMULATED 0x2u
#define POSEBUS_PROVENANCE_SIMULATED 0x4u
#define POSEBUS_PROVENANCE_REPLAY 0x8u
#define POSEBUS_PEER_CLOCK_FLAG_SYNCHRONIZED 0x1u
#define POSEBUS_PEER_CLOCK_FLAG_DRIFT_ESTIMATED 0x2u
#define POSEBUS_PEER_CLOCK_FLAG_PEER_LOST 0x4u
#define POSEBUS_RT_FLAG_PINNED 0x1u
#define POSEBUS_RT_FLAG_FIFO 0x2u
#define POSEBUS_RT_FLAG_MEMORY_LOCKED 0x4u
#define POSEBUS_RT_FLAG_INPUT_DRIVEN 0x8u
#define POSEBUS_PIXEL_FORMAT_GRAY8 0x1u
#define POSEBUS_PIXEL_FORMAT_BGR8 0x2u

/* iceoryx2 type names of the samples and their parts. */
#define POSEBUS_TYPE_NAME_NAME "posebus.Name.v4"
#define POSEBUS_TYPE_NAME_POSE "posebus.Pose.v4"
#define POSEBUS_TYPE_NAME_STAMP "posebus.Stamp.v4"
#define POSEBUS_TYPE_NAME_OPTICAL_TOOL "posebus.OpticalTool.v4"
#define POSEBUS_TYPE_NAME_OPTICAL_FRAME "posebus.OpticalFrame.v4"
#define POSEBUS_TYPE_NAME_EM_SENSOR "posebus.EmSensor.v4"
#define POSEBUS_TYPE_NAME_EM_FRAME "posebus.EmFrame.v4"
#define POSEBUS_TYPE_NAME_IMU_SAMPLE "posebus.ImuSample.v4"
#define POSEBUS_TYPE_NAME_REFERENCE_POSE "posebus.ReferencePose.v4"
#define POSEBUS_TYPE_NAME_FUSED_POSE "posebus.FusedPose.v4"
#define POSEBUS_TYPE_NAME_LATENCY_HISTOGRAM "posebus.LatencyHistogram.v4"
#define POSEBUS_TYPE_NAME_INPUT_STATS "posebus.InputStats.v4"
#define POSEBUS_TYPE_NAME_TOOL_STATS "posebus.ToolStats.v4"
#define POSEBUS_TYPE_NAME_ENGINE_STATS "posebus.EngineStats.v4"
#define POSEBUS_TYPE_NAME_HEALTH "posebus.Health.v4"
#define POSEBUS_TYPE_NAME_PEER_CLOCK "posebus.PeerClock.v4"
#define POSEBUS_TYPE_NAME_TRUTH_TOOL "posebus.TruthTool.v4"
#define POSEBUS_TYPE_NAME_TRUTH_FRAME "posebus.TruthFrame.v4"
#define POSEBUS_TYPE_NAME_US_FRAME_HEADER "posebus.UsFrameHeader.v4"

#endif  /* POSEBUS_SCHEMA_H */
