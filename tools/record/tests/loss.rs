//! The recorder's loss accounting under real loss, in-process over shared memory: a burst
//! far beyond what the subscriber queue and the writer hand-over can hold loses samples,
//! and the reported `lost` equals the gaps in the recorded sequence numbers exactly; a
//! publisher that never pauses does not keep a stopped recorder from finishing its file.
//!
//! One test function (this file is its own process): the recorder finds channels in the
//! namespace of `POSEBUS_IPC_PREFIX`, which is set once, before any thread starts.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use posebus_record::recorder::{RecordOptions, RecordSummary, record};
use posebus_record::{Sample, Strictness, WriterOptions, scan};
use posebus_shm_schema::{FusedPose, Name, status};
use posebus_transport::{Publisher, create_node};

fn pose() -> FusedPose {
    let mut pose = FusedPose::EMPTY;
    pose.tool = Name::new("pointer").unwrap();
    pose.status = status::PREDICTED_ONLY;
    pose
}

/// The sequence numbers of the raw samples recorded on `service`, in file order.
fn recorded_seqs(path: &Path, service: &str) -> Vec<u64> {
    let mut seqs = Vec::new();
    scan(path, Strictness::Strict, |m| {
        if m.channel.topic == service
            && let Some(kind) = m.channel.kind
        {
            seqs.push(Sample::from_raw(kind, m.data).unwrap().seq());
        }
        true
    })
    .unwrap();
    seqs
}

fn gaps(seqs: &[u64]) -> u64 {
    seqs.windows(2).map(|w| w[1] - w[0] - 1).sum()
}

/// Runs `record` in a thread until `stop`; gives up (fails) after a minute.
fn recorder(
    path: &Path,
    patterns: Vec<String>,
    stop: Arc<AtomicBool>,
) -> std::sync::mpsc::Receiver<RecordSummary> {
    let (tx, rx) = std::sync::mpsc::channel();
    let path = path.to_path_buf();
    std::thread::spawn(move || {
        let node = create_node("loss-recorder").unwrap();
        let options = RecordOptions {
            patterns,
            duration_ns: None,
            writer: WriterOptions::default(),
        };
        let summary = record(&node, &path, &options, &stop, |_| {}).unwrap();
        let _ = tx.send(summary);
    });
    rx
}

fn wait_for_subscriber(publisher: &Publisher<FusedPose>) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while publisher.subscribers() == 0 {
        assert!(Instant::now() < deadline, "the recorder never subscribed");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn loss_is_counted_exactly_and_an_overloaded_recorder_still_stops() {
    let prefix = format!("pbt_recloss_{}_", std::process::id());
    // SAFETY: no other thread runs yet in this test process (one test function).
    unsafe { std::env::set_var(posebus_transport::PREFIX_ENV, &prefix) };
    let dir = tempfile::tempdir().unwrap();
    let node = create_node("loss-publisher").unwrap();

    // 1. A burst of 50 000 poses, published as fast as shared memory takes them, while the
    //    writer encodes each one twice (raw and JSON): the 512-deep queue overflows.
    let service = "posebus/fused/burst";
    let path = dir.path().join("burst.mcap");
    let mut publisher = Publisher::<FusedPose>::open(&node, service).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let done = recorder(&path, vec![service.into()], Arc::clone(&stop));
    wait_for_subscriber(&publisher);
    let mut sample = pose();
    const BURST: u64 = 50_000;
    for _ in 0..BURST {
        publisher.publish(&mut sample).unwrap();
    }
    // Quiet: everything still queued is drained before the stop (a second of margin for a
    // stalled VM is not needed for correctness, only for the drain to be complete).
    std::thread::sleep(Duration::from_secs(2));
    stop.store(true, Ordering::Relaxed);
    let summary = done
        .recv_timeout(Duration::from_secs(60))
        .expect("the recorder stops");
    let tally = &summary.channels[0];
    let seqs = recorded_seqs(&path, service);
    assert_eq!(tally.received, seqs.len() as u64);
    assert!(
        tally.lost > 0,
        "a burst of {BURST} must overflow: {tally:?}"
    );
    assert_eq!(tally.dropped_at_stop, 0, "{tally:?}");
    assert_eq!(tally.lost, gaps(&seqs), "lost = the gaps in the file");
    // Every sample of the burst is accounted for: recorded, or lost between two recorded
    // ones, or lost before the first recorded one (the subscriber cannot see those as a
    // gap) or after the last.
    assert!(tally.received + tally.lost <= BURST);
    assert!(seqs.windows(2).all(|w| w[1] > w[0]));

    // 2. A publisher that never pauses: the stop drains for at most half a second, then
    //    the file is finished; what was left is counted as lost.
    let service = "posebus/fused/flood";
    let path = dir.path().join("flood.mcap");
    let flooding = Arc::new(AtomicBool::new(true));
    let subscribed = Arc::new(AtomicBool::new(false));
    let flood = {
        let flooding = Arc::clone(&flooding);
        let subscribed = Arc::clone(&subscribed);
        std::thread::spawn(move || {
            let node = create_node("loss-flood").unwrap();
            let mut publisher = Publisher::<FusedPose>::open(&node, service).unwrap();
            wait_for_subscriber(&publisher);
            subscribed.store(true, Ordering::Relaxed);
            let mut sample = pose();
            while flooding.load(Ordering::Relaxed) {
                publisher.publish(&mut sample).unwrap();
            }
            publisher.next_seq()
        })
    };
    let stop = Arc::new(AtomicBool::new(false));
    let done = recorder(&path, vec![service.into()], Arc::clone(&stop));
    let deadline = Instant::now() + Duration::from_secs(30);
    while !subscribed.load(Ordering::Relaxed) {
        assert!(Instant::now() < deadline, "the flood never started");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_secs(1));
    stop.store(true, Ordering::Relaxed);
    let summary = done.recv_timeout(Duration::from_secs(60));
    flooding.store(false, Ordering::Relaxed);
    let published = flood.join().unwrap();
    let summary = summary.expect("a flooded recorder stops (its drain is bounded)");
    let tally = &summary.channels[0];
    let seqs = recorded_seqs(&path, service);
    assert_eq!(tally.received, seqs.len() as u64, "{tally:?}");
    // The gaps between recorded samples, plus what the cut drain took out of shared memory
    // after the last recorded one (and the gap before those).
    assert!(
        tally.lost >= gaps(&seqs) + tally.dropped_at_stop,
        "{tally:?}"
    );
    assert!(tally.received + tally.lost <= published, "{tally:?}");
    assert!(tally.lost > 0, "{tally:?}");
}
