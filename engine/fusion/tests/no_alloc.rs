//! The fusion tick allocates nothing of its own: a counting global allocator counts every
//! allocation made on the loop thread while `Fusion::tick` runs, over thousands of ticks with
//! real optical and EM frames (or optical frames and 1 kHz IMU samples, for a tool with an
//! IMU) flowing through shared memory and poses published.
//!
//! iceoryx2 0.10 boxes one small reference count per loaned sample and frees it when the
//! sample is sent (`ChunkMutSharedState::new` in `Publisher::loan_uninit`); receiving and
//! notifying allocate nothing. So the tick's allocations must be exactly one per published
//! sample, each small and freed before the tick returns.

use posebus_config::{Deployment, DeviceKind};
use posebus_fusion::Fusion;
use posebus_fusion::events::EventSink;
use posebus_rt::DeadlineLoop;
use posebus_rt::alloc_count::{CountingAllocator, Counts, counted};
use posebus_scene::Scene;
use posebus_scene::frames::{em_sensor, optical_tool};
use posebus_shm_schema::clock;
use posebus_shm_schema::{
    EmFrame, FusedPose, ImuSample, Name, OpticalFrame, Stamp, imu_flags, status,
};
use posebus_transport::{Publisher, Subscriber, create_node_with_prefix, remove_namespace_files};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn stamp(t_meas_ns: u64, now: u64, step: u64) -> Stamp {
    Stamp {
        seq: 0,
        t_meas_ns,
        t_arrival_ns: now,
        t_publish_ns: 0,
        device_frame: step,
        provenance: posebus_shm_schema::provenance::SIMULATED,
        reserved: 0,
    }
}

fn fuse_and_count(prefix: &str, deployment: &Deployment) {
    let node = create_node_with_prefix("no-alloc", prefix).unwrap();
    let mut scene = Scene::new(deployment).unwrap();
    let names: Vec<Name> = (scene.tools.iter())
        .map(|t| Name::new(&t.name).unwrap())
        .collect();
    let index_of = |kind: DeviceKind| scene.devices.iter().position(|d| d.kind == kind);
    let optical_index = index_of(DeviceKind::Optical).unwrap();
    let em_index = index_of(DeviceKind::Em);
    let imu_index = index_of(DeviceKind::Imu);

    let mut optical_pub = Publisher::<OpticalFrame>::open(&node, "posebus/optical/frames").unwrap();
    let mut em_pub =
        em_index.map(|_| Publisher::<EmFrame>::open(&node, "posebus/em/frames").unwrap());
    let mut imu_pub =
        imu_index.map(|_| Publisher::<ImuSample>::open(&node, "posebus/imu/samples").unwrap());
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut fusion = Fusion::build(&node, deployment, EventSink::discarding()).unwrap();

    // Synthetic time, one tick per millisecond without sleeping, starting 20 s in the past so
    // that every stamp stays before the real publish time (samples from the future are
    // rejected by validation).
    let t0 = clock::now_ns() - 20_000_000_000;
    let mut ticks = DeadlineLoop::new(1_000_000, t0);
    let mut optical;
    let mut em;
    let (warm_up, measured) = (2_000u64, 10_000u64);
    let mut valid_poses = 0;
    let mut published_inputs = 0;
    let mut published_before = 0;
    let mut total = Counts::default();
    for step in 0..warm_up + measured {
        let now = t0 + step * 1_000_000;
        let t_s = (now - t0) as f64 * 1e-9;
        if step % 16 == 0 {
            optical = OpticalFrame::EMPTY;
            // Measured 10 ms before it arrives: a tool with an IMU rewinds and replays.
            optical.stamp = stamp(now - 10_000_000, now, step);
            optical.device = Name::new("optical").unwrap();
            scene.measure_optical(optical_index, t_s - 0.01, |m| {
                // Every tool the camera sees: the pointer and the patient reference.
                optical.tools[optical.tool_count as usize] = optical_tool(names[m.tool], &m);
                optical.tool_count += 1;
            });
            optical_pub.publish(&mut optical).unwrap();
            published_inputs += 1;
        }
        if let (Some(em_index), Some(em_pub), 0) = (em_index, &mut em_pub, step % 25) {
            em = EmFrame::EMPTY;
            em.stamp = stamp(now - 500_000, now, step);
            em.device = Name::new("em").unwrap();
            scene.measure_em(em_index, t_s, |c| {
                em.sensors[0] = em_sensor(Name::new("pointer-coil").unwrap(), &c);
                em.sensor_count = 1;
            });
            em_pub.publish(&mut em).unwrap();
        }
        if let (Some(imu_index), Some(imu_pub)) = (imu_index, &mut imu_pub) {
            let reading = scene.measure_imu(imu_index, t_s, 1e-3).unwrap();
            let mut sample = ImuSample::EMPTY;
            sample.stamp = stamp(now, now, step);
            sample.device = Name::new("imu").unwrap();
            sample.angular_velocity_rad_s = reading.angular_velocity_rad_s.into();
            sample.specific_force_mm_s2 = reading.specific_force_mm_s2.into();
            sample.flags =
                imu_flags::RATE_VALID | imu_flags::ACCELERATION_VALID | imu_flags::HIGH_RATE;
            imu_pub.publish(&mut sample).unwrap();
        }
        let tick = ticks.tick_at(now);
        if step == warm_up {
            published_before = fusion.samples_published();
        }
        if step >= warm_up {
            total.add(counted(|| fusion.tick(&tick)).1);
        } else {
            fusion.tick(&tick);
        }
        while let Some(pose) = fused.receive().unwrap() {
            let imu_aided = imu_index.is_none() || pose.status & status::IMU_AIDED != 0;
            if pose.status & (status::FULL_OPTICAL | status::PARTIAL_OPTICAL) != 0
                && pose.valid == 1
                && imu_aided
            {
                valid_poses += 1;
            }
        }
    }
    let loans = fusion.samples_published() - published_before;
    let allocations = total.allocations;
    assert_eq!(
        allocations, loans,
        "allocations inside Fusion::tick beyond iceoryx2's one per loaned sample"
    );
    assert_eq!(
        total.deallocations, allocations,
        "every allocation is freed within its tick"
    );
    assert!(
        total.largest_bytes <= 64,
        "iceoryx2's loan block is a small reference count"
    );
    // The ticks did real work: frames were fused into valid poses and published.
    assert!(published_inputs > 700);
    assert!(
        valid_poses > (measured as usize) / 2,
        "only {valid_poses} valid poses"
    );
    assert_eq!(fused.counters().lost, 0);
    assert_eq!(fusion.stats().ticks, warm_up + measured);
}

#[test]
fn the_tick_allocates_nothing_while_fusing_and_publishing() {
    let prefix = format!("posebus_noalloc_{}_", std::process::id());
    fuse_and_count(&prefix, &Deployment::embedded_default());
    remove_namespace_files(&prefix);
}

#[test]
fn the_tick_allocates_nothing_while_fusing_a_1_khz_imu() {
    let prefix = format!("posebus_noalloc_imu_{}_", std::process::id());
    let dir = std::env::temp_dir().join(&prefix);
    std::fs::create_dir_all(&dir).unwrap();
    let calibration = dir.join("imu.toml");
    std::fs::write(
        &calibration,
        "tool = \"pointer\"\nimu_lag_s = 0.0\nlag_quality = 0.95\ngyro_bias_rad_s = [0.0, 0.0, 0.0]\n\
         accel_bias_mm_s2 = [0.0, 0.0, 0.0]\ngravity_tracker_mm_s2 = [0.0, -9806.65, 0.0]\n\
         [tool_from_imu]\norientation_wxyz = [1.0, 0.0, 0.0, 0.0]\nposition_mm = [10.0, 40.0, -5.0]\n",
    )
    .unwrap();
    let text = format!(
        "[[devices]]\nname = \"optical\"\nkind = \"optical\"\ndriver = \"sim\"\n\
         [[devices]]\nname = \"imu\"\nkind = \"imu\"\ndriver = \"xsens\"\nrate_hz = 1000\n\
         [devices.xsens]\nport = \"/dev/null\"\n[devices.sim]\nmodel = \"mti-300\"\n\
         [[tools]]\nname = \"pointer\"\noptical_device = \"optical\"\n\
         markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0], [-25, 135, 10]]\nimu_device = \"imu\"\n\
         [tools.imu_calibration]\nfile = \"{}\"\n\
         [scene]\n[[scene.tools]]\ntool = \"pointer\"\ntrajectory = \"eight-shaped\"\nperiod_s = 8\n\
         amplitude_mm = 100\ncenter_mm = [0, 0, -1500]\nrotation_amplitude_deg = 15\n\
         tool_from_imu = {{ position_mm = [10, 40, -5], orientation_wxyz = [1, 0, 0, 0] }}\n",
        calibration.display()
    );
    let deployment = Deployment::from_toml(&text, "imu.toml").unwrap();
    fuse_and_count(&prefix, &deployment);
    remove_namespace_files(&prefix);
    let _ = std::fs::remove_dir_all(&dir);
}
