//! Text framing and the text bodies: `decode_text` on arbitrary bytes, and every body parser
//! on the body it returns (or, when the framing is rejected, on the raw bytes).
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::reply::{
    decode_text, encode_phsr, encode_text, expect_okay, parse_handle, parse_phsr, parse_version,
};

fuzz_target!(|data: &[u8]| {
    let body = match decode_text(data) {
        Ok(body) => {
            // A reply that decodes is exactly the encoding of its body.
            let mut framed = Vec::new();
            encode_text(body, &mut framed);
            assert_eq!(framed, data);
            body
        }
        Err(_) => data,
    };
    let _ = expect_okay(body);
    let _ = parse_handle(body);
    if let Ok(entries) = parse_phsr(body) {
        assert_eq!(parse_phsr(&encode_phsr(&entries)), Ok(entries));
    }
    if let Ok(version) = parse_version(body) {
        assert_eq!(version.text.as_bytes(), body);
    }
});
