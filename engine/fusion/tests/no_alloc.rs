//! The fusion tick allocates nothing of its own: a counting global allocator counts every
//! allocation made on the loop thread while `Fusion::tick` runs, over thousands of ticks with
//! real optical and EM frames flowing through shared memory and poses published.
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
use posebus_shm_schema::{EmFrame, FusedPose, Name, OpticalFrame, Stamp, status};
use posebus_transport::{Publisher, Subscriber, create_node_with_prefix, remove_namespace_files};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn fuse_and_count(prefix: &str) {
    let node = create_node_with_prefix("no-alloc", prefix).unwrap();
    let deployment = Deployment::embedded_default();
    let mut scene = Scene::new(&deployment).unwrap();
    let optical_index = scene
        .devices
        .iter()
        .position(|d| d.kind == DeviceKind::Optical)
        .unwrap();
    let em_index = scene
        .devices
        .iter()
        .position(|d| d.kind == DeviceKind::Em)
        .unwrap();

    let mut optical_pub = Publisher::<OpticalFrame>::open(&node, "posebus/optical/frames").unwrap();
    let mut em_pub = Publisher::<EmFrame>::open(&node, "posebus/em/frames").unwrap();
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut fusion = Fusion::build(&node, &deployment, EventSink::discarding()).unwrap();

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
            optical.stamp = Stamp {
                seq: 0,
                t_meas_ns: now - 500_000,
                t_arrival_ns: now,
                t_publish_ns: 0,
                device_frame: step,
                provenance: posebus_shm_schema::provenance::SIMULATED,
                reserved: 0,
            };
            optical.device = Name::new("optical").unwrap();
            scene.measure_optical(optical_index, t_s, |m| {
                optical.tools[0] = optical_tool(Name::new("pointer").unwrap(), &m);
                optical.tool_count = 1;
            });
            optical_pub.publish(&mut optical).unwrap();
            published_inputs += 1;
        }
        if step % 25 == 0 {
            em = EmFrame::EMPTY;
            em.stamp = Stamp {
                seq: 0,
                t_meas_ns: now - 500_000,
                t_arrival_ns: now,
                t_publish_ns: 0,
                device_frame: step,
                provenance: posebus_shm_schema::provenance::SIMULATED,
                reserved: 0,
            };
            em.device = Name::new("em").unwrap();
            scene.measure_em(em_index, t_s, |c| {
                em.sensors[0] = em_sensor(Name::new("pointer-coil").unwrap(), &c);
                em.sensor_count = 1;
            });
            em_pub.publish(&mut em).unwrap();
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
            if pose.status & (status::FULL_OPTICAL | status::PARTIAL_OPTICAL) != 0
                && pose.valid == 1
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
    fuse_and_count(&prefix);
    remove_namespace_files(&prefix);
}
