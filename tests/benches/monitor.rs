//! Latency monitor benchmark (prints figures; asserts nothing): the CPU the monitor costs
//! while it watches the whole default deployment (`posebus up`: emulated Polaris and Aurora
//! through the NDI drivers, synthetic ultrasound, fusion at 1 kHz, robot loop), as a share
//! of one core. The CPU time is read from `/proc/<pid>/stat` (user + system) over a steady
//! window that starts after the monitor has subscribed and ends before it writes its
//! report; the report's own figure (whole run, start-up included) is printed beside it.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench monitor -- [--rounds N] [--seconds S]
//! ```

use std::time::{Duration, Instant};

use posebus_shm_schema::FusedPose;
use posebus_tests::{Namespace, wait_until};
use posebus_transport::Subscriber;

/// The monitor's subscriptions settle within this long after it starts.
const SETTLE: Duration = Duration::from_secs(4);

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 30);
    let _ = posebus_tests::bin("posebus");
    println!(
        "monitor benchmark: {rounds} rounds, {seconds} s steady window each, release binaries in {}",
        posebus_tests::bin_dir().display()
    );
    println!(
        "RESULT | round | monitor CPU % of a core (steady window) | monitor CPU % (whole run, report) | samples received | fusion lateness p50 us |"
    );
    let mut shares = Vec::new();
    for round in 1..=rounds {
        let (steady, whole, samples, lateness_us) = run(seconds);
        shares.push(steady);
        println!("RESULT | {round} | {steady:.2} | {whole:.2} | {samples} | {lateness_us:.1} |");
    }
    shares.sort_by(f64::total_cmp);
    println!("RESULT | median | {:.2} | | | |", shares[shares.len() / 2]);
}

/// User + system CPU time of process `pid`, s.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("the monitor runs");
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')').expect("a stat line") + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    // SAFETY: sysconf has no preconditions.
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// (steady CPU %, whole-run CPU % from the report, samples received, fusion lateness p50 us)
fn run(seconds: u64) -> (f64, f64, u64, f64) {
    let ns = Namespace::new("bench_monitor");
    let dir = ns.path("report");
    let _ = std::fs::remove_dir_all(&dir);
    let mut up = ns.spawn("posebus", &["up"]);
    {
        let node = ns.node("bench");
        let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
        assert!(
            wait_until(Duration::from_secs(30), || {
                std::iter::from_fn(|| fused.receive().unwrap().map(|p| p.valid)).any(|v| v == 1)
            }),
            "the pipeline delivers no valid pose:\n{}",
            up.stderr()
        );
    }
    let duration = (SETTLE.as_secs() + seconds + 2).to_string();
    let mut monitor = ns.spawn(
        "posebus",
        &[
            "monitor",
            "--report",
            dir.to_str().unwrap(),
            "--duration",
            &duration,
        ],
    );
    std::thread::sleep(SETTLE);
    let (t0, c0) = (Instant::now(), cpu_s(monitor.pid()));
    std::thread::sleep(Duration::from_secs(seconds));
    let (t1, c1) = (Instant::now(), cpu_s(monitor.pid()));
    let status = monitor
        .wait_timeout(Duration::from_secs(60))
        .expect("the monitor stops at the end of its duration");
    assert!(status.success(), "{}", monitor.stderr());
    let _ = up.terminate();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).expect("a report"))
            .expect("JSON");
    let samples = report["channels"]
        .as_object()
        .unwrap()
        .values()
        .map(|c| c["samples"].as_u64().unwrap_or(0))
        .sum();
    let _ = std::fs::remove_dir_all(&dir);
    (
        100.0 * (c1 - c0) / (t1 - t0).as_secs_f64(),
        report["monitor_cpu"]["percent_of_core"]
            .as_f64()
            .unwrap_or(f64::NAN),
        samples,
        report["fusion"]["lateness"]["p50_ms"]
            .as_f64()
            .unwrap_or(f64::NAN)
            * 1e3,
    )
}
