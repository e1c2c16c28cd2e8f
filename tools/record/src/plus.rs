//! PLUS sequence files as replay input: tracker transforms become optical tool frames,
//! images become ultrasound frames.
//!
//! Each frame of the file gives, at its `Timestamp` (measurement time; `UnfilteredTimestamp`
//! as arrival time when present), one optical frame with a tool per `<Tool>ToTracker`
//! transform (named `<Tool>`, the device's pose of the tool, valid when its status is OK)
//! and, for files with images, one 8-bit gray ultrasound frame. Files without a `Tracker`
//! frame contribute every transform `<A>To<B>`, as tool `<A>To<B>`. Times are kept in the
//! file's own seconds here; the replay lays them on the host clock.

use std::path::Path;

use posebus_math::geometry::parts_from_isometry;
use posebus_seqfile::Sequence;
use posebus_shm_schema::{
    MAX_TOOLS, Name, OpticalFrame, OpticalTool, Pose, Stamp, UsFrameHeader, pixel_format,
    provenance, tool_flags,
};

use crate::sample::Sample;

/// Where the samples of a sequence file go.
#[derive(Debug, Clone)]
pub struct PlusNames {
    /// The optical device's name (frames on `posebus/<device>/frames`).
    pub optical_device: String,
    /// The ultrasound device's name.
    pub us_device: String,
}

impl Default for PlusNames {
    fn default() -> Self {
        Self {
            optical_device: "optical".into(),
            us_device: "us".into(),
        }
    }
}

fn ns(seconds: f64) -> u64 {
    // One nanosecond added: a stamp of 0 means "no time".
    (seconds.max(0.0) * 1e9).round() as u64 + 1
}

/// The samples of the sequence file at `path`, as `(service, arrival time in ns of the
/// file's clock, sample)`, in arrival order.
///
/// # Errors
/// The file's read or parse error, as text.
pub fn samples(path: &Path, names: &PlusNames) -> Result<Vec<(String, u64, Sample)>, String> {
    let sequence = Sequence::read(path).map_err(|e| e.to_string())?;
    let all = sequence.transform_names();
    let to_tracker: Vec<&str> = all
        .iter()
        .copied()
        .filter(|n| n.ends_with("ToTrackerTransform"))
        .collect();
    let tools: Vec<(&str, String)> = if to_tracker.is_empty() {
        all.iter()
            .map(|n| (*n, n.trim_end_matches("Transform").to_string()))
            .collect()
    } else {
        to_tracker
            .iter()
            .map(|n| (*n, n.trim_end_matches("ToTrackerTransform").to_string()))
            .collect()
    };
    let optical_service = posebus_shm_schema::services::device_frames(&names.optical_device);
    let us_service = posebus_shm_schema::services::device_frames(&names.us_device);
    let optical_name = Name::new(&names.optical_device).map_err(|e| e.to_string())?;
    let us_name = Name::new(&names.us_device).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for (index, frame) in sequence.frames().iter().enumerate() {
        let Some(t_s) = frame.timestamp_s() else {
            continue;
        };
        let t_meas = ns(t_s);
        let t_arrival = frame
            .unfiltered_timestamp_s()
            .map(ns)
            .unwrap_or(t_meas)
            .max(t_meas);
        let stamp = Stamp {
            seq: 0,
            t_meas_ns: t_meas,
            t_arrival_ns: t_arrival,
            t_publish_ns: 0,
            device_frame: frame.frame_number().unwrap_or(index as u64),
            provenance: provenance::REPLAY,
            reserved: 0,
        };
        if !tools.is_empty() {
            let mut optical = OpticalFrame::EMPTY;
            optical.stamp = stamp;
            optical.device = optical_name;
            for (transform, tool_name) in tools.iter().take(MAX_TOOLS) {
                let Some(record) = frame.transform(transform) else {
                    continue;
                };
                let mut tool = OpticalTool::EMPTY;
                tool.name = Name::new(tool_name).map_err(|e| format!("{tool_name}: {e}"))?;
                match record.to_isometry() {
                    Ok(pose) if record.is_ok() => {
                        let (position_mm, orientation_wxyz) = parts_from_isometry(&pose);
                        tool.tracker_from_tool = Pose {
                            position_mm,
                            orientation_wxyz,
                        };
                        tool.flags = tool_flags::TRANSFORM_VALID;
                    }
                    _ => tool.flags = tool_flags::MISSING,
                }
                optical.tools[optical.tool_count as usize] = tool;
                optical.tool_count += 1;
            }
            out.push((
                optical_service.clone(),
                t_arrival,
                Sample::Optical(Box::new(optical)),
            ));
        }
        if let Some(pixels) = sequence.image(index) {
            let mut header = UsFrameHeader::EMPTY;
            header.stamp = stamp;
            header.device = us_name;
            header.width = sequence.width();
            header.height = sequence.height();
            header.stride_bytes = sequence.width();
            header.format = pixel_format::GRAY8;
            out.push((
                us_service.clone(),
                t_arrival,
                Sample::Us(Box::new(header), pixels.to_vec()),
            ));
        }
    }
    out.sort_by_key(|(_, t, _)| *t);
    Ok(out)
}
