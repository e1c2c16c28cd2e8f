//! The posebus Zenoh bridge: a deployment's fused poses to other hosts, and other
//! deployments' poses into this host's shared memory, with every time stamp in the clock of
//! the host that reads it.
//!
//! - **Export** ([`export`]): each tool's fused poses (and optionally the engine's
//!   statistics) are read from iceoryx2 on a thread of their own and put on Zenoh under
//!   `posebus/<name>/...` in the schema's layout ([`wire`]). A slow or lost link costs the
//!   bridge, never the fusion: the bridge is one more latest-value reader of the pose
//!   channel, and a full Zenoh queue drops a pose instead of waiting.
//! - **Clock** ([`clock`]): the exporter answers four-timestamp exchanges; each importer
//!   asks `clock_exchange_hz` times a second, fits the remote clock's offset and drift over
//!   a two-minute window, and publishes the estimate (`posebus/remote/<name>/clock`, a
//!   [`PeerClock`](posebus_shm_schema::PeerClock)).
//! - **Import** ([`import`]): poses from `posebus/<name>/fused/*` are checked (type name,
//!   size, the schema's validation), their stamps translated into the local clock and
//!   republished on `posebus/remote/<name>/fused/<tool>`, so a local reader judges their
//!   validity (K) with its own clock. The bound on the clock's error is taken off each
//!   pose's `valid_for_ns`: a pose is never judged fresher than the clocks allow. Nothing is
//!   imported before the clock is estimated, and a pose whose translated stamps lie in the
//!   future is refused (counted).
#![deny(missing_docs)]

pub mod clock;
pub mod export;
pub mod import;
pub mod session;
pub mod wire;

use std::sync::atomic::{AtomicU64, Ordering};

use posebus_shm_schema::{EngineStats, FusedPose};

/// A sample whose time stamps the bridge shifts (export, with the test clock) or
/// translates (import).
pub trait Stamped {
    /// Applies `f` to every non-zero time stamp of the host clock in the sample.
    fn map_stamps(&mut self, f: impl Fn(u64) -> u64);
}

fn map_nonzero(t: &mut u64, f: &impl Fn(u64) -> u64) {
    if *t != 0 {
        *t = f(*t);
    }
}

impl Stamped for FusedPose {
    fn map_stamps(&mut self, f: impl Fn(u64) -> u64) {
        for t in [
            &mut self.t_pose_ns,
            &mut self.t_tick_ns,
            &mut self.t_publish_ns,
            &mut self.t_meas_ns,
            &mut self.t_arrival_ns,
            &mut self.reference.t_meas_ns,
        ] {
            map_nonzero(t, &f);
        }
    }
}

impl Stamped for EngineStats {
    fn map_stamps(&mut self, f: impl Fn(u64) -> u64) {
        map_nonzero(&mut self.t_publish_ns, &f);
        map_nonzero(&mut self.t_start_ns, &f);
        let count = self.input_count as usize;
        for input in self.inputs.iter_mut().take(count) {
            map_nonzero(&mut input.last_t_meas_ns, &f);
        }
    }
}

/// What the bridge counted, shared by its threads.
#[derive(Debug, Default)]
pub struct Counters {
    /// Fused poses put on Zenoh.
    pub exported_poses: AtomicU64,
    /// Engine statistics put on Zenoh.
    pub exported_stats: AtomicU64,
    /// Puts Zenoh refused.
    pub put_errors: AtomicU64,
    /// Clock exchanges answered for importers.
    pub clock_replies: AtomicU64,
    /// Clock queries refused (not 8 bytes).
    pub bad_clock_queries: AtomicU64,
    /// Poses republished locally.
    pub imported: AtomicU64,
    /// Received samples refused: wrong key, type, size, an invalid pose.
    pub rejected: AtomicU64,
    /// Poses dropped because the peer's clock was not estimated yet.
    pub unsynchronized: AtomicU64,
    /// Poses refused because a translated stamp lay in the local future.
    pub future: AtomicU64,
    /// Poses missing in a remote tool's sequence numbers.
    pub remote_gaps: AtomicU64,
}

impl Counters {
    /// Adds one to `counter`.
    pub fn bump(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Reads `counter`.
    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }
}

/// The clock this bridge stamps what it exports with: the host's, or a shifted one for
/// tests (`POSEBUS_BRIDGE_TEST_CLOCK`, see [`clock::ShiftedClock::parse`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExportClock(pub Option<clock::ShiftedClock>);

/// The test hook's environment variable: `offset_ms=..,drift_ms_per_min=..[,anchor_ns=..]`
/// makes the bridge export as if its host's clock were shifted so.
pub const TEST_CLOCK_ENV: &str = "POSEBUS_BRIDGE_TEST_CLOCK";

impl ExportClock {
    /// The clock the environment asks for.
    ///
    /// # Errors
    /// What is wrong with [`TEST_CLOCK_ENV`]'s value.
    pub fn from_env() -> Result<Self, String> {
        match std::env::var(TEST_CLOCK_ENV) {
            Ok(text) if !text.trim().is_empty() => {
                clock::ShiftedClock::parse(&text, posebus_shm_schema::clock::now_ns())
                    .map(|c| Self(Some(c)))
                    .map_err(|e| format!("{TEST_CLOCK_ENV}: {e}"))
            }
            _ => Ok(Self(None)),
        }
    }

    /// A host time in this clock.
    pub fn from_host(&self, host_ns: u64) -> u64 {
        match &self.0 {
            None => host_ns,
            Some(shifted) => shifted.from_host(host_ns),
        }
    }

    /// This clock now.
    pub fn now_ns(&self) -> u64 {
        self.from_host(posebus_shm_schema::clock::now_ns())
    }
}

/// A valid fused pose of the tool `pointer` with these stamps (`t_pose_ns` is the tick's),
/// for the unit tests.
#[cfg(test)]
pub(crate) fn test_pose(t_meas_ns: u64, t_tick_ns: u64, t_publish_ns: u64) -> FusedPose {
    let mut pose = FusedPose::EMPTY;
    pose.tool = posebus_shm_schema::Name::new("pointer").expect("a short name");
    pose.status = posebus_shm_schema::status::FULL_OPTICAL;
    pose.valid = 1;
    pose.t_meas_ns = t_meas_ns;
    pose.t_tick_ns = t_tick_ns;
    pose.t_pose_ns = t_tick_ns;
    pose.t_publish_ns = t_publish_ns;
    pose.valid_for_ns = 50_000_000;
    pose
}
