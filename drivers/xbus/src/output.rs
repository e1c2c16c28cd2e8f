//! What the device sends and how fast: `SetOutputConfiguration` (a list of data identifiers
//! with their rates) and the line's baud rate, with the arithmetic that says whether a line
//! can carry a configuration.

use thiserror::Error;

use crate::frame;

/// One entry of an output configuration: a data identifier (format bits included) and its
/// rate, Hz.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputSetting {
    /// The data identifier ([`crate::mtdata2::id`] with its format bits).
    pub data_id: u16,
    /// Samples per second, or [`MAX_RATE`].
    pub rate_hz: u16,
}

/// The rate that asks for the item's highest rate. Items without a rate of their own
/// (packet counter, sample times, status) go with every message and are acknowledged with
/// this value.
pub const MAX_RATE: u16 = 0xFFFF;

/// The one-byte code `SetBaudrate` takes for a line rate (8N1), if the device has one.
/// 921600 is written with its long-standing code `0x80` (newer firmware also takes `0x0A`).
///
/// ```
/// use posebus_xbus::output::{baud_code, baud_of_code};
/// assert_eq!(baud_code(115_200), Some(0x02));
/// assert_eq!(baud_of_code(0x0A), Some(921_600));
/// assert_eq!(baud_code(1_000_000), None);
/// ```
pub fn baud_code(bits_per_second: u32) -> Option<u8> {
    BAUD_CODES
        .iter()
        .find(|(_, baud)| *baud == bits_per_second)
        .map(|(code, _)| *code)
}

/// The line rate of a `SetBaudrate` code.
pub fn baud_of_code(code: u8) -> Option<u32> {
    match code {
        0x0A => Some(921_600),
        _ => BAUD_CODES.iter().find(|(c, _)| *c == code).map(|(_, b)| *b),
    }
}

/// `SetBaudrate` codes and their rates. (`0x0E` is left out: sources disagree between
/// 3 500 000 and 3 686 400.)
const BAUD_CODES: [(u8, u32); 15] = [
    (0x0D, 4_000_000),
    (0x0C, 2_000_000),
    (0x80, 921_600),
    (0x00, 460_800),
    (0x01, 230_400),
    (0x02, 115_200),
    (0x03, 76_800),
    (0x04, 57_600),
    (0x05, 38_400),
    (0x06, 28_800),
    (0x07, 19_200),
    (0x08, 14_400),
    (0x09, 9_600),
    (0x0B, 4_800),
    (0x0A, 921_600),
];

/// The data of a `SetOutputConfiguration` message (and of its acknowledgement): each entry
/// as its identifier and rate, two big-endian u16.
pub fn encode(settings: &[OutputSetting], out: &mut Vec<u8>) {
    for s in settings {
        out.extend_from_slice(&s.data_id.to_be_bytes());
        out.extend_from_slice(&s.rate_hz.to_be_bytes());
    }
}

/// Why an output configuration could not be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum OutputError {
    /// The data is not a whole number of 4-byte entries.
    #[error("an output configuration of {0} bytes is not whole entries of 4")]
    Length(usize),
}

/// Reads the entries of an output configuration (the acknowledgement the device sends).
///
/// # Errors
/// [`OutputError::Length`] when the data is not whole entries.
pub fn decode(data: &[u8]) -> Result<Vec<OutputSetting>, OutputError> {
    if !data.len().is_multiple_of(4) {
        return Err(OutputError::Length(data.len()));
    }
    Ok(data
        .chunks_exact(4)
        .map(|c| OutputSetting {
            data_id: u16::from_be_bytes([c[0], c[1]]),
            rate_hz: u16::from_be_bytes([c[2], c[3]]),
        })
        .collect())
}

/// Bytes one `MTData2` message takes on the line for data of `data_len` bytes: preamble, bus
/// id, message id, length (three more in the extended form), data, checksum.
pub fn message_bytes(data_len: usize) -> usize {
    let header = if data_len <= frame::MAX_STANDARD_DATA {
        4
    } else {
        6
    };
    header + data_len + 1
}

/// The highest rate of an MTi 100-series' strapdown outputs (rate of turn, acceleration,
/// their increments, orientation), Hz; lower rates are its integer divisions.
pub const STRAPDOWN_BASE_HZ: u16 = 400;

/// The fixed rate of its high-rate outputs ([`crate::mtdata2::id::RATE_OF_TURN_HR`],
/// [`crate::mtdata2::id::ACCELERATION_HR`]), Hz.
pub const HIGH_RATE_HZ: u16 = 1000;

/// Why posebus cannot ask an MTi for an output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum RateError {
    /// Neither an integer division of 400 Hz nor the 1000 Hz of the high-rate outputs.
    #[error(
        "{0} Hz is not an MTi output rate: 400 Hz divided by a whole number (400, 200, 100, 80, 50, 40, 25, ...) or 1000 Hz (the high-rate outputs)"
    )]
    NotARate(u16),
    /// The device's orientation comes at up to 400 Hz, not with the 1000 Hz outputs.
    #[error("the MTi's orientation comes at up to 400 Hz: drop orientation or lower the rate")]
    OrientationTooFast,
}

/// The output configuration posebus asks an MTi for at `rate_hz` messages per second: the
/// packet counter, the 10 kHz sample time and the status word with every message; rate of
/// turn and acceleration, with their increments (delta-q, delta-v) and optionally the
/// orientation quaternion, at `rate_hz` (an integer division of 400 Hz); or at 1000 Hz the
/// high-rate rate of turn and acceleration (the increments come at up to 400 Hz only).
/// Every value as float32, orientation in ENU.
///
/// # Errors
/// [`RateError`].
///
/// ```
/// use posebus_xbus::output::{imu_outputs, mtdata2_len};
/// let outputs = imu_outputs(400, false).unwrap();
/// // counter 2, time 4, rate of turn 12, acceleration 12, delta-q 16, delta-v 12, status 4,
/// // each after a 3-byte item header.
/// assert_eq!(mtdata2_len(&outputs), 62 + 7 * 3);
/// assert!(imu_outputs(300, false).is_err());
/// assert_eq!(mtdata2_len(&imu_outputs(1000, false).unwrap()), 34 + 5 * 3);
/// ```
pub fn imu_outputs(rate_hz: u16, orientation: bool) -> Result<Vec<OutputSetting>, RateError> {
    use crate::mtdata2::id;
    let every = |data_id| OutputSetting {
        data_id,
        rate_hz: MAX_RATE,
    };
    let at = |data_id| OutputSetting { data_id, rate_hz };
    let mut settings = vec![every(id::PACKET_COUNTER), every(id::SAMPLE_TIME_FINE)];
    if rate_hz == HIGH_RATE_HZ {
        if orientation {
            return Err(RateError::OrientationTooFast);
        }
        settings.extend([at(id::RATE_OF_TURN_HR), at(id::ACCELERATION_HR)]);
    } else if rate_hz > 0 && STRAPDOWN_BASE_HZ.is_multiple_of(rate_hz) {
        settings.extend([
            at(id::RATE_OF_TURN),
            at(id::ACCELERATION),
            at(id::DELTA_Q),
            at(id::DELTA_V),
        ]);
        if orientation {
            settings.push(at(id::QUATERNION));
        }
    } else {
        return Err(RateError::NotARate(rate_hz));
    }
    settings.push(every(id::STATUS_WORD));
    Ok(settings)
}

/// The data length of an `MTData2` message holding every item of `settings` (float32
/// values, 3 bytes of item header each); items this crate does not know count as empty.
pub fn mtdata2_len(settings: &[OutputSetting]) -> usize {
    use crate::mtdata2::id;
    settings
        .iter()
        .map(|s| {
            3 + match s.data_id & 0xFFF0 {
                id::PACKET_COUNTER => 2,
                id::SAMPLE_TIME_FINE | id::SAMPLE_TIME_COARSE | id::STATUS_WORD => 4,
                id::QUATERNION | id::DELTA_Q => 16,
                id::ACCELERATION
                | id::ACCELERATION_HR
                | id::RATE_OF_TURN
                | id::RATE_OF_TURN_HR
                | id::DELTA_V => 12,
                _ => 0,
            }
        })
        .sum()
}

/// Why a line cannot carry an output.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
#[error(
    "{rate_hz} messages/s of {bytes} bytes need {needed} baud (10 bits per byte{margin}); the line runs at {baud}"
)]
pub struct TooSlow {
    /// Messages per second.
    pub rate_hz: u32,
    /// Bytes per message on the line.
    pub bytes: usize,
    /// Bits per second needed, headroom included.
    pub needed: u64,
    /// The line's rate.
    pub baud: u32,
    /// How the headroom is written in the message.
    margin: &'static str,
}

/// Share of the line a configuration may use: the rest is headroom for the host's
/// requests and the device's clock running a little fast.
pub const LINE_SHARE: f64 = 0.9;

/// Checks that `baud` carries `rate_hz` messages of `data_len` data bytes, using at most
/// [`LINE_SHARE`] of the line (8N1: 10 bits per byte).
///
/// # Errors
/// [`TooSlow`], with the arithmetic.
///
/// ```
/// use posebus_xbus::output::check_line;
/// // 1 kHz of a 43-byte message (counter, sample time, rate of turn, acceleration).
/// assert!(check_line(43, 1000, 921_600).is_ok());
/// let err = check_line(43, 1000, 115_200).unwrap_err();
/// assert!(err.to_string().contains("1000 messages/s of 48 bytes need 533334 baud"));
/// ```
pub fn check_line(data_len: usize, rate_hz: u32, baud: u32) -> Result<(), TooSlow> {
    let bytes = message_bytes(data_len);
    let bits = bytes as f64 * 10.0 * f64::from(rate_hz);
    let needed = (bits / LINE_SHARE).ceil() as u64;
    if needed > u64::from(baud) {
        return Err(TooSlow {
            rate_hz,
            bytes,
            needed,
            baud,
            margin: ", at most 90 % of the line",
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_configuration_round_trips() {
        let settings = [
            OutputSetting {
                data_id: 0x1020,
                rate_hz: MAX_RATE,
            },
            OutputSetting {
                data_id: 0x1060,
                rate_hz: MAX_RATE,
            },
            OutputSetting {
                data_id: 0x8020,
                rate_hz: 1000,
            },
            OutputSetting {
                data_id: 0x4020,
                rate_hz: 1000,
            },
        ];
        let mut data = Vec::new();
        encode(&settings, &mut data);
        assert_eq!(&data[..4], &[0x10, 0x20, 0xFF, 0xFF]);
        assert_eq!(&data[8..12], &[0x80, 0x20, 0x03, 0xE8]);
        assert_eq!(decode(&data).unwrap(), settings);
        assert_eq!(decode(&data[..5]), Err(OutputError::Length(5)));
    }

    #[test]
    fn set_baudrate_is_framed_with_its_code() {
        // FF + 18 + 01 + 80 = 0x198: the checksum is 0x68.
        let mut bytes = Vec::new();
        crate::frame::encode(
            crate::mid::SET_BAUDRATE,
            &[baud_code(921_600).unwrap()],
            &mut bytes,
        );
        assert_eq!(bytes, [0xFA, 0xFF, 0x18, 0x01, 0x80, 0x68]);
        for (code, baud) in BAUD_CODES {
            assert_eq!(baud_of_code(code), Some(baud));
        }
        assert_eq!(baud_of_code(0x0E), None);
    }

    #[test]
    fn the_line_check_counts_every_byte() {
        // 254 data bytes: the standard form, 259 on the line; 255: the extended form.
        assert_eq!(message_bytes(254), 259);
        assert_eq!(message_bytes(255), 262);
        // 100 Hz of 259 bytes = 259 000 bits/s, / 0.9 = 287 778: 230400 is too slow.
        assert!(check_line(254, 100, 230_400).is_err());
        assert!(check_line(254, 100, 460_800).is_ok());
    }
}
