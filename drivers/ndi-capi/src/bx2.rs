//! The reply of `BX2` in NDI's General Binary Format (GBF), Polaris Vega and Lyra (API
//! revision G.003 and later). Little-endian throughout.
//!
//! ```text
//! header, short form (replies below 64 KiB):
//!   u16 0xA5C4 (bytes C4 A5), u16 payload length L, u16 CRC16 of the 4 bytes before it,
//!   L bytes payload, u16 CRC16 of the payload
//! header, extended form:
//!   u16 0xA5C8 (bytes C8 A5), u32 payload length L, L bytes payload (no CRC: TCP checks)
//! payload = a GBF container:
//!   u16 GBF version (1), u16 component count, then each component:
//!   u16 type, u32 size (bytes, this 12-byte header included), u16 item format, u32 items
//! frame component (type 1), per item (one per frame type of the sequence):
//!   u8 frame type, u8 sequence index, u16 status, u32 frame number,
//!   u32 seconds, u32 nanoseconds (device clock, UTC), then a GBF container of:
//!   6D (type 2) items:  u16 handle, u16 status; unless status bit 8 (missing):
//!                       f32 q0 qx qy qz, f32 tx ty tz (mm), f32 RMS error (mm)
//!   3D (type 3) items:  u16 handle (0xFFFF strays), u16 marker count, per marker:
//!                       u8 status, u8 reserved, u16 index; unless status 1 (missing):
//!                       f32 x y z (mm)
//!   1D (type 4) items:  u16 handle, u16 button count, one byte per button (0 open,
//!                       1 closed), padded to a multiple of 4 bytes
//!   system alert (type 0x12) items: u8 condition type, u8 reserved, u16 code
//!   other types (2D line of sight, sensor UV, images): skipped by their size
//! ```
//!
//! A reply holds the frames not reported before, up to one full sequence of frame types
//! (passive, active wireless, active, ...): a frame of one type says nothing about the
//! tools tracked in another.
//!
//! Source: the Polaris Vega API guide (NDI IL-1070259, revision 06), whose example reply
//! (two passive tools, one missing) is a test below.

use crate::crc::crc16;
use crate::cursor::Reader;
use crate::reply::ReplyError;
use crate::{MAX_HANDLES, Transform};

/// The first two bytes of a reply with the short header (0xA5C4).
pub const MAGIC_SHORT: [u8; 2] = [0xC4, 0xA5];
/// The first two bytes of a reply with the extended header (0xA5C8).
pub const MAGIC_EXTENDED: [u8; 2] = [0xC8, 0xA5];
/// Bytes of either header.
pub const HEADER_LEN: usize = 6;
/// The GBF version this implementation reads.
pub const GBF_VERSION: u16 = 1;
/// Longest extended-form payload accepted (a tracking reply is a few KiB; the extended
/// form exists for camera images).
pub const MAX_EXTENDED_PAYLOAD: usize = 1 << 24;
/// Most frame items one reply holds (one per frame type of a sequence).
pub const MAX_FRAMES: usize = 8;
/// Most markers one 3-D item holds (tools of up to 20 markers report every marker; strays
/// are capped here).
pub const MAX_MARKERS_3D: usize = 64;
/// Most buttons one 1-D item holds.
pub const MAX_BUTTONS: usize = 16;
/// Most system alerts one frame holds.
pub const MAX_ALERTS: usize = 32;

/// The handle of the 3-D item that lists stray markers.
pub const STRAY_HANDLE: u16 = 0xFFFF;

/// 6-D status bit: no transform (the item has no numbers).
pub const STATUS_MISSING: u16 = 0x0100;

/// 3-D marker status: the marker was not seen (the item has no position).
pub const MARKER_MISSING: u8 = 0x01;
/// 3-D marker status: seen and used.
pub const MARKER_OK: u8 = 0x00;

const COMPONENT_HEADER_LEN: usize = 12;
const CRC_LEN: usize = 2;

/// GBF component types.
pub mod component {
    /// Frame data: one item per frame, each holding a container of the others.
    pub const FRAME: u16 = 0x0001;
    /// 6-D transforms.
    pub const DATA_6D: u16 = 0x0002;
    /// 3-D marker positions.
    pub const DATA_3D: u16 = 0x0003;
    /// 1-D data (buttons).
    pub const DATA_1D: u16 = 0x0004;
    /// 2-D data (lines of sight).
    pub const DATA_2D: u16 = 0x0005;
    /// Camera images.
    pub const IMAGE: u16 = 0x000A;
    /// Scaled sensor U,V data.
    pub const SENSOR_UV: u16 = 0x0011;
    /// System alerts (faults, alerts, events).
    pub const SYSTEM_ALERT: u16 = 0x0012;
}

/// What kind of frame of the device's sequence a frame item is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameType {
    /// A frame with no data.
    Dummy,
    /// Active wireless tools (their own infrared markers, fired on command).
    ActiveWireless,
    /// Passive (retro-reflective) tools.
    Passive,
    /// Active wired tools.
    Active,
    /// Laser.
    Laser,
    /// Illuminated.
    Illuminated,
    /// Background (no illumination).
    Background,
    /// Magnetic (EM tools of a hybrid system).
    Magnetic,
    /// A type this implementation does not know.
    Other(u8),
}

impl FrameType {
    /// The type of a code on the wire.
    pub fn from_code(code: u8) -> Self {
        match code {
            0 => FrameType::Dummy,
            1 => FrameType::ActiveWireless,
            2 => FrameType::Passive,
            3 => FrameType::Active,
            4 => FrameType::Laser,
            5 => FrameType::Illuminated,
            6 => FrameType::Background,
            7 => FrameType::Magnetic,
            other => FrameType::Other(other),
        }
    }

    /// The code on the wire.
    pub fn code(self) -> u8 {
        match self {
            FrameType::Dummy => 0,
            FrameType::ActiveWireless => 1,
            FrameType::Passive => 2,
            FrameType::Active => 3,
            FrameType::Laser => 4,
            FrameType::Illuminated => 5,
            FrameType::Background => 6,
            FrameType::Magnetic => 7,
            FrameType::Other(code) => code,
        }
    }
}

/// A tool's 6-D item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tool6d {
    /// Port handle (the low byte is the CAPI handle).
    pub handle: u16,
    /// Status: bits 0-7 an error code ([`Tool6d::error_code`]), bit 8 missing, bits 13-15
    /// the face of a multi-face tool.
    pub status: u16,
    /// The transform, absent when the status says missing.
    pub transform: Option<Transform>,
}

impl Tool6d {
    /// Bits 0-7 of the status: 0 enabled, 3 partially out of volume, 9 out of volume; when
    /// missing: 13 too few markers, 14 infrared interference, 17 bad fit, 31 tool missing,
    /// and others.
    pub fn error_code(&self) -> u8 {
        (self.status & 0xFF) as u8
    }

    /// The face of a multi-face tool that was tracked (bits 13-15).
    pub fn face(&self) -> u8 {
        (self.status >> 13) as u8
    }
}

/// One marker of a 3-D item.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Marker3d {
    /// Status: [`MARKER_OK`], [`MARKER_MISSING`], 2-4 seen but not used (angle, 3-D error,
    /// out of volume), 5 out of volume, 6 possible phantom, 7 saturated, 8 saturated and
    /// out of volume.
    pub status: u8,
    /// Index of the marker on the tool (0-based; sequential for strays).
    pub index: u16,
    /// Position, mm, tracker frame (absent when missing).
    pub position_mm: Option<[f32; 3]>,
}

/// A tool's (or the strays') 3-D item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Markers3d {
    /// Port handle, or [`STRAY_HANDLE`].
    pub handle: u16,
    /// Markers listed.
    pub count: usize,
    /// The markers (`count` valid).
    pub markers: [Marker3d; MAX_MARKERS_3D],
}

impl Markers3d {
    /// The listed markers.
    pub fn markers(&self) -> &[Marker3d] {
        &self.markers[..self.count]
    }
}

impl Default for Markers3d {
    fn default() -> Self {
        Self {
            handle: 0,
            count: 0,
            markers: [Marker3d::default(); MAX_MARKERS_3D],
        }
    }
}

/// A 1-D item: the buttons of a tool.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Buttons1d {
    /// Port handle (0xFFFF: buttons of no tool).
    pub handle: u16,
    /// Buttons listed.
    pub count: usize,
    /// State per button: 0 open, 1 closed (`count` valid).
    pub states: [u8; MAX_BUTTONS],
}

/// A system alert item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SystemAlert {
    /// 0 fault, 1 alert, 2 event.
    pub condition: u8,
    /// The code (e.g. alert 2: bump detected; event 1: active tool connected).
    pub code: u16,
}

/// One frame of the device's sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// What kind of frame.
    pub frame_type: FrameType,
    /// Its position in the device's sequence of frame types.
    pub sequence_index: u8,
    /// Frame status (0: no error).
    pub status: u16,
    /// The device's frame counter.
    pub frame_number: u32,
    /// The device's time of the frame: seconds since 1970 (UTC, as the device's clock
    /// says).
    pub time_s: u32,
    /// Nanoseconds of that second.
    pub time_ns: u32,
    /// 6-D items.
    pub tools: Vec<Tool6d>,
    /// 3-D items.
    pub markers: Vec<Markers3d>,
    /// 1-D items.
    pub buttons: Vec<Buttons1d>,
    /// System alerts.
    pub alerts: Vec<SystemAlert>,
    /// Components of types this implementation skips (2-D, sensor U,V, images, unknown,
    /// or an item format other than 0).
    pub skipped_components: u16,
}

impl Frame {
    /// An empty frame with room for the most items a reply can hold, so that decoding into
    /// it never allocates.
    pub fn with_capacity() -> Self {
        Self {
            frame_type: FrameType::Dummy,
            sequence_index: 0,
            status: 0,
            frame_number: 0,
            time_s: 0,
            time_ns: 0,
            tools: Vec::with_capacity(MAX_HANDLES),
            markers: Vec::with_capacity(MAX_HANDLES + 1),
            buttons: Vec::with_capacity(MAX_HANDLES),
            alerts: Vec::with_capacity(MAX_ALERTS),
            skipped_components: 0,
        }
    }

    fn clear(&mut self) {
        self.tools.clear();
        self.markers.clear();
        self.buttons.clear();
        self.alerts.clear();
        self.skipped_components = 0;
    }

    /// The device time of the frame, ns since 1970.
    pub fn device_time_ns(&self) -> u64 {
        u64::from(self.time_s) * 1_000_000_000 + u64::from(self.time_ns)
    }

    /// The 3-D item of `handle`, if the frame has one.
    pub fn markers_of(&self, handle: u16) -> Option<&Markers3d> {
        self.markers.iter().find(|m| m.handle == handle)
    }
}

/// System alert condition: an event (code 1: an active tool was connected, 5: the hardware
/// configuration changed).
pub const ALERT_EVENT: u8 = 2;
/// Event codes after which wired tools need setting up ([`Frame::as_bx`] reports them as
/// [`crate::system_status::PORT_OCCUPIED`]).
pub const EVENTS_NEW_TOOL: [u16; 2] = [1, 5];

impl Frame {
    /// The frame as a BX reply says it, for code written against BX: each 6-D item a
    /// handle (valid with its transform, or missing) with this frame's number and a port
    /// status from its error code; the 3-D item of the handle, if any, as marker
    /// information and the positions of the markers that have one, in index order (markers
    /// beyond the 20 a BX handle holds are left out); a tool-connected event as
    /// [`crate::system_status::PORT_OCCUPIED`]. Allocation-free when `out` has room
    /// ([`crate::BxReply::with_capacity`]).
    pub fn as_bx(&self, out: &mut crate::BxReply) {
        use crate::bx::{MarkerInfo, MarkerPositions};
        use crate::{BxHandle, HandleStatus, MAX_TOOL_MARKERS, port_status, system_status};
        out.handles.clear();
        out.strays.clear();
        out.system_status = 0;
        if self
            .alerts
            .iter()
            .any(|a| a.condition == ALERT_EVENT && EVENTS_NEW_TOOL.contains(&a.code))
        {
            out.system_status |= system_status::PORT_OCCUPIED;
        }
        for tool in self.tools.iter().take(crate::MAX_HANDLES) {
            let mut handle = BxHandle::new(
                tool.handle as u8,
                if tool.transform.is_some() {
                    HandleStatus::Valid
                } else {
                    HandleStatus::Missing
                },
            );
            handle.transform = tool.transform;
            handle.frame_number = self.frame_number;
            handle.port_status =
                port_status::OCCUPIED | port_status::INITIALIZED | port_status::ENABLED;
            handle.port_status |= match tool.error_code() {
                3 => port_status::PARTIALLY_IN_VOLUME,
                9 | 31 => port_status::OUT_OF_VOLUME,
                _ => 0,
            };
            if let Some(item) = self.markers_of(tool.handle) {
                let mut info = MarkerInfo::default();
                let mut positions = MarkerPositions::default();
                let mut listed: [Option<([f32; 3], bool)>; MAX_TOOL_MARKERS] =
                    [None; MAX_TOOL_MARKERS];
                for marker in item.markers() {
                    let i = usize::from(marker.index);
                    let (Some(p), Some(slot)) = (marker.position_mm, listed.get_mut(i)) else {
                        continue;
                    };
                    let out_of_volume = matches!(marker.status, 4 | 5 | 8);
                    info.status[i] = match marker.status {
                        MARKER_OK => crate::bx::MARKER_USED,
                        2 => crate::bx::MARKER_EXCEEDED_ANGLE,
                        4 | 5 | 8 => crate::bx::MARKER_USED_OUT_OF_VOLUME,
                        _ => crate::bx::MARKER_EXCEEDED_3D_ERROR,
                    };
                    *slot = Some((p, out_of_volume));
                }
                for (p, out_of_volume) in listed.into_iter().flatten() {
                    let k = usize::from(positions.count);
                    positions.positions_mm[k] = p;
                    positions.out_of_volume |= u32::from(out_of_volume) << k;
                    positions.count += 1;
                }
                handle.marker_info = Some(info);
                handle.markers = Some(positions);
            }
            out.handles.push(handle);
        }
    }
}

/// Which header a reply has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Header {
    /// 0xA5C4, u16 length, header and payload CRCs.
    Short,
    /// 0xA5C8, u32 length, no CRCs.
    Extended,
}

/// A whole BX2 reply: its frames, in reply order.
#[derive(Debug, Clone, PartialEq)]
pub struct Bx2Reply {
    /// The header it came with.
    pub header: Header,
    /// Frames; only the first `frame_count` are this reply's (the rest keep their room).
    frames: Vec<Frame>,
    frame_count: usize,
    /// System alerts outside any frame.
    pub alerts: Vec<SystemAlert>,
    /// Top-level components this implementation skips.
    pub skipped_components: u16,
}

impl Default for Bx2Reply {
    fn default() -> Self {
        Self {
            header: Header::Short,
            frames: Vec::new(),
            frame_count: 0,
            alerts: Vec::new(),
            skipped_components: 0,
        }
    }
}

impl Bx2Reply {
    /// An empty reply with room for the most a reply can hold: decoding into it never
    /// allocates.
    pub fn with_capacity() -> Self {
        Self {
            header: Header::Short,
            frames: (0..MAX_FRAMES).map(|_| Frame::with_capacity()).collect(),
            frame_count: 0,
            alerts: Vec::with_capacity(MAX_ALERTS),
            skipped_components: 0,
        }
    }

    /// A reply of `frames`.
    pub fn new(header: Header, frames: Vec<Frame>) -> Self {
        let frame_count = frames.len();
        Self {
            header,
            frames,
            frame_count,
            alerts: Vec::new(),
            skipped_components: 0,
        }
    }

    /// The reply's frames.
    pub fn frames(&self) -> &[Frame] {
        &self.frames[..self.frame_count]
    }

    fn next_frame(&mut self) -> Result<&mut Frame, ReplyError> {
        if self.frame_count == MAX_FRAMES {
            return Err(ReplyError::TooMany("frames"));
        }
        if self.frames.len() == self.frame_count {
            self.frames.push(Frame::with_capacity());
        }
        let frame = &mut self.frames[self.frame_count];
        frame.clear();
        self.frame_count += 1;
        Ok(frame)
    }
}

/// Whether `bytes` start like a binary reply of either header.
pub fn is_binary_start(bytes: &[u8]) -> bool {
    bytes.starts_with(&MAGIC_SHORT) || bytes.starts_with(&MAGIC_EXTENDED)
}

/// Checks a header (either form) and returns the whole reply's length, so a reader knows
/// how many more bytes to wait for. A short header is the one of `BX` too.
///
/// # Errors
/// [`ReplyError::BadMagic`], [`ReplyError::BadCrc`] for a corrupt short header,
/// [`ReplyError::TooMany`] for an extended length above [`MAX_EXTENDED_PAYLOAD`].
pub fn reply_len(header: &[u8; HEADER_LEN]) -> Result<usize, ReplyError> {
    match [header[0], header[1]] {
        MAGIC_SHORT => crate::bx::reply_len(header),
        MAGIC_EXTENDED => {
            let len = u32::from_le_bytes([header[2], header[3], header[4], header[5]]) as usize;
            if len > MAX_EXTENDED_PAYLOAD {
                return Err(ReplyError::TooMany("payload bytes"));
            }
            Ok(HEADER_LEN + len)
        }
        _ => Err(ReplyError::BadMagic),
    }
}

/// Decodes a whole BX2 reply ([`reply_len`] bytes).
///
/// Values are not judged: a NaN transform is returned as received, for the driver to
/// reject.
///
/// # Errors
/// [`ReplyError`]; never panics: a corrupt header or payload (CRCs of the short form),
/// a length that disagrees with the bytes, a GBF version other than 1, a component whose
/// size disagrees with its items, counts above this module's maxima.
pub fn decode(bytes: &[u8]) -> Result<Bx2Reply, ReplyError> {
    let mut reply = Bx2Reply::default();
    decode_into(bytes, &mut reply)?;
    Ok(reply)
}

/// [`decode`] into `reply`, reusing its room: allocation-free for a reply from
/// [`Bx2Reply::with_capacity`]. On an error `reply` holds what was decoded before it (do
/// not use it).
///
/// # Errors
/// As [`decode`].
pub fn decode_into(bytes: &[u8], reply: &mut Bx2Reply) -> Result<(), ReplyError> {
    reply.frame_count = 0;
    reply.alerts.clear();
    reply.skipped_components = 0;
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
    let payload = if bytes.starts_with(&MAGIC_SHORT) {
        reply.header = Header::Short;
        let (framed, crc) = bytes
            .split_last_chunk::<CRC_LEN>()
            .ok_or(ReplyError::TooShort(bytes.len()))?;
        let payload = framed.get(HEADER_LEN..).unwrap_or_default();
        let received = u16::from_le_bytes(*crc);
        let computed = crc16(payload);
        if received != computed {
            return Err(ReplyError::BadCrc { received, computed });
        }
        payload
    } else {
        reply.header = Header::Extended;
        &bytes[HEADER_LEN..]
    };
    let mut r = Reader(payload);
    let components = container_header(&mut r)?;
    for _ in 0..components {
        let (kind, format, items, mut body) = component_header(&mut r)?;
        match kind {
            component::FRAME if format == 0 => {
                for _ in 0..items {
                    decode_frame(&mut body, reply)?;
                }
                body.end("a frame component's size disagrees with its items")?;
            }
            component::SYSTEM_ALERT if format == 0 => {
                decode_alerts(&mut body, items, &mut reply.alerts)?;
            }
            _ => reply.skipped_components = reply.skipped_components.saturating_add(1),
        }
    }
    r.end("bytes after the last component")
}

/// Reads a container's version and component count.
fn container_header(r: &mut Reader<'_>) -> Result<u16, ReplyError> {
    if r.u16()? != GBF_VERSION {
        return Err(ReplyError::Malformed("GBF version is not 1"));
    }
    r.u16()
}

/// Reads a component header; returns its type, item format, item count and a reader of
/// its items.
fn component_header<'a>(r: &mut Reader<'a>) -> Result<(u16, u16, u32, Reader<'a>), ReplyError> {
    let kind = r.u16()?;
    let size = r.u32()? as usize;
    let format = r.u16()?;
    let items = r.u32()?;
    let body_len = size
        .checked_sub(COMPONENT_HEADER_LEN)
        .ok_or(ReplyError::Malformed("component size below its header"))?;
    let body = r.take(body_len)?;
    Ok((kind, format, items, Reader(body)))
}

fn decode_frame(r: &mut Reader<'_>, reply: &mut Bx2Reply) -> Result<(), ReplyError> {
    let frame = reply.next_frame()?;
    frame.frame_type = FrameType::from_code(r.u8()?);
    frame.sequence_index = r.u8()?;
    frame.status = r.u16()?;
    frame.frame_number = r.u32()?;
    frame.time_s = r.u32()?;
    frame.time_ns = r.u32()?;
    if frame.time_ns >= 1_000_000_000 {
        return Err(ReplyError::Malformed(
            "frame time nanoseconds above a second",
        ));
    }
    let components = container_header(r)?;
    for _ in 0..components {
        let (kind, format, items, mut body) = component_header(r)?;
        if format != 0 {
            frame.skipped_components = frame.skipped_components.saturating_add(1);
            continue;
        }
        match kind {
            component::DATA_6D => {
                for _ in 0..items {
                    if frame.tools.len() == MAX_HANDLES {
                        return Err(ReplyError::TooMany("6-D items"));
                    }
                    let handle = body.u16()?;
                    let status = body.u16()?;
                    let transform = if status & STATUS_MISSING == 0 {
                        Some(Transform {
                            quaternion: [body.f32()?, body.f32()?, body.f32()?, body.f32()?],
                            translation_mm: body.point()?,
                            rms_error_mm: body.f32()?,
                        })
                    } else {
                        None
                    };
                    frame.tools.push(Tool6d {
                        handle,
                        status,
                        transform,
                    });
                }
                body.end("a 6-D component's size disagrees with its items")?;
            }
            component::DATA_3D => {
                for _ in 0..items {
                    if frame.markers.len() == MAX_HANDLES + 1 {
                        return Err(ReplyError::TooMany("3-D items"));
                    }
                    let handle = body.u16()?;
                    let count = usize::from(body.u16()?);
                    if count > MAX_MARKERS_3D {
                        return Err(ReplyError::TooMany("markers in a 3-D item"));
                    }
                    let mut item = Markers3d {
                        handle,
                        count,
                        ..Markers3d::default()
                    };
                    for marker in &mut item.markers[..count] {
                        marker.status = body.u8()?;
                        let _reserved = body.u8()?;
                        marker.index = body.u16()?;
                        marker.position_mm = if marker.status == MARKER_MISSING {
                            None
                        } else {
                            Some(body.point()?)
                        };
                    }
                    frame.markers.push(item);
                }
                body.end("a 3-D component's size disagrees with its items")?;
            }
            component::DATA_1D => {
                for _ in 0..items {
                    if frame.buttons.len() == MAX_HANDLES {
                        return Err(ReplyError::TooMany("1-D items"));
                    }
                    let handle = body.u16()?;
                    let count = usize::from(body.u16()?);
                    if count > MAX_BUTTONS {
                        return Err(ReplyError::TooMany("buttons"));
                    }
                    // One byte per button, padded to 4 (the guide's example has four
                    // buttons in 4 bytes; a last item may end without its padding).
                    let states = body.take(count)?;
                    let padding = (count.next_multiple_of(4) - count).min(body.0.len());
                    body.take(padding)?;
                    let mut item = Buttons1d {
                        handle,
                        count,
                        ..Buttons1d::default()
                    };
                    item.states[..count].copy_from_slice(states);
                    frame.buttons.push(item);
                }
                body.end("a 1-D component's size disagrees with its items")?;
            }
            component::SYSTEM_ALERT => decode_alerts(&mut body, items, &mut frame.alerts)?,
            _ => frame.skipped_components = frame.skipped_components.saturating_add(1),
        }
    }
    Ok(())
}

fn decode_alerts(
    r: &mut Reader<'_>,
    items: u32,
    alerts: &mut Vec<SystemAlert>,
) -> Result<(), ReplyError> {
    for _ in 0..items {
        if alerts.len() == MAX_ALERTS {
            return Err(ReplyError::TooMany("system alerts"));
        }
        let condition = r.u8()?;
        let _reserved = r.u8()?;
        let code = r.u16()?;
        alerts.push(SystemAlert { condition, code });
    }
    r.end("a system alert component's size disagrees with its items")
}

/// Appends the reply a device sends for `reply` (its header form, frames and alerts).
/// Every frame gets a system alert component (empty when it has no alerts); 6-D, 3-D and
/// 1-D components only when they have items. Counts above this module's maxima are
/// capped, as the decoder would refuse them.
pub fn encode(reply: &Bx2Reply, out: &mut Vec<u8>) {
    let start = out.len();
    out.extend_from_slice(&[0; HEADER_LEN]);
    let payload_start = out.len();
    let frames = &reply.frames()[..reply.frames().len().min(MAX_FRAMES)];
    let top_components = 1 + u16::from(!reply.alerts.is_empty());
    push_u16(out, GBF_VERSION);
    push_u16(out, top_components);
    let frame_component = begin_component(out, component::FRAME, frames.len());
    for frame in frames {
        encode_frame(frame, out);
    }
    end_component(out, frame_component);
    if !reply.alerts.is_empty() {
        encode_alerts(&reply.alerts, out);
    }
    let payload_len = out.len() - payload_start;
    match reply.header {
        Header::Short => {
            let mut header = [0; HEADER_LEN];
            header[..2].copy_from_slice(&MAGIC_SHORT);
            // A payload above 64 KiB needs the extended header; capped here.
            header[2..4].copy_from_slice(&(payload_len.min(0xFFFF) as u16).to_le_bytes());
            let header_crc = crc16(&header[..4]);
            header[4..].copy_from_slice(&header_crc.to_le_bytes());
            out[start..payload_start].copy_from_slice(&header);
            let payload_crc = crc16(&out[payload_start..]);
            push_u16(out, payload_crc);
        }
        Header::Extended => {
            out[start..start + 2].copy_from_slice(&MAGIC_EXTENDED);
            out[start + 2..payload_start].copy_from_slice(&(payload_len as u32).to_le_bytes());
        }
    }
}

fn encode_frame(frame: &Frame, out: &mut Vec<u8>) {
    out.push(frame.frame_type.code());
    out.push(frame.sequence_index);
    push_u16(out, frame.status);
    out.extend_from_slice(&frame.frame_number.to_le_bytes());
    out.extend_from_slice(&frame.time_s.to_le_bytes());
    out.extend_from_slice(&frame.time_ns.min(999_999_999).to_le_bytes());
    let tools = &frame.tools[..frame.tools.len().min(MAX_HANDLES)];
    let markers = &frame.markers[..frame.markers.len().min(MAX_HANDLES + 1)];
    let buttons = &frame.buttons[..frame.buttons.len().min(MAX_HANDLES)];
    // The system alert component is always there, with no items when all is well (as in
    // the guide's example); the others only when they have items.
    let components = [
        true,
        !tools.is_empty(),
        !markers.is_empty(),
        !buttons.is_empty(),
    ];
    push_u16(out, GBF_VERSION);
    push_u16(out, components.iter().filter(|c| **c).count() as u16);
    encode_alerts(&frame.alerts, out);
    if !tools.is_empty() {
        let c = begin_component(out, component::DATA_6D, tools.len());
        for tool in tools {
            push_u16(out, tool.handle);
            match tool.transform {
                Some(t) => {
                    push_u16(out, tool.status & !STATUS_MISSING);
                    for value in t.quaternion {
                        out.extend_from_slice(&value.to_le_bytes());
                    }
                    push_point(out, &t.translation_mm);
                    out.extend_from_slice(&t.rms_error_mm.to_le_bytes());
                }
                None => push_u16(out, tool.status | STATUS_MISSING),
            }
        }
        end_component(out, c);
    }
    if !markers.is_empty() {
        let c = begin_component(out, component::DATA_3D, markers.len());
        for item in markers {
            let listed = &item.markers[..item.count.min(MAX_MARKERS_3D)];
            push_u16(out, item.handle);
            push_u16(out, listed.len() as u16);
            for marker in listed {
                match marker.position_mm {
                    Some(p) if marker.status != MARKER_MISSING => {
                        out.push(marker.status);
                        out.push(0);
                        push_u16(out, marker.index);
                        push_point(out, &p);
                    }
                    _ => {
                        out.push(MARKER_MISSING);
                        out.push(0);
                        push_u16(out, marker.index);
                    }
                }
            }
        }
        end_component(out, c);
    }
    if !buttons.is_empty() {
        let c = begin_component(out, component::DATA_1D, buttons.len());
        for item in buttons {
            let count = item.count.min(MAX_BUTTONS);
            push_u16(out, item.handle);
            push_u16(out, count as u16);
            out.extend_from_slice(&item.states[..count]);
            out.resize(out.len() + count.next_multiple_of(4) - count, 0);
        }
        end_component(out, c);
    }
}

fn encode_alerts(alerts: &[SystemAlert], out: &mut Vec<u8>) {
    let alerts = &alerts[..alerts.len().min(MAX_ALERTS)];
    let c = begin_component(out, component::SYSTEM_ALERT, alerts.len());
    for alert in alerts {
        out.push(alert.condition);
        out.push(0);
        push_u16(out, alert.code);
    }
    end_component(out, c);
}

/// Writes a component header with its size to be filled in; returns where it starts.
fn begin_component(out: &mut Vec<u8>, kind: u16, items: usize) -> usize {
    let start = out.len();
    push_u16(out, kind);
    out.extend_from_slice(&[0; 4]);
    push_u16(out, 0);
    out.extend_from_slice(&(items as u32).to_le_bytes());
    start
}

fn end_component(out: &mut [u8], start: usize) {
    let size = (out.len() - start) as u32;
    out[start + 2..start + 6].copy_from_slice(&size.to_le_bytes());
}

fn push_u16(out: &mut Vec<u8>, value: u16) {
    out.extend_from_slice(&value.to_le_bytes());
}

fn push_point(out: &mut Vec<u8>, point: &[f32; 3]) {
    for value in point {
        out.extend_from_slice(&value.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Bytes of a frame item before its container.
    const FRAME_ITEM_HEADER_LEN: usize = 16;

    fn hex(text: &str) -> Vec<u8> {
        let digits: Vec<u8> = text.bytes().filter(u8::is_ascii_hexdigit).collect();
        digits
            .chunks(2)
            .map(|pair| u8::from_str_radix(std::str::from_utf8(pair).unwrap(), 16).unwrap())
            .collect()
    }

    /// The Vega API guide's example reply to `BX2 --6d=tools --1d=none` with two passive
    /// tools loaded, byte for byte as the guide prints it (handle 3 tracked, handle 4
    /// missing: too few markers).
    fn guide_example() -> Vec<u8> {
        hex(
            "C4 A5 64 00 07 D3 01 00 01 00 01 00 60 00 00 00 00 00 01 00 00 00 02 00 00
             00 BF 05 2E 38 CB 74 75 57 12 A2 D9 2A 01 00 02 00 12 00 0C 00 00 00 00 00
             00 00 00 00 02 00 34 00 00 00 00 00 02 00 00 00 03 00 00 20 79 3A 7E 3F 76
             F0 37 BD DE 39 DE BD 83 3A B2 BA 10 95 6A 42 C0 05 F6 C2 BD CA 8C C4 6F 7B
             CE 3C 04 00 0D 01 F3 7D",
        )
    }

    #[test]
    fn the_guide_example_decodes_to_what_the_guide_says() {
        let bytes = guide_example();
        assert_eq!(bytes.len(), 108);
        assert_eq!(reply_len(bytes.first_chunk().unwrap()), Ok(108));
        let reply = decode(&bytes).unwrap();
        assert_eq!(reply.header, Header::Short);
        let [frame] = reply.frames() else {
            panic!("{reply:?}")
        };
        assert_eq!(frame.frame_type, FrameType::Passive);
        assert_eq!(frame.frame_number, 0x382E_05BF);
        assert_eq!((frame.time_s, frame.time_ns), (0x5775_74CB, 0x2AD9_A212));
        assert!(frame.alerts.is_empty());
        let [tracked, missing] = frame.tools.as_slice() else {
            panic!("{frame:?}")
        };
        assert_eq!(
            (tracked.handle, tracked.face(), tracked.error_code()),
            (3, 1, 0)
        );
        let t = tracked.transform.unwrap();
        // The values the guide prints beside the bytes.
        let close = |a: f32, b: f32| (a - b).abs() <= 1e-6 * b.abs().max(1.0);
        let expected = [
            0.993_079_7,
            -0.044_907_056,
            -0.108_508_81,
            -0.001_359_776,
            58.645_57,
            -123.011_23,
            -1_126.335_6,
            0.025_205_342,
        ];
        let got = [
            t.quaternion[0],
            t.quaternion[1],
            t.quaternion[2],
            t.quaternion[3],
            t.translation_mm[0],
            t.translation_mm[1],
            t.translation_mm[2],
            t.rms_error_mm,
        ];
        for (g, e) in got.iter().zip(expected) {
            assert!(close(*g, e), "{got:?}");
        }
        assert_eq!((missing.handle, missing.error_code()), (4, 13));
        assert!(missing.transform.is_none());
        // And it encodes back to the same bytes.
        let mut again = Vec::new();
        encode(&reply, &mut again);
        assert_eq!(again, bytes);
    }

    #[test]
    fn a_frame_reads_as_a_bx_reply_of_its_tools() {
        let mut frame = decode(&guide_example()).unwrap().frames()[0].clone();
        let mut markers = Markers3d {
            handle: 3,
            count: 3,
            ..Markers3d::default()
        };
        markers.markers[0] = Marker3d {
            status: MARKER_OK,
            index: 2,
            position_mm: Some([1.0, 2.0, 3.0]),
        };
        markers.markers[1] = Marker3d {
            status: MARKER_MISSING,
            index: 1,
            position_mm: None,
        };
        markers.markers[2] = Marker3d {
            status: 5,
            index: 0,
            position_mm: Some([4.0, 5.0, 6.0]),
        };
        frame.markers.push(markers);
        frame.alerts.push(SystemAlert {
            condition: ALERT_EVENT,
            code: 1,
        });
        let mut bx = crate::BxReply::with_capacity();
        frame.as_bx(&mut bx);
        assert_eq!(bx.system_status, crate::system_status::PORT_OCCUPIED);
        let [tracked, missing] = bx.handles.as_slice() else {
            panic!("{bx:?}")
        };
        assert_eq!(tracked.handle, 3);
        assert_eq!(tracked.status, crate::HandleStatus::Valid);
        assert_eq!(tracked.frame_number, 0x382E_05BF);
        assert_eq!(tracked.transform, frame.tools[0].transform);
        // Markers 0 (out of volume) and 2 seen, listed in index order.
        let positions = tracked.markers.unwrap();
        assert_eq!(positions.count, 2);
        assert_eq!(positions.positions_mm[0], [4.0, 5.0, 6.0]);
        assert_eq!(positions.positions_mm[1], [1.0, 2.0, 3.0]);
        assert_eq!(positions.out_of_volume, 0b01);
        let info = tracked.marker_info.unwrap();
        assert_eq!(
            info.status[..3],
            [
                crate::bx::MARKER_USED_OUT_OF_VOLUME,
                crate::bx::MARKER_MISSING,
                crate::bx::MARKER_USED
            ]
        );
        assert_eq!(missing.status, crate::HandleStatus::Missing);
        assert!(missing.markers.is_none());
    }

    #[test]
    fn corrupt_replies_are_refused_with_what_is_wrong() {
        let good = guide_example();
        let mut bad_payload = good.clone();
        bad_payload[40] ^= 0x10;
        assert!(matches!(
            decode(&bad_payload),
            Err(ReplyError::BadCrc { .. })
        ));
        let mut bad_header = good.clone();
        bad_header[2] ^= 1;
        assert!(matches!(
            decode(&bad_header),
            Err(ReplyError::BadCrc { .. })
        ));
        assert!(matches!(
            decode(&good[..100]),
            Err(ReplyError::LengthMismatch { .. })
        ));
        assert_eq!(decode(b"OKAYA896\r"), Err(ReplyError::BadMagic));
        assert_eq!(decode(&good[..3]), Err(ReplyError::TooShort(3)));
    }

    #[test]
    fn the_extended_header_carries_a_u32_length_and_no_crc() {
        let short = decode(&guide_example()).unwrap();
        let extended = Bx2Reply {
            header: Header::Extended,
            ..short.clone()
        };
        let mut bytes = Vec::new();
        encode(&extended, &mut bytes);
        assert_eq!(&bytes[..6], &hex("C8A5 64000000"));
        assert_eq!(bytes.len(), 6 + 100);
        let decoded = decode(&bytes).unwrap();
        assert_eq!(decoded.frames(), short.frames());
        assert_eq!(decoded.header, Header::Extended);
        let huge = hex("C8A5 FFFFFFFF");
        assert_eq!(
            reply_len(huge.first_chunk().unwrap()),
            Err(ReplyError::TooMany("payload bytes"))
        );
    }

    #[test]
    fn unknown_components_are_skipped_by_their_size() {
        // A 2-D component of 20 bytes in the frame's container, before the other two.
        let reply = decode(&guide_example()).unwrap();
        let bytes = guide_example();
        let payload = &bytes[HEADER_LEN..bytes.len() - 2];
        let frame_item_start = 4 + COMPONENT_HEADER_LEN;
        let nested = frame_item_start + FRAME_ITEM_HEADER_LEN;
        let mut edited = payload[..nested].to_vec();
        edited.extend_from_slice(&1u16.to_le_bytes());
        edited.extend_from_slice(&3u16.to_le_bytes());
        edited.extend_from_slice(&component::DATA_2D.to_le_bytes());
        edited.extend_from_slice(&20u32.to_le_bytes());
        edited.extend_from_slice(&0u16.to_le_bytes());
        edited.extend_from_slice(&1u32.to_le_bytes());
        edited.extend_from_slice(&[0xAB; 8]);
        edited.extend_from_slice(&payload[nested + 4..]);
        let frame_size = (edited.len() - 4) as u32;
        edited[6..10].copy_from_slice(&frame_size.to_le_bytes());
        let framed = frame_payload(&edited);
        let decoded = decode(&framed).unwrap();
        assert_eq!(decoded.frames()[0].skipped_components, 1);
        assert_eq!(decoded.frames()[0].tools, reply.frames()[0].tools);
    }

    fn frame_payload(payload: &[u8]) -> Vec<u8> {
        let mut out = MAGIC_SHORT.to_vec();
        out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        let crc = crc16(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out.extend_from_slice(payload);
        out.extend_from_slice(&crc16(payload).to_le_bytes());
        out
    }

    fn transform() -> impl Strategy<Value = Transform> {
        (
            prop::array::uniform4(-1.0f32..1.0),
            prop::array::uniform3(-3000.0f32..3000.0),
            0.0f32..2.0,
        )
            .prop_map(|(quaternion, translation_mm, rms_error_mm)| Transform {
                quaternion,
                translation_mm,
                rms_error_mm,
            })
    }

    fn frame() -> impl Strategy<Value = Frame> {
        let tool = (any::<u16>(), any::<u16>(), prop::option::of(transform())).prop_map(
            |(handle, status, transform)| Tool6d {
                handle,
                status: match transform {
                    Some(_) => status & !STATUS_MISSING,
                    None => status | STATUS_MISSING,
                },
                transform,
            },
        );
        let marker = (
            0u8..9,
            any::<u16>(),
            prop::array::uniform3(-3000.0f32..3000.0),
        )
            .prop_map(|(status, index, p)| Marker3d {
                status,
                index,
                position_mm: (status != MARKER_MISSING).then_some(p),
            });
        let markers =
            (any::<u16>(), prop::collection::vec(marker, 0..25)).prop_map(|(handle, listed)| {
                let mut item = Markers3d {
                    handle,
                    count: listed.len(),
                    ..Markers3d::default()
                };
                item.markers[..listed.len()].copy_from_slice(&listed);
                item
            });
        let buttons =
            (any::<u16>(), prop::collection::vec(0u8..2, 0..9)).prop_map(|(handle, states)| {
                let mut item = Buttons1d {
                    handle,
                    count: states.len(),
                    ..Buttons1d::default()
                };
                item.states[..states.len()].copy_from_slice(&states);
                item
            });
        let alert =
            (0u8..3, any::<u16>()).prop_map(|(condition, code)| SystemAlert { condition, code });
        (
            0u8..10,
            any::<u8>(),
            any::<u16>(),
            any::<u32>(),
            any::<u32>(),
            0u32..1_000_000_000,
            prop::collection::vec(tool, 0..6),
            prop::collection::vec(markers, 0..4),
            prop::collection::vec(buttons, 0..3),
            prop::collection::vec(alert, 0..3),
        )
            .prop_map(
                |(
                    kind,
                    sequence_index,
                    status,
                    frame_number,
                    time_s,
                    time_ns,
                    tools,
                    markers,
                    buttons,
                    alerts,
                )| {
                    Frame {
                        frame_type: FrameType::from_code(kind),
                        sequence_index,
                        status,
                        frame_number,
                        time_s,
                        time_ns,
                        tools,
                        markers,
                        buttons,
                        alerts,
                        skipped_components: 0,
                    }
                },
            )
    }

    proptest! {
        #[test]
        fn every_reply_round_trips_in_both_header_forms(
            frames in prop::collection::vec(frame(), 0..4),
            extended in any::<bool>(),
        ) {
            let header = if extended { Header::Extended } else { Header::Short };
            let reply = Bx2Reply::new(header, frames);
            let mut bytes = Vec::new();
            encode(&reply, &mut bytes);
            prop_assert_eq!(reply_len(bytes.first_chunk().unwrap()), Ok(bytes.len()));
            let mut decoded = Bx2Reply::with_capacity();
            decode_into(&bytes, &mut decoded).unwrap();
            prop_assert_eq!(decoded.frames(), reply.frames());
            prop_assert_eq!(decoded.header, header);
        }

        #[test]
        fn damaged_replies_never_panic_and_short_ones_never_decode(
            frames in prop::collection::vec(frame(), 1..3),
            flips in prop::collection::vec((any::<prop::sample::Index>(), 0u8..8), 1..4),
            cut in any::<prop::sample::Index>(),
        ) {
            let mut bytes = Vec::new();
            encode(&Bx2Reply::new(Header::Short, frames), &mut bytes);
            let mut damaged = bytes.clone();
            for (at, bit) in &flips {
                let at = at.index(damaged.len());
                damaged[at] ^= 1 << bit;
            }
            // A flipped bit is caught by a CRC (CRC-16 catches every error of up to 3 bits).
            prop_assert!(decode(&damaged).is_err() || damaged == bytes);
            let cut = cut.index(bytes.len());
            prop_assert!(decode(&bytes[..cut]).is_err());
        }

        #[test]
        fn any_payload_decodes_or_is_refused_without_panicking(
            payload in prop::collection::vec(any::<u8>(), 0..300),
        ) {
            let _ = decode(&frame_payload(&payload));
        }
    }
}
