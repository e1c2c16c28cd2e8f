//! Sequences made from scratch, frame by frame: what a recorder or a simulator writes.

use crate::error::SequenceBuildError;
use crate::field::{self, Field, FieldError};
use crate::frame::Frame;
use crate::metaio::{BINARY_DATA, CHANNELS, DERIVED_KEYS, FRAME_PREFIX};
use crate::{PixelType, Sequence};

/// Builds a [`Sequence`]: a tracker-only one (frames with transforms and timestamps) or an
/// image one (width x height 8-bit pixels per frame).
///
/// The header starts with the keys PLUS writes (`AnatomicalOrientation = RAI`,
/// `BinaryData = True`, `ElementSpacing = 1 1 1`, `UltrasoundImageOrientation`, ...);
/// [`header_field`](Self::header_field) replaces or adds others.
///
/// ```
/// use posebus_seqfile::{Compression, Frame, Sequence, SequenceBuilder, TransformRecord, TransformStatus};
///
/// let mut builder = SequenceBuilder::tracker_only();
/// for i in 0..3u32 {
///     let mut frame = Frame::new();
///     let mut matrix = [0.0; 16];
///     (matrix[0], matrix[5], matrix[10], matrix[15]) = (1.0, 1.0, 1.0, 1.0);
///     matrix[3] = f64::from(i) * 0.5;
///     let status = Some(TransformStatus::Ok);
///     frame
///         .set_transform("ProbeToTrackerTransform", &TransformRecord { matrix, status })?
///         .set_frame_number(u64::from(i) + 100)
///         .set_timestamp_s(f64::from(i) / 40.0);
///     builder.push_frame(frame)?;
/// }
/// let sequence = builder.build();
/// let bytes = sequence.to_bytes(Compression::None)?;
/// assert_eq!(Sequence::parse(&bytes)?, sequence);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Clone, Debug)]
pub struct SequenceBuilder {
    sequence: Sequence,
}

impl SequenceBuilder {
    /// A sequence of tracker frames without images (`DimSize = 0 0 N`).
    pub fn tracker_only() -> SequenceBuilder {
        SequenceBuilder::with_geometry(0, 0, "XX", "XX")
    }

    /// A sequence of 8-bit images of `width` x `height` pixels (row by row, top row first).
    ///
    /// # Errors
    /// [`SequenceBuildError::InvalidImageSize`] when a side is 0 or the image is too large
    /// to address.
    pub fn image(width: u32, height: u32) -> Result<SequenceBuilder, SequenceBuildError> {
        let bytes = u64::from(width) * u64::from(height);
        if bytes == 0 || usize::try_from(bytes).is_err() {
            return Err(SequenceBuildError::InvalidImageSize { width, height });
        }
        Ok(SequenceBuilder::with_geometry(
            width,
            height,
            "MFA",
            "BRIGHTNESS",
        ))
    }

    fn with_geometry(
        width: u32,
        height: u32,
        orientation: &str,
        image_type: &str,
    ) -> SequenceBuilder {
        let header = [
            ("AnatomicalOrientation", "RAI"),
            (BINARY_DATA, "True"),
            ("BinaryDataByteOrderMSB", "False"),
            ("CenterOfRotation", "0 0 0"),
            ("ElementSpacing", "1 1 1"),
            ("Kinds", "domain domain list"),
            ("Offset", "0 0 0"),
            ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
            ("UltrasoundImageOrientation", orientation),
            ("UltrasoundImageType", image_type),
        ]
        .into_iter()
        .map(|(key, value)| Field::checked(key, value))
        .collect();
        SequenceBuilder {
            sequence: Sequence {
                header,
                width,
                height,
                pixel_type: PixelType::U8,
                frames: Vec::new(),
                pixels: Vec::new(),
            },
        }
    }

    /// Sets a header key: in place when the header has it, else at the end.
    ///
    /// # Errors
    /// [`FieldError::Reserved`] for the keys the sequence derives (`ObjectType`, `NDims`,
    /// `DimSize`, `ElementType`, `CompressedData`, `CompressedDataSize`,
    /// `ElementDataFile`) and `Seq_Frame...` keys; [`FieldError::InvalidTypedValue`] for a
    /// `BinaryData` other than `True` or an `ElementNumberOfChannels` other than 1 for
    /// images; [`FieldError::InvalidName`] or [`FieldError::InvalidValue`] for text that
    /// cannot be written.
    pub fn header_field(
        &mut self,
        key: impl Into<String>,
        value: impl Into<String>,
    ) -> Result<&mut SequenceBuilder, SequenceBuildError> {
        let field = Field::new(key, value)?;
        let (key, value) = (field.name(), field.value());
        if DERIVED_KEYS.contains(&key) || key.starts_with(FRAME_PREFIX) {
            return Err(FieldError::Reserved {
                name: key.to_owned(),
            }
            .into());
        }
        let typed = |expected| FieldError::InvalidTypedValue {
            name: key.to_owned(),
            value: value.to_owned(),
            expected,
        };
        if key == BINARY_DATA && !value.eq_ignore_ascii_case("true") {
            return Err(typed("True (pixel data is binary)").into());
        }
        if key == CHANNELS {
            let images = self.sequence.frame_bytes() > 0;
            match value.parse::<u32>() {
                Ok(1) => {}
                Ok(n) if n > 1 && !images => {}
                _ => return Err(typed("1 (one channel per pixel)").into()),
            }
        }
        field::set_in(&mut self.sequence.header, field);
        Ok(self)
    }

    /// Adds a frame to a tracker-only sequence.
    ///
    /// # Errors
    /// [`SequenceBuildError::WrongFrameKind`] for an image sequence,
    /// [`SequenceBuildError::EmptyFrame`] for a frame without fields.
    pub fn push_frame(&mut self, frame: Frame) -> Result<&mut SequenceBuilder, SequenceBuildError> {
        let index = self.sequence.frames.len();
        if self.sequence.frame_bytes() > 0 {
            return Err(SequenceBuildError::WrongFrameKind {
                frame: index,
                expected: "an image sequence needs the frame's pixels",
            });
        }
        if frame.is_empty() {
            return Err(SequenceBuildError::EmptyFrame { frame: index });
        }
        self.sequence.frames.push(frame);
        Ok(self)
    }

    /// Adds a frame with its image (width x height bytes, row by row) to an image sequence.
    ///
    /// # Errors
    /// [`SequenceBuildError::WrongFrameKind`] for a tracker-only sequence,
    /// [`SequenceBuildError::WrongImageSize`] for pixels of the wrong length,
    /// [`SequenceBuildError::EmptyFrame`] for a frame without fields.
    pub fn push_image_frame(
        &mut self,
        frame: Frame,
        pixels: &[u8],
    ) -> Result<&mut SequenceBuilder, SequenceBuildError> {
        let index = self.sequence.frames.len();
        let expected = self.sequence.frame_bytes();
        if expected == 0 {
            return Err(SequenceBuildError::WrongFrameKind {
                frame: index,
                expected: "a tracker-only sequence has no pixels",
            });
        }
        if pixels.len() != expected {
            return Err(SequenceBuildError::WrongImageSize {
                frame: index,
                expected,
                actual: pixels.len(),
            });
        }
        if frame.is_empty() {
            return Err(SequenceBuildError::EmptyFrame { frame: index });
        }
        self.sequence.frames.push(frame);
        self.sequence.pixels.extend_from_slice(pixels);
        Ok(self)
    }

    /// The frames added so far.
    pub fn frame_count(&self) -> usize {
        self.sequence.frames.len()
    }

    /// The sequence.
    pub fn build(self) -> Sequence {
        self.sequence
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stamped(t: f64) -> Frame {
        let mut frame = Frame::new();
        frame.set_timestamp_s(t);
        frame
    }

    #[test]
    fn derived_and_frame_keys_cannot_be_set_as_header_fields() {
        let mut builder = SequenceBuilder::tracker_only();
        for key in DERIVED_KEYS
            .iter()
            .copied()
            .chain(["Seq_Frame0000_Timestamp"])
        {
            assert!(
                matches!(
                    builder.header_field(key, "1"),
                    Err(SequenceBuildError::Field(FieldError::Reserved { .. }))
                ),
                "{key}"
            );
        }
        assert!(builder.header_field(BINARY_DATA, "False").is_err());
        builder
            .header_field("UltrasoundImageOrientation", "UF")
            .expect("valid");
        builder.header_field("Operator", "J. Doe").expect("valid");
        let sequence = builder.build();
        assert_eq!(
            sequence.header_value("UltrasoundImageOrientation"),
            Some("UF")
        );
        assert_eq!(sequence.header().last().map(Field::name), Some("Operator"));
    }

    #[test]
    fn frames_must_match_the_kind_of_sequence() {
        let mut tracker = SequenceBuilder::tracker_only();
        assert!(matches!(
            tracker.push_image_frame(stamped(0.0), &[1]),
            Err(SequenceBuildError::WrongFrameKind { frame: 0, .. })
        ));
        assert!(matches!(
            tracker.push_frame(Frame::new()),
            Err(SequenceBuildError::EmptyFrame { frame: 0 })
        ));
        let mut image = SequenceBuilder::image(3, 2).expect("valid size");
        assert!(matches!(
            image.push_frame(stamped(0.0)),
            Err(SequenceBuildError::WrongFrameKind { .. })
        ));
        assert!(matches!(
            image.push_image_frame(stamped(0.0), &[0; 5]),
            Err(SequenceBuildError::WrongImageSize {
                expected: 6,
                actual: 5,
                ..
            })
        ));
        image
            .push_image_frame(stamped(0.0), &[1, 2, 3, 4, 5, 6])
            .expect("valid");
        assert_eq!(image.build().image(0), Some(&[1, 2, 3, 4, 5, 6][..]));
        assert!(SequenceBuilder::image(0, 10).is_err());
        assert!(image_channels_refused());
    }

    fn image_channels_refused() -> bool {
        let mut image = SequenceBuilder::image(2, 2).expect("valid size");
        image.header_field(CHANNELS, "3").is_err() && image.header_field(CHANNELS, "1").is_ok()
    }
}
