//! Samples as JSON objects, for `posebus echo --json` (one object per line).

use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, Health, ImuSample, LatencyHistogram, Name, OpticalFrame,
    PeerClock, Pose, STATE_DIM, Stamp, TruthFrame, em_flags, imu_flags, reference_status, status,
    tool_flags,
};
use serde_json::{Value, json};

fn name(n: &Name) -> Value {
    n.as_str().map(Value::from).unwrap_or(Value::Null)
}

fn stamp(s: &Stamp) -> Value {
    json!({
        "seq": s.seq, "t_meas_ns": s.t_meas_ns, "t_arrival_ns": s.t_arrival_ns,
        "t_publish_ns": s.t_publish_ns, "device_frame": s.device_frame,
    })
}

fn pose(p: &Pose) -> Value {
    json!({"position_mm": p.position_mm, "orientation_wxyz": p.orientation_wxyz})
}

fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

/// A fused pose, judged at `received_ns`: `valid` and `age_ms` are as of reception.
pub fn fused(p: &FusedPose, received_ns: u64) -> Value {
    let sigma = |range: std::ops::Range<usize>| -> Vec<f64> {
        range
            .map(|i| p.covariance[i * STATE_DIM + i].max(0.0).sqrt())
            .collect()
    };
    json!({
        "seq": p.seq,
        "tool": name(&p.tool),
        "t_ns": p.t_pose_ns,
        "t_tick_ns": p.t_tick_ns,
        "t_meas_ns": p.t_meas_ns,
        "t_arrival_ns": p.t_arrival_ns,
        "t_publish_ns": p.t_publish_ns,
        "device_frame": p.device_frame,
        "position_mm": p.tracker_from_tool.position_mm,
        "orientation_wxyz": p.tracker_from_tool.orientation_wxyz,
        "velocity_mm_s": p.velocity_mm_s,
        "angular_velocity_rad_s": p.angular_velocity_rad_s,
        "position_sigma_mm": sigma(0..3),
        "rotation_sigma_rad": sigma(6..9),
        "status": status::names(p.status).collect::<Vec<_>>(),
        "provenance": posebus_shm_schema::provenance::names(p.provenance).collect::<Vec<_>>(),
        "markers_used": p.markers_used,
        "markers_total": p.markers_total,
        "valid": p.is_valid_at(received_ns),
        "valid_when_published": p.valid == 1,
        "age_ms": if p.t_meas_ns == 0 { Value::Null } else { json!(ms(p.age_at(received_ns))) },
        "valid_for_ms": ms(p.valid_for_ns),
        "em_discrepancy_mm": p.em_discrepancy_mm,
        "em_discrepancy_rad": p.em_discrepancy_rad,
        "reference_from_tool": reference(p, received_ns),
    })
}

/// The pose relative to the tool's reference (`null` without one), judged at `received_ns`.
fn reference(p: &FusedPose, received_ns: u64) -> Value {
    let r = &p.reference;
    if r.status & reference_status::NO_REFERENCE != 0 {
        return Value::Null;
    }
    let sigma = |range: std::ops::Range<usize>| -> Vec<f64> {
        range
            .map(|i| r.covariance[i * 6 + i].max(0.0).sqrt())
            .collect()
    };
    json!({
        "reference": name(&r.reference),
        "position_mm": r.reference_from_tool.position_mm,
        "orientation_wxyz": r.reference_from_tool.orientation_wxyz,
        "position_sigma_mm": sigma(0..3),
        "rotation_sigma_rad": sigma(3..6),
        "t_meas_ns": r.t_meas_ns,
        "valid": p.reference_valid_at(received_ns),
        "valid_when_published": r.valid == 1,
        "status": reference_status::names(r.status).collect::<Vec<_>>(),
    })
}

fn flag_names(bits: u32, names: &[(u32, &'static str)]) -> Vec<&'static str> {
    names
        .iter()
        .filter(|(bit, _)| bits & bit != 0)
        .map(|(_, n)| *n)
        .collect()
}

/// An optical frame.
pub fn optical(f: &OpticalFrame) -> Value {
    let flags = [
        (tool_flags::TRANSFORM_VALID, "transform_valid"),
        (tool_flags::MISSING, "missing"),
        (tool_flags::DISABLED, "disabled"),
        (tool_flags::OUT_OF_VOLUME, "out_of_volume"),
        (
            tool_flags::PARTIALLY_OUT_OF_VOLUME,
            "partially_out_of_volume",
        ),
    ];
    let tools: Vec<Value> = f
        .tools()
        .iter()
        .map(|t| {
            let markers: Vec<Value> = (0..t.marker_count as usize)
                .map(|i| if t.marker_visible & (1 << i) != 0 { json!(t.markers_mm[i]) } else { Value::Null })
                .collect();
            json!({
                "name": name(&t.name), "port_handle": t.port_handle, "port_status": t.port_status,
                "flags": flag_names(t.flags, &flags),
                "tracker_from_tool": if t.flags & tool_flags::TRANSFORM_VALID != 0 { pose(&t.tracker_from_tool) } else { Value::Null },
                "rms_error_mm": t.rms_error_mm, "markers_visible": t.visible_count(), "markers_mm": markers,
            })
        })
        .collect();
    json!({"stamp": stamp(&f.stamp), "device": name(&f.device), "system_status": f.system_status, "tools": tools, "stray_markers_mm": f.stray_markers()})
}

/// An EM frame.
pub fn em(f: &EmFrame) -> Value {
    let flags = [
        (em_flags::POSE_VALID, "pose_valid"),
        (em_flags::MISSING, "missing"),
        (em_flags::DISABLED, "disabled"),
        (em_flags::OUT_OF_VOLUME, "out_of_volume"),
        (em_flags::PARTIALLY_OUT_OF_VOLUME, "partially_out_of_volume"),
        (em_flags::FIVE_DOF, "five_dof"),
    ];
    let sensors: Vec<Value> = f
        .sensors()
        .iter()
        .map(|s| {
            json!({
                "name": name(&s.name), "port_handle": s.port_handle, "flags": flag_names(s.flags, &flags),
                "tracker_from_sensor": if s.flags & em_flags::POSE_VALID != 0 { pose(&s.tracker_from_sensor) } else { Value::Null },
                "error_rms_mm": s.error_rms_mm,
            })
        })
        .collect();
    json!({"stamp": stamp(&f.stamp), "device": name(&f.device), "system_status": f.system_status, "sensors": sensors})
}

/// An IMU sample: each quantity only when its flag says it was measured.
pub fn imu(s: &ImuSample) -> Value {
    let flags = [
        (imu_flags::RATE_VALID, "rate_valid"),
        (imu_flags::ACCELERATION_VALID, "acceleration_valid"),
        (imu_flags::DELTA_VALID, "delta_valid"),
        (imu_flags::ORIENTATION_VALID, "orientation_valid"),
        (imu_flags::CLIPPED, "clipped"),
        (imu_flags::HIGH_RATE, "high_rate"),
    ];
    let has = |bit: u32| s.flags & bit != 0;
    let when = |bit: u32, value: Value| if has(bit) { value } else { Value::Null };
    json!({
        "stamp": stamp(&s.stamp), "device": name(&s.device), "device_time_ns": s.device_time_ns,
        "flags": flag_names(s.flags, &flags), "status_word": s.status_word,
        "angular_velocity_rad_s": when(imu_flags::RATE_VALID, json!(s.angular_velocity_rad_s)),
        "specific_force_mm_s2": when(imu_flags::ACCELERATION_VALID, json!(s.specific_force_mm_s2)),
        "delta_q_wxyz": when(imu_flags::DELTA_VALID, json!(s.delta_q_wxyz)),
        "delta_v_mm_s": when(imu_flags::DELTA_VALID, json!(s.delta_v_mm_s)),
        "orientation_wxyz": when(imu_flags::ORIENTATION_VALID, json!(s.orientation_wxyz)),
    })
}

fn quantiles(h: &LatencyHistogram) -> Value {
    json!({"p50": h.quantile(0.5), "p99": h.quantile(0.99), "count": h.total()})
}

/// Engine statistics (histograms summarized as quantiles since start).
pub fn stats(s: &EngineStats) -> Value {
    let inputs: Vec<Value> = s
        .inputs()
        .iter()
        .map(|i| {
            json!({
                "service": name(&i.service), "received": i.received, "rejected": i.rejected, "lost": i.lost,
                "restarts": i.restarts, "out_of_order": i.out_of_order, "publishers": i.publishers,
                "last_t_meas_ns": i.last_t_meas_ns,
            })
        })
        .collect();
    json!({
        "seq": s.seq, "t_publish_ns": s.t_publish_ns, "period_ns": s.period_ns, "ticks": s.ticks,
        "skipped_periods": s.skipped_periods, "overruns": s.overruns, "poses_published": s.poses_published,
        "lateness_ns": quantiles(&s.lateness), "lateness_max_ns": s.lateness_max_ns,
        "compute_ns": quantiles(&s.compute), "compute_max_ns": s.compute_max_ns,
        "rt_flags": s.rt_flags, "cpu": s.cpu, "priority": s.priority, "inputs": inputs,
        "tools": s.tools().iter().map(|t| json!({
            "tool": name(&t.tool), "fused": t.fused, "markers_rejected": t.markers_rejected,
            "em_rejected": t.em_rejected, "too_old": t.too_old, "replays": t.replays, "resets": t.resets,
        })).collect::<Vec<_>>(),
    })
}

/// A health report.
pub fn health(h: &Health) -> Value {
    json!({
        "seq": h.seq, "t_publish_ns": h.t_publish_ns, "process": name(&h.process), "pid": h.pid,
        "state": h.state().map(|s| s.as_str()), "detail": h.detail(), "published": h.published,
        "rejected": h.rejected, "errors": h.errors, "reconnects": h.reconnects,
    })
}

/// A remote deployment's clock as a bridge measures it.
pub fn peer_clock(c: &PeerClock) -> Value {
    json!({
        "seq": c.seq, "t_publish_ns": c.t_publish_ns, "peer": name(&c.peer),
        "t_estimate_ns": c.t_estimate_ns, "t_last_exchange_ns": c.t_last_exchange_ns,
        "offset_ns": c.offset_ns, "offset_bound_ns": c.offset_bound_ns,
        "offset_sigma_ns": c.offset_sigma_ns, "drift_ms_per_min": c.drift_ms_per_min,
        "drift_sigma_ms_per_min": c.drift_sigma_ms_per_min,
        "drift_bound_ms_per_min": c.drift_bound_ms_per_min,
        "min_round_trip_ns": c.min_round_trip_ns, "exchanges": c.exchanges,
        "lost_exchanges": c.lost_exchanges, "exchanges_used": c.exchanges_used,
        "flags": c.flags,
        "synchronized": c.is_synchronized(),
        "drift_estimated": c.flags & posebus_shm_schema::peer_clock_flags::DRIFT_ESTIMATED != 0,
        "peer_lost": c.flags & posebus_shm_schema::peer_clock_flags::PEER_LOST != 0,
    })
}

/// A ground-truth frame.
pub fn truth(f: &TruthFrame) -> Value {
    let tools: Vec<Value> = f
        .tools()
        .iter()
        .map(|t| {
            json!({
                "name": name(&t.name), "tracker_from_tool": pose(&t.tracker_from_tool),
                "velocity_mm_s": t.velocity_mm_s, "angular_velocity_rad_s": t.angular_velocity_rad_s,
                "hidden_markers": t.hidden_markers,
            })
        })
        .collect();
    json!({"stamp": stamp(&f.stamp), "tools": tools})
}
