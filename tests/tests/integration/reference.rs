//! Navigation relative to a reference tool, live: the pointer's pose relative to the patient
//! reference stays put while the camera is moved, and `posebus echo --json` and the
//! OpenIGTLink server carry it (`pointerToReference`).

use std::time::Duration;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use posebus_shm_schema::services::SIM_TRUTH;
use posebus_shm_schema::{FusedPose, Pose, TruthFrame};
use posebus_tests::{Namespace, Watchdog, direct_default_deployment, free_port, wait_until};
use posebus_transport::Subscriber;

/// The default deployment, devices played directly, with a patient reference tool held
/// still beside the pointer, no occlusions, and the camera pushed by 45 mm and 3.2 degrees
/// over half a second from 4 s.
fn deployment() -> String {
    let mut file: toml::Table = direct_default_deployment().parse().unwrap();
    // The default's pointer is tracked relative to its patient reference, held still.
    let tools = file["tools"].as_array_mut().unwrap();
    assert_eq!(tools[1]["name"].as_str(), Some("patient"));
    let pointer = tools[0].as_table_mut().unwrap();
    assert_eq!(pointer["reference"].as_str(), Some("patient"));
    // Optical alone: the EM field generator stands in the room, so after the move the
    // fixed camera-to-generator calibration is wrong (what the generator's own markers fix).
    for key in [
        "em_device",
        "em_sensor",
        "em_calibration",
        "em_only_valid_ms",
    ] {
        pointer.remove(key);
    }
    let scene = file["scene"].as_table_mut().unwrap();
    scene.remove("occlusions");
    scene.insert(
        "camera_moves".into(),
        toml::Value::Array(vec![toml::Value::Table(
            "start_s = 4\nduration_s = 0.5\nposition_mm = [40, -20, 8]\nrotation_deg = [0, 3, 1.2]"
                .parse()
                .unwrap(),
        )]),
    );
    toml::to_string(&file).unwrap()
}

fn isometry(p: &Pose) -> Isometry3<f64> {
    let [w, x, y, z] = p.orientation_wxyz;
    Isometry3::from_parts(
        Translation3::from(Vector3::from(p.position_mm)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

#[test]
fn the_pose_relative_to_the_reference_holds_through_a_camera_move() {
    let _watchdog = Watchdog::start("reference tools", Duration::from_secs(120));
    let ns = Namespace::new("reference");
    let config = ns.file("reference.toml", &deployment());
    let config = config.to_str().unwrap();
    let node = ns.node("test");
    let mut fused: Subscriber<FusedPose> =
        Subscriber::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut truth_sub: Subscriber<TruthFrame> = Subscriber::open(&node, SIM_TRUTH, 1024).unwrap();
    let port = free_port();
    let port_arg = port.to_string();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let mut igtl = ns.spawn(
        "posebus",
        &["igtl", "--config", config, "--port", &port_arg],
    );
    let (mut poses, mut truth) = (Vec::new(), Vec::new());
    let mut drain = |poses: &mut Vec<FusedPose>, truth: &mut Vec<TruthFrame>| {
        while let Some(p) = fused.receive().unwrap() {
            poses.push(*p);
        }
        while let Some(t) = truth_sub.receive().unwrap() {
            truth.push(*t);
        }
    };
    // Until 3 s after the move began (the simulator's clock: its truth frames).
    let seen_for_s = |truth: &Vec<TruthFrame>| match (truth.first(), truth.last()) {
        (Some(a), Some(b)) => (b.stamp.t_meas_ns - a.stamp.t_meas_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let mut igtl_messages = Vec::new();
    let mut client = None;
    let done = wait_until(Duration::from_secs(60), || {
        drain(&mut poses, &mut truth);
        if client.is_none() && seen_for_s(&truth) > 1.0 {
            client = std::net::TcpStream::connect(("127.0.0.1", port)).ok();
            if let Some(c) = &client {
                c.set_read_timeout(Some(Duration::from_millis(200)))
                    .unwrap();
            }
        }
        if let Some(c) = &mut client {
            let mut buffer = [0u8; 65536];
            if let Ok(n) = std::io::Read::read(c, &mut buffer) {
                igtl_messages.extend_from_slice(&buffer[..n]);
            }
        }
        seen_for_s(&truth) > 8.0
    });
    let mut echo = ns.spawn(
        "posebus",
        &["echo", "posebus/fused/pointer", "--count", "3", "--json"],
    );
    let echoed = echo.wait_timeout(Duration::from_secs(20));
    let stopped = [igtl.terminate(), fusion.terminate(), sim.terminate()];
    // What was published after the last look (the OpenIGTLink client may have read it).
    drain(&mut poses, &mut truth);
    let logs = format!("fusion:\n{}\nsim:\n{}", fusion.stderr(), sim.stderr());
    assert!(done, "the scene did not run 8 s; {logs}");
    assert!(stopped.iter().all(|s| s.success()), "{stopped:?}; {logs}");

    // The truth: where the move happened (the still patient moves in the tracker frame).
    let patient_index = |t: &TruthFrame| {
        t.tools()
            .iter()
            .position(|tool| tool.name.as_str() == Some("patient"))
            .unwrap()
    };
    let patient_at = |t: &TruthFrame| isometry(&t.tools()[patient_index(t)].tracker_from_tool);
    let home = patient_at(&truth[0]);
    let moving: Vec<u64> = truth
        .iter()
        .filter(|t| (patient_at(t).translation.vector - home.translation.vector).norm() > 0.01)
        .map(|t| t.stamp.t_meas_ns)
        .collect();
    let move_start = *moving.first().expect("the camera moved");
    let moved_by =
        (patient_at(truth.last().unwrap()).translation.vector - home.translation.vector).norm();
    assert!(
        moved_by > 30.0,
        "the camera moved the patient by {moved_by} mm"
    );
    let true_relative = |t_ns: u64| {
        let t = truth
            .iter()
            .min_by_key(|t| t.stamp.t_meas_ns.abs_diff(t_ns))
            .filter(|t| t.stamp.t_meas_ns.abs_diff(t_ns) <= 1_000_000)?;
        let pointer = isometry(&t.tools()[0].tracker_from_tool);
        Some(patient_at(t).inverse() * pointer)
    };
    // Every pose from a second after the first valid one: relative to the patient, valid,
    // and near the true relative pose, before, during and after the move.
    let first_valid = poses
        .iter()
        .find(|p| p.reference.valid == 1)
        .map(|p| p.t_tick_ns);
    let first_valid = first_valid.expect("a valid reference-relative pose");
    let mut errors = [Vec::new(), Vec::new(), Vec::new()];
    let (mut predicted_variance, mut invalid) = (0.0, 0);
    for p in poses
        .iter()
        .filter(|p| p.t_tick_ns > first_valid + 1_000_000_000)
    {
        let r = &p.reference;
        assert_eq!(r.reference.as_str(), Some("patient"));
        if r.valid == 0 {
            invalid += 1;
            continue;
        }
        let Some(truth) = true_relative(p.t_pose_ns) else {
            continue;
        };
        let error =
            (isometry(&r.reference_from_tool).translation.vector - truth.translation.vector).norm();
        let phase = if p.t_pose_ns < move_start {
            0
        } else if p.t_pose_ns < move_start + 1_000_000_000 {
            1
        } else {
            2
        };
        errors[phase].push(error);
        predicted_variance += r.covariance[0] + r.covariance[7] + r.covariance[14];
    }
    let compared: usize = errors.iter().map(Vec::len).sum();
    let predicted = (predicted_variance / compared as f64).sqrt();
    let rms = |e: &Vec<f64>| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
    let max = |e: &Vec<f64>| e.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "reference_from_tool error: before the move RMS {:.3} mm ({} poses), in its first \
         second {:.3} mm (max {:.2}), after {:.3} mm (its covariance predicts {predicted:.3}); \
         the patient moved {moved_by:.1} mm in the tracker frame; {invalid} poses invalid",
        rms(&errors[0]),
        errors[0].len(),
        rms(&errors[1]),
        max(&errors[1]),
        rms(&errors[2]),
    );
    let counts = errors.each_ref().map(Vec::len);
    assert!(counts.iter().all(|&n| n > 300), "{counts:?} poses compared");
    assert!(
        invalid == 0,
        "{invalid} relative poses invalid with both tools in view"
    );
    // Before and after the move alike, consistent with the relative pose's own covariance
    // (the two tools' combined): the move leaves the relative pose where it was. The glide
    // (90 mm/s for both tools) adds the filters' lag, which differs between the moving
    // pointer and the still patient.
    let (before, during, after) = (rms(&errors[0]), rms(&errors[1]), rms(&errors[2]));
    assert!(
        before < 2.0 * predicted && after < 2.0 * predicted,
        "{before:.2} and {after:.2} mm against {predicted:.2}"
    );
    assert!(
        (after - before).abs() < 0.5 * predicted.max(before),
        "before {before:.2}, after {after:.2} mm"
    );
    assert!(during < 3.0 * predicted, "during the move {during:.2} mm");

    // posebus echo --json carries it.
    assert!(echoed.is_some_and(|s| s.success()), "{}", echo.stderr());
    let line: serde_json::Value =
        serde_json::from_str(echo.stdout().lines().last().unwrap()).unwrap();
    let r = &line["reference_from_tool"];
    assert_eq!(r["reference"], "patient", "{line}");
    assert!(
        r["position_mm"].as_array().is_some_and(|a| a.len() == 3),
        "{r}"
    );
    assert!(
        r["orientation_wxyz"]
            .as_array()
            .is_some_and(|a| a.len() == 4),
        "{r}"
    );
    assert!(r["valid"].is_boolean(), "{r}");

    // OpenIGTLink: TRANSFORM messages named pointerToReference, each one of the relative
    // poses the fusion published (to float precision).
    let mut decoder = posebus_igtl::Decoder::new(1 << 24);
    let mut rest = &igtl_messages[..];
    let mut to_reference = Vec::new();
    while !rest.is_empty() {
        let taken = decoder.push(rest);
        rest = &rest[taken..];
        while let Some(m) = decoder.next_message() {
            let m = m.expect("the server sends valid OpenIGTLink");
            if let (posebus_igtl::Body::Transform(t), "pointerToReference") =
                (&m.body, m.device_name.as_str())
            {
                to_reference.push(t.to_isometry());
            }
        }
        assert!(taken > 0 || rest.is_empty(), "decoder stuck");
    }
    assert!(
        to_reference.len() > 100,
        "{} pointerToReference transforms",
        to_reference.len()
    );
    let published: Vec<Vector3<f64>> = poses
        .iter()
        .filter(|p| p.reference.valid == 1)
        .map(|p| Vector3::from(p.reference.reference_from_tool.position_mm))
        .collect();
    let far: Vec<f64> = to_reference
        .iter()
        .map(|sent| {
            published
                .iter()
                .map(|p| (p - sent.translation.vector).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|d| *d > 0.01)
        .collect();
    assert!(
        far.is_empty(),
        "{} of {} pointerToReference transforms away from every pose: {far:?}; seqs {:?}",
        far.len(),
        to_reference.len(),
        (
            poses.first().map(|p| p.seq),
            poses.last().map(|p| p.seq),
            poses.len()
        )
    );
}

/// `posebus register landmarks --live`: the pointer visits stations (still for 1.8 s of
/// every 3 s) beside a still patient; the model's points are five of those stations' tips
/// in the patient's frame, moved by a known transform, and the registration finds it.
#[test]
fn live_landmark_registration_recovers_the_model_s_pose_in_the_reference_frame() {
    let _watchdog = Watchdog::start("live landmark registration", Duration::from_secs(120));
    let ns = Namespace::new("reglive");
    let mut file: toml::Table = deployment().parse().unwrap();
    file["scene"].as_table_mut().unwrap().remove("camera_moves");
    posebus_tests::visit_stations(&mut file, 3.0, 20.0);
    let text = toml::to_string(&file).unwrap();
    let config = ns.file("register.toml", &text);
    let config = config.to_str().unwrap();
    let deployment = posebus_config::Deployment::from_toml(&text, "register.toml").unwrap();
    let node = ns.node("test");
    let mut truth_sub: Subscriber<TruthFrame> = Subscriber::open(&node, SIM_TRUTH, 1024).unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    // The scene's clock: truth frame n is at n / truth_rate_hz (its device frame counter).
    let truth_rate_hz = deployment.scene.as_ref().unwrap().truth_rate_hz;
    let mut now_s = 0.0;
    let started = wait_until(Duration::from_secs(20), || {
        while let Some(t) = truth_sub.receive().unwrap() {
            now_s = t.stamp.device_frame as f64 / truth_rate_hz;
        }
        now_s > 1.0
    });
    assert!(started, "no truth; {}", sim.stderr());
    // Five whole stations after the next one begins, and one more either side (the holds
    // the model has no point for are skipped).
    let period = 3.0;
    let k0 = (now_s / period).floor() as u64 + 2;
    let stations: Vec<u64> = (k0..k0 + 5).collect();
    let duration = (k0 + 6) as f64 * period + 1.0 - now_s;
    let scene = posebus_scene::Scene::new(&deployment).unwrap();
    let tip = nalgebra::Point3::from(Vector3::from(deployment.tools[0].tip_mm.unwrap()));
    let patient_index = deployment
        .tools
        .iter()
        .position(|t| t.name == "patient")
        .unwrap();
    let model_from_reference = Isometry3::new(
        Vector3::new(-20.0, 35.0, 110.0),
        Vector3::new(0.1, -0.4, 0.9),
    );
    let points: Vec<serde_json::Value> = stations
        .iter()
        .map(|&k| {
            // The middle of station k's still part (the first 60 % of its period).
            let t = (k as f64 + 0.3) * period;
            let pointer = scene.truth(0, t).unwrap().tracker_from_tool;
            let patient = scene.truth(patient_index, t).unwrap().tracker_from_tool;
            let at = model_from_reference * (patient.inverse() * pointer * tip);
            serde_json::json!({"name": format!("station {k}"), "position_mm": [at.x, at.y, at.z]})
        })
        .collect();
    let model = ns.file(
        "model.json",
        &serde_json::json!({ "points": points }).to_string(),
    );
    let duration_arg = format!("{duration:.1}");
    let out = ns.path("registration.toml");
    let mut register = ns.spawn(
        "posebus",
        &[
            "register",
            "landmarks",
            "--live",
            "--config",
            config,
            "--tool",
            "pointer",
            "--duration",
            &duration_arg,
            "--model-points",
            model.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let status = register.wait_timeout(Duration::from_secs_f64(duration + 20.0));
    let stopped = [fusion.terminate(), sim.terminate()];
    assert!(
        status.is_some_and(|s| s.success()),
        "{status:?}: {}",
        register.stderr()
    );
    assert!(stopped.iter().all(|s| s.success()), "{stopped:?}");
    let found: serde_json::Value = serde_json::from_str(register.stdout().trim()).unwrap();
    eprintln!("live registration: {found}");

    assert_eq!(found["reference"], "patient");
    assert_eq!(found["landmarks_found"], 5, "{found}");
    eprintln!("stations {stations:?} from scene time {now_s:.2} s");
    let position: Vec<f64> =
        serde_json::from_value(found["reference_from_model"]["position_mm"].clone()).unwrap();
    let orientation: Vec<f64> =
        serde_json::from_value(found["reference_from_model"]["orientation_wxyz"].clone()).unwrap();
    let registered = isometry(&Pose {
        position_mm: [position[0], position[1], position[2]],
        orientation_wxyz: [
            orientation[0],
            orientation[1],
            orientation[2],
            orientation[3],
        ],
    });
    let truth = model_from_reference.inverse();
    // Five landmarks touched with the tip 100 mm from the markers (0.3 mm marker noise,
    // averaged over each 1.8 s hold): within a millimetre and half a degree.
    let offset = (registered.translation.vector - truth.translation.vector).norm();
    let angle = registered.rotation.angle_to(&truth.rotation).to_degrees();
    eprintln!(
        "live registration: {offset:.3} mm and {angle:.3} degrees from the model's true pose"
    );
    assert!(
        offset < 1.0 && angle < 0.5,
        "{offset:.3} mm, {angle:.3} deg off"
    );
    let fre = found["fre_mm"].as_f64().unwrap();
    assert!(fre < 1.0, "FRE {fre} mm");
    let written = std::fs::read_to_string(&out).unwrap();
    assert!(written.contains("patient"), "{written}");
}

#[test]
fn live_registration_refuses_a_tool_without_a_reference_or_a_tip() {
    let ns = Namespace::new("reglivebad");
    let model = ns.file(
        "model.json",
        r#"{"points": [{"name": "a", "position_mm": [0, 0, 0]}]}"#,
    );
    let run = |config: &std::path::Path| {
        let out = ns
            .command("posebus")
            .args(["register", "landmarks", "--live", "--tool", "pointer"])
            .arg("--config")
            .arg(config)
            .arg("--model-points")
            .arg(&model)
            .args(["--duration", "1"])
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    // A pointer that names no reference.
    let mut file: toml::Table = direct_default_deployment().parse().unwrap();
    file["tools"].as_array_mut().unwrap()[0]
        .as_table_mut()
        .unwrap()
        .remove("reference");
    let (code, stderr) = run(&ns.file("plain.toml", &toml::to_string(&file).unwrap()));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("has no reference tool"), "{stderr}");
    // With a reference but no tip.
    let mut file: toml::Table = deployment().parse().unwrap();
    file["tools"].as_array_mut().unwrap()[0]
        .as_table_mut()
        .unwrap()
        .remove("tip_mm");
    let (code, stderr) = run(&ns.file("notip.toml", &toml::to_string(&file).unwrap()));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("has no tip_mm"), "{stderr}");
}
