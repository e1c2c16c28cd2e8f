//! The IMU driver (`posebus-imu`) against the simulator's MTi emulator on a pseudo-terminal:
//! the whole Xbus handshake from a device that is already measuring, then every sample at
//! 100, 400 and 1000 Hz, across the wraps of the packet counter and the sample time, with
//! the device's drifting clock measured; and line faults counted without a bad sample
//! published.

use std::time::Duration;

use posebus_shm_schema::{ImuSample, imu_flags};
use posebus_tests::{Namespace, Proc, Watchdog, summary_on_stop};
use posebus_transport::Subscriber;
use serde_json::Value;

/// The injected drift of the MTi's clock, ppm.
const DRIFT_PPM: f64 = 1000.0;

/// An optical tracker and an MTi on the moving pointer, emulated at `rate_hz`.
fn deployment(ns: &Namespace, rate_hz: u32) -> String {
    let link = posebus_config::runtime_dir_for(&ns.prefix).join("mti");
    format!(
        r#"
[[devices]]
name = "optical"
kind = "optical"
driver = "sim"

[[devices]]
name = "imu"
kind = "imu"
driver = "xsens"
rate_hz = {rate_hz}
latency_ms = 1
[devices.xsens]
port = "{link}"
baud = 921600
[devices.sim]
model = "mti-300"
clock_drift_ppm = {DRIFT_PPM}

[[tools]]
name = "pointer"
optical_device = "optical"
markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0], [-25, 135, 10]]
imu_device = "imu"

[scene]
[[scene.tools]]
tool = "pointer"
trajectory = "eight-shaped"
period_s = 8
amplitude_mm = 100
center_mm = [0, 0, -1500]
rotation_amplitude_deg = 15
tool_from_imu = {{ position_mm = [10, 40, -5], orientation_wxyz = [0.9962, 0, 0.0872, 0] }}
"#,
        link = link.display()
    )
}

/// What a subscriber saw of the IMU channel.
#[derive(Default)]
struct Seen {
    samples: Vec<ImuSample>,
    invalid: u64,
}

fn watch(subscriber: &mut Subscriber<ImuSample>, seen: &mut Seen, for_how_long: Duration) {
    let end = std::time::Instant::now() + for_how_long;
    while std::time::Instant::now() < end {
        while let Ok(Some(sample)) = subscriber.receive_copy() {
            if sample.validate().is_ok() {
                seen.samples.push(sample);
            } else {
                seen.invalid += 1;
            }
        }
        let _ = subscriber.wait(Duration::from_millis(5));
    }
}

fn number(summary: &Value, key: &str) -> f64 {
    summary[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} in {summary}"))
}

fn vector(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .unwrap_or_else(|| panic!("an array: {value}"))
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect()
}

/// Starts the emulator (counters just before their wraps) and, after its power-up (it is
/// measuring with its factory configuration by then), the driver; watches for `seconds`.
fn run(ns: &Namespace, rate_hz: u32, faults: &[&str], seconds: f64) -> (Seen, Value, Proc) {
    let config = ns.file("deployment.toml", &deployment(ns, rate_hz));
    let config = config.to_str().unwrap();
    let mut args = vec![
        "mti",
        "--config",
        config,
        "--counter-start",
        "65300",
        "--time-start",
        "863990000",
    ];
    for fault in faults {
        args.extend(["--fault", fault]);
    }
    let emulator = ns.spawn("posebus-sim", &args);
    std::thread::sleep(Duration::from_millis(800));
    let node = ns.node("test");
    let mut subscriber: Subscriber<ImuSample> =
        Subscriber::open(&node, "posebus/imu/samples", 1024).expect("the IMU channel");
    let mut driver = ns.spawn(
        "posebus-imu",
        &["--config", config, "--device", "imu", "--summary"],
    );
    let mut seen = Seen::default();
    watch(&mut subscriber, &mut seen, Duration::from_secs_f64(seconds));
    let summary = summary_on_stop(&mut driver);
    watch(&mut subscriber, &mut seen, Duration::from_millis(100));
    (seen, summary, emulator)
}

#[test]
fn the_driver_configures_an_mti_and_publishes_every_sample_at_100_400_and_1000_hz() {
    // Alone: the emulator and the driver run under SCHED_FIFO at up to 1 kHz, which would
    // disturb the timing of the tests beside it.
    let _watchdog = Watchdog::start_alone("imu rates", Duration::from_secs(120));
    for rate_hz in [100u32, 400, 1000] {
        let ns = Namespace::new(&format!("imu{rate_hz}"));
        let (seen, summary, mut emulator) = run(&ns, rate_hz, &[], 6.0);
        assert!(emulator.terminate().success(), "{}", emulator.stderr());
        let what = format!("{rate_hz} Hz: {summary}");
        assert_eq!(
            summary["identity"]["product_code"], "MTi-300-2A8G4",
            "{what}"
        );
        assert_eq!(summary["identity"]["firmware"], "1.8.2", "{what}");
        for key in [
            "samples_missed",
            "rejected_samples",
            "checksum_failures",
            "reconnects",
            "device_errors",
        ] {
            assert_eq!(number(&summary, key), 0.0, "{key}, {what}");
        }
        let rate = number(&summary, "rate_hz");
        assert!((rate / f64::from(rate_hz) - 1.0).abs() < 0.05, "{what}");
        // The emulator sends late by up to its half-millisecond wake-up: each of the two
        // envelopes the drift rests on (a second of device time each, at least 3.3 s apart
        // in a 6 s run) may be off by that much, 1 ms over 3.3 s.
        let drift = number(&summary, "device_clock_drift_ppm");
        assert!((drift - DRIFT_PPM).abs() < 300.0, "{what}");
        assert_eq!(seen.invalid, 0, "{what}");
        let samples = &seen.samples;
        assert_eq!(
            samples.len() as f64,
            number(&summary, "samples_published") - samples[0].stamp.seq as f64,
            "every published sample was seen, {what}"
        );
        let ticks_ns = 1_000_000_000 / u64::from(rate_hz);
        for pair in samples.windows(2) {
            let (a, b) = (&pair[0], &pair[1]);
            assert_eq!(b.stamp.seq, a.stamp.seq + 1, "{what}");
            // Every packet, across the 16-bit counter's wrap and the day's wrap of the
            // sample time.
            assert_eq!(b.stamp.device_frame, a.stamp.device_frame + 1, "{what}");
            assert_eq!(b.device_time_ns, a.device_time_ns + ticks_ns, "{what}");
            assert!(b.stamp.t_meas_ns > a.stamp.t_meas_ns, "{what}");
            assert!(b.stamp.t_meas_ns <= b.stamp.t_arrival_ns, "{what}");
        }
        let last = samples.last().unwrap();
        assert!(
            last.stamp.device_frame > 65_536,
            "the counter wrapped, {what}"
        );
        assert!(
            last.device_time_ns > 86_400_000_000_000,
            "the sample time wrapped, {what}"
        );
        let expected = if rate_hz == 1000 {
            imu_flags::RATE_VALID | imu_flags::ACCELERATION_VALID | imu_flags::HIGH_RATE
        } else {
            imu_flags::RATE_VALID | imu_flags::ACCELERATION_VALID | imu_flags::DELTA_VALID
        };
        assert!(samples.iter().all(|s| s.flags == expected), "{what}");
        // The pointer moves: its rate of turn is no constant.
        let spread = samples
            .iter()
            .map(|s| s.angular_velocity_rad_s[0])
            .fold((f64::MAX, f64::MIN), |(lo, hi), w| (lo.min(w), hi.max(w)));
        assert!(spread.1 - spread.0 > 0.05, "{what}");
    }
}

#[test]
fn line_faults_are_counted_and_no_bad_sample_is_published() {
    let _watchdog = Watchdog::start_alone("imu faults", Duration::from_secs(60));
    let ns = Namespace::new("imufault");
    let (seen, summary, mut emulator) = run(
        &ns,
        400,
        &["bit-flip@2.5+1", "garbage@4+1", "silence@5.5+1.2"],
        10.0,
    );
    assert!(emulator.terminate().success(), "{}", emulator.stderr());
    assert_eq!(seen.invalid, 0, "{summary}");
    assert!(number(&summary, "checksum_failures") > 0.0, "{summary}");
    assert!(number(&summary, "skipped_bytes") > 0.0, "{summary}");
    // The silence outlasts the reply timeout: the driver starts a new session. (So may the
    // bit flips: when every message of a burst fails its checksum, the line carries no sample
    // for longer than the timeout.)
    assert!(number(&summary, "reconnects") >= 1.0, "{summary}");
    // Samples flow again after the faults: over the last 1.5 s, at the rate.
    let end = seen.samples.last().unwrap().stamp.t_meas_ns;
    let recent = seen
        .samples
        .iter()
        .filter(|s| s.stamp.t_meas_ns + 1_500_000_000 > end)
        .count();
    assert!(
        recent > 540,
        "{recent} samples in the last 1.5 s: {summary}"
    );
    for pair in seen.samples.windows(2) {
        assert_eq!(pair[1].stamp.seq, pair[0].stamp.seq + 1, "{summary}");
        assert!(
            pair[1].stamp.t_meas_ns > pair[0].stamp.t_meas_ns,
            "{summary}"
        );
    }
}

#[test]
fn imu_to_tool_calibration_from_a_recording_recovers_the_emulators_mount() {
    let _watchdog = Watchdog::start_alone("imu calibration", Duration::from_secs(90));
    let ns = Namespace::new("imucal");
    // A quicker motion than the default (3 s period, 30 degrees) so that half a second
    // turns the tool by 10 degrees or more and the lever arm shows in the accelerations.
    let text = deployment(&ns, 400)
        .replace("period_s = 8", "period_s = 3")
        .replace("rotation_amplitude_deg = 15", "rotation_amplitude_deg = 30");
    let config = ns.file("deployment.toml", &text);
    let config = config.to_str().unwrap();
    let recording = ns.path("imu.mcap");
    let calibration = ns.path("imu-calibration.toml");
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    std::thread::sleep(Duration::from_millis(800));
    let mut driver = ns.spawn("posebus-imu", &["--config", config, "--device", "imu"]);
    // Once the driver streams (its handshake done, its clock filter settled): the tool's
    // optical channel and its IMU's recorded live for 15 s (kept in `--save`), then
    // calibrated from that recording.
    {
        let node = ns.node("test");
        let mut probe: Subscriber<ImuSample> =
            Subscriber::open(&node, "posebus/imu/samples", 1024).expect("the IMU channel");
        let mut seen = Seen::default();
        let start = std::time::Instant::now();
        while seen.samples.len() < 400 && start.elapsed() < Duration::from_secs(20) {
            watch(&mut probe, &mut seen, Duration::from_millis(50));
        }
        assert!(
            seen.samples.len() >= 400,
            "the driver streams: {}",
            driver.stderr()
        );
        std::thread::sleep(Duration::from_secs(1));
    }
    let mut live = ns.spawn(
        "posebus",
        &[
            "calibrate",
            "imu",
            "--live",
            "--config",
            config,
            "--tool",
            "pointer",
            "--duration",
            "15",
            "--save",
            recording.to_str().unwrap(),
            "--out",
            calibration.to_str().unwrap(),
        ],
    );
    let calibrated = live.wait_timeout(Duration::from_secs(40));
    assert!(
        calibrated.is_some_and(|status| status.success()),
        "{}",
        live.stderr()
    );
    assert!(driver.terminate().success(), "{}", driver.stderr());
    assert!(sim.terminate().success(), "{}", sim.stderr());
    // With nothing running, a live calibration says so instead of calibrating on nothing.
    let idle = ns
        .command("posebus")
        .args([
            "calibrate",
            "imu",
            "--live",
            "--config",
            config,
            "--tool",
            "pointer",
        ])
        .args(["--duration", "1"])
        .output()
        .expect("posebus calibrate imu --live");
    let idle_stderr = String::from_utf8_lossy(&idle.stderr);
    assert_eq!(idle.status.code(), Some(2), "{idle_stderr}");
    assert!(idle_stderr.contains("nothing received"), "{idle_stderr}");
    // The same from the saved recording: the very same calibration.
    let out = ns
        .command("posebus")
        .args(["calibrate", "imu", "--recording"])
        .arg(&recording)
        .args(["--tool", "pointer"])
        .output()
        .expect("posebus calibrate imu");
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        live.stdout(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The file it wrote is what a deployment references, and loads.
    let referencing = text.replace(
        "imu_device = \"imu\"\n",
        &format!(
            "imu_device = \"imu\"\n[tools.imu_calibration]\nfile = \"{}\"\n",
            calibration.display()
        ),
    );
    let loaded = posebus_config::Deployment::from_toml(&referencing, "referencing.toml");
    let loaded = loaded.unwrap_or_else(|e| panic!("{e}"));
    assert!(loaded.tools[0].imu_calibration.is_some());
    // The OTS+IMU experiment on this very recording, with the calibration just found, the
    // un-occluded optical pose as the reference.
    let evaluation = ns.path("evaluation");
    let evaluated = ns
        .command("posebus")
        .args(["evaluate", "imu", "--recording"])
        .arg(&recording)
        .arg("--config")
        .arg(ns.file("referencing.toml", &referencing))
        .arg("--out")
        .arg(&evaluation)
        .output()
        .expect("posebus evaluate imu --recording");
    let _ = std::fs::remove_file(&calibration);
    assert!(
        evaluated.status.success(),
        "{}",
        String::from_utf8_lossy(&evaluated.stderr)
    );
    let results: Value = serde_json::from_str(
        &std::fs::read_to_string(evaluation.join("results.json")).expect("results.json"),
    )
    .expect("JSON");
    let _ = std::fs::remove_dir_all(&evaluation);
    // No EM tracker in this deployment: SF cannot run, and the results say why.
    assert!(results["skipped"]["sf"].is_string(), "{results}");
    for case in ["occlusion_0.5s", "occlusion_1s", "occlusion_2s"] {
        let figures = &results["cases"][case];
        assert!(number(figures, "windows") >= 1.0, "{case}: {results}");
        let rmse = |method: &str| number(&figures[method], "rmse_mm");
        // The IMU carries the pose through every occlusion where the optical-only filter and
        // the extrapolation drift (tens of millimetres in a second of this motion).
        for other in ["nsf", "cv"] {
            assert!(
                rmse(other) > 3.0 * rmse("ots_imu"),
                "{case}: {other} against ots_imu: {results}"
            );
        }
    }
    // The recording replays: every IMU sample is published again, as a replay.
    let replay_ns = Namespace::new("imureplay");
    let node = replay_ns.node("test");
    let mut replayed: Subscriber<ImuSample> =
        Subscriber::open(&node, "posebus/imu/samples", 1024).expect("the IMU channel");
    // Ten times faster than recorded, read while it runs.
    let mut replay = replay_ns.spawn(
        "posebus",
        &[
            "replay",
            recording.to_str().unwrap(),
            "--speed",
            "10",
            "--services",
            "posebus/imu/samples",
        ],
    );
    let mut seen = Seen::default();
    while replay.running() {
        watch(&mut replayed, &mut seen, Duration::from_millis(50));
    }
    let _ = std::fs::remove_file(&recording);
    let replay_status = replay.wait_timeout(Duration::from_secs(5));
    assert!(
        replay_status.is_some_and(|s| s.success()),
        "{}",
        replay.stderr()
    );

    assert_eq!(seen.invalid, 0);
    assert!(
        seen.samples
            .iter()
            .all(|s| s.stamp.provenance == posebus_shm_schema::provenance::REPLAY),
        "replayed samples say so"
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let replay_summary: Value = serde_json::from_str(replay.stdout().trim()).expect("replay JSON");
    // Every sample replayed reached the reader (its queue holds a second of them).
    let published = number(&replay_summary["published"], "posebus/imu/samples");
    assert_eq!(published, number(&c, "imu_samples"), "{replay_summary}");
    assert_eq!(seen.samples.len() as f64, published, "{replay_summary}");
    let q = vector(&c["tool_from_imu"]["orientation_wxyz"]);
    let found = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[0], q[1], q[2], q[3],
    ));
    let truth = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        0.9962, 0.0, 0.0872, 0.0,
    ));
    // Bounds from the emulator's errors: optical orientation noise (0.25 mm markers about
    // 100 mm apart: about 3 mrad per pose, averaged over some 50 motions), the gyroscope's
    // 0.2 deg/s turn-on bias (estimated and removed; before, 2 mrad per motion) and its
    // 0.1 % scale factor (0.5 mrad on a half-radian motion): well within 10 mrad.
    assert!(found.angle_to(&truth) < 0.01, "{c}");
    // The driver subtracts the 1 ms latency the deployment states, which is the emulator's
    // processing time: what is left is the IMU frame clock's wander (under 1 ms measured),
    // the 1 ms grid of the lag search and the NCC peak's spread on 15 s of noisy optical
    // rates (runs here found -1.3 and +3.3 ms): within 5 ms.
    assert!(number(&c, "imu_lag_s").abs() < 0.005, "{c}");
    assert!(number(&c, "lag_quality") > 0.9, "{c}");
    // Gravity: 9806.65 mm/s^2 down the tracker's y axis, within the accelerometer's 2 mg
    // turn-on bias and 0.1 % scale error (about 30 mm/s^2) and the fit's noise.
    let g = vector(&c["gravity_tracker_mm_s2"]);
    let gravity = nalgebra::Vector3::new(g[0], g[1], g[2]);
    assert!(
        (gravity - nalgebra::Vector3::new(0.0, -9806.65, 0.0)).norm() < 60.0,
        "{c}"
    );
    // The lever arm, when the fit says it is observable: near where the scene mounts the
    // IMU. The fit's standard deviation (at most 3 mm) takes its rows as independent, but
    // the rows of one motion share smoothed samples, so its real spread is larger: a CI run
    // found 7.0 mm at a stated 1.5 mm (4.7 of them), and 4 of them plus 1 mm failed twice
    // in some thirty runs. Within six of them plus 2 mm.
    if c["lever_arm_observable"] == true {
        let p = vector(&c["tool_from_imu"]["position_mm"]);
        let lever = nalgebra::Vector3::new(p[0], p[1], p[2]);
        let sigma = number(&c, "lever_arm_sigma_mm");
        assert!(
            (lever - nalgebra::Vector3::new(10.0, 40.0, -5.0)).norm() < 6.0 * sigma + 2.0,
            "{c}"
        );
    }
}

#[test]
fn temporal_calibration_reads_a_posebus_recording() {
    let _watchdog = Watchdog::start("temporal from a recording", Duration::from_secs(90));
    let ns = Namespace::new("temporalrec");
    // The coil at the tool's origin: both trackers see the very same motion (a coil off the
    // origin adds the tool's rotation to its path, which shifts the correlation's peak).
    let moved = posebus_config::DEFAULT_DEPLOYMENT.replace(
        "tool_from_coil = { position_mm = [0, 20, -10], orientation_wxyz = [1, 0, 0, 0] }",
        "tool_from_coil = { position_mm = [0, 0, 0], orientation_wxyz = [1, 0, 0, 0] }",
    );
    assert_ne!(
        moved,
        posebus_config::DEFAULT_DEPLOYMENT,
        "the scene's coil is moved"
    );
    let text = posebus_tests::direct(&moved);
    let config = ns.file("deployment.toml", &text);
    let config = config.to_str().unwrap();
    let recording = ns.path("trackers.mcap");
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut record = ns.spawn(
        "posebus",
        &[
            "record",
            "-o",
            recording.to_str().unwrap(),
            "--services",
            "posebus/optical/frames",
            "posebus/em/frames",
            "--no-views",
            "--duration",
            "14",
        ],
    );
    let recorded = record.wait_timeout(Duration::from_secs(40));
    assert!(recorded.is_some_and(|s| s.success()), "{}", record.stderr());
    assert!(sim.terminate().success(), "{}", sim.stderr());
    let calibrate = |second: &[&str]| {
        let out = ns
            .command("posebus")
            .args(["calibrate", "temporal", "--recording"])
            .arg(&recording)
            .args(["--tool", "pointer"])
            .args(second)
            .output()
            .expect("posebus calibrate temporal");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, stdout, stderr) = calibrate(&["--poses-tool", "pointer-coil"]);
    // A name the recording does not hold is refused with the reason.
    let (refused, _, refusal) = calibrate(&["--poses-tool", "needle"]);
    let _ = std::fs::remove_file(&recording);
    assert_eq!(code, Some(0), "{stderr}");
    let c: Value = serde_json::from_str(&stdout).expect("JSON");
    // The simulator stamps both trackers' frames with their true measurement times: no lag
    // is left beyond the search's 1 ms grid and the EM noise.
    assert!(number(&c, "lag_s").abs() < 0.004, "{c}");
    assert!(number(&c, "quality") > 0.95, "{c}");
    assert_eq!(c["polarity"], "same", "{c}");
    assert_eq!(refused, Some(2), "{refusal}");
    assert!(refusal.contains("no pose of \"needle\""), "{refusal}");
}

/// The deployment of [`deployment`] with the IMU calibrated (the file holds the scene's true
/// mount, as `posebus calibrate imu` finds it within its bounds) and the pointer hidden
/// completely from 5 s to 6 s.
fn fused_deployment(ns: &Namespace) -> String {
    let calibration = ns.file(
        "imu-calibration.toml",
        r#"tool = "pointer"
imu_lag_s = 0.0
lag_quality = 0.95
gyro_bias_rad_s = [0.0, 0.0, 0.0]
accel_bias_mm_s2 = [0.0, 0.0, 0.0]
gravity_tracker_mm_s2 = [0.0, -9806.65, 0.0]
[tool_from_imu]
orientation_wxyz = [0.9962, 0.0, 0.0872, 0.0]
position_mm = [10.0, 40.0, -5.0]
"#,
    );
    let text = deployment(ns, 400).replace(
        "imu_device = \"imu\"\n",
        &format!(
            "imu_device = \"imu\"\n[tools.imu_calibration]\nfile = \"{}\"\n",
            calibration.display()
        ),
    );
    format!(
        "{text}\n[[scene.occlusions]]\ntool = \"pointer\"\nstart_s = 5\nduration_s = 1\nhidden = \"all\"\n"
    )
}

#[test]
fn the_live_fusion_is_imu_aided_and_stays_valid_into_a_full_occlusion_while_its_error_bound_holds()
{
    use posebus_shm_schema::services::SIM_TRUTH;
    use posebus_shm_schema::{FusedPose, TruthFrame, status};
    let _watchdog = Watchdog::start_alone("imu fusion", Duration::from_secs(90));
    let ns = Namespace::new("imufuse");
    let config = ns.file("deployment.toml", &fused_deployment(&ns));
    let config = config.to_str().unwrap();
    let node = ns.node("test");
    let mut fused: Subscriber<FusedPose> =
        Subscriber::open(&node, "posebus/fused/pointer", 512).expect("the fused channel");
    let mut truth_sub: Subscriber<TruthFrame> =
        Subscriber::open(&node, SIM_TRUTH, 1024).expect("the truth channel");
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    std::thread::sleep(Duration::from_millis(500));
    let mut driver = ns.spawn("posebus-imu", &["--config", config, "--device", "imu"]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let (mut poses, mut truth) = (Vec::new(), Vec::new());
    let start = std::time::Instant::now();
    // Until a second after the occlusion ended (the simulator's clock: its truth frames).
    let occlusion_over = |truth: &Vec<TruthFrame>| {
        let first = truth
            .iter()
            .find(|t| t.tools()[0].hidden_markers == 0b1111)
            .map(|t| t.stamp.t_meas_ns);
        first.is_some_and(|from| {
            truth
                .last()
                .is_some_and(|t| t.stamp.t_meas_ns > from + 2_000_000_000)
        })
    };
    while start.elapsed() < Duration::from_secs(30) && !occlusion_over(&truth) {
        std::thread::sleep(Duration::from_millis(20));
        while let Some(p) = fused.receive().unwrap() {
            poses.push(*p);
        }
        while let Some(t) = truth_sub.receive().unwrap() {
            truth.push(*t);
        }
    }
    let stopped = [fusion.terminate(), driver.terminate(), sim.terminate()];
    let logs = format!(
        "fusion:\n{}\ndriver:\n{}\nsimulator:\n{}",
        fusion.stderr(),
        driver.stderr(),
        sim.stderr()
    );
    let stderr = || logs.clone();
    assert!(
        occlusion_over(&truth),
        "the occlusion was not seen; {}",
        stderr()
    );
    assert!(
        stopped.iter().all(|s| s.success()),
        "{stopped:?}; {}",
        stderr()
    );

    let hidden: Vec<u64> = truth
        .iter()
        .filter(|t| t.tools()[0].hidden_markers == 0b1111)
        .map(|t| t.stamp.t_meas_ns)
        .collect();
    let (from, to) = (hidden[0], *hidden.last().unwrap());
    // The error of each pose against the truth frame it is nearest to (within half a tick,
    // the truth's velocity carrying it the rest of the way).
    let error_mm = |p: &FusedPose| -> Option<f64> {
        let t = truth
            .iter()
            .min_by_key(|t| t.stamp.t_meas_ns.abs_diff(p.t_pose_ns))
            .filter(|t| t.stamp.t_meas_ns.abs_diff(p.t_pose_ns) <= 500_000)?;
        let tool = &t.tools()[0];
        let dt = (p.t_pose_ns as f64 - t.stamp.t_meas_ns as f64) * 1e-9;
        let error: f64 = (0..3)
            .map(|k| {
                let truth_k = tool.tracker_from_tool.position_mm[k] + tool.velocity_mm_s[k] * dt;
                (p.tracker_from_tool.position_mm[k] - truth_k).powi(2)
            })
            .sum();
        Some(error.sqrt())
    };
    let flags = |p: &FusedPose| status::names(p.status).collect::<Vec<_>>().join("|");
    // Tracked (from 2 s after the first pose until the occlusion): every pose IMU-aided,
    // optical and valid, within a millimetre of the truth.
    let t0 = poses
        .iter()
        .find(|p| p.valid == 1)
        .expect("a valid pose")
        .t_tick_ns;
    let tracked: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.t_tick_ns > t0 + 2_000_000_000 && p.t_tick_ns + 100_000_000 < from)
        .collect();
    assert!(
        tracked.len() > 500,
        "{} tracked poses; {}",
        tracked.len(),
        stderr()
    );
    let aided = tracked
        .iter()
        .filter(|p| {
            p.valid == 1
                && p.status & status::IMU_AIDED != 0
                && p.status & status::FULL_OPTICAL != 0
        })
        .count();
    assert!(
        aided as f64 > 0.95 * tracked.len() as f64,
        "{aided} of {} tracked poses valid, optical and IMU-aided; e.g. {}",
        tracked.len(),
        flags(tracked[0])
    );
    let tracked_errors: Vec<f64> = tracked.iter().filter_map(|p| error_mm(p)).collect();
    let tracked_rms =
        (tracked_errors.iter().map(|e| e * e).sum::<f64>() / tracked_errors.len() as f64).sqrt();
    assert!(tracked_rms < 1.0, "tracked RMS error {tracked_rms:.2} mm");

    // Occluded: poses from 100 ms after the onset (the optical frames showing it have
    // arrived by then) to its end.
    let during: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.t_tick_ns > from + 100_000_000 && p.t_tick_ns < to)
        .collect();
    assert!(
        during.len() > 300,
        "{} poses during the occlusion",
        during.len()
    );
    // IMU-aided unless the IMU's newest sample was older than `[engine.imu] timeout_ms`
    // (20 ms) at the tick: a stalled VM stalls the driver too, and then the pose coasts.
    const IMU_TIMEOUT_NS: u64 = 20_000_000;
    for p in &during {
        let aided = p.status & status::IMU_AIDED != 0;
        assert!(
            p.status & status::PREDICTED_ONLY != 0
                && (aided || p.measurement_age_ns > IMU_TIMEOUT_NS),
            "an occluded pose says {} with its newest measurement {} ms old",
            flags(p),
            p.measurement_age_ns as f64 * 1e-6
        );
        // An aided pose is never judged on age: every IMU sample is a measurement.
        if aided {
            assert_eq!(p.status & status::STALE, 0, "{}", flags(p));
        }
        // Invalid exactly when its error bound or (while coasting) its age says so.
        assert_eq!(
            p.valid == 0,
            p.status & (status::UNCERTAIN | status::STALE) != 0,
            "{}",
            flags(p)
        );
    }
    let aided = during
        .iter()
        .filter(|p| p.status & status::IMU_AIDED != 0)
        .count();
    assert!(
        aided as f64 > 0.8 * during.len() as f64,
        "{aided} of {} occluded poses IMU-aided",
        during.len()
    );
    // Valid well beyond K (50 ms) into the occlusion, and then right: a valid pose is
    // within its bound (2 mm at 3 sigma; 3 mm allows the truth's own interpolation).
    let valid: Vec<&&FusedPose> = during.iter().filter(|p| p.valid == 1).collect();
    assert!(
        valid.len() >= 100,
        "{} of {} occluded poses valid",
        valid.len(),
        during.len()
    );
    let worst = valid
        .iter()
        .filter_map(|p| error_mm(p))
        .fold(0.0f64, f64::max);
    let valid_for_ms = valid.last().map_or(0, |p| (p.t_tick_ns - from) / 1_000_000);
    let end_error = during.last().and_then(|p| error_mm(p)).unwrap_or(f64::NAN);
    eprintln!(
        "OTS+IMU live: tracked RMS {tracked_rms:.3} mm; occluded: valid until {valid_for_ms} ms \
         after the onset (worst valid error {worst:.2} mm), error at the end of the 1 s \
         occlusion {end_error:.2} mm"
    );
    assert!(worst < 3.0, "a valid occluded pose {worst:.2} mm off");
    // Once beyond its bound, it stays so until the markers return: the bound only grows,
    // whether the IMU carries the pose or a stalled driver leaves it coasting.
    let first_uncertain = during
        .iter()
        .position(|p| p.status & status::UNCERTAIN != 0);
    if let Some(k) = first_uncertain {
        assert!(
            during[k..]
                .iter()
                .all(|p| p.valid == 0 && p.status & status::UNCERTAIN != 0)
        );
    }
    // After the occlusion the markers take over again.
    let after: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.t_tick_ns > to + 300_000_000)
        .collect();
    assert!(
        after
            .iter()
            .filter(|p| p.valid == 1 && p.status & status::FULL_OPTICAL != 0)
            .count() as f64
            > 0.9 * after.len() as f64
    );
}
