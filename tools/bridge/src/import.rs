//! Import: a remote deployment's clock measured, its fused poses republished here with
//! their stamps in the local clock.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use posebus_rt::Shutdown;
use posebus_shm_schema::{
    FusedPose, MAX_TOOLS, Name, PeerClock, clock, peer_clock_flags, services,
};
use posebus_transport::iceoryx2::prelude::ipc_threadsafe;
use posebus_transport::{Publisher, ThreadSafeNode};
use tracing::{info, warn};
use zenoh::query::ConsolidationMode;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use crate::clock::{ClockEstimate, ClockEstimator, Exchange};
use crate::wire::{self, ClockReply};
use crate::{Counters, Stamped};

/// The newest estimate of a peer's clock, shared by its clock thread and its pose thread.
pub type SharedEstimate = Arc<Mutex<Option<ClockEstimate>>>;

/// How long an exchange may take before it counts as lost.
const EXCHANGE_TIMEOUT: Duration = Duration::from_millis(500);
/// No exchange answered for this long: the peer is lost.
const PEER_LOST_AFTER_NS: u64 = 1_000_000_000;

/// Exchanges clock readings with `peer`'s bridge `rate_hz` times a second until `stop`,
/// keeps `estimate` up to date and publishes each estimate on
/// `posebus/remote/<peer>/clock`.
///
/// # Errors
/// The local channel cannot be opened.
pub fn measure_clock(
    session: &Session,
    peer: &str,
    rate_hz: f64,
    estimate: &SharedEstimate,
    stop: &Shutdown,
) -> anyhow::Result<()> {
    let node = posebus_transport::create_node(&format!("bridge-clock-{peer}"))?;
    let mut publisher = Publisher::<PeerClock>::open(&node, &services::remote_clock(peer))?;
    let mut report = PeerClock::EMPTY;
    report.peer = Name::new(peer).map_err(|e| anyhow::anyhow!("peer name {peer:?}: {e}"))?;
    let key = wire::clock_key(peer);
    let reply_encoding = wire::encoding_with_schema(wire::CLOCK_REPLY_TYPE);
    let mut estimator = ClockEstimator::default();
    let period_ns = (1e9 / rate_hz) as u64;
    let started_ns = clock::now_ns();
    let mut next_ns = started_ns;
    let mut was_lost = false;
    while !stop.requested() {
        if clock::sleep_until_ns(next_ns, || stop.requested()).is_err() {
            break;
        }
        next_ns = next_ns.saturating_add(period_ns).max(clock::now_ns());
        match exchange(session, &key, &reply_encoding) {
            Some(e) => {
                estimator.add(e);
                report.exchanges += 1;
                report.t_last_exchange_ns = e.t4_ns;
            }
            None => report.lost_exchanges += 1,
        }
        let now = clock::now_ns();
        let fitted = estimator.estimate();
        report.flags = 0;
        if let Some(fit) = &fitted {
            report.flags |= peer_clock_flags::SYNCHRONIZED;
            if fit.drift_estimated {
                report.flags |= peer_clock_flags::DRIFT_ESTIMATED;
            }
            report.t_estimate_ns = fit.model.t_ref_ns;
            report.offset_ns = fit.model.offset_ns.round() as i64;
            report.offset_bound_ns = fit.offset_bound_ns.ceil() as u64;
            report.offset_sigma_ns = fit.offset_sigma_ns;
            report.drift_ms_per_min = fit.model.drift_ms_per_min();
            report.drift_sigma_ms_per_min = fit.drift_sigma_ms_per_min();
            report.drift_bound_ms_per_min = fit.drift_bound_ms_per_min();
            report.min_round_trip_ns = fit.min_round_trip_ns;
            report.exchanges_used = fit.used as u32;
        }
        let last_answer = report.t_last_exchange_ns.max(started_ns);
        let lost = now.saturating_sub(last_answer) > PEER_LOST_AFTER_NS;
        if lost {
            report.flags |= peer_clock_flags::PEER_LOST;
        }
        if lost != was_lost {
            if lost {
                warn!(
                    peer,
                    "no clock exchange answered for a second: the peer is lost"
                );
            } else {
                info!(peer, "the peer answers clock exchanges");
            }
            was_lost = lost;
        }
        *estimate.lock().unwrap_or_else(|e| e.into_inner()) = fitted;
        if let Err(e) = publisher.publish(&mut report) {
            warn!(peer, error = ?e, "cannot publish the clock estimate");
        }
    }
    Ok(())
}

/// One exchange with the queryable `key`: the first well-formed reply to this query.
fn exchange(session: &Session, key: &str, reply_encoding: &str) -> Option<Exchange> {
    let (sender, replies) = mpsc::sync_channel::<(Vec<u8>, String, u64)>(4);
    let t1_ns = clock::now_ns();
    session
        .get(key)
        .payload(t1_ns.to_le_bytes().to_vec())
        // Each reply as it arrives (Zenoh's default may hold it until the query ends).
        .consolidation(ConsolidationMode::None)
        .timeout(EXCHANGE_TIMEOUT)
        .callback(move |reply| {
            // t4 first, on Zenoh's receive thread: no queue before it.
            let t4_ns = clock::now_ns();
            if let Ok(sample) = reply.result() {
                let _ = sender.try_send((
                    sample.payload().to_bytes().into_owned(),
                    sample.encoding().to_string(),
                    t4_ns,
                ));
            }
        })
        .wait()
        .ok()?;
    while let Ok((payload, encoding, t4_ns)) = replies.recv_timeout(EXCHANGE_TIMEOUT) {
        let reply = ClockReply::from_bytes(&payload).filter(|_| encoding == reply_encoding);
        if let Some(reply) = reply.filter(|r| r.t1_ns == t1_ns) {
            return Exchange::new(t1_ns, reply.t2_ns, reply.t3_ns, t4_ns);
        }
    }
    None
}

/// A remote tool's local channel.
struct ImportedTool {
    tool: String,
    publisher: Publisher<FusedPose, ipc_threadsafe::Service>,
    last_remote_seq: Option<u64>,
}

/// What the import callback keeps between samples.
struct Importer {
    peer: String,
    node: ThreadSafeNode,
    tools: Vec<ImportedTool>,
    refusals_logged: u32,
    /// Why importing cannot go on (a local channel that cannot be opened).
    failure: Option<String>,
}

impl Importer {
    /// Checks, translates and republishes one received sample.
    fn import(&mut self, sample: &Sample, estimate: &SharedEstimate, counters: &Counters) {
        let decoded = decode_pose(
            &self.peer,
            sample.key_expr().as_str(),
            &sample.encoding().to_string(),
            &sample.payload().to_bytes(),
        );
        let pose = match decoded {
            Ok(pose) => pose,
            Err(why) => {
                Counters::bump(&counters.rejected);
                if self.refusals_logged < 10 {
                    self.refusals_logged += 1;
                    warn!(peer = self.peer, key = %sample.key_expr(), "refused a sample: {why}");
                }
                return;
            }
        };
        let fit = *estimate.lock().unwrap_or_else(|e| e.into_inner());
        let Some(fit) = fit else {
            Counters::bump(&counters.unsynchronized);
            return;
        };
        let Some(mut pose) = translate(pose, &fit, clock::now_ns()) else {
            Counters::bump(&counters.future);
            return;
        };
        let tool = pose.tool.as_str().unwrap_or_default().to_string();
        let index = match self.tools.iter().position(|t| t.tool == tool) {
            Some(i) => i,
            None if self.tools.len() < MAX_TOOLS => {
                let service = services::remote_fused(&self.peer, &tool);
                match Publisher::open_threadsafe(&self.node, &service) {
                    Ok(publisher) => {
                        info!(peer = self.peer, tool, service, "importing a tool");
                        self.tools.push(ImportedTool {
                            publisher,
                            tool,
                            last_remote_seq: None,
                        });
                        self.tools.len() - 1
                    }
                    Err(e) => {
                        self.failure = Some(format!("cannot open {service}: {e}"));
                        return;
                    }
                }
            }
            None => {
                Counters::bump(&counters.rejected);
                return;
            }
        };
        let imported = &mut self.tools[index];
        if let Some(last) = imported.last_remote_seq
            && pose.seq > last + 1
        {
            counters
                .remote_gaps
                .fetch_add(pose.seq - last - 1, std::sync::atomic::Ordering::Relaxed);
        }
        imported.last_remote_seq = Some(pose.seq);
        match imported.publisher.publish(&mut pose) {
            Ok(_) => Counters::bump(&counters.imported),
            Err(e) => warn!(peer = self.peer, error = ?e, "cannot republish a pose"),
        }
    }
}

/// Receives `peer`'s fused poses until `stop` and republishes each on
/// `posebus/remote/<peer>/fused/<tool>` with its stamps translated by `estimate`. Each pose
/// is republished from Zenoh's receive callback (through thread-safe iceoryx2 ports), so no
/// thread hand-off adds its wake-up to the hop.
///
/// # Errors
/// The Zenoh subscriber or a local channel cannot be opened.
pub fn import_poses(
    session: &Session,
    peer: &str,
    estimate: &SharedEstimate,
    counters: &Arc<Counters>,
    stop: &Shutdown,
) -> anyhow::Result<()> {
    let importer = Arc::new(Mutex::new(Importer {
        peer: peer.to_string(),
        node: posebus_transport::create_threadsafe_node(&format!("bridge-import-{peer}"))?,
        tools: Vec::new(),
        refusals_logged: 0,
        failure: None,
    }));
    let key = wire::all_fused_key(peer);
    let subscriber = {
        let (importer, estimate, counters) = (importer.clone(), estimate.clone(), counters.clone());
        session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let mut importer = importer.lock().unwrap_or_else(|e| e.into_inner());
                if importer.failure.is_none() {
                    importer.import(&sample, &estimate, &counters);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare the Zenoh subscriber {key}: {e}"))?
    };
    while !stop.requested() {
        let _ = clock::sleep_ns(100_000_000, || stop.requested());
        let failure = importer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .failure
            .take();
        if let Some(why) = failure {
            anyhow::bail!("importing {peer}: {why}");
        }
    }
    drop(subscriber);
    Ok(())
}

/// A received fused pose of `peer`, checked: its key names a tool, its encoding and size
/// are the schema's, it passes validation and names the tool its key does.
///
/// # Errors
/// What is wrong, for the log.
pub fn decode_pose(
    peer: &str,
    key: &str,
    encoding: &str,
    payload: &[u8],
) -> Result<FusedPose, String> {
    let tool = wire::tool_of_key(peer, key).ok_or_else(|| format!("{key} is not a tool's key"))?;
    let pose = wire::decode::<FusedPose>(encoding, payload).map_err(|e| e.to_string())?;
    if pose.tool.as_str() != Some(tool) {
        return Err(format!(
            "the pose names tool {:?}, its key {tool:?}",
            pose.tool.as_str()
        ));
    }
    Ok(pose)
}

/// `pose` (stamped by the remote clock) in the local clock of `fit`, with the bound on the
/// clock's error taken off its validity bound; `None` if a translated stamp lies after
/// `now_ns` (the estimate is off by more than the link's delay, or the pose is not the
/// peer's).
pub fn translate(mut pose: FusedPose, fit: &ClockEstimate, now_ns: u64) -> Option<FusedPose> {
    pose.map_stamps(|t| fit.model.local_of_remote(t));
    pose.valid_for_ns = pose
        .valid_for_ns
        .saturating_sub(fit.offset_bound_ns.ceil() as u64);
    (pose.t_tick_ns <= now_ns && pose.t_meas_ns <= now_ns).then_some(pose)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ClockModel;

    fn remote_pose() -> FusedPose {
        crate::test_pose(10_250_000_000, 10_260_000_000, 10_260_010_000)
    }

    fn fit(offset_ns: f64, bound_ns: f64) -> ClockEstimate {
        ClockEstimate {
            model: ClockModel {
                t_ref_ns: 10_000_000_000,
                offset_ns,
                drift: 0.0,
            },
            offset_bound_ns: bound_ns,
            offset_sigma_ns: 0.0,
            drift_sigma: 0.0,
            drift_bound: 0.0,
            drift_estimated: false,
            min_round_trip_ns: 0,
            used: 5,
        }
    }

    #[test]
    fn stamps_come_into_the_local_clock_and_validity_loses_the_clocks_bound() {
        // The remote clock is 250 ms ahead: its 10.26 s is our 10.01 s.
        let local = translate(remote_pose(), &fit(250e6, 200_000.0), 10_020_000_000).unwrap();
        assert_eq!(local.t_meas_ns, 10_000_000_000);
        assert_eq!(local.t_tick_ns, 10_010_000_000);
        assert_eq!(local.valid_for_ns, 50_000_000 - 200_000);
        assert!(local.is_valid_at(10_020_000_000));
        // Judged with the remote stamps it would look 250 ms old.
        assert!(!remote_pose().is_valid_at(10_020_000_000 + 250_000_000 + 50_000_000));
    }

    #[test]
    fn a_pose_from_the_future_is_refused() {
        // The estimate says the remote is 250 ms behind: its stamps would be in our future.
        assert!(translate(remote_pose(), &fit(-250e6, 0.0), 10_300_000_000).is_none());
    }

    #[test]
    fn a_pose_under_another_tools_key_is_refused() {
        let pose = remote_pose();
        let encoding = wire::encoding_of::<FusedPose>();
        let bytes = wire::encode(&pose);
        assert!(decode_pose("theatre", "posebus/theatre/fused/pointer", &encoding, bytes).is_ok());
        let err =
            decode_pose("theatre", "posebus/theatre/fused/probe", &encoding, bytes).unwrap_err();
        assert!(err.contains("names tool"), "{err}");
        assert!(
            decode_pose(
                "theatre",
                "posebus/theatre/fused/pointer",
                &encoding,
                &bytes[1..]
            )
            .is_err()
        );
    }
}
