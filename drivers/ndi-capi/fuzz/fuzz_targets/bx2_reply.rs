//! `bx2::reply_len` and `bx2::decode`: never panic; a decoded reply re-encodes (in its own
//! header form) to bytes that decode to the same frames.
//!
//! Random bytes rarely carry two valid CRCs, so the input is also decoded as the payload of
//! a reply with a correct short header and CRC, and with the extended header (no CRC):
//! that reaches the GBF parser on every input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::{bx2, crc16};

fuzz_target!(|data: &[u8]| {
    if let Some(header) = data.first_chunk::<{ bx2::HEADER_LEN }>() {
        if let Ok(len) = bx2::reply_len(header) {
            assert!(len >= bx2::HEADER_LEN);
        }
    }
    check(data);
    if let Ok(len) = u16::try_from(data.len()) {
        let mut short = bx2::MAGIC_SHORT.to_vec();
        short.extend_from_slice(&len.to_le_bytes());
        let header_crc = crc16(&short);
        short.extend_from_slice(&header_crc.to_le_bytes());
        short.extend_from_slice(data);
        short.extend_from_slice(&crc16(data).to_le_bytes());
        check(&short);
    }
    let mut extended = bx2::MAGIC_EXTENDED.to_vec();
    extended.extend_from_slice(&(data.len() as u32).to_le_bytes());
    extended.extend_from_slice(data);
    check(&extended);
});

fn check(reply: &[u8]) {
    if let Ok(decoded) = bx2::decode(reply) {
        let mut encoded = Vec::new();
        bx2::encode(&decoded, &mut encoded);
        let again = bx2::decode(&encoded).expect("a re-encoded reply decodes");
        assert_eq!(again.frames(), decoded.frames());
    }
}
