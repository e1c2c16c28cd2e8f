//! Zenoh bridge benchmark (prints figures; asserts nothing): the bridge's hop against a
//! bare Zenoh publisher/subscriber pair carrying the same payload on loopback, in one
//! session, alternating rounds so the VM's stalls hit both sides alike.
//!
//! - **bridge**: this process publishes a fused pose at 1 kHz on `posebus/fused/pointer` of
//!   one iceoryx2 namespace; the release `posebus-bridge` of that "host" exports it, a
//!   second `posebus-bridge` (another namespace, connected over TCP on loopback) imports it
//!   onto `posebus/remote/bench/fused/pointer`, where this process waits on the channel's
//!   event. Latency: receive time minus the time taken right before the first publish; and
//!   the hop alone: the imported pose's publish time (the importer's republish, this host's
//!   clock) minus the same.
//! - **bare**: a Zenoh publisher process (this binary, `--bare-publisher`) puts a payload of
//!   the same size (a `FusedPose`) at 1 kHz with the same settings the bridge uses (drop on
//!   congestion, real-time priority, express); this process's subscriber notes the receive
//!   time in Zenoh's callback. Latency: receive time minus the time taken right before the
//!   put.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench bridge -- [--rounds N] [--seconds S]
//! ```

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use posebus_shm_schema::{FusedPose, clock, provenance, services};
use posebus_tests::{Namespace, Proc, free_port};
use posebus_transport::{Publisher, Subscriber, create_node_with_prefix};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Config, Wait};

const BARE_KEY: &str = "bench/bare/fused/pointer";
const RATE_HZ: f64 = 1000.0;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--bare-publisher") {
        bare_publisher(
            args[i + 1].parse().expect("port"),
            args[i + 2].parse().expect("seconds"),
        );
        return;
    }
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 10);
    let _ = posebus_tests::bin("posebus-bridge");
    println!(
        "bridge benchmark: {rounds} rounds x {seconds} s per side at {RATE_HZ} Hz, {} B payload, release binaries in {}",
        core::mem::size_of::<FusedPose>(),
        posebus_tests::bin_dir().display()
    );
    println!("RESULT | side | p50 us | p90 us | p99 us | max us | received/sent |");
    let (mut bridge, mut hop, mut bare) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds {
        let (b, h) = bridge_round(seconds);
        let z = bare_round(seconds);
        for (side, r) in [
            ("bridge, to the reader's wake-up", &b),
            ("bridge, to the importer's republish", &h),
            ("bare zenoh, to the callback", &z),
        ] {
            println!(
                "RESULT | {side} | {:.1} | {:.1} | {:.1} | {:.1} | {}/{} |",
                r.at(0.5) / 1e3,
                r.at(0.9) / 1e3,
                r.at(0.99) / 1e3,
                r.at(1.0) / 1e3,
                r.latencies.len(),
                r.sent
            );
        }
        bridge.push(b.at(0.5));
        hop.push(h.at(0.5));
        bare.push(z.at(0.5));
    }
    let (b, h, z) = (median(&mut bridge), median(&mut hop), median(&mut bare));
    println!(
        "RESULT | median of the rounds' p50 | to the reader {:.1} us (ratio {:.2}) | to the republish {:.1} us (ratio {:.2}) | bare {:.1} us |",
        b / 1e3,
        b / z,
        h / 1e3,
        h / z,
        z / 1e3,
    );
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

struct Round {
    latencies: Vec<u64>,
    sent: usize,
}

impl Round {
    fn at(&self, q: f64) -> f64 {
        let mut sorted = self.latencies.clone();
        sorted.sort_unstable();
        if sorted.is_empty() {
            return f64::NAN;
        }
        sorted[((sorted.len() - 1) as f64 * q) as usize] as f64
    }
}

/// The pose the bridge carries, numbered through `device_frame`.
fn pose(number: u64, now_ns: u64) -> FusedPose {
    let mut pose = posebus_tests::valid_pose("pointer", provenance::SIMULATED, now_ns);
    pose.device_frame = number;
    pose
}

/// The reader's wake-up, and the importer's republish (the imported pose's publish time):
/// both counted from the publish on the exporting side.
fn bridge_round(seconds: u64) -> (Round, Round) {
    let theatre = Namespace::new("bench_bridge_a");
    let robot = Namespace::new("bench_bridge_b");
    let port = free_port();
    let exporter_config = theatre.file(
        "a.toml",
        &posebus_tests::one_tool_deployment(
            "pointer",
            &format!("[bridge]\nname = \"bench\"\nlisten = [\"tcp/127.0.0.1:{port}\"]"),
        ),
    );
    let importer_config = robot.file(
        "b.toml",
        &posebus_tests::one_tool_deployment(
            "arm",
            &format!(
                "[bridge]\nname = \"benchb\"\nlisten = []\nconnect = [\"tcp/127.0.0.1:{port}\"]\nimport = [\"bench\"]"
            ),
        ),
    );
    let duration = (seconds + 4).to_string();
    let _exporter = theatre.spawn(
        "posebus-bridge",
        &[
            "--config",
            exporter_config.to_str().unwrap(),
            "--duration",
            &duration,
        ],
    );
    let mut importer = robot.spawn(
        "posebus-bridge",
        &[
            "--config",
            importer_config.to_str().unwrap(),
            "--duration",
            &duration,
        ],
    );
    let send_times = Arc::new(Mutex::new(vec![
        0u64;
        (RATE_HZ as usize) * (seconds as usize + 4)
    ]));
    let done = Arc::new(AtomicBool::new(false));
    let publisher = {
        let (prefix, send_times, done) = (theatre.prefix.clone(), send_times.clone(), done.clone());
        std::thread::spawn(move || {
            let node = create_node_with_prefix("bench-fusion", &prefix).expect("node");
            let mut publisher = Publisher::<FusedPose>::open(&node, &services::fused("pointer"))
                .expect("publisher");
            // Warm-up: the importer estimates the clock first (5 exchanges at 20 Hz).
            std::thread::sleep(Duration::from_secs(2));
            let period_ns = (1e9 / RATE_HZ) as u64;
            let mut next = clock::now_ns();
            let capacity = send_times.lock().unwrap().len() as u64;
            for number in 1..capacity {
                let _ = clock::sleep_until_ns(next, || false);
                next += period_ns;
                let now = clock::now_ns();
                let mut p = pose(number, now);
                send_times.lock().unwrap()[number as usize] = now;
                let _ = publisher.publish(&mut p);
                if number as f64 >= RATE_HZ * seconds as f64 {
                    break;
                }
            }
            done.store(true, Ordering::Relaxed);
        })
    };
    let node = robot.node("bench-robot");
    let mut subscriber =
        Subscriber::<FusedPose>::open(&node, &services::remote_fused("bench", "pointer"), 64)
            .expect("subscriber");
    let mut arrivals = Vec::new();
    let stop_at = Instant::now() + Duration::from_secs(seconds + 8);
    while !done.load(Ordering::Relaxed) && Instant::now() < stop_at {
        let _ = subscriber.wait(Duration::from_millis(100));
        while let Ok(Some(p)) = subscriber.receive_copy() {
            arrivals.push((p.device_frame, p.t_publish_ns, clock::now_ns()));
        }
    }
    std::thread::sleep(Duration::from_millis(100));
    while let Ok(Some(p)) = subscriber.receive_copy() {
        arrivals.push((p.device_frame, p.t_publish_ns, clock::now_ns()));
    }
    publisher.join().expect("publisher");
    let sent = send_times.lock().unwrap();
    let since_sent = |n: u64, t: u64| {
        sent.get(n as usize)
            .filter(|s| **s > 0)
            .map(|s| t.saturating_sub(*s))
    };
    let latencies = arrivals
        .iter()
        .filter_map(|(n, _, t)| since_sent(*n, *t))
        .collect();
    let hop = arrivals
        .iter()
        .filter_map(|(n, p, _)| since_sent(*n, *p))
        .collect();
    let sent_count = sent.iter().filter(|s| **s > 0).count();
    importer.terminate();
    (
        Round {
            latencies,
            sent: sent_count,
        },
        Round {
            latencies: hop,
            sent: sent_count,
        },
    )
}

/// The bridge's own Zenoh settings (a peer, no scouting, no wait before a drop).
fn session_config(listen: &[String], connect: &[String]) -> Config {
    posebus_bridge::session::config_of(posebus_config::BridgeMode::Peer, listen, connect)
        .expect("the bridge's Zenoh configuration")
}

fn bare_round(seconds: u64) -> Round {
    let port = free_port();
    let mut command = std::process::Command::new(std::env::current_exe().expect("exe"));
    command.args(["--bare-publisher", &port.to_string(), &seconds.to_string()]);
    let mut publisher = Proc::spawn("bare-publisher", command);
    let session = zenoh::open(session_config(&[], &[format!("tcp/127.0.0.1:{port}")]))
        .wait()
        .expect("session");
    let latencies = Arc::new(Mutex::new(Vec::new()));
    let sink = latencies.clone();
    let _subscriber = session
        .declare_subscriber(BARE_KEY)
        .callback(move |sample| {
            let now = clock::now_ns();
            let bytes = sample.payload().to_bytes();
            let sent = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
            if sent > 0 {
                sink.lock().unwrap().push(now.saturating_sub(sent));
            }
        })
        .wait()
        .expect("subscriber");
    let stop_at = Instant::now() + Duration::from_secs(seconds + 20);
    while publisher.running() && Instant::now() < stop_at {
        std::thread::sleep(Duration::from_millis(50));
    }
    let sent = publisher.stdout().trim().parse().unwrap_or(0);
    drop(_subscriber);
    let _ = session.close().wait();
    let latencies = std::mem::take(&mut *latencies.lock().unwrap());
    Round { latencies, sent }
}

/// The bare side's publisher: a pose-sized payload at 1 kHz, the put's time in its first 8
/// bytes; prints how many it put.
fn bare_publisher(port: u16, seconds: u64) {
    let session = zenoh::open(session_config(&[format!("tcp/127.0.0.1:{port}")], &[]))
        .wait()
        .expect("session");
    let publisher = session
        .declare_publisher(BARE_KEY)
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .expect("publisher");
    let started = Instant::now();
    while !publisher
        .matching_status()
        .wait()
        .expect("matching")
        .matching()
    {
        assert!(started.elapsed() < Duration::from_secs(20), "no subscriber");
        std::thread::sleep(Duration::from_millis(5));
    }
    // The same warm-up as the bridge's side.
    std::thread::sleep(Duration::from_secs(2));
    let mut payload = vec![0u8; core::mem::size_of::<FusedPose>()];
    let period_ns = (1e9 / RATE_HZ) as u64;
    let mut next = clock::now_ns();
    let mut sent = 0u64;
    for _ in 0..(RATE_HZ as u64 * seconds) {
        let _ = clock::sleep_until_ns(next, || false);
        next += period_ns;
        payload[..8].copy_from_slice(&clock::now_ns().to_le_bytes());
        if publisher.put(payload.clone()).wait().is_ok() {
            sent += 1;
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    println!("{sent}");
}
