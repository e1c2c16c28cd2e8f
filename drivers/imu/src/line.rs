//! The serial line to an MTi: opened 8N1 without flow control at the device's rate, read
//! with a deadline into the Xbus frame decoder.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use posebus_shm_schema::clock;
use posebus_xbus::frame::{self, Decoder};
use serialport::{ClearBuffer, SerialPort, TTYPort};

/// Why the line failed.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    /// The port cannot be opened (absent, busy, not a terminal).
    #[error("cannot open {path}: {source}")]
    Open {
        /// The port.
        path: PathBuf,
        /// Why.
        source: serialport::Error,
    },
    /// The port went away (cable pulled, adapter unplugged).
    #[error("the line was lost: {0}")]
    Lost(std::io::Error),
}

/// A serial line to an MTi, with the decoder its bytes go through.
pub struct Line {
    port: TTYPort,
    path: PathBuf,
    baud: u32,
    /// The frames read so far and not yet taken.
    pub decoder: Decoder,
    buffer: [u8; 1024],
    /// Host time at which the newest bytes were read, ns.
    pub read_at_ns: u64,
    /// The number of bytes that newest read returned.
    pub read_len: usize,
    scratch: Vec<u8>,
}

impl Line {
    /// Opens `path` at `baud`, 8N1, no flow control.
    ///
    /// # Errors
    /// [`LineError::Open`].
    pub fn open(path: &Path, baud: u32) -> Result<Self, LineError> {
        let port = serialport::new(path.to_string_lossy(), baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(10))
            .open_native()
            .map_err(|source| LineError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        let _ = port.clear(ClearBuffer::All);
        Ok(Self {
            port,
            path: path.to_path_buf(),
            baud,
            decoder: Decoder::new(),
            buffer: [0; 1024],
            read_at_ns: 0,
            read_len: 0,
            scratch: Vec::with_capacity(300),
        })
    }

    /// The line rate, bits per second.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// Host time one byte takes on the line (10 bits: 8N1), ns.
    pub fn byte_time_ns(&self) -> f64 {
        10.0 * 1e9 / f64::from(self.baud)
    }

    /// The port, for logs.
    pub fn describe(&self) -> String {
        self.path.display().to_string()
    }

    /// Sends message `mid` with `data`.
    ///
    /// # Errors
    /// [`LineError::Lost`].
    pub fn send(&mut self, mid: u8, data: &[u8]) -> Result<(), LineError> {
        self.scratch.clear();
        frame::encode(mid, data, &mut self.scratch);
        self.port
            .write_all(&self.scratch)
            .and_then(|()| self.port.flush())
            .map_err(LineError::Lost)
    }

    /// Reads what arrives within `wait` into the decoder; returns the number of bytes.
    ///
    /// # Errors
    /// [`LineError::Lost`] when the port fails or reports its end.
    pub fn fill(&mut self, wait: Duration) -> Result<usize, LineError> {
        let _ = self.port.set_timeout(wait);
        match self.port.read(&mut self.buffer) {
            Ok(0) => Err(LineError::Lost(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "end of file on the port",
            ))),
            Ok(n) => {
                self.read_at_ns = clock::now_ns();
                self.read_len = n;
                self.decoder.push(&self.buffer[..n]);
                Ok(n)
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                Ok(0)
            }
            Err(e) => Err(LineError::Lost(e)),
        }
    }
}
