//! Generated sequences: builder -> bytes -> parse gives the very same sequence, with every
//! number read back bit for bit.

use proptest::prelude::*;

use posebus_seqfile::{
    Compression, Frame, Sequence, SequenceBuilder, TransformRecord, TransformStatus,
};

use crate::support::assert_valid_header;

const TRANSFORM_NAMES: [&str; 3] = [
    "ProbeToTrackerTransform",
    "StylusToReferenceTransform",
    "ImageToProbeTransform",
];

#[derive(Debug, Clone)]
struct FrameSpec {
    timestamp_s: f64,
    unfiltered_s: Option<f64>,
    frame_number: Option<u64>,
    transforms: Vec<(usize, [f64; 16], Option<String>)>,
    custom: Vec<(String, String)>,
}

fn text_value() -> impl Strategy<Value = String> {
    // Printable text without leading or trailing whitespace, possibly empty.
    "([!-~]([ -~]{0,20}[!-~])?)?"
}

fn status_text() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("OK".to_owned()),
        Just("INVALID".to_owned()),
        Just("MISSING".to_owned()),
        Just("OUT_OF_VIEW".to_owned()),
        Just("OUT_OF_VOLUME".to_owned()),
        "[A-Z_]{1,12}",
    ]
}

fn frame_spec() -> impl Strategy<Value = FrameSpec> {
    (
        any::<f64>(),
        proptest::option::of(any::<f64>()),
        proptest::option::of(any::<u64>()),
        proptest::collection::vec(
            (
                0..TRANSFORM_NAMES.len(),
                any::<[f64; 16]>(),
                proptest::option::of(status_text()),
            ),
            0..3,
        ),
        proptest::collection::vec(("Custom[A-Za-z0-9_]{0,8}", text_value()), 0..3),
    )
        .prop_map(
            |(timestamp_s, unfiltered_s, frame_number, transforms, custom)| FrameSpec {
                timestamp_s,
                unfiltered_s,
                frame_number,
                transforms,
                custom,
            },
        )
}

fn build_frame(spec: &FrameSpec) -> Frame {
    let mut frame = Frame::new();
    frame.set_timestamp_s(spec.timestamp_s);
    if let Some(t) = spec.unfiltered_s {
        frame.set_unfiltered_timestamp_s(t);
    }
    if let Some(n) = spec.frame_number {
        frame.set_frame_number(n);
    }
    for (name, matrix, status) in &spec.transforms {
        let record = TransformRecord {
            matrix: *matrix,
            status: status.as_deref().map(TransformStatus::from_text),
        };
        frame
            .set_transform(TRANSFORM_NAMES[*name], &record)
            .expect("valid transform");
    }
    for (name, value) in &spec.custom {
        frame
            .set(name.as_str(), value.as_str())
            .expect("valid custom field");
    }
    frame
}

fn bits(x: Option<f64>) -> Option<u64> {
    x.map(f64::to_bits)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn built_sequences_read_back_identically(
        image in proptest::option::of((1u32..7, 1u32..5)),
        frames in proptest::collection::vec((frame_spec(), proptest::collection::vec(any::<u8>(), 36)), 0..6),
        header in proptest::collection::vec(("Custom[A-Za-z0-9]{0,8}", text_value()), 0..4),
        zlib in any::<bool>(),
    ) {
        let mut builder = match image {
            Some((width, height)) => SequenceBuilder::image(width, height).expect("valid size"),
            None => SequenceBuilder::tracker_only(),
        };
        for (name, value) in &header {
            builder.header_field(name.as_str(), value.as_str()).expect("valid header field");
        }
        for (spec, pixels) in &frames {
            let frame = build_frame(spec);
            match image {
                Some((w, h)) => builder.push_image_frame(frame, &pixels[..(w * h) as usize]),
                None => builder.push_frame(frame),
            }
            .expect("valid frame");
        }
        let sequence = builder.build();
        let compression = if zlib { Compression::Zlib } else { Compression::None };
        let bytes = sequence.to_bytes(compression).expect("complete");
        assert_valid_header(&bytes);
        let again = Sequence::parse(&bytes).expect("what we write reads strictly");
        prop_assert_eq!(&again, &sequence);

        for ((spec, pixels), (i, frame)) in frames.iter().zip(again.frames().iter().enumerate()) {
            prop_assert_eq!(bits(frame.timestamp_s()), bits(Some(spec.timestamp_s)));
            prop_assert_eq!(bits(frame.unfiltered_timestamp_s()), bits(spec.unfiltered_s));
            prop_assert_eq!(frame.frame_number(), spec.frame_number);
            for (index, name) in TRANSFORM_NAMES.iter().enumerate() {
                // A later transform of the same name replaces an earlier one.
                let last = spec.transforms.iter().rev().find(|(n, _, _)| *n == index);
                let Some((_, matrix, status)) = last else {
                    prop_assert_eq!(frame.transform(name), None);
                    continue;
                };
                let record = frame.transform(name).expect("written");
                prop_assert_eq!(record.matrix.map(f64::to_bits), matrix.map(f64::to_bits));
                prop_assert_eq!(record.status, status.as_deref().map(TransformStatus::from_text));
            }
            if let Some((w, h)) = image {
                prop_assert_eq!(again.image(i), Some(&pixels[..(w * h) as usize]));
            }
        }
    }
}
