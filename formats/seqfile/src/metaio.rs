//! The MetaIO reader (.igs.mha / .seq.mha): `Key = Value` lines up to
//! `ElementDataFile = LOCAL`, then the pixel data.

use std::collections::{BTreeMap, HashMap};

use crate::assemble::{Encoding, Problems, RawHeader};
use crate::error::SequenceParseError;
use crate::field::{self, Field};
use crate::frame::{self, Frame};
use crate::{PixelType, Sequence};

/// Header keys the writer derives from the sequence, so they are not kept as header fields.
pub(crate) const DERIVED_KEYS: [&str; 7] = [
    OBJECT_TYPE,
    NDIMS,
    COMPRESSED_DATA,
    COMPRESSED_DATA_SIZE,
    DIM_SIZE,
    ELEMENT_TYPE,
    ELEMENT_DATA_FILE,
];
pub(crate) const OBJECT_TYPE: &str = "ObjectType";
pub(crate) const NDIMS: &str = "NDims";
pub(crate) const COMPRESSED_DATA: &str = "CompressedData";
pub(crate) const COMPRESSED_DATA_SIZE: &str = "CompressedDataSize";
pub(crate) const DIM_SIZE: &str = "DimSize";
pub(crate) const ELEMENT_TYPE: &str = "ElementType";
pub(crate) const ELEMENT_DATA_FILE: &str = "ElementDataFile";
pub(crate) const BINARY_DATA: &str = "BinaryData";
pub(crate) const CHANNELS: &str = "ElementNumberOfChannels";
pub(crate) const FRAME_PREFIX: &str = "Seq_Frame";
pub(crate) const MET_UCHAR: &str = "MET_UCHAR";

/// A per-frame key `Seq_Frame<index>_<name>`: the index and the name.
pub(crate) fn split_frame_key(key: &str) -> Option<(usize, &str)> {
    let rest = key.strip_prefix(FRAME_PREFIX)?;
    let (digits, name) = rest.split_once('_')?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || name.is_empty() {
        return None;
    }
    Some((digits.parse().ok()?, name))
}

/// Adds a per-frame field to its frame, unless its value or a duplicate is a problem.
pub(crate) fn add_frame_field(
    frames: &mut BTreeMap<usize, (usize, Frame)>,
    line: usize,
    (index, name): (usize, &str),
    value: &str,
    problems: &mut Problems,
) -> Result<(), SequenceParseError> {
    if let Err(expected) = frame::check_typed_value(name, value) {
        return problems.report(SequenceParseError::InvalidFrameField {
            line,
            frame: index,
            field: name.to_owned(),
            value: value.to_owned(),
            expected,
        });
    }
    let (_, frame) = frames.entry(index).or_insert_with(|| (line, Frame::new()));
    if frame.field(name).is_some() {
        return problems.report(SequenceParseError::DuplicateFrameField {
            line,
            frame: index,
            field: name.to_owned(),
        });
    }
    frame.push_checked(Field::checked(name, value));
    Ok(())
}

/// A `True`/`False` value as MetaIO writes it.
fn parse_bool(value: &str) -> Option<bool> {
    if value.eq_ignore_ascii_case("true") {
        Some(true)
    } else if value.eq_ignore_ascii_case("false") {
        Some(false)
    } else {
        None
    }
}

/// Three integers below 2^32, whitespace-separated (PLUS pads them).
pub(crate) fn parse_dims(value: &str) -> Option<[u32; 3]> {
    let mut parts = value.split_whitespace().map(|p| p.parse::<u32>().ok());
    let dims = [parts.next()??, parts.next()??, parts.next()??];
    parts.next().is_none().then_some(dims)
}

/// Reads a MetaIO sequence file.
pub(crate) fn parse(bytes: &[u8], problems: &mut Problems) -> Result<Sequence, SequenceParseError> {
    let mut header = Vec::new();
    let mut first_lines: HashMap<String, usize> = HashMap::new();
    let mut frames = BTreeMap::new();
    let mut dim_size = None;
    let mut element_type: Option<(usize, String)> = None;
    let mut compressed: Option<Option<bool>> = None;
    let mut compressed_size: Option<(usize, u64)> = None;
    let mut channels: Option<(usize, u32, String)> = None;
    let mut decodable = true;
    let mut data_start = None;
    let mut seen_a_line = false;
    // Where the line after the current one starts, and the current line's number.
    let (mut pos, mut number) = (0, 0);

    for line in bytes.split_inclusive(|&b| b == b'\n') {
        pos += line.len();
        number += 1;
        let line_no = number;
        let Ok(text) = std::str::from_utf8(line) else {
            if !seen_a_line {
                return Err(SequenceParseError::NotASequenceFile);
            }
            problems.report(SequenceParseError::InvalidUtf8 { line: line_no })?;
            continue;
        };
        let text = text.trim();
        if text.is_empty() {
            continue;
        }
        let key_value = text
            .split_once('=')
            .map(|(k, v)| (k.trim(), v.trim()))
            .filter(|(k, v)| field::is_valid_name(k) && field::is_valid_value(v));
        let Some((key, value)) = key_value else {
            if !seen_a_line {
                return Err(SequenceParseError::NotASequenceFile);
            }
            problems.report(SequenceParseError::MalformedLine { line: line_no })?;
            continue;
        };
        seen_a_line = true;

        if key.starts_with(FRAME_PREFIX) {
            match split_frame_key(key) {
                Some(frame_key) => {
                    add_frame_field(&mut frames, line_no, frame_key, value, problems)?
                }
                None => problems.report(SequenceParseError::MalformedFrameKey {
                    line: line_no,
                    key: key.to_owned(),
                })?,
            }
            continue;
        }
        if let Some(&first_line) = first_lines.get(key) {
            problems.report(SequenceParseError::DuplicateKey {
                line: line_no,
                key: key.to_owned(),
                first_line,
            })?;
            continue;
        }
        first_lines.insert(key.to_owned(), line_no);
        let invalid = |expected| SequenceParseError::InvalidValue {
            line: line_no,
            key: key.to_owned(),
            value: value.to_owned(),
            expected,
        };
        let unsupported = |reason| SequenceParseError::Unsupported {
            line: line_no,
            key: key.to_owned(),
            value: value.to_owned(),
            reason,
        };
        match key {
            ELEMENT_DATA_FILE => {
                if value != "LOCAL" {
                    decodable = false;
                    problems
                        .report(unsupported("the pixel data must follow the header (LOCAL)"))?;
                }
                data_start = Some(pos);
                break;
            }
            OBJECT_TYPE if value != "Image" => {
                problems.report(unsupported("a sequence is an Image"))?;
            }
            NDIMS if value != "3" => {
                decodable = false;
                problems.report(unsupported("a sequence has 3 dimensions"))?;
            }
            OBJECT_TYPE | NDIMS => {}
            DIM_SIZE => match parse_dims(value) {
                Some(dims) => dim_size = Some(dims),
                None => problems.report(invalid("three integers below 2^32"))?,
            },
            ELEMENT_TYPE => element_type = Some((line_no, value.to_owned())),
            COMPRESSED_DATA => {
                compressed = Some(parse_bool(value));
                if compressed == Some(None) {
                    problems.report(invalid("True or False"))?;
                }
            }
            COMPRESSED_DATA_SIZE => match value.parse::<u64>() {
                Ok(size) => compressed_size = Some((line_no, size)),
                Err(_) => problems.report(invalid("a byte count"))?,
            },
            BINARY_DATA if parse_bool(value) != Some(true) => {
                decodable = false;
                problems.report(unsupported("only binary pixel data (True)"))?;
            }
            CHANNELS => match value.parse::<u32>() {
                Ok(n) if n >= 1 => {
                    channels = Some((line_no, n, value.to_owned()));
                    header.push(Field::checked(key, value));
                }
                _ => problems.report(invalid("a channel count of at least 1"))?,
            },
            _ => header.push(Field::checked(key, value)),
        }
    }
    if !seen_a_line {
        return Err(SequenceParseError::NotASequenceFile);
    }
    if data_start.is_none() {
        decodable = false;
        problems.report(SequenceParseError::HeaderTruncated { line: number })?;
    }
    if dim_size.is_none() && !first_lines.contains_key(DIM_SIZE) {
        problems.report(SequenceParseError::MissingKey { key: DIM_SIZE })?;
    }
    let has_pixels = dim_size.is_some_and(|[w, h, _]| w > 0 && h > 0);
    let pixel_type = match element_type {
        None => {
            decodable &= !has_pixels;
            problems.report(SequenceParseError::MissingKey { key: ELEMENT_TYPE })?;
            PixelType::U8
        }
        Some((_, name)) if name == MET_UCHAR => PixelType::U8,
        Some((line, name)) => {
            if has_pixels {
                decodable = false;
                problems.report(SequenceParseError::Unsupported {
                    line,
                    key: ELEMENT_TYPE.to_owned(),
                    value: name.clone(),
                    reason: "images must be MET_UCHAR (8-bit)",
                })?;
            }
            PixelType::Unsupported(name)
        }
    };
    if let Some((line, _, value)) = channels.filter(|&(_, n, _)| n != 1 && has_pixels) {
        decodable = false;
        problems.report(SequenceParseError::Unsupported {
            line,
            key: CHANNELS.to_owned(),
            value,
            reason: "images must have one channel",
        })?;
    }
    // No CompressedData line means uncompressed; `None` is a value that says neither.
    let compressed = compressed.unwrap_or(Some(false));
    if let (Some((line, _)), Some(false)) = (compressed_size, compressed) {
        problems.report(SequenceParseError::CompressedSizeWithoutCompression { line })?;
    }
    let encoding = match compressed {
        _ if !decodable => None,
        Some(true) => Some(Encoding::Zlib {
            declared_size: compressed_size.map(|(_, size)| size),
        }),
        Some(false) => Some(Encoding::Raw),
        None => None,
    };
    let data = data_start.map_or(&[][..], |start| &bytes[start..]);
    let raw = RawHeader {
        header,
        frames,
        dim_size,
        pixel_type,
        encoding,
    };
    crate::assemble::assemble(raw, data, problems)
}
