//! The line to the device, over a serial port or a TCP connection ([`crate::wire`]): one
//! write per command, replies read until their end (`\r` for text, the length in the header
//! for BX and BX2, the wrapper of a streamed reply taken off), every read bounded by a
//! deadline.

use std::path::PathBuf;
use std::time::Duration;

use posebus_ndi_capi::command::Command;
use posebus_ndi_capi::{bx2, stream};
use posebus_shm_schema::clock;
use thiserror::Error;

use crate::wire::Wire;

/// Longest text reply accepted (a TX reply with many handles is about 4 KiB).
const MAX_TEXT_REPLY: usize = 8192;

/// Why the line failed.
#[derive(Debug, Error)]
pub enum LinkError {
    /// The port cannot be opened (absent, busy, not a terminal).
    #[error("cannot open {path}: {source}")]
    Open {
        /// The port.
        path: PathBuf,
        /// Why.
        source: serialport::Error,
    },
    /// The device's host name has no address.
    #[error("cannot resolve {host}: {source}{hint}")]
    Resolve {
        /// The name.
        host: String,
        /// What may help.
        hint: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// No address of the device accepts a connection.
    #[error("cannot connect to {endpoint}: {source}")]
    Connect {
        /// `host:port`.
        endpoint: String,
        /// The last address's error.
        source: std::io::Error,
    },
    /// The port went away (cable pulled, device powered off, connection closed).
    #[error("the line was lost: {0}")]
    Lost(std::io::Error),
    /// No complete reply before the deadline.
    #[error(
        "no complete reply within {timeout_ms} ms beyond the wire time of the command and of its bytes ({received} bytes received)"
    )]
    Timeout {
        /// The timeout.
        timeout_ms: u64,
        /// Bytes that did arrive.
        received: usize,
    },
    /// The line settings cannot be changed.
    #[error("cannot set the line: {0}")]
    Settings(serialport::Error),
}

/// The bytes of one reply and when they arrived, borrowed from the link until the next read.
#[derive(Debug, Clone, Copy)]
pub struct RawReply<'a> {
    /// The reply: a text reply up to and including `\r`, or a whole BX or BX2 reply.
    pub bytes: &'a [u8],
    /// Whether it is a binary (BX, BX2) reply.
    pub binary: bool,
    /// The id of the stream that sent it, when the device sent it unasked (`STREAM`).
    pub stream_id: Option<&'a [u8]>,
    /// Host time the last byte was read, ns.
    pub t_last_byte_ns: u64,
}

/// An open line to a device.
pub struct Link {
    wire: Box<dyn Wire>,
    /// Bytes received and not yet taken as a reply.
    pending: Vec<u8>,
    /// The reply [`read_reply`](Self::read_reply) returned last.
    reply: Vec<u8>,
    /// The stream id of the last reply, when `streamed`.
    stream_id: Vec<u8>,
    streamed: bool,
    /// Bytes of the last command sent whose wire time the next reply's deadline has not
    /// yet allowed for.
    unanswered_command_bytes: usize,
}

impl Link {
    /// A link over `wire`.
    pub fn new(wire: Box<dyn Wire>) -> Self {
        Self {
            wire,
            pending: Vec::with_capacity(2 * MAX_TEXT_REPLY),
            reply: Vec::with_capacity(MAX_TEXT_REPLY),
            stream_id: Vec::with_capacity(posebus_ndi_capi::command::MAX_STREAM_ID),
            streamed: false,
            unanswered_command_bytes: 0,
        }
    }

    /// The line rate, bits per second; `None` over TCP.
    pub fn baud(&self) -> Option<u32> {
        self.wire.baud()
    }

    /// What the link is connected to.
    pub fn describe(&self) -> String {
        self.wire.describe()
    }

    /// Time one byte takes on the line (start bit, 8 data bits, stop bit), ns; 0 over TCP,
    /// where a reply arrives in one segment.
    pub fn byte_time_ns(&self) -> f64 {
        self.wire
            .baud()
            .map_or(0.0, |baud| 10.0 * 1e9 / f64::from(baud))
    }

    /// Changes the line rate (serial lines; nothing over TCP).
    ///
    /// # Errors
    /// [`LinkError::Settings`].
    pub fn set_baud(&mut self, baud: u32) -> Result<(), LinkError> {
        self.wire.set_baud(baud)
    }

    /// Sends one command in a single write.
    ///
    /// # Errors
    /// [`LinkError::Lost`].
    pub fn send(&mut self, command: &Command, scratch: &mut Vec<u8>) -> Result<(), LinkError> {
        scratch.clear();
        command.encode(scratch);
        self.wire.write_all(scratch).map_err(LinkError::Lost)?;
        self.unanswered_command_bytes = scratch.len();
        Ok(())
    }

    /// Forgets everything received and not yet read, and what the terminal buffers.
    pub fn discard_input(&mut self) {
        self.pending.clear();
        self.wire.clear_input();
    }

    /// Reads and drops bytes until the line has been quiet for `quiet_ns` (or `max_ns`
    /// passed): after a corrupt reply, the rest of it must not be taken for the next one.
    /// Returns the number of bytes dropped.
    ///
    /// # Errors
    /// [`LinkError::Lost`].
    pub fn drain(&mut self, quiet_ns: u64, max_ns: u64) -> Result<usize, LinkError> {
        let mut dropped = self.pending.len();
        self.pending.clear();
        let start = clock::now_ns();
        let mut buffer = [0u8; 512];
        loop {
            let now = clock::now_ns();
            if now - start >= max_ns {
                return Ok(dropped);
            }
            match self.read_some(&mut buffer, quiet_ns.min(max_ns - (now - start)))? {
                0 => return Ok(dropped),
                n => dropped += n,
            }
        }
    }

    /// Sends a serial break of `duration` (the device resets and answers `RESET` at 9600).
    /// Returns false if the line cannot carry one: a TCP connection, or a pseudo-terminal
    /// (an emulator), which accepts the request and drops it.
    pub fn send_break(&mut self, duration: Duration) -> bool {
        self.wire.send_break(duration)
    }

    /// Reads one reply: binary if it starts with 0xA5C4 or 0xA5C8 (BX, BX2), text up to `\r`
    /// otherwise; a streamed reply without its wrapper (see [`RawReply::stream_id`]).
    ///
    /// The reply has `timeout_ns` beyond the wire time of the command just sent, plus twice
    /// the wire time of the bytes it brought: a long reply on a slow line (three tools with
    /// marker positions take 333 ms at 9600 baud, a tool definition chunk 150 ms to send)
    /// is not cut short, and a device that stops sending, or dribbles bytes at less than
    /// half the line's rate, is given up on in bounded time.
    ///
    /// # Errors
    /// [`LinkError::Timeout`] when the reply is not whole by then;
    /// [`LinkError::Lost`]. A binary header with a bad CRC is returned as a reply of its 6 bytes
    /// (the caller's decoder rejects it).
    /// Allocation-free once the link's buffers have grown to the longest reply (they start at
    /// the longest text reply).
    pub fn read_reply(&mut self, timeout_ns: u64) -> Result<RawReply<'_>, LinkError> {
        let command_ns = (self.unanswered_command_bytes as f64 * self.byte_time_ns()) as u64;
        self.unanswered_command_bytes = 0;
        let mut deadline = clock::now_ns() + command_ns + timeout_ns;
        let allowance_per_byte_ns = (2.0 * self.byte_time_ns()) as u64;
        let mut buffer = [0u8; 1024];
        loop {
            if let Some(binary) = self.take_reply() {
                return Ok(RawReply {
                    bytes: &self.reply,
                    binary,
                    stream_id: self.streamed.then_some(self.stream_id.as_slice()),
                    t_last_byte_ns: clock::now_ns(),
                });
            }
            let now = clock::now_ns();
            if now >= deadline {
                return Err(LinkError::Timeout {
                    timeout_ms: timeout_ns / 1_000_000,
                    received: self.pending.len(),
                });
            }
            let n = self.read_some(&mut buffer, deadline - now)?;
            self.pending.extend_from_slice(&buffer[..n]);
            deadline += n as u64 * allowance_per_byte_ns;
        }
    }

    /// Moves a whole reply at the start of the pending bytes into `reply`, if there is one;
    /// whether it is binary. A streamed reply's wrapper is taken off (its id goes to
    /// `stream_id`); a corrupt wrapper is returned whole as a binary reply, for the
    /// caller's decoder to refuse.
    fn take_reply(&mut self) -> Option<bool> {
        self.streamed = false;
        let mut start = 0;
        if self.pending.starts_with(&stream::MAGIC) {
            let prefix: &[u8; stream::PREFIX_LEN] =
                self.pending.get(..stream::PREFIX_LEN)?.try_into().ok()?;
            let wrapper_len = stream::header_len(prefix).unwrap_or(stream::PREFIX_LEN);
            let wrapper = self.pending.get(..wrapper_len)?;
            match stream::decode_header(wrapper) {
                Ok(id) => {
                    self.stream_id.clear();
                    self.stream_id.extend_from_slice(id);
                    self.streamed = true;
                    start = wrapper_len;
                }
                Err(_) => {
                    self.take(0, wrapper_len);
                    return Some(true);
                }
            }
        }
        let inner = &self.pending[start..];
        let binary = bx2::is_binary_start(inner);
        let len = if binary {
            let header: &[u8; bx2::HEADER_LEN] = inner.get(..bx2::HEADER_LEN)?.try_into().ok()?;
            match bx2::reply_len(header) {
                Ok(len) if inner.len() >= len => len,
                Ok(_) => return None,
                // A corrupt header: its length cannot be trusted.
                Err(_) => bx2::HEADER_LEN,
            }
        } else {
            match inner.iter().position(|&b| b == b'\r') {
                Some(i) => i + 1,
                None if inner.len() > MAX_TEXT_REPLY => inner.len(),
                None => return None,
            }
        };
        self.take(start, start + len);
        Some(binary)
    }

    /// Makes pending bytes `from..to` the reply and drops the pending bytes before `to`.
    fn take(&mut self, from: usize, to: usize) {
        self.reply.clear();
        self.reply.extend_from_slice(&self.pending[from..to]);
        self.pending.drain(..to);
    }

    /// Reads what is there, waiting at most `wait_ns` (at least a millisecond); 0 when
    /// nothing came.
    fn read_some(&mut self, buffer: &mut [u8], wait_ns: u64) -> Result<usize, LinkError> {
        let wait = Duration::from_nanos(wait_ns.max(1_000_000));
        self.wire.read_some(buffer, wait).map_err(LinkError::Lost)
    }
}
