//! Tool definitions: `ToolDefinition::new` and its upload on arbitrary files, and
//! `RomImage::write` at the address taken from the first two input bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use posebus_ndi_capi::command::{Command, PVWR_CHUNK};
use posebus_ndi_capi::rom::{ROM_SIZE, RomImage, ToolDefinition};

fuzz_target!(|data: &[u8]| {
    if let Ok(definition) = ToolDefinition::new(data) {
        let mut image = RomImage::default();
        for command in definition.upload(0x0A) {
            let Ok(Command::Pvwr { address, data, .. }) = Command::parse(&command.to_bytes())
            else {
                panic!("upload produced {command:?}");
            };
            image
                .write(address, &data)
                .expect("upload addresses are valid");
        }
        assert_eq!(image.bytes(), definition.padded());
    } else {
        assert!(data.is_empty() || data.len() > ROM_SIZE);
    }

    if let Some((address, rest)) = data.split_first_chunk::<2>() {
        let address = u16::from_le_bytes(*address);
        let mut chunk = [0u8; PVWR_CHUNK];
        let n = rest.len().min(PVWR_CHUNK);
        chunk[..n].copy_from_slice(&rest[..n]);
        let mut image = RomImage::default();
        let accepted = image.write(address, &chunk).is_ok();
        let valid = usize::from(address) % PVWR_CHUNK == 0 && usize::from(address) < ROM_SIZE;
        assert_eq!(accepted, valid);
        assert_eq!(image.is_written(), valid);
    }

    // What a file holds: read or refused, never a panic; a read file has 3 to 20 finite
    // marker positions.
    if let Ok(contents) = posebus_ndi_capi::rom::RomContents::read(data) {
        assert!((3..=20).contains(&contents.markers_mm.len()));
        assert!(contents.markers_mm.iter().flatten().all(|v| v.is_finite()));
    }
});
