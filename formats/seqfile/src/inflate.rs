//! Bounded decompression of zlib and gzip streams: never more output than the header
//! promises plus one byte (to tell "too long" from "exact"), and never an allocation sized
//! from the header rather than from what the stream really yields.

use flate2::{Crc, Decompress, FlushDecompress, Status};

/// How a stream ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Outcome {
    /// The stream ended properly after `consumed` input bytes.
    End { consumed: usize },
    /// The stream yields more than the limit; output holds exactly the limit.
    TooLong,
    /// The input ended inside the stream.
    Truncated,
    /// The stream is corrupt (including a gzip header or checksum that is wrong).
    Corrupt,
}

/// What a stream yielded.
pub(crate) struct Inflated {
    pub output: Vec<u8>,
    pub outcome: Outcome,
}

/// Output is produced in chunks of this size, so memory follows the stream's real output.
const CHUNK: usize = 64 * 1024;

/// Inflates a zlib stream (RFC 1950) into at most `limit` bytes.
pub(crate) fn zlib(input: &[u8], limit: usize) -> Inflated {
    let mut decompress = Decompress::new(true);
    let (output, outcome) = deflate_body(&mut decompress, input, limit);
    Inflated { output, outcome }
}

/// Inflates one gzip member (RFC 1952) into at most `limit` bytes, checking its CRC and size.
pub(crate) fn gzip(input: &[u8], limit: usize) -> Inflated {
    let Some(header_len) = gzip_header_len(input) else {
        let outcome = if input.is_empty() || gzip_header_len(&pad(input)).is_some() {
            Outcome::Truncated
        } else {
            Outcome::Corrupt
        };
        return Inflated {
            output: Vec::new(),
            outcome,
        };
    };
    let mut decompress = Decompress::new(false);
    let (output, outcome) = deflate_body(&mut decompress, &input[header_len..], limit);
    let Outcome::End { consumed } = outcome else {
        return Inflated { output, outcome };
    };
    let trailer_at = header_len + consumed;
    let Some(trailer) = input.get(trailer_at..trailer_at + 8) else {
        return Inflated {
            output,
            outcome: Outcome::Truncated,
        };
    };
    let mut crc = Crc::new();
    crc.update(&output);
    let stored_crc = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
    let stored_len = u32::from_le_bytes([trailer[4], trailer[5], trailer[6], trailer[7]]);
    // The size field is the length modulo 2^32.
    let outcome = if crc.sum() == stored_crc && stored_len == output.len() as u32 {
        Outcome::End {
            consumed: trailer_at + 8,
        }
    } else {
        Outcome::Corrupt
    };
    Inflated { output, outcome }
}

/// A header followed by enough zero bytes to tell a cut header from a wrong one.
fn pad(input: &[u8]) -> Vec<u8> {
    let mut padded = input.to_vec();
    padded.resize(input.len() + 10, 0);
    padded
}

/// The length of a gzip member header, if `input` starts with a complete, valid one.
fn gzip_header_len(input: &[u8]) -> Option<usize> {
    const FHCRC: u8 = 0x02;
    const FEXTRA: u8 = 0x04;
    const FNAME: u8 = 0x08;
    const FCOMMENT: u8 = 0x10;
    let fixed = input.get(..10)?;
    if fixed[0] != 0x1f || fixed[1] != 0x8b || fixed[2] != 8 || fixed[3] & 0xe0 != 0 {
        return None;
    }
    let flags = fixed[3];
    let mut at = 10;
    if flags & FEXTRA != 0 {
        let len = input.get(at..at + 2)?;
        at += 2 + usize::from(u16::from_le_bytes([len[0], len[1]]));
    }
    for flag in [FNAME, FCOMMENT] {
        if flags & flag != 0 {
            at += input.get(at..)?.iter().position(|&b| b == 0)? + 1;
        }
    }
    if flags & FHCRC != 0 {
        at += 2;
    }
    (at <= input.len()).then_some(at)
}

/// Runs `decompress` over `input` until the stream ends, fails, runs out of input, or
/// yields more than `limit` bytes.
fn deflate_body(decompress: &mut Decompress, input: &[u8], limit: usize) -> (Vec<u8>, Outcome) {
    let mut output = Vec::new();
    let mut chunk = vec![0u8; CHUNK.min(limit.saturating_add(1))];
    loop {
        let consumed = usize::try_from(decompress.total_in()).unwrap_or(usize::MAX);
        let rest = input.get(consumed..).unwrap_or(&[]);
        // One byte beyond the limit is room enough to see that the stream is too long.
        let room = (limit - output.len()).saturating_add(1).min(chunk.len());
        let before_out = decompress.total_out();
        let status = decompress.decompress(rest, &mut chunk[..room], FlushDecompress::None);
        let produced = usize::try_from(decompress.total_out() - before_out).unwrap_or(0);
        output.extend_from_slice(&chunk[..produced]);
        if output.len() > limit {
            output.truncate(limit);
            return (output, Outcome::TooLong);
        }
        let progressed =
            produced > 0 || usize::try_from(decompress.total_in()).unwrap_or(usize::MAX) > consumed;
        match status {
            Ok(Status::StreamEnd) => {
                let consumed = usize::try_from(decompress.total_in()).unwrap_or(usize::MAX);
                return (output, Outcome::End { consumed });
            }
            Ok(Status::Ok | Status::BufError) if progressed => {}
            Ok(Status::Ok | Status::BufError) => return (output, Outcome::Truncated),
            Err(_) => return (output, Outcome::Corrupt),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn zlib_of(data: &[u8]) -> Vec<u8> {
        let mut encoder =
            flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        encoder.write_all(data).expect("in memory");
        encoder.finish().expect("in memory")
    }

    fn gzip_of(data: &[u8]) -> Vec<u8> {
        let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        encoder.write_all(data).expect("in memory");
        encoder.finish().expect("in memory")
    }

    fn data() -> Vec<u8> {
        (0..300_000u32).map(|i| (i * 7 % 251) as u8).collect()
    }

    #[test]
    fn a_whole_stream_inflates_exactly() {
        let data = data();
        let packed = zlib_of(&data);
        let inflated = zlib(&packed, data.len());
        assert_eq!(
            inflated.outcome,
            Outcome::End {
                consumed: packed.len()
            }
        );
        assert_eq!(inflated.output, data);
        let mut trailing = packed.clone();
        trailing.extend_from_slice(b"tail");
        assert_eq!(
            zlib(&trailing, data.len()).outcome,
            Outcome::End {
                consumed: packed.len()
            }
        );
    }

    #[test]
    fn a_stream_longer_than_the_limit_stops_at_it() {
        let data = data();
        let inflated = zlib(&zlib_of(&data), 1000);
        assert_eq!(inflated.outcome, Outcome::TooLong);
        assert_eq!(inflated.output, &data[..1000]);
        assert_eq!(zlib(&zlib_of(&data), 0).outcome, Outcome::TooLong);
    }

    #[test]
    fn a_cut_stream_keeps_what_it_yielded() {
        let data = data();
        let packed = zlib_of(&data);
        for cut in [0, 1, 2, 10, packed.len() / 2, packed.len() - 1] {
            let inflated = zlib(&packed[..cut], data.len());
            assert_eq!(inflated.outcome, Outcome::Truncated, "cut at {cut}");
            assert!(data.starts_with(&inflated.output));
        }
    }

    #[test]
    fn a_corrupt_stream_is_reported() {
        let mut packed = zlib_of(&data());
        packed[0] = 0x79;
        assert_eq!(zlib(&packed, 1 << 20).outcome, Outcome::Corrupt);
        let mut packed = zlib_of(&data());
        let last = packed.len() - 1;
        packed[last] ^= 0xff; // the Adler-32 checksum
        assert_eq!(zlib(&packed, 1 << 20).outcome, Outcome::Corrupt);
    }

    #[test]
    fn gzip_members_are_checked_and_bounded() {
        let data = data();
        let packed = gzip_of(&data);
        let inflated = gzip(&packed, data.len());
        assert_eq!(
            inflated.outcome,
            Outcome::End {
                consumed: packed.len()
            }
        );
        assert_eq!(inflated.output, data);
        assert_eq!(gzip(&packed, 10).outcome, Outcome::TooLong);
        for cut in [0, 5, 12, packed.len() / 2, packed.len() - 3] {
            assert_eq!(
                gzip(&packed[..cut], data.len()).outcome,
                Outcome::Truncated,
                "{cut}"
            );
        }
        let mut bad_crc = packed.clone();
        let at = packed.len() - 8;
        bad_crc[at] ^= 1;
        assert_eq!(gzip(&bad_crc, data.len()).outcome, Outcome::Corrupt);
        assert_eq!(gzip(b"not gzip at all", 100).outcome, Outcome::Corrupt);
    }
}
