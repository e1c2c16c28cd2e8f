//! Strict and lenient parsing of arbitrary bytes: they agree with each other, and whatever
//! they keep writes out and reads back as the very same sequence.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_seqfile::{Compression, Sequence};

fuzz_target!(|data: &[u8]| {
    let strict = Sequence::parse(data);
    let partial = Sequence::parse_partial(data);
    match (&strict, &partial) {
        (Ok(sequence), Ok((kept, problems))) => {
            assert!(problems.is_empty(), "strict accepted what has {problems:?}");
            assert_eq!(kept, sequence);
        }
        (Err(error), Ok((_, problems))) => {
            assert_eq!(
                problems.first(),
                Some(error),
                "strict fails on the first problem"
            );
        }
        (Err(strict), Err(lenient)) => assert_eq!(strict, lenient),
        (Ok(_), Err(error)) => panic!("strict accepted what lenient refused: {error}"),
    }

    if let Ok(sequence) = &strict {
        for compression in [Compression::None, Compression::Zlib] {
            let bytes = sequence
                .to_bytes(compression)
                .expect("a strict read is complete");
            let again = Sequence::parse(&bytes);
            assert_eq!(again.as_ref(), Ok(sequence), "{compression:?}");
        }
    }

    if let Ok((mut kept, _)) = partial {
        // Frames without an image cannot be written: keep those with one.
        if kept.frame_bytes() > 0 {
            kept.truncate(kept.image_count());
        }
        let bytes = kept
            .to_bytes(Compression::Zlib)
            .expect("every frame has its image");
        let (again, problems) = Sequence::parse_partial(&bytes).expect("our own header");
        assert_eq!(
            again, kept,
            "a lenient read writes back as itself ({problems:?})"
        );
    }
});
