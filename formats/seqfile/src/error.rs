//! The errors of reading, writing and building sequences.

use std::path::PathBuf;

use crate::field::FieldError;

/// What is wrong with a sequence file. The strict reader returns the first one it meets;
/// the lenient reader ([`Sequence::parse_partial`](crate::Sequence::parse_partial)) returns
/// them all as problems beside what it kept. Header problems name their line (1-based).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SequenceParseError {
    /// The input is empty, or its first line is neither a `Key = Value` line nor a NRRD
    /// magic line: nothing can be kept.
    #[error("not a MetaIO or NRRD sequence file: line 1 is not a header line")]
    NotASequenceFile,
    /// A header line is not valid UTF-8.
    #[error("line {line}: not valid UTF-8")]
    InvalidUtf8 {
        /// The line.
        line: usize,
    },
    /// A header line is not `Key = Value` (NRRD: `field: value` or `key:=value`), its key
    /// holds whitespace, or its value holds a control character.
    #[error("line {line}: not a `Key = Value` line")]
    MalformedLine {
        /// The line.
        line: usize,
    },
    /// A `Seq_Frame...` key is not `Seq_Frame<index>_<name>` (the field is dropped).
    #[error("line {line}: {key:?} is not Seq_Frame<index>_<name>")]
    MalformedFrameKey {
        /// The line.
        line: usize,
        /// The key as written.
        key: String,
    },
    /// A header key appears twice (the first is kept).
    #[error("line {line}: {key} again (first on line {first_line})")]
    DuplicateKey {
        /// The line of the second one.
        line: usize,
        /// The key.
        key: String,
        /// The line of the first one.
        first_line: usize,
    },
    /// A frame has a field twice (the first is kept).
    #[error("line {line}: frame {frame} has a second {field} field")]
    DuplicateFrameField {
        /// The line of the second one.
        line: usize,
        /// The frame index.
        frame: usize,
        /// The field name.
        field: String,
    },
    /// A header value does not have the form its key needs (the key is dropped).
    #[error("line {line}: {key} = {value:?} is not {expected}")]
    InvalidValue {
        /// The line.
        line: usize,
        /// The key.
        key: String,
        /// The value as written.
        value: String,
        /// What the value must be.
        expected: &'static str,
    },
    /// A header value this crate does not support (the pixel data cannot be decoded, or
    /// the key is dropped).
    #[error("line {line}: {key} = {value:?} is not supported: {reason}")]
    Unsupported {
        /// The line.
        line: usize,
        /// The key.
        key: String,
        /// The value as written.
        value: String,
        /// What is supported.
        reason: &'static str,
    },
    /// A per-frame field with a known meaning has a value without it (the field is
    /// dropped).
    #[error("line {line}: frame {frame} field {field} = {value:?} is not {expected}")]
    InvalidFrameField {
        /// The line.
        line: usize,
        /// The frame index.
        frame: usize,
        /// The field name.
        field: String,
        /// The value as written.
        value: String,
        /// What the value must be.
        expected: &'static str,
    },
    /// The input ends inside the header: no `ElementDataFile` line (NRRD: no blank line
    /// before the data). `line` is the last line read.
    #[error("the header ends at line {line} without its closing line")]
    HeaderTruncated {
        /// The last line read.
        line: usize,
    },
    /// A key the format needs is not in the header.
    #[error("the header has no {key}")]
    MissingKey {
        /// The key.
        key: &'static str,
    },
    /// `CompressedDataSize` without `CompressedData = True` (the size is ignored).
    #[error("line {line}: CompressedDataSize without CompressedData = True")]
    CompressedSizeWithoutCompression {
        /// The line of `CompressedDataSize`.
        line: usize,
    },
    /// A frame index is not below the frame count of `DimSize` (the frame is dropped).
    #[error("line {line}: frame {frame} is beyond the {frame_count} frames of DimSize")]
    FrameIndexOutOfRange {
        /// The first line of the frame.
        line: usize,
        /// The frame index.
        frame: usize,
        /// The frame count `DimSize` declares.
        frame_count: usize,
    },
    /// Frames below the frame count have no field: the frame indices are not contiguous,
    /// or the header ends early. The lenient reader drops them (and their images): the
    /// frames after a gap move up.
    #[error("frames {first} to {last} have no fields")]
    MissingFrames {
        /// The first frame without fields.
        first: usize,
        /// The last frame without fields.
        last: usize,
    },
    /// `DimSize` describes more bytes than an address can count.
    #[error("DimSize {width} x {height} x {frame_count} is too large to address")]
    SizeOverflow {
        /// Image width, pixels.
        width: u64,
        /// Image height, pixels.
        height: u64,
        /// Frame count.
        frame_count: u64,
    },
    /// The (uncompressed or inflated) pixel data is shorter than `DimSize` says: the frames
    /// past the complete ones have no image.
    #[error("the pixel data holds {available} bytes, DimSize needs {expected}")]
    PixelDataTooShort {
        /// Bytes `DimSize` needs.
        expected: u64,
        /// Bytes present.
        available: u64,
    },
    /// Bytes follow the pixel data (or the compressed stream).
    #[error("{extra} bytes follow the pixel data, which ends at byte {end} of the data")]
    TrailingData {
        /// Where the pixel data (or compressed stream) ends, from the start of the data.
        end: u64,
        /// How many bytes follow.
        extra: u64,
    },
    /// The zlib stream's length differs from `CompressedDataSize`.
    #[error("CompressedDataSize says {declared} bytes, the zlib stream takes {actual}")]
    CompressedSizeMismatch {
        /// `CompressedDataSize`.
        declared: u64,
        /// The length of the stream.
        actual: u64,
    },
    /// The compressed stream is cut short: the input ends before the stream does.
    #[error(
        "the compressed pixel data ends after {available} bytes, inside its stream ({produced} of {expected} bytes inflated)"
    )]
    CompressedDataTruncated {
        /// Compressed bytes present.
        available: u64,
        /// Bytes inflated from them.
        produced: u64,
        /// Bytes `DimSize` needs.
        expected: u64,
    },
    /// The compressed stream is corrupt.
    #[error("the compressed pixel data is corrupt after {produced} of {expected} inflated bytes")]
    CorruptCompressedData {
        /// Bytes inflated before the corruption.
        produced: u64,
        /// Bytes `DimSize` needs.
        expected: u64,
    },
    /// The compressed stream inflates to more bytes than `DimSize` says (the surplus is
    /// dropped).
    #[error("the compressed pixel data inflates to more than the {expected} bytes DimSize needs")]
    DecompressedTooLong {
        /// Bytes `DimSize` needs.
        expected: u64,
    },
}

/// A sequence file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum SequenceReadError {
    /// The file cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file's content is not a valid sequence.
    #[error("{path}: {source}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: SequenceParseError,
    },
}

/// A sequence that cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum SequenceWriteError {
    /// Frames have no image (a lenient read of a short file); drop them first with
    /// [`Sequence::truncate`](crate::Sequence::truncate) or drop all images with
    /// [`Sequence::drop_images`](crate::Sequence::drop_images).
    #[error("only {image_count} of the {frame_count} frames have an image")]
    MissingImages {
        /// Frames.
        frame_count: usize,
        /// Frames with a complete image.
        image_count: usize,
    },
    /// The file cannot be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// A sequence that cannot be built as asked.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SequenceBuildError {
    /// A header field that cannot be written, or one the sequence derives itself.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// An image sequence of width or height 0 (build a tracker-only one instead), or
    /// one too large to address.
    #[error("an image of {width} x {height} pixels cannot be recorded")]
    InvalidImageSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// A frame's pixels are not width x height bytes.
    #[error("frame {frame} has {actual} bytes of pixels, the image needs {expected}")]
    WrongImageSize {
        /// The frame index.
        frame: usize,
        /// Width x height.
        expected: usize,
        /// Bytes given.
        actual: usize,
    },
    /// A frame without pixels pushed to an image sequence, or with pixels to a
    /// tracker-only one.
    #[error("frame {frame}: {expected}")]
    WrongFrameKind {
        /// The frame index.
        frame: usize,
        /// What the sequence needs.
        expected: &'static str,
    },
    /// A frame without any field (a file cannot hold it).
    #[error("frame {frame} has no field")]
    EmptyFrame {
        /// The frame index.
        frame: usize,
    },
}
