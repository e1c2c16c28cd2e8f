//! Video driver benchmark (prints figures; asserts nothing): grab-to-consumer latency of
//! `posebus-us` next to a bare iceoryx2 transfer of the same frame size, in one session,
//! alternating rounds so the VM's stalls hit both sides alike.
//!
//! - **posebus**: the release `posebus-us` with its synthetic source (the frame is drawn
//!   straight into the loaned shared-memory slice: one write of the frame); this process
//!   waits on the channel's event and measures receive time minus the frame's arrival stamp
//!   (taken right after the grab).
//! - **bare**: a bare iceoryx2 publisher process (this binary, `--bare-publisher`) that at
//!   the same rate loans a slice of the same size, copies a prepared frame into it (one
//!   write), sends and notifies; this process waits and receives with raw iceoryx2 calls,
//!   measuring receive time minus the time taken right before the copy. It runs under
//!   `SCHED_FIFO` 50, as `posebus-us` does by default.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench us -- [--rounds N] [--seconds S]
//! ```

use std::time::{Duration, Instant};

use posebus_shm_schema::UsFrameHeader;
use posebus_shm_schema::clock;
use posebus_tests::{Namespace, Proc};
use posebus_transport::FrameSubscriber;
use posebus_transport::iceoryx2;
use posebus_transport::iceoryx2::prelude::*;

const BARE_SERVICE: &str = "bench/bare/frames";

/// (name, width, height, bytes per pixel, fps)
const CASES: [(&str, u32, u32, u32, f64); 2] = [
    ("720x576 gray 25 fps", 720, 576, 1, 25.0),
    ("1920x1080 BGR 60 fps", 1920, 1080, 3, 60.0),
];

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--bare-publisher") {
        let arg = |k: usize| args[i + k].clone();
        bare_publisher(
            &arg(1),
            arg(2).parse().expect("bytes"),
            arg(3).parse().expect("fps"),
            arg(4).parse().expect("seconds"),
        );
        return;
    }
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 10);
    let _ = posebus_tests::bin("posebus-us");
    println!(
        "video benchmark: {rounds} rounds x {seconds} s per side, release binaries in {}",
        posebus_tests::bin_dir().display()
    );
    println!(
        "RESULT | frames | posebus grab->consumer p50 us | bare p50 us | ratio | posebus p99 | bare p99 | frames received posebus/bare |"
    );
    for (name, width, height, bpp, fps) in CASES {
        let (mut ours, mut bare) = (Vec::new(), Vec::new());
        let (mut ours_p99, mut bare_p99) = (Vec::new(), Vec::new());
        let (mut ours_n, mut bare_n) = (0, 0);
        for _ in 0..rounds {
            let o = posebus_round(width, height, bpp, fps, seconds);
            let b = bare_round((width * height * bpp) as usize, fps, seconds);
            ours.push(o.0);
            ours_p99.push(o.1);
            ours_n += o.2;
            bare.push(b.0);
            bare_p99.push(b.1);
            bare_n += b.2;
        }
        let (o, b) = (median(&mut ours), median(&mut bare));
        println!(
            "RESULT | {name} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {ours_n}/{bare_n} |",
            o / 1e3,
            b / 1e3,
            o / b,
            median(&mut ours_p99) / 1e3,
            median(&mut bare_p99) / 1e3,
        );
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Latency p50, p99 (ns) and frames received.
fn summarize(mut latencies: Vec<u64>) -> (f64, f64, usize) {
    latencies.sort_unstable();
    let at = |q: f64| latencies[((latencies.len() - 1) as f64 * q) as usize] as f64;
    if latencies.is_empty() {
        return (f64::NAN, f64::NAN, 0);
    }
    (at(0.5), at(0.99), latencies.len())
}

fn posebus_round(width: u32, height: u32, bpp: u32, fps: f64, seconds: u64) -> (f64, f64, usize) {
    let ns = Namespace::new("bench_us");
    let format = if bpp == 3 { "bgr" } else { "gray" };
    let config = ns.file(
        "us.toml",
        &format!(
            "[[devices]]\nname = \"us\"\nkind = \"ultrasound\"\ndriver = \"us\"\nrate_hz = {fps}\n[devices.us]\nsource = \"synthetic\"\nwidth = {width}\nheight = {height}\nformat = \"{format}\"\n"
        ),
    );
    let node = ns.node("bench-consumer");
    let mut subscriber = FrameSubscriber::<UsFrameHeader>::open(
        &node,
        &posebus_shm_schema::services::device_frames("us"),
        8,
    )
    .expect("subscriber");
    let mut driver = ns.spawn(
        "posebus-us",
        &[
            "--config",
            config.to_str().unwrap(),
            "--duration",
            &(seconds + 2).to_string(),
        ],
    );
    let mut latencies = Vec::new();
    let warm_up = Instant::now() + Duration::from_secs(2);
    while driver.running() {
        let _ = subscriber.wait(Duration::from_millis(100));
        while let Some(frame) = subscriber.receive().expect("receive") {
            let now = clock::now_ns();
            if Instant::now() > warm_up {
                latencies.push(now.saturating_sub(frame.user_header().stamp.t_arrival_ns));
            }
        }
    }
    summarize(latencies)
}

fn bare_round(bytes: usize, fps: f64, seconds: u64) -> (f64, f64, usize) {
    let ns = Namespace::new("bench_us_bare");
    let (node, service) = bare_service(&ns.prefix);
    let name = ServiceName::new(BARE_SERVICE).expect("name");
    let subscriber = service
        .subscriber_builder()
        .buffer_size(8)
        .create()
        .expect("subscriber");
    let listener = node
        .service_builder(&name)
        .event()
        .open_or_create()
        .expect("event")
        .listener_builder()
        .create()
        .expect("listener");
    let mut command = std::process::Command::new(std::env::current_exe().expect("exe"));
    command.args([
        "--bare-publisher",
        &ns.prefix,
        &bytes.to_string(),
        &fps.to_string(),
        &(seconds + 2).to_string(),
    ]);
    let mut publisher = Proc::spawn("bare-publisher", command);
    let mut latencies = Vec::new();
    let warm_up = Instant::now() + Duration::from_secs(2);
    while publisher.running() {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        while let Some(sample) = subscriber.receive().expect("receive") {
            let now = clock::now_ns();
            let sent = u64::from_le_bytes(sample.payload()[..8].try_into().unwrap());
            if Instant::now() > warm_up {
                latencies.push(now.saturating_sub(sent));
            }
        }
    }
    summarize(latencies)
}

fn bare_publisher(prefix: &str, bytes: usize, fps: f64, seconds: u64) {
    // The scheduling posebus-us asks for by default.
    let _rt = posebus_rt::realtime::apply(&posebus_rt::RealtimeRequest {
        fifo_priority: Some(50),
        ..Default::default()
    });
    let (node, service) = bare_service(prefix);
    let name = ServiceName::new(BARE_SERVICE).expect("name");
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(bytes)
        .create()
        .expect("publisher");
    let notifier = node
        .service_builder(&name)
        .event()
        .open_or_create()
        .expect("event")
        .notifier_builder()
        .create()
        .expect("notifier");
    let frame: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
    let period = (1e9 / fps) as u64;
    let start = clock::now_ns() + period;
    let end = start + seconds * 1_000_000_000;
    let mut k = 0;
    loop {
        let due = start + k * period;
        if due > end {
            break;
        }
        let _ = clock::sleep_until_ns(due, || false);
        let t = clock::now_ns();
        let sample = publisher.loan_slice_uninit(bytes).expect("loan");
        let mut sample = sample.write_from_slice(&frame);
        sample.payload_mut()[..8].copy_from_slice(&t.to_le_bytes());
        sample.send().expect("send");
        let _ = notifier.notify();
        k += 1;
    }
}

/// The bare side's node and frame service in namespace `prefix` (the settings posebus's
/// ultrasound channel has where they matter: one publisher, queues of 8, safe overflow).
fn bare_service(
    prefix: &str,
) -> (
    iceoryx2::node::Node<ipc::Service>,
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>,
) {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix");
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .expect("node");
    let service = node
        .service_builder(&ServiceName::new(BARE_SERVICE).expect("name"))
        .publish_subscribe::<[u8]>()
        .max_publishers(1)
        .subscriber_max_buffer_size(8)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .expect("service");
    (node, service)
}
