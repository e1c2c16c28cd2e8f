//! `tx::decode` on arbitrary bodies (and framed replies): never panics, and a decoded reply
//! re-encodes to a body that decodes to the same reply.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::reply::decode_text;
use posebus_ndi_capi::tx;

fuzz_target!(|data: &[u8]| {
    check(data);
    if let Ok(body) = decode_text(data) {
        check(body);
    }
});

fn check(body: &[u8]) {
    if let Ok(reply) = tx::decode(body) {
        let encoded = tx::encode(&reply);
        assert_eq!(encoded.len(), body.len());
        assert_eq!(tx::decode(&encoded), Ok(reply));
    }
}
