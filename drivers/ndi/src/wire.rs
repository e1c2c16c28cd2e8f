//! The byte streams a [`Link`](crate::link::Link) runs over: a serial line (Polaris
//! Spectra/Vicra, Aurora, a Vega's serial port) or a TCP connection (Polaris Vega and Lyra
//! on Ethernet, port 8765; or any of them behind a serial-to-Ethernet adapter). The link's
//! framing, deadlines and resynchronization are the same above both.

use std::io::{self, Read, Write};
use std::net::{Shutdown as SocketShutdown, SocketAddr, TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serialport::{ClearBuffer, SerialPort, TTYPort};

use crate::link::LinkError;

/// How long one connection attempt to one address may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
/// How long a command's write may block (a peer that stopped reading).
const WRITE_TIMEOUT: Duration = Duration::from_secs(1);

/// A byte stream to a device.
pub trait Wire: Send {
    /// Writes all of `bytes`.
    ///
    /// # Errors
    /// The stream's error (the line or connection is lost).
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;

    /// Reads what is there, waiting at most `wait`; `Ok(0)` when nothing came in that time.
    ///
    /// # Errors
    /// The stream's error; the end of the stream (the device closed the connection, the
    /// port went away) is `UnexpectedEof`.
    fn read_some(&mut self, buffer: &mut [u8], wait: Duration) -> io::Result<usize>;

    /// Drops what has been received and not read.
    fn clear_input(&mut self);

    /// The line rate, bits per second; `None` for a stream without one (TCP).
    fn baud(&self) -> Option<u32>;

    /// Changes the line rate (serial lines only).
    ///
    /// # Errors
    /// [`LinkError::Settings`].
    fn set_baud(&mut self, baud: u32) -> Result<(), LinkError>;

    /// Sends a serial break of `duration`; false where there is no such thing (a TCP
    /// connection, a pseudo-terminal).
    fn send_break(&mut self, duration: Duration) -> bool;

    /// What the stream is connected to, for logs and health (`/dev/ttyUSB0`,
    /// `tcp P9-12345.local:8765 (192.168.1.20:8765)`).
    fn describe(&self) -> String;
}

/// A serial port (or the pseudo-terminal an emulator makes).
pub struct SerialWire {
    port: TTYPort,
    path: PathBuf,
    baud: u32,
}

impl SerialWire {
    /// Opens `path` at `baud`, 8N1, no flow control, exclusive.
    ///
    /// # Errors
    /// [`LinkError::Open`].
    pub fn open(path: &Path, baud: u32) -> Result<Self, LinkError> {
        let port = serialport::new(path.to_string_lossy(), baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(100))
            .open_native()
            .map_err(|source| LinkError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            port,
            path: path.to_path_buf(),
            baud,
        })
    }
}

impl Wire for SerialWire {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.write_all(bytes)
    }

    fn read_some(&mut self, buffer: &mut [u8], wait: Duration) -> io::Result<usize> {
        let _ = self.port.set_timeout(wait);
        match self.port.read(buffer) {
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "end of file on the port",
            )),
            Ok(n) => Ok(n),
            Err(e) if is_quiet(&e) => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn clear_input(&mut self) {
        let _ = self.port.clear(ClearBuffer::Input);
    }

    fn baud(&self) -> Option<u32> {
        Some(self.baud)
    }

    fn set_baud(&mut self, baud: u32) -> Result<(), LinkError> {
        self.port.set_baud_rate(baud).map_err(LinkError::Settings)?;
        self.baud = baud;
        Ok(())
    }

    fn send_break(&mut self, duration: Duration) -> bool {
        let pseudo_terminal =
            std::fs::canonicalize(&self.path).is_ok_and(|p| p.starts_with("/dev/pts"));
        if pseudo_terminal || self.port.set_break().is_err() {
            return false;
        }
        std::thread::sleep(duration);
        self.port.clear_break().is_ok()
    }

    fn describe(&self) -> String {
        self.path.display().to_string()
    }
}

/// A TCP connection to a device's CAPI port.
pub struct TcpWire {
    stream: TcpStream,
    host: String,
    peer: SocketAddr,
}

impl TcpWire {
    /// Resolves `host` and connects to the first of its addresses that answers on `port`,
    /// with `TCP_NODELAY` (a command is one small write that must leave at once).
    ///
    /// # Errors
    /// [`LinkError::Resolve`] when the name has no address (with a hint for `.local`
    /// names, which need mDNS on this host); [`LinkError::Connect`] when no address
    /// accepts the connection.
    pub fn connect(host: &str, port: u16) -> Result<Self, LinkError> {
        let endpoint = format!("{host}:{port}");
        let addresses: Vec<SocketAddr> = match (host, port).to_socket_addrs() {
            Ok(addresses) => addresses.collect(),
            Err(source) => {
                return Err(LinkError::Resolve {
                    host: host.to_string(),
                    hint: resolve_hint(host),
                    source,
                });
            }
        };
        if addresses.is_empty() {
            return Err(LinkError::Resolve {
                host: host.to_string(),
                hint: resolve_hint(host),
                source: io::Error::new(io::ErrorKind::NotFound, "no address"),
            });
        }
        let mut last_error = None;
        for address in &addresses {
            match TcpStream::connect_timeout(address, CONNECT_TIMEOUT) {
                Ok(stream) => {
                    let setup = stream
                        .set_nodelay(true)
                        .and_then(|()| stream.set_write_timeout(Some(WRITE_TIMEOUT)));
                    if let Err(source) = setup {
                        return Err(LinkError::Connect { endpoint, source });
                    }
                    return Ok(Self {
                        stream,
                        host: host.to_string(),
                        peer: *address,
                    });
                }
                Err(e) => last_error = Some(e),
            }
        }
        Err(LinkError::Connect {
            endpoint,
            source: last_error.unwrap_or_else(|| io::Error::other("no address answered")),
        })
    }
}

/// What to say beside a name that did not resolve.
fn resolve_hint(host: &str) -> &'static str {
    if host.trim_end_matches('.').ends_with(".local") {
        " (a .local name needs mDNS on this host, such as avahi-daemon with libnss-mdns; or give the device's address)"
    } else {
        ""
    }
}

/// A read that timed out or was interrupted brought nothing; it is not an error.
fn is_quiet(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

impl Wire for TcpWire {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.stream.write_all(bytes)
    }

    fn read_some(&mut self, buffer: &mut [u8], wait: Duration) -> io::Result<usize> {
        // A zero timeout would mean "block forever".
        self.stream
            .set_read_timeout(Some(wait.max(Duration::from_micros(1))))?;
        match self.stream.read(buffer) {
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the device closed the connection",
            )),
            Ok(n) => Ok(n),
            Err(e) if is_quiet(&e) => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn clear_input(&mut self) {
        if self.stream.set_nonblocking(true).is_err() {
            return;
        }
        let mut scratch = [0u8; 1024];
        while matches!(self.stream.read(&mut scratch), Ok(n) if n > 0) {}
        let _ = self.stream.set_nonblocking(false);
    }

    fn baud(&self) -> Option<u32> {
        None
    }

    fn set_baud(&mut self, _baud: u32) -> Result<(), LinkError> {
        Ok(())
    }

    fn send_break(&mut self, _duration: Duration) -> bool {
        false
    }

    fn describe(&self) -> String {
        if self.host == self.peer.ip().to_string() {
            format!("tcp {}", self.peer)
        } else {
            format!("tcp {}:{} ({})", self.host, self.peer.port(), self.peer)
        }
    }
}

impl Drop for TcpWire {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(SocketShutdown::Both);
    }
}
