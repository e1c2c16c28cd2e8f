//! `posebus inspect`: what a recording holds (channels, message counts, time range, rates,
//! gaps) and what is wrong with it (truncation, corrupt chunks, another schema version,
//! samples the recorder lost).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::reader::{Problem, ScanReport, Strictness, scan};
use crate::{END_METADATA_NAME, ReadError};

/// Statistics of one channel.
#[derive(Debug, Clone, Default)]
pub struct ChannelStats {
    /// Topic.
    pub topic: String,
    /// Schema name.
    pub schema_name: String,
    /// Message encoding.
    pub message_encoding: String,
    /// Messages read.
    pub count: u64,
    /// First log time, ns.
    pub first_ns: u64,
    /// Last log time, ns.
    pub last_ns: u64,
    /// Median interval between messages, ns.
    pub median_interval_ns: u64,
    /// Intervals longer than 3 x the median (and 10 ms): gaps.
    pub gaps: u64,
    /// The longest interval, ns, and the log time it started at.
    pub longest_gap: (u64, u64),
    /// Missing sequence numbers (samples that never reached the recorder, or skipped with a
    /// corrupt chunk), raw channels only.
    pub sequence_missing: u64,
    intervals: Vec<u64>,
    last_sequence: Option<u32>,
}

impl ChannelStats {
    /// Messages per second over the channel's time range.
    pub fn rate_hz(&self) -> f64 {
        if self.count < 2 || self.last_ns <= self.first_ns {
            return 0.0;
        }
        (self.count - 1) as f64 / ((self.last_ns - self.first_ns) as f64 * 1e-9)
    }
}

/// The inspection of a recording.
#[derive(Debug, Clone)]
pub struct Inspection {
    /// The scan's report (damage, metadata, summary).
    pub report: ScanReport,
    /// Per channel, by id.
    pub channels: BTreeMap<u16, ChannelStats>,
}

/// Reads the whole recording and gathers its statistics.
///
/// # Errors
/// [`ReadError`] if the file cannot be read or is no MCAP file. Damage and another schema
/// version are reported in the inspection.
pub fn inspect(path: &Path) -> Result<Inspection, ReadError> {
    let mut channels: BTreeMap<u16, ChannelStats> = BTreeMap::new();
    let report = scan(path, Strictness::Lenient, |m| {
        let stats = channels
            .entry(m.channel.id)
            .or_insert_with(|| ChannelStats {
                topic: m.channel.topic.clone(),
                schema_name: m.channel.schema_name.clone(),
                message_encoding: m.channel.message_encoding.clone(),
                first_ns: m.log_time,
                ..ChannelStats::default()
            });
        if stats.count > 0 {
            stats
                .intervals
                .push(m.log_time.saturating_sub(stats.last_ns));
        }
        if m.channel.kind.is_some() {
            if let Some(last) = stats.last_sequence {
                let step = m.sequence.wrapping_sub(last);
                if step > 1 && step < u32::MAX / 2 {
                    stats.sequence_missing += u64::from(step - 1);
                }
            }
            stats.last_sequence = Some(m.sequence);
        }
        stats.count += 1;
        stats.last_ns = m.log_time;
        true
    })?;
    for stats in channels.values_mut() {
        let mut sorted = stats.intervals.clone();
        sorted.sort_unstable();
        stats.median_interval_ns = sorted.get(sorted.len() / 2).copied().unwrap_or(0);
        let threshold = stats.median_interval_ns.saturating_mul(3).max(10_000_000);
        let mut at = stats.first_ns;
        for &interval in &stats.intervals {
            if interval > threshold {
                stats.gaps += 1;
            }
            if interval > stats.longest_gap.0 {
                stats.longest_gap = (interval, at);
            }
            at = at.saturating_add(interval);
        }
        stats.intervals = Vec::new();
    }
    // Channels defined but without a message.
    for (id, channel) in &report.channels {
        channels.entry(*id).or_insert_with(|| ChannelStats {
            topic: channel.topic.clone(),
            schema_name: channel.schema_name.clone(),
            message_encoding: channel.message_encoding.clone(),
            ..ChannelStats::default()
        });
    }
    Ok(Inspection { report, channels })
}

impl Inspection {
    /// The log-time range of all messages, if any.
    pub fn time_range(&self) -> Option<(u64, u64)> {
        let with_data = self.channels.values().filter(|c| c.count > 0);
        let first = with_data.clone().map(|c| c.first_ns).min()?;
        let last = with_data.map(|c| c.last_ns).max()?;
        Some((first, last))
    }

    /// Whether the file is complete and undamaged.
    pub fn is_intact(&self) -> bool {
        self.report.finalized && self.report.problems.is_empty()
    }

    /// The human-readable report.
    pub fn render(&self) -> String {
        let r = &self.report;
        let mut out = String::new();
        let _ = writeln!(
            out,
            "file: {} bytes, {} messages in {} chunks, written by {}",
            r.file_len,
            r.messages,
            r.chunks_read,
            if r.library.is_empty() {
                "?"
            } else {
                &r.library
            }
        );
        match r.schema_version() {
            Some(v) => {
                let _ = writeln!(out, "posebus schema version {v}");
            }
            None => {
                let _ = writeln!(out, "no posebus metadata: not written by posebus record");
            }
        }
        if let Some((first, last)) = self.time_range() {
            let _ = writeln!(
                out,
                "time range (log time, host clock): {:.3} s .. {:.3} s ({:.3} s)",
                first as f64 * 1e-9,
                last as f64 * 1e-9,
                last.saturating_sub(first) as f64 * 1e-9
            );
        }
        let _ = writeln!(out, "channels:");
        let width = self
            .channels
            .values()
            .map(|c| c.topic.len())
            .max()
            .unwrap_or(0);
        for c in self.channels.values() {
            // A rate needs a few messages (the first may be a late joiner's history sample).
            let rate = if c.count >= 3 {
                format!("{:>9.2} Hz", c.rate_hz())
            } else {
                format!("{:>9} Hz", "-")
            };
            let _ = write!(
                out,
                "  {:<width$}  {:<26} {:>8} msgs {rate}",
                c.topic, c.schema_name, c.count
            );
            if c.gaps > 0 {
                let _ = write!(
                    out,
                    "  {} gaps (longest {:.1} ms at {:.3} s)",
                    c.gaps,
                    c.longest_gap.0 as f64 * 1e-6,
                    c.longest_gap.1 as f64 * 1e-9
                );
            }
            if c.sequence_missing > 0 {
                let _ = write!(out, "  {} sequence numbers missing", c.sequence_missing);
            }
            let _ = writeln!(out);
        }
        match r
            .metadata
            .iter()
            .find(|(name, _)| name == END_METADATA_NAME)
        {
            Some((_, end)) => {
                let _ = writeln!(out, "recorder's own accounting:");
                for (key, value) in end {
                    let _ = writeln!(out, "  {key}: {value}");
                }
            }
            None => {
                let _ = writeln!(
                    out,
                    "the recorder's closing record (what it received and lost) is missing"
                );
            }
        }
        if r.finalized {
            let _ = writeln!(
                out,
                "summary section: present ({} chunk indexes{})",
                r.chunk_indexes,
                match (r.summary_messages, r.summary_chunks) {
                    (Some(m), Some(c)) => format!(", {m} messages in {c} chunks"),
                    _ => String::new(),
                }
            );
            if let Some(expected) = r.summary_messages
                && expected != r.messages
            {
                let _ = writeln!(
                    out,
                    "MISSING: {} of the {expected} messages the summary lists could not be read",
                    expected.saturating_sub(r.messages)
                );
            }
        } else {
            let _ = writeln!(
                out,
                "NOT FINALIZED: the summary section, chunk indexes and footer are missing (the recorder was killed or the file cut); read up to the last complete chunk"
            );
            if let Some((_, last)) = self.time_range() {
                let _ = writeln!(
                    out,
                    "MISSING: everything recorded after log time {:.3} s",
                    last as f64 * 1e-9
                );
            }
        }
        for problem in &r.problems {
            let _ = writeln!(out, "problem: {problem}");
            if let Problem::SchemaVersion { .. } = problem {
                let _ = writeln!(
                    out,
                    "  replay and fuse-offline refuse this file; its Foxglove channels are still readable"
                );
            }
        }
        out
    }
}
