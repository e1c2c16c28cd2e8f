//! Video sources through OpenCV: a V4L2 grabber, a file played live, or frames drawn here.
//!
//! A frame is taken in two steps, as OpenCV does: [`VideoInput::grab`] waits for the next
//! frame and stamps its arrival right after the grab; [`VideoInput::retrieve_into`] decodes
//! or converts it straight into the caller's memory (the loaned shared-memory slice).
//!
//! Copies per frame, in order:
//! - V4L2 or file, BGR published: the device's buffer (or FFmpeg's decoded picture) is
//!   converted by OpenCV into the shared-memory slice: one write.
//! - V4L2 or file, gray published: OpenCV's BGR picture (`decoded`), then one conversion
//!   into the shared-memory slice: two writes, the second a third of the size.
//! - Synthetic: drawn in the shared-memory slice: no copy.
//! - A frame whose size differs from the configured one is resized first (one more write).

use std::mem::MaybeUninit;

use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::{imgproc, videoio};
use posebus_config::{PixelFormat, UsDevice, VideoSource};
use posebus_shm_schema::clock;

/// Why a source failed.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The device or file could not be opened.
    #[error("cannot open {what}: {why}")]
    Open {
        /// The device or file.
        what: String,
        /// What OpenCV said, or that it opened nothing.
        why: String,
    },
    /// The source stopped delivering frames (device gone, file unreadable).
    #[error("{what} stopped delivering frames")]
    Lost {
        /// The device or file.
        what: String,
    },
    /// A frame could not be decoded or converted.
    #[error("frame {frame}: {why}")]
    Frame {
        /// The source frame number.
        frame: u64,
        /// What went wrong.
        why: String,
    },
}

/// One grabbed frame, before retrieval.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grabbed {
    /// Host clock right after the grab.
    pub t_arrival_ns: u64,
    /// When the source captured it: a paced source's due time (it may be grabbed later,
    /// from the backlog), a V4L2 frame's kernel time stamp when it is one of this host's
    /// clock, else the arrival time.
    pub t_capture_ns: u64,
    /// The source's frame number (0 for its first frame; counts skipped frames too).
    pub source_frame: u64,
}

/// Frames a source keeps for a driver that fell behind: a paced source plays a device with
/// this many capture buffers, and V4L2 devices are asked for as many (OpenCV's default is
/// 4; 8 ride out the stalls of a shared host at 25 fps).
pub const BACKLOG_FRAMES: u64 = 8;

enum Input {
    Capture(videoio::VideoCapture),
    Synthetic,
}

/// An open video source.
pub struct VideoInput {
    input: Input,
    what: String,
    config: UsDevice,
    /// Live pacing of files and synthetic frames: frame k is due at `start_ns + k * period`.
    paced: bool,
    looped: bool,
    period_ns: u64,
    start_ns: u64,
    /// The next source frame number.
    next_frame: u64,
    first_arrival_ns: Option<u64>,
    decoded: Mat,
    resized: Mat,
    /// OpenCV's frames have the published size and BGR format: retrieve them straight
    /// into the shared-memory slice (cleared for good when one did not fit).
    retrieve_direct: bool,
    grabbed: Option<Grabbed>,
    /// Frames that arrived in another size than configured (resized).
    pub resized_frames: u64,
    /// Frames OpenCV retrieved straight into the shared-memory slice.
    pub in_place_frames: u64,
    dropped_total: u64,
}

impl VideoInput {
    /// Opens the device's source; `rate_hz` paces files and synthetic frames.
    ///
    /// # Errors
    /// [`SourceError::Open`] when the device or file does not open.
    pub fn open(config: &UsDevice, rate_hz: f64) -> Result<Self, SourceError> {
        let (input, what, paced, looped) = match &config.source {
            VideoSource::V4l2(path) => {
                let what = path.display().to_string();
                let capture = open_capture(&what, videoio::CAP_V4L2, |c| {
                    c.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(config.width))?;
                    c.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(config.height))?;
                    c.set(videoio::CAP_PROP_FPS, rate_hz)?;
                    c.set(videoio::CAP_PROP_BUFFERSIZE, BACKLOG_FRAMES as f64)?;
                    // Devices refuse settings by ignoring them: say what they chose.
                    let (w, h, fps) = (
                        c.get(videoio::CAP_PROP_FRAME_WIDTH)?,
                        c.get(videoio::CAP_PROP_FRAME_HEIGHT)?,
                        c.get(videoio::CAP_PROP_FPS)?,
                    );
                    if (w, h) != (f64::from(config.width), f64::from(config.height))
                        || (fps - rate_hz).abs() > 0.01 * rate_hz
                    {
                        tracing::warn!(
                            "{}: the device delivers {w}x{h} at {fps} fps, not the configured {}x{} at {rate_hz} (frames are resized; loss counts assume the configured rate)",
                            path.display(),
                            config.width,
                            config.height
                        );
                    }
                    Ok(())
                })?;
                (Input::Capture(capture), what, false, false)
            }
            VideoSource::File { path, looped } => {
                let what = path.display().to_string();
                let capture = open_capture(&what, videoio::CAP_FFMPEG, |_| Ok(()))?;
                (Input::Capture(capture), what, true, *looped)
            }
            VideoSource::Synthetic => (Input::Synthetic, "synthetic frames".into(), true, false),
        };
        Ok(Self {
            input,
            what,
            config: config.clone(),
            paced,
            looped,
            period_ns: (1e9 / rate_hz).round() as u64,
            start_ns: 0,
            next_frame: 0,
            first_arrival_ns: None,
            decoded: Mat::default(),
            resized: Mat::default(),
            retrieve_direct: config.format == PixelFormat::Bgr8,
            grabbed: None,
            resized_frames: 0,
            in_place_frames: 0,
            dropped_total: 0,
        })
    }

    /// The source, for messages.
    pub fn describe(&self) -> &str {
        &self.what
    }

    /// Bytes of one published frame (rows without padding).
    pub fn frame_bytes(&self) -> usize {
        self.row_bytes() * self.config.height as usize
    }

    /// Bytes of one row.
    pub fn row_bytes(&self) -> usize {
        self.config.width as usize * self.config.format.bytes_per_pixel()
    }

    /// Waits for the next frame and grabs it. `Ok(None)`: the file ended (and does not
    /// loop), or `stop` asked to stop while waiting.
    ///
    /// A paced source behaves like a capture device with [`BACKLOG_FRAMES`] buffers: a
    /// driver that falls behind (a stalled host) gets the buffered frames at once, and only
    /// frames older than the backlog are lost (counted as dropped), as the device would
    /// have overwritten them.
    ///
    /// # Errors
    /// [`SourceError::Lost`] when the device stops delivering.
    pub fn grab(&mut self, stop: &impl Fn() -> bool) -> Result<Option<Grabbed>, SourceError> {
        self.grabbed = None;
        if stop() {
            return Ok(None);
        }
        if self.paced {
            if self.start_ns == 0 {
                self.start_ns = clock::now_ns();
            }
            let due = |input: &Self, frame: u64| input.start_ns + frame * input.period_ns;
            let mut skipped = 0;
            while clock::now_ns() >= due(self, self.next_frame + BACKLOG_FRAMES) {
                if stop() {
                    return Ok(None);
                }
                if skipped == BACKLOG_FRAMES {
                    // Decoding cannot keep up with the rate: play on from now, slower
                    // than the rate, instead of chasing a deadline that runs away.
                    let behind = (clock::now_ns() - due(self, self.next_frame)) / self.period_ns;
                    self.start_ns += behind * self.period_ns;
                    break;
                }
                // A capture device's buffers are full: this frame was overwritten.
                let more = self.advance()?;
                self.dropped_total += 1;
                skipped += 1;
                if !more {
                    return Ok(None);
                }
            }
            if clock::sleep_until_ns(due(self, self.next_frame), stop).is_err() || stop() {
                return Ok(None);
            }
        }
        let asked_ns = clock::now_ns();
        if !self.grab_one()? {
            return Ok(None);
        }
        let t_arrival_ns = clock::now_ns();
        if !self.paced {
            let first = *self.first_arrival_ns.get_or_insert(t_arrival_ns);
            let lost = live_frames_lost(
                self.next_frame,
                t_arrival_ns - first,
                t_arrival_ns - asked_ns,
                self.period_ns,
            );
            self.dropped_total += lost;
            self.next_frame += lost;
        }
        let t_capture_ns = if self.paced {
            self.start_ns + self.next_frame * self.period_ns
        } else {
            self.device_stamp_ns(t_arrival_ns).unwrap_or(t_arrival_ns)
        };
        let grabbed = Grabbed {
            t_arrival_ns,
            t_capture_ns,
            source_frame: self.next_frame,
        };
        self.next_frame += 1;
        self.grabbed = Some(grabbed);
        Ok(Some(grabbed))
    }

    /// The capture time the device stamped on the frame just grabbed, when it is one of
    /// this host's clock: OpenCV's V4L2 backend reports the kernel's buffer time stamp
    /// (`CLOCK_MONOTONIC` for UVC grabbers) as the position in milliseconds. Anything not
    /// within the two seconds before arrival is not such a stamp.
    fn device_stamp_ns(&self, t_arrival_ns: u64) -> Option<u64> {
        let Input::Capture(capture) = &self.input else {
            return None;
        };
        let ms = capture.get(videoio::CAP_PROP_POS_MSEC).ok()?;
        if !(ms.is_finite() && ms > 0.0) {
            return None;
        }
        let stamp_ns = (ms * 1e6) as u64;
        (stamp_ns <= t_arrival_ns && t_arrival_ns - stamp_ns < 2_000_000_000).then_some(stamp_ns)
    }

    /// Frames lost since the source was opened (including those skipped right before the
    /// end of a file).
    pub fn dropped_total(&self) -> u64 {
        self.dropped_total
    }

    /// Skips one frame of a paced source; false at the end of a file.
    fn advance(&mut self) -> Result<bool, SourceError> {
        if !self.grab_one()? {
            return Ok(false);
        }
        self.next_frame += 1;
        Ok(true)
    }

    /// Grabs one frame from the capture (restarting a looped file at its end).
    fn grab_one(&mut self) -> Result<bool, SourceError> {
        let Input::Capture(capture) = &mut self.input else {
            return Ok(true);
        };
        match capture.grab() {
            Ok(true) => return Ok(true),
            Ok(false) => {}
            // OpenCV raised: the device or the file failed, not the end of the stream.
            Err(e) => {
                return Err(SourceError::Frame {
                    frame: self.next_frame,
                    why: e.message,
                });
            }
        }
        if !self.paced {
            return Err(SourceError::Lost {
                what: self.what.clone(),
            });
        }
        if !self.looped {
            return Ok(false);
        }
        let restarted = capture
            .set(videoio::CAP_PROP_POS_FRAMES, 0.0)
            .unwrap_or(false)
            && capture.grab().unwrap_or(false);
        if restarted {
            Ok(true)
        } else {
            Err(SourceError::Lost {
                what: self.what.clone(),
            })
        }
    }

    /// Decodes or draws the grabbed frame into `dst`, which must hold
    /// [`frame_bytes`](Self::frame_bytes). Writes every byte of `dst` when it returns `Ok`.
    ///
    /// # Errors
    /// [`SourceError::Frame`] when nothing was grabbed or the frame cannot be converted.
    pub fn retrieve_into(&mut self, dst: &mut [MaybeUninit<u8>]) -> Result<(), SourceError> {
        let grabbed = self.grabbed.ok_or(SourceError::Frame {
            frame: self.next_frame,
            why: "no frame grabbed".into(),
        })?;
        let frame = grabbed.source_frame;
        let fail = |e: opencv::Error| SourceError::Frame {
            frame,
            why: e.message,
        };
        if dst.len() != self.frame_bytes() {
            return Err(SourceError::Frame {
                frame,
                why: format!("{} bytes given for {}", dst.len(), self.frame_bytes()),
            });
        }
        let (rows, cols) = (self.config.height as i32, self.config.width as i32);
        let typ = match self.config.format {
            PixelFormat::Gray8 => opencv::core::CV_8UC1,
            PixelFormat::Bgr8 => opencv::core::CV_8UC3,
        };
        let row_bytes = self.row_bytes();
        // SAFETY: `dst` is a live, exclusively borrowed buffer of exactly rows * row_bytes
        // bytes (checked above) that outlives the Mat; OpenCV writes into it and never
        // frees it (a Mat over user data does not own it).
        let over_dst = |dst: &mut [MaybeUninit<u8>]| unsafe {
            Mat::new_rows_cols_with_data_unsafe(rows, cols, typ, dst.as_mut_ptr().cast(), row_bytes)
        };
        let mut out = over_dst(dst).map_err(fail)?;
        let data = out.data();
        let not_decoded = || SourceError::Frame {
            frame,
            why: "the frame did not decode".into(),
        };
        match &mut self.input {
            Input::Synthetic => draw_synthetic(&mut out, frame).map_err(fail)?,
            Input::Capture(capture) if self.retrieve_direct => {
                // OpenCV copies its decoded frame into `out`, the slice: the frame's one
                // copy. A frame of another size or type makes it allocate `out` anew
                // instead: then that frame is converted below, and later ones go through
                // `decoded`.
                if !capture.retrieve(&mut out, 0).map_err(fail)? || out.empty() {
                    return Err(not_decoded());
                }
                if out.data() == data {
                    self.in_place_frames += 1;
                } else {
                    self.retrieve_direct = false;
                    self.decoded = std::mem::replace(&mut out, over_dst(dst).map_err(fail)?);
                    self.fit_decoded(&mut out).map_err(fail)?;
                }
            }
            Input::Capture(capture) => {
                if !capture.retrieve(&mut self.decoded, 0).map_err(fail)? || self.decoded.empty() {
                    return Err(not_decoded());
                }
                self.fit_decoded(&mut out).map_err(fail)?;
            }
        }
        // OpenCV reallocates an output whose size or type does not fit instead of failing:
        // then the pixels are not in `dst` and the frame must not be published.
        if out.data() != data {
            return Err(SourceError::Frame {
                frame,
                why: "OpenCV wrote the frame elsewhere".into(),
            });
        }
        Ok(())
    }

    /// Resizes (when its size is not the configured one) and converts the decoded frame
    /// into `out`.
    fn fit_decoded(&mut self, out: &mut Mat) -> opencv::Result<()> {
        let size = Size::new(self.config.width as i32, self.config.height as i32);
        let mut source = &self.decoded;
        if self.decoded.size()? != size {
            imgproc::resize_def(&self.decoded, &mut self.resized, size)?;
            self.resized_frames += 1;
            source = &self.resized;
        }
        convert(source, out, self.config.format)
    }
}

/// Frames a live device delivered that were lost before the one just grabbed, which the
/// driver would number `next_frame`: `since_first_ns` after the first frame arrived, from a
/// grab that waited `waited_ns`.
///
/// A live device delivers one frame per period. A grab that had to wait got a frame that
/// just arrived, so its number follows from the time since the first one; a grab that
/// returned at once took a buffered frame, the next in line (a burst after a stall is not
/// a loss). The device clock's drift against the host's (tens of ppm) makes the count
/// slowly wrong over hours.
fn live_frames_lost(next_frame: u64, since_first_ns: u64, waited_ns: u64, period_ns: u64) -> u64 {
    if waited_ns <= period_ns / 4 {
        return 0;
    }
    let expected = (since_first_ns as f64 / period_ns as f64).round() as u64;
    expected.saturating_sub(next_frame)
}

fn open_capture(
    what: &str,
    api: i32,
    configure: impl FnOnce(&mut videoio::VideoCapture) -> opencv::Result<()>,
) -> Result<videoio::VideoCapture, SourceError> {
    let error = |why: String| SourceError::Open {
        what: what.to_string(),
        why,
    };
    let mut capture = videoio::VideoCapture::from_file(what, api).map_err(|e| error(e.message))?;
    // OpenCV reports a missing device or unreadable file as a capture that is not open.
    if !capture.is_opened().map_err(|e| error(e.message))? {
        return Err(error(
            "OpenCV opened nothing (no such device, or not a video)".into(),
        ));
    }
    configure(&mut capture).map_err(|e| error(e.message))?;
    Ok(capture)
}

/// Converts a decoded picture (BGR, or gray from some backends) into `out`'s format.
fn convert(source: &Mat, out: &mut Mat, format: PixelFormat) -> opencv::Result<()> {
    let code = match (source.channels(), format) {
        (3, PixelFormat::Gray8) => Some(imgproc::COLOR_BGR2GRAY),
        (1, PixelFormat::Bgr8) => Some(imgproc::COLOR_GRAY2BGR),
        (4, PixelFormat::Gray8) => Some(imgproc::COLOR_BGRA2GRAY),
        (4, PixelFormat::Bgr8) => Some(imgproc::COLOR_BGRA2BGR),
        _ => None,
    };
    match code {
        Some(code) => imgproc::cvt_color_def(source, out, code),
        None => source.copy_to(out),
    }
}

/// The synthetic picture of frame `frame`: a dark field, a bright horizontal band that
/// moves up and down (like the water-tank bottom), and the frame number in the first
/// eight bytes of the first row (little-endian), so a consumer can check that a frame's
/// pixels belong to its header. Written with plain fills: as fast as a copy into the
/// frame, where OpenCV's `set_to` and `rectangle` took about 1.5 times as long (and longer
/// still when they woke its worker threads).
fn draw_synthetic(out: &mut Mat, frame: u64) -> opencv::Result<()> {
    let rows = out.rows() as usize;
    let row_bytes = out.cols() as usize * out.elem_size()?;
    let phase = frame as f64 * 0.08;
    let band_top = (rows as f64 * (0.5 + 0.3 * phase.sin())) as usize;
    let band = band_top..(band_top + (rows / 60).max(2)).min(rows);
    let bytes = out.data_bytes_mut()?;
    // One fill of the whole frame: the C library's long-fill path, which skips reading the
    // cold destination first (row-sized fills do not).
    bytes.fill(20);
    bytes[band.start * row_bytes..band.end * row_bytes].fill(220);
    let n = bytes.len().min(8);
    bytes[..n].copy_from_slice(&frame.to_le_bytes()[..n]);
    Ok(())
}

/// The frame number a synthetic frame carries in its first eight bytes.
pub fn synthetic_frame_number(pixels: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(pixels.get(..8)?.try_into().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: u64 = 40_000_000;

    #[test]
    fn a_burst_of_buffered_frames_after_a_stall_is_no_loss() {
        // Frames 0..=10 on time, then a stall until 610 ms: frames 11..=15 come buffered
        // at once, and frame 16 is waited for at 640 ms.
        let mut next = 11;
        for k in 0..5u64 {
            assert_eq!(
                live_frames_lost(next, 610_000_000 + k * 100_000, 50_000, PERIOD),
                0
            );
            next += 1;
        }
        assert_eq!(live_frames_lost(next, 640_000_000, 30_000_000, PERIOD), 0);
    }

    #[test]
    fn frames_that_never_came_are_lost() {
        // After frame 10 the next grab waits until 560 ms: frames 11..=13 never came.
        assert_eq!(live_frames_lost(11, 560_000_000, 150_000_000, PERIOD), 3);
        // On time: nothing lost.
        assert_eq!(live_frames_lost(11, 440_000_000, 39_000_000, PERIOD), 0);
    }
}
