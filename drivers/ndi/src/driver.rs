//! The driver process's acquisition loop: connect (with back-off), poll, turn each new
//! device frame into an `OpticalFrame` or `EmFrame`, publish it; on a lost line or a silent
//! device, report it on the health channel and start over with a full re-initialization.
//!
//! Polling is paced by the device's frame clock: after a new frame whose reply is short
//! compared with the frame period, the next poll is sent just before the next frame is due
//! (a poll that finds the same frame again is counted and repeated shortly); with long
//! replies (many tools, a slow line) polls go back to back, which still fetches every frame
//! as long as a reply takes less than a frame period.

use std::time::Duration;

use anyhow::Context as _;
use hdrhistogram::Histogram;
use posebus_config::{Deployment, Device, DeviceKind, Driver, NdiDevice, NdiLink, NdiReply};
use posebus_ndi_capi::bx::{BxHandle, MARKER_MISSING};
use posebus_ndi_capi::rom::ToolDefinition;
use posebus_ndi_capi::tx::TxStatus;
use posebus_ndi_capi::{Baud, HandleStatus, MAX_TOOL_MARKERS, Transform, port_status};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_shm_schema::{
    EmFrame, EmSensor, HealthState, MAX_MARKERS_PER_TOOL, Name, OpticalFrame, OpticalTool, Pose,
    Stamp, em_flags, provenance, tool_flags,
};
use posebus_transport::{HealthReporter, Node, Publisher};
use serde::Serialize;
use tracing::{debug, info, warn};

use crate::pacing::PollPhase;
use crate::session::{Endpoint, Polled, Session, SessionConfig, SessionError, ToolSpec, Tracking};
use posebus_math::frame_clock::{Event, FrameClock};

/// Consecutive failed polls after which the device counts as silent and the session is
/// restarted from scratch.
const MAX_FAILED_POLLS: u32 = 3;
/// Length of a tracking command (`BX:080BXXXX` or `TX:0801XXXX` and CR), bytes.
const COMMAND_BYTES: f64 = 12.0;
/// What a poll may take beyond the quickest one before it says nothing about when it
/// reached the device, ns.
const POLL_SLACK_NS: f64 = 2_000_000.0;
/// Consecutive refused or corrupt replies after which the session is restarted.
const MAX_BAD_REPLIES: u32 = 50;
/// Back-off between connection attempts.
const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// What a run did (printed as JSON on exit with `--summary`).
#[derive(Debug, Default, Clone, Serialize)]
pub struct Summary {
    /// The device.
    pub device: String,
    /// Seconds of streaming.
    pub streaming_s: f64,
    /// Tracking polls answered.
    pub polls: u64,
    /// Polls that found a frame already published.
    pub repeated_frames: u64,
    /// Frames published.
    pub frames_published: u64,
    /// Device frames between published ones that were never fetched.
    pub frames_missed: u64,
    /// Polls whose round trip took longer than two frame periods: the host, the line or the
    /// device stalled (each such stall costs frames).
    pub stalled_polls: u64,
    /// Fetches too slow to tell when the poll reached the device (not used for pacing).
    pub stalled_bounds: u64,
    /// Frames published per second of streaming.
    pub rate_hz: f64,
    /// Replies rejected: bad CRC, malformed, truncated, refused.
    pub rejected_replies: u64,
    /// Tools dropped from a frame because their values were not finite or not a rotation.
    pub rejected_tools: u64,
    /// Polls that got no reply in time.
    pub timeouts: u64,
    /// Sessions started after the first.
    pub reconnects: u64,
    /// Wired tools found after tracking started.
    pub redetections: u64,
    /// Frame clock restarts (counter reset, time jump).
    pub clock_restarts: u64,
    /// Of those, restarts because the device's own clock (BX2 frame times) and its frame
    /// counter disagreed.
    pub clock_disagreements: u64,
    /// Frames that arrived long after they were taken (the host or the link stalled, or
    /// streamed frames queued up while the driver did not read): stamped by their frame
    /// counter, not by their late arrival.
    pub frames_waited: u64,
    /// Median time from a reply's last byte to its frame being published, us.
    pub receive_to_publish_us_p50: f64,
    /// 99th percentile of the same, us.
    pub receive_to_publish_us_p99: f64,
    /// Median reply length, bytes.
    pub reply_bytes_p50: u64,
    /// The line rate of the last session (0 over TCP).
    pub baud: u32,
    /// What the last session was connected to (the port, or `tcp HOST:PORT (ADDRESS)`).
    pub link: String,
}

enum Output {
    Optical(Publisher<OpticalFrame>, Box<OpticalFrame>),
    Em(Publisher<EmFrame>, Box<EmFrame>),
}

/// The driver of one NDI device.
pub struct NdiDriver {
    device: Device,
    session_config: SessionConfig,
    /// The device's name, and its tools', as they go into the frames.
    device_name: Name,
    names: Vec<Name>,
    output: Output,
    health: HealthReporter,
    clock: FrameClock,
    pacing: PollPhase,
    /// The least a poll has taken beyond its bytes' time on the line, ns.
    quickest_overhead_ns: f64,
    last_frame: Option<u64>,
    summary: Summary,
    latency_ns: Histogram<u64>,
    reply_bytes: Histogram<u64>,
    period_ns: f64,
    /// `EMULATED` for a device the deployment has `posebus-sim` emulate, else `LIVE`.
    provenance: u32,
}

/// The health channel name of the driver of `device`.
pub fn process_name(device: &str) -> String {
    format!("ndi-{device}")
}

impl NdiDriver {
    /// Prepares the driver of deployment device `name`: its tools, channel and health.
    ///
    /// # Errors
    /// When the device is not an NDI device of the deployment, a tool definition cannot be
    /// read, or a channel cannot be opened.
    pub fn open(node: &Node, deployment: &Deployment, name: &str) -> anyhow::Result<Self> {
        let device = deployment
            .device(name)
            .with_context(|| format!("no device {name:?} in {}", deployment.origin))?
            .clone();
        let Driver::Ndi(ndi) = &device.driver else {
            anyhow::bail!("device {name:?} does not have driver = \"ndi\"");
        };
        let tools = tools_of(deployment, &device)?;
        let names = tools
            .iter()
            .map(|t| Name::new(&t.name))
            .collect::<Result<_, _>>()
            .context("tool name")?;
        let session_config = session_config(&device, ndi, tools)?;
        let service = device.service();
        let output = match device.kind {
            DeviceKind::Optical => Output::Optical(
                Publisher::open(node, &service)?,
                Box::new(OpticalFrame::EMPTY),
            ),
            DeviceKind::Em => {
                Output::Em(Publisher::open(node, &service)?, Box::new(EmFrame::EMPTY))
            }
            DeviceKind::Ultrasound | DeviceKind::Imu => {
                anyhow::bail!("device {name:?} is not a tracker")
            }
        };
        let health = HealthReporter::open(node, &process_name(name))?;
        let period_ns = 1e9 / device.rate_hz;
        let emulated = device.sim.as_ref().is_some_and(|s| s.emulate.is_some());
        Ok(Self {
            provenance: if emulated {
                provenance::EMULATED
            } else {
                provenance::LIVE
            },
            summary: Summary {
                device: name.to_string(),
                ..Summary::default()
            },
            device,
            session_config,
            device_name: Name::new(name).context("device name")?,
            names,
            output,
            health,
            clock: FrameClock::new(period_ns),
            // Probe a quarter millisecond early while the frame start is not pinned down.
            pacing: PollPhase::new(period_ns, 250_000.0),
            quickest_overhead_ns: f64::INFINITY,
            last_frame: None,
            latency_ns: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds"),
            reply_bytes: Histogram::new_with_bounds(1, 1_000_000, 3).expect("valid bounds"),
            period_ns,
        })
    }

    /// Applies the device's real-time scheduling request to the calling thread (logged when
    /// refused); keep the result alive while running.
    pub fn apply_realtime(&self) -> posebus_rt::realtime::RealtimeSetup {
        match &self.device.driver {
            Driver::Ndi(ndi) => posebus_rt::realtime::apply(&ndi.realtime),
            // `open` accepts NDI devices only.
            Driver::Sim | Driver::Us(_) | Driver::Xsens(_) => {
                posebus_rt::realtime::apply(&Default::default())
            }
        }
    }

    /// Connects, streams and reconnects until `shutdown` or `until_ns`.
    pub fn run(&mut self, shutdown: &Shutdown, until_ns: Option<u64>) -> Summary {
        let mut backoff = BACKOFF_MIN;
        let mut sessions = 0u64;
        let over = |shutdown: &Shutdown| {
            shutdown.requested() || until_ns.is_some_and(|end| clock::now_ns() >= end)
        };
        while !over(shutdown) {
            let state = if sessions == 0 {
                HealthState::Connecting
            } else {
                HealthState::Reconnecting
            };
            self.health
                .set_state(state, &format!("opening {}", self.session_config.endpoint));
            let mut session = match self.connect() {
                Ok(session) => session,
                Err(e) => {
                    warn!("{}: {e}", self.device.name);
                    self.health.counters().errors += 1;
                    let state = if sessions == 0 {
                        HealthState::Connecting
                    } else {
                        HealthState::Reconnecting
                    };
                    self.health.set_state(state, &e.to_string());
                    self.health.tick(clock::now_ns());
                    sleep_unless(shutdown, backoff);
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    continue;
                }
            };
            if sessions > 0 {
                self.summary.reconnects += 1;
                self.health.counters().reconnects += 1;
            }
            sessions += 1;
            backoff = BACKOFF_MIN;
            self.summary.baud = session.link().baud().unwrap_or(0);
            self.summary.link = session.link().describe();
            let line = match session.link().baud() {
                Some(baud) => format!("{baud} baud"),
                None => session.link().describe(),
            };
            // Refusals first: the detail holds 96 characters.
            let detail = if session.refused.is_empty() {
                format!(
                    "{} handles on {line}, BX:{:04X}",
                    session.handles.len(),
                    session.options()
                )
            } else {
                let refused: Vec<&str> = session.refused.iter().map(|(_, w)| w.as_str()).collect();
                format!("refused: {}", refused.join("; "))
            };
            self.health.set_state(HealthState::Streaming, &detail);
            let why = self.stream(&mut session, shutdown, until_ns);
            self.summary.redetections += session.redetections;
            match why {
                None => {
                    session.stop();
                    break;
                }
                Some(reason) => {
                    warn!("{}: {reason}; re-initializing", self.device.name);
                    self.health.counters().errors += 1;
                    self.health.set_state(HealthState::Faulted, &reason);
                }
            }
        }
        self.health
            .set_state(HealthState::Stopping, "shutting down");
        self.finish_summary()
    }

    /// What the run did so far.
    pub fn summary(&self) -> &Summary {
        &self.summary
    }

    /// Opens the device's port and brings the device to tracking (one attempt).
    ///
    /// # Errors
    /// As [`Session::connect`].
    pub fn connect(&self) -> Result<Session, SessionError> {
        Session::connect(&self.session_config)
    }

    /// One poll: asks the device for its newest frame and publishes it if it is new; returns
    /// when to send the next poll. Allocation-free after the session's first replies (a
    /// counting-allocator test in posebus-tests checks it).
    ///
    /// # Errors
    /// As [`Session::poll`]: a corrupt or refused reply ([`SessionError::is_recoverable`]),
    /// a timeout, a lost line.
    pub fn poll_once(&mut self, session: &mut Session) -> Result<u64, SessionError> {
        let byte_time_ns = session.link().byte_time_ns();
        let asked = clock::now_ns();
        let result = session.poll();
        let took = clock::now_ns() - asked;
        // When the command's last byte reached the device.
        let reached_ns = asked + (COMMAND_BYTES * byte_time_ns) as u64;
        if took as f64 > 2.0 * self.period_ns {
            self.summary.stalled_polls += 1;
            debug!(took_ms = took / 1_000_000, "stalled poll");
        }
        let polled = result?;
        self.summary.polls += 1;
        if session.frame_count() == 0 {
            // BX2 with no frame the device had not reported yet: asked a little early.
            self.summary.repeated_frames += 1;
            return Ok(polled.t_last_byte_ns + (self.period_ns / 4.0) as u64);
        }
        let mut next = 0;
        for frame in 0..session.frame_count() {
            next = self.handle(session, frame, &polled, byte_time_ns, reached_ns, took);
        }
        Ok(next)
    }

    /// Polls until stopped (`None`) or until the session must be restarted (`Some(why)`).
    fn stream(
        &mut self,
        session: &mut Session,
        shutdown: &Shutdown,
        until_ns: Option<u64>,
    ) -> Option<String> {
        let started = clock::now_ns();
        let mut failed_polls = 0;
        let mut bad_replies = 0;
        let mut next_poll_ns = 0;
        let result = loop {
            let now = clock::now_ns();
            if shutdown.requested() || until_ns.is_some_and(|end| now >= end) {
                break None;
            }
            self.health.tick(now);
            if next_poll_ns > now {
                std::thread::sleep(Duration::from_nanos(next_poll_ns - now));
            }
            match self.poll_once(session) {
                Ok(next) => {
                    failed_polls = 0;
                    bad_replies = 0;
                    next_poll_ns = next;
                }
                Err(e) if e.is_recoverable() => {
                    self.summary.rejected_replies += 1;
                    self.health.counters().rejected += 1;
                    bad_replies += 1;
                    if bad_replies >= MAX_BAD_REPLIES {
                        break Some(format!("{bad_replies} bad replies in a row, the last: {e}"));
                    }
                }
                Err(SessionError::Link(crate::link::LinkError::Timeout { .. })) => {
                    self.summary.timeouts += 1;
                    failed_polls += 1;
                    if failed_polls >= MAX_FAILED_POLLS {
                        break Some(format!(
                            "the device is silent ({failed_polls} polls unanswered)"
                        ));
                    }
                }
                Err(e) => break Some(e.to_string()),
            }
        };
        self.summary.streaming_s += (clock::now_ns() - started) as f64 * 1e-9;
        result
    }

    /// Publishes frame `index` of the newest reply if it is new; returns when to send the
    /// next poll (0 while the device streams: the next frame is read at once).
    fn handle(
        &mut self,
        session: &Session,
        index: usize,
        polled: &Polled,
        byte_time_ns: f64,
        reached_ns: u64,
        took_ns: u64,
    ) -> u64 {
        let streamed = session.mode() == NdiReply::Stream;
        let tracking = session.frame(index);
        let Some(raw_frame) = frame_number(tracking) else {
            // Nothing enabled reports a frame number: poll again a frame later.
            return polled.t_last_byte_ns + self.period_ns as u64;
        };
        // The reply was complete at its last byte; it left the device a transfer earlier.
        let transfer_ns = (polled.len as f64 * byte_time_ns) as u64;
        let arrival = polled.t_last_byte_ns;
        let sent = arrival.saturating_sub(transfer_ns);
        let filtered = match session.frame_device_time_ns(index) {
            Some(device_ns) => self.clock.filter_timed(raw_frame, device_ns, sent),
            None => self.clock.filter(raw_frame, sent),
        };
        if matches!(filtered.event, Event::Started | Event::Restarted) {
            self.pacing.reset();
        }
        let command_ns = COMMAND_BYTES * byte_time_ns;
        let next_poll = |pacing: &PollPhase, frame: u64| {
            pacing
                .aim(frame)
                .map_or(0, |reach| (reach - command_ns).max(0.0) as u64)
        };
        if self.last_frame == Some(filtered.frame) {
            // Asked a little early: the next frame did not exist yet.
            self.summary.repeated_frames += 1;
            if streamed {
                return 0;
            }
            self.pacing.repeated(filtered.frame, reached_ns);
            return next_poll(&self.pacing, filtered.frame + 1);
        }
        // A poll that took longer than its bytes need was stalled somewhere (often the host
        // between taking the time and writing the command): when it reached the device is
        // unknown, and a wrong upper bound would aim every poll early for a while.
        // The slack is counted from the quickest poll yet, so a device that always takes
        // a while to answer still gives bounds.
        let overhead_ns =
            (took_ns as f64 - (COMMAND_BYTES + polled.len as f64) * byte_time_ns).max(0.0);
        let quickest_ns = self.quickest_overhead_ns.min(overhead_ns);
        self.quickest_overhead_ns = quickest_ns;
        if streamed {
            // No poll: nothing says when the frame was taken but its arrival.
        } else if overhead_ns < quickest_ns + POLL_SLACK_NS {
            self.pacing.fetched(filtered.frame, reached_ns);
        } else {
            self.summary.stalled_bounds += 1;
        }
        if let Some(last) = self.last_frame
            && filtered.frame > last + 1
        {
            self.summary.frames_missed += filtered.frame - last - 1;
            debug!(
                frame = filtered.frame,
                missed = filtered.frame - last - 1,
                "frames missed"
            );
        }
        self.last_frame = Some(filtered.frame);
        let stamp = Stamp {
            seq: 0,
            t_meas_ns: filtered.t_ns.saturating_sub(self.device.latency_ns).max(1),
            t_arrival_ns: arrival,
            t_publish_ns: 0,
            device_frame: filtered.frame,
            provenance: self.provenance,
            reserved: 0,
        };
        let published = self.publish(session, tracking, stamp);
        let done = clock::now_ns();
        if published {
            self.summary.frames_published += 1;
            self.health.counters().published += 1;
            let _ = self.latency_ns.record((done - arrival).max(1));
            let _ = self.reply_bytes.record(polled.len as u64);
        }
        if streamed {
            return 0;
        }
        // The next poll reaches the device just after the next frame exists (at once if
        // that is already past: a long reply). Aimed with the nominal period: the fitted
        // one follows the polls' own timing while the aim converges.
        next_poll(&self.pacing, filtered.frame + 1)
    }

    /// Fills the frame of `tracking` (a frame of the session's newest reply) and publishes
    /// it. Allocation-free.
    fn publish(&mut self, session: &Session, tracking: Tracking<'_>, stamp: Stamp) -> bool {
        let device_name = self.device_name;
        let names = &self.names;
        let tools = &self.session_config.tools;
        // A handle whose tool is not who the deployment says is not published.
        let tool_of = |handle: u8| {
            session
                .handles
                .iter()
                .find(|a| a.handle == handle && !session.is_refused(handle))
                .and_then(|a| a.tool)
        };
        let mut rejected = 0;
        let result = match &mut self.output {
            Output::Optical(publisher, frame) => {
                **frame = OpticalFrame::EMPTY;
                frame.stamp = stamp;
                frame.device = device_name;
                frame.system_status = u32::from(tracking.system_status());
                tracking.for_each_handle(|h| {
                    let Some(t) = tool_of(h.handle) else {
                        return;
                    };
                    let tool = optical_tool(names[t], tools[t].marker_count, h);
                    if tool.validate().is_err() {
                        rejected += 1;
                    } else if (frame.tool_count as usize) < frame.tools.len() {
                        frame.tools[frame.tool_count as usize] = tool;
                        frame.tool_count += 1;
                    }
                });
                publisher.publish(frame)
            }
            Output::Em(publisher, frame) => {
                **frame = EmFrame::EMPTY;
                frame.stamp = stamp;
                frame.device = device_name;
                frame.system_status = u32::from(tracking.system_status());
                tracking.for_each_handle(|h| {
                    let Some(t) = tool_of(h.handle) else {
                        return;
                    };
                    let sensor = em_sensor(names[t], tools[t].five_dof, h);
                    if sensor.validate().is_err() {
                        rejected += 1;
                    } else if (frame.sensor_count as usize) < frame.sensors.len() {
                        frame.sensors[frame.sensor_count as usize] = sensor;
                        frame.sensor_count += 1;
                    }
                });
                publisher.publish(frame)
            }
        };
        self.summary.rejected_tools += rejected;
        self.health.counters().rejected += rejected;
        match result {
            Ok(_) => true,
            Err(e) => {
                warn!("cannot publish a frame: {e}");
                self.health.counters().errors += 1;
                false
            }
        }
    }

    fn finish_summary(&mut self) -> Summary {
        let mut summary = self.summary.clone();
        summary.clock_restarts = self.clock.restarts();
        summary.clock_disagreements = self.clock.disagreements();
        summary.frames_waited = self.clock.waited();
        if summary.streaming_s > 0.0 {
            summary.rate_hz = summary.frames_published as f64 / summary.streaming_s;
        }
        if !self.latency_ns.is_empty() {
            summary.receive_to_publish_us_p50 = self.latency_ns.value_at_quantile(0.5) as f64 / 1e3;
            summary.receive_to_publish_us_p99 =
                self.latency_ns.value_at_quantile(0.99) as f64 / 1e3;
            summary.reply_bytes_p50 = self.reply_bytes.value_at_quantile(0.5);
        }
        info!(
            published = summary.frames_published,
            rate_hz = format_args!("{:.1}", summary.rate_hz),
            rejected = summary.rejected_replies,
            reconnects = summary.reconnects,
            "driver stopped"
        );
        summary
    }
}

fn sleep_unless(shutdown: &Shutdown, duration: Duration) {
    let end = clock::now_ns() + duration.as_nanos() as u64;
    let _ = clock::sleep_until_ns(end, || shutdown.requested());
}

/// The tools (optical) or coils (EM) the deployment expects on `device`, in order.
fn tools_of(deployment: &Deployment, device: &Device) -> anyhow::Result<Vec<ToolSpec>> {
    let mut tools = Vec::new();
    for tool in &deployment.tools {
        match device.kind {
            DeviceKind::Optical if tool.seen_by(&device.name) => {
                let definition = match &tool.rom {
                    Some(path) => {
                        let bytes = std::fs::read(path)
                            .with_context(|| format!("tool definition {}", path.display()))?;
                        Some(
                            ToolDefinition::new(&bytes)
                                .with_context(|| path.display().to_string())?,
                        )
                    }
                    None => None,
                };
                tools.push(ToolSpec {
                    name: tool.name.clone(),
                    marker_count: tool.markers_mm.len(),
                    definition,
                    identity: tool.identity.clone(),
                    five_dof: false,
                });
            }
            DeviceKind::Em => {
                if let Some(em) = tool.em.as_ref().filter(|em| em.device == device.name) {
                    tools.push(ToolSpec {
                        name: em.sensor.clone(),
                        marker_count: 0,
                        definition: None,
                        identity: em.identity.clone(),
                        five_dof: em.five_dof,
                    });
                }
            }
            DeviceKind::Optical | DeviceKind::Ultrasound | DeviceKind::Imu => {}
        }
    }
    Ok(tools)
}

fn session_config(
    device: &Device,
    ndi: &NdiDevice,
    tools: Vec<ToolSpec>,
) -> anyhow::Result<SessionConfig> {
    let endpoint = match &ndi.link {
        NdiLink::Serial { port, baud } => Endpoint::Serial {
            port: port.clone(),
            baud: Baud::from_bits_per_second(*baud)
                .filter(|b| b.host_settable())
                .with_context(|| format!("{baud} baud is not a rate the device and host share"))?,
        },
        NdiLink::Tcp { host, port } => Endpoint::Tcp {
            host: host.clone(),
            port: *port,
        },
    };
    Ok(SessionConfig {
        endpoint,
        kind: device.kind,
        reply: ndi.reply,
        marker_positions: ndi.marker_positions,
        reply_timeout_ns: ndi.reply_timeout_ns,
        tools,
    })
}

/// The device frame number of a reply: the one the first enabled handle reports (a TX
/// handle with a port but no tool reports none).
fn frame_number(tracking: Tracking<'_>) -> Option<u32> {
    match tracking {
        Tracking::Bx(reply) => reply
            .handles
            .iter()
            .find(|h| h.status != HandleStatus::Disabled)
            .map(|h| h.frame_number),
        Tracking::Tx(reply) => reply
            .handles
            .iter()
            .find(|h| matches!(h.status, TxStatus::Valid(_) | TxStatus::Missing))
            .map(|h| h.frame_number),
    }
}

/// A device transform as a schema pose, if its numbers are a pose.
fn pose_of(t: &Transform) -> Option<Pose> {
    let q = t.quaternion.map(f64::from);
    let p = t.translation_mm.map(f64::from);
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(q.iter().chain(&p).all(|v| v.is_finite()) && (norm - 1.0).abs() < 1e-3) {
        return None;
    }
    Some(Pose {
        position_mm: p,
        orientation_wxyz: q.map(|v| v / norm),
    })
}

fn status_flags(port: u32) -> u32 {
    let mut flags = 0;
    if port & port_status::OUT_OF_VOLUME != 0 {
        flags |= tool_flags::OUT_OF_VOLUME;
    }
    if port & port_status::PARTIALLY_IN_VOLUME != 0 {
        flags |= tool_flags::PARTIALLY_OUT_OF_VOLUME;
    }
    flags
}

/// One tool's slot of an optical frame. Marker `i` of the geometry is the `k`-th listed
/// position when it is the `k`-th marker the marker information says was seen; without
/// marker information, the list is used only when it holds every marker.
fn optical_tool(name: Name, marker_count: usize, h: &BxHandle) -> OpticalTool {
    let mut tool = OpticalTool::EMPTY;
    tool.name = name;
    tool.port_handle = u32::from(h.handle);
    tool.port_status = h.port_status;
    tool.marker_count = marker_count.min(MAX_MARKERS_PER_TOOL) as u32;
    tool.flags = status_flags(h.port_status);
    match h.status {
        HandleStatus::Disabled => tool.flags |= tool_flags::DISABLED,
        HandleStatus::Missing => tool.flags |= tool_flags::MISSING,
        HandleStatus::Valid => match h.transform.as_ref().and_then(pose_of) {
            Some(pose) => {
                tool.tracker_from_tool = pose;
                tool.rms_error_mm = h.transform.map_or(0.0, |t| f64::from(t.rms_error_mm));
                tool.flags |= tool_flags::TRANSFORM_VALID;
            }
            // Numbers that are not a pose: as if missing (the validation counts nothing here,
            // the markers may still be good).
            None => tool.flags |= tool_flags::MISSING,
        },
    }
    let Some(markers) = &h.markers else {
        return tool;
    };
    let listed = usize::from(markers.count);
    // The geometry's markers the listed positions belong to, in list order.
    let mut seen = [0usize; MAX_TOOL_MARKERS];
    let mut seen_count = 0;
    match &h.marker_info {
        Some(info) => {
            for i in (0..marker_count.min(info.status.len()))
                .filter(|&i| info.status[i] != MARKER_MISSING)
            {
                seen[seen_count] = i;
                seen_count += 1;
            }
        }
        None if listed == marker_count && marker_count <= MAX_TOOL_MARKERS => {
            for (i, slot) in seen.iter_mut().enumerate().take(marker_count) {
                *slot = i;
            }
            seen_count = marker_count;
        }
        None => {}
    }
    if seen_count != listed {
        // The lists disagree: the positions cannot be attributed to markers.
        return tool;
    }
    for (k, &i) in seen[..seen_count].iter().enumerate() {
        if i >= MAX_MARKERS_PER_TOOL {
            continue;
        }
        let p = markers.positions_mm[k].map(f64::from);
        if !p.iter().all(|v| v.is_finite()) {
            continue;
        }
        tool.markers_mm[i] = p;
        tool.marker_visible |= 1 << i;
        if markers.out_of_volume & (1 << k) != 0 {
            tool.marker_out_of_volume |= 1 << i;
        }
    }
    tool
}

/// One coil's slot of an EM frame; a 5-DoF coil (as the deployment declares it) says so.
fn em_sensor(name: Name, five_dof: bool, h: &BxHandle) -> EmSensor {
    let (status, transform, port) = (h.status, h.transform, h.port_status);
    let mut sensor = EmSensor::EMPTY;
    sensor.name = name;
    sensor.port_handle = u32::from(h.handle);
    sensor.port_status = port;
    let mut flags = 0;
    if port & port_status::OUT_OF_VOLUME != 0 {
        flags |= em_flags::OUT_OF_VOLUME;
    }
    if port & port_status::PARTIALLY_IN_VOLUME != 0 {
        flags |= em_flags::PARTIALLY_OUT_OF_VOLUME;
    }
    match (status, transform.as_ref().and_then(pose_of)) {
        (HandleStatus::Valid, Some(pose)) => {
            sensor.tracker_from_sensor = pose;
            sensor.error_rms_mm = transform.map_or(0.0, |t| f64::from(t.rms_error_mm));
            flags |= em_flags::POSE_VALID;
        }
        (HandleStatus::Disabled, _) => flags |= em_flags::DISABLED,
        _ => flags |= em_flags::MISSING,
    }
    if five_dof {
        flags |= em_flags::FIVE_DOF;
    }
    sensor.flags = flags;
    sensor
}
