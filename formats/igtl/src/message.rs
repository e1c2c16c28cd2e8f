//! Whole messages: header, optional protocol v3 extended header and metadata, content and
//! CRC. [`Message::encode_into`] appends a message in one piece (one write on the socket);
//! [`image_parts`] frames borrowed pixels without copying them.
//!
//! A v3 body (header version 2) is `u16 extended header size (12) | u16 metadata header size
//! | u32 metadata size | u32 message id`, the content, the metadata header `u16 count` +
//! count x `{u16 key size, u16 value encoding, u32 value size}`, then every key followed by
//! its value. The metadata size counts the keys and values only, the metadata header size
//! is `2 + 8 x count`, and the CRC covers the whole body.

use thiserror::Error;

use crate::body::{Body, BodyDecodeError, EncodeError, IMAGE, ImageHeader, check_pixels};
use crate::crc::{crc64, crc64_update};
use crate::header::{
    DeviceName, HEADER_LEN, Header, HeaderDecodeError, HeaderVersion, Timestamp, TypeName,
};

/// Length of the v3 extended header.
pub const EXTENDED_HEADER_LEN: usize = 12;

/// Metadata value encoding US-ASCII (the IANA MIBenum 3).
pub const ENCODING_US_ASCII: u16 = 3;

/// One metadata entry of a v3 message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MetaEntry {
    /// The key.
    pub key: String,
    /// The value's character encoding (an IANA MIBenum; [`ENCODING_US_ASCII`] is 3).
    pub encoding: u16,
    /// The value's bytes.
    pub value: Vec<u8>,
}

impl MetaEntry {
    /// A US-ASCII entry, such as `TransformStatus` = `OK`.
    pub fn ascii(key: &str, value: &str) -> Self {
        Self {
            key: key.to_owned(),
            encoding: ENCODING_US_ASCII,
            value: value.as_bytes().to_vec(),
        }
    }

    /// The value as text, if it is UTF-8 (US-ASCII is).
    pub fn value_str(&self) -> Option<&str> {
        std::str::from_utf8(&self.value).ok()
    }
}

/// The protocol v3 part of a message: present exactly when the header version is 2.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct V3 {
    /// The message id of the extended header.
    pub message_id: u32,
    /// The metadata entries, in wire order.
    pub metadata: Vec<MetaEntry>,
}

impl V3 {
    /// The first entry with `key`.
    pub fn get(&self, key: &str) -> Option<&MetaEntry> {
        self.metadata.iter().find(|entry| entry.key == key)
    }
}

/// An OpenIGTLink message.
///
/// ```
/// use posebus_igtl::{Body, DeviceName, Message, MetaEntry, Timestamp, Transform, V3};
///
/// let mut message = Message::new(
///     DeviceName::new("ProbeToTracker")?,
///     Timestamp::from_unix_ns(1_700_000_000_000_000_000)?,
///     Body::Transform(Transform::IDENTITY),
/// );
/// message.v3 = Some(V3 { message_id: 7, metadata: vec![MetaEntry::ascii("TransformStatus", "OK")] });
/// let bytes = message.to_bytes()?;
/// assert_eq!(Message::from_bytes(&bytes, 1024)?, message);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    /// The device (stream) name.
    pub device_name: DeviceName,
    /// The time of the message.
    pub timestamp: Timestamp,
    /// The extended header and metadata of protocol v3; `None` for header version 1.
    pub v3: Option<V3>,
    /// The content.
    pub body: Body,
}

/// Why bytes are not a message. [`DecodeError::must_close`] says what a server does next.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum DecodeError {
    /// The header is invalid or announces too large a body.
    #[error("header: {0}")]
    Header(#[from] HeaderDecodeError),
    /// The input ends inside a message.
    #[error("input ends after {available} of the message's {needed} bytes")]
    Truncated {
        /// Bytes of the whole message (the header's 58 until the header is complete).
        needed: u64,
        /// Bytes present.
        available: u64,
    },
    /// Bytes follow the message in an input that should hold just one.
    #[error("{extra} bytes follow the message")]
    TrailingBytes {
        /// Bytes after the message.
        extra: u64,
    },
    /// The body's CRC differs from the header's.
    #[error("body CRC {computed:#018x} differs from the header's {header:#018x}")]
    Crc {
        /// The header's CRC.
        header: u64,
        /// The CRC of the body received.
        computed: u64,
    },
    /// The message is framed and its CRC right, but its content is invalid.
    #[error("{type_name} content: {error}")]
    Body {
        /// The message type.
        type_name: TypeName,
        /// What is wrong.
        error: BodyDecodeError,
    },
}

impl DecodeError {
    /// Whether the connection must be closed: true for errors that leave the stream
    /// untrustworthy (a bad header, a body too large, a bad CRC, a stream cut inside a
    /// message); false for invalid content in a well-framed message with a right CRC, which
    /// a server may answer or skip and then carry on.
    pub const fn must_close(&self) -> bool {
        !matches!(self, Self::Body { .. })
    }
}

impl Message {
    /// A header version 1 message.
    pub fn new(device_name: DeviceName, timestamp: Timestamp, body: Body) -> Self {
        Self {
            device_name,
            timestamp,
            v3: None,
            body,
        }
    }

    /// The header version the message encodes with.
    pub fn version(&self) -> HeaderVersion {
        if self.v3.is_some() {
            HeaderVersion::V2
        } else {
            HeaderVersion::V1
        }
    }

    /// Appends the whole message (header, body, CRC) to `out`. On error `out` is left as it
    /// was.
    ///
    /// # Errors
    /// [`EncodeError`] for content the wire cannot carry (a NUL in a STATUS message, pixels
    /// that do not match their header, metadata beyond its size fields).
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let start = out.len();
        let result = self.encode_unchecked(out);
        if result.is_err() {
            out.truncate(start);
        }
        result
    }

    fn encode_unchecked(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let start = out.len();
        out.resize(start + HEADER_LEN, 0);
        let body_start = out.len();
        if self.v3.is_some() {
            out.resize(body_start + EXTENDED_HEADER_LEN, 0);
        }
        self.body.encode(out)?;
        if let Some(v3) = &self.v3 {
            let (header_size, size) = encode_metadata(&v3.metadata, out)?;
            let ext = extended_header(header_size, size, v3.message_id);
            out[body_start..body_start + EXTENDED_HEADER_LEN].copy_from_slice(&ext);
        }
        let body = &out[body_start..];
        let header = Header {
            version: self.version(),
            type_name: self.body.type_name(),
            device_name: self.device_name,
            timestamp: self.timestamp,
            body_size: body.len() as u64,
            crc: crc64(body),
        };
        out[start..body_start].copy_from_slice(&header.encode());
        Ok(())
    }

    /// The whole message as bytes.
    ///
    /// # Errors
    /// As [`Message::encode_into`].
    pub fn to_bytes(&self) -> Result<Vec<u8>, EncodeError> {
        let mut out = Vec::new();
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// The message of `header` with `body`: checks the body's length and CRC, then decodes
    /// the extended header, content and metadata as the header's version says.
    ///
    /// # Errors
    /// [`DecodeError::Truncated`] or [`DecodeError::TrailingBytes`] if `body` is not
    /// `header.body_size` long, [`DecodeError::Crc`], or [`DecodeError::Body`].
    pub fn decode(header: &Header, body: &[u8]) -> Result<Self, DecodeError> {
        let len = body.len() as u64;
        if len < header.body_size {
            return Err(DecodeError::Truncated {
                needed: HEADER_LEN as u64 + header.body_size,
                available: HEADER_LEN as u64 + len,
            });
        }
        if len > header.body_size {
            return Err(DecodeError::TrailingBytes {
                extra: len - header.body_size,
            });
        }
        let computed = crc64(body);
        if computed != header.crc {
            return Err(DecodeError::Crc {
                header: header.crc,
                computed,
            });
        }
        let body_error = |error| DecodeError::Body {
            type_name: header.type_name,
            error,
        };
        let (content, v3) = match header.version {
            HeaderVersion::V1 => (body, None),
            HeaderVersion::V2 => {
                let (content, v3) = split_v3(body).map_err(body_error)?;
                (content, Some(v3))
            }
        };
        Ok(Self {
            device_name: header.device_name,
            timestamp: header.timestamp,
            v3,
            body: Body::decode(header.type_name, content).map_err(body_error)?,
        })
    }

    /// The one message that is all of `bytes`, with a body of at most `max_body_size`.
    ///
    /// # Errors
    /// [`DecodeError`]; [`DecodeError::Truncated`] if `bytes` ends early,
    /// [`DecodeError::TrailingBytes`] if more follows the message.
    pub fn from_bytes(bytes: &[u8], max_body_size: u64) -> Result<Self, DecodeError> {
        let Some((header, body)) = bytes.split_first_chunk::<HEADER_LEN>() else {
            return Err(DecodeError::Truncated {
                needed: HEADER_LEN as u64,
                available: bytes.len() as u64,
            });
        };
        let header = Header::decode(header, max_body_size)?;
        Self::decode(&header, body)
    }
}

/// An IMAGE message around pixels the caller keeps: send `prefix`, the pixels, then `suffix`
/// (e.g. with one `write_vectored`). The CRC in `prefix` covers image header, pixels and
/// metadata, computed without copying the pixels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ImageParts {
    /// The OpenIGTLink header, the v3 extended header if any, and the 72-byte image header.
    pub prefix: Vec<u8>,
    /// The v3 metadata (empty for header version 1).
    pub suffix: Vec<u8>,
}

/// The parts of an IMAGE message with borrowed `pixels`.
///
/// # Errors
/// [`EncodeError::ImagePixels`] if `pixels` does not match `image`, or the errors of the
/// subvolume and metadata as [`Message::encode_into`].
///
/// ```
/// use posebus_igtl::{Body, DeviceName, ImageHeader, Message, PixelFormat, Timestamp, image_parts};
///
/// let pixels = [1u8, 2, 3, 4];
/// let header = ImageHeader::whole_2d(PixelFormat::Gray8, 2, 2);
/// let parts = image_parts(DeviceName::new("Image")?, Timestamp(0), None, &header, &pixels)?;
/// let bytes = [parts.prefix.as_slice(), &pixels, &parts.suffix].concat();
/// let Body::Image(image) = Message::from_bytes(&bytes, 1024)?.body else { unreachable!() };
/// assert_eq!(image.pixels, pixels);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn image_parts(
    device_name: DeviceName,
    timestamp: Timestamp,
    v3: Option<&V3>,
    image: &ImageHeader,
    pixels: &[u8],
) -> Result<ImageParts, EncodeError> {
    check_pixels(image, pixels)?;
    let mut prefix = vec![0u8; HEADER_LEN];
    let mut suffix = Vec::new();
    if let Some(v3) = v3 {
        let (header_size, size) = encode_metadata(&v3.metadata, &mut suffix)?;
        prefix.extend_from_slice(&extended_header(header_size, size, v3.message_id));
    }
    prefix.extend_from_slice(&image.encode()?);
    let body_prefix = &prefix[HEADER_LEN..];
    let crc = crc64_update(crc64_update(crc64(body_prefix), pixels), &suffix);
    let header = Header {
        version: if v3.is_some() {
            HeaderVersion::V2
        } else {
            HeaderVersion::V1
        },
        type_name: IMAGE,
        device_name,
        timestamp,
        body_size: (body_prefix.len() + pixels.len() + suffix.len()) as u64,
        crc,
    };
    prefix[..HEADER_LEN].copy_from_slice(&header.encode());
    Ok(ImageParts { prefix, suffix })
}

fn extended_header(metadata_header_size: u16, metadata_size: u32, message_id: u32) -> [u8; 12] {
    let mut ext = [0u8; EXTENDED_HEADER_LEN];
    ext[0..2].copy_from_slice(&(EXTENDED_HEADER_LEN as u16).to_be_bytes());
    ext[2..4].copy_from_slice(&metadata_header_size.to_be_bytes());
    ext[4..8].copy_from_slice(&metadata_size.to_be_bytes());
    ext[8..12].copy_from_slice(&message_id.to_be_bytes());
    ext
}

/// Appends the metadata header and entries; returns (metadata header size, metadata size).
fn encode_metadata(metadata: &[MetaEntry], out: &mut Vec<u8>) -> Result<(u16, u32), EncodeError> {
    let count = u16::try_from(metadata.len()).map_err(|_| EncodeError::MetadataCount)?;
    let header_size =
        u16::try_from(2 + 8 * metadata.len()).map_err(|_| EncodeError::MetadataCount)?;
    let mut size = 0u32;
    out.extend_from_slice(&count.to_be_bytes());
    for entry in metadata {
        let key_size = u16::try_from(entry.key.len()).map_err(|_| EncodeError::MetadataKey)?;
        let value_size = u32::try_from(entry.value.len()).map_err(|_| EncodeError::MetadataSize)?;
        size = size
            .checked_add(u32::from(key_size))
            .and_then(|s| s.checked_add(value_size))
            .ok_or(EncodeError::MetadataSize)?;
        out.extend_from_slice(&key_size.to_be_bytes());
        out.extend_from_slice(&entry.encoding.to_be_bytes());
        out.extend_from_slice(&value_size.to_be_bytes());
    }
    for entry in metadata {
        out.extend_from_slice(entry.key.as_bytes());
        out.extend_from_slice(&entry.value);
    }
    Ok((header_size, size))
}

/// Splits a v3 body into its content and its extended header and metadata.
fn split_v3(body: &[u8]) -> Result<(&[u8], V3), BodyDecodeError> {
    let Some((ext, rest)) = body.split_first_chunk::<EXTENDED_HEADER_LEN>() else {
        return Err(BodyDecodeError::Length {
            expected: EXTENDED_HEADER_LEN as u64,
            actual: body.len() as u64,
        });
    };
    let ext_size = u16::from_be_bytes([ext[0], ext[1]]);
    if usize::from(ext_size) != EXTENDED_HEADER_LEN {
        return Err(BodyDecodeError::ExtendedHeaderSize(ext_size));
    }
    let header_size = u16::from_be_bytes([ext[2], ext[3]]);
    let size = u32::from_be_bytes([ext[4], ext[5], ext[6], ext[7]]);
    let message_id = u32::from_be_bytes([ext[8], ext[9], ext[10], ext[11]]);
    let content_len = rest
        .len()
        .checked_sub(usize::from(header_size))
        .and_then(|n| n.checked_sub(size as usize))
        .ok_or(BodyDecodeError::MetadataSizes)?;
    let (content, meta) = rest.split_at(content_len);
    let (meta_header, mut data) = meta.split_at(usize::from(header_size));
    let count = match meta_header.first_chunk::<2>() {
        Some(count) => u16::from_be_bytes(*count),
        None => {
            return Err(BodyDecodeError::MetadataHeaderSize {
                size: header_size,
                count: 0,
            });
        }
    };
    if usize::from(header_size) != 2 + 8 * usize::from(count) {
        return Err(BodyDecodeError::MetadataHeaderSize {
            size: header_size,
            count,
        });
    }
    let entries = meta_header[2..].chunks_exact(8);
    let total: u64 = entries
        .clone()
        .map(|e| {
            u64::from(u16::from_be_bytes([e[0], e[1]]))
                + u64::from(u32::from_be_bytes([e[4], e[5], e[6], e[7]]))
        })
        .sum();
    if total != data.len() as u64 {
        return Err(BodyDecodeError::MetadataEntrySizes);
    }
    let mut metadata = Vec::with_capacity(usize::from(count));
    for e in entries {
        let (key, rest) = data.split_at(usize::from(u16::from_be_bytes([e[0], e[1]])));
        let (value, rest) = rest.split_at(u32::from_be_bytes([e[4], e[5], e[6], e[7]]) as usize);
        data = rest;
        metadata.push(MetaEntry {
            key: std::str::from_utf8(key)
                .map_err(|_| BodyDecodeError::MetadataKeyUtf8)?
                .to_owned(),
            encoding: u16::from_be_bytes([e[2], e[3]]),
            value: value.to_vec(),
        });
    }
    Ok((
        content,
        V3 {
            message_id,
            metadata,
        },
    ))
}
