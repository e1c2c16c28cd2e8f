//! Every default of the deployment file, in one place: the value a key takes when the file
//! does not give it. The filter's tuning defaults belong to the math
//! ([`posebus_math::tool_filter::defaults`], re-exported here as [`filter`]); the default
//! deployment file (`default.toml`) documents them all.

pub use posebus_math::tool_filter::defaults as filter;

/// `[engine.imu]`: how the fusion models a tool's IMU, and when an IMU-aided pose is valid.
/// The sensor figures are the MTi-300's datasheet (Movella, 2023), the class of device the
/// emulator plays.
pub mod imu {
    /// `gyro_noise_deg_s_rt_hz`: gyroscope noise density, degrees/s per sqrt(Hz).
    pub const GYRO_NOISE_DEG_S_RT_HZ: f64 = 0.01;
    /// `accel_noise_ug_rt_hz`: accelerometer noise density, micro-g per sqrt(Hz).
    pub const ACCEL_NOISE_UG_RT_HZ: f64 = 60.0;
    /// `gyro_bias_instability_deg_h`: in-run bias stability, degrees/h.
    pub const GYRO_BIAS_INSTABILITY_DEG_H: f64 = 10.0;
    /// `accel_bias_instability_ug`: in-run bias stability, micro-g.
    pub const ACCEL_BIAS_INSTABILITY_UG: f64 = 15.0;
    /// `gyro_bias_sigma_deg_s`: the gyroscope bias's uncertainty when the filter starts
    /// (the turn-on repeatability), degrees/s.
    pub const GYRO_BIAS_SIGMA_DEG_S: f64 = 0.5;
    /// `accel_bias_sigma_mg`: the accelerometer bias's, milli-g.
    pub const ACCEL_BIAS_SIGMA_MG: f64 = 5.0;
    /// `scale_factor`: the sensors' scale-factor error (relative), which turns into bias
    /// change as the tool turns.
    pub const SCALE_FACTOR: f64 = 1e-3;
    /// `timeout_ms`: an IMU sample older than this no longer drives the pose, ms.
    pub const TIMEOUT_MS: f64 = 20.0;
    /// `valid_error_mm`: an IMU-aided pose is valid while three standard deviations of its
    /// position error (along the worst direction) are within this, mm.
    pub const VALID_ERROR_MM: f64 = 2.0;
    /// `valid_error_deg`: and three standard deviations of its orientation error within
    /// this, degrees.
    pub const VALID_ERROR_DEG: f64 = 1.0;
    /// The time over which the in-run bias stability is taken as the bias walk's spread, s
    /// (the same convention as the simulator's error model).
    pub const BIAS_INSTABILITY_TIME_S: f64 = 100.0;
}

/// `engine.rate_hz`: the fusion loop's rate, Hz.
pub const ENGINE_RATE_HZ: f64 = 1000.0;
/// `engine.valid_for_ms`: K, how long after its newest measurement a pose stays valid, ms.
pub const VALID_FOR_MS: f64 = 50.0;
/// `engine.stats_rate_hz`: the statistics channel's rate, Hz.
pub const STATS_RATE_HZ: f64 = 10.0;
/// `engine.process_accel_mm_s2`: linear process noise, mm/s^2 per sqrt(Hz).
pub const PROCESS_ACCEL_MM_S2: f64 = 300.0;
/// `engine.process_angular_accel_deg_s2`: angular process noise, degrees/s^2 per sqrt(Hz).
pub const PROCESS_ANGULAR_ACCEL_DEG_S2: f64 = 30.0;

/// `devices[].rate_hz` of an optical tracker, Hz.
pub const OPTICAL_RATE_HZ: f64 = 60.0;
/// `devices[].rate_hz` of an EM tracker, Hz.
pub const EM_RATE_HZ: f64 = 40.0;
/// `devices[].rate_hz` of a video device, Hz.
pub const VIDEO_RATE_HZ: f64 = 25.0;
/// `devices[].latency_ms`: frame to reply, ms.
pub const DEVICE_LATENCY_MS: f64 = 0.0;
/// A device is lost (silent) when its newest frame is older than its latency plus this
/// many frame periods: a few missed frames, not one late frame.
pub const SILENT_AFTER_FRAME_PERIODS: f64 = 5.0;
/// How long a tool's pose stays valid on EM data alone (markers hidden or the optical device
/// lost), ms: twice the longest occlusion the thesis validated SF on (10 samples at 20 Hz,
/// 0.5 s, translation error below 2.1 mm); beyond it the optical-EM discrepancy learnt
/// before the occlusion is not known to hold.
pub const EM_ONLY_VALID_MS: f64 = 1000.0;
/// `posebus up` kills and restarts a streaming process whose health reports (one a second)
/// have been missing this long, ms.
pub const HUNG_AFTER_MS: f64 = 3000.0;
/// The first wait before a restart, ms; doubled on every restart that follows quickly.
pub const RESTART_BACKOFF_MS: f64 = 250.0;
/// The longest wait before a restart, ms.
pub const RESTART_BACKOFF_MAX_MS: f64 = 8000.0;

/// `devices[].sim.noise_mm` of a simulated optical tracker (per marker and axis), mm.
pub const SIM_OPTICAL_NOISE_MM: [f64; 3] = [0.25; 3];
/// `devices[].sim.noise_mm` of a simulated EM tracker (coil position, per axis), mm.
pub const SIM_EM_NOISE_MM: [f64; 3] = [0.5; 3];
/// `devices[].sim.noise_deg`: a simulated EM tracker's orientation noise, degrees.
pub const SIM_NOISE_DEG: f64 = 0.3;
/// `devices[].sim.clock_drift_ppm`: how much faster a simulated device's clock runs, ppm.
pub const SIM_CLOCK_DRIFT_PPM: f64 = 0.0;

/// `devices[].us.width`, pixels (PAL).
pub const VIDEO_WIDTH: u32 = 720;
/// `devices[].us.height`, pixels (PAL).
pub const VIDEO_HEIGHT: u32 = 576;
/// `devices[].us.realtime.fifo_priority` when the table is absent.
pub const VIDEO_FIFO_PRIORITY: i32 = 50;

/// `devices[].ndi.baud`: the line rate negotiated with `COMM`, bit/s.
pub const NDI_BAUD: u32 = 115_200;
/// `devices[].ndi.tcp_port`: the CAPI port of a Polaris Vega or Lyra.
pub const NDI_TCP_PORT: u16 = 8765;
/// `devices[].ndi.reply_timeout_ms`: how long a reply may keep the driver waiting beyond its
/// wire time, ms.
pub const NDI_REPLY_TIMEOUT_MS: f64 = 500.0;
/// `devices[].ndi.marker_positions`: BX asks for every marker's position.
pub const NDI_MARKER_POSITIONS: bool = true;
/// `devices[].ndi.realtime.fifo_priority` when the table is absent.
pub const NDI_FIFO_PRIORITY: i32 = 60;

/// `devices[].rate_hz` of an IMU, Hz (the MTi 100-series' highest strapdown rate).
pub const IMU_RATE_HZ: f64 = 400.0;
/// `devices[].xsens.baud`: the line rate an MTi is set to, bit/s (the highest standard
/// RS-232 rate; an MTi leaves the factory at 115200, which carries 100 Hz only).
pub const XSENS_BAUD: u32 = 921_600;
/// `devices[].xsens.reply_timeout_ms`: how long an acknowledgement, or the next sample
/// beyond its period, may keep the driver waiting, ms.
pub const XSENS_REPLY_TIMEOUT_MS: f64 = 500.0;

/// `tools[].marker_sigma_mm`: marker noise per axis, mm.
pub const MARKER_SIGMA_MM: f64 = 0.25;
/// `tools[].em_calibration.em_sigma_mm`: EM position noise per axis, mm.
pub const EM_SIGMA_MM: f64 = 0.5;
/// `tools[].em_calibration.em_sigma_deg`: EM rotation noise per axis, degrees.
pub const EM_SIGMA_DEG: f64 = 0.3;
/// `tools[].em_calibration.calibration_sigma_mm` of an inline calibration (a calibration
/// file's residual sets it otherwise), mm.
pub const CALIBRATION_SIGMA_MM: f64 = 0.3;
/// `tools[].em_calibration.calibration_sigma_deg` of an inline calibration, degrees.
pub const CALIBRATION_SIGMA_DEG: f64 = 0.2;

/// `robot_loops[].rate_hz`, Hz.
pub const ROBOT_LOOP_RATE_HZ: f64 = 1000.0;
/// `robot_loops[].phase_us`: how long after the engine's tick the robot loop reads, us.
pub const ROBOT_LOOP_PHASE_US: f64 = 250.0;

/// `igtl.bind`: the OpenIGTLink server's address (loopback only).
pub const IGTL_BIND: &str = "127.0.0.1";
/// `igtl.port`: OpenIGTLink's registered port.
pub const IGTL_PORT: u16 = 18944;
/// `igtl.rate_hz`, Hz.
pub const IGTL_RATE_HZ: f64 = 60.0;
/// `igtl.max_clients`: a navigation room's viewers with room to spare; each client costs a
/// copy of every tick's messages.
pub const IGTL_MAX_CLIENTS: u32 = 16;

/// `bridge.listen`: Zenoh's registered port, on this host only (another host is reached
/// only when the deployment says so).
pub const BRIDGE_LISTEN: &str = "tcp/127.0.0.1:7447";
/// `bridge.clock_exchange_hz`: four-timestamp clock exchanges per second with each imported
/// deployment (a few hundred bytes a second; 60 s of them estimate the drift).
pub const BRIDGE_CLOCK_EXCHANGE_HZ: f64 = 20.0;

/// `display.rate_hz`, Hz.
pub const DISPLAY_RATE_HZ: f64 = 60.0;
/// `display.volume_min_mm`: the corner of the drawn volume nearest the camera, tracker frame.
pub const DISPLAY_VOLUME_MIN_MM: [f64; 3] = [-500.0, -500.0, -2400.0];
/// `display.volume_max_mm`.
pub const DISPLAY_VOLUME_MAX_MM: [f64; 3] = [500.0, 500.0, -950.0];
/// `display.trail_s`: how much of the tip's path is drawn, s.
pub const DISPLAY_TRAIL_S: f64 = 1.5;
/// The simulated phantom's voxel size, mm.
pub const PHANTOM_SPACING_MM: f64 = 1.5;
/// The noise of each landmark touched for the simulated phantom's registration (per axis),
/// mm: a careful touch with a calibrated stylus.
pub const PHANTOM_FLE_MM: f64 = 0.35;

/// `scene.seed`.
pub const SCENE_SEED: u64 = 1;
/// `scene.truth_rate_hz`, Hz.
pub const SCENE_TRUTH_RATE_HZ: f64 = 1000.0;
/// `scene.optical_from_em.position_mm`: the field generator 1.2 m in front of the camera.
pub const SCENE_OPTICAL_FROM_EM_MM: [f64; 3] = [0.0, 0.0, -1200.0];
/// `scene.tools[].period_s`, s.
pub const SCENE_PERIOD_S: f64 = 8.0;
/// `scene.tools[].amplitude_mm`, mm.
pub const SCENE_AMPLITUDE_MM: f64 = 100.0;
/// `scene.tools[].center_mm`, tracker frame.
pub const SCENE_CENTER_MM: [f64; 3] = [0.0, 0.0, -1500.0];
/// `scene.tools[].rotation_amplitude_deg`, degrees.
pub const SCENE_ROTATION_AMPLITUDE_DEG: f64 = 15.0;
/// `scene.tools[].tool_from_coil.position_mm`: where the simulated coil sits on the tool (an
/// EM-only tool's frame is its sensor's: the identity).
pub const SCENE_TOOL_FROM_COIL_MM: [f64; 3] = [0.0, 20.0, -10.0];
/// `scene.tools[].tip_mm`, tool frame.
pub const SCENE_TIP_MM: [f64; 3] = [0.0, -100.0, 0.0];

/// Milliseconds of the file as nanoseconds, rounded to the nearest (the one conversion every
/// `_ms` key goes through).
pub fn ns_from_ms(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}

/// How long a simulated camera move takes by default, s (a cart pushed by hand).
pub const SCENE_CAMERA_MOVE_S: f64 = 0.5;
