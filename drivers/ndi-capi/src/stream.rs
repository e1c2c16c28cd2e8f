//! The wrapper of a streamed reply (`STREAM`, API revision G.003 and later): the device sends
//! the streamed command's reply, unasked, after a header that names the stream.
//!
//! ```text
//! u16 0xB5D4 (bytes D4 B5), u16 id length K, K bytes id (ASCII),
//! u16 CRC16 of the 4 + K bytes before it, then the reply exactly as if the command had been
//! sent alone (a BX or BX2 binary reply, or a text reply up to its `\r`)
//! ```

use crate::command::MAX_STREAM_ID;
use crate::crc::crc16;
use crate::reply::ReplyError;

/// The first two bytes of a streamed reply (0xB5D4 little-endian).
pub const MAGIC: [u8; 2] = [0xD4, 0xB5];

/// Bytes of the wrapper before the id.
pub const PREFIX_LEN: usize = 4;

/// The wrapper's length once its first [`PREFIX_LEN`] bytes are there (`6 + K`).
///
/// # Errors
/// [`ReplyError::BadMagic`]; [`ReplyError::TooMany`] for an id longer than
/// [`MAX_STREAM_ID`].
pub fn header_len(prefix: &[u8; PREFIX_LEN]) -> Result<usize, ReplyError> {
    if prefix[..2] != MAGIC {
        return Err(ReplyError::BadMagic);
    }
    let id_len = usize::from(u16::from_le_bytes([prefix[2], prefix[3]]));
    if id_len > MAX_STREAM_ID {
        return Err(ReplyError::TooMany("stream id bytes"));
    }
    Ok(PREFIX_LEN + id_len + 2)
}

/// The stream id of a whole wrapper ([`header_len`] bytes).
///
/// # Errors
/// [`ReplyError::BadCrc`] for a corrupt wrapper; [`ReplyError::LengthMismatch`] when
/// `header` is not the wrapper's length.
pub fn decode_header(header: &[u8]) -> Result<&[u8], ReplyError> {
    let prefix: &[u8; PREFIX_LEN] = header
        .first_chunk()
        .ok_or(ReplyError::TooShort(header.len()))?;
    let declared = header_len(prefix)?;
    if header.len() != declared {
        return Err(ReplyError::LengthMismatch {
            declared,
            actual: header.len(),
        });
    }
    let (covered, crc) = header
        .split_last_chunk::<2>()
        .ok_or(ReplyError::TooShort(header.len()))?;
    let received = u16::from_le_bytes(*crc);
    let computed = crc16(covered);
    if received != computed {
        return Err(ReplyError::BadCrc { received, computed });
    }
    Ok(&covered[PREFIX_LEN..])
}

/// Appends the wrapper of stream `id` (at most [`MAX_STREAM_ID`] bytes are kept).
pub fn encode_header(id: &str, out: &mut Vec<u8>) {
    let start = out.len();
    let id = &id.as_bytes()[..id.len().min(MAX_STREAM_ID)];
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&(id.len() as u16).to_le_bytes());
    out.extend_from_slice(id);
    let crc = crc16(&out[start..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn the_guide_example_header_names_its_stream() {
        // `STREAM BX 0803` streams replies wrapped as B5D4 0700 "BX 0803" CRC A5C4...
        let mut header = Vec::new();
        encode_header("BX 0803", &mut header);
        assert_eq!(&header[..4], &[0xD4, 0xB5, 0x07, 0x00]);
        assert_eq!(&header[4..11], b"BX 0803");
        assert_eq!(header_len(header.first_chunk().unwrap()), Ok(13));
        assert_eq!(decode_header(&header), Ok(&b"BX 0803"[..]));
        let mut corrupt = header.clone();
        corrupt[6] ^= 0x20;
        assert!(matches!(
            decode_header(&corrupt),
            Err(ReplyError::BadCrc { .. })
        ));
        assert_eq!(
            header_len(&[0xD4, 0xB5, 0xFF, 0x00]),
            Err(ReplyError::TooMany("stream id bytes"))
        );
    }

    proptest! {
        #[test]
        fn headers_round_trip_and_garbage_never_panics(id in "[ -~]{0,64}", junk in prop::collection::vec(any::<u8>(), 0..80)) {
            let mut header = Vec::new();
            encode_header(&id, &mut header);
            prop_assert_eq!(decode_header(&header), Ok(id.as_bytes()));
            let _ = decode_header(&junk);
            if let Some(prefix) = junk.first_chunk() {
                let _ = header_len(prefix);
            }
        }
    }
}
