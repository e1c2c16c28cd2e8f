//! systemd: the units `posebus systemd` writes pass `systemd-analyze verify`, and a posebus
//! process speaks the notify protocol: `READY=1` when it streams, `WATCHDOG=1` from its main
//! loop at half the unit's watchdog interval (and none while the loop is stopped),
//! `STOPPING=1` at the end.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use posebus_tests::{Namespace, Proc, Watchdog, bin, bin_dir};

fn systemd_analyze_available() -> bool {
    let available = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        available || std::env::var_os("CI").is_none(),
        "CI needs systemd-analyze (the Debian `systemd` package; ./dev test installs it)"
    );
    if !available {
        eprintln!("SKIPPED: systemd-analyze is not installed");
    }
    available
}

fn write_units(out: &Path, config: Option<&Path>) -> Vec<String> {
    let mut command = Command::new(bin("posebus"));
    command.args(["systemd", "--out", out.to_str().unwrap(), "--bin-dir"]);
    command.arg(bin_dir());
    if let Some(config) = config {
        command.arg("--config").arg(config);
    }
    let output = command.output().unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn the_units_of_the_default_and_of_a_file_deployment_pass_systemd_analyze_verify() {
    let _watchdog = Watchdog::start("systemd verify", Duration::from_secs(120));
    if !systemd_analyze_available() {
        return;
    }
    let ns = Namespace::new("sdverify");
    let config = ns.file("deployment.toml", posebus_config::DEFAULT_DEPLOYMENT);
    for (case, config) in [("embedded", None), ("file", Some(config.as_path()))] {
        let out = ns.path(&format!("{case}-units"));
        let _ = std::fs::remove_dir_all(&out);
        let written = write_units(&out, config);
        assert!(
            written
                .iter()
                .any(|f| f.ends_with("posebus-fusion.service")),
            "{written:?}"
        );
        assert!(written.iter().any(|f| f.ends_with("posebus.target")));
        let verify = Command::new("systemd-analyze")
            .arg("verify")
            .args(&written)
            .output()
            .unwrap();
        let complaints = String::from_utf8_lossy(&verify.stderr);
        assert!(
            verify.status.success() && complaints.trim().is_empty(),
            "{case}: systemd-analyze verify: {}\n{complaints}",
            verify.status
        );
        if let Some(config) = config {
            let fusion = std::fs::read_to_string(out.join("posebus-fusion.service")).unwrap();
            let absolute = config.canonicalize().unwrap();
            assert!(
                fusion.contains(&format!("--config {}", absolute.display())),
                "{fusion}"
            );
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// The notify socket of a fake service manager, and what arrived on it with arrival times.
struct NotifySocket {
    socket: UnixDatagram,
    path: std::path::PathBuf,
    received: Vec<(Instant, String)>,
}

impl NotifySocket {
    fn bind(ns: &Namespace) -> Self {
        let path = std::env::temp_dir().join(format!("{}notify.sock", ns.prefix));
        let _ = std::fs::remove_file(&path);
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        Self {
            socket,
            path,
            received: Vec::new(),
        }
    }

    /// Receives for `duration`; returns how many datagrams arrived.
    fn receive_for(&mut self, duration: Duration) -> usize {
        let end = Instant::now() + duration;
        let before = self.received.len();
        let mut buffer = [0u8; 4096];
        while Instant::now() < end {
            if let Ok(n) = self.socket.recv(&mut buffer) {
                let text = String::from_utf8_lossy(&buffer[..n]).into_owned();
                self.received.push((Instant::now(), text));
            }
        }
        self.received.len() - before
    }

    fn pings_since(&self, from: usize) -> Vec<Instant> {
        self.received[from..]
            .iter()
            .filter(|(_, m)| m.lines().any(|l| l == "WATCHDOG=1"))
            .map(|(t, _)| *t)
            .collect()
    }

    fn has(&self, line: &str) -> bool {
        self.received
            .iter()
            .any(|(_, m)| m.lines().any(|l| l == line))
    }
}

impl Drop for NotifySocket {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[test]
fn the_fusion_says_ready_pings_the_watchdog_from_its_loop_and_stops_pinging_when_stopped() {
    let _watchdog = Watchdog::start("systemd notify", Duration::from_secs(120));
    let ns = Namespace::new("sdnotify");
    let mut manager = NotifySocket::bind(&ns);
    let watchdog_usec = 400_000;
    // systemd sets WATCHDOG_PID to the service's pid: the shell's, which exec keeps.
    let mut command = Command::new("sh");
    command
        .args(["-c", "export WATCHDOG_PID=$$; exec \"$0\" \"$@\""])
        .arg(bin("posebus-fusion"))
        .env(posebus_transport::PREFIX_ENV, &ns.prefix)
        .env("RUST_LOG", "warn")
        .env("NOTIFY_SOCKET", &manager.path)
        .env("WATCHDOG_USEC", watchdog_usec.to_string());
    let mut fusion = Proc::spawn("posebus-fusion", command);

    let started = Instant::now();
    while !manager.has("READY=1") && started.elapsed() < Duration::from_secs(30) {
        manager.receive_for(Duration::from_millis(100));
    }
    assert!(
        manager.has("READY=1"),
        "no READY=1 in {:?}; fusion: {}",
        manager.received,
        fusion.stderr()
    );
    assert!(
        manager
            .received
            .iter()
            .any(|(_, m)| m.contains("STATUS=streaming")),
        "{:?}",
        manager.received
    );

    // Running: pings at half the watchdog interval (judged by the median, which a stalled
    // vCPU moves little).
    let from = manager.received.len();
    manager.receive_for(Duration::from_secs(3));
    let pings = manager.pings_since(from);
    assert!(pings.len() >= 4, "{} pings in 3 s", pings.len());
    let mut gaps: Vec<f64> = pings
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    gaps.sort_by(f64::total_cmp);
    let median_ms = gaps[gaps.len() / 2];
    let half_ms = watchdog_usec as f64 / 2e3;
    assert!(
        (0.75 * half_ms..1.5 * half_ms).contains(&median_ms),
        "median ping interval {median_ms:.0} ms, expected about {half_ms:.0} ms: {gaps:?}"
    );

    // Stopped: the loop cannot ping, so systemd would see the watchdog expire.
    fusion.signal(libc::SIGSTOP);
    manager.receive_for(Duration::from_millis(300)); // what was sent before the stop
    let from = manager.received.len();
    manager.receive_for(Duration::from_millis(1500));
    let while_stopped = manager.pings_since(from).len();
    fusion.signal(libc::SIGCONT);
    assert_eq!(while_stopped, 0, "pings while the process was stopped");
    let from = manager.received.len();
    manager.receive_for(Duration::from_secs(1));
    assert!(
        !manager.pings_since(from).is_empty(),
        "no ping after SIGCONT"
    );

    fusion.terminate();
    manager.receive_for(Duration::from_millis(200));
    assert!(manager.has("STOPPING=1"), "{:?}", manager.received);
}
