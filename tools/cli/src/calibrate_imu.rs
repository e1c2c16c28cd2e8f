//! `posebus calibrate imu --recording F.mcap`: the IMU-to-tool calibration
//! ([`posebus_math::calibration::imu`]) from a posebus recording of the tool moving freely:
//! the tool's optical poses from its tracker's frames, the IMU's samples from its channel.
//! Prints the calibration as JSON. `--live` records the tool's optical channel and its IMU's
//! channel of the running deployment for `--duration` seconds first (to `--save`, so the
//! calibration can be run again from the file) and calibrates from that recording.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use posebus_config::imu_calibration_file::{ImuCalibrationFile, Mount};
use posebus_math::calibration::imu::{self, ImuReading, ToolPose};
use posebus_math::geometry::isometry_from_parts;
use posebus_record::WriterOptions;
use posebus_record::reader::{Strictness, scan};
use posebus_record::recorder::{self, RecordOptions};
use posebus_record::sample::{ChannelKind, Sample};
use posebus_shm_schema::{imu_flags, tool_flags};
use serde_json::json;

/// Arguments of `posebus calibrate imu`.
#[derive(clap::Args)]
pub struct ImuArgs {
    /// A posebus MCAP recording (`posebus record`) with the tool's optical frames and the
    /// IMU's samples.
    #[arg(long, required_unless_present = "live", conflicts_with = "live")]
    recording: Option<PathBuf>,
    /// Record the running deployment's channels of the tool and its IMU first, and calibrate
    /// from that recording: move the tool freely meanwhile (turns about every axis).
    #[arg(long)]
    live: bool,
    /// Live: the deployment (default: the embedded default deployment).
    #[arg(long, requires = "live")]
    config: Option<PathBuf>,
    /// Live: how long to record, s.
    #[arg(long, default_value_t = 30.0, requires = "live")]
    duration: f64,
    /// Live: keep the recording here (default: beside `--out` as `<out>.mcap`, else a
    /// temporary file removed afterwards).
    #[arg(long, requires = "live")]
    save: Option<PathBuf>,
    /// The tool the IMU is mounted on (its name in the optical frames).
    #[arg(long)]
    tool: String,
    /// The IMU's channel (default: the recording's only IMU channel).
    #[arg(long)]
    imu: Option<String>,
    /// Also write the calibration here (TOML, for `[tools.imu_calibration] file = ...`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs the calibration; `Err` holds what to tell the user (bad input).
pub fn run(args: &ImuArgs) -> Result<(), String> {
    let (recording, temporary) = match &args.recording {
        Some(path) => (path.clone(), false),
        None => record_live(args)?,
    };
    let result = calibrate(args, &recording);
    if temporary {
        let _ = std::fs::remove_file(&recording);
    } else if args.live {
        eprintln!("the recording is kept in {}", recording.display());
    }
    result
}

/// Live: records the tool's optical channel and its IMU's channel for `--duration` s;
/// returns the recording and whether it is a temporary file.
fn record_live(args: &ImuArgs) -> Result<(PathBuf, bool), String> {
    let (deployment, index) =
        crate::live::deployment_and_tool(args.config.as_deref(), &args.tool, args.duration)?;
    let tool = &deployment.tools[index];
    let service = |device: &Option<String>, what: &str| {
        device
            .as_deref()
            .and_then(|d| deployment.device(d))
            .map(|d| d.service())
            .ok_or_else(|| format!("tool {:?} has no {what} device", args.tool))
    };
    let optical = service(&tool.optical_device, "optical")?;
    let imu = match &args.imu {
        Some(channel) => channel.clone(),
        None => service(&tool.imu_device, "IMU")?,
    };
    let (path, temporary) = match (&args.save, &args.out) {
        (Some(save), _) => (save.clone(), false),
        (None, Some(out)) => (out.with_extension("mcap"), false),
        (None, None) => (
            std::env::temp_dir().join(format!("posebus-calibrate-imu-{}.mcap", std::process::id())),
            true,
        ),
    };
    let shutdown = posebus_rt::Shutdown::install().map_err(|e| e.to_string())?;
    let node =
        posebus_transport::create_node("posebus-calibrate-imu").map_err(|e| e.to_string())?;
    let options = RecordOptions {
        patterns: vec![optical, imu],
        duration_ns: Some((args.duration * 1e9) as u64),
        writer: WriterOptions {
            views: false,
            ..WriterOptions::default()
        },
    };
    eprintln!(
        "recording {} s of {} and {}: move the tool freely, turning it about every axis",
        args.duration, options.patterns[0], options.patterns[1]
    );
    let summary = recorder::record(&node, &path, &options, shutdown.flag(), |_| {})
        .map_err(|e| format!("recording {}: {e}", path.display()))?;
    if shutdown.requested() {
        let _ = std::fs::remove_file(&path);
        return Err("interrupted".into());
    }
    let received = |service: &str| {
        (summary.channels.iter())
            .find(|c| c.service == service)
            .map_or(0, |c| c.received)
    };
    for service in &options.patterns {
        if received(service) == 0 {
            if temporary {
                let _ = std::fs::remove_file(&path);
            }
            return Err(format!(
                "nothing received on {service} in {} s: is the deployment running?",
                args.duration
            ));
        }
    }
    Ok((path, temporary))
}

fn calibrate(args: &ImuArgs, recording: &Path) -> Result<(), String> {
    let (poses, readings, imu_topic) = read(recording, &args.tool, args.imu.as_deref())?;
    let c = imu::calibrate(&poses, &readings).map_err(|e| e.to_string())?;
    let q = c.tool_from_imu;
    let v = |v: Vector3<f64>| json!([v.x, v.y, v.z]);
    let out = json!({
        "tool": args.tool,
        "imu": imu_topic,
        "poses": poses.len(),
        "imu_samples": readings.len(),
        "imu_lag_s": c.imu_lag_s,
        "lag_quality": c.lag_quality,
        "tool_from_imu": {
            "orientation_wxyz": [q.w, q.i, q.j, q.k],
            "position_mm": c.lever_arm_mm.map(v),
        },
        "lever_arm_observable": c.lever_arm_mm.is_some(),
        "lever_arm_sigma_mm": if c.lever_arm_sigma_mm.is_finite() { json!(c.lever_arm_sigma_mm) } else { json!(null) },
        "gyro_bias_rad_s": v(c.gyro_bias_rad_s),
        "accel_bias_mm_s2": v(c.accel_bias_mm_s2),
        "gravity_tracker_mm_s2": v(c.gravity_tracker_mm_s2),
        "rate_residual_rad_s": c.rate_residual_rad_s,
        "force_residual_mm_s2": c.force_residual_mm_s2,
        "motions_used": c.motions_used,
    });
    if let Some(path) = &args.out {
        let file = ImuCalibrationFile {
            tool: args.tool.clone(),
            imu: Some(imu_topic.clone()),
            tool_from_imu: Mount {
                orientation_wxyz: [q.w, q.i, q.j, q.k],
                position_mm: c.lever_arm_mm.map(Into::into),
            },
            imu_lag_s: c.imu_lag_s,
            lag_quality: c.lag_quality,
            gyro_bias_rad_s: c.gyro_bias_rad_s.into(),
            accel_bias_mm_s2: c.accel_bias_mm_s2.into(),
            gravity_tracker_mm_s2: c.gravity_tracker_mm_s2.into(),
        };
        // What a deployment will refuse is refused now, before anything is written.
        file.check(&args.tool)
            .map_err(|why| format!("the calibration is not usable: {why}"))?;
        posebus_rt::files::write_atomically(path, file.to_toml().as_bytes())
            .map_err(|e| format!("writing {}: {e}", path.display()))?;
    }
    println!("{out}");
    Ok(())
}

/// The tool's poses and the IMU's samples of a recording, times in seconds from the first
/// pose.
fn read(
    path: &Path,
    tool: &str,
    imu_topic: Option<&str>,
) -> Result<(Vec<ToolPose>, Vec<ImuReading>, String), String> {
    let mut poses = Vec::new();
    let mut readings = Vec::new();
    let mut imu_topics = std::collections::BTreeSet::new();
    let mut t0: Option<u64> = None;
    let seconds = |t: u64, t0: u64| (t as f64 - t0 as f64) * 1e-9;
    scan(path, Strictness::Strict, |m| {
        match m.channel.kind {
            Some(ChannelKind::Optical) => {
                if let Ok(Sample::Optical(frame)) = Sample::from_raw(ChannelKind::Optical, m.data) {
                    let found = frame.tools().iter().find(|t| {
                        t.name.as_str() == Some(tool) && t.flags & tool_flags::TRANSFORM_VALID != 0
                    });
                    if let Some(t) = found {
                        let start = *t0.get_or_insert(frame.stamp.t_meas_ns);
                        poses.push(ToolPose {
                            t_s: seconds(frame.stamp.t_meas_ns, start),
                            tracker_from_tool: isometry_from_parts(
                                &t.tracker_from_tool.position_mm,
                                &t.tracker_from_tool.orientation_wxyz,
                            ),
                        });
                    }
                }
            }
            Some(ChannelKind::Imu) => {
                imu_topics.insert(m.channel.topic.clone());
                if imu_topic.is_some_and(|wanted| wanted != m.channel.topic) {
                    return true;
                }
                if let Ok(Sample::Imu(s)) = Sample::from_raw(ChannelKind::Imu, m.data) {
                    let both = imu_flags::RATE_VALID | imu_flags::ACCELERATION_VALID;
                    if s.flags & both == both {
                        readings.push((m.channel.topic.clone(), s.stamp.t_meas_ns, *s));
                    }
                }
            }
            _ => {}
        }
        true
    })
    .map_err(|e| e.to_string())?;
    let topic = match (imu_topic, imu_topics.len()) {
        (Some(wanted), _) => wanted.to_string(),
        (None, 1) => imu_topics.into_iter().next().expect("one"),
        (None, 0) => return Err(format!("{}: no IMU channel", path.display())),
        (None, _) => {
            return Err(format!(
                "{}: several IMU channels ({}): name one with --imu",
                path.display(),
                imu_topics.into_iter().collect::<Vec<_>>().join(", ")
            ));
        }
    };
    let Some(t0) = t0 else {
        return Err(format!(
            "{}: no optical frame with a pose of tool {tool:?}",
            path.display()
        ));
    };
    let mut imu: Vec<ImuReading> = readings
        .into_iter()
        .filter(|(t, _, _)| *t == topic)
        .map(|(_, t, s)| ImuReading {
            t_s: seconds(t, t0),
            angular_velocity_rad_s: Vector3::from(s.angular_velocity_rad_s),
            specific_force_mm_s2: Vector3::from(s.specific_force_mm_s2),
        })
        .collect();
    // A recording's messages are in log order: sort by measurement time.
    imu.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    poses.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok((poses, imu, topic))
}
