//! Arbitrary bytes as a recording: the reader (strict and lenient), `posebus inspect` and
//! the sample decoding behind replay never panic, never abort on an allocation, and agree
//! with each other.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use posebus_record::reader::{Strictness, scan};
use posebus_record::{Recorded, Sample, inspect};

/// One file per fuzzing process (the reader takes a path).
fn path() -> &'static PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        std::env::temp_dir().join(format!("posebus-record-fuzz-{}.mcap", std::process::id()))
    })
}

fuzz_target!(|data: &[u8]| {
    let path = path();
    std::fs::write(path, data).expect("temporary file");

    let mut lenient_messages = 0u64;
    let lenient = scan(path, Strictness::Lenient, |message| {
        lenient_messages += 1;
        if let Some(kind) = message.channel.kind
            && let Ok(sample) = Sample::from_raw(kind, message.data)
        {
            // What replay and fuse-offline read of a sample.
            let _ = (sample.t_meas_ns(), sample.t_publish_ns(), sample.seq());
            for &view in kind.views() {
                sample.view(view, |bytes| drop(bytes));
            }
        }
        true
    });
    let strict = scan(path, Strictness::Strict, |_| true);
    match (&lenient, &strict) {
        (Ok(lenient), Ok(strict)) => {
            assert_eq!(lenient.messages, lenient_messages);
            assert_eq!(lenient.messages, strict.messages);
            assert_eq!(lenient.problems, strict.problems);
        }
        // Strict refuses what lenient reports (schema version, layout).
        (Ok(_), Err(_)) => {}
        (Err(lenient), Err(strict)) => assert_eq!(lenient.to_string(), strict.to_string()),
        (Err(e), Ok(_)) => panic!("lenient refused what strict read: {e}"),
    }

    if let Ok(inspection) = inspect::inspect(path) {
        let _ = inspection.render();
        let _ = inspection.time_range();
        let _ = inspection.is_intact();
    }
});
