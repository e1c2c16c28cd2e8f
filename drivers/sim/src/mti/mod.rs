//! Xsens MTi emulation: the simulator plays an MTi on a pseudo-terminal, speaking the Xbus
//! protocol byte for byte, so the real driver (`posebus-imu`) runs unchanged against it.
//!
//! The runner moves bytes between the terminal and the [`device::EmulatedMti`]: it frames
//! what the host sends, paces every byte the device sends at the line's rate (10 bits per
//! byte), garbles what crosses the line while the host's rate differs from the device's,
//! bounds what the device queues (beyond it the device drops samples and reports a data
//! overflow, as a real one does when its line is too slow) and injects the line faults it
//! was asked for (those of the NDI emulator: bit-flip, drop-byte, truncate, silence,
//! hang-up, garbage).

pub mod device;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use posebus_config::{Deployment, Driver, MtiModel};
use posebus_rt::Shutdown;
use posebus_scene::Scene;
use posebus_shm_schema::clock;
use posebus_xbus::frame::Decoder;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use tracing::{info, warn};

use crate::ndi::{EmulatorCounters, Fault, FaultKind, Schedule, corrupt};
use crate::pty::Pty;
use device::{EmulatedMti, MtiClock};

/// Bytes the device queues for the line before it drops samples (an MTi's send buffer).
const MAX_BACKLOG: usize = 4 * 1024;

/// What to emulate, and how.
#[derive(Debug, Clone)]
pub struct MtiOptions {
    /// The model to play.
    pub model: MtiModel,
    /// The deployment device it plays (its tool, rate and error model).
    pub device: String,
    /// The link to the terminal (the driver's `port`).
    pub link: PathBuf,
    /// The device's counters at power-up and its clock's drift.
    pub clock: MtiClock,
    /// Faults to inject on the line.
    pub faults: Vec<Fault>,
    /// Scene time zero, host clock ns (shared with the other simulator threads).
    pub scene_t0_ns: u64,
}

impl MtiOptions {
    /// The options that play deployment device `device` as its `[devices.sim]` says.
    ///
    /// # Errors
    /// When the device is not an emulated MTi of the deployment.
    pub fn of(
        deployment: &Deployment,
        device: &str,
        model: MtiModel,
        scene_t0_ns: u64,
    ) -> anyhow::Result<Self> {
        let d = deployment
            .device(device)
            .with_context(|| format!("no device {device:?} in {}", deployment.origin))?;
        let Driver::Xsens(xsens) = &d.driver else {
            anyhow::bail!("device {device:?} does not have driver = \"xsens\"");
        };
        Ok(Self {
            model,
            device: device.to_string(),
            link: xsens.port.clone(),
            clock: MtiClock {
                counter_start: 0,
                time_start: 0,
                drift_ppm: d.sim.as_ref().map_or(0.0, |s| s.clock_drift_ppm),
            },
            faults: Vec::new(),
            scene_t0_ns,
        })
    }
}

fn byte_time_ns(baud: u32) -> f64 {
    10.0 * 1e9 / f64::from(baud)
}

/// Runs the emulated MTi until `shutdown` or `until_ns`.
///
/// # Errors
/// When the deployment has no such device or scene, or the terminal cannot be opened.
pub fn run(
    deployment: &Deployment,
    options: &MtiOptions,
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
    let baud = match &deployment.devices.iter().find(|d| d.name == options.device) {
        Some(posebus_config::Device {
            driver: Driver::Xsens(xsens),
            ..
        }) => xsens.baud,
        _ => anyhow::bail!("device {:?} is not an Xsens device", options.device),
    };
    if scene.imu_tool(scene_device).is_none() {
        warn!(
            device = options.device,
            "the IMU is on no tool the scene moves: it lies still"
        );
    }
    // A device keeps time whatever the host does (as the NDI emulator).
    let _realtime = posebus_rt::realtime::apply(&posebus_rt::RealtimeRequest {
        fifo_priority: Some(50),
        ..Default::default()
    });
    let start_ns = clock::now_ns();
    let mut device = EmulatedMti::new(
        options.model,
        scene_device,
        baud,
        options.clock,
        start_ns,
        options.scene_t0_ns,
    );
    let schedule = Schedule {
        faults: &options.faults,
        start_ns,
        jumps_made: 0,
    };
    let mut rng = StdRng::seed_from_u64(u64::from(options.clock.counter_start) ^ 0x5eed);
    let mut counters = EmulatorCounters::default();
    serve(
        &options.link,
        &mut device,
        &mut scene,
        &schedule,
        &mut rng,
        &mut counters,
        shutdown,
        until_ns,
    )?;
    let d = device.counters;
    info!(
        messages = d.messages,
        errors = d.errors,
        samples = d.samples,
        overflowed = d.overflowed,
        garbled_bytes = counters.garbled_bytes,
        faulted_messages = counters.faulted_replies,
        hang_ups = counters.hang_ups,
        "emulator stopped"
    );
    Ok(counters)
}

/// Bytes on their way to the host, paced at the device's line rate.
struct Line {
    queue: VecDeque<u8>,
    /// When the byte at the head may go, ns.
    next_byte_ns: u64,
}

#[expect(
    clippy::too_many_arguments,
    reason = "the runner's whole state, passed once"
)]
fn serve(
    link: &std::path::Path,
    device: &mut EmulatedMti,
    scene: &mut Scene,
    schedule: &Schedule<'_>,
    rng: &mut StdRng,
    counters: &mut EmulatorCounters,
    shutdown: &Shutdown,
    until_ns: Option<u64>,
) -> anyhow::Result<()> {
    let mut pty = Some(Pty::open(link).context("opening a pseudo-terminal")?);
    info!(
        link = %link.display(),
        terminal = %pty.as_ref().map(|p| p.slave_path().display().to_string()).unwrap_or_default(),
        "emulating an MTi"
    );
    let mut decoder = Decoder::new();
    let mut line = Line {
        queue: VecDeque::with_capacity(MAX_BACKLOG * 2),
        next_byte_ns: 0,
    };
    let mut buffer = [0u8; 512];
    let mut outgoing = Vec::with_capacity(512);
    let mut next_garbage_ns = 0;
    loop {
        let now = clock::now_ns();
        if shutdown.requested() || until_ns.is_some_and(|end| now >= end) {
            break;
        }
        let active = |kind: FaultKind| schedule.active(kind, now);
        if active(FaultKind::HangUp) {
            if pty.take().is_some() {
                counters.hang_ups += 1;
                line.queue.clear();
                info!("line hung up");
            }
            std::thread::sleep(Duration::from_millis(2));
            // The device keeps sampling into the void.
            outgoing.clear();
            device.due(scene, now, true, &mut outgoing);
            continue;
        }
        let Some(terminal) = pty.as_ref() else {
            pty = Some(Pty::open(link).context("reopening the pseudo-terminal")?);
            info!("line back");
            continue;
        };
        let host_rate = terminal.line_rate().unwrap_or(0);
        let matched = host_rate == device.baud();

        // Receive.
        let received = terminal.read(&mut buffer).context("reading the terminal")?;
        if received > 0 {
            if matched {
                decoder.push(&buffer[..received]);
            } else {
                // At different rates the device sees framing errors, not messages.
                counters.garbled_bytes += received as u64;
            }
        }
        outgoing.clear();
        while let Some(message) = decoder.next_message() {
            counters.commands += 1;
            if active(FaultKind::Silence) {
                continue;
            }
            device.handle(&message, clock::now_ns(), &mut outgoing);
        }
        // What the device sends unasked.
        let line_free = line.queue.len() < MAX_BACKLOG;
        device.due(scene, clock::now_ns(), line_free, &mut outgoing);
        if active(FaultKind::Silence) {
            outgoing.clear();
        }
        if !outgoing.is_empty() {
            corrupt(&mut outgoing, &active, rng, counters);
            if line.queue.is_empty() {
                line.next_byte_ns = clock::now_ns() + byte_time_ns(device.baud()) as u64;
            }
            line.queue.extend(outgoing.iter());
        }
        if active(FaultKind::Garbage) && line.queue.is_empty() && now >= next_garbage_ns {
            let n = rng.random_range(1..40);
            line.queue.extend((0..n).map(|_| rng.random::<u8>()));
            line.next_byte_ns = now;
            next_garbage_ns = now + 20_000_000;
        }

        // Transmit what is due at the line rate (garbage when the rates differ).
        let per_byte = byte_time_ns(device.baud());
        let now = clock::now_ns();
        if !line.queue.is_empty() && now >= line.next_byte_ns {
            let due = 1 + ((now - line.next_byte_ns) as f64 / per_byte) as usize;
            let mut chunk = [0u8; 256];
            let n = due.min(chunk.len()).min(line.queue.len());
            for (slot, byte) in chunk.iter_mut().zip(line.queue.iter()) {
                *slot = if matched { *byte } else { rng.random() };
            }
            match terminal.write(&chunk[..n]) {
                Ok(sent) => {
                    line.queue.drain(..sent);
                    line.next_byte_ns += (sent as f64 * per_byte) as u64;
                }
                Err(e) => warn!("writing the terminal: {e}"),
            }
        }
        // Sleep until the next byte or sample is due (bursts of at most half a millisecond,
        // as from a USB serial adapter), or bytes arrive.
        let wake = if line.queue.is_empty() {
            device.next_due_ns()
        } else {
            line.next_byte_ns.max(now + 100_000)
        };
        let wait = wake.saturating_sub(clock::now_ns()).clamp(20_000, 500_000);
        terminal.wait_readable(Duration::from_nanos(wait));
    }
    Ok(())
}
