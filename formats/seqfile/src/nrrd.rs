//! The NRRD reader (.igs.nrrd / .seq.nrrd): `NRRD000N`, `field: value` lines for the
//! geometry and encoding, `key:=value` lines for the per-frame and custom fields, a blank
//! line, then the pixel data (raw or gzip).
//!
//! The `key:=value` fields are kept as header fields, so the sequence writes as MetaIO
//! with the same content; the NRRD fields (`type`, `sizes`, `encoding`, `space`, `kinds`,
//! ...) are checked or ignored and not kept, as MetaIO has keys of its own for them.

use std::collections::{BTreeMap, HashMap};

use crate::assemble::{Encoding, Problems, RawHeader};
use crate::error::SequenceParseError;
use crate::field::{self, Field};
use crate::metaio::{self, BINARY_DATA, CHANNELS, DERIVED_KEYS, FRAME_PREFIX};
use crate::{PixelType, Sequence};

const MAGIC: &[u8] = b"NRRD000";

/// Whether the bytes start with a NRRD magic line.
pub(crate) fn is_nrrd(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC) && bytes.get(MAGIC.len()).is_some_and(u8::is_ascii_digit)
}

/// The NRRD names of 8-bit unsigned pixels.
const U8_TYPES: [&str; 4] = ["uchar", "unsigned char", "uint8", "uint8_t"];

/// Reads a NRRD sequence file.
pub(crate) fn parse(bytes: &[u8], problems: &mut Problems) -> Result<Sequence, SequenceParseError> {
    let mut header = Vec::new();
    let mut first_lines: HashMap<String, usize> = HashMap::new();
    let mut frames = BTreeMap::new();
    let mut dim_size = None;
    let mut pixel_type = None;
    let mut encoding = None;
    let mut has_dimension = false;
    let mut decodable = true;
    let mut data_start = None;
    let mut pos = 0;
    let mut number = 0;

    for raw_line in bytes.split_inclusive(|&b| b == b'\n') {
        pos += raw_line.len();
        number += 1;
        if number == 1 {
            continue; // the magic line
        }
        let line_no = number;
        let Ok(text) = std::str::from_utf8(raw_line) else {
            problems.report(SequenceParseError::InvalidUtf8 { line: line_no })?;
            continue;
        };
        let text = text.trim();
        if text.is_empty() {
            data_start = Some(pos);
            break;
        }
        if text.starts_with('#') {
            continue;
        }
        if let Some((key, value)) = text.split_once(":=") {
            let (key, value) = (key.trim(), value.trim());
            if !field::is_valid_name(key) || !field::is_valid_value(value) {
                problems.report(SequenceParseError::MalformedLine { line: line_no })?;
            } else if key.starts_with(FRAME_PREFIX) {
                match metaio::split_frame_key(key) {
                    Some(frame_key) => {
                        metaio::add_frame_field(&mut frames, line_no, frame_key, value, problems)?
                    }
                    None => problems.report(SequenceParseError::MalformedFrameKey {
                        line: line_no,
                        key: key.to_owned(),
                    })?,
                }
            } else if let Some(&first_line) = first_lines.get(key) {
                problems.report(SequenceParseError::DuplicateKey {
                    line: line_no,
                    key: key.to_owned(),
                    first_line,
                })?;
            } else {
                first_lines.insert(key.to_owned(), line_no);
                // The NRRD fields say what these MetaIO keys would: theirs win, and the
                // MetaIO keys that would contradict them are not kept.
                let expected = match key {
                    _ if DERIVED_KEYS.contains(&key) => continue,
                    BINARY_DATA if !value.eq_ignore_ascii_case("true") => Some("True"),
                    CHANNELS if value != "1" => Some("1"),
                    _ => None,
                };
                match expected {
                    Some(expected) => problems.report(SequenceParseError::InvalidValue {
                        line: line_no,
                        key: key.to_owned(),
                        value: value.to_owned(),
                        expected,
                    })?,
                    None => header.push(Field::checked(key, value)),
                }
            }
            continue;
        }
        let Some((name, value)) = text.split_once(": ") else {
            problems.report(SequenceParseError::MalformedLine { line: line_no })?;
            continue;
        };
        let (name, value) = (name.trim(), value.trim());
        if !field::is_valid_value(value) {
            problems.report(SequenceParseError::MalformedLine { line: line_no })?;
            continue;
        }
        // NRRD field names are case-insensitive and may hold spaces.
        let lowered = name.to_ascii_lowercase();
        if let Some(&first_line) = first_lines.get(&lowered) {
            problems.report(SequenceParseError::DuplicateKey {
                line: line_no,
                key: name.to_owned(),
                first_line,
            })?;
            continue;
        }
        first_lines.insert(lowered.clone(), line_no);
        let unsupported = |reason| SequenceParseError::Unsupported {
            line: line_no,
            key: name.to_owned(),
            value: value.to_owned(),
            reason,
        };
        match lowered.as_str() {
            "type" if U8_TYPES.contains(&value) => pixel_type = Some(PixelType::U8),
            "type" => pixel_type = Some(PixelType::Unsupported(value.to_owned())),
            "dimension" => {
                has_dimension = true;
                if value != "3" {
                    decodable = false;
                    problems.report(unsupported("a sequence has 3 dimensions"))?;
                }
            }
            "sizes" => match metaio::parse_dims(value) {
                Some(dims) => dim_size = Some(dims),
                None => problems.report(SequenceParseError::InvalidValue {
                    line: line_no,
                    key: name.to_owned(),
                    value: value.to_owned(),
                    expected: "three integers below 2^32",
                })?,
            },
            "encoding" => match value {
                "raw" => encoding = Some(Encoding::Raw),
                "gzip" | "gz" => encoding = Some(Encoding::Gzip),
                _ => {
                    decodable = false;
                    problems.report(unsupported("the encoding must be raw or gzip"))?;
                }
            },
            "data file" | "datafile" => {
                decodable = false;
                problems.report(unsupported("the pixel data must follow the header"))?;
            }
            "line skip" | "lineskip" | "byte skip" | "byteskip" if value != "0" => {
                decodable = false;
                problems.report(unsupported("the pixel data must follow the header"))?;
            }
            _ => {}
        }
    }
    if data_start.is_none() {
        decodable = false;
        problems.report(SequenceParseError::HeaderTruncated { line: number })?;
    }
    if !has_dimension {
        problems.report(SequenceParseError::MissingKey { key: "dimension" })?;
    }
    if dim_size.is_none() && !first_lines.contains_key("sizes") {
        problems.report(SequenceParseError::MissingKey { key: "sizes" })?;
    }
    if encoding.is_none() && !first_lines.contains_key("encoding") {
        decodable = false;
        problems.report(SequenceParseError::MissingKey { key: "encoding" })?;
    }
    let has_pixels = dim_size.is_some_and(|[w, h, _]| w > 0 && h > 0);
    let pixel_type = match pixel_type {
        Some(PixelType::Unsupported(name)) if has_pixels => {
            decodable = false;
            problems.report(SequenceParseError::Unsupported {
                line: first_lines.get("type").copied().unwrap_or(0),
                key: "type".to_owned(),
                value: name.clone(),
                reason: "images must be 8-bit unsigned (uchar)",
            })?;
            PixelType::Unsupported(name)
        }
        Some(pixel_type) => pixel_type,
        None => {
            decodable &= !has_pixels;
            problems.report(SequenceParseError::MissingKey { key: "type" })?;
            PixelType::U8
        }
    };
    let data = data_start.map_or(&[][..], |start| &bytes[start..]);
    let raw = RawHeader {
        header,
        frames,
        dim_size,
        pixel_type,
        encoding: encoding.filter(|_| decodable),
    };
    crate::assemble::assemble(raw, data, problems)
}
