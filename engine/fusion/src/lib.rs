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
#![deny(missing_docs)]

pub mod events;
pub mod queue;

use anyhow::Context as _;
use nalgebra::Vector3;
use posebus_config::{Deployment, DeviceKind, EstimatorKind};
use posebus_engine::MAX_MARKERS;
use posebus_engine::closed_form::ClosedForm;
use posebus_engine::estimator::{
    EmObservation, Estimate, OpticalObservation, PoseEstimator, Source,
};
use posebus_engine::geometry::{isometry_from_parts, parts_from_isometry};
use posebus_engine::tool_filter::{EmAiding, FilterSettings, ToolFilter};
use posebus_engine::ukf::ProcessNoise;
use posebus_rt::{RealtimeStatus, Tick, clock};
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, InputStats, MAX_INPUTS, MAX_MARKERS_PER_TOOL, Name,
    OpticalFrame, Pose, STATE_DIM, ToolStats, em_flags, rt_flags, services, status, tool_flags,
};
use posebus_transport::{Node, Publisher, Subscriber};

use crate::events::{Event, EventSink};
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

struct Input {
    port: Port,
    service: Name,
    out_of_order: u64,
    last_t_meas_ns: u64,
    /// Whether a publisher was connected at the previous tick (`None` before the first).
    connected: Option<bool>,
}

impl Input {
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
    publisher: Publisher<FusedPose>,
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

/// The fusion engine of one deployment (see the crate documentation).
pub struct Fusion {
    inputs: Vec<Input>,
    tracks: Vec<Track>,
    queue: MeasurementQueue<QUEUE_CAPACITY>,
    stats_publisher: Publisher<EngineStats>,
    stats: EngineStats,
    stats_period_ns: u64,
    next_stats_ns: u64,
    valid_for_ns: u64,
    events: EventSink,
    samples_published: u64,
}

impl Fusion {
    /// Opens every channel and preallocates every buffer of the loop.
    ///
    /// # Errors
    /// If a channel cannot be opened (another fusion process runs, or a process uses another
    /// schema version), or the deployment needs more inputs than the statistics can hold.
    pub fn build(node: &Node, deployment: &Deployment, events: EventSink) -> anyhow::Result<Self> {
        let mut inputs: Vec<Input> = Vec::new();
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
            let service = spec.service();
            let port = match spec.kind {
                DeviceKind::Optical => {
                    Port::Optical(Subscriber::open(node, &service, INPUT_BUFFER)?)
                }
                DeviceKind::Em => Port::Em(Subscriber::open(node, &service, INPUT_BUFFER)?),
                // The configuration ties tools to optical and EM devices only.
                DeviceKind::Ultrasound => anyhow::bail!("device {device} has no poses"),
            };
            inputs.push(Input {
                port,
                service: truncated_name(&service),
                out_of_order: 0,
                last_t_meas_ns: 0,
                connected: None,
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
                publisher: Publisher::open(node, &tool.service())?,
                out,
                fed: [Fed::default(); FED_HISTORY],
                fed_next: 0,
                fed_until_ns: [0; 2],
                valid: false,
            });
        }
        let mut stats = EngineStats::EMPTY;
        stats.period_ns = deployment.engine.period_ns;
        stats.tool_count = tracks.len() as u32;
        stats.input_count = inputs.len() as u32;
        for (slot, input) in stats.inputs.iter_mut().zip(&inputs) {
            slot.service = input.service;
        }
        Ok(Self {
            inputs,
            tracks,
            queue: MeasurementQueue::new(),
            stats_publisher: Publisher::open(node, services::ENGINE_STATS)?,
            stats,
            stats_period_ns: deployment.engine.stats_period_ns,
            next_stats_ns: 0,
            valid_for_ns: deployment.engine.valid_for_ns,
            events,
            samples_published: 0,
        })
    }

    /// The service names of the inputs, in index order (for logs).
    pub fn input_names(&self) -> Vec<String> {
        self.inputs
            .iter()
            .map(|i| i.service.as_str().unwrap_or("?").to_string())
            .collect()
    }

    /// The tool names, in index order (for logs).
    pub fn tool_names(&self) -> Vec<String> {
        self.tracks
            .iter()
            .map(|t| t.name.as_str().unwrap_or("?").to_string())
            .collect()
    }

    /// Records the real-time setup the loop obtained, for the statistics channel.
    pub fn set_realtime(&mut self, rt: &RealtimeStatus, first_deadline_ns: u64) {
        let s = &mut self.stats;
        s.t_start_ns = first_deadline_ns;
        s.rt_flags = 0;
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
        self.drain_inputs();
        while let Some(m) = self.queue.pop_until(t) {
            self.feed(&m);
        }
        for index in 0..self.tracks.len() {
            self.publish_pose(index, t);
        }
        self.account(tick);
    }

    fn drain_inputs(&mut self) {
        for input_index in 0..self.inputs.len() {
            let connected = self.inputs[input_index].publishers() > 0;
            if Some(connected) != self.inputs[input_index].connected {
                self.inputs[input_index].connected = Some(connected);
                self.events.emit(if connected {
                    Event::InputConnected { input: input_index }
                } else {
                    Event::InputLost { input: input_index }
                });
            }
            loop {
                let input = &mut self.inputs[input_index];
                // A receive error (a broken connection) is retried on the next tick.
                let (tracks, queue, events) = (&self.tracks, &mut self.queue, &self.events);
                let received = match &mut input.port {
                    Port::Optical(s) => s.receive().ok().flatten().map(|frame| {
                        let found = frame.tools().iter().filter_map(|tool| {
                            optical_measurement(tracks, input_index, &frame, tool)
                        });
                        enqueue(queue, events, input_index, found);
                        frame.stamp.t_meas_ns
                    }),
                    Port::Em(s) => s.receive().ok().flatten().map(|frame| {
                        let found = frame.sensors().iter().filter_map(|sensor| {
                            em_measurement(tracks, input_index, &frame, sensor)
                        });
                        enqueue(queue, events, input_index, found);
                        frame.stamp.t_meas_ns
                    }),
                };
                let Some(t_meas) = received else {
                    break;
                };
                input.last_t_meas_ns = input.last_t_meas_ns.max(t_meas);
            }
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

    fn publish_pose(&mut self, index: usize, t: u64) {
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
        self.samples_published += 1;
        if track.publisher.publish(out).is_ok() {
            self.stats.poses_published += 1;
        }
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
            for (slot, input) in s.inputs.iter_mut().zip(&self.inputs) {
                let c = input.counters();
                *slot = InputStats {
                    received: c.received,
                    rejected: c.rejected,
                    lost: c.lost,
                    restarts: c.restarts,
                    out_of_order: input.out_of_order,
                    last_t_meas_ns: input.last_t_meas_ns,
                    publishers: input.publishers() as u32,
                    reserved: 0,
                    service: input.service,
                };
            }
            for (slot, track) in s.tools.iter_mut().zip(&self.tracks) {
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
            // A lost statistics sample is superseded by the next one.
            self.samples_published += 1;
            let _ = self.stats_publisher.publish(s);
        }
    }

    /// A one-line JSON summary of the run so far (for the process's exit).
    pub fn summary_json(&self) -> String {
        let s = &self.stats;
        let q = |h: &posebus_shm_schema::LatencyHistogram, p: f64| h.quantile(p).unwrap_or(0);
        serde_json::json!({
            "process": "fusion",
            "period_ns": s.period_ns,
            "ticks": s.ticks,
            "skipped_periods": s.skipped_periods,
            "overruns": s.overruns,
            "poses_published": s.poses_published,
            "lateness_ns": {"p50": q(&s.lateness, 0.5), "p90": q(&s.lateness, 0.9), "p99": q(&s.lateness, 0.99), "max": s.lateness_max_ns},
            "compute_ns": {"p50": q(&s.compute, 0.5), "p99": q(&s.compute, 0.99), "max": s.compute_max_ns},
            "inputs": self.inputs.iter().map(|i| {
                let c = i.counters();
                serde_json::json!({"service": i.service.as_str(), "received": c.received, "rejected": c.rejected, "lost": c.lost, "restarts": c.restarts, "out_of_order": i.out_of_order})
            }).collect::<Vec<_>>(),
            "tools": self.tracks.iter().map(|t| {
                let c = t.estimator.counters();
                serde_json::json!({"tool": t.name.as_str(), "fused": c.fused, "markers_rejected": c.markers_rejected, "em_rejected": c.em_rejected, "too_old": c.too_old, "replays": c.replays, "resets": c.resets})
            }).collect::<Vec<_>>(),
        })
        .to_string()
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

/// The service name in a [`Name`], cut to its last 32 bytes if longer (statistics only).
fn truncated_name(service: &str) -> Name {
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
