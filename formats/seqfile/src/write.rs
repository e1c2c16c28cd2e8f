//! The MetaIO writer: the header in the order MetaIO readers need, the per-frame fields,
//! `ElementDataFile = LOCAL` last, then the pixel data.

use std::fmt::Write as _;
use std::io::Write as _;

use crate::error::SequenceWriteError;
use crate::metaio::{
    COMPRESSED_DATA, COMPRESSED_DATA_SIZE, DIM_SIZE, ELEMENT_DATA_FILE, ELEMENT_TYPE, FRAME_PREFIX,
    NDIMS, OBJECT_TYPE,
};
use crate::{Compression, Sequence};

/// The whole file.
pub(crate) fn to_bytes(
    sequence: &Sequence,
    compression: Compression,
) -> Result<Vec<u8>, SequenceWriteError> {
    if sequence.image_count() < sequence.frame_count() && sequence.frame_bytes() > 0 {
        return Err(SequenceWriteError::MissingImages {
            frame_count: sequence.frame_count(),
            image_count: sequence.image_count(),
        });
    }
    // Without pixels there is nothing to compress: an empty block stays uncompressed,
    // which every reader takes.
    let compressed = match compression {
        Compression::Zlib if !sequence.pixels.is_empty() => Some(zlib(&sequence.pixels)),
        _ => None,
    };

    // The keys the sequence derives go where PLUS puts them in its alphabetically ordered
    // headers: each just before the first kept key that sorts after it. That keeps
    // DimSize before ElementType and puts them in PLUS's own places in PLUS-written files.
    let mut derived: Vec<(&str, String)> = vec![(
        COMPRESSED_DATA,
        if compressed.is_some() {
            "True"
        } else {
            "False"
        }
        .to_owned(),
    )];
    if let Some(data) = &compressed {
        derived.push((COMPRESSED_DATA_SIZE, data.len().to_string()));
    }
    derived.push((
        DIM_SIZE,
        format!(
            "{} {} {}",
            sequence.width,
            sequence.height,
            sequence.frame_count()
        ),
    ));
    derived.push((ELEMENT_TYPE, sequence.pixel_type.as_metaio().to_owned()));
    let mut derived = derived.into_iter().peekable();

    let mut text = String::new();
    line(&mut text, OBJECT_TYPE, "Image");
    line(&mut text, NDIMS, "3");
    for field in &sequence.header {
        while let Some((key, value)) = derived.next_if(|(key, _)| *key < field.name()) {
            line(&mut text, key, &value);
        }
        line(&mut text, field.name(), field.value());
    }
    for (key, value) in derived {
        line(&mut text, key, &value);
    }
    for (index, frame) in sequence.frames.iter().enumerate() {
        for field in frame.fields() {
            let _ = writeln!(
                text,
                "{FRAME_PREFIX}{index:04}_{} = {}",
                field.name(),
                field.value()
            );
        }
    }
    line(&mut text, ELEMENT_DATA_FILE, "LOCAL");

    let data = compressed.as_deref().unwrap_or(&sequence.pixels);
    let mut bytes = text.into_bytes();
    bytes.extend_from_slice(data);
    Ok(bytes)
}

/// Appends the line `key = value`.
fn line(text: &mut String, key: &str, value: &str) {
    // Writing to a String cannot fail.
    let _ = writeln!(text, "{key} = {value}");
}

/// One zlib stream of `data`.
fn zlib(data: &[u8]) -> Vec<u8> {
    let mut encoder = flate2::write::ZlibEncoder::new(
        Vec::with_capacity(data.len() / 4),
        flate2::Compression::default(),
    );
    // Compressing into a Vec cannot fail.
    let _ = encoder.write_all(data);
    encoder.finish().unwrap_or_default()
}
