//! `posebus record`: subscribes to every selected channel and writes a recording.
//!
//! The receiving thread (this one) finds the channels (again every half second, so
//! processes started later are recorded too), copies each sample out of shared memory with
//! its receive time and hands it to a writer thread over a bounded crossbeam channel; the
//! writer thread encodes and writes, ending a chunk at least every second so that a killed
//! recorder loses at most the last second. When the writer falls behind, the hand-over
//! blocks and the shared-memory queues overflow instead: every sample lost that way is
//! counted from the sequence numbers ([`ChannelTally::lost`]), never silently dropped.
//!
//! A stop (Ctrl-C, SIGTERM, the duration) drains what is still queued for at most
//! [`DRAIN_NS`]: an overloaded recorder still finishes its file promptly, and the samples
//! the drain could not take are discarded and counted as lost
//! ([`ChannelTally::dropped_at_stop`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, SendTimeoutError, Sender};
use posebus_shm_schema::clock;
use posebus_shm_schema::services::PREFIX;
use posebus_transport::iceoryx2::prelude::*;
use posebus_transport::iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Pattern;
use posebus_transport::{AnyReceived, AnySubscriber, Node, TransportError};

use crate::sample::{ChannelKind, Sample};
use crate::writer::{ChannelId, RecordingWriter, WriterOptions};
use crate::{END_METADATA_NAME, WriteError};

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// Service name patterns (`*` matches any text); empty: every posebus service.
    pub patterns: Vec<String>,
    /// Stop after this long (ns of the host clock).
    pub duration_ns: Option<u64>,
    /// How the file is written.
    pub writer: WriterOptions,
}

/// How long a stop drains what is still queued before the file is finalized, ns.
pub const DRAIN_NS: u64 = 500_000_000;

/// What was received and lost on one channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelTally {
    /// The service.
    pub service: String,
    /// Its kind.
    pub kind: ChannelKind,
    /// Samples received and recorded.
    pub received: u64,
    /// Samples lost: the gaps in the sequence numbers between the samples accepted
    /// (overflowed in shared memory while the recorder was behind, never delivered, or
    /// rejected by validation: a rejected sample is in `rejected` too), plus
    /// `dropped_at_stop`. `received + lost` is the span of sequence numbers seen.
    pub lost: u64,
    /// Samples still queued when the drain after a stop ran out of time ([`DRAIN_NS`]):
    /// received from shared memory but not recorded (included in `lost`).
    pub dropped_at_stop: u64,
    /// Samples that failed validation (not recorded).
    pub rejected: u64,
    /// Publisher restarts seen.
    pub restarts: u64,
}

/// A progress report, about once a second.
#[derive(Debug, Clone, Copy, Default)]
pub struct Progress {
    /// Time since the start, ns.
    pub elapsed_ns: u64,
    /// Channels recorded.
    pub channels: usize,
    /// Samples received.
    pub samples: u64,
    /// MCAP messages written (raw and Foxglove views).
    pub messages_written: u64,
    /// Size of the file now, bytes.
    pub file_bytes: u64,
    /// Samples lost so far (all channels).
    pub lost: u64,
}

/// The outcome of a recording.
#[derive(Debug, Clone)]
pub struct RecordSummary {
    /// The file.
    pub path: PathBuf,
    /// Per channel.
    pub channels: Vec<ChannelTally>,
    /// Recording time, ns.
    pub elapsed_ns: u64,
    /// Samples received.
    pub samples: u64,
    /// MCAP messages written.
    pub messages_written: u64,
    /// Message payload bytes (raw and views, before compression).
    pub payload_bytes: u64,
    /// Size of the finished file, bytes.
    pub file_bytes: u64,
    /// Samples lost, all channels.
    pub lost: u64,
}

/// Why a recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A channel could not be opened.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The services could not be listed.
    #[error("cannot list the services: {0}")]
    List(String),
    /// The file could not be written.
    #[error(transparent)]
    Write(#[from] WriteError),
    /// The writer thread could not be started or died.
    #[error("the writer thread failed: {0}")]
    Writer(String),
    /// Writing failed mid-recording (the disk full, a file-size limit): the recording
    /// stopped, and what was written stays readable up to its last complete chunk.
    #[error(
        "the recording stopped: {reason}; {received} samples received, {written} messages \
         handed to the file; {} holds them up to its last complete chunk (posebus inspect \
         reads it), the rest is lost",
        partial.display()
    )]
    Cut {
        /// Why writing failed.
        reason: String,
        /// Samples received until the stop.
        received: u64,
        /// Messages handed to the MCAP writer (some may be in the unwritten last chunk).
        written: u64,
        /// The file cut short.
        partial: std::path::PathBuf,
    },
}

/// Whether `name` matches `pattern` (`*` matches any run of characters, also `/`).
pub fn matches(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !name.starts_with(first) || name.len() < first.len() + last.len() || !name.ends_with(last) {
        return false;
    }
    let mut rest = &name[first.len()..name.len() - last.len()];
    for middle in &parts[1..parts.len() - 1] {
        match rest.find(middle) {
            Some(at) => rest = &rest[at + middle.len()..],
            None => return false,
        }
    }
    true
}

/// The deepest subscriber queue of any channel (bounds the discard after a cut drain).
const MAX_QUEUE_DEPTH: usize = 4096;

/// The next sample of `port`, copied out of shared memory. A receive error counts as
/// nothing received (retried next pass).
fn receive(port: &mut AnySubscriber) -> Option<Sample> {
    Some(match port.receive().ok()?? {
        AnyReceived::Optical(v) => Sample::Optical(Box::new(*v)),
        AnyReceived::Em(v) => Sample::Em(Box::new(*v)),
        AnyReceived::Imu(v) => Sample::Imu(Box::new(*v)),
        AnyReceived::Truth(v) => Sample::Truth(Box::new(*v)),
        AnyReceived::Fused(v) => Sample::Fused(Box::new(*v)),
        AnyReceived::EngineStats(v) => Sample::Stats(Box::new(*v)),
        AnyReceived::Health(v) => Sample::Health(Box::new(*v)),
        AnyReceived::PeerClock(v) => Sample::PeerClock(Box::new(*v)),
        AnyReceived::Ultrasound(f) => Sample::Us(Box::new(*f.user_header()), f.payload().to_vec()),
    })
}

struct Recorded {
    service: String,
    kind: ChannelKind,
    port: AnySubscriber,
    /// Samples taken out of shared memory but not recorded (the drain ran out of time).
    dropped: u64,
}

enum ToWriter {
    Add(String, ChannelKind),
    Sample(ChannelId, u64, Sample),
    Finish(BTreeMap<String, String>),
}

/// The services found by [`list_services`]: those of a kind this build knows (name, kind),
/// and those it does not (name, payload type name).
pub type Services = (Vec<(String, ChannelKind)>, Vec<(String, String)>);

/// What the writer thread returns: MCAP messages and payload bytes written.
type WriterResult = Result<(u64, u64), WriteError>;

/// The posebus pub-sub services of the namespace with a kind this build knows, and those
/// it does not (name and type name).
///
/// # Errors
/// [`RecordError::List`].
pub fn list_services() -> Result<Services, RecordError> {
    let config = posebus_transport::ipc_config()?;
    let mut known = Vec::new();
    let mut unknown = Vec::new();
    ipc::Service::list(&config, |service| {
        let name = service.static_details.name().as_str().to_string();
        if let Pattern::PublishSubscribe(ps) = service.static_details.messaging_pattern()
            && name.starts_with(PREFIX)
        {
            let details = ps.message_type_details();
            let payload = details.payload.type_name().to_string();
            let header = details.user_header.type_name().to_string();
            match ChannelKind::from_type_name(&payload)
                .or_else(|| ChannelKind::from_type_name(&header))
            {
                Some(kind) => known.push((name, kind)),
                None => unknown.push((name, payload)),
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| RecordError::List(format!("{e:?}")))?;
    known.sort();
    unknown.sort();
    Ok((known, unknown))
}

fn spawn_writer(
    path: &Path,
    options: WriterOptions,
    receiver: Receiver<ToWriter>,
    written: Arc<AtomicU64>,
) -> Result<JoinHandle<WriterResult>, RecordError> {
    let mut writer = RecordingWriter::create(path, options)?;
    std::thread::Builder::new()
        .name("record-writer".into())
        .spawn(move || {
            let mut last_flush = clock::now_ns();
            for message in receiver {
                match message {
                    ToWriter::Add(service, kind) => {
                        writer.add_channel(&service, kind)?;
                    }
                    ToWriter::Sample(channel, log_time, sample) => {
                        writer.write(channel, log_time, &sample)?;
                        written.store(writer.messages(), Ordering::Relaxed);
                    }
                    ToWriter::Finish(metadata) => {
                        writer.metadata(END_METADATA_NAME, metadata)?;
                        break;
                    }
                }
                let now = clock::now_ns();
                if now > last_flush + 1_000_000_000 {
                    // Everything up to here survives a kill.
                    writer.flush()?;
                    last_flush = now;
                }
            }
            let totals = (writer.messages(), writer.payload_bytes());
            writer.close()?;
            Ok(totals)
        })
        .map_err(|e| RecordError::Writer(e.to_string()))
}

/// Records into `path` until `stop` is set or the duration has passed, calling `progress`
/// about once a second. The file is finalized (summary, indexes, footer) in every case
/// where this function returns.
///
/// # Errors
/// [`RecordError`] if the file cannot be written or a channel cannot be opened.
pub fn record(
    node: &Node,
    path: &Path,
    options: &RecordOptions,
    stop: &AtomicBool,
    mut progress: impl FnMut(&Progress),
) -> Result<RecordSummary, RecordError> {
    let (sender, receiver) = crossbeam_channel::bounded::<ToWriter>(1024);
    let written = Arc::new(AtomicU64::new(0));
    let writer = spawn_writer(path, options.writer, receiver, Arc::clone(&written))?;
    let start = clock::now_ns();
    let until = options.duration_ns.map(|d| start + d);
    let mut recorded: Vec<Recorded> = Vec::new();
    let mut warned: Vec<String> = Vec::new();
    let mut next_discovery = 0;
    let mut next_progress = start + 1_000_000_000;
    let mut samples = 0u64;
    let mut failure = None;
    // Set at the stop: the end of the drain.
    let mut drain_until: Option<u64> = None;
    // The drain ran out of time with samples still queued.
    let mut drain_cut = false;
    let send = |sender: &Sender<ToWriter>, message| {
        sender
            .send(message)
            .map_err(|_| RecordError::Writer("the writer thread stopped".into()))
    };
    'record: loop {
        let now = clock::now_ns();
        let finishing = stop.load(Ordering::Relaxed) || until.is_some_and(|u| now >= u);
        if finishing && drain_until.is_none() {
            drain_until = Some(now + DRAIN_NS);
        }
        if drain_until.is_some_and(|d| now >= d) {
            drain_cut = true;
            break;
        }
        if now >= next_discovery && !finishing {
            next_discovery = now + 500_000_000;
            match discover(node, options, &mut recorded, &mut warned) {
                Ok(added) => {
                    for (service, kind) in added {
                        if let Err(e) = send(&sender, ToWriter::Add(service, kind)) {
                            failure = Some(e);
                            break 'record;
                        }
                    }
                }
                Err(e) => {
                    failure = Some(e);
                    break 'record;
                }
            }
        }
        let mut received = 0;
        for (index, channel) in recorded.iter_mut().enumerate() {
            // At most a queue's worth per channel per pass, so no channel starves the others.
            for _ in 0..64 {
                let Some(sample) = receive(&mut channel.port) else {
                    break;
                };
                let log_time = clock::now_ns();
                let message = ToWriter::Sample(ChannelId::from_index(index), log_time, sample);
                let sent = match drain_until {
                    // Draining: a writer that cannot take the sample by the end of the
                    // drain ends it.
                    Some(d) => {
                        let left = Duration::from_nanos(d.saturating_sub(log_time));
                        match sender.send_timeout(message, left) {
                            Ok(()) => Ok(()),
                            Err(SendTimeoutError::Timeout(_)) => {
                                channel.dropped += 1;
                                drain_cut = true;
                                break 'record;
                            }
                            Err(SendTimeoutError::Disconnected(_)) => {
                                Err(RecordError::Writer("the writer thread stopped".into()))
                            }
                        }
                    }
                    None => send(&sender, message),
                };
                if let Err(e) = sent {
                    failure = Some(e);
                    break 'record;
                }
                received += 1;
                samples += 1;
            }
        }
        if finishing && received == 0 {
            // Drained.
            break;
        }
        let now = clock::now_ns();
        if now >= next_progress {
            next_progress = now + 1_000_000_000;
            progress(&Progress {
                elapsed_ns: now - start,
                channels: recorded.len(),
                samples,
                messages_written: written.load(Ordering::Relaxed),
                file_bytes: std::fs::metadata(posebus_rt::files::partial_path(path))
                    .map(|m| m.len())
                    .unwrap_or(0),
                lost: recorded.iter().map(|c| c.port.counters().lost).sum(),
            });
        }
        if received == 0 {
            let _ = clock::sleep_ns(1_000_000, || stop.load(Ordering::Relaxed));
        }
    }
    if drain_cut {
        // What is still queued in shared memory now will not be recorded: take it out (at
        // most a queue's worth per channel, the publishers go on) to count it as lost.
        for channel in &mut recorded {
            for _ in 0..MAX_QUEUE_DEPTH {
                if receive(&mut channel.port).is_none() {
                    break;
                }
                channel.dropped += 1;
            }
        }
    }
    let elapsed_ns = clock::now_ns() - start;
    let channels: Vec<ChannelTally> = recorded
        .iter()
        .map(|c| {
            let counters = c.port.counters();
            ChannelTally {
                service: c.service.clone(),
                kind: c.kind,
                received: counters.received - c.dropped,
                lost: counters.lost + c.dropped,
                dropped_at_stop: c.dropped,
                rejected: counters.rejected,
                restarts: counters.restarts,
            }
        })
        .collect();
    if drain_cut {
        tracing::warn!(
            "the recorder could not drain its queues within {} ms of the stop: {} samples not recorded (counted as lost)",
            DRAIN_NS / 1_000_000,
            channels.iter().map(|c| c.dropped_at_stop).sum::<u64>()
        );
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("duration_ns".to_string(), elapsed_ns.to_string());
    for c in &channels {
        metadata.insert(
            c.service.clone(),
            format!(
                "received={} lost={} dropped_at_stop={} rejected={} restarts={}",
                c.received, c.lost, c.dropped_at_stop, c.rejected, c.restarts
            ),
        );
    }
    let _ = sender.send(ToWriter::Finish(metadata));
    drop(sender);
    let totals = writer
        .join()
        .map_err(|_| RecordError::Writer("the writer thread panicked".into()))?;
    // The writer's own error first: it is why the hand-over failed, if it did.
    let (messages_written, payload_bytes) = totals.map_err(|e| RecordError::Cut {
        reason: error_chain(&e),
        received: samples,
        written: written.load(Ordering::Relaxed),
        partial: posebus_rt::files::partial_path(path),
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(RecordSummary {
        path: path.to_path_buf(),
        lost: channels.iter().map(|c| c.lost).sum(),
        channels,
        elapsed_ns,
        samples,
        messages_written,
        payload_bytes,
        file_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
    })
}

/// An error and its sources, `: `-separated (the OS error is at the bottom).
fn error_chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(e) = source {
        let next = e.to_string();
        if !text.contains(&next) {
            text.push_str(": ");
            text.push_str(&next);
        }
        source = e.source();
    }
    text
}

fn discover(
    node: &Node,
    options: &RecordOptions,
    recorded: &mut Vec<Recorded>,
    warned: &mut Vec<String>,
) -> Result<Vec<(String, ChannelKind)>, RecordError> {
    let (known, unknown) = list_services()?;
    let selected = |name: &str| {
        options.patterns.is_empty() || options.patterns.iter().any(|p| matches(p, name))
    };
    for (name, type_name) in unknown {
        if selected(&name) && !warned.contains(&name) {
            tracing::warn!(
                "{name} carries {type_name}, which this posebus does not know: not recorded"
            );
            warned.push(name);
        }
    }
    let mut added = Vec::new();
    for (name, kind) in known {
        if !selected(&name) || recorded.iter().any(|r| r.service == name) {
            continue;
        }
        match AnySubscriber::open(node, &name, kind, None) {
            Ok(port) => {
                tracing::info!("recording {name} ({})", kind.type_name());
                recorded.push(Recorded {
                    service: name.clone(),
                    kind,
                    port,
                    dropped: 0,
                });
                added.push((name, kind));
            }
            // A channel that is being removed or created: tried again at the next discovery.
            Err(e) if e.is_transient() => tracing::debug!("{name}: {e}"),
            Err(e) => {
                if !warned.contains(&name) {
                    tracing::warn!("{name} not recorded: {e}");
                    warned.push(name);
                }
            }
        }
    }
    Ok(added)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_match_like_globs() {
        assert!(matches("posebus/fused/*", "posebus/fused/pointer"));
        assert!(matches("*", "posebus/us/frames"));
        assert!(matches("posebus/*/frames", "posebus/optical/frames"));
        assert!(!matches("posebus/*/frames", "posebus/fused/pointer"));
        assert!(matches("posebus/engine/stats", "posebus/engine/stats"));
        assert!(!matches("posebus/engine", "posebus/engine/stats"));
        assert!(matches("*/frames", "posebus/em/frames"));
        assert!(!matches("a*a", "a"));
    }
}
