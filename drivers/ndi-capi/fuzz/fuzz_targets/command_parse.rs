//! `Command::parse` on arbitrary bytes: never panics, and what it accepts re-encodes to a
//! line that parses to the same command.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::Command;

fuzz_target!(|data: &[u8]| {
    match Command::parse(data) {
        Ok(command) => {
            let bytes = command.to_bytes();
            assert_eq!(Command::parse(&bytes), Ok(command));
        }
        Err(error) => {
            let _ = error.device_code();
        }
    }
});
