//! A streaming framer for a TCP byte stream: push what a read returned, take the complete
//! messages out. Its buffer never exceeds one header plus the configured maximum body, and
//! an announced body above the maximum is refused as soon as its header is complete, before
//! any of the body is buffered.

use crate::header::{HEADER_LEN, Header, HeaderDecodeError, HeaderVersion};
use crate::message::{DecodeError, Message};

/// A streaming OpenIGTLink decoder.
///
/// What a server does with its results: `Ok` messages are handled; an error whose
/// [`DecodeError::must_close`] is false (invalid content in a well-framed message) is
/// answered or skipped and decoding continues; any other error poisons the decoder (it
/// returns nothing more and discards what is pushed) and the server closes the connection.
///
/// ```
/// use posebus_igtl::{Body, Decoder, DeviceName, Message, Timestamp, TypeName};
///
/// let bytes = Message::new(DeviceName::default(), Timestamp(0), Body::empty(TypeName::new("GET_STATUS")?))
///     .to_bytes()?;
/// let mut decoder = Decoder::new(1 << 20);
/// let mut input = bytes.as_slice();
/// let mut messages = Vec::new();
/// while !input.is_empty() {
///     let n = decoder.push(&input[..input.len().min(5)]);
///     input = &input[n..];
///     while let Some(message) = decoder.next_message() {
///         messages.push(message?);
///     }
/// }
/// assert_eq!(messages.len(), 1);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug)]
pub struct Decoder {
    /// Buffered bytes; those before `start` are consumed.
    buf: Vec<u8>,
    start: usize,
    max_body_size: u64,
    /// `HEADER_LEN + max_body_size`.
    max_message_size: usize,
    /// The header of the message being received, once complete.
    header: Option<Header>,
    poisoned: Option<DecodeError>,
    consumed: u64,
}

impl Decoder {
    /// A decoder accepting bodies of at most `max_body_size` bytes (a limit beyond the address
    /// space counts as the largest addressable). Allocates nothing yet; the buffer grows with
    /// the messages received, up to `58 + max_body_size` bytes.
    pub fn new(max_body_size: u64) -> Self {
        // A limit beyond the address space is no limit: keep header + body addressable.
        let max_body_size = max_body_size.min((usize::MAX - HEADER_LEN) as u64);
        let max_message_size = HEADER_LEN + max_body_size as usize;
        Self {
            buf: Vec::new(),
            start: 0,
            max_body_size,
            max_message_size,
            header: None,
            poisoned: None,
            consumed: 0,
        }
    }

    /// Buffers bytes from the stream and returns how many it took: all of them unless the
    /// buffer would exceed the maximum message size. Call [`Decoder::next_message`] until it
    /// returns `None`, then push the rest: a complete message or an error always makes room.
    /// Once poisoned, it takes and discards everything.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        if self.poisoned.is_some() {
            return bytes.len();
        }
        if self.start > 0 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        let n = bytes.len().min(self.max_message_size - self.buf.len());
        let needed = self.buf.len() + n;
        if needed > self.buf.capacity() {
            // Grow geometrically, but never past the maximum message size.
            let target = needed
                .max(self.buf.capacity().saturating_mul(2))
                .min(self.max_message_size);
            self.buf.reserve_exact(target - self.buf.len());
        }
        self.buf.extend_from_slice(&bytes[..n]);
        n
    }

    /// The next complete message, `None` if more bytes are needed (or the decoder is
    /// poisoned and has already reported its error).
    pub fn next_message(&mut self) -> Option<Result<Message, DecodeError>> {
        if self.poisoned.is_some() {
            return None;
        }
        let available = &self.buf[self.start..];
        let header = match self.header {
            Some(header) => header,
            None => {
                // A stream that does not start with a header version is garbage as soon as
                // its first two bytes are in (an HTTP request is shorter than a header).
                if let Some(&[hi, lo]) = available.first_chunk::<2>() {
                    let version = u16::from_be_bytes([hi, lo]);
                    if HeaderVersion::from_wire(version).is_none() {
                        return Some(Err(self.poison(HeaderDecodeError::Version(version).into())));
                    }
                }
                let bytes = available.first_chunk::<HEADER_LEN>()?;
                match Header::decode(bytes, self.max_body_size) {
                    Ok(header) => *self.header.insert(header),
                    Err(error) => return Some(Err(self.poison(error.into()))),
                }
            }
        };
        // body_size <= max_body_size, so this fits in the buffer's maximum.
        let len = HEADER_LEN + header.body_size as usize;
        let bytes = available.get(..len)?;
        let result = Message::decode(&header, &bytes[HEADER_LEN..]);
        self.header = None;
        self.start += len;
        self.consumed += len as u64;
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        }
        Some(match result {
            Err(error) if error.must_close() => Err(self.poison(error)),
            result => result,
        })
    }

    /// At the end of the stream: `Ok` if it ended between messages, else the error of the
    /// cut message (or the error that poisoned the decoder).
    ///
    /// # Errors
    /// [`DecodeError::Truncated`] with the bytes of the incomplete message.
    pub fn finish(&self) -> Result<(), DecodeError> {
        if let Some(error) = self.poisoned {
            return Err(error);
        }
        let available = (self.buf.len() - self.start) as u64;
        if available == 0 {
            return Ok(());
        }
        let needed = match &self.header {
            Some(header) => HEADER_LEN as u64 + header.body_size,
            None => HEADER_LEN as u64,
        };
        Err(DecodeError::Truncated { needed, available })
    }

    /// The error that poisoned the decoder, if any.
    pub fn poisoned(&self) -> Option<DecodeError> {
        self.poisoned
    }

    /// Bytes of the stream consumed by the messages returned so far (valid or not).
    pub fn consumed(&self) -> u64 {
        self.consumed
    }

    /// Bytes buffered and not yet consumed.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// The most the buffer holds: a header plus the maximum body.
    pub fn max_message_size(&self) -> usize {
        self.max_message_size
    }

    fn poison(&mut self, error: DecodeError) -> DecodeError {
        self.poisoned = Some(error);
        self.buf = Vec::new();
        self.start = 0;
        self.header = None;
        error
    }
}
