//! Recorder benchmark (prints figures; asserts nothing): what `posebus record` writes from
//! the default deployment with ultrasound (720x576 gray at 25 fps, optical 60 Hz, EM 40 Hz,
//! truth and fused poses at 1 kHz, statistics, health), and its sustained capacity, measured
//! by recording a replay of that session at `--speed max`.
//!
//! - **live**: the simulator, the ultrasound driver and the fusion run; the recorder records
//!   everything for `--seconds` S. Reported: payload MB/s (raw and Foxglove views, before
//!   compression), file MB/s, samples/s, MCAP messages/s, samples lost.
//! - **capacity**: the live recording replayed at full speed (`posebus replay --speed max
//!   --wait-subscribers`) into a second recorder in a fresh namespace: the rate the recorder
//!   sustains when samples come as fast as a replay can publish them, and what it lost.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench record -- [--rounds N] [--seconds S]
//! ```

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use posebus_shm_schema::FusedPose;
use posebus_tests::{Namespace, direct_default_deployment, wait_until};
use posebus_transport::Subscriber;
use serde_json::Value;

fn run(command: &mut Command) -> Output {
    let out = command.output().expect("the binary runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn summary(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).expect("a JSON summary")
}

fn report(what: &str, s: &Value) {
    let seconds = s["seconds"].as_f64().unwrap();
    let mb = |bytes: &Value| bytes.as_f64().unwrap() / 1e6 / seconds;
    println!(
        "RESULT | {what} | {seconds:.1} s | {:.2} MB/s payload | {:.2} MB/s file | {:.0} samples/s | {:.0} messages/s | lost {} |",
        mb(&s["payload_bytes"]),
        mb(&s["file_bytes"]),
        s["samples"].as_f64().unwrap() / seconds,
        s["messages_written"].as_f64().unwrap() / seconds,
        s["lost"]
    );
    for c in s["channels"].as_array().unwrap() {
        if c["lost"].as_u64().unwrap() > 0 {
            println!(
                "       {} lost {} of {}",
                c["service"], c["lost"], c["received"]
            );
        }
    }
}

fn round(seconds: u64, index: u64) {
    let ns = Namespace::new(&format!("benchrec{index}"));
    let config = ns.file("deployment.toml", &direct_default_deployment());
    let config = config.to_str().unwrap();
    let recording = ns.file("live.mcap", "");
    let copy = ns.file("capacity.mcap", "");
    {
        let node = ns.node("bench");
        let mut probe = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 1).unwrap();
        let mut sim = ns.spawn("posebus-sim", &["--config", config]);
        let mut us = ns.spawn("posebus-us", &["--config", config]);
        let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
        assert!(wait_until(Duration::from_secs(30), || {
            std::iter::from_fn(|| probe.receive().unwrap().map(|p| p.valid)).any(|v| v == 1)
        }));
        let live = run(ns.command("posebus").args([
            "record",
            "-o",
            recording.to_str().unwrap(),
            "--duration",
            &seconds.to_string(),
        ]));
        report("live default deployment + US 720x576@25", &summary(&live));
        fusion.terminate();
        us.terminate();
        sim.terminate();
    }

    let replay_ns = Namespace::new(&format!("benchcap{index}"));
    let mut recorder = replay_ns.spawn("posebus", &["record", "-o", copy.to_str().unwrap()]);
    let replay = run(replay_ns.command("posebus").args([
        "replay",
        recording.to_str().unwrap(),
        "--speed",
        "max",
        "--wait-subscribers",
        "10",
    ]));
    let replayed: Value = summary(&replay);
    std::thread::sleep(Duration::from_millis(500));
    recorder.signal(libc::SIGINT);
    assert!(recorder.wait_timeout(Duration::from_secs(60)).is_some());
    let captured: Value = serde_json::from_str(recorder.stdout().trim()).expect("summary");
    let published: u64 = replayed["published"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    let replay_s = replayed["seconds"].as_f64().unwrap();
    println!(
        "RESULT | replay --speed max | {published} samples in {replay_s:.2} s ({:.0} samples/s published) |",
        published as f64 / replay_s
    );
    report(
        "capacity: recorder of the max-speed replay (over its whole run)",
        &captured,
    );
    println!(
        "RESULT | capacity over the replay's {replay_s:.2} s | {:.2} MB/s payload | {:.0} samples/s | {:.0} messages/s | lost {} |",
        captured["payload_bytes"].as_f64().unwrap() / 1e6 / replay_s,
        captured["samples"].as_f64().unwrap() / replay_s,
        captured["messages_written"].as_f64().unwrap() / replay_s,
        captured["lost"]
    );
    let size = |p: &Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
    println!(
        "       files: live {:.1} MB, capacity {:.1} MB",
        size(&recording) as f64 / 1e6,
        size(&copy) as f64 / 1e6
    );
    let _ = std::fs::remove_file(&recording);
    let _ = std::fs::remove_file(&copy);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 2);
    let seconds = value("--seconds", 10);
    println!(
        "recorder benchmark: {rounds} rounds of {seconds} s, binaries in {}",
        posebus_tests::bin_dir().display()
    );
    for index in 0..rounds {
        round(seconds, index);
    }
}
