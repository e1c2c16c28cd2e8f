//! The streaming `Decoder` on arbitrary bytes: never panics, never buffers more than its
//! maximum message, and every message it returns re-encodes to exactly the bytes it consumed.
//!
//! The first input byte picks the chunk size of the pushes, the maximum body size, and a
//! type name and header version. Random bytes rarely carry a valid CRC, so the rest is also
//! decoded under a corrected header (that type and version, the right body size and CRC):
//! that reaches the content and metadata parsers on every input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_igtl::{Decoder, HEADER_LEN, Message, crc64};

const TYPES: [&[u8]; 6] = [
    b"TRANSFORM",
    b"STATUS",
    b"IMAGE",
    b"POSITION",
    b"GET_STATUS",
    b"STT_TDATA",
];

fuzz_target!(|data: &[u8]| {
    let Some((&mode, stream)) = data.split_first() else {
        return;
    };
    let chunk = 1 + usize::from(mode & 0x0F) * 13;
    let max_body_size = if mode & 0x10 != 0 { 64 } else { 1 << 16 };
    check_stream(stream, chunk, max_body_size);
    if let Some(framed) = frame(stream, mode) {
        check_stream(&framed, chunk, 1 << 16);
        if let Ok(message) = Message::from_bytes(&framed, 1 << 16) {
            assert_eq!(message.to_bytes().expect("decoded messages encode"), framed);
        }
    }
});

fn check_stream(stream: &[u8], chunk: usize, max_body_size: u64) {
    let mut decoder = Decoder::new(max_body_size);
    let mut rest = stream;
    let mut offset = 0usize;
    while !rest.is_empty() {
        let n = decoder.push(&rest[..rest.len().min(chunk)]);
        rest = &rest[n..];
        assert!(decoder.buffered() <= decoder.max_message_size());
        loop {
            let before = decoder.consumed();
            let Some(result) = decoder.next_message() else {
                break;
            };
            let after = decoder.consumed();
            if let Ok(message) = result {
                let bytes = message.to_bytes().expect("decoded messages encode");
                assert_eq!(bytes, stream[before as usize..after as usize]);
                assert_eq!(before as usize, offset);
            }
            offset = after as usize;
        }
        if decoder.poisoned().is_some() {
            assert!(decoder.next_message().is_none());
        }
    }
}

/// `stream` under a corrected header: type and version from `mode`, right size and CRC.
fn frame(stream: &[u8], mode: u8) -> Option<Vec<u8>> {
    if stream.len() < HEADER_LEN {
        return None;
    }
    let mut out = stream.to_vec();
    out[0..2].copy_from_slice(&(1 + u16::from(mode >> 7)).to_be_bytes());
    if let Some(name) = TYPES.get(usize::from((mode >> 4) & 0x07)) {
        out[2..14].fill(0);
        out[2..2 + name.len()].copy_from_slice(name);
    }
    let body_size = (stream.len() - HEADER_LEN) as u64;
    out[42..50].copy_from_slice(&body_size.to_be_bytes());
    let crc = crc64(&out[HEADER_LEN..]);
    out[50..58].copy_from_slice(&crc.to_be_bytes());
    Some(out)
}
