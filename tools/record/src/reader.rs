//! Reading recordings, damaged ones included.
//!
//! [`scan`] walks the file record by record (it never needs the summary section, so a file
//! whose recorder was killed reads up to its last complete chunk), decompresses each chunk
//! itself (with the size it announces capped at [`MAX_CHUNK_UNCOMPRESSED`], into a buffer
//! that grows only with what the decompressor really produces), checks its CRC (a chunk
//! without one is refused: posebus always writes one), walks the chunk's records with
//! checked lengths, and hands every message to the caller in file order. Nothing a file
//! says is trusted before it is checked against the bytes that are really there: a crafted
//! or damaged file is reported, never a crash or an allocation of what it claims. What is
//! wrong is reported, not fatal: a chunk that fails to decompress or
//! whose CRC does not match is skipped whole and listed; a record cut off by the end of the
//! file ends the scan and is listed with the bytes it lost. A file of another posebus
//! schema version is refused (in strict mode) before any of its messages is delivered.
//!
//! Why not the `mcap` crate's `LinearReader` (0.26), which validates chunk CRCs and limits
//! record lengths too: a bad chunk CRC or a failed decompression is the end of its reading
//! (its `next_event` returns the same error again, with no way to step over the chunk), so
//! one damaged chunk would lose every chunk after it; it accepts a chunk whose CRC field is
//! 0 (the format's "not computed"), which posebus refuses; and it does not say how many
//! bytes a truncated tail lost. Records are still parsed by the crate
//! (`mcap::read::parse_record`); only the walk from record to record and the chunk checks
//! are written here.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use mcap::records::{self, Record, op};
use posebus_shm_schema::SCHEMA_VERSION;

use crate::layout::{RAW_MESSAGE_ENCODING, schema_version_of};
use crate::sample::{ChannelKind, Recorded};
use crate::writer::WriterOptions;
use crate::{METADATA_NAME, ReadError};

/// The largest uncompressed chunk the reader accepts: 64 times the writer's default chunk
/// size. A chunk announcing more is reported corrupt and skipped, whatever it contains.
pub const MAX_CHUNK_UNCOMPRESSED: u64 = 64 * WriterOptions::DEFAULT_CHUNK_SIZE;

/// A channel of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// The MCAP channel id.
    pub id: u16,
    /// The topic (the service name for raw channels).
    pub topic: String,
    /// The message encoding.
    pub message_encoding: String,
    /// The schema's name (empty if none).
    pub schema_name: String,
    /// The schema's encoding.
    pub schema_encoding: String,
    /// The posebus sample kind, for a raw channel whose layout matches this build.
    pub kind: Option<ChannelKind>,
}

/// One message, borrowed for the callback of [`scan`].
#[derive(Debug, Clone, Copy)]
pub struct MessageRef<'a> {
    /// Its channel.
    pub channel: &'a ChannelInfo,
    /// The channel's sequence number.
    pub sequence: u32,
    /// Receive time at the recorder.
    pub log_time: u64,
    /// Measurement time (or publish time).
    pub publish_time: u64,
    /// The message bytes.
    pub data: &'a [u8],
}

/// Something wrong with a recording that the scan read past.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Problem {
    /// A chunk that could not be decompressed or failed its CRC: skipped whole.
    CorruptChunk {
        /// File offset of the chunk record.
        offset: u64,
        /// Its length, bytes.
        length: u64,
        /// The time range its header announces (log time).
        start_ns: u64,
        /// End of that range.
        end_ns: u64,
        /// Why it was skipped.
        reason: String,
    },
    /// Another record that could not be parsed: skipped.
    CorruptRecord {
        /// File offset.
        offset: u64,
        /// The record's opcode.
        opcode: u8,
        /// Why.
        reason: String,
    },
    /// The file ends inside a record (or a chunk the recorder never finished): the scan
    /// stopped there.
    Truncated {
        /// Offset of the incomplete record.
        offset: u64,
        /// Bytes from there to the end of the file, unreadable.
        lost_bytes: u64,
        /// What was incomplete.
        reason: String,
    },
    /// A message on a channel that was never defined: skipped.
    UnknownChannel {
        /// The channel id.
        channel_id: u16,
    },
    /// A posebus schema of another version (only in lenient scans; strict ones refuse).
    SchemaVersion {
        /// The schema name.
        schema: String,
        /// Its version.
        version: u32,
    },
    /// A posebus schema of this version whose layout differs from this build's.
    LayoutMismatch {
        /// The schema name.
        schema: String,
    },
}

impl core::fmt::Display for Problem {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Problem::CorruptChunk {
                offset,
                length,
                start_ns,
                end_ns,
                reason,
            } => write!(
                f,
                "corrupt chunk at offset {offset} ({length} bytes, log time {:.3}..{:.3} s) skipped: {reason}",
                *start_ns as f64 * 1e-9,
                *end_ns as f64 * 1e-9
            ),
            Problem::CorruptRecord {
                offset,
                opcode,
                reason,
            } => write!(
                f,
                "unreadable record (opcode 0x{opcode:02x}) at offset {offset} skipped: {reason}"
            ),
            Problem::Truncated {
                offset,
                lost_bytes,
                reason,
            } => write!(
                f,
                "file truncated at offset {offset}: {reason}; the last {lost_bytes} bytes are unreadable"
            ),
            Problem::UnknownChannel { channel_id } => {
                write!(f, "messages on undefined channel {channel_id} skipped")
            }
            Problem::SchemaVersion { schema, version } => write!(
                f,
                "schema {schema} is version {version}; this posebus reads version {SCHEMA_VERSION}"
            ),
            Problem::LayoutMismatch { schema } => write!(
                f,
                "schema {schema} describes another layout than this build's: its channels are not decoded"
            ),
        }
    }
}

/// What a scan found besides the messages.
#[derive(Debug, Clone, Default)]
pub struct ScanReport {
    /// File size, bytes.
    pub file_len: u64,
    /// The header's library string.
    pub library: String,
    /// Every channel, by id.
    pub channels: BTreeMap<u16, ChannelInfo>,
    /// Metadata records, in file order.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Chunks read whole.
    pub chunks_read: u64,
    /// Messages delivered.
    pub messages: u64,
    /// The data-end record, the summary section's statistics, the footer and the closing
    /// magic were found: the writer finalized the file.
    pub finalized: bool,
    /// Message count according to the summary section, if it has statistics.
    pub summary_messages: Option<u64>,
    /// Chunk count according to the summary section.
    pub summary_chunks: Option<u32>,
    /// Chunk indexes found in the summary section.
    pub chunk_indexes: u64,
    /// What was wrong, in file order.
    pub problems: Vec<Problem>,
}

impl ScanReport {
    /// The posebus schema version the file declares in its metadata, if any.
    pub fn schema_version(&self) -> Option<u32> {
        self.metadata
            .iter()
            .find(|(name, _)| name == METADATA_NAME)
            .and_then(|(_, m)| m.get("schema_version"))
            .and_then(|v| v.parse().ok())
    }
}

/// How strict a scan is about schema versions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strictness {
    /// Refuse a file of another posebus schema version ([`ReadError::SchemaVersion`]).
    Strict,
    /// Report it as a [`Problem`] and go on (inspection).
    Lenient,
}

struct Cursor<R> {
    inner: R,
    offset: u64,
    len: u64,
}

impl<R: Read + Seek> Cursor<R> {
    fn seek_to(&mut self, offset: u64) -> std::io::Result<()> {
        self.inner.seek(SeekFrom::Start(offset))?;
        self.offset = offset;
        Ok(())
    }

    fn read_exact(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        self.inner.read_exact(buf)?;
        self.offset += buf.len() as u64;
        Ok(())
    }

    fn remaining(&self) -> u64 {
        self.len - self.offset
    }
}

/// The chunk start offsets listed in the summary section's chunk indexes, if the file
/// ends with a readable footer (a damaged data section can then be resynchronized).
fn chunk_offsets(path: &Path, len: u64) -> Option<Vec<u64>> {
    const FOOTER: u64 = 1 + 8 + 20;
    if len < 8 + FOOTER + 8 {
        return None;
    }
    let mut file = File::open(path).ok()?;
    let mut tail = [0u8; (FOOTER + 8) as usize];
    file.seek(SeekFrom::Start(len - FOOTER - 8)).ok()?;
    file.read_exact(&mut tail).ok()?;
    if tail[FOOTER as usize..] != *mcap::MAGIC || tail[0] != op::FOOTER {
        return None;
    }
    let summary_start = u64::from_le_bytes(tail[9..17].try_into().ok()?);
    let summary_end = len - FOOTER - 8;
    if summary_start == 0 || summary_start >= summary_end {
        return None;
    }
    let mut summary = vec![0u8; (summary_end - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    file.read_exact(&mut summary).ok()?;
    let mut offsets = Vec::new();
    let mut at = 0usize;
    while at + 9 <= summary.len() {
        let opcode = summary[at];
        let record_len =
            usize::try_from(u64::from_le_bytes(summary[at + 1..at + 9].try_into().ok()?)).ok()?;
        let end = (at + 9).checked_add(record_len)?;
        let body = summary.get(at + 9..end)?;
        // The chunk start offset is the index's third field: read it without parsing
        // the rest.
        if opcode == op::CHUNK_INDEX
            && let Some(offset) = body.get(16..24)
        {
            offsets.push(u64::from_le_bytes(offset.try_into().ok()?));
        }
        at = end;
    }
    offsets.sort_unstable();
    Some(offsets)
}

/// Whether an opcode can start a record here: a known one, or a private one (>= 0x80).
fn plausible_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode) || opcode >= 0x80
}

/// Reads `path`, calling `on_message` for every message in file order; `on_message`
/// returns `false` to stop early.
///
/// # Errors
/// [`ReadError`] when the file cannot be read, is no MCAP file, or (in strict mode) was
/// written with another posebus schema version. Damage is reported in the
/// [`ScanReport`] instead.
pub fn scan(
    path: &Path,
    strictness: Strictness,
    mut on_message: impl FnMut(&MessageRef<'_>) -> bool,
) -> Result<ScanReport, ReadError> {
    let io = |e: std::io::Error| ReadError::Io(path.display().to_string(), e);
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut cursor = Cursor {
        inner: BufReader::with_capacity(1 << 20, file),
        offset: 0,
        len,
    };
    let mut report = ScanReport {
        file_len: len,
        ..ScanReport::default()
    };
    let mut magic = [0u8; 8];
    if len < 8 || cursor.read_exact(&mut magic).is_err() || magic != mcap::MAGIC {
        return Err(ReadError::NotMcap(path.display().to_string()));
    }
    let mut state = State {
        strictness,
        schemas: BTreeMap::new(),
        stopped: false,
        data_end: false,
        footer: false,
        reported: BTreeSet::new(),
    };
    let chunk_index = chunk_offsets(path, len);
    // Where to go on when a record's framing is garbage: the next indexed chunk.
    let resync = |from: u64| -> Option<u64> {
        chunk_index
            .as_ref()?
            .iter()
            .copied()
            .find(|&o| o > from && o < len)
    };
    let mut body = Vec::new();
    let mut chunk_buf = Vec::new();
    loop {
        let start = cursor.offset;
        if cursor.remaining() == 0 {
            if !state.footer {
                report.problems.push(Problem::Truncated {
                    offset: start,
                    lost_bytes: 0,
                    reason: "the file ends without a summary section and footer (the recorder did not finish it)".into(),
                });
            }
            break;
        }
        if state.footer {
            // After the footer comes the closing magic.
            let mut tail = [0u8; 8];
            if cursor.remaining() >= 8
                && cursor.read_exact(&mut tail).is_ok()
                && tail == mcap::MAGIC
            {
                report.finalized = state.data_end;
            } else {
                report.problems.push(Problem::Truncated {
                    offset: start,
                    lost_bytes: cursor.remaining(),
                    reason: "the closing magic after the footer is missing".into(),
                });
            }
            break;
        }
        let mut head = [0u8; 9];
        if cursor.remaining() < 9 {
            report.problems.push(Problem::Truncated {
                offset: start,
                lost_bytes: cursor.remaining(),
                reason: "a record header is cut off".into(),
            });
            break;
        }
        cursor.read_exact(&mut head).map_err(io)?;
        let opcode = head[0];
        let record_len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        if opcode == op::CHUNK && record_len == u64::MAX {
            report.problems.push(Problem::Truncated {
                offset: start,
                lost_bytes: cursor.remaining() + 9,
                reason: "the last chunk was still being written (its length was never filled in)"
                    .into(),
            });
            break;
        }
        if (record_len > cursor.remaining() || !plausible_opcode(opcode))
            && let Some(next) = resync(start)
        {
            report.problems.push(Problem::CorruptRecord {
                offset: start,
                opcode,
                reason: format!(
                    "garbage record framing (length {record_len}); resynchronized at the chunk at offset {next} through the chunk index, {} bytes skipped",
                    next - start
                ),
            });
            cursor.seek_to(next).map_err(io)?;
            continue;
        }
        if record_len > cursor.remaining() {
            report.problems.push(Problem::Truncated {
                offset: start,
                lost_bytes: cursor.remaining() + 9,
                reason: format!(
                    "a record (opcode 0x{opcode:02x}) of {record_len} bytes, {} bytes left",
                    cursor.remaining()
                ),
            });
            break;
        }
        body.clear();
        body.resize(record_len as usize, 0);
        cursor.read_exact(&mut body).map_err(io)?;
        if opcode == op::CHUNK_INDEX {
            // Only counted: its fields are not needed here.
            report.chunk_indexes += 1;
            continue;
        }
        if !handled_opcode(opcode) {
            // Message indexes, attachments, summary offsets, ...: nothing the scan uses, so
            // nothing to parse (and nothing a crafted one can do).
            continue;
        }
        let record = match parse_record(opcode, &body) {
            Ok(record) => record,
            Err(e) => {
                report.problems.push(Problem::CorruptRecord {
                    offset: start,
                    opcode,
                    reason: e,
                });
                continue;
            }
        };
        match record {
            Record::Chunk { header, data } => {
                let records = decode_chunk(&header, &data, &mut chunk_buf).and_then(chunk_records);
                match records {
                    Ok(records) => {
                        report.chunks_read += 1;
                        for record in records {
                            state.handle(record, &mut report, &mut on_message)?;
                            if state.stopped {
                                return Ok(report);
                            }
                        }
                    }
                    Err(reason) => report.problems.push(Problem::CorruptChunk {
                        offset: start,
                        length: record_len + 9,
                        start_ns: header.message_start_time,
                        end_ns: header.message_end_time,
                        reason,
                    }),
                }
            }
            record => {
                state.handle(record, &mut report, &mut on_message)?;
                if state.stopped {
                    return Ok(report);
                }
            }
        }
    }
    Ok(report)
}

struct State {
    strictness: Strictness,
    schemas: BTreeMap<u16, (String, String, Vec<u8>)>,
    stopped: bool,
    data_end: bool,
    footer: bool,
    /// The problems reported once per file (unknown channels, schema versions), so a
    /// repeat is found in log time, not by searching the report's list.
    reported: BTreeSet<ProblemKey>,
}

#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum ProblemKey {
    UnknownChannel(u16),
    SchemaVersion(String, u32),
}

/// Whether the scan uses records of this opcode (the others are skipped unparsed).
fn handled_opcode(opcode: u8) -> bool {
    matches!(
        opcode,
        op::HEADER
            | op::FOOTER
            | op::SCHEMA
            | op::CHANNEL
            | op::MESSAGE
            | op::CHUNK
            | op::STATISTICS
            | op::METADATA
            | op::DATA_END
    )
}

/// Parses a record's body with the `mcap` crate, after checking that every length-prefixed
/// string and map in it fits in the body: the crate allocates what a string's length says
/// before reading it, so a crafted length of 4 GiB would otherwise be allocated.
fn parse_record(opcode: u8, body: &[u8]) -> Result<Record<'_>, String> {
    check_lengths(opcode, body)?;
    mcap::read::parse_record(opcode, body).map_err(|e| e.to_string())
}

/// Walks the variable-length fields of the records the scan parses; fixed-size records
/// (message headers, statistics, footer, data end) need no check, the crate's reads of
/// them are bounded by the body.
fn check_lengths(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut fields = Fields { rest: body };
    match opcode {
        op::HEADER => {
            fields.string("profile")?;
            fields.string("library")?;
        }
        op::SCHEMA => {
            fields.skip(2)?;
            fields.string("schema name")?;
            fields.string("schema encoding")?;
        }
        op::CHANNEL => {
            fields.skip(4)?;
            fields.string("topic")?;
            fields.string("message encoding")?;
            fields.string_map("channel metadata")?;
        }
        op::METADATA => {
            fields.string("metadata name")?;
            fields.string_map("metadata")?;
        }
        op::CHUNK => {
            fields.skip(8 + 8 + 8 + 4)?;
            fields.string("compression")?;
        }
        _ => {}
    }
    Ok(())
}

/// A bounds-checked walk over a record body.
struct Fields<'a> {
    rest: &'a [u8],
}

impl Fields<'_> {
    fn skip(&mut self, n: usize) -> Result<(), String> {
        if n > self.rest.len() {
            return Err(format!(
                "the record ends inside a field ({n} bytes needed, {} left)",
                self.rest.len()
            ));
        }
        self.rest = &self.rest[n..];
        Ok(())
    }

    fn length(&mut self, what: &str) -> Result<usize, String> {
        let Some(prefix) = self.rest.get(..4) else {
            return Err(format!("the record ends inside the length of its {what}"));
        };
        let len = u32::from_le_bytes(prefix.try_into().expect("4 bytes")) as usize;
        self.rest = &self.rest[4..];
        if len > self.rest.len() {
            return Err(format!(
                "its {what} claims {len} bytes, {} are left in the record",
                self.rest.len()
            ));
        }
        Ok(len)
    }

    fn string(&mut self, what: &str) -> Result<(), String> {
        let len = self.length(what)?;
        self.rest = &self.rest[len..];
        Ok(())
    }

    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let len = self.length(what)?;
        let mut map = Fields {
            rest: &self.rest[..len],
        };
        while !map.rest.is_empty() {
            map.string(what)?;
            map.string(what)?;
        }
        self.rest = &self.rest[len..];
        Ok(())
    }
}

/// Decompresses a chunk's records into `buf` (or borrows them if uncompressed) and checks
/// their size and CRC. The announced size is capped at [`MAX_CHUNK_UNCOMPRESSED`] and the
/// buffer grows only with the bytes the decompressor really produces.
fn decode_chunk<'a>(
    header: &records::ChunkHeader,
    data: &'a [u8],
    buf: &'a mut Vec<u8>,
) -> Result<&'a [u8], String> {
    let size = header.uncompressed_size;
    if size > MAX_CHUNK_UNCOMPRESSED {
        return Err(format!(
            "it announces {size} uncompressed bytes, more than the {MAX_CHUNK_UNCOMPRESSED} this reader accepts"
        ));
    }
    if header.uncompressed_crc == 0 {
        return Err("it has no CRC (posebus always writes one)".into());
    }
    let bytes: &'a [u8] = match header.compression.as_str() {
        "" => data,
        "zstd" => {
            let decoder =
                zstd::stream::read::Decoder::with_buffer(data).map_err(|e| format!("zstd: {e}"))?;
            read_capped(decoder, size, buf).map_err(|e| format!("zstd: {e}"))?
        }
        "lz4" => {
            let decoder = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
            read_capped(decoder, size, buf).map_err(|e| format!("lz4: {e}"))?
        }
        other => return Err(format!("unknown compression {other:?}")),
    };
    if bytes.len() as u64 != size {
        return Err(format!(
            "it announces {size} uncompressed bytes and holds {}{}",
            bytes.len(),
            if bytes.len() as u64 > size {
                " or more"
            } else {
                ""
            }
        ));
    }
    let crc = crc32fast::hash(bytes);
    if crc != header.uncompressed_crc {
        return Err(format!(
            "CRC mismatch (stored 0x{:08x}, computed 0x{crc:08x})",
            header.uncompressed_crc
        ));
    }
    Ok(bytes)
}

/// Reads at most `size + 1` bytes (one more shows that there were too many) into `buf`.
fn read_capped(reader: impl Read, size: u64, buf: &mut Vec<u8>) -> std::io::Result<&[u8]> {
    buf.clear();
    reader.take(size + 1).read_to_end(buf)?;
    Ok(buf.as_slice())
}

/// The records of a decompressed chunk, each length checked against the bytes left; only
/// schemas, channels and messages (what a chunk may hold) are parsed, the rest skipped.
/// Any error rejects the whole chunk.
fn chunk_records(bytes: &[u8]) -> Result<Vec<Record<'_>>, String> {
    let mut records = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let left = bytes.len() - at;
        if left < 9 {
            return Err(format!(
                "a record header at chunk offset {at} is cut off ({left} bytes left)"
            ));
        }
        let opcode = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes"));
        if len > (left - 9) as u64 {
            return Err(format!(
                "a record (opcode 0x{opcode:02x}) at chunk offset {at} claims {len} bytes, {} are left",
                left - 9
            ));
        }
        let record_at = at;
        let body = &bytes[at + 9..at + 9 + len as usize];
        at += 9 + len as usize;
        if matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            let record = parse_record(opcode, body).map_err(|e| {
                format!("record (opcode 0x{opcode:02x}) at chunk offset {record_at}: {e}")
            })?;
            records.push(record);
        }
    }
    Ok(records)
}

impl State {
    fn handle(
        &mut self,
        record: Record<'_>,
        report: &mut ScanReport,
        on_message: &mut impl FnMut(&MessageRef<'_>) -> bool,
    ) -> Result<(), ReadError> {
        match record {
            Record::Header(records::Header { library, .. }) => report.library = library,
            Record::Schema { header, data } => {
                if let Some(version) = schema_version_of(&header.name)
                    && version != SCHEMA_VERSION
                {
                    if self.strictness == Strictness::Strict {
                        return Err(ReadError::SchemaVersion {
                            schema: header.name,
                            version,
                        });
                    }
                    if self
                        .reported
                        .insert(ProblemKey::SchemaVersion(header.name.clone(), version))
                    {
                        report.problems.push(Problem::SchemaVersion {
                            schema: header.name.clone(),
                            version,
                        });
                    }
                }
                self.schemas
                    .insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(channel) => {
                if report.channels.contains_key(&channel.id) {
                    return Ok(());
                }
                let (schema_name, schema_encoding, schema_data) = self
                    .schemas
                    .get(&channel.schema_id)
                    .cloned()
                    .unwrap_or_default();
                let kind = if channel.message_encoding == RAW_MESSAGE_ENCODING {
                    match ChannelKind::from_type_name(&schema_name) {
                        Some(kind) if kind.schema_data() == schema_data => Some(kind),
                        Some(_) => {
                            if self.strictness == Strictness::Strict {
                                return Err(ReadError::LayoutMismatch {
                                    schema: schema_name,
                                });
                            }
                            report.problems.push(Problem::LayoutMismatch {
                                schema: schema_name.clone(),
                            });
                            None
                        }
                        None => None,
                    }
                } else {
                    None
                };
                report.channels.insert(
                    channel.id,
                    ChannelInfo {
                        id: channel.id,
                        topic: channel.topic,
                        message_encoding: channel.message_encoding,
                        schema_name,
                        schema_encoding,
                        kind,
                    },
                );
            }
            Record::Message { header, data } => match report.channels.get(&header.channel_id) {
                Some(channel) => {
                    report.messages += 1;
                    let message = MessageRef {
                        channel,
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: &data,
                    };
                    if !on_message(&message) {
                        self.stopped = true;
                    }
                }
                None => {
                    if self
                        .reported
                        .insert(ProblemKey::UnknownChannel(header.channel_id))
                    {
                        report.problems.push(Problem::UnknownChannel {
                            channel_id: header.channel_id,
                        });
                    }
                }
            },
            Record::Metadata(records::Metadata { name, metadata }) => {
                if name == METADATA_NAME
                    && let Some(version) = metadata.get("schema_version")
                    && version.parse::<u32>().ok() != Some(SCHEMA_VERSION)
                {
                    let version = version.parse().unwrap_or(0);
                    if self.strictness == Strictness::Strict {
                        return Err(ReadError::SchemaVersion {
                            schema: METADATA_NAME.to_string(),
                            version,
                        });
                    }
                    report.problems.push(Problem::SchemaVersion {
                        schema: METADATA_NAME.to_string(),
                        version,
                    });
                }
                report.metadata.push((name, metadata));
            }
            Record::Statistics(stats) => {
                report.summary_messages = Some(stats.message_count);
                report.summary_chunks = Some(stats.chunk_count);
            }
            Record::DataEnd(_) => self.data_end = true,
            Record::Footer(_) => self.footer = true,
            _ => {}
        }
        Ok(())
    }
}
