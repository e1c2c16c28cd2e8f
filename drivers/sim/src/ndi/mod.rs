//! NDI device emulation: the simulator plays a Polaris, Vega, Lyra or Aurora on a
//! pseudo-terminal, or a Vega or Lyra on a TCP port, speaking the Combined API byte for
//! byte, so the real driver (`posebus-ndi`) runs unchanged against it.
//!
//! The terminal runner moves bytes between the terminal and the [`device::EmulatedDevice`]:
//! it paces every reply at the line's rate (10 bits per byte), switches the rate after the
//! `OKAY` of a `COMM`, garbles what crosses the line while the driver's rate differs from
//! the device's, and injects the faults it was asked for. The TCP runner ([`tcp`]) serves
//! one connection at a time, replies at once, and injects the network's faults.

pub mod device;
pub mod tcp;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::str::FromStr;
use std::time::Duration;

use anyhow::Context as _;
use posebus_config::{Deployment, NdiLink, NdiModel};
use posebus_ndi_capi::Baud;
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use tracing::{info, warn};

use crate::pty::Pty;
use device::{EmulatedDevice, LatePlug};
use posebus_scene::Scene;

/// A fault the emulator injects on the line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// One random bit of every reply flipped.
    BitFlip,
    /// One random byte of every reply dropped.
    DropByte,
    /// Every reply cut off at a random point.
    Truncate,
    /// Commands are received but not answered.
    Silence,
    /// The cable is pulled: the terminal disappears, and comes back (a new one at the same
    /// link) when the fault ends. The device itself keeps running (rate and mode kept).
    HangUp,
    /// Random bytes sent in between replies, unasked.
    Garbage,
    /// TCP: the connection stays open but the device neither reads nor answers (a peer that
    /// vanished without closing: a switch lost power, a cable pulled at the device). New
    /// connections are not served while it lasts; when it ends, the stale one is closed.
    HalfOpen,
    /// At the start, the frame counter jumps forward by the duration's worth of frames
    /// while no time passes (a firmware hiccup); the duration is the size of the jump, not
    /// how long it lasts.
    FrameJump,
}

/// A fault and when it is active: `KIND@START_S+DURATION_S` on the command line (e.g.
/// `bit-flip@5+2`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What goes wrong.
    pub kind: FaultKind,
    /// Start, seconds after the emulator started.
    pub start_s: f64,
    /// Duration, seconds.
    pub duration_s: f64,
}

impl Fault {
    fn active(&self, t_s: f64) -> bool {
        t_s >= self.start_s && t_s < self.start_s + self.duration_s
    }
}

impl FromStr for Fault {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let usage = || format!("{text:?}: expected KIND@START_S+DURATION_S, e.g. bit-flip@5+2");
        let (kind, when) = text.split_once('@').ok_or_else(usage)?;
        let (start, duration) = when.split_once('+').ok_or_else(usage)?;
        let kind = match kind {
            "bit-flip" => FaultKind::BitFlip,
            "drop-byte" => FaultKind::DropByte,
            "truncate" => FaultKind::Truncate,
            "silence" => FaultKind::Silence,
            "hang-up" => FaultKind::HangUp,
            "garbage" => FaultKind::Garbage,
            "frame-jump" => FaultKind::FrameJump,
            "half-open" => FaultKind::HalfOpen,
            other => {
                return Err(format!(
                    "{other:?} is not a fault (bit-flip, drop-byte, truncate, silence, hang-up, \
                     garbage, frame-jump, half-open)"
                ));
            }
        };
        let number = |s: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(usage)
        };
        Ok(Fault {
            kind,
            start_s: number(start)?,
            duration_s: number(duration)?,
        })
    }
}

/// What to emulate, and how.
#[derive(Debug, Clone)]
pub struct EmulatorOptions {
    /// The device model to play.
    pub model: NdiModel,
    /// The deployment device it plays (its tools and noise model).
    pub device: String,
    /// Where the device is reached.
    pub endpoint: Endpoint,
    /// The frame counter's value at start (to exercise the 32-bit wrap).
    pub frame_start: u32,
    /// Faults to inject.
    pub faults: Vec<Fault>,
    /// Wired tools plugged in late: tool name and seconds after start.
    pub late_plugs: Vec<(String, f64)>,
    /// Two wired tools plugged into each other's ports (a swapped cable).
    pub swapped: Option<(String, String)>,
    /// Scene time zero, host clock ns (shared with the other simulator threads).
    pub scene_t0_ns: u64,
}

/// Where an emulated device is reached.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// A pseudo-terminal, through a link at this path (the driver's `port`).
    Terminal(PathBuf),
    /// A TCP port on this host (the driver's `host` and `tcp_port`).
    Listen {
        /// The address or name to bind.
        host: String,
        /// The port.
        port: u16,
    },
}

impl Endpoint {
    /// Where the deployment's driver looks for `ndi`'s device.
    pub fn of(link: &NdiLink) -> Self {
        match link {
            NdiLink::Serial { port, .. } => Endpoint::Terminal(port.clone()),
            NdiLink::Tcp { host, port } => Endpoint::Listen {
                host: host.clone(),
                port: *port,
            },
        }
    }
}

/// The per-run counters the emulator logs when it stops.
#[derive(Debug, Default, Clone, Copy)]
pub struct EmulatorCounters {
    /// Command lines received.
    pub commands: u64,
    /// Bytes received while the driver's line rate differed from the device's (garbled).
    pub garbled_bytes: u64,
    /// Replies corrupted, cut short or withheld by an injected fault.
    pub faulted_replies: u64,
    /// Times the terminal was hung up.
    pub hang_ups: u64,
    /// Streamed frames dropped because the host read too slowly (its unread backlog was
    /// full, as a device's send buffer is).
    pub stream_frames_dropped: u64,
}

/// Bytes of streamed frames the device queues for a serial line before it drops frames (a
/// stream faster than the line rate, or a host that stopped reading).
const MAX_STREAM_BACKLOG: usize = 16 * 1024;

/// Bytes on the way to the driver, paced at the line rate.
struct Transmission {
    queue: VecDeque<u8>,
    /// When the byte at the queue's head may go, ns.
    next_byte_ns: u64,
    switch_to: Option<Baud>,
}

fn byte_time_ns(baud: Baud) -> f64 {
    10.0 * 1e9 / f64::from(baud.bits_per_second())
}

/// Runs the emulated device until `shutdown` or `until_ns`.
///
/// # Errors
/// When the deployment has no such device or scene, or the terminal cannot be opened.
pub fn run(
    deployment: &Deployment,
    options: &EmulatorOptions,
    shutdown: &Shutdown,
    until_ns: Option<u64>,
) -> anyhow::Result<EmulatorCounters> {
    let mut scene = Scene::new(deployment)?;
    let scene_device = scene
        .devices
        .iter()
        .position(|d| d.name == options.device)
        .with_context(|| {
            format!(
                "no device {:?} with a [devices.sim] model in {}",
                options.device, deployment.origin
            )
        })?;
    if scene.devices[scene_device].kind != options.model.kind() {
        anyhow::bail!(
            "device {:?} is not what a {} measures",
            options.device,
            options.model.as_str()
        );
    }
    let late = options
        .late_plugs
        .iter()
        .map(|(name, at_s)| {
            let tool = scene
                .tools
                .iter()
                .position(|t| t.name == *name)
                .with_context(|| format!("--plug {name}: no such tool"))?;
            Ok(LatePlug {
                tool,
                at_ns: (at_s * 1e9) as u64,
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    // A device answers on time whatever the host is doing: the emulator thread runs under
    // SCHED_FIFO when permitted (below the drivers' and the engine's priorities).
    let _realtime = posebus_rt::realtime::apply(&posebus_rt::RealtimeRequest {
        fifo_priority: Some(50),
        ..Default::default()
    });
    let start_ns = clock::now_ns();
    let mut device =
        EmulatedDevice::new(options, deployment, &scene, scene_device, start_ns, late)?;
    let mut schedule = Schedule {
        faults: &options.faults,
        start_ns,
        jumps_made: 0,
    };
    let mut rng = StdRng::seed_from_u64(u64::from(options.frame_start) ^ 0x5eed);
    let mut emulation = Emulation {
        device: &mut device,
        scene: &mut scene,
        rng: &mut rng,
        counters: EmulatorCounters::default(),
    };
    match &options.endpoint {
        Endpoint::Terminal(link) => {
            serve_terminal(
                link,
                &mut emulation,
                &mut schedule,
                options,
                shutdown,
                until_ns,
            )?;
        }
        Endpoint::Listen { host, port } => {
            tcp::serve(
                host,
                *port,
                &mut emulation,
                &mut schedule,
                options,
                shutdown,
                until_ns,
            )?;
        }
    }
    let counters = emulation.counters;
    let d = device.counters;
    info!(
        commands = d.commands,
        errors = d.errors,
        tracking_replies = d.tracking_replies,
        garbled_bytes = counters.garbled_bytes,
        faulted_replies = counters.faulted_replies,
        hang_ups = counters.hang_ups,
        stream_frames_dropped = counters.stream_frames_dropped,
        "emulator stopped"
    );
    Ok(counters)
}

/// The device, its scene and what a runner counts.
struct Emulation<'a> {
    device: &'a mut EmulatedDevice,
    scene: &'a mut Scene,
    rng: &'a mut StdRng,
    counters: EmulatorCounters,
}

/// The faults of a run, by time since the emulator started.
pub(crate) struct Schedule<'a> {
    pub(crate) faults: &'a [Fault],
    pub(crate) start_ns: u64,
    pub(crate) jumps_made: usize,
}

impl Schedule<'_> {
    /// Whether a fault of `kind` is active at `now_ns`.
    pub(crate) fn active(&self, kind: FaultKind, now_ns: u64) -> bool {
        let t_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
        self.faults.iter().any(|f| f.kind == kind && f.active(t_s))
    }

    /// Makes the frame counter jumps whose time has come, each once.
    fn jump_due(&mut self, device: &mut EmulatedDevice, now_ns: u64) {
        let t_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
        let due = self
            .faults
            .iter()
            .filter(|f| f.kind == FaultKind::FrameJump && t_s >= f.start_s)
            .nth(self.jumps_made);
        if let Some(jump) = due {
            self.jumps_made += 1;
            let frames = device.jump_frames(jump.duration_s);
            info!("frame counter jumped forward by {frames} frames");
        }
    }
}

/// Serves the device on a pseudo-terminal whose slave side `link` points to, at the
/// device's line rate.
fn serve_terminal(
    link: &std::path::Path,
    emulation: &mut Emulation<'_>,
    schedule: &mut Schedule<'_>,
    options: &EmulatorOptions,
    shutdown: &Shutdown,
    until_ns: Option<u64>,
) -> anyhow::Result<()> {
    let Emulation {
        device,
        scene,
        rng,
        counters,
    } = emulation;
    let mut pty = Some(Pty::open(link).context("opening a pseudo-terminal")?);
    info!(
        model = options.model.as_str(),
        device = options.device,
        link = %link.display(),
        terminal = %pty.as_ref().map(|p| p.slave_path().display().to_string()).unwrap_or_default(),
        "emulating"
    );
    let mut line = Vec::with_capacity(1200);
    let mut transmission: Option<Transmission> = None;
    // When the first byte of the command being received was read, ns.
    let mut line_started_ns = 0;
    let mut buffer = [0u8; 512];
    let mut next_garbage_ns = 0;
    loop {
        let now = clock::now_ns();
        if shutdown.requested() || until_ns.is_some_and(|end| now >= end) {
            break;
        }
        schedule.jump_due(device, now);
        let active = |kind: FaultKind| schedule.active(kind, now);
        // The cable.
        if active(FaultKind::HangUp) {
            if pty.take().is_some() {
                counters.hang_ups += 1;
                transmission = None;
                line.clear();
                info!("line hung up");
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
            continue;
        }
        let Some(terminal) = pty.as_ref() else {
            pty = Some(Pty::open(link).context("reopening the pseudo-terminal")?);
            info!("line back");
            continue;
        };

        // Receive.
        let received = terminal.read(&mut buffer).context("reading the terminal")?;
        if received > 0 {
            let host_rate = terminal.line_rate().unwrap_or(0);
            if host_rate != device.line.bits_per_second() {
                // At different rates the device sees framing errors, not commands.
                counters.garbled_bytes += received as u64;
                line.clear();
            } else {
                for &byte in &buffer[..received] {
                    if line.is_empty() {
                        line_started_ns = clock::now_ns();
                    }
                    line.push(byte);
                    if byte == b'\r' || line.len() > 1100 {
                        counters.commands += 1;
                        // A pseudo-terminal delivers the host's bytes at once; on a serial
                        // line the command is whole only after its last byte crossed.
                        let whole_ns = line_started_ns
                            + (line.len() as f64 * byte_time_ns(device.line)) as u64;
                        let _ = clock::sleep_until_ns(whole_ns, || shutdown.requested());
                        let mut response = device.respond(scene, &line, clock::now_ns());
                        line.clear();
                        if active(FaultKind::Silence) {
                            counters.faulted_replies += 1;
                            continue;
                        }
                        corrupt(&mut response.bytes, &active, rng, counters);
                        // The first byte is whole on the host's side a byte time after
                        // it started.
                        let queue = transmission.get_or_insert(Transmission {
                            queue: VecDeque::new(),
                            next_byte_ns: clock::now_ns() + byte_time_ns(device.line) as u64,
                            switch_to: None,
                        });
                        queue.queue.extend(response.bytes);
                        if response.switch_to.is_some() {
                            queue.switch_to = response.switch_to;
                        }
                    }
                }
            }
        }

        // What the running streams send, unasked, for a new frame.
        if device.streaming() && !active(FaultKind::Silence) {
            let mut streamed = Vec::new();
            device.stream_due(scene, clock::now_ns(), &mut streamed);
            let backlog = transmission.as_ref().map_or(0, |t| t.queue.len());
            if !streamed.is_empty() && backlog > MAX_STREAM_BACKLOG {
                // The line (or a host that stopped reading) cannot take the stream: the
                // device drops the frame rather than queue without end.
                counters.stream_frames_dropped += 1;
            } else if !streamed.is_empty() {
                corrupt(&mut streamed, &active, rng, counters);
                let queue = transmission.get_or_insert(Transmission {
                    queue: VecDeque::new(),
                    next_byte_ns: clock::now_ns() + byte_time_ns(device.line) as u64,
                    switch_to: None,
                });
                queue.queue.extend(streamed);
            }
        }

        // Unasked garbage on the line.
        if active(FaultKind::Garbage) && transmission.is_none() && now >= next_garbage_ns {
            let n = rng.random_range(1..40);
            let junk: VecDeque<u8> = (0..n).map(|_| rng.random()).collect();
            transmission = Some(Transmission {
                queue: junk,
                next_byte_ns: now,
                switch_to: None,
            });
            next_garbage_ns = now + 20_000_000;
        }

        // Transmit what is due at the line rate.
        if let Some(tx) = transmission.as_mut() {
            let per_byte = byte_time_ns(device.line);
            let now = clock::now_ns();
            let due = if now >= tx.next_byte_ns {
                1 + ((now - tx.next_byte_ns) as f64 / per_byte) as usize
            } else {
                0
            };
            let host_rate = terminal.line_rate().unwrap_or(0);
            let mismatched = host_rate != device.line.bits_per_second();
            let mut sent = 0;
            while sent < due {
                let Some(&byte) = tx.queue.front() else { break };
                // At different rates the host reads garbage.
                let on_wire = if mismatched { rng.random() } else { byte };
                match terminal.write(&[on_wire]) {
                    Ok(1) => {
                        tx.queue.pop_front();
                        sent += 1;
                    }
                    Ok(_) => break,
                    Err(e) => {
                        warn!("writing the terminal: {e}");
                        break;
                    }
                }
            }
            tx.next_byte_ns += (sent as f64 * per_byte) as u64;
            if tx.queue.is_empty() {
                if let Some(baud) = tx.switch_to.take() {
                    device.line = baud;
                    info!(baud = baud.bits_per_second(), "line rate switched");
                }
                transmission = None;
            }
        }
        match &transmission {
            // Bytes leave in bursts of about a millisecond, as from a USB serial adapter.
            Some(tx) => {
                let left_ns = (tx.queue.len() as f64 * byte_time_ns(device.line)) as u64;
                let wait_ns = tx
                    .next_byte_ns
                    .saturating_sub(clock::now_ns())
                    .max(left_ns.min(1_000_000));
                std::thread::sleep(std::time::Duration::from_nanos(
                    wait_ns.clamp(50_000, 1_000_000),
                ));
            }
            None => terminal.wait_readable(idle_wait(device, now, Duration::from_millis(2))),
        }
    }
    Ok(())
}

/// How long a runner may sleep: `limit`, or less when a stream's next frame is due sooner.
fn idle_wait(
    device: &EmulatedDevice,
    now_ns: u64,
    limit: std::time::Duration,
) -> std::time::Duration {
    if !device.streaming() {
        return limit;
    }
    let until_frame = device.next_frame_ns(now_ns).saturating_sub(clock::now_ns());
    limit.min(std::time::Duration::from_nanos(until_frame))
}

/// Applies the line faults active now to one reply.
pub(crate) fn corrupt(
    bytes: &mut Vec<u8>,
    active: &impl Fn(FaultKind) -> bool,
    rng: &mut StdRng,
    counters: &mut EmulatorCounters,
) {
    if bytes.is_empty() {
        return;
    }
    let mut faulted = false;
    if active(FaultKind::BitFlip) {
        let i = rng.random_range(0..bytes.len());
        bytes[i] ^= 1 << rng.random_range(0..8);
        faulted = true;
    }
    if active(FaultKind::DropByte) && bytes.len() > 1 {
        bytes.remove(rng.random_range(0..bytes.len()));
        faulted = true;
    }
    if active(FaultKind::Truncate) && bytes.len() > 1 {
        bytes.truncate(rng.random_range(1..bytes.len()));
        faulted = true;
    }
    if faulted {
        counters.faulted_replies += 1;
    }
}
