//! `bx::reply_len` and `bx::decode`: the first two input bytes are the reply options, the rest
//! is the reply. Never panics; a decoded reply re-encodes to a reply of the same length that
//! decodes again.
//!
//! Random bytes rarely carry two valid CRCs, so the rest is also decoded as the body of a reply
//! with a correct header and body CRC: that reaches the body parser on every input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::{bx, crc16};

fuzz_target!(|data: &[u8]| {
    let Some((options, reply)) = data.split_first_chunk::<2>() else {
        return;
    };
    let options = u16::from_le_bytes(*options);
    if let Some(header) = reply.first_chunk::<{ bx::HEADER_LEN }>() {
        if let Ok(len) = bx::reply_len(header) {
            assert!(len >= bx::HEADER_LEN + 2);
        }
    }
    check(reply, options);
    if let Some(framed) = frame(reply) {
        check(&framed, options);
    }
});

fn check(reply: &[u8], options: u16) {
    if let Ok(decoded) = bx::decode(reply, options) {
        let mut encoded = Vec::new();
        bx::encode(&decoded, options, &mut encoded);
        assert_eq!(encoded.len(), reply.len());
        assert!(bx::decode(&encoded, options).is_ok());
    }
}

/// `body` inside a correct header and body CRC.
fn frame(body: &[u8]) -> Option<Vec<u8>> {
    let len = u16::try_from(body.len()).ok()?;
    let mut out = bx::MAGIC.to_vec();
    out.extend_from_slice(&len.to_le_bytes());
    let header_crc = crc16(&out);
    out.extend_from_slice(&header_crc.to_le_bytes());
    out.extend_from_slice(body);
    out.extend_from_slice(&crc16(body).to_le_bytes());
    Some(out)
}
