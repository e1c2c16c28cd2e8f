//! The OpenIGTLink wire protocol, as spoken by 3D Slicer (SlicerIGT) and PlusServer: the
//! 58-byte header with its CRC-64, the TRANSFORM, POSITION, STATUS and IMAGE contents, the
//! protocol v3 extended header and metadata, and a streaming [`Decoder`] for a TCP stream.
//!
//! Pure encoding and decoding, no sockets and no threads: the OpenIGTLink server owns the
//! I/O. Everything is big-endian. Decoders reject malformed input with typed errors and
//! never panic (fuzzed: `formats/igtl/fuzz`); what a decoder accepts encodes back to the very
//! same bytes.
//!
//! ```
//! use posebus_igtl::{Body, Decoder, DeviceName, Message, Timestamp, Transform};
//!
//! // The server sends a pose; the client's stream decoder gets it back.
//! let message = Message::new(
//!     DeviceName::new("StylusToTracker")?,
//!     Timestamp::from_unix_ns(1_700_000_000_250_000_000)?,
//!     Body::Transform(Transform::IDENTITY),
//! );
//! let bytes = message.to_bytes()?;
//! let mut decoder = Decoder::new(1 << 20);
//! assert_eq!(decoder.push(&bytes), bytes.len());
//! assert_eq!(decoder.next_message(), Some(Ok(message)));
//! assert_eq!(decoder.next_message(), None);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![deny(missing_docs)]

pub mod body;
pub mod crc;
pub mod decoder;
pub mod header;
pub mod message;

pub use body::{
    Body, BodyDecodeError, Coordinate, EncodeError, Endian, Image, ImageHeader, PixelFormat,
    Position, Status, StatusCode, Transform,
};
pub use crc::{crc64, crc64_update};
pub use decoder::Decoder;
pub use header::{
    DeviceName, HEADER_LEN, Header, HeaderDecodeError, HeaderVersion, Name, NameError, Timestamp,
    TimestampRangeError, TypeName,
};
pub use message::{
    DecodeError, ENCODING_US_ASCII, EXTENDED_HEADER_LEN, ImageParts, Message, MetaEntry, V3,
    image_parts,
};

#[cfg(test)]
mod tests;
