//! The 58-byte OpenIGTLink header (big-endian): `u16 version | char[12] type | char[20]
//! device name | u64 timestamp | u64 body size | u64 CRC-64 of the body`, with the
//! fixed-size names and the timestamp it carries.

use std::fmt;

use thiserror::Error;

/// Length of the header in bytes.
pub const HEADER_LEN: usize = 58;

/// The header's version field: which protocol the body follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum HeaderVersion {
    /// Version 1: the classic body (protocol v1 and v2).
    V1,
    /// Version 2: protocol v3, an extended header before the content and metadata after it.
    V2,
}

impl HeaderVersion {
    /// The number on the wire.
    pub const fn to_wire(self) -> u16 {
        match self {
            Self::V1 => 1,
            Self::V2 => 2,
        }
    }

    /// The version for a number on the wire, if it is 1 or 2.
    pub const fn from_wire(version: u16) -> Option<Self> {
        match version {
            1 => Some(Self::V1),
            2 => Some(Self::V2),
            _ => None,
        }
    }
}

/// Why a string or a wire field is not a valid fixed-size name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum NameError {
    /// Longer than the field.
    #[error("name of {len} bytes is longer than the {max}-byte field")]
    TooLong {
        /// Length of the string.
        len: usize,
        /// Size of the field.
        max: usize,
    },
    /// A byte that is not ASCII.
    #[error("byte {index} of the name is not ASCII")]
    NotAscii {
        /// Position of the byte.
        index: usize,
    },
    /// A NUL inside a string to be encoded (the wire uses NUL as padding).
    #[error("byte {index} of the name is NUL")]
    Nul {
        /// Position of the byte.
        index: usize,
    },
    /// A non-NUL byte after the first NUL of a wire field.
    #[error("byte {index} of the name field follows the NUL padding but is not NUL")]
    BadPadding {
        /// Position of the byte.
        index: usize,
    },
}

/// An ASCII name of at most `N` bytes, NUL padded on the wire: [`TypeName`] and
/// [`DeviceName`]. Copy and allocation-free.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Name<const N: usize> {
    bytes: [u8; N],
}

/// A message type name (`TRANSFORM`, `GET_STATUS`, ...), at most 12 bytes.
pub type TypeName = Name<12>;
/// A device name (`ProbeToTracker`, ...), at most 20 bytes.
pub type DeviceName = Name<20>;

impl<const N: usize> Default for Name<N> {
    fn default() -> Self {
        Self { bytes: [0; N] }
    }
}

impl<const N: usize> Name<N> {
    /// The name for `name`.
    ///
    /// # Errors
    /// [`NameError`] if `name` is longer than `N` bytes, not ASCII, or contains a NUL.
    ///
    /// ```
    /// use posebus_igtl::DeviceName;
    /// assert_eq!(DeviceName::new("ProbeToTracker")?.as_str(), "ProbeToTracker");
    /// assert!(DeviceName::new("a name longer than twenty bytes").is_err());
    /// # Ok::<(), posebus_igtl::NameError>(())
    /// ```
    pub const fn new(name: &str) -> Result<Self, NameError> {
        let src = name.as_bytes();
        if src.len() > N {
            return Err(NameError::TooLong {
                len: src.len(),
                max: N,
            });
        }
        let mut bytes = [0u8; N];
        let mut i = 0;
        while i < src.len() {
            if src[i] == 0 {
                return Err(NameError::Nul { index: i });
            }
            if !src[i].is_ascii() {
                return Err(NameError::NotAscii { index: i });
            }
            bytes[i] = src[i];
            i += 1;
        }
        Ok(Self { bytes })
    }

    /// The name in a wire field: ASCII, then NUL padding to the end.
    ///
    /// # Errors
    /// [`NameError::NotAscii`] or [`NameError::BadPadding`].
    pub fn from_wire(field: &[u8; N]) -> Result<Self, NameError> {
        let len = field.iter().position(|&b| b == 0).unwrap_or(N);
        if let Some(index) = field[..len].iter().position(|b| !b.is_ascii()) {
            return Err(NameError::NotAscii { index });
        }
        if let Some(offset) = field[len..].iter().position(|&b| b != 0) {
            return Err(NameError::BadPadding {
                index: len + offset,
            });
        }
        Ok(Self { bytes: *field })
    }

    /// The wire field: the name then NUL padding.
    pub const fn as_wire(&self) -> &[u8; N] {
        &self.bytes
    }

    /// The name without padding.
    pub fn as_str(&self) -> &str {
        let len = self.bytes.iter().position(|&b| b == 0).unwrap_or(N);
        // Construction admits ASCII only, so this never falls back.
        std::str::from_utf8(&self.bytes[..len]).unwrap_or_default()
    }

    /// Whether the name is empty.
    pub const fn is_empty(&self) -> bool {
        N == 0 || self.bytes[0] == 0
    }
}

impl<const N: usize> fmt::Debug for Name<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl<const N: usize> fmt::Display for Name<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A time beyond what the 32-bit seconds of an OpenIGTLink timestamp hold (year 2106).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[error("{unix_ns} ns since 1970 is beyond the 32-bit seconds of an OpenIGTLink timestamp")]
pub struct TimestampRangeError {
    /// The time that did not fit.
    pub unix_ns: u64,
}

/// An OpenIGTLink timestamp: upper 32 bits seconds since 1970 (UTC), lower 32 bits the
/// fraction of a second times 2^32. Zero means "no timestamp".
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Timestamp(pub u64);

const NS_PER_S: u64 = 1_000_000_000;

impl Timestamp {
    /// The timestamp of `unix_ns` nanoseconds since 1970. The fraction is rounded up, so
    /// `to_unix_ns` gives `unix_ns` back exactly.
    ///
    /// # Errors
    /// [`TimestampRangeError`] from 2106 on (the seconds no longer fit 32 bits).
    ///
    /// ```
    /// use posebus_igtl::Timestamp;
    /// let t = Timestamp::from_unix_ns(1_700_000_000_500_000_000)?;
    /// assert_eq!(t.0, 0x6553_F100_8000_0000);
    /// assert_eq!(t.to_unix_ns(), 1_700_000_000_500_000_000);
    /// # Ok::<(), posebus_igtl::TimestampRangeError>(())
    /// ```
    pub fn from_unix_ns(unix_ns: u64) -> Result<Self, TimestampRangeError> {
        let seconds =
            u32::try_from(unix_ns / NS_PER_S).map_err(|_| TimestampRangeError { unix_ns })?;
        let ns = unix_ns % NS_PER_S;
        // ceil(ns * 2^32 / 1e9) < 2^32 for ns < 1e9.
        let fraction = (ns << 32).div_ceil(NS_PER_S);
        Ok(Self((u64::from(seconds) << 32) | fraction))
    }

    /// Nanoseconds since 1970, the fraction rounded down.
    pub const fn to_unix_ns(self) -> u64 {
        let seconds = self.0 >> 32;
        let fraction = self.0 & 0xFFFF_FFFF;
        seconds * NS_PER_S + ((fraction * NS_PER_S) >> 32)
    }

    /// Whole seconds since 1970.
    pub const fn seconds(self) -> u32 {
        (self.0 >> 32) as u32
    }

    /// Fraction of a second times 2^32.
    pub const fn fraction(self) -> u32 {
        self.0 as u32
    }
}

/// Why 58 bytes are not a header this side accepts. Every one of them leaves the stream
/// without a trustworthy frame: the connection must be closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum HeaderDecodeError {
    /// A version other than 1 or 2.
    #[error("unknown header version {0}")]
    Version(u16),
    /// The type name field is not ASCII with NUL padding.
    #[error("type name: {0}")]
    TypeName(NameError),
    /// The device name field is not ASCII with NUL padding.
    #[error("device name: {0}")]
    DeviceName(NameError),
    /// The body is larger than the caller accepts.
    #[error("body of {body_size} bytes exceeds the maximum of {max}")]
    BodyTooLarge {
        /// The header's body size.
        body_size: u64,
        /// The caller's limit.
        max: u64,
    },
}

/// An OpenIGTLink header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Version of the body's layout.
    pub version: HeaderVersion,
    /// Message type.
    pub type_name: TypeName,
    /// Device (stream) name.
    pub device_name: DeviceName,
    /// Time of the message.
    pub timestamp: Timestamp,
    /// Size of the body following the header.
    pub body_size: u64,
    /// CRC-64/ECMA-182 of the body.
    pub crc: u64,
}

impl Header {
    /// The 58 bytes of the header.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut out = [0u8; HEADER_LEN];
        out[0..2].copy_from_slice(&self.version.to_wire().to_be_bytes());
        out[2..14].copy_from_slice(self.type_name.as_wire());
        out[14..34].copy_from_slice(self.device_name.as_wire());
        out[34..42].copy_from_slice(&self.timestamp.0.to_be_bytes());
        out[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        out[50..58].copy_from_slice(&self.crc.to_be_bytes());
        out
    }

    /// The header in `bytes`, accepting bodies of at most `max_body_size` bytes.
    ///
    /// # Errors
    /// [`HeaderDecodeError`]: unknown version, a name not ASCII with NUL padding, or a body
    /// above `max_body_size` (checked here, before anything reads or buffers the body).
    pub fn decode(bytes: &[u8; HEADER_LEN], max_body_size: u64) -> Result<Self, HeaderDecodeError> {
        let version = u16::from_be_bytes([bytes[0], bytes[1]]);
        let version =
            HeaderVersion::from_wire(version).ok_or(HeaderDecodeError::Version(version))?;
        let type_name =
            TypeName::from_wire(field(bytes, 2)).map_err(HeaderDecodeError::TypeName)?;
        let device_name =
            DeviceName::from_wire(field(bytes, 14)).map_err(HeaderDecodeError::DeviceName)?;
        let timestamp = Timestamp(u64::from_be_bytes(*field(bytes, 34)));
        let body_size = u64::from_be_bytes(*field(bytes, 42));
        let crc = u64::from_be_bytes(*field(bytes, 50));
        if body_size > max_body_size {
            return Err(HeaderDecodeError::BodyTooLarge {
                body_size,
                max: max_body_size,
            });
        }
        Ok(Self {
            version,
            type_name,
            device_name,
            timestamp,
            body_size,
            crc,
        })
    }
}

/// The `M` bytes of `bytes` from `at` (in range by construction of the callers).
fn field<const M: usize>(bytes: &[u8; HEADER_LEN], at: usize) -> &[u8; M] {
    bytes[at..at + M]
        .try_into()
        .expect("field within the header")
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn names_reject_bad_input() {
        assert_eq!(
            TypeName::new("ABCDEFGHIJKLM"),
            Err(NameError::TooLong { len: 13, max: 12 })
        );
        assert_eq!(TypeName::new("A\0B"), Err(NameError::Nul { index: 1 }));
        assert_eq!(TypeName::new("Aé"), Err(NameError::NotAscii { index: 1 }));
        let mut field = [0u8; 12];
        field[..3].copy_from_slice(b"GET");
        field[5] = b'X';
        assert_eq!(
            TypeName::from_wire(&field),
            Err(NameError::BadPadding { index: 5 })
        );
        field[5] = 0;
        field[1] = 0xC3;
        assert_eq!(
            TypeName::from_wire(&field),
            Err(NameError::NotAscii { index: 1 })
        );
        // A full-width name has no padding at all.
        let full = *b"ABCDEFGHIJKL";
        assert_eq!(
            TypeName::from_wire(&full).map(|n| n.to_string()),
            Ok("ABCDEFGHIJKL".into())
        );
    }

    #[test]
    fn header_rejects_version_and_size() {
        let header = Header {
            version: HeaderVersion::V1,
            type_name: TypeName::new("STATUS").unwrap(),
            device_name: DeviceName::default(),
            timestamp: Timestamp(0),
            body_size: 100,
            crc: 0,
        };
        let mut bytes = header.encode();
        assert_eq!(Header::decode(&bytes, 100), Ok(header));
        assert_eq!(
            Header::decode(&bytes, 99),
            Err(HeaderDecodeError::BodyTooLarge {
                body_size: 100,
                max: 99
            })
        );
        bytes[1] = 3;
        assert_eq!(
            Header::decode(&bytes, 100),
            Err(HeaderDecodeError::Version(3))
        );
        bytes[1] = 1;
        bytes[20] = 0x80;
        assert_eq!(
            Header::decode(&bytes, 100),
            Err(HeaderDecodeError::DeviceName(NameError::BadPadding {
                index: 6
            }))
        );
        bytes[14] = 0x80;
        assert_eq!(
            Header::decode(&bytes, 100),
            Err(HeaderDecodeError::DeviceName(NameError::NotAscii {
                index: 0
            }))
        );
    }

    #[test]
    fn timestamp_range() {
        assert_eq!(Timestamp::from_unix_ns(0), Ok(Timestamp(0)));
        let last = (u64::from(u32::MAX) + 1) * NS_PER_S - 1;
        let t = Timestamp::from_unix_ns(last).unwrap();
        assert_eq!(t.seconds(), u32::MAX);
        assert_eq!(t.to_unix_ns(), last);
        assert_eq!(
            Timestamp::from_unix_ns(last + 1),
            Err(TimestampRangeError { unix_ns: last + 1 })
        );
    }

    proptest! {
        #[test]
        fn timestamp_round_trips_ns(ns in 0u64..(u64::from(u32::MAX) + 1) * NS_PER_S) {
            prop_assert_eq!(Timestamp::from_unix_ns(ns).unwrap().to_unix_ns(), ns);
        }

        #[test]
        fn header_round_trips(version in prop_oneof![Just(HeaderVersion::V1), Just(HeaderVersion::V2)],
                              type_name in "[ -~]{0,12}", device_name in "[ -~]{0,20}",
                              timestamp: u64, body_size: u64, crc: u64) {
            let header = Header {
                version,
                type_name: TypeName::new(&type_name).unwrap(),
                device_name: DeviceName::new(&device_name).unwrap(),
                timestamp: Timestamp(timestamp),
                body_size,
                crc,
            };
            prop_assert_eq!(Header::decode(&header.encode(), u64::MAX), Ok(header));
        }
    }
}
