//! Text replies: framing and CRC, `OKAY`, `ERRORxx`, `RESET`, `PHRQ`, `PHSR` and `VER` bodies.

use thiserror::Error;

use crate::MAX_HANDLES;
use crate::crc::crc16;
use crate::hex;

/// Why a reply cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ReplyError {
    /// Fewer bytes than the smallest reply of this kind.
    #[error("reply too short ({0} bytes)")]
    TooShort(usize),
    /// A text reply without its terminating `\r`.
    #[error("reply not terminated by a carriage return")]
    Unterminated,
    /// The CRC does not match the bytes it covers: the reply was corrupted.
    #[error("reply CRC mismatch: received {received:04X}, computed {computed:04X}")]
    BadCrc {
        /// The CRC the reply carried.
        received: u16,
        /// The CRC of the received bytes.
        computed: u16,
    },
    /// A BX reply that does not start with 0xA5C4.
    #[error("binary reply does not start with A5C4")]
    BadMagic,
    /// The reply's own length field disagrees with the bytes received.
    #[error("reply length field says {declared} bytes, {actual} received")]
    LengthMismatch {
        /// Bytes the header declares.
        declared: usize,
        /// Bytes present.
        actual: usize,
    },
    /// Bytes that are not what the format prescribes at this place.
    #[error("malformed reply: {0}")]
    Malformed(&'static str),
    /// More handles or markers than this implementation holds.
    #[error("too many {0} in the reply")]
    TooMany(&'static str),
    /// The device answered `ERRORxx`.
    #[error("device error {0:02X}")]
    Device(u8),
    /// The device answered `RESET` (it was reset, e.g. by a serial break).
    #[error("device reset")]
    Reset,
}

/// Appends a text reply as a device sends it: `body`, its CRC as four hex digits, `\r`.
pub fn encode_text(body: &[u8], out: &mut Vec<u8>) {
    out.extend_from_slice(body);
    hex::push(out, crc16(body).into(), 4);
    out.push(b'\r');
}

/// Checks a text reply (`\r` included) and returns its body without CRC and `\r`. The reply
/// ends at its single final `\r` (a TX body contains `\n`s, never `\r`); the CRC must be
/// four uppercase hex digits, as devices send it.
///
/// # Errors
/// [`ReplyError::BadCrc`] and framing errors ([`ReplyError::Unterminated`],
/// [`ReplyError::TooShort`], [`ReplyError::Malformed`] for a CRC that is not hex or a `\r`
/// inside the body); [`ReplyError::Device`] for `ERRORxx` and [`ReplyError::Reset`] for
/// `RESET` (both with a good CRC).
pub fn decode_text(reply: &[u8]) -> Result<&[u8], ReplyError> {
    let Some((&b'\r', framed)) = reply.split_last() else {
        return Err(ReplyError::Unterminated);
    };
    let body_len = framed
        .len()
        .checked_sub(4)
        .ok_or(ReplyError::TooShort(reply.len()))?;
    let (body, crc) = framed.split_at(body_len);
    // Devices send uppercase digits: accepting lowercase would let a flipped case bit pass.
    let received = hex::parse_u16(crc)
        .filter(|_| !crc.iter().any(u8::is_ascii_lowercase))
        .ok_or(ReplyError::Malformed("CRC is not 4 uppercase hex digits"))?;
    let computed = crc16(body);
    if received != computed {
        return Err(ReplyError::BadCrc { received, computed });
    }
    // A reader splits replies at `\r`: one inside the body would be a framing error.
    if body.contains(&b'\r') {
        return Err(ReplyError::Malformed("carriage return inside the reply"));
    }
    if let Some(code) = body.strip_prefix(b"ERROR") {
        return Err(hex::parse_u8(code).map_or(
            ReplyError::Malformed("ERROR without a 2-hex code"),
            ReplyError::Device,
        ));
    }
    if body == b"RESET" {
        return Err(ReplyError::Reset);
    }
    Ok(body)
}

/// Checks that a body is `OKAY`.
///
/// # Errors
/// [`ReplyError::Malformed`] otherwise.
pub fn expect_okay(body: &[u8]) -> Result<(), ReplyError> {
    if body == b"OKAY" {
        Ok(())
    } else {
        Err(ReplyError::Malformed("expected OKAY"))
    }
}

/// Parses a two-hex-digit port handle (the `PHRQ` reply).
///
/// # Errors
/// [`ReplyError::Malformed`] for anything but two hex digits.
pub fn parse_handle(body: &[u8]) -> Result<u8, ReplyError> {
    hex::parse_u8(body).ok_or(ReplyError::Malformed("a port handle is 2 hex digits"))
}

/// One entry of a `PHSR` reply: a port handle and its 12-bit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhsrEntry {
    /// Port handle.
    pub handle: u8,
    /// Port status ([`crate::port_status`] bits, low 12 bits).
    pub status: u16,
}

/// Characters of one `PHSR` entry: handle (2) and status (3).
const PHSR_ENTRY_LEN: usize = 5;

/// Parses a `PHSR` body: `nn` then `nn` times `hh` + `sss` (three hex digits).
///
/// # Errors
/// [`ReplyError`] when the count and the entries disagree or a field is not hex
/// ([`ReplyError::TooMany`] beyond [`MAX_HANDLES`]).
pub fn parse_phsr(body: &[u8]) -> Result<Vec<PhsrEntry>, ReplyError> {
    let (count, entries) = body
        .split_at_checked(2)
        .ok_or(ReplyError::TooShort(body.len()))?;
    let count =
        usize::from(hex::parse_u8(count).ok_or(ReplyError::Malformed("PHSR count is not hex"))?);
    if count > MAX_HANDLES {
        return Err(ReplyError::TooMany("port handles"));
    }
    let declared = 2 + count * PHSR_ENTRY_LEN;
    if body.len() != declared {
        return Err(ReplyError::LengthMismatch {
            declared,
            actual: body.len(),
        });
    }
    entries
        .chunks_exact(PHSR_ENTRY_LEN)
        .map(|entry| {
            let (handle, status) = entry.split_at(2);
            match (hex::parse_u8(handle), hex::parse(status)) {
                (Some(handle), Some(status)) => Ok(PhsrEntry {
                    handle,
                    // Three hex digits: at most 0xFFF.
                    status: status as u16,
                }),
                _ => Err(ReplyError::Malformed("PHSR entry is not hex")),
            }
        })
        .collect()
}

/// The `PHSR` body a device sends for `entries` (at most [`MAX_HANDLES`] of them; statuses
/// keep their low 12 bits).
pub fn encode_phsr(entries: &[PhsrEntry]) -> Vec<u8> {
    let entries = &entries[..entries.len().min(MAX_HANDLES)];
    let mut body = Vec::with_capacity(2 + entries.len() * PHSR_ENTRY_LEN);
    hex::push(&mut body, entries.len() as u32, 2);
    for entry in entries {
        hex::push(&mut body, entry.handle.into(), 2);
        hex::push(&mut body, entry.status.into(), 3);
    }
    body
}

/// An `APIREV` reply: `G.003.001` (family letter, major, minor).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ApiRevision {
    /// `G`: Polaris (Spectra and Vicra G.001, Vega and Lyra G.003); `D`: Aurora.
    pub family: u8,
    /// Incremented on incompatible changes.
    pub major: u16,
    /// Incremented on compatible additions.
    pub minor: u16,
}

impl ApiRevision {
    /// Whether the device answers `BX2` and `STREAM` (Polaris API G.003 and later).
    pub fn has_bx2(&self) -> bool {
        self.family == b'G' && self.major >= 3
    }

    /// The reply body a device sends.
    pub fn encode(&self) -> Vec<u8> {
        format!(
            "{}.{:03}.{:03}",
            self.family as char, self.major, self.minor
        )
        .into_bytes()
    }
}

/// Parses an `APIREV` body.
///
/// # Errors
/// [`ReplyError::Malformed`] for anything but `L.DDD.DDD`.
pub fn parse_api_revision(body: &[u8]) -> Result<ApiRevision, ReplyError> {
    let malformed = ReplyError::Malformed("an API revision is a letter, 3 digits, 3 digits");
    let [family, b'.', m0, m1, m2, b'.', n0, n1, n2] = *body else {
        return Err(malformed);
    };
    let number = |digits: [u8; 3]| {
        digits.iter().all(u8::is_ascii_digit).then(|| {
            digits
                .iter()
                .fold(0u16, |acc, d| acc * 10 + u16::from(d - b'0'))
        })
    };
    match (
        family.is_ascii_uppercase(),
        number([m0, m1, m2]),
        number([n0, n1, n2]),
    ) {
        (true, Some(major), Some(minor)) => Ok(ApiRevision {
            family,
            major,
            minor,
        }),
        _ => Err(malformed),
    }
}

/// What `PHINF` says of a port handle's tool (the fields asked for; the others empty).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ToolInfo {
    /// Option 0x0001: tool type (8 characters: main type 2 hex, switches, LEDs, reserved 2,
    /// subtype 2).
    pub tool_type: String,
    /// Option 0x0001: manufacturer (12 characters, blanks trimmed).
    pub manufacturer: String,
    /// Option 0x0001: tool revision (3 characters).
    pub revision: String,
    /// Option 0x0001: serial number (8 hex digits).
    pub serial: String,
    /// Option 0x0001: port status (2 hex digits).
    pub port_status: u8,
    /// Option 0x0002: wired electrical status (8 hex digits).
    pub electrical: u32,
    /// Option 0x0004: part number (20 characters, blanks trimmed).
    pub part_number: String,
    /// Option 0x0008: switch and LED bits (2 hex digits).
    pub switches: u8,
    /// Option 0x0010: marker type and wavelength (2 hex digits).
    pub marker_type: u8,
    /// Option 0x0020: physical port location (14 characters; a Vega: device 8, system type
    /// 1, tool type 1 (0 wired, 1 wireless), port 2, reserved 2).
    pub port_location: String,
}

/// Characters of each `PHINF` field, by option bit, in reply order.
const PHINF_FIELDS: [(u16, usize); 6] = [
    (crate::command::phinf_option::TOOL_INFO, 33),
    (crate::command::phinf_option::ELECTRICAL, 8),
    (crate::command::phinf_option::PART_NUMBER, 20),
    (crate::command::phinf_option::SWITCHES, 2),
    (crate::command::phinf_option::MARKER_TYPE, 2),
    (crate::command::phinf_option::PORT_LOCATION, 14),
];

/// Parses a `PHINF` body for a command with `options`: the fields of the set bits,
/// concatenated in increasing bit order. `Ok(None)`: the handle has no tool
/// (`UNOCCUPIED`).
///
/// # Errors
/// [`ReplyError::Malformed`] for options this implementation does not read, a body of
/// another length, or fields that are not what they should be.
pub fn parse_phinf(body: &[u8], options: u16) -> Result<Option<ToolInfo>, ReplyError> {
    use crate::command::phinf_option as option;
    if body == b"UNOCCUPIED" {
        return Ok(None);
    }
    if options & !option::SUPPORTED != 0 {
        return Err(ReplyError::Malformed(
            "PHINF option not read by this implementation",
        ));
    }
    if !body.iter().all(|b| (0x20..=0x7E).contains(b)) {
        return Err(ReplyError::Malformed("PHINF reply is not printable text"));
    }
    let declared: usize = PHINF_FIELDS
        .iter()
        .filter(|(bit, _)| options & bit != 0)
        .map(|(_, len)| len)
        .sum();
    if body.len() != declared {
        return Err(ReplyError::LengthMismatch {
            declared,
            actual: body.len(),
        });
    }
    let text = |bytes: &[u8]| String::from_utf8_lossy(bytes).trim_end().to_string();
    let hex_field =
        |bytes: &[u8]| hex::parse(bytes).ok_or(ReplyError::Malformed("a PHINF field is not hex"));
    let mut info = ToolInfo::default();
    let mut rest = body;
    for (bit, len) in PHINF_FIELDS {
        if options & bit == 0 {
            continue;
        }
        let (field, after) = rest.split_at(len);
        rest = after;
        match bit {
            option::TOOL_INFO => {
                info.tool_type = text(&field[..8]);
                info.manufacturer = text(&field[8..20]);
                info.revision = text(&field[20..23]);
                hex_field(&field[23..31])?;
                info.serial = text(&field[23..31]);
                info.port_status = hex_field(&field[31..33])? as u8;
            }
            option::ELECTRICAL => info.electrical = hex_field(field)?,
            option::PART_NUMBER => info.part_number = text(field),
            option::SWITCHES => info.switches = hex_field(field)? as u8,
            option::MARKER_TYPE => info.marker_type = hex_field(field)? as u8,
            _ => info.port_location = text(field),
        }
    }
    Ok(Some(info))
}

/// The `PHINF` body a device sends for `info` and `options` (the fields of the options
/// this implementation knows, padded or cut to their widths).
pub fn encode_phinf(info: &ToolInfo, options: u16) -> Vec<u8> {
    use crate::command::phinf_option as option;
    let fit = |text: &str, len: usize| format!("{text:<len$.len$}");
    let mut body = String::new();
    for (bit, _) in PHINF_FIELDS {
        if options & bit == 0 {
            continue;
        }
        body += &match bit {
            option::TOOL_INFO => format!(
                "{}{}{}{}{:02X}",
                fit(&info.tool_type, 8),
                fit(&info.manufacturer, 12),
                fit(&info.revision, 3),
                fit(&info.serial, 8),
                info.port_status
            ),
            option::ELECTRICAL => format!("{:08X}", info.electrical),
            option::PART_NUMBER => fit(&info.part_number, 20),
            option::SWITCHES => format!("{:02X}", info.switches),
            option::MARKER_TYPE => format!("{:02X}", info.marker_type),
            _ => fit(&info.port_location, 14),
        };
    }
    body.into_bytes()
}

/// What a `VER:0` reply says of the system.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Version {
    /// The whole reply body, lines joined by `\n` as received.
    pub text: String,
    /// Which family the text names.
    pub family: Family,
}

/// Device family, as identified from `VER`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Polaris Spectra or Vicra.
    Polaris,
    /// Polaris Vega (ST, VT, XT) or Lyra.
    Vega,
    /// Aurora.
    Aurora,
    /// Anything else.
    Unknown,
}

/// Parses a `VER` body (printable ASCII and newlines) and identifies the family by the first
/// of "Vega", "Aurora", "Polaris" (in this order) it contains, case-insensitive: a Vega's
/// text also says "Polaris".
///
/// # Errors
/// [`ReplyError::Malformed`] for non-printable bytes.
pub fn parse_version(body: &[u8]) -> Result<Version, ReplyError> {
    if !body
        .iter()
        .all(|&b| b == b'\n' || (0x20..=0x7E).contains(&b))
    {
        return Err(ReplyError::Malformed("VER reply is not printable text"));
    }
    // Printable ASCII is valid UTF-8.
    let text = String::from_utf8_lossy(body).into_owned();
    let lower = text.to_ascii_lowercase();
    let family = [
        ("vega", Family::Vega),
        // A Lyra speaks the Vega's API (revision G.003 and later).
        ("lyra", Family::Vega),
        ("aurora", Family::Aurora),
        ("polaris", Family::Polaris),
    ]
    .into_iter()
    .find(|(name, _)| lower.contains(name))
    .map_or(Family::Unknown, |(_, family)| family);
    Ok(Version { text, family })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn framed(body: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        encode_text(body, &mut out);
        out
    }

    #[test]
    fn api_revisions_of_the_guides_parse_and_say_whether_bx2_is_there() {
        // The Vega guide's and the Aurora guide's examples, CRCs included.
        assert_eq!(framed(b"G.003.001"), b"G.003.0016379\r");
        assert_eq!(framed(b"D.001.008"), b"D.001.00855D4\r");
        let vega = parse_api_revision(b"G.003.001").unwrap();
        assert!(vega.has_bx2());
        assert_eq!(vega.encode(), b"G.003.001");
        assert!(!parse_api_revision(b"G.001.012").unwrap().has_bx2());
        assert!(!parse_api_revision(b"D.001.008").unwrap().has_bx2());
        for bad in [&b"G.3.1"[..], b"g.003.001", b"G.00A.001", b"", b"G-003-001"] {
            assert!(parse_api_revision(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn phinf_fields_come_in_option_order_at_their_widths() {
        use crate::command::phinf_option as option;
        // The shape of the guide's example (tool type 08000000, NDI, revision 001,
        // serial 32C3D301, port status 11), with a part number and a port location.
        let body = b"08000000NDI         00132C3D30111PN-8700339          P9-0123401030 ";
        let options = option::TOOL_INFO | option::PART_NUMBER | option::PORT_LOCATION;
        let info = parse_phinf(body, options).unwrap().unwrap();
        assert_eq!(info.tool_type, "08000000");
        assert_eq!(info.manufacturer, "NDI");
        assert_eq!(info.revision, "001");
        assert_eq!(info.serial, "32C3D301");
        assert_eq!(info.port_status, 0x11);
        assert_eq!(info.part_number, "PN-8700339");
        assert_eq!(info.port_location, "P9-0123401030");
        assert_eq!(encode_phinf(&info, options), body);
        assert_eq!(parse_phinf(b"UNOCCUPIED", options), Ok(None));
        assert!(matches!(
            parse_phinf(&body[..60], options),
            Err(ReplyError::LengthMismatch { .. })
        ));
        assert!(parse_phinf(body, 0x0080).is_err());
        let mut bad_serial = body.to_vec();
        bad_serial[25] = b'Z';
        assert!(parse_phinf(&bad_serial, options).is_err());
    }

    #[test]
    fn known_replies() {
        assert_eq!(framed(b"OKAY"), b"OKAYA896\r");
        assert_eq!(framed(b"RESET"), b"RESETBE6F\r");
        assert_eq!(decode_text(b"OKAYA896\r"), Ok(&b"OKAY"[..]));
        assert_eq!(decode_text(b"RESETBE6F\r"), Err(ReplyError::Reset));
    }

    #[test]
    fn encode_appends() {
        let mut out = b"x".to_vec();
        encode_text(b"OKAY", &mut out);
        assert_eq!(out, b"xOKAYA896\r");
    }

    #[test]
    fn empty_body() {
        assert_eq!(framed(b""), b"0000\r");
        assert_eq!(decode_text(b"0000\r"), Ok(&b""[..]));
    }

    #[test]
    fn device_errors() {
        assert_eq!(
            decode_text(&framed(b"ERROR01")),
            Err(ReplyError::Device(0x01))
        );
        assert_eq!(
            decode_text(&framed(b"ERROR4A")),
            Err(ReplyError::Device(0x4A))
        );
        assert!(matches!(
            decode_text(&framed(b"ERROR")),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode_text(&framed(b"ERROR0")),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode_text(&framed(b"ERROR012")),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode_text(&framed(b"ERRORXY")),
            Err(ReplyError::Malformed(_))
        ));
    }

    #[test]
    fn reset_only_when_exact() {
        assert_eq!(decode_text(&framed(b"RESETX")), Ok(&b"RESETX"[..]));
    }

    #[test]
    fn rejects_framing_errors() {
        assert_eq!(decode_text(b""), Err(ReplyError::Unterminated));
        assert_eq!(decode_text(b"OKAYA896"), Err(ReplyError::Unterminated));
        assert_eq!(decode_text(b"OKAYA896\r\n"), Err(ReplyError::Unterminated));
        assert_eq!(decode_text(b"\r"), Err(ReplyError::TooShort(1)));
        assert_eq!(decode_text(b"896\r"), Err(ReplyError::TooShort(4)));
        assert_eq!(
            decode_text(b"OKAYA897\r"),
            Err(ReplyError::BadCrc {
                received: 0xA897,
                computed: 0xA896
            })
        );
        assert!(matches!(
            decode_text(b"OKAYA8G6\r"),
            Err(ReplyError::Malformed(_))
        ));
        // The device sends uppercase digits: a changed case is a corrupted byte.
        assert!(matches!(
            decode_text(b"OKAYa896\r"),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            decode_text(&framed(b"OK\rAY")),
            Err(ReplyError::Malformed(_))
        ));
    }

    #[test]
    fn okay() {
        assert_eq!(expect_okay(b"OKAY"), Ok(()));
        assert!(matches!(
            expect_okay(b"OKAY "),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(expect_okay(b""), Err(ReplyError::Malformed(_))));
    }

    #[test]
    fn handles() {
        assert_eq!(parse_handle(b"0A"), Ok(0x0A));
        assert_eq!(parse_handle(b"ff"), Ok(0xFF));
        for bad in [&b""[..], b"1", b"123", b"G1", b" 1"] {
            assert!(matches!(parse_handle(bad), Err(ReplyError::Malformed(_))));
        }
    }

    #[test]
    fn phsr_known_body() {
        let entries = parse_phsr(b"020A0310B001").unwrap();
        assert_eq!(
            entries,
            vec![
                PhsrEntry {
                    handle: 0x0A,
                    status: 0x031
                },
                PhsrEntry {
                    handle: 0x0B,
                    status: 0x001
                },
            ]
        );
        assert_eq!(encode_phsr(&entries), b"020A0310B001");
        assert_eq!(parse_phsr(b"00"), Ok(vec![]));
        assert_eq!(encode_phsr(&[]), b"00");
    }

    #[test]
    fn phsr_count_must_match_length() {
        assert_eq!(
            parse_phsr(b"020A031"),
            Err(ReplyError::LengthMismatch {
                declared: 12,
                actual: 7
            })
        );
        assert_eq!(
            parse_phsr(b"010A0310B001"),
            Err(ReplyError::LengthMismatch {
                declared: 7,
                actual: 12
            })
        );
        assert_eq!(
            parse_phsr(b"000"),
            Err(ReplyError::LengthMismatch {
                declared: 2,
                actual: 3
            })
        );
        assert_eq!(parse_phsr(b""), Err(ReplyError::TooShort(0)));
        assert_eq!(parse_phsr(b"0"), Err(ReplyError::TooShort(1)));
        assert!(matches!(parse_phsr(b"0X"), Err(ReplyError::Malformed(_))));
        assert!(matches!(
            parse_phsr(b"010A03G"),
            Err(ReplyError::Malformed(_))
        ));
        assert!(matches!(
            parse_phsr(b"01+A031"),
            Err(ReplyError::Malformed(_))
        ));
        assert_eq!(parse_phsr(b"FF"), Err(ReplyError::TooMany("port handles")));
    }

    #[test]
    fn phsr_encode_caps_and_masks() {
        let entries = vec![
            PhsrEntry {
                handle: 1,
                status: 0xF031
            };
            MAX_HANDLES + 3
        ];
        let body = encode_phsr(&entries);
        let parsed = parse_phsr(&body).unwrap();
        assert_eq!(parsed.len(), MAX_HANDLES);
        assert!(parsed.iter().all(|e| e.status == 0x031));
    }

    #[test]
    fn version_families() {
        let cases = [
            ("Polaris Vega\nCommon Firmware Version 003\n", Family::Vega),
            ("POLARIS VEGA XT", Family::Vega),
            ("Polaris Lyra", Family::Vega),
            (
                "Polaris Spectra Control Firmware\nNDI S/N: P6-00000\n",
                Family::Polaris,
            ),
            ("Polaris Vicra", Family::Polaris),
            ("Aurora Control Firmware\n", Family::Aurora),
            ("aurora", Family::Aurora),
            ("Optotrak Certus", Family::Unknown),
            ("", Family::Unknown),
        ];
        for (text, family) in cases {
            let version = parse_version(text.as_bytes()).unwrap();
            assert_eq!(version.family, family, "{text}");
            assert_eq!(version.text, text);
        }
    }

    #[test]
    fn version_rejects_control_bytes() {
        for bad in [&b"Polaris\r"[..], b"Polaris\t", b"Pol\xC3\xA1ris", b"\0"] {
            assert!(matches!(parse_version(bad), Err(ReplyError::Malformed(_))));
        }
    }

    /// A body a device may send that is not an `ERROR` or `RESET` reply.
    fn arb_body() -> impl Strategy<Value = Vec<u8>> {
        proptest::collection::vec(any::<u8>().prop_filter("no CR", |&b| b != b'\r'), 0..200)
            .prop_filter("not ERROR or RESET", |body| {
                !body.starts_with(b"ERROR") && body != b"RESET"
            })
    }

    proptest! {
        #[test]
        fn text_round_trip(body in arb_body()) {
            let reply = framed(&body);
            prop_assert_eq!(decode_text(&reply), Ok(&body[..]));
        }

        #[test]
        fn device_error_round_trip(code in any::<u8>()) {
            let body = format!("ERROR{code:02X}");
            let reply = framed(body.as_bytes());
            prop_assert_eq!(decode_text(&reply), Err(ReplyError::Device(code)));
        }

        #[test]
        fn flipped_bit_is_rejected(body in arb_body(), at in any::<prop::sample::Index>(), bit in 0..8u32) {
            let mut reply = framed(&body);
            let at = at.index(reply.len());
            reply[at] ^= 1 << bit;
            let result = decode_text(&reply);
            prop_assert!(
                matches!(
                    result,
                    Err(ReplyError::BadCrc { .. } | ReplyError::Malformed(_) | ReplyError::Unterminated)
                ),
                "{:?}",
                result
            );
        }

        #[test]
        fn truncated_reply_is_rejected(body in arb_body(), cut in any::<prop::sample::Index>()) {
            let reply = framed(&body);
            let cut = cut.index(reply.len());
            prop_assert!(decode_text(&reply[..cut]).is_err());
        }

        #[test]
        fn phsr_round_trip(entries in proptest::collection::vec(
            (any::<u8>(), 0u16..0x1000).prop_map(|(handle, status)| PhsrEntry { handle, status }),
            0..=MAX_HANDLES,
        )) {
            let body = encode_phsr(&entries);
            prop_assert_eq!(body.len(), 2 + 5 * entries.len());
            prop_assert_eq!(parse_phsr(&body), Ok(entries.clone()));
            let reply = framed(&body);
            prop_assert_eq!(parse_phsr(decode_text(&reply).unwrap()), Ok(entries));
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode_text(&bytes);
            let _ = expect_okay(&bytes);
            let _ = parse_handle(&bytes);
            let _ = parse_phsr(&bytes);
            let _ = parse_version(&bytes);
        }

        #[test]
        fn random_hex_phsr_never_panics(body in "[0-9A-Fa-f]{0,80}") {
            let _ = parse_phsr(body.as_bytes());
        }
    }
}
