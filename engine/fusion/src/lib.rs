//! The posebus fusion process.
//!
//! [`Fusion::build`] opens the input channels of every device the deployment's tools use,
//! one fused-pose channel per tool and the statistics channel, and preallocates everything.
//! [`Fusion::tick`] is the real-time step: drain every input, order the measurements by
//! measurement time, feed each tool's estimator with those taken up to the tick, publish one
//! pose per tool with its status, age and validity, and keep the deadline bookkeeping. Its
//! own code performs no allocation, takes no lock and makes no system call beyond iceoryx2
//! and the clock. One allocation remains per published sample, inside iceoryx2 0.10: its
//! `loan_uninit` boxes a small reference count (`ChunkMutSharedState`) that `send` frees
//! again, so it never accumulates; a counting-allocator test checks exactly that.
//!
//! The per-tick work itself (turn frames into measurements, order them, feed the estimators,
//! fill one pose per tool) is [`FusionCore`], which knows no shared memory: the live process
//! wraps it with its channels, and [`OfflineFusion`] runs the very same code over recorded
//! frames (`posebus fuse-offline`). Besides the fixed-rate loop, the live process has an
//! input-driven mode ([`Fusion::poll_input_driven`], `posebus-fusion --deterministic`) whose
//! ticks follow the measurement stamps ([`input_driven`]): fed by a replay, it publishes
//! the same poses as an offline run over the recording, bit for bit (except the wall-clock
//! `t_publish_ns`).
#![deny(missing_docs)]

pub mod events;
pub mod input_driven;
pub mod queue;

use anyhow::Context as _;
use nalgebra::Vector3;
use posebus_config::{Deployment, DeviceKind, EstimatorKind};
use posebus_math::MAX_MARKERS;
use posebus_math::closed_form::ClosedForm;
use posebus_math::estimator::{EmObservation, Estimate, OpticalObservation, PoseEstimator, Source};
use posebus_math::geometry::{isometry_from_parts, parts_from_isometry};
use posebus_math::tool_filter::{EmAiding, FilterSettings, ToolFilter};
use posebus_math::ukf::ProcessNoise;
use posebus_rt::{RealtimeStatus, Tick};
use posebus_shm_schema::clock;
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, InputStats, MAX_INPUTS, MAX_MARKERS_PER_TOOL, Name,
    OpticalFrame, Pose, STATE_DIM, ToolStats, em_flags, rt_flags, services, status, tool_flags,
};
use posebus_transport::{Node, Publisher, Subscriber};

use crate::events::{Event, EventSink};
use crate::input_driven::InputClock;
use crate::queue::{Measurement, MeasurementQueue, Payload};

const _: () = assert!(
    MAX_MARKERS == MAX_MARKERS_PER_TOOL,
    "engine and schema marker capacities differ"
);

/// Capacity of the measurement queue: a 250 ms stall of every input at its full rate.
pub const QUEUE_CAPACITY: usize = 512;
/// Queue length of each input subscriber.
const INPUT_BUFFER: usize = 64;
/// Records of recently fed measurements kept per tool, to report the arrival time and
/// frame counter of the one an estimate used.
const FED_HISTORY: usize = 16;

enum Port {
    Optical(Subscriber<OpticalFrame>),
    Em(Subscriber<EmFrame>),
}

/// An input channel of the live process.
struct LiveInput {
    port: Port,
    /// Whether a publisher was connected at the previous tick (`None` before the first).
    connected: Option<bool>,
}

impl LiveInput {
    fn publishers(&self) -> usize {
        match &self.port {
            Port::Optical(s) => s.publishers(),
            Port::Em(s) => s.publishers(),
        }
    }

    fn counters(&self) -> posebus_transport::ReceiveCounters {
        match &self.port {
            Port::Optical(s) => *s.counters(),
            Port::Em(s) => *s.counters(),
        }
    }
}

/// What the core keeps of an input.
struct InputBook {
    service: Name,
    service_full: String,
    kind: DeviceKind,
    out_of_order: u64,
    last_t_meas_ns: u64,
}

#[derive(Debug, Clone, Copy, Default)]
struct Fed {
    t_meas_ns: u64,
    t_arrival_ns: u64,
    device_frame: u64,
}

struct Track {
    name: Name,
    optical_input: usize,
    em: Option<(usize, Name)>,
    markers_total: u32,
    estimator: Box<dyn PoseEstimator>,
    out: FusedPose,
    fed: [Fed; FED_HISTORY],
    fed_next: usize,
    /// Newest measurement time fed per stream (optical, EM): older arrivals are out of order.
    fed_until_ns: [u64; 2],
    valid: bool,
}

impl Track {
    fn remember(&mut self, m: &Measurement) {
        self.fed[self.fed_next] = Fed {
            t_meas_ns: m.t_meas_ns,
            t_arrival_ns: m.t_arrival_ns,
            device_frame: m.device_frame,
        };
        self.fed_next = (self.fed_next + 1) % FED_HISTORY;
    }

    fn fed_at(&self, t_meas_ns: u64) -> Fed {
        self.fed
            .iter()
            .copied()
            .find(|f| f.t_meas_ns == t_meas_ns)
            .unwrap_or(Fed {
                t_meas_ns,
                ..Fed::default()
            })
    }
}

/// Where the poses of a tick go: shared memory in the live process, a file offline.
pub trait PoseSink {
    /// Hands over the pose of tool `tool` (its index in the deployment). The sink may set
    /// the fields a publisher owns (`seq`, `t_publish_ns`). Called from the tick: must not
    /// allocate in the live process.
    fn pose(&mut self, tool: usize, pose: &mut FusedPose);
}

/// The per-tick fusion of one deployment, without any I/O: frames in, poses out. The live
/// process ([`Fusion`]) and the offline run ([`OfflineFusion`]) both drive this code.
pub struct FusionCore {
    inputs: Vec<InputBook>,
    tracks: Vec<Track>,
    // Boxed: it is large (a quarter second of every input), and the core moves.
    queue: Box<MeasurementQueue<QUEUE_CAPACITY>>,
    valid_for_ns: u64,
    period_ns: u64,
    events: EventSink,
}

impl FusionCore {
    /// Resolves the deployment's inputs (the devices its tools use, in tool order) and
    /// builds one estimator per tool; preallocates everything a tick uses.
    ///
    /// # Errors
    /// If a tool refers to an unknown device or to a device without poses, a name is too
    /// long, or the deployment needs more inputs than the statistics can hold.
    pub fn new(deployment: &Deployment, events: EventSink) -> anyhow::Result<Self> {
        let mut inputs: Vec<InputBook> = Vec::new();
        let mut input_devices: Vec<&str> = Vec::new();
        let mut input_of = |device: &str| -> anyhow::Result<usize> {
            if let Some(i) = input_devices.iter().position(|d| *d == device) {
                return Ok(i);
            }
            let spec = deployment
                .device(device)
                .context("tool refers to an unknown device")?;
            anyhow::ensure!(
                inputs.len() < MAX_INPUTS,
                "at most {MAX_INPUTS} input devices are supported"
            );
            // The configuration ties tools to optical and EM devices only.
            anyhow::ensure!(
                matches!(spec.kind, DeviceKind::Optical | DeviceKind::Em),
                "device {device} has no poses"
            );
            let service = spec.service();
            inputs.push(InputBook {
                service: truncated_name(&service),
                service_full: service,
                kind: spec.kind,
                out_of_order: 0,
                last_t_meas_ns: 0,
            });
            input_devices.push(&spec.name);
            Ok(inputs.len() - 1)
        };
        let mut tracks = Vec::new();
        for tool in &deployment.tools {
            let optical_input = input_of(&tool.optical_device)?;
            let em = match &tool.em {
                Some(em) => Some((input_of(&em.device)?, Name::new(&em.sensor)?)),
                None => None,
            };
            let geometry: Vec<Vector3<f64>> =
                tool.markers_mm.iter().map(|m| Vector3::from(*m)).collect();
            let estimator = estimator_for(tool, &geometry, &deployment.engine);
            let name = Name::new(&tool.name)?;
            let mut out = FusedPose::EMPTY;
            out.tool = name;
            out.valid_for_ns = deployment.engine.valid_for_ns;
            out.markers_total = geometry.len() as u32;
            tracks.push(Track {
                name,
                optical_input,
                em,
                markers_total: geometry.len() as u32,
                estimator,
                out,
                fed: [Fed::default(); FED_HISTORY],
                fed_next: 0,
                fed_until_ns: [0; 2],
                valid: false,
            });
        }
        Ok(Self {
            inputs,
            tracks,
            queue: Box::new(MeasurementQueue::new()),
            valid_for_ns: deployment.engine.valid_for_ns,
            period_ns: deployment.engine.period_ns,
            events,
        })
    }

    /// The inputs' service names and device kinds, in index order.
    pub fn inputs(&self) -> impl Iterator<Item = (&str, DeviceKind)> {
        self.inputs
            .iter()
            .map(|i| (i.service_full.as_str(), i.kind))
    }

    /// The tool names, in index order.
    pub fn tool_names(&self) -> Vec<String> {
        self.tracks
            .iter()
            .map(|t| t.name.as_str().unwrap_or("?").to_string())
            .collect()
    }

    /// Queues the measurements of the deployment's tools in an optical frame of input
    /// `input`. Allocation-free.
    pub fn ingest_optical(&mut self, input: usize, frame: &OpticalFrame) {
        let (tracks, queue, events) = (&self.tracks, &mut self.queue, &self.events);
        let found = frame
            .tools()
            .iter()
            .filter_map(|tool| optical_measurement(tracks, input, frame, tool));
        enqueue(queue, events, input, found);
        self.note_frame(input, frame.stamp.t_meas_ns);
    }

    /// Queues the measurements of the deployment's coils in an EM frame of input `input`.
    /// Allocation-free.
    pub fn ingest_em(&mut self, input: usize, frame: &EmFrame) {
        let (tracks, queue, events) = (&self.tracks, &mut self.queue, &self.events);
        let found = frame
            .sensors()
            .iter()
            .filter_map(|sensor| em_measurement(tracks, input, frame, sensor));
        enqueue(queue, events, input, found);
        self.note_frame(input, frame.stamp.t_meas_ns);
    }

    fn note_frame(&mut self, input: usize, t_meas_ns: u64) {
        let book = &mut self.inputs[input];
        book.last_t_meas_ns = book.last_t_meas_ns.max(t_meas_ns);
    }

    /// Counts a frame of `input` that was dropped for being out of order.
    pub fn count_out_of_order(&mut self, input: usize) {
        self.inputs[input].out_of_order += 1;
    }

    /// The tick at time `t_ns`: feeds every queued measurement taken up to `t_ns`, in
    /// measurement-time order, then hands one pose per tool to `sink`. Allocation-free.
    pub fn step(&mut self, t_ns: u64, sink: &mut impl PoseSink) {
        while let Some(m) = self.queue.pop_until(t_ns) {
            self.feed(&m);
        }
        for index in 0..self.tracks.len() {
            self.fill_pose(index, t_ns);
            sink.pose(index, &mut self.tracks[index].out);
        }
    }

    fn feed(&mut self, m: &Measurement) {
        let track = &mut self.tracks[m.tool];
        let stream = matches!(m.payload, Payload::Em(_)) as usize;
        if m.t_meas_ns < track.fed_until_ns[stream] {
            self.inputs[m.input].out_of_order += 1;
            return;
        }
        track.fed_until_ns[stream] = m.t_meas_ns;
        track.remember(m);
        match &m.payload {
            Payload::Optical(o) => track.estimator.optical(o),
            Payload::Em(e) => track.estimator.em(e),
        }
    }

    fn fill_pose(&mut self, index: usize, t: u64) {
        let valid_for = self.valid_for_ns;
        let track = &mut self.tracks[index];
        let estimate = track.estimator.estimate(t);
        let fed = estimate
            .map(|e| track.fed_at(e.t_meas_ns))
            .unwrap_or_default();
        let out = &mut track.out;
        out.t_tick_ns = t;
        match estimate {
            None => {
                out.status = status::NOT_INITIALIZED;
                out.valid = 0;
            }
            Some(e) => {
                fill_estimate(out, &e);
                out.t_arrival_ns = fed.t_arrival_ns;
                out.device_frame = fed.device_frame;
                out.measurement_age_ns = t.saturating_sub(e.t_meas_ns);
                let fresh = out.measurement_age_ns <= valid_for;
                out.valid = fresh as u32;
                let flag = |on: bool, bit: u32| if on { bit } else { 0 };
                out.status = source_bit(e.source)
                    | flag(!fresh, status::STALE)
                    | flag(e.outlier_rejected, status::OUTLIER_REJECTED)
                    | flag(e.reset, status::FILTER_RESET);
            }
        }
        out.markers_total = track.markers_total;
        let valid = out.valid == 1;
        if valid != track.valid {
            track.valid = valid;
            self.events.emit(if valid {
                Event::ToolValid { tool: index }
            } else {
                Event::ToolInvalid { tool: index }
            });
        }
    }

    fn tool_stats(&self, slots: &mut [ToolStats]) {
        for (slot, track) in slots.iter_mut().zip(&self.tracks) {
            let c = track.estimator.counters();
            *slot = ToolStats {
                fused: c.fused,
                markers_rejected: c.markers_rejected,
                em_rejected: c.em_rejected,
                too_old: c.too_old,
                replays: c.replays,
                resets: c.resets,
                tool: track.name,
            };
        }
    }
}

/// The live sink: publishes each pose on its tool's channel.
struct Publish<'a> {
    publishers: &'a mut [Publisher<FusedPose>],
    poses_published: &'a mut u64,
    samples_published: &'a mut u64,
}

impl PoseSink for Publish<'_> {
    fn pose(&mut self, tool: usize, pose: &mut FusedPose) {
        *self.samples_published += 1;
        if self.publishers[tool].publish(pose).is_ok() {
            *self.poses_published += 1;
        }
    }
}

/// What [`Fusion::poll_input_driven`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputDrivenPoll {
    /// Frames were received or ticks ran.
    Progressed,
    /// Nothing to do: wait a little and poll again.
    Idle,
    /// Every input that took part has finished and every tick has run.
    Done,
}

/// The fusion engine of one deployment (see the crate documentation).
pub struct Fusion {
    core: FusionCore,
    inputs: Vec<LiveInput>,
    publishers: Vec<Publisher<FusedPose>>,
    stats_publisher: Publisher<EngineStats>,
    stats: EngineStats,
    stats_period_ns: u64,
    next_stats_ns: u64,
    samples_published: u64,
    input_clock: Option<InputClock>,
}

impl Fusion {
    /// Opens every channel and preallocates every buffer of the loop.
    ///
    /// # Errors
    /// If a channel cannot be opened (another fusion process runs, or a process uses another
    /// schema version), or the deployment needs more inputs than the statistics can hold.
    pub fn build(node: &Node, deployment: &Deployment, events: EventSink) -> anyhow::Result<Self> {
        let core = FusionCore::new(deployment, events)?;
        let mut inputs = Vec::new();
        for input in &core.inputs {
            let service = &input.service_full;
            let port = match input.kind {
                DeviceKind::Optical => {
                    Port::Optical(Subscriber::open(node, service, INPUT_BUFFER)?)
                }
                DeviceKind::Em => Port::Em(Subscriber::open(node, service, INPUT_BUFFER)?),
                // FusionCore::new accepts optical and EM devices only.
                DeviceKind::Ultrasound => anyhow::bail!("{service}: a video input cannot be fused"),
            };
            inputs.push(LiveInput {
                port,
                connected: None,
            });
        }
        let mut publishers = Vec::new();
        for tool in &deployment.tools {
            publishers.push(Publisher::open(node, &tool.service())?);
        }
        let mut stats = EngineStats::EMPTY;
        stats.period_ns = deployment.engine.period_ns;
        stats.tool_count = core.tracks.len() as u32;
        stats.input_count = core.inputs.len() as u32;
        for (slot, input) in stats.inputs.iter_mut().zip(&core.inputs) {
            slot.service = input.service;
        }
        Ok(Self {
            core,
            inputs,
            publishers,
            stats_publisher: Publisher::open(node, services::ENGINE_STATS)?,
            stats,
            stats_period_ns: deployment.engine.stats_period_ns,
            next_stats_ns: 0,
            samples_published: 0,
            input_clock: None,
        })
    }

    /// Switches to the input-driven mode: ticks follow the measurement stamps
    /// ([`input_driven`]); drive the loop with [`poll_input_driven`](Self::poll_input_driven)
    /// instead of [`tick`](Self::tick).
    pub fn set_input_driven(&mut self) {
        self.input_clock = Some(InputClock::new(self.core.period_ns, self.inputs.len()));
        self.stats.rt_flags |= rt_flags::INPUT_DRIVEN;
    }

    /// The service names of the inputs, in index order (for logs).
    pub fn input_names(&self) -> Vec<String> {
        self.core
            .inputs
            .iter()
            .map(|i| i.service.as_str().unwrap_or("?").to_string())
            .collect()
    }

    /// The tool names, in index order (for logs).
    pub fn tool_names(&self) -> Vec<String> {
        self.core.tool_names()
    }

    /// Records the real-time setup the loop obtained, for the statistics channel.
    pub fn set_realtime(&mut self, rt: &RealtimeStatus, first_deadline_ns: u64) {
        let s = &mut self.stats;
        s.t_start_ns = first_deadline_ns;
        s.rt_flags &= rt_flags::INPUT_DRIVEN;
        if let Some(cpu) = rt.pinned_cpu {
            s.rt_flags |= rt_flags::PINNED;
            s.cpu = cpu as i32;
        }
        if let Some(priority) = rt.fifo_priority {
            s.rt_flags |= rt_flags::FIFO;
            s.priority = priority;
        }
        if rt.memory_locked {
            s.rt_flags |= rt_flags::MEMORY_LOCKED;
        }
    }

    /// Samples handed to shared memory so far (poses and statistics), counting failed sends.
    pub fn samples_published(&self) -> u64 {
        self.samples_published
    }

    /// The statistics so far.
    pub fn stats(&self) -> &EngineStats {
        &self.stats
    }

    /// One real-time step for `tick` (see the crate documentation). Allocation-free.
    pub fn tick(&mut self, tick: &Tick) {
        let t = tick.deadline_ns;
        for input in 0..self.inputs.len() {
            self.check_connection(input);
            self.drain(input, false);
        }
        self.step(t);
        self.account(tick);
    }

    /// One round of the input-driven mode: drains every input, runs every tick the stamps
    /// allow, and publishes the statistics (with the input counters a replay paces itself
    /// by) when anything happened. Allocation-free like [`tick`](Self::tick).
    ///
    /// # Panics
    /// If [`set_input_driven`](Self::set_input_driven) was not called.
    pub fn poll_input_driven(&mut self) -> InputDrivenPoll {
        let mut received = 0;
        for input in 0..self.inputs.len() {
            // Publisher presence first, then the drain: a publisher gone before a drain
            // that finds nothing has delivered everything.
            let present = self.check_connection(input);
            let clock = self.input_clock.as_mut().expect("input-driven mode");
            clock.set_active(input, present);
            let n = self.drain(input, true);
            received += n;
            let clock = self.input_clock.as_mut().expect("input-driven mode");
            if !present && n == 0 && clock.seen(input) {
                clock.finish(input);
            }
        }
        let mut ticks = 0;
        while let Some(t) = self.input_clock.as_mut().and_then(InputClock::next_tick) {
            self.step(t);
            self.stats.ticks += 1;
            ticks += 1;
        }
        let done = self.input_clock.as_ref().is_some_and(InputClock::done);
        // Idle, the statistics still go out every 100 ms: a replay waiting for this mode
        // (its INPUT_DRIVEN flag) must get to see them.
        let now = clock::now_ns();
        if received > 0 || ticks > 0 || done || now >= self.next_stats_ns {
            self.next_stats_ns = now + self.stats_period_ns.min(100_000_000);
            self.publish_stats();
        }
        if done {
            InputDrivenPoll::Done
        } else if received > 0 || ticks > 0 {
            InputDrivenPoll::Progressed
        } else {
            InputDrivenPoll::Idle
        }
    }

    /// Emits an event when the input's publisher appears or goes; returns whether one is
    /// connected.
    fn check_connection(&mut self, input: usize) -> bool {
        let connected = self.inputs[input].publishers() > 0;
        if Some(connected) != self.inputs[input].connected {
            self.inputs[input].connected = Some(connected);
            self.core.events.emit(if connected {
                Event::InputConnected { input }
            } else {
                Event::InputLost { input }
            });
        }
        connected
    }

    /// Receives every queued frame of `input` into the core; returns how many. In the
    /// input-driven mode, frames older than their predecessor are dropped.
    fn drain(&mut self, input: usize, input_driven: bool) -> u64 {
        let mut count = 0;
        loop {
            let live = &mut self.inputs[input];
            // A receive error (a broken connection) is retried on the next tick.
            let received = match &mut live.port {
                Port::Optical(s) => s.receive().ok().flatten().map(|frame| {
                    let t = frame.stamp.t_meas_ns;
                    if self.in_order(input, t, input_driven) {
                        self.core.ingest_optical(input, &frame);
                    }
                }),
                Port::Em(s) => s.receive().ok().flatten().map(|frame| {
                    let t = frame.stamp.t_meas_ns;
                    if self.in_order(input, t, input_driven) {
                        self.core.ingest_em(input, &frame);
                    }
                }),
            };
            if received.is_none() {
                return count;
            }
            count += 1;
        }
    }

    fn in_order(&mut self, input: usize, t_meas_ns: u64, input_driven: bool) -> bool {
        if !input_driven {
            return true;
        }
        let clock = self.input_clock.as_mut().expect("input-driven mode");
        if clock.observe(input, t_meas_ns) {
            true
        } else {
            self.core.count_out_of_order(input);
            false
        }
    }

    fn step(&mut self, t: u64) {
        let mut sink = Publish {
            publishers: &mut self.publishers,
            poses_published: &mut self.stats.poses_published,
            samples_published: &mut self.samples_published,
        };
        self.core.step(t, &mut sink);
    }

    fn account(&mut self, tick: &Tick) {
        let end = clock::now_ns();
        let s = &mut self.stats;
        let lateness = tick.lateness_ns();
        let compute = end.saturating_sub(tick.woke_ns);
        s.ticks += 1;
        s.skipped_periods += tick.skipped;
        if end > tick.deadline_ns + s.period_ns {
            s.overruns += 1;
        }
        s.lateness_last_ns = lateness;
        s.lateness_max_ns = s.lateness_max_ns.max(lateness);
        s.compute_last_ns = compute;
        s.compute_max_ns = s.compute_max_ns.max(compute);
        s.lateness.record(lateness);
        s.compute.record(compute);
        if end >= self.next_stats_ns {
            self.next_stats_ns = end + self.stats_period_ns;
            self.publish_stats();
        }
    }

    fn publish_stats(&mut self) {
        let s = &mut self.stats;
        for ((slot, live), book) in s.inputs.iter_mut().zip(&self.inputs).zip(&self.core.inputs) {
            let c = live.counters();
            *slot = InputStats {
                received: c.received,
                rejected: c.rejected,
                lost: c.lost,
                restarts: c.restarts,
                out_of_order: book.out_of_order,
                last_t_meas_ns: book.last_t_meas_ns,
                publishers: live.publishers() as u32,
                reserved: 0,
                service: book.service,
            };
        }
        self.core.tool_stats(&mut s.tools);
        // A lost statistics sample is superseded by the next one.
        self.samples_published += 1;
        let _ = self.stats_publisher.publish(s);
    }

    /// A one-line JSON summary of the run so far (for the process's exit).
    pub fn summary_json(&self) -> String {
        let s = &self.stats;
        let q = |h: &posebus_shm_schema::LatencyHistogram, p: f64| h.quantile(p).unwrap_or(0);
        serde_json::json!({
            "process": "fusion",
            "input_driven": s.rt_flags & rt_flags::INPUT_DRIVEN != 0,
            "period_ns": s.period_ns,
            "ticks": s.ticks,
            "skipped_periods": s.skipped_periods,
            "overruns": s.overruns,
            "poses_published": s.poses_published,
            "lateness_ns": {"p50": q(&s.lateness, 0.5), "p90": q(&s.lateness, 0.9), "p99": q(&s.lateness, 0.99), "max": s.lateness_max_ns},
            "compute_ns": {"p50": q(&s.compute, 0.5), "p99": q(&s.compute, 0.99), "max": s.compute_max_ns},
            "inputs": self.inputs.iter().zip(&self.core.inputs).map(|(live, book)| {
                let c = live.counters();
                serde_json::json!({"service": book.service.as_str(), "received": c.received, "rejected": c.rejected, "lost": c.lost, "restarts": c.restarts, "out_of_order": book.out_of_order})
            }).collect::<Vec<_>>(),
            "tools": self.core.tracks.iter().map(|t| {
                let c = t.estimator.counters();
                serde_json::json!({"tool": t.name.as_str(), "fused": c.fused, "markers_rejected": c.markers_rejected, "em_rejected": c.em_rejected, "too_old": c.too_old, "replays": c.replays, "resets": c.resets})
            }).collect::<Vec<_>>(),
        })
        .to_string()
    }
}

/// The fusion of recorded frames, without shared memory: the live process's per-tick code
/// ([`FusionCore`]) on the input-driven schedule ([`input_driven`]). Fed the frames of a
/// recording in their recorded order (per input), it produces exactly the poses the live
/// process produces in its input-driven mode when a replay feeds it the same frames.
///
/// The poses it hands out carry `seq` numbered from 0 per tool (as a fresh publisher
/// numbers them) and `t_publish_ns = t_tick_ns`, the one field that is wall-clock by
/// nature in the live process.
pub struct OfflineFusion {
    core: FusionCore,
    clock: InputClock,
    seq: Vec<u64>,
    frames_dropped: u64,
}

struct Collect<'a, F: FnMut(usize, &FusedPose)> {
    seq: &'a mut [u64],
    out: &'a mut F,
}

impl<F: FnMut(usize, &FusedPose)> PoseSink for Collect<'_, F> {
    fn pose(&mut self, tool: usize, pose: &mut FusedPose) {
        pose.seq = self.seq[tool];
        self.seq[tool] += 1;
        pose.t_publish_ns = pose.t_tick_ns;
        (self.out)(tool, pose);
    }
}

impl OfflineFusion {
    /// The fusion of `deployment`'s tools.
    ///
    /// # Errors
    /// As [`FusionCore::new`].
    pub fn new(deployment: &Deployment) -> anyhow::Result<Self> {
        let core = FusionCore::new(deployment, EventSink::discarding())?;
        let clock = InputClock::new(core.period_ns, core.inputs.len());
        let seq = vec![0; core.tracks.len()];
        Ok(Self {
            core,
            clock,
            seq,
            frames_dropped: 0,
        })
    }

    /// The core (inputs, tools).
    pub fn core(&self) -> &FusionCore {
        &self.core
    }

    /// Declares the inputs that have frames (the others are ignored, as the live process
    /// ignores channels without a publisher). Call before the first frame.
    pub fn set_active(&mut self, input: usize) {
        self.clock.set_active(input, true);
    }

    /// Frames dropped because they were older than their predecessor on the same input.
    pub fn frames_dropped(&self) -> u64 {
        self.frames_dropped
    }

    /// Feeds an optical frame of `input`; `out` receives every pose of the ticks it allows,
    /// with the index of its tool in the deployment.
    pub fn push_optical(
        &mut self,
        input: usize,
        frame: &OpticalFrame,
        mut out: impl FnMut(usize, &FusedPose),
    ) {
        if self.clock.observe(input, frame.stamp.t_meas_ns) {
            self.core.ingest_optical(input, frame);
        } else {
            self.core.count_out_of_order(input);
            self.frames_dropped += 1;
        }
        self.run(&mut out);
    }

    /// Feeds an EM frame of `input`; `out` receives every pose of the ticks it allows, with
    /// the index of its tool.
    pub fn push_em(
        &mut self,
        input: usize,
        frame: &EmFrame,
        mut out: impl FnMut(usize, &FusedPose),
    ) {
        if self.clock.observe(input, frame.stamp.t_meas_ns) {
            self.core.ingest_em(input, frame);
        } else {
            self.core.count_out_of_order(input);
            self.frames_dropped += 1;
        }
        self.run(&mut out);
    }

    /// Ends every input and runs the remaining ticks.
    pub fn finish(&mut self, mut out: impl FnMut(usize, &FusedPose)) {
        for input in 0..self.core.inputs.len() {
            self.clock.finish(input);
        }
        self.run(&mut out);
    }

    fn run<F: FnMut(usize, &FusedPose)>(&mut self, out: &mut F) {
        while let Some(t) = self.clock.next_tick() {
            let mut sink = Collect {
                seq: &mut self.seq,
                out,
            };
            self.core.step(t, &mut sink);
        }
    }
}

/// The estimator the deployment asks for: the UKF (SF when the tool's coil is calibrated,
/// NSF otherwise) or the closed-form fit.
pub fn estimator_for(
    tool: &posebus_config::Tool,
    geometry: &[Vector3<f64>],
    engine: &posebus_config::Engine,
) -> Box<dyn PoseEstimator> {
    match engine.estimator {
        EstimatorKind::ClosedForm => Box::new(ClosedForm::new(geometry, tool.marker_sigma_mm)),
        EstimatorKind::Ukf => Box::new(ToolFilter::new(geometry, filter_settings(tool, engine))),
    }
}

/// The filter settings of a tool.
pub fn filter_settings(
    tool: &posebus_config::Tool,
    engine: &posebus_config::Engine,
) -> FilterSettings {
    let em = tool
        .em
        .as_ref()
        .and_then(|em| em.calibration)
        .map(|cal| EmAiding {
            tool_from_coil: isometry_from_parts(
                &cal.tool_from_coil.position_mm,
                &cal.tool_from_coil.orientation_wxyz,
            ),
            optical_from_em: isometry_from_parts(
                &cal.optical_from_em.position_mm,
                &cal.optical_from_em.orientation_wxyz,
            ),
            sigma_mm: cal.em_sigma_mm,
            sigma_rad: cal.em_sigma_rad,
            calibration_sigma_mm: cal.calibration_sigma_mm,
            calibration_sigma_rad: cal.calibration_sigma_rad,
            discrepancy_tau_s: 1.0,
            distortion_gain: 0.5,
        });
    let mut settings = FilterSettings::new(tool.marker_sigma_mm, em);
    settings.process = ProcessNoise {
        accel_mm_s2: engine.process.accel_mm_s2,
        angular_accel_rad_s2: engine.process.angular_accel_rad_s2,
    };
    settings
}

/// Queues the measurements of one frame; a full queue drops them and reports it.
fn enqueue(
    queue: &mut MeasurementQueue<QUEUE_CAPACITY>,
    events: &EventSink,
    input: usize,
    found: impl Iterator<Item = Measurement>,
) {
    for m in found {
        if queue.insert(m).is_err() {
            events.emit(Event::QueueFull { input });
        }
    }
}

/// The service name in a [`Name`], cut to its last 32 bytes if longer: how the engine's
/// statistics name an input (a replay in lockstep maps its channels to the statistics'
/// inputs with this very function).
pub fn truncated_name(service: &str) -> Name {
    let start = service.len().saturating_sub(posebus_shm_schema::NAME_LEN);
    let start = (start..service.len())
        .find(|&i| service.is_char_boundary(i))
        .unwrap_or(service.len());
    Name::new(&service[start..]).unwrap_or(Name::EMPTY)
}

fn optical_measurement(
    tracks: &[Track],
    input: usize,
    frame: &OpticalFrame,
    tool: &posebus_shm_schema::OpticalTool,
) -> Option<Measurement> {
    let index = tracks
        .iter()
        .position(|t| t.optical_input == input && t.name == tool.name)?;
    let mut markers = [Vector3::zeros(); MAX_MARKERS];
    for (slot, m) in markers.iter_mut().zip(&tool.markers_mm) {
        *slot = Vector3::from(*m);
    }
    let device_pose = (tool.flags & tool_flags::TRANSFORM_VALID != 0).then(|| {
        isometry_from_parts(
            &tool.tracker_from_tool.position_mm,
            &tool.tracker_from_tool.orientation_wxyz,
        )
    });
    let payload = Payload::Optical(OpticalObservation {
        t_meas_ns: frame.stamp.t_meas_ns,
        markers_mm: markers,
        visible: tool.marker_visible,
        device_pose,
    });
    Some(Measurement::of(index, input, &frame.stamp, payload))
}

fn em_measurement(
    tracks: &[Track],
    input: usize,
    frame: &EmFrame,
    sensor: &posebus_shm_schema::EmSensor,
) -> Option<Measurement> {
    if sensor.flags & em_flags::POSE_VALID == 0 {
        return None;
    }
    let index = tracks.iter().position(|t| {
        t.em.is_some_and(|(i, name)| i == input && name == sensor.name)
    })?;
    let pose = &sensor.tracker_from_sensor;
    let payload = Payload::Em(EmObservation {
        t_meas_ns: frame.stamp.t_meas_ns,
        tracker_from_sensor: isometry_from_parts(&pose.position_mm, &pose.orientation_wxyz),
        error_rms_mm: sensor.error_rms_mm,
    });
    Some(Measurement::of(index, input, &frame.stamp, payload))
}

fn source_bit(source: Source) -> u32 {
    match source {
        Source::FullOptical => status::FULL_OPTICAL,
        Source::PartialOptical => status::PARTIAL_OPTICAL,
        Source::EmAided => status::EM_AIDED,
        Source::PredictedOnly => status::PREDICTED_ONLY,
    }
}

fn fill_estimate(out: &mut FusedPose, e: &Estimate) {
    let (position_mm, orientation_wxyz) = parts_from_isometry(&e.tracker_from_tool);
    out.t_pose_ns = e.t_pose_ns;
    out.t_meas_ns = e.t_meas_ns;
    out.tracker_from_tool = Pose {
        position_mm,
        orientation_wxyz,
    };
    out.velocity_mm_s = e.velocity_mm_s.into();
    out.angular_velocity_rad_s = e.angular_velocity_rad_s.into();
    for row in 0..STATE_DIM {
        for col in 0..STATE_DIM {
            out.covariance[row * STATE_DIM + col] = e.covariance[(row, col)];
        }
    }
    out.markers_used = e.markers_used;
    out.em_discrepancy_mm = e.em_discrepancy.0;
    out.em_discrepancy_rad = e.em_discrepancy.1;
}
