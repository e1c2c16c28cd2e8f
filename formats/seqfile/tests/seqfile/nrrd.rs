//! NRRD sequence files (.igs.nrrd) read into the same sequences as their MetaIO twins.

use std::io::Write;

use posebus_seqfile::{Compression, Sequence, SequenceParseError as E};

use crate::support::{small_image_sequence, small_tracker_sequence, split};

/// The NRRD form of a sequence written by this crate as MetaIO: the same frames and custom
/// fields, NRRD fields for the geometry.
fn as_nrrd(sequence: &Sequence, gzip: bool) -> Vec<u8> {
    let mha = sequence.to_bytes(Compression::None).expect("complete");
    let (lines, data) = split(&mha);
    let mut text = String::from(
        "NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\ntype: unsigned char\ndimension: 3\nspace: left-posterior-superior\n",
    );
    text.push_str(&format!(
        "sizes: {} {} {}\nspace directions: (1,0,0) (0,1,0) none\nkinds: domain domain list\nendian: little\nencoding: {}\nspace origin: (0,0,0)\n",
        sequence.width(),
        sequence.height(),
        sequence.frame_count(),
        if gzip { "gzip" } else { "raw" }
    ));
    for line in &lines {
        let (key, value) = line.split_once(" = ").expect("key = value");
        let derived = [
            "ObjectType",
            "NDims",
            "CompressedData",
            "CompressedDataSize",
            "DimSize",
            "ElementType",
            "ElementDataFile",
        ];
        if !derived.contains(&key) {
            text.push_str(&format!("{key}:={value}\n"));
        }
    }
    text.push('\n');
    let mut bytes = text.into_bytes();
    if gzip {
        let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        encoder.write_all(data).expect("in memory");
        bytes.extend_from_slice(&encoder.finish().expect("in memory"));
    } else {
        bytes.extend_from_slice(data);
    }
    bytes
}

#[test]
fn nrrd_files_read_as_their_metaio_twins() {
    for sequence in [small_image_sequence(20, 10, 7), small_tracker_sequence(9)] {
        for gzip in [false, true] {
            let bytes = as_nrrd(&sequence, gzip);
            let read = Sequence::parse(&bytes).unwrap_or_else(|e| panic!("gzip {gzip}: {e}"));
            assert_eq!(read, sequence, "gzip {gzip}");
        }
    }
}

#[test]
fn damaged_nrrd_files_keep_what_is_valid() {
    let sequence = small_image_sequence(20, 10, 7);
    for gzip in [false, true] {
        let bytes = as_nrrd(&sequence, gzip);
        let header_end = bytes
            .windows(2)
            .position(|w| w == b"\n\n")
            .expect("a blank line")
            + 2;
        let cut = header_end + (bytes.len() - header_end) / 2;
        let strict = Sequence::parse(&bytes[..cut]).expect_err("truncated");
        let (kept, problems) = Sequence::parse_partial(&bytes[..cut]).expect("a header");
        assert_eq!(problems.first(), Some(&strict));
        assert_eq!(kept.frames(), sequence.frames());
        assert!(kept.image_count() < 7);
        for i in 0..kept.image_count() {
            assert_eq!(kept.image(i), sequence.image(i));
        }

        let (kept, problems) =
            Sequence::parse_partial(&bytes[..header_end - 200]).expect("a header");
        assert!(
            problems
                .iter()
                .any(|p| matches!(p, E::HeaderTruncated { .. })),
            "{problems:?}"
        );
        assert_eq!(kept.image_count(), 0);
    }
    let text = "NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 1\nencoding: raw\nSeq_Frame0000_Timestamp:=1\n\n12345678";
    assert!(matches!(
        Sequence::parse(text.as_bytes()),
        Err(E::Unsupported { line: 2, .. })
    ));
    let text = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 1\nencoding: bzip2\nSeq_Frame0000_Timestamp:=1\n\n1234";
    assert!(matches!(
        Sequence::parse(text.as_bytes()),
        Err(E::Unsupported { line: 5, .. })
    ));
}
