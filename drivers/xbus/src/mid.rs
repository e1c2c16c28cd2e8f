//! Message identifiers. A request's acknowledgement (or reply) is its id plus one; a
//! request and a setting share an id (no data: request; data: set).
//!
//! Source: Xsens' SDK source (`xspublic`) and MT manuals, with independent readers agreeing.

/// Sent by the device at power-up; answered with [`WAKE_UP_ACK`] it stays in configuration.
pub const WAKE_UP: u8 = 0x3E;
/// Acknowledges [`WAKE_UP`].
pub const WAKE_UP_ACK: u8 = 0x3F;
/// Enter the configuration state (measurement stops).
pub const GO_TO_CONFIG: u8 = 0x30;
/// Acknowledges [`GO_TO_CONFIG`].
pub const GO_TO_CONFIG_ACK: u8 = 0x31;
/// Enter the measurement state (`MTData2` starts).
pub const GO_TO_MEASUREMENT: u8 = 0x10;
/// Acknowledges [`GO_TO_MEASUREMENT`].
pub const GO_TO_MEASUREMENT_ACK: u8 = 0x11;
/// Request the device id.
pub const REQ_DID: u8 = 0x00;
/// The device id: a big-endian number, 4 bytes on older devices and 8 on newer ones.
pub const DEVICE_ID: u8 = 0x01;
/// Request the product code.
pub const REQ_PRODUCT_CODE: u8 = 0x1C;
/// The product code: ASCII, such as `MTi-630`, padded.
pub const PRODUCT_CODE: u8 = 0x1D;
/// Request the firmware revision.
pub const REQ_FW_REV: u8 = 0x12;
/// The firmware revision: major, minor, revision (one byte each; newer firmware appends a
/// build number and an SVN revision).
pub const FIRMWARE_REV: u8 = 0x13;
/// Set (with data: a one-byte rate code) or request (without) the serial line's baud rate.
pub const SET_BAUDRATE: u8 = 0x18;
/// Acknowledges [`SET_BAUDRATE`] (data: the code, when requested).
pub const SET_BAUDRATE_ACK: u8 = 0x19;
/// Set (with data) or request (without) the output configuration
/// ([`crate::output::OutputSetting`]).
pub const SET_OUTPUT_CONFIGURATION: u8 = 0xC0;
/// Acknowledges [`SET_OUTPUT_CONFIGURATION`] with the configuration the device took.
pub const OUTPUT_CONFIGURATION: u8 = 0xC1;
/// A measurement ([`crate::mtdata2`]).
pub const MT_DATA2: u8 = 0x36;
/// Reset the device.
pub const RESET: u8 = 0x40;
/// Acknowledges [`RESET`].
pub const RESET_ACK: u8 = 0x41;
/// An error: one byte of error code ([`error_name`]), sometimes followed by details.
pub const ERROR: u8 = 0x42;
/// A warning: a 4-byte code and details.
pub const WARNING: u8 = 0x43;

/// Error code 41 (`0x29`): the device produces more data than the line carries (its baud
/// rate is too low for the output configuration).
pub const ERROR_DATA_OVERFLOW: u8 = 0x29;

/// What an error code of an [`ERROR`] message means (the codes Xsens' SDK and manuals
/// document for the MTi family).
pub fn error_name(code: u8) -> &'static str {
    match code {
        0x03 => "period invalid",
        0x04 => "message invalid or not implemented",
        0x1E => "timer overflow",
        0x20 => "baud rate out of range",
        0x21 => "invalid parameter",
        0x28 => "device error",
        ERROR_DATA_OVERFLOW => "data overflow: the output needs a faster line",
        0x2A => "sample buffer full",
        0x2B => "external trigger error",
        0x2C => "sample stream ordering error",
        0x2D => "power dip recovered",
        0x2E => "over-current: the device shut down",
        0x2F => "over-temperature",
        0x30 => "battery low",
        0x31 => "invalid filter profile",
        0x32 => "stored settings invalid",
        0x35 => "output configuration error",
        _ => "unknown error",
    }
}

/// The acknowledgement (or reply) id of a request id.
pub const fn ack_of(request: u8) -> u8 {
    request.wrapping_add(1)
}
