//! Helpers shared by the tests: the real files, header surgery and a header order check.

use std::path::PathBuf;

use posebus_seqfile::{
    Frame, ImageStatus, Sequence, SequenceBuilder, TransformRecord, TransformStatus,
};

/// The real PLUS recordings (read-only).
pub fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/plus")
}

/// The bytes of a real file.
pub fn real_file(name: &str) -> Vec<u8> {
    let path = data_dir().join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Where the pixel data starts: just after the `ElementDataFile` line.
pub fn data_start(bytes: &[u8]) -> usize {
    let at = bytes
        .windows(15)
        .position(|w| w == b"ElementDataFile")
        .expect("an ElementDataFile line");
    at + bytes[at..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len() - at, |n| n + 1)
}

/// The header lines (without line breaks) and the data after them.
pub fn split(bytes: &[u8]) -> (Vec<String>, &[u8]) {
    let start = data_start(bytes);
    let header = std::str::from_utf8(&bytes[..start]).expect("an ASCII header");
    (header.lines().map(str::to_owned).collect(), &bytes[start..])
}

/// A file from header lines and data.
pub fn join(lines: &[String], data: &[u8]) -> Vec<u8> {
    let mut bytes = Vec::new();
    for line in lines {
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
    }
    bytes.extend_from_slice(data);
    bytes
}

/// The file with the value of header key `key` replaced.
pub fn with_value(bytes: &[u8], key: &str, value: &str) -> Vec<u8> {
    let (mut lines, data) = split(bytes);
    let line = lines
        .iter_mut()
        .find(|l| l.split('=').next().map(str::trim) == Some(key))
        .unwrap_or_else(|| panic!("no {key} line"));
    *line = format!("{key} = {value}");
    join(&lines, data)
}

/// The 1-based line number of the header key `key`.
pub fn line_of(bytes: &[u8], key: &str) -> usize {
    let (lines, _) = split(bytes);
    1 + lines
        .iter()
        .position(|l| l.split('=').next().map(str::trim) == Some(key))
        .unwrap_or_else(|| panic!("no {key} line"))
}

/// Checks that a written file's header is in an order MetaIO readers accept, with sizes that
/// are right: ObjectType first, NDims second, DimSize before ElementType, every header key
/// before the per-frame fields, ElementDataFile = LOCAL last and the data right after it.
pub fn assert_valid_header(bytes: &[u8]) {
    let (lines, data) = split(bytes);
    let pairs: Vec<(&str, &str)> = lines
        .iter()
        .map(|l| {
            let (k, v) = l.split_once(" = ").unwrap_or_else(|| panic!("{l:?}"));
            (k, v)
        })
        .collect();
    let keys: Vec<&str> = pairs.iter().map(|(k, _)| *k).collect();
    assert_eq!(pairs[0], ("ObjectType", "Image"));
    assert_eq!(pairs[1], ("NDims", "3"));
    assert_eq!(pairs.last(), Some(&("ElementDataFile", "LOCAL")));
    let position = |key: &str| keys.iter().position(|k| *k == key);
    let dim_size = position("DimSize").expect("DimSize");
    let element_type = position("ElementType").expect("ElementType");
    assert!(dim_size < element_type, "DimSize before ElementType");
    let first_frame = keys
        .iter()
        .position(|k| k.starts_with("Seq_Frame"))
        .unwrap_or(keys.len() - 1);
    assert!(
        keys[first_frame..keys.len() - 1]
            .iter()
            .all(|k| k.starts_with("Seq_Frame")),
        "header keys after the first frame field"
    );
    assert!(element_type < first_frame && dim_size < first_frame);
    let compressed = pairs[position("CompressedData").expect("CompressedData")].1;
    match compressed {
        "True" => {
            let size = pairs[position("CompressedDataSize").expect("CompressedDataSize")].1;
            assert_eq!(size.parse::<usize>(), Ok(data.len()));
            assert_eq!(
                position("CompressedDataSize"),
                position("CompressedData").map(|p| p + 1)
            );
        }
        "False" => assert_eq!(position("CompressedDataSize"), None),
        other => panic!("CompressedData = {other}"),
    }
    let mut unique = keys.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), keys.len(), "a key twice");
}

/// A small tracked-ultrasound sequence: `frames` images of `width` x `height` with a
/// gradient and a moving bright line, each with a probe transform and timestamps.
pub fn small_image_sequence(width: u32, height: u32, frames: usize) -> Sequence {
    let mut builder = SequenceBuilder::image(width, height).expect("valid size");
    for i in 0..frames {
        let pixels: Vec<u8> = (0..height)
            .flat_map(|y| {
                (0..width).map(move |x| {
                    if y as usize == (i * 3) % height as usize {
                        255
                    } else {
                        ((x * 7 + y * 3) % 200) as u8
                    }
                })
            })
            .collect();
        builder
            .push_image_frame(tracked_frame(i), &pixels)
            .expect("valid frame");
    }
    builder.build()
}

/// A small tracker-only sequence of `frames` frames.
pub fn small_tracker_sequence(frames: usize) -> Sequence {
    let mut builder = SequenceBuilder::tracker_only();
    for i in 0..frames {
        builder.push_frame(tracked_frame(i)).expect("valid frame");
    }
    builder.build()
}

/// A frame with a probe transform (status OK except every 7th), a frame number and both
/// timestamps.
pub fn tracked_frame(i: usize) -> Frame {
    let t = i as f64 / 40.0;
    let mut matrix = [0.0; 16];
    (matrix[0], matrix[5], matrix[10], matrix[15]) = (1.0, 1.0, 1.0, 1.0);
    (matrix[3], matrix[7], matrix[11]) = (100.0 + t, -20.5, 3.0 * t.sin());
    let status = Some(if i % 7 == 6 {
        TransformStatus::Invalid
    } else {
        TransformStatus::Ok
    });
    let mut frame = Frame::new();
    frame
        .set_frame_number(1000 + i as u64)
        .set_transform(
            "ProbeToTrackerTransform",
            &TransformRecord { matrix, status },
        )
        .expect("valid transform")
        .set_timestamp_s(7415.5 + t)
        .set_unfiltered_timestamp_s(7415.5 + t + 0.0013)
        .set_image_status(&ImageStatus::Ok)
        .expect("valid status");
    frame
}
