//! Writing recordings: every channel twice over (raw bytes with a layout schema, and its
//! Foxglove views), chunked, with message indexes, chunk indexes and a summary section.

use std::collections::{BTreeMap, HashMap};

use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use mcap::records::MessageHeader;
use posebus_rt::files::PendingFile;
use posebus_shm_schema::SCHEMA_VERSION;

use crate::foxglove::{self, View};
use crate::layout::{RAW_MESSAGE_ENCODING, RAW_SCHEMA_ENCODING};
use crate::sample::{ChannelKind, Recorded, Sample};
use crate::{METADATA_NAME, WriteError};

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// No compression (fastest).
    None,
    /// LZ4 (fast, modest ratio).
    Lz4,
    /// Zstandard (good ratio; the default).
    Zstd,
}

impl core::str::FromStr for Compression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Compression::None),
            "lz4" => Ok(Compression::Lz4),
            "zstd" => Ok(Compression::Zstd),
            other => Err(format!("unknown compression {other:?} (none, lz4, zstd)")),
        }
    }
}

/// How a recording is written.
#[derive(Debug, Clone, Copy)]
pub struct WriterOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// Target uncompressed chunk size, bytes.
    pub chunk_size: u64,
    /// Write the Foxglove views next to the raw channels.
    pub views: bool,
}

impl WriterOptions {
    /// The default target uncompressed chunk size, bytes (4 MiB).
    pub const DEFAULT_CHUNK_SIZE: u64 = 4 << 20;
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            chunk_size: Self::DEFAULT_CHUNK_SIZE,
            views: true,
        }
    }
}

/// A channel added to a [`RecordingWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelId(usize);

impl ChannelId {
    /// The id of the `index`-th channel added to a writer (channels are numbered in the
    /// order they are added).
    pub fn from_index(index: usize) -> Self {
        Self(index)
    }
}

struct Channel {
    kind: ChannelKind,
    raw: u16,
    views: Vec<(View, u16, u32)>,
}

/// An MCAP file being written.
pub struct RecordingWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    options: WriterOptions,
    raw_schemas: HashMap<ChannelKind, u16>,
    view_schemas: HashMap<View, u16>,
    channels: Vec<Channel>,
    buffer: Vec<u8>,
    messages: u64,
    payload_bytes: u64,
}

impl RecordingWriter<BufWriter<PendingFile>> {
    /// Starts the recording `path`: written as `<path>.partial` until [`close`](Self::close)
    /// syncs it and renames it to `path`. A recording cut short (the process killed, the
    /// disk full) stays in the partial file, readable up to its last complete chunk.
    ///
    /// # Errors
    /// [`WriteError`] if the file cannot be created.
    pub fn create(path: &Path, options: WriterOptions) -> Result<Self, WriteError> {
        let file =
            PendingFile::create(path).map_err(|e| WriteError::Io(path.display().to_string(), e))?;
        Self::new(BufWriter::with_capacity(1 << 20, file), options)
    }

    /// [`finish`](Self::finish)es the recording, syncs it to the disk and renames it to its
    /// final path.
    ///
    /// # Errors
    /// [`WriteError`]; the data written so far stays in the partial file.
    pub fn close(self) -> Result<(), WriteError> {
        let buffered = self.finish()?;
        let file = buffered
            .into_inner()
            .map_err(|e| WriteError::Io("the recording".to_string(), e.into_error()))?;
        let partial = file.partial_path().display().to_string();
        file.commit().map_err(|e| WriteError::Io(partial, e))
    }
}

impl<W: Write + Seek> RecordingWriter<W> {
    /// Starts a recording in `w`.
    ///
    /// # Errors
    /// [`WriteError`] if the header cannot be written.
    pub fn new(w: W, options: WriterOptions) -> Result<Self, WriteError> {
        let compression = match options.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(options.chunk_size))
            .profile("")
            .library(format!(
                "posebus-record {} ({})",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ))
            // One compression thread: the recorder shares the host with the real-time loop.
            .compression_threads(0)
            .create(w)?;
        let metadata = BTreeMap::from([
            ("schema_version".to_string(), SCHEMA_VERSION.to_string()),
            (
                "clock".to_string(),
                "CLOCK_MONOTONIC of the recording host, ns".to_string(),
            ),
            (
                "log_time".to_string(),
                "receive time at the recorder".to_string(),
            ),
            (
                "publish_time".to_string(),
                "measurement time (publish time for samples that are no measurement)".to_string(),
            ),
            (
                "units".to_string(),
                "raw: mm, rad, ns; Foxglove views: m".to_string(),
            ),
        ]);
        writer.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.to_string(),
            metadata,
        })?;
        Ok(Self {
            writer,
            options,
            raw_schemas: HashMap::new(),
            view_schemas: HashMap::new(),
            channels: Vec::new(),
            buffer: Vec::new(),
            messages: 0,
            payload_bytes: 0,
        })
    }

    /// Adds the channels of service `service` (raw, and its Foxglove views).
    ///
    /// # Errors
    /// [`WriteError`].
    pub fn add_channel(
        &mut self,
        service: &str,
        kind: ChannelKind,
    ) -> Result<ChannelId, WriteError> {
        let raw_schema = match self.raw_schemas.get(&kind) {
            Some(id) => *id,
            None => {
                let id = self.writer.add_schema(
                    kind.type_name(),
                    RAW_SCHEMA_ENCODING,
                    &kind.schema_data(),
                )?;
                self.raw_schemas.insert(kind, id);
                id
            }
        };
        let metadata = BTreeMap::from([("posebus.service".to_string(), service.to_string())]);
        let raw = self
            .writer
            .add_channel(raw_schema, service, RAW_MESSAGE_ENCODING, &metadata)?;
        let mut views = Vec::new();
        if self.options.views {
            for &view in kind.views() {
                let schema = match self.view_schemas.get(&view) {
                    Some(id) => *id,
                    None => {
                        let id = self.writer.add_schema(
                            view.schema_name(),
                            foxglove::SCHEMA_ENCODING,
                            view.schema().to_string().as_bytes(),
                        )?;
                        self.view_schemas.insert(view, id);
                        id
                    }
                };
                let mut metadata = metadata.clone();
                metadata.insert("posebus.view_of".to_string(), service.to_string());
                let id = self.writer.add_channel(
                    schema,
                    &view.topic(service),
                    foxglove::MESSAGE_ENCODING,
                    &metadata,
                )?;
                views.push((view, id, 0));
            }
        }
        self.channels.push(Channel { kind, raw, views });
        Ok(ChannelId(self.channels.len() - 1))
    }

    /// Writes `sample` on `channel` (raw, then each view), received at `log_time_ns`.
    ///
    /// # Errors
    /// [`WriteError::WrongKind`] if the sample is not of the channel's kind, or an I/O error.
    pub fn write(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        sample: &Sample,
    ) -> Result<(), WriteError> {
        let ch = &mut self.channels[channel.0];
        if ch.kind != sample.kind() {
            return Err(WriteError::WrongKind);
        }
        let publish_time = sample.mcap_publish_time();
        self.buffer.clear();
        sample.write_raw(&mut self.buffer);
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id: ch.raw,
                sequence: sample.seq() as u32,
                log_time: log_time_ns,
                publish_time,
            },
            &self.buffer,
        )?;
        self.messages += 1;
        self.payload_bytes += self.buffer.len() as u64;
        for (view, id, sequence) in &mut ch.views {
            let mut result = Ok(());
            sample.view(*view, |data| {
                if result.is_err() {
                    return;
                }
                result = self.writer.write_to_known_channel(
                    &MessageHeader {
                        channel_id: *id,
                        sequence: *sequence,
                        log_time: log_time_ns,
                        publish_time,
                    },
                    &data,
                );
                *sequence = sequence.wrapping_add(1);
                self.messages += 1;
                self.payload_bytes += data.len() as u64;
            });
            result?;
        }
        Ok(())
    }

    /// Writes a metadata record.
    ///
    /// # Errors
    /// [`WriteError`].
    pub fn metadata(
        &mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata,
        })?;
        Ok(())
    }

    /// Ends the current chunk and flushes it to the file: everything written so far
    /// survives the process being killed.
    ///
    /// # Errors
    /// [`WriteError`].
    pub fn flush(&mut self) -> Result<(), WriteError> {
        self.writer.flush()?;
        Ok(())
    }

    /// MCAP messages written (raw and views).
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Message payload bytes written (before compression).
    pub fn payload_bytes(&self) -> u64 {
        self.payload_bytes
    }

    /// Writes the last chunk, the summary section (schemas, channels, statistics, chunk and
    /// metadata indexes) and the footer; returns the underlying writer.
    ///
    /// # Errors
    /// [`WriteError`].
    pub fn finish(mut self) -> Result<W, WriteError> {
        self.writer.finish()?;
        let mut inner = self.writer.into_inner();
        inner
            .flush()
            .map_err(|e| WriteError::Io("the recording".to_string(), e))?;
        Ok(inner)
    }
}
