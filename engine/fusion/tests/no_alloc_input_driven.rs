//! The input-driven mode (`posebus-fusion --deterministic`) allocates nothing of its own
//! either: a counting global allocator counts every allocation made on the loop thread
//! while `Fusion::poll_input_driven` runs, with real optical and EM frames flowing through
//! shared memory and poses and statistics published. As in the clock-driven tick, the only
//! allocations are iceoryx2 0.10's one small reference count per loaned sample, freed when
//! it is sent. (A test binary of its own: the counters are process-wide.)

use posebus_config::{Deployment, DeviceKind};
use posebus_fusion::events::EventSink;
use posebus_fusion::{Fusion, InputDrivenPoll};
use posebus_rt::alloc_count::{CountingAllocator, Counts, counted};
use posebus_scene::Scene;
use posebus_scene::frames::{em_sensor, optical_tool};
use posebus_shm_schema::clock;
use posebus_shm_schema::{EmFrame, FusedPose, Name, OpticalFrame, Stamp};
use posebus_transport::{Publisher, Subscriber, create_node_with_prefix, remove_namespace_files};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn the_input_driven_poll_allocates_nothing_while_fusing_and_publishing() {
    let prefix = format!("posebus_noalloc_id_{}_", std::process::id());
    let node = create_node_with_prefix("no-alloc-id", &prefix).unwrap();
    let deployment = Deployment::embedded_default();
    let mut scene = Scene::new(&deployment).unwrap();
    let names: Vec<Name> = (scene.tools.iter())
        .map(|t| Name::new(&t.name).unwrap())
        .collect();
    let device = |kind| scene.devices.iter().position(|d| d.kind == kind).unwrap();
    let (optical_index, em_index) = (device(DeviceKind::Optical), device(DeviceKind::Em));
    let mut optical_pub = Publisher::<OpticalFrame>::open(&node, "posebus/optical/frames").unwrap();
    let mut em_pub = Publisher::<EmFrame>::open(&node, "posebus/em/frames").unwrap();
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let mut fusion = Fusion::build(&node, &deployment, EventSink::discarding()).unwrap();
    fusion.set_input_driven();

    // Recorded-looking stamps in the past, delivered as fast as the loop takes them.
    let t0 = clock::now_ns() - 20_000_000_000;
    let stamp = |t: u64, frame: u64| Stamp {
        seq: 0,
        t_meas_ns: t,
        t_arrival_ns: t + 1_000_000,
        t_publish_ns: 0,
        device_frame: frame,
        provenance: posebus_shm_schema::provenance::SIMULATED,
        reserved: 0,
    };
    let (warm_up, measured) = (1_000u64, 8_000u64);
    let mut poses = Vec::with_capacity(20_000);
    let mut published_before = 0;
    let mut total = Counts::default();
    for step in 0..warm_up + measured {
        let t = t0 + step * 1_000_000;
        let t_s = step as f64 * 1e-3;
        if step % 16 == 0 {
            let mut frame = OpticalFrame::EMPTY;
            frame.stamp = stamp(t, step);
            frame.device = Name::new("optical").unwrap();
            scene.measure_optical(optical_index, t_s, |m| {
                // Every tool the camera sees: the pointer and the patient reference.
                frame.tools[frame.tool_count as usize] = optical_tool(names[m.tool], &m);
                frame.tool_count += 1;
            });
            optical_pub.publish(&mut frame).unwrap();
        }
        if step % 25 == 0 {
            let mut frame = EmFrame::EMPTY;
            frame.stamp = stamp(t, step);
            frame.device = Name::new("em").unwrap();
            scene.measure_em(em_index, t_s, |c| {
                frame.sensors[0] = em_sensor(Name::new("pointer-coil").unwrap(), &c);
                frame.sensor_count = 1;
            });
            em_pub.publish(&mut frame).unwrap();
        }
        if step % 8 != 0 {
            continue;
        }
        if step == warm_up {
            published_before = fusion.samples_published();
        }
        if step >= warm_up {
            total.add(counted(|| fusion.poll_input_driven()).1);
        } else {
            fusion.poll_input_driven();
        }
        while let Some(pose) = fused.receive().unwrap() {
            poses.push(*pose);
        }
    }
    let loans = fusion.samples_published() - published_before;
    let allocations = total.allocations;
    assert_eq!(
        allocations, loans,
        "allocations inside poll_input_driven beyond iceoryx2's one per loaned sample"
    );
    assert_eq!(total.deallocations, allocations);

    // The inputs end: the last ticks run and the mode reports it is done.
    drop(optical_pub);
    drop(em_pub);
    let mut done = false;
    for _ in 0..1000 {
        if fusion.poll_input_driven() == InputDrivenPoll::Done {
            done = true;
            break;
        }
        while let Some(pose) = fused.receive().unwrap() {
            poses.push(*pose);
        }
    }
    while let Some(pose) = fused.receive().unwrap() {
        poses.push(*pose);
    }
    assert!(done, "the input-driven mode ends with its inputs");
    assert_eq!(fused.counters().lost, 0);
    // One pose per millisecond of the stamps, on the grid, none twice.
    assert!(
        poses.len() as u64 > (warm_up + measured) * 9 / 10,
        "{} poses",
        poses.len()
    );
    for pair in poses.windows(2) {
        assert_eq!(pair[1].t_tick_ns, pair[0].t_tick_ns + 1_000_000);
    }
    assert!(poses.iter().filter(|p| p.valid == 1).count() > poses.len() / 2);
    drop((fused, fusion, node));
    remove_namespace_files(&prefix);
}
