//! The C ABI client (`libposebus_client`): its C and C++ examples, compiled here against the
//! library the workspace built and its generated header, read a live simulated deployment;
//! the poses they print are the very poses `posebus echo` prints for the same sequence
//! numbers.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use posebus_tests::{
    Namespace, Proc, Watchdog, bin_dir, compile_client_example as compile, workspace,
};
use serde_json::Value;

/// `seq -> position` of the JSON lines that carry one.
fn positions(stdout: &str) -> BTreeMap<u64, [f64; 3]> {
    stdout
        .lines()
        .filter_map(|line| serde_json::from_str::<Value>(line).ok())
        .filter_map(|v| {
            let p = v["position_mm"].as_array()?;
            let p: Vec<f64> = p.iter().filter_map(Value::as_f64).collect();
            Some((v["seq"].as_u64()?, [p[0], p[1], p[2]]))
        })
        .collect()
}

fn summary(stdout: &str) -> Value {
    let line = stdout
        .lines()
        .rfind(|l| l.contains("\"summary\""))
        .unwrap_or_else(|| panic!("no summary in {stdout}"));
    serde_json::from_str::<Value>(line).unwrap()["summary"].clone()
}

/// Every pose `client` printed that `posebus echo` printed too (at least 10) is the same.
fn assert_same_as_echoed(name: &str, client: &str, echo: &str) {
    let echoed = positions(echo);
    let read = positions(client);
    let common: Vec<u64> = read
        .keys()
        .filter(|s| echoed.contains_key(s))
        .copied()
        .collect();
    assert!(
        common.len() >= 10,
        "{name}: {} poses printed, {} of them echoed",
        read.len(),
        common.len()
    );
    for seq in common {
        assert_eq!(read[&seq], echoed[&seq], "{name}: pose {seq}");
    }
}

/// The default deployment played directly by the simulator, its fusion, and `posebus echo`
/// of the pointer's poses, started in `ns` and given two seconds to stream.
fn live_deployment(ns: &Namespace) -> [Proc; 3] {
    let config = ns.file(
        "deployment.toml",
        &posebus_tests::direct_default_deployment(),
    );
    let config = config.to_str().unwrap();
    let sim = ns.spawn("posebus-sim", &["--config", config]);
    let fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let echo = ns.spawn("posebus", &["echo", "posebus/fused/pointer", "--json"]);
    std::thread::sleep(Duration::from_secs(2));
    [sim, fusion, echo]
}

#[test]
fn c_and_cxx_examples_read_the_live_poses_posebus_echo_reads() {
    let _watchdog = Watchdog::start("C client", Duration::from_secs(120));
    let ns = Namespace::new("clientc");
    let dir = ns.path("build");
    std::fs::create_dir_all(&dir).unwrap();
    let (c_loop, cxx_wait) = (dir.join("robot_loop"), dir.join("wait_next"));
    compile("cc", "-std=c11", "robot_loop.c", &c_loop);
    compile("c++", "-std=c++17", "wait_next.cpp", &cxx_wait);
    let [mut sim, mut fusion, mut echo] = live_deployment(&ns);
    let run = |program: &Path, args: &[&str]| {
        let mut command = Command::new(program);
        command
            .args(args)
            .env(posebus_transport::PREFIX_ENV, &ns.prefix);
        Proc::spawn(&program.display().to_string(), command)
    };
    // Both at once: the 1 kHz loop for 3 s and 2000 waits.
    let mut c = run(&c_loop, &["pointer", "3000"]);
    let mut cxx = run(&cxx_wait, &["pointer", "2000"]);
    let c_status = c.wait_timeout(Duration::from_secs(30));
    let cxx_status = cxx.wait_timeout(Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(200));
    echo.terminate();
    fusion.terminate();
    sim.terminate();
    assert!(c_status.is_some_and(|s| s.success()), "{}", c.stderr());
    assert!(cxx_status.is_some_and(|s| s.success()), "{}", cxx.stderr());
    for (name, proc) in [("C", &c), ("C++", &cxx)] {
        assert_same_as_echoed(name, &proc.stdout(), &echo.stdout());
    }
    // The loop acted on valid poses, new ones most periods (the fusion ticks at 1 kHz too),
    // and never failed a call.
    let s = summary(&c.stdout());
    assert_eq!(s["iterations"], 3000, "{s}");
    assert_eq!(s["errors"], 0, "{s}");
    assert_eq!(s["publishers"], 1, "{s}");
    assert!(s["acted"].as_u64().unwrap() > 2000, "{s}");
    let s = summary(&cxx.stdout());
    assert_eq!(s["received"], 2000, "{s}");
    assert!(s["valid"].as_u64().unwrap() > 1800, "{s}");
}

/// The Python package (`python/`, on `libposebus_client` through ctypes), installed in a
/// fresh virtual environment with its numpy dependency, reads the live poses `posebus echo`
/// reads, as numpy arrays, with validity judged now.
#[test]
fn the_python_client_installs_in_a_virtual_environment_and_reads_live_poses() {
    let _watchdog = Watchdog::start("Python client", Duration::from_secs(300));
    let ns = Namespace::new("clientpy");
    let venv = ns.path("venv");
    let created = Command::new("python3")
        .args(["-m", "venv"])
        .arg(&venv)
        .output();
    let created = match created {
        Ok(out) if out.status.success() => true,
        Ok(out) => {
            let why = String::from_utf8_lossy(&out.stderr).into_owned();
            assert!(
                std::env::var_os("CI").is_none(),
                "CI needs python3 -m venv (Debian's python3-venv): {why}"
            );
            eprintln!("SKIPPED: python3 -m venv failed: {why}");
            false
        }
        Err(e) => {
            assert!(std::env::var_os("CI").is_none(), "CI needs python3: {e}");
            eprintln!("SKIPPED: no python3: {e}");
            false
        }
    };
    if !created {
        return;
    }
    let python = venv.join("bin/python");
    // From a copy: pip's build writes build/ and *.egg-info beside the sources it builds.
    let package = ns.path("python");
    std::fs::create_dir_all(package.join("posebus")).unwrap();
    for file in ["pyproject.toml", "posebus/__init__.py"] {
        std::fs::copy(workspace().join("python").join(file), package.join(file)).unwrap();
    }
    let installed = Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .arg(&package)
        .output()
        .expect("pip runs");
    assert!(
        installed.status.success(),
        "pip install python/: {}",
        String::from_utf8_lossy(&installed.stderr)
    );
    let [mut sim, mut fusion, mut echo] = live_deployment(&ns);
    let script = r#"
import json, sys
import numpy as np
import posebus

with posebus.Reader("pointer", accept=("live", "emulated", "simulated")) as reader:
    first = reader.wait_next(timeout=5.0)
    assert first is not None, "no pose within 5 s"
    assert isinstance(first.position_mm, np.ndarray) and first.position_mm.shape == (3,)
    assert first.orientation_wxyz.shape == (4,) and first.covariance.shape == (12, 12)
    assert abs(np.linalg.norm(first.orientation_wxyz) - 1.0) < 1e-6
    assert reader.publishers == 1
    previous, printed, valid = first.seq, 0, 0
    for _ in range(1500):
        pose = reader.wait_next(timeout=1.0)
        assert pose is not None, "no pose within a second"
        assert pose.seq > previous and pose.is_new
        previous = pose.seq
        valid += pose.valid
        if pose.seq % 50 == 0:
            print(json.dumps({"seq": pose.seq, "position_mm": pose.position_mm.tolist()}))
            printed += 1
    assert reader.latest_valid() is not None
# A reader that accepts only live devices refuses the simulator's poses.
live_only = posebus.Reader("pointer")
assert live_only.latest_valid() is None
assert live_only.latest().freshness == "not_accepted"
try:
    posebus.Reader("pointer", accept=("telepathy",))
    raise AssertionError("an unknown provenance is accepted")
except posebus.PosebusError:
    pass
# A remote deployment's tool, as the Zenoh bridge republishes it here (this test publishes
# it on posebus/remote/theatre/fused/pointer itself): not the local pointer.
with posebus.Reader("pointer", accept=("simulated",), deployment="theatre") as remote:
    pose = remote.wait_next(timeout=5.0)
    assert pose is not None, "no remote pose within 5 s"
    assert pose.position_mm.tolist() == [123.25, -4.5, -1500.0], pose.position_mm
    assert pose.valid
print(json.dumps({"summary": {"printed": printed, "valid": valid}}))
"#;
    let mut command = Command::new(&python);
    command
        .args(["-c", script])
        .env(posebus_transport::PREFIX_ENV, &ns.prefix)
        .env("POSEBUS_CLIENT_LIB", bin_dir().join("libposebus_client.so"));
    let mut client = Proc::spawn("python client", command);
    let remote = remote_pointer(&ns.prefix);
    let status = client.wait_timeout(Duration::from_secs(60));
    remote.store(true, std::sync::atomic::Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(200));
    echo.terminate();
    fusion.terminate();
    sim.terminate();
    assert!(
        status.is_some_and(|s| s.success()),
        "{}\n{}",
        client.stdout(),
        client.stderr()
    );
    let s = summary(&client.stdout());
    assert!(s["valid"].as_u64().unwrap() > 1400, "{s}");
    assert_same_as_echoed("Python", &client.stdout(), &echo.stdout());
}

/// Publishes a fresh pose of `pointer` of the remote deployment `theatre` at 100 Hz on the
/// channel the bridge would republish it on, until the returned flag is set.
fn remote_pointer(prefix: &str) -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    use posebus_shm_schema::{FusedPose, clock, provenance, services};
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (prefix, flag) = (prefix.to_string(), stop.clone());
    std::thread::spawn(move || {
        let node = posebus_transport::create_node_with_prefix("test-remote", &prefix).unwrap();
        let mut publisher = posebus_transport::Publisher::<FusedPose>::open(
            &node,
            &services::remote_fused("theatre", "pointer"),
        )
        .unwrap();
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            let mut pose =
                posebus_tests::valid_pose("pointer", provenance::SIMULATED, clock::now_ns());
            pose.tracker_from_tool.position_mm = [123.25, -4.5, -1500.0];
            let _ = publisher.publish(&mut pose);
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    stop
}
