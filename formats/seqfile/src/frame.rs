//! One frame of a sequence: its fields in file order, read through typed accessors.

use crate::field::{self, Field, FieldError};

/// The filtered timestamp field, seconds.
pub const TIMESTAMP: &str = "Timestamp";
/// The unfiltered (host arrival) timestamp field, seconds.
pub const UNFILTERED_TIMESTAMP: &str = "UnfilteredTimestamp";
/// The device's frame counter field.
pub const FRAME_NUMBER: &str = "FrameNumber";
/// The image status field (`OK` or `INVALID`).
pub const IMAGE_STATUS: &str = "ImageStatus";
/// The suffix of every transform field name (`ProbeToTrackerTransform`).
pub const TRANSFORM_SUFFIX: &str = "Transform";
/// The suffix that turns a transform name into its status field name
/// (`ProbeToTrackerTransformStatus`).
pub const STATUS_SUFFIX: &str = "Status";

/// The status PLUS gives a transform in a frame.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum TransformStatus {
    /// `OK`: the tool was seen and the transform is valid.
    Ok,
    /// `INVALID`: the transform must not be used.
    Invalid,
    /// `MISSING`: the tool was not seen.
    Missing,
    /// `OUT_OF_VIEW`: the tool is outside the tracker's field of view.
    OutOfView,
    /// `OUT_OF_VOLUME`: the tool is outside the tracker's measurement volume.
    OutOfVolume,
    /// Any other text, kept as it was written.
    Unknown(String),
}

impl TransformStatus {
    /// The status written as `text` in a file.
    pub fn from_text(text: &str) -> TransformStatus {
        match text {
            "OK" => TransformStatus::Ok,
            "INVALID" => TransformStatus::Invalid,
            "MISSING" => TransformStatus::Missing,
            "OUT_OF_VIEW" => TransformStatus::OutOfView,
            "OUT_OF_VOLUME" => TransformStatus::OutOfVolume,
            other => TransformStatus::Unknown(other.to_owned()),
        }
    }

    /// The text written in a file for this status.
    pub fn as_text(&self) -> &str {
        match self {
            TransformStatus::Ok => "OK",
            TransformStatus::Invalid => "INVALID",
            TransformStatus::Missing => "MISSING",
            TransformStatus::OutOfView => "OUT_OF_VIEW",
            TransformStatus::OutOfVolume => "OUT_OF_VOLUME",
            TransformStatus::Unknown(text) => text,
        }
    }
}

/// The status PLUS gives a frame's image.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum ImageStatus {
    /// `OK`: the frame's pixels are a valid image.
    Ok,
    /// `INVALID`: the frame has no valid image (tracker-only frames say so).
    Invalid,
    /// Any other text, kept as it was written.
    Unknown(String),
}

impl ImageStatus {
    /// The status written as `text` in a file.
    pub fn from_text(text: &str) -> ImageStatus {
        match text {
            "OK" => ImageStatus::Ok,
            "INVALID" => ImageStatus::Invalid,
            other => ImageStatus::Unknown(other.to_owned()),
        }
    }

    /// The text written in a file for this status.
    pub fn as_text(&self) -> &str {
        match self {
            ImageStatus::Ok => "OK",
            ImageStatus::Invalid => "INVALID",
            ImageStatus::Unknown(text) => text,
        }
    }
}

/// A transform of a frame: `<A>To<B>Transform` and its `...TransformStatus`.
#[derive(Clone, Debug, PartialEq)]
pub struct TransformRecord {
    /// The 4x4 homogeneous matrix, row-major, translation in millimetres: it maps
    /// coordinates in frame A to coordinates in frame B.
    pub matrix: [f64; 16],
    /// The status field; `None` when the frame has none for this transform (PLUS itself
    /// treats that as an error, so such a transform is best taken as unverified).
    pub status: Option<TransformStatus>,
}

impl TransformRecord {
    /// Whether the status is `OK`.
    pub fn is_ok(&self) -> bool {
        self.status == Some(TransformStatus::Ok)
    }
}

/// Whether `name` is a transform field name: `<A>To<B>Transform` with A and B not empty.
pub fn is_transform_name(name: &str) -> bool {
    let Some(frames) = name.strip_suffix(TRANSFORM_SUFFIX) else {
        return false;
    };
    frames
        .match_indices("To")
        .any(|(at, _)| at > 0 && at + 2 < frames.len())
}

/// Checks the value of a per-frame field with a known meaning (timestamps, frame number,
/// transforms); other fields are free text. The error says what the value must be.
pub(crate) fn check_typed_value(name: &str, value: &str) -> Result<(), &'static str> {
    let ok = match name {
        TIMESTAMP | UNFILTERED_TIMESTAMP => parse_number(value).is_some(),
        FRAME_NUMBER => value.parse::<u64>().is_ok(),
        _ if is_transform_name(name) => parse_matrix(value).is_some(),
        _ => return Ok(()),
    };
    if ok {
        Ok(())
    } else {
        Err(match name {
            TIMESTAMP | UNFILTERED_TIMESTAMP => "a number of seconds",
            FRAME_NUMBER => "a non-negative integer",
            _ => "16 numbers (a row-major 4x4 matrix)",
        })
    }
}

/// A number as PLUS writes it (`-0`, `2.84176e-005`, `1898165.100000` all parse).
fn parse_number(text: &str) -> Option<f64> {
    text.parse::<f64>().ok()
}

/// 16 whitespace-separated numbers.
fn parse_matrix(text: &str) -> Option<[f64; 16]> {
    let mut matrix = [0.0; 16];
    let mut numbers = text.split_whitespace();
    for slot in &mut matrix {
        *slot = parse_number(numbers.next()?)?;
    }
    numbers.next().is_none().then_some(matrix)
}

/// A number as text that reads back as the very same `f64`: the shortest such decimal, in
/// exponent form for very small or large magnitudes so it never runs to hundreds of digits.
pub(crate) fn format_number(value: f64) -> String {
    let magnitude = value.abs();
    if value == 0.0 || !value.is_finite() || (1e-5..1e16).contains(&magnitude) {
        format!("{value}")
    } else {
        format!("{value:e}")
    }
}

/// The fields of one frame, in the order they were read or set.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Frame {
    fields: Vec<Field>,
}

impl Frame {
    /// A frame with no fields.
    pub fn new() -> Frame {
        Frame::default()
    }

    /// The fields in order.
    pub fn fields(&self) -> &[Field] {
        &self.fields
    }

    /// Whether the frame has no field.
    pub fn is_empty(&self) -> bool {
        self.fields.is_empty()
    }

    /// The raw value of the field `name`.
    pub fn field(&self, name: &str) -> Option<&str> {
        field::value_in(&self.fields, name)
    }

    /// Sets the field `name` to the raw text `value`: in place when the frame has it, else
    /// at the end. Fields with a known meaning (`Timestamp`, `FrameNumber`,
    /// `<A>To<B>Transform`, ...) are checked against it.
    ///
    /// # Errors
    /// [`FieldError::InvalidName`], [`FieldError::InvalidValue`] or
    /// [`FieldError::InvalidTypedValue`].
    pub fn set(
        &mut self,
        name: impl Into<String>,
        value: impl Into<String>,
    ) -> Result<&mut Frame, FieldError> {
        let field = Field::new(name, value)?;
        if let Err(expected) = check_typed_value(field.name(), field.value()) {
            return Err(FieldError::InvalidTypedValue {
                name: field.name().to_owned(),
                value: field.value().to_owned(),
                expected,
            });
        }
        field::set_in(&mut self.fields, field);
        Ok(self)
    }

    /// A field the reader has already checked; the caller guarantees it is not there yet.
    pub(crate) fn push_checked(&mut self, field: Field) {
        self.fields.push(field);
    }

    /// Removes the field `name` and returns its value.
    pub fn remove(&mut self, name: &str) -> Option<String> {
        let at = self.fields.iter().position(|f| f.name() == name)?;
        Some(self.fields.remove(at).value().to_owned())
    }

    /// The filtered timestamp (`Timestamp`), seconds.
    pub fn timestamp_s(&self) -> Option<f64> {
        self.field(TIMESTAMP).and_then(parse_number)
    }

    /// The unfiltered (host arrival) timestamp (`UnfilteredTimestamp`), seconds.
    pub fn unfiltered_timestamp_s(&self) -> Option<f64> {
        self.field(UNFILTERED_TIMESTAMP).and_then(parse_number)
    }

    /// The device's frame counter (`FrameNumber`).
    pub fn frame_number(&self) -> Option<u64> {
        self.field(FRAME_NUMBER).and_then(|v| v.parse().ok())
    }

    /// The image status (`ImageStatus`).
    pub fn image_status(&self) -> Option<ImageStatus> {
        self.field(IMAGE_STATUS).map(ImageStatus::from_text)
    }

    /// The transform `name` (`<A>To<B>Transform`, e.g. `ProbeToTrackerTransform`) with its
    /// status field `<name>Status`; `None` when the frame has no such transform (or `name`
    /// is not a transform name: a 16-number field named otherwise is only a raw
    /// [`field`](Self::field)).
    pub fn transform(&self, name: &str) -> Option<TransformRecord> {
        if !is_transform_name(name) {
            return None;
        }
        let matrix = parse_matrix(self.field(name)?)?;
        let status = self
            .field(&format!("{name}{STATUS_SUFFIX}"))
            .map(TransformStatus::from_text);
        Some(TransformRecord { matrix, status })
    }

    /// The names of the transforms in this frame (`<A>To<B>Transform`), in field order.
    pub fn transform_names(&self) -> impl Iterator<Item = &str> {
        self.fields
            .iter()
            .map(Field::name)
            .filter(|name| is_transform_name(name))
    }

    /// Sets `Timestamp`, seconds.
    pub fn set_timestamp_s(&mut self, timestamp_s: f64) -> &mut Frame {
        self.set_known(TIMESTAMP, format_number(timestamp_s))
    }

    /// Sets `UnfilteredTimestamp`, seconds.
    pub fn set_unfiltered_timestamp_s(&mut self, timestamp_s: f64) -> &mut Frame {
        self.set_known(UNFILTERED_TIMESTAMP, format_number(timestamp_s))
    }

    /// Sets `FrameNumber`.
    pub fn set_frame_number(&mut self, frame_number: u64) -> &mut Frame {
        self.set_known(FRAME_NUMBER, frame_number.to_string())
    }

    /// Sets `ImageStatus`.
    ///
    /// # Errors
    /// [`FieldError::InvalidValue`] for an [`ImageStatus::Unknown`] text that cannot be
    /// written.
    pub fn set_image_status(&mut self, status: &ImageStatus) -> Result<&mut Frame, FieldError> {
        self.set(IMAGE_STATUS, status.as_text())
    }

    /// Sets the transform `name` (`<A>To<B>Transform`) and its status field; a record
    /// without status removes the status field.
    ///
    /// # Errors
    /// [`FieldError::InvalidName`] when `name` is not `<A>To<B>Transform`, or
    /// [`FieldError::InvalidValue`] for an unknown status text that cannot be written.
    pub fn set_transform(
        &mut self,
        name: &str,
        record: &TransformRecord,
    ) -> Result<&mut Frame, FieldError> {
        if !is_transform_name(name) || !field::is_valid_name(name) {
            return Err(FieldError::InvalidName {
                name: name.to_owned(),
            });
        }
        let status_name = format!("{name}{STATUS_SUFFIX}");
        let status = match &record.status {
            Some(status) => Some(Field::new(status_name.as_str(), status.as_text())?),
            None => None,
        };
        let text: Vec<String> = record.matrix.iter().map(|&x| format_number(x)).collect();
        self.set_known(name, text.join(" "));
        match status {
            Some(status) => field::set_in(&mut self.fields, status),
            None => {
                self.remove(&status_name);
            }
        }
        Ok(self)
    }

    /// Sets a field whose name and value are valid by construction.
    fn set_known(&mut self, name: &str, value: String) -> &mut Frame {
        field::set_in(&mut self.fields, Field::checked(name, &value));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_names_need_both_frames() {
        for name in [
            "ProbeToTrackerTransform",
            "IdentityToIdentityTransform",
            "AToBTransform",
            "ToolToToTransform",
        ] {
            assert!(is_transform_name(name), "{name}");
        }
        for name in [
            "Stylus",
            "StylusTransform",
            "ToTrackerTransform",
            "ProbeToTransform",
            "ProbeToTrackerTransformStatus",
            "Transform",
        ] {
            assert!(!is_transform_name(name), "{name}");
        }
    }

    #[test]
    fn plus_number_quirks_parse() {
        let text = "1 -0 2.84176e-005 -2.410080463769708e-018 0 1 0 0 0 0 1 0 0 0 0 1";
        let matrix = parse_matrix(text).expect("16 numbers");
        assert_eq!(matrix[1].to_bits(), (-0.0f64).to_bits());
        assert_eq!(matrix[2], 2.84176e-5);
        assert!(parse_matrix("1 2 3").is_none());
        assert!(parse_matrix(&format!("{text} 1")).is_none());
        assert!(parse_matrix("1.#QNAN 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1").is_none());
    }

    #[test]
    fn formatted_numbers_read_back_exactly() {
        for x in [
            0.0,
            -0.0,
            1.0,
            -300.321,
            1e-5,
            9.99e-6,
            1e16,
            123_456_789.123_456_78,
            f64::MIN_POSITIVE,
            f64::MAX,
            5e-324,
        ] {
            let text = format_number(x);
            assert!(text.len() < 30, "{text}");
            assert_eq!(
                text.parse::<f64>().map(f64::to_bits),
                Ok(x.to_bits()),
                "{text}"
            );
        }
    }

    #[test]
    fn a_transform_reads_back_with_its_status() {
        let mut frame = Frame::new();
        let record = TransformRecord {
            matrix: [
                0.0, -1.0, 0.0, 10.5, 1.0, 0.0, 0.0, -3.25, 0.0, 0.0, 1.0, 7.0, 0.0, 0.0, 0.0, 1.0,
            ],
            status: Some(TransformStatus::OutOfView),
        };
        frame
            .set_transform("ProbeToTrackerTransform", &record)
            .expect("valid");
        assert_eq!(
            frame.field("ProbeToTrackerTransformStatus"),
            Some("OUT_OF_VIEW")
        );
        assert_eq!(
            frame.transform("ProbeToTrackerTransform"),
            Some(record.clone())
        );
        let no_status = TransformRecord {
            matrix: [0.0; 16],
            status: None,
        };
        frame
            .set_transform("ProbeToTrackerTransform", &no_status)
            .expect("valid");
        assert_eq!(frame.fields().len(), 1);
        assert_eq!(frame.transform("ProbeToTrackerTransform"), Some(no_status));
        assert!(frame.set_transform("Stylus", &record).is_err());
    }

    #[test]
    fn typed_fields_are_checked_when_set() {
        let mut frame = Frame::new();
        assert!(matches!(
            frame.set(TIMESTAMP, "soon"),
            Err(FieldError::InvalidTypedValue { .. })
        ));
        assert!(frame.set(FRAME_NUMBER, "-1").is_err());
        assert!(frame.set("AToBTransform", "1 2 3").is_err());
        frame.set(FRAME_NUMBER, "17").expect("valid");
        frame.set("Comment", "anything at all").expect("valid");
        assert_eq!(frame.frame_number(), Some(17));
    }
}
