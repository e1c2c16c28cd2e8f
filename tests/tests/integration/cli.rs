//! The `posebus` command line: up, echo, list, and configuration errors.

use std::time::{Duration, Instant};

use posebus_shm_schema::{FusedPose, status};
use posebus_tests::{Namespace, Proc, Watchdog, wait_until};
use posebus_transport::Subscriber;

#[test]
fn up_runs_the_default_deployment_prints_status_and_exits_zero() {
    let _watchdog = Watchdog::start("posebus up", Duration::from_secs(90));
    let ns = Namespace::new("up");
    let mut up = ns.spawn("posebus", &["up", "--duration", "5"]);
    let status = up
        .wait_timeout(Duration::from_secs(60))
        .expect("posebus up ends by itself");
    let stdout = up.stdout();
    assert!(
        status.success(),
        "exit {status}; stdout:\n{stdout}\nstderr:\n{}",
        up.stderr()
    );
    assert!(
        stdout.starts_with("posebus up: <embedded default deployment>: started sim"),
        "{stdout}"
    );
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with('[')).collect();
    assert!(lines.len() >= 3, "status lines:\n{stdout}");
    let last = lines.last().unwrap();
    for part in [
        "optical",
        "em",
        "pointer",
        "Hz",
        "fusion streaming",
        "robot-loop streaming",
    ] {
        assert!(last.contains(part), "{part:?} missing in {last:?}");
    }
    // The children printed their summaries when they were stopped.
    assert!(stdout.contains("\"process\":\"fusion\""), "{stdout}");
    assert!(stdout.contains("\"process\":\"robot-loop\""), "{stdout}");
}

#[test]
fn malformed_or_unknown_configuration_exits_2_naming_file_line_and_column() {
    let ns = Namespace::new("badcfg");
    let syntax = ns.file(
        "syntax.toml",
        "[engine]\nrate_hz = 1000\nvalid_for_ms = = 3\n",
    );
    let unknown = ns.file("unknown.toml", "[engine]\nrate_hz = 1000\nrat = 3\n");
    for (binary, args) in [
        ("posebus", vec!["up"]),
        ("posebus", vec!["check"]),
        ("posebus-fusion", vec![]),
        ("posebus-sim", vec![]),
        ("posebus-robot-loop", vec![]),
        ("posebus-ndi", vec![]),
        ("posebus-us", vec![]),
        ("posebus-display", vec!["--headless"]),
        ("posebus", vec!["monitor"]),
        ("posebus", vec!["igtl"]),
        ("posebus", vec!["fuse-offline", "in.mcap", "-o", "out.mcap"]),
    ] {
        for (file, expected) in [(&syntax, ":3:16"), (&unknown, ":3:1: unknown field `rat`")] {
            let mut command = ns.command(binary);
            command.args(&args).arg("--config").arg(file);
            let mut proc = Proc::spawn(binary, command);
            let status = proc.wait_timeout(Duration::from_secs(20)).expect("exits");
            assert_eq!(
                status.code(),
                Some(2),
                "{binary} {args:?} with {}: {}",
                file.display(),
                proc.stderr()
            );
            let wanted = format!("{}{expected}", file.display());
            assert!(
                proc.stderr().contains(&wanted),
                "{binary}: {wanted:?} not in {:?}",
                proc.stderr()
            );
        }
    }
}

#[test]
fn echo_prints_fused_poses_as_json_lines_and_list_shows_services_and_dead_nodes() {
    let _watchdog = Watchdog::start("echo and list", Duration::from_secs(90));
    let ns = Namespace::new("echo");
    let config = ns.file("direct.toml", &posebus_tests::direct_default_deployment());
    let config = config.to_str().unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);

    let mut echo = ns.spawn(
        "posebus",
        &["echo", "posebus/fused/pointer", "--count", "5", "--json"],
    );
    let status = echo
        .wait_timeout(Duration::from_secs(30))
        .expect("echo --count ends");
    assert!(status.success(), "{}", echo.stderr());
    let lines: Vec<serde_json::Value> = echo
        .stdout()
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(lines.len(), 5);
    for line in &lines {
        assert_eq!(line["tool"], "pointer");
        assert_eq!(line["position_mm"].as_array().unwrap().len(), 3);
        assert_eq!(line["orientation_wxyz"].as_array().unwrap().len(), 4);
        assert!(line["seq"].is_u64() && line["t_ns"].is_u64() && line["valid"].is_boolean());
        assert!(line["status"].as_array().is_some());
        assert!(line["age_ms"].is_number() || !line["valid"].as_bool().unwrap());
    }
    let seqs: Vec<u64> = lines.iter().map(|l| l["seq"].as_u64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]));

    let mut echo_text = ns.spawn(
        "posebus",
        &["echo", "posebus/optical/frames", "--count", "2"],
    );
    assert!(
        echo_text
            .wait_timeout(Duration::from_secs(30))
            .expect("ends")
            .success()
    );
    assert_eq!(echo_text.stdout().lines().count(), 2);

    let list = |ns: &Namespace| {
        let mut p = ns.spawn("posebus", &["list"]);
        assert!(
            p.wait_timeout(Duration::from_secs(20))
                .expect("list ends")
                .success(),
            "{}",
            p.stderr()
        );
        p.stdout()
    };
    let listed = list(&ns);
    for service in [
        "posebus/optical/frames",
        "posebus/em/frames",
        "posebus/fused/pointer",
        "posebus/engine/stats",
        "posebus/health/sim",
    ] {
        assert!(listed.contains(service), "{service} not listed:\n{listed}");
    }
    assert!(listed.contains("posebus.FusedPose.v4"), "{listed}");
    assert!(!listed.contains("DEAD"), "{listed}");

    sim.kill9();
    let listed = list(&ns);
    assert!(
        listed.contains("DEAD"),
        "a killed process shows as dead:\n{listed}"
    );
    let mut cleanup = ns.spawn("posebus", &["list", "--cleanup"]);
    assert!(
        cleanup
            .wait_timeout(Duration::from_secs(20))
            .unwrap()
            .success()
    );
    assert!(
        wait_until(Duration::from_secs(5), || !list(&ns).contains("DEAD")),
        "dead node not cleaned up"
    );
    assert!(fusion.terminate().success());
}

#[test]
fn evaluate_occlusion_writes_results_report_and_plots() {
    let _watchdog = Watchdog::start("posebus evaluate", Duration::from_secs(120));
    let ns = Namespace::new("eval");
    let out = ns.path("evaluation");
    let _ = std::fs::remove_dir_all(&out);
    let mut evaluate = ns.spawn(
        "posebus",
        &[
            "evaluate",
            "occlusion",
            "--quick",
            "--seed",
            "3",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let status = evaluate
        .wait_timeout(Duration::from_secs(100))
        .expect("evaluate ends");
    assert!(status.success(), "{}", evaluate.stderr());
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let classes = [
        "arcs",
        "circles",
        "curve_lines",
        "straight_lines",
        "eight_shaped",
        "random",
        "rectangles",
        "sinusoids",
        "overall",
    ];
    for class in classes {
        for (window, lags) in [("9", 9), ("19", 19)] {
            for hidden in ["1", "2", "3"] {
                for algorithm in ["SF", "NSF", "EM"] {
                    let cell = &results["classes"][class][window][hidden][algorithm];
                    for key in ["rmse_mm", "rmse_deg", "ci95_mm", "ci95_deg"] {
                        let values = cell[key].as_array().unwrap_or_else(|| {
                            panic!("{class}.{window}.{hidden}.{algorithm}.{key}")
                        });
                        assert_eq!(values.len(), lags);
                        assert!(
                            values
                                .iter()
                                .all(|v| v.as_f64().is_some_and(|v| v.is_finite() && v >= 0.0))
                        );
                    }
                }
            }
        }
    }
    // Through a full 19-sample occlusion, EM aiding keeps the error bounded; optical alone drifts.
    let overall = &results["classes"]["overall"]["19"]["3"];
    let last = |alg: &str| {
        overall[alg]["rmse_mm"]
            .as_array()
            .unwrap()
            .last()
            .unwrap()
            .as_f64()
            .unwrap()
    };
    assert!(
        last("SF") < 2.0 && last("NSF") > 5.0 * last("SF"),
        "SF {} NSF {}",
        last("SF"),
        last("NSF")
    );
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("| trajectory | 1 hidden SF | 1 hidden NSF | 2 hidden SF |"),
        "{report}"
    );
    assert!(report.contains("| **overall** |"));
    for class in classes {
        let png = std::fs::read(out.join("plots").join(format!("{class}_w9.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn evaluate_imu_compares_ots_imu_with_nsf_sf_and_cv_and_writes_plots() {
    let _watchdog = Watchdog::start("posebus evaluate imu", Duration::from_secs(150));
    let ns = Namespace::new("evalimu");
    let out = ns.path("evaluation-imu");
    let _ = std::fs::remove_dir_all(&out);
    let mut evaluate = ns.spawn(
        "posebus",
        &[
            "evaluate",
            "imu",
            "--quick",
            "--seed",
            "2",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let status = evaluate
        .wait_timeout(Duration::from_secs(140))
        .expect("evaluate ends");
    assert!(status.success(), "{}", evaluate.stderr());
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let figure = |case: &str, method: &str, key: &str| {
        results["cases"][case][method][key]
            .as_f64()
            .unwrap_or_else(|| panic!("cases.{case}.{method}.{key} in {results}"))
    };
    let cases = [
        "occlusion_0.5s",
        "occlusion_1s",
        "occlusion_2s",
        "between_frames",
        "sudden_motion",
    ];
    for case in cases {
        for method in ["ots_imu", "nsf", "sf", "cv"] {
            for key in ["rmse_mm", "rmse_deg", "max_mm", "max_deg"] {
                let v = figure(case, method, key);
                assert!(v.is_finite() && v >= 0.0, "{case}.{method}.{key} = {v}");
            }
        }
    }
    // Through full occlusions the IMU keeps the pose where optical-only filtering and
    // extrapolation drift: bounds from runs of seeds 1 to 8, the mount known to 0.2 degrees
    // and 0.5 mm (OTS+IMU 1.1 to 2.5 mm RMS over 1 s and 4.9 to 9.0 mm over 2 s; NSF and
    // extrapolation at least 7.9 times as far), with room for others.
    for (case, bound_mm) in [("occlusion_1s", 5.0), ("occlusion_2s", 15.0)] {
        let imu = figure(case, "ots_imu", "rmse_mm");
        assert!(imu < bound_mm, "{case}: OTS+IMU {imu} mm");
        for other in ["nsf", "cv"] {
            let o = figure(case, other, "rmse_mm");
            assert!(o > 3.0 * imu, "{case}: {other} {o} mm, OTS+IMU {imu} mm");
        }
    }
    // Between frames the IMU-propagated output is closer to the truth than the optical
    // filters' constant-velocity prediction.
    assert!(
        figure("between_frames", "ots_imu", "rmse_mm") < figure("between_frames", "nsf", "rmse_mm")
    );
    // A sudden motion is seen sooner: the IMU measures the acceleration at once.
    for method in ["ots_imu", "nsf", "sf", "cv"] {
        assert!(figure("sudden_motion", method, "detect_ms") >= 0.0);
    }
    assert!(
        figure("sudden_motion", "ots_imu", "detect_ms")
            < figure("sudden_motion", "nsf", "detect_ms"),
        "{results}"
    );
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for case in cases {
        assert!(report.contains(&format!("## {case}")), "{report}");
    }
    for png in [
        "occlusion_0_5s",
        "occlusion_1s",
        "occlusion_2s",
        "sudden_motion",
    ] {
        let bytes = std::fs::read(out.join("plots").join(format!("{png}.png"))).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
    std::fs::remove_dir_all(&out).ok();
}

/// The pid `posebus up` printed for `process` on its first line.
fn started_pid(stdout: &str, process: &str) -> Option<libc::pid_t> {
    let line = stdout.lines().next()?;
    let at = line.find(&format!(" {process} (pid "))? + process.len() + 7;
    line[at..].split(')').next()?.parse().ok()
}

/// Supervision: under `posebus up`, a driver killed with SIGKILL and one stopped with
/// SIGSTOP (hung: its health reports stop) are restarted, the pose turns valid again, and
/// the deployment runs to its end and exits 0.
#[test]
fn up_restarts_a_killed_and_a_hung_driver_and_exits_zero() {
    let _watchdog = Watchdog::start("posebus up supervision", Duration::from_secs(150));
    let ns = Namespace::new("upsup");
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut up = ns.spawn("posebus", &["up", "--duration", "40"]);
    let valid_since = |fused: &mut Subscriber<FusedPose>, after: Instant| {
        let mut valid_at = None;
        let found = wait_until(Duration::from_secs(20), || {
            while let Some(p) = fused.receive().unwrap() {
                if p.valid == 1 && p.status & status::FULL_OPTICAL != 0 && valid_at.is_none() {
                    valid_at = Some(Instant::now());
                }
            }
            valid_at.is_some()
        });
        found.then(|| valid_at.unwrap().duration_since(after))
    };
    assert!(
        valid_since(&mut fused, Instant::now()).is_some(),
        "never valid; stderr:\n{}",
        up.stderr()
    );
    let stdout = up.stdout();
    let optical = started_pid(&stdout, "ndi-optical").expect("optical driver pid");
    let em = started_pid(&stdout, "ndi-em").expect("EM driver pid");

    // SIGKILL of the optical driver: restarted, and optical poses come back.
    unsafe { libc::kill(optical, libc::SIGKILL) };
    let killed = Instant::now();
    std::thread::sleep(Duration::from_millis(500));
    while fused.receive().unwrap().is_some() {}
    let recovered = valid_since(&mut fused, killed).expect("valid again after the kill");
    // SIGSTOP of the EM driver: noticed as hung, killed and restarted.
    unsafe { libc::kill(em, libc::SIGSTOP) };
    let stopped = Instant::now();
    assert!(
        wait_until(Duration::from_secs(20), || up
            .stderr()
            .contains("ndi-em is hung")),
        "the stopped EM driver was not noticed; stderr:\n{}",
        up.stderr()
    );
    assert!(
        wait_until(Duration::from_secs(20), || up
            .stderr()
            .contains("ndi-em restarted")),
        "the hung EM driver was not restarted; stderr:\n{}",
        up.stderr()
    );
    let noticed = stopped.elapsed();
    eprintln!(
        "supervision: optical driver killed -> optical pose valid again after {:.2} s; EM \
         driver stopped -> killed and restarted after {:.2} s",
        recovered.as_secs_f64(),
        noticed.as_secs_f64()
    );
    let status = up
        .wait_timeout(Duration::from_secs(60))
        .expect("posebus up ends by itself");
    assert!(status.success(), "exit {status}; stderr:\n{}", up.stderr());
    assert!(
        up.stdout().contains("ndi-optical streaming (restarted 1)"),
        "the status line does not show the restart:\n{}",
        up.stdout()
    );
}

/// `posebus check` refuses a tool whose typed markers disagree with its tool definition's,
/// printing both geometries, and accepts the tool when the markers are left to the file.
#[test]
fn posebus_check_refuses_markers_that_disagree_with_the_rom() {
    let ns = Namespace::new("checkrom");
    let rom = posebus_tests::ndi::rom("8700340.rom");
    let tool = |markers: &str| {
        format!(
            "[[devices]]\nname = \"optical\"\nkind = \"optical\"\ndriver = \"sim\"\n\n[[tools]]\nname = \"reference\"\noptical_device = \"optical\"\nrom = \"{rom}\"\n{markers}\n[scene]\n"
        )
    };
    let wrong = ns.file(
        "wrong.toml",
        &tool("markers_mm = [[0, 0, 0], [0, 0, 50], [0, 25, 100], [0, -25, 125]]\n"),
    );
    let mut check = ns.spawn("posebus", &["check", "--config", wrong.to_str().unwrap()]);
    let status = check.wait_timeout(Duration::from_secs(20)).expect("exits");
    assert_eq!(status.code(), Some(2), "{}", check.stderr());
    for expected in [
        "markers_mm [[0, 0, 0], [0, 0, 50], [0, 25, 100], [0, -25, 125]] disagree with the markers of",
        "8700340.rom [[0, 0, 0], [0, 0, 50], [0, 25, 100], [0, -25, 135]]",
    ] {
        assert!(
            check.stderr().contains(expected),
            "{expected:?} not in {}",
            check.stderr()
        );
    }
    let from_file = ns.file("from-file.toml", &tool(""));
    let mut check = ns.spawn(
        "posebus",
        &["check", "--config", from_file.to_str().unwrap()],
    );
    let status = check.wait_timeout(Duration::from_secs(20)).expect("exits");
    assert!(status.success(), "{}", check.stderr());
}

#[test]
fn evaluate_occlusion_and_imu_run_on_a_posebus_recording_with_the_optical_pose_as_reference() {
    let _watchdog = Watchdog::start("posebus evaluate --recording", Duration::from_secs(120));
    let ns = Namespace::new("evalrec");
    let config = ns.file(
        "deployment.toml",
        &posebus_tests::direct_default_deployment(),
    );
    let recording = ns.path("trackers.mcap");
    let mut sim = ns.spawn("posebus-sim", &["--config", config.to_str().unwrap()]);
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
            "16",
        ],
    );
    let recorded = record.wait_timeout(Duration::from_secs(50));
    assert!(recorded.is_some_and(|s| s.success()), "{}", record.stderr());
    assert!(sim.terminate().success(), "{}", sim.stderr());
    let evaluate = |experiment: &str, extra: &[&str]| {
        let out_dir = ns.path(&format!("evaluation-{experiment}"));
        let out = ns
            .command("posebus")
            .args(["evaluate", experiment, "--recording"])
            .arg(&recording)
            .arg("--config")
            .arg(&config)
            .args(extra)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .expect("posebus evaluate");
        let results = std::fs::read_to_string(out_dir.join("results.json"))
            .ok()
            .map(|text| serde_json::from_str::<serde_json::Value>(&text).expect("JSON"));
        let report = std::fs::read_to_string(out_dir.join("report.md")).unwrap_or_default();
        let plots = std::fs::read_dir(out_dir.join("plots")).map_or(0, |d| d.count());
        let _ = std::fs::remove_dir_all(&out_dir);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
            results,
            report,
            plots,
        )
    };
    let (code, stderr, occlusion, report, plots) = evaluate("occlusion", &["--tool", "pointer"]);
    assert_eq!(code, Some(0), "{stderr}");
    let occlusion = occlusion.expect("results.json");
    let figure = |results: &serde_json::Value, case: &str, method: &str| {
        results["cases"][case][method]["rmse_mm"]
            .as_f64()
            .unwrap_or_else(|| panic!("cases.{case}.{method}.rmse_mm in {results}"))
    };
    // The thesis' cases: windows of 0.9 and 1.9 s hiding 1 to all 4 of the pointer's markers.
    for length in ["0.9s", "1.9s"] {
        for hidden in 1..=4 {
            let case = format!("occlusion_{length}_hidden_{hidden}");
            assert!(
                occlusion["cases"][&case]["windows"].as_u64() >= Some(1),
                "{case}: {occlusion}"
            );
            for method in ["SF", "NSF", "EM"] {
                let v = figure(&occlusion, &case, method);
                assert!(v.is_finite() && v > 0.0, "{case}.{method} = {v}");
            }
            assert!(report.contains(&format!("## {case}")), "{report}");
        }
        // With every marker hidden, the EM-aided filter keeps the pose (the thesis' result)
        // where the optical-only filter drifts.
        let all = format!("occlusion_{length}_hidden_4");
        assert!(
            figure(&occlusion, &all, "NSF") > 3.0 * figure(&occlusion, &all, "SF"),
            "{occlusion}"
        );
    }
    assert_eq!(plots, 8, "one plot per case");
    let (code, stderr, imu, _, _) = evaluate("imu", &["--tool", "pointer"]);
    assert_eq!(code, Some(0), "{stderr}");
    let imu = imu.expect("results.json");
    // The default deployment has no IMU: OTS+IMU is not run, and the results say why.
    assert!(imu["skipped"]["ots_imu"].is_string(), "{imu}");
    for case in ["occlusion_0.5s", "occlusion_1s", "occlusion_2s"] {
        assert!(
            figure(&imu, case, "nsf") > 3.0 * figure(&imu, case, "sf"),
            "{case}: {imu}"
        );
        assert!(figure(&imu, case, "cv").is_finite());
    }
    // Bad input: a tool the deployment lacks, a file that is no recording.
    let (code, stderr, ..) = evaluate("occlusion", &["--tool", "needle"]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("no optical tool \"needle\""), "{stderr}");
    let (code, stderr, ..) = evaluate("occlusion", &[]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("several optical tools (pointer, patient)"),
        "{stderr}"
    );
    std::fs::write(&recording, b"not a recording at all").unwrap();
    let (code, stderr, results, ..) = evaluate("occlusion", &["--tool", "pointer"]);
    let _ = std::fs::remove_file(&recording);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        results.is_none(),
        "nothing is written for a file that is no recording"
    );
}
