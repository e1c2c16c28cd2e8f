//! The Zenoh bridge between two "hosts": two network namespaces joined by a veth pair, a
//! deployment in each (`posebus up`), the theatre exporting its fused poses and the robot
//! cell importing them. The theatre's bridge exports with a clock shifted by a known offset
//! and drift (the bridge's test hook), so the robot cell's estimate of it can be checked
//! against the truth: both namespaces share this machine's `CLOCK_MONOTONIC`, so every
//! translated stamp must come back to the original within the bound the estimate states.
//!
//! Needs root (network namespaces). The namespaces and the veth pair are deleted at the
//! end, also on failure; the traffic is the bridges' own (poses at 1 kHz, 20 clock
//! exchanges a second) for about 40 s.

use std::collections::HashMap;
use std::process::Command;
use std::time::{Duration, Instant};

use posebus_client::PoseReader;
use posebus_shm_schema::{FusedPose, PeerClock, clock, peer_clock_flags, provenance, services};
use posebus_tests::{Namespace, Proc, Watchdog, bin, wait_until};
use posebus_transport::Subscriber;

/// The injected clock: the theatre's bridge stamps as if its host's clock were 250 ms
/// ahead and gaining 2 ms a minute (the thesis' client PCs drifted 1-2 ms per minute).
const OFFSET_MS: f64 = 250.0;
const DRIFT_MS_PER_MIN: f64 = 2.0;

const THEATRE_ADDRESS: &str = "10.213.0.1";
const ROBOT_ADDRESS: &str = "10.213.0.2";

/// Two network namespaces joined by a veth pair, deleted when dropped.
struct TwoHosts {
    theatre: String,
    robot: String,
}

fn ip(args: &[&str]) {
    let output = Command::new("ip")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run ip {args:?}: {e}"));
    assert!(
        output.status.success(),
        "ip {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

impl TwoHosts {
    fn new() -> Self {
        assert_eq!(
            unsafe { libc::geteuid() },
            0,
            "the two-host bridge test creates network namespaces: run it as root"
        );
        let id = std::process::id();
        let hosts = Self {
            theatre: format!("pb{id}t"),
            robot: format!("pb{id}r"),
        };
        let (veth_t, veth_r) = (format!("pbv{id}t"), format!("pbv{id}r"));
        ip(&["netns", "add", &hosts.theatre]);
        ip(&["netns", "add", &hosts.robot]);
        ip(&[
            "link", "add", &veth_t, "type", "veth", "peer", "name", &veth_r,
        ]);
        for (ns, veth, address) in [
            (&hosts.theatre, &veth_t, THEATRE_ADDRESS),
            (&hosts.robot, &veth_r, ROBOT_ADDRESS),
        ] {
            ip(&["link", "set", veth, "netns", ns]);
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("{address}/30"),
                "dev",
                veth,
            ]);
            ip(&["-n", ns, "link", "set", veth, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        hosts
    }

    /// `posebus up` of `config` in network namespace `netns` and iceoryx2 namespace `ns`.
    fn up(&self, netns: &str, ns: &Namespace, config: &str, env: &[(&str, String)]) -> Proc {
        let mut command = Command::new("ip");
        command
            .args(["netns", "exec", netns])
            .arg(bin("posebus"))
            .args(["up", "--config", config, "--duration", "120"])
            .env(posebus_transport::PREFIX_ENV, &ns.prefix)
            .env("RUST_LOG", "info");
        for (key, value) in env {
            command.env(key, value);
        }
        Proc::spawn(&format!("posebus up in {netns}"), command)
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes its end of the veth pair, and with it the pair.
        for ns in [&self.theatre, &self.robot] {
            let _ = Command::new("ip").args(["netns", "delete", ns]).output();
        }
    }
}

/// The newest clock estimate on `subscriber`, if any arrived.
fn newest(
    subscriber: &mut Subscriber<PeerClock>,
    last: &mut Option<PeerClock>,
) -> Option<PeerClock> {
    while let Ok(Some(c)) = subscriber.receive_copy() {
        *last = Some(c);
    }
    *last
}

/// The injected remote-minus-local offset at local time `t_ns`, ns.
fn injected_offset_ns(anchor_ns: u64, t_ns: u64) -> f64 {
    OFFSET_MS * 1e6 + DRIFT_MS_PER_MIN / 60_000.0 * (t_ns as f64 - anchor_ns as f64)
}

/// What identifies one fused pose on both sides: its estimate, bit for bit.
fn key(p: &FusedPose) -> ([u64; 7], u64) {
    let mut bits = [0; 7];
    for (b, v) in bits.iter_mut().zip(
        p.tracker_from_tool
            .position_mm
            .iter()
            .chain(&p.tracker_from_tool.orientation_wxyz),
    ) {
        *b = v.to_bits();
    }
    (bits, p.device_frame)
}

#[test]
fn a_remote_deployments_poses_arrive_with_their_clock_translated_and_turn_invalid_when_its_bridge_dies()
 {
    let _watchdog = Watchdog::start("the two-host bridge test", Duration::from_secs(240));
    let hosts = TwoHosts::new();
    let theatre = Namespace::new("bridge_theatre");
    let robot = Namespace::new("bridge_robot");

    let mut theatre_file: toml::Table = posebus_tests::direct_default_deployment().parse().unwrap();
    theatre_file.insert("bridge".into(), toml::toml! { name = "theatre" }.into());
    theatre_file["bridge"].as_table_mut().unwrap().insert(
        "listen".into(),
        vec![format!("tcp/{THEATRE_ADDRESS}:7447")].into(),
    );
    // The killed bridge is restarted after 3 s: long enough for the peer to be seen lost.
    theatre_file.insert(
        "supervision".into(),
        toml::toml! { restart_backoff_ms = 3000 }.into(),
    );
    let theatre_config = theatre.file("theatre.toml", &theatre_file.to_string());
    let robot_config = robot.file(
        "robot.toml",
        &posebus_tests::one_tool_deployment(
            "arm",
            &format!(
                "[engine]\nrate_hz = 100\n[bridge]\nname = \"robot\"\nlisten = []\n\
                 connect = [\"tcp/{THEATRE_ADDRESS}:7447\"]\nimport = [\"theatre\"]"
            ),
        ),
    );
    // The shifted clock is anchored here, so a restarted bridge keeps the same clock.
    let anchor_ns = clock::now_ns();
    let hook =
        format!("offset_ms={OFFSET_MS},drift_ms_per_min={DRIFT_MS_PER_MIN},anchor_ns={anchor_ns}");
    let mut theatre_up = hosts.up(
        &hosts.theatre,
        &theatre,
        theatre_config.to_str().unwrap(),
        &[("POSEBUS_BRIDGE_TEST_CLOCK", hook)],
    );
    let mut robot_up = hosts.up(&hosts.robot, &robot, robot_config.to_str().unwrap(), &[]);

    let theatre_node = theatre.node("test-theatre");
    let robot_node = robot.node("test-robot");
    let mut clock_channel =
        Subscriber::<PeerClock>::open(&robot_node, &services::remote_clock("theatre"), 16).unwrap();
    let mut last_clock = None;
    // The drift is estimated once the exchanges span 5 s.
    let drift_estimated = wait_until(Duration::from_secs(60), || {
        newest(&mut clock_channel, &mut last_clock)
            .is_some_and(|c| c.flags & peer_clock_flags::DRIFT_ESTIMATED != 0 && c.exchanges >= 200)
    });
    assert!(
        drift_estimated,
        "no drift estimate: {last_clock:?}\ntheatre: {}\nrobot: {}",
        theatre_up.stderr(),
        robot_up.stderr()
    );

    // Poses as the theatre's fusion published them and as the robot cell received them.
    let mut exported =
        Subscriber::<FusedPose>::open(&theatre_node, &services::fused("pointer"), 512).unwrap();
    let mut imported = Subscriber::<FusedPose>::open(
        &robot_node,
        &services::remote_fused("theatre", "pointer"),
        512,
    )
    .unwrap();
    let mut by_key: HashMap<([u64; 7], u64), FusedPose> = HashMap::new();
    let mut received = Vec::new();
    let mut max_bound_ns = 0u64;
    let mut clocks = Vec::new();
    let window = Instant::now();
    while window.elapsed() < Duration::from_secs(4) {
        std::thread::sleep(Duration::from_millis(20));
        while let Ok(Some(p)) = exported.receive_copy() {
            by_key.insert(key(&p), p);
        }
        while let Ok(Some(p)) = imported.receive_copy() {
            received.push(p);
        }
        while let Ok(Some(c)) = clock_channel.receive_copy() {
            max_bound_ns = max_bound_ns.max(c.offset_bound_ns);
            clocks.push(c);
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    while let Ok(Some(p)) = exported.receive_copy() {
        by_key.insert(key(&p), p);
    }
    // The estimate a pose was translated with is published right after it takes effect.
    while let Ok(Some(c)) = clock_channel.receive_copy() {
        max_bound_ns = max_bound_ns.max(c.offset_bound_ns);
        clocks.push(c);
    }
    assert!(
        received.len() > 500,
        "{} poses imported in 4 s",
        received.len()
    );

    // The clock: offset within the estimate's own bound of the injected one, every time.
    for c in &clocks {
        let truth = injected_offset_ns(anchor_ns, c.t_estimate_ns);
        let error = c.offset_ns as f64 - truth;
        assert!(
            error.abs() <= c.offset_bound_ns as f64 + 1.0,
            "offset {} ns, injected {truth:.0} ns: error {error:.0} ns beyond the bound {} ns",
            c.offset_ns,
            c.offset_bound_ns
        );
        if c.flags & peer_clock_flags::DRIFT_ESTIMATED != 0 {
            let error = c.drift_ms_per_min - DRIFT_MS_PER_MIN;
            assert!(
                error.abs() <= c.drift_bound_ms_per_min,
                "drift {} ms/min, injected {DRIFT_MS_PER_MIN}: beyond the bound {}",
                c.drift_ms_per_min,
                c.drift_bound_ms_per_min
            );
            // The hard bound is loose over a short window (about 2 ms/min over 10 s of
            // 0.25 ms round trips): the residuals' sigma says how well the slope is known
            // when the delays' asymmetry varies at random. Eight of them (the residuals of
            // neighbouring exchanges are not independent), never tighter than 0.2 ms/min.
            let statistical = (8.0 * c.drift_sigma_ms_per_min).max(0.2);
            assert!(
                error.abs() <= statistical,
                "drift {} ms/min, injected {DRIFT_MS_PER_MIN}: beyond 8 sigma ({})",
                c.drift_ms_per_min,
                c.drift_sigma_ms_per_min
            );
        }
    }
    let c = clocks.last().expect("clock estimates during the window");
    eprintln!(
        "bridge clock: offset {:.4} ms (injected {:.4}, bound {:.4}, sigma {:.4}), drift {:.4} ms/min \
         (injected {DRIFT_MS_PER_MIN}, bound {:.3}, sigma {:.4}), min round trip {:.3} ms, {} exchanges",
        c.offset_ns as f64 * 1e-6,
        injected_offset_ns(anchor_ns, c.t_estimate_ns) * 1e-6,
        c.offset_bound_ns as f64 * 1e-6,
        c.offset_sigma_ns * 1e-6,
        c.drift_ms_per_min,
        c.drift_bound_ms_per_min,
        c.drift_sigma_ms_per_min,
        c.min_round_trip_ns as f64 * 1e-6,
        c.exchanges
    );

    // The poses: the exported ones, with every stamp back in the original clock within the
    // bound, and K shortened by at most the bound.
    let tolerance_ns = max_bound_ns + 20_000;
    let mut matched = 0;
    let mut worst_ns = 0u64;
    for p in &received {
        let Some(original) = by_key.get(&key(p)) else {
            continue;
        };
        matched += 1;
        for (name, a, b) in [
            ("t_meas_ns", original.t_meas_ns, p.t_meas_ns),
            ("t_tick_ns", original.t_tick_ns, p.t_tick_ns),
            ("t_pose_ns", original.t_pose_ns, p.t_pose_ns),
            ("t_arrival_ns", original.t_arrival_ns, p.t_arrival_ns),
            (
                "reference.t_meas_ns",
                original.reference.t_meas_ns,
                p.reference.t_meas_ns,
            ),
        ] {
            worst_ns = worst_ns.max(a.abs_diff(b));
            assert!(
                a.abs_diff(b) <= tolerance_ns,
                "{name}: {b} translated, {a} original ({} us apart, bound {} us)",
                a.abs_diff(b) / 1000,
                max_bound_ns / 1000
            );
        }
        let shortened = original.valid_for_ns - p.valid_for_ns;
        assert!(
            shortened <= max_bound_ns + 1,
            "K shortened by {shortened} ns"
        );
        let mut same = *p;
        same.seq = original.seq;
        same.t_publish_ns = original.t_publish_ns;
        same.t_meas_ns = original.t_meas_ns;
        same.t_tick_ns = original.t_tick_ns;
        same.t_pose_ns = original.t_pose_ns;
        same.t_arrival_ns = original.t_arrival_ns;
        same.reference.t_meas_ns = original.reference.t_meas_ns;
        same.valid_for_ns = original.valid_for_ns;
        assert_eq!(
            same, *original,
            "an imported pose differs from the exported one"
        );
    }
    assert!(
        matched * 100 >= received.len() * 95,
        "only {matched} of {} imported poses found among the exported ones",
        received.len()
    );
    eprintln!(
        "bridge poses: {matched} of {} matched, stamps within {} us (bound {} us)",
        received.len(),
        worst_ns / 1000,
        max_bound_ns / 1000
    );

    // A C robot loop on the robot cell reads them through libposebus_client as a local tool
    // ("theatre/pointer": posebus_reader_open_remote) and acts on valid ones only.
    let c_loop = robot.path("robot_loop");
    posebus_tests::compile_client_example("cc", "-std=c11", "robot_loop.c", &c_loop);
    let mut command = Command::new("ip");
    command
        .args(["netns", "exec", &hosts.robot])
        .arg(&c_loop)
        .args(["theatre/pointer", "1500"])
        .env(posebus_transport::PREFIX_ENV, &robot.prefix);
    let mut c_run = Proc::spawn("robot_loop.c", command);
    let started = Instant::now();
    while c_run.running() && started.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
        while let Ok(Some(p)) = exported.receive_copy() {
            by_key.insert(key(&p), p);
        }
    }
    let status = c_run.wait_timeout(Duration::from_secs(5));
    assert!(
        status.is_some_and(|s| s.success()),
        "robot_loop.c: {status:?}\n{}\n{}",
        c_run.stdout(),
        c_run.stderr()
    );
    let exported_positions: std::collections::HashSet<[u64; 3]> = by_key
        .values()
        .map(|p| p.tracker_from_tool.position_mm.map(f64::to_bits))
        .collect();
    let mut printed = 0;
    let mut summary = None;
    for line in c_run.stdout().lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("a JSON line");
        if let Some(s) = v.get("summary") {
            summary = Some(s.clone());
            continue;
        }
        let p: Vec<f64> = v["position_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!(
            exported_positions.contains(&[p[0].to_bits(), p[1].to_bits(), p[2].to_bits()]),
            "robot_loop.c acted on a pose the theatre never published: {line}"
        );
        printed += 1;
    }
    let summary = summary.expect("robot_loop.c's summary");
    assert_eq!(summary["errors"], 0, "{summary}");
    assert!(
        summary["acted"].as_u64().unwrap() * 2 > 1500 && printed > 0,
        "robot_loop.c acted on {} of 1500 periods, printed {printed}",
        summary["acted"]
    );

    // A reader on the robot cell judges them with its own clock: valid now.
    let mut reader = PoseReader::open_remote(&robot_node, "theatre", "pointer")
        .unwrap()
        .accepting(provenance::ALL);
    assert!(
        wait_until(Duration::from_secs(5), || reader.latest_valid().is_some()),
        "no valid imported pose: {:?}",
        reader.latest()
    );

    // The theatre's bridge dies: within K the robot cell has no valid pose, and the clock
    // says the peer is lost.
    let mut health = Subscriber::<posebus_shm_schema::Health>::open(
        &theatre_node,
        &services::health("bridge"),
        16,
    )
    .unwrap();
    let mut bridge_pid = None;
    assert!(wait_until(Duration::from_secs(5), || {
        while let Ok(Some(h)) = health.receive_copy() {
            bridge_pid = Some(h.pid);
        }
        bridge_pid.is_some()
    }));
    let killed = bridge_pid.unwrap();
    unsafe { libc::kill(killed as i32, libc::SIGKILL) };
    let k = Duration::from_nanos(reader.latest().unwrap().pose.valid_for_ns);
    std::thread::sleep(k + Duration::from_millis(300));
    assert!(
        reader.latest_valid().is_none(),
        "a pose still valid {k:?} after the exporter died: {:?}",
        reader.latest()
    );
    assert!(
        wait_until(Duration::from_secs(10), || newest(
            &mut clock_channel,
            &mut last_clock
        )
        .is_some_and(|c| c.flags & peer_clock_flags::PEER_LOST != 0)),
        "the peer is not reported lost: {last_clock:?}"
    );

    // `posebus up` restarts the bridge, Zenoh reconnects: poses are valid again.
    assert!(
        wait_until(Duration::from_secs(40), || reader.latest_valid().is_some()),
        "no valid pose after the bridge's restart\ntheatre: {}\nrobot: {}",
        theatre_up.stderr(),
        robot_up.stderr()
    );
    assert!(wait_until(Duration::from_secs(5), || {
        newest(&mut clock_channel, &mut last_clock)
            .is_some_and(|c| c.flags & peer_clock_flags::PEER_LOST == 0 && c.is_synchronized())
    }));
    let restarted = {
        let mut pid = None;
        while let Ok(Some(h)) = health.receive_copy() {
            pid = Some(h.pid);
        }
        pid
    };
    assert_ne!(restarted, Some(killed), "the bridge was not restarted");

    for up in [&mut theatre_up, &mut robot_up] {
        up.signal(libc::SIGINT);
        assert!(
            up.wait_timeout(Duration::from_secs(20)).is_some(),
            "posebus up did not stop"
        );
    }
    drop(hosts);
}

/// A fused pose of `tool` measured 5 ms ago.
fn remote_pose(tool: &str) -> FusedPose {
    let now = clock::now_ns();
    let mut pose = posebus_tests::valid_pose(tool, provenance::SIMULATED, now - 5_000_000);
    pose.t_tick_ns = now - 1_000_000;
    pose.t_pose_ns = pose.t_tick_ns;
    pose.t_publish_ns = now;
    pose
}

#[test]
fn garbage_and_foreign_samples_on_the_wire_are_counted_and_never_republished() {
    use zenoh::Wait as _;
    use zenoh::bytes::Encoding;
    let _watchdog = Watchdog::start("the bridge garbage test", Duration::from_secs(120));
    let ns = Namespace::new("bridge_garbage");
    let port = posebus_tests::free_port();
    let config = ns.file(
        "robot.toml",
        &posebus_tests::one_tool_deployment(
            "arm",
            &format!(
                "[bridge]\nname = \"robot\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\nimport = [\"theatre\"]"
            ),
        ),
    );
    let mut importer = ns.spawn(
        "posebus-bridge",
        &["--config", config.to_str().unwrap(), "--summary"],
    );
    let node = ns.node("test");
    let mut clock_channel =
        Subscriber::<PeerClock>::open(&node, &services::remote_clock("theatre"), 16).unwrap();
    let mut imported =
        Subscriber::<FusedPose>::open(&node, &services::remote_fused("theatre", "pointer"), 64)
            .unwrap();

    // A stand-in for the theatre's bridge: it answers the clock exchanges with this host's
    // clock and puts what it likes.
    let zenoh_config = posebus_bridge::session::config_of(
        posebus_config::BridgeMode::Peer,
        &[],
        &[format!("tcp/127.0.0.1:{port}")],
    )
    .unwrap();
    let session = zenoh::open(zenoh_config).wait().unwrap();
    let _clock = session
        .declare_queryable("posebus/theatre/clock")
        .callback(|query| {
            let t2 = clock::now_ns();
            let t1 = query
                .payload()
                .map(|p| u64::from_le_bytes(p.to_bytes()[..8].try_into().unwrap()))
                .unwrap();
            let mut reply = Vec::new();
            for t in [t1, t2, clock::now_ns()] {
                reply.extend_from_slice(&t.to_le_bytes());
            }
            query
                .reply(query.key_expr().clone(), reply)
                .encoding(Encoding::from(
                    "application/octet-stream;posebus.ClockReply.v1",
                ))
                .wait()
                .unwrap();
        })
        .wait()
        .unwrap();
    let mut last_clock = None;
    assert!(
        wait_until(Duration::from_secs(30), || newest(
            &mut clock_channel,
            &mut last_clock
        )
        .is_some_and(|c| c.is_synchronized())),
        "the importer never synchronized: {last_clock:?}\n{}",
        importer.stderr()
    );

    let key = "posebus/theatre/fused/pointer";
    let pose_encoding = "application/octet-stream;posebus.FusedPose.v4";
    let put = |key: &str, encoding: &str, payload: Vec<u8>| {
        session
            .put(key, payload)
            .encoding(Encoding::from(encoding.to_string()))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    };
    let bytes = |p: &FusedPose| bytemuck::bytes_of(p).to_vec();
    // Refused and counted: a truncated pose, another schema version, a NaN, a pose under
    // another tool's key.
    put(
        key,
        pose_encoding,
        bytes(&remote_pose("pointer"))[..100].to_vec(),
    );
    put(
        key,
        "application/octet-stream;posebus.FusedPose.v3",
        bytes(&remote_pose("pointer")),
    );
    let mut nan = remote_pose("pointer");
    nan.tracker_from_tool.position_mm[1] = f64::NAN;
    put(key, pose_encoding, bytes(&nan));
    put(key, pose_encoding, bytes(&remote_pose("probe")));
    // Refused as from the future: stamped a second ahead of this host's clock.
    let mut future = remote_pose("pointer");
    future.t_meas_ns += 1_000_000_000;
    future.t_tick_ns += 1_000_000_000;
    future.t_pose_ns += 1_000_000_000;
    future.t_publish_ns += 1_000_000_000;
    put(key, pose_encoding, bytes(&future));
    // And fifty good ones, numbered.
    for seq in 0..50 {
        let mut p = remote_pose("pointer");
        p.seq = seq;
        p.device_frame = 1000 + seq;
        put(key, pose_encoding, bytes(&p));
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut frames = Vec::new();
    assert!(
        wait_until(Duration::from_secs(10), || {
            while let Ok(Some(p)) = imported.receive_copy() {
                frames.push(p.device_frame);
            }
            frames.len() >= 50
        }),
        "{} of 50 good poses republished\n{}",
        frames.len(),
        importer.stderr()
    );
    std::thread::sleep(Duration::from_millis(300));
    while let Ok(Some(p)) = imported.receive_copy() {
        frames.push(p.device_frame);
    }
    assert_eq!(
        frames,
        (1000..1050).collect::<Vec<_>>(),
        "only the good poses, in order"
    );
    assert_eq!(imported.counters().rejected, 0);

    let summary = posebus_tests::summary_on_stop(&mut importer);
    assert_eq!(summary["imported"], 50, "{summary}");
    assert_eq!(summary["rejected"], 4, "{summary}");
    assert_eq!(summary["future"], 1, "{summary}");
    let _ = session.close().wait();
}
