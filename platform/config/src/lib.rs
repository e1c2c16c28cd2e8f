//! The posebus deployment file: one TOML file lists the devices, the tools, the engine's
//! rate and validity bound, the simulated scene and the consumers of a deployment.
//!
//! It is read in two stages: the text is parsed into raw structures (unknown keys are
//! errors), then checked and resolved into a [`Deployment`] of plain values in the units the
//! processes use. Every process resolves the same file before it opens anything, so a bad
//! value stops the deployment at once with an error that names the file, line and column.
//!
//! ```
//! let deployment = posebus_config::Deployment::embedded_default();
//! assert_eq!(deployment.engine.period_ns, 1_000_000);
//! assert_eq!(deployment.tools[0].name, "pointer");
//!
//! let err = posebus_config::Deployment::from_toml("[engine]\nrate_hz = -5\n", "bad.toml").unwrap_err();
//! assert_eq!(err.to_string(), "bad.toml:2:11: engine.rate_hz must be positive and at most 20000 Hz");
//! ```
#![deny(missing_docs)]

mod args;
pub mod calibration_file;
pub mod defaults;
pub mod imu_calibration_file;
mod raw;
pub mod registration_file;
mod resolve;

use std::path::{Path, PathBuf};

pub use args::{DeploymentArgs, DriverArgs, load_for_process};
pub use posebus_rt::RealtimeRequest;

/// The embedded default deployment: a simulated optical and EM tracker, the fusion engine
/// and an example robot loop.
pub const DEFAULT_DEPLOYMENT: &str = include_str!("default.toml");

/// Where the embedded default says it comes from in error messages.
pub const DEFAULT_ORIGIN: &str = "<embedded default deployment>";

/// A deployment file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The file is not valid TOML, has an unknown key or a value of the wrong type, or a
    /// value fails a check.
    #[error("{origin}:{line}:{column}: {message}")]
    At {
        /// The file.
        origin: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A problem with no single location (e.g. a required section is missing).
    #[error("{origin}: {message}")]
    Whole {
        /// The file.
        origin: String,
        /// What is wrong.
        message: String,
    },
}

/// The fusion engine's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Engine {
    /// Loop period (default 1 ms: 1 kHz).
    pub period_ns: u64,
    /// Validity bound K: a pose is valid while its newest measurement is younger.
    pub valid_for_ns: u64,
    /// Which estimator runs per tool.
    pub estimator: EstimatorKind,
    /// Process noise of the filter's constant-velocity model.
    pub process: ProcessNoiseConfig,
    /// Period of the statistics channel.
    pub stats_period_ns: u64,
    /// Real-time setup of the loop thread.
    pub realtime: RealtimeRequest,
    /// The tool filter's gates, timeouts and reset thresholds (`[engine.filter]`).
    pub filter: FilterTuning,
    /// How the fusion models a tool's IMU and judges an IMU-aided pose (`[engine.imu]`).
    pub imu: ImuFusion,
}

/// How the fusion models the IMU of a tool, and when an IMU-aided pose is valid
/// (`[engine.imu]`; every key defaults to [`defaults::imu`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuFusion {
    /// Gyroscope noise density, rad/s per sqrt(Hz).
    pub gyro_noise_rad_s_rt_hz: f64,
    /// Accelerometer noise density, mm/s^2 per sqrt(Hz).
    pub accel_noise_mm_s2_rt_hz: f64,
    /// Gyroscope bias random walk, rad/s per sqrt(s) (the in-run stability over
    /// [`defaults::imu::BIAS_INSTABILITY_TIME_S`]).
    pub gyro_bias_walk: f64,
    /// Accelerometer bias random walk, mm/s^2 per sqrt(s).
    pub accel_bias_walk: f64,
    /// The gyroscope bias's initial uncertainty, rad/s.
    pub gyro_bias_sigma_rad_s: f64,
    /// The accelerometer bias's initial uncertainty, mm/s^2.
    pub accel_bias_sigma_mm_s2: f64,
    /// The sensors' relative scale-factor error.
    pub scale_factor: f64,
    /// Age beyond which an IMU sample no longer drives the pose, ns.
    pub timeout_ns: u64,
    /// An IMU-aided pose is valid while 3 sigma of its position error is within this, mm.
    pub valid_error_mm: f64,
    /// ... and 3 sigma of its orientation error within this, rad.
    pub valid_error_rad: f64,
}

/// What a deployment tunes of each tool's filter (`[engine.filter]`; every key defaults to
/// [`defaults::filter`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterTuning {
    /// Gate of one marker: squared Mahalanobis distance beyond which it is an outlier.
    pub marker_gate: f64,
    /// Gate of one EM pose (6 degrees of freedom).
    pub pose_gate: f64,
    /// Age beyond which an optical frame no longer vouches for the tool's markers, ns.
    pub optical_timeout_ns: u64,
    /// Initial velocity uncertainty, mm/s.
    pub initial_velocity_sigma_mm_s: f64,
    /// Initial angular velocity uncertainty, rad/s.
    pub initial_angular_velocity_sigma_rad_s: f64,
    /// Position uncertainty beyond which the filter re-initializes, mm.
    pub reset_position_sigma_mm: f64,
    /// Consecutive frames with every visible marker rejected before a re-initialization.
    pub reset_after_rejected_frames: u32,
    /// Marker standard deviations within which rejected markers still form a rigid set
    /// (then the filter, not the markers, is wrong: it re-initializes).
    pub rigid_rms_tolerance: f64,
    /// Time constant of the optical-EM discrepancy filter (E), s.
    pub discrepancy_tau_s: f64,
    /// EM noise added per unit of discrepancy `|log E|`.
    pub distortion_gain: f64,
}

/// The per-tool estimator of the engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorKind {
    /// The quaternion UKF: SF (EM-aided) for tools with a calibrated EM coil, NSF (optical
    /// only) for the others.
    Ukf,
    /// Fit each optical frame on its own (Kabsch), no filtering.
    ClosedForm,
}

/// White-noise acceleration densities of the filter's constant-velocity model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessNoiseConfig {
    /// Linear acceleration, mm/s^2 per sqrt(Hz).
    pub accel_mm_s2: f64,
    /// Angular acceleration, rad/s^2 per sqrt(Hz) (`process_angular_accel_deg_s2` in the file).
    pub angular_accel_rad_s2: f64,
}

/// What a device measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceKind {
    /// An optical tracker: tool poses and marker positions.
    Optical,
    /// An electromagnetic tracker: coil poses.
    Em,
    /// An ultrasound scanner's video (or any video source): frames.
    Ultrasound,
    /// An inertial measurement unit on a tool: angular rate and specific force samples.
    Imu,
}

impl DeviceKind {
    /// The kind of the device's channel.
    pub fn channel_kind(self) -> posebus_shm_schema::services::ChannelKind {
        use posebus_shm_schema::services::ChannelKind;
        match self {
            Self::Optical => ChannelKind::Optical,
            Self::Em => ChannelKind::Em,
            Self::Ultrasound => ChannelKind::Ultrasound,
            Self::Imu => ChannelKind::Imu,
        }
    }
}

/// A tracking device.
#[derive(Debug, Clone, PartialEq)]
pub struct Device {
    /// Its name; its frames go to `posebus/<name>/frames` (an IMU's samples to
    /// `posebus/<name>/samples`).
    pub name: String,
    /// What it measures.
    pub kind: DeviceKind,
    /// Its nominal frame rate, Hz.
    pub rate_hz: f64,
    /// Its latency (measurement to arrival), which the driver subtracts from arrival times;
    /// the simulator delays each frame by this much.
    pub latency_ns: u64,
    /// When the device counts as lost: its newest frame's measurement time is this much
    /// older than now (`silent_after_ms`; default: the latency plus five frame periods).
    pub silent_after_ns: u64,
    /// Which process drives it.
    pub driver: Driver,
    /// How the simulator plays it: always present for `driver = "sim"`; for a real driver,
    /// present when the simulator emulates the device on its wire protocol.
    pub sim: Option<SimDevice>,
    /// An optical device: the noise of its markers, per axis of its own frame, mm
    /// (`marker_sigma_mm`; the default of the tools it sees).
    pub marker_sigma_mm: Option<[f64; 3]>,
    /// An EM device: the optical tool on its field generator (`generator_tool`), whose live
    /// pose places the EM frame in the optical tracker's (the thesis' chain through the
    /// generator's markers); `None`: a fixed `optical_from_em` per coil.
    pub generator_tool: Option<String>,
}

impl Device {
    /// The service its frames (an IMU: its samples) are published on.
    pub fn service(&self) -> String {
        match self.kind {
            DeviceKind::Imu => posebus_shm_schema::services::device_samples(&self.name),
            _ => posebus_shm_schema::services::device_frames(&self.name),
        }
    }
}

/// Which process drives a device.
#[derive(Debug, Clone, PartialEq)]
pub enum Driver {
    /// The scene simulator publishes the device's frames itself.
    Sim,
    /// `posebus-ndi` drives an NDI Combined API device over a serial line.
    Ndi(NdiDevice),
    /// `posebus-us` grabs video frames through OpenCV.
    Us(UsDevice),
    /// `posebus-imu` reads an Xsens MTi over a serial line (the Xbus protocol).
    Xsens(XsensDevice),
}

/// An Xsens MTi inertial measurement unit on a serial line, read by `posebus-imu`.
#[derive(Debug, Clone, PartialEq)]
pub struct XsensDevice {
    /// The serial device (`/dev/ttyUSB0`, or the link an emulator makes). A relative path is
    /// relative to [`runtime_dir`].
    pub port: PathBuf,
    /// The line rate the device is set to, bits per second (an MTi keeps its rate across
    /// power cycles; the driver opens the line at it and checks that the output fits).
    pub baud: u32,
    /// Also ask for the device's own orientation estimate (at rates up to 400 Hz).
    pub orientation: bool,
    /// How long the driver waits for an acknowledgement during configuration, and for the
    /// next sample while measuring (beyond its period), ns.
    pub reply_timeout_ns: u64,
    /// The driver's scheduling (default: `SCHED_FIFO` 60 and locked memory when permitted).
    pub realtime: RealtimeRequest,
}

/// A video source read by `posebus-us`.
#[derive(Debug, Clone, PartialEq)]
pub struct UsDevice {
    /// Where the frames come from.
    pub source: VideoSource,
    /// Frame width, pixels (asked of a V4L2 device; a file's frames must have it).
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// The pixel layout published (gray for B-mode ultrasound).
    pub format: PixelFormat,
    /// Pixel spacing (x, y), mm; 0 when not calibrated.
    pub spacing_mm: [f64; 2],
    /// The driver's scheduling (default: `SCHED_FIFO` 50 when permitted, so that grabbing
    /// keeps up with the source on a loaded host; memory is not locked, the frame pool is
    /// large).
    pub realtime: RealtimeRequest,
}

/// Where `posebus-us` reads frames.
#[derive(Debug, Clone, PartialEq)]
pub enum VideoSource {
    /// A V4L2 capture device (a USB frame grabber): `/dev/videoN`.
    V4l2(PathBuf),
    /// A video file played live at the device's `rate_hz` (a recorded session, or the
    /// simulator's water tank); `looped` restarts it at the end.
    File {
        /// The file (relative paths are relative to the deployment file).
        path: PathBuf,
        /// Play it again from the start when it ends.
        looped: bool,
    },
    /// Frames drawn by the driver itself (a moving test pattern with the frame number):
    /// exercises the whole path without a device or file.
    Synthetic,
}

/// Pixel layouts of published video frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
pub enum PixelFormat {
    /// 8-bit gray (`"gray"` in the file).
    #[serde(rename = "gray")]
    Gray8,
    /// 8-bit blue, green, red (`"bgr"` in the file).
    #[serde(rename = "bgr")]
    Bgr8,
}

impl PixelFormat {
    /// The schema's value ([`posebus_shm_schema::pixel_format`]).
    pub fn schema_value(self) -> u32 {
        match self {
            PixelFormat::Gray8 => posebus_shm_schema::pixel_format::GRAY8,
            PixelFormat::Bgr8 => posebus_shm_schema::pixel_format::BGR8,
        }
    }

    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Bgr8 => 3,
        }
    }
}

/// An NDI Combined API device (Polaris, Vega, Lyra, Aurora) on a serial line or over TCP.
#[derive(Debug, Clone, PartialEq)]
pub struct NdiDevice {
    /// Where the device is.
    pub link: NdiLink,
    /// How the driver polls.
    pub reply: NdiReply,
    /// Ask for each tool's marker positions (BX option 0x0008) where the device has them.
    pub marker_positions: bool,
    /// How long the driver waits for a reply, beyond the time the command and the reply's
    /// bytes take on the line, before it counts the device as silent, ns.
    pub reply_timeout_ns: u64,
    /// The driver's scheduling (default: `SCHED_FIFO` 60 and locked memory when
    /// permitted, so that polling keeps up with the device's frames on a loaded host).
    pub realtime: RealtimeRequest,
}

/// How the NDI driver reaches its device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NdiLink {
    /// A serial line (`port`, `baud` in the file).
    Serial {
        /// The serial device (`/dev/ttyUSB0`, or the link an emulator makes). A relative
        /// path is relative to [`runtime_dir`].
        port: PathBuf,
        /// The line rate the driver negotiates with `COMM`, bits per second.
        baud: u32,
    },
    /// A TCP connection (`host`, `tcp_port` in the file): a Polaris Vega or Lyra on
    /// Ethernet, or a serial device behind a serial-to-Ethernet adapter (no `COMM` is sent:
    /// the adapter sets the line rate).
    Tcp {
        /// A host name (`P9-12345.local`) or an address, resolved at each connection.
        host: String,
        /// The device's CAPI port (8765 on a Vega).
        port: u16,
    },
}

impl std::fmt::Display for NdiLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NdiLink::Serial { port, .. } => write!(f, "{}", port.display()),
            NdiLink::Tcp { host, port } => write!(f, "tcp {host}:{port}"),
        }
    }
}

/// The tracking command the NDI driver polls with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NdiReply {
    /// `BX`: binary, with marker positions.
    Bx,
    /// `TX`: text, transforms only (for firmware whose BX misbehaves).
    Tx,
    /// `BX2` polled: NDI's General Binary Format (Vega, Lyra: API revision G.003 and later;
    /// the driver falls back to `BX` on older firmware), one frame per frame type, with
    /// the device's time stamp.
    Bx2,
    /// `STREAM` of `BX2`: the device sends every frame unasked (same firmware as `bx2`;
    /// falls back to `BX` polling on older firmware).
    Stream,
}

/// Which device an emulator plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NdiModel {
    /// Polaris Spectra/Vicra: optical, 60 Hz.
    Polaris,
    /// Polaris Vega (ST, VT): optical, 60 Hz, serial or Ethernet.
    Vega,
    /// Polaris Vega XT: optical, up to 400 Hz, Ethernet.
    VegaXt,
    /// Polaris Lyra: optical, 60 Hz, Ethernet.
    Lyra,
    /// Aurora: electromagnetic, 40 Hz.
    Aurora,
}

impl NdiModel {
    /// The name in configuration files and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            NdiModel::Polaris => "polaris",
            NdiModel::Vega => "vega",
            NdiModel::VegaXt => "vega-xt",
            NdiModel::Lyra => "lyra",
            NdiModel::Aurora => "aurora",
        }
    }

    /// The model of a name.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "polaris" => Some(NdiModel::Polaris),
            "vega" => Some(NdiModel::Vega),
            "vega-xt" => Some(NdiModel::VegaXt),
            "lyra" => Some(NdiModel::Lyra),
            "aurora" => Some(NdiModel::Aurora),
            _ => None,
        }
    }

    /// What the model measures.
    pub fn kind(self) -> DeviceKind {
        match self {
            NdiModel::Polaris | NdiModel::Vega | NdiModel::VegaXt | NdiModel::Lyra => {
                DeviceKind::Optical
            }
            NdiModel::Aurora => DeviceKind::Em,
        }
    }

    /// The highest frame rate the model tracks at, Hz.
    pub fn max_rate_hz(self) -> f64 {
        match self {
            NdiModel::VegaXt => 400.0,
            NdiModel::Polaris | NdiModel::Vega | NdiModel::Lyra => 60.0,
            NdiModel::Aurora => 40.0,
        }
    }
}

/// Where a deployment's run-time files live (emulator links and monitor reports, by
/// default): the directory `posebus-<prefix>`, `<prefix>` being `POSEBUS_IPC_PREFIX` (or
/// `default`) so that deployments in different namespaces do not collide, in the first of
/// systemd's `RUNTIME_DIRECTORY` (a unit's `RuntimeDirectory=`), the user's
/// `XDG_RUNTIME_DIR` and the temporary directory. Whoever creates it makes it private
/// ([`posebus_rt::files::create_private_dir`]).
pub fn runtime_dir() -> PathBuf {
    let prefix = std::env::var("POSEBUS_IPC_PREFIX").unwrap_or_else(|_| "default".into());
    runtime_dir_for(&prefix)
}

/// [`runtime_dir`] of the namespace `prefix`.
pub fn runtime_dir_for(prefix: &str) -> PathBuf {
    runtime_base().join(format!("posebus-{prefix}"))
}

/// The folder run-time directories are made in (see [`runtime_dir`]).
fn runtime_base() -> PathBuf {
    let set = |variable: &str| {
        std::env::var_os(variable)
            .map(PathBuf::from)
            .filter(|p| p.is_absolute())
    };
    // RUNTIME_DIRECTORY may list several folders, separated by colons: the first.
    let unit = std::env::var("RUNTIME_DIRECTORY").ok().and_then(|dirs| {
        dirs.split(':')
            .next()
            .map(PathBuf::from)
            .filter(|p| p.is_absolute())
    });
    unit.or_else(|| set("XDG_RUNTIME_DIR"))
        .unwrap_or_else(std::env::temp_dir)
}

/// The device an emulator plays on its wire protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmulatedModel {
    /// An NDI Combined API tracker.
    Ndi(NdiModel),
    /// An Xsens MTi inertial measurement unit.
    Mti(MtiModel),
}

impl EmulatedModel {
    /// The name in configuration files and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ndi(model) => model.as_str(),
            Self::Mti(model) => model.as_str(),
        }
    }
}

/// The Xsens MTi an emulator plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MtiModel {
    /// MTi-300 (the MTi 100-series: strapdown outputs up to 400 Hz, high-rate outputs at
    /// 1000 Hz), with the error figures of its datasheet ([`ImuErrorModel::MTI_300`]).
    Mti300,
}

impl MtiModel {
    /// The name in configuration files and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Mti300 => "mti-300",
        }
    }

    /// The model of a name.
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "mti-300" => Some(Self::Mti300),
            _ => None,
        }
    }

    /// The product code the device reports (`ReqProductCode`).
    pub fn product_code(self) -> &'static str {
        match self {
            Self::Mti300 => "MTi-300-2A8G4",
        }
    }

    /// The error figures of its datasheet.
    pub fn errors(self) -> ImuErrorModel {
        match self {
            Self::Mti300 => ImuErrorModel::MTI_300,
        }
    }
}

/// How a simulated IMU errs, per sensor axis, one standard deviation.
///
/// The gyroscope and accelerometer each read `(1 + scale) * truth + bias + noise`: white
/// noise of the given density (its standard deviation per sample is the density times the
/// square root of the sample rate), a bias that starts at a random turn-on value and then
/// walks so that its spread over 100 s is the in-run bias instability, and a fixed scale
/// factor error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuErrorModel {
    /// Gyroscope noise density, rad/s per sqrt(Hz).
    pub gyro_noise_rad_s_rt_hz: f64,
    /// Gyroscope in-run bias instability, rad/s.
    pub gyro_bias_instability_rad_s: f64,
    /// Gyroscope turn-on bias, rad/s.
    pub gyro_turn_on_bias_rad_s: f64,
    /// Accelerometer noise density, mm/s^2 per sqrt(Hz).
    pub accel_noise_mm_s2_rt_hz: f64,
    /// Accelerometer in-run bias instability, mm/s^2.
    pub accel_bias_instability_mm_s2: f64,
    /// Accelerometer turn-on bias, mm/s^2.
    pub accel_turn_on_bias_mm_s2: f64,
    /// Scale factor error of both sensors (a fraction: 0.001 is 0.1 %).
    pub scale_factor: f64,
}

impl ImuErrorModel {
    /// No error at all (`errors = "none"`): the perfect IMU.
    pub const NONE: Self = Self {
        gyro_noise_rad_s_rt_hz: 0.0,
        gyro_bias_instability_rad_s: 0.0,
        gyro_turn_on_bias_rad_s: 0.0,
        accel_noise_mm_s2_rt_hz: 0.0,
        accel_bias_instability_mm_s2: 0.0,
        accel_turn_on_bias_mm_s2: 0.0,
        scale_factor: 0.0,
    };

    /// The MTi-300 (Movella datasheet, 2023): gyroscope 0.01 deg/s/sqrt(Hz) and 10 deg/h
    /// in-run bias stability, accelerometer 60 ug/sqrt(Hz) and 15 ug. The datasheet gives no
    /// turn-on bias or scale factor figure: 0.2 deg/s (Xsens quotes a gyroscope bias
    /// repeatability of 0.5 deg/s over a year for the series), 2 mg and 0.1 % are assumed.
    pub const MTI_300: Self = Self {
        gyro_noise_rad_s_rt_hz: 0.01 * std::f64::consts::PI / 180.0,
        gyro_bias_instability_rad_s: 10.0 / 3600.0 * std::f64::consts::PI / 180.0,
        gyro_turn_on_bias_rad_s: 0.2 * std::f64::consts::PI / 180.0,
        accel_noise_mm_s2_rt_hz: 60e-6 * posebus_shm_schema::STANDARD_GRAVITY_MM_S2,
        accel_bias_instability_mm_s2: 15e-6 * posebus_shm_schema::STANDARD_GRAVITY_MM_S2,
        accel_turn_on_bias_mm_s2: 2e-3 * posebus_shm_schema::STANDARD_GRAVITY_MM_S2,
        scale_factor: 1e-3,
    };
}

/// The simulated device model.
#[derive(Debug, Clone, PartialEq)]
pub struct SimDevice {
    /// Noise standard deviation per axis (optical: per marker; EM: coil position), mm.
    pub noise_mm: [f64; 3],
    /// Orientation noise standard deviation (EM), rad.
    pub noise_rad: f64,
    /// How much faster the device's frame clock runs than the host clock, ppm.
    pub clock_drift_ppm: f64,
    /// The device an emulator plays on the wire (`model` in the file; devices with
    /// `driver = "ndi"` or `driver = "xsens"`).
    pub emulate: Option<EmulatedModel>,
    /// How a simulated IMU errs (`errors = "datasheet"`, the default, or `"none"`); `None`
    /// for the other kinds.
    pub imu_errors: Option<ImuErrorModel>,
}

/// A tracked tool.
#[derive(Debug, Clone, PartialEq)]
pub struct Tool {
    /// Its name; its fused poses go to `posebus/fused/<name>`.
    pub name: String,
    /// The optical device that sees its markers; `None` for an EM-only tool (a needle or
    /// catheter with an EM sensor and no markers), fused from its EM sensor alone.
    pub optical_device: Option<String>,
    /// Marker positions in the tool frame, mm, in the order the device reports them:
    /// `markers_mm` in the file, or read from the tool definition (`rom`) when left out;
    /// when both are given they must agree within 0.05 mm. Empty for an EM-only tool.
    pub markers_mm: Vec<[f64; 3]>,
    /// Marker noise standard deviation the estimator assumes along each axis of the
    /// tracker's frame, mm (`marker_sigma_mm`: one number or `[x, y, z]`; default: its
    /// optical device's, else 0.25 mm). An optical tracker is least accurate along its
    /// viewing axis (z for NDI's Polaris and Vega).
    pub marker_sigma_mm: [f64; 3],
    /// The EM coil on the tool, if any.
    pub em: Option<ToolEm>,
    /// Its NDI tool definition file (passive tools; uploaded with `PVWR`). Without one the
    /// tool is wired (active tool, Aurora coil) and found by the device.
    pub rom: Option<PathBuf>,
    /// Who the tool must be on its optical device (`serial`, `port_location` in the file).
    pub identity: ToolIdentity,
    /// The tool's tip in the tool frame, mm (`tip_mm` in the file: the result of
    /// `posebus calibrate pivot`); `None` when not calibrated (the display then shows the
    /// tool's origin).
    pub tip_mm: Option<[f64; 3]>,
    /// How long its pose stays valid on EM data alone, without optical markers since
    /// (`em_only_valid_ms`), ns.
    pub em_only_valid_ns: u64,
    /// The IMU mounted on the tool (`imu_device`), if any.
    pub imu_device: Option<String>,
    /// Its calibration (`[tools.imu_calibration] file`, written by `posebus calibrate
    /// imu`), checked at load; `None` until calibrated.
    pub imu_calibration: Option<imu_calibration_file::ImuCalibration>,
    /// The tool it is navigated relative to (`reference = "patient"`): another tool of the
    /// deployment, whose frame the fusion also publishes this tool's pose in.
    pub reference: Option<String>,
    /// Its filter's motion model (`process_accel_mm_s2`, `process_angular_accel_deg_s2` in
    /// its table; default the engine's): a tool that rests (a patient reference, the EM
    /// field generator's tool) is averaged over longer with smaller values.
    pub process: Option<ProcessNoiseConfig>,
    /// The ultrasound image it carries, if it is a calibrated probe (`[tools.ultrasound]`).
    pub ultrasound: Option<ProbeImage>,
}

/// The image of an ultrasound probe (`[tools.ultrasound]`: `device`, `probe_from_image`): the
/// probe calibration placing the image in the probe's (marker) frame, as PLUS's
/// `ImageToProbe` without its scale. The image frame has its origin at the corner of pixel
/// (0, 0), x along the rows (columns increasing), y down the columns, z out of the image;
/// millimetres through the device's `spacing_mm`.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeImage {
    /// The ultrasound device whose frames it is.
    pub device: String,
    /// Image (mm) -> probe.
    pub probe_from_image: PoseConfig,
    /// The image's width and height, mm (the device's pixels times its spacing).
    pub size_mm: [f64; 2],
}

impl Tool {
    /// The service its fused poses are published on.
    pub fn service(&self) -> String {
        posebus_shm_schema::services::fused(&self.name)
    }

    /// Whether the tool is EM-only: no optical device, fused from its EM sensor.
    pub fn is_em_only(&self) -> bool {
        self.optical_device.is_none()
    }

    /// Whether its optical device is `device`.
    pub fn seen_by(&self, device: &str) -> bool {
        self.optical_device.as_deref() == Some(device)
    }
}

/// The EM coil on a tool.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolEm {
    /// The EM device.
    pub device: String,
    /// The coil's sensor name in that device's frames.
    pub sensor: String,
    /// A 5-DoF sensor (`em_dof = 5`: a single coil): its position and the direction of its
    /// z axis are measured, its roll about that axis is not.
    pub five_dof: bool,
    /// The OTS-EM calibration of the coil; without it the EM data cannot aid the filter.
    /// Always present for an EM-only tool (identities when the deployment has no optical
    /// device: its poses are then in the EM field generator's frame).
    pub calibration: Option<EmCalibration>,
    /// Who the coil must be (`em_serial`, `em_port_location` in the file).
    pub identity: ToolIdentity,
}

/// Who a tool on a device must be, as the device's `PHINF` reports it; the driver refuses
/// (does not publish) a port handle whose tool says otherwise, rather than publish one
/// tool's pose under another's name (a swapped cable).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ToolIdentity {
    /// The tool's serial number (8 hex digits, as `PHINF` option 0x0001 reports it).
    pub serial: Option<String>,
    /// The physical port (14 characters of `PHINF` option 0x0020: on a Vega the device's
    /// serial, system type, tool type, port number; on an Aurora the SCU serial, port and
    /// channel), compared without its trailing blanks.
    pub port_location: Option<String>,
}

impl ToolIdentity {
    /// Whether anything is required.
    pub fn is_required(&self) -> bool {
        self.serial.is_some() || self.port_location.is_some()
    }
}

/// The OTS-EM calibration of a tool's coil (the thesis' `A X = Y B`) and the noise the
/// filter assumes for the EM pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmCalibration {
    /// X: tool (marker frame) <- coil.
    pub tool_from_coil: PoseConfig,
    /// Y: optical tracker <- EM field generator (when `generator_relative`: the field
    /// generator's optical tool <- EM field generator).
    pub optical_from_em: PoseConfig,
    /// Whether `optical_from_em` is relative to the field generator's optical tool (its EM
    /// device has a `generator_tool`; `generator_from_em` in the file): the fusion then
    /// chains it with that tool's live pose.
    pub generator_relative: bool,
    /// EM position noise (per axis), mm.
    pub em_sigma_mm: f64,
    /// EM rotation noise (per axis), rad (`em_sigma_deg` in the file).
    pub em_sigma_rad: f64,
    /// Uncertainty of the calibration chain (per axis), mm.
    pub calibration_sigma_mm: f64,
    /// Uncertainty of the calibration chain (per axis), rad (`calibration_sigma_deg`).
    pub calibration_sigma_rad: f64,
}

/// A rigid transform given in the file as a position and a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PoseConfig {
    /// Translation, mm.
    pub position_mm: [f64; 3],
    /// Unit quaternion `(w, x, y, z)`.
    pub orientation_wxyz: [f64; 4],
}

impl PoseConfig {
    /// The identity.
    pub const IDENTITY: Self = Self {
        position_mm: [0.0; 3],
        orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };
}

/// The simulated scene: ground-truth motion, occlusions and EM field.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Seed of every random number in the scene (noise, random trajectories).
    pub seed: u64,
    /// Rate of the ground-truth channel, Hz.
    pub truth_rate_hz: f64,
    /// Pose of the EM field generator in the optical tracker frame (Y).
    pub optical_from_em: PoseConfig,
    /// A static EM distortion field, if any.
    pub distortion: Option<Distortion>,
    /// The motion of each simulated tool.
    pub tools: Vec<SceneTool>,
    /// When markers are hidden.
    pub occlusions: Vec<Occlusion>,
    /// When the optical tracker's base is moved (a bumped camera cart), in order.
    pub camera_moves: Vec<CameraMove>,
    /// When the EM field generator is moved (`[[scene.generator_moves]]`, the same keys as a
    /// camera move, in the generator's frame before the move): the coils' EM poses and the
    /// generator's own optical tool (an EM device's `generator_tool`) move with it.
    pub generator_moves: Vec<CameraMove>,
    /// The phantom the simulator writes at its start, if `[scene.phantom]` is present.
    pub phantom: Option<Phantom>,
}

/// `[scene.phantom]`: a synthetic phantom held by a reference tool. The simulator writes,
/// when it starts, its CT-like volume (MetaIO) with the landmarks visible as bright beads,
/// the landmarks as model points (`posebus register landmarks --model-points`), and a
/// registration of the volume to the reference made from the landmarks touched with
/// `registration_fle_mm` of noise (what a careful landmark registration gives), so a
/// display can show the tools in the image before anyone registers.
///
/// Relative paths are as for the display's image ([`DisplayImage`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Phantom {
    /// The reference tool holding it.
    pub reference: String,
    /// Where it is on the reference (the true registration): `p_reference =
    /// reference_from_model * p_model`.
    pub reference_from_model: PoseConfig,
    /// The voxel size, mm (default 1.5).
    pub spacing_mm: f64,
    /// The noise of each touched landmark of the simulated registration (per axis), mm.
    pub registration_fle_mm: f64,
    /// Where the volume goes (default `phantom.mha`).
    pub volume: PathBuf,
    /// Where the model points go (default `phantom-points.json`).
    pub model_points: PathBuf,
    /// Where the registration goes (default `phantom-registration.toml`).
    pub registration: PathBuf,
}

/// A move of the optical tracker in the room (`[[scene.camera_moves]]`): from `start_s` it
/// glides over `duration_s` by `position_mm` and `rotation_rad` (a rotation vector), both
/// in its frame before the move; later moves start from where the earlier ones left it.
/// The tools and the EM field generator stay where they are in the room, so every optical
/// pose moves, while a pose relative to a reference tool does not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMove {
    /// When the move starts, s after the simulation starts.
    pub start_s: f64,
    /// How long it takes, s (0: a jump).
    pub duration_s: f64,
    /// The translation, mm, in the tracker's frame before the move.
    pub position_mm: [f64; 3],
    /// The rotation vector, rad (`rotation_deg` in the file, degrees).
    pub rotation_rad: [f64; 3],
}

/// A static EM distortion: near a piece of metal the EM poses are shifted and rotated, with
/// a weight `exp(-|p - center|^2 / (2 radius^2))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distortion {
    /// Centre of the distortion, EM frame, mm.
    pub center_mm: [f64; 3],
    /// Its extent, mm.
    pub radius_mm: f64,
    /// Position offset at the centre, mm.
    pub offset_mm: [f64; 3],
    /// Rotation error at the centre (about the field's z axis), rad.
    pub rotation_rad: f64,
}

/// The thesis' trajectory classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrajectoryKind {
    /// Back and forth along a circular arc.
    Arcs,
    /// Around a circle.
    Circles,
    /// Back and forth along a smooth curve.
    CurveLines,
    /// Back and forth along a straight line.
    StraightLines,
    /// A figure eight.
    EightShaped,
    /// Smooth random motion (a seeded sum of sinusoids).
    Random,
    /// Around a rectangle, slowing at its corners.
    Rectangles,
    /// Along a sinusoid, back and forth.
    Sinusoids,
    /// Calibration stations: still at a varied pose for 60 % of each period, then a smooth
    /// move to the next (not one of the thesis' classes).
    Stations,
    /// Pivoting about the tool tip (`tip_mm`) held at the centre, sweeping a cone (for pivot
    /// calibration).
    Pivot,
    /// Sudden motion (an awake patient): still for half of each period, then a step to a
    /// constant velocity (reached in 20 ms) that carries the tool `amplitude_mm` along the
    /// tracker's x axis in a quarter period, a stop as sudden, and a smooth return.
    VelocityStep,
    /// A tremor: an oscillation of `amplitude_mm` and `rotation_amplitude_deg` at
    /// `1 / period_s` Hz about the centre (a physiological tremor is 4 to 12 Hz, a fraction
    /// of a millimetre to a few).
    Tremor,
}

impl TrajectoryKind {
    /// Every class with its name in the file.
    pub const ALL: [(Self, &'static str); 12] = [
        (Self::Arcs, "arcs"),
        (Self::Circles, "circles"),
        (Self::CurveLines, "curve-lines"),
        (Self::StraightLines, "straight-lines"),
        (Self::EightShaped, "eight-shaped"),
        (Self::Random, "random"),
        (Self::Rectangles, "rectangles"),
        (Self::Sinusoids, "sinusoids"),
        (Self::Stations, "stations"),
        (Self::Pivot, "pivot"),
        (Self::VelocityStep, "velocity-step"),
        (Self::Tremor, "tremor"),
    ];

    /// The name in the file.
    pub fn as_str(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(k, _)| *k == self)
            .map(|(_, n)| *n)
            .unwrap_or("?")
    }
}

/// The motion of one simulated tool.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneTool {
    /// The tool.
    pub tool: String,
    /// Its trajectory class.
    pub trajectory: TrajectoryKind,
    /// Duration of one cycle, s.
    pub period_s: f64,
    /// Size of the motion, mm.
    pub amplitude_mm: f64,
    /// Centre of the motion, optical tracker frame, mm.
    pub center_mm: [f64; 3],
    /// Amplitude of the tool's rotation about its mean orientation, rad.
    pub rotation_amplitude_rad: f64,
    /// Pose of the EM coil in the tool frame (X).
    pub tool_from_coil: PoseConfig,
    /// Pose of the IMU's sensor frame in the tool frame (where the simulator mounts it).
    pub tool_from_imu: PoseConfig,
    /// The tool tip in the tool frame, mm (the pivot point of the `pivot` trajectory).
    pub tip_mm: [f64; 3],
}

/// A scheduled occlusion of some markers of one tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occlusion {
    /// Index of the tool in [`Deployment::tools`].
    pub tool_index: usize,
    /// First start, s after the simulation starts.
    pub start_s: f64,
    /// How long the markers stay hidden, s.
    pub duration_s: f64,
    /// Repeat period, s (`None`: once).
    pub every_s: Option<f64>,
    /// Bit `i`: marker `i` is hidden.
    pub hidden_mask: u32,
}

impl Occlusion {
    /// Whether the occlusion is active `t_s` seconds after the simulation start.
    pub fn active_at(&self, t_s: f64) -> bool {
        if t_s < self.start_s {
            return false;
        }
        let since = t_s - self.start_s;
        let phase = match self.every_s {
            Some(every) => since % every,
            None => since,
        };
        phase < self.duration_s
    }
}

/// An example robot control loop.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotLoop {
    /// Its name (process and health channel).
    pub name: String,
    /// The tool whose pose it reads.
    pub tool: String,
    /// Its rate, Hz.
    pub rate_hz: f64,
    /// Offset of its deadlines after the engine's tick grid, ns (so it reads each pose just
    /// after the engine publishes it).
    pub phase_ns: u64,
    /// Real-time setup of its loop thread.
    pub realtime: RealtimeRequest,
    /// The provenance it acts on (`accept` in the file: `live`, `emulated`, `simulated`,
    /// `replay`; default `["live"]`), as `posebus_shm_schema::provenance` bits: a pose fused
    /// from anything else is never acted on.
    pub accept_provenance: u32,
}

/// The OpenIGTLink server (`posebus igtl`) that `posebus up` starts.
#[derive(Debug, Clone, PartialEq)]
pub struct IgtlServer {
    /// Address to listen on (default `127.0.0.1`).
    pub bind: String,
    /// TCP port (default 18944, OpenIGTLink's).
    pub port: u16,
    /// Messages per second to each client (default 60).
    pub rate_hz: f64,
    /// Clients served at once (default 16); more are closed on connection.
    pub max_clients: u32,
}

/// The Zenoh bridge (`posebus-bridge`) that `posebus up` starts, `[bridge]` in the file: it
/// exports this deployment's fused poses to other hosts and imports other deployments'.
#[derive(Debug, Clone, PartialEq)]
pub struct Bridge {
    /// Whether `posebus up` starts it (default true when the section is present).
    pub enabled: bool,
    /// This deployment's name on the network, the second level of its key expressions
    /// (`posebus/<name>/fused/<tool>`): letters, digits, `-` and `_`.
    pub name: String,
    /// Zenoh's session mode.
    pub mode: BridgeMode,
    /// Locators to listen on (default `tcp/127.0.0.1:7447`: this host only).
    pub listen: Vec<String>,
    /// Locators of peers or routers to connect to (retried until they answer).
    pub connect: Vec<String>,
    /// What is exported (default fused poses only).
    pub export: Vec<BridgeExport>,
    /// Remote deployments whose fused poses are republished here, on
    /// `posebus/remote/<deployment>/fused/<tool>`.
    pub import: Vec<String>,
    /// Clock exchanges per second with each imported deployment's bridge (default 20).
    pub clock_exchange_hz: f64,
}

/// Zenoh's session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BridgeMode {
    /// A peer: it listens and connects, and talks directly to the peers it finds.
    Peer,
    /// A client of a Zenoh router (`connect` names it).
    Client,
}

impl BridgeMode {
    /// Zenoh's name of the mode.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
        }
    }
}

/// A stream the bridge exports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BridgeExport {
    /// Every tool's fused poses (`posebus/<name>/fused/<tool>`).
    Fused,
    /// The fusion loop's statistics (`posebus/<name>/engine/stats`).
    Stats,
}

/// The navigation display (`posebus-display`), `[display]` in the file.
///
/// It draws three orthogonal views of the box `volume_min_mm`..`volume_max_mm` of the
/// tracker frame (default: about a Polaris Spectra's measurement volume).
#[derive(Debug, Clone, PartialEq)]
pub struct NavigationDisplay {
    /// Whether `posebus up` starts it (default true when the section is present).
    pub enabled: bool,
    /// Refresh rate, Hz (default 60: a common screen's rate).
    pub rate_hz: f64,
    /// A target point, mm: drawn in every view, with each tool tip's distance to it. In the
    /// image's frame when `image` is set (a target planned in the volume), else in the
    /// tracker frame.
    pub target_mm: Option<[f64; 3]>,
    /// The corner of the drawn volume with the smallest coordinates, tracker frame, mm.
    pub volume_min_mm: [f64; 3],
    /// The corner of the drawn volume with the largest coordinates, tracker frame, mm.
    pub volume_max_mm: [f64; 3],
    /// How much of each tip's recent path is drawn, s (default 1.5).
    pub trail_s: f64,
    /// The patient's image (`image`, `registration`, `window`, `level` in the file): the
    /// views then show its slices through the tool tip instead of the tracker volume.
    pub image: Option<DisplayImage>,
}

/// The image the navigation display shows the tools in.
///
/// Relative paths are relative to the deployment file's folder; the embedded default
/// deployment has none, and its relative paths are in the [`runtime_dir`] (where its
/// simulator writes the phantom).
#[derive(Debug, Clone, PartialEq)]
pub struct DisplayImage {
    /// The 3-D volume (MetaIO `.mha`/`.mhd` or NRRD `.nrrd`/`.nhdr`).
    pub volume: PathBuf,
    /// The registration file placing it in a reference tool's frame (what `posebus register
    /// landmarks --out` writes).
    pub registration: PathBuf,
    /// The width of the grey-level window (default: the volume's 1st to 99th percentile).
    pub window: Option<f64>,
    /// The value at the window's centre (default: the middle of that range).
    pub level: Option<f64>,
}

impl Default for NavigationDisplay {
    /// The settings of an empty `[display]` section.
    fn default() -> Self {
        Self {
            enabled: true,
            rate_hz: defaults::DISPLAY_RATE_HZ,
            target_mm: None,
            volume_min_mm: defaults::DISPLAY_VOLUME_MIN_MM,
            volume_max_mm: defaults::DISPLAY_VOLUME_MAX_MM,
            trail_s: defaults::DISPLAY_TRAIL_S,
            image: None,
        }
    }
}

/// The latency monitor that `posebus up` runs headless (`posebus monitor --report DIR`),
/// `[monitor]` in the file: it writes its report when the deployment stops.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencyMonitor {
    /// Whether `posebus up` starts it (default true when the section is present).
    pub enabled: bool,
    /// The folder that receives one report folder per run (`run-<unix seconds>-<pid>`, with
    /// `latency.json` and the plots); relative paths are relative to the deployment file's
    /// folder (default: `posebus-monitor` in the system's temporary folder).
    pub report_dir: PathBuf,
}

/// `[supervision]`: what `posebus up` does when a process ends or hangs. Every process is
/// restarted (after a backoff) unless it is named in `stop_on_exit`; a process that ended
/// with success on its own (the display's window closed) is left ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Supervision {
    /// A streaming process whose health has been silent this long is killed and restarted.
    pub hung_after_ns: u64,
    /// The first wait before a restart; doubled each time the restarted process ends within
    /// 10 s of its start (it keeps failing), up to `restart_backoff_max_ns`.
    pub restart_backoff_ns: u64,
    /// The longest wait before a restart.
    pub restart_backoff_max_ns: u64,
    /// The processes (as `posebus up` names them: `sim`, `ndi-<device>`, `us-<device>`,
    /// `fusion`, `igtl`, the robot loops' names, `recorder`, `monitor`, `display`) whose end
    /// stops the whole deployment instead.
    pub stop_on_exit: Vec<String>,
}

impl Default for Supervision {
    fn default() -> Self {
        Self {
            hung_after_ns: defaults::ns_from_ms(defaults::HUNG_AFTER_MS),
            restart_backoff_ns: defaults::ns_from_ms(defaults::RESTART_BACKOFF_MS),
            restart_backoff_max_ns: defaults::ns_from_ms(defaults::RESTART_BACKOFF_MAX_MS),
            stop_on_exit: Vec::new(),
        }
    }
}

/// The recorder `posebus up` runs (`[recorder]`): `posebus record --output-dir DIR`, one
/// MCAP file per start of the recorder.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorder {
    /// Whether `posebus up` starts it (default true when the section is present).
    pub enabled: bool,
    /// The folder of the recordings (`recording-<unix seconds>-<pid>.mcap`); relative paths
    /// are relative to the deployment file's folder.
    pub dir: PathBuf,
    /// Services to record (`*` matches anything); empty: every posebus service.
    pub services: Vec<String>,
    /// Chunk compression: `none`, `lz4` or `zstd` (default).
    pub compression: String,
}

/// A checked deployment.
#[derive(Debug, Clone, PartialEq)]
pub struct Deployment {
    /// Where it was read from.
    pub origin: String,
    /// The fusion engine.
    pub engine: Engine,
    /// The tracking devices.
    pub devices: Vec<Device>,
    /// The tracked tools.
    pub tools: Vec<Tool>,
    /// The simulated scene (required when a device is simulated).
    pub scene: Option<Scene>,
    /// The robot loops.
    pub robot_loops: Vec<RobotLoop>,
    /// The OpenIGTLink server, if the deployment runs one.
    pub igtl: Option<IgtlServer>,
    /// The Zenoh bridge, if the deployment has a `[bridge]` section.
    pub bridge: Option<Bridge>,
    /// The navigation display, if the deployment has a `[display]` section.
    pub display: Option<NavigationDisplay>,
    /// The headless latency monitor, if the deployment has a `[monitor]` section.
    pub monitor: Option<LatencyMonitor>,
    /// The recorder, if the deployment has a `[recorder]` section.
    pub recorder: Option<Recorder>,
    /// How `posebus up` supervises the processes.
    pub supervision: Supervision,
}

impl Deployment {
    /// Reads and checks a deployment file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file, line and column of the first problem.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Reads `path` if given, else the embedded default.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file, line and column of the first problem.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(path) => Self::load(path),
            None => Self::from_toml(DEFAULT_DEPLOYMENT, DEFAULT_ORIGIN),
        }
    }

    /// The device a driver process drives: `asked` (its `--device`), else the deployment's
    /// only device whose driver `drives` accepts.
    ///
    /// # Errors
    /// When nothing was asked and the deployment has none or several such devices: what to
    /// pass instead, for the process to print.
    pub fn driven_device(
        &self,
        asked: Option<&str>,
        drives: impl Fn(&Driver) -> bool,
    ) -> Result<String, String> {
        if let Some(name) = asked {
            return Ok(name.to_string());
        }
        let candidates: Vec<&str> = self
            .devices
            .iter()
            .filter(|d| drives(&d.driver))
            .map(|d| d.name.as_str())
            .collect();
        match candidates.as_slice() {
            [only] => Ok(only.to_string()),
            _ => Err(format!(
                "{} has {} devices for this driver: choose one with --device ({})",
                self.origin,
                candidates.len(),
                candidates.join(", ")
            )),
        }
    }

    /// Checks a deployment given as TOML text; `origin` names it in errors.
    ///
    /// # Errors
    /// [`ConfigError`] naming `origin`, line and column of the first problem.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let file: raw::File = parse_toml(text, origin)?;
        resolve::resolve(file, text, origin)
    }

    /// The embedded default deployment.
    ///
    /// # Panics
    /// Never: a unit test checks that the embedded file resolves.
    pub fn embedded_default() -> Self {
        Self::from_toml(DEFAULT_DEPLOYMENT, DEFAULT_ORIGIN)
            .expect("the embedded default deployment is valid")
    }

    /// The device named `name`.
    pub fn device(&self, name: &str) -> Option<&Device> {
        self.devices.iter().find(|d| d.name == name)
    }

    /// The tool named `name`.
    pub fn tool(&self, name: &str) -> Option<&Tool> {
        self.tools.iter().find(|t| t.name == name)
    }

    /// Whether the simulator publishes any device's frames directly.
    pub fn has_simulated_devices(&self) -> bool {
        self.devices.iter().any(|d| matches!(d.driver, Driver::Sim))
    }

    /// The devices the simulator emulates on their wire protocol, with the model it plays.
    pub fn emulated_devices(&self) -> impl Iterator<Item = (&Device, EmulatedModel)> {
        self.devices
            .iter()
            .filter_map(|d| Some((d, d.sim.as_ref()?.emulate?)))
            .filter(|(d, _)| matches!(d.driver, Driver::Ndi(_) | Driver::Xsens(_)))
    }
}

/// Parses TOML text into `T`; a syntax error, unknown key or wrong type is a
/// [`ConfigError::At`] naming `origin`, line and column.
pub(crate) fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    origin: &str,
) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| {
        let (line, column) = e
            .span()
            .map(|s| line_column(text, s.start))
            .unwrap_or((1, 1));
        ConfigError::At {
            origin: origin.to_string(),
            line,
            column,
            message: e.message().trim().to_string(),
        }
    })
}

/// Reads and parses a TOML file into `T` ([`parse_toml`]; an unreadable file is a
/// [`ConfigError::Io`]).
pub(crate) fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: origin.clone(),
        source,
    })?;
    parse_toml(&text, &origin)
}

/// 1-based line and column (in characters) of byte `offset` in `text`.
pub(crate) fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map(|i| i + 1).unwrap_or(0);
    (line, before[line_start..].chars().count() + 1)
}

#[cfg(test)]
mod tests;
