//! Export: a deployment's channels put on Zenoh, and the clock exchanges answered.

use std::sync::Arc;
use std::time::Duration;

use bytemuck::Pod;
use posebus_rt::Shutdown;
use posebus_shm_schema::services::Topic;
use posebus_transport::Subscriber;
use tracing::warn;
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::Queryable;
use zenoh::{Session, Wait};

use crate::wire::{self, ClockReply};
use crate::{Counters, ExportClock, Stamped};

/// How long a reader sleeps on its channel before looking at the shutdown flag.
const WAKE_UP: Duration = Duration::from_millis(100);

/// Reads the iceoryx2 channel `service` and puts every sample on Zenoh at `key`, its stamps
/// in `clock`, until `stop`. Runs on a thread of its own: the reader of a channel with a
/// queue of 16 samples (a Zenoh hiccup longer than that loses the oldest, counted by the
/// channel's sequence numbers, and never delays the publisher).
///
/// # Errors
/// The iceoryx2 channel or the Zenoh publisher cannot be opened.
pub fn export_channel<T: Topic + Pod + Stamped>(
    session: &Session,
    service: &str,
    key: &str,
    clock: ExportClock,
    exported: impl Fn(&Counters),
    counters: &Counters,
    stop: &Shutdown,
) -> anyhow::Result<()> {
    let node_name = format!("bridge-{}", service.replace('/', "-"));
    let node = posebus_transport::create_node(&node_name)?;
    let mut subscriber = Subscriber::<T>::open(&node, service, 16)?;
    let publisher = session
        .declare_publisher(key.to_string())
        .encoding(Encoding::from(wire::encoding_of::<T>()))
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the Zenoh publisher {key}: {e}"))?;
    while !stop.requested() {
        // A signal interrupts the wait: the flag is looked at next.
        let _ = subscriber.wait(WAKE_UP);
        loop {
            let mut sample = match subscriber.receive_copy() {
                Ok(Some(sample)) => sample,
                Ok(None) => break,
                Err(e) => {
                    warn!(service, error = ?e, "cannot receive");
                    break;
                }
            };
            sample.map_stamps(|t| clock.from_host(t));
            match publisher.put(wire::encode(&sample).to_vec()).wait() {
                Ok(()) => exported(counters),
                Err(e) => {
                    Counters::bump(&counters.put_errors);
                    warn!(key, error = %e, "Zenoh refused a sample");
                }
            }
        }
    }
    Ok(())
}

/// Answers clock exchanges on `posebus/<name>/clock` with `clock`'s times, on Zenoh's
/// receive thread (no queue between the query's arrival and `t2`).
///
/// # Errors
/// The queryable cannot be declared.
pub fn answer_clock_exchanges(
    session: &Session,
    name: &str,
    clock: ExportClock,
    counters: Arc<Counters>,
) -> anyhow::Result<Queryable<()>> {
    let key = wire::clock_key(name);
    let encoding = wire::encoding_with_schema(wire::CLOCK_REPLY_TYPE);
    session
        .declare_queryable(key.clone())
        .callback(move |query| {
            let t2_ns = clock.now_ns();
            let t1 = query
                .payload()
                .and_then(|p| wire::clock_query_t1(&p.to_bytes()));
            let Some(t1_ns) = t1 else {
                Counters::bump(&counters.bad_clock_queries);
                return;
            };
            let reply = ClockReply {
                t1_ns,
                t2_ns,
                t3_ns: clock.now_ns(),
            };
            match query
                .reply(query.key_expr().clone(), reply.to_bytes().to_vec())
                .encoding(Encoding::from(encoding.clone()))
                .wait()
            {
                Ok(()) => Counters::bump(&counters.clock_replies),
                Err(e) => warn!(error = %e, "cannot answer a clock exchange"),
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the Zenoh queryable {key}: {e}"))
}
