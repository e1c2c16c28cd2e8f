//! What both readers share once a header is read: frames checked against the frame count,
//! pixel data checked against the geometry and decoded, problems collected or returned.

use std::collections::BTreeMap;

use crate::error::SequenceParseError;
use crate::field::Field;
use crate::frame::Frame;
use crate::inflate::{self, Outcome};
use crate::{PixelType, Sequence};

/// The problems of one read: returned at the first one (strict) or collected (lenient).
pub(crate) struct Problems {
    strict: bool,
    found: Vec<SequenceParseError>,
}

impl Problems {
    pub(crate) fn new(strict: bool) -> Problems {
        Problems {
            strict,
            found: Vec::new(),
        }
    }

    /// Notes a problem; in strict mode it is the error of the whole read.
    pub(crate) fn report(&mut self, problem: SequenceParseError) -> Result<(), SequenceParseError> {
        if self.strict {
            Err(problem)
        } else {
            self.found.push(problem);
            Ok(())
        }
    }

    pub(crate) fn into_vec(self) -> Vec<SequenceParseError> {
        self.found
    }
}

/// How the pixel data after the header is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Encoding {
    /// As is.
    Raw,
    /// One zlib stream, of the declared size when the header gives one.
    Zlib { declared_size: Option<u64> },
    /// One gzip member (NRRD).
    Gzip,
}

/// A header as a reader found it, before it is checked against the frames and the data.
pub(crate) struct RawHeader {
    /// Header keys kept for the round trip, in file order.
    pub header: Vec<Field>,
    /// Frames by index, each with the line of its first field.
    pub frames: BTreeMap<usize, (usize, Frame)>,
    /// Width, height and frame count, when the header has them right.
    pub dim_size: Option<[u32; 3]>,
    /// The element type.
    pub pixel_type: PixelType,
    /// How the pixel data is stored; `None` when it cannot be decoded at all (an external
    /// data file, an unsupported encoding or element type, a header cut short...).
    pub encoding: Option<Encoding>,
}

/// Checks a header against its frames and pixel data and makes the sequence of what is valid.
pub(crate) fn assemble(
    raw: RawHeader,
    data: &[u8],
    problems: &mut Problems,
) -> Result<Sequence, SequenceParseError> {
    let RawHeader {
        header,
        mut frames,
        dim_size,
        pixel_type,
        mut encoding,
    } = raw;
    let [width, height, declared_frames] = match dim_size {
        Some(dims) => dims,
        None => {
            // Without a geometry the pixels cannot be cut into frames: keep the tracker data.
            encoding = None;
            [0, 0, u32::MAX]
        }
    };
    let declared_frames = declared_frames as usize;

    let beyond: Vec<usize> = frames.range(declared_frames..).map(|(&i, _)| i).collect();
    for index in beyond {
        if let Some((line, _)) = frames.remove(&index) {
            problems.report(SequenceParseError::FrameIndexOutOfRange {
                line,
                frame: index,
                frame_count: declared_frames,
            })?;
        }
    }
    let end_of_fields = frames.keys().next_back().map_or(0, |&last| last + 1);
    let declared_frames = if dim_size.is_some() {
        declared_frames
    } else {
        end_of_fields
    };
    // Frames without fields are reported and not kept: a file cannot say that a frame
    // exists without a field for it, and a header may declare any frame count, so the
    // frames a reader allocates never outnumber the lines of the header.
    let mut expected_index = 0;
    for &index in frames.keys() {
        if index > expected_index {
            problems.report(SequenceParseError::MissingFrames {
                first: expected_index,
                last: index - 1,
            })?;
        }
        expected_index = index + 1;
    }
    if end_of_fields < declared_frames {
        problems.report(SequenceParseError::MissingFrames {
            first: end_of_fields,
            last: declared_frames - 1,
        })?;
    }

    let frame_bytes = u64::from(width) * u64::from(height);
    let total_bytes = frame_bytes
        .checked_mul(declared_frames as u64)
        .and_then(|total| usize::try_from(total).ok());
    let mut pixels = match (encoding, total_bytes) {
        (None, _) => Vec::new(),
        (Some(_), None) => {
            problems.report(SequenceParseError::SizeOverflow {
                width: u64::from(width),
                height: u64::from(height),
                frame_count: declared_frames as u64,
            })?;
            Vec::new()
        }
        (Some(encoding), Some(total)) => decode(encoding, data, total, problems)?,
    };
    // Images are kept for the frames whose whole pixel block is there: a prefix of the
    // frames, as the frames are in file order.
    let complete = (pixels.len() as u64)
        .checked_div(frame_bytes)
        .map_or(0, |complete| complete as usize);
    let contiguous = frames.len() == end_of_fields;
    let mut kept = Vec::with_capacity(frames.len());
    if contiguous {
        pixels.truncate(complete.min(end_of_fields) * frame_bytes as usize);
        kept.extend(frames.into_values().map(|(_, frame)| frame));
    } else {
        let frame_bytes = frame_bytes as usize;
        let mut images = Vec::new();
        for (index, (_, frame)) in frames {
            if index < complete {
                images.extend_from_slice(&pixels[index * frame_bytes..(index + 1) * frame_bytes]);
            }
            kept.push(frame);
        }
        pixels = images;
    }
    Ok(Sequence {
        header,
        width,
        height,
        pixel_type,
        frames: kept,
        pixels,
    })
}

/// The pixel bytes of the data block, as many as are complete and at most `total`.
fn decode(
    encoding: Encoding,
    data: &[u8],
    total: usize,
    problems: &mut Problems,
) -> Result<Vec<u8>, SequenceParseError> {
    let (expected, available) = (total as u64, data.len() as u64);
    let declared_size = match encoding {
        Encoding::Raw => {
            if data.len() < total {
                problems.report(SequenceParseError::PixelDataTooShort {
                    expected,
                    available,
                })?;
            } else if data.len() > total {
                problems.report(SequenceParseError::TrailingData {
                    end: expected,
                    extra: available - expected,
                })?;
            }
            return Ok(data[..total.min(data.len())].to_vec());
        }
        // A tracker-only file may say its empty data is compressed and give no stream.
        Encoding::Zlib { declared_size } if total == 0 && data.is_empty() => {
            if let Some(declared) = declared_size.filter(|&d| d != 0) {
                problems.report(SequenceParseError::CompressedSizeMismatch {
                    declared,
                    actual: 0,
                })?;
            }
            return Ok(Vec::new());
        }
        Encoding::Zlib { declared_size } => declared_size,
        Encoding::Gzip => None,
    };
    // The whole rest of the input is inflated whatever CompressedDataSize says, so a lying
    // size is reported against the stream's real length instead of cutting it.
    let inflated = match encoding {
        Encoding::Gzip => inflate::gzip(data, total),
        _ => inflate::zlib(data, total),
    };
    let produced = inflated.output.len() as u64;
    match inflated.outcome {
        Outcome::End { consumed } => {
            let consumed = consumed as u64;
            if inflated.output.len() < total {
                problems.report(SequenceParseError::PixelDataTooShort {
                    expected,
                    available: produced,
                })?;
            }
            match declared_size {
                Some(declared) if declared != consumed => {
                    problems.report(SequenceParseError::CompressedSizeMismatch {
                        declared,
                        actual: consumed,
                    })?;
                }
                _ if consumed < available => {
                    problems.report(SequenceParseError::TrailingData {
                        end: consumed,
                        extra: available - consumed,
                    })?;
                }
                _ => {}
            }
        }
        Outcome::TooLong => {
            problems.report(SequenceParseError::DecompressedTooLong { expected })?;
        }
        Outcome::Truncated => {
            problems.report(SequenceParseError::CompressedDataTruncated {
                available,
                produced,
                expected,
            })?;
        }
        Outcome::Corrupt => {
            problems.report(SequenceParseError::CorruptCompressedData { produced, expected })?;
        }
    }
    Ok(inflated.output)
}
