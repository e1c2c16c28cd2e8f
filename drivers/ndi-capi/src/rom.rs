//! Tool definition (`.rom`) files: their upload with `PVWR`, and what they hold.
//!
//! NDI does not publish the file's layout. [`RomContents`] reads the fields whose offsets
//! independent readers of the format agree on (the layout table of JHU's sawNDITracker,
//! `share/ndi_tool.py`, and rom-parser), each checked on real files (the tests read the
//! three in `shared/data/plus`):
//!
//! ```text
//!   0  "NDI\0"                 4  u16 checksum: sum of the bytes from 6 on
//!  12  u8 tool subtype         15  u8 tool main type (1 reference, 2 probe, ...)
//!  28  u8 marker count (3-20)  32  u8 fewest markers to track
//!  36  f32 largest 3-D error of a marker, mm
//!  72  20 x f32 x y z marker positions, mm, tool frame (the first `count` used)
//! 312  20 x f32 x y z marker normals
//! 580  12 bytes manufacturer   592  20 bytes part number (ASCII, NUL padded)
//! 655  u8 marker type (41 passive sphere, 49 passive disc, 57 Radix, 17 active)
//! ```

use thiserror::Error;

use crate::command::{Command, CommandError, PVWR_CHUNK};

/// Number of `PVWR` chunks in the tool definition memory.
pub const ROM_CHUNKS: usize = ROM_SIZE / PVWR_CHUNK;

const _: () = assert!(ROM_SIZE.is_multiple_of(PVWR_CHUNK) && ROM_CHUNKS <= 16);

/// Size of the tool definition memory: files are zero-padded to it.
pub const ROM_SIZE: usize = 1024;

/// Why bytes cannot be a tool definition.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RomError {
    /// Empty file.
    #[error("the tool definition file is empty")]
    Empty,
    /// Larger than the device's tool definition memory.
    #[error("the tool definition file has {0} bytes, more than the 1024 a device holds")]
    TooLarge(usize),
}

/// A tool definition, zero-padded to [`ROM_SIZE`].
#[derive(Clone, PartialEq, Eq)]
pub struct ToolDefinition {
    bytes: Box<[u8; ROM_SIZE]>,
    len: usize,
}

impl std::fmt::Debug for ToolDefinition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ToolDefinition({} bytes)", self.len)
    }
}

impl ToolDefinition {
    /// Checks and pads the contents of a `.rom` file.
    ///
    /// # Errors
    /// [`RomError`] for an empty or too large file.
    pub fn new(contents: &[u8]) -> Result<Self, RomError> {
        if contents.is_empty() {
            return Err(RomError::Empty);
        }
        if contents.len() > ROM_SIZE {
            return Err(RomError::TooLarge(contents.len()));
        }
        let mut bytes = Box::new([0; ROM_SIZE]);
        bytes[..contents.len()].copy_from_slice(contents);
        Ok(Self {
            bytes,
            len: contents.len(),
        })
    }

    /// The padded 1024 bytes.
    pub fn padded(&self) -> &[u8; ROM_SIZE] {
        &self.bytes
    }

    /// Length of the original file.
    pub fn file_len(&self) -> usize {
        self.len
    }

    /// The `PVWR` commands that upload it to `handle`: 64-byte chunks at 0x0000..0x03C0,
    /// trailing chunks that are all zero omitted (the device memory starts zeroed), but at
    /// least the first chunk.
    pub fn upload(&self, handle: u8) -> Vec<Command> {
        let chunks: Vec<&[u8]> = self.bytes.chunks_exact(PVWR_CHUNK).collect();
        let used = chunks
            .iter()
            .rposition(|chunk| chunk.iter().any(|&b| b != 0))
            .map_or(1, |last| last + 1);
        chunks
            .into_iter()
            .take(used)
            .zip((0u16..).step_by(PVWR_CHUNK))
            .map(|(chunk, address)| {
                let mut data = [0; PVWR_CHUNK];
                data.copy_from_slice(chunk);
                Command::Pvwr {
                    handle,
                    address,
                    data,
                }
            })
            .collect()
    }
}

/// The smallest file that holds every field [`RomContents`] reads.
pub const CONTENTS_LEN: usize = 656;

/// What a tool definition file says of its tool (see the module's layout).
#[derive(Debug, Clone, PartialEq)]
pub struct RomContents {
    /// Tool main type (1 reference, 2 probe, 3 button box, ... as `PHINF` reports it).
    pub main_type: u8,
    /// Tool subtype.
    pub subtype: u8,
    /// Marker positions, mm, tool frame, in definition order.
    pub markers_mm: Vec<[f32; 3]>,
    /// Marker normals (unit vectors, or zero where the file has none).
    pub normals: Vec<[f32; 3]>,
    /// Fewest markers the device tracks the tool with.
    pub min_markers: u8,
    /// Largest 3-D error of a marker the device accepts, mm.
    pub max_marker_error_mm: f32,
    /// Manufacturer.
    pub manufacturer: String,
    /// Part number.
    pub part_number: String,
    /// Marker type (41 passive sphere, 49 passive disc, 57 Radix, 17 active).
    pub marker_type: u8,
}

/// Marker type of passive spheres (type 5, 880 nm), as NDI's passive definitions hold it.
pub const MARKER_PASSIVE_SPHERE: u8 = 41;
/// Marker type of active (infrared-emitting) markers, as an active wireless tool's
/// definition holds it.
pub const MARKER_ACTIVE: u8 = 17;

/// Length of the files [`RomContents::encode`] writes (that of NDI's passive definitions).
pub const ENCODED_LEN: usize = 752;

impl RomContents {
    /// Whether the tool's markers emit (an active wireless tool) rather than reflect.
    pub fn is_active(&self) -> bool {
        self.marker_type == MARKER_ACTIVE
    }

    /// A tool definition file of these contents, in the layout [`RomContents::read`]
    /// reads, with the constants NDI's passive files hold where the layout has fields this
    /// implementation does not interpret (firing order, face and group of each marker,
    /// unique geometry). Made for the emulator, which recognizes an uploaded tool by its
    /// bytes; a real device's tools come with NDI's own files.
    pub fn encode(&self) -> Vec<u8> {
        let mut file = vec![0u8; ENCODED_LEN];
        file[..3].copy_from_slice(b"NDI");
        file[8] = 1;
        file[12] = self.subtype;
        file[15] = self.main_type;
        file[24] = 90;
        let count = self.markers_mm.len().min(crate::MAX_TOOL_MARKERS);
        file[28] = count as u8;
        file[32] = self.min_markers;
        file[36..40].copy_from_slice(&self.max_marker_error_mm.to_le_bytes());
        file[64..68].copy_from_slice(&10.0f32.to_le_bytes());
        let mut put = |base: usize, points: &[[f32; 3]]| {
            for (i, p) in points.iter().take(count).enumerate() {
                for (k, v) in p.iter().enumerate() {
                    let at = base + 12 * i + 4 * k;
                    file[at..at + 4].copy_from_slice(&v.to_le_bytes());
                }
            }
        };
        put(72, &self.markers_mm);
        put(312, &self.normals);
        for i in 0..count {
            file[552 + i] = i as u8;
            file[613 + i] = 1;
            file[633 + i] = 1;
        }
        file[572..576].fill(0x1F);
        file[576] = 9;
        let text = |file: &mut [u8], at: usize, len: usize, value: &str| {
            let bytes = &value.as_bytes()[..value.len().min(len)];
            file[at..at + bytes.len()].copy_from_slice(bytes);
        };
        text(&mut file, 580, 12, &self.manufacturer);
        text(&mut file, 592, 20, &self.part_number);
        file[612] = 9;
        file[653] = if self.is_active() { 0xC0 } else { 0x80 };
        file[655] = self.marker_type;
        let checksum = file[6..]
            .iter()
            .fold(0u16, |sum, &b| sum.wrapping_add(u16::from(b)));
        file[4..6].copy_from_slice(&checksum.to_le_bytes());
        file
    }
}

/// Why a file's contents cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RomContentsError {
    /// Too short for its fields.
    #[error("{0} bytes: a tool definition holds at least {CONTENTS_LEN}")]
    TooShort(usize),
    /// It does not start with `NDI`.
    #[error("not an NDI tool definition (it does not start with \"NDI\")")]
    NotNdi,
    /// The checksum does not match: the file is damaged.
    #[error("checksum {stored:04X} stored, {computed:04X} computed: the file is damaged")]
    Checksum {
        /// In the file.
        stored: u16,
        /// Of its bytes.
        computed: u16,
    },
    /// A field that cannot be what it is.
    #[error("{0}")]
    Field(&'static str),
}

impl RomContents {
    /// Reads a tool definition file.
    ///
    /// # Errors
    /// [`RomContentsError`]: too short, not NDI's, a bad checksum, a marker count outside
    /// 3..=20, marker positions that are not finite.
    pub fn read(file: &[u8]) -> Result<Self, RomContentsError> {
        if file.len() < CONTENTS_LEN {
            return Err(RomContentsError::TooShort(file.len()));
        }
        if &file[..3] != b"NDI" {
            return Err(RomContentsError::NotNdi);
        }
        let stored = u16::from_le_bytes([file[4], file[5]]);
        let computed = file[6..]
            .iter()
            .fold(0u16, |sum, &b| sum.wrapping_add(u16::from(b)));
        if stored != computed {
            return Err(RomContentsError::Checksum { stored, computed });
        }
        let count = usize::from(file[28]);
        if !(3..=crate::MAX_TOOL_MARKERS).contains(&count) {
            return Err(RomContentsError::Field("marker count outside 3 to 20"));
        }
        let f32_at =
            |at: usize| f32::from_le_bytes([file[at], file[at + 1], file[at + 2], file[at + 3]]);
        let points = |base: usize| -> Vec<[f32; 3]> {
            (0..count)
                .map(|i| {
                    let at = base + 12 * i;
                    [f32_at(at), f32_at(at + 4), f32_at(at + 8)]
                })
                .collect()
        };
        let markers_mm = points(72);
        if markers_mm.iter().flatten().any(|v| !v.is_finite()) {
            return Err(RomContentsError::Field("marker positions are not finite"));
        }
        let text = |range: std::ops::Range<usize>| {
            let bytes = &file[range];
            let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
            String::from_utf8_lossy(&bytes[..end]).trim().to_string()
        };
        Ok(Self {
            main_type: file[15],
            subtype: file[12],
            markers_mm,
            normals: points(312),
            min_markers: file[32],
            max_marker_error_mm: f32_at(36),
            manufacturer: text(580..592),
            part_number: text(592..612),
            marker_type: file[655],
        })
    }
}

/// A device's tool definition memory for one port handle, filled by `PVWR` (emulator side).
#[derive(Clone, PartialEq, Eq)]
pub struct RomImage {
    bytes: Box<[u8; ROM_SIZE]>,
    written: u16,
}

impl Default for RomImage {
    fn default() -> Self {
        Self {
            bytes: Box::new([0; ROM_SIZE]),
            written: 0,
        }
    }
}

impl RomImage {
    /// Stores one `PVWR` chunk.
    ///
    /// # Errors
    /// [`CommandError::InvalidParameters`] when `address` is not a multiple
    /// of 64 below 1024.
    pub fn write(&mut self, address: u16, data: &[u8; PVWR_CHUNK]) -> Result<(), CommandError> {
        let start = usize::from(address);
        if !start.is_multiple_of(PVWR_CHUNK) || start >= ROM_SIZE {
            return Err(CommandError::InvalidParameters(
                "PVWR address must be a multiple of 64 below 1024",
            ));
        }
        let chunk = start / PVWR_CHUNK;
        self.bytes[start..start + PVWR_CHUNK].copy_from_slice(data);
        self.written |= 1 << chunk;
        Ok(())
    }

    /// Which chunks were written: bit `k` for the chunk at address `64 * k`.
    pub fn written_chunks(&self) -> u16 {
        self.written
    }

    /// Whether any chunk was written.
    pub fn is_written(&self) -> bool {
        self.written != 0
    }

    /// The 1024 bytes as written so far.
    pub fn bytes(&self) -> &[u8; ROM_SIZE] {
        &self.bytes
    }
}

#[cfg(test)]
mod contents_tests {
    use super::*;

    fn shared(name: &str) -> Option<Vec<u8>> {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/plus")
            .join(name);
        match std::fs::read(&path) {
            Ok(bytes) => Some(bytes),
            Err(e) => {
                assert!(
                    std::env::var_os("CI").is_none(),
                    "{}: {e} (CI needs the shared data)",
                    path.display()
                );
                eprintln!("SKIPPED {name}: {e}");
                None
            }
        }
    }

    /// The real tool definitions in the shared data: their part numbers, types and marker
    /// geometry (as independent readers of the format decode these files).
    #[test]
    fn the_real_tool_definitions_read_as_their_tools() {
        let expected: [(&str, u8, &[[f32; 3]]); 3] = [
            (
                "8700339",
                1,
                &[
                    [0.0, 0.0, 0.0],
                    [0.0, 28.59, 41.02],
                    [0.0, 0.0, 88.0],
                    [0.0, -44.32, 40.45],
                ],
            ),
            (
                "8700340",
                2,
                &[
                    [0.0, 0.0, 0.0],
                    [0.0, 0.0, 50.0],
                    [0.0, 25.0, 100.0],
                    [0.0, -25.0, 135.0],
                ],
            ),
            (
                "8700248",
                2,
                &[[0.0, 0.0, 0.0], [0.0, 0.0, 50.0], [0.0, 0.0, 105.0]],
            ),
        ];
        for (part, main_type, markers) in expected {
            let Some(file) = shared(&format!("{part}.rom")) else {
                continue;
            };
            let rom = RomContents::read(&file).unwrap();
            assert_eq!(rom.part_number, part);
            assert_eq!(rom.manufacturer, "NDI");
            assert_eq!(rom.main_type, main_type, "{part}");
            assert_eq!(rom.marker_type, 41, "{part}: passive spheres");
            assert_eq!(rom.markers_mm.len(), markers.len(), "{part}");
            for (read, known) in rom.markers_mm.iter().zip(markers) {
                for (a, b) in read.iter().zip(known) {
                    assert!((a - b).abs() < 0.01, "{part}: {:?}", rom.markers_mm);
                }
            }
            println!("{part}: {:?}", rom.markers_mm);
        }
    }

    #[test]
    fn written_definitions_read_back_and_a_real_one_rewrites_to_what_it_reads() {
        let contents = RomContents {
            main_type: 2,
            subtype: 1,
            markers_mm: vec![
                [0.0, 0.0, 0.0],
                [0.0, 40.0, 10.0],
                [30.0, 80.0, 0.0],
                [-30.0, 120.0, 5.0],
            ],
            normals: vec![[0.0, 0.0, 1.0]; 4],
            min_markers: 3,
            max_marker_error_mm: 0.5,
            manufacturer: "posebus".into(),
            part_number: "demo-active".into(),
            marker_type: MARKER_ACTIVE,
        };
        let file = contents.encode();
        assert_eq!(file.len(), ENCODED_LEN);
        let read = RomContents::read(&file).unwrap();
        assert_eq!(read, contents);
        assert!(read.is_active());
        if let Some(real) = shared("8700339.rom") {
            let read = RomContents::read(&real).unwrap();
            assert_eq!(RomContents::read(&read.encode()).unwrap(), read);
        }
    }

    #[test]
    fn damaged_and_foreign_files_are_refused() {
        let Some(good) = shared("8700339.rom") else {
            return;
        };
        let mut flipped = good.clone();
        flipped[80] ^= 0x04;
        assert!(matches!(
            RomContents::read(&flipped),
            Err(RomContentsError::Checksum { .. })
        ));
        assert_eq!(
            RomContents::read(&good[..600]),
            Err(RomContentsError::TooShort(600))
        );
        let mut foreign = good.clone();
        foreign[0] = b'X';
        assert_eq!(RomContents::read(&foreign), Err(RomContentsError::NotNdi));
        let mut two_markers = good;
        let sum = |f: &[u8]| {
            f[6..]
                .iter()
                .fold(0u16, |s, &b| s.wrapping_add(u16::from(b)))
        };
        two_markers[28] = 2;
        let checksum = sum(&two_markers);
        two_markers[4..6].copy_from_slice(&checksum.to_le_bytes());
        assert_eq!(
            RomContents::read(&two_markers),
            Err(RomContentsError::Field("marker count outside 3 to 20"))
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Uploads `definition` into a fresh image through the encoded and parsed commands, as
    /// driver and emulator do.
    fn upload_into_image(definition: &ToolDefinition, handle: u8) -> RomImage {
        let mut image = RomImage::default();
        for command in definition.upload(handle) {
            match Command::parse(&command.to_bytes()) {
                Ok(Command::Pvwr {
                    handle: h,
                    address,
                    data,
                }) => {
                    assert_eq!(h, handle);
                    image.write(address, &data).unwrap();
                }
                other => panic!("not a PVWR: {other:?}"),
            }
        }
        image
    }

    fn addresses(commands: &[Command]) -> Vec<u16> {
        commands
            .iter()
            .map(|c| match c {
                Command::Pvwr { address, .. } => *address,
                other => panic!("not a PVWR: {other:?}"),
            })
            .collect()
    }

    #[test]
    fn rejects_empty_and_too_large() {
        assert_eq!(ToolDefinition::new(&[]), Err(RomError::Empty));
        assert_eq!(
            ToolDefinition::new(&[1; ROM_SIZE + 1]),
            Err(RomError::TooLarge(ROM_SIZE + 1))
        );
        assert!(ToolDefinition::new(&[1; ROM_SIZE]).is_ok());
    }

    #[test]
    fn pads_with_zeros() {
        let definition = ToolDefinition::new(b"NDI\x01\x02").unwrap();
        assert_eq!(definition.file_len(), 5);
        assert_eq!(&definition.padded()[..5], b"NDI\x01\x02");
        assert!(definition.padded()[5..].iter().all(|&b| b == 0));
        assert_eq!(format!("{definition:?}"), "ToolDefinition(5 bytes)");
    }

    #[test]
    fn full_file_uploads_sixteen_chunks() {
        let definition = ToolDefinition::new(&[0x5A; ROM_SIZE]).unwrap();
        let commands = definition.upload(0x0A);
        assert_eq!(
            addresses(&commands),
            (0..16).map(|k| k * 64).collect::<Vec<u16>>()
        );
        assert_eq!(addresses(&commands).last(), Some(&0x03C0));
    }

    #[test]
    fn trailing_zero_chunks_are_omitted_inner_ones_kept() {
        let mut contents = vec![0u8; 752];
        contents[0] = 1;
        contents[3 * 64 + 7] = 2; // chunk 3; chunks 1 and 2 stay zero
        let definition = ToolDefinition::new(&contents).unwrap();
        let commands = definition.upload(1);
        assert_eq!(addresses(&commands), vec![0, 64, 128, 192]);
        let image = upload_into_image(&definition, 1);
        assert_eq!(image.bytes(), definition.padded());
        assert_eq!(image.written_chunks(), 0b1111);
    }

    #[test]
    fn all_zero_file_still_uploads_one_chunk() {
        let definition = ToolDefinition::new(&[0; 100]).unwrap();
        let commands = definition.upload(2);
        assert_eq!(
            commands,
            vec![Command::Pvwr {
                handle: 2,
                address: 0,
                data: [0; PVWR_CHUNK]
            }]
        );
    }

    #[test]
    fn real_tool_definitions_upload() {
        // Real NDI .rom files from the shared data, when the checkout has them beside it.
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/plus");
        for name in ["8700248.rom", "8700339.rom", "8700340.rom"] {
            let contents = match std::fs::read(dir.join(name)) {
                Ok(contents) => contents,
                Err(e) if std::env::var_os("CI").is_some() => {
                    panic!("{name}: {e} (CI needs the shared data)")
                }
                Err(_) => {
                    eprintln!("{name} not found beside the checkout: skipped");
                    continue;
                }
            };
            assert_eq!(contents.len(), 752);
            let definition = ToolDefinition::new(&contents).unwrap();
            let commands = definition.upload(0x0A);
            assert!(commands.len() <= 12, "{name}: {} chunks", commands.len());
            let image = upload_into_image(&definition, 0x0A);
            assert_eq!(&image.bytes()[..752], &contents[..]);
        }
    }

    #[test]
    fn write_checks_address() {
        let mut image = RomImage::default();
        assert!(!image.is_written());
        for bad in [1u16, 63, 65, 1024, 1088, u16::MAX] {
            assert!(matches!(
                image.write(bad, &[1; PVWR_CHUNK]),
                Err(CommandError::InvalidParameters(_))
            ));
        }
        assert!(!image.is_written());
        assert_eq!(image.bytes(), &[0; ROM_SIZE]);
        image.write(0x03C0, &[7; PVWR_CHUNK]).unwrap();
        assert!(image.is_written());
        assert_eq!(image.written_chunks(), 1 << 15);
        assert!(image.bytes()[0x03C0..].iter().all(|&b| b == 7));
        assert!(image.bytes()[..0x03C0].iter().all(|&b| b == 0));
    }

    #[test]
    fn rewriting_a_chunk_replaces_it() {
        let mut image = RomImage::default();
        image.write(64, &[1; PVWR_CHUNK]).unwrap();
        image.write(64, &[2; PVWR_CHUNK]).unwrap();
        assert_eq!(image.written_chunks(), 0b10);
        assert!(image.bytes()[64..128].iter().all(|&b| b == 2));
    }

    proptest! {
        #[test]
        fn upload_reproduces_the_padded_file(
            contents in proptest::collection::vec(any::<u8>(), 1..=ROM_SIZE),
            handle in any::<u8>(),
        ) {
            let definition = ToolDefinition::new(&contents).unwrap();
            let commands = definition.upload(handle);
            prop_assert!(!commands.is_empty() && commands.len() <= ROM_CHUNKS);
            prop_assert!(commands.len() <= contents.len().div_ceil(PVWR_CHUNK));
            let image = upload_into_image(&definition, handle);
            prop_assert_eq!(image.bytes(), definition.padded());
            let expected_mask = (1u32 << commands.len()) - 1;
            prop_assert_eq!(u32::from(image.written_chunks()), expected_mask);
        }

        #[test]
        fn write_never_panics(address in any::<u16>(), byte in any::<u8>()) {
            let mut image = RomImage::default();
            let result = image.write(address, &[byte; PVWR_CHUNK]);
            let valid = usize::from(address) % PVWR_CHUNK == 0 && usize::from(address) < ROM_SIZE;
            prop_assert_eq!(result.is_ok(), valid);
            prop_assert_eq!(image.is_written(), valid);
        }
    }
}
