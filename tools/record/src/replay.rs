//! `posebus replay`: publishes recorded driver channels back into shared memory, so the
//! fusion and every consumer run on recorded data as if live.
//!
//! - Paced (`--speed X`, default 1): each sample goes out when its receive time, relative
//!   to the first, has passed (divided by X), and its stamps (measurement and arrival time)
//!   are moved to now by the same mapping, so a clock-driven fusion sees fresh data.
//! - `--speed max`: samples go out as fast as possible with their recorded stamps (those of
//!   this host's clock; a recording from a later boot is shifted back by whole seconds).
//!   With [`ReplayOptions::lockstep`], the replay waits for an input-driven fusion
//!   (`posebus-fusion --deterministic`) and never sends more than a window ahead of what it
//!   has taken in (its statistics carry the input counters): nothing overflows, nothing is
//!   lost, and the fusion's poses equal `posebus fuse-offline`'s.
//! - PLUS sequence files ([`crate::plus`]) replay the same way: tracker transforms as
//!   optical tool frames, images as ultrasound frames.
//!
//! Only driver channels (optical, EM, ultrasound, the simulator's truth) are replayed: the
//! fused poses, statistics and health of the recording would collide with the live ones.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use posebus_shm_schema::clock;
use posebus_shm_schema::services::ENGINE_STATS;
use posebus_shm_schema::{
    EmFrame, EngineStats, ImuSample, OpticalFrame, Stamp, TruthFrame, UsFrameHeader, provenance,
    rt_flags,
};
use posebus_transport::{FramePublisher, Node, Publisher, Subscriber, TransportError};

use crate::ReadError;
use crate::reader::{Problem, Strictness, scan};
use crate::recorder::matches;
use crate::sample::{ChannelKind, Sample};

/// Frames a lockstep replay may send ahead of what the fusion has taken in, per channel
/// (the fusion's input queues hold 64).
pub const LOCKSTEP_WINDOW: u64 = 16;

/// How fast to replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// This many times the recorded pace (1 = original timing).
    Factor(f64),
    /// As fast as possible, stamps unchanged.
    Max,
}

impl core::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "speed must be a positive number or `max`, not {s:?}"
            )),
        }
    }
}

/// What to replay and how.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Pace.
    pub speed: Speed,
    /// Start again at the end, until stopped (paced replays only).
    pub looped: bool,
    /// Service patterns to replay (`*` wildcards); empty: every driver channel.
    pub patterns: Vec<String>,
    /// Pace by an input-driven fusion's input counters (see the module documentation).
    pub lockstep: bool,
    /// How long to wait for that fusion, ns.
    pub lockstep_wait_ns: u64,
    /// Before the first sample, wait up to this long (ns) until every channel has a
    /// subscriber (e.g. a recorder that finds channels as they appear).
    pub wait_subscribers_ns: Option<u64>,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            speed: Speed::Factor(1.0),
            looped: false,
            patterns: Vec::new(),
            lockstep: false,
            lockstep_wait_ns: 30_000_000_000,
            wait_subscribers_ns: None,
        }
    }
}

/// Why a replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The PLUS sequence file could not be read.
    #[error("cannot read the sequence file: {0}")]
    Sequence(String),
    /// A channel could not be opened.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// Nothing to replay.
    #[error("{0}")]
    Nothing(String),
    /// The options do not go together.
    #[error("{0}")]
    Usage(String),
    /// The SIGINT/SIGTERM handlers could not be installed (a runtime failure).
    #[error("cannot install the signal handlers: {0}")]
    Signals(String),
    /// No input-driven fusion appeared for a lockstep replay, or it stopped taking frames.
    #[error("{0}")]
    Lockstep(String),
    /// A sample could not be published.
    #[error("cannot publish on {service}: {reason}")]
    Publish {
        /// The channel.
        service: String,
        /// Why.
        reason: String,
    },
}

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplaySummary {
    /// Samples published per service.
    pub published: BTreeMap<String, u64>,
    /// Passes over the recording.
    pub passes: u64,
    /// Wall time, ns.
    pub elapsed_ns: u64,
    /// How the stamps were moved, ns (added to every recorded stamp; paced replays at
    /// speed 1 and max-speed replays).
    pub stamp_shift_ns: i128,
    /// Damage read past in the recording.
    pub problems: Vec<Problem>,
}

/// A replay's progress, about once a second.
#[derive(Debug, Clone, Copy, Default)]
pub struct ReplayProgress {
    /// Samples published so far.
    pub published: u64,
    /// Recorded time covered so far, ns.
    pub recorded_ns: u64,
    /// Passes completed.
    pub passes: u64,
}

enum Out {
    Optical(Publisher<OpticalFrame>),
    Em(Publisher<EmFrame>),
    Imu(Publisher<ImuSample>),
    Truth(Publisher<TruthFrame>),
    Us(FramePublisher<UsFrameHeader>),
}

/// The publishing side of a replay: one publisher per channel, pacing, retiming and the
/// lockstep window.
pub(crate) struct Player<'a> {
    node: &'a Node,
    options: ReplayOptions,
    stop: &'a AtomicBool,
    channels: Vec<(String, Out, u64)>,
    index: BTreeMap<String, usize>,
    lockstep: Option<Lockstep>,
    /// Recorded time -> wall time: `wall0 + (t - rec0) / speed`.
    rec0: u64,
    wall0: u64,
    shift_ns: i128,
    published: u64,
    passes: u64,
    next_progress: u64,
}

struct Lockstep {
    stats: Subscriber<EngineStats>,
    /// Per replay channel: the fusion input it feeds and the input's consumed count at the
    /// start.
    inputs: Vec<Option<(usize, u64)>>,
    consumed: [u64; posebus_shm_schema::MAX_INPUTS],
}

/// A lockstep replay goes as fast as the fusion takes its frames: a pace is meaningless.
fn check_lockstep(options: &ReplayOptions) -> Result<(), ReplayError> {
    if options.lockstep && options.speed != Speed::Max {
        return Err(ReplayError::Usage(
            "--lockstep paces the replay by the fusion's intake: use it with --speed max".into(),
        ));
    }
    Ok(())
}

fn consumed_of(stats: &EngineStats) -> [u64; posebus_shm_schema::MAX_INPUTS] {
    let mut out = [0; posebus_shm_schema::MAX_INPUTS];
    for (slot, input) in out.iter_mut().zip(stats.inputs()) {
        *slot = input.received + input.rejected + input.lost;
    }
    out
}

impl<'a> Player<'a> {
    pub(crate) fn new(node: &'a Node, options: &ReplayOptions, stop: &'a AtomicBool) -> Self {
        Self {
            node,
            options: options.clone(),
            stop,
            channels: Vec::new(),
            index: BTreeMap::new(),
            lockstep: None,
            rec0: 0,
            wall0: 0,
            shift_ns: 0,
            published: 0,
            passes: 0,
            next_progress: 0,
        }
    }

    /// Opens the publisher of `service` (ultrasound frames up to `max_frame_bytes`).
    pub(crate) fn open(
        &mut self,
        service: &str,
        kind: ChannelKind,
        max_frame_bytes: usize,
    ) -> Result<(), ReplayError> {
        let out = match kind {
            ChannelKind::Optical => Out::Optical(Publisher::open(self.node, service)?),
            ChannelKind::Em => Out::Em(Publisher::open(self.node, service)?),
            ChannelKind::Imu => Out::Imu(Publisher::open(self.node, service)?),
            ChannelKind::Truth => Out::Truth(Publisher::open(self.node, service)?),
            ChannelKind::Ultrasound => {
                Out::Us(FramePublisher::open(self.node, service, max_frame_bytes)?)
            }
            _ => return Ok(()),
        };
        self.index.insert(service.to_string(), self.channels.len());
        self.channels.push((service.to_string(), out, 0));
        Ok(())
    }

    /// Waits until every channel has a subscriber, or `timeout_ns` has passed.
    pub(crate) fn wait_subscribers(&self, timeout_ns: u64) {
        let deadline = clock::now_ns() + timeout_ns;
        while clock::now_ns() < deadline && !self.stop.load(Ordering::Relaxed) {
            let all = self.channels.iter().all(|(_, out, _)| {
                let subscribers = match out {
                    Out::Optical(p) => p.subscribers(),
                    Out::Em(p) => p.subscribers(),
                    Out::Imu(p) => p.subscribers(),
                    Out::Truth(p) => p.subscribers(),
                    Out::Us(p) => p.subscribers(),
                };
                subscribers > 0
            });
            if all {
                return;
            }
            let _ = clock::sleep_ns(10_000_000, || self.stop.load(Ordering::Relaxed));
        }
    }

    /// Waits for the input-driven fusion and maps the channels to its inputs.
    pub(crate) fn start_lockstep(&mut self) -> Result<(), ReplayError> {
        let mut stats = Subscriber::<EngineStats>::open(self.node, ENGINE_STATS, 1)?;
        let deadline = clock::now_ns() + self.options.lockstep_wait_ns;
        let latest = loop {
            let mut latest = None;
            while let Ok(Some(s)) = stats.receive() {
                latest = Some(*s);
            }
            match latest {
                Some(s) if s.rt_flags & rt_flags::INPUT_DRIVEN != 0 => break s,
                _ if self.stop.load(Ordering::Relaxed) => {
                    return Err(ReplayError::Lockstep("stopped while waiting".into()));
                }
                _ if clock::now_ns() > deadline => {
                    return Err(ReplayError::Lockstep(
                        "no input-driven fusion (posebus-fusion --deterministic) published its statistics: start it first".into(),
                    ));
                }
                _ => {
                    let _ = clock::sleep_ns(20_000_000, || self.stop.load(Ordering::Relaxed));
                }
            }
        };
        let consumed = consumed_of(&latest);
        let inputs = self
            .channels
            .iter()
            .map(|(service, _, _)| {
                let name = posebus_fusion::truncated_name(service);
                latest
                    .inputs()
                    .iter()
                    .position(|i| i.service == name)
                    .map(|i| (i, consumed[i]))
            })
            .collect();
        self.lockstep = Some(Lockstep {
            stats,
            inputs,
            consumed,
        });
        Ok(())
    }

    /// Sets the time mapping for a pass starting now: the first recorded time `rec0` and
    /// the stamps' newest value (to keep max-speed stamps in the past).
    pub(crate) fn begin_pass(&mut self, rec0: u64, newest_stamp: u64) {
        let now = clock::now_ns();
        self.rec0 = rec0;
        match self.options.speed {
            Speed::Max => {
                self.wall0 = now;
                self.shift_ns = if newest_stamp >= now {
                    // Recorded after this host booted: whole seconds back, into the past.
                    -((((newest_stamp - now) / 1_000_000_000) + 2) as i128 * 1_000_000_000)
                } else {
                    0
                };
            }
            Speed::Factor(_) => {
                // A short lead so the first samples are not late.
                self.wall0 = now + 20_000_000;
                self.shift_ns = self.wall0 as i128 - rec0 as i128;
            }
        }
    }

    fn retime(&self, t_ns: u64) -> u64 {
        if t_ns == 0 {
            return 0;
        }
        let shifted = match self.options.speed {
            Speed::Factor(f) if f != 1.0 => {
                self.wall0 as i128 + ((t_ns as i128 - self.rec0 as i128) as f64 / f) as i128
            }
            _ => t_ns as i128 + self.shift_ns,
        };
        shifted.clamp(1, u64::MAX as i128) as u64
    }

    /// Moves a recorded stamp to now, and marks it replayed: whatever the recording's
    /// devices were, this is not a device watching a patient now.
    fn retime_stamp(&self, stamp: &mut Stamp) {
        stamp.provenance = provenance::REPLAY;
        stamp.t_meas_ns = self.retime(stamp.t_meas_ns);
        stamp.t_arrival_ns = self.retime(stamp.t_arrival_ns).max(stamp.t_meas_ns);
    }

    /// Publishes `sample` on `service` once its receive time `log_time` is due. Returns
    /// `false` when stopped.
    pub(crate) fn play(
        &mut self,
        service: &str,
        log_time: u64,
        mut sample: Sample,
        mut progress: impl FnMut(&ReplayProgress),
    ) -> Result<bool, ReplayError> {
        let Some(&channel) = self.index.get(service) else {
            return Ok(true);
        };
        if let Speed::Factor(f) = self.options.speed {
            let due = self.wall0 + (log_time.saturating_sub(self.rec0) as f64 / f) as u64;
            if clock::sleep_until_ns(due, || self.stop.load(Ordering::Relaxed)).is_err() {
                return Ok(false);
            }
        }
        if self.stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        self.wait_window(channel)?;
        match &mut sample {
            Sample::Optical(f) => self.retime_stamp(&mut f.stamp),
            Sample::Em(f) => self.retime_stamp(&mut f.stamp),
            // The device's own time (`device_time_ns`) stays as the device counted it.
            Sample::Imu(s) => self.retime_stamp(&mut s.stamp),
            Sample::Truth(f) => self.retime_stamp(&mut f.stamp),
            Sample::Us(h, _) => self.retime_stamp(&mut h.stamp),
            _ => return Ok(true),
        }
        let (name, out, sent) = &mut self.channels[channel];
        let result = match (out, &mut sample) {
            (Out::Optical(p), Sample::Optical(f)) => {
                p.publish(f).map(|_| ()).map_err(|e| e.to_string())
            }
            (Out::Em(p), Sample::Em(f)) => p.publish(f).map(|_| ()).map_err(|e| e.to_string()),
            (Out::Imu(p), Sample::Imu(s)) => p.publish(s).map(|_| ()).map_err(|e| e.to_string()),
            (Out::Truth(p), Sample::Truth(f)) => {
                p.publish(f).map(|_| ()).map_err(|e| e.to_string())
            }
            (Out::Us(p), Sample::Us(h, pixels)) => p
                .publish_copy(h, pixels)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            _ => Err("the recorded sample is not of the channel's kind".to_string()),
        };
        result.map_err(|reason| ReplayError::Publish {
            service: name.clone(),
            reason,
        })?;
        *sent += 1;
        self.published += 1;
        let now = clock::now_ns();
        if now >= self.next_progress {
            self.next_progress = now + 1_000_000_000;
            progress(&ReplayProgress {
                published: self.published,
                recorded_ns: log_time.saturating_sub(self.rec0),
                passes: self.passes,
            });
        }
        Ok(true)
    }

    fn refresh(lockstep: &mut Lockstep) {
        while let Ok(Some(s)) = lockstep.stats.receive() {
            lockstep.consumed = consumed_of(&s);
        }
    }

    /// In lockstep, waits until the fusion has taken in all but a window of what was sent.
    fn wait_window(&mut self, channel: usize) -> Result<(), ReplayError> {
        let sent = self.channels[channel].2;
        let Some(lockstep) = self.lockstep.as_mut() else {
            return Ok(());
        };
        let Some((input, base)) = lockstep.inputs[channel] else {
            return Ok(());
        };
        let mut last_change = clock::now_ns();
        let mut last = lockstep.consumed[input];
        while sent >= lockstep.consumed[input].saturating_sub(base) + LOCKSTEP_WINDOW {
            if self.stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            let _ = clock::sleep_ns(100_000, || self.stop.load(Ordering::Relaxed));
            Self::refresh(lockstep);
            if lockstep.consumed[input] != last {
                last = lockstep.consumed[input];
                last_change = clock::now_ns();
            } else if clock::now_ns() > last_change + 10_000_000_000 {
                return Err(ReplayError::Lockstep(
                    "the input-driven fusion took no frame for 10 s: is it still running?".into(),
                ));
            }
        }
        Ok(())
    }

    /// In lockstep, waits until the fusion has taken in everything sent.
    pub(crate) fn drain(&mut self) -> Result<(), ReplayError> {
        let Some(lockstep) = self.lockstep.as_mut() else {
            return Ok(());
        };
        let deadline = clock::now_ns() + 30_000_000_000;
        loop {
            Self::refresh(lockstep);
            let behind = self
                .channels
                .iter()
                .zip(&lockstep.inputs)
                .any(|((_, _, sent), input)| {
                    input.is_some_and(|(i, base)| lockstep.consumed[i].saturating_sub(base) < *sent)
                });
            if !behind || self.stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            if clock::now_ns() > deadline {
                return Err(ReplayError::Lockstep(
                    "the input-driven fusion did not take in the last frames within 30 s".into(),
                ));
            }
            let _ = clock::sleep_ns(1_000_000, || self.stop.load(Ordering::Relaxed));
        }
    }

    pub(crate) fn published(&self) -> BTreeMap<String, u64> {
        self.channels
            .iter()
            .map(|(service, _, sent)| (service.clone(), *sent))
            .collect()
    }

    pub(crate) fn shift_ns(&self) -> i128 {
        self.shift_ns
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.channels.is_empty()
    }
}

struct Plan {
    channels: BTreeMap<String, (ChannelKind, u64, usize)>,
    first_log: u64,
    newest_stamp: u64,
}

fn plan(path: &Path, options: &ReplayOptions) -> Result<(Plan, Vec<Problem>), ReplayError> {
    let mut plan = Plan {
        channels: BTreeMap::new(),
        first_log: u64::MAX,
        newest_stamp: 0,
    };
    let selected = |topic: &str| {
        options.patterns.is_empty() || options.patterns.iter().any(|p| matches(p, topic))
    };
    let report = scan(path, Strictness::Strict, |m| {
        if let Some(kind) = m.channel.kind
            && kind.is_measurement()
            && selected(&m.channel.topic)
            && let Ok(sample) = Sample::from_raw(kind, m.data)
        {
            let entry = plan
                .channels
                .entry(m.channel.topic.clone())
                .or_insert((kind, 0, 0));
            entry.1 += 1;
            if let Sample::Us(_, pixels) = &sample {
                entry.2 = entry.2.max(pixels.len());
            }
            plan.first_log = plan.first_log.min(m.log_time);
            let arrival = match &sample {
                Sample::Optical(f) => f.stamp.t_arrival_ns,
                Sample::Em(f) => f.stamp.t_arrival_ns,
                Sample::Truth(f) => f.stamp.t_arrival_ns,
                Sample::Us(h, _) => h.stamp.t_arrival_ns,
                _ => 0,
            };
            plan.newest_stamp = plan.newest_stamp.max(arrival);
        }
        true
    })?;
    Ok((plan, report.problems))
}

/// Replays an MCAP recording (see the module documentation) until its end (or, looped,
/// until `stop`), calling `progress` about once a second.
///
/// # Errors
/// [`ReplayError`]: an unreadable file or one of another schema version, no driver channel
/// to replay, a channel that cannot be opened (another publisher), or a lockstep fusion
/// that does not appear.
pub fn replay_mcap(
    node: &Node,
    path: &Path,
    options: &ReplayOptions,
    stop: &AtomicBool,
    mut progress: impl FnMut(&ReplayProgress),
) -> Result<ReplaySummary, ReplayError> {
    if options.looped && options.speed == Speed::Max {
        return Err(ReplayError::Usage(
            "--loop needs a paced replay: at --speed max the stamps of a second pass would repeat the first's".into(),
        ));
    }
    check_lockstep(options)?;
    let start = clock::now_ns();
    let (plan, mut problems) = plan(path, options)?;
    if plan.channels.is_empty() {
        return Err(ReplayError::Nothing(format!(
            "{} has no driver channel to replay{}",
            path.display(),
            if options.patterns.is_empty() {
                ""
            } else {
                " matching the patterns"
            }
        )));
    }
    let mut player = Player::new(node, options, stop);
    for (service, (kind, _, max_frame)) in &plan.channels {
        player.open(service, *kind, (*max_frame).max(1))?;
    }
    if let Some(timeout) = options.wait_subscribers_ns {
        player.wait_subscribers(timeout);
    }
    if options.lockstep {
        player.start_lockstep()?;
    }
    let mut passes = 0;
    let mut error = None;
    'passes: loop {
        // Paced passes follow each other: the next starts where the previous ended.
        player.begin_pass(plan.first_log, plan.newest_stamp);
        let report = scan(path, Strictness::Strict, |m| {
            let Some(kind) = m.channel.kind else {
                return true;
            };
            if !plan.channels.contains_key(&m.channel.topic) {
                return true;
            }
            let Ok(sample) = Sample::from_raw(kind, m.data) else {
                return true;
            };
            match player.play(&m.channel.topic, m.log_time, sample, &mut progress) {
                Ok(go_on) => go_on,
                Err(e) => {
                    error = Some(e);
                    false
                }
            }
        })?;
        if passes == 0 {
            problems.extend(report.problems);
        }
        passes += 1;
        player.passes = passes;
        if let Some(e) = error.take() {
            return Err(e);
        }
        if !options.looped || stop.load(Ordering::Relaxed) {
            break 'passes;
        }
    }
    player.drain()?;
    Ok(ReplaySummary {
        published: player.published(),
        passes,
        elapsed_ns: clock::now_ns() - start,
        stamp_shift_ns: player.shift_ns(),
        problems,
    })
}

/// Replays a PLUS sequence file: see [`crate::plus`].
///
/// # Errors
/// [`ReplayError`].
pub fn replay_plus(
    node: &Node,
    path: &Path,
    names: &crate::plus::PlusNames,
    options: &ReplayOptions,
    stop: &AtomicBool,
    mut progress: impl FnMut(&ReplayProgress),
) -> Result<ReplaySummary, ReplayError> {
    if options.looped && options.speed == Speed::Max {
        return Err(ReplayError::Usage("--loop needs a paced replay".into()));
    }
    check_lockstep(options)?;
    let start = clock::now_ns();
    let samples = crate::plus::samples(path, names).map_err(ReplayError::Sequence)?;
    if samples.is_empty() {
        return Err(ReplayError::Nothing(format!(
            "{} has no frame with a timestamp",
            path.display()
        )));
    }
    let mut player = Player::new(node, options, stop);
    let mut opened: BTreeMap<String, ()> = BTreeMap::new();
    let max_frame = samples
        .iter()
        .filter_map(|(_, _, s)| match s {
            Sample::Us(_, p) => Some(p.len()),
            _ => None,
        })
        .max()
        .unwrap_or(1);
    for (service, _, sample) in &samples {
        if opened.insert(service.clone(), ()).is_none() {
            player.open(service, sample.kind(), max_frame)?;
        }
    }
    if player.is_empty() {
        return Err(ReplayError::Nothing("nothing to replay".into()));
    }
    if let Some(timeout) = options.wait_subscribers_ns {
        player.wait_subscribers(timeout);
    }
    if options.lockstep {
        player.start_lockstep()?;
    }
    // The file's times are seconds of its own clock: they are laid on this host's clock
    // ending a second ago (the stamps of the first pass), then paced like a recording.
    let first = samples[0].1;
    let last = samples.last().map(|s| s.1).unwrap_or(first);
    let now = clock::now_ns();
    let base = now.saturating_sub(last - first + 1_000_000_000);
    let mut passes = 0;
    loop {
        player.begin_pass(base, base + (last - first));
        for (service, t, sample) in &samples {
            // Samples are sorted by `t`, but a frame's other stamps may precede `first`
            // (PLUS: an UnfilteredTimestamp later than the Timestamp): shift without
            // underflow.
            let shift = |v: u64| base.saturating_add(v).saturating_sub(first);
            let log_time = shift(*t);
            let mut sample = sample.clone();
            let set = |stamp: &mut Stamp| {
                stamp.provenance = provenance::REPLAY;
                stamp.t_meas_ns = shift(stamp.t_meas_ns);
                stamp.t_arrival_ns = shift(stamp.t_arrival_ns).max(stamp.t_meas_ns);
            };
            match &mut sample {
                Sample::Optical(f) => set(&mut f.stamp),
                Sample::Us(h, _) => set(&mut h.stamp),
                _ => {}
            }
            if !player.play(service, log_time, sample, &mut progress)? {
                break;
            }
        }
        passes += 1;
        player.passes = passes;
        if !options.looped || stop.load(Ordering::Relaxed) {
            break;
        }
    }
    player.drain()?;
    Ok(ReplaySummary {
        published: player.published(),
        passes,
        elapsed_ns: clock::now_ns() - start,
        stamp_shift_ns: player.shift_ns(),
        problems: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speeds_parse() {
        assert_eq!("max".parse::<Speed>(), Ok(Speed::Max));
        assert_eq!("2".parse::<Speed>(), Ok(Speed::Factor(2.0)));
        assert!("0".parse::<Speed>().is_err());
        assert!("fast".parse::<Speed>().is_err());
    }

    #[test]
    fn service_names_are_cut_like_the_fusion_cuts_them() {
        assert_eq!(
            posebus_fusion::truncated_name("posebus/optical/frames").as_str(),
            Some("posebus/optical/frames")
        );
        let long = "posebus/a-very-long-device-name-indeed/frames";
        assert_eq!(
            posebus_fusion::truncated_name(long).as_str().unwrap().len(),
            posebus_shm_schema::NAME_LEN
        );
        assert!(long.ends_with(posebus_fusion::truncated_name(long).as_str().unwrap()));
    }
}
