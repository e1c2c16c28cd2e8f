//! Byte vectors worked out by hand from the specification, round trips of every content
//! kind in both header versions, and the streaming decoder on chunked and hostile input.
//!
//! The expected CRCs were computed with an independent bit-at-a-time CRC-64/ECMA-182 (a
//! short Python script over the hand-written body bytes), not with this crate.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;

use crate::*;

/// Bytes from hex digits, whitespace ignored.
fn hex(s: &str) -> Vec<u8> {
    let digits: Vec<u8> = s.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
    digits
        .chunks(2)
        .map(|pair| u8::from_str_radix(std::str::from_utf8(pair).unwrap(), 16).unwrap())
        .collect()
}

/// 1_700_000_000.5 s: seconds 0x6553F100, fraction 0.5 x 2^32 = 0x80000000.
const T_1700000000_5: u64 = 1_700_000_000_500_000_000;

/// Identity rotation, translation (1, 2, 3) mm: 1.0f32 = 3F800000, 2.0 = 40000000,
/// 3.0 = 40400000, in the order R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ.
const TRANSFORM_CONTENT: &str = "
    3F800000 00000000 00000000
    00000000 3F800000 00000000
    00000000 00000000 3F800000
    3F800000 40000000 40400000";

fn probe_transform() -> Message {
    Message::new(
        DeviceName::new("ProbeToTracker").unwrap(),
        Timestamp::from_unix_ns(T_1700000000_5).unwrap(),
        Body::Transform(Transform::from_row_major(&[
            1.0, 0.0, 0.0, 1.0, //
            0.0, 1.0, 0.0, 2.0, //
            0.0, 0.0, 1.0, 3.0, //
            0.0, 0.0, 0.0, 1.0,
        ])),
    )
}

#[test]
fn transform_message_vector() {
    let expected = hex(&format!(
        "0001
         5452414E53464F524D000000
         50726F6265546F547261636B6572 000000000000
         6553F100 80000000
         0000000000000030
         ACF68624880F705E
         {TRANSFORM_CONTENT}"
    ));
    let bytes = probe_transform().to_bytes().unwrap();
    // Field by field, then whole.
    assert_eq!(bytes.len(), 58 + 48);
    assert_eq!(bytes[0..2], [0x00, 0x01], "version 1");
    assert_eq!(&bytes[2..14], b"TRANSFORM\0\0\0", "type name, NUL padded");
    assert_eq!(&bytes[14..34], b"ProbeToTracker\0\0\0\0\0\0", "device name");
    assert_eq!(bytes[34..42], hex("6553F10080000000"), "timestamp");
    assert_eq!(bytes[42..50], 48u64.to_be_bytes(), "body size");
    assert_eq!(bytes[50..58], 0xACF6_8624_880F_705Eu64.to_be_bytes(), "CRC");
    assert_eq!(bytes[58..], hex(TRANSFORM_CONTENT), "column-major 3x4");
    assert_eq!(bytes, expected);
    assert_eq!(Message::from_bytes(&expected, 48), Ok(probe_transform()));
}

#[test]
fn transform_v3_metadata_vector() {
    let mut message = probe_transform();
    message.v3 = Some(V3 {
        message_id: 7,
        metadata: vec![MetaEntry::ascii("TransformStatus", "OK")],
    });
    let body = hex(&format!(
        "000C 000A 00000011 00000007
         {TRANSFORM_CONTENT}
         0001 000F 0003 00000002
         {}",
        "5472616E73666F726D537461747573 4F4B"
    ));
    assert_eq!(body.len(), 87);
    assert_eq!(body[0..2], 12u16.to_be_bytes(), "extended header size");
    assert_eq!(
        body[2..4],
        10u16.to_be_bytes(),
        "metadata header size 2 + 8"
    );
    assert_eq!(body[4..8], 17u32.to_be_bytes(), "metadata size 15 + 2");
    assert_eq!(&body[70..], b"TransformStatusOK");
    let bytes = message.to_bytes().unwrap();
    assert_eq!(bytes[0..2], [0x00, 0x02], "header version 2");
    assert_eq!(bytes[42..50], 87u64.to_be_bytes());
    assert_eq!(bytes[50..58], 0x35B1_62A0_4340_8513u64.to_be_bytes());
    assert_eq!(bytes[58..], body);
    let decoded = Message::from_bytes(&bytes, 1000).unwrap();
    let entry = decoded.v3.as_ref().unwrap().get("TransformStatus").unwrap();
    assert_eq!(entry.value_str(), Some("OK"));
    assert_eq!(entry.encoding, ENCODING_US_ASCII);
    assert_eq!(decoded, message);
}

#[test]
fn status_message_vector() {
    let message = Message::new(
        DeviceName::new("Tracker").unwrap(),
        Timestamp(0),
        Body::Status(Status {
            code: StatusCode::BUSY,
            subcode: -2,
            error_name: Name::new("TrackerBusy").unwrap(),
            message: "retry".into(),
        }),
    );
    let body = hex("0006
         FFFFFFFFFFFFFFFE
         547261636B657242757379 000000000000000000
         7265747279 00");
    let expected = [
        hex(
            "0001 535441545553000000000000 547261636B6572 00000000000000000000000000
             0000000000000000 0000000000000024 B65E2512FACC83B8",
        ),
        body,
    ]
    .concat();
    let bytes = message.to_bytes().unwrap();
    assert_eq!(bytes[58..60], [0, 6], "code BUSY");
    assert_eq!(bytes[60..68], (-2i64).to_be_bytes(), "subcode");
    assert_eq!(
        &bytes[68..88],
        b"TrackerBusy\0\0\0\0\0\0\0\0\0",
        "error name"
    );
    assert_eq!(&bytes[88..], b"retry\0", "NUL-terminated message");
    assert_eq!(bytes, expected);
    assert_eq!(Message::from_bytes(&bytes, 100), Ok(message));
}

#[test]
fn image_vector_2x2_gray() {
    let header = ImageHeader::whole_2d(PixelFormat::Gray8, 2, 2);
    let expected_header = hex("0001 01 03 02 01
         0002 0002 0001
         3F800000 00000000 00000000
         00000000 3F800000 00000000
         00000000 00000000 3F800000
         00000000 00000000 00000000
         0000 0000 0000
         0002 0002 0001");
    let encoded = header.encode().unwrap();
    assert_eq!(encoded[0..2], [0, 1], "image header version 1");
    assert_eq!(
        encoded[2..6],
        [1, 3, 2, 1],
        "1 component, u8, little endian, RAS"
    );
    assert_eq!(encoded[6..12], [0, 2, 0, 2, 0, 1], "size 2 x 2 x 1");
    assert_eq!(
        encoded[60..72],
        [0, 0, 0, 0, 0, 0, 0, 2, 0, 2, 0, 1],
        "subvolume"
    );
    assert_eq!(encoded.as_slice(), expected_header);
    assert_eq!(ImageHeader::decode(&encoded), Ok(header));

    let pixels = [1u8, 2, 3, 4];
    let device = DeviceName::new("Image_Reference").unwrap();
    let parts = image_parts(device, Timestamp(0), None, &header, &pixels).unwrap();
    assert!(parts.suffix.is_empty());
    assert_eq!(
        parts.prefix[42..50],
        76u64.to_be_bytes(),
        "body size 72 + 4"
    );
    assert_eq!(parts.prefix[50..58], 0x6BDB_99D6_6508_9777u64.to_be_bytes());
    assert_eq!(parts.prefix[58..], expected_header);
    let owned = Message::new(
        device,
        Timestamp(0),
        Body::Image(Image {
            header,
            pixels: pixels.to_vec(),
        }),
    );
    let whole = [parts.prefix.as_slice(), &pixels, &parts.suffix].concat();
    assert_eq!(owned.to_bytes().unwrap(), whole);
    assert_eq!(Message::from_bytes(&whole, 100), Ok(owned));
}

#[test]
fn image_parts_v3_matches_owned_encoding() {
    let header = ImageHeader::whole_2d(PixelFormat::Rgb8, 3, 2);
    let pixels: Vec<u8> = (0..18).collect();
    let v3 = V3 {
        message_id: 99,
        metadata: vec![MetaEntry::ascii("Modality", "US")],
    };
    let device = DeviceName::new("Image").unwrap();
    let parts = image_parts(device, Timestamp(5), Some(&v3), &header, &pixels).unwrap();
    let mut owned = Message::new(
        device,
        Timestamp(5),
        Body::Image(Image {
            header,
            pixels: pixels.clone(),
        }),
    );
    owned.v3 = Some(v3);
    assert_eq!(
        [parts.prefix.as_slice(), &pixels, &parts.suffix].concat(),
        owned.to_bytes().unwrap()
    );
}

#[test]
fn encode_errors_leave_output_untouched() {
    let mut out = vec![0xAA];
    let bad_status = Message::new(
        DeviceName::default(),
        Timestamp(0),
        Body::Status(Status {
            message: "a\0b".into(),
            ..Status::ok()
        }),
    );
    assert_eq!(
        bad_status.encode_into(&mut out),
        Err(EncodeError::StatusMessageNul)
    );
    let header = ImageHeader::whole_2d(PixelFormat::Rgb8, 2, 2);
    let bad_image = Message::new(
        DeviceName::default(),
        Timestamp(0),
        Body::Image(Image {
            header,
            pixels: vec![0; 4],
        }),
    );
    assert_eq!(
        bad_image.encode_into(&mut out),
        Err(EncodeError::ImagePixels {
            expected: 12,
            actual: 4
        })
    );
    let mut outside = header;
    outside.subvolume_offset = [1, 0, 0];
    assert_eq!(outside.encode(), Err(EncodeError::ImageSubvolume));
    assert_eq!(out, [0xAA]);
}

#[test]
fn transform_isometry_round_trip() {
    let iso = Isometry3::from_parts(
        Translation3::new(10.0, -20.5, 300.25),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.7),
    );
    let back = Transform::from_isometry(&iso).to_isometry();
    assert!((back.translation.vector - iso.translation.vector).norm() < 1e-4);
    assert!(back.rotation.angle_to(&iso.rotation) < 1e-6);
    // Rotation about y by 90 degrees: R13 = 1 sits at wire index 6 (column 3, row 1).
    let quarter = Isometry3::rotation(Vector3::y() * std::f64::consts::FRAC_PI_2);
    let t = Transform::from_isometry(&quarter);
    assert!((t.matrix[6] - 1.0).abs() < 1e-6 && (t.matrix[2] + 1.0).abs() < 1e-6);
}

#[test]
fn position_decodes() {
    let content = hex("3F800000 40000000 40400000
         00000000 00000000 00000000 3F800000");
    let header = Header {
        version: HeaderVersion::V1,
        type_name: TypeName::new("POSITION").unwrap(),
        device_name: DeviceName::new("Stylus").unwrap(),
        timestamp: Timestamp(0),
        body_size: 28,
        crc: crc64(&content),
    };
    let message = Message::decode(&header, &content).unwrap();
    assert_eq!(
        message.body,
        Body::Position(Position {
            pos_mm: [1.0, 2.0, 3.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0]
        })
    );
    assert_eq!(message.to_bytes().unwrap()[58..], content);
}

#[test]
fn client_queries_are_other_bodies() {
    for (name, content) in [
        ("GET_STATUS", vec![]),
        ("STP_TDATA", vec![]),
        ("STT_TDATA", vec![0, 0, 0, 50]),
    ] {
        let message = Message::new(
            DeviceName::default(),
            Timestamp(0),
            Body::Other {
                type_name: TypeName::new(name).unwrap(),
                bytes: content,
            },
        );
        let bytes = message.to_bytes().unwrap();
        assert_eq!(Message::from_bytes(&bytes, 100), Ok(message));
    }
}

#[test]
fn status_codes() {
    assert_eq!(StatusCode::OK.0, 1);
    assert_eq!(StatusCode::SHUTTING_DOWN.0, 19);
    assert_eq!(StatusCode::CHECKSUM_ERROR.name(), Some("checksum error"));
    assert_eq!(StatusCode(20).name(), None);
}

// --- Hostile input -------------------------------------------------------------------------

/// Feeds all of `bytes` (as a server's read loop does) and collects the results.
fn feed(
    decoder: &mut Decoder,
    mut bytes: &[u8],
    chunk: usize,
) -> Vec<Result<Message, DecodeError>> {
    let mut results = Vec::new();
    while !bytes.is_empty() {
        let n = decoder.push(&bytes[..bytes.len().min(chunk)]);
        bytes = &bytes[n..];
        assert!(decoder.buffered() <= decoder.max_message_size());
        while let Some(result) = decoder.next_message() {
            results.push(result);
        }
    }
    results
}

#[test]
fn garbage_is_a_header_error_and_poisons() {
    let mut decoder = Decoder::new(1000);
    let results = feed(
        &mut decoder,
        b"GET / HTTP/1.1\r\nHost: example\r\n\r\n.........................",
        64,
    );
    // 'G' 'E' = version 0x4745.
    assert_eq!(
        results,
        [Err(DecodeError::Header(HeaderDecodeError::Version(0x4745)))]
    );
    assert!(results[0].as_ref().unwrap_err().must_close());
    assert_eq!(
        decoder.push(&probe_transform().to_bytes().unwrap()),
        106,
        "discards"
    );
    assert_eq!(decoder.next_message(), None);
    assert!(decoder.poisoned().is_some());
}

#[test]
fn bad_crc_is_fatal() {
    let mut bytes = probe_transform().to_bytes().unwrap();
    bytes[60] ^= 1;
    let good = probe_transform().to_bytes().unwrap();
    let mut decoder = Decoder::new(1000);
    let results = feed(&mut decoder, &[bytes, good].concat(), 7);
    assert_eq!(results.len(), 1);
    assert!(matches!(
        results[0],
        Err(DecodeError::Crc {
            header: 0xACF6_8624_880F_705E,
            ..
        })
    ));
}

#[test]
fn oversized_body_is_refused_from_the_header_alone() {
    let mut bytes = Message::new(
        DeviceName::default(),
        Timestamp(0),
        Body::Other {
            type_name: TypeName::new("BIG").unwrap(),
            bytes: vec![0; 2000],
        },
    )
    .to_bytes()
    .unwrap();
    bytes.truncate(HEADER_LEN);
    let mut decoder = Decoder::new(1000);
    assert_eq!(decoder.push(&bytes), HEADER_LEN);
    assert_eq!(
        decoder.next_message(),
        Some(Err(DecodeError::Header(HeaderDecodeError::BodyTooLarge {
            body_size: 2000,
            max: 1000
        })))
    );
    // A limit beyond the address space: a huge announced body neither overflows nor allocates.
    bytes[42..50].copy_from_slice(&(u64::MAX - 10).to_be_bytes());
    let mut decoder = Decoder::new(u64::MAX);
    decoder.push(&bytes);
    assert!(matches!(
        decoder.next_message(),
        Some(Err(DecodeError::Header(
            HeaderDecodeError::BodyTooLarge { .. }
        )))
    ));
    // A body of u64::MAX bytes is refused the same way, without allocating.
    bytes[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
    let mut decoder = Decoder::new(u64::MAX - 100);
    decoder.push(&bytes);
    assert!(matches!(
        decoder.next_message(),
        Some(Err(DecodeError::Header(
            HeaderDecodeError::BodyTooLarge { .. }
        )))
    ));
}

#[test]
fn push_never_buffers_more_than_one_message() {
    let message = probe_transform().to_bytes().unwrap();
    let stream = message.repeat(5);
    let mut decoder = Decoder::new(48);
    assert_eq!(decoder.max_message_size(), 106);
    assert_eq!(decoder.push(&stream), 106);
    assert_eq!(decoder.push(&stream[106..]), 0, "full until drained");
    assert_eq!(decoder.next_message(), Some(Ok(probe_transform())));
    let results = feed(&mut decoder, &stream[106..], usize::MAX);
    assert_eq!(results.len(), 4);
    assert!(results.iter().all(|r| r == &Ok(probe_transform())));
    assert_eq!(decoder.consumed(), 530);
    assert_eq!(decoder.finish(), Ok(()));
}

#[test]
fn truncated_stream_and_input() {
    let bytes = probe_transform().to_bytes().unwrap();
    let mut decoder = Decoder::new(1000);
    assert!(feed(&mut decoder, &bytes[..70], 1).is_empty());
    assert_eq!(
        decoder.finish(),
        Err(DecodeError::Truncated {
            needed: 106,
            available: 70
        })
    );
    let mut decoder = Decoder::new(1000);
    feed(&mut decoder, &bytes[..20], 1);
    assert_eq!(
        decoder.finish(),
        Err(DecodeError::Truncated {
            needed: 58,
            available: 20
        })
    );
    assert_eq!(
        Message::from_bytes(&bytes[..100], 1000),
        Err(DecodeError::Truncated {
            needed: 106,
            available: 100
        })
    );
    assert_eq!(
        Message::from_bytes(&bytes[..10], 1000),
        Err(DecodeError::Truncated {
            needed: 58,
            available: 10
        })
    );
    assert_eq!(
        Message::from_bytes(&[bytes.as_slice(), &[0]].concat(), 1000),
        Err(DecodeError::TrailingBytes { extra: 1 })
    );
}

/// `content` under a correct header of `type_name` and `version`.
fn framed(type_name: &str, version: HeaderVersion, content: &[u8]) -> Vec<u8> {
    let header = Header {
        version,
        type_name: TypeName::new(type_name).unwrap(),
        device_name: DeviceName::default(),
        timestamp: Timestamp(0),
        body_size: content.len() as u64,
        crc: crc64(content),
    };
    [header.encode().as_slice(), content].concat()
}

#[test]
fn invalid_content_is_reported_and_skipped() {
    let v1 = HeaderVersion::V1;
    let cases: Vec<(Vec<u8>, BodyDecodeError)> = vec![
        (
            framed("TRANSFORM", v1, &[0; 47]),
            BodyDecodeError::Length {
                expected: 48,
                actual: 47,
            },
        ),
        (
            framed("POSITION", v1, &[0; 29]),
            BodyDecodeError::Length {
                expected: 28,
                actual: 29,
            },
        ),
        (
            framed("STATUS", v1, &[0; 30]),
            BodyDecodeError::StatusMessageTermination,
        ),
        (
            framed("STATUS", v1, &[[0u8; 30].as_slice(), b"a\0b\0"].concat()),
            BodyDecodeError::StatusMessageTermination,
        ),
        (
            framed("STATUS", v1, &[[0u8; 30].as_slice(), b"\xFF\0"].concat()),
            BodyDecodeError::StatusMessageUtf8,
        ),
        (
            framed("IMAGE", v1, &[0; 10]),
            BodyDecodeError::Length {
                expected: 72,
                actual: 10,
            },
        ),
        (
            framed("IMAGE", v1, &{
                let mut h = ImageHeader::whole_2d(PixelFormat::Gray8, 1, 1)
                    .encode()
                    .unwrap();
                h[3] = 5;
                h
            }),
            BodyDecodeError::ImageFormat {
                components: 1,
                scalar_type: 5,
            },
        ),
        (
            framed(
                "IMAGE",
                v1,
                &ImageHeader::whole_2d(PixelFormat::Gray8, 2, 2)
                    .encode()
                    .unwrap(),
            ),
            BodyDecodeError::Length {
                expected: 76,
                actual: 72,
            },
        ),
        (
            framed("GET_STATUS", HeaderVersion::V2, &[0; 5]),
            BodyDecodeError::Length {
                expected: 12,
                actual: 5,
            },
        ),
        (
            framed(
                "GET_STATUS",
                HeaderVersion::V2,
                &hex("000D 0002 00000000 00000000 0000"),
            ),
            BodyDecodeError::ExtendedHeaderSize(13),
        ),
        (
            framed(
                "GET_STATUS",
                HeaderVersion::V2,
                &hex("000C 0002 00000001 00000000 0000"),
            ),
            BodyDecodeError::MetadataSizes,
        ),
        (
            framed(
                "GET_STATUS",
                HeaderVersion::V2,
                &hex("000C 0002 00000000 00000000 0001"),
            ),
            BodyDecodeError::MetadataHeaderSize { size: 2, count: 1 },
        ),
        (
            framed(
                "GET_STATUS",
                HeaderVersion::V2,
                &hex("000C 000A 00000002 00000000 0001 0001 0003 00000000 4142"),
            ),
            BodyDecodeError::MetadataEntrySizes,
        ),
        (
            framed(
                "GET_STATUS",
                HeaderVersion::V2,
                &hex("000C 000A 00000001 00000000 0001 0001 0003 00000000 FF"),
            ),
            BodyDecodeError::MetadataKeyUtf8,
        ),
    ];
    let good = probe_transform().to_bytes().unwrap();
    for (bytes, error) in cases {
        let mut decoder = Decoder::new(1000);
        let results = feed(&mut decoder, &[bytes.as_slice(), &good].concat(), 3);
        let Err(DecodeError::Body { error: got, .. }) = results[0] else {
            panic!("{results:?}");
        };
        assert_eq!(got, error);
        assert!(!results[0].as_ref().unwrap_err().must_close());
        assert_eq!(
            results[1],
            Ok(probe_transform()),
            "decoding carries on after {error:?}"
        );
    }
}

// --- Properties ----------------------------------------------------------------------------

fn finite() -> impl Strategy<Value = f32> {
    -1.0e6f32..1.0e6
}

fn body() -> impl Strategy<Value = Body> {
    let transform =
        prop::array::uniform12(finite()).prop_map(|matrix| Body::Transform(Transform { matrix }));
    let position = (
        prop::array::uniform3(finite()),
        prop::array::uniform4(finite()),
    )
        .prop_map(|(pos_mm, quat_xyzw)| Body::Position(Position { pos_mm, quat_xyzw }));
    let status = (any::<u16>(), any::<i64>(), "[ -~]{0,20}", "[^\0]{0,40}").prop_map(
        |(code, subcode, name, message)| {
            Body::Status(Status {
                code: StatusCode(code),
                subcode,
                error_name: Name::new(&name).unwrap(),
                message,
            })
        },
    );
    let image = (
        prop_oneof![Just(PixelFormat::Gray8), Just(PixelFormat::Rgb8)],
        prop_oneof![Just(Endian::Big), Just(Endian::Little)],
        prop_oneof![Just(Coordinate::Ras), Just(Coordinate::Lps)],
        1u16..6,
        1u16..6,
        prop::array::uniform12(finite()),
        any::<u8>(),
    )
        .prop_map(|(format, endian, coordinate, w, h, matrix, seed)| {
            let mut header = ImageHeader::whole_2d(format, w, h);
            header.endian = endian;
            header.coordinate = coordinate;
            header.matrix = matrix;
            // A subvolume: the lower right part.
            header.subvolume_offset = [w / 2, h / 2, 0];
            header.subvolume_size = [w - w / 2, h - h / 2, 1];
            let pixels = (0..header.pixel_len())
                .map(|i| (i as u8).wrapping_mul(seed))
                .collect();
            Body::Image(Image { header, pixels })
        });
    let other = ("[A-Z_]{1,12}", prop::collection::vec(any::<u8>(), 0..40)).prop_filter_map(
        "not a decoded type",
        |(name, bytes)| {
            let type_name = TypeName::new(&name).unwrap();
            (![body::TRANSFORM, body::POSITION, body::STATUS, body::IMAGE].contains(&type_name))
                .then_some(Body::Other { type_name, bytes })
        },
    );
    prop_oneof![transform, position, status, image, other]
}

fn v3() -> impl Strategy<Value = Option<V3>> {
    let entry = (
        "[ -~]{0,20}",
        any::<u16>(),
        prop::collection::vec(any::<u8>(), 0..20),
    )
        .prop_map(|(key, encoding, value)| MetaEntry {
            key,
            encoding,
            value,
        });
    prop::option::of((any::<u32>(), prop::collection::vec(entry, 0..4)).prop_map(
        |(message_id, metadata)| V3 {
            message_id,
            metadata,
        },
    ))
}

fn message() -> impl Strategy<Value = Message> {
    ("[ -~]{0,20}", any::<u64>(), v3(), body()).prop_map(|(device, timestamp, v3, body)| Message {
        device_name: DeviceName::new(&device).unwrap(),
        timestamp: Timestamp(timestamp),
        v3,
        body,
    })
}

proptest! {
    #[test]
    fn every_message_round_trips(message in message()) {
        let bytes = message.to_bytes().unwrap();
        let decoded = Message::from_bytes(&bytes, u64::MAX).unwrap();
        prop_assert_eq!(decoded.to_bytes().unwrap(), bytes);
        prop_assert_eq!(decoded, message);
    }

    #[test]
    fn stream_in_random_chunks(messages in prop::collection::vec(message(), 1..6),
                               chunks in prop::collection::vec(1usize..200, 1..50)) {
        let stream: Vec<u8> = messages.iter().flat_map(|m| m.to_bytes().unwrap()).collect();
        let mut decoder = Decoder::new(4096);
        let mut rest = stream.as_slice();
        let mut decoded = Vec::new();
        for &chunk in chunks.iter().cycle() {
            if rest.is_empty() {
                break;
            }
            let n = decoder.push(&rest[..rest.len().min(chunk)]);
            rest = &rest[n..];
            while let Some(result) = decoder.next_message() {
                decoded.push(result.unwrap());
            }
        }
        prop_assert_eq!(decoder.finish(), Ok(()));
        prop_assert_eq!(decoded, messages);
    }

    #[test]
    fn stream_byte_by_byte(messages in prop::collection::vec(message(), 1..4)) {
        let stream: Vec<u8> = messages.iter().flat_map(|m| m.to_bytes().unwrap()).collect();
        let mut decoder = Decoder::new(4096);
        let results = feed(&mut decoder, &stream, 1);
        prop_assert_eq!(results, messages.into_iter().map(Ok).collect::<Vec<_>>());
    }

    #[test]
    fn garbage_never_panics_nor_overfills(bytes in prop::collection::vec(any::<u8>(), 0..600),
                                          chunk in 1usize..64, max in 0u64..300) {
        let mut decoder = Decoder::new(max);
        for message in feed(&mut decoder, &bytes, chunk).into_iter().flatten() {
            prop_assert!(message.to_bytes().is_ok());
        }
    }

    #[test]
    fn corrupting_a_byte_is_detected(message in message(), at: prop::sample::Index, flip in 1u8..) {
        let mut bytes = message.to_bytes().unwrap();
        let i = at.index(bytes.len());
        bytes[i] ^= flip;
        // Either an error, or (a corrupted timestamp or name) visibly a different message.
        if let Ok(decoded) = Message::from_bytes(&bytes, u64::MAX) {
            prop_assert!(decoded != message);
        }
    }
}
