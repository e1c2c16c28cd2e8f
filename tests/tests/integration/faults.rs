//! Faults: a simulator killed mid-stream, restarted; bad samples; bad configuration; the fault
//! suite (every process kind killed and stopped under `posebus up`).

use std::time::{Duration, Instant};

use posebus_config::{Deployment, DeviceKind};
use posebus_scene::Scene;
use posebus_scene::frames::optical_tool;
use posebus_shm_schema::services::ENGINE_STATS;
use posebus_shm_schema::{EngineStats, FusedPose, Name, OpticalFrame, Stamp, status};
use posebus_tests::{Namespace, Watchdog, wait_until};
use posebus_transport::iceoryx2::prelude::*;
use posebus_transport::{Publisher, Subscriber};

const K_NS: u64 = 50_000_000;

fn drain(sub: &mut Subscriber<FusedPose>, into: &mut Vec<FusedPose>) {
    while let Some(p) = sub.receive().unwrap() {
        into.push(*p);
    }
}

fn dead_nodes(ns: &Namespace) -> usize {
    let mut config = Config::default();
    config.global.prefix = FileName::new(ns.prefix.as_bytes()).unwrap();
    let mut dead = 0;
    Node::<ipc::Service>::list(&config, |state| {
        if matches!(state, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    dead
}

#[test]
fn a_killed_simulator_invalidates_the_pose_after_k_and_a_restart_recovers_it() {
    let _watchdog = Watchdog::start("kill test", Duration::from_secs(120));
    let ns = Namespace::new("kill");
    let config = ns.file("direct.toml", &posebus_tests::direct_default_deployment());
    let config = config.to_str().unwrap();
    {
        let node = ns.node("test");
        let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
        let mut stats_sub = Subscriber::<EngineStats>::open(&node, ENGINE_STATS, 16).unwrap();
        let mut sim = ns.spawn("posebus-sim", &["--config", config]);
        let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
        let mut poses = Vec::new();
        assert!(
            wait_until(Duration::from_secs(20), || {
                drain(&mut fused, &mut poses);
                poses.iter().any(|p| p.valid == 1)
            }),
            "never valid; fusion stderr:\n{}",
            fusion.stderr()
        );
        std::thread::sleep(Duration::from_millis(500));

        sim.kill9();
        let killed = Instant::now();
        while killed.elapsed() < Duration::from_millis(1500) {
            std::thread::sleep(Duration::from_millis(20));
            drain(&mut fused, &mut poses);
        }
        // The newest measurement the engine ever fused came before the kill.
        let last_meas = poses.iter().map(|p| p.t_meas_ns).max().unwrap();
        let bound = last_meas + K_NS;
        let after = poses
            .iter()
            .position(|p| p.t_tick_ns > bound)
            .expect("poses after the bound");
        let (before, first_late) = (poses[after - 1], poses[after]);
        assert_eq!(
            first_late.seq,
            before.seq + 1,
            "consecutive ticks around the bound"
        );
        assert_eq!(
            before.valid, 1,
            "still valid at the last tick within K of the last measurement"
        );
        assert_eq!(first_late.valid, 0, "invalid at the first tick past K");
        assert!(
            poses[after..]
                .iter()
                .all(|p| p.valid == 0 && p.t_meas_ns == last_meas),
            "no valid pose after the source died"
        );
        assert!(
            first_late.t_tick_ns - last_meas
                <= K_NS + 1_000_000 * (1 + (first_late.t_tick_ns - before.t_tick_ns) / 1_000_000)
        );

        // A new simulator cleans up the dead one's resources and the pose turns valid again.
        let mut sim2 = ns.spawn("posebus-sim", &["--config", config]);
        let restarted = poses.len();
        assert!(
            wait_until(Duration::from_secs(10), || {
                drain(&mut fused, &mut poses);
                poses[restarted..].iter().any(|p| p.valid == 1)
            }),
            "not valid again after the restart; sim stderr:\n{}",
            sim2.stderr()
        );
        assert_eq!(
            dead_nodes(&ns),
            0,
            "the dead simulator's node was not cleaned up"
        );
        let mut restarts = 0;
        assert!(wait_until(Duration::from_secs(3), || {
            while let Some(s) = stats_sub.receive().unwrap() {
                restarts = s.inputs()[0].restarts;
            }
            restarts >= 1
        }));
        assert!(fusion.terminate().success());
        assert!(sim2.terminate().success());
    }
    // Everything stopped: nothing of the killed process is left in shared memory.
    let left: Vec<String> = ns
        .shm_files()
        .into_iter()
        .filter(|f| !f.ends_with(".global_mgmt"))
        .collect();
    assert!(left.is_empty(), "stale shared memory: {left:?}");
}

#[test]
fn nan_and_out_of_range_frames_are_rejected_and_counted_by_the_fusion() {
    let _watchdog = Watchdog::start("bad sample test", Duration::from_secs(60));
    let ns = Namespace::new("nan");
    let node = ns.node("driver");
    // The test plays the optical driver.
    let mut optical = Publisher::<OpticalFrame>::open(&node, "posebus/optical/frames").unwrap();
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut stats_sub = Subscriber::<EngineStats>::open(&node, ENGINE_STATS, 16).unwrap();
    let mut fusion = ns.spawn("posebus-fusion", &[]);
    assert!(
        wait_until(Duration::from_secs(10), || optical.subscribers() >= 1),
        "fusion never subscribed"
    );

    let deployment = Deployment::embedded_default();
    let mut scene = Scene::new(&deployment).unwrap();
    let device = scene
        .devices
        .iter()
        .position(|d| d.kind == DeviceKind::Optical)
        .unwrap();
    let (mut good, mut bad) = (0u64, 0u64);
    let start = posebus_shm_schema::clock::now_ns();
    for frame_index in 0..120u64 {
        let now = posebus_shm_schema::clock::now_ns();
        let mut frame = OpticalFrame::EMPTY;
        frame.stamp = Stamp {
            seq: 0,
            t_meas_ns: now - 2_000_000,
            t_arrival_ns: now,
            t_publish_ns: 0,
            device_frame: frame_index,
            provenance: posebus_shm_schema::provenance::SIMULATED,
            reserved: 0,
        };
        frame.device = Name::new("optical").unwrap();
        scene.measure_optical(device, (now - start) as f64 * 1e-9, |m| {
            frame.tools[0] = optical_tool(Name::new("pointer").unwrap(), &m);
            frame.tool_count = 1;
        });
        match frame_index % 10 {
            3 => {
                frame.tools[0].markers_mm[1][2] = f64::NAN;
                bad += 1;
            }
            7 => {
                frame.tools[0].markers_mm[0][0] = 1e9;
                bad += 1;
            }
            _ => good += 1,
        }
        optical.publish(&mut frame).unwrap();
        std::thread::sleep(Duration::from_micros(16_667));
    }
    let mut optical_stats = None;
    assert!(wait_until(Duration::from_secs(3), || {
        while let Some(s) = stats_sub.receive().unwrap() {
            optical_stats = Some(s.inputs()[0]);
        }
        optical_stats.is_some_and(|i| i.received + i.rejected == good + bad)
    }));
    let stats = optical_stats.unwrap();
    assert_eq!(
        (stats.received, stats.rejected),
        (good, bad),
        "rejections counted exactly"
    );
    let mut poses = Vec::new();
    drain(&mut fused, &mut poses);
    assert!(
        poses.iter().any(|p| p.valid == 1),
        "good frames still fused"
    );
    assert!(poses.iter().all(|p| {
        p.tracker_from_tool
            .position_mm
            .iter()
            .all(|v| v.is_finite())
    }));
    assert!(fusion.terminate().success());
    // The EM device never appeared: reported, waited for, not a crash.
    assert!(
        fusion
            .stderr()
            .contains("input posebus/em/frames has no publisher: waiting for it"),
        "{}",
        fusion.stderr()
    );
}

/// The measured case of the faults issue: the optical driver stopped (SIGSTOP) while the EM
/// tracker goes on. Within the optical device's `silent_after_ms` plus a tick no pose says
/// optical or uses markers and every pose names the lost input; EM then aids the pose until
/// the tool's `em_only_valid_ms`, after which it is invalid; when the driver resumes, optical
/// poses return.
#[test]
fn a_stopped_optical_driver_with_em_alive_is_reported_lost_not_optical() {
    let _watchdog = Watchdog::start("optical lost test", Duration::from_secs(150));
    let ns = Namespace::new("optlost");
    let deployment = Deployment::load_or_default(None).unwrap();
    let optical = deployment.device("optical").unwrap();
    let silent_after = optical.silent_after_ns;
    let em_only_valid = deployment.tools[0].em_only_valid_ns;
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut frames = Subscriber::<OpticalFrame>::open(&node, &optical.service(), 128).unwrap();
    let mut sim = ns.spawn("posebus-sim", &[]);
    let mut drivers = ["optical", "em"].map(|d| ns.spawn("posebus-ndi", &["--device", d]));
    let mut fusion = ns.spawn("posebus-fusion", &[]);
    let mut poses = Vec::new();
    let optical_bits = status::FULL_OPTICAL | status::PARTIAL_OPTICAL;
    assert!(
        wait_until(Duration::from_secs(30), || {
            drain(&mut fused, &mut poses);
            poses
                .iter()
                .rev()
                .take(200)
                .filter(|p| p.valid == 1 && p.status & status::FULL_OPTICAL != 0)
                .count()
                > 100
        }),
        "never tracked optically; fusion stderr:\n{}",
        fusion.stderr()
    );

    let mut last_frame_ns = 0;
    let newest_frame = |frames: &mut Subscriber<OpticalFrame>, last: &mut u64| {
        while let Some(f) = frames.receive().unwrap() {
            *last = (*last).max(f.stamp.t_meas_ns);
        }
    };
    drivers[0].signal(libc::SIGSTOP);
    let stopped = Instant::now();
    while stopped.elapsed() < Duration::from_millis(2500) {
        std::thread::sleep(Duration::from_millis(20));
        drain(&mut fused, &mut poses);
        newest_frame(&mut frames, &mut last_frame_ns);
    }
    let resumed_at = poses.len();
    drivers[0].signal(libc::SIGCONT);

    // The newest optical frame published before the stop: no frame came during it.
    let gap = &poses[..resumed_at];
    let lost_from = last_frame_ns + silent_after + 1_000_000;
    let during: Vec<&FusedPose> = gap.iter().filter(|p| p.t_tick_ns > lost_from).collect();
    assert!(during.len() > 1000, "{} poses while stopped", during.len());
    let false_statuses = during
        .iter()
        .filter(|p| {
            p.status & optical_bits != 0
                || p.markers_used != 0
                || p.status & status::OPTICAL_LOST == 0
        })
        .count();
    assert_eq!(
        false_statuses,
        0,
        "poses saying optical (or not naming the lost input) after the optical device went \
         silent; first: {:?}",
        during
            .iter()
            .find(|p| p.status & optical_bits != 0 || p.markers_used != 0)
    );
    // The last pose that used markers, then EM aid within the EM-only limit, invalid after.
    let last_optical_tick = gap
        .iter()
        .filter(|p| p.markers_used > 0)
        .map(|p| p.t_tick_ns)
        .max()
        .unwrap();
    assert!(
        during.iter().any(|p| p.valid == 1
            && p.status & status::EM_AIDED != 0
            && p.t_tick_ns <= last_optical_tick + em_only_valid),
        "EM never aided the pose while optical was lost"
    );
    let expired: Vec<&&FusedPose> = during
        .iter()
        .filter(|p| p.t_tick_ns > last_optical_tick + em_only_valid)
        .collect();
    assert!(
        !expired.is_empty(),
        "the stop did not outlast the EM-only limit"
    );
    assert!(
        expired.iter().all(|p| p.valid == 0),
        "{} valid poses beyond the EM-only limit",
        expired.iter().filter(|p| p.valid == 1).count()
    );
    eprintln!(
        "optical stopped: last frame t_meas {last_frame_ns}, {} poses lost-and-honest, first \
         invalid by the EM-only limit at +{} ms after the last optical pose",
        during.len(),
        (expired[0].t_tick_ns - last_optical_tick) / 1_000_000
    );

    // Resumed: optical poses come back.
    assert!(
        wait_until(Duration::from_secs(10), || {
            drain(&mut fused, &mut poses);
            poses[resumed_at..].iter().any(|p| {
                p.valid == 1
                    && p.status & status::FULL_OPTICAL != 0
                    && p.status & status::OPTICAL_LOST == 0
            })
        }),
        "optical status never returned after the driver resumed"
    );
    assert!(fusion.terminate().success());
    for d in &mut drivers {
        assert!(d.terminate().success());
    }
    assert!(sim.terminate().success());
}

/// The fault suite (see `posebus_tests::faults`): every process kind of a deployment under
/// `posebus up` killed and stopped once; every status true, every pose back, `posebus up`
/// exits 0 and no shared memory is left. `cargo bench -p posebus-tests --bench faults`
/// repeats it and prints the table.
#[test]
fn fault_suite_every_process_killed_and_stopped_under_posebus_up() {
    use posebus_tests::faults::{Effect, Fault, Suite, TARGETS, table};

    let _watchdog = Watchdog::start("fault suite", Duration::from_secs(400));
    let ns = Namespace::new("suite");
    let mut suite = Suite::start_steady(&ns);
    let mut outcomes = Vec::new();
    for target in TARGETS {
        for fault in Fault::ALL {
            let outcome = suite.inject(target, fault, Duration::from_secs(25));
            eprintln!("{outcome:?}");
            outcomes.push(outcome);
            assert!(
                suite.wait_steady(Duration::from_secs(30)),
                "not steady again after {} {}:\n{}",
                fault.name(),
                target.name,
                suite.up.stderr()
            );
        }
    }
    let (clean, output) = suite.stop();
    let leftovers = posebus_tests::faults::leftovers(&ns);
    eprintln!("{}", table(&outcomes, leftovers.len()));
    assert!(clean, "posebus up did not exit 0:\n{output}");
    for o in &outcomes {
        let what = format!("{} {}", o.fault.name(), o.target.name);
        assert_eq!(o.false_statuses, 0, "{what}: false statuses: {o:?}");
        assert!(o.recovered_after_ms.is_some(), "{what}: never back: {o:?}");
        if o.target.effect == Effect::Bystander {
            assert_eq!(o.bystander_invalid, 0, "{what}: {o:?}");
        } else {
            // Judged on the engine's tick stamps (the consumer's reading, for the fusion):
            // a stalled vCPU may delay when the consumer reads, not what the poses say.
            let honest = o
                .honest_after_ms
                .unwrap_or_else(|| panic!("{what}: never an honest status: {o:?}"));
            let slack_ms = if o.target.effect == Effect::Fusion {
                300.0
            } else {
                1.0
            };
            assert!(
                honest <= o.honest_bound_ms + slack_ms,
                "{what}: honest after {honest:.1} ms, bound {:.1} ms",
                o.honest_bound_ms
            );
        }
    }
    assert!(leftovers.is_empty(), "shared memory left: {leftovers:?}");
}

/// A CPU hog beside the fusion: a thread of higher real-time priority on the fusion's CPU,
/// busy 30 ms of every 100 ms for 3 s. The fusion's loop is late, and says so (skipped
/// periods, lateness), and never publishes two poses for one tick or a tick out of order.
#[test]
fn a_cpu_hog_beside_the_fusion_is_counted_and_never_doubles_a_tick() {
    use posebus_rt::{RealtimeRequest, realtime};
    // Alone: the hog would starve the other tests' fusions, pinned to the same CPU.
    let _watchdog = Watchdog::start_alone("cpu hog", Duration::from_secs(120));
    let ns = Namespace::new("hog");
    let text = posebus_tests::direct_default_deployment();
    let deployment = Deployment::from_toml(&text, "hog").unwrap();
    let period = deployment.engine.period_ns;
    let config = ns.file("direct.toml", &text);
    let config = config.to_str().unwrap();
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut stats_sub = Subscriber::<EngineStats>::open(&node, ENGINE_STATS, 16).unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let mut poses = Vec::new();
    assert!(
        wait_until(Duration::from_secs(20), || {
            drain(&mut fused, &mut poses);
            poses.iter().any(|p| p.valid == 1)
        }),
        "never valid: {}",
        fusion.stderr()
    );
    let latest_stats = |sub: &mut Subscriber<EngineStats>| {
        let mut last = None;
        while let Some(s) = sub.receive().unwrap() {
            last = Some(*s);
        }
        last
    };
    std::thread::sleep(Duration::from_millis(300));
    let before = latest_stats(&mut stats_sub).expect("engine stats");
    poses.clear();

    let fusion_cpu = deployment.engine.realtime.cpu;
    let fusion_priority = deployment.engine.realtime.fifo_priority.unwrap_or(1);
    let hog = std::thread::spawn(move || {
        let setup = realtime::apply(&RealtimeRequest {
            cpu: fusion_cpu,
            fifo_priority: Some((fusion_priority + 10).min(99)),
            lock_memory: false,
            cpu_dma_latency_us: None,
        });
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(3) {
            let burst = Instant::now();
            while burst.elapsed() < Duration::from_millis(30) {
                std::hint::spin_loop();
            }
            std::thread::sleep(Duration::from_millis(70));
        }
        setup.status
    });
    while !hog.is_finished() {
        drain(&mut fused, &mut poses);
        std::thread::sleep(Duration::from_millis(5));
    }
    let hog_status = hog.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    drain(&mut fused, &mut poses);
    let after = latest_stats(&mut stats_sub).expect("engine stats");
    sim.terminate();
    fusion.terminate();

    assert!(poses.len() > 1000, "{} poses", poses.len());
    for pair in poses.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        assert_eq!(
            b.seq,
            a.seq + 1,
            "a pose lost or repeated around tick {}",
            a.t_tick_ns
        );
        assert!(
            b.t_tick_ns > a.t_tick_ns,
            "two poses for one tick, or out of order"
        );
        assert_eq!(
            (b.t_tick_ns - a.t_tick_ns) % period,
            0,
            "ticks off the period grid"
        );
    }
    let skipped = after.skipped_periods - before.skipped_periods;
    let ticks = after.ticks - before.ticks;
    // Only the gaps the two statistics samples bracket: a gap before `before` was published
    // (poses still queued when it was read) or after `after` was (the 10 Hz statistics lag
    // the poses) is counted in neither.
    let missing_ticks = poses
        .windows(2)
        .filter(|w| w[0].t_tick_ns >= before.t_publish_ns && w[1].t_tick_ns < after.t_publish_ns)
        .map(|w| (w[1].t_tick_ns - w[0].t_tick_ns) / period - 1)
        .sum::<u64>();
    eprintln!(
        "hog {hog_status:?}: {ticks} ticks, {skipped} skipped periods, lateness max {:.1} ms, \
         {missing_ticks} ticks without a pose",
        after.lateness_max_ns as f64 * 1e-6
    );
    // Every tick without a pose is a period the loop counted as skipped.
    assert!(
        skipped >= missing_ticks,
        "{skipped} skipped, {missing_ticks} missing"
    );
    if hog_status.fifo_priority.is_some() && hog_status.pinned_cpu.is_some() {
        // A real-time hog on the loop's CPU: the loop was held off, and counted it.
        assert!(
            skipped > 0 && after.lateness_max_ns > 10_000_000,
            "a hog that held the CPU 30 ms at a time went unnoticed: {skipped} skipped, \
             lateness max {} ns",
            after.lateness_max_ns
        );
    }
}
