//! The driver process's acquisition loop: connect (with back-off), configure, then turn
//! every `MTData2` message into an `ImuSample` and publish it; on a lost line, a silent
//! device or a stream of garbage, report it on the health channel and start over with a
//! full re-initialization.
//!
//! Times: a sample's measurement time is its device time (the 10 kHz sample time) mapped
//! to the host clock by the frame clock, fitted on the packet counter with the sample time
//! as the device's own witness (as a tracker's frame counter and BX2 frame time), minus
//! the device's latency. A message's arrival is when its first byte left the device: the
//! read's time minus the bytes behind it on the line.

use std::time::Duration;

use anyhow::Context as _;
use hdrhistogram::Histogram;
use posebus_config::{Deployment, Device, Driver, XsensDevice};
use posebus_math::frame_clock::FrameClock;
use posebus_rt::Shutdown;
use posebus_shm_schema::{HealthState, ImuSample, Name, Stamp, clock, imu_flags, provenance};
use posebus_transport::{HealthReporter, Node, Publisher};
use posebus_xbus::mid;
use posebus_xbus::mtdata2::{self, Mtdata2};
use serde::Serialize;
use tracing::{debug, info, warn};

use crate::clock::{CounterUnwrap, DriftMeter, TICKS_PER_S};
use crate::line::Line;
use crate::session::{Identity, Session, SessionConfig, SessionError};

/// Back-off between connection attempts.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);
/// Consecutive messages that cannot be used (bad checksum, malformed, not finite) after
/// which the session is restarted.
const MAX_BAD_MESSAGES: u32 = 200;
/// Status word bits: clipping of an accelerometer or gyroscope axis, or any sensor.
const STATUS_CLIPPING: u32 = 0b11_1111 << 8 | 1 << 19;
/// Samples in the frame clock's window: a second at 1 kHz, 2.5 s at 400 Hz, 10 s at 100 Hz
/// (a tracker's 128 frames would span only 128 ms at 1 kHz, too short for its lower envelope
/// to outlast a host stall).
const CLOCK_WINDOW: usize = 1024;
/// Metres to millimetres.
const MM_PER_M: f64 = 1e3;

/// What a run did (printed as JSON on exit with `--summary`).
#[derive(Debug, Default, Clone, Serialize)]
pub struct Summary {
    /// The device.
    pub device: String,
    /// Who the device of the last session was.
    pub identity: Identity,
    /// Seconds of measuring.
    pub streaming_s: f64,
    /// Samples published.
    pub samples_published: u64,
    /// Samples published per second of measuring.
    pub rate_hz: f64,
    /// Samples the packet counter says were sent and never received.
    pub samples_missed: u64,
    /// Messages whose checksum failed.
    pub checksum_failures: u64,
    /// Bytes skipped while looking for a message start (noise, garbled messages).
    pub skipped_bytes: u64,
    /// Messages announcing a length beyond the protocol's limit.
    pub oversized: u64,
    /// `MTData2` messages refused: malformed, values not finite, items missing, or a
    /// sample that failed validation.
    pub rejected_samples: u64,
    /// Error messages from the device while measuring.
    pub device_errors: u64,
    /// Of those, data overflows (the line is too slow for the output).
    pub data_overflows: u64,
    /// Sessions started after the first.
    pub reconnects: u64,
    /// Frame clock restarts (counter reset, time jump).
    pub clock_restarts: u64,
    /// Of those, because the packet counter and the sample time disagreed.
    pub clock_disagreements: u64,
    /// Samples that arrived long after they were taken (stamped by the device's clock).
    pub samples_waited: u64,
    /// How much faster the device's clock ran than the host's over the last session, ppm
    /// (from the lower envelope of the arrivals; 0 until two seconds are in).
    pub device_clock_drift_ppm: f64,
    /// Median time from a message's arrival to its sample being published, us.
    pub receive_to_publish_us_p50: f64,
    /// 99th percentile of the same, us.
    pub receive_to_publish_us_p99: f64,
    /// The line rate.
    pub baud: u32,
    /// The port.
    pub link: String,
}

/// The driver of one MTi.
pub struct ImuDriver {
    device: Device,
    xsens: XsensDevice,
    session_config: SessionConfig,
    device_name: Name,
    publisher: Publisher<ImuSample>,
    health: HealthReporter,
    clock: FrameClock<CLOCK_WINDOW>,
    unwrap: CounterUnwrap,
    last_counter: Option<u64>,
    drift: DriftMeter,
    summary: Summary,
    latency_ns: Histogram<u64>,
    provenance: u32,
    sample: Box<ImuSample>,
}

/// The health channel name of the driver of `device`.
pub fn process_name(device: &str) -> String {
    format!("imu-{device}")
}

impl ImuDriver {
    /// Prepares the driver of deployment device `name`: its channel and health.
    ///
    /// # Errors
    /// When the device is not an Xsens device of the deployment, or a channel cannot be
    /// opened.
    pub fn open(node: &Node, deployment: &Deployment, name: &str) -> anyhow::Result<Self> {
        let device = deployment
            .device(name)
            .with_context(|| format!("no device {name:?} in {}", deployment.origin))?
            .clone();
        let Driver::Xsens(xsens) = &device.driver else {
            anyhow::bail!("device {name:?} does not have driver = \"xsens\"");
        };
        let xsens = xsens.clone();
        let publisher = Publisher::open(node, &device.service())?;
        let health = HealthReporter::open(node, &process_name(name))?;
        let emulated = device.sim.as_ref().is_some_and(|s| s.emulate.is_some());
        let period_ns = 1e9 / device.rate_hz;
        let mut sample = Box::new(ImuSample::EMPTY);
        sample.device = Name::new(name).context("device name")?;
        Ok(Self {
            session_config: SessionConfig {
                rate_hz: device.rate_hz as u16,
                orientation: xsens.orientation,
                reply_timeout_ns: xsens.reply_timeout_ns,
            },
            device_name: sample.device,
            summary: Summary {
                device: name.to_string(),
                ..Summary::default()
            },
            provenance: if emulated {
                provenance::EMULATED
            } else {
                provenance::LIVE
            },
            device,
            xsens,
            publisher,
            health,
            clock: FrameClock::new(period_ns),
            unwrap: CounterUnwrap::default(),
            last_counter: None,
            drift: DriftMeter::default(),
            latency_ns: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds"),
            sample,
        })
    }

    /// Applies the device's real-time scheduling request to the calling thread (logged when
    /// refused); keep the result alive while running.
    pub fn apply_realtime(&self) -> posebus_rt::realtime::RealtimeSetup {
        posebus_rt::realtime::apply(&self.xsens.realtime)
    }

    /// Connects, measures and reconnects until `shutdown` or `until_ns`.
    pub fn run(&mut self, shutdown: &Shutdown, until_ns: Option<u64>) -> Summary {
        let mut backoff = BACKOFF_MIN;
        let mut sessions = 0u64;
        let over = |shutdown: &Shutdown| {
            shutdown.requested() || until_ns.is_some_and(|end| clock::now_ns() >= end)
        };
        while !over(shutdown) {
            let state = if sessions == 0 {
                HealthState::Connecting
            } else {
                HealthState::Reconnecting
            };
            let port = self.xsens.port.display().to_string();
            self.health.set_state(state, &format!("opening {port}"));
            let mut session = match self.connect() {
                Ok(session) => session,
                Err(e) => {
                    warn!("{}: {e}", self.device.name);
                    self.health.counters().errors += 1;
                    self.health.set_state(state, &e.to_string());
                    self.health.tick(clock::now_ns());
                    sleep_unless(shutdown, backoff);
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    continue;
                }
            };
            if sessions > 0 {
                self.summary.reconnects += 1;
                self.health.counters().reconnects += 1;
            }
            sessions += 1;
            backoff = BACKOFF_MIN;
            self.summary.identity = session.identity.clone();
            self.summary.baud = session.line.baud();
            self.summary.link = session.line.describe();
            info!(
                product = session.identity.product_code,
                id = session.identity.device_id,
                firmware = session.identity.firmware,
                rate_hz = self.device.rate_hz,
                "measuring"
            );
            let detail = format!(
                "{} {} at {} Hz, {} baud",
                session.identity.product_code,
                session.identity.device_id,
                self.device.rate_hz,
                session.line.baud()
            );
            self.health.set_state(HealthState::Streaming, &detail);
            self.clock.reset();
            self.unwrap.reset();
            self.last_counter = None;
            self.drift.reset();
            let why = self.stream(&mut session, shutdown, until_ns);
            self.count_decoder(&session.line);
            match why {
                None => {
                    // Leave the device in configuration, as a host that is done does.
                    let _ = session.line.send(mid::GO_TO_CONFIG, &[]);
                    break;
                }
                Some(reason) => {
                    warn!("{}: {reason}; re-initializing", self.device.name);
                    self.health.counters().errors += 1;
                    self.health.set_state(HealthState::Faulted, &reason);
                }
            }
        }
        self.health
            .set_state(HealthState::Stopping, "shutting down");
        self.finish_summary()
    }

    /// Opens the port and runs the handshake (one attempt).
    ///
    /// # Errors
    /// [`SessionError`].
    pub fn connect(&self) -> Result<Session, SessionError> {
        let line = Line::open(&self.xsens.port, self.xsens.baud)?;
        Session::start(line, &self.session_config)
    }

    /// Reads and publishes until stopped (`None`) or until the session must be restarted
    /// (`Some(why)`).
    fn stream(
        &mut self,
        session: &mut Session,
        shutdown: &Shutdown,
        until_ns: Option<u64>,
    ) -> Option<String> {
        let started = clock::now_ns();
        let silent_after_ns = self.xsens.reply_timeout_ns + (1e9 / self.device.rate_hz) as u64;
        let mut last_sample_ns = started;
        let mut bad_in_a_row = 0;
        let result = loop {
            let now = clock::now_ns();
            if shutdown.requested() || until_ns.is_some_and(|end| now >= end) {
                break None;
            }
            self.health.tick(now);
            if now > last_sample_ns + silent_after_ns {
                break Some(format!(
                    "the device is silent (no sample for {} ms)",
                    (now - last_sample_ns) / 1_000_000
                ));
            }
            match session.line.fill(Duration::from_millis(5)) {
                Ok(_) => {}
                Err(e) => break Some(e.to_string()),
            }
            let byte_time_ns = session.line.byte_time_ns();
            let read_at = session.line.read_at_ns;
            // Bytes still in the decoder after a message: they crossed the line after it.
            while let Some(message) = session.line.decoder.next_message() {
                let (message_id, data_len) = (message.mid, message.data.len());
                match message_id {
                    mid::MT_DATA2 => {
                        let decoded = mtdata2::decode(message.data);
                        let behind = session.line.decoder.pending();
                        let message_bytes = posebus_xbus::output::message_bytes(data_len);
                        // When the message's first byte left the device.
                        let sent_ns = read_at.saturating_sub(
                            ((behind + message_bytes) as f64 * byte_time_ns) as u64,
                        );
                        let published = match decoded {
                            Ok(m) => self.handle(&m, sent_ns, read_at),
                            Err(e) => {
                                debug!("MTData2 refused: {e}");
                                false
                            }
                        };
                        if published {
                            bad_in_a_row = 0;
                            last_sample_ns = clock::now_ns();
                        } else {
                            bad_in_a_row += 1;
                            self.summary.rejected_samples += 1;
                            self.health.counters().rejected += 1;
                        }
                    }
                    mid::ERROR => {
                        let code = message.data.first().copied().unwrap_or(0);
                        self.summary.device_errors += 1;
                        self.health.counters().errors += 1;
                        if code == mid::ERROR_DATA_OVERFLOW {
                            self.summary.data_overflows += 1;
                            self.health.set_state(
                                HealthState::Streaming,
                                "data overflow: the device drops samples (the line is too slow)",
                            );
                        }
                        warn!("device error {code}: {}", mid::error_name(code));
                    }
                    _ => {}
                }
            }
            if bad_in_a_row >= MAX_BAD_MESSAGES {
                break Some(format!("{bad_in_a_row} unusable messages in a row"));
            }
        };
        self.summary.streaming_s += (clock::now_ns() - started) as f64 * 1e-9;
        result
    }

    /// Stamps, fills and publishes one decoded sample. Allocation-free.
    fn handle(&mut self, m: &Mtdata2, sent_ns: u64, read_at_ns: u64) -> bool {
        let (Some(raw_counter), Some(raw_time)) = (m.packet_counter, m.sample_time_fine) else {
            return false;
        };
        let counter = self.unwrap.counter(raw_counter);
        let ticks = self.unwrap.sample_time(raw_time);
        let device_ns = ticks * (1_000_000_000 / TICKS_PER_S);
        if let Some(last) = self.last_counter {
            if counter <= last {
                // A repeated or older packet: not a new sample.
                return false;
            }
            self.summary.samples_missed += counter - last - 1;
        }
        self.last_counter = Some(counter);
        let filtered = self.clock.filter_timed(counter as u32, device_ns, sent_ns);
        let t_host = filtered.t_ns;
        self.drift.add(device_ns, sent_ns);
        if let Some(ppm) = self.drift.ppm() {
            self.summary.device_clock_drift_ppm = ppm;
        }
        let s = &mut *self.sample;
        *s = ImuSample::EMPTY;
        s.device = self.device_name;
        s.stamp = Stamp {
            seq: 0,
            t_meas_ns: t_host.saturating_sub(self.device.latency_ns).max(1),
            t_arrival_ns: read_at_ns,
            t_publish_ns: 0,
            device_frame: counter,
            provenance: self.provenance,
            reserved: 0,
        };
        s.device_time_ns = device_ns;
        let mut flags = 0;
        let (rate, high_rate) = match (m.rate_of_turn, m.rate_of_turn_hr) {
            (Some(w), _) => (Some(w), false),
            (None, Some(w)) => (Some(w), true),
            (None, None) => (None, false),
        };
        if let Some(w) = rate {
            s.angular_velocity_rad_s = w;
            flags |= imu_flags::RATE_VALID;
        }
        if let Some(a) = m.acceleration.or(m.acceleration_hr) {
            s.specific_force_mm_s2 = a.map(|v| v * MM_PER_M);
            flags |= imu_flags::ACCELERATION_VALID;
        }
        if high_rate {
            flags |= imu_flags::HIGH_RATE;
        }
        if let (Some(q), Some(v)) = (m.delta_q, m.delta_v) {
            s.delta_q_wxyz = q;
            s.delta_v_mm_s = v.map(|x| x * MM_PER_M);
            flags |= imu_flags::DELTA_VALID;
        }
        if let Some(q) = m.quaternion {
            s.orientation_wxyz = q;
            flags |= imu_flags::ORIENTATION_VALID;
        }
        if let Some(status) = m.status_word {
            s.status_word = status;
            if status & STATUS_CLIPPING != 0 {
                flags |= imu_flags::CLIPPED;
            }
        }
        s.flags = flags;
        // Checked as a consumer will check it (the publisher sets the publish time, which
        // comes after the arrival).
        s.stamp.t_publish_ns = read_at_ns;
        if flags & imu_flags::RATE_VALID == 0 || s.validate().is_err() {
            return false;
        }
        match self.publisher.publish(s) {
            Ok(_) => {
                self.summary.samples_published += 1;
                self.health.counters().published += 1;
                let _ = self
                    .latency_ns
                    .record(clock::now_ns().saturating_sub(read_at_ns).max(1));
                true
            }
            Err(e) => {
                warn!("cannot publish a sample: {e}");
                self.health.counters().errors += 1;
                false
            }
        }
    }

    /// Adds a finished session's decoder counters to the summary.
    fn count_decoder(&mut self, line: &Line) {
        let c = line.decoder.counters();
        self.summary.checksum_failures += c.checksum_failures;
        self.summary.skipped_bytes += c.skipped_bytes;
        self.summary.oversized += c.oversized;
    }

    fn finish_summary(&mut self) -> Summary {
        let mut summary = self.summary.clone();
        summary.clock_restarts = self.clock.restarts();
        summary.clock_disagreements = self.clock.disagreements();
        summary.samples_waited = self.clock.waited();
        if summary.streaming_s > 0.0 {
            summary.rate_hz = summary.samples_published as f64 / summary.streaming_s;
        }
        if !self.latency_ns.is_empty() {
            summary.receive_to_publish_us_p50 = self.latency_ns.value_at_quantile(0.5) as f64 / 1e3;
            summary.receive_to_publish_us_p99 =
                self.latency_ns.value_at_quantile(0.99) as f64 / 1e3;
        }
        info!(
            published = summary.samples_published,
            rate_hz = format_args!("{:.1}", summary.rate_hz),
            missed = summary.samples_missed,
            checksum_failures = summary.checksum_failures,
            reconnects = summary.reconnects,
            "driver stopped"
        );
        summary
    }
}

fn sleep_unless(shutdown: &Shutdown, duration: Duration) {
    let end = clock::now_ns() + duration.as_nanos() as u64;
    let _ = clock::sleep_until_ns(end, || shutdown.requested());
}
