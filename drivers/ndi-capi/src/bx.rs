//! The binary tracking reply of `BX:oooo` (little-endian).
//!
//! ```text
//! 0   u16  0xA5C4                 (bytes C4 A5)
//! 2   u16  body length            (bytes after this 6-byte header, without the body CRC)
//! 4   u16  CRC16 of bytes 0..4
//! 6   u8   handle count, then per handle:
//!          u8 handle, u8 status (0x01 valid, 0x02 missing, 0x04 disabled: nothing more)
//!          [0x0001] valid: f32 q0 qx qy qz, f32 tx ty tz (mm), f32 RMS error (mm)
//!                   valid or missing: u32 port status, u32 frame number
//!          [0x0002] u8 tool information, 10 bytes marker information (20 x 4 bits)
//!          [0x0004] u8 stray active marker status (+ 3 f32 when the status is not 0)
//!          [0x0008] u8 marker count n, ceil(n/8) bytes out-of-volume bits, n x 3 f32
//!     [0x1000] u8 stray count n, ceil(n/8) bytes out-of-volume bits, n x 3 f32
//!     u16  system status
//! end u16  CRC16 of the body
//! ```
//!
//! Marker identities: option 0x0008 lists the markers the device saw, in the order of the
//! tool definition; the marker-information nibbles of option 0x0002 say which of the
//! definition's markers those are (every marker whose status is not [`MARKER_MISSING`]
//! appears in the list, in definition order). Marker-information byte 0 holds markers 20
//! (high nibble) and 19, byte 9 markers 2 (high nibble) and 1, as the TX text form lists
//! them from marker 20 down to marker 1.

use crate::crc::crc16;
use crate::cursor::{Reader, low_bits};
use crate::reply::ReplyError;
use crate::{HandleStatus, MAX_HANDLES, MAX_TOOL_MARKERS, Transform};

/// BX reply option bits.
pub mod options {
    /// Transforms, port status and frame number of each handle.
    pub const TRANSFORMS: u16 = 0x0001;
    /// Tool information and per-marker status.
    pub const TOOL_AND_MARKER_INFO: u16 = 0x0002;
    /// One stray active marker per handle.
    pub const SINGLE_STRAY: u16 = 0x0004;
    /// 3-D positions of the markers of each tool.
    pub const MARKER_POSITIONS: u16 = 0x0008;
    /// Also report handles that are not normally reported (e.g. out of volume).
    pub const NOT_NORMALLY_REPORTED: u16 = 0x0800;
    /// Stray passive markers.
    pub const PASSIVE_STRAY: u16 = 0x1000;
}

/// Marker-information nibble: the marker was not seen.
pub const MARKER_MISSING: u8 = 0x0;
/// Marker-information nibble: seen, not used (exceeded the maximum 3-D error).
pub const MARKER_EXCEEDED_3D_ERROR: u8 = 0x1;
/// Marker-information nibble: seen, not used (exceeded the maximum marker angle).
pub const MARKER_EXCEEDED_ANGLE: u8 = 0x2;
/// Marker-information nibble: used to compute the transform.
pub const MARKER_USED: u8 = 0x3;
/// Marker-information nibble: used, but out of the characterized volume.
pub const MARKER_USED_OUT_OF_VOLUME: u8 = 0x4;

/// Size of the fixed header (magic, length, header CRC).
pub const HEADER_LEN: usize = 6;

/// The first two bytes of every BX reply (0xA5C4 little-endian).
pub const MAGIC: [u8; 2] = [0xC4, 0xA5];

/// Size of the body CRC after the body.
const CRC_LEN: usize = 2;

/// Handle status bytes.
const STATUS_VALID: u8 = 0x01;
const STATUS_MISSING: u8 = 0x02;
const STATUS_DISABLED: u8 = 0x04;

/// Bytes of option 0x0002 per handle: tool information and 20 nibbles.
const MARKER_INFO_LEN: usize = 1 + MAX_TOOL_MARKERS / 2;

/// Most stray passive markers one reply can hold.
pub const MAX_STRAYS: usize = 50;

/// Per-marker information of option 0x0002.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MarkerInfo {
    /// Tool information byte (bit 0 bad fit, bit 1 not enough markers, bit 2 IR
    /// interference, bit 3 fell behind, ...).
    pub tool_info: u8,
    /// Status nibble of markers 1..20 (`status[0]` is marker 1).
    pub status: [u8; MAX_TOOL_MARKERS],
}

/// Marker positions of option 0x0008.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerPositions {
    /// Number of markers listed.
    pub count: u8,
    /// Bit `i`: listed marker `i` is out of the measurement volume.
    pub out_of_volume: u32,
    /// Positions, mm, tracker frame (`count` valid).
    pub positions_mm: [[f32; 3]; MAX_TOOL_MARKERS],
}

impl Default for MarkerPositions {
    fn default() -> Self {
        Self {
            count: 0,
            out_of_volume: 0,
            positions_mm: [[0.0; 3]; MAX_TOOL_MARKERS],
        }
    }
}

/// One port handle's part of a BX reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BxHandle {
    /// Port handle.
    pub handle: u8,
    /// Whether it was tracked.
    pub status: HandleStatus,
    /// The transform (valid handles, option 0x0001).
    pub transform: Option<Transform>,
    /// Port status ([`crate::port_status`]; option 0x0001, not disabled).
    pub port_status: u32,
    /// The device frame number of this measurement (option 0x0001, not disabled).
    pub frame_number: u32,
    /// Option 0x0002.
    pub marker_info: Option<MarkerInfo>,
    /// Option 0x0004: status byte and position of the stray active marker (a position follows
    /// the status byte on the wire exactly when the status is not 0).
    pub single_stray: Option<(u8, Option<[f32; 3]>)>,
    /// Option 0x0008.
    pub markers: Option<MarkerPositions>,
}

impl BxHandle {
    /// A handle with nothing but its number and status.
    pub fn new(handle: u8, status: HandleStatus) -> Self {
        Self {
            handle,
            status,
            transform: None,
            port_status: 0,
            frame_number: 0,
            marker_info: None,
            single_stray: None,
            markers: None,
        }
    }
}

/// A whole BX reply.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BxReply {
    /// Per handle, in reply order.
    pub handles: Vec<BxHandle>,
    /// Stray passive markers (option 0x1000): positions, mm, and out-of-volume flags.
    pub strays: Vec<([f32; 3], bool)>,
    /// System status ([`crate::system_status`]).
    pub system_status: u16,
}

impl BxReply {
    /// An empty reply with room for the most handles and strays a reply can hold, so that
    /// [`decode_into`] never allocates.
    pub fn with_capacity() -> Self {
        Self {
            handles: Vec::with_capacity(MAX_HANDLES),
            strays: Vec::with_capacity(MAX_STRAYS),
            system_status: 0,
        }
    }
}

/// Checks a BX header and returns the whole reply's length (header + body + body CRC), so a
/// reader knows how many more bytes to wait for.
///
/// # Errors
/// [`ReplyError::BadMagic`] or [`ReplyError::BadCrc`] for a corrupt header.
pub fn reply_len(header: &[u8; HEADER_LEN]) -> Result<usize, ReplyError> {
    let [m0, m1, l0, l1, c0, c1] = *header;
    if [m0, m1] != MAGIC {
        return Err(ReplyError::BadMagic);
    }
    let received = u16::from_le_bytes([c0, c1]);
    let computed = crc16(&[m0, m1, l0, l1]);
    if received != computed {
        return Err(ReplyError::BadCrc { received, computed });
    }
    Ok(HEADER_LEN + usize::from(u16::from_le_bytes([l0, l1])) + CRC_LEN)
}

/// Decodes a whole BX reply (`reply_len` bytes) sent for a `BX` with `options`.
///
/// Fields the options do not ask for are `None` (port status and frame number 0). Values are
/// not judged: a NaN transform is returned as received, for the driver to reject. Unused
/// out-of-volume bits past a marker or stray count are ignored.
///
/// # Errors
/// [`ReplyError`] for a corrupt or inconsistent reply; never panics:
/// [`ReplyError::TooShort`] without a whole header, [`ReplyError::BadMagic`] or
/// [`ReplyError::BadCrc`] for a corrupt header, [`ReplyError::LengthMismatch`] when `bytes`
/// is not the length the header declares, [`ReplyError::BadCrc`] for a corrupt body,
/// [`ReplyError::TooMany`] for counts above [`MAX_HANDLES`], [`MAX_TOOL_MARKERS`] or
/// [`MAX_STRAYS`], and [`ReplyError::Malformed`] for an unknown handle status or a body that
/// ends inside a field or continues after the system status.
pub fn decode(bytes: &[u8], options: u16) -> Result<BxReply, ReplyError> {
    let mut reply = BxReply::default();
    decode_into(bytes, options, &mut reply)?;
    Ok(reply)
}

/// [`decode`] into `reply`, reusing its lists: allocation-free when they have room (a reply
/// from [`BxReply::with_capacity`] always does). On an error `reply` holds what was decoded
/// before it (do not use it).
///
/// # Errors
/// As [`decode`].
pub fn decode_into(bytes: &[u8], options: u16, reply: &mut BxReply) -> Result<(), ReplyError> {
    reply.handles.clear();
    reply.strays.clear();
    reply.system_status = 0;
    let header: &[u8; HEADER_LEN] = bytes
        .first_chunk()
        .ok_or(ReplyError::TooShort(bytes.len()))?;
    let declared = reply_len(header)?;
    if bytes.len() != declared {
        return Err(ReplyError::LengthMismatch {
            declared,
            actual: bytes.len(),
        });
    }
    // `declared` counts the header and the body CRC: both are there.
    let (framed, crc) = bytes
        .split_last_chunk::<CRC_LEN>()
        .ok_or(ReplyError::TooShort(bytes.len()))?;
    let body = framed.get(HEADER_LEN..).unwrap_or_default();
    let received = u16::from_le_bytes(*crc);
    let computed = crc16(body);
    if received != computed {
        return Err(ReplyError::BadCrc { received, computed });
    }

    let mut r = Reader(body);
    let count = usize::from(r.u8()?);
    if count > MAX_HANDLES {
        return Err(ReplyError::TooMany("port handles"));
    }
    for _ in 0..count {
        reply.handles.push(decode_handle(&mut r, options)?);
    }
    if options & options::PASSIVE_STRAY != 0 {
        let count = usize::from(r.u8()?);
        if count > MAX_STRAYS {
            return Err(ReplyError::TooMany("stray markers"));
        }
        let out_of_volume = r.bits(count)?;
        for i in 0..count {
            reply.strays.push((r.point()?, out_of_volume >> i & 1 != 0));
        }
    }
    reply.system_status = r.u16()?;
    r.end("bytes after the system status")
}

/// Decodes one handle's part of the body.
fn decode_handle(r: &mut Reader<'_>, options: u16) -> Result<BxHandle, ReplyError> {
    let handle = r.u8()?;
    let status = match r.u8()? {
        STATUS_VALID => HandleStatus::Valid,
        STATUS_MISSING => HandleStatus::Missing,
        STATUS_DISABLED => HandleStatus::Disabled,
        _ => return Err(ReplyError::Malformed("unknown handle status")),
    };
    let mut h = BxHandle::new(handle, status);
    if status == HandleStatus::Disabled {
        return Ok(h);
    }
    if options & options::TRANSFORMS != 0 {
        if status == HandleStatus::Valid {
            let [q0, qx, qy, qz] = [r.f32()?, r.f32()?, r.f32()?, r.f32()?];
            h.transform = Some(Transform {
                quaternion: [q0, qx, qy, qz],
                translation_mm: r.point()?,
                rms_error_mm: r.f32()?,
            });
        }
        h.port_status = r.u32()?;
        h.frame_number = r.u32()?;
    }
    if options & options::TOOL_AND_MARKER_INFO != 0 {
        let mut info = MarkerInfo {
            tool_info: r.u8()?,
            ..MarkerInfo::default()
        };
        // Byte j holds markers 20 - 2j (high nibble) and 19 - 2j (low nibble).
        let nibbles = r.take(MAX_TOOL_MARKERS / 2)?;
        for (pair, &byte) in info.status.chunks_exact_mut(2).rev().zip(nibbles) {
            pair[0] = byte & 0x0F;
            pair[1] = byte >> 4;
        }
        h.marker_info = Some(info);
    }
    if options & options::SINGLE_STRAY != 0 {
        let stray_status = r.u8()?;
        let position = if stray_status != 0 {
            Some(r.point()?)
        } else {
            None
        };
        h.single_stray = Some((stray_status, position));
    }
    if options & options::MARKER_POSITIONS != 0 {
        let count = r.u8()?;
        if usize::from(count) > MAX_TOOL_MARKERS {
            return Err(ReplyError::TooMany("markers on a tool"));
        }
        let mut markers = MarkerPositions {
            count,
            out_of_volume: r.bits(count.into())? as u32,
            ..MarkerPositions::default()
        };
        for position in markers.positions_mm.iter_mut().take(count.into()) {
            *position = r.point()?;
        }
        h.markers = Some(markers);
    }
    Ok(h)
}

/// Appends the BX reply a device sends for `reply` and `options`. Fields the options do not
/// ask for are left out; `transform` of a valid handle must be `Some` with 0x0001.
///
/// The encoder never panics: counts are capped ([`MAX_HANDLES`], [`MAX_TOOL_MARKERS`],
/// [`MAX_STRAYS`]), out-of-volume bits past the count are dropped, and a field the options ask
/// for that is `None` (or a missing stray position) is written as zeros.
pub fn encode(reply: &BxReply, options: u16, out: &mut Vec<u8>) {
    let start = out.len();
    out.extend_from_slice(&[0; HEADER_LEN]);
    let handles = &reply.handles[..reply.handles.len().min(MAX_HANDLES)];
    out.push(handles.len() as u8);
    for handle in handles {
        encode_handle(handle, options, out);
    }
    if options & options::PASSIVE_STRAY != 0 {
        let strays = &reply.strays[..reply.strays.len().min(MAX_STRAYS)];
        out.push(strays.len() as u8);
        let out_of_volume = strays
            .iter()
            .enumerate()
            .fold(0u64, |acc, (i, &(_, oov))| acc | u64::from(oov) << i);
        push_bits(out, out_of_volume, strays.len());
        for (position, _) in strays {
            push_point(out, position);
        }
    }
    out.extend_from_slice(&reply.system_status.to_le_bytes());

    // The body always fits the u16 length field (see MAX_BODY_LEN).
    let body_len = (out.len() - start - HEADER_LEN) as u16;
    let mut header = [0; HEADER_LEN];
    header[..2].copy_from_slice(&MAGIC);
    header[2..4].copy_from_slice(&body_len.to_le_bytes());
    let header_crc = crc16(&header[..4]);
    header[4..].copy_from_slice(&header_crc.to_le_bytes());
    out[start..start + HEADER_LEN].copy_from_slice(&header);
    let body_crc = crc16(&out[start + HEADER_LEN..]);
    out.extend_from_slice(&body_crc.to_le_bytes());
}

fn encode_handle(h: &BxHandle, options: u16, out: &mut Vec<u8>) {
    out.push(h.handle);
    out.push(match h.status {
        HandleStatus::Valid => STATUS_VALID,
        HandleStatus::Missing => STATUS_MISSING,
        HandleStatus::Disabled => STATUS_DISABLED,
    });
    if h.status == HandleStatus::Disabled {
        return;
    }
    if options & options::TRANSFORMS != 0 {
        if h.status == HandleStatus::Valid {
            let t = h.transform.unwrap_or(Transform {
                quaternion: [0.0; 4],
                translation_mm: [0.0; 3],
                rms_error_mm: 0.0,
            });
            for value in t.quaternion {
                out.extend_from_slice(&value.to_le_bytes());
            }
            push_point(out, &t.translation_mm);
            out.extend_from_slice(&t.rms_error_mm.to_le_bytes());
        }
        out.extend_from_slice(&h.port_status.to_le_bytes());
        out.extend_from_slice(&h.frame_number.to_le_bytes());
    }
    if options & options::TOOL_AND_MARKER_INFO != 0 {
        let info = h.marker_info.unwrap_or_default();
        out.push(info.tool_info);
        // Marker 20 first: byte j holds markers 20 - 2j (high nibble) and 19 - 2j (low).
        for pair in info.status.chunks_exact(2).rev() {
            out.push((pair[1] & 0x0F) << 4 | (pair[0] & 0x0F));
        }
    }
    if options & options::SINGLE_STRAY != 0 {
        let (status, position) = h.single_stray.unwrap_or((0, None));
        out.push(status);
        if status != 0 {
            push_point(out, &position.unwrap_or([0.0; 3]));
        }
    }
    if options & options::MARKER_POSITIONS != 0 {
        let markers = h.markers.unwrap_or_default();
        let count = usize::from(markers.count).min(MAX_TOOL_MARKERS);
        out.push(count as u8);
        push_bits(out, markers.out_of_volume.into(), count);
        for position in &markers.positions_mm[..count] {
            push_point(out, position);
        }
    }
}

fn push_point(out: &mut Vec<u8>, point: &[f32; 3]) {
    for value in point {
        out.extend_from_slice(&value.to_le_bytes());
    }
}

/// Writes the `count` low bits of `bits` as `ceil(count / 8)` little-endian bytes.
fn push_bits(out: &mut Vec<u8>, bits: u64, count: usize) {
    let bytes = (bits & low_bits(count)).to_le_bytes();
    out.extend_from_slice(&bytes[..count.div_ceil(8).min(8)]);
}

/// Bytes of a BX reply with `tools` valid handles and `markers` marker positions per tool, for
/// `options` (for pacing and rate budgets).
///
/// As [`encode`], `tools` is capped at [`MAX_HANDLES`] and `markers` at [`MAX_TOOL_MARKERS`];
/// the single stray (0x0004) is counted as absent and the passive strays (0x1000) as none.
pub fn encoded_len(tools: usize, markers: usize, options: u16) -> usize {
    let tools = tools.min(MAX_HANDLES);
    let markers = markers.min(MAX_TOOL_MARKERS);
    let option_len = |bit: u16, len: usize| if options & bit != 0 { len } else { 0 };
    let per_tool = 2
        + option_len(options::TRANSFORMS, 8 * 4 + 4 + 4)
        + option_len(options::TOOL_AND_MARKER_INFO, MARKER_INFO_LEN)
        + option_len(options::SINGLE_STRAY, 1)
        + option_len(
            options::MARKER_POSITIONS,
            1 + markers.div_ceil(8) + markers * 12,
        );
    HEADER_LEN + 1 + tools * per_tool + option_len(options::PASSIVE_STRAY, 1) + 2 + CRC_LEN
}

/// The longest body [`encode`] can write: every handle valid with every option and a full
/// marker list, all strays.
const MAX_BODY_LEN: usize = {
    let per_handle = 2 + 40 + MARKER_INFO_LEN + 13 + 1 + 3 + 12 * MAX_TOOL_MARKERS;
    1 + MAX_HANDLES * per_handle + 1 + MAX_STRAYS.div_ceil(8) + 12 * MAX_STRAYS + 2
};

const _: () = assert!(MAX_HANDLES <= 255);
const _: () = assert!(MAX_STRAYS <= 64 && MAX_TOOL_MARKERS <= 32);
const _: () = assert!(MAX_BODY_LEN <= u16::MAX as usize);

#[cfg(test)]
mod tests {
    use super::*;
    use options::*;
    use proptest::prelude::*;

    const EVERY_OPTION: [u16; 6] = [
        TRANSFORMS,
        TOOL_AND_MARKER_INFO,
        SINGLE_STRAY,
        MARKER_POSITIONS,
        NOT_NORMALLY_REPORTED,
        PASSIVE_STRAY,
    ];

    /// The options whose bit is set in `set` (bit `i` for `EVERY_OPTION[i]`).
    fn option_set(set: u32) -> u16 {
        EVERY_OPTION
            .iter()
            .enumerate()
            .filter(|&(i, _)| set >> i & 1 != 0)
            .fold(0, |acc, (_, &bit)| acc | bit)
    }

    /// Every combination of the option bits.
    fn option_combinations() -> impl Iterator<Item = u16> {
        (0u32..1 << EVERY_OPTION.len()).map(option_set)
    }

    /// A reply with a correct header and body CRC around `body`.
    fn frame(body: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&(body.len() as u16).to_le_bytes());
        let crc = crc16(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out.extend_from_slice(body);
        out.extend_from_slice(&crc16(body).to_le_bytes());
        out
    }

    fn encoded(reply: &BxReply, options: u16) -> Vec<u8> {
        let mut out = Vec::new();
        encode(reply, options, &mut out);
        out
    }

    fn transform() -> Transform {
        Transform {
            quaternion: [0.5, -0.5, 0.5, -0.5],
            translation_mm: [10.0, -20.5, -1500.25],
            rms_error_mm: 0.125,
        }
    }

    fn valid(handle: u8) -> BxHandle {
        BxHandle {
            transform: Some(transform()),
            port_status: 0x31,
            frame_number: 0xFFFF_FFF0,
            ..BxHandle::new(handle, HandleStatus::Valid)
        }
    }

    fn header(bytes: &[u8]) -> &[u8; HEADER_LEN] {
        bytes.first_chunk().unwrap()
    }

    #[test]
    fn layout_of_one_valid_handle_with_transforms() {
        let reply = BxReply {
            handles: vec![valid(0x0A)],
            strays: vec![],
            system_status: 0x0040,
        };
        let bytes = encoded(&reply, TRANSFORMS);
        let mut body = vec![1, 0x0A, 0x01];
        for value in [0.5f32, -0.5, 0.5, -0.5, 10.0, -20.5, -1500.25, 0.125] {
            body.extend_from_slice(&value.to_le_bytes());
        }
        body.extend_from_slice(&0x31u32.to_le_bytes());
        body.extend_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        body.extend_from_slice(&0x0040u16.to_le_bytes());
        assert_eq!(bytes, frame(&body));
        assert_eq!(&bytes[..2], &[0xC4, 0xA5]);
        assert_eq!(bytes.len(), 11 + 42);
        assert_eq!(reply_len(header(&bytes)), Ok(bytes.len()));
        assert_eq!(decode(&bytes, TRANSFORMS), Ok(reply));
    }

    #[test]
    fn encoded_len_of_transforms_only() {
        assert_eq!(encoded_len(0, 0, TRANSFORMS), 11);
        assert_eq!(encoded_len(1, 0, TRANSFORMS), 53);
        assert_eq!(encoded_len(3, 0, TRANSFORMS), 137);
        assert_eq!(encoded_len(3, 4, TRANSFORMS | NOT_NORMALLY_REPORTED), 137);
        for n in 0..=MAX_HANDLES {
            assert_eq!(encoded_len(n, 0, TRANSFORMS), 11 + 42 * n);
        }
        assert_eq!(
            encoded_len(1000, 1000, 0xFFFF),
            encoded_len(MAX_HANDLES, MAX_TOOL_MARKERS, 0xFFFF)
        );
        assert!(encoded_len(usize::MAX, usize::MAX, 0xFFFF) <= HEADER_LEN + MAX_BODY_LEN + 2);
    }

    #[test]
    fn encoded_len_matches_encode() {
        for options in option_combinations() {
            for tools in [0, 1, 2, 5, MAX_HANDLES] {
                for markers in [0, 1, 7, 8, 9, 16, 17, MAX_TOOL_MARKERS] {
                    let mut positions = MarkerPositions {
                        count: markers as u8,
                        ..MarkerPositions::default()
                    };
                    positions.positions_mm[0] = [1.0, 2.0, 3.0];
                    let handle = BxHandle {
                        marker_info: Some(MarkerInfo::default()),
                        single_stray: Some((0, None)),
                        markers: Some(positions),
                        ..valid(1)
                    };
                    let reply = BxReply {
                        handles: vec![handle; tools],
                        strays: vec![],
                        system_status: 0,
                    };
                    let bytes = encoded(&reply, options);
                    assert_eq!(
                        bytes.len(),
                        encoded_len(tools, markers, options),
                        "options {options:04X}, {tools} tools, {markers} markers"
                    );
                    assert!(decode(&bytes, options).is_ok());
                }
            }
        }
    }

    #[test]
    fn marker_info_nibble_order() {
        let mut info = MarkerInfo {
            tool_info: 0x05,
            status: [0; MAX_TOOL_MARKERS],
        };
        info.status[0] = MARKER_USED; // marker 1
        info.status[1] = MARKER_EXCEEDED_ANGLE; // marker 2
        info.status[18] = MARKER_EXCEEDED_3D_ERROR; // marker 19
        info.status[19] = MARKER_USED_OUT_OF_VOLUME; // marker 20
        let reply = BxReply {
            handles: vec![BxHandle {
                marker_info: Some(info),
                ..BxHandle::new(2, HandleStatus::Missing)
            }],
            ..BxReply::default()
        };
        let bytes = encoded(&reply, TOOL_AND_MARKER_INFO);
        let body = &bytes[HEADER_LEN..bytes.len() - 2];
        assert_eq!(
            body,
            &[1, 2, 0x02, 0x05, 0x41, 0, 0, 0, 0, 0, 0, 0, 0, 0x23, 0, 0]
        );
        assert_eq!(decode(&bytes, TOOL_AND_MARKER_INFO), Ok(reply));
    }

    #[test]
    fn marker_positions_and_out_of_volume_bits() {
        let mut markers = MarkerPositions {
            count: 10,
            out_of_volume: 0b10_0000_0001 | 1 << 15, // bit 15 is past the count: dropped
            ..MarkerPositions::default()
        };
        for (i, p) in markers.positions_mm.iter_mut().take(10).enumerate() {
            *p = [i as f32, -(i as f32), 0.5];
        }
        let reply = BxReply {
            handles: vec![BxHandle {
                markers: Some(markers),
                ..valid(3)
            }],
            ..BxReply::default()
        };
        let options = TRANSFORMS | MARKER_POSITIONS;
        let bytes = encoded(&reply, options);
        // After the 42 bytes of the handle with transforms: count, 2 bytes of bits, positions.
        let at = HEADER_LEN + 1 + 42;
        assert_eq!(&bytes[at..at + 3], &[10, 0x01, 0x02]);
        assert_eq!(bytes.len(), encoded_len(1, 10, options));
        let decoded = decode(&bytes, options).unwrap();
        let decoded_markers = decoded.handles[0].markers.unwrap();
        assert_eq!(decoded_markers.out_of_volume, 0b10_0000_0001);
        assert_eq!(decoded_markers.positions_mm, markers.positions_mm);
    }

    #[test]
    fn passive_strays() {
        let strays: Vec<([f32; 3], bool)> = (0..MAX_STRAYS)
            .map(|i| ([i as f32, 1.0, -2.0], i % 3 == 0))
            .collect();
        let reply = BxReply {
            handles: vec![],
            strays: strays.clone(),
            system_status: 0x80,
        };
        let bytes = encoded(&reply, PASSIVE_STRAY);
        assert_eq!(
            bytes.len(),
            HEADER_LEN + 1 + 1 + 7 + 12 * MAX_STRAYS + 2 + 2
        );
        assert_eq!(decode(&bytes, PASSIVE_STRAY), Ok(reply));
    }

    #[test]
    fn single_stray_position_follows_nonzero_status() {
        let reply = BxReply {
            handles: vec![
                BxHandle {
                    single_stray: Some((0x01, Some([1.0, 2.0, 3.0]))),
                    ..BxHandle::new(1, HandleStatus::Valid)
                },
                BxHandle {
                    single_stray: Some((0, None)),
                    ..BxHandle::new(2, HandleStatus::Missing)
                },
            ],
            ..BxReply::default()
        };
        let bytes = encoded(&reply, SINGLE_STRAY);
        assert_eq!(bytes.len(), HEADER_LEN + 1 + (2 + 1 + 12) + (2 + 1) + 2 + 2);
        assert_eq!(decode(&bytes, SINGLE_STRAY), Ok(reply));
    }

    #[test]
    fn disabled_handle_reports_nothing_more() {
        let reply = BxReply {
            handles: vec![BxHandle::new(7, HandleStatus::Disabled)],
            ..BxReply::default()
        };
        for options in option_combinations() {
            let bytes = encoded(&reply, options);
            let strays = if options & PASSIVE_STRAY != 0 { 1 } else { 0 };
            assert_eq!(bytes.len(), HEADER_LEN + 1 + 2 + strays + 2 + 2);
            assert_eq!(decode(&bytes, options), Ok(reply.clone()));
        }
    }

    #[test]
    fn missing_handle_has_status_and_frame_but_no_transform() {
        let reply = BxReply {
            handles: vec![BxHandle {
                port_status: 0x21,
                frame_number: 99,
                ..BxHandle::new(4, HandleStatus::Missing)
            }],
            ..BxReply::default()
        };
        let bytes = encoded(&reply, TRANSFORMS);
        assert_eq!(bytes.len(), HEADER_LEN + 1 + 2 + 8 + 2 + 2);
        assert_eq!(decode(&bytes, TRANSFORMS), Ok(reply));
    }

    #[test]
    fn encode_writes_zeros_for_absent_fields() {
        let handle = BxHandle::new(1, HandleStatus::Valid);
        let reply = BxReply {
            handles: vec![handle],
            ..BxReply::default()
        };
        let options = TRANSFORMS | TOOL_AND_MARKER_INFO | SINGLE_STRAY | MARKER_POSITIONS;
        let bytes = encoded(&reply, options);
        assert_eq!(bytes.len(), encoded_len(1, 0, options));
        let decoded = decode(&bytes, options).unwrap();
        let h = decoded.handles[0];
        assert_eq!(h.transform.unwrap().quaternion, [0.0; 4]);
        assert_eq!(h.marker_info, Some(MarkerInfo::default()));
        assert_eq!(h.single_stray, Some((0, None)));
        assert_eq!(h.markers, Some(MarkerPositions::default()));

        // A nonzero stray status without a position: zeros.
        let reply = BxReply {
            handles: vec![BxHandle {
                single_stray: Some((1, None)),
                ..handle
            }],
            ..BxReply::default()
        };
        let decoded = decode(&encoded(&reply, SINGLE_STRAY), SINGLE_STRAY).unwrap();
        assert_eq!(decoded.handles[0].single_stray, Some((1, Some([0.0; 3]))));
    }

    #[test]
    fn encode_caps_counts() {
        let markers = MarkerPositions {
            count: 200,
            out_of_volume: u32::MAX,
            ..MarkerPositions::default()
        };
        let reply = BxReply {
            handles: vec![
                BxHandle {
                    markers: Some(markers),
                    ..valid(1)
                };
                MAX_HANDLES + 6
            ],
            strays: vec![([0.0; 3], true); MAX_STRAYS + 9],
            system_status: 0,
        };
        let options = 0xFFFF;
        let bytes = encoded(&reply, options);
        let decoded = decode(&bytes, options).unwrap();
        assert_eq!(decoded.handles.len(), MAX_HANDLES);
        assert_eq!(decoded.strays.len(), MAX_STRAYS);
        let m = decoded.handles[0].markers.unwrap();
        assert_eq!(usize::from(m.count), MAX_TOOL_MARKERS);
        assert_eq!(m.out_of_volume, (1 << MAX_TOOL_MARKERS) - 1);
        assert!(bytes.len() <= HEADER_LEN + MAX_BODY_LEN + 2);
    }

    #[test]
    fn encode_appends() {
        let mut out = vec![0xEE];
        encode(&BxReply::default(), TRANSFORMS, &mut out);
        assert_eq!(out[0], 0xEE);
        assert_eq!(decode(&out[1..], TRANSFORMS), Ok(BxReply::default()));
    }

    #[test]
    fn nan_is_passed_through() {
        let mut body = vec![1, 1, 0x01];
        for _ in 0..8 {
            body.extend_from_slice(&f32::NAN.to_le_bytes());
        }
        body.extend_from_slice(&[0; 8 + 2]);
        let decoded = decode(&frame(&body), TRANSFORMS).unwrap();
        assert!(decoded.handles[0].transform.unwrap().rms_error_mm.is_nan());
    }

    #[test]
    fn rejects_corrupt_header() {
        let bytes = encoded(&BxReply::default(), TRANSFORMS);
        let mut bad_magic = bytes.clone();
        bad_magic[1] = 0xA4;
        assert_eq!(reply_len(header(&bad_magic)), Err(ReplyError::BadMagic));
        assert_eq!(decode(&bad_magic, TRANSFORMS), Err(ReplyError::BadMagic));

        let mut bad_length = bytes.clone();
        bad_length[2] ^= 0x10;
        assert!(matches!(
            reply_len(header(&bad_length)),
            Err(ReplyError::BadCrc { .. })
        ));
        assert!(matches!(
            decode(&bad_length, TRANSFORMS),
            Err(ReplyError::BadCrc { .. })
        ));
    }

    #[test]
    fn rejects_wrong_total_length() {
        let bytes = encoded(&BxReply::default(), TRANSFORMS);
        assert_eq!(
            decode(&bytes[..bytes.len() - 1], TRANSFORMS),
            Err(ReplyError::LengthMismatch {
                declared: bytes.len(),
                actual: bytes.len() - 1
            })
        );
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(
            decode(&longer, TRANSFORMS),
            Err(ReplyError::LengthMismatch {
                declared: bytes.len(),
                actual: bytes.len() + 1
            })
        );
        assert_eq!(
            decode(&bytes[..5], TRANSFORMS),
            Err(ReplyError::TooShort(5))
        );
        assert_eq!(decode(&[], TRANSFORMS), Err(ReplyError::TooShort(0)));
    }

    #[test]
    fn rejects_corrupt_body() {
        let mut bytes = encoded(
            &BxReply {
                handles: vec![valid(1)],
                ..BxReply::default()
            },
            TRANSFORMS,
        );
        bytes[20] ^= 1;
        assert!(matches!(
            decode(&bytes, TRANSFORMS),
            Err(ReplyError::BadCrc { .. })
        ));
    }

    #[test]
    fn rejects_unknown_handle_status() {
        for status in [0x00, 0x03, 0x08, 0xFF] {
            assert!(matches!(
                decode(&frame(&[1, 1, status, 0, 0]), 0),
                Err(ReplyError::Malformed(_))
            ));
        }
    }

    #[test]
    fn rejects_too_many() {
        let mut body = vec![MAX_HANDLES as u8 + 1];
        body.extend(std::iter::repeat_n([1, 0x04], MAX_HANDLES + 1).flatten());
        body.extend_from_slice(&[0, 0]);
        assert_eq!(
            decode(&frame(&body), 0),
            Err(ReplyError::TooMany("port handles"))
        );

        let mut body = vec![1, 1, 0x02, MAX_TOOL_MARKERS as u8 + 1];
        body.extend_from_slice(&[0; 3 + 12 * (MAX_TOOL_MARKERS + 1) + 2]);
        assert_eq!(
            decode(&frame(&body), MARKER_POSITIONS),
            Err(ReplyError::TooMany("markers on a tool"))
        );

        let mut body = vec![0, MAX_STRAYS as u8 + 1];
        body.extend_from_slice(&[0; 7 + 12 * (MAX_STRAYS + 1) + 2]);
        assert_eq!(
            decode(&frame(&body), PASSIVE_STRAY),
            Err(ReplyError::TooMany("stray markers"))
        );
    }

    #[test]
    fn rejects_trailing_and_missing_bytes() {
        assert!(matches!(
            decode(&frame(&[0, 0, 0, 0]), 0),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode(&frame(&[0, 0]), PASSIVE_STRAY),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode(&frame(&[1, 1, 0x01, 0, 0]), TRANSFORMS),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode(&frame(&[]), 0),
            Err(ReplyError::Malformed(_))
        ));
        assert_eq!(
            decode(&frame(&[0, 0x34, 0x12]), 0).unwrap().system_status,
            0x1234
        );
    }

    #[test]
    fn decoding_with_other_options_fails() {
        let reply = BxReply {
            handles: vec![valid(1), valid(2)],
            ..BxReply::default()
        };
        let bytes = encoded(&reply, TRANSFORMS);
        assert!(decode(&bytes, TRANSFORMS | TOOL_AND_MARKER_INFO).is_err());
        assert!(decode(&bytes, 0).is_err());
    }

    fn arb_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            -3000.0f32..3000.0,
            proptest::num::f32::NORMAL | proptest::num::f32::SUBNORMAL | proptest::num::f32::ZERO,
        ]
    }

    fn arb_point() -> impl Strategy<Value = [f32; 3]> {
        [arb_f32(), arb_f32(), arb_f32()]
    }

    fn arb_options() -> impl Strategy<Value = u16> {
        (0u32..1 << EVERY_OPTION.len()).prop_map(option_set)
    }

    /// A handle exactly as [`decode`] returns it for `options`: only requested fields.
    fn arb_handle(options: u16) -> impl Strategy<Value = BxHandle> {
        let status = prop_oneof![
            3 => Just(HandleStatus::Valid),
            1 => Just(HandleStatus::Missing),
            1 => Just(HandleStatus::Disabled),
        ];
        let transform = (
            [arb_f32(), arb_f32(), arb_f32(), arb_f32()],
            arb_point(),
            arb_f32(),
        )
            .prop_map(|(quaternion, translation_mm, rms_error_mm)| Transform {
                quaternion,
                translation_mm,
                rms_error_mm,
            });
        let marker_info = (any::<u8>(), proptest::array::uniform20(0u8..16))
            .prop_map(|(tool_info, status)| MarkerInfo { tool_info, status });
        let stray =
            (any::<u8>(), arb_point()).prop_map(|(status, p)| (status, (status != 0).then_some(p)));
        let markers = (
            0..=MAX_TOOL_MARKERS,
            any::<u32>(),
            proptest::collection::vec(arb_point(), MAX_TOOL_MARKERS),
        )
            .prop_map(|(count, oov, points)| {
                let mut m = MarkerPositions {
                    count: count as u8,
                    out_of_volume: oov & ((1 << count) - 1),
                    ..MarkerPositions::default()
                };
                m.positions_mm[..count].copy_from_slice(&points[..count]);
                m
            });
        (
            any::<u8>(),
            status,
            transform,
            any::<u32>(),
            any::<u32>(),
            marker_info,
            stray,
            markers,
        )
            .prop_map(
                move |(
                    handle,
                    status,
                    transform,
                    port_status,
                    frame_number,
                    info,
                    stray,
                    markers,
                )| {
                    let mut h = BxHandle::new(handle, status);
                    if status == HandleStatus::Disabled {
                        return h;
                    }
                    if options & TRANSFORMS != 0 {
                        h.transform = (status == HandleStatus::Valid).then_some(transform);
                        h.port_status = port_status;
                        h.frame_number = frame_number;
                    }
                    let wants = |bit: u16| options & bit != 0;
                    h.marker_info = wants(TOOL_AND_MARKER_INFO).then_some(info);
                    h.single_stray = wants(SINGLE_STRAY).then_some(stray);
                    h.markers = wants(MARKER_POSITIONS).then_some(markers);
                    h
                },
            )
    }

    fn arb_reply(options: u16) -> impl Strategy<Value = BxReply> {
        let max_strays = if options & PASSIVE_STRAY != 0 {
            MAX_STRAYS
        } else {
            0
        };
        (
            proptest::collection::vec(arb_handle(options), 0..10),
            proptest::collection::vec((arb_point(), any::<bool>()), 0..=max_strays),
            any::<u16>(),
        )
            .prop_map(|(handles, strays, system_status)| BxReply {
                handles,
                strays,
                system_status,
            })
    }

    fn arb_options_and_reply() -> impl Strategy<Value = (u16, BxReply)> {
        arb_options().prop_flat_map(|options| (Just(options), arb_reply(options)))
    }

    proptest! {
        /// A reply buffer reused across replies (as the driver does) holds exactly the
        /// newest one: nothing of a previous, longer reply remains, and an error leaves a
        /// buffer that still decodes the next reply correctly.
        #[test]
        fn decode_into_a_reused_reply_is_decode(
            (options, first) in arb_options_and_reply(),
            second in arb_options().prop_flat_map(|o| (Just(o), arb_reply(o))),
            garbage in proptest::collection::vec(any::<u8>(), 0..100),
        ) {
            let (second_options, second) = second;
            let mut reused = BxReply::with_capacity();
            decode_into(&encoded(&first, options), options, &mut reused).unwrap();
            let _ = decode_into(&garbage, second_options, &mut reused);
            decode_into(&encoded(&second, second_options), second_options, &mut reused).unwrap();
            prop_assert_eq!(reused, second);
        }

        #[test]
        fn round_trip((options, reply) in arb_options_and_reply()) {
            let bytes = encoded(&reply, options);
            prop_assert_eq!(reply_len(header(&bytes)), Ok(bytes.len()));
            prop_assert_eq!(decode(&bytes, options), Ok(reply));
        }

        #[test]
        fn flipped_bit_is_rejected(
            (options, reply) in arb_options_and_reply(),
            at in any::<prop::sample::Index>(),
            bit in 0..8u32,
        ) {
            let mut bytes = encoded(&reply, options);
            let at = at.index(bytes.len());
            bytes[at] ^= 1 << bit;
            let result = decode(&bytes, options);
            prop_assert!(
                matches!(
                    result,
                    Err(ReplyError::BadCrc { .. }
                        | ReplyError::BadMagic
                        | ReplyError::Malformed(_)
                        | ReplyError::LengthMismatch { .. })
                ),
                "{:?}",
                result
            );
        }

        #[test]
        fn truncated_reply_is_rejected(
            (options, reply) in arb_options_and_reply(),
            cut in any::<prop::sample::Index>(),
        ) {
            let bytes = encoded(&reply, options);
            let cut = cut.index(bytes.len());
            prop_assert!(decode(&bytes[..cut], options).is_err());
        }

        #[test]
        fn random_bytes_never_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..400),
            options in any::<u16>(),
        ) {
            if let Some(header) = bytes.first_chunk() {
                let _ = reply_len(header);
            }
            let _ = decode(&bytes, options);
        }

        #[test]
        fn random_framed_bodies_never_panic(
            body in proptest::collection::vec(any::<u8>(), 0..400),
            options in any::<u16>(),
        ) {
            let _ = decode(&frame(&body), options);
        }

        #[test]
        fn plausible_bodies_never_panic(
            count in 0u8..4,
            rest in proptest::collection::vec(prop_oneof![0u8..6, any::<u8>()], 0..200),
            options in any::<u16>(),
        ) {
            let mut body = vec![count];
            body.extend_from_slice(&rest);
            let _ = decode(&frame(&body), options);
        }
    }
}
