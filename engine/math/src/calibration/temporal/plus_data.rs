//! Temporal calibration on real recordings: the PLUS water-tank data of the shared data
//! folder (PlusLibData, BSD-3), when the checkout has it beside it (skipped otherwise).
//!
//! The reader here is a minimal test-only one (uncompressed or zlib MetaIO, per-frame
//! `Timestamp` and one transform); the real reader is the `posebus-seqfile` crate.

use std::collections::HashMap;
use std::io::Read;
use std::path::PathBuf;

use nalgebra::Vector3;

use super::{GrayImage, LagMetric, LagOptions, LineParams, Signal};
use super::{detect_line, estimate_lag, principal_axis_positions};

/// A file of the shared data beside the checkout; `None` (the test is skipped) where the
/// checkout has none, but under CI (`CI` set) a missing file fails the test.
#[expect(clippy::disallowed_macros, reason = "a test says what it skipped")]
fn data_file(name: &str) -> Option<Vec<u8>> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/plus")
        .join(name);
    match std::fs::read(&path) {
        Ok(bytes) => Some(bytes),
        Err(e) if std::env::var_os("CI").is_some() => {
            panic!("{}: {e} (CI needs the shared data)", path.display())
        }
        Err(e) => {
            eprintln!("SKIPPED: {}: {e}", path.display());
            None
        }
    }
}

/// The text header (`Key = Value` lines up to `ElementDataFile = LOCAL`) and the bytes
/// after it.
fn split_header(file: &[u8]) -> (HashMap<String, String>, &[u8]) {
    let marker = b"ElementDataFile = LOCAL";
    let at = file
        .windows(marker.len())
        .position(|w| w == marker)
        .expect("no ElementDataFile line");
    let data_start = at + file[at..].iter().position(|&b| b == b'\n').unwrap() + 1;
    let header = std::str::from_utf8(&file[..at]).expect("a text header");
    let fields = header
        .lines()
        .filter_map(|line| line.split_once('='))
        .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
        .collect();
    (fields, &file[data_start..])
}

fn frame_times(fields: &HashMap<String, String>, frames: usize) -> Vec<f64> {
    (0..frames)
        .map(|i| {
            fields[&format!("Seq_Frame{i:04}_Timestamp")]
                .parse()
                .unwrap()
        })
        .collect()
}

/// The tracked probe positions (mm) and their times (s), frames with status OK only.
fn probe_positions() -> Option<(Vec<f64>, Vec<Vector3<f64>>)> {
    let file = data_file("WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha")?;
    let (fields, _) = split_header(&file);
    let frames: usize = fields["DimSize"].split_whitespace().nth(2)?.parse().ok()?;
    let times = frame_times(&fields, frames);
    let (mut t_s, mut positions) = (Vec::new(), Vec::new());
    for (i, t) in times.into_iter().enumerate() {
        if fields[&format!("Seq_Frame{i:04}_ProbeToTrackerTransformStatus")] != "OK" {
            continue;
        }
        let m: Vec<f64> = fields[&format!("Seq_Frame{i:04}_ProbeToTrackerTransform")]
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        t_s.push(t);
        positions.push(Vector3::new(m[3], m[7], m[11]));
    }
    Some((t_s, positions))
}

/// Width, height, frame times and the decompressed 8-bit frames.
fn video() -> Option<(usize, usize, Vec<f64>, Vec<u8>)> {
    let file = data_file("WaterTankBottomTranslationVideoBuffer.igs.mha")?;
    let (fields, data) = split_header(&file);
    let dims: Vec<usize> = fields["DimSize"]
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(fields["ElementType"], "MET_UCHAR");
    let compressed: usize = fields["CompressedDataSize"].parse().unwrap();
    let mut pixels = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    flate2::read::ZlibDecoder::new(&data[..compressed])
        .read_to_end(&mut pixels)
        .unwrap();
    assert_eq!(pixels.len(), dims[0] * dims[1] * dims[2]);
    Some((dims[0], dims[1], frame_times(&fields, dims[2]), pixels))
}

/// The line depth of every frame where a line is found.
fn depth_signal() -> Option<(Signal, usize)> {
    let (width, height, times, pixels) = video()?;
    let (mut t_s, mut depth_px) = (Vec::new(), Vec::new());
    for (t, frame) in times.iter().zip(pixels.chunks_exact(width * height)) {
        let image = GrayImage::new(width, height, width, frame).unwrap();
        if let Some(line) = detect_line(image, None, &LineParams::default()) {
            t_s.push(*t);
            depth_px.push(line.depth_px);
        }
    }
    Some((Signal::new(t_s, depth_px).unwrap(), times.len()))
}

fn swing(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::MIN, f64::max);
    let min = values.iter().copied().fold(f64::MAX, f64::min);
    max - min
}

#[test]
fn the_tank_bottom_is_found_in_real_ultrasound_frames() {
    let Some((depth, frames)) = depth_signal() else {
        return; // No shared data beside this checkout.
    };
    assert_eq!(frames, 201);
    // Found: a line in all 201 frames, the depth swinging 267 px (154 to 421 px).
    assert!(
        depth.len() >= 199,
        "a line in {} of {frames} frames",
        depth.len()
    );
    let swing_px = swing(depth.value());
    assert!(swing_px > 200.0, "the depth swings {swing_px} px");
}

#[test]
fn real_tracker_and_video_streams_align() {
    let (Some((t_s, positions)), Some((depth, _))) = (probe_positions(), depth_signal()) else {
        return; // No shared data beside this checkout.
    };
    let tracker = principal_axis_positions(&t_s, &positions).unwrap();
    let swing_mm = swing(tracker.value());
    assert!(swing_mm > 20.0, "the probe swings {swing_mm} mm");
    let found = estimate_lag(&tracker, &depth, &LagOptions::default()).unwrap();
    // Found: +64.1 ms, NCC 0.981 (7 s windows of the recording give 54-67 ms).
    assert!(found.quality > 0.97, "{found:?}");
    assert!((0.04..0.09).contains(&found.lag_s), "{found:?}");
    assert!(
        found.first_samples > 600 && found.second_samples > 190,
        "{found:?}"
    );
    // The motion is nearly sinusoidal (0.85 s period), so the other polarity matches half
    // a period away almost as well; it must still lose clearly.
    assert!(
        found.other_polarity_quality.unwrap() < found.quality - 0.05,
        "{found:?}"
    );
    // The same lag the other way round.
    let options = LagOptions {
        min_swing_first: 30.0,
        min_swing_second: 8.0,
        ..LagOptions::default()
    };
    let back = estimate_lag(&depth, &tracker, &options).unwrap();
    assert_eq!(back.polarity, found.polarity);
    assert!(
        (back.lag_s + found.lag_s).abs() < 1e-3,
        "{back:?} vs {found:?}"
    );
    // SSD agrees.
    let options = LagOptions {
        metric: LagMetric::Ssd,
        ..LagOptions::default()
    };
    let ssd = estimate_lag(&tracker, &depth, &options).unwrap();
    assert!(
        (ssd.lag_s - found.lag_s).abs() < 1e-3,
        "{ssd:?} vs {found:?}"
    );
}
