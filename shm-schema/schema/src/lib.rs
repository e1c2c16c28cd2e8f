//! The shared-memory contract of posebus: every type that crosses a process boundary.
//!
//! Drivers, the fusion process and every consumer exchange these `#[repr(C)]`, fixed-size,
//! plain-data samples over iceoryx2 services. The crate holds the layouts, the service names,
//! the quality of service each service is opened with ([`services`]), the status bits, the
//! units and the time base ([`clock`]: reading the host's one clock and sleeping on it), and
//! nothing else: no math types, no I/O. A C header generated from
//! it (`include/posebus_schema.h`) lets C, C++ and Python consumers read the same memory; a test
//! fails when the header drifts from these types.
//!
//! # Conventions
//! - Lengths in millimetres, angles in radians, times in nanoseconds of the host's
//!   `CLOCK_MONOTONIC` (one clock per host: never re-stamp a sample with another clock).
//! - Quaternions are `(w, x, y, z)`, as NDI trackers report them.
//! - A pose `tracker_from_tool` maps tool coordinates into tracker coordinates:
//!   `p_tracker = R(q) * p_tool + t`.
//! - Every stream sample carries a [`Stamp`]: measurement, arrival and publish times, the
//!   device frame counter, a per-channel sequence number and its [`provenance`] (a live,
//!   emulated or simulated device, or a replay).
//! - Type names carry the schema version ([`SCHEMA_VERSION`]), so a process built against
//!   another layout cannot open a service: iceoryx2 refuses the mismatch.
//!
//! # Example
//! ```
//! use posebus_shm_schema::{FusedPose, Name, status};
//!
//! let mut pose = FusedPose::EMPTY;
//! pose.tool = Name::new("pointer").unwrap();
//! pose.status = status::FULL_OPTICAL;
//! assert_eq!(pose.tool.as_str(), Some("pointer"));
//! assert!(pose.validate().is_ok());
//! ```
#![deny(missing_docs)]

pub mod clock;
mod common;
mod em;
mod fused;
mod health;
pub mod histogram;
mod imu;
mod optical;
mod peer_clock;
pub mod services;
mod stats;
mod truth;
mod us;
mod validate;

pub use common::{Name, NameError, Pose, Stamp, provenance};
pub use em::{EmFrame, EmSensor, em_flags};
pub use fused::{
    COVARIANCE_LEN, FusedPose, POSE_COVARIANCE_LEN, ReferencePose, STATE_DIM, reference_status,
    status,
};
pub use health::{Health, HealthState};
pub use histogram::LatencyHistogram;
pub use imu::{
    ImuSample, MAX_ANGULAR_RATE_RAD_S, MAX_SPECIFIC_FORCE_MM_S2, STANDARD_GRAVITY_MM_S2, imu_flags,
};
pub use optical::{OpticalFrame, OpticalTool, tool_flags};
pub use peer_clock::{PeerClock, peer_clock_flags};
pub use stats::{EngineStats, InputStats, ToolStats, rt_flags};
pub use truth::{TruthFrame, TruthTool};
pub use us::{MAX_IMAGE_SIDE, UsFrameHeader, pixel_format};
pub use validate::InvalidSample;

/// Version of the sample layouts. It is part of every iceoryx2 type name (`...v4`), so
/// processes built against different layouts refuse to share a service, and recordings of
/// another version are recognized and refused. Version 2 added the provenance of samples
/// and fused poses; version 3 the IMU's sample, the `UNCERTAIN` status bit and room for 20
/// inputs in the engine's statistics; version 4 the pose relative to a reference tool in
/// every fused pose.
pub const SCHEMA_VERSION: u32 = 4;

/// Maximum number of tools in one optical frame, and of fused tools in a deployment.
pub const MAX_TOOLS: usize = 16;
/// Maximum number of markers of one tool (NDI passive tool definitions use 3 to 6).
pub const MAX_MARKERS_PER_TOOL: usize = 8;
/// Maximum number of stray markers (markers not assigned to a tool) in one optical frame.
pub const MAX_STRAY_MARKERS: usize = 32;
/// Maximum number of sensors (coils) in one EM frame.
pub const MAX_EM_SENSORS: usize = 16;
/// Maximum number of input channels the fusion engine fuses and reports statistics for (one
/// optical and one EM tracker and an IMU on each of [`MAX_TOOLS`] tools, plus two).
pub const MAX_INPUTS: usize = 20;
/// Length of a [`Name`] in bytes (UTF-8, NUL-padded, at most this many bytes).
pub const NAME_LEN: usize = 32;
/// Length of the free-text detail of a [`Health`] sample in bytes (UTF-8, NUL-padded).
pub const HEALTH_DETAIL_LEN: usize = 96;
/// Number of buckets of a [`LatencyHistogram`].
pub const HISTOGRAM_BUCKETS: usize = 512;

/// Largest coordinate magnitude accepted in a sample, in millimetres (100 m). Anything
/// beyond is a corrupt value, not a measurement.
pub const MAX_COORDINATE_MM: f64 = 100_000.0;
/// Largest deviation of a quaternion's norm from 1 accepted in a sample.
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;
