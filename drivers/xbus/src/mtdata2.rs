//! `MTData2`: one measurement as a list of data items, each a 16-bit data identifier (XDI),
//! a size byte and its values, big-endian.
//!
//! The identifier's low nibble says how values are written: bits 0-1 the precision
//! ([`Precision`]: float32, fixed point 12.20, fixed point 16.32, float64), bits 2-3 the
//! coordinate system of orientation outputs ([`Coordinates`]: ENU, NED, NWU). The rest
//! names the quantity ([`id`]). Items this decoder does not know are skipped by their size
//! and counted.
//!
//! Sources: the identifiers, sizes and units are those of Xsens' own SDK source (`xspublic`,
//! shipped in Xsens' public MTi ROS driver) and its MT manuals, cross-checked against
//! independent readers (ethz-asl's `mtdef.py` among them).

use thiserror::Error;

/// Data identifiers (the quantity; the low nibble, format bits, cleared).
pub mod id {
    /// Packet counter: u16, +1 per sample.
    pub const PACKET_COUNTER: u16 = 0x1020;
    /// Sample time fine: u32, ticks of the device's 10 kHz clock.
    pub const SAMPLE_TIME_FINE: u16 = 0x1060;
    /// Sample time coarse: u32, whole seconds of the device clock.
    pub const SAMPLE_TIME_COARSE: u16 = 0x1070;
    /// Orientation quaternion `q0 (w), q1, q2, q3`: sensor to the coordinate system.
    pub const QUATERNION: u16 = 0x2010;
    /// Velocity increment over the sample (strapdown integration), m/s.
    pub const DELTA_V: u16 = 0x4010;
    /// Calibrated acceleration (gravity included), sensor frame, m/s^2.
    pub const ACCELERATION: u16 = 0x4020;
    /// High-rate acceleration (the sensor's own rate, not through the strapdown
    /// integration), sensor frame, m/s^2.
    pub const ACCELERATION_HR: u16 = 0x4040;
    /// Calibrated rate of turn, sensor frame, rad/s.
    pub const RATE_OF_TURN: u16 = 0x8020;
    /// Orientation increment over the sample (strapdown integration), a quaternion.
    pub const DELTA_Q: u16 = 0x8030;
    /// High-rate rate of turn, sensor frame, rad/s.
    pub const RATE_OF_TURN_HR: u16 = 0x8040;
    /// Status word: u32 of flags.
    pub const STATUS_WORD: u16 = 0xE020;
}

/// How the values of an item are written (bits 0-1 of its identifier).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// IEEE 754 single precision, 4 bytes.
    Float32,
    /// Signed fixed point with 20 fractional bits, 4 bytes.
    Fp1220,
    /// Signed fixed point with 32 fractional bits, 6 bytes.
    Fp1632,
    /// IEEE 754 double precision, 8 bytes.
    Float64,
}

impl Precision {
    /// The precision bits of a data identifier.
    pub fn of(data_id: u16) -> Self {
        match data_id & 0x3 {
            0 => Self::Float32,
            1 => Self::Fp1220,
            2 => Self::Fp1632,
            _ => Self::Float64,
        }
    }

    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Self::Float32 | Self::Fp1220 => 4,
            Self::Fp1632 => 6,
            Self::Float64 => 8,
        }
    }
}

/// The coordinate system of orientation-dependent values (bits 2-3 of the identifier).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coordinates {
    /// East-north-up (the default).
    Enu,
    /// North-east-down.
    Ned,
    /// North-west-up.
    Nwu,
}

impl Coordinates {
    /// The coordinate bits of a data identifier (`None`: the reserved value).
    pub fn of(data_id: u16) -> Option<Self> {
        match (data_id >> 2) & 0x3 {
            0 => Some(Self::Enu),
            1 => Some(Self::Ned),
            2 => Some(Self::Nwu),
            _ => None,
        }
    }
}

/// What an `MTData2` message held of the items posebus uses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Mtdata2 {
    /// [`id::PACKET_COUNTER`].
    pub packet_counter: Option<u16>,
    /// [`id::SAMPLE_TIME_FINE`], 10 kHz ticks.
    pub sample_time_fine: Option<u32>,
    /// [`id::QUATERNION`], `[w, x, y, z]`.
    pub quaternion: Option<[f64; 4]>,
    /// [`id::DELTA_V`], m/s.
    pub delta_v: Option<[f64; 3]>,
    /// [`id::ACCELERATION`], m/s^2.
    pub acceleration: Option<[f64; 3]>,
    /// [`id::RATE_OF_TURN`], rad/s.
    pub rate_of_turn: Option<[f64; 3]>,
    /// [`id::ACCELERATION_HR`], m/s^2.
    pub acceleration_hr: Option<[f64; 3]>,
    /// [`id::RATE_OF_TURN_HR`], rad/s.
    pub rate_of_turn_hr: Option<[f64; 3]>,
    /// [`id::DELTA_Q`], `[w, x, y, z]`.
    pub delta_q: Option<[f64; 4]>,
    /// [`id::STATUS_WORD`].
    pub status_word: Option<u32>,
    /// The coordinate system the orientation quaternion is in (its identifier's bits).
    pub coordinates: Option<Coordinates>,
    /// Items skipped because this decoder does not know their identifier.
    pub unknown_items: u32,
}

/// Why an `MTData2` message could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum Mtdata2Error {
    /// The data ends inside an item's header or values.
    #[error("MTData2 ends inside an item")]
    Truncated,
    /// A known item whose size is not what its quantity and precision need.
    #[error("MTData2 item {data_id:#06x} has {size} bytes")]
    BadSize {
        /// The item's full identifier.
        data_id: u16,
        /// Its size byte.
        size: u8,
    },
    /// Fixed point 16.32 (whose layout this decoder does not rely on): configure float32.
    #[error("MTData2 item {data_id:#06x} uses fixed point 16.32; configure float32 or float64")]
    UnsupportedPrecision {
        /// The item's full identifier.
        data_id: u16,
    },
    /// An item's value is not a finite number.
    #[error("MTData2 item {data_id:#06x} holds a value that is not finite")]
    NotFinite {
        /// The item's full identifier.
        data_id: u16,
    },
}

fn values<const N: usize>(data_id: u16, bytes: &[u8]) -> Result<[f64; N], Mtdata2Error> {
    let precision = Precision::of(data_id);
    if bytes.len() != N * precision.size() {
        return Err(Mtdata2Error::BadSize {
            data_id,
            size: bytes.len() as u8,
        });
    }
    let mut out = [0.0; N];
    for (k, slot) in out.iter_mut().enumerate() {
        let b = &bytes[k * precision.size()..(k + 1) * precision.size()];
        *slot = match precision {
            Precision::Float32 => f64::from(f32::from_be_bytes([b[0], b[1], b[2], b[3]])),
            Precision::Fp1220 => {
                f64::from(i32::from_be_bytes([b[0], b[1], b[2], b[3]])) / 1_048_576.0
            }
            Precision::Float64 => {
                f64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
            }
            Precision::Fp1632 => return Err(Mtdata2Error::UnsupportedPrecision { data_id }),
        };
        if !slot.is_finite() {
            return Err(Mtdata2Error::NotFinite { data_id });
        }
    }
    Ok(out)
}

fn integer<const N: usize>(data_id: u16, bytes: &[u8]) -> Result<[u8; N], Mtdata2Error> {
    bytes.try_into().map_err(|_| Mtdata2Error::BadSize {
        data_id,
        size: bytes.len() as u8,
    })
}

/// Decodes the data of an `MTData2` message.
///
/// # Errors
/// [`Mtdata2Error`]: a truncated item, a known item of the wrong size or an unsupported
/// precision, a value that is not finite.
pub fn decode(data: &[u8]) -> Result<Mtdata2, Mtdata2Error> {
    let mut out = Mtdata2::default();
    let mut rest = data;
    while !rest.is_empty() {
        let [hi, lo, size, tail @ ..] = rest else {
            return Err(Mtdata2Error::Truncated);
        };
        let data_id = u16::from_be_bytes([*hi, *lo]);
        let size = *size;
        let Some((bytes, after)) = tail.split_at_checked(usize::from(size)) else {
            return Err(Mtdata2Error::Truncated);
        };
        rest = after;
        let oriented = |out: &mut Mtdata2| {
            if out.coordinates.is_none() {
                out.coordinates = Coordinates::of(data_id);
            }
        };
        match data_id & 0xFFF0 {
            id::PACKET_COUNTER => {
                out.packet_counter = Some(u16::from_be_bytes(integer(data_id, bytes)?));
            }
            id::SAMPLE_TIME_FINE => {
                out.sample_time_fine = Some(u32::from_be_bytes(integer(data_id, bytes)?));
            }
            id::STATUS_WORD => {
                out.status_word = Some(u32::from_be_bytes(integer(data_id, bytes)?));
            }
            id::QUATERNION => {
                out.quaternion = Some(values(data_id, bytes)?);
                oriented(&mut out);
            }
            id::DELTA_Q => out.delta_q = Some(values(data_id, bytes)?),
            id::DELTA_V => out.delta_v = Some(values(data_id, bytes)?),
            id::ACCELERATION => out.acceleration = Some(values(data_id, bytes)?),
            id::RATE_OF_TURN => out.rate_of_turn = Some(values(data_id, bytes)?),
            id::ACCELERATION_HR => out.acceleration_hr = Some(values(data_id, bytes)?),
            id::RATE_OF_TURN_HR => out.rate_of_turn_hr = Some(values(data_id, bytes)?),
            _ => out.unknown_items += 1,
        }
    }
    Ok(out)
}

/// Appends the items `sample` holds to `out`, as float32 in ENU (what a device configured
/// with float32 sends), in the order of the fields: the data of an `MTData2` message.
pub fn encode(sample: &Mtdata2, out: &mut Vec<u8>) {
    let mut item = |data_id: u16, bytes: &[u8]| {
        out.extend_from_slice(&data_id.to_be_bytes());
        out.push(bytes.len() as u8);
        out.extend_from_slice(bytes);
    };
    let floats = |values: &[f64]| -> Vec<u8> {
        values
            .iter()
            .flat_map(|v| (*v as f32).to_be_bytes())
            .collect()
    };
    if let Some(counter) = sample.packet_counter {
        item(id::PACKET_COUNTER, &counter.to_be_bytes());
    }
    if let Some(time) = sample.sample_time_fine {
        item(id::SAMPLE_TIME_FINE, &time.to_be_bytes());
    }
    if let Some(q) = sample.quaternion {
        item(id::QUATERNION, &floats(&q));
    }
    if let Some(v) = sample.delta_v {
        item(id::DELTA_V, &floats(&v));
    }
    if let Some(a) = sample.acceleration {
        item(id::ACCELERATION, &floats(&a));
    }
    if let Some(w) = sample.rate_of_turn {
        item(id::RATE_OF_TURN, &floats(&w));
    }
    if let Some(q) = sample.delta_q {
        item(id::DELTA_Q, &floats(&q));
    }
    if let Some(a) = sample.acceleration_hr {
        item(id::ACCELERATION_HR, &floats(&a));
    }
    if let Some(w) = sample.rate_of_turn_hr {
        item(id::RATE_OF_TURN_HR, &floats(&w));
    }
    if let Some(status) = sample.status_word {
        item(id::STATUS_WORD, &status.to_be_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn items_of_every_precision_and_unknown_ones() {
        let mut data = Vec::new();
        // Packet counter 0x1234, rate of turn in fp1220, acceleration in float64, an
        // unknown item (temperature, 0x0810), a quaternion in NED float32.
        data.extend_from_slice(&[0x10, 0x20, 2, 0x12, 0x34]);
        data.extend_from_slice(&[0x80, 0x21, 12]);
        for v in [1.5f64, -0.25, 0.0] {
            data.extend_from_slice(&((v * 1_048_576.0) as i32).to_be_bytes());
        }
        data.extend_from_slice(&[0x40, 0x23, 24]);
        for v in [0.1f64, 0.2, 9.81] {
            data.extend_from_slice(&v.to_be_bytes());
        }
        data.extend_from_slice(&[0x08, 0x10, 4, 0x41, 0xC8, 0, 0]);
        data.extend_from_slice(&[0x20, 0x14, 16]);
        for v in [1.0f32, 0.0, 0.0, 0.0] {
            data.extend_from_slice(&v.to_be_bytes());
        }
        let m = decode(&data).unwrap();
        assert_eq!(m.packet_counter, Some(0x1234));
        assert_eq!(m.rate_of_turn, Some([1.5, -0.25, 0.0]));
        assert_eq!(m.acceleration, Some([0.1, 0.2, 9.81]));
        assert_eq!(m.quaternion, Some([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(m.coordinates, Some(Coordinates::Ned));
        assert_eq!(m.unknown_items, 1);
    }

    #[test]
    fn malformed_items_are_refused() {
        assert_eq!(decode(&[0x10, 0x20]), Err(Mtdata2Error::Truncated));
        assert_eq!(decode(&[0x10, 0x20, 2, 0x12]), Err(Mtdata2Error::Truncated));
        assert_eq!(
            decode(&[0x10, 0x20, 3, 0, 0, 0]),
            Err(Mtdata2Error::BadSize {
                data_id: 0x1020,
                size: 3
            })
        );
        let mut nan = vec![0x80, 0x20, 12];
        nan.extend_from_slice(&f32::NAN.to_be_bytes());
        nan.extend_from_slice(&[0; 8]);
        assert_eq!(
            decode(&nan),
            Err(Mtdata2Error::NotFinite { data_id: 0x8020 })
        );
        assert_eq!(
            decode(&[
                0x80, 0x22, 18, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            ]),
            Err(Mtdata2Error::UnsupportedPrecision { data_id: 0x8022 })
        );
    }

    fn arb_vector<const N: usize>() -> impl Strategy<Value = Option<[f64; N]>> {
        proptest::option::of(proptest::array::uniform(-1e4f32..1e4f32))
            .prop_map(|v| v.map(|a| a.map(f64::from)))
    }

    proptest! {
        /// What the encoder writes, the decoder reads back exactly (float32 values).
        #[test]
        fn encode_then_decode_round_trips(
            packet_counter in proptest::option::of(any::<u16>()),
            sample_time_fine in proptest::option::of(any::<u32>()),
            status_word in proptest::option::of(any::<u32>()),
            quaternion in arb_vector::<4>(),
            acceleration in arb_vector::<3>(),
            rate_of_turn in arb_vector::<3>(),
            delta_q in arb_vector::<4>(),
            delta_v in arb_vector::<3>(),
            acceleration_hr in arb_vector::<3>(),
            rate_of_turn_hr in arb_vector::<3>(),
        ) {
            let sample = Mtdata2 {
                packet_counter, sample_time_fine, quaternion, delta_v, acceleration,
                rate_of_turn, delta_q, status_word, acceleration_hr, rate_of_turn_hr,
                coordinates: quaternion.is_some().then_some(Coordinates::Enu),
                unknown_items: 0,
            };
            let mut data = Vec::new();
            encode(&sample, &mut data);
            prop_assert_eq!(decode(&data), Ok(sample));
        }

        /// Garbage never panics.
        #[test]
        fn garbage_never_panics(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode(&data);
        }
    }
}
