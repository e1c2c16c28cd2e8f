//! The thesis' chain through the EM field generator's own markers, live: after the camera
//! or the generator is moved, SF through the generator's live pose keeps its accuracy
//! through an occlusion, where SF with the fixed camera-to-generator calibration does not.

use std::time::Duration;

use posebus_shm_schema::services::SIM_TRUTH;
use posebus_shm_schema::{FusedPose, TruthFrame, status};
use posebus_tests::{Namespace, Watchdog, direct_default_deployment, summary_on_stop, wait_until};
use posebus_transport::Subscriber;

/// The EM field generator's optical tool: still, 150 mm above the field's origin (the scene
/// places the field 1.2 m in front of the camera), axes aligned with the field's.
const GENERATOR_MARKERS: &str = "[[0, 0, 0], [100, 0, 0], [0, 80, 0], [70, 60, 25]]";
/// Its filter's motion model: it rests (a small acceleration density averages its
/// markers' noise over longer; the default is the hand-held pointer's 300 mm/s^2, 30 deg/s^2).
const GENERATOR_ACCEL: f64 = 5.0;
const GENERATOR_ANGULAR: f64 = 0.5;

/// What is moved, over half a second from 3 s.
#[derive(Clone, Copy, PartialEq)]
enum Moved {
    Nothing,
    /// The camera: by 45 mm and 3.2 degrees.
    Camera,
    /// The field generator (with its tool): by 37 mm and 2.5 degrees, in its own frame.
    Generator,
}

/// The default deployment, devices played directly, with the generator's tool in view
/// throughout, the pointer hidden for a second from 6 s, and `moved` moved. With
/// `through_generator` the EM device names the generator's tool and the pointer's coil is
/// calibrated relative to it (within 0.5 mm and 0.1 degree, as the default's fixed
/// calibration is).
fn deployment(through_generator: bool, moved: Moved) -> String {
    let mut file: toml::Table = direct_default_deployment().parse().unwrap();
    let tools = file["tools"].as_array_mut().unwrap();
    tools.push(toml::Value::Table(
        format!(
            "name = \"generator\"\noptical_device = \"optical\"\nmarkers_mm = {GENERATOR_MARKERS}\n\
             process_accel_mm_s2 = {GENERATOR_ACCEL}\nprocess_angular_accel_deg_s2 = {GENERATOR_ANGULAR}"
        )
        .parse()
        .unwrap(),
    ));
    if through_generator {
        let calibration = tools[0]["em_calibration"].as_table_mut().unwrap();
        calibration.remove("optical_from_em");
        calibration.insert(
            "generator_from_em".into(),
            toml::Value::Table(
                "position_mm = [0.4, -150.3, -0.5]\norientation_wxyz = [0.999999, 0.0008, 0.0005, -0.0006]"
                    .parse()
                    .unwrap(),
            ),
        );
        for device in file["devices"].as_array_mut().unwrap() {
            let device = device.as_table_mut().unwrap();
            if device["name"].as_str() == Some("em") {
                device.insert("generator_tool".into(), "generator".into());
            }
        }
    }
    let scene = file["scene"].as_table_mut().unwrap();
    scene.insert(
        "occlusions".into(),
        toml::Value::Array(vec![toml::Value::Table(
            "tool = \"pointer\"\nstart_s = 6\nduration_s = 1\nhidden = \"all\""
                .parse()
                .unwrap(),
        )]),
    );
    scene["tools"]
        .as_array_mut()
        .unwrap()
        .push(toml::Value::Table(
            "tool = \"generator\"\ntrajectory = \"straight-lines\"\namplitude_mm = 0\n\
         rotation_amplitude_deg = 0\ncenter_mm = [0, 150, -1200]"
                .parse()
                .unwrap(),
        ));
    if moved == Moved::Generator {
        scene.insert(
            "generator_moves".into(),
            toml::Value::Array(vec![toml::Value::Table(
                "start_s = 3\nduration_s = 0.5\nposition_mm = [30, -20, 10]\nrotation_deg = [2, 0, 1.5]"
                    .parse()
                    .unwrap(),
            )]),
        );
    }
    if moved == Moved::Camera {
        scene.insert(
            "camera_moves".into(),
            toml::Value::Array(vec![toml::Value::Table(
                "start_s = 3\nduration_s = 0.5\nposition_mm = [40, -20, 8]\nrotation_deg = [0, 3, 1.2]"
                    .parse()
                    .unwrap(),
            )]),
        );
    }
    toml::to_string(&file).unwrap()
}

/// What one run shows of the pointer during its occlusion: the RMS and largest position
/// error against the truth (from 100 ms after the onset to its end), how many of those
/// poses were EM-aided, and the fusion's summary.
struct Occluded {
    rms_mm: f64,
    max_mm: f64,
    em_aided: usize,
    poses: usize,
    summary: serde_json::Value,
}

fn run(name: &str, through_generator: bool, moved: Moved) -> Occluded {
    let ns = Namespace::new(name);
    let config = ns.file("generator.toml", &deployment(through_generator, moved));
    let config = config.to_str().unwrap();
    let node = ns.node("test");
    let mut fused: Subscriber<FusedPose> =
        Subscriber::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut truth_sub: Subscriber<TruthFrame> = Subscriber::open(&node, SIM_TRUTH, 1024).unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let (mut poses, mut truth) = (Vec::new(), Vec::<TruthFrame>::new());
    // Until half a second after the occlusion (scene time: the truth's frame counter).
    let done = wait_until(Duration::from_secs(40), || {
        while let Some(p) = fused.receive().unwrap() {
            poses.push(*p);
        }
        while let Some(t) = truth_sub.receive().unwrap() {
            truth.push(*t);
        }
        truth.last().is_some_and(|t| t.stamp.device_frame > 7_500)
    });
    let summary = summary_on_stop(&mut fusion);
    assert!(sim.terminate().success(), "{}", sim.stderr());
    assert!(done, "the scene did not reach 7.5 s; {}", fusion.stderr());
    let hidden: Vec<u64> = truth
        .iter()
        .filter(|t| t.tools()[0].hidden_markers != 0)
        .map(|t| t.stamp.t_meas_ns)
        .collect();
    let (from, to) = (hidden[0] + 100_000_000, *hidden.last().unwrap());
    let mut errors = Vec::new();
    let mut em_aided = 0;
    let during: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.t_pose_ns > from && p.t_pose_ns < to)
        .collect();
    for p in &during {
        if p.status & status::EM_AIDED != 0 && p.valid == 1 {
            em_aided += 1;
        }
        let Some(t) = truth
            .iter()
            .min_by_key(|t| t.stamp.t_meas_ns.abs_diff(p.t_pose_ns))
            .filter(|t| t.stamp.t_meas_ns.abs_diff(p.t_pose_ns) <= 1_000_000)
        else {
            continue;
        };
        let tool = &t.tools()[0];
        let dt = (p.t_pose_ns as f64 - t.stamp.t_meas_ns as f64) * 1e-9;
        let error: f64 = (0..3)
            .map(|k| {
                let truth_k = tool.tracker_from_tool.position_mm[k] + tool.velocity_mm_s[k] * dt;
                (p.tracker_from_tool.position_mm[k] - truth_k).powi(2)
            })
            .sum::<f64>()
            .sqrt();
        errors.push(error);
    }
    assert!(
        errors.len() > 500,
        "{} occluded poses compared",
        errors.len()
    );
    Occluded {
        rms_mm: (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt(),
        max_mm: errors.iter().copied().fold(0.0, f64::max),
        em_aided,
        poses: during.len(),
        summary,
    }
}

#[test]
fn sf_through_the_generator_s_markers_keeps_its_accuracy_after_the_camera_or_generator_moves() {
    let _watchdog = Watchdog::start("generator chain", Duration::from_secs(240));
    let runs = [
        ("no move", Moved::Nothing, "genstill"),
        (
            "the camera moved 46 mm and 3.2 degrees",
            Moved::Camera,
            "gencam",
        ),
        (
            "the generator moved 37 mm and 2.5 degrees",
            Moved::Generator,
            "gengen",
        ),
    ]
    .map(|(what, moved, name)| {
        let fixed = run(&format!("{name}fixed"), false, moved);
        let through = run(&format!("{name}live"), true, moved);
        (what, fixed, through)
    });
    for (what, fixed, through) in &runs {
        eprintln!(
            "SF through a 1 s occlusion, position error RMS (max), {what}: fixed Y {:.2} mm \
             ({:.2}), Y through the generator's markers {:.2} mm ({:.2})",
            fixed.rms_mm, fixed.max_mm, through.rms_mm, through.max_mm,
        );
    }
    let static_fixed = &runs[0].1;
    for (what, fixed, through) in &runs {
        for run in [fixed, through] {
            assert!(
                run.em_aided as f64 > 0.95 * run.poses as f64,
                "{what}: {} of {} occluded poses EM-aided and valid",
                run.em_aided,
                run.poses
            );
        }
        // Through the generator, every EM frame was placed (its tool is never hidden) but
        // those before its first optical frames.
        let unplaced = through.summary["tools"][0]["em_without_generator"].as_u64();
        assert!(
            unplaced.is_some_and(|n| n < 5),
            "{what}: {}",
            through.summary
        );
        // The generator chain stays at the static accuracy, moved or not.
        assert!(
            through.rms_mm < 1.5 * static_fixed.rms_mm + 0.5,
            "{what}: through the generator {:.2} mm against {:.2} static",
            through.rms_mm,
            static_fixed.rms_mm
        );
    }
    // The fixed calibration, wrong after either move (the discrepancy learnt before the
    // occlusion absorbs it only near where the tool was), does not.
    for (what, fixed, through) in &runs[1..] {
        assert!(
            fixed.rms_mm > 2.0 * through.rms_mm,
            "{what}: the fixed calibration {:.2} mm, through the generator {:.2}",
            fixed.rms_mm,
            through.rms_mm
        );
    }
}

/// `posebus calibrate hand-eye --live` on a coil whose EM device names the generator's
/// tool: the stations' optical poses are taken relative to that tool, so Y is the EM frame
/// in the generator tool's frame (the simulator's: 150 mm below it, unrotated), written with
/// `y_relative_to`, and a deployment loads the file for that coil.
#[test]
fn live_hand_eye_through_the_generator_s_markers_finds_the_em_frame_in_its_tool() {
    let _watchdog = Watchdog::start("generator hand-eye", Duration::from_secs(150));
    let ns = Namespace::new("genhandeye");
    let mut file: toml::Table = deployment(true, Moved::Nothing).parse().unwrap();
    file["scene"].as_table_mut().unwrap().remove("occlusions");
    posebus_tests::visit_stations(&mut file, 2.0, 35.0);
    let text = toml::to_string(&file).unwrap();
    let config = ns.file("stations.toml", &text);
    let out = ns.path("calibration.toml");
    let mut sim = ns.spawn("posebus-sim", &["--config", config.to_str().unwrap()]);
    let mut calibrate = ns.live_hand_eye(&config, &out);
    let status = calibrate.wait_timeout(Duration::from_secs(120));
    assert!(sim.terminate().success());
    assert!(
        status.is_some_and(|s| s.success()),
        "{}",
        calibrate.stderr()
    );
    let summary: serde_json::Value = serde_json::from_str(calibrate.stdout().trim()).unwrap();
    eprintln!("hand-eye through the generator: {summary}");
    assert_eq!(summary["y_relative_to"], "generator", "{summary}");
    let y: Vec<f64> = serde_json::from_value(summary["y"].clone()).unwrap();
    let offset = ((y[3] - 0.0).powi(2) + (y[7] + 150.0).powi(2) + (y[11] - 0.0).powi(2)).sqrt();
    let angle = ((y[0] + y[5] + y[10] - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    assert!(
        offset < 2.0 && angle < 0.5,
        "Y {offset:.2} mm, {angle:.2} deg off: {y:?}"
    );
    // The deployment takes the file for the coil, relative to the generator's tool.
    file["tools"].as_array_mut().unwrap()[0]
        .as_table_mut()
        .unwrap()
        .insert(
            "em_calibration".into(),
            toml::Value::Table(
                format!("file = {:?}", out.to_str().unwrap())
                    .parse()
                    .unwrap(),
            ),
        );
    let with_file = toml::to_string(&file).unwrap();
    let d = posebus_config::Deployment::from_toml(&with_file, "with-file.toml").unwrap();
    let calibration = d.tools[0]
        .em
        .as_ref()
        .unwrap()
        .calibration
        .as_ref()
        .unwrap();
    assert!(calibration.generator_relative);
    // Without the generator tool on the EM device, the same file is refused.
    let without = with_file.replace("generator_tool = \"generator\"\n", "");
    let err = posebus_config::Deployment::from_toml(&without, "without.toml")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("relative to the field generator's tool"),
        "{err}"
    );
}
