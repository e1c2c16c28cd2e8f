//! The report: every figure of every channel and of the fusion loop as one serializable
//! value (`latency.json`), built from the monitor's state; the live view shows the same
//! values.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::channel::{Channel, HealthSummary, PeerClockSummary};
use crate::drift::DriftEstimate;
use crate::fusion::{FusionPoint, FusionSummary};
use crate::liveness::{self, ChannelState};
use crate::monitor::{Monitor, StateChange};
use crate::stats::{Percentiles, TimeBin, rate_hz};

/// The report's format name and version.
pub const FORMAT: &str = "posebus.monitor.latency.v1";

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// [`FORMAT`].
    pub format: &'static str,
    /// The deployment the channels were expected from.
    pub deployment: String,
    /// The iceoryx2 namespace prefix (empty: the default namespace).
    pub namespace: String,
    /// How long the monitor ran, s.
    pub duration_s: f64,
    /// Seconds from the monitor's start to the first sample of any channel (`None`: none
    /// arrived: the pipeline never came).
    pub waited_for_pipeline_s: Option<f64>,
    /// How the monitor received.
    pub method: Method,
    /// Every channel, by service name.
    pub channels: BTreeMap<String, ChannelReport>,
    /// The fusion loop (`None`: no statistics received).
    pub fusion: Option<FusionReport>,
    /// Channel state changes, oldest first.
    pub events: Vec<StateChange>,
    /// posebus services of a type the monitor does not read: service -> type name.
    pub unmonitored: BTreeMap<String, String>,
    /// The monitor's own CPU use.
    pub monitor_cpu: CpuUse,
    /// The PNG files written beside the report.
    pub plots: Vec<String>,
}

/// How the figures were taken.
#[derive(Debug, Clone, Serialize)]
pub struct Method {
    /// Poll interval, ms.
    pub poll_interval_ms: f64,
    /// Channels configured at or below this rate wake the monitor on their event service.
    pub event_max_rate_hz: f64,
    /// Time-plot bin width, s.
    pub bin_s: f64,
    /// A channel with no sample for this many expected periods (at least
    /// `min_silence_s`) is silent, or dead if its publisher is gone.
    pub silent_periods: f64,
    /// The least silence that counts, s.
    pub min_silence_s: f64,
    /// How the clock drift is estimated.
    pub drift: &'static str,
    /// What each latency measures.
    pub latencies: &'static str,
}

/// CPU time of the monitor process.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CpuUse {
    /// User plus system CPU time, s.
    pub cpu_s: f64,
    /// As a share of one core over the run, percent.
    pub percent_of_core: f64,
}

/// Everything measured on one channel.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelReport {
    /// What it carries.
    pub kind: &'static str,
    /// Whether the deployment lists it (else it was found in the live service list).
    pub in_deployment: bool,
    /// `event` or `poll`.
    pub receive: &'static str,
    /// The queue the monitor subscribed with (the most the channel's QoS allows).
    pub queue: usize,
    /// Liveness at the end.
    pub state: ChannelState,
    /// A dead node attached to the channel, if iceoryx2 reports one.
    pub dead_node: Option<String>,
    /// Why the monitor could not subscribe, if it could not.
    pub open_error: Option<String>,
    /// Publishers attached at the end.
    pub publishers: usize,
    /// Seconds after the monitor started that it subscribed.
    pub subscribed_s: Option<f64>,
    /// Seconds after the monitor started of the first sample.
    pub first_sample_s: Option<f64>,
    /// Seconds after the monitor started of the newest sample.
    pub last_sample_s: Option<f64>,
    /// Seconds since the newest sample, at the end.
    pub silent_for_s: Option<f64>,
    /// Samples received.
    pub samples: u64,
    /// Rate over the span of its samples, Hz.
    pub rate_hz: Option<f64>,
    /// The deployment's rate, Hz.
    pub expected_rate_hz: Option<f64>,
    /// Intervals between consecutive samples' driver arrival times (measurements) or
    /// publish times (others).
    pub interval_ms: Option<Percentiles>,
    /// Standard deviation of those intervals, ms.
    pub jitter_ms: Option<f64>,
    /// Measurement to publish (measurements and fused poses).
    pub meas_to_publish_ms: Option<Percentiles>,
    /// Publish to receive by the monitor.
    pub publish_to_receive_ms: Option<Percentiles>,
    /// Fused poses: measurement to receive, end to end through the pipeline.
    pub end_to_end_ms: Option<Percentiles>,
    /// Samples missing by sequence number (lost between publisher and monitor).
    pub lost: u64,
    /// Publisher restarts.
    pub restarts: u64,
    /// Samples that failed validation.
    pub rejected: u64,
    /// Frames missing in the device's frame counter (lost before the driver published).
    pub device_frame_gaps: u64,
    /// Drains that found the monitor's queue full (its own losses show in `lost`).
    pub queue_full_drains: u64,
    /// Receive errors from iceoryx2.
    pub receive_errors: u64,
    /// Samples published before the monitor subscribed (history): not in the latencies.
    pub history_samples: u64,
    /// Clock drift of the device's frame counter against the host clock.
    pub drift: Option<DriftEstimate>,
    /// Fused poses: share valid when published, and counts per status bit.
    pub fused: Option<FusedReport>,
    /// Health channels: the newest report.
    pub health: Option<HealthSummary>,
    /// Remote clock channels (a bridge's import): the newest estimate.
    pub peer_clock: Option<PeerClockSummary>,
    /// Per-bin rate and main latency (fused: end to end; measurements: measurement to
    /// publish; others: publish to receive).
    pub timeline: Vec<TimeBin>,
}

/// What fused poses said about themselves.
#[derive(Debug, Clone, Serialize)]
pub struct FusedReport {
    /// Share of poses valid when published.
    pub valid_share: f64,
    /// Poses per status bit.
    pub status: BTreeMap<&'static str, u64>,
}

/// The fusion loop's figures and time plot.
#[derive(Debug, Clone, Serialize)]
pub struct FusionReport {
    /// The window's figures.
    #[serde(flatten)]
    pub summary: FusionSummary,
    /// One point per statistics sample.
    pub timeline: Vec<FusionPoint>,
}

fn seconds(since_ns: u64, t_ns: Option<u64>) -> Option<f64> {
    t_ns.map(|t| t.saturating_sub(since_ns) as f64 * 1e-9)
}

/// The report of one channel at `now_ns`.
pub fn channel_report(c: &Channel, start_ns: u64, now_ns: u64) -> ChannelReport {
    let counters = c.counters();
    ChannelReport {
        kind: c.kind.as_str(),
        in_deployment: c.expected_rate_hz.is_some(),
        receive: c.mode.as_str(),
        queue: c.queue(),
        state: c.state,
        dead_node: c.dead_node.clone(),
        open_error: c.open_error.clone(),
        publishers: c.publishers,
        subscribed_s: seconds(start_ns, c.subscribed_ns),
        first_sample_s: seconds(start_ns, c.first_ns),
        last_sample_s: seconds(start_ns, c.last_ns),
        silent_for_s: c.last_ns.map(|t| now_ns.saturating_sub(t) as f64 * 1e-9),
        samples: c.samples,
        rate_hz: c
            .stamp_span_ns
            .and_then(|(first, last)| rate_hz(c.samples, first, last)),
        expected_rate_hz: c.expected_rate_hz,
        interval_ms: c.intervals.distribution.percentiles(),
        jitter_ms: c.intervals.distribution.percentiles().map(|p| p.stddev_ms),
        meas_to_publish_ms: c.meas_to_publish.percentiles(),
        publish_to_receive_ms: c.publish_to_receive.percentiles(),
        end_to_end_ms: c.end_to_end.percentiles(),
        lost: counters.lost,
        restarts: counters.restarts,
        rejected: counters.rejected,
        device_frame_gaps: c.device_frame_gaps,
        queue_full_drains: c.queue_full_drains,
        receive_errors: c.receive_errors,
        history_samples: c.history_samples,
        drift: c.drift.as_ref().and_then(|d| d.estimate()),
        fused: (c.kind == crate::channel::ChannelKind::Fused && c.samples > 0).then(|| {
            FusedReport {
                valid_share: c.fused_valid as f64 / c.samples as f64,
                status: c.fused_status.clone(),
            }
        }),
        health: c.health.clone(),
        peer_clock: c.peer_clock.clone(),
        timeline: c.timeline.bins.clone(),
    }
}

/// CPU time (user + system) this process has used, s.
pub fn process_cpu_s() -> f64 {
    // SAFETY: getrusage writes into the zeroed struct we own.
    let mut usage: libc::rusage = unsafe { core::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(usage.ru_utime) + t(usage.ru_stime)
}

/// The report of the whole monitor at `now_ns`.
pub fn build(m: &Monitor, now_ns: u64, plots: Vec<String>) -> Report {
    let duration_s = now_ns.saturating_sub(m.start_ns) as f64 * 1e-9;
    let cpu_s = process_cpu_s();
    Report {
        format: FORMAT,
        deployment: m.origin.clone(),
        namespace: m.namespace.clone(),
        duration_s,
        waited_for_pipeline_s: seconds(m.start_ns, m.first_sample_ns),
        method: Method {
            poll_interval_ms: m.settings.poll_ns as f64 * 1e-6,
            event_max_rate_hz: m.settings.event_max_rate_hz,
            bin_s: m.settings.bin_ns as f64 * 1e-9,
            silent_periods: liveness::SILENT_PERIODS,
            min_silence_s: liveness::MIN_SILENCE_NS as f64 * 1e-9,
            drift: "slope, against device time (device frame counter x the deployment's \
                    nominal frame period, 1/rate_hz), of the line below all of the driver's \
                    arrival times that minimizes their summed height above it (the \
                    linear-programming skew estimator of Moon, Skelly and Towsley 1999: an \
                    edge of the arrivals' lower convex hull, which delays above it do not \
                    move, however long they last), then with the sum over the arrivals on \
                    that floor only (within 3 robust sigmas of its scatter); one slope over \
                    counter restarts, each with its own offset; positive: the device clock \
                    runs fast. Polled devices (NDI) arrive on the driver's poll grid, which \
                    converges to the device's frames over seconds: trust runs of minutes, as \
                    the thesis did",
            latencies: "meas_to_publish = t_publish - t_meas; publish_to_receive = monitor \
                        receive time - t_publish (event channels: wake-up latency; polled \
                        channels: includes up to one poll interval); end_to_end (fused) = \
                        monitor receive time - t_meas of the newest measurement fused",
        },
        channels: m
            .channels
            .iter()
            .map(|c| (c.service.clone(), channel_report(c, m.start_ns, now_ns)))
            .collect(),
        fusion: m.fusion.summary().map(|summary| FusionReport {
            summary,
            timeline: m.fusion.timeline.clone(),
        }),
        events: m.events.clone(),
        unmonitored: m.unmonitored.clone(),
        monitor_cpu: CpuUse {
            cpu_s,
            percent_of_core: 100.0 * cpu_s / duration_s.max(1e-9),
        },
        plots,
    }
}

/// Why the report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportWriteError {
    /// The directory or a file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// A plot could not be drawn.
    #[error("plot {path}: {message}")]
    Plot {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// Writes `DIR/latency.json` and the PNG plots of the monitor's state at `now_ns`.
///
/// # Errors
/// [`ReportWriteError`] when the directory, a plot or the JSON cannot be written.
pub fn write(dir: &Path, m: &Monitor, now_ns: u64) -> Result<Report, ReportWriteError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| ReportWriteError::Io { path, source }
    };
    posebus_rt::files::create_private_dir(dir).map_err(io(dir))?;
    // Built first, so the monitor's CPU time does not include drawing the plots.
    let mut report = build(m, now_ns, Vec::new());
    report.plots = crate::plot::write_all(dir, m)?;
    let path = dir.join("latency.json");
    let text = serde_json::to_string_pretty(&report).expect("the report serializes");
    posebus_rt::files::write_atomically(&path, (text + "\n").as_bytes()).map_err(io(&path))?;
    Ok(report)
}
