//! The emulated MTi: its configuration and measurement states, the messages it answers and
//! the `MTData2` samples it sends, from the scene's IMU readings.
//!
//! Like an MTi 100-series it keeps its output configuration and line rate (a power cycle
//! does not reset them), starts measuring at power-up with what it was last configured for,
//! goes to configuration on `GoToConfig` from either state, takes a new baud rate at the
//! next reset, and answers what it does not know with an error message. Its sample clock
//! runs `clock_drift_ppm` fast: a sample's 10 kHz sample time and packet counter advance
//! exactly, its host time by the drifting period.

use posebus_config::MtiModel;
use posebus_scene::Scene;
use posebus_xbus::frame;
use posebus_xbus::mid;
use posebus_xbus::mtdata2::{self, Mtdata2, id};
use posebus_xbus::output::{self, HIGH_RATE_HZ, MAX_RATE, OutputSetting, STRAPDOWN_BASE_HZ};

/// Error code: the message is not valid in this state or not implemented.
const ERROR_INVALID_MESSAGE: u8 = 0x04;
/// Error code: a parameter is out of range.
const ERROR_INVALID_PARAMETER: u8 = 0x21;
/// Ticks of the 10 kHz sample time in one second.
const TICKS_PER_S: u32 = 10_000;
/// The 10 kHz sample time of the 100-series wraps after a day.
pub const SAMPLE_TIME_WRAP: u32 = 864_000_000;
/// How long after power-up (or a reset) the device starts measuring unless a
/// `WakeUpAck` keeps it in configuration, ns.
const WAKE_UP_WINDOW_NS: u64 = 500_000_000;
/// Time from a sample to its message leaving the device (processing), ns.
const PROCESSING_NS: u64 = 1_000_000;

/// Where an emulated MTi starts its counters, and how its clock runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MtiClock {
    /// The first packet counter (to exercise its 16-bit wrap).
    pub counter_start: u16,
    /// The first 10 kHz sample time (to exercise its wrap after a day).
    pub time_start: u32,
    /// How much faster the device's clock runs than the host's, ppm.
    pub drift_ppm: f64,
}

/// The device's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Powered up or reset: sends `WakeUp`, measures after the window.
    WakingUp { since_ns: u64 },
    /// Configuration: answers requests, sends no data.
    Config,
    /// Measurement: sends `MTData2` at the configured rate.
    Measurement,
}

/// What the emulator counts of the device.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct MtiCounters {
    /// Messages received.
    pub messages: u64,
    /// Error messages sent.
    pub errors: u64,
    /// Samples sent.
    pub samples: u64,
    /// Samples the device dropped because the line could not carry them (data overflow).
    pub overflowed: u64,
}

/// An emulated MTi on one scene device.
pub struct EmulatedMti {
    model: MtiModel,
    scene_device: usize,
    state: State,
    /// The stored output configuration.
    outputs: Vec<OutputSetting>,
    /// Messages per second of the stored configuration (0: nothing to send).
    rate_hz: u32,
    /// The line rate the device is at, and the one it takes at the next reset.
    baud: u32,
    pending_baud: Option<u32>,
    clock: MtiClock,
    /// Host time of sample 0, ns, and the scene's time zero.
    t0_ns: u64,
    scene_t0_ns: u64,
    /// The next sample's index since `t0_ns` (it fixes the counter and the sample time).
    next_sample: u64,
    /// Whether the stored outputs fit the line (else the device reports data overflow).
    overflow_reported: bool,
    /// What it counted.
    pub counters: MtiCounters,
    scratch: Vec<u8>,
}

/// The output configuration of an MTi fresh from the factory: orientation, counter and
/// sample time at 100 Hz.
fn factory_outputs() -> Vec<OutputSetting> {
    vec![
        OutputSetting {
            data_id: id::PACKET_COUNTER,
            rate_hz: MAX_RATE,
        },
        OutputSetting {
            data_id: id::SAMPLE_TIME_FINE,
            rate_hz: MAX_RATE,
        },
        OutputSetting {
            data_id: id::QUATERNION,
            rate_hz: 100,
        },
    ]
}

/// Whether the device can produce `setting`, and the message rate it sets.
fn supported(setting: &OutputSetting) -> Option<Option<u32>> {
    // float32, ENU only: what this emulator writes.
    if setting.data_id & 0x000F != 0 {
        return None;
    }
    match setting.data_id {
        id::PACKET_COUNTER | id::SAMPLE_TIME_FINE | id::STATUS_WORD => {
            (setting.rate_hz == MAX_RATE).then_some(None)
        }
        id::RATE_OF_TURN_HR | id::ACCELERATION_HR => {
            (setting.rate_hz == HIGH_RATE_HZ).then_some(Some(u32::from(HIGH_RATE_HZ)))
        }
        id::RATE_OF_TURN | id::ACCELERATION | id::DELTA_Q | id::DELTA_V | id::QUATERNION => {
            let rate = setting.rate_hz;
            (rate > 0 && rate != MAX_RATE && STRAPDOWN_BASE_HZ.is_multiple_of(rate))
                .then_some(Some(u32::from(rate)))
        }
        _ => None,
    }
}

impl EmulatedMti {
    /// A device powered up at `now_ns` on scene device `scene_device`, at `baud`.
    pub fn new(
        model: MtiModel,
        scene_device: usize,
        baud: u32,
        clock: MtiClock,
        now_ns: u64,
        scene_t0_ns: u64,
    ) -> Self {
        let mut device = Self {
            model,
            scene_device,
            state: State::WakingUp { since_ns: now_ns },
            outputs: Vec::new(),
            rate_hz: 0,
            baud,
            pending_baud: None,
            clock,
            t0_ns: now_ns,
            scene_t0_ns,
            next_sample: 0,
            overflow_reported: false,
            counters: MtiCounters::default(),
            scratch: Vec::with_capacity(256),
        };
        device.store_outputs(factory_outputs());
        device
    }

    /// The line rate the device is at.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// Whether it sends samples now.
    pub fn measuring(&self) -> bool {
        self.state == State::Measurement && self.rate_hz > 0
    }

    /// The period between two samples in host time, ns.
    fn period_ns(&self) -> f64 {
        1e9 / f64::from(self.rate_hz.max(1)) / (1.0 + self.clock.drift_ppm * 1e-6)
    }

    /// When sample `k` was taken, host ns.
    fn sample_time_ns(&self, k: u64) -> u64 {
        self.t0_ns + (k as f64 * self.period_ns()) as u64
    }

    /// When the next sample's message is due to leave, host ns (`u64::MAX` when idle).
    pub fn next_due_ns(&self) -> u64 {
        if !self.measuring() {
            return u64::MAX;
        }
        self.sample_time_ns(self.next_sample) + PROCESSING_NS
    }

    fn store_outputs(&mut self, outputs: Vec<OutputSetting>) {
        self.rate_hz = outputs
            .iter()
            .filter_map(|s| supported(s).flatten())
            .max()
            .unwrap_or(0);
        self.outputs = outputs;
        self.overflow_reported = false;
    }

    fn reply(&mut self, message_id: u8, data: &[u8], out: &mut Vec<u8>) {
        frame::encode(message_id, data, out);
    }

    fn error(&mut self, code: u8, out: &mut Vec<u8>) {
        self.counters.errors += 1;
        self.reply(mid::ERROR, &[code], out);
    }

    /// Starts measuring at `now_ns`: the sample clock restarts where the counters left off.
    fn start_measuring(&mut self, now_ns: u64) {
        // Keep the counters running: the next sample continues them, taken a period on.
        let k = self.next_sample;
        let (counter, time) = self.counters_of(k);
        self.clock.counter_start = counter;
        self.clock.time_start = time;
        self.next_sample = 0;
        self.t0_ns = now_ns + self.period_ns() as u64;
        self.state = State::Measurement;
    }

    /// The packet counter and sample time of sample `k`.
    fn counters_of(&self, k: u64) -> (u16, u32) {
        let counter = (u64::from(self.clock.counter_start) + k) as u16;
        let ticks_per_sample = u64::from(TICKS_PER_S / self.rate_hz.max(1));
        let time =
            (u64::from(self.clock.time_start) + k * ticks_per_sample) % u64::from(SAMPLE_TIME_WRAP);
        (counter, time as u32)
    }

    /// Answers one message from the host; appends the reply to `out`.
    pub fn handle(&mut self, message: &frame::Message<'_>, now_ns: u64, out: &mut Vec<u8>) {
        self.counters.messages += 1;
        let (message_id, data) = (message.mid, message.data);
        let in_config = self.state == State::Config;
        match message_id {
            mid::GO_TO_CONFIG => {
                self.state = State::Config;
                self.reply(mid::GO_TO_CONFIG_ACK, &[], out);
            }
            mid::WAKE_UP_ACK => {
                if matches!(self.state, State::WakingUp { .. }) {
                    self.state = State::Config;
                }
            }
            mid::RESET => {
                self.reply(mid::RESET_ACK, &[], out);
                if let Some(baud) = self.pending_baud.take() {
                    self.baud = baud;
                }
                self.state = State::WakingUp { since_ns: now_ns };
                // The wake-up goes out at the (new) rate: the runner queues it after the ack.
                self.reply(mid::WAKE_UP, &[], out);
            }
            _ if !in_config => self.error(ERROR_INVALID_MESSAGE, out),
            mid::GO_TO_MEASUREMENT => {
                self.reply(mid::GO_TO_MEASUREMENT_ACK, &[], out);
                self.start_measuring(now_ns);
            }
            mid::REQ_DID => self.reply(mid::DEVICE_ID, &0x0360_1A2Bu32.to_be_bytes(), out),
            mid::REQ_PRODUCT_CODE => {
                let code = self.model.product_code().as_bytes().to_vec();
                self.reply(mid::PRODUCT_CODE, &code, out);
            }
            mid::REQ_FW_REV => {
                // Major, minor, revision, then a build number and an SVN revision.
                let mut rev = vec![1, 8, 2];
                rev.extend_from_slice(&41u32.to_be_bytes());
                rev.extend_from_slice(&86_913u32.to_be_bytes());
                self.reply(mid::FIRMWARE_REV, &rev, out);
            }
            mid::SET_BAUDRATE if data.is_empty() => {
                let code = output::baud_code(self.baud).unwrap_or(0xFF);
                self.reply(mid::SET_BAUDRATE_ACK, &[code], out);
            }
            mid::SET_BAUDRATE => match output::baud_of_code(data[0]) {
                Some(baud) if data.len() == 1 => {
                    self.pending_baud = Some(baud);
                    self.reply(mid::SET_BAUDRATE_ACK, &[], out);
                }
                _ => self.error(ERROR_INVALID_PARAMETER, out),
            },
            mid::SET_OUTPUT_CONFIGURATION if data.is_empty() => {
                self.scratch.clear();
                output::encode(&self.outputs, &mut self.scratch);
                let bytes = std::mem::take(&mut self.scratch);
                self.reply(mid::OUTPUT_CONFIGURATION, &bytes, out);
                self.scratch = bytes;
            }
            mid::SET_OUTPUT_CONFIGURATION => match output::decode(data) {
                Ok(settings)
                    if settings.len() <= 32 && settings.iter().all(|s| supported(s).is_some()) =>
                {
                    let rates: Vec<u32> = settings
                        .iter()
                        .filter_map(|s| supported(s).flatten())
                        .collect();
                    // One message rate: every output at it, as posebus asks.
                    if rates.windows(2).any(|w| w[0] != w[1]) {
                        self.error(ERROR_INVALID_PARAMETER, out);
                    } else {
                        self.store_outputs(settings);
                        self.reply(mid::OUTPUT_CONFIGURATION, data, out);
                    }
                }
                _ => self.error(ERROR_INVALID_PARAMETER, out),
            },
            _ => self.error(ERROR_INVALID_MESSAGE, out),
        }
    }

    /// What the device sends unasked by `now_ns`: its wake-up's end, and every sample whose
    /// message is due. `line_free` says whether the line has room (a full line: the sample
    /// is dropped, and the device reports a data overflow once).
    pub fn due(&mut self, scene: &mut Scene, now_ns: u64, line_free: bool, out: &mut Vec<u8>) {
        if let State::WakingUp { since_ns } = self.state
            && now_ns >= since_ns + WAKE_UP_WINDOW_NS
        {
            self.start_measuring(now_ns);
        }
        if !self.measuring() {
            return;
        }
        let interval_s = 1.0 / f64::from(self.rate_hz);
        while self.next_due_ns() <= now_ns {
            let k = self.next_sample;
            self.next_sample += 1;
            if !line_free {
                self.counters.overflowed += 1;
                if !self.overflow_reported {
                    self.overflow_reported = true;
                    self.error(mid::ERROR_DATA_OVERFLOW, out);
                }
                continue;
            }
            let taken_ns = self.sample_time_ns(k);
            let t_s = taken_ns.saturating_sub(self.scene_t0_ns) as f64 * 1e-9;
            let (counter, time) = self.counters_of(k);
            let sample = self.sample(scene, t_s, interval_s, counter, time);
            self.scratch.clear();
            mtdata2::encode(&sample, &mut self.scratch);
            let bytes = std::mem::take(&mut self.scratch);
            frame::encode(mid::MT_DATA2, &bytes, out);
            self.scratch = bytes;
            self.counters.samples += 1;
        }
    }

    /// The configured items of one sample.
    fn sample(
        &mut self,
        scene: &mut Scene,
        t_s: f64,
        interval_s: f64,
        counter: u16,
        time: u32,
    ) -> Mtdata2 {
        let reading = scene.measure_imu(self.scene_device, t_s, interval_s);
        let mut sample = Mtdata2::default();
        let mut status = 0b11; // self-test passed, filter valid
        let to_si = 1e-3; // mm to m
        for setting in &self.outputs {
            match setting.data_id {
                id::PACKET_COUNTER => sample.packet_counter = Some(counter),
                id::SAMPLE_TIME_FINE => sample.sample_time_fine = Some(time),
                id::STATUS_WORD => {}
                _ => {
                    // A tool the scene does not move: the unit lies still, level.
                    let Some(r) = &reading else {
                        status &= !0b10;
                        still(&mut sample, setting.data_id, interval_s);
                        continue;
                    };
                    let rate = r.angular_velocity_rad_s.into();
                    let force = (r.specific_force_mm_s2 * to_si).into();
                    match setting.data_id {
                        id::RATE_OF_TURN => sample.rate_of_turn = Some(rate),
                        id::RATE_OF_TURN_HR => sample.rate_of_turn_hr = Some(rate),
                        id::ACCELERATION => sample.acceleration = Some(force),
                        id::ACCELERATION_HR => sample.acceleration_hr = Some(force),
                        id::DELTA_Q => sample.delta_q = Some(wxyz(&r.delta_q)),
                        id::DELTA_V => sample.delta_v = Some((r.delta_v_mm_s * to_si).into()),
                        id::QUATERNION => sample.quaternion = Some(wxyz(&r.tracker_from_imu)),
                        _ => {}
                    }
                }
            }
        }
        if self.outputs.iter().any(|s| s.data_id == id::STATUS_WORD) {
            sample.status_word = Some(status);
        }
        sample
    }
}

fn wxyz(q: &nalgebra::UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// What a still, level unit reads for item `data_id` (z up, m/s^2).
fn still(sample: &mut Mtdata2, data_id: u16, interval_s: f64) {
    let g = posebus_shm_schema::STANDARD_GRAVITY_MM_S2 * 1e-3;
    match data_id {
        id::RATE_OF_TURN => sample.rate_of_turn = Some([0.0; 3]),
        id::RATE_OF_TURN_HR => sample.rate_of_turn_hr = Some([0.0; 3]),
        id::ACCELERATION => sample.acceleration = Some([0.0, 0.0, g]),
        id::ACCELERATION_HR => sample.acceleration_hr = Some([0.0, 0.0, g]),
        id::DELTA_Q | id::QUATERNION => {
            let q = Some([1.0, 0.0, 0.0, 0.0]);
            if data_id == id::DELTA_Q {
                sample.delta_q = q;
            } else {
                sample.quaternion = q;
            }
        }
        id::DELTA_V => sample.delta_v = Some([0.0, 0.0, g * interval_s]),
        _ => {}
    }
}
