//! A process's health: published on `posebus/health/<process>` for posebus's own tools, and
//! told to the service manager (systemd's notify socket) when the process runs as a
//! `Type=notify` unit.

use posebus_shm_schema::{HealthState, clock};
use sd_notify::NotifyState;

use crate::{Node, Publisher, TransportError};

/// Publishes a process's [`Health`](posebus_shm_schema::Health) on
/// `posebus/health/<process>`: once per second and on every state change.
///
/// Under systemd (`NOTIFY_SOCKET` set) it also sends `READY=1` the first time the process
/// streams, `STATUS=` with every state change, `STOPPING=1` when it stops and, when the unit
/// has `WatchdogSec=`, `WATCHDOG=1` from [`tick`](Self::tick) at half the watchdog interval.
/// `tick` is called from the process's main loop, so a hung loop stops the pings and systemd
/// restarts the process. Without a notify socket nothing is sent.
pub struct HealthReporter {
    publisher: Publisher<posebus_shm_schema::Health>,
    report: posebus_shm_schema::Health,
    next_report_ns: u64,
    /// Whether a service manager listens (`NOTIFY_SOCKET` set at open).
    service_manager: bool,
    ready_sent: bool,
    watchdog: Option<WatchdogPing>,
}

/// How often a process reports its health when nothing changes.
pub const HEALTH_PERIOD_NS: u64 = 1_000_000_000;

/// The service manager's watchdog: pinged at half its interval.
struct WatchdogPing {
    period_ns: u64,
    next_ns: u64,
}

impl WatchdogPing {
    /// The unit's watchdog (`WATCHDOG_USEC`, for this process's pid), if it has one.
    fn from_env() -> Option<Self> {
        let mut usec = 0;
        (sd_notify::watchdog_enabled(false, &mut usec) && usec > 0).then(|| Self {
            period_ns: usec.saturating_mul(1_000) / 2,
            next_ns: 0,
        })
    }
}

impl HealthReporter {
    /// Opens the health channel of `process` and reports `Starting`.
    ///
    /// # Errors
    /// [`TransportError`] if the channel cannot be opened (e.g. another process of the same
    /// name runs).
    pub fn open(node: &Node, process: &str) -> Result<Self, TransportError> {
        let name =
            posebus_shm_schema::Name::new(process).map_err(|e| TransportError::InvalidName {
                name: process.to_string(),
                reason: e.to_string(),
            })?;
        let publisher = Publisher::open(node, &posebus_shm_schema::services::health(process))?;
        let mut report = posebus_shm_schema::Health::EMPTY;
        report.process = name;
        report.pid = std::process::id();
        report.t_start_ns = clock::now_ns();
        let mut reporter = Self {
            publisher,
            report,
            next_report_ns: 0,
            service_manager: std::env::var_os("NOTIFY_SOCKET").is_some(),
            ready_sent: false,
            watchdog: WatchdogPing::from_env(),
        };
        reporter.publish();
        Ok(reporter)
    }

    /// Changes the state (and the detail text) and reports at once if the state changed.
    pub fn set_state(&mut self, state: HealthState, detail: &str) {
        let changed = self.report.state() != Some(state);
        self.report.set_state(state);
        self.report.set_detail(detail);
        if changed {
            self.publish();
            if self.service_manager {
                self.tell_service_manager(state, detail);
            }
        }
    }

    /// The counters, for the process to update.
    pub fn counters(&mut self) -> &mut posebus_shm_schema::Health {
        &mut self.report
    }

    /// Reports if a period has passed since the last report, and pings the service
    /// manager's watchdog when due. Cheap when neither is due.
    pub fn tick(&mut self, now_ns: u64) {
        if now_ns >= self.next_report_ns {
            self.publish();
        }
        if let Some(watchdog) = &mut self.watchdog
            && now_ns >= watchdog.next_ns
        {
            watchdog.next_ns = now_ns + watchdog.period_ns;
            // A lost ping is followed by the next one within half the interval.
            let _ = sd_notify::notify(false, &[NotifyState::Watchdog]);
        }
    }

    fn publish(&mut self) {
        // A lost health report is superseded by the next one within a second.
        let _ = self.publisher.publish(&mut self.report);
        self.next_report_ns = clock::now_ns() + HEALTH_PERIOD_NS;
    }

    fn tell_service_manager(&mut self, state: HealthState, detail: &str) {
        let status = format!("{}: {detail}", state.as_str());
        let mut notes = vec![NotifyState::Status(&status)];
        if state == HealthState::Streaming && !self.ready_sent {
            self.ready_sent = true;
            notes.push(NotifyState::Ready);
        }
        if state == HealthState::Stopping {
            notes.push(NotifyState::Stopping);
        }
        // A failed send is the manager's loss, not the process's.
        let _ = sd_notify::notify(false, &notes);
    }
}
