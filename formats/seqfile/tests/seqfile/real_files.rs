//! Every real PLUS recording in shared/data/plus: frame counts, geometry, transforms, the
//! quirks of each file, and read -> write -> read round trips.

use posebus_seqfile::{Compression, ImageStatus, PixelType, Sequence, TransformStatus};

use crate::support::{assert_valid_header, data_dir, real_file, split};

struct Expected {
    file: &'static str,
    frames: usize,
    width: u32,
    height: u32,
    element_type: &'static str,
    transforms: &'static [&'static str],
}

const PROBE: &str = "ProbeToTrackerTransform";
const REFERENCE: &str = "ReferenceToTrackerTransform";
const STYLUS: &str = "StylusToTrackerTransform";

const FILES: [Expected; 7] = [
    Expected {
        file: "WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha",
        frames: 801,
        width: 0,
        height: 0,
        element_type: "MET_OTHER",
        transforms: &[PROBE, REFERENCE, STYLUS],
    },
    Expected {
        file: "WaterTankBottomTranslationVideoBuffer.igs.mha",
        frames: 201,
        width: 820,
        height: 616,
        element_type: "MET_UCHAR",
        transforms: &[],
    },
    Expected {
        file: "WaterTankBottomTranslationCombined.igs.mha",
        frames: 201,
        width: 820,
        height: 616,
        element_type: "MET_UCHAR",
        transforms: &[PROBE, REFERENCE, STYLUS],
    },
    Expected {
        file: "TimestampFilteringTest.igs.mha",
        frames: 500,
        width: 1,
        height: 1,
        element_type: "MET_UCHAR",
        transforms: &["IdentityToIdentityTransform"],
    },
    Expected {
        file: "TransformInterpolationTest.igs.mha",
        frames: 500,
        width: 1,
        height: 1,
        element_type: "MET_UCHAR",
        transforms: &[PROBE, REFERENCE],
    },
    Expected {
        file: "SlidingProbeTrackingData.igs.mha",
        frames: 85,
        width: 0,
        height: 0,
        element_type: "MET_OTHER",
        transforms: &["NeedleToTrackerTransform", PROBE, REFERENCE],
    },
    Expected {
        file: "EightLandmarkPointsTrackedForPhantomRegistration.igs.mha",
        frames: 1000,
        width: 0,
        height: 0,
        element_type: "MET_OTHER",
        transforms: &[REFERENCE, STYLUS],
    },
];

fn read(file: &str) -> Sequence {
    Sequence::read(data_dir().join(file)).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn every_real_file_parses_with_its_frame_count_geometry_and_transforms() {
    let mut found: Vec<_> = std::fs::read_dir(data_dir())
        .expect("the data directory")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|name| name.ends_with(".mha"))
        .collect();
    found.sort();
    let mut listed: Vec<_> = FILES.iter().map(|e| e.file.to_owned()).collect();
    listed.sort();
    assert_eq!(found, listed, "every .mha file is checked");

    for expected in &FILES {
        let sequence = read(expected.file);
        let file = expected.file;
        assert_eq!(sequence.frame_count(), expected.frames, "{file}");
        assert_eq!(
            (sequence.width(), sequence.height()),
            (expected.width, expected.height),
            "{file}"
        );
        assert_eq!(
            sequence.pixel_type().as_metaio(),
            expected.element_type,
            "{file}"
        );
        assert_eq!(sequence.transform_names(), expected.transforms, "{file}");
        let has_images = expected.width > 0;
        assert_eq!(
            sequence.image_count(),
            if has_images { expected.frames } else { 0 },
            "{file}"
        );
        for (i, frame) in sequence.frames().iter().enumerate() {
            assert!(frame.timestamp_s().is_some(), "{file} frame {i}");
            for name in expected.transforms {
                let record = frame
                    .transform(name)
                    .unwrap_or_else(|| panic!("{file} frame {i} {name}"));
                if record.is_ok() {
                    record
                        .to_isometry()
                        .unwrap_or_else(|e| panic!("{file} frame {i} {name}: {e}"));
                }
            }
        }
        // Filtered timestamps never go back.
        let times: Vec<f64> = sequence
            .frames()
            .iter()
            .filter_map(|f| f.timestamp_s())
            .collect();
        assert!(times.windows(2).all(|w| w[1] >= w[0]), "{file}");
    }
}

#[test]
fn header_keys_are_kept_in_file_order() {
    let sequence = read("WaterTankBottomTranslationCombined.igs.mha");
    let keys: Vec<&str> = sequence.header().iter().map(|f| f.name()).collect();
    assert_eq!(
        keys,
        [
            "AnatomicalOrientation",
            "BinaryData",
            "BinaryDataByteOrderMSB",
            "CenterOfRotation",
            "ElementNumberOfChannels",
            "ElementSpacing",
            "Kinds",
            "Offset",
            "TransformMatrix",
            "UltrasoundImageOrientation",
            "UltrasoundImageType",
        ]
    );
    // Padding inside a value is kept; the padding around it is not.
    assert_eq!(
        sequence.header_value("Kinds"),
        Some("domain domain               list")
    );
    assert_eq!(
        sequence.header_value("UltrasoundImageType"),
        Some("BRIGHTNESS")
    );

    // TimestampFilteringTest has its frame fields before DimSize, and custom-field lists.
    let sequence = read("TimestampFilteringTest.igs.mha");
    assert_eq!(
        sequence.header_value("CustomFrameFieldNames"),
        Some(
            "IdentityToIdentityTransform Timestamp UnfilteredTimestamp FrameNumber IdentityToIdentityTransformStatus"
        )
    );
    assert_eq!(
        sequence.header_value("DefaultFrameTransformName"),
        Some("IdentityToIdentityTransform")
    );
}

#[test]
fn the_written_header_of_a_plus_file_keeps_plus_order() {
    let bytes = real_file("WaterTankBottomTranslationCombined.igs.mha");
    let (original, _) = split(&bytes);
    let sequence = Sequence::parse(&bytes).expect("valid");
    let written = sequence.to_bytes(Compression::Zlib).expect("complete");
    assert_valid_header(&written);
    let (lines, _) = split(&written);
    let keys = |lines: &[String]| -> Vec<String> {
        lines
            .iter()
            .map(|l| l.split('=').next().unwrap_or_default().trim().to_owned())
            .collect()
    };
    assert_eq!(keys(&lines), keys(&original), "same keys in the same order");
    // Only the padding of derived values and per-frame values differs.
    for (ours, theirs) in lines.iter().zip(&original) {
        let squeeze = |s: &str| s.split_whitespace().collect::<Vec<_>>().join(" ");
        if !ours.starts_with("CompressedDataSize") {
            assert_eq!(squeeze(ours), squeeze(theirs));
        }
    }
}

#[test]
fn every_real_file_round_trips_compressed_and_uncompressed() {
    for expected in &FILES {
        let sequence = read(expected.file);
        for compression in [Compression::None, Compression::Zlib] {
            let bytes = sequence.to_bytes(compression).expect("complete");
            assert_valid_header(&bytes);
            let again = Sequence::parse(&bytes)
                .unwrap_or_else(|e| panic!("{} {compression:?}: {e}", expected.file));
            assert!(again == sequence, "{} {compression:?}", expected.file);
        }
    }
}

#[test]
fn the_water_tank_images_are_those_of_the_video_buffer() {
    let video = read("WaterTankBottomTranslationVideoBuffer.igs.mha");
    let combined = read("WaterTankBottomTranslationCombined.igs.mha");
    assert_eq!(video.pixels(), combined.pixels());
    let first = combined.image(0).expect("an image");
    assert_eq!(first.len(), 820 * 616);
    // The images are dark (the first peaks at 104) but for the tank bottom, a bright line
    // around row 250.
    let row_sums: Vec<u32> = first
        .chunks_exact(820)
        .map(|row| row.iter().map(|&p| u32::from(p)).sum())
        .collect();
    let brightest = (0..616).max_by_key(|&y| row_sums[y]).expect("rows");
    assert!((200..320).contains(&brightest), "brightest row {brightest}");
    assert_eq!(combined.image(201), None);
    for (v, c) in video.frames().iter().zip(combined.frames()) {
        assert_eq!(v.frame_number(), c.frame_number());
        assert_eq!(v.timestamp_s(), c.timestamp_s());
        assert_eq!(c.image_status(), Some(ImageStatus::Ok));
    }
}

#[test]
fn the_quirks_of_the_real_files_read_as_plus_means_them() {
    let tracker = read("WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha");
    let frame = &tracker.frames()[0];
    assert_eq!(frame.frame_number(), Some(332_203));
    assert_eq!(frame.timestamp_s(), Some(7415.679586));
    assert_eq!(frame.unfiltered_timestamp_s(), Some(7415.68));
    assert_eq!(frame.image_status(), Some(ImageStatus::Invalid));
    let stylus = frame.transform(STYLUS).expect("recorded");
    assert_eq!(stylus.matrix[8], 2.84176e-5, "exponent with three digits");
    let probe = frame.transform(PROBE).expect("recorded");
    assert_eq!(probe.matrix[12].to_bits(), (-0.0f64).to_bits(), "-0");
    assert_eq!(probe.status, Some(TransformStatus::Ok));

    let interpolation = read("TransformInterpolationTest.igs.mha");
    let invalid: Vec<usize> = interpolation
        .frames()
        .iter()
        .enumerate()
        .filter(|(_, f)| f.transform(PROBE).is_some_and(|t| !t.is_ok()))
        .map(|(i, _)| i)
        .collect();
    assert_eq!(invalid, [7], "one INVALID transform");
    assert_eq!(
        interpolation.frames()[7]
            .transform(PROBE)
            .and_then(|t| t.status),
        Some(TransformStatus::Invalid)
    );
    // ReferenceToTracker has no status field in this file, and "Stylus" is a 16-number
    // field that is not named like a transform.
    assert!(
        interpolation
            .frames()
            .iter()
            .all(|f| f.transform(REFERENCE).is_some_and(|t| t.status.is_none()))
    );
    assert!(
        interpolation
            .frames()
            .iter()
            .all(|f| f.field("Stylus").is_some())
    );
    assert_eq!(interpolation.frames()[0].transform("Stylus"), None);
    // Its 1x1 "images" are not blank: arbitrary multiples of 8, as if left uninitialized.
    assert_eq!(interpolation.pixels().len(), 500);
    assert!(interpolation.pixels().iter().all(|&p| p % 8 == 0));
    assert!(interpolation.pixels().iter().any(|&p| p != 0));

    let landmarks = read("EightLandmarkPointsTrackedForPhantomRegistration.igs.mha");
    assert_eq!(
        landmarks.pixel_type(),
        &PixelType::Unsupported("MET_OTHER".to_owned())
    );
    assert_eq!(
        landmarks.frames()[0].frame_number(),
        None,
        "no FrameNumber field"
    );
    assert_eq!(landmarks.frames()[0].unfiltered_timestamp_s(), None);

    let filtering = read("TimestampFilteringTest.igs.mha");
    assert!(
        filtering.pixels().iter().all(|&p| p == 0),
        "1x1 blank images"
    );
    let numbers: Vec<u64> = filtering
        .frames()
        .iter()
        .filter_map(|f| f.frame_number())
        .collect();
    assert_eq!(numbers.len(), 500);
    assert!(
        numbers.windows(2).any(|w| w[1] - w[0] > 1),
        "frame-number gaps"
    );
}
