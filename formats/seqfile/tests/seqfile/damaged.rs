//! Damaged and lying files: the strict reader names the problem, the lenient one keeps
//! what is valid.

use posebus_seqfile::{Compression, Sequence, SequenceParseError as E};

use crate::alloc::largest_allocation;
use crate::support::{
    data_start, join, line_of, real_file, small_image_sequence, small_tracker_sequence, split,
    with_value,
};

/// The lenient reader's result, which must have problems and match the strict error.
fn partial(bytes: &[u8]) -> (Sequence, Vec<E>) {
    let strict = Sequence::parse(bytes).expect_err("a damaged file");
    let (sequence, problems) = Sequence::parse_partial(bytes).expect("something to keep");
    assert_eq!(
        problems.first(),
        Some(&strict),
        "strict fails on the first problem"
    );
    (sequence, problems)
}

/// Checks that the lenient reading of a damaged `original` kept a prefix of it: every
/// frame before `whole_frames` unchanged, and images that are those of the original.
fn assert_prefix_kept(kept: &Sequence, original: &Sequence, whole_frames: usize) {
    assert!(kept.frame_count() <= original.frame_count());
    assert!(kept.frame_count() >= whole_frames);
    assert_eq!(
        &kept.frames()[..whole_frames],
        &original.frames()[..whole_frames]
    );
    if kept.frame_bytes() > 0 {
        assert_eq!(
            (kept.width(), kept.height()),
            (original.width(), original.height())
        );
    }
    assert!(kept.image_count() <= kept.frame_count());
    for i in 0..kept.image_count() {
        assert_eq!(kept.image(i), original.image(i), "image {i}");
    }
    assert_eq!(kept.image(kept.image_count()), None);
}

/// The number of frames whose every field line ends before `cut`.
fn frames_before(bytes: &[u8], cut: usize) -> usize {
    let text = String::from_utf8_lossy(&bytes[..cut.min(data_start(bytes))]);
    // The last line may be cut: only lines with their line break are whole.
    let whole_lines = text.rsplit_once('\n').map_or("", |(whole, _)| whole);
    let last_frame = whole_lines
        .lines()
        .filter_map(|l| {
            l.strip_prefix("Seq_Frame")?
                .split('_')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .next_back();
    // The last frame seen may still miss fields after the cut.
    last_frame.unwrap_or(0)
}

fn cut_points(len: usize, header_end: usize) -> Vec<usize> {
    let mut cuts: Vec<usize> = (0..64).map(|k| k * len / 64).collect();
    cuts.extend([
        1,
        header_end.saturating_sub(1),
        header_end,
        header_end + 1,
        len - 1,
    ]);
    cuts.extend((1..8).map(|k| header_end + k * (len - header_end) / 8));
    cuts.sort_unstable();
    cuts.dedup();
    cuts.retain(|&c| c < len);
    cuts
}

#[test]
fn truncated_files_fail_strictly_and_keep_their_whole_frames() {
    let image = small_image_sequence(40, 30, 12);
    let files = [
        (
            "tracker",
            small_tracker_sequence(30)
                .to_bytes(Compression::None)
                .expect("complete"),
        ),
        (
            "image raw",
            image.to_bytes(Compression::None).expect("complete"),
        ),
        (
            "image zlib",
            image.to_bytes(Compression::Zlib).expect("complete"),
        ),
        (
            "SlidingProbe",
            real_file("SlidingProbeTrackingData.igs.mha"),
        ),
        (
            "TransformInterpolation",
            real_file("TransformInterpolationTest.igs.mha"),
        ),
        (
            "TimestampFiltering",
            real_file("TimestampFilteringTest.igs.mha"),
        ),
    ];
    for (name, bytes) in &files {
        let original = Sequence::parse(bytes).expect("valid");
        let header_end = data_start(bytes);
        for cut in cut_points(bytes.len(), header_end) {
            let truncated = &bytes[..cut];
            if cut == 0 {
                assert_eq!(Sequence::parse_partial(truncated), Err(E::NotASequenceFile));
                continue;
            }
            if cut == header_end - 1 && header_end == bytes.len() {
                // Only the last line break is gone: still a whole file.
                assert_eq!(Sequence::parse(truncated).as_ref(), Ok(&original));
                continue;
            }
            let first_line_end = bytes.iter().position(|&b| b == b'\n').expect("lines");
            if cut < "ObjectType =".len().min(first_line_end) {
                // Not even one header line: nothing to keep.
                assert_eq!(Sequence::parse_partial(truncated), Err(E::NotASequenceFile));
                continue;
            }
            let (kept, problems) = partial(truncated);
            let context = format!("{name} cut at {cut} of {}: {problems:?}", bytes.len());
            assert_prefix_kept(&kept, &original, frames_before(bytes, cut));
            // Once `ElementDataFile = LOCAL` is there, the header is whole.
            if cut >= header_end - 1 {
                assert_eq!(kept.frames(), original.frames(), "{context}");
                if original.frame_bytes() > 0
                    && !name.contains("zlib")
                    && !name.contains("Interpolation")
                {
                    let whole = cut.saturating_sub(header_end) / original.frame_bytes();
                    assert_eq!(kept.image_count(), whole, "{context}");
                }
            } else {
                assert!(
                    problems
                        .iter()
                        .any(|p| matches!(p, E::HeaderTruncated { .. })),
                    "{context}"
                );
                assert_eq!(kept.image_count(), 0, "{context}");
            }
        }
    }
}

#[test]
fn a_cut_zlib_stream_keeps_the_images_it_yielded() {
    let image = small_image_sequence(64, 48, 20);
    let bytes = image.to_bytes(Compression::Zlib).expect("complete");
    let start = data_start(&bytes);
    let cut = start + (bytes.len() - start) * 3 / 4;
    let (kept, problems) = partial(&bytes[..cut]);
    assert!(
        matches!(problems[0], E::CompressedDataTruncated { expected, .. } if expected == 64 * 48 * 20)
    );
    assert!(
        kept.image_count() > 0 && kept.image_count() < 20,
        "{}",
        kept.image_count()
    );
    assert_eq!(
        kept.frames(),
        image.frames(),
        "every frame keeps its tracker fields"
    );
    assert_prefix_kept(&kept, &image, 20);
    // What was kept can be written once the frames without image are dropped.
    let mut kept = kept;
    assert!(kept.to_bytes(Compression::None).is_err());
    kept.truncate(kept.image_count());
    let again =
        Sequence::parse(&kept.to_bytes(Compression::Zlib).expect("complete")).expect("valid");
    assert_eq!(again, kept);
}

#[test]
fn corrupt_zlib_data_is_reported() {
    let image = small_image_sequence(64, 48, 20);
    let bytes = image.to_bytes(Compression::Zlib).expect("complete");
    let start = data_start(&bytes);

    let mut bad_header = bytes.clone();
    bad_header[start] = 0x00;
    let (kept, problems) = partial(&bad_header);
    assert_eq!(
        problems,
        [E::CorruptCompressedData {
            produced: 0,
            expected: 64 * 48 * 20
        }]
    );
    assert_eq!(kept.image_count(), 0);
    assert_eq!(kept.frames(), image.frames());

    let mut bad_middle = bytes.clone();
    let middle = start + (bytes.len() - start) * 3 / 4;
    for b in &mut bad_middle[middle..middle + 16] {
        *b ^= 0x5a;
    }
    let (kept, problems) = partial(&bad_middle);
    assert!(
        matches!(
            problems[0],
            E::CorruptCompressedData { .. }
                | E::CompressedDataTruncated { .. }
                | E::PixelDataTooShort { .. }
                | E::DecompressedTooLong { .. }
                | E::CompressedSizeMismatch { .. }
        ),
        "{problems:?}"
    );
    assert_eq!(
        kept.image(0),
        image.image(0),
        "images before the damage are intact"
    );

    let mut bad_checksum = bytes.clone();
    let last = bytes.len() - 1;
    bad_checksum[last] ^= 1;
    let (kept, problems) = partial(&bad_checksum);
    assert_eq!(
        problems,
        [E::CorruptCompressedData {
            produced: 64 * 48 * 20,
            expected: 64 * 48 * 20
        }]
    );
    assert_eq!(kept.pixels(), image.pixels());
}

#[test]
fn a_lying_dim_size_is_reported_against_the_data() {
    let image = small_image_sequence(32, 24, 20);
    for compression in [Compression::None, Compression::Zlib] {
        let bytes = image.to_bytes(compression).expect("complete");
        let line = line_of(&bytes, "DimSize");

        // Taller than the data: the frames whose pixels are all there keep their image.
        let taller = with_value(&bytes, "DimSize", "32 25 20");
        let (kept, problems) = partial(&taller);
        assert_eq!(
            problems[0],
            E::PixelDataTooShort {
                expected: 32 * 25 * 20,
                available: 32 * 24 * 20
            },
            "{compression:?}"
        );
        assert_eq!(kept.image_count(), 32 * 24 * 20 / (32 * 25));
        assert_eq!(kept.frames(), image.frames());

        // Smaller than the data.
        let shorter = with_value(&bytes, "DimSize", "32 23 20");
        let (kept, problems) = partial(&shorter);
        let expected = if compression == Compression::None {
            E::TrailingData {
                end: 32 * 23 * 20,
                extra: 32 * 20,
            }
        } else {
            E::DecompressedTooLong {
                expected: 32 * 23 * 20,
            }
        };
        assert_eq!(problems, [expected], "{compression:?}");
        assert_eq!(kept.image_count(), 20);

        // More frames than the header has fields for.
        let more = with_value(&bytes, "DimSize", "32 24 25");
        let (kept, problems) = partial(&more);
        assert_eq!(
            problems[0],
            E::MissingFrames {
                first: 20,
                last: 24
            }
        );
        assert_eq!(
            kept, image,
            "the frames after the last one with fields are dropped"
        );

        // Fewer frames than the header has fields for.
        let fewer = with_value(&bytes, "DimSize", "32 24 18");
        let (kept, problems) = partial(&fewer);
        assert!(
            matches!(problems[0], E::FrameIndexOutOfRange { frame: 18, frame_count: 18, line: l } if l > line)
        );
        assert_eq!(kept.frame_count(), 18);
        assert_eq!(kept.frames(), &image.frames()[..18]);

        let garbage = with_value(&bytes, "DimSize", "32 24");
        let (kept, problems) = partial(&garbage);
        assert!(
            matches!(&problems[0], E::InvalidValue { line: l, key, .. } if *l == line && key == "DimSize")
        );
        assert_eq!(kept.frames(), image.frames(), "the tracker fields are kept");
        assert_eq!(kept.image_count(), 0);
    }
}

#[test]
fn a_lying_compressed_data_size_is_reported_against_the_stream() {
    let image = small_image_sequence(32, 24, 20);
    let bytes = image.to_bytes(Compression::Zlib).expect("complete");
    let actual = (bytes.len() - data_start(&bytes)) as u64;
    for declared in [actual - 100, actual + 100, 0, u64::MAX] {
        let lying = with_value(&bytes, "CompressedDataSize", &declared.to_string());
        let (kept, problems) = partial(&lying);
        assert_eq!(problems, [E::CompressedSizeMismatch { declared, actual }]);
        assert_eq!(kept, image, "the whole stream is still read");
    }
    let mut trailing = bytes.clone();
    trailing.extend_from_slice(b"junk");
    let (kept, problems) = partial(&trailing);
    assert_eq!(
        problems,
        [E::TrailingData {
            end: actual,
            extra: 4
        }]
    );
    assert_eq!(kept, image);

    let not_a_number = with_value(&bytes, "CompressedDataSize", "lots");
    let (kept, problems) = partial(&not_a_number);
    assert!(matches!(&problems[0], E::InvalidValue { key, .. } if key == "CompressedDataSize"));
    assert_eq!(kept, image);

    let uncompressed = image.to_bytes(Compression::None).expect("complete");
    let (mut lines, data) = split(&uncompressed);
    lines.insert(3, "CompressedDataSize = 12".to_owned());
    let (kept, problems) = partial(&join(&lines, data));
    assert_eq!(problems, [E::CompressedSizeWithoutCompression { line: 4 }]);
    assert_eq!(kept, image);
}

#[test]
fn huge_sizes_in_the_header_allocate_nothing() {
    let header = |dims: &str, compressed: bool| {
        let mut text = format!(
            "ObjectType = Image\nNDims = 3\nCompressedData = {}\nDimSize = {dims}\nElementType = MET_UCHAR\n",
            if compressed { "True" } else { "False" }
        );
        for i in 0..3 {
            text.push_str(&format!("Seq_Frame{i:04}_Timestamp = {i}\n"));
        }
        text.push_str("ElementDataFile = LOCAL\n");
        let mut bytes = text.into_bytes();
        if compressed {
            let small = small_image_sequence(8, 8, 1)
                .to_bytes(Compression::Zlib)
                .expect("complete");
            bytes.extend_from_slice(&small[data_start(&small)..]);
        } else {
            bytes.extend_from_slice(&[7; 1000]);
        }
        bytes
    };
    for compressed in [false, true] {
        let bytes = header("100000 100000 3", compressed);
        let ((kept, problems), largest) =
            largest_allocation(|| Sequence::parse_partial(&bytes).expect("a header"));
        assert!(largest < 1 << 20, "largest allocation {largest} bytes");
        assert!(
            matches!(
                problems[0],
                E::PixelDataTooShort {
                    expected: 30_000_000_000,
                    ..
                } | E::CompressedDataTruncated {
                    expected: 30_000_000_000,
                    ..
                }
            ),
            "{problems:?}"
        );
        assert_eq!(kept.frame_count(), 3);
        assert_eq!(kept.image_count(), 0);

        let bytes = header("4294967295 4294967295 3", compressed);
        let ((_, problems), largest) =
            largest_allocation(|| Sequence::parse_partial(&bytes).expect("a header"));
        assert!(largest < 1 << 20, "largest allocation {largest} bytes");
        assert!(
            matches!(problems[0], E::SizeOverflow { .. }),
            "{problems:?}"
        );

        // A frame count no header could list.
        let bytes = header("100000 100000 100000", compressed);
        let ((kept, problems), largest) =
            largest_allocation(|| Sequence::parse_partial(&bytes).expect("a header"));
        assert!(largest < 1 << 20, "largest allocation {largest} bytes");
        assert_eq!(
            problems[0],
            E::MissingFrames {
                first: 3,
                last: 99_999
            }
        );
        assert_eq!(kept.frame_count(), 3);
        assert!(Sequence::parse(&bytes).is_err());
    }
    // A frame index far beyond anything the input could hold.
    let text = "DimSize = 0 0 4294967295\nElementType = MET_UCHAR\nSeq_Frame4294967294_Timestamp = 1\nElementDataFile = LOCAL\n";
    let ((kept, problems), largest) =
        largest_allocation(|| Sequence::parse_partial(text.as_bytes()).expect("a header"));
    assert!(largest < 1 << 20, "largest allocation {largest} bytes");
    assert_eq!(
        problems,
        [E::MissingFrames {
            first: 0,
            last: 4_294_967_293
        }]
    );
    assert_eq!(kept.frame_count(), 1);
    let text = text.replace("4294967294", "99999999999999999999999");
    let (kept, problems) = Sequence::parse_partial(text.as_bytes()).expect("a header");
    assert!(
        matches!(&problems[0], E::MalformedFrameKey { line: 3, .. }),
        "{problems:?}"
    );
    assert_eq!(kept.frame_count(), 0);
}

#[test]
fn garbage_header_lines_are_named_by_line_and_dropped() {
    let bytes = real_file("SlidingProbeTrackingData.igs.mha");
    let original = Sequence::parse(&bytes).expect("valid");
    let (lines, data) = split(&bytes);
    // Duplicates go after the first one, so that the first is still the original.
    type ProblemAt = fn(usize) -> E;
    let cases: [(&str, bool, ProblemAt); 5] = [
        ("this is not a header line", false, |line| {
            E::MalformedLine { line }
        }),
        ("Bad Key = 3", false, |line| E::MalformedLine { line }),
        ("Seq_FrameX_Timestamp = 1", false, |line| {
            E::MalformedFrameKey {
                line,
                key: "Seq_FrameX_Timestamp".to_owned(),
            }
        }),
        ("Offset = 1 2 3", true, |line| E::DuplicateKey {
            line,
            key: "Offset".to_owned(),
            first_line: 13,
        }),
        ("Seq_Frame0003_Timestamp = 2", true, |line| {
            E::DuplicateFrameField {
                line,
                frame: 3,
                field: "Timestamp".to_owned(),
            }
        }),
    ];
    for (garbage, duplicate, problem) in cases {
        let early = if duplicate { 60 } else { 5 };
        for at in [early, 60, lines.len() - 1] {
            let mut damaged = lines.clone();
            damaged.insert(at, garbage.to_owned());
            let (kept, problems) = partial(&join(&damaged, data));
            assert_eq!(
                problems,
                [problem(at + 1)],
                "{garbage:?} at line {}",
                at + 1
            );
            assert_eq!(kept, original, "{garbage:?}");
        }
    }
    // Invalid UTF-8 and control characters.
    let mut damaged = join(&lines, data);
    let at = line_of(&damaged, "Offset");
    let offset = damaged
        .windows(6)
        .position(|w| w == b"Offset")
        .expect("Offset");
    damaged[offset + 1] = 0xff;
    let (kept, problems) = partial(&damaged);
    assert_eq!(problems, [E::InvalidUtf8 { line: at }]);
    assert_eq!(kept.header_value("Offset"), None);
    let mut with_control = lines.clone();
    with_control[20] = format!("{}\u{7}", with_control[20].trim_end());
    let (_, problems) = partial(&join(&with_control, data));
    assert_eq!(problems, [E::MalformedLine { line: 21 }]);

    // A first line that is no header line: nothing to keep.
    assert_eq!(Sequence::parse_partial(b""), Err(E::NotASequenceFile));
    for start in [&b"\x89PNG\r\n\x1a\n"[..], b"garbage\n", b"\n\n\n"] {
        let mut bytes = start.to_vec();
        bytes.extend_from_slice(&join(&lines, data));
        if start.iter().all(|&b| b == b'\n') {
            assert_eq!(
                Sequence::parse(&bytes).as_ref(),
                Ok(&original),
                "blank lines are skipped"
            );
        } else {
            assert_eq!(Sequence::parse_partial(&bytes), Err(E::NotASequenceFile));
        }
    }
}

#[test]
fn bad_frame_values_are_named_and_only_they_dropped() {
    let bytes = real_file("SlidingProbeTrackingData.igs.mha");
    let original = Sequence::parse(&bytes).expect("valid");
    let (mut lines, data) = split(&bytes);
    let at = lines
        .iter()
        .position(|l| l.starts_with("Seq_Frame0010_ProbeToTrackerTransform ="))
        .expect("a transform line");
    lines[at] = "Seq_Frame0010_ProbeToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0".to_owned();
    let timestamp = lines
        .iter()
        .position(|l| l.starts_with("Seq_Frame0011_Timestamp"))
        .expect("a timestamp line");
    lines[timestamp] = "Seq_Frame0011_Timestamp = 1.#QNAN".to_owned();
    let (kept, problems) = partial(&join(&lines, data));
    assert_eq!(problems.len(), 2);
    assert!(
        matches!(&problems[0], E::InvalidFrameField { line, frame: 10, field, .. } if *line == at + 1 && field == "ProbeToTrackerTransform")
    );
    assert!(
        matches!(&problems[1], E::InvalidFrameField { frame: 11, field, .. } if field == "Timestamp")
    );
    assert_eq!(kept.frames()[10].transform("ProbeToTrackerTransform"), None);
    assert!(
        kept.frames()[10]
            .field("ProbeToTrackerTransformStatus")
            .is_some()
    );
    assert_eq!(kept.frames()[11].timestamp_s(), None);
    assert_eq!(kept.frames()[12], original.frames()[12]);
}

#[test]
fn missing_frames_are_reported_and_dropped() {
    let bytes = real_file("SlidingProbeTrackingData.igs.mha");
    let original = Sequence::parse(&bytes).expect("valid");
    let (lines, data) = split(&bytes);
    let without: Vec<String> = lines
        .iter()
        .filter(|l| !l.starts_with("Seq_Frame0003_") && !l.starts_with("Seq_Frame0004_"))
        .cloned()
        .collect();
    let (kept, problems) = partial(&join(&without, data));
    assert_eq!(problems, [E::MissingFrames { first: 3, last: 4 }]);
    assert_eq!(kept.frame_count(), 83);
    assert_eq!(kept.frames()[..3], original.frames()[..3]);
    assert_eq!(kept.frames()[3..], original.frames()[5..]);
    let written = kept.to_bytes(Compression::None).expect("no images to miss");
    assert_eq!(Sequence::parse(&written).as_ref(), Ok(&kept));

    // In an image sequence the frames after the gap keep their own images.
    let image = small_image_sequence(6, 4, 9);
    for compression in [Compression::None, Compression::Zlib] {
        let bytes = image.to_bytes(compression).expect("complete");
        let (lines, data) = split(&bytes);
        let without: Vec<String> = lines
            .iter()
            .filter(|l| !l.starts_with("Seq_Frame0002_"))
            .cloned()
            .collect();
        let (kept, problems) = partial(&join(&without, data));
        assert_eq!(problems, [E::MissingFrames { first: 2, last: 2 }]);
        assert_eq!(kept.frame_count(), 8);
        assert_eq!(kept.image_count(), 8);
        assert_eq!(kept.image(1), image.image(1));
        assert_eq!(kept.image(2), image.image(3));
        assert_eq!(kept.frames()[2], image.frames()[3]);
    }

    let mut beyond = lines.clone();
    let at = beyond.len() - 1;
    beyond.insert(at, "Seq_Frame0085_Timestamp = 200".to_owned());
    let (kept, problems) = partial(&join(&beyond, data));
    assert_eq!(
        problems,
        [E::FrameIndexOutOfRange {
            line: at + 1,
            frame: 85,
            frame_count: 85
        }]
    );
    assert_eq!(kept, original);
}

#[test]
fn crlf_line_endings_trailing_spaces_and_padding_read_the_same() {
    let bytes = real_file("WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha");
    let original = Sequence::parse(&bytes).expect("valid");
    let (lines, data) = split(&bytes);
    let mut crlf = Vec::new();
    for line in &lines {
        let (key, value) = line.split_once('=').expect("key = value");
        crlf.extend_from_slice(format!("{key}  =   {value}   \r\n").as_bytes());
    }
    crlf.extend_from_slice(data);
    assert_eq!(Sequence::parse(&crlf).as_ref(), Ok(&original));
}

#[test]
fn other_element_types_channels_and_data_files_are_refused_for_images() {
    let image = small_image_sequence(4, 3, 2);
    let bytes = image.to_bytes(Compression::None).expect("complete");
    let line = line_of(&bytes, "ElementType");
    let short = with_value(&bytes, "ElementType", "MET_SHORT");
    let (kept, problems) = partial(&short);
    assert_eq!(
        problems,
        [E::Unsupported {
            line,
            key: "ElementType".to_owned(),
            value: "MET_SHORT".to_owned(),
            reason: "images must be MET_UCHAR (8-bit)"
        }]
    );
    assert_eq!(kept.image_count(), 0);
    assert_eq!(kept.frames(), image.frames());

    let (mut lines, data) = split(&bytes);
    lines.insert(3, "ElementNumberOfChannels = 3".to_owned());
    let (_, problems) = partial(&join(&lines, data));
    assert!(
        matches!(&problems[0], E::Unsupported { line: 4, key, .. } if key == "ElementNumberOfChannels")
    );

    let external = with_value(&bytes, "ElementDataFile", "frames.raw");
    let (kept, problems) = partial(&external);
    assert!(matches!(&problems[0], E::Unsupported { key, .. } if key == "ElementDataFile"));
    assert_eq!(kept.frames(), image.frames());

    let ndims = with_value(&bytes, "NDims", "2");
    assert!(matches!(
        Sequence::parse(&ndims),
        Err(E::Unsupported { line: 2, .. })
    ));
}
