//! Writes a simulated water-tank session as files: the tracker stream and the video as PLUS
//! sequence files (what `posebus calibrate temporal` reads), and the video as a lossless
//! FFV1 Matroska file (what `posebus-us` plays as a live source).

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::videoio;
use posebus_seqfile::{Compression, Frame, SequenceBuilder, TransformRecord, TransformStatus};

use crate::watertank::WaterTank;

/// The files of a session.
#[derive(Debug, Clone)]
pub struct SessionFiles {
    /// `tracker.igs.mha`: `ProbeToTrackerTransform` per tracker sample.
    pub tracker: PathBuf,
    /// `video.igs.mha`: the frames with their time stamps.
    pub video: PathBuf,
    /// `video.mkv`: the same frames, FFV1 (lossless), at the session's frame rate.
    pub video_file: PathBuf,
    /// Tracker samples written.
    pub tracker_samples: usize,
    /// Video frames written.
    pub video_frames: usize,
}

/// Simulates `duration_s` seconds of `tank` and writes them into `dir`.
///
/// # Errors
/// When a file cannot be written or OpenCV cannot encode FFV1.
pub fn write_session(
    tank: &WaterTank,
    duration_s: f64,
    dir: &Path,
) -> anyhow::Result<SessionFiles> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let files = SessionFiles {
        tracker: dir.join("tracker.igs.mha"),
        video: dir.join("video.igs.mha"),
        video_file: dir.join("video.mkv"),
        tracker_samples: 0,
        video_frames: 0,
    };

    let mut tracker = SequenceBuilder::tracker_only();
    let samples = tank.tracker_samples(duration_s);
    for (k, sample) in samples.iter().enumerate() {
        let mut frame = Frame::new();
        let matrix = sample.tracker_from_probe.to_homogeneous();
        let mut row_major = [0.0; 16];
        for (i, value) in row_major.iter_mut().enumerate() {
            *value = matrix[(i / 4, i % 4)];
        }
        frame
            .set_transform(
                "ProbeToTrackerTransform",
                &TransformRecord {
                    matrix: row_major,
                    status: Some(TransformStatus::Ok),
                },
            )?
            .set_timestamp_s(sample.t_s)
            .set_frame_number(k as u64);
        tracker.push_frame(frame)?;
    }
    tracker.build().write(&files.tracker, Compression::None)?;

    let (w, h) = (tank.width, tank.height);
    let mut video = SequenceBuilder::image(w, h)?;
    let fourcc = videoio::VideoWriter::fourcc('F', 'F', 'V', '1')?;
    let path = files
        .video_file
        .to_str()
        .context("the video path is not UTF-8")?;
    let mut writer =
        videoio::VideoWriter::new(path, fourcc, tank.fps, Size::new(w as i32, h as i32), false)?;
    anyhow::ensure!(
        writer.is_opened()?,
        "OpenCV cannot write FFV1 video to {path}"
    );
    let mut pixels = vec![0u8; w as usize * h as usize];
    let times = tank.frame_times_s(duration_s);
    for (k, &t_s) in times.iter().enumerate() {
        tank.render(k as u64, &mut pixels);
        let mut frame = Frame::new();
        frame.set_timestamp_s(t_s).set_frame_number(k as u64);
        video.push_image_frame(frame, &pixels)?;
        let mat = Mat::new_rows_cols_with_data(h as i32, w as i32, &pixels)?;
        writer.write(&mat)?;
    }
    writer.release()?;
    // Uncompressed: speckle hardly compresses, and zlib would take most of the run.
    video.build().write(&files.video, Compression::None)?;
    Ok(SessionFiles {
        tracker_samples: samples.len(),
        video_frames: times.len(),
        ..files
    })
}
