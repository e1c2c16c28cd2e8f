//! The ultrasound pane: the newest frame, checked, scaled to fit its cell and kept as a
//! BGR image, so that the shared-memory sample is released at once.
//!
//! A frame whose layout the display cannot show (unknown pixel format, a payload that does
//! not match its header) is not drawn: the pane says it is unsupported and why. The
//! transport already rejects such frames; the display checks again because it reads the
//! bytes itself.

use core::ffi::c_void;

use opencv::core::{Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;
use posebus_shm_schema::{MAX_IMAGE_SIDE, UsFrameHeader, pixel_format};

use crate::layout::{PixelRect, fit};

/// Why a frame cannot be shown.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Unsupported {
    /// The pixel format is not one of [`pixel_format`].
    Format(u32),
    /// A side is 0 or larger than [`MAX_IMAGE_SIDE`].
    Size {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// A row is shorter than its pixels.
    Stride,
    /// The payload does not have the length the header describes.
    Payload {
        /// What the header describes.
        expected: usize,
        /// What arrived.
        got: usize,
    },
}

impl core::fmt::Display for Unsupported {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Format(format) => write!(f, "unknown pixel format {format}"),
            Self::Size { width, height } => write!(f, "size {width} x {height}"),
            Self::Stride => write!(f, "rows shorter than their pixels"),
            Self::Payload { expected, got } => {
                write!(f, "{got} bytes where the header describes {expected}")
            }
        }
    }
}

/// The layout of a frame the display can show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride_bytes: u32,
    /// Bytes per pixel (1: gray, 3: BGR).
    pub channels: u32,
}

/// Checks that a frame's header describes a showable image of exactly `payload_len` bytes.
///
/// # Errors
/// [`Unsupported`]: what is wrong with it.
pub fn check(header: &UsFrameHeader, payload_len: usize) -> Result<FrameGeometry, Unsupported> {
    let channels =
        pixel_format::bytes_per_pixel(header.format).ok_or(Unsupported::Format(header.format))?;
    let (width, height) = (header.width, header.height);
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(Unsupported::Size { width, height });
    }
    if u64::from(header.stride_bytes) < u64::from(width) * u64::from(channels) {
        return Err(Unsupported::Stride);
    }
    let expected = header.stride_bytes as usize * height as usize;
    if expected != payload_len {
        return Err(Unsupported::Payload {
            expected,
            got: payload_len,
        });
    }
    Ok(FrameGeometry {
        width,
        height,
        stride_bytes: header.stride_bytes,
        channels,
    })
}

/// The newest ultrasound frame, ready to be copied onto the canvas.
pub struct VideoPane {
    /// The device's name.
    pub device: String,
    /// The channel the frames come from.
    pub service: String,
    resized: Mat,
    image: Mat,
    placed: Option<PixelRect>,
    /// The header of the frame shown.
    pub header: Option<UsFrameHeader>,
    /// Why the newest frame is not shown, if it could not be.
    pub unsupported: Option<String>,
    /// Frames shown so far.
    pub frames_shown: u64,
}

impl VideoPane {
    /// An empty pane for the device `device` (frames on `service`).
    pub fn new(device: &str, service: &str) -> Self {
        Self {
            device: device.to_string(),
            service: service.to_string(),
            resized: Mat::default(),
            image: Mat::default(),
            placed: None,
            header: None,
            unsupported: None,
            frames_shown: 0,
        }
    }

    /// Takes a frame: scales it to fit `area` and keeps it as BGR. A frame the display
    /// cannot show leaves the pane saying why (and shows no stale image as if current).
    pub fn show(&mut self, header: &UsFrameHeader, payload: &[u8], area: PixelRect) {
        self.header = Some(*header);
        match self.convert(header, payload, area) {
            Ok(()) => {
                self.unsupported = None;
                self.frames_shown += 1;
            }
            Err(why) => {
                self.placed = None;
                self.unsupported = Some(why);
            }
        }
    }

    fn convert(
        &mut self,
        header: &UsFrameHeader,
        payload: &[u8],
        area: PixelRect,
    ) -> Result<(), String> {
        let geometry = check(header, payload.len()).map_err(|e| e.to_string())?;
        let placed = fit(geometry.width, geometry.height, area).ok_or("nowhere to draw it")?;
        let typ = if geometry.channels == 1 {
            opencv::core::CV_8UC1
        } else {
            opencv::core::CV_8UC3
        };
        let cv = |e: opencv::Error| e.to_string();
        // SAFETY: `check` proved that `payload` holds `height` rows of `stride_bytes` bytes,
        // each starting with `width * channels` pixel bytes; OpenCV only reads through this
        // header, which is dropped before `payload`'s borrow ends.
        let source = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                geometry.height as i32,
                geometry.width as i32,
                typ,
                payload.as_ptr().cast::<c_void>().cast_mut(),
                geometry.stride_bytes as usize,
            )
        }
        .map_err(cv)?;
        imgproc::resize(
            &source,
            &mut self.resized,
            Size::new(placed.width, placed.height),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )
        .map_err(cv)?;
        drop(source);
        if geometry.channels == 1 {
            imgproc::cvt_color_def(&self.resized, &mut self.image, imgproc::COLOR_GRAY2BGR)
                .map_err(cv)?;
        } else {
            self.resized.copy_to(&mut self.image).map_err(cv)?;
        }
        self.placed = Some(placed);
        Ok(())
    }

    /// The image to draw and where, if the newest frame could be shown.
    pub fn image(&self) -> Option<(&Mat, PixelRect)> {
        self.placed.map(|p| (&self.image, p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_shm_schema::Name;

    fn header(width: u32, height: u32, stride: u32, format: u32) -> UsFrameHeader {
        let mut h = UsFrameHeader::EMPTY;
        h.device = Name::new("us").unwrap();
        (h.width, h.height, h.stride_bytes, h.format) = (width, height, stride, format);
        h
    }

    const AREA: PixelRect = PixelRect {
        x: 0,
        y: 0,
        width: 200,
        height: 100,
    };

    #[test]
    fn a_gray_frame_with_padded_rows_is_scaled_to_fit_as_bgr() {
        let (w, h, stride) = (40u32, 20u32, 48u32);
        let mut payload = vec![0u8; (stride * h) as usize];
        for row in 0..h as usize {
            for col in 0..w as usize {
                payload[row * stride as usize + col] = if col < 20 { 200 } else { 10 };
            }
        }
        let mut pane = VideoPane::new("us", "posebus/us/frames");
        pane.show(&header(w, h, stride, pixel_format::GRAY8), &payload, AREA);
        let (image, placed) = pane.image().expect("shown");
        assert_eq!((placed.width, placed.height), (200, 100));
        assert_eq!(
            (image.cols(), image.rows(), image.channels()),
            (200, 100, 3)
        );
        let left = *image.at_2d::<opencv::core::Vec3b>(50, 10).unwrap();
        let right = *image.at_2d::<opencv::core::Vec3b>(50, 190).unwrap();
        assert_eq!((left[0], right[0]), (200, 10));
        assert_eq!(pane.frames_shown, 1);
    }

    #[test]
    fn a_frame_of_unknown_format_or_wrong_size_is_reported_not_drawn() {
        let mut pane = VideoPane::new("us", "posebus/us/frames");
        pane.show(&header(4, 2, 12, pixel_format::BGR8), &[7; 24], AREA);
        assert!(pane.image().is_some());
        pane.show(&header(4, 2, 4, 9), &[0; 8], AREA);
        assert_eq!(pane.unsupported.as_deref(), Some("unknown pixel format 9"));
        assert!(
            pane.image().is_none(),
            "the previous image is not shown as current"
        );
        pane.show(&header(4, 2, 12, pixel_format::BGR8), &[0; 23], AREA);
        assert_eq!(
            pane.unsupported.as_deref(),
            Some("23 bytes where the header describes 24")
        );
        assert_eq!(
            check(&header(0, 2, 0, pixel_format::GRAY8), 0),
            Err(Unsupported::Size {
                width: 0,
                height: 2
            })
        );
        assert_eq!(
            check(&header(4, 2, 3, pixel_format::GRAY8), 6),
            Err(Unsupported::Stride)
        );
        assert_eq!(pane.frames_shown, 1);
    }
}
