//! The text tracking reply of `TX:oooo`.
//!
//! `nn` handle count, then per handle `hh` and either `UNOCCUPIED`, or `MISSING` / `DISABLED`,
//! or 51 characters of transform: q0 qx qy qz as 6 characters each (sign and 5 digits,
//! x 1e-4), tx ty tz as 7 characters each (sign and 6 digits, x 0.01 mm), the RMS error as 6
//! characters (sign and 5 digits, x 1e-4 mm); then (not for `UNOCCUPIED`) the port status as 8
//! hex digits and the frame number as 8 hex digits, and `\n`. After the last handle the
//! system status as 4 hex digits; the text framing ([`crate::reply`]) adds CRC and `\r`.

use crate::reply::ReplyError;
use crate::{MAX_HANDLES, Transform, hex};

/// TX reply option bits.
pub mod options {
    /// Transforms, port status and frame number of each handle.
    pub const TRANSFORMS: u16 = 0x0001;
    /// Also report handles that are not normally reported.
    pub const NOT_NORMALLY_REPORTED: u16 = 0x0800;
}

/// What the reply says of one handle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TxStatus {
    /// Tracked: its transform (quantized as the text format prescribes).
    Valid(Transform),
    /// Enabled but not tracked.
    Missing,
    /// Not enabled.
    Disabled,
    /// Nothing in the port.
    Unoccupied,
}

/// One handle of a TX reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TxHandle {
    /// Port handle.
    pub handle: u8,
    /// Its state.
    pub status: TxStatus,
    /// Port status (0 for unoccupied handles).
    pub port_status: u32,
    /// Device frame number (0 for unoccupied handles).
    pub frame_number: u32,
}

/// A whole TX reply body.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TxReply {
    /// Per handle, in reply order.
    pub handles: Vec<TxHandle>,
    /// System status.
    pub system_status: u16,
}

impl TxReply {
    /// An empty reply with room for the most handles a reply can hold, so that
    /// [`decode_into`] never allocates.
    pub fn with_capacity() -> Self {
        Self {
            handles: Vec::with_capacity(MAX_HANDLES),
            system_status: 0,
        }
    }
}

impl TxHandle {
    /// The handle as a BX reply reports it (status, transform, port status and frame number;
    /// an unoccupied port as missing): one view of a handle for code that reads both replies.
    pub fn as_bx(&self) -> crate::bx::BxHandle {
        use crate::HandleStatus;
        let status = match self.status {
            TxStatus::Valid(_) => HandleStatus::Valid,
            TxStatus::Disabled => HandleStatus::Disabled,
            TxStatus::Missing | TxStatus::Unoccupied => HandleStatus::Missing,
        };
        let mut h = crate::bx::BxHandle::new(self.handle, status);
        h.port_status = self.port_status;
        h.frame_number = self.frame_number;
        if let TxStatus::Valid(transform) = self.status {
            h.transform = Some(transform);
        }
        h
    }
}

/// Decodes a TX body (after [`crate::reply::decode_text`]). Strict: every field has its exact
/// length, signs are `+` or `-`, digits are digits, and the body ends right after the system
/// status. Hex digits may be either case.
///
/// # Errors
/// [`ReplyError::TooMany`] for more than [`MAX_HANDLES`] handles, [`ReplyError::Malformed`]
/// for anything else that does not fit the format; never panics.
pub fn decode(body: &[u8]) -> Result<TxReply, ReplyError> {
    let mut reply = TxReply::default();
    decode_into(body, &mut reply)?;
    Ok(reply)
}

/// [`decode`] into `reply`, reusing its list: allocation-free when it has room (a reply from
/// [`TxReply::with_capacity`] always does). On an error `reply` holds what was decoded before
/// it (do not use it).
///
/// # Errors
/// As [`decode`].
pub fn decode_into(body: &[u8], reply: &mut TxReply) -> Result<(), ReplyError> {
    reply.handles.clear();
    reply.system_status = 0;
    let mut r = Reader(body);
    let count = usize::from(r.hex_u8()?);
    if count > MAX_HANDLES {
        return Err(ReplyError::TooMany("port handles"));
    }
    for _ in 0..count {
        let handle = r.hex_u8()?;
        let status = if r.eat(UNOCCUPIED) {
            TxStatus::Unoccupied
        } else if r.eat(MISSING) {
            TxStatus::Missing
        } else if r.eat(DISABLED) {
            TxStatus::Disabled
        } else {
            TxStatus::Valid(r.transform()?)
        };
        let (port_status, frame_number) = match status {
            TxStatus::Unoccupied => (0, 0),
            _ => (r.hex_u32()?, r.hex_u32()?),
        };
        if !r.eat(b"\n") {
            return Err(ReplyError::Malformed("TX handle not ended by a newline"));
        }
        reply.handles.push(TxHandle {
            handle,
            status,
            port_status,
            frame_number,
        });
    }
    reply.system_status = hex::parse_u16(r.take(4)?).ok_or(ReplyError::Malformed(
        "TX system status is not 4 hex digits",
    ))?;
    if !r.0.is_empty() {
        return Err(ReplyError::Malformed("bytes after the TX system status"));
    }
    Ok(())
}

/// The TX body a device sends for `reply` (values are rounded to the format's resolution and
/// clamped to its range; at most [`MAX_HANDLES`] handles).
pub fn encode(reply: &TxReply) -> Vec<u8> {
    let handles = &reply.handles[..reply.handles.len().min(MAX_HANDLES)];
    let mut out = Vec::with_capacity(2 + handles.len() * 70 + 4);
    hex::push(&mut out, handles.len() as u32, 2);
    for h in handles {
        hex::push(&mut out, h.handle.into(), 2);
        match h.status {
            TxStatus::Unoccupied => out.extend_from_slice(UNOCCUPIED),
            TxStatus::Missing => out.extend_from_slice(MISSING),
            TxStatus::Disabled => out.extend_from_slice(DISABLED),
            TxStatus::Valid(t) => {
                for q in t.quaternion {
                    QUATERNION.push(&mut out, q);
                }
                for x in t.translation_mm {
                    TRANSLATION.push(&mut out, x);
                }
                RMS_ERROR.push(&mut out, t.rms_error_mm);
            }
        }
        if h.status != TxStatus::Unoccupied {
            hex::push(&mut out, h.port_status, 8);
            hex::push(&mut out, h.frame_number, 8);
        }
        out.push(b'\n');
    }
    hex::push(&mut out, reply.system_status.into(), 4);
    out
}

/// `transform` as a TX reply carries it: every value rounded to the format's resolution and
/// clamped to its range, exactly what [`decode`] returns for an encoded transform.
pub fn quantize(transform: &Transform) -> Transform {
    Transform {
        quaternion: transform.quaternion.map(|q| QUATERNION.quantize(q)),
        translation_mm: transform.translation_mm.map(|x| TRANSLATION.quantize(x)),
        rms_error_mm: RMS_ERROR.quantize(transform.rms_error_mm),
    }
}

const UNOCCUPIED: &[u8] = b"UNOCCUPIED";
const MISSING: &[u8] = b"MISSING";
const DISABLED: &[u8] = b"DISABLED";

/// A signed fixed-point text field: a sign and `digits` decimal digits of `value * scale`.
struct Fixed {
    digits: usize,
    scale: f64,
}

/// Quaternion components: sign and 5 digits, x 1e-4.
const QUATERNION: Fixed = Fixed {
    digits: 5,
    scale: 1e4,
};
/// Translation: sign and 6 digits, x 0.01 mm.
const TRANSLATION: Fixed = Fixed {
    digits: 6,
    scale: 1e2,
};
/// RMS error: sign and 5 digits, x 1e-4 mm.
const RMS_ERROR: Fixed = Fixed {
    digits: 5,
    scale: 1e4,
};

impl Fixed {
    /// The largest magnitude of the scaled integer.
    fn max(&self) -> i64 {
        10i64.pow(self.digits as u32) - 1
    }

    /// The scaled integer of `value`: rounded, clamped; NaN becomes 0.
    fn scaled(&self, value: f32) -> i64 {
        // `as` saturates infinities and maps NaN to 0.
        ((f64::from(value) * self.scale).round() as i64).clamp(-self.max(), self.max())
    }

    fn value(&self, scaled: i64) -> f32 {
        (scaled as f64 / self.scale) as f32
    }

    fn quantize(&self, value: f32) -> f32 {
        self.value(self.scaled(value))
    }

    fn push(&self, out: &mut Vec<u8>, value: f32) {
        let scaled = self.scaled(value);
        let sign = if scaled < 0 { '-' } else { '+' };
        let text = format!(
            "{sign}{:0width$}",
            scaled.unsigned_abs(),
            width = self.digits
        );
        out.extend_from_slice(text.as_bytes());
    }

    fn parse(&self, field: &[u8]) -> Option<f32> {
        let (&sign, digits) = field.split_first()?;
        if digits.len() != self.digits || !digits.iter().all(u8::is_ascii_digit) {
            return None;
        }
        let magnitude = digits
            .iter()
            .fold(0i64, |acc, &d| acc * 10 + i64::from(d - b'0'));
        match sign {
            b'+' => Some(self.value(magnitude)),
            b'-' => Some(self.value(-magnitude)),
            _ => None,
        }
    }
}

/// Reads fields off the front of a TX body.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ReplyError> {
        let (field, rest) = self
            .0
            .split_at_checked(n)
            .ok_or(ReplyError::Malformed("TX reply ends inside a field"))?;
        self.0 = rest;
        Ok(field)
    }

    /// Consumes `word` if the body continues with it.
    fn eat(&mut self, word: &[u8]) -> bool {
        match self.0.strip_prefix(word) {
            Some(rest) => {
                self.0 = rest;
                true
            }
            None => false,
        }
    }

    fn hex_u8(&mut self) -> Result<u8, ReplyError> {
        hex::parse_u8(self.take(2)?).ok_or(ReplyError::Malformed("TX field is not 2 hex digits"))
    }

    fn hex_u32(&mut self) -> Result<u32, ReplyError> {
        hex::parse_u32(self.take(8)?).ok_or(ReplyError::Malformed("TX field is not 8 hex digits"))
    }

    fn fixed(&mut self, format: &Fixed) -> Result<f32, ReplyError> {
        format
            .parse(self.take(1 + format.digits)?)
            .ok_or(ReplyError::Malformed("TX number is not a sign and digits"))
    }

    fn transform(&mut self) -> Result<Transform, ReplyError> {
        Ok(Transform {
            quaternion: [
                self.fixed(&QUATERNION)?,
                self.fixed(&QUATERNION)?,
                self.fixed(&QUATERNION)?,
                self.fixed(&QUATERNION)?,
            ],
            translation_mm: [
                self.fixed(&TRANSLATION)?,
                self.fixed(&TRANSLATION)?,
                self.fixed(&TRANSLATION)?,
            ],
            rms_error_mm: self.fixed(&RMS_ERROR)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reply::{decode_text, encode_text};
    use proptest::prelude::*;

    fn transform() -> Transform {
        Transform {
            quaternion: [0.6, -0.8, 0.0, 0.00006],
            translation_mm: [12.345, -1500.0, 0.004],
            rms_error_mm: 0.1234,
        }
    }

    #[test]
    fn known_body() {
        let reply = TxReply {
            handles: vec![
                TxHandle {
                    handle: 0x0A,
                    status: TxStatus::Valid(transform()),
                    port_status: 0x31,
                    frame_number: 0x1234_ABCD,
                },
                TxHandle {
                    handle: 0x0B,
                    status: TxStatus::Missing,
                    port_status: 0x21,
                    frame_number: 0x10,
                },
                TxHandle {
                    handle: 0x0C,
                    status: TxStatus::Disabled,
                    port_status: 0x01,
                    frame_number: 0,
                },
                TxHandle {
                    handle: 0x0D,
                    status: TxStatus::Unoccupied,
                    port_status: 0,
                    frame_number: 0,
                },
            ],
            system_status: 0x0040,
        };
        let expected = "040A+06000-08000+00000+00001+001235-150000+000000+01234000000311234ABCD\n\
                        0BMISSING0000002100000010\n\
                        0CDISABLED0000000100000000\n\
                        0DUNOCCUPIED\n\
                        0040";
        let body = encode(&reply);
        assert_eq!(String::from_utf8_lossy(&body), expected);
        // The transform is 51 characters.
        assert_eq!(
            body[4..4 + 51]
                .iter()
                .filter(|&&b| b == b'+' || b == b'-')
                .count(),
            8
        );
        assert!(body[4 + 51..4 + 51 + 16].iter().all(u8::is_ascii_hexdigit));

        let decoded = decode(&body).unwrap();
        let TxStatus::Valid(t) = decoded.handles[0].status else {
            panic!("not valid: {decoded:?}");
        };
        assert_eq!(t.quaternion, [0.6, -0.8, 0.0, 0.0001]);
        assert_eq!(t.translation_mm, [12.35, -1500.0, 0.0]);
        assert_eq!(t.rms_error_mm, 0.1234);
        assert_eq!(&decoded.handles[1..], &reply.handles[1..]);
        assert_eq!(decoded.system_status, 0x0040);
    }

    #[test]
    fn empty_reply() {
        let reply = TxReply::default();
        assert_eq!(encode(&reply), b"000000");
        assert_eq!(decode(b"000000"), Ok(reply));
    }

    #[test]
    fn framed_reply_has_newlines_and_one_carriage_return() {
        let reply = TxReply {
            handles: vec![
                TxHandle {
                    handle: 1,
                    status: TxStatus::Missing,
                    port_status: 0x21,
                    frame_number: 5,
                };
                3
            ],
            system_status: 0,
        };
        let mut framed = Vec::new();
        encode_text(&encode(&reply), &mut framed);
        assert_eq!(framed.iter().filter(|&&b| b == b'\n').count(), 3);
        assert_eq!(framed.iter().filter(|&&b| b == b'\r').count(), 1);
        assert_eq!(decode(decode_text(&framed).unwrap()), Ok(reply));
    }

    #[test]
    fn encode_clamps_to_range_and_maps_nan_to_zero() {
        let t = Transform {
            quaternion: [10.0, -1e30, f32::NAN, f32::INFINITY],
            translation_mm: [1e7, f32::NEG_INFINITY, -0.004],
            rms_error_mm: 123.0,
        };
        let reply = TxReply {
            handles: vec![TxHandle {
                handle: 1,
                status: TxStatus::Valid(t),
                port_status: 0,
                frame_number: 0,
            }],
            system_status: 0,
        };
        let body = encode(&reply);
        assert_eq!(
            String::from_utf8_lossy(&body[4..4 + 51]),
            "+99999-99999+00000+99999+999999-999999+000000+99999"
        );
        let decoded = decode(&body).unwrap();
        assert_eq!(decoded.handles[0].status, TxStatus::Valid(quantize(&t)));
        assert_eq!(
            quantize(&t),
            Transform {
                quaternion: [9.9999, -9.9999, 0.0, 9.9999],
                translation_mm: [9999.99, -9999.99, 0.0],
                rms_error_mm: 9.9999,
            }
        );
    }

    #[test]
    fn encode_caps_handle_count() {
        let handle = TxHandle {
            handle: 1,
            status: TxStatus::Unoccupied,
            port_status: 0,
            frame_number: 0,
        };
        let reply = TxReply {
            handles: vec![handle; MAX_HANDLES + 1],
            system_status: 0,
        };
        assert_eq!(decode(&encode(&reply)).unwrap().handles.len(), MAX_HANDLES);
    }

    #[test]
    fn rejects_malformed_bodies() {
        let valid = "010A+07071-07071+00000+00001+001235-150000+000000+01234000000311234ABCD\n0040";
        assert!(decode(valid.as_bytes()).is_ok());
        let bad = [
            "",
            "0",
            "00",
            "00000",
            "0000000",
            "0G0000",
            "0000+0",
            "010AMISSING0000002100000010\n",
            "010AMISSING0000002100000010",
            "010AMISSING000000210000001\n0000",
            "010AMISSING0000002100000010\r0000",
            "010AMISSING00000021000000100000",
            "010AMISSING0000002100000010\n0000\n",
            "010AMISSIN0000002100000010\n0000",
            "010AUNOCCUPIED00000000\n0000",
            "020AUNOCCUPIED\n0000",
            "010A*07071-07071+00000+00001+001235-150000+000000+01234000000311234ABCD\n0040",
            "010A+07071-07071+00000+00001+001235-150000+000000 01234000000311234ABCD\n0040",
            "010A+0707A-07071+00000+00001+001235-150000+000000+01234000000311234ABCD\n0040",
            "010A+07071-07071+00000+00001+001235-150000+00000+012340000000311234ABCD\n0040",
            "010A+07071-07071+00000+00001+001235-150000+000000+01234000000311234ABC\n0040",
            "010A+07071-07071+00000+00001+001235-150000+000000+0123400000031+234ABCD\n0040",
        ];
        for body in bad {
            let result = decode(body.as_bytes());
            assert!(
                matches!(result, Err(ReplyError::Malformed(_))),
                "{body:?}: {result:?}"
            );
        }
        assert_eq!(decode(b"FF0000"), Err(ReplyError::TooMany("port handles")));
    }

    #[test]
    fn negative_zero_decodes_as_zero() {
        let body = b"0101-00000-00000-00000-00000-000000-000000-000000-000000000000000000000\n0000";
        let decoded = decode(body).unwrap();
        assert_eq!(
            decoded.handles[0].status,
            TxStatus::Valid(Transform {
                quaternion: [0.0; 4],
                translation_mm: [0.0; 3],
                rms_error_mm: 0.0
            })
        );
    }

    fn arb_transform() -> impl Strategy<Value = Transform> {
        let q = -1.2f32..1.2;
        let x = -9999.99f32..9999.99;
        (
            [q.clone(), q.clone(), q.clone(), q],
            [x.clone(), x.clone(), x],
            0.0f32..9.9999,
        )
            .prop_map(|(quaternion, translation_mm, rms_error_mm)| Transform {
                quaternion,
                translation_mm,
                rms_error_mm,
            })
    }

    fn arb_handle() -> impl Strategy<Value = TxHandle> {
        let status = prop_oneof![
            arb_transform().prop_map(TxStatus::Valid),
            Just(TxStatus::Missing),
            Just(TxStatus::Disabled),
            Just(TxStatus::Unoccupied),
        ];
        (any::<u8>(), status, any::<u32>(), any::<u32>()).prop_map(
            |(handle, status, port_status, frame_number)| {
                let (port_status, frame_number) = match status {
                    TxStatus::Unoccupied => (0, 0),
                    _ => (port_status, frame_number),
                };
                TxHandle {
                    handle,
                    status,
                    port_status,
                    frame_number,
                }
            },
        )
    }

    fn arb_reply() -> impl Strategy<Value = TxReply> {
        (proptest::collection::vec(arb_handle(), 0..12), any::<u16>()).prop_map(
            |(handles, system_status)| TxReply {
                handles,
                system_status,
            },
        )
    }

    fn assert_within(actual: f32, expected: f32, resolution: f32) {
        // Half a step of rounding, plus the f32 representation error of large values.
        let tolerance = resolution / 2.0 + expected.abs() * 2.0 * f32::EPSILON;
        assert!(
            (actual - expected).abs() <= tolerance,
            "{actual} vs {expected} (resolution {resolution})"
        );
    }

    proptest! {
        /// A reply buffer reused across replies (as the driver does) holds exactly the
        /// newest one, also after a body that failed to decode.
        #[test]
        fn decode_into_a_reused_reply_is_decode(
            first in arb_reply(),
            second in arb_reply(),
            garbage in proptest::collection::vec(any::<u8>(), 0..100),
        ) {
            let mut reused = TxReply::with_capacity();
            decode_into(&encode(&first), &mut reused).unwrap();
            let _ = decode_into(&garbage, &mut reused);
            decode_into(&encode(&second), &mut reused).unwrap();
            prop_assert_eq!(reused, decode(&encode(&second)).unwrap());
        }

        #[test]
        fn round_trip_within_resolution(reply in arb_reply()) {
            let body = encode(&reply);
            let decoded = decode(&body).unwrap();
            prop_assert_eq!(decoded.handles.len(), reply.handles.len());
            prop_assert_eq!(decoded.system_status, reply.system_status);
            for (d, r) in decoded.handles.iter().zip(&reply.handles) {
                prop_assert_eq!(d.handle, r.handle);
                prop_assert_eq!(d.port_status, r.port_status);
                prop_assert_eq!(d.frame_number, r.frame_number);
                match (d.status, r.status) {
                    (TxStatus::Valid(dt), TxStatus::Valid(rt)) => {
                        prop_assert_eq!(dt, quantize(&rt));
                        for (a, e) in dt.quaternion.iter().zip(rt.quaternion) {
                            assert_within(*a, e, 1e-4);
                        }
                        for (a, e) in dt.translation_mm.iter().zip(rt.translation_mm) {
                            assert_within(*a, e, 1e-2);
                        }
                        assert_within(dt.rms_error_mm, rt.rms_error_mm, 1e-4);
                    }
                    (d, r) => prop_assert_eq!(d, r),
                }
            }
            // Quantized values encode to the same text.
            prop_assert_eq!(encode(&decoded), body);
        }

        #[test]
        fn flipped_bit_in_framed_reply_is_rejected(
            reply in arb_reply(),
            at in any::<prop::sample::Index>(),
            bit in 0..8u32,
        ) {
            let mut framed = Vec::new();
            encode_text(&encode(&reply), &mut framed);
            let at = at.index(framed.len());
            framed[at] ^= 1 << bit;
            prop_assert!(decode_text(&framed).and_then(decode).is_err());
        }

        #[test]
        fn truncated_body_is_rejected(reply in arb_reply(), cut in any::<prop::sample::Index>()) {
            let body = encode(&reply);
            let cut = cut.index(body.len());
            prop_assert!(decode(&body[..cut]).is_err());
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode(&bytes);
        }

        #[test]
        fn plausible_text_never_panics(body in "0[0-4]([0-9A-F]{2}(UNOCCUPIED|MISSING|DISABLED|[-+0-9]{0,60})[0-9A-F]{0,17}\n?){0,4}[0-9A-F]{0,5}") {
            let _ = decode(body.as_bytes());
        }

        #[test]
        fn arbitrary_values_never_panic_the_encoder(
            values in proptest::collection::vec(any::<f32>(), 8),
            port_status in any::<u32>(),
        ) {
            let t = Transform {
                quaternion: [values[0], values[1], values[2], values[3]],
                translation_mm: [values[4], values[5], values[6]],
                rms_error_mm: values[7],
            };
            let reply = TxReply {
                handles: vec![TxHandle { handle: 1, status: TxStatus::Valid(t), port_status, frame_number: 0 }],
                system_status: 0,
            };
            let decoded = decode(&encode(&reply)).unwrap();
            prop_assert_eq!(decoded.handles[0].status, TxStatus::Valid(quantize(&t)));
        }
    }
}
