//! The posebus consumer client: read a tool's fused poses from shared memory.
//!
//! A [`PoseReader`] subscribes to `posebus/fused/<tool>`. [`PoseReader::latest`] returns the
//! newest pose without blocking; [`PoseReader::wait_next`] sleeps until the fusion publishes
//! the next one (or a timeout passes). Every reading is judged with this process's clock at
//! the moment of reading: a pose that was valid when published but whose newest measurement
//! is now older than the engine's bound K is *not* valid. The consumer may tighten K
//! ([`PoseReader::with_max_valid_for`]): a pose is then valid for the smaller of the two. A
//! pose whose measurement time lies in this process's future (beyond
//! [`FUTURE_TOLERANCE_NS`]) is never valid: its clock is not ours. Nor is a pose fused from
//! anything but live devices (emulated or simulated devices, a replay: see
//! [`provenance`]) unless the consumer accepts it ([`PoseReader::accepting`]): a
//! simulator or a replay started by mistake never drives a robot. Every pose is copied out
//! of shared memory before it is checked. The safe call is the short one:
//! [`PoseReader::latest_valid`] returns a pose only if it may be acted on now.
//!
//! ```
//! use posebus_client::{Freshness, PoseReader};
//! use posebus_shm_schema::{FusedPose, Name, provenance, status};
//! use posebus_transport::{Publisher, create_node_with_prefix};
//!
//! let node = create_node_with_prefix("doc-client", "posebus_doc_client_").unwrap();
//! let mut reader = PoseReader::open(&node, "pointer").unwrap();
//! assert_eq!(reader.latest().map(|r| r.freshness()), None); // nothing published yet
//!
//! // The fusion process publishes (here, in the same process for the example).
//! let mut fusion = Publisher::<FusedPose>::open(&node, "posebus/fused/pointer").unwrap();
//! let now = posebus_shm_schema::clock::now_ns();
//! let mut pose = FusedPose::EMPTY;
//! pose.tool = Name::new("pointer").unwrap();
//! pose.status = status::FULL_OPTICAL;
//! pose.valid = 1;
//! pose.t_meas_ns = now - 5_000_000; // measured 5 ms ago
//! pose.t_tick_ns = now;
//! pose.valid_for_ns = 50_000_000; // K = 50 ms
//! pose.provenance = provenance::LIVE; // fused from live devices
//! fusion.publish(&mut pose).unwrap();
//!
//! let reading = reader.latest_valid().expect("fresh and valid");
//! assert_eq!(reading.freshness(), Freshness::Valid);
//! assert!(reading.age_ns() >= 5_000_000);
//!
//! // A pose from a simulator is refused, unless the consumer accepts simulated data.
//! pose.provenance = provenance::SIMULATED;
//! fusion.publish(&mut pose).unwrap();
//! assert!(reader.latest_valid().is_none());
//! let mut simulation = PoseReader::open(&node, "pointer")
//!     .unwrap()
//!     .accepting(provenance::LIVE | provenance::SIMULATED);
//! fusion.publish(&mut pose).unwrap();
//! assert!(simulation.latest_valid().is_some());
//! ```
#![deny(missing_docs)]

use core::time::Duration;

use nalgebra::Isometry3;
use posebus_shm_schema::clock;
use posebus_shm_schema::{FusedPose, provenance, reference_status, services, status};
use posebus_transport::{Node, ReceiveCounters, Subscriber, TransportError};

/// How far in this process's future a measurement time may lie (clock reading order between
/// processes, a tick's rounding) before the pose is refused as stamped by another clock.
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;

/// Errors of the client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The tool's channel cannot be opened.
    #[error(transparent)]
    Open(#[from] TransportError),
    /// Receiving failed (the shared-memory connection broke).
    #[error("cannot receive a pose: {0:?}")]
    Receive(posebus_transport::iceoryx2::port::ReceiveError),
    /// Waiting failed (e.g. interrupted by a signal).
    #[error("cannot wait for a pose: {0:?}")]
    Wait(posebus_transport::iceoryx2::port::listener::ListenerWaitError),
}

/// How usable a reading is right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Freshness {
    /// Valid: the engine marked it valid and its newest measurement is younger than K.
    Valid,
    /// The engine marked it valid, but its newest measurement is now older than K.
    Stale {
        /// Age of the newest measurement now, ns.
        age_ns: u64,
    },
    /// The engine did not mark it valid (tool never seen, or not measured recently).
    Invalid {
        /// The pose's [`status`] bits.
        status: u32,
    },
    /// Its measurement time is later than now by more than [`FUTURE_TOLERANCE_NS`]: it was
    /// stamped by another clock (another host, a replay), never to be acted on.
    FromTheFuture {
        /// How far ahead of this process's clock, ns.
        ahead_ns: u64,
    },
    /// Fused from data the consumer does not accept (by default anything but live
    /// devices: an emulated or simulated device, a replay), whatever its age.
    NotAccepted {
        /// The pose's [`provenance`] bits.
        provenance: u32,
    },
}

/// A pose as read by this process, with when it was received and how old it is now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseReading {
    /// The pose as published.
    pub pose: FusedPose,
    /// When this process received it (`CLOCK_MONOTONIC`).
    pub received_ns: u64,
    /// When this reading was made.
    pub read_ns: u64,
    /// Whether it arrived since the previous call (false: the same pose again).
    pub is_new: bool,
    /// The consumer's own bound on K, ns (`u64::MAX`: the engine's `valid_for_ns` alone).
    pub max_valid_for_ns: u64,
    /// The [`provenance`] bits the consumer accepts ([`provenance::LIVE`] by default).
    pub accepted_provenance: u32,
}

impl PoseReading {
    /// Age of the pose's newest measurement at the time of reading, ns.
    pub fn age_ns(&self) -> u64 {
        self.pose.age_at(self.read_ns)
    }

    /// The validity bound applied: the engine's K, capped by the consumer's.
    pub fn valid_for_ns(&self) -> u64 {
        self.pose.valid_for_ns.min(self.max_valid_for_ns)
    }

    /// How usable the pose is at the time of reading.
    pub fn freshness(&self) -> Freshness {
        self.judge(self.pose.valid, self.pose.status, self.pose.t_meas_ns)
    }

    /// How usable the pose relative to the tool's reference is at the time of reading
    /// (`None`: the tool has no reference). The same rules as [`freshness`](Self::freshness),
    /// with the age of the older of the two poses' measurements; `Invalid` carries
    /// [`reference_status`] bits (which of the two poses limits it).
    pub fn reference_freshness(&self) -> Option<Freshness> {
        let r = &self.pose.reference;
        (r.status & reference_status::NO_REFERENCE == 0)
            .then(|| self.judge(r.valid, r.status, r.t_meas_ns))
    }

    fn judge(&self, valid: u32, status: u32, t_meas_ns: u64) -> Freshness {
        let ahead_ns = t_meas_ns.saturating_sub(self.read_ns);
        let age_ns = self.read_ns.saturating_sub(t_meas_ns);
        if self.pose.provenance & !self.accepted_provenance != 0 {
            Freshness::NotAccepted {
                provenance: self.pose.provenance,
            }
        } else if valid != 1 {
            Freshness::Invalid { status }
        } else if ahead_ns > FUTURE_TOLERANCE_NS {
            Freshness::FromTheFuture { ahead_ns }
        } else if age_ns <= self.valid_for_ns() {
            Freshness::Valid
        } else {
            Freshness::Stale { age_ns }
        }
    }

    /// Whether the pose may be acted on at the time of reading.
    pub fn is_valid(&self) -> bool {
        self.freshness() == Freshness::Valid
    }

    /// The pose of the tool in the tracker frame, only if it may be acted on now.
    pub fn tracker_from_tool(&self) -> Option<Isometry3<f64>> {
        self.is_valid().then(|| self.estimated_tracker_from_tool())
    }

    /// The pose as published, valid or not: for showing the last estimate marked as
    /// invalid (never to act on; see [`tracker_from_tool`](Self::tracker_from_tool)).
    pub fn estimated_tracker_from_tool(&self) -> Isometry3<f64> {
        let p = &self.pose.tracker_from_tool;
        posebus_math::geometry::isometry_from_parts(&p.position_mm, &p.orientation_wxyz)
    }

    /// The tool in its reference's frame, only if it may be acted on now (`None` also for
    /// a tool without a reference).
    pub fn reference_from_tool(&self) -> Option<Isometry3<f64>> {
        (self.reference_freshness() == Some(Freshness::Valid))
            .then(|| self.estimated_reference_from_tool())
            .flatten()
    }

    /// The pose relative to the reference as published, valid or not (`None` without a
    /// reference): for showing the last estimate marked as invalid, never to act on.
    pub fn estimated_reference_from_tool(&self) -> Option<Isometry3<f64>> {
        let r = &self.pose.reference;
        (r.status & reference_status::NO_REFERENCE == 0).then(|| {
            posebus_math::geometry::isometry_from_parts(
                &r.reference_from_tool.position_mm,
                &r.reference_from_tool.orientation_wxyz,
            )
        })
    }

    /// Delay from the engine's publication to this process's reception, ns.
    pub fn receive_latency_ns(&self) -> u64 {
        self.received_ns.saturating_sub(self.pose.t_publish_ns)
    }

    /// Delay from the newest measurement to this process's reception, ns (`None` before
    /// the tool's first measurement: the pose has no measurement time then).
    pub fn end_to_end_latency_ns(&self) -> Option<u64> {
        (self.pose.t_meas_ns != 0).then(|| self.received_ns.saturating_sub(self.pose.t_meas_ns))
    }

    /// The names of the status bits, e.g. `["partial_optical"]`.
    pub fn status_names(&self) -> impl Iterator<Item = &'static str> {
        status::names(self.pose.status)
    }
}

/// Reads one tool's fused poses (see the crate documentation). Allocation-free after
/// [`open`](Self::open); callable from a real-time loop.
pub struct PoseReader {
    subscriber: Subscriber<FusedPose>,
    /// The newest pose received and when; handed out from here, so a reading costs one
    /// copy of the pose.
    newest: Option<PoseReading>,
    returned_seq: Option<u64>,
    max_valid_for_ns: u64,
    accepted_provenance: u32,
}

impl PoseReader {
    /// Opens the fused-pose channel of `tool` with a queue of one pose: a latest-value
    /// reader (a slow reader skips poses; it never delays the engine).
    ///
    /// # Errors
    /// [`ClientError::Open`] if the channel cannot be opened.
    pub fn open(node: &Node, tool: &str) -> Result<Self, ClientError> {
        Self::open_with_queue(node, tool, 1)
    }

    /// Like [`open`](Self::open) with a queue of `queue` poses, for a reader that wants every
    /// pose (a recorder); at most 512 (half a second at 1 kHz).
    ///
    /// # Errors
    /// [`ClientError::Open`] if the channel cannot be opened or the queue is too long.
    pub fn open_with_queue(node: &Node, tool: &str, queue: usize) -> Result<Self, ClientError> {
        Self::open_service(node, &services::fused(tool), queue)
    }

    /// Opens the fused-pose channel of `tool` of the remote deployment `deployment`, as the
    /// bridge importing it republishes it here (`posebus/remote/<deployment>/fused/<tool>`),
    /// with a queue of one pose. Its stamps are in this host's clock, and its `valid_for_ns`
    /// is already shortened by the bound on the clock's error, so every reading is judged as
    /// a local one is.
    ///
    /// # Errors
    /// [`ClientError::Open`] if the channel cannot be opened.
    pub fn open_remote(node: &Node, deployment: &str, tool: &str) -> Result<Self, ClientError> {
        Self::open_remote_with_queue(node, deployment, tool, 1)
    }

    /// Like [`open_remote`](Self::open_remote) with a queue of `queue` poses (at most 512).
    ///
    /// # Errors
    /// [`ClientError::Open`] if the channel cannot be opened or the queue is too long.
    pub fn open_remote_with_queue(
        node: &Node,
        deployment: &str,
        tool: &str,
        queue: usize,
    ) -> Result<Self, ClientError> {
        Self::open_service(node, &services::remote_fused(deployment, tool), queue)
    }

    fn open_service(node: &Node, service: &str, queue: usize) -> Result<Self, ClientError> {
        let subscriber = Subscriber::open(node, service, queue)?;
        Ok(Self {
            subscriber,
            newest: None,
            returned_seq: None,
            max_valid_for_ns: u64::MAX,
            accepted_provenance: provenance::LIVE,
        })
    }

    /// Accepts poses fused from the data `provenance` names (bits of
    /// [`posebus_shm_schema::provenance`]; by default only `LIVE`): a test bench or a
    /// simulated deployment accepts `LIVE | EMULATED | SIMULATED`, a replay's consumer
    /// `REPLAY`. Anything else is [`Freshness::NotAccepted`].
    #[must_use]
    pub fn accepting(mut self, provenance: u32) -> Self {
        self.accepted_provenance = provenance;
        self
    }

    /// Caps K for this consumer: a pose is valid while its newest measurement is younger
    /// than both the engine's `valid_for_ns` and `max_valid_for` (a control loop that needs
    /// fresher data than the engine promises sets its own bound).
    #[must_use]
    pub fn with_max_valid_for(mut self, max_valid_for: Duration) -> Self {
        self.max_valid_for_ns = u64::try_from(max_valid_for.as_nanos()).unwrap_or(u64::MAX);
        self
    }

    /// Takes every queued pose, keeps the newest. Returns how many arrived.
    fn drain(&mut self) -> Result<u64, ClientError> {
        let mut arrived = 0;
        while let Some(pose) = self
            .subscriber
            .receive_copy()
            .map_err(ClientError::Receive)?
        {
            self.newest = Some(PoseReading {
                pose,
                received_ns: clock::now_ns(),
                read_ns: 0,
                is_new: true,
                max_valid_for_ns: self.max_valid_for_ns,
                accepted_provenance: self.accepted_provenance,
            });
            arrived += 1;
        }
        Ok(arrived)
    }

    /// The newest reading, stamped as read now (and as returned).
    fn touch(&mut self) -> Option<&PoseReading> {
        let read_ns = clock::now_ns();
        let reading = self.newest.as_mut()?;
        reading.is_new = self.returned_seq != Some(reading.pose.seq);
        reading.read_ns = read_ns;
        reading.max_valid_for_ns = self.max_valid_for_ns;
        reading.accepted_provenance = self.accepted_provenance;
        self.returned_seq = Some(reading.pose.seq);
        Some(reading)
    }

    fn reading(&mut self) -> Option<PoseReading> {
        self.touch().copied()
    }

    /// The newest pose received so far, judged now; `None` if none ever arrived. Never
    /// blocks. A receive error is treated as "nothing new" and counted by the caller through
    /// [`counters`](Self::counters) staying unchanged; use [`try_latest`](Self::try_latest)
    /// to see it.
    pub fn latest(&mut self) -> Option<PoseReading> {
        let _ = self.drain();
        self.reading()
    }

    /// Like [`latest`](Self::latest), returning receive errors.
    ///
    /// # Errors
    /// [`ClientError::Receive`].
    pub fn try_latest(&mut self) -> Result<Option<PoseReading>, ClientError> {
        self.drain()?;
        Ok(self.reading())
    }

    /// Like [`try_latest`](Self::try_latest), handing the reading to `f` where it lies
    /// instead of copying it out (for a caller that copies it somewhere itself, as the C
    /// client does).
    ///
    /// # Errors
    /// [`ClientError::Receive`].
    pub fn try_latest_with<R>(
        &mut self,
        f: impl FnOnce(&PoseReading) -> R,
    ) -> Result<Option<R>, ClientError> {
        self.drain()?;
        Ok(self.touch().map(f))
    }

    /// The newest pose only if it may be acted on now ([`Freshness::Valid`]).
    pub fn latest_valid(&mut self) -> Option<PoseReading> {
        self.latest().filter(PoseReading::is_valid)
    }

    /// Waits until a pose newer than the last one returned arrives, or `timeout` passes
    /// (then `Ok(None)`).
    ///
    /// # Errors
    /// [`ClientError::Receive`] or [`ClientError::Wait`].
    pub fn wait_next(&mut self, timeout: Duration) -> Result<Option<PoseReading>, ClientError> {
        let deadline = clock::now_ns() + timeout.as_nanos() as u64;
        loop {
            self.drain()?;
            if let Some(newest) = &self.newest
                && self.returned_seq != Some(newest.pose.seq)
            {
                return Ok(self.reading());
            }
            let now = clock::now_ns();
            if now >= deadline {
                return Ok(None);
            }
            self.subscriber
                .wait(Duration::from_nanos(deadline - now))
                .map_err(ClientError::Wait)?;
        }
    }

    /// What the reader counted: poses received, rejected by validation (NaN, out of range),
    /// lost to overflow, publisher restarts.
    pub fn counters(&self) -> &ReceiveCounters {
        self.subscriber.counters()
    }

    /// Number of publishers (fusion processes) connected now: 0 means nobody fuses this tool.
    pub fn publishers(&self) -> usize {
        self.subscriber.publishers()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_shm_schema::Name;
    use posebus_transport::{Publisher, create_node_with_prefix};

    fn pose(now: u64, meas_age_ns: u64) -> FusedPose {
        let mut pose = FusedPose::EMPTY;
        pose.tool = Name::new("tool").unwrap();
        pose.status = status::FULL_OPTICAL;
        pose.valid = 1;
        pose.t_meas_ns = now - meas_age_ns;
        pose.t_tick_ns = now;
        pose.valid_for_ns = 50_000_000;
        pose.provenance = provenance::LIVE;
        pose
    }

    /// Removes the test's namespace once everything in it is dropped (declare it first).
    struct Namespace(String);

    impl Drop for Namespace {
        fn drop(&mut self) {
            posebus_transport::remove_namespace_files(&self.0);
        }
    }

    fn setup(name: &str) -> (Namespace, Node, PoseReader, Publisher<FusedPose>) {
        let namespace = Namespace(format!(
            "posebus_test_client_{name}_{}_",
            std::process::id()
        ));
        let node = create_node_with_prefix(name, &namespace.0).unwrap();
        let reader = PoseReader::open(&node, "tool").unwrap();
        let publisher = Publisher::open(&node, "posebus/fused/tool").unwrap();
        (namespace, node, reader, publisher)
    }

    #[test]
    fn an_old_pose_is_stale_even_if_it_was_valid_when_published() {
        let (_namespace, _node, mut reader, mut publisher) = setup("stale");
        let now = clock::now_ns();
        publisher.publish(&mut pose(now, 60_000_000)).unwrap();
        let reading = reader.latest().unwrap();
        assert!(matches!(reading.freshness(), Freshness::Stale { age_ns } if age_ns >= 60_000_000));
        assert!(reader.latest_valid().is_none());
        assert!(reading.tracker_from_tool().is_none(), "no pose to act on");
    }

    #[test]
    fn the_consumer_s_own_k_caps_the_engine_s() {
        let (_namespace, _node, reader, mut publisher) = setup("cap");
        let mut reader = reader.with_max_valid_for(Duration::from_millis(10));
        let now = clock::now_ns();
        // Valid by the engine's K (50 ms), too old for this consumer's (10 ms).
        publisher.publish(&mut pose(now, 20_000_000)).unwrap();
        let reading = reader.latest().unwrap();
        assert_eq!(reading.valid_for_ns(), 10_000_000);
        assert!(matches!(reading.freshness(), Freshness::Stale { .. }));
        assert!(reader.latest_valid().is_none());
        publisher
            .publish(&mut pose(clock::now_ns(), 1_000_000))
            .unwrap();
        assert!(reader.latest_valid().is_some(), "fresh enough for both");
    }

    #[test]
    fn a_measurement_time_in_the_future_is_never_valid() {
        // The channel itself refuses a pose measured after it was published; a pose stamped
        // by a clock ahead of this process's (imported from another host) is judged here.
        let now = clock::now_ns();
        let mut ahead = pose(now, 0);
        ahead.t_meas_ns = now + 5_000_000_000;
        let reading = PoseReading {
            pose: ahead,
            received_ns: now,
            read_ns: now,
            is_new: true,
            max_valid_for_ns: u64::MAX,
            accepted_provenance: provenance::LIVE,
        };
        assert_eq!(
            reading.freshness(),
            Freshness::FromTheFuture {
                ahead_ns: 5_000_000_000
            }
        );
        assert!(reading.tracker_from_tool().is_none());
        // Within the tolerance: valid.
        let slightly = PoseReading {
            pose: FusedPose {
                t_meas_ns: now + FUTURE_TOLERANCE_NS / 2,
                ..ahead
            },
            ..reading
        };
        assert_eq!(slightly.freshness(), Freshness::Valid);
    }

    #[test]
    fn the_reference_relative_pose_is_judged_on_its_own_validity_and_older_measurement() {
        let now = clock::now_ns();
        let mut p = pose(now, 1_000_000);
        let reading = |p: FusedPose| PoseReading {
            pose: p,
            received_ns: now,
            read_ns: now,
            is_new: true,
            max_valid_for_ns: u64::MAX,
            accepted_provenance: provenance::LIVE,
        };
        assert_eq!(reading(p).reference_freshness(), None, "no reference");
        assert!(reading(p).estimated_reference_from_tool().is_none());
        p.reference.reference = Name::new("patient").unwrap();
        p.reference.reference_from_tool.position_mm = [1.0, 2.0, 3.0];
        p.reference.status = 0;
        p.reference.valid = 1;
        // The reference's measurement is older than the tool's, and older than K now.
        p.reference.t_meas_ns = now - 60_000_000;
        assert!(reading(p).is_valid(), "the tool's own pose is fresh");
        assert!(matches!(
            reading(p).reference_freshness(),
            Some(Freshness::Stale { age_ns }) if age_ns >= 60_000_000
        ));
        assert!(reading(p).reference_from_tool().is_none());
        p.reference.t_meas_ns = now - 2_000_000;
        let found = reading(p).reference_from_tool().expect("valid now");
        assert_eq!(
            found.translation.vector,
            nalgebra::Vector3::new(1.0, 2.0, 3.0)
        );
        // Published invalid because of the reference: said so, and not to act on.
        p.reference.valid = 0;
        p.reference.status = reference_status::REFERENCE_INVALID;
        assert_eq!(
            reading(p).reference_freshness(),
            Some(Freshness::Invalid {
                status: reference_status::REFERENCE_INVALID
            })
        );
        assert!(reading(p).reference_from_tool().is_none());
        assert!(reading(p).estimated_reference_from_tool().is_some());
    }

    #[test]
    fn only_accepted_provenance_is_valid_and_live_alone_by_default() {
        let (_namespace, node, mut reader, mut publisher) = setup("provenance");
        let mut bench = PoseReader::open(&node, "tool")
            .unwrap()
            .accepting(provenance::LIVE | provenance::EMULATED | provenance::SIMULATED);
        for (bits, by_default, on_the_bench) in [
            (provenance::LIVE, true, true),
            (provenance::EMULATED, false, true),
            (provenance::SIMULATED, false, true),
            (provenance::LIVE | provenance::EMULATED, false, true),
            (provenance::REPLAY, false, false),
            (provenance::LIVE | provenance::REPLAY, false, false),
        ] {
            let mut p = pose(clock::now_ns(), 1_000_000);
            p.provenance = bits;
            publisher.publish(&mut p).unwrap();
            let reading = reader.latest().unwrap();
            assert_eq!(reading.is_valid(), by_default, "{bits:#b} by default");
            if !by_default {
                assert_eq!(
                    reading.freshness(),
                    Freshness::NotAccepted { provenance: bits }
                );
                assert!(reading.tracker_from_tool().is_none());
            }
            assert_eq!(
                bench.latest_valid().is_some(),
                on_the_bench,
                "{bits:#b} on the bench"
            );
        }
    }

    #[test]
    fn invalid_and_malformed_poses_are_never_returned_as_valid() {
        let (_namespace, _node, mut reader, mut publisher) = setup("invalid");
        let now = clock::now_ns();
        let mut never_seen = pose(now, 0);
        never_seen.valid = 0;
        never_seen.status = status::NOT_INITIALIZED;
        publisher.publish(&mut never_seen).unwrap();
        assert_eq!(
            reader.latest().unwrap().freshness(),
            Freshness::Invalid {
                status: status::NOT_INITIALIZED
            }
        );

        let mut nan = pose(now, 1_000_000);
        nan.tracker_from_tool.position_mm[0] = f64::NAN;
        publisher.publish(&mut nan).unwrap();
        let reading = reader.latest().unwrap();
        assert!(
            !reading.is_new,
            "the NaN pose was rejected; the previous one is returned again"
        );
        assert_eq!(reader.counters().rejected, 1);
    }

    #[test]
    fn wait_next_returns_each_new_pose_once_and_times_out() {
        let (_namespace, _node, mut reader, mut publisher) = setup("wait");
        assert!(
            reader
                .wait_next(Duration::from_millis(20))
                .unwrap()
                .is_none()
        );
        publisher
            .publish(&mut pose(clock::now_ns(), 1_000_000))
            .unwrap();
        let first = reader
            .wait_next(Duration::from_millis(100))
            .unwrap()
            .unwrap();
        assert!(first.is_new && first.is_valid());
        assert!(
            reader
                .wait_next(Duration::from_millis(20))
                .unwrap()
                .is_none(),
            "no second pose"
        );
    }
}
