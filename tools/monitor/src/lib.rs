//! The posebus latency monitor: a live terminal view of every channel of a deployment, or
//! a headless report (`latency.json` and PNG plots).
//!
//! Per channel it measures the rate, the jitter of inter-arrival times, the
//! measurement-to-publish, publish-to-receive and (for fused poses) end-to-end latency
//! percentiles, sequence gaps, frames missing in the device's counter, and whether the
//! publisher is alive (silent: no sample for 10 expected periods; dead: no sample and the
//! publisher gone or its node reported dead by iceoryx2); for the fusion loop the wake-up
//! lateness, compute time per tick, overruns and skipped periods (from the engine's own
//! statistics); per device the drift of its frame counter against the host clock in ms per
//! minute (the thesis' experiment 1).
//!
//! The channels are the deployment's ([`channel::expected_channels`]) plus every posebus
//! channel of a known type that appears in the live service list, so a channel created
//! later is picked up. A monitor started before the pipeline waits for it and says so.
//!
//! The monitor only reads: it subscribes with the largest queue each channel's QoS allows,
//! wakes on the event services of the slow channels (at most 30 Hz configured: video,
//! engine statistics, health; it drains only those then) and drains every channel at a
//! 20 ms poll, so it wakes about 100 times a second whatever the pipeline's rates and never
//! makes a tracker's or the 1 kHz fusion's publisher pay a wake-up per sample.
//!
//! Layers: [`stats`], [`drift`], [`liveness`], [`fusion`] are pure and unit-tested;
//! [`channel`] and [`monitor`] do the subscribing; [`report`] and [`plot`] write the
//! report; [`view`] draws the terminal; [`acquire`] is the loop that sleeps, driven by
//! [`run_report`] and [`run_live`].
#![deny(missing_docs)]

pub mod channel;
pub mod drift;
pub mod fusion;
pub mod liveness;
pub mod monitor;
pub mod plot;
pub mod report;
pub mod stats;
pub mod view;

use std::path::PathBuf;
use std::time::Duration;

use posebus_config::Deployment;
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_transport::iceoryx2::port::listener::Listener;
use posebus_transport::iceoryx2::prelude::*;

pub use monitor::{Monitor, MonitorStartError, Settings};
pub use report::{Report, ReportWriteError};

/// What to run.
#[derive(Debug, Clone)]
pub struct Options {
    /// The deployment whose channels are expected.
    pub deployment: Deployment,
    /// Headless: write the report into this directory at the end.
    pub report_dir: Option<PathBuf>,
    /// Stop after this long, ns (`None`: until a signal, or `q` in the live view).
    pub duration_ns: Option<u64>,
    /// Time-plot bin and live-view refresh interval, ns.
    pub interval_ns: u64,
}

/// Why the monitor failed.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    /// It could not start.
    #[error(transparent)]
    Start(#[from] MonitorStartError),
    /// The wait set could not be created or waited on.
    #[error("wait set: {0}")]
    WaitSet(String),
    /// The report could not be written.
    #[error(transparent)]
    Report(#[from] ReportWriteError),
    /// The terminal could not be used.
    #[error("terminal: {0}")]
    Terminal(#[from] std::io::Error),
}

/// What the loop's caller wants after a wake-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Go on.
    Continue,
    /// Stop now.
    Stop,
}

/// How often the live service list is read (new channels, dead nodes, liveness) while a
/// channel of the deployment is missing, ns; twice as long once all are open.
pub const DISCOVERY_PERIOD_NS: u64 = 1_000_000_000;

/// Runs the acquisition: sleeps on the slow channels' event services and a poll interval,
/// drains every channel at each wake-up, lists the services every second or two, and calls
/// `each` after every wake-up until it returns [`Control::Stop`], `end_ns` passes or a
/// shutdown is requested.
///
/// # Errors
/// [`MonitorError::WaitSet`] when the wait set cannot be created or fails.
pub fn acquire(
    monitor: &mut Monitor,
    shutdown: &Shutdown,
    end_ns: Option<u64>,
    mut each: impl FnMut(&Monitor, u64) -> Control,
) -> Result<(), MonitorError> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| MonitorError::WaitSet(format!("{e:?}")))?;
    let poll = Duration::from_nanos(monitor.settings.poll_ns);
    let mut listeners: Vec<(usize, Listener<ipc::Service>)> = Vec::new();
    let mut pending = monitor.discover(clock::now_ns());
    let mut next_discovery = clock::now_ns() + DISCOVERY_PERIOD_NS;
    loop {
        listeners.append(&mut pending);
        // Attachments borrow the listeners: rebuilt whenever a channel was added.
        let tick = waitset
            .attach_interval(poll)
            .map_err(|e| MonitorError::WaitSet(format!("{e:?}")))?;
        let mut guards = Vec::with_capacity(listeners.len());
        for (slot, (index, listener)) in listeners.iter().enumerate() {
            match waitset.attach_notification(listener) {
                Ok(g) => guards.push((slot, g)),
                Err(e) => tracing::warn!(
                    "{}: cannot wait on its events ({e:?}); it is drained at each poll",
                    monitor.channels[*index].service
                ),
            }
        }
        let mut triggered: Vec<usize> = Vec::with_capacity(guards.len());
        let mut woken: Vec<usize> = Vec::with_capacity(guards.len());
        loop {
            triggered.clear();
            let mut polled = false;
            let woke = waitset.wait_and_process_once(|id| {
                polled |= id.has_event_from(&tick);
                triggered.extend(
                    guards
                        .iter()
                        .filter(|(_, g)| id.has_event_from(g))
                        .map(|(slot, _)| *slot),
                );
                CallbackProgression::Continue
            });
            if let Err(e) = woke {
                return Err(MonitorError::WaitSet(format!("{e:?}")));
            }
            for slot in &triggered {
                // Consume the wake-ups, so the next wait sleeps.
                let _ = listeners[*slot].1.try_wait(|_| {});
            }
            let now = clock::now_ns();
            monitor.tick_health(now);
            if polled {
                monitor.drain(now);
            } else {
                // Woken by slow channels: drain only them, the rest waits for the poll.
                woken.clear();
                woken.extend(triggered.iter().map(|slot| listeners[*slot].0));
                monitor.drain_only(&woken, now);
            }
            let stop = shutdown.requested()
                || end_ns.is_some_and(|end| now >= end)
                || each(monitor, now) == Control::Stop;
            if stop {
                return Ok(());
            }
            if now >= next_discovery {
                // Listing reads every service's configuration: slower once all is found.
                let all_open = monitor.channels.iter().all(|c| c.is_open());
                next_discovery = now + if all_open { 2 } else { 1 } * DISCOVERY_PERIOD_NS;
                pending = monitor.discover(now);
                if !pending.is_empty() {
                    break;
                }
            }
        }
        drop(guards);
    }
}

/// Logs, in report mode, that the monitor waits for the pipeline (at start and every 5 s
/// while no sample arrived) and when it stops waiting.
struct WaitingLog {
    next_ns: u64,
    announced_end: bool,
}

impl WaitingLog {
    fn tick(&mut self, m: &Monitor, now_ns: u64) {
        if m.waiting() {
            if now_ns >= self.next_ns {
                eprintln!(
                    "posebus monitor: waiting for the pipeline: {} of {} channels of {} exist, no sample yet (namespace {:?})",
                    m.present,
                    m.expected_count(),
                    m.origin,
                    m.namespace
                );
                self.next_ns = now_ns + 5_000_000_000;
            }
        } else if !self.announced_end {
            self.announced_end = true;
            if let Some(first) = m.first_sample_ns {
                eprintln!(
                    "posebus monitor: pipeline found after {:.1} s",
                    first.saturating_sub(m.start_ns) as f64 * 1e-9
                );
            }
        }
    }
}

/// Runs headless and writes `dir/latency.json` and the plots when the duration ends or a
/// signal (SIGINT, SIGTERM) arrives.
///
/// # Errors
/// [`MonitorError`].
pub fn run_report(options: &Options, shutdown: &Shutdown) -> Result<Report, MonitorError> {
    let dir = options
        .report_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from("."));
    let start = clock::now_ns();
    let mut monitor = Monitor::new(&options.deployment, settings(options), start)?;
    if let Err(e) = monitor.report_health_as("monitor") {
        // A second monitor beside the deployment's own: it watches without reporting.
        tracing::warn!("the monitor's health is not reported: {e}");
    }
    let mut log = WaitingLog {
        next_ns: 0,
        announced_end: false,
    };
    acquire(
        &mut monitor,
        shutdown,
        options.duration_ns.map(|d| start + d),
        |m, now| {
            log.tick(m, now);
            Control::Continue
        },
    )?;
    let now = clock::now_ns();
    // A last look at liveness (a publisher that died just before the end).
    let _ = monitor.discover(now);
    let report = report::write(&dir, &monitor, now)?;
    Ok(report)
}

fn settings(options: &Options) -> Settings {
    Settings {
        bin_ns: options.interval_ns,
        ..Settings::default()
    }
}

/// Runs the live terminal view until `q`, Esc, Ctrl-C, a signal or the duration's end;
/// writes the report too if `report_dir` is set.
///
/// # Errors
/// [`MonitorError`].
pub fn run_live(options: &Options, shutdown: &Shutdown) -> Result<(), MonitorError> {
    let start = clock::now_ns();
    let mut monitor = Monitor::new(&options.deployment, settings(options), start)?;
    // Log lines would tear the view: they are written after it.
    let log_hold = posebus_rt::logging::hold();
    let mut terminal = ratatui::try_init()?;
    let mut next_draw = 0;
    let refresh = options.interval_ns.min(500_000_000);
    let mut failure = None;
    let result = acquire(
        &mut monitor,
        shutdown,
        options.duration_ns.map(|d| start + d),
        |m, now| {
            match view::quit_requested() {
                Ok(true) => return Control::Stop,
                Ok(false) => {}
                Err(e) => {
                    failure = Some(e);
                    return Control::Stop;
                }
            }
            if now >= next_draw {
                next_draw = now + refresh;
                let report = report::build(m, now, Vec::new());
                if let Err(e) = terminal.draw(|frame| view::draw(frame, &report, m.waiting())) {
                    failure = Some(e);
                    return Control::Stop;
                }
            }
            Control::Continue
        },
    );
    ratatui::restore();
    drop(log_hold);
    result?;
    if let Some(e) = failure {
        return Err(MonitorError::Terminal(e));
    }
    if let Some(dir) = &options.report_dir {
        report::write(dir, &monitor, clock::now_ns())?;
    }
    Ok(())
}
