//! Host commands: encoding (driver) and parsing (emulator).

use thiserror::Error;

use crate::crc::crc16;
use crate::hex;

/// A serial line rate the CAPI `COMM` command can select.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baud {
    /// 9600 baud, the rate every session starts at (`COMM` code `0`).
    B9600,
    /// 14400 baud (code `1`); not a standard Linux termios rate.
    B14400,
    /// 19200 baud (code `2`).
    B19200,
    /// 38400 baud (code `3`).
    B38400,
    /// 57600 baud (code `4`).
    B57600,
    /// 115200 baud (code `5`).
    B115200,
    /// 921600 baud (code `6`).
    B921600,
    /// 1228739 baud (code `7`); not a standard rate.
    B1228739,
    /// 230400 baud (code `A`).
    B230400,
}

impl Baud {
    /// Every rate, in `COMM` code order.
    pub const ALL: [Baud; 9] = [
        Baud::B9600,
        Baud::B14400,
        Baud::B19200,
        Baud::B38400,
        Baud::B57600,
        Baud::B115200,
        Baud::B921600,
        Baud::B1228739,
        Baud::B230400,
    ];

    /// Bits per second.
    pub fn bits_per_second(self) -> u32 {
        match self {
            Baud::B9600 => 9600,
            Baud::B14400 => 14400,
            Baud::B19200 => 19200,
            Baud::B38400 => 38400,
            Baud::B57600 => 57600,
            Baud::B115200 => 115_200,
            Baud::B921600 => 921_600,
            Baud::B1228739 => 1_228_739,
            Baud::B230400 => 230_400,
        }
    }

    /// The rate with exactly this many bits per second.
    pub fn from_bits_per_second(rate: u32) -> Option<Baud> {
        Baud::ALL
            .into_iter()
            .find(|baud| baud.bits_per_second() == rate)
    }

    /// The `COMM` code character (`'0'`..`'7'`, `'A'`).
    pub fn code(self) -> u8 {
        match self {
            Baud::B9600 => b'0',
            Baud::B14400 => b'1',
            Baud::B19200 => b'2',
            Baud::B38400 => b'3',
            Baud::B57600 => b'4',
            Baud::B115200 => b'5',
            Baud::B921600 => b'6',
            Baud::B1228739 => b'7',
            Baud::B230400 => b'A',
        }
    }

    /// The rate of a `COMM` code character.
    pub fn from_code(code: u8) -> Option<Baud> {
        Baud::ALL.into_iter().find(|baud| baud.code() == code)
    }

    /// Whether Linux termios has this rate as a standard speed constant: a driver must never
    /// let the device switch to a rate the host cannot follow (14400, 1228739 are missing;
    /// 921600 is standard on Linux).
    pub fn host_settable(self) -> bool {
        !matches!(self, Baud::B14400 | Baud::B1228739)
    }
}

/// Parity of the serial line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parity {
    /// No parity (code `0`).
    None,
    /// Odd parity (code `1`).
    Odd,
    /// Even parity (code `2`).
    Even,
}

/// The parameters of `COMM:<baud><data bits><parity><stop bits><handshake>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommSettings {
    /// Line rate.
    pub baud: Baud,
    /// 8 data bits (`false`: 7).
    pub eight_data_bits: bool,
    /// Parity.
    pub parity: Parity,
    /// Two stop bits (`false`: one).
    pub two_stop_bits: bool,
    /// Hardware (RTS/CTS) handshake.
    pub hardware_handshake: bool,
}

impl Parity {
    /// The `COMM` code character.
    fn code(self) -> u8 {
        match self {
            Parity::None => b'0',
            Parity::Odd => b'1',
            Parity::Even => b'2',
        }
    }

    fn from_code(code: u8) -> Option<Parity> {
        match code {
            b'0' => Some(Parity::None),
            b'1' => Some(Parity::Odd),
            b'2' => Some(Parity::Even),
            _ => None,
        }
    }
}

impl CommSettings {
    /// 8N1 without handshake at `baud`, what posebus always asks for.
    pub fn eight_n_one(baud: Baud) -> Self {
        Self {
            baud,
            eight_data_bits: true,
            parity: Parity::None,
            two_stop_bits: false,
            hardware_handshake: false,
        }
    }
}

/// How `PENA` enables a port handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackingPriority {
    /// `S`: a static reference.
    Static,
    /// `D`: a dynamic tool.
    Dynamic,
    /// `B`: a button box.
    ButtonBox,
}

impl TrackingPriority {
    /// The `PENA` priority character.
    fn code(self) -> u8 {
        match self {
            TrackingPriority::Static => b'S',
            TrackingPriority::Dynamic => b'D',
            TrackingPriority::ButtonBox => b'B',
        }
    }

    fn from_code(code: u8) -> Option<TrackingPriority> {
        match code {
            b'S' => Some(TrackingPriority::Static),
            b'D' => Some(TrackingPriority::Dynamic),
            b'B' => Some(TrackingPriority::ButtonBox),
            _ => None,
        }
    }
}

/// The `PHSR` reply option: which port handles to list.
pub mod phsr_option {
    /// `00`: every allocated port handle.
    pub const ALL: u8 = 0x00;
    /// `01`: port handles that need to be freed.
    pub const TO_FREE: u8 = 0x01;
    /// `02`: occupied port handles that are not initialized.
    pub const NOT_INITIALIZED: u8 = 0x02;
    /// `03`: initialized port handles that are not enabled.
    pub const NOT_ENABLED: u8 = 0x03;
    /// `04`: enabled port handles.
    pub const ENABLED: u8 = 0x04;
}

/// How much `BX2` reports in one of its marker components (`--3d=`, `--2d=`,
/// `--sensor=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bx2Scope {
    /// Nothing.
    None,
    /// The markers of the enabled tools.
    Tools,
    /// Stray markers.
    Strays,
    /// Both.
    All,
}

impl Bx2Scope {
    /// The value on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Bx2Scope::None => "none",
            Bx2Scope::Tools => "tools",
            Bx2Scope::Strays => "strays",
            Bx2Scope::All => "all",
        }
    }

    fn parse(value: &str) -> Option<Self> {
        match value {
            "none" => Some(Bx2Scope::None),
            "tools" => Some(Bx2Scope::Tools),
            "strays" => Some(Bx2Scope::Strays),
            "all" => Some(Bx2Scope::All),
            _ => None,
        }
    }

    /// Whether the tools' markers are reported.
    pub fn tools(self) -> bool {
        matches!(self, Bx2Scope::Tools | Bx2Scope::All)
    }

    /// Whether the stray markers are reported.
    pub fn strays(self) -> bool {
        matches!(self, Bx2Scope::Strays | Bx2Scope::All)
    }
}

/// The options of `BX2`, POSIX style on the wire (`BX2 --6d=tools --3d=tools --1d=none`);
/// an option left out takes the device's default ([`Bx2Options::default`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bx2Options {
    /// `--6d=tools` (default) or `none`: the tools' transforms.
    pub transforms: bool,
    /// `--3d=`: marker positions (default none).
    pub markers: Bx2Scope,
    /// `--2d=`: lines of sight (default none).
    pub lines_of_sight: Bx2Scope,
    /// `--sensor=`: scaled sensor U,V data (default none).
    pub sensor: Bx2Scope,
    /// `--1d=buttons` (default) or `none`.
    pub buttons: bool,
}

impl Default for Bx2Options {
    /// The device's defaults: transforms and buttons.
    fn default() -> Self {
        Self {
            transforms: true,
            markers: Bx2Scope::None,
            lines_of_sight: Bx2Scope::None,
            sensor: Bx2Scope::None,
            buttons: true,
        }
    }
}

impl Bx2Options {
    fn push(&self, out: &mut Vec<u8>) {
        let mut text = format!(
            "--6d={} --3d={}",
            if self.transforms { "tools" } else { "none" },
            self.markers.as_str()
        );
        if self.lines_of_sight != Bx2Scope::None {
            text += &format!(" --2d={}", self.lines_of_sight.as_str());
        }
        if self.sensor != Bx2Scope::None {
            text += &format!(" --sensor={}", self.sensor.as_str());
        }
        text += if self.buttons {
            " --1d=buttons"
        } else {
            " --1d=none"
        };
        out.extend_from_slice(text.as_bytes());
    }

    fn parse(text: &str) -> Result<Self, CommandError> {
        use CommandError::InvalidParameters as Invalid;
        let mut options = Bx2Options::default();
        for word in text.split_ascii_whitespace() {
            let (key, value) = word
                .split_once('=')
                .ok_or(Invalid("BX2 takes --key=value options"))?;
            let scope =
                || Bx2Scope::parse(value).ok_or(Invalid("BX2 scope is none, tools, strays or all"));
            match key {
                "--6d" => {
                    options.transforms = match value {
                        "tools" => true,
                        "none" => false,
                        _ => return Err(Invalid("BX2 --6d is tools or none")),
                    }
                }
                "--3d" => options.markers = scope()?,
                "--2d" => options.lines_of_sight = scope()?,
                "--sensor" => options.sensor = scope()?,
                "--1d" => {
                    options.buttons = match value {
                        "buttons" => true,
                        "none" => false,
                        _ => return Err(Invalid("BX2 --1d is buttons or none")),
                    }
                }
                _ => return Err(Invalid("BX2 options are --6d, --3d, --2d, --sensor, --1d")),
            }
        }
        Ok(options)
    }
}

/// `PHINF` reply option bits (the fields come back in increasing bit order).
pub mod phinf_option {
    /// Tool information: type, manufacturer, revision, serial number, port status.
    pub const TOOL_INFO: u16 = 0x0001;
    /// Wired tool electrical status.
    pub const ELECTRICAL: u16 = 0x0002;
    /// Part number.
    pub const PART_NUMBER: u16 = 0x0004;
    /// Switch and LED information.
    pub const SWITCHES: u16 = 0x0008;
    /// Marker type and wavelength.
    pub const MARKER_TYPE: u16 = 0x0010;
    /// Physical port location.
    pub const PORT_LOCATION: u16 = 0x0020;
    /// Every option this implementation reads.
    pub const SUPPORTED: u16 =
        TOOL_INFO | ELECTRICAL | PART_NUMBER | SWITCHES | MARKER_TYPE | PORT_LOCATION;
}

/// Longest stream id accepted.
pub const MAX_STREAM_ID: usize = 64;

/// Bytes of tool definition one `PVWR` carries.
pub const PVWR_CHUNK: usize = 64;

/// One host command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// `INIT`: initialize the system.
    Init,
    /// `COMM`: change the serial line settings (answered at the old rate).
    Comm(CommSettings),
    /// `VER:n`: firmware version of processor `n` (0: the system), `n` in decimal.
    Ver(u8),
    /// `PHRQ:*********1****`: request a port handle for a wireless (passive) tool.
    Phrq,
    /// `PHF:hh`: free a port handle.
    Phf(u8),
    /// `PVWR:hhAAAA<128 hex>`: write 64 bytes of a tool definition at `address`.
    Pvwr {
        /// Port handle.
        handle: u8,
        /// Byte address in the tool definition (a multiple of 64, below 1024).
        address: u16,
        /// The 64 bytes.
        data: [u8; PVWR_CHUNK],
    },
    /// `PHSR:oo`: list port handles ([`phsr_option`]).
    Phsr(u8),
    /// `PINIT:hh`: initialize a port handle.
    Pinit(u8),
    /// `PENA:hhP`: enable a port handle for tracking.
    Pena(u8, TrackingPriority),
    /// `TSTART` (`TSTART:80` also resets the frame counter).
    Tstart {
        /// Reset the frame counter (`:80`).
        reset_frame_counter: bool,
    },
    /// `TSTOP`.
    Tstop,
    /// `BX:oooo`: binary tracking reply with the [`crate::bx::options`] bits.
    Bx(u16),
    /// `TX:oooo`: text tracking reply with the [`crate::tx::options`] bits.
    Tx(u16),
    /// `BEEP:n`: beep `n` times (1-9; the encoder clamps other values into that range).
    Beep(u8),
    /// `APIREV:`: the API revision (`G.003.001`: family, major, minor).
    Apirev,
    /// `PHINF:hhoooo`: information on a port handle's tool ([`phinf_option`]).
    Phinf(u8, u16),
    /// `BX2 options`: a General Binary Format tracking reply (sent without a CRC, as the
    /// POSIX-style options are).
    Bx2(Bx2Options),
    /// `STREAM --id=ID [--interval=N] COMMAND`: the device sends the command's reply every
    /// `interval` frames, unasked, each wrapped with the id (sent without a CRC).
    Stream {
        /// The stream's id (without `--id=` on the wire: the command text itself).
        id: String,
        /// Every this many frames (1: every frame).
        interval: u32,
        /// The command streamed (`BX`, `TX` or `BX2`).
        command: Box<Command>,
    },
    /// `USTREAM --id=ID`: stops a stream (sent without a CRC).
    Ustream(String),
}

/// Why bytes received by a device are not a valid command.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CommandError {
    /// The line is not terminated by `\r`.
    #[error("command not terminated by a carriage return")]
    Unterminated,
    /// The CRC at the end of a `NAME:` command does not match.
    #[error("command CRC mismatch: sent {sent:04X}, computed {computed:04X}")]
    BadCrc {
        /// The CRC the command carried.
        sent: u16,
        /// The CRC of its bytes.
        computed: u16,
    },
    /// The command name is not one this implementation knows.
    #[error("unknown command")]
    Unknown,
    /// The parameters do not fit the command.
    #[error("invalid parameters: {0}")]
    InvalidParameters(&'static str),
    /// A byte that is not printable ASCII.
    #[error("non-ASCII byte in the command")]
    NotAscii,
}

impl CommandError {
    /// The CAPI error code a device answers this with (`ERRORxx`): 01 invalid command,
    /// 02 command too long, 03 too short, 04 invalid CRC, 06 invalid parameter.
    pub fn device_code(&self) -> u8 {
        match self {
            CommandError::Unknown | CommandError::NotAscii => 0x01,
            CommandError::Unterminated => 0x03,
            CommandError::BadCrc { .. } => 0x04,
            CommandError::InvalidParameters(_) => 0x06,
        }
    }
}

impl Command {
    /// The command's name as sent (`"INIT"`, `"BX"`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            Command::Init => "INIT",
            Command::Comm(_) => "COMM",
            Command::Ver(_) => "VER",
            Command::Phrq => "PHRQ",
            Command::Phf(_) => "PHF",
            Command::Pvwr { .. } => "PVWR",
            Command::Phsr(_) => "PHSR",
            Command::Pinit(_) => "PINIT",
            Command::Pena(..) => "PENA",
            Command::Tstart { .. } => "TSTART",
            Command::Tstop => "TSTOP",
            Command::Bx(_) => "BX",
            Command::Tx(_) => "TX",
            Command::Beep(_) => "BEEP",
            Command::Apirev => "APIREV",
            Command::Phinf(..) => "PHINF",
            Command::Bx2(_) => "BX2",
            Command::Stream { .. } => "STREAM",
            Command::Ustream(_) => "USTREAM",
        }
    }

    /// Whether the command is sent in the space form without a CRC (`NAME params\r`):
    /// those with POSIX-style options, as NDI documents them.
    pub fn without_crc(&self) -> bool {
        matches!(
            self,
            Command::Bx2(_) | Command::Stream { .. } | Command::Ustream(_)
        )
    }

    /// Appends the command as the driver sends it: `NAME:params`, CRC, `\r` (or
    /// `NAME params\r` for [`Command::without_crc`]).
    pub fn encode(&self, out: &mut Vec<u8>) {
        let start = out.len();
        out.extend_from_slice(self.name().as_bytes());
        if self.without_crc() {
            out.push(b' ');
            self.push_params(out);
            out.push(b'\r');
            return;
        }
        out.push(b':');
        self.push_params(out);
        let crc = crc16(&out[start..]);
        hex::push(out, crc.into(), 4);
        out.push(b'\r');
    }

    /// Appends the parameters between the colon and the CRC.
    fn push_params(&self, out: &mut Vec<u8>) {
        match *self {
            Command::Init | Command::Tstop => {}
            Command::Comm(settings) => out.extend_from_slice(&[
                settings.baud.code(),
                if settings.eight_data_bits { b'0' } else { b'1' },
                settings.parity.code(),
                if settings.two_stop_bits { b'1' } else { b'0' },
                if settings.hardware_handshake {
                    b'1'
                } else {
                    b'0'
                },
            ]),
            Command::Ver(processor) => out.extend_from_slice(processor.to_string().as_bytes()),
            Command::Phrq => out.extend_from_slice(PHRQ_WIRELESS),
            Command::Phf(handle) | Command::Pinit(handle) => hex::push(out, handle.into(), 2),
            Command::Pvwr {
                handle,
                address,
                ref data,
            } => {
                hex::push(out, handle.into(), 2);
                hex::push(out, address.into(), 4);
                for &byte in data {
                    hex::push(out, byte.into(), 2);
                }
            }
            Command::Phsr(option) => hex::push(out, option.into(), 2),
            Command::Pena(handle, priority) => {
                hex::push(out, handle.into(), 2);
                out.push(priority.code());
            }
            Command::Tstart {
                reset_frame_counter,
            } => {
                if reset_frame_counter {
                    out.extend_from_slice(b"80");
                }
            }
            Command::Bx(options) | Command::Tx(options) => hex::push(out, options.into(), 4),
            Command::Beep(count) => out.push(b'0' + count.clamp(1, 9)),
            Command::Apirev => {}
            Command::Phinf(handle, options) => {
                hex::push(out, handle.into(), 2);
                hex::push(out, options.into(), 4);
            }
            Command::Bx2(ref options) => options.push(out),
            Command::Stream {
                ref id,
                interval,
                ref command,
            } => {
                push_id(out, id);
                if interval > 1 {
                    out.extend_from_slice(format!(" --interval={interval}").as_bytes());
                }
                out.push(b' ');
                out.extend_from_slice(command.name().as_bytes());
                out.push(b' ');
                command.push_params(out);
            }
            Command::Ustream(ref id) => push_id(out, id),
        }
    }

    /// The command's bytes as sent (convenience for [`Command::encode`]).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.encode(&mut out);
        out
    }

    /// Parses one command line as a device receives it, `\r` included. Accepts `NAME:params`
    /// with a CRC and `NAME params` without one (and `NAME\r` / `NAME:CRC\r` without
    /// parameters): exactly the forms [`Command::encode`] writes. Names are uppercase; hex
    /// digits (CRC, handles, options, data) may be either case. The CRC is checked before the
    /// name, so a corrupted name is [`CommandError::BadCrc`].
    ///
    /// # Errors
    /// [`CommandError`] for anything else; never panics.
    pub fn parse(line: &[u8]) -> Result<Command, CommandError> {
        let Some((&b'\r', text)) = line.split_last() else {
            return Err(CommandError::Unterminated);
        };
        if !text.iter().all(|b| (0x20..=0x7E).contains(b)) {
            return Err(CommandError::NotAscii);
        }
        let (name, params) = match text.iter().position(|&b| b == b':' || b == b' ') {
            None => (text, &[][..]),
            Some(at) => {
                let (name, rest) = text.split_at(at);
                match rest.split_first() {
                    Some((b':', after)) => (name, check_crc(text, after)?),
                    Some((_, after)) => (name, after),
                    None => (name, rest),
                }
            }
        };
        parse_params(name, params)
    }
}

/// `--id=ID`, quoted when the id holds a space.
fn push_id(out: &mut Vec<u8>, id: &str) {
    if id.contains(' ') {
        out.extend_from_slice(format!("--id=\"{id}\"").as_bytes());
    } else {
        out.extend_from_slice(format!("--id={id}").as_bytes());
    }
}

/// A stream id: printable, no quote, at most [`MAX_STREAM_ID`] bytes.
fn stream_id(text: &str) -> Result<String, CommandError> {
    if text.is_empty() || text.len() > MAX_STREAM_ID || text.contains('"') {
        return Err(CommandError::InvalidParameters(
            "a stream id is 1 to 64 characters, no quote",
        ));
    }
    Ok(text.to_string())
}

/// Reads an option value: up to the next space, or between quotes; returns it and the rest.
fn option_value(text: &str) -> Result<(&str, &str), CommandError> {
    match text.strip_prefix('"') {
        Some(quoted) => quoted
            .split_once('"')
            .ok_or(CommandError::InvalidParameters("unterminated quote")),
        None => Ok(text.split_once(' ').unwrap_or((text, ""))),
    }
}

fn parse_stream(text: &str) -> Result<Command, CommandError> {
    use CommandError::InvalidParameters as Invalid;
    let mut rest = text.trim_start();
    let mut id = None;
    let mut interval = 1;
    let command_text = loop {
        if let Some(after) = rest.strip_prefix("--id=") {
            let (value, after) = option_value(after)?;
            id = Some(stream_id(value)?);
            rest = after.trim_start();
        } else if let Some(after) = rest.strip_prefix("--interval=") {
            let (value, after) = option_value(after)?;
            interval = value
                .parse::<u32>()
                .ok()
                .filter(|n| *n >= 1)
                .ok_or(Invalid("STREAM --interval is a frame count of at least 1"))?;
            rest = after.trim_start();
        } else if rest.starts_with("--diff=") {
            return Err(Invalid("STREAM --diff is not supported"));
        } else if let Some(after) = rest.strip_prefix("--cmd=") {
            break option_value(after)?.0;
        } else {
            break rest;
        }
    };
    let command_text = command_text.trim();
    let mut line = command_text.as_bytes().to_vec();
    line.push(b'\r');
    let command = Command::parse(&line)?;
    if !matches!(command, Command::Bx(_) | Command::Tx(_) | Command::Bx2(_)) {
        return Err(Invalid("STREAM streams BX, TX or BX2"));
    }
    Ok(Command::Stream {
        id: match id {
            Some(id) => id,
            None => stream_id(command_text)?,
        },
        interval,
        command: Box::new(command),
    })
}

fn parse_ustream(text: &str) -> Result<Command, CommandError> {
    let text = text.trim();
    let id = match text.strip_prefix("--id=") {
        Some(after) => option_value(after)?.0,
        None => text,
    };
    Ok(Command::Ustream(stream_id(id)?))
}

/// The `PHRQ` parameters of a wireless tool: any hardware device (8), any system type (1),
/// tool type 1 (wireless), any port (2), reserved (2).
const PHRQ_WIRELESS: &[u8] = b"*********1****";

/// Checks the CRC at the end of `after_colon` against everything before it in `text` and
/// returns the parameters between colon and CRC.
fn check_crc<'a>(text: &[u8], after_colon: &'a [u8]) -> Result<&'a [u8], CommandError> {
    let params_len = after_colon
        .len()
        .checked_sub(4)
        .ok_or(CommandError::InvalidParameters("missing CRC"))?;
    let (params, crc) = after_colon.split_at(params_len);
    let sent = hex::parse_u16(crc).ok_or(CommandError::InvalidParameters("CRC is not hex"))?;
    let covered = text.get(..text.len().saturating_sub(4)).unwrap_or_default();
    let computed = crc16(covered);
    if sent == computed {
        Ok(params)
    } else {
        Err(CommandError::BadCrc { sent, computed })
    }
}

/// Interprets the parameters of the command called `name`.
fn parse_params(name: &[u8], params: &[u8]) -> Result<Command, CommandError> {
    use CommandError::InvalidParameters as Invalid;
    let command = match name {
        b"INIT" => no_params(params, Command::Init)?,
        b"TSTOP" => no_params(params, Command::Tstop)?,
        b"PHRQ" if params == PHRQ_WIRELESS => Command::Phrq,
        b"PHRQ" => return Err(Invalid("PHRQ supports only *********1****")),
        b"TSTART" => match params {
            b"" => Command::Tstart {
                reset_frame_counter: false,
            },
            b"80" => Command::Tstart {
                reset_frame_counter: true,
            },
            _ => return Err(Invalid("TSTART takes no option or 80")),
        },
        b"COMM" => Command::Comm(parse_comm(params).ok_or(Invalid("COMM takes 5 codes"))?),
        b"VER" => Command::Ver(parse_decimal(params).ok_or(Invalid("VER takes a number"))?),
        b"PHF" => Command::Phf(handle_param(params)?),
        b"PINIT" => Command::Pinit(handle_param(params)?),
        b"PHSR" => Command::Phsr(hex::parse_u8(params).ok_or(Invalid("PHSR takes 2 hex"))?),
        b"PENA" => {
            let (priority, handle) = params.split_last().ok_or(Invalid("PENA takes hhP"))?;
            let priority = TrackingPriority::from_code(*priority)
                .ok_or(Invalid("PENA priority is S, D or B"))?;
            Command::Pena(handle_param(handle)?, priority)
        }
        b"PVWR" => parse_pvwr(params).ok_or(Invalid("PVWR takes hhAAAA and 128 hex"))?,
        b"BX" => Command::Bx(hex::parse_u16(params).ok_or(Invalid("BX takes 4 hex"))?),
        b"TX" => Command::Tx(hex::parse_u16(params).ok_or(Invalid("TX takes 4 hex"))?),
        b"BEEP" => match params {
            [count @ b'1'..=b'9'] => Command::Beep(count - b'0'),
            _ => return Err(Invalid("BEEP takes 1 to 9")),
        },
        b"APIREV" => no_params(params, Command::Apirev)?,
        b"PHINF" => {
            let (handle, options) = params
                .split_at_checked(2)
                .ok_or(Invalid("PHINF takes hh and 4 hex"))?;
            let options = match options {
                [] => phinf_option::TOOL_INFO,
                hex4 => hex::parse_u16(hex4).ok_or(Invalid("PHINF takes hh and 4 hex"))?,
            };
            Command::Phinf(handle_param(handle)?, options)
        }
        // The line is printable ASCII (checked before): valid UTF-8.
        b"BX2" => Command::Bx2(Bx2Options::parse(&String::from_utf8_lossy(params))?),
        b"STREAM" => parse_stream(&String::from_utf8_lossy(params))?,
        b"USTREAM" => parse_ustream(&String::from_utf8_lossy(params))?,
        _ => return Err(CommandError::Unknown),
    };
    Ok(command)
}

fn no_params(params: &[u8], command: Command) -> Result<Command, CommandError> {
    if params.is_empty() {
        Ok(command)
    } else {
        Err(CommandError::InvalidParameters(
            "the command takes no parameters",
        ))
    }
}

fn handle_param(params: &[u8]) -> Result<u8, CommandError> {
    hex::parse_u8(params).ok_or(CommandError::InvalidParameters(
        "a port handle is 2 hex digits",
    ))
}

/// 1 to 3 decimal digits with a value below 256.
fn parse_decimal(digits: &[u8]) -> Option<u8> {
    if digits.is_empty() || digits.len() > 3 || !digits.iter().all(u8::is_ascii_digit) {
        return None;
    }
    let value = digits
        .iter()
        .fold(0u16, |acc, &d| acc * 10 + u16::from(d - b'0'));
    u8::try_from(value).ok()
}

fn parse_comm(params: &[u8]) -> Option<CommSettings> {
    let &[baud, data, parity, stop, handshake] = params else {
        return None;
    };
    let flag = |code: u8| match code {
        b'0' => Some(false),
        b'1' => Some(true),
        _ => None,
    };
    Some(CommSettings {
        baud: Baud::from_code(baud.to_ascii_uppercase())?,
        eight_data_bits: !flag(data)?,
        parity: Parity::from_code(parity)?,
        two_stop_bits: flag(stop)?,
        hardware_handshake: flag(handshake)?,
    })
}

fn parse_pvwr(params: &[u8]) -> Option<Command> {
    let (handle, rest) = params.split_at_checked(2)?;
    let (address, hex_data) = rest.split_at_checked(4)?;
    if hex_data.len() != 2 * PVWR_CHUNK {
        return None;
    }
    let mut data = [0u8; PVWR_CHUNK];
    for (byte, pair) in data.iter_mut().zip(hex_data.chunks_exact(2)) {
        *byte = hex::parse_u8(pair)?;
    }
    Some(Command::Pvwr {
        handle: hex::parse_u8(handle)?,
        address: hex::parse_u16(address)?,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `text` followed by its CRC and `\r`.
    fn with_crc(text: &str) -> Vec<u8> {
        format!("{text}{:04X}\r", crc16(text.as_bytes())).into_bytes()
    }

    #[test]
    fn baud_codes_and_rates() {
        let expected = [
            (Baud::B9600, b'0', 9600),
            (Baud::B14400, b'1', 14400),
            (Baud::B19200, b'2', 19200),
            (Baud::B38400, b'3', 38400),
            (Baud::B57600, b'4', 57600),
            (Baud::B115200, b'5', 115_200),
            (Baud::B921600, b'6', 921_600),
            (Baud::B1228739, b'7', 1_228_739),
            (Baud::B230400, b'A', 230_400),
        ];
        for (baud, code, rate) in expected {
            assert_eq!(baud.code(), code);
            assert_eq!(baud.bits_per_second(), rate);
            assert_eq!(Baud::from_code(code), Some(baud));
            assert_eq!(Baud::from_bits_per_second(rate), Some(baud));
        }
        assert_eq!(Baud::ALL.map(|b| b.code()), *b"01234567A");
        assert_eq!(Baud::from_code(b'8'), None);
        assert_eq!(Baud::from_code(b'a'), None);
        assert_eq!(Baud::from_bits_per_second(4800), None);
    }

    #[test]
    fn host_settable_excludes_nonstandard_rates() {
        for baud in Baud::ALL {
            let expected = !matches!(baud, Baud::B14400 | Baud::B1228739);
            assert_eq!(baud.host_settable(), expected, "{baud:?}");
        }
        assert!(Baud::B921600.host_settable());
    }

    #[test]
    fn exact_encodings() {
        let cases: Vec<(Command, Vec<u8>)> = vec![
            (Command::Init, b"INIT:E3A5\r".to_vec()),
            (Command::Ver(0), b"VER:065EE\r".to_vec()),
            (
                Command::Comm(CommSettings::eight_n_one(Baud::B115200)),
                with_crc("COMM:50000"),
            ),
            (
                Command::Comm(CommSettings {
                    baud: Baud::B230400,
                    eight_data_bits: false,
                    parity: Parity::Even,
                    two_stop_bits: true,
                    hardware_handshake: true,
                }),
                with_crc("COMM:A1211"),
            ),
            (
                Command::Phsr(phsr_option::NOT_INITIALIZED),
                with_crc("PHSR:02"),
            ),
            (Command::Phsr(phsr_option::ALL), with_crc("PHSR:00")),
            (Command::Pinit(0x0A), with_crc("PINIT:0A")),
            (
                Command::Pena(0x0A, TrackingPriority::Dynamic),
                with_crc("PENA:0AD"),
            ),
            (
                Command::Pena(0xFF, TrackingPriority::Static),
                with_crc("PENA:FFS"),
            ),
            (
                Command::Pena(0x01, TrackingPriority::ButtonBox),
                with_crc("PENA:01B"),
            ),
            (Command::Phrq, with_crc("PHRQ:*********1****")),
            (
                Command::Tstart {
                    reset_frame_counter: false,
                },
                b"TSTART:5423\r".to_vec(),
            ),
            (
                Command::Tstart {
                    reset_frame_counter: true,
                },
                with_crc("TSTART:80"),
            ),
            (Command::Tstop, b"TSTOP:2C14\r".to_vec()),
            (Command::Bx(0x0801), with_crc("BX:0801")),
            (Command::Tx(0x0801), with_crc("TX:0801")),
            (Command::Bx(0x1009), with_crc("BX:1009")),
            (Command::Beep(3), with_crc("BEEP:3")),
            (Command::Phf(0xab), with_crc("PHF:AB")),
            (Command::Ver(12), with_crc("VER:12")),
        ];
        for (command, expected) in cases {
            assert_eq!(
                command.to_bytes(),
                expected,
                "{command:?}: {}",
                String::from_utf8_lossy(&command.to_bytes())
            );
        }
    }

    #[test]
    fn pvwr_encoding() {
        let mut data = [0u8; PVWR_CHUNK];
        for (i, byte) in data.iter_mut().enumerate() {
            *byte = (i * 4 + 0xA0) as u8;
        }
        let command = Command::Pvwr {
            handle: 0x0B,
            address: 0x03C0,
            data,
        };
        let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
        assert_eq!(hex.len(), 128);
        assert_eq!(command.to_bytes(), with_crc(&format!("PVWR:0B03C0{hex}")));
    }

    #[test]
    fn encode_appends() {
        let mut out = b"junk".to_vec();
        Command::Init.encode(&mut out);
        assert_eq!(out, b"junkINIT:E3A5\r");
    }

    #[test]
    fn beep_is_clamped_to_one_to_nine() {
        assert_eq!(Command::Beep(0).to_bytes(), with_crc("BEEP:1"));
        assert_eq!(Command::Beep(200).to_bytes(), with_crc("BEEP:9"));
    }

    #[test]
    fn parses_known_lines() {
        assert_eq!(Command::parse(b"INIT:E3A5\r"), Ok(Command::Init));
        assert_eq!(Command::parse(b"VER:065EE\r"), Ok(Command::Ver(0)));
        assert_eq!(Command::parse(b"TSTOP:2C14\r"), Ok(Command::Tstop));
        assert_eq!(
            Command::parse(&with_crc("BX:0801")),
            Ok(Command::Bx(0x0801))
        );
    }

    #[test]
    fn crc_digits_are_case_insensitive() {
        assert_eq!(Command::parse(b"INIT:e3a5\r"), Ok(Command::Init));
        assert_eq!(Command::parse(b"TSTOP:2c14\r"), Ok(Command::Tstop));
    }

    #[test]
    fn parses_space_form_without_crc() {
        assert_eq!(Command::parse(b"INIT \r"), Ok(Command::Init));
        assert_eq!(Command::parse(b"INIT\r"), Ok(Command::Init));
        assert_eq!(Command::parse(b"TSTOP\r"), Ok(Command::Tstop));
        assert_eq!(Command::parse(b"VER 4\r"), Ok(Command::Ver(4)));
        assert_eq!(
            Command::parse(b"COMM 50000\r"),
            Ok(Command::Comm(CommSettings::eight_n_one(Baud::B115200)))
        );
        assert_eq!(
            Command::parse(b"TSTART 80\r"),
            Ok(Command::Tstart {
                reset_frame_counter: true
            })
        );
        assert_eq!(
            Command::parse(b"TSTART\r"),
            Ok(Command::Tstart {
                reset_frame_counter: false
            })
        );
        assert_eq!(Command::parse(b"PHRQ *********1****\r"), Ok(Command::Phrq));
        assert_eq!(
            Command::parse(b"PENA 0aD\r"),
            Ok(Command::Pena(0x0A, TrackingPriority::Dynamic))
        );
        assert_eq!(Command::parse(b"BX 1009\r"), Ok(Command::Bx(0x1009)));
        assert_eq!(Command::parse(b"BEEP 9\r"), Ok(Command::Beep(9)));
    }

    #[test]
    fn rejects_bad_crc() {
        assert_eq!(
            Command::parse(b"INIT:E3A6\r"),
            Err(CommandError::BadCrc {
                sent: 0xE3A6,
                computed: 0xE3A5
            })
        );
        // A corrupted name is a CRC error, not an unknown command.
        assert!(matches!(
            Command::parse(b"INIX:E3A5\r"),
            Err(CommandError::BadCrc { .. })
        ));
    }

    #[test]
    fn rejects_missing_or_non_hex_crc() {
        assert!(matches!(
            Command::parse(b"INIT:\r"),
            Err(CommandError::InvalidParameters(_))
        ));
        assert!(matches!(
            Command::parse(b"INIT:E3A\r"),
            Err(CommandError::InvalidParameters(_))
        ));
        assert!(matches!(
            Command::parse(b"INIT:E3AG\r"),
            Err(CommandError::InvalidParameters(_))
        ));
    }

    #[test]
    fn rejects_unknown_commands() {
        assert_eq!(
            Command::parse(&with_crc("FOO:")),
            Err(CommandError::Unknown)
        );
        assert_eq!(Command::parse(b"FOO\r"), Err(CommandError::Unknown));
        assert_eq!(Command::parse(b"init\r"), Err(CommandError::Unknown));
        assert_eq!(Command::parse(b"\r"), Err(CommandError::Unknown));
        assert_eq!(Command::parse(&with_crc(":")), Err(CommandError::Unknown));
        assert_eq!(
            Command::parse(&with_crc("GETINFO:Features.Firmware.Version")),
            Err(CommandError::Unknown)
        );
    }

    #[test]
    fn rejects_invalid_parameters() {
        let invalid = [
            "INIT:00",
            "TSTOP:1",
            "TSTART:81",
            "TSTART:8",
            "COMM:5000",
            "COMM:500000",
            "COMM:80000",
            "COMM:52000",
            "COMM:50300",
            "COMM:50020",
            "COMM:50002",
            "VER:",
            "VER:256",
            "VER:1000",
            "VER:x",
            "VER:-1",
            "PHRQ:",
            "PHRQ:********01****",
            "PHF:1",
            "PHF:123",
            "PINIT:G0",
            "PHSR:2",
            "PENA:0A",
            "PENA:0AX",
            "PENA:D",
            "PVWR:0A0000",
            "BX:801",
            "BX:08010",
            "TX:+801",
            "BEEP:0",
            "BEEP:10",
            "BEEP:",
        ];
        for text in invalid {
            let result = Command::parse(&with_crc(text));
            assert!(
                matches!(result, Err(CommandError::InvalidParameters(_))),
                "{text}: {result:?}"
            );
        }
        let mut pvwr = b"PVWR:0A0000".to_vec();
        pvwr.extend(std::iter::repeat_n(b'0', 127));
        pvwr.push(b'X');
        let text = String::from_utf8(pvwr).unwrap();
        assert!(matches!(
            Command::parse(&with_crc(&text)),
            Err(CommandError::InvalidParameters(_))
        ));
    }

    #[test]
    fn rejects_unterminated_and_non_ascii() {
        assert_eq!(Command::parse(b""), Err(CommandError::Unterminated));
        assert_eq!(
            Command::parse(b"INIT:E3A5"),
            Err(CommandError::Unterminated)
        );
        assert_eq!(
            Command::parse(b"INIT:E3A5\r\n"),
            Err(CommandError::Unterminated)
        );
        assert_eq!(Command::parse(b"IN\xC9T \r"), Err(CommandError::NotAscii));
        assert_eq!(Command::parse(b"INIT\n\r"), Err(CommandError::NotAscii));
        assert_eq!(Command::parse(b"INIT\r\r"), Err(CommandError::NotAscii));
    }

    #[test]
    fn device_codes() {
        assert_eq!(CommandError::Unknown.device_code(), 0x01);
        assert_eq!(CommandError::NotAscii.device_code(), 0x01);
        assert_eq!(CommandError::Unterminated.device_code(), 0x03);
        assert_eq!(
            CommandError::BadCrc {
                sent: 0,
                computed: 1
            }
            .device_code(),
            0x04
        );
        assert_eq!(CommandError::InvalidParameters("x").device_code(), 0x06);
    }

    fn arb_command() -> impl Strategy<Value = Command> {
        let baud = proptest::sample::select(Baud::ALL.to_vec());
        let parity = prop_oneof![Just(Parity::None), Just(Parity::Odd), Just(Parity::Even)];
        let priority = prop_oneof![
            Just(TrackingPriority::Static),
            Just(TrackingPriority::Dynamic),
            Just(TrackingPriority::ButtonBox)
        ];
        prop_oneof![
            Just(Command::Init),
            (baud, any::<bool>(), parity, any::<bool>(), any::<bool>()).prop_map(
                |(baud, eight_data_bits, parity, two_stop_bits, hardware_handshake)| {
                    Command::Comm(CommSettings {
                        baud,
                        eight_data_bits,
                        parity,
                        two_stop_bits,
                        hardware_handshake,
                    })
                }
            ),
            any::<u8>().prop_map(Command::Ver),
            Just(Command::Phrq),
            any::<u8>().prop_map(Command::Phf),
            (
                any::<u8>(),
                any::<u16>(),
                proptest::collection::vec(any::<u8>(), PVWR_CHUNK)
            )
                .prop_map(|(handle, address, bytes)| {
                    let mut data = [0; PVWR_CHUNK];
                    data.copy_from_slice(&bytes);
                    Command::Pvwr {
                        handle,
                        address,
                        data,
                    }
                }),
            any::<u8>().prop_map(Command::Phsr),
            any::<u8>().prop_map(Command::Pinit),
            (any::<u8>(), priority).prop_map(|(h, p)| Command::Pena(h, p)),
            any::<bool>().prop_map(|reset_frame_counter| Command::Tstart {
                reset_frame_counter
            }),
            Just(Command::Tstop),
            any::<u16>().prop_map(Command::Bx),
            any::<u16>().prop_map(Command::Tx),
            (1u8..=9).prop_map(Command::Beep),
            Just(Command::Apirev),
            (any::<u8>(), any::<u16>()).prop_map(|(h, o)| Command::Phinf(h, o)),
        ]
    }

    fn arb_bx2() -> impl Strategy<Value = Bx2Options> {
        let scope = || {
            prop_oneof![
                Just(Bx2Scope::None),
                Just(Bx2Scope::Tools),
                Just(Bx2Scope::Strays),
                Just(Bx2Scope::All)
            ]
        };
        (any::<bool>(), scope(), scope(), scope(), any::<bool>()).prop_map(
            |(transforms, markers, lines_of_sight, sensor, buttons)| Bx2Options {
                transforms,
                markers,
                lines_of_sight,
                sensor,
                buttons,
            },
        )
    }

    #[test]
    fn bx2_stream_and_ustream_go_in_the_space_form_as_ndi_documents_them() {
        let options = Bx2Options {
            markers: Bx2Scope::Tools,
            buttons: false,
            ..Bx2Options::default()
        };
        assert_eq!(
            Command::Bx2(options).to_bytes(),
            b"BX2 --6d=tools --3d=tools --1d=none\r"
        );
        let stream = Command::Stream {
            id: "posebus".into(),
            interval: 2,
            command: Box::new(Command::Bx2(options)),
        };
        assert_eq!(
            stream.to_bytes(),
            b"STREAM --id=posebus --interval=2 BX2 --6d=tools --3d=tools --1d=none\r"
        );
        assert_eq!(Command::parse(&stream.to_bytes()), Ok(stream));
        assert_eq!(
            Command::Ustream("posebus".into()).to_bytes(),
            b"USTREAM --id=posebus\r"
        );
        assert_eq!(Command::Apirev.to_bytes(), with_crc("APIREV:"));
        assert_eq!(
            Command::Phinf(0x0A, 0x0025).to_bytes(),
            with_crc("PHINF:0A0025")
        );
    }

    #[test]
    fn the_documented_forms_of_bx2_stream_and_ustream_parse() {
        // The guide's and NDI's samples' forms.
        assert_eq!(
            Command::parse(b"BX2 --6d=tools --1d=none\r"),
            Ok(Command::Bx2(Bx2Options {
                buttons: false,
                ..Bx2Options::default()
            }))
        );
        assert_eq!(
            Command::parse(b"BX2\r"),
            Ok(Command::Bx2(Bx2Options::default()))
        );
        let bx2 = Bx2Options {
            markers: Bx2Scope::All,
            ..Bx2Options::default()
        };
        // Without an id, the command text is the id.
        assert_eq!(
            Command::parse(b"STREAM BX2 --6d=tools --3d=all\r"),
            Ok(Command::Stream {
                id: "BX2 --6d=tools --3d=all".into(),
                interval: 1,
                command: Box::new(Command::Bx2(bx2)),
            })
        );
        assert_eq!(
            Command::parse(b"STREAM --id=\"my stream\" --cmd=\"BX 0803\"\r"),
            Ok(Command::Stream {
                id: "my stream".into(),
                interval: 1,
                command: Box::new(Command::Bx(0x0803)),
            })
        );
        assert_eq!(
            Command::parse(b"USTREAM BX 0803\r"),
            Ok(Command::Ustream("BX 0803".into()))
        );
        assert_eq!(
            Command::parse(b"USTREAM --id=BX2\r"),
            Ok(Command::Ustream("BX2".into()))
        );
        assert_eq!(Command::parse(b"APIREV \r"), Ok(Command::Apirev));
        assert_eq!(
            Command::parse(b"PHINF 040001\r"),
            Ok(Command::Phinf(4, 0x0001))
        );
        assert_eq!(Command::parse(b"PHINF 04\r"), Ok(Command::Phinf(4, 0x0001)));
        for (line, error) in [
            (&b"BX2 --6d=all\r"[..], "BX2 --6d is tools or none"),
            (
                b"BX2 --4d=tools\r",
                "BX2 options are --6d, --3d, --2d, --sensor, --1d",
            ),
            (
                b"STREAM --interval=0 BX2\r",
                "STREAM --interval is a frame count of at least 1",
            ),
            (b"STREAM INIT\r", "STREAM streams BX, TX or BX2"),
            (
                b"STREAM --diff=true GET *\r",
                "STREAM --diff is not supported",
            ),
            (b"USTREAM\r", "a stream id is 1 to 64 characters, no quote"),
        ] {
            assert_eq!(
                Command::parse(line),
                Err(CommandError::InvalidParameters(error)),
                "{}",
                String::from_utf8_lossy(line)
            );
        }
    }

    /// The space form of a command: `NAME params\r`, no CRC.
    fn space_form(command: &Command) -> Vec<u8> {
        let mut line = command.name().as_bytes().to_vec();
        line.push(b' ');
        command.push_params(&mut line);
        line.push(b'\r');
        line
    }

    proptest! {
        #[test]
        fn parse_inverts_encode(command in arb_command()) {
            prop_assert_eq!(Command::parse(&command.to_bytes()), Ok(command));
        }

        #[test]
        fn parse_accepts_space_form(command in arb_command()) {
            prop_assert_eq!(Command::parse(&space_form(&command)), Ok(command));
        }

        #[test]
        fn encoding_is_printable_ascii(command in arb_command()) {
            let bytes = command.to_bytes();
            let (last, text) = bytes.split_last().unwrap();
            prop_assert_eq!(*last, b'\r');
            prop_assert!(text.iter().all(|b| (0x20..=0x7E).contains(b)));
        }

        #[test]
        fn flipped_bit_is_rejected(command in arb_command(), at in any::<prop::sample::Index>(), bit in 0..8u32) {
            let mut bytes = command.to_bytes();
            let at = at.index(bytes.len());
            bytes[at] ^= 1 << bit;
            let crc_digits = bytes.len() - 5..bytes.len() - 1;
            let result = Command::parse(&bytes);
            if crc_digits.contains(&at) && bit == 5 && bytes[at].is_ascii_alphabetic() {
                // A letter digit of the CRC changed case: the same CRC.
                prop_assert_eq!(result, Ok(command));
            } else {
                prop_assert!(result.is_err(), "{:?}", result);
            }
        }

        #[test]
        fn truncated_line_is_rejected(command in arb_command(), cut in any::<prop::sample::Index>()) {
            let bytes = command.to_bytes();
            let cut = cut.index(bytes.len());
            prop_assert!(Command::parse(&bytes[..cut]).is_err());
        }

        #[test]
        fn bx2_and_streams_round_trip(options in arb_bx2(), interval in 1u32..100, id in "[A-Za-z0-9_.-]{1,20}( [a-z]{1,5})?") {
            let bx2 = Command::Bx2(options);
            prop_assert_eq!(Command::parse(&bx2.to_bytes()), Ok(bx2.clone()));
            let stream = Command::Stream { id: id.clone(), interval, command: Box::new(bx2) };
            prop_assert_eq!(Command::parse(&stream.to_bytes()), Ok(stream));
            let ustream = Command::Ustream(id);
            prop_assert_eq!(Command::parse(&ustream.to_bytes()), Ok(ustream));
        }

        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = Command::parse(&bytes);
        }

        #[test]
        fn random_ascii_lines_never_panic(text in "[A-Z]{1,6}[: ][ -~]{0,140}\r") {
            let _ = Command::parse(text.as_bytes());
        }
    }
}
