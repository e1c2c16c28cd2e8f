//! The NDI Combined API (CAPI) wire format, as spoken by Polaris (Spectra, Vicra, Vega, Lyra)
//! optical trackers and Aurora electromagnetic trackers over a serial line or TCP.
//!
//! Pure encoding and decoding, no I/O: the driver (`posebus-ndi`) and the device emulator
//! (`posebus-sim ndi`) share these types, so every reply format round-trips between the
//! emulator's encoder and the driver's decoder. Every decoder rejects malformed input with a
//! typed error and never panics (fuzzed: `drivers/ndi-capi/fuzz`).
//!
//! Framing: a command is `NAME:params` followed by the CRC-16/ARC of everything before it as
//! four uppercase hex digits and `\r` (or `NAME params\r` without a CRC). A text reply is its
//! body, the body's CRC as four hex digits, and `\r`. BX and BX2 replies are binary ([`bx`],
//! [`bx2`]: NDI's General Binary Format).
//!
//! ```
//! use posebus_ndi_capi::{Command, bx, reply};
//!
//! // The driver sends INIT and checks the answer.
//! assert_eq!(Command::Init.to_bytes(), b"INIT:E3A5\r");
//! assert_eq!(Command::parse(b"INIT:E3A5\r"), Ok(Command::Init));
//! reply::expect_okay(reply::decode_text(b"OKAYA896\r")?)?;
//!
//! // A BX reply: the 6-byte header says how long the whole reply is.
//! let options = bx::options::TRANSFORMS;
//! let mut bytes = Vec::new();
//! bx::encode(&bx::BxReply::default(), options, &mut bytes);
//! let header = bytes.first_chunk().expect("a whole header");
//! assert_eq!(bx::reply_len(header)?, bytes.len());
//! assert_eq!(bx::decode(&bytes, options)?, bx::BxReply::default());
//! # Ok::<(), posebus_ndi_capi::ReplyError>(())
//! ```

#![warn(missing_docs)]

pub mod bx;
pub mod bx2;
pub mod command;
pub mod crc;
mod cursor;
mod hex;
pub mod reply;
pub mod rom;
pub mod stream;
pub mod tx;

pub use bx::{BxHandle, BxReply};
pub use command::{Baud, CommSettings, Command};
pub use crc::crc16;
pub use reply::{ApiRevision, ReplyError, ToolInfo};
pub use tx::TxReply;

/// Most markers a tool definition can hold (the marker-information field has 20 slots).
pub const MAX_TOOL_MARKERS: usize = 20;

/// Most port handles one reply can list.
pub const MAX_HANDLES: usize = 64;

/// The status of a tool's port handle in a BX or TX reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HandleStatus {
    /// The tool was tracked: a transform follows.
    Valid,
    /// The tool is enabled but was not tracked in this frame (out of view, too few markers).
    Missing,
    /// The port handle is not enabled: nothing else is reported.
    Disabled,
}

/// A tool's pose as the device reports it: unit quaternion `(q0, qx, qy, qz)`, translation in
/// mm, and the RMS error of the device's fit, mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Rotation `(q0, qx, qy, qz)`, tracker <- tool.
    pub quaternion: [f32; 4],
    /// Translation, mm, tracker frame.
    pub translation_mm: [f32; 3],
    /// RMS error of the fit, mm.
    pub rms_error_mm: f32,
}

/// Port status bits (both replies; `PHSR` reports the low 12 bits).
pub mod port_status {
    /// A tool is in the port (wired) or a tool definition is loaded (wireless).
    pub const OCCUPIED: u32 = 0x01;
    /// The port handle is initialized.
    pub const INITIALIZED: u32 = 0x10;
    /// The port handle is enabled.
    pub const ENABLED: u32 = 0x20;
    /// The tool is out of the measurement volume.
    pub const OUT_OF_VOLUME: u32 = 0x40;
    /// The tool is partially out of the measurement volume.
    pub const PARTIALLY_IN_VOLUME: u32 = 0x80;
}

/// System status bits reported at the end of BX and TX replies.
pub mod system_status {
    /// Communication synchronization error.
    pub const SYNC_ERROR: u16 = 0x01;
    /// Too much external infrared.
    pub const EXTERNAL_IR: u16 = 0x02;
    /// CRC error in the last command.
    pub const CRC_ERROR: u16 = 0x04;
    /// Recoverable system processing exception.
    pub const RECOVERABLE: u16 = 0x08;
    /// Hardware failure.
    pub const HARDWARE_FAILURE: u16 = 0x10;
    /// Hardware configuration changed.
    pub const HARDWARE_CHANGE: u16 = 0x20;
    /// A port became occupied (a wired tool was plugged in): handles need initialization.
    pub const PORT_OCCUPIED: u16 = 0x40;
    /// A port became unoccupied.
    pub const PORT_UNOCCUPIED: u16 = 0x80;
}
