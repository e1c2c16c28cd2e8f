//! The device on a TCP port, as a Polaris Vega or Lyra serves its Combined API on Ethernet
//! (port 8765): the same commands and replies as on a serial line, no line rate (a `COMM`
//! is answered and changes nothing), replies sent whole as soon as they are made.
//!
//! One connection is served at a time; a second one waits in the listen queue until the
//! first closes. The network's faults: `hang-up` closes the connection and closes every new
//! one at once while it lasts; `half-open` keeps the connection but neither reads nor
//! answers, and closes it when the fault ends; `silence`, `bit-flip`, `drop-byte`,
//! `truncate` and `garbage` act on the replies as on a serial line. A host that reads a
//! stream too slowly (stopped, stalled) gets what the socket and a bounded backlog hold;
//! later frames are dropped until it catches up.

use std::io::{self, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::time::Duration;

use anyhow::Context as _;
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use rand::RngExt;
use tracing::{debug, info, warn};

use super::{Emulation, EmulatorOptions, FaultKind, Schedule, corrupt};

/// Longest command line accepted before it is answered as it is (a `PVWR` is 145 bytes).
const MAX_COMMAND: usize = 1100;

/// Bytes the device holds for a host that reads too slowly (beyond what the socket took):
/// a streamed frame that would go past it is dropped, as a device with a bounded send buffer
/// drops frames; the frame counter shows the host the gap.
const MAX_BACKLOG: usize = 64 * 1024;

/// The connection being served.
struct Client {
    stream: TcpStream,
    /// The command being received.
    line: Vec<u8>,
    /// Reply bytes the socket has not taken yet.
    outgoing: Vec<u8>,
}

/// Serves the device on `host:port` until `shutdown` or `until_ns`.
///
/// # Errors
/// When the port cannot be bound (in use, an address of another host).
pub(super) fn serve(
    host: &str,
    port: u16,
    emulation: &mut Emulation<'_>,
    schedule: &mut Schedule<'_>,
    options: &EmulatorOptions,
    shutdown: &Shutdown,
    until_ns: Option<u64>,
) -> anyhow::Result<()> {
    let listener =
        TcpListener::bind((host, port)).with_context(|| format!("listening on {host}:{port}"))?;
    listener
        .set_nonblocking(true)
        .context("a non-blocking listener")?;
    info!(
        model = options.model.as_str(),
        device = options.device,
        listen = %listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        "emulating"
    );
    let mut client: Option<Client> = None;
    let mut buffer = [0u8; 2048];
    let mut next_garbage_ns = 0;
    let mut hung_up = false;
    let mut half_open = false;
    loop {
        let now = clock::now_ns();
        if shutdown.requested() || until_ns.is_some_and(|end| now >= end) {
            break;
        }
        schedule.jump_due(emulation.device, now);
        let active = |kind: FaultKind| schedule.active(kind, now);

        // The network.
        if active(FaultKind::HangUp) {
            if !hung_up {
                hung_up = true;
                emulation.counters.hang_ups += 1;
                if client.take().is_some() {
                    emulation.device.connection_closed();
                    info!("connection closed by the device");
                }
            }
            // New connections are closed as soon as they are made.
            while let Ok((stream, _)) = listener.accept() {
                drop(stream);
            }
            wait_readable(&listener, None, Duration::from_millis(5));
            continue;
        }
        hung_up = false;
        if active(FaultKind::HalfOpen) {
            if !half_open {
                half_open = true;
                info!("connection half-open: nothing read or answered");
            }
            wait_readable(&listener, None, Duration::from_millis(5));
            continue;
        }
        if half_open {
            half_open = false;
            if client.take().is_some() {
                emulation.device.connection_closed();
                info!("the half-open connection is closed");
            }
        }

        if client.is_none() {
            match listener.accept() {
                Ok((stream, peer)) => match accept(stream) {
                    Ok(accepted) => {
                        info!(%peer, "connection");
                        client = Some(accepted);
                    }
                    Err(e) => warn!(%peer, "cannot serve the connection: {e}"),
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                Err(e) => warn!("accepting a connection: {e}"),
            }
        }
        let Some(served) = client.as_mut() else {
            wait_readable(&listener, None, Duration::from_millis(5));
            continue;
        };

        // Receive and answer.
        let mut closed = false;
        match served.stream.read(&mut buffer) {
            Ok(0) => closed = true,
            Ok(n) => {
                for &byte in &buffer[..n] {
                    served.line.push(byte);
                    if byte != b'\r' && served.line.len() <= MAX_COMMAND {
                        continue;
                    }
                    let mut response =
                        emulation
                            .device
                            .respond(emulation.scene, &served.line, clock::now_ns());
                    served.line.clear();
                    if active(FaultKind::Silence) {
                        emulation.counters.faulted_replies += 1;
                        continue;
                    }
                    corrupt(
                        &mut response.bytes,
                        &active,
                        emulation.rng,
                        &mut emulation.counters,
                    );
                    served.outgoing.extend_from_slice(&response.bytes);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                debug!("reading the connection: {e}");
                closed = true;
            }
        }

        // What the running streams send, unasked, for a new frame.
        if emulation.device.streaming() && !active(FaultKind::Silence) {
            let start = served.outgoing.len();
            let backlog_full = start > MAX_BACKLOG;
            emulation
                .device
                .stream_due(emulation.scene, clock::now_ns(), &mut served.outgoing);
            if served.outgoing.len() > start && backlog_full {
                served.outgoing.truncate(start);
                emulation.counters.stream_frames_dropped += 1;
            } else if served.outgoing.len() > start {
                let mut streamed = served.outgoing.split_off(start);
                corrupt(
                    &mut streamed,
                    &active,
                    emulation.rng,
                    &mut emulation.counters,
                );
                served.outgoing.extend_from_slice(&streamed);
            }
        }

        // Unasked garbage between replies.
        if active(FaultKind::Garbage) && served.outgoing.is_empty() && now >= next_garbage_ns {
            let n = emulation.rng.random_range(1..40);
            served
                .outgoing
                .extend((0..n).map(|_| emulation.rng.random::<u8>()));
            next_garbage_ns = now + 20_000_000;
        }

        // Send what the socket takes.
        while !closed && !served.outgoing.is_empty() {
            match served.stream.write(&served.outgoing) {
                Ok(0) => closed = true,
                Ok(n) => {
                    served.outgoing.drain(..n);
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    debug!("writing the connection: {e}");
                    closed = true;
                }
            }
        }
        if closed {
            info!("connection closed by the host");
            emulation.device.connection_closed();
            client = None;
            continue;
        }
        let waiting_to_send = !served.outgoing.is_empty();
        if waiting_to_send {
            std::thread::sleep(std::time::Duration::from_micros(200));
        } else {
            let wait = super::idle_wait(emulation.device, now, Duration::from_millis(2));
            wait_readable(&listener, Some(&served.stream), wait);
        }
    }
    Ok(())
}

/// Readies an accepted connection: non-blocking, `TCP_NODELAY` as on the device.
fn accept(stream: TcpStream) -> io::Result<Client> {
    stream.set_nonblocking(true)?;
    stream.set_nodelay(true)?;
    Ok(Client {
        stream,
        line: Vec::with_capacity(MAX_COMMAND + 1),
        outgoing: Vec::with_capacity(4096),
    })
}

/// Waits up to `timeout` for a connection to accept or bytes to read.
fn wait_readable(listener: &TcpListener, stream: Option<&TcpStream>, timeout: Duration) {
    crate::pty::wait_readable(
        &[listener.as_raw_fd(), stream.map_or(-1, AsRawFd::as_raw_fd)],
        timeout,
    );
}
