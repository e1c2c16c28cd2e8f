//! The live simulated pipeline: simulator -> fusion -> robot loop, as real processes.

use std::time::{Duration, Instant};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use posebus_shm_schema::services::{self, ENGINE_STATS, SIM_TRUTH};
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, OpticalFrame, STATE_DIM, TruthFrame, status,
};
use posebus_tests::{Namespace, Proc, ReferenceLoop, Watchdog, wait_until};
use posebus_transport::Subscriber;

const PERIOD_NS: u64 = 1_000_000;

fn quaternion(q: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The true pose of the first tool at `t_ns`, interpolated between 1 kHz truth samples.
fn truth_at(
    truth: &[(u64, Vector3<f64>, UnitQuaternion<f64>)],
    t_ns: u64,
) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
    let after = truth.partition_point(|(t, _, _)| *t < t_ns);
    if after == 0 || after >= truth.len() {
        return None;
    }
    let (t0, p0, q0) = truth[after - 1];
    let (t1, p1, q1) = truth[after];
    let w = (t_ns - t0) as f64 / (t1 - t0) as f64;
    Some((p0 + (p1 - p0) * w, q0.slerp(&q1, w)))
}

/// The NDI drivers of the default deployment's two emulated trackers.
fn ndi_drivers(ns: &Namespace) -> [Proc; 2] {
    ["optical", "em"].map(|device| ns.spawn("posebus-ndi", &["--device", device]))
}

#[test]
fn simulated_pipeline_delivers_fresh_accurate_poses_at_the_configured_rate() {
    let _watchdog = Watchdog::start("pipeline test", Duration::from_secs(120));
    let ns = Namespace::new("pipe");
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut truth_sub = Subscriber::<TruthFrame>::open(&node, SIM_TRUTH, 1024).unwrap();
    let mut stats_sub = Subscriber::<EngineStats>::open(&node, ENGINE_STATS, 16).unwrap();

    // The default deployment: emulated Polaris and Aurora, read by the real NDI drivers.
    let mut sim = ns.spawn("posebus-sim", &[]);
    let _drivers = ndi_drivers(&ns);
    let mut fusion = ns.spawn("posebus-fusion", &[]);
    let mut robot = ns.spawn("posebus-robot-loop", &[]);
    let first_valid = wait_until(Duration::from_secs(20), || {
        std::iter::from_fn(|| fused.receive().unwrap().map(|p| p.valid)).any(|v| v == 1)
    });
    assert!(
        first_valid,
        "no valid pose within 20 s; fusion stderr:\n{}",
        fusion.stderr()
    );
    while truth_sub.receive().unwrap().is_some() {}

    // Measure for 5 s while a bare reference loop shows what this machine allows.
    let reference = ReferenceLoop::start();
    let mut poses: Vec<FusedPose> = Vec::new();
    let mut truth = Vec::new();
    let lost_before = fused.counters().lost;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
        while let Some(p) = fused.receive().unwrap() {
            poses.push(*p);
        }
        while let Some(frame) = truth_sub.receive().unwrap() {
            let tool = &frame.tools()[0];
            truth.push((
                frame.stamp.t_meas_ns,
                Vector3::from(tool.tracker_from_tool.position_mm),
                quaternion(&tool.tracker_from_tool.orientation_wxyz),
            ));
        }
    }
    let machine_share = reference.finish();
    let mut stats = None;
    assert!(wait_until(Duration::from_secs(2), || {
        while let Some(s) = stats_sub.receive().unwrap() {
            stats = Some(*s);
        }
        stats.is_some()
    }));
    let stats = stats.unwrap();

    // Sequence continuity at the output: no pose lost between the engine and this reader.
    assert_eq!(
        fused.counters().lost,
        lost_before,
        "fused poses lost in transit"
    );
    // Emulated devices read by the real drivers: the poses say so.
    assert!(
        poses
            .iter()
            .all(|p| p.provenance == posebus_shm_schema::provenance::EMULATED),
        "provenance {:?}",
        poses
            .iter()
            .map(|p| p.provenance)
            .collect::<std::collections::BTreeSet<_>>()
    );
    for pair in poses.windows(2) {
        assert_eq!(
            pair[1].seq,
            pair[0].seq + 1,
            "sequence gap at the fusion output"
        );
        assert!(
            pair[1].t_tick_ns > pair[0].t_tick_ns,
            "two outputs with one stamp"
        );
        assert_eq!(
            (pair[1].t_tick_ns - pair[0].t_tick_ns) % PERIOD_NS,
            0,
            "ticks off the period grid"
        );
    }

    // Rate: every period of the window is a pose or a skipped period, and the engine runs as
    // many periods as a bare deadline loop manages on this machine in the same window.
    let span_periods = (poses.last().unwrap().t_tick_ns - poses[0].t_tick_ns) / PERIOD_NS + 1;
    let rate_share = poses.len() as f64 / span_periods as f64;
    assert!(
        rate_share >= 0.9 * machine_share,
        "fusion ran {:.1}% of its periods, a bare loop {:.1}% (stats: {} ticks, {} skipped)",
        100.0 * rate_share,
        100.0 * machine_share,
        stats.ticks,
        stats.skipped_periods
    );
    let rate_hz = poses.len() as f64 / (span_periods as f64 * PERIOD_NS as f64 * 1e-9);
    assert!(rate_hz <= 1000.5, "more poses than ticks: {rate_hz} Hz");
    eprintln!(
        "fusion output: {rate_hz:.1} Hz ({:.1}% of periods; reference loop {:.1}%)",
        100.0 * rate_share,
        100.0 * machine_share
    );

    // Accuracy against the ground truth, judged against the pose's own covariance.
    let (mut pos_sq, mut rot_sq, mut pos_var, mut rot_var, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for p in poses
        .iter()
        .filter(|p| p.status & status::FULL_OPTICAL != 0 && p.valid == 1)
    {
        let Some((true_p, true_q)) = truth_at(&truth, p.t_pose_ns) else {
            continue;
        };
        pos_sq += (Vector3::from(p.tracker_from_tool.position_mm) - true_p).norm_squared();
        rot_sq += true_q
            .angle_to(&quaternion(&p.tracker_from_tool.orientation_wxyz))
            .powi(2);
        pos_var += (0..3).map(|i| p.covariance[i * STATE_DIM + i]).sum::<f64>();
        rot_var += (6..9).map(|i| p.covariance[i * STATE_DIM + i]).sum::<f64>();
        n += 1;
    }
    // The default scene shows every marker for 8.7 s of every 10 s.
    assert!(
        2 * n > poses.len(),
        "only {n} full-optical poses of {} to compare",
        poses.len()
    );
    let (pos_rms, rot_rms) = ((pos_sq / n as f64).sqrt(), (rot_sq / n as f64).sqrt());
    let (pos_pred, rot_pred) = ((pos_var / n as f64).sqrt(), (rot_var / n as f64).sqrt());
    eprintln!(
        "error vs truth: {pos_rms:.3} mm RMS (predicted {pos_pred:.3}), {:.3} deg (predicted {:.3})",
        rot_rms.to_degrees(),
        rot_pred.to_degrees()
    );
    assert!(pos_rms < 1.0, "position error {pos_rms} mm RMS");
    // The process noise is tuned for the thesis' faster hand motions, so for this slow
    // figure eight the covariance predicted over a frame's age (serial transfer, polling)
    // is conservative: within a factor of 3 either way.
    assert!(
        pos_rms < 2.0 * pos_pred && pos_rms > pos_pred / 3.0,
        "position error {pos_rms} inconsistent with predicted {pos_pred}"
    );
    assert!(
        rot_rms < 2.0 * rot_pred && rot_rms > rot_pred / 3.0,
        "rotation error {rot_rms} inconsistent with predicted {rot_pred}"
    );

    // The robot loop read valid poses and reports its receive latency.
    assert!(
        robot.terminate().success(),
        "robot loop stderr:\n{}",
        robot.stderr()
    );
    let summary: serde_json::Value =
        serde_json::from_str(robot.stdout().trim()).expect("robot loop JSON summary");
    // It ran at the fusion's rate for longer than the window the test measured.
    assert!(
        summary["reads"]["valid"].as_u64().unwrap() as f64 > 0.5 * poses.len() as f64,
        "{} poses in the window; {summary}",
        poses.len()
    );
    assert!(
        summary["receive_latency_ns"]["p50"].as_u64().is_some(),
        "{summary}"
    );
    assert!(fusion.terminate().success());
    assert!(sim.terminate().success());
}

#[test]
fn the_live_pipeline_reports_em_aided_poses_during_a_simulated_occlusion() {
    let _watchdog = Watchdog::start("EM-aided test", Duration::from_secs(120));
    let ns = Namespace::new("emaid");
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut truth_sub = Subscriber::<TruthFrame>::open(&node, SIM_TRUTH, 1024).unwrap();
    let mut optical_sub =
        Subscriber::<OpticalFrame>::open(&node, &services::device_frames("optical"), 128).unwrap();
    let mut em_sub =
        Subscriber::<EmFrame>::open(&node, &services::device_frames("em"), 128).unwrap();
    let mut sim = ns.spawn("posebus-sim", &[]);
    let _drivers = ndi_drivers(&ns);
    let mut fusion = ns.spawn("posebus-fusion", &[]);
    // The default scene hides marker 3 from 4 s to 5 s, and every marker from 7 s to 7.3 s.
    let (mut poses, mut hidden) = (Vec::new(), Vec::new());
    // (t_meas, t_publish, visible markers of the pointer) and (t_meas, t_publish).
    let (mut optical, mut em) = (Vec::new(), Vec::new());
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(12)
        && hidden.last().is_none_or(|&(t, _)| {
            t < hidden
                .first()
                .map_or(u64::MAX, |&(t0, _)| t0 + 8_600_000_000)
        })
    {
        std::thread::sleep(Duration::from_millis(20));
        while let Some(p) = fused.receive().unwrap() {
            poses.push(*p);
        }
        while let Some(frame) = truth_sub.receive().unwrap() {
            hidden.push((frame.stamp.t_meas_ns, frame.tools()[0].hidden_markers));
        }
        while let Some(frame) = optical_sub.receive().unwrap() {
            let visible = frame.tools().first().map_or(0, |t| t.marker_visible);
            optical.push((frame.stamp.t_meas_ns, frame.stamp.t_publish_ns, visible));
        }
        while let Some(frame) = em_sub.receive().unwrap() {
            em.push((frame.stamp.t_meas_ns, frame.stamp.t_publish_ns));
        }
    }
    let span = |mask: u32| {
        let inside: Vec<u64> = hidden
            .iter()
            .filter(|(_, m)| *m == mask)
            .map(|(t, _)| *t)
            .collect();
        (
            *inside.first().expect("occlusion seen"),
            *inside.last().unwrap(),
        )
    };
    for (mask, markers) in [(0b1000, 3), (0b1111, 0)] {
        let (from, to) = span(mask);
        // A pose can be EM-aided once the fusion holds an optical frame showing the
        // occlusion and an EM frame measured after it: from the later of their publish
        // times (a stalled vCPU can hold either back for a long part of the 300 ms full
        // occlusion, so a fixed margin after its onset does not do).
        let (occluded_meas, occluded_published) = optical
            .iter()
            .find(|&&(t, _, visible)| t >= from && t <= to && visible & mask == 0)
            .map(|&(t, published, _)| (t, published))
            .unwrap_or_else(|| panic!("no optical frame with {mask:#b} hidden"));
        let em_published = em
            .iter()
            .find(|&&(t, _)| t >= occluded_meas)
            .map(|&(_, published)| published)
            .expect("an EM frame measured after the occluded optical frame");
        let ready = occluded_published.max(em_published);
        let during: Vec<&FusedPose> = poses
            .iter()
            .filter(|p| p.t_tick_ns > ready && p.t_tick_ns <= to)
            .collect();
        assert!(
            during.len() >= 20,
            "{} poses during the occlusion {mask:#b} after its optical and EM frames \
             were published ({} ms after its onset)",
            during.len(),
            ready.saturating_sub(from) / 1_000_000
        );
        let aided = during
            .iter()
            .filter(|p| {
                p.status & status::EM_AIDED != 0 && p.valid == 1 && p.markers_used == markers
            })
            .count();
        assert!(
            aided as f64 >= 0.9 * during.len() as f64,
            "{aided} of {} poses EM-aided and valid with {markers} markers while {mask:#b} hidden; fusion stderr:\n{}",
            during.len(),
            fusion.stderr()
        );
        // A pose may still say full optical while the first occluded optical frame is in
        // flight, never once the fusion could have it (1 ms after its publish stamp): it
        // does not claim markers it did not see.
        let claimed: Vec<u64> = poses
            .iter()
            .filter(|p| p.t_tick_ns > occluded_published + 1_000_000 && p.t_tick_ns <= to)
            .filter(|p| p.status & status::FULL_OPTICAL != 0)
            .map(|p| (p.t_tick_ns - occluded_published) / 1_000_000)
            .collect();
        assert!(
            claimed.is_empty(),
            "full optical while {mask:#b} hidden, ms after the frame showing it was published: {claimed:?}"
        );
    }
    let clear: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.t_tick_ns > span(0b1111).1 + 500_000_000)
        .collect();
    assert!(
        clear.len() > 100,
        "{} poses after the occlusions",
        clear.len()
    );
    assert!(
        clear
            .iter()
            .filter(|p| p.status & status::FULL_OPTICAL != 0)
            .count() as f64
            >= 0.9 * clear.len() as f64,
        "back to full optical"
    );
    assert!(fusion.terminate().success());
    assert!(sim.terminate().success());
}

/// A robot loop acts only on the provenance it accepts: the simulator's poses are refused
/// by a loop that accepts live data alone (what a loop accepts by default), and acted on
/// by the default deployment's loop, which accepts simulated data.
#[test]
fn a_robot_loop_acts_only_on_poses_of_the_provenance_it_accepts() {
    let _watchdog = Watchdog::start("provenance test", Duration::from_secs(120));
    let ns = Namespace::new("prov");
    let config = ns.file("direct.toml", &posebus_tests::direct_default_deployment());
    let config = config.to_str().unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    assert!(
        wait_until(Duration::from_secs(20), || {
            std::iter::from_fn(|| fused.receive().unwrap().map(|p| *p))
                .any(|p| p.valid == 1 && p.provenance == posebus_shm_schema::provenance::SIMULATED)
        }),
        "no valid simulated pose; fusion:\n{}",
        fusion.stderr()
    );
    let run_loop = |extra: &[&str]| {
        let mut args = vec!["--config", config, "--duration", "2"];
        args.extend_from_slice(extra);
        let mut robot = ns.spawn("posebus-robot-loop", &args);
        let status = robot
            .wait_timeout(Duration::from_secs(30))
            .expect("the robot loop ends after its duration");
        assert!(status.success(), "{}", robot.stderr());
        let summary: serde_json::Value = serde_json::from_str(robot.stdout().trim()).unwrap();
        summary["reads"].clone()
    };
    let live_only = run_loop(&["--accept", "live"]);
    assert_eq!(live_only["valid"], 0, "{live_only}");
    assert!(
        live_only["not_accepted"].as_u64().unwrap() > 1000,
        "{live_only}"
    );
    let deployment_s = run_loop(&[]);
    assert!(
        deployment_s["valid"].as_u64().unwrap() > 1000,
        "{deployment_s}"
    );
    assert_eq!(deployment_s["not_accepted"], 0, "{deployment_s}");
    sim.terminate();
    fusion.terminate();
}
