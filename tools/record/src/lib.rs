//! Recording and replay of posebus channels.
//!
//! - [`recorder`]: `posebus record` - subscribes to every selected channel and writes an MCAP
//!   file in a writer thread, with exact loss accounting.
//! - [`writer`]: every channel twice over: the raw `repr(C)` bytes with a schema record
//!   describing the layout ([`layout`]), so posebus replays exactly, and Foxglove's
//!   well-known types as JSON ([`foxglove`]), so Foxglove shows the data without plugins;
//!   chunked, with message and chunk indexes and a summary section.
//! - [`reader`]: reads any recording in file order, including a truncated one (recorder
//!   killed) up to its last complete chunk, skipping and reporting corrupt chunks, and
//!   refusing a file of another schema version.
//! - [`inspect`]: channels, counts, time range, rates, gaps and damage of a recording.
//! - [`replay`]: publishes recorded driver channels (or a PLUS sequence file, [`plus`])
//!   back into shared memory with their original timing, at another speed, or as fast as
//!   the consumers take them.
//! - [`offline`]: `posebus fuse-offline` - runs the live fusion's per-tick code over a
//!   recording in stamp order, without shared memory, bit-identically.
#![deny(missing_docs)]

pub mod foxglove;
pub mod inspect;
pub mod layout;
pub mod offline;
pub mod plus;
pub mod reader;
pub mod recorder;
pub mod replay;
pub mod sample;
pub mod writer;

pub use reader::{ChannelInfo, MessageRef, Problem, ScanReport, Strictness, scan};
pub use sample::{ChannelKind, Recorded, Sample};
pub use writer::{ChannelId, Compression, RecordingWriter, WriterOptions};

/// The name of the metadata record that identifies a posebus recording (schema version,
/// clock, time fields).
pub const METADATA_NAME: &str = "posebus";
/// The name of the metadata record the recorder writes when it finishes: what it received
/// and lost per channel.
pub const END_METADATA_NAME: &str = "posebus.recording";

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file could not be created or written.
    #[error("cannot write {0}: {1}")]
    Io(String, #[source] std::io::Error),
    /// The MCAP writer failed.
    #[error("MCAP writer: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A sample was written to a channel of another kind (a bug of the caller).
    #[error("a sample was written to a channel of another kind")]
    WrongKind,
}

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read {0}: {1}")]
    Io(String, #[source] std::io::Error),
    /// The file does not start with the MCAP magic.
    #[error("{0} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap(String),
    /// The file was written with another posebus schema version.
    #[error(
        "the recording uses schema {schema} (version {version}); this posebus reads schema version {}: {}",
        posebus_shm_schema::SCHEMA_VERSION,
        if *version > posebus_shm_schema::SCHEMA_VERSION { "it was written by a newer posebus, use that version to read it" } else { "it was written by an older posebus" }
    )]
    SchemaVersion {
        /// The schema (or metadata record) that says so.
        schema: String,
        /// Its version.
        version: u32,
    },
    /// A schema of this version describes another layout than this build's.
    #[error("the recording's schema {schema} describes another layout than this build of posebus")]
    LayoutMismatch {
        /// The schema.
        schema: String,
    },
}
