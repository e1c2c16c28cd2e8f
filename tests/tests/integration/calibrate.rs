//! `posebus calibrate`: live collection from the simulator recovers its true X, Y and tip;
//! bad input is refused with exit code 2.

use std::time::Duration;

use posebus_tests::{Namespace, Proc, Watchdog};
use serde_json::Value;

/// The default deployment with the pointer moving as `trajectory`, no occlusions, and the
/// devices played directly by the simulator.
fn deployment(trajectory: &str, extra: &str) -> String {
    let text = posebus_config::DEFAULT_DEPLOYMENT.replace(
        "trajectory = \"eight-shaped\"\nperiod_s = 8\namplitude_mm = 100",
        &format!("trajectory = \"{trajectory}\"\n{extra}"),
    );
    let start = text.find("# Every 10 s: one marker hidden").unwrap();
    let end = text.find("[[robot_loops]]").unwrap();
    posebus_tests::direct(&format!("{}{}", &text[..start], &text[end..]))
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn translation(m: &[f64]) -> [f64; 3] {
    [m[3], m[7], m[11]]
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// Angle of the rotation part of a row-major matrix, degrees.
fn angle_deg(m: &[f64]) -> f64 {
    let trace = m[0] + m[5] + m[10];
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn live_hand_eye_stations_from_the_simulator_recover_its_x_and_y() {
    let _watchdog = Watchdog::start("live hand-eye", Duration::from_secs(150));
    let ns = Namespace::new("handeye");
    let config = ns.file(
        "stations.toml",
        &deployment("stations", "period_s = 2\namplitude_mm = 60")
            .replace("rotation_amplitude_deg = 15", "rotation_amplitude_deg = 35"),
    );
    let out = ns.file("calibration.toml", "");
    let mut sim = ns.spawn("posebus-sim", &["--config", config.to_str().unwrap()]);
    let mut calibrate = ns.live_hand_eye(&config, &out);
    let status = calibrate
        .wait_timeout(Duration::from_secs(120))
        .expect("calibration ends");
    assert!(status.success(), "{}", calibrate.stderr());
    let summary: Value = serde_json::from_str(calibrate.stdout().trim()).unwrap();
    for key in [
        "x",
        "y",
        "rms_mm",
        "rms_deg",
        "stations_used",
        "stations_rejected",
    ] {
        assert!(!summary[key].is_null(), "{key} missing in {summary}");
    }
    let (x, y) = (numbers(&summary["x"]), numbers(&summary["y"]));
    // The simulator's truth: the coil at (0, 20, -10) in the tool, the field generator at
    // (0, 0, -1200) in the optical frame, both unrotated.
    assert!(
        distance(translation(&x), [0.0, 20.0, -10.0]) < 1.0 && angle_deg(&x) < 0.5,
        "X {x:?}"
    );
    assert!(
        distance(translation(&y), [0.0, 0.0, -1200.0]) < 2.0 && angle_deg(&y) < 0.5,
        "Y {y:?}"
    );
    assert_eq!(
        summary["stations_used"].as_u64().unwrap() + summary["stations_rejected"].as_u64().unwrap(),
        10
    );
    // The file the fusion loads, and the input saved for a re-run that gives the same result.
    let file: toml::Table = std::fs::read_to_string(&out).unwrap().parse().unwrap();
    assert_eq!(file["tool"].as_str(), Some("pointer"));
    let pairs = out.with_extension("pairs.json");
    let again = ns.file("again.toml", "");
    let mut rerun = ns.spawn(
        "posebus",
        &[
            "calibrate",
            "hand-eye",
            "--pairs",
            pairs.to_str().unwrap(),
            "--out",
            again.to_str().unwrap(),
        ],
    );
    assert!(
        rerun
            .wait_timeout(Duration::from_secs(30))
            .unwrap()
            .success(),
        "{}",
        rerun.stderr()
    );
    let rerun_summary: Value = serde_json::from_str(rerun.stdout().trim()).unwrap();
    // Live stations are solved in their saved form: a re-run gives the very same result.
    for key in ["x", "y"] {
        assert_eq!(
            numbers(&rerun_summary[key]),
            numbers(&summary[key]),
            "{key}"
        );
    }
    assert!(sim.terminate().success());
}

#[test]
fn live_pivot_poses_from_the_simulator_recover_its_tip() {
    let _watchdog = Watchdog::start("live pivot", Duration::from_secs(120));
    let ns = Namespace::new("pivot");
    let config = ns.file(
        "pivot.toml",
        &deployment("pivot", "period_s = 6\ntip_mm = [0, -100, 0]")
            .replace("rotation_amplitude_deg = 15", "rotation_amplitude_deg = 35"),
    );
    let out = ns.file("pivot.json", "");
    let mut sim = ns.spawn("posebus-sim", &["--config", config.to_str().unwrap()]);
    let mut calibrate = ns.spawn(
        "posebus",
        &[
            "calibrate",
            "pivot",
            "--live",
            "--tool",
            "pointer",
            "--stations",
            "60",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--timeout",
            "90",
        ],
    );
    assert!(
        calibrate
            .wait_timeout(Duration::from_secs(100))
            .expect("pivot ends")
            .success(),
        "{}",
        calibrate.stderr()
    );
    let summary: Value = serde_json::from_str(calibrate.stdout().trim()).unwrap();
    let tip = numbers(&summary["tip_mm"]);
    let pivot = numbers(&summary["pivot_mm"]);
    assert!(
        distance([tip[0], tip[1], tip[2]], [0.0, -100.0, 0.0]) < 1.0,
        "tip {tip:?}"
    );
    assert!(
        distance([pivot[0], pivot[1], pivot[2]], [0.0, 0.0, -1500.0]) < 1.0,
        "pivot {pivot:?}"
    );
    assert!(summary["rms_mm"].as_f64().unwrap() < 1.0);
    assert!(
        out.with_extension("poses.json").exists(),
        "input saved beside the result"
    );
    assert!(sim.terminate().success());
}

#[test]
fn bad_calibration_input_is_refused_with_exit_code_2_and_advice() {
    let ns = Namespace::new("badcal");
    let identity = "[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]";
    let scaled = "[2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]";
    let cases = [
        (
            format!(
                "{{\"pairs\": [{{\"a\": {identity}, \"b\": {identity}}}, {{\"a\": {scaled}, \"b\": {identity}}}]}}"
            ),
            "station 1: a is not a rigid transform",
        ),
        (
            format!("{{\"pairs\": [{{\"a\": {identity}, \"b\": {identity}}}]}}"),
            "at least 3",
        ),
        ("{\"pairs\": [".to_string(), "pairs.json:1:"),
        (
            format!("{{\"pairs\": [{{\"a\": [1, 2], \"b\": {identity}}}]}}"),
            "not 16",
        ),
    ];
    for (contents, expected) in cases {
        let pairs = ns.file("pairs.json", &contents);
        let out = ns.file("out.toml", "");
        let mut command = ns.command("posebus");
        command.args([
            "calibrate",
            "hand-eye",
            "--pairs",
            pairs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let mut proc = Proc::spawn("posebus calibrate", command);
        let status = proc.wait_timeout(Duration::from_secs(20)).unwrap();
        assert_eq!(status.code(), Some(2), "{contents}: {}", proc.stderr());
        assert!(
            proc.stderr().contains(expected),
            "{expected:?} not in {}",
            proc.stderr()
        );
    }
}

#[test]
fn the_fusion_refuses_an_inconsistent_calibration_file_at_start() {
    let ns = Namespace::new("calfile");
    let sheared = "[1, 0.3, 0, 0, 0, 1, 0, 20, 0, 0, 1, -10, 0, 0, 0, 1]";
    let identity = "[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, -1200, 0, 0, 0, 1]";
    let good_x = "[1, 0, 0, 0, 0, 1, 0, 20, 0, 0, 1, -10, 0, 0, 0, 1]";
    let calibration = |x: &str| {
        format!(
            "tool = \"pointer\"\nx = {x}\ny = {identity}\nrms_mm = 0.5\nrms_deg = 0.2\nstations_used = 12\nstations_rejected = 0\n"
        )
    };
    let inline = posebus_config::DEFAULT_DEPLOYMENT;
    let start = inline
        .find("tool_from_coil = { position_mm = [0.2")
        .unwrap();
    let end = inline[start..].find("em_sigma_mm").unwrap() + start;
    let with_file = format!(
        "{}file = \"{}\"\n{}",
        &inline[..start],
        ns.prefix.clone() + "calibration.toml",
        &inline[end..]
    );
    let config = ns.file("deployment.toml", &with_file);
    ns.file("calibration.toml", &calibration(good_x));
    let mut check = ns.spawn("posebus", &["check", "--config", config.to_str().unwrap()]);
    assert!(
        check
            .wait_timeout(Duration::from_secs(20))
            .unwrap()
            .success(),
        "{}",
        check.stderr()
    );
    ns.file("calibration.toml", &calibration(sheared));
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config.to_str().unwrap()]);
    let status = fusion
        .wait_timeout(Duration::from_secs(20))
        .expect("the fusion refuses to start");
    assert_eq!(status.code(), Some(2));
    assert!(
        fusion.stderr().contains("x is not a rigid transform"),
        "{}",
        fusion.stderr()
    );
}

/// PLUS's public configuration for this recording (`PlusDeviceSet_fCal_Sim_RecordPhantomLandmarks.xml`
/// of PlusLibData): the stylus tip in the stylus frame (its `StylusTipToStylus` translation)
/// and the eight landmarks of the fCal 2.0 phantom, mm.
const EIGHT_LANDMARK_TIP: &str = "108.565,7.77385,2.5389";
const FCAL_2_LANDMARKS: [[f64; 3]; 8] = [
    [104.3, 5.0, 20.0],
    [104.3, 45.0, 20.0],
    [104.3, 45.0, 0.0],
    [104.3, -5.0, 0.0],
    [-34.3, 45.0, 15.0],
    [-34.3, -5.0, 20.0],
    [-34.3, -5.0, 0.0],
    [-34.3, 45.0, 0.0],
];

#[test]
fn landmark_registration_of_plus_real_eight_landmark_recording() {
    let _watchdog = Watchdog::start("register landmarks", Duration::from_secs(60));
    let recording = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/plus/EightLandmarkPointsTrackedForPhantomRegistration.igs.mha");
    if !recording.exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI needs the shared data: {} is not there",
            recording.display()
        );
        eprintln!("SKIPPED: {} is not there", recording.display());
        return;
    }
    let ns = Namespace::new("landmarks");
    let points = |landmarks: &[[f64; 3]]| {
        let points: Vec<Value> = landmarks
            .iter()
            .enumerate()
            .map(|(k, p)| serde_json::json!({"name": format!("#{}", k + 1), "position_mm": p}))
            .collect();
        serde_json::json!({ "points": points }).to_string()
    };
    let model = ns.file("fcal2.json", &points(&FCAL_2_LANDMARKS));
    let registration = ns.path("registration.toml");
    let register = |model: &std::path::Path, extra: &[&str]| {
        let out = ns
            .command("posebus")
            .args(["register", "landmarks", "--recording"])
            .arg(&recording)
            .args([
                "--tool",
                "StylusToTracker",
                "--relative-to",
                "ReferenceToTracker",
            ])
            .args(["--tip", EIGHT_LANDMARK_TIP, "--model-points"])
            .arg(model)
            .args(extra)
            .output()
            .expect("posebus register landmarks");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, stdout, stderr) = register(
        &model,
        &[
            "--target",
            "35,20,10",
            "--out",
            registration.to_str().unwrap(),
        ],
    );
    assert_eq!(code, Some(0), "{stderr}");
    let r: Value = serde_json::from_str(&stdout).expect("JSON");
    // Found here: ten holds (the stylus at rest before and after, and the eight landmarks
    // in the phantom's order, about 5 s each), the rest skipped; FRE 0.31 mm, every
    // residual under 0.5 mm; the phantom at (22.5, -39.8, 25.5) mm in the reference's
    // frame, turned 90 degrees about its -y axis.
    assert_eq!(r["landmarks_found"], 8, "{r}");
    assert_eq!(r["holds_found"], 10, "{r}");
    let fre = r["fre_mm"].as_f64().unwrap();
    assert!(fre > 0.05 && fre < 1.0, "{r}");
    for residual in r["residuals_mm"].as_array().unwrap() {
        assert!(residual.as_f64().unwrap() < 1.0, "{r}");
    }
    let names: Vec<&str> = (r["landmarks"].as_array().unwrap().iter())
        .map(|l| l["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["#1", "#2", "#3", "#4", "#5", "#6", "#7", "#8"]);
    let position: Vec<f64> = (r["reference_from_model"]["position_mm"]
        .as_array()
        .unwrap()
        .iter())
    .map(|v| v.as_f64().unwrap())
    .collect();
    let found = nalgebra::Vector3::new(position[0], position[1], position[2]);
    assert!(
        (found - nalgebra::Vector3::new(22.5, -39.8, 25.5)).norm() < 1.0,
        "{r}"
    );
    let q: Vec<f64> = (r["reference_from_model"]["orientation_wxyz"]
        .as_array()
        .unwrap()
        .iter())
    .map(|v| v.as_f64().unwrap())
    .collect();
    let rotation = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[0], q[1], q[2], q[3],
    ));
    let expected = nalgebra::UnitQuaternion::from_scaled_axis(
        -nalgebra::Vector3::y() * std::f64::consts::FRAC_PI_2,
    );
    assert!(rotation.angle_to(&expected).to_degrees() < 2.0, "{r}");
    // The TRE at the phantom's centre is below the FRE-implied localization error.
    let tre = r["target"]["tre_mm"].as_f64().unwrap();
    assert!(tre > 0.0 && tre < r["fle_mm"].as_f64().unwrap(), "{r}");
    // The file it wrote loads.
    let file = posebus_config::registration_file::RegistrationFile::load(&registration)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(file.landmarks, 8);
    // Touched in another order than the file lists them: found with --match any only.
    let mut shuffled = FCAL_2_LANDMARKS;
    shuffled.swap(0, 6);
    let shuffled = ns.file("shuffled.json", &points(&shuffled));
    let (code, _, stderr) = register(&shuffled, &[]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("no assignment"), "{stderr}");
    let (code, stdout, stderr) = register(&shuffled, &["--match", "any"]);
    assert_eq!(code, Some(0), "{stderr}");
    let any: Value = serde_json::from_str(&stdout).unwrap();
    assert!(
        (any["fre_mm"].as_f64().unwrap() - fre).abs() < 1e-9,
        "{any}"
    );
    // Degenerate models and bad files are refused with the reason.
    let line = ns.file(
        "line.json",
        &points(&[
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [20.0, 0.0, 0.0],
            [30.0, 0.0, 0.0],
        ]),
    );
    let (code, _, stderr) = register(&line, &[]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("collinear"), "{stderr}");
    let two = ns.file("two.json", &points(&FCAL_2_LANDMARKS[..2]));
    let (code, _, stderr) = register(&two, &[]);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("at least three"), "{stderr}");
    let garbage = ns.file("garbage.json", "{\"points\": [{\"name\": 3}]}");
    let (code, _, stderr) = register(&garbage, &[]);
    assert_eq!(code, Some(2), "{stderr}");
}
