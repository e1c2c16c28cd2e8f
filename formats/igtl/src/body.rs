//! Message contents: TRANSFORM, POSITION, STATUS and IMAGE, and every other type kept as
//! raw bytes. Each content type encodes by appending to a `Vec<u8>` and decodes from exactly
//! its bytes, so decode followed by encode gives the same bytes back.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use thiserror::Error;

use crate::header::{NameError, TypeName};

/// `TRANSFORM`.
pub const TRANSFORM: TypeName = literal("TRANSFORM");
/// `POSITION`.
pub const POSITION: TypeName = literal("POSITION");
/// `STATUS`.
pub const STATUS: TypeName = literal("STATUS");
/// `IMAGE`.
pub const IMAGE: TypeName = literal("IMAGE");

const fn literal(name: &str) -> TypeName {
    match TypeName::new(name) {
        Ok(name) => name,
        Err(_) => panic!("type name literal is not a valid name"),
    }
}

/// Why the content of a message (whose frame and CRC were right) is not valid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum BodyDecodeError {
    /// The content has the wrong length for its type.
    #[error("content of {actual} bytes where {expected} were expected")]
    Length {
        /// Length the type requires (for STATUS and IMAGE, the minimum or computed length).
        expected: u64,
        /// Length received.
        actual: u64,
    },
    /// The STATUS error name field is not ASCII with NUL padding.
    #[error("status error name: {0}")]
    StatusErrorName(NameError),
    /// The STATUS message is not NUL-terminated, or has a NUL before its end.
    #[error("status message is not a single NUL-terminated string")]
    StatusMessageTermination,
    /// The STATUS message is not UTF-8.
    #[error("status message is not UTF-8")]
    StatusMessageUtf8,
    /// An IMAGE header version other than 1.
    #[error("image header version {0} is not 1")]
    ImageVersion(u16),
    /// An IMAGE pixel format other than u8 gray or u8 RGB.
    #[error(
        "image of {components} components of scalar type {scalar_type} is not supported (u8 with 1 or 3 components)"
    )]
    ImageFormat {
        /// Components per pixel.
        components: u8,
        /// Scalar type code.
        scalar_type: u8,
    },
    /// An IMAGE endian code other than 1 (big) or 2 (little).
    #[error("image endian code {0} is not 1 or 2")]
    ImageEndian(u8),
    /// An IMAGE coordinate code other than 1 (RAS) or 2 (LPS).
    #[error("image coordinate code {0} is not 1 or 2")]
    ImageCoordinate(u8),
    /// The IMAGE subvolume does not lie inside the image.
    #[error("image subvolume lies outside the image")]
    ImageSubvolume,
    /// A v3 extended header size other than 12.
    #[error("extended header size {0} is not 12")]
    ExtendedHeaderSize(u16),
    /// The v3 sizes of the extended header do not fit the body.
    #[error("extended header, metadata header and metadata sizes exceed the body")]
    MetadataSizes,
    /// The v3 metadata header size is not 2 + 8 x count.
    #[error("metadata header size {size} does not match {count} entries")]
    MetadataHeaderSize {
        /// Metadata header size of the extended header.
        size: u16,
        /// Entry count of the metadata header.
        count: u16,
    },
    /// The v3 metadata keys and values do not add up to the metadata size.
    #[error("metadata entries do not add up to the metadata size")]
    MetadataEntrySizes,
    /// A v3 metadata key is not UTF-8.
    #[error("metadata key is not UTF-8")]
    MetadataKeyUtf8,
}

/// Why a message cannot be encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
pub enum EncodeError {
    /// A STATUS message contains a NUL (the wire terminates it with one).
    #[error("status message contains a NUL")]
    StatusMessageNul,
    /// The pixels do not match the image header.
    #[error("{actual} pixel bytes where the image header needs {expected}")]
    ImagePixels {
        /// Bytes the subvolume needs.
        expected: u64,
        /// Bytes given.
        actual: u64,
    },
    /// The subvolume does not lie inside the image.
    #[error("image subvolume lies outside the image")]
    ImageSubvolume,
    /// More than 65535 metadata entries.
    #[error("more than 65535 metadata entries")]
    MetadataCount,
    /// A metadata key longer than 65535 bytes.
    #[error("metadata key longer than 65535 bytes")]
    MetadataKey,
    /// Metadata keys and values longer than 2^32 - 1 bytes in total.
    #[error("metadata larger than 2^32 - 1 bytes")]
    MetadataSize,
}

/// A TRANSFORM body: the upper 3x4 of a 4x4 homogeneous matrix, column by column
/// (R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ), translation in mm.
///
/// By PLUS convention the device name `ProbeToTracker` carries `tracker_from_probe`: the
/// matrix maps probe coordinates into tracker coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform {
    /// The 12 values in wire order.
    pub matrix: [f32; 12],
}

impl Transform {
    /// Length of the body.
    pub const LEN: usize = 48;

    /// The identity.
    pub const IDENTITY: Self = Self {
        matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    };

    /// The transform of a row-major 4x4 matrix (its last row is ignored), rounded to f32.
    ///
    /// ```
    /// use posebus_igtl::Transform;
    /// let m = [1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0];
    /// let t = Transform::from_row_major(&m);
    /// assert_eq!(t.matrix[9..], [1.0, 2.0, 3.0]);
    /// assert_eq!(t.to_row_major(), m);
    /// ```
    pub fn from_row_major(m: &[f64; 16]) -> Self {
        let mut matrix = [0f32; 12];
        for col in 0..4 {
            for row in 0..3 {
                matrix[col * 3 + row] = m[row * 4 + col] as f32;
            }
        }
        Self { matrix }
    }

    /// The row-major 4x4 matrix, last row `0 0 0 1`.
    pub fn to_row_major(&self) -> [f64; 16] {
        let mut m = [0f64; 16];
        for col in 0..4 {
            for row in 0..3 {
                m[row * 4 + col] = f64::from(self.matrix[col * 3 + row]);
            }
        }
        m[15] = 1.0;
        m
    }

    /// The transform of a rigid motion (translation in mm), rounded to f32.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self::from_row_major(
            iso.to_homogeneous()
                .transpose()
                .as_slice()
                .try_into()
                .expect("4x4 matrix"),
        )
    }

    /// The rigid motion nearest to the matrix: the rotation is taken as a unit quaternion,
    /// so the small non-orthogonality of an f32 rotation is normalized away.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let m = self.to_row_major();
        let rotation = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let rotation =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
        Isometry3::from_parts(Translation3::new(m[3], m[7], m[11]), rotation)
    }

    fn encode(&self, out: &mut Vec<u8>) {
        for v in self.matrix {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }

    fn decode(bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        Ok(Self {
            matrix: f32s(exact::<{ Self::LEN }>(bytes)?),
        })
    }
}

/// A POSITION body: a position in mm and an orientation quaternion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Position {
    /// x, y, z in mm.
    pub pos_mm: [f32; 3],
    /// The quaternion in wire order: qx, qy, qz, w.
    pub quat_xyzw: [f32; 4],
}

impl Position {
    /// Length of the body.
    pub const LEN: usize = 28;

    fn encode(&self, out: &mut Vec<u8>) {
        for v in self.pos_mm.iter().chain(&self.quat_xyzw) {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }

    fn decode(bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        let v: [f32; 7] = f32s(exact::<{ Self::LEN }>(bytes)?);
        Ok(Self {
            pos_mm: [v[0], v[1], v[2]],
            quat_xyzw: [v[3], v[4], v[5], v[6]],
        })
    }
}

/// A STATUS code. Codes this side does not know are kept as they are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct StatusCode(pub u16);

impl StatusCode {
    /// Invalid.
    pub const INVALID: Self = Self(0);
    /// OK.
    pub const OK: Self = Self(1);
    /// Unknown error.
    pub const UNKNOWN_ERROR: Self = Self(2);
    /// Panic (emergency).
    pub const PANIC: Self = Self(3);
    /// Not found.
    pub const NOT_FOUND: Self = Self(4);
    /// Access denied.
    pub const ACCESS_DENIED: Self = Self(5);
    /// Busy.
    pub const BUSY: Self = Self(6);
    /// Time out / connection lost.
    pub const TIME_OUT: Self = Self(7);
    /// Overflow / cannot be reached.
    pub const OVERFLOW: Self = Self(8);
    /// Checksum error.
    pub const CHECKSUM_ERROR: Self = Self(9);
    /// Configuration error.
    pub const CONFIG_ERROR: Self = Self(10);
    /// Not enough resources (memory, storage, ...).
    pub const RESOURCE_ERROR: Self = Self(11);
    /// Illegal or unknown instruction.
    pub const UNKNOWN_INSTRUCTION: Self = Self(12);
    /// Device not ready (starting up).
    pub const NOT_READY: Self = Self(13);
    /// Manual mode (device does not accept commands).
    pub const MANUAL_MODE: Self = Self(14);
    /// Device disabled.
    pub const DISABLED: Self = Self(15);
    /// Device not present.
    pub const NOT_PRESENT: Self = Self(16);
    /// Device version not known.
    pub const UNKNOWN_VERSION: Self = Self(17);
    /// Hardware failure.
    pub const HARDWARE_FAILURE: Self = Self(18);
    /// Exiting / shutting down.
    pub const SHUTTING_DOWN: Self = Self(19);

    /// A short name of a code of the specification, `None` for others.
    pub const fn name(self) -> Option<&'static str> {
        const NAMES: [&str; 20] = [
            "invalid",
            "ok",
            "unknown error",
            "panic",
            "not found",
            "access denied",
            "busy",
            "time out",
            "overflow",
            "checksum error",
            "configuration error",
            "resource error",
            "unknown instruction",
            "device not ready",
            "manual mode",
            "device disabled",
            "device not present",
            "unknown version",
            "hardware failure",
            "shutting down",
        ];
        if (self.0 as usize) < NAMES.len() {
            Some(NAMES[self.0 as usize])
        } else {
            None
        }
    }
}

/// A STATUS body: `u16 code | i64 subcode | char[20] error name | NUL-terminated message`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Status {
    /// The status code.
    pub code: StatusCode,
    /// A device-specific subcode.
    pub subcode: i64,
    /// A short error name, at most 20 ASCII bytes.
    pub error_name: crate::header::Name<20>,
    /// The message (without its NUL terminator).
    pub message: String,
}

impl Status {
    /// Length of the fixed part (the message and its NUL follow).
    pub const FIXED_LEN: usize = 30;

    /// An OK status with no error name and an empty message (PlusServer's keep-alive).
    pub fn ok() -> Self {
        Self {
            code: StatusCode::OK,
            subcode: 0,
            error_name: crate::header::Name::default(),
            message: String::new(),
        }
    }

    fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        if self.message.as_bytes().contains(&0) {
            return Err(EncodeError::StatusMessageNul);
        }
        out.extend_from_slice(&self.code.0.to_be_bytes());
        out.extend_from_slice(&self.subcode.to_be_bytes());
        out.extend_from_slice(self.error_name.as_wire());
        out.extend_from_slice(self.message.as_bytes());
        out.push(0);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        let Some((fixed, text)) = bytes.split_first_chunk::<{ Self::FIXED_LEN }>() else {
            return Err(BodyDecodeError::Length {
                expected: Self::FIXED_LEN as u64 + 1,
                actual: bytes.len() as u64,
            });
        };
        let code = StatusCode(u16::from_be_bytes([fixed[0], fixed[1]]));
        let subcode = i64::from_be_bytes(fixed[2..10].try_into().expect("8 bytes"));
        let error_name =
            crate::header::Name::from_wire(fixed[10..30].try_into().expect("20 bytes"))
                .map_err(BodyDecodeError::StatusErrorName)?;
        let Some((0, text)) = text.split_last() else {
            return Err(BodyDecodeError::StatusMessageTermination);
        };
        if text.contains(&0) {
            return Err(BodyDecodeError::StatusMessageTermination);
        }
        let message = std::str::from_utf8(text)
            .map_err(|_| BodyDecodeError::StatusMessageUtf8)?
            .to_owned();
        Ok(Self {
            code,
            subcode,
            error_name,
            message,
        })
    }
}

/// The pixel formats supported: 8-bit unsigned scalars (scalar type 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// One u8 component per pixel.
    Gray8,
    /// Three u8 components (R, G, B) per pixel.
    Rgb8,
}

impl PixelFormat {
    /// Components per pixel.
    pub const fn components(self) -> u8 {
        match self {
            Self::Gray8 => 1,
            Self::Rgb8 => 3,
        }
    }
}

/// Byte order of multi-byte scalars (irrelevant for u8, but carried on the wire).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Endian {
    /// Code 1.
    Big,
    /// Code 2.
    Little,
}

/// The patient coordinate system of the image matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Coordinate {
    /// Code 1: right, anterior, superior.
    Ras,
    /// Code 2: left, posterior, superior.
    Lps,
}

/// The 72-byte IMAGE header: `u16 version=1 | u8 components | u8 scalar type | u8 endian |
/// u8 coordinate | u16 size[3] | f32 matrix[12] | u16 subvolume offset[3] | u16 subvolume
/// size[3]`. The pixels of the subvolume follow it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageHeader {
    /// Components and scalar type.
    pub format: PixelFormat,
    /// Scalar byte order.
    pub endian: Endian,
    /// Coordinate system of `matrix`.
    pub coordinate: Coordinate,
    /// Image size in pixels (i, j, k).
    pub size: [u16; 3],
    /// i direction x spacing, j direction x spacing, k direction x spacing, origin (mm).
    pub matrix: [f32; 12],
    /// Offset of the subvolume carried in the message.
    pub subvolume_offset: [u16; 3],
    /// Size of the subvolume carried in the message.
    pub subvolume_size: [u16; 3],
}

impl ImageHeader {
    /// Length of the image header.
    pub const LEN: usize = 72;

    /// The header of a whole 2D image of `width` x `height` pixels with spacing 1 mm, origin
    /// 0, little endian, RAS: the subvolume is the whole image.
    pub fn whole_2d(format: PixelFormat, width: u16, height: u16) -> Self {
        Self {
            format,
            endian: Endian::Little,
            coordinate: Coordinate::Ras,
            size: [width, height, 1],
            matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            subvolume_offset: [0; 3],
            subvolume_size: [width, height, 1],
        }
    }

    /// Bytes of pixels the subvolume needs.
    pub fn pixel_len(&self) -> u64 {
        self.subvolume_size
            .iter()
            .map(|&s| u64::from(s))
            .product::<u64>()
            * u64::from(self.format.components())
    }

    fn subvolume_inside(&self) -> bool {
        (0..3).all(|i| {
            u32::from(self.subvolume_offset[i]) + u32::from(self.subvolume_size[i])
                <= u32::from(self.size[i])
        })
    }

    /// The 72 bytes of the header.
    ///
    /// # Errors
    /// [`EncodeError::ImageSubvolume`] if the subvolume does not lie inside the image.
    pub fn encode(&self) -> Result<[u8; Self::LEN], EncodeError> {
        if !self.subvolume_inside() {
            return Err(EncodeError::ImageSubvolume);
        }
        let mut out = [0u8; Self::LEN];
        out[0..2].copy_from_slice(&1u16.to_be_bytes());
        out[2] = self.format.components();
        out[3] = 3;
        out[4] = match self.endian {
            Endian::Big => 1,
            Endian::Little => 2,
        };
        out[5] = match self.coordinate {
            Coordinate::Ras => 1,
            Coordinate::Lps => 2,
        };
        put_u16s(&mut out[6..12], &self.size);
        for (chunk, v) in out[12..60].chunks_exact_mut(4).zip(self.matrix) {
            chunk.copy_from_slice(&v.to_be_bytes());
        }
        put_u16s(&mut out[60..66], &self.subvolume_offset);
        put_u16s(&mut out[66..72], &self.subvolume_size);
        Ok(out)
    }

    /// The header in the first 72 bytes of an IMAGE body.
    ///
    /// # Errors
    /// [`BodyDecodeError`] for a short body, a version other than 1, an unsupported pixel
    /// format, unknown endian or coordinate codes, or a subvolume outside the image.
    pub fn decode(bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        let Some(b) = bytes.first_chunk::<{ Self::LEN }>() else {
            return Err(BodyDecodeError::Length {
                expected: Self::LEN as u64,
                actual: bytes.len() as u64,
            });
        };
        let version = u16::from_be_bytes([b[0], b[1]]);
        if version != 1 {
            return Err(BodyDecodeError::ImageVersion(version));
        }
        let format = match (b[2], b[3]) {
            (1, 3) => PixelFormat::Gray8,
            (3, 3) => PixelFormat::Rgb8,
            (components, scalar_type) => {
                return Err(BodyDecodeError::ImageFormat {
                    components,
                    scalar_type,
                });
            }
        };
        let endian = match b[4] {
            1 => Endian::Big,
            2 => Endian::Little,
            code => return Err(BodyDecodeError::ImageEndian(code)),
        };
        let coordinate = match b[5] {
            1 => Coordinate::Ras,
            2 => Coordinate::Lps,
            code => return Err(BodyDecodeError::ImageCoordinate(code)),
        };
        let header = Self {
            format,
            endian,
            coordinate,
            size: get_u16s(&b[6..12]),
            matrix: f32s(&b[12..60]),
            subvolume_offset: get_u16s(&b[60..66]),
            subvolume_size: get_u16s(&b[66..72]),
        };
        if !header.subvolume_inside() {
            return Err(BodyDecodeError::ImageSubvolume);
        }
        Ok(header)
    }
}

/// An IMAGE body that owns its pixels (as decoded).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// The image header.
    pub header: ImageHeader,
    /// The subvolume's pixels, i fastest, components interleaved.
    pub pixels: Vec<u8>,
}

impl Image {
    fn decode(bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        let header = ImageHeader::decode(bytes)?;
        let pixels = &bytes[ImageHeader::LEN..];
        let expected = header.pixel_len();
        if pixels.len() as u64 != expected {
            return Err(BodyDecodeError::Length {
                expected: ImageHeader::LEN as u64 + expected,
                actual: bytes.len() as u64,
            });
        }
        Ok(Self {
            header,
            pixels: pixels.to_vec(),
        })
    }
}

/// The content of a message.
#[derive(Clone, Debug, PartialEq)]
pub enum Body {
    /// `TRANSFORM`.
    Transform(Transform),
    /// `POSITION`.
    Position(Position),
    /// `STATUS`.
    Status(Status),
    /// `IMAGE` (u8 gray or RGB).
    Image(Image),
    /// Any other type (`GET_STATUS`, `STT_TDATA`, `STP_TDATA`, ...), its content as is.
    Other {
        /// The message type.
        type_name: TypeName,
        /// The content.
        bytes: Vec<u8>,
    },
}

impl Body {
    /// The message type of the body.
    pub fn type_name(&self) -> TypeName {
        match self {
            Self::Transform(_) => TRANSFORM,
            Self::Position(_) => POSITION,
            Self::Status(_) => STATUS,
            Self::Image(_) => IMAGE,
            Self::Other { type_name, .. } => *type_name,
        }
    }

    /// A body-less message a client sends, such as `GET_STATUS` or `STP_TDATA`.
    pub fn empty(type_name: TypeName) -> Self {
        Self::Other {
            type_name,
            bytes: Vec::new(),
        }
    }

    /// Appends the content's bytes to `out`.
    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        match self {
            Self::Transform(t) => t.encode(out),
            Self::Position(p) => p.encode(out),
            Self::Status(s) => s.encode(out)?,
            Self::Image(image) => {
                check_pixels(&image.header, &image.pixels)?;
                out.extend_from_slice(&image.header.encode()?);
                out.extend_from_slice(&image.pixels);
            }
            Self::Other { bytes, .. } => out.extend_from_slice(bytes),
        }
        Ok(())
    }

    /// The content of type `type_name` in `bytes`.
    pub(crate) fn decode(type_name: TypeName, bytes: &[u8]) -> Result<Self, BodyDecodeError> {
        Ok(match type_name {
            TRANSFORM => Self::Transform(Transform::decode(bytes)?),
            POSITION => Self::Position(Position::decode(bytes)?),
            STATUS => Self::Status(Status::decode(bytes)?),
            IMAGE => Self::Image(Image::decode(bytes)?),
            type_name => Self::Other {
                type_name,
                bytes: bytes.to_vec(),
            },
        })
    }
}

/// Checks that `pixels` is what `header` describes.
pub(crate) fn check_pixels(header: &ImageHeader, pixels: &[u8]) -> Result<(), EncodeError> {
    let expected = header.pixel_len();
    if pixels.len() as u64 != expected {
        return Err(EncodeError::ImagePixels {
            expected,
            actual: pixels.len() as u64,
        });
    }
    Ok(())
}

fn exact<const M: usize>(bytes: &[u8]) -> Result<&[u8; M], BodyDecodeError> {
    bytes.try_into().map_err(|_| BodyDecodeError::Length {
        expected: M as u64,
        actual: bytes.len() as u64,
    })
}

/// `M` big-endian f32 from the first `4 * M` bytes.
fn f32s<const M: usize>(bytes: &[u8]) -> [f32; M] {
    let mut out = [0f32; M];
    for (v, chunk) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *v = f32::from_be_bytes(chunk.try_into().expect("4 bytes"));
    }
    out
}

fn put_u16s(out: &mut [u8], values: &[u16; 3]) {
    for (chunk, v) in out.chunks_exact_mut(2).zip(values) {
        chunk.copy_from_slice(&v.to_be_bytes());
    }
}

fn get_u16s(bytes: &[u8]) -> [u16; 3] {
    let mut out = [0u16; 3];
    for (v, chunk) in out.iter_mut().zip(bytes.chunks_exact(2)) {
        *v = u16::from_be_bytes([chunk[0], chunk[1]]);
    }
    out
}
