//! `posebus-display --headless`: started before the pipeline it says it is waiting; with
//! the simulated scene running it draws the tool where its fused pose projects in each of
//! the three views; once the pose source is killed the tool is shown STALE (red banner,
//! grey ring) and never again in the tracked colour.
//!
//! The scene holds the tool still (no motion, no occlusion) at a point away from the
//! volume's centre, so that the drawing can be compared with the fused pose the test reads
//! itself. The snapshots are read back with OpenCV and checked pixel by pixel.

use std::path::Path;
use std::time::{Duration, Instant, SystemTime};

use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};
use opencv::core::{Mat, Vec3b};
use opencv::imgcodecs;
use opencv::prelude::*;
use posebus_client::PoseReader;
use posebus_config::Deployment;
use posebus_display::layout::{Layout, PixelRect, View};
use posebus_display::status::{Bgr, colours};
use posebus_shm_schema::FusedPose;
use posebus_tests::{Namespace, Watchdog, wait_until};

/// Where the still tool's origin sits (tracker frame, mm): off-centre on every axis.
const TOOL_AT_MM: [f64; 3] = [60.0, 40.0, -1420.0];
/// Tracked-colour pixels may lie this far from the projected tip: the disc (6 px), the axis
/// line (60 mm, under 45 px at this scale) and the name label beside the tip (about 80 px).
const DRAWING_REACH_PX: f64 = 100.0;

/// The default deployment, devices played by the simulator, the tool held still, without
/// the patient's image: the views show the tracker volume.
fn still_scene() -> String {
    let mut file: toml::Table = posebus_tests::direct_default_deployment().parse().unwrap();
    let tools = file["tools"].as_array_mut().unwrap();
    tools.retain(|t| t["name"].as_str() != Some("patient"));
    tools[0].as_table_mut().unwrap().remove("reference");
    let display = file["display"].as_table_mut().unwrap();
    for key in ["image", "registration", "window", "level"] {
        display.remove(key);
    }
    display.insert(
        "target_mm".into(),
        toml::Value::Array(vec![40.into(), (-60).into(), (-1480).into()]),
    );
    let scene = file["scene"].as_table_mut().unwrap();
    scene.remove("occlusions");
    scene.remove("phantom");
    scene["tools"]
        .as_array_mut()
        .unwrap()
        .retain(|t| t["tool"].as_str() != Some("patient"));
    let tool = scene["tools"].as_array_mut().unwrap()[0]
        .as_table_mut()
        .unwrap();
    tool.insert("amplitude_mm".into(), 0.into());
    tool.insert("rotation_amplitude_deg".into(), 0.into());
    tool.insert(
        "center_mm".into(),
        toml::Value::Array(TOOL_AT_MM.iter().map(|v| (*v).into()).collect()),
    );
    toml::to_string(&file).unwrap()
}

/// `posebus-display --headless`, rewriting `snapshot` every 0.25 s from 0.5 s on, printing
/// its summary when it stops.
fn headless_display(ns: &Namespace, config: &str, snapshot: &str) -> posebus_tests::Proc {
    ns.spawn(
        "posebus-display",
        &[
            "--config",
            config,
            "--headless",
            "--snapshot",
            snapshot,
            "--after",
            "0.5",
            "--every",
            "0.25",
            "--summary",
        ],
    )
}

struct Snapshot {
    image: Mat,
}

impl Snapshot {
    /// The snapshot file, if it exists and is newer than `since`.
    fn read(path: &Path, since: SystemTime) -> Option<Self> {
        let modified = std::fs::metadata(path).ok()?.modified().ok()?;
        if modified < since {
            return None;
        }
        let image = imgcodecs::imread(path.to_str()?, imgcodecs::IMREAD_COLOR).ok()?;
        (image.cols() == posebus_display::layout::CANVAS_WIDTH
            && image.rows() == posebus_display::layout::CANVAS_HEIGHT)
            .then_some(Self { image })
    }

    fn pixel(&self, x: i32, y: i32) -> Option<Bgr> {
        let v = self.image.at_2d::<Vec3b>(y, x).ok()?;
        Some(Bgr(v[0], v[1], v[2]))
    }

    /// The pixels of `area` with exactly `colour`.
    fn find(&self, area: PixelRect, colour: Bgr) -> Vec<(i32, i32)> {
        let mut found = Vec::new();
        for y in area.y..area.y + area.height {
            for x in area.x..area.x + area.width {
                if self.pixel(x, y) == Some(colour) {
                    found.push((x, y));
                }
            }
        }
        found
    }

    /// The share of `area` with exactly `colour`.
    fn share(&self, area: PixelRect, colour: Bgr) -> f64 {
        self.find(area, colour).len() as f64 / f64::from(area.width * area.height)
    }
}

fn near(points: &[(i32, i32)], at: [f64; 2], within_px: f64) -> usize {
    points
        .iter()
        .filter(|(x, y)| (f64::from(*x) - at[0]).hypot(f64::from(*y) - at[1]) <= within_px)
        .count()
}

/// The tip of the tool in the tracker frame, computed from its fused pose.
fn tip_of(pose: &FusedPose, tip_tool_mm: [f64; 3]) -> [f64; 3] {
    let [w, x, y, z] = pose.tracker_from_tool.orientation_wxyz;
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    let tip =
        rotation * Point3::from(tip_tool_mm) + Vector3::from(pose.tracker_from_tool.position_mm);
    tip.coords.into()
}

/// What a snapshot shows of the tool, judged against the tip where it should be.
#[derive(Debug)]
struct Seen {
    /// Per view: tracked-colour pixels within 3 px of the tip, and farther than the
    /// drawing reaches.
    tracked_at_tip: [usize; 3],
    tracked_astray: [usize; 3],
    tracked_total: usize,
    /// Per view: grey (not tracked) pixels within the ring around the tip.
    grey_ring: [usize; 3],
    banner_alert: f64,
    banner_waiting: f64,
}

/// Where a point lies inside a view's outline of the volume, by proportion (independent of
/// the display's projection): the horizontal axis to the right, the vertical one upwards.
fn within_outline(
    plot: PixelRect,
    view: View,
    (min, max): ([f64; 3], [f64; 3]),
    p: [f64; 3],
) -> [f64; 2] {
    let (h, v) = view.axes();
    let fraction = |k: usize| (p[k] - min[k]) / (max[k] - min[k]);
    [
        f64::from(plot.x) + fraction(h) * f64::from(plot.width),
        f64::from(plot.y + plot.height) - fraction(v) * f64::from(plot.height),
    ]
}

fn look(
    snapshot: &Snapshot,
    layout: &Layout,
    volume: ([f64; 3], [f64; 3]),
    tip_mm: [f64; 3],
) -> Seen {
    let mut seen = Seen {
        tracked_at_tip: [0; 3],
        tracked_astray: [0; 3],
        tracked_total: 0,
        grey_ring: [0; 3],
        banner_alert: snapshot.share(layout.banner, colours::ALERT),
        banner_waiting: snapshot.share(layout.banner, colours::WAITING),
    };
    for (i, view) in View::ALL.into_iter().enumerate() {
        let cell = layout.cell(view);
        let at = layout.project(view, tip_mm);
        let independent = within_outline(layout.plot(view), view, volume, tip_mm);
        assert!(
            (at[0] - independent[0]).abs() <= 1.5 && (at[1] - independent[1]).abs() <= 1.5,
            "{view:?}: the projection {at:?} is not where the volume's outline puts {tip_mm:?} ({independent:?})"
        );
        let tracked = snapshot.find(cell, colours::TRACKED);
        seen.tracked_at_tip[i] = near(&tracked, at, 3.0);
        seen.tracked_astray[i] = tracked.len() - near(&tracked, at, DRAWING_REACH_PX);
        seen.tracked_total += tracked.len();
        let grey = snapshot.find(cell, colours::NOT_TRACKED_TOOL);
        seen.grey_ring[i] = near(&grey, at, 12.0);
    }
    seen
}

#[test]
fn a_display_started_first_waits_then_draws_the_tool_where_it_projects_then_shows_it_stale() {
    let _watchdog = Watchdog::start("display", Duration::from_secs(180));
    let ns = Namespace::new("display");
    let text = still_scene();
    let deployment = Deployment::from_toml(&text, "still.toml").unwrap();
    let display = deployment.display.as_ref().unwrap();
    let layout = Layout::for_display(display);
    let volume = (display.volume_min_mm, display.volume_max_mm);
    let tip_tool_mm = deployment.tools[0].tip_mm.unwrap();
    let config = ns.file("still.toml", &text);
    let config = config.to_str().unwrap();
    let snapshot_path = ns.path("snapshot.png");
    let _ = std::fs::remove_file(&snapshot_path);
    let snapshot_arg = snapshot_path.to_str().unwrap();

    // 1. Started before the pipeline: it waits, and says so on screen and in its log.
    let started = SystemTime::now();
    let mut display = headless_display(&ns, config, snapshot_arg);
    let mut waiting = None;
    assert!(
        wait_until(Duration::from_secs(30), || {
            waiting = Snapshot::read(&snapshot_path, started);
            waiting.is_some()
        }),
        "no snapshot; stderr:\n{}",
        display.stderr()
    );
    let seen = look(
        waiting.as_ref().unwrap(),
        &layout,
        volume,
        tip_of_center(tip_tool_mm),
    );
    assert!(seen.banner_waiting > 0.5, "no waiting banner: {seen:?}");
    assert_eq!(seen.tracked_total, 0, "nothing is tracked yet: {seen:?}");
    assert!(
        wait_until(Duration::from_secs(5), || display
            .stderr()
            .contains("waiting for posebus/fused/pointer")),
        "the log does not say what the display waits for: {}",
        display.stderr()
    );

    // 2. The pipeline starts: the tool is drawn in the tracked colour at its projected tip
    // in every view, and nowhere else.
    let node = ns.node("test");
    // The test's deployment is simulated: accept its poses.
    let mut reader = PoseReader::open(&node, "pointer")
        .unwrap()
        .accepting(posebus_shm_schema::provenance::ALL);
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let _us = ns.spawn("posebus-us", &["--config", config]);
    let mut last = None;
    // The tool is still, but a vCPU stall can make a pose stale for a moment: wait for a
    // snapshot taken while it was tracked.
    let tracked = wait_until(Duration::from_secs(60), || {
        let Some(pose) = reader.latest_valid() else {
            return false;
        };
        let tip = tip_of(&pose.pose, tip_tool_mm);
        let Some(snapshot) = Snapshot::read(&snapshot_path, started) else {
            return false;
        };
        let seen = look(&snapshot, &layout, volume, tip);
        let ok = seen.tracked_at_tip.iter().all(|n| *n >= 9);
        last = Some((seen, tip));
        ok
    });
    let (seen, tip) = last.expect("a valid pose and a snapshot");
    assert!(
        tracked,
        "the tool is not drawn at its tip {tip:?}: {seen:?}; stderr:\n{}",
        display.stderr()
    );
    assert_eq!(seen.tracked_astray, [0; 3], "drawn elsewhere: {seen:?}");
    // The volume's outline is drawn where the layout says: the proportional check above
    // is made against what is on screen.
    let snapshot = Snapshot::read(&snapshot_path, started).unwrap();
    for view in View::ALL {
        let plot = layout.plot(view);
        let outline = PixelRect {
            x: plot.x - 1,
            y: plot.y - 1,
            width: plot.width + 3,
            height: 3,
        };
        assert!(
            snapshot.find(outline, colours::OUTLINE).len() > plot.width as usize / 2,
            "{view:?}: no outline along the plot's top edge"
        );
    }
    assert!(seen.tracked_total > 150, "{seen:?}");
    assert!(
        (tip[0] - TOOL_AT_MM[0]).abs() < 5.0 && (tip[1] - (TOOL_AT_MM[1] - 100.0)).abs() < 5.0,
        "the scene holds the tool where the test put it: {tip:?}"
    );

    // 3. The pose source dies: the display shows the tool STALE, grey, under a red banner,
    // and no longer in the tracked colour.
    sim.kill9();
    let killed = SystemTime::now();
    let mut last = None;
    let stale = wait_until(Duration::from_secs(30), || {
        let Some(snapshot) = Snapshot::read(&snapshot_path, killed) else {
            return false;
        };
        let seen = look(&snapshot, &layout, volume, tip);
        let ok = seen.banner_alert > 0.5 && seen.tracked_total == 0;
        last = Some(seen);
        ok
    });
    let seen = last.expect("a snapshot after the kill");
    assert!(stale, "not shown stale: {seen:?}");
    assert!(
        seen.grey_ring.iter().all(|n| *n >= 10),
        "no grey ring at the last pose: {seen:?}"
    );

    // 4. The fusion dies too: still stale (the last pose only ages), never tracked again.
    fusion.kill9();
    let killed = SystemTime::now() + Duration::from_millis(300);
    let deadline = Instant::now() + Duration::from_secs(30);
    let snapshot = loop {
        if let Some(s) = Snapshot::read(&snapshot_path, killed) {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "no snapshot after the fusion died"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let seen = look(&snapshot, &layout, volume, tip);
    assert!(
        seen.banner_alert > 0.5 && seen.tracked_total == 0,
        "{seen:?}"
    );

    assert!(display.terminate().success(), "{}", display.stderr());
    let summary: serde_json::Value = serde_json::from_str(display.stdout().trim()).unwrap();
    assert_eq!(summary["tools"][0]["state"], "STALE");
    assert!(summary["frames"].as_u64().unwrap() > 30, "{summary}");
    assert!(summary["snapshots"].as_u64().unwrap() >= 4, "{summary}");
    assert!(
        summary["video"]["frames_shown"].as_u64().unwrap() > 0,
        "the ultrasound image is shown: {summary}"
    );
}

/// Where the tip would be with the tool still at [`TOOL_AT_MM`] in its mean orientation
/// (for the check that nothing is drawn before any pose arrives).
fn tip_of_center(tip_tool_mm: [f64; 3]) -> [f64; 3] {
    let mut pose = FusedPose::EMPTY;
    pose.tracker_from_tool.position_mm = TOOL_AT_MM;
    tip_of(&pose, tip_tool_mm)
}

/// Where the pointer's tip is held in the image test, model frame, mm: in the phantom's rod,
/// which no plane through it shows symmetrically (a flipped or swapped axis shows).
const TIP_IN_MODEL_MM: [f64; 3] = [-55.0, 12.0, -20.0];
/// When the patient reference is hidden for good in the image test, s into the scene.
const REFERENCE_HIDDEN_AT_S: f64 = 12.0;

/// The default deployment (its phantom, patient reference and image), devices played by
/// the simulator, the pointer held still with its tip at the phantom's target, and the
/// patient reference hidden from [`REFERENCE_HIDDEN_AT_S`] on; the phantom's files in `ns`.
fn image_scene(ns: &Namespace) -> String {
    let mut file: toml::Table = posebus_tests::direct_default_deployment().parse().unwrap();
    let volume = ns.path("phantom.mha").to_str().unwrap().to_string();
    let registration = ns.path("registration.toml").to_str().unwrap().to_string();
    let display = file["display"].as_table_mut().unwrap();
    display.insert("image".into(), volume.clone().into());
    display.insert("registration".into(), registration.clone().into());
    let phantom = file["scene"]["phantom"].as_table_mut().unwrap();
    phantom.insert("volume".into(), volume.into());
    phantom.insert("registration".into(), registration.into());
    phantom.insert(
        "model_points".into(),
        ns.path("points.json").to_str().unwrap().into(),
    );
    let deployment = Deployment::from_toml(&toml::to_string(&file).unwrap(), "d.toml").unwrap();
    let phantom = deployment.scene.as_ref().unwrap().phantom.clone().unwrap();
    let patient = &deployment.scene.as_ref().unwrap().tools[1];
    assert_eq!(patient.tool, "patient");
    // Held without rotation: the tool frames are the tracker's axes.
    let model_to_reference = posebus_math::geometry::isometry_from_parts(
        &phantom.reference_from_model.position_mm,
        &phantom.reference_from_model.orientation_wxyz,
    );
    let tip_in_tracker =
        model_to_reference * Point3::from(TIP_IN_MODEL_MM) + Vector3::from(patient.center_mm);
    let tip_tool = deployment.tools[0].tip_mm.unwrap();
    let pointer_at = tip_in_tracker - Vector3::from(tip_tool);
    let scene = file["scene"].as_table_mut().unwrap();
    scene.insert(
        "occlusions".into(),
        toml::Value::Array(vec![toml::Value::Table(
            format!(
                "tool = \"patient\"\nstart_s = {REFERENCE_HIDDEN_AT_S}\nduration_s = 1000\nhidden = \"all\""
            )
            .parse()
            .unwrap(),
        )]),
    );
    let pointer = scene["tools"].as_array_mut().unwrap()[0]
        .as_table_mut()
        .unwrap();
    pointer.insert("amplitude_mm".into(), 0.into());
    pointer.insert("rotation_amplitude_deg".into(), 0.into());
    pointer.insert(
        "center_mm".into(),
        toml::Value::Array(pointer_at.iter().map(|v| (*v).into()).collect()),
    );
    toml::to_string(&file).unwrap()
}

/// The grey a value is shown with through the default deployment's window (800 wide,
/// centred on 200), as a display shows CT values: linear, clamped.
fn grey_of(value: f32) -> u8 {
    ((f64::from(value) - (200.0 - 400.0)) / 800.0 * 255.0)
        .clamp(0.0, 255.0)
        .round() as u8
}

/// The screen's directions in the model frame (LPS) for each view, radiological: the
/// patient's left to the right and anterior up in the axial view, superior up and left to
/// the right in the coronal one, anterior to the right and superior up in the sagittal one.
/// As a point of the screen frame `S = (x, z, -y)` the views' axes pick.
fn screen_of(p_model: Vector3<f64>) -> [f64; 3] {
    [p_model.x, p_model.z, -p_model.y]
}

#[test]
fn the_display_shows_the_tool_in_the_slices_of_the_patients_image_and_not_as_current_once_the_reference_is_lost()
 {
    use posebus_sim::phantom::grey_level;
    let _watchdog = Watchdog::start("display image", Duration::from_secs(180));
    let ns = Namespace::new("display-image");
    let text = image_scene(&ns);
    let config = ns.file("image.toml", &text);
    let config = config.to_str().unwrap();
    let deployment = Deployment::load(Path::new(config)).unwrap();
    let image = deployment.display.as_ref().unwrap().image.clone().unwrap();
    assert_eq!(
        image.volume,
        ns.path("phantom.mha"),
        "beside the deployment"
    );
    let tip_tool_mm = deployment.tools[0].tip_mm.unwrap();
    let snapshot_path = ns.path("image.png");
    let snapshot_arg = snapshot_path.to_str().unwrap();
    let started = SystemTime::now();
    let mut display = headless_display(&ns, config, snapshot_arg);
    // Before the simulator writes the phantom the display says what it waits for.
    assert!(
        wait_until(Duration::from_secs(30), || display
            .stderr()
            .contains("waiting for the image")),
        "{}",
        display.stderr()
    );
    let node = ns.node("test");
    let mut reader = PoseReader::open(&node, "pointer")
        .unwrap()
        .accepting(posebus_shm_schema::provenance::ALL);
    let _sim = ns.spawn("posebus-sim", &["--config", config]);
    let _fusion = ns.spawn("posebus-fusion", &["--config", config]);
    assert!(
        wait_until(Duration::from_secs(60), || display
            .stderr()
            .contains("image loaded")),
        "{}",
        display.stderr()
    );
    // What the simulator wrote, read independently of the display: the volume's box and
    // the registration the display places it with.
    let volume = posebus_seqfile::volume::Volume::read(&image.volume).unwrap();
    let registration =
        posebus_config::registration_file::RegistrationFile::load(&image.registration).unwrap();
    assert_eq!(registration.reference, "patient");
    let p = &registration.reference_from_model;
    let model_from_reference =
        posebus_math::geometry::isometry_from_parts(&p.position_mm, &p.orientation_wxyz).inverse();
    let (min, max) = volume.bounds_mm();
    let corners = (0..8).map(|c| {
        screen_of(Vector3::from_fn(|r, _| {
            if c & (1 << r) == 0 { min[r] } else { max[r] }
        }))
    });
    let (mut s_min, mut s_max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for corner in corners {
        for r in 0..3 {
            s_min[r] = s_min[r].min(corner[r]);
            s_max[r] = s_max[r].max(corner[r]);
        }
    }
    let layout = Layout::new(s_min, s_max);

    // The tip held in the target: the slices go through it, the tool is drawn at it.
    let mut last = String::new();
    let mut tip_seen = Vector3::zeros();
    let shown = wait_until(Duration::from_secs(60), || {
        let Some(pose) = reader.latest_valid() else {
            return false;
        };
        if !pose
            .pose
            .reference_valid_at(posebus_shm_schema::clock::now_ns())
        {
            return false;
        }
        let r = &pose.pose.reference.reference_from_tool;
        let tip_reference = {
            let [w, x, y, z] = r.orientation_wxyz;
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)) * Point3::from(tip_tool_mm)
                + Vector3::from(r.position_mm)
        };
        let tip_model = (model_from_reference * tip_reference).coords;
        let Some(snapshot) = Snapshot::read(&snapshot_path, started) else {
            return false;
        };
        let mut problems = Vec::new();
        for view in View::ALL {
            let plot = layout.plot(view);
            let pixel_of =
                |p: Vector3<f64>| within_outline(plot, view, (s_min, s_max), screen_of(p));
            let tip_px = pixel_of(tip_model);
            // The phantom's grey levels across the slice's plane, from the phantom's own
            // definition, where no edge lies within 2.5 mm (interpolation and the plane's
            // placement blur edges) and no drawing covers the image (the tool near its tip,
            // the target's marks in their own grey).
            let (a, b) = match view {
                View::Axial => (0, 1),
                View::Coronal => (0, 2),
                View::Sagittal => (1, 2),
            };
            let (mut compared, mut wrong) = (0, Vec::new());
            for u in 0..=60 {
                for w in 0..=60 {
                    let mut p = tip_model;
                    p[a] = min[a] + 3.0 + (max[a] - min[a] - 6.0) * f64::from(u) / 60.0;
                    p[b] = min[b] + 3.0 + (max[b] - min[b] - 6.0) * f64::from(w) / 60.0;
                    let level = grey_level(p);
                    let edge = (0..3).any(|axis| {
                        [-2.5, 2.5].iter().any(|d| {
                            let mut q = p;
                            q[axis] += d;
                            grey_level(q) != level
                        })
                    });
                    let px = pixel_of(p);
                    if edge || (px[0] - tip_px[0]).hypot(px[1] - tip_px[1]) < 40.0 {
                        continue;
                    }
                    let Some(c) = snapshot.pixel(px[0].floor() as i32, px[1].floor() as i32) else {
                        continue;
                    };
                    // The image is grey: other colours are drawings over it.
                    if c == colours::TARGET || c.0 != c.1 || c.1 != c.2 {
                        continue;
                    }
                    compared += 1;
                    let expected = grey_of(level);
                    if (i32::from(c.0) - i32::from(expected)).abs() > 4 {
                        wrong.push((p, expected, c));
                    }
                }
            }
            let tracked = near(
                &snapshot.find(layout.cell(view), colours::TRACKED),
                tip_px,
                3.0,
            );
            if compared < 2000 || !wrong.is_empty() || tracked < 9 {
                problems.push(format!(
                    "{view:?}: {} of {compared} points not the phantom's grey (first {:?}), \
                     {tracked} tracked pixels at the tip",
                    wrong.len(),
                    wrong.first()
                ));
            }
        }
        last = format!("tip {tip_model:?}: {problems:?}");
        tip_seen = tip_model;
        problems.is_empty()
    });
    assert!(shown, "{last}; stderr:\n{}", display.stderr());

    // The patient reference hidden: the pointer is still tracked, but its pose relative to
    // the patient is not current, and the image says so.
    let mut seen = String::new();
    let lost = wait_until(Duration::from_secs(60), || {
        let Some(snapshot) = Snapshot::read(
            &snapshot_path,
            SystemTime::now() - Duration::from_millis(300),
        ) else {
            return false;
        };
        let banner = snapshot.share(layout.banner, colours::ALERT);
        let tracked: usize = View::ALL
            .iter()
            .map(|v| snapshot.find(layout.cell(*v), colours::TRACKED).len())
            .sum();
        // A grey ring where the tip was last known relative to the patient.
        let grey: Vec<usize> = View::ALL
            .iter()
            .map(|v| {
                let tip_px =
                    within_outline(layout.plot(*v), *v, (s_min, s_max), screen_of(tip_seen));
                near(
                    &snapshot.find(layout.cell(*v), colours::NOT_TRACKED_TOOL),
                    tip_px,
                    12.0,
                )
            })
            .collect();
        seen = format!("banner {banner:.2}, {tracked} tracked pixels, grey {grey:?}");
        banner > 0.5 && tracked == 0 && grey.iter().all(|n| *n >= 10)
    });
    assert!(lost, "{seen}; stderr:\n{}", display.stderr());
    let pose = reader.latest().unwrap().pose;
    assert!(
        pose.is_valid_at(posebus_shm_schema::clock::now_ns()),
        "the pointer itself stays tracked"
    );
    assert!(display.terminate().success(), "{}", display.stderr());
}
