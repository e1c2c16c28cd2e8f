//! PLUS sequence files: tracked ultrasound and tracker recordings, read, checked and
//! written.
//!
//! A sequence file (`.igs.mha` / `.seq.mha`, MetaIO) is a text header of `Key = Value`
//! lines, per-frame fields `Seq_Frame%04d_<Name> = <value>` (transforms, their status,
//! timestamps, frame numbers), `ElementDataFile = LOCAL`, then the 8-bit pixels of every
//! frame, zlib-compressed or not. `.igs.nrrd` files carry the same content in NRRD form and
//! can be read too.
//!
//! - [`Sequence::parse`] / [`Sequence::read`] are strict: the first inconsistency is a
//!   [`SequenceParseError`] naming what and where (the line for header problems).
//! - [`Sequence::parse_partial`] keeps whatever is valid of a damaged file (frames whose
//!   pixels are complete, all tracker fields) and lists the problems.
//! - [`Sequence::to_bytes`] / [`Sequence::write`] write a file PLUS and 3D Slicer read;
//!   [`SequenceBuilder`] makes a sequence from scratch.
//!
//! Header keys and field values are kept as text in file order, so a file read and
//! written again keeps everything it said; only the keys the writer derives from the
//! sequence (`ObjectType`, `NDims`, `DimSize`, `ElementType`, `CompressedData`,
//! `CompressedDataSize`, `ElementDataFile`) are rewritten.
//!
//! ```
//! use posebus_seqfile::{Compression, Sequence};
//!
//! let text = "ObjectType = Image\nNDims = 3\nDimSize = 0 0 2\nElementType = MET_UCHAR\n\
//!     Seq_Frame0000_ProbeToTrackerTransform = 1 0 0 10 0 1 0 0 0 0 1 0 0 0 0 1\n\
//!     Seq_Frame0000_ProbeToTrackerTransformStatus = OK\n\
//!     Seq_Frame0000_Timestamp = 0.5\n\
//!     Seq_Frame0001_ProbeToTrackerTransformStatus = MISSING\n\
//!     Seq_Frame0001_ProbeToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n\
//!     Seq_Frame0001_Timestamp = 0.525\n\
//!     ElementDataFile = LOCAL\n";
//! let sequence = Sequence::parse(text.as_bytes())?;
//! assert_eq!(sequence.frame_count(), 2);
//! assert_eq!(sequence.transform_names(), ["ProbeToTrackerTransform"]);
//! let probe = sequence.frames()[0].transform("ProbeToTrackerTransform").expect("recorded");
//! assert!(probe.is_ok());
//! assert_eq!(probe.to_isometry()?.translation.x, 10.0);
//! assert_eq!(sequence.frames()[1].timestamp_s(), Some(0.525));
//!
//! let again = Sequence::parse(&sequence.to_bytes(Compression::Zlib)?)?;
//! assert_eq!(again, sequence);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod assemble;
mod builder;
mod error;
mod field;
mod frame;
mod inflate;
mod metaio;
mod nrrd;
mod rigid;
pub mod volume;
mod write;

use std::path::Path;

pub use builder::SequenceBuilder;
pub use error::{SequenceBuildError, SequenceParseError, SequenceReadError, SequenceWriteError};
pub use field::{Field, FieldError};
pub use frame::{
    FRAME_NUMBER, Frame, IMAGE_STATUS, ImageStatus, STATUS_SUFFIX, TIMESTAMP, TRANSFORM_SUFFIX,
    TransformRecord, TransformStatus, UNFILTERED_TIMESTAMP, is_transform_name,
};
pub use rigid::{DEFAULT_RIGID_TOLERANCE, RigidTransformError};

/// The element type of the pixels (`ElementType`).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum PixelType {
    /// `MET_UCHAR`: 8-bit unsigned, one byte per pixel.
    U8,
    /// Another MetaIO element type (`MET_OTHER`, `MET_SHORT`, ...), kept as written. It is
    /// only accepted for sequences without pixels (tracker-only files say `MET_OTHER`).
    Unsupported(String),
}

impl PixelType {
    /// The MetaIO name (`MET_UCHAR`, ...).
    pub fn as_metaio(&self) -> &str {
        match self {
            PixelType::U8 => metaio::MET_UCHAR,
            PixelType::Unsupported(name) => name,
        }
    }
}

/// How the writer stores the pixel data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Compression {
    /// As is (`CompressedData = False`).
    None,
    /// One zlib stream (`CompressedData = True`, `CompressedDataSize` its length). A
    /// sequence without pixels is written uncompressed.
    Zlib,
}

/// A PLUS sequence: header keys, image geometry, frames and their pixels.
///
/// Frame `i` of [`frames`](Self::frames) is `Seq_Frame<i>` of the file (after a lenient
/// read of a file with missing frames, the frames after a gap move up). Every frame has an
/// image when the sequence has pixels (width and height above 0), except after a lenient
/// read of a damaged file, where the frames past the last complete image have none.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Sequence {
    header: Vec<Field>,
    width: u32,
    height: u32,
    pixel_type: PixelType,
    frames: Vec<Frame>,
    /// The images of the first `pixels.len() / frame_bytes()` frames, one after the other.
    pixels: Vec<u8>,
}

impl Sequence {
    /// Reads a sequence file strictly (MetaIO or NRRD, told apart by the content).
    ///
    /// # Errors
    /// [`SequenceReadError::Io`] when the file cannot be read,
    /// [`SequenceReadError::Parse`] with the first inconsistency.
    pub fn read(path: impl AsRef<Path>) -> Result<Sequence, SequenceReadError> {
        let path = path.as_ref();
        let bytes = read_file(path)?;
        Sequence::parse(&bytes).map_err(|source| SequenceReadError::Parse {
            path: path.to_owned(),
            source,
        })
    }

    /// Reads a sequence file leniently, as [`parse_partial`](Self::parse_partial).
    ///
    /// # Errors
    /// [`SequenceReadError::Io`] when the file cannot be read,
    /// [`SequenceReadError::Parse`] when nothing of it can be kept.
    pub fn read_partial(
        path: impl AsRef<Path>,
    ) -> Result<(Sequence, Vec<SequenceParseError>), SequenceReadError> {
        let path = path.as_ref();
        let bytes = read_file(path)?;
        Sequence::parse_partial(&bytes).map_err(|source| SequenceReadError::Parse {
            path: path.to_owned(),
            source,
        })
    }

    /// Parses the bytes of a sequence file strictly: any inconsistency is an error.
    ///
    /// # Errors
    /// The first [`SequenceParseError`] in file order (header lines, then the header's
    /// consistency, then the pixel data).
    pub fn parse(bytes: &[u8]) -> Result<Sequence, SequenceParseError> {
        parse_with(bytes, &mut assemble::Problems::new(true))
    }

    /// Parses the bytes of a sequence file, keeping what is valid and listing the problems
    /// (each one the strict reader would have failed on):
    /// - a short or truncated pixel block, or a zlib stream that does not inflate fully,
    ///   keeps the frames with complete images; the frames after them keep their tracker
    ///   fields and have no image;
    /// - a line that is malformed, a duplicate or a value without the form its key needs
    ///   is dropped;
    /// - a header that lies about sizes (`DimSize` against the data, `CompressedDataSize`
    ///   against the stream) is reported; frames beyond `DimSize` are dropped;
    /// - frames missing from the header (indices not contiguous, or fewer than `DimSize`
    ///   says) are reported and not kept: the frames after a gap move up, with their
    ///   images.
    ///
    /// Nothing is allocated from a size in the header: memory follows the input's size and
    /// what its compressed stream really yields.
    ///
    /// # Errors
    /// [`SequenceParseError::NotASequenceFile`] when the input does not start with a header
    /// line, so nothing can be kept.
    pub fn parse_partial(
        bytes: &[u8],
    ) -> Result<(Sequence, Vec<SequenceParseError>), SequenceParseError> {
        let mut problems = assemble::Problems::new(false);
        let sequence = parse_with(bytes, &mut problems)?;
        Ok((sequence, problems.into_vec()))
    }

    /// The file's bytes (MetaIO), the pixel data stored as `compression` says.
    ///
    /// # Errors
    /// [`SequenceWriteError::MissingImages`] when frames have no image.
    pub fn to_bytes(&self, compression: Compression) -> Result<Vec<u8>, SequenceWriteError> {
        write::to_bytes(self, compression)
    }

    /// Writes the sequence to a file (MetaIO, whatever the extension).
    ///
    /// # Errors
    /// [`SequenceWriteError::MissingImages`] when frames have no image,
    /// [`SequenceWriteError::Io`] when the file cannot be written.
    pub fn write(
        &self,
        path: impl AsRef<Path>,
        compression: Compression,
    ) -> Result<(), SequenceWriteError> {
        let bytes = self.to_bytes(compression)?;
        let path = path.as_ref();
        std::fs::write(path, bytes).map_err(|source| SequenceWriteError::Io {
            path: path.to_owned(),
            source,
        })
    }

    /// The header keys kept for the round trip, in file order: every key except the
    /// per-frame fields and those the writer derives (see the crate documentation).
    pub fn header(&self) -> &[Field] {
        &self.header
    }

    /// The value of the header key `key`.
    pub fn header_value(&self, key: &str) -> Option<&str> {
        field::value_in(&self.header, key)
    }

    /// Image width, pixels (0 for tracker-only sequences).
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height, pixels (0 for tracker-only sequences).
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The element type.
    pub fn pixel_type(&self) -> &PixelType {
        &self.pixel_type
    }

    /// Bytes per image: width x height (0 for tracker-only sequences).
    pub fn frame_bytes(&self) -> usize {
        // Saturates only for a geometry whose size the reader reported as too large to
        // address, and which therefore has no image.
        usize::try_from(u64::from(self.width) * u64::from(self.height)).unwrap_or(usize::MAX)
    }

    /// The number of frames.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    /// The frames in order.
    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    /// The frames with a complete image (all of them, except after a lenient read of a
    /// damaged file; none for tracker-only sequences).
    pub fn image_count(&self) -> usize {
        match self.frame_bytes() {
            0 => 0,
            bytes => self.pixels.len() / bytes,
        }
    }

    /// The image of frame `index`: width x height bytes, row by row; `None` for
    /// tracker-only sequences and frames without a complete image.
    pub fn image(&self, index: usize) -> Option<&[u8]> {
        let bytes = self.frame_bytes();
        if bytes == 0 {
            return None;
        }
        self.pixels
            .get(index.checked_mul(bytes)?..(index + 1).checked_mul(bytes)?)
    }

    /// The images of all frames with one, one after the other.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }

    /// The transform names (`<A>To<B>Transform`) of all frames, in order of first
    /// appearance.
    pub fn transform_names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = Vec::new();
        for frame in &self.frames {
            for name in frame.transform_names() {
                if !names.contains(&name) {
                    names.push(name);
                }
            }
        }
        names
    }

    /// Keeps the first `frame_count` frames (and their images), dropping the rest.
    pub fn truncate(&mut self, frame_count: usize) {
        self.frames.truncate(frame_count);
        self.pixels
            .truncate(self.frames.len().min(self.image_count()) * self.frame_bytes());
    }

    /// Drops every image, making a tracker-only sequence (`DimSize = 0 0 N`) of the frames.
    pub fn drop_images(&mut self) {
        self.width = 0;
        self.height = 0;
        self.pixels = Vec::new();
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, SequenceReadError> {
    std::fs::read(path).map_err(|source| SequenceReadError::Io {
        path: path.to_owned(),
        source,
    })
}

fn parse_with(
    bytes: &[u8],
    problems: &mut assemble::Problems,
) -> Result<Sequence, SequenceParseError> {
    if nrrd::is_nrrd(bytes) {
        nrrd::parse(bytes, problems)
    } else {
        metaio::parse(bytes, problems)
    }
}
