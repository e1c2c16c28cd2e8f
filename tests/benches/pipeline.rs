//! Pipeline benchmark (prints figures; asserts nothing). Build the release binaries first:
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench pipeline -- [--rounds N] [--seconds S] [--soak SECS]
//! ```
//!
//! In one session, alternating rounds (so the VM's stalls hit every side alike):
//! - **posebus**: simulator + fusion process (1 kHz, pinned, `SCHED_FIFO`); this process
//!   reads `posebus/fused/pointer` with the client library's `wait_next` and measures
//!   publish-to-receive latency (`t_publish_ns` stamped right before `send`).
//! - **bare**: simulator + a bare iceoryx2 publisher process (same payload type and QoS,
//!   same 1 kHz pinned `SCHED_FIFO` `clock_nanosleep` loop, notify after send); this process
//!   waits on the event and receives, with raw iceoryx2 calls.
//! - **cyclictest**: simulator + `cyclictest -m -p 80 -a 1 -i 1000` (the fusion's settings).
//!
//! Reported: medians per round and the median over rounds, the posebus/bare latency ratio,
//! the fusion's wake-up lateness median next to cyclictest's. `--soak SECS` then runs the
//! default deployment (simulator, fusion, robot loop) that long and reports each process's
//! resident memory after a 10 s warm-up and at the end, and the fusion's CPU share.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use posebus_client::PoseReader;
use posebus_rt::{DeadlineLoop, RealtimeRequest, Shutdown, realtime};
use posebus_shm_schema::FusedPose;
use posebus_shm_schema::clock;
use posebus_shm_schema::services::Topic;
use posebus_tests::{Namespace, Proc};
use posebus_transport::iceoryx2::prelude::*;

const BARE_SERVICE: &str = "bench/bare/pose";

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--bare-publisher") {
        bare_publisher(&args[i + 1], args[i + 2].parse().expect("seconds"));
        return;
    }
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 20);
    let soak = value("--soak", 0);
    let _ = posebus_tests::bin("posebus-fusion");
    println!(
        "pipeline benchmark: {rounds} rounds x {seconds} s per side, release binaries in {}",
        posebus_tests::bin_dir().display()
    );
    let _rt = realtime::apply(&RealtimeRequest {
        fifo_priority: Some(70),
        cpu: Some(0),
        ..Default::default()
    });

    let (mut posebus, mut bare, mut fusion_late, mut cyclic_late) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for round in 1..=rounds {
        let (latency, lateness) = posebus_round(seconds);
        let bare_latency = bare_round(seconds);
        let cyclic = cyclictest_round(seconds);
        println!(
            "round {round}: publish->receive p50 posebus {:.1} us, bare iceoryx2 {:.1} us | wake-up lateness p50 fusion {:.1} us, cyclictest {:.1} us",
            latency.0 as f64 / 1e3,
            bare_latency.0 as f64 / 1e3,
            lateness as f64 / 1e3,
            cyclic as f64 / 1e3
        );
        println!(
            "         p90/p99 posebus {:.1}/{:.1} us, bare {:.1}/{:.1} us; samples {} / {}",
            latency.1 as f64 / 1e3,
            latency.2 as f64 / 1e3,
            bare_latency.1 as f64 / 1e3,
            bare_latency.2 as f64 / 1e3,
            latency.3,
            bare_latency.3
        );
        posebus.push(latency.0);
        bare.push(bare_latency.0);
        fusion_late.push(lateness);
        cyclic_late.push(cyclic);
    }
    let (p, b, f, c) = (
        median(&mut posebus),
        median(&mut bare),
        median(&mut fusion_late),
        median(&mut cyclic_late),
    );
    println!(
        "RESULT publish->receive median: posebus {:.1} us, bare iceoryx2 {:.1} us, ratio {:.2} (target <= 1.2)",
        p as f64 / 1e3,
        b as f64 / 1e3,
        p as f64 / b as f64
    );
    println!(
        "RESULT wake-up lateness median: fusion {:.1} us, cyclictest {:.1} us, ratio {:.2} (target <= 1.1)",
        f as f64 / 1e3,
        c as f64 / 1e3,
        f as f64 / c as f64
    );
    if soak > 0 {
        soak_run(soak);
    }
}

fn median(v: &mut [u64]) -> u64 {
    v.sort_unstable();
    v[v.len() / 2]
}

/// (p50, p90, p99, count) of a latency sample set, ns.
fn percentiles(mut v: Vec<u64>) -> (u64, u64, u64, usize) {
    v.sort_unstable();
    let at = |q: f64| v[((v.len() - 1) as f64 * q) as usize];
    (at(0.5), at(0.9), at(0.99), v.len())
}

/// The default deployment with the simulator publishing the devices' frames directly: the
/// latency rounds measure the engine and the transport, not the serial path.
fn direct_config(ns: &Namespace) -> String {
    ns.file("direct.toml", &posebus_tests::direct_default_deployment())
        .display()
        .to_string()
}

fn posebus_round(seconds: u64) -> ((u64, u64, u64, usize), u64) {
    let ns = Namespace::new("bench_posebus");
    let node = ns.node("bench");
    // The simulator's poses: accepted for the measurement.
    let mut reader = PoseReader::open(&node, "pointer")
        .expect("reader")
        .accepting(posebus_shm_schema::provenance::ALL);
    let config = direct_config(&ns);
    let _sim = ns.spawn("posebus-sim", &["--config", &config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", &config]);
    let warm_up = Instant::now() + Duration::from_secs(2);
    let end = warm_up + Duration::from_secs(seconds);
    let mut latencies = Vec::with_capacity((seconds * 1100) as usize);
    while Instant::now() < end {
        if let Ok(Some(reading)) = reader.wait_next(Duration::from_millis(100))
            && Instant::now() > warm_up
        {
            latencies.push(reading.receive_latency_ns());
        }
    }
    assert!(fusion.terminate().success(), "{}", fusion.stderr());
    let summary: serde_json::Value =
        serde_json::from_str(fusion.stdout().trim()).expect("fusion summary");
    (
        percentiles(latencies),
        summary["lateness_ns"]["p50"]
            .as_u64()
            .expect("lateness p50"),
    )
}

fn open_bare(
    node: &Node<ipc::Service>,
) -> (
    posebus_transport::iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        ipc::Service,
        FusedPose,
        (),
    >,
    posebus_transport::iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
) {
    let q = FusedPose::QOS;
    let name = ServiceName::new(BARE_SERVICE).unwrap();
    let pubsub = node
        .service_builder(&name)
        .publish_subscribe::<FusedPose>()
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .subscriber_max_buffer_size(q.subscriber_max_buffer_size)
        .history_size(q.history_size)
        .subscriber_max_borrowed_samples(q.subscriber_max_borrowed_samples)
        .enable_safe_overflow(true)
        .open_or_create()
        .expect("bare service");
    let event = node
        .service_builder(&name)
        .event()
        .open_or_create()
        .expect("bare event");
    (pubsub, event)
}

/// The bare publisher process: the fusion's loop without the fusion.
fn bare_publisher(prefix: &str, seconds: u64) {
    let node = posebus_transport::create_node_with_prefix("bench-bare-publisher", prefix).unwrap();
    let (pubsub, event) = open_bare(&node);
    let publisher = pubsub.publisher_builder().create().unwrap();
    let notifier = event.notifier_builder().create().unwrap();
    let _rt = realtime::apply(&RealtimeRequest {
        cpu: Some(1),
        fifo_priority: Some(80),
        lock_memory: true,
        cpu_dma_latency_us: Some(0),
    });
    let shutdown = Shutdown::install().unwrap();
    let mut ticks = DeadlineLoop::starting_now(1_000_000);
    let end = clock::now_ns() + seconds * 1_000_000_000;
    let mut pose = FusedPose::EMPTY;
    while let Some(tick) = ticks.wait(shutdown.flag()) {
        pose.seq += 1;
        pose.t_tick_ns = tick.deadline_ns;
        let sample = publisher.loan_uninit().unwrap();
        pose.t_publish_ns = clock::now_ns();
        sample.write_payload(pose).send().unwrap();
        let _ = notifier.notify();
        if tick.deadline_ns >= end {
            break;
        }
    }
}

fn bare_round(seconds: u64) -> (u64, u64, u64, usize) {
    let ns = Namespace::new("bench_bare");
    let node = ns.node("bench");
    let (pubsub, event) = open_bare(&node);
    let subscriber = pubsub.subscriber_builder().buffer_size(1).create().unwrap();
    let listener = event.listener_builder().create().unwrap();
    let _sim = ns.spawn("posebus-sim", &["--config", &direct_config(&ns)]);
    let mut command = Command::new(std::env::current_exe().unwrap());
    command
        .args(["--bare-publisher", &ns.prefix, &(seconds + 3).to_string()])
        .stdout(Stdio::null());
    let mut publisher = Proc::spawn("bare publisher", command);
    let warm_up = Instant::now() + Duration::from_secs(2);
    let end = warm_up + Duration::from_secs(seconds);
    let mut latencies = Vec::with_capacity((seconds * 1100) as usize);
    while Instant::now() < end {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        while let Ok(Some(sample)) = subscriber.receive() {
            let received = clock::now_ns();
            if Instant::now() > warm_up {
                latencies.push(received.saturating_sub(sample.t_publish_ns));
            }
        }
    }
    publisher.terminate();
    percentiles(latencies)
}

/// Median wake-up latency of cyclictest with the fusion's settings, ns.
fn cyclictest_round(seconds: u64) -> u64 {
    let ns = Namespace::new("bench_cyclic");
    let _sim = ns.spawn("posebus-sim", &["--config", &direct_config(&ns)]);
    let output = Command::new("cyclictest")
        .args([
            "-m",
            "-p",
            "80",
            "-a",
            "1",
            "-t",
            "1",
            "-i",
            "1000",
            "-q",
            "-h",
            "20000",
            "-D",
            &seconds.to_string(),
        ])
        .output()
        .expect("cyclictest (Debian package rt-tests) runs");
    let text = String::from_utf8_lossy(&output.stdout);
    let mut histogram = Vec::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let mut fields = line.split_whitespace();
        if let (Some(us), Some(count)) = (fields.next(), fields.next())
            && let (Ok(us), Ok(count)) = (us.parse::<u64>(), count.parse::<u64>())
        {
            histogram.push((us, count));
        }
    }
    let total: u64 = histogram.iter().map(|(_, c)| c).sum();
    let mut below = 0;
    for (us, count) in histogram {
        below += count;
        if below * 2 >= total {
            return us * 1_000;
        }
    }
    panic!("cyclictest printed no histogram:\n{text}");
}

fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after_name = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let fields: Vec<&str> = after_name.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of /proc/PID/stat (12 and 13 after the name).
    fields
        .get(11)
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0)
        + fields
            .get(12)
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
}

fn soak_run(seconds: u64) {
    println!("soak: default deployment (emulated Polaris and Aurora, NDI drivers) for {seconds} s");
    let ns = Namespace::new("bench_soak");
    let mut procs = [
        ns.spawn("posebus-sim", &[]),
        ns.spawn("posebus-ndi", &["--device", "optical"]),
        ns.spawn("posebus-ndi", &["--device", "em"]),
        ns.spawn("posebus-fusion", &[]),
        ns.spawn("posebus-robot-loop", &[]),
    ];
    let names = [
        "posebus-sim",
        "posebus-ndi optical",
        "posebus-ndi em",
        "posebus-fusion",
        "posebus-robot-loop",
    ];
    std::thread::sleep(Duration::from_secs(10));
    let warm: Vec<u64> = procs.iter().map(|p| rss_kb(p.pid())).collect();
    let cpu_start: Vec<u64> = procs.iter().map(|p| cpu_ticks(p.pid())).collect();
    let start = Instant::now();
    std::thread::sleep(Duration::from_secs(seconds.saturating_sub(10).max(1)));
    let end: Vec<u64> = procs.iter().map(|p| rss_kb(p.pid())).collect();
    let ticks_per_s = 100.0; // USER_HZ on Linux
    let wall_s = start.elapsed().as_secs_f64();
    for (i, name) in names.iter().enumerate() {
        let cpu_s = (cpu_ticks(procs[i].pid()) - cpu_start[i]) as f64 / ticks_per_s;
        println!(
            "RESULT soak {name}: RSS {} kB after warm-up, {} kB after {seconds} s (growth {} kB); CPU {:.2}% of one core",
            warm[i],
            end[i],
            end[i] as i64 - warm[i] as i64,
            100.0 * cpu_s / wall_s
        );
    }
    for p in &mut procs {
        p.terminate();
    }
    println!("fusion summary: {}", procs[3].stdout().trim());
}
