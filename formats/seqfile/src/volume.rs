//! 3-D image volumes (a CT, an MR, a phantom's model): MetaIO (`.mha`, `.mhd` with its raw
//! data file) and NRRD (`.nrrd`, `.nhdr` with its data file), read; MetaIO written.
//!
//! A volume is a grid of scalar voxels (`x` fastest, then `y`, then `z`) placed in a
//! physical frame, millimetres: voxel `(i, j, k)` is at
//! `origin + i * spacing[0] * axis[0] + j * spacing[1] * axis[1] + k * spacing[2] * axis[2]`,
//! the axes being the columns of [`Volume::direction`]. The physical frame is ITK's and
//! MetaIO's: LPS (x towards the patient's left, y posterior, z superior). A NRRD file in
//! another space (`right-anterior-superior`, `left-anterior-superior`) is turned into LPS
//! when read, so model points given in the usual LPS coordinates of a volume (what ITK,
//! PLUS and the `.mha` file say) land where they belong whatever the file's format.
//!
//! Element types: 8, 16 and 32-bit integers (signed or not), 32 and 64-bit floats, in either
//! byte order; one channel. Data raw or compressed (MetaIO `CompressedData = True`: zlib;
//! NRRD `encoding: gzip`). Decompression is bounded by the size the header gives, and
//! nothing is allocated from the header before the data is seen to be that large.
//!
//! ```
//! use posebus_seqfile::volume::Volume;
//!
//! let volume = Volume::new([4, 3, 2], [0.5, 1.0, 2.0], [10.0, 20.0, 30.0], (0..24).map(|v| v as f32).collect())?;
//! let bytes = volume.to_metaio();
//! let again = Volume::parse(&bytes, None)?;
//! assert_eq!(again, volume);
//! // Voxel (1, 0, 0) is half a millimetre along x from the origin.
//! assert_eq!(again.value_at([10.5, 20.0, 30.0]), Some(1.0));
//! // Half-way between voxels, the value is interpolated.
//! assert_eq!(again.value_at([10.25, 20.0, 30.0]), Some(0.5));
//! # Ok::<(), posebus_seqfile::volume::VolumeError>(())
//! ```

use std::io::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point3, Vector3};

use crate::inflate::{self, Outcome};

/// The most voxels a volume may have (a 1024 x 1024 x 512 CT is 537 million).
pub const MAX_VOXELS: usize = 1 << 30;

/// A 3-D scalar volume placed in the physical (LPS) frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    size: [usize; 3],
    spacing_mm: [f64; 3],
    origin_mm: [f64; 3],
    /// Columns: the directions of the voxel axes i, j, k in the physical frame.
    direction: Matrix3<f64>,
    voxels: Vec<f32>,
}

/// What is wrong with a volume file, or with a volume made from parts.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VolumeError {
    /// The file (or its detached data file) cannot be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A header line is malformed, or holds a value its key cannot have.
    #[error("line {line}: {message}")]
    Header {
        /// The line (1-based).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The header is well formed but describes something this reader does not read (a 2-D
    /// image, several channels, ASCII data, a list of data files, ...).
    #[error("{0}")]
    Unsupported(String),
    /// The header lacks a key, or its keys contradict each other.
    #[error("{0}")]
    Inconsistent(String),
    /// The voxel data is shorter than the header says, corrupt, or longer.
    #[error("{0}")]
    Data(String),
}

impl VolumeError {
    fn at(path: &Path, source: std::io::Error) -> Self {
        VolumeError::Io {
            path: path.to_owned(),
            source,
        }
    }
}

impl Volume {
    /// A volume of `size` voxels (`voxels` in file order: x fastest), axis-aligned with the
    /// physical frame.
    ///
    /// # Errors
    /// [`VolumeError::Inconsistent`] when `voxels` does not hold `size` voxels, a size is
    /// zero, a spacing is not positive, or a number is not finite.
    pub fn new(
        size: [usize; 3],
        spacing_mm: [f64; 3],
        origin_mm: [f64; 3],
        voxels: Vec<f32>,
    ) -> Result<Volume, VolumeError> {
        Volume::with_direction(size, spacing_mm, origin_mm, Matrix3::identity(), voxels)
    }

    /// A volume whose voxel axes point along the columns of `direction` (orthonormal).
    ///
    /// # Errors
    /// As [`new`](Self::new), and when `direction` is not orthonormal.
    pub fn with_direction(
        size: [usize; 3],
        spacing_mm: [f64; 3],
        origin_mm: [f64; 3],
        direction: Matrix3<f64>,
        voxels: Vec<f32>,
    ) -> Result<Volume, VolumeError> {
        let count = voxel_count(size)?;
        if voxels.len() != count {
            return Err(VolumeError::Inconsistent(format!(
                "{} voxels for a size of {} x {} x {}",
                voxels.len(),
                size[0],
                size[1],
                size[2]
            )));
        }
        if !spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(VolumeError::Inconsistent(format!(
                "the spacing {spacing_mm:?} must be positive"
            )));
        }
        if !origin_mm
            .iter()
            .chain(direction.iter())
            .all(|v| v.is_finite())
        {
            return Err(VolumeError::Inconsistent(
                "the origin or the direction holds a value that is not a finite number".into(),
            ));
        }
        if (direction.transpose() * direction - Matrix3::identity()).amax() > 1e-3 {
            return Err(VolumeError::Inconsistent(format!(
                "the direction {:?} is not orthonormal",
                direction.as_slice()
            )));
        }
        Ok(Volume {
            size,
            spacing_mm,
            origin_mm,
            direction,
            voxels,
        })
    }

    /// Reads a volume file: MetaIO or NRRD, told apart by the content. A detached data file
    /// (`ElementDataFile = name.raw`, `data file: name.raw`) is read from beside the header.
    ///
    /// # Errors
    /// [`VolumeError`] saying what is wrong, and where.
    pub fn read(path: impl AsRef<Path>) -> Result<Volume, VolumeError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| VolumeError::at(path, e))?;
        let folder = path.parent().unwrap_or(Path::new("."));
        Volume::parse(&bytes, Some(folder))
    }

    /// Parses the bytes of a volume file. `folder` is where a detached data file is looked
    /// for (`None`: a detached data file is an error).
    ///
    /// # Errors
    /// [`VolumeError`] saying what is wrong, and where.
    pub fn parse(bytes: &[u8], folder: Option<&Path>) -> Result<Volume, VolumeError> {
        if crate::nrrd::is_nrrd(bytes) {
            parse_nrrd(bytes, folder)
        } else {
            parse_metaio(bytes, folder)
        }
    }

    /// The number of voxels along i, j, k.
    pub fn size(&self) -> [usize; 3] {
        self.size
    }

    /// The distance between voxel centres along i, j, k, mm.
    pub fn spacing_mm(&self) -> [f64; 3] {
        self.spacing_mm
    }

    /// The centre of voxel (0, 0, 0), physical frame, mm.
    pub fn origin_mm(&self) -> [f64; 3] {
        self.origin_mm
    }

    /// The directions of the voxel axes i, j, k (its columns) in the physical frame.
    pub fn direction(&self) -> &Matrix3<f64> {
        &self.direction
    }

    /// The voxels in file order (i fastest).
    pub fn voxels(&self) -> &[f32] {
        &self.voxels
    }

    /// The voxel `(i, j, k)`.
    pub fn voxel(&self, i: usize, j: usize, k: usize) -> Option<f32> {
        if i >= self.size[0] || j >= self.size[1] || k >= self.size[2] {
            return None;
        }
        Some(self.voxels[(k * self.size[1] + j) * self.size[0] + i])
    }

    /// The physical point of the (fractional) voxel index `index`, mm.
    pub fn physical_of(&self, index: [f64; 3]) -> Point3<f64> {
        let scaled = Vector3::from_fn(|r, _| index[r] * self.spacing_mm[r]);
        Point3::from(Vector3::from(self.origin_mm) + self.direction * scaled)
    }

    /// The fractional voxel index of the physical point `point_mm`.
    pub fn index_of(&self, point_mm: [f64; 3]) -> [f64; 3] {
        let local =
            self.direction.transpose() * (Vector3::from(point_mm) - Vector3::from(self.origin_mm));
        [0, 1, 2].map(|r| local[r] / self.spacing_mm[r])
    }

    /// The corners of the box the voxel centres span, smallest and largest physical
    /// coordinates (axis-aligned in the physical frame), mm.
    pub fn bounds_mm(&self) -> ([f64; 3], [f64; 3]) {
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for corner in 0..8 {
            let index = [0, 1, 2].map(|axis| {
                if corner & (1 << axis) == 0 {
                    0.0
                } else {
                    (self.size[axis] - 1) as f64
                }
            });
            let p = self.physical_of(index);
            for r in 0..3 {
                min[r] = min[r].min(p[r]);
                max[r] = max[r].max(p[r]);
            }
        }
        (min, max)
    }

    /// The value at the physical point `point_mm`, trilinearly interpolated between the
    /// eight nearest voxel centres; `None` outside the box of voxel centres.
    pub fn value_at(&self, point_mm: [f64; 3]) -> Option<f32> {
        self.value_at_index(self.index_of(point_mm))
    }

    /// The value at the fractional voxel index `index` (see [`value_at`](Self::value_at)).
    pub fn value_at_index(&self, index: [f64; 3]) -> Option<f32> {
        let mut base = [0usize; 3];
        let mut frac = [0.0f32; 3];
        for axis in 0..3 {
            let last = (self.size[axis] - 1) as f64;
            // Within half a millionth of a voxel of the edge counts as on it.
            let x = index[axis];
            if !(-1e-6..=last + 1e-6).contains(&x) {
                return None;
            }
            let x = x.clamp(0.0, last);
            // Truncation is the floor of a non-negative number (and needs no libm call).
            let b = (x as usize).min(self.size[axis].saturating_sub(2));
            base[axis] = b;
            frac[axis] = (x - b as f64) as f32;
        }
        let [nx, ny, _] = self.size;
        let step = [
            usize::from(self.size[0] > 1),
            usize::from(self.size[1] > 1) * nx,
            usize::from(self.size[2] > 1) * nx * ny,
        ];
        let at = (base[2] * ny + base[1]) * nx + base[0];
        let v = |di: usize, dj: usize, dk: usize| {
            self.voxels[at + di * step[0] + dj * step[1] + dk * step[2]]
        };
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let [fx, fy, fz] = frac;
        let c00 = lerp(v(0, 0, 0), v(1, 0, 0), fx);
        let c10 = lerp(v(0, 1, 0), v(1, 1, 0), fx);
        let c01 = lerp(v(0, 0, 1), v(1, 0, 1), fx);
        let c11 = lerp(v(0, 1, 1), v(1, 1, 1), fx);
        Some(lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz))
    }

    /// The value below which `fraction` of the voxels lie (0.5: the median), from a
    /// 4096-bin histogram over the range of values.
    pub fn percentile(&self, fraction: f64) -> f32 {
        let (lo, hi) = self
            .voxels
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        if hi <= lo || !hi.is_finite() {
            return lo;
        }
        const BINS: usize = 4096;
        let mut histogram = vec![0u64; BINS];
        let scale = (BINS - 1) as f32 / (hi - lo);
        for &v in &self.voxels {
            histogram[((v - lo) * scale) as usize] += 1;
        }
        let wanted = (fraction.clamp(0.0, 1.0) * self.voxels.len() as f64).ceil() as u64;
        let mut seen = 0;
        for (bin, count) in histogram.iter().enumerate() {
            seen += count;
            if seen >= wanted.max(1) {
                return lo + bin as f32 / scale;
            }
        }
        hi
    }

    /// The volume as a MetaIO file (`.mha`): a text header and the voxels, zlib-compressed,
    /// as `MET_SHORT` when every voxel is a 16-bit integer, else `MET_FLOAT`.
    pub fn to_metaio(&self) -> Vec<u8> {
        let as_short = self
            .voxels
            .iter()
            .all(|&v| v.fract() == 0.0 && (-32768.0..=32767.0).contains(&v));
        let mut raw = Vec::with_capacity(self.voxels.len() * if as_short { 2 } else { 4 });
        for &v in &self.voxels {
            if as_short {
                raw.extend_from_slice(&(v as i16).to_le_bytes());
            } else {
                raw.extend_from_slice(&v.to_le_bytes());
            }
        }
        let mut encoder = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::new(6));
        encoder.write_all(&raw).expect("writing to memory");
        let compressed = encoder.finish().expect("writing to memory");
        let numbers = |values: &[f64]| {
            values
                .iter()
                .map(|v| format!("{v}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let header = format!(
            "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n\
             CompressedData = True\nCompressedDataSize = {}\nTransformMatrix = {}\nOffset = {}\n\
             CenterOfRotation = 0 0 0\nAnatomicalOrientation = {}\nElementSpacing = {}\n\
             DimSize = {} {} {}\nElementType = {}\nElementDataFile = LOCAL\n",
            compressed.len(),
            numbers(self.direction.as_slice()),
            numbers(&self.origin_mm),
            anatomical_orientation(&self.direction),
            numbers(&self.spacing_mm),
            self.size[0],
            self.size[1],
            self.size[2],
            if as_short { "MET_SHORT" } else { "MET_FLOAT" },
        );
        let mut bytes = header.into_bytes();
        bytes.extend_from_slice(&compressed);
        bytes
    }

    /// Writes the volume as a MetaIO file (see [`to_metaio`](Self::to_metaio)).
    ///
    /// # Errors
    /// [`VolumeError::Io`] when the file cannot be written.
    pub fn write_metaio(&self, path: impl AsRef<Path>) -> Result<(), VolumeError> {
        let path = path.as_ref();
        std::fs::write(path, self.to_metaio()).map_err(|e| VolumeError::at(path, e))
    }
}

/// MetaIO's `AnatomicalOrientation` (what ITK writes): for each voxel axis, the letter of
/// the side it comes *from* (an axis along +x, towards the left, comes from the Right).
fn anatomical_orientation(direction: &Matrix3<f64>) -> String {
    (0..3)
        .map(|axis| {
            let column = direction.column(axis);
            let dominant = column.iamax();
            let positive = column[dominant] > 0.0;
            match (dominant, positive) {
                (0, true) => 'R',
                (0, false) => 'L',
                (1, true) => 'A',
                (1, false) => 'P',
                (_, true) => 'I',
                (_, false) => 'S',
            }
        })
        .collect()
}

fn voxel_count(size: [usize; 3]) -> Result<usize, VolumeError> {
    let count = size
        .iter()
        .try_fold(1usize, |n, &s| n.checked_mul(s))
        .filter(|&n| n <= MAX_VOXELS);
    match count {
        Some(0) => Err(VolumeError::Inconsistent(format!(
            "the size {} x {} x {} has no voxels",
            size[0], size[1], size[2]
        ))),
        Some(n) => Ok(n),
        None => Err(VolumeError::Unsupported(format!(
            "the size {} x {} x {} is more than {MAX_VOXELS} voxels",
            size[0], size[1], size[2]
        ))),
    }
}

/// The element types read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Element {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Element {
    fn bytes(self) -> usize {
        match self {
            Element::I8 | Element::U8 => 1,
            Element::I16 | Element::U16 => 2,
            Element::I32 | Element::U32 | Element::F32 => 4,
            Element::F64 => 8,
        }
    }

    fn from_metaio(name: &str) -> Option<Element> {
        Some(match name {
            "MET_CHAR" => Element::I8,
            "MET_UCHAR" => Element::U8,
            "MET_SHORT" => Element::I16,
            "MET_USHORT" => Element::U16,
            "MET_INT" => Element::I32,
            "MET_UINT" => Element::U32,
            "MET_FLOAT" => Element::F32,
            "MET_DOUBLE" => Element::F64,
            _ => return None,
        })
    }

    /// NRRD's type names (the format's table, all spellings).
    fn from_nrrd(name: &str) -> Option<Element> {
        Some(match name {
            "signed char" | "int8" | "int8_t" => Element::I8,
            "uchar" | "unsigned char" | "uint8" | "uint8_t" => Element::U8,
            "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
                Element::I16
            }
            "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
                Element::U16
            }
            "int" | "signed int" | "int32" | "int32_t" => Element::I32,
            "uint" | "unsigned int" | "uint32" | "uint32_t" => Element::U32,
            "float" => Element::F32,
            "double" => Element::F64,
            _ => return None,
        })
    }

    /// The voxels of `raw` (exactly `count` elements), as f32.
    fn decode(self, raw: &[u8], big_endian: bool) -> Vec<f32> {
        let n = self.bytes();
        raw.chunks_exact(n)
            .map(|c| {
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(c);
                if big_endian {
                    b[..n].reverse();
                }
                match self {
                    Element::I8 => f32::from(b[0] as i8),
                    Element::U8 => f32::from(b[0]),
                    Element::I16 => f32::from(i16::from_le_bytes([b[0], b[1]])),
                    Element::U16 => f32::from(u16::from_le_bytes([b[0], b[1]])),
                    Element::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
                    Element::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
                    Element::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                    Element::F64 => f64::from_le_bytes(b) as f32,
                }
            })
            .collect()
    }
}

/// How the voxel bytes are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Raw,
    Zlib,
    Gzip,
}

/// Where the voxel bytes are.
enum DataSource {
    /// After the header, from this byte.
    Local(usize),
    /// In a file beside the header, after `skip` bytes (`None`: the data is the end of the
    /// file).
    Detached { name: String, skip: Option<usize> },
}

/// What both headers say about the data, once parsed.
struct Layout {
    size: [usize; 3],
    spacing_mm: [f64; 3],
    origin_mm: [f64; 3],
    direction: Matrix3<f64>,
    element: Element,
    big_endian: bool,
    encoding: Encoding,
    /// The compressed stream's length, if the header says.
    compressed_bytes: Option<usize>,
    source: DataSource,
}

/// A header line: its number, key and value.
type HeaderLine = (usize, String, String);

/// The header's lines, and where the data starts.
fn header_lines(
    bytes: &[u8],
    separator: &str,
    skip_first: bool,
    ends_header: impl Fn(&str, &str) -> bool,
) -> Result<(Vec<HeaderLine>, usize), VolumeError> {
    let mut lines = Vec::new();
    let mut pos = 0;
    for (index, raw_line) in bytes.split_inclusive(|&b| b == b'\n').enumerate() {
        pos += raw_line.len();
        let line = index + 1;
        if skip_first && index == 0 {
            continue;
        }
        let text = std::str::from_utf8(raw_line).map_err(|_| VolumeError::Header {
            line,
            message: "not valid UTF-8 (is this a volume file?)".into(),
        })?;
        let text = text.trim();
        if separator == ":" && text.is_empty() {
            return Ok((lines, pos)); // NRRD: a blank line ends the header
        }
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        // NRRD's `key:=value` lines are key/value pairs of the user's, not fields.
        if separator == ":" && text.contains(":=") && !text.contains(": ") {
            continue;
        }
        let Some((key, value)) = text.split_once(separator) else {
            return Err(VolumeError::Header {
                line,
                message: format!("not a `key{separator} value` line"),
            });
        };
        let (key, value) = (key.trim().to_string(), value.trim().to_string());
        if lines.iter().any(|(_, k, _)| *k == key) {
            return Err(VolumeError::Header {
                line,
                message: format!("{key} again"),
            });
        }
        let last = ends_header(&key, &value);
        lines.push((line, key, value));
        if last {
            return Ok((lines, pos));
        }
    }
    Ok((lines, pos))
}

fn find<'a>(lines: &'a [HeaderLine], key: &str) -> Option<&'a HeaderLine> {
    lines.iter().find(|(_, k, _)| k == key)
}

fn required<'a>(lines: &'a [HeaderLine], key: &str) -> Result<&'a HeaderLine, VolumeError> {
    find(lines, key).ok_or_else(|| VolumeError::Inconsistent(format!("the header has no {key}")))
}

/// Refuses a header whose dimension line (`NDims`, `dimension`) is not 3; `separator` is
/// how the format writes it (for the message).
fn three_dimensions((line, key, value): &HeaderLine, separator: &str) -> Result<(), VolumeError> {
    if value == "3" {
        Ok(())
    } else {
        Err(VolumeError::Unsupported(format!(
            "line {line}: {key}{separator} {value}: not a 3-D volume"
        )))
    }
}

fn numbers<const N: usize>(line: usize, key: &str, value: &str) -> Result<[f64; N], VolumeError> {
    let values: Vec<f64> = value
        .split(|c: char| c.is_whitespace() || c == ',' || c == '(' || c == ')')
        .filter(|s| !s.is_empty())
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| VolumeError::Header {
            line,
            message: format!("{key} = {value:?}: not {N} numbers"),
        })?;
    let values: [f64; N] = values
        .try_into()
        .map_err(|v: Vec<f64>| VolumeError::Header {
            line,
            message: format!("{key} = {value:?}: {} numbers, not {N}", v.len()),
        })?;
    if values.iter().all(|v| v.is_finite()) {
        Ok(values)
    } else {
        Err(VolumeError::Header {
            line,
            message: format!("{key} = {value:?}: not a finite number"),
        })
    }
}

fn sizes(line: usize, key: &str, value: &str) -> Result<[usize; 3], VolumeError> {
    let parts: Vec<&str> = value.split_whitespace().collect();
    let bad = || VolumeError::Header {
        line,
        message: format!("{key} = {value:?}: not three voxel counts"),
    };
    if parts.len() != 3 {
        return Err(if parts.len() == 2 || parts.len() > 3 {
            VolumeError::Unsupported(format!(
                "line {line}: {key} = {value:?}: a 3-D volume has three sizes"
            ))
        } else {
            bad()
        });
    }
    let mut size = [0; 3];
    for (s, p) in size.iter_mut().zip(parts) {
        *s = p.parse().map_err(|_| bad())?;
    }
    Ok(size)
}

fn boolean(line: usize, key: &str, value: &str) -> Result<bool, VolumeError> {
    match value.to_ascii_lowercase().as_str() {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        _ => Err(VolumeError::Header {
            line,
            message: format!("{key} = {value:?}: not True or False"),
        }),
    }
}

fn parse_metaio(bytes: &[u8], folder: Option<&Path>) -> Result<Volume, VolumeError> {
    let (lines, data_start) = header_lines(bytes, "=", false, |key, _| key == "ElementDataFile")?;
    let get = |key: &str| find(&lines, key);
    let any = |keys: &[&str]| keys.iter().find_map(|k| get(k));
    if lines.is_empty() {
        return Err(VolumeError::Inconsistent(
            "not a MetaIO or NRRD volume: no header".into(),
        ));
    }
    if let Some((line, _, value)) = get("ObjectType")
        && value != "Image"
    {
        return Err(VolumeError::Unsupported(format!(
            "line {line}: ObjectType = {value}: not an image"
        )));
    }
    let require = |key: &str| required(&lines, key);
    three_dimensions(require("NDims")?, " =")?;
    let (line, key, value) = require("DimSize")?;
    let size = sizes(*line, key, value)?;
    let spacing_mm = match any(&["ElementSpacing", "ElementSize"]) {
        Some((line, key, value)) => numbers::<3>(*line, key, value)?,
        None => [1.0; 3],
    };
    let origin_mm = match any(&["Offset", "Origin", "Position"]) {
        Some((line, key, value)) => numbers::<3>(*line, key, value)?,
        None => [0.0; 3],
    };
    let direction = match any(&["TransformMatrix", "Rotation", "Orientation"]) {
        // The axes one after the other: the matrix's columns.
        Some((line, key, value)) => Matrix3::from_column_slice(&numbers::<9>(*line, key, value)?),
        None => Matrix3::identity(),
    };
    let (line, _, element_type) = require("ElementType")?;
    let element = Element::from_metaio(element_type).ok_or_else(|| {
        VolumeError::Unsupported(format!(
            "line {line}: ElementType = {element_type}: not one of MET_CHAR, MET_UCHAR, \
             MET_SHORT, MET_USHORT, MET_INT, MET_UINT, MET_FLOAT, MET_DOUBLE"
        ))
    })?;
    if let Some((line, _, channels)) = get("ElementNumberOfChannels")
        && channels != "1"
    {
        return Err(VolumeError::Unsupported(format!(
            "line {line}: ElementNumberOfChannels = {channels}: a volume of one channel is read"
        )));
    }
    if let Some((line, key, value)) = get("BinaryData")
        && !boolean(*line, key, value)?
    {
        return Err(VolumeError::Unsupported(format!(
            "line {line}: BinaryData = {value}: ASCII voxel data is not read"
        )));
    }
    let big_endian = match any(&["BinaryDataByteOrderMSB", "ElementByteOrderMSB"]) {
        Some((line, key, value)) => boolean(*line, key, value)?,
        None => false,
    };
    let compressed = match get("CompressedData") {
        Some((line, key, value)) => boolean(*line, key, value)?,
        None => false,
    };
    let compressed_bytes = match get("CompressedDataSize") {
        Some((line, key, value)) => Some(value.parse().map_err(|_| VolumeError::Header {
            line: *line,
            message: format!("{key} = {value:?}: not a byte count"),
        })?),
        None => None,
    };
    let (line, _, data_file) = require("ElementDataFile")?;
    let header_size = match get("HeaderSize") {
        None => Some(0),
        Some((_, _, v)) if v == "-1" => None,
        Some((line, key, value)) => Some(value.parse().map_err(|_| VolumeError::Header {
            line: *line,
            message: format!("{key} = {value:?}: not a byte count or -1"),
        })?),
    };
    let source = if data_file == "LOCAL" {
        DataSource::Local(data_start)
    } else if data_file.starts_with("LIST") || data_file.contains('%') || data_file.contains(' ') {
        return Err(VolumeError::Unsupported(format!(
            "line {line}: ElementDataFile = {data_file}: one data file (or LOCAL) is read, not a list"
        )));
    } else {
        DataSource::Detached {
            name: data_file.clone(),
            skip: header_size,
        }
    };
    let layout = Layout {
        size,
        spacing_mm,
        origin_mm,
        direction,
        element,
        big_endian,
        encoding: if compressed {
            Encoding::Zlib
        } else {
            Encoding::Raw
        },
        compressed_bytes,
        source,
    };
    assemble(bytes, folder, layout)
}

fn parse_nrrd(bytes: &[u8], folder: Option<&Path>) -> Result<Volume, VolumeError> {
    let (lines, data_start) = header_lines(bytes, ":", true, |_, _| false)?;
    let get = |key: &str| find(&lines, key);
    let require = |key: &str| required(&lines, key);
    three_dimensions(require("dimension")?, ":")?;
    let (line, key, value) = require("sizes")?;
    let size = sizes(*line, key, value)?;
    let (line, _, type_name) = require("type")?;
    let element = Element::from_nrrd(type_name).ok_or_else(|| {
        VolumeError::Unsupported(format!(
            "line {line}: type: {type_name}: not an 8, 16 or 32-bit integer type, float or double"
        ))
    })?;
    let (line, _, encoding) = require("encoding")?;
    let encoding = match encoding.as_str() {
        "raw" => Encoding::Raw,
        "gzip" | "gz" => Encoding::Gzip,
        other => {
            return Err(VolumeError::Unsupported(format!(
                "line {line}: encoding: {other}: raw and gzip data are read"
            )));
        }
    };
    let big_endian = match get("endian") {
        Some((_, _, e)) if e == "big" => true,
        Some((_, _, e)) if e == "little" => false,
        Some((line, _, e)) => {
            return Err(VolumeError::Header {
                line: *line,
                message: format!("endian: {e}: not little or big"),
            });
        }
        None if element.bytes() == 1 => false,
        None => {
            return Err(VolumeError::Inconsistent(format!(
                "the header has no endian, which {type_name} data needs"
            )));
        }
    };
    // Which way the space's axes point, against LPS.
    let flip = match get("space") {
        None => [1.0; 3],
        Some((line, _, space)) => match space.as_str() {
            "left-posterior-superior" | "LPS" => [1.0, 1.0, 1.0],
            "right-anterior-superior" | "RAS" => [-1.0, -1.0, 1.0],
            "left-anterior-superior" | "LAS" => [1.0, -1.0, 1.0],
            other => {
                return Err(VolumeError::Unsupported(format!(
                    "line {line}: space: {other}: an anatomical space (LPS, RAS, LAS) is read"
                )));
            }
        },
    };
    let to_lps = Matrix3::from_diagonal(&Vector3::from(flip));
    let (spacing_mm, direction) = match get("space directions") {
        Some((line, key, value)) => {
            if value.contains("none") {
                return Err(VolumeError::Unsupported(format!(
                    "line {line}: space directions: {value}: every axis of a volume is spatial"
                )));
            }
            let columns = Matrix3::from_column_slice(&numbers::<9>(*line, key, value)?);
            let mut spacing = [0.0; 3];
            let mut direction = Matrix3::zeros();
            for (axis, length) in spacing.iter_mut().enumerate() {
                let column = to_lps * columns.column(axis);
                *length = column.norm();
                if *length <= 0.0 {
                    return Err(VolumeError::Header {
                        line: *line,
                        message: format!("space directions: axis {axis} has no length"),
                    });
                }
                direction.set_column(axis, &(column / *length));
            }
            (spacing, direction)
        }
        None => match get("spacings") {
            Some((line, key, value)) => (numbers::<3>(*line, key, value)?, to_lps),
            None => ([1.0; 3], to_lps),
        },
    };
    let origin_mm = match get("space origin") {
        Some((line, key, value)) => {
            let o = numbers::<3>(*line, key, value)?;
            [0, 1, 2].map(|r| o[r] * flip[r])
        }
        None => [0.0; 3],
    };
    let skip = |key: &str| match get(key) {
        None => Ok(Some(0)),
        Some((_, _, v)) if v == "-1" => Ok(None),
        Some((line, key, value)) => value.parse().map(Some).map_err(|_| VolumeError::Header {
            line: *line,
            message: format!("{key}: {value:?}: not a count or -1"),
        }),
    };
    if skip("line skip")? != Some(0) {
        return Err(VolumeError::Unsupported(
            "line skip: a detached data file is read from its start or its end".into(),
        ));
    }
    let byte_skip = skip("byte skip")?;
    if byte_skip.is_none() && encoding != Encoding::Raw {
        return Err(VolumeError::Inconsistent(
            "byte skip: -1 (data at the end of the file) is for raw data only".into(),
        ));
    }
    let source = match get("data file").or_else(|| get("datafile")) {
        None => DataSource::Local(data_start + byte_skip.unwrap_or(0)),
        Some((line, _, name)) => {
            if name.starts_with("LIST") || name.contains('%') || name.contains(' ') {
                return Err(VolumeError::Unsupported(format!(
                    "line {line}: data file: {name}: one data file is read, not a list"
                )));
            }
            DataSource::Detached {
                name: name.clone(),
                skip: byte_skip,
            }
        }
    };
    let layout = Layout {
        size,
        spacing_mm,
        origin_mm,
        direction,
        element,
        big_endian,
        encoding,
        compressed_bytes: None,
        source,
    };
    assemble(bytes, folder, layout)
}

/// Reads the voxel data the header describes and makes the volume.
fn assemble(bytes: &[u8], folder: Option<&Path>, layout: Layout) -> Result<Volume, VolumeError> {
    let count = voxel_count(layout.size)?;
    let expected = count * layout.element.bytes();
    let detached;
    let data: &[u8] = match &layout.source {
        DataSource::Local(start) => bytes.get(*start..).unwrap_or(&[]),
        DataSource::Detached { name, skip } => {
            let folder = folder.ok_or_else(|| {
                VolumeError::Unsupported(format!(
                    "the voxels are in the file {name}, and no folder was given to find it in"
                ))
            })?;
            let path = folder.join(name);
            detached = std::fs::read(&path).map_err(|e| VolumeError::at(&path, e))?;
            match skip {
                Some(skip) => detached.get(*skip..).unwrap_or(&[]),
                None => &detached[detached.len().saturating_sub(expected)..],
            }
        }
    };
    let raw: std::borrow::Cow<[u8]> = match layout.encoding {
        Encoding::Raw => {
            if data.len() < expected {
                return Err(VolumeError::Data(format!(
                    "{} bytes of voxel data where {} x {} x {} voxels of {} bytes need {expected}",
                    data.len(),
                    layout.size[0],
                    layout.size[1],
                    layout.size[2],
                    layout.element.bytes()
                )));
            }
            std::borrow::Cow::Borrowed(&data[..expected])
        }
        Encoding::Zlib | Encoding::Gzip => {
            let stream = match layout.compressed_bytes {
                Some(n) => data.get(..n).ok_or_else(|| {
                    VolumeError::Data(format!(
                        "CompressedDataSize = {n}, but only {} bytes follow the header",
                        data.len()
                    ))
                })?,
                None => data,
            };
            let inflated = if layout.encoding == Encoding::Zlib {
                inflate::zlib(stream, expected)
            } else {
                inflate::gzip(stream, expected)
            };
            let what = match inflated.outcome {
                Outcome::End { .. } if inflated.output.len() == expected => None,
                Outcome::End { .. } | Outcome::Truncated => Some("shorter than"),
                Outcome::TooLong => Some("longer than"),
                Outcome::Corrupt => {
                    return Err(VolumeError::Data(
                        "the compressed voxel data is corrupt".into(),
                    ));
                }
            };
            if let Some(what) = what {
                return Err(VolumeError::Data(format!(
                    "the compressed voxel data is {what} the {expected} bytes the header says \
                     ({} inflated)",
                    inflated.output.len()
                )));
            }
            std::borrow::Cow::Owned(inflated.output)
        }
    };
    let voxels = layout.element.decode(&raw, layout.big_endian);
    if voxels.iter().any(|v| !v.is_finite()) {
        return Err(VolumeError::Data(
            "a voxel is not a finite number (NaN or infinite)".into(),
        ));
    }
    Volume::with_direction(
        layout.size,
        layout.spacing_mm,
        layout.origin_mm,
        layout.direction,
        voxels,
    )
}

#[cfg(test)]
mod tests;
