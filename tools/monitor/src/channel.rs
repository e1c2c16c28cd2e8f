//! The channels the monitor watches: which ones a deployment has, what kind each is (from
//! its iceoryx2 type name, so channels found later in the live service list are known too),
//! and the per-channel accumulation of what its samples show.

use std::collections::BTreeMap;

use posebus_config::{Deployment, Driver};
use posebus_shm_schema::services;
use posebus_shm_schema::{EngineStats, Health, PeerClock, peer_clock_flags, status};
use posebus_transport::{AnyReceived, AnySubscriber, Node, TransportError};

use crate::drift::DriftEstimator;
use crate::liveness::{self, ChannelState, Observed};
use crate::stats::{Distribution, Intervals, Timeline, frame_gap};

pub use posebus_shm_schema::services::ChannelKind;

/// A channel the deployment says should exist.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpectedChannel {
    /// Its service name.
    pub service: String,
    /// What it carries.
    pub kind: ChannelKind,
    /// The rate it should have, Hz.
    pub rate_hz: f64,
    /// The nominal frame period of the device's counter, for the drift estimate, ns.
    pub frame_period_ns: Option<f64>,
}

/// How often a process reports its health (see `posebus_transport::HEALTH_PERIOD_NS`).
const HEALTH_RATE_HZ: f64 = 1e9 / posebus_transport::HEALTH_PERIOD_NS as f64;

/// The health channels' process names of a deployment, as `posebus up` starts them.
pub fn processes(d: &Deployment) -> Vec<String> {
    let mut names = Vec::new();
    if d.has_simulated_devices() || d.emulated_devices().next().is_some() {
        names.push("sim".to_string());
    }
    for device in &d.devices {
        match device.driver {
            Driver::Ndi(_) => names.push(format!("ndi-{}", device.name)),
            Driver::Us(_) => names.push(format!("us-{}", device.name)),
            Driver::Xsens(_) => names.push(format!("imu-{}", device.name)),
            Driver::Sim => {}
        }
    }
    names.push("fusion".to_string());
    if d.igtl.is_some() {
        names.push("igtl".to_string());
    }
    if d.bridge.as_ref().is_some_and(|b| b.enabled) {
        names.push("bridge".to_string());
    }
    names.extend(d.robot_loops.iter().map(|r| r.name.clone()));
    if d.recorder.as_ref().is_some_and(|r| r.enabled) {
        names.push("recorder".to_string());
    }
    names
}

/// Every channel of a deployment with its configured rate.
pub fn expected_channels(d: &Deployment) -> Vec<ExpectedChannel> {
    let mut out = Vec::new();
    for device in &d.devices {
        let kind = device.kind.channel_kind();
        out.push(ExpectedChannel {
            service: device.service(),
            kind,
            rate_hz: device.rate_hz,
            frame_period_ns: Some(1e9 / device.rate_hz),
        });
    }
    let engine_hz = 1e9 / d.engine.period_ns as f64;
    for tool in &d.tools {
        out.push(ExpectedChannel {
            service: tool.service(),
            kind: ChannelKind::Fused,
            rate_hz: engine_hz,
            frame_period_ns: None,
        });
    }
    out.push(ExpectedChannel {
        service: services::ENGINE_STATS.to_string(),
        kind: ChannelKind::EngineStats,
        rate_hz: 1e9 / d.engine.stats_period_ns as f64,
        frame_period_ns: None,
    });
    if let Some(scene) = &d.scene
        && (d.has_simulated_devices() || d.emulated_devices().next().is_some())
    {
        out.push(ExpectedChannel {
            service: services::SIM_TRUTH.to_string(),
            kind: ChannelKind::Truth,
            rate_hz: scene.truth_rate_hz,
            // The simulator's step counter ticks on the host clock itself.
            frame_period_ns: Some(1e9 / scene.truth_rate_hz),
        });
    }
    for bridge in d.bridge.iter().filter(|b| b.enabled) {
        for peer in &bridge.import {
            out.push(ExpectedChannel {
                service: services::remote_clock(peer),
                kind: ChannelKind::PeerClock,
                rate_hz: bridge.clock_exchange_hz,
                frame_period_ns: None,
            });
        }
    }
    for process in processes(d) {
        out.push(ExpectedChannel {
            service: services::health(&process),
            kind: ChannelKind::Health,
            rate_hz: HEALTH_RATE_HZ,
            frame_period_ns: None,
        });
    }
    out
}

/// What one received sample shows, whatever its type.
#[derive(Debug, Clone, Copy)]
pub struct Observation {
    /// Sequence number.
    pub seq: u64,
    /// Measurement time (0: none).
    pub t_meas_ns: u64,
    /// Arrival time at the driver (0: none).
    pub t_arrival_ns: u64,
    /// Publish time.
    pub t_publish_ns: u64,
    /// Device frame counter (0: none).
    pub device_frame: u64,
}

/// Per-sample details of the kinds that have them.
enum Detail {
    None,
    Fused { valid: bool, status: u32 },
    Health(Box<Health>),
    Stats(Box<EngineStats>),
    PeerClock(Box<PeerClock>),
}

fn stamped(s: &posebus_shm_schema::Stamp) -> Observation {
    Observation {
        seq: s.seq,
        t_meas_ns: s.t_meas_ns,
        t_arrival_ns: s.t_arrival_ns,
        t_publish_ns: s.t_publish_ns,
        device_frame: s.device_frame,
    }
}

fn own(seq: u64, t_publish_ns: u64, t_meas_ns: u64) -> Observation {
    Observation {
        seq,
        t_meas_ns,
        t_arrival_ns: 0,
        t_publish_ns,
        device_frame: 0,
    }
}

/// The next sample of `port`, if any (receive errors end the drain; they are counted).
fn next(port: &mut AnySubscriber) -> Result<Option<(Observation, Detail)>, ()> {
    let received = port.receive().map_err(|_| ())?;
    Ok(received.map(|r| match r {
        AnyReceived::Optical(f) => (stamped(&f.stamp), Detail::None),
        AnyReceived::Em(f) => (stamped(&f.stamp), Detail::None),
        AnyReceived::Imu(s) => (stamped(&s.stamp), Detail::None),
        AnyReceived::Truth(f) => (stamped(&f.stamp), Detail::None),
        AnyReceived::Ultrasound(f) => (stamped(&f.user_header().stamp), Detail::None),
        AnyReceived::Fused(p) => (
            own(p.seq, p.t_publish_ns, p.t_meas_ns),
            Detail::Fused {
                valid: p.valid == 1,
                status: p.status,
            },
        ),
        AnyReceived::EngineStats(st) => (
            own(st.seq, st.t_publish_ns, 0),
            Detail::Stats(Box::new(*st)),
        ),
        AnyReceived::Health(h) => (own(h.seq, h.t_publish_ns, 0), Detail::Health(Box::new(*h))),
        AnyReceived::PeerClock(c) => (
            own(c.seq, c.t_publish_ns, 0),
            Detail::PeerClock(Box::new(*c)),
        ),
    }))
}

/// How the monitor learns of a channel's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReceiveMode {
    /// It sleeps on the channel's event service and drains at each wake-up: the publish to
    /// receive latency is the wake-up latency.
    Event,
    /// It drains the channel at every poll (high-rate channels, so the monitor does not
    /// wake once per sample nor make the publisher pay a wake-up per sample): the publish to
    /// receive latency includes up to one poll interval.
    Poll,
}

impl ReceiveMode {
    /// Lower-case name, as in the report.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::Poll => "poll",
        }
    }
}

/// The newest health report of a process.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HealthSummary {
    /// The process name.
    pub process: String,
    /// Its state.
    pub state: String,
    /// Its free-text detail.
    pub detail: String,
    /// Its process id.
    pub pid: u32,
    /// Samples it says it has published.
    pub published: u64,
    /// Errors it recovered from.
    pub errors: u64,
    /// Reconnections.
    pub reconnects: u64,
}

/// The newest estimate of a remote deployment's clock (a bridge's import).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PeerClockSummary {
    /// The remote deployment.
    pub peer: String,
    /// Remote minus local clock, ms.
    pub offset_ms: f64,
    /// The hard bound on the offset's error, ms.
    pub offset_bound_ms: f64,
    /// The offset's standard deviation, ms.
    pub offset_sigma_ms: f64,
    /// The remote clock's drift, ms per minute (`None` until the exchanges span long enough).
    pub drift_ms_per_min: Option<f64>,
    /// Its standard deviation, ms per minute.
    pub drift_sigma_ms_per_min: Option<f64>,
    /// The hard bound on its error, ms per minute.
    pub drift_bound_ms_per_min: Option<f64>,
    /// The fastest round trip, ms.
    pub min_round_trip_ms: f64,
    /// Exchanges answered, and lost.
    pub exchanges: u64,
    /// Exchanges that got no answer.
    pub lost_exchanges: u64,
    /// Whether imported stamps are translated (enough exchanges).
    pub synchronized: bool,
    /// Whether the peer stopped answering.
    pub peer_lost: bool,
}

impl PeerClockSummary {
    fn of(c: &PeerClock) -> Self {
        let drift = c.flags & peer_clock_flags::DRIFT_ESTIMATED != 0;
        Self {
            peer: c.peer.as_str().unwrap_or("?").to_string(),
            offset_ms: c.offset_ns as f64 * 1e-6,
            offset_bound_ms: c.offset_bound_ns as f64 * 1e-6,
            offset_sigma_ms: c.offset_sigma_ns * 1e-6,
            drift_ms_per_min: drift.then_some(c.drift_ms_per_min),
            drift_sigma_ms_per_min: drift.then_some(c.drift_sigma_ms_per_min),
            drift_bound_ms_per_min: drift.then_some(c.drift_bound_ms_per_min),
            min_round_trip_ms: c.min_round_trip_ns as f64 * 1e-6,
            exchanges: c.exchanges,
            lost_exchanges: c.lost_exchanges,
            synchronized: c.is_synchronized(),
            peer_lost: c.flags & peer_clock_flags::PEER_LOST != 0,
        }
    }
}

/// One watched channel and everything measured on it.
pub struct Channel {
    /// Service name.
    pub service: String,
    /// What it carries.
    pub kind: ChannelKind,
    /// The deployment's rate, when the deployment lists it.
    pub expected_rate_hz: Option<f64>,
    /// How samples are received.
    pub mode: ReceiveMode,
    port: Option<AnySubscriber>,
    /// Why the channel could not be opened, if it could not.
    pub open_error: Option<String>,
    /// When the monitor subscribed, ns.
    pub subscribed_ns: Option<u64>,
    /// Samples received.
    pub samples: u64,
    /// Receive time of the first sample, ns.
    pub first_ns: Option<u64>,
    /// Receive time of the newest sample, ns.
    pub last_ns: Option<u64>,
    /// The first and newest samples' own stamps (what the intervals are taken over), ns: the
    /// rate is counted over these, so neither the history a late joiner receives at once nor
    /// the monitor's own scheduling under load shortens the span.
    pub stamp_span_ns: Option<(u64, u64)>,
    /// Inter-arrival intervals (driver arrival times for measurements, publish times
    /// otherwise).
    pub intervals: Intervals,
    /// Measurement to publish (measurements and fused poses).
    pub meas_to_publish: Distribution,
    /// Publish to receive by the monitor.
    pub publish_to_receive: Distribution,
    /// Measurement to receive (fused poses: end to end through the whole pipeline).
    pub end_to_end: Distribution,
    /// Per-bin samples and main latency.
    pub timeline: Timeline,
    /// The clock drift estimate (devices with a nominal period).
    pub drift: Option<DriftEstimator>,
    /// Frames missing in the device frame counter (frames the driver never got).
    pub device_frame_gaps: u64,
    last_device_frame: Option<u64>,
    last_restarts: u64,
    /// Drains that emptied a full queue: samples may have been dropped by this monitor's own
    /// queue (they show in `lost` too).
    pub queue_full_drains: u64,
    /// Receive errors from iceoryx2.
    pub receive_errors: u64,
    /// Samples published before the monitor subscribed (the channel's history): counted in
    /// the rate, left out of the latencies.
    pub history_samples: u64,
    /// Fused poses: how many were valid.
    pub fused_valid: u64,
    /// Fused poses: counts per status bit name.
    pub fused_status: BTreeMap<&'static str, u64>,
    /// Health channels: the newest report.
    pub health: Option<HealthSummary>,
    /// Remote clock channels: the newest estimate.
    pub peer_clock: Option<PeerClockSummary>,
    /// Engine statistics received in the newest drain (taken by the monitor).
    pub stats_received: Vec<Box<EngineStats>>,
    /// The liveness now.
    pub state: ChannelState,
    batch: Vec<(Observation, Detail, bool)>,
    /// Name of a dead node attached to the channel, if iceoryx2 reports one.
    pub dead_node: Option<String>,
    /// Publishers attached at the newest check.
    pub publishers: usize,
}

impl Channel {
    /// A channel not opened yet.
    pub fn new(
        service: &str,
        kind: ChannelKind,
        expected: Option<&ExpectedChannel>,
        start_ns: u64,
        bin_ns: u64,
        event_max_rate_hz: f64,
    ) -> Self {
        let rate = expected.map(|e| e.rate_hz);
        let mode = match rate {
            Some(r) if r <= event_max_rate_hz => ReceiveMode::Event,
            // Channels the deployment does not describe may be fast: poll them.
            _ if matches!(
                kind,
                ChannelKind::Health | ChannelKind::EngineStats | ChannelKind::PeerClock
            ) =>
            {
                ReceiveMode::Event
            }
            _ => ReceiveMode::Poll,
        };
        Self {
            service: service.to_string(),
            kind,
            expected_rate_hz: rate,
            mode,
            port: None,
            open_error: None,
            subscribed_ns: None,
            samples: 0,
            first_ns: None,
            last_ns: None,
            stamp_span_ns: None,
            intervals: Intervals::default(),
            meas_to_publish: Distribution::new(),
            publish_to_receive: Distribution::new(),
            end_to_end: Distribution::new(),
            timeline: Timeline::new(start_ns, bin_ns),
            drift: expected
                .and_then(|e| e.frame_period_ns)
                .map(DriftEstimator::new),
            device_frame_gaps: 0,
            last_device_frame: None,
            last_restarts: 0,
            queue_full_drains: 0,
            receive_errors: 0,
            history_samples: 0,
            fused_valid: 0,
            fused_status: BTreeMap::new(),
            health: None,
            peer_clock: None,
            stats_received: Vec::new(),
            state: ChannelState::Waiting,
            batch: Vec::new(),
            dead_node: None,
            publishers: 0,
        }
    }

    /// Whether the subscriber is open.
    pub fn is_open(&self) -> bool {
        self.port.is_some()
    }

    /// Opens the subscriber (with the largest queue the channel allows).
    ///
    /// # Errors
    /// The transport's error; the channel stays closed.
    pub fn open(&mut self, node: &Node, now_ns: u64) -> Result<(), TransportError> {
        self.port = Some(AnySubscriber::open(node, &self.service, self.kind, None)?);
        self.subscribed_ns = Some(now_ns);
        self.open_error = None;
        Ok(())
    }

    /// The queue the subscriber asked for.
    pub fn queue(&self) -> usize {
        self.kind.qos().subscriber_max_buffer_size
    }

    /// The transport's counters (lost, restarts, rejected), zero when not open.
    pub fn counters(&self) -> posebus_transport::ReceiveCounters {
        self.port
            .as_ref()
            .map(|p| *p.counters())
            .unwrap_or_default()
    }

    /// The expected interval between samples: the deployment's, else the median observed.
    pub fn expected_period_ns(&self) -> Option<f64> {
        self.expected_rate_hz.map(|r| 1e9 / r).or_else(|| {
            (self.intervals.distribution.count() >= 5)
                .then(|| self.intervals.distribution.quantile_ns(0.5))
                .flatten()
                .map(|v| v as f64)
        })
    }

    /// Takes every queued sample, stamping each with `now_ns` as its receive time.
    pub fn drain(&mut self, now_ns: u64) -> u64 {
        let Some(port) = self.port.as_mut() else {
            return 0;
        };
        let mut taken = 0u64;
        // (sample, whether the publisher restarted at it); the buffer is reused.
        let mut batch = core::mem::take(&mut self.batch);
        loop {
            match next(port) {
                Ok(Some((o, detail))) => {
                    let restarts = port.counters().restarts;
                    batch.push((o, detail, restarts > self.last_restarts));
                    self.last_restarts = restarts;
                }
                Ok(None) => break,
                Err(()) => {
                    self.receive_errors += 1;
                    break;
                }
            }
        }
        if batch.len() >= self.kind.qos().subscriber_max_buffer_size {
            self.queue_full_drains += 1;
        }
        self.publishers = port.publishers();
        for (o, detail, restarted) in batch.drain(..) {
            self.record(&o, now_ns, restarted);
            match detail {
                Detail::None => {}
                Detail::Fused {
                    valid,
                    status: bits,
                } => {
                    self.fused_valid += u64::from(valid);
                    for name in status::names(bits) {
                        *self.fused_status.entry(name).or_default() += 1;
                    }
                }
                Detail::Health(h) => {
                    self.health = Some(HealthSummary {
                        process: h.process.as_str().unwrap_or("?").to_string(),
                        state: h.state().map_or("?", |s| s.as_str()).to_string(),
                        detail: h.detail().to_string(),
                        pid: h.pid,
                        published: h.published,
                        errors: h.errors,
                        reconnects: h.reconnects,
                    })
                }
                Detail::Stats(s) => self.stats_received.push(s),
                Detail::PeerClock(c) => self.peer_clock = Some(PeerClockSummary::of(&c)),
            }
            taken += 1;
        }
        self.batch = batch;
        taken
    }

    fn record(&mut self, o: &Observation, now_ns: u64, restarted: bool) {
        self.samples += 1;
        self.first_ns.get_or_insert(now_ns);
        self.last_ns = Some(now_ns);
        if restarted {
            self.intervals.restart();
            self.last_device_frame = None;
        }
        let interval_stamp = if o.t_arrival_ns != 0 {
            o.t_arrival_ns
        } else {
            o.t_publish_ns
        };
        self.intervals.push(interval_stamp);
        self.stamp_span_ns = Some(match self.stamp_span_ns {
            Some((first, last)) => (first, last.max(interval_stamp)),
            None => (interval_stamp, interval_stamp),
        });
        if self.subscribed_ns.is_some_and(|s| o.t_publish_ns < s) {
            // History a late joiner gets (published before the monitor subscribed): its
            // age says nothing about the latency.
            self.history_samples += 1;
            self.timeline.push(now_ns, None);
            return;
        }
        let publish_to_receive = now_ns.saturating_sub(o.t_publish_ns);
        self.publish_to_receive.record(publish_to_receive);
        let mut main = Some(publish_to_receive);
        if o.t_meas_ns != 0 {
            self.meas_to_publish
                .record(o.t_publish_ns.saturating_sub(o.t_meas_ns));
            main = Some(o.t_publish_ns.saturating_sub(o.t_meas_ns));
            if self.kind == ChannelKind::Fused {
                let e2e = now_ns.saturating_sub(o.t_meas_ns);
                self.end_to_end.record(e2e);
                main = Some(e2e);
            }
        } else if self.kind == ChannelKind::Fused {
            // A pose of a tool not seen yet has no measurement: no latency.
            main = None;
        }
        self.timeline.push(now_ns, main);
        if self.kind.is_measurement() && o.device_frame != 0 {
            if let Some(last) = self.last_device_frame {
                self.device_frame_gaps += frame_gap(last, o.device_frame);
            }
            self.last_device_frame = Some(o.device_frame);
            if let Some(drift) = &mut self.drift {
                drift.push(o.device_frame, o.t_arrival_ns, restarted);
            }
        }
    }

    /// Updates the liveness at `now_ns`; returns the new state if it changed.
    pub fn update_state(&mut self, now_ns: u64, dead_node: Option<String>) -> Option<ChannelState> {
        if let Some(port) = &self.port {
            self.publishers = port.publishers();
        }
        self.dead_node = dead_node;
        let next = liveness::classify(
            now_ns,
            &Observed {
                last_sample_ns: self.last_ns,
                expected_period_ns: self.expected_period_ns(),
                publishers: self.publishers,
                dead_node: self.dead_node.is_some(),
            },
        );
        self.timeline.advance(now_ns);
        (next != self.state).then(|| {
            self.state = next;
            next
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_deployment_lists_every_channel_with_its_rate() {
        let d = Deployment::embedded_default();
        let expected = expected_channels(&d);
        let rate = |s: &str| expected.iter().find(|e| e.service == s).map(|e| e.rate_hz);
        assert_eq!(rate("posebus/optical/frames"), Some(60.0));
        assert_eq!(rate("posebus/em/frames"), Some(40.0));
        assert_eq!(rate("posebus/us/frames"), Some(25.0));
        assert_eq!(rate("posebus/fused/pointer"), Some(1000.0));
        assert_eq!(rate("posebus/engine/stats"), Some(10.0));
        assert_eq!(rate("posebus/sim/truth"), Some(1000.0));
        for p in ["sim", "ndi-optical", "ndi-em", "us-us", "fusion"] {
            assert_eq!(rate(&services::health(p)), Some(1.0), "{p}");
        }
        let optical = expected
            .iter()
            .find(|e| e.kind == ChannelKind::Optical)
            .unwrap();
        assert_eq!(optical.frame_period_ns, Some(1e9 / 60.0));
    }

    #[test]
    fn slow_channels_wake_on_events_and_fast_ones_are_polled() {
        let d = Deployment::embedded_default();
        let expected = expected_channels(&d);
        let mode = |s: &str| {
            let e = expected.iter().find(|e| e.service == s).unwrap();
            Channel::new(s, e.kind, Some(e), 0, 1_000_000_000, 30.0).mode
        };
        assert_eq!(mode("posebus/us/frames"), ReceiveMode::Event);
        assert_eq!(mode("posebus/health/fusion"), ReceiveMode::Event);
        assert_eq!(mode("posebus/optical/frames"), ReceiveMode::Poll);
        assert_eq!(mode("posebus/fused/pointer"), ReceiveMode::Poll);
        assert_eq!(mode("posebus/sim/truth"), ReceiveMode::Poll);
    }
}
