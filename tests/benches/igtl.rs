//! OpenIGTLink server benchmark (prints figures; asserts nothing): does serving 10 clients
//! at 60 Hz (poses and 720x576 ultrasound images) change the fusion loop's wake-up
//! lateness or the robot loop's receive latency? Alternating rounds in one session: the
//! simulated pipeline (simulator, fusion, robot loop, video driver) alone, then with
//! `posebus igtl` and 10 TCP clients reading everything it sends.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench igtl -- [--rounds N] [--seconds S]
//! ```

use std::io::Read as _;
use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use posebus_tests::{BaselinePipeline, Namespace, Proc};

const CLIENTS: usize = 10;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 20);
    let _ = posebus_tests::bin("posebus");
    println!(
        "igtl benchmark: {rounds} rounds x {seconds} s per side, {CLIENTS} clients, release binaries in {}",
        posebus_tests::bin_dir().display()
    );
    println!(
        "RESULT | round | side | fusion lateness p50 us | robot loop receive p50 us | p99 us | bytes to clients MB/s |"
    );
    for round in 1..=rounds {
        for with_server in [false, true] {
            let (lateness, receive_p50, receive_p99, rate) = run(with_server, seconds);
            println!(
                "RESULT | {round} | {} | {:.1} | {:.1} | {:.1} | {:.1} |",
                if with_server { "with igtl" } else { "alone" },
                lateness / 1e3,
                receive_p50 / 1e3,
                receive_p99 / 1e3,
                rate / 1e6
            );
        }
    }
}

/// Fusion lateness p50, robot loop receive latency p50 and p99 (ns), bytes per second the
/// clients received.
fn run(with_server: bool, seconds: u64) -> (f64, f64, f64, f64) {
    let ns = Namespace::new("bench_igtl");
    let pipeline = BaselinePipeline::start(&ns);
    let config = pipeline.config.clone();
    let received = Arc::new(AtomicU64::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let mut server: Option<Proc> = None;
    let mut clients = Vec::new();
    if with_server {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        server = Some(ns.spawn(
            "posebus",
            &["igtl", "--config", &config, "--port", &port.to_string()],
        ));
        for _ in 0..CLIENTS {
            let (received, stop) = (received.clone(), stop.clone());
            clients.push(std::thread::spawn(move || {
                let start = Instant::now();
                let mut stream = loop {
                    if let Ok(s) = TcpStream::connect(("127.0.0.1", port)) {
                        break s;
                    }
                    if start.elapsed() > Duration::from_secs(20) {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(50));
                };
                stream
                    .set_read_timeout(Some(Duration::from_millis(200)))
                    .unwrap();
                let mut buffer = vec![0u8; 1 << 16];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok(n) = stream.read(&mut buffer) {
                        received.fetch_add(n as u64, Ordering::Relaxed);
                    }
                }
            }));
        }
    }
    std::thread::sleep(Duration::from_secs(2));
    let counted_from = received.load(Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs(seconds));
    let bytes = received.load(Ordering::Relaxed) - counted_from;
    stop.store(true, Ordering::Relaxed);
    for c in clients {
        let _ = c.join();
    }
    let baseline = pipeline.stop();
    if let Some(mut s) = server {
        let _ = s.terminate();
    }
    (
        baseline.fusion_lateness_p50_ns,
        baseline.receive_p50_ns,
        baseline.receive_p99_ns,
        bytes as f64 / seconds as f64,
    )
}
