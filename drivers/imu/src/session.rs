//! One session with an MTi: from whatever the device is doing (measuring with an old
//! configuration, waking up, silent) to measuring what posebus asks for.
//!
//! The handshake: `GoToConfig` (answered in either state; samples still in flight are
//! skipped), the device id, product code and firmware revision, the line rate it reports
//! (which must be the one the line was opened at), `SetOutputConfiguration` with the items
//! and rate of [`posebus_xbus::output::imu_outputs`] (the device's acknowledgement must
//! repeat them), then `GoToMeasurement`. An error message from the device ends the
//! handshake with its code and meaning.

use std::time::Duration;

use posebus_shm_schema::clock;
use posebus_xbus::mid;
use posebus_xbus::output::{self, OutputSetting};

use crate::line::{Line, LineError};

/// How often `GoToConfig` is sent before the device counts as silent (it may be resetting,
/// or flooding a slow line with samples).
const GO_TO_CONFIG_ATTEMPTS: u32 = 5;

/// Why a session could not start or went on no longer.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The line failed.
    #[error(transparent)]
    Line(#[from] LineError),
    /// No acknowledgement in time.
    #[error("no answer to {expected} from the device within {timeout_ms} ms")]
    Timeout {
        /// What was awaited.
        expected: &'static str,
        /// The wait, ms.
        timeout_ms: u64,
    },
    /// The device answered with an error message.
    #[error("the device refused {request}: error {code} ({meaning})")]
    Refused {
        /// The request.
        request: &'static str,
        /// The device's error code.
        code: u8,
        /// What it means.
        meaning: &'static str,
    },
    /// The device answered something that cannot be used.
    #[error("{0}")]
    Unexpected(String),
}

/// Who the device is.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Identity {
    /// The device id, as Xsens prints it (hexadecimal).
    pub device_id: String,
    /// The product code (`MTi-300-2A8G4`).
    pub product_code: String,
    /// The firmware revision, `major.minor.revision`.
    pub firmware: String,
}

/// What the session asks of the device.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Messages per second.
    pub rate_hz: u16,
    /// Ask for the device's orientation too.
    pub orientation: bool,
    /// How long an acknowledgement may take, ns.
    pub reply_timeout_ns: u64,
}

/// A device brought to measurement.
pub struct Session {
    /// The line.
    pub line: Line,
    /// Who the device is.
    pub identity: Identity,
    /// The output configuration it acknowledged.
    pub outputs: Vec<OutputSetting>,
}

impl Session {
    /// Runs the handshake on `line`.
    ///
    /// # Errors
    /// [`SessionError`].
    pub fn start(mut line: Line, config: &SessionConfig) -> Result<Self, SessionError> {
        let wanted = output::imu_outputs(config.rate_hz, config.orientation)
            .map_err(|e| SessionError::Unexpected(e.to_string()))?;
        output::check_line(
            output::mtdata2_len(&wanted),
            u32::from(config.rate_hz),
            line.baud(),
        )
        .map_err(|e| SessionError::Unexpected(e.to_string()))?;
        let timeout = config.reply_timeout_ns;
        go_to_config(&mut line, timeout)?;
        let id = request(&mut line, mid::REQ_DID, &[], "ReqDID", timeout)?;
        let device_id = match id.as_slice() {
            [a, b, c, d] => format!("{:08X}", u32::from_be_bytes([*a, *b, *c, *d])),
            [_, _, _, _, _, _, _, _] => {
                format!(
                    "{:016X}",
                    u64::from_be_bytes(id[..8].try_into().expect("8"))
                )
            }
            other => {
                return Err(SessionError::Unexpected(format!(
                    "a device id of {} bytes",
                    other.len()
                )));
            }
        };
        let code = request(
            &mut line,
            mid::REQ_PRODUCT_CODE,
            &[],
            "ReqProductCode",
            timeout,
        )?;
        let product_code = String::from_utf8_lossy(&code)
            .trim_end_matches(['\0', ' '])
            .to_string();
        let rev = request(&mut line, mid::REQ_FW_REV, &[], "ReqFWRev", timeout)?;
        let firmware = match rev.as_slice() {
            [major, minor, revision, ..] => format!("{major}.{minor}.{revision}"),
            _ => {
                return Err(SessionError::Unexpected(
                    "a firmware revision of under 3 bytes".into(),
                ));
            }
        };
        let baud_code = request(&mut line, mid::SET_BAUDRATE, &[], "ReqBaudrate", timeout)?;
        let reported = baud_code.first().and_then(|c| output::baud_of_code(*c));
        if reported != Some(line.baud()) {
            return Err(SessionError::Unexpected(format!(
                "the device reports its line at {} and the line is opened at {} baud",
                reported.map_or("an unknown rate".to_string(), |b| format!("{b} baud")),
                line.baud()
            )));
        }
        let mut data = Vec::new();
        output::encode(&wanted, &mut data);
        let ack = request(
            &mut line,
            mid::SET_OUTPUT_CONFIGURATION,
            &data,
            "SetOutputConfiguration",
            timeout,
        )?;
        let outputs = output::decode(&ack).map_err(|e| SessionError::Unexpected(e.to_string()))?;
        if outputs != wanted {
            return Err(SessionError::Unexpected(format!(
                "the device took another output configuration than asked: {outputs:04X?}"
            )));
        }
        request(
            &mut line,
            mid::GO_TO_MEASUREMENT,
            &[],
            "GoToMeasurement",
            timeout,
        )?;
        Ok(Self {
            line,
            identity: Identity {
                device_id,
                product_code,
                firmware,
            },
            outputs,
        })
    }
}

/// Sends `GoToConfig` until it is acknowledged (samples and wake-ups in between skipped).
fn go_to_config(line: &mut Line, timeout_ns: u64) -> Result<(), SessionError> {
    for _ in 0..GO_TO_CONFIG_ATTEMPTS {
        line.send(mid::GO_TO_CONFIG, &[])?;
        match await_reply(line, mid::GO_TO_CONFIG, "GoToConfig", timeout_ns) {
            Ok(_) => return Ok(()),
            Err(SessionError::Timeout { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Err(SessionError::Timeout {
        expected: "GoToConfig",
        timeout_ms: timeout_ns * u64::from(GO_TO_CONFIG_ATTEMPTS) / 1_000_000,
    })
}

/// Sends one request and returns the data of its acknowledgement.
fn request(
    line: &mut Line,
    message_id: u8,
    data: &[u8],
    name: &'static str,
    timeout_ns: u64,
) -> Result<Vec<u8>, SessionError> {
    line.send(message_id, data)?;
    await_reply(line, message_id, name, timeout_ns)
}

/// Waits for the acknowledgement of `request_id`, skipping anything else (samples, a
/// wake-up); an error message refuses the request.
fn await_reply(
    line: &mut Line,
    request_id: u8,
    name: &'static str,
    timeout_ns: u64,
) -> Result<Vec<u8>, SessionError> {
    let deadline = clock::now_ns() + timeout_ns;
    let ack = mid::ack_of(request_id);
    loop {
        while let Some(message) = line.decoder.next_message() {
            if message.mid == ack {
                return Ok(message.data.to_vec());
            }
            if message.mid == mid::ERROR {
                let code = message.data.first().copied().unwrap_or(0);
                if code == mid::ERROR_DATA_OVERFLOW {
                    // The old configuration overflowing the line while it measured.
                    continue;
                }
                return Err(SessionError::Refused {
                    request: name,
                    code,
                    meaning: mid::error_name(code),
                });
            }
        }
        let now = clock::now_ns();
        if now >= deadline {
            return Err(SessionError::Timeout {
                expected: name,
                timeout_ms: timeout_ns / 1_000_000,
            });
        }
        line.fill(Duration::from_nanos((deadline - now).min(20_000_000)))?;
    }
}
