//! One CAPI session with a device: probe, line rate, identification, tools, tracking, and
//! the polling round trip.
//!
//! ```text
//! serial: open at 9600 -> INIT (also at the configured rate, then after a serial break)
//!   -> COMM to the configured rate (OKAY at the old rate; switch 100 ms later) -> VER:0
//! TCP:    connect -> INIT (no COMM: the connection has no line rate) -> VER:0
//!   -> passive tools: PHRQ, PVWR x 16 -> every occupied handle: PINIT, PENA:hhD -> TSTART
//!   -> BX:080B (TX:0801) ... ; TSTOP at the end
//! ```
//!
//! When a BX reply's system status says a port became occupied (a wired tool was plugged
//! in), tracking stops, the new handles are initialized and enabled, and tracking resumes.

use std::path::PathBuf;
use std::time::Duration;

use posebus_config::{DeviceKind, NdiReply, ToolIdentity};
use posebus_ndi_capi::bx::{self, BxHandle, BxReply};
use posebus_ndi_capi::bx2::{self, Bx2Reply};
use posebus_ndi_capi::command::{
    Bx2Options, Bx2Scope, CommSettings, Command, TrackingPriority, phsr_option,
};
use posebus_ndi_capi::reply::{self, ApiRevision, Family, ReplyError};
use posebus_ndi_capi::rom::ToolDefinition;
use posebus_ndi_capi::tx::{self, TxReply};
use posebus_ndi_capi::{Baud, system_status};
use thiserror::Error;
use tracing::{info, warn};

use crate::link::{Link, LinkError, RawReply};
use crate::wire::{SerialWire, TcpWire};

/// How long a device may take to answer `INIT`.
const INIT_TIMEOUT_NS: u64 = 300_000_000;
/// How long a device may take to answer `RESET` after a serial break.
const RESET_TIMEOUT_NS: u64 = 5_000_000_000;
/// The host waits this long after `COMM`'s `OKAY` before it switches its own rate.
const COMM_SETTLE: Duration = Duration::from_millis(100);
/// The BX options that some firmware refuses.
const MARKER_OPTIONS: u16 = bx::options::TOOL_AND_MARKER_INFO | bx::options::MARKER_POSITIONS;
/// Retries of a setup command whose reply was corrupted.
const SETUP_RETRIES: usize = 3;
/// Streamed replies skipped while waiting for a command's answer before giving up.
const MAX_STREAMED_BETWEEN: usize = 64;

/// A tool the driver expects on the device.
#[derive(Debug, Clone)]
pub struct ToolSpec {
    /// Its name in the frames (the deployment's tool, or the EM sensor's name).
    pub name: String,
    /// Markers of its geometry (optical).
    pub marker_count: usize,
    /// Its tool definition (passive tools); `None`: wired, found by the device.
    pub definition: Option<ToolDefinition>,
    /// Who it must be (checked with `PHINF`).
    pub identity: ToolIdentity,
    /// A 5-DoF EM sensor (its frames' slots say [`em_flags::FIVE_DOF`]).
    ///
    /// [`em_flags::FIVE_DOF`]: posebus_shm_schema::em_flags::FIVE_DOF
    pub five_dof: bool,
}

/// Where the device is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// On a serial port, at a line rate the session negotiates with `COMM`.
    Serial {
        /// The port.
        port: PathBuf,
        /// The rate to negotiate.
        baud: Baud,
    },
    /// Behind a TCP port (Vega, Lyra; a serial-to-Ethernet adapter).
    Tcp {
        /// Host name or address.
        host: String,
        /// TCP port.
        port: u16,
    },
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Serial { port, .. } => write!(f, "{}", port.display()),
            Endpoint::Tcp { host, port } => write!(f, "tcp {host}:{port}"),
        }
    }
}

/// What the session needs to know.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Where the device is.
    pub endpoint: Endpoint,
    /// What the device must be.
    pub kind: DeviceKind,
    /// Poll with BX, TX or BX2, or stream BX2.
    pub reply: NdiReply,
    /// Ask for marker positions (optical devices, BX).
    pub marker_positions: bool,
    /// How long to wait for a reply, beyond the command's time on the wire and twice its
    /// own bytes'.
    pub reply_timeout_ns: u64,
    /// The tools, in deployment order.
    pub tools: Vec<ToolSpec>,
}

/// Why a session failed or a poll yielded nothing.
#[derive(Debug, Error)]
pub enum SessionError {
    /// The line failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The device does not answer `INIT` (at 9600, at the configured rate, nor after a
    /// serial break).
    #[error("the device does not answer INIT (tried 9600 and {0} baud, and a serial break)")]
    Silent(u32),
    /// The device accepts the TCP connection but does not answer `INIT`.
    #[error("the device accepts the connection but does not answer INIT")]
    SilentConnection,
    /// A reply was corrupt or not what the command expects.
    #[error("{command}: {error}")]
    Reply {
        /// The command.
        command: &'static str,
        /// What was wrong.
        error: ReplyError,
    },
    /// The device is not the kind the deployment says.
    #[error("the device on the port is {found:?}, the deployment says {expected:?}")]
    WrongDevice {
        /// What VER says.
        found: Family,
        /// What the deployment says.
        expected: DeviceKind,
    },
    /// A tool could not be set up.
    #[error("tool setup: {0}")]
    Setup(String),
}

impl SessionError {
    /// Whether the session can go on polling after this (a corrupt or refused reply), as
    /// opposed to a lost line or a silent device.
    pub fn is_recoverable(&self) -> bool {
        matches!(self, SessionError::Reply { .. })
    }
}

/// A port handle and the tool it tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Assigned {
    /// The handle.
    pub handle: u8,
    /// Index in [`SessionConfig::tools`]; `None`: a handle the deployment has no tool for.
    pub tool: Option<usize>,
}

/// The newest tracking reply, decoded ([`Session::tracking`]).
#[derive(Debug, Clone, Copy)]
pub enum Tracking<'a> {
    /// From `BX`.
    Bx(&'a BxReply),
    /// From `TX`.
    Tx(&'a TxReply),
}

impl Tracking<'_> {
    /// The system status of the reply.
    pub fn system_status(&self) -> u16 {
        match self {
            Tracking::Bx(r) => r.system_status,
            Tracking::Tx(r) => r.system_status,
        }
    }

    /// Calls `each` with every handle of the reply, in reply order, as BX reports it (a TX
    /// handle through [`posebus_ndi_capi::tx::TxHandle::as_bx`]). Allocation-free.
    pub fn for_each_handle(&self, mut each: impl FnMut(&BxHandle)) {
        match self {
            Tracking::Bx(r) => r.handles.iter().for_each(each),
            Tracking::Tx(r) => r.handles.iter().for_each(|h| each(&h.as_bx())),
        }
    }
}

/// One poll's result; the reply itself is [`Session::tracking`] until the next poll.
#[derive(Debug, Clone, Copy)]
pub struct Polled {
    /// When its last byte arrived, ns.
    pub t_last_byte_ns: u64,
    /// Its length, bytes.
    pub len: usize,
}

/// The stream id the driver starts.
const STREAM_ID: &str = "posebus";

/// Which kind of reply the newest poll brought.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Last {
    Bx,
    Tx,
    Bx2,
}

/// A live session: the device is tracking.
pub struct Session {
    link: Link,
    config: SessionConfig,
    /// The device family, from `VER`.
    pub family: Family,
    /// Handles and their tools.
    pub handles: Vec<Assigned>,
    options: u16,
    scratch: Vec<u8>,
    /// How it gets frames: the configured reply, or BX where the firmware has no BX2.
    mode: NdiReply,
    /// The newest tracking reply, decoded in place: BX, TX or BX2 (whichever `last` says);
    /// a BX2 reply's frames each as a BX reply in `frames`.
    bx: BxReply,
    tx: TxReply,
    bx2: Bx2Reply,
    frames: Vec<BxReply>,
    last: Last,
    /// Handles added after a port became occupied.
    pub redetections: u64,
    /// Handles whose tool is not who the deployment says (`PHINF`), and why: their data
    /// is not published.
    pub refused: Vec<(u8, String)>,
    /// Handles whose identity was checked.
    verified: Vec<u8>,
}

impl Session {
    /// Opens the port and brings the device from any state to tracking.
    ///
    /// # Errors
    /// [`SessionError`]: the port cannot be opened, the device is silent or not the
    /// expected kind, or a tool cannot be set up.
    pub fn connect(config: &SessionConfig) -> Result<Self, SessionError> {
        let link = match &config.endpoint {
            Endpoint::Serial { port, .. } => Link::new(Box::new(SerialWire::open(
                port,
                Baud::B9600.bits_per_second(),
            )?)),
            Endpoint::Tcp { host, port } => Link::new(Box::new(TcpWire::connect(host, *port)?)),
        };
        let mut session = Self {
            link,
            config: config.clone(),
            family: Family::Unknown,
            handles: Vec::new(),
            options: 0,
            scratch: Vec::with_capacity(256),
            mode: config.reply,
            bx: BxReply::with_capacity(),
            tx: TxReply::with_capacity(),
            bx2: Bx2Reply::with_capacity(),
            frames: (0..bx2::MAX_FRAMES)
                .map(|_| BxReply::with_capacity())
                .collect(),
            last: Last::Bx,
            redetections: 0,
            refused: Vec::new(),
            verified: Vec::new(),
        };
        session.probe()?;
        session.negotiate_rate()?;
        session.identify()?;
        session.load_passive_tools()?;
        session.enable_new_handles()?;
        session.verify_identities()?;
        session.options = session.initial_options();
        session.command(
            &Command::Tstart {
                reset_frame_counter: false,
            },
            "TSTART",
        )?;
        if session.mode == NdiReply::Stream {
            let stream = session.stream_command();
            session.expect_okay(&stream, "STREAM")?;
        }
        info!(
            family = ?session.family,
            link = session.link.describe(),
            handles = session.handles.len(),
            reply = ?session.mode,
            options = format_args!("{:04X}", session.options),
            "tracking"
        );
        Ok(session)
    }

    /// How the session gets its frames (the configured reply, or BX on firmware without
    /// BX2).
    pub fn mode(&self) -> NdiReply {
        self.mode
    }

    /// The `BX2` options: transforms, and the tools' markers where the device has them.
    fn bx2_options(&self) -> Bx2Options {
        let optical = matches!(self.family, Family::Polaris | Family::Vega);
        Bx2Options {
            transforms: true,
            markers: if optical && self.config.marker_positions {
                Bx2Scope::Tools
            } else {
                Bx2Scope::None
            },
            buttons: false,
            ..Bx2Options::default()
        }
    }

    fn stream_command(&self) -> Command {
        Command::Stream {
            id: STREAM_ID.to_string(),
            interval: 1,
            command: Box::new(Command::Bx2(self.bx2_options())),
        }
    }

    /// The line.
    pub fn link(&self) -> &Link {
        &self.link
    }

    /// The BX options in use.
    pub fn options(&self) -> u16 {
        self.options
    }

    fn initial_options(&self) -> u16 {
        let mut options = bx::options::TRANSFORMS | bx::options::NOT_NORMALLY_REPORTED;
        let optical = matches!(self.family, Family::Polaris | Family::Vega);
        if optical && self.config.marker_positions {
            options |= MARKER_OPTIONS;
        }
        options
    }

    /// Sends a command and returns the body of its text reply; retries corrupt replies.
    fn command(&mut self, command: &Command, name: &'static str) -> Result<Vec<u8>, SessionError> {
        let mut attempt = 0;
        loop {
            self.link.send(command, &mut self.scratch)?;
            let mut reply = self.link.read_reply(self.config.reply_timeout_ns)?;
            // While a stream runs, its frames come between a command and its answer.
            let mut skipped = 0;
            while reply.stream_id.is_some() && skipped < MAX_STREAMED_BETWEEN {
                skipped += 1;
                reply = self.link.read_reply(self.config.reply_timeout_ns)?;
            }
            match reply::decode_text(reply.bytes) {
                Ok(body) => return Ok(body.to_vec()),
                Err(error @ (ReplyError::BadCrc { .. } | ReplyError::Malformed(_)))
                    if attempt < SETUP_RETRIES =>
                {
                    warn!("{name}: {error}; resending");
                    attempt += 1;
                    self.link.drain(20_000_000, 500_000_000)?;
                }
                Err(error) => {
                    return Err(SessionError::Reply {
                        command: name,
                        error,
                    });
                }
            }
        }
    }

    fn expect_okay(&mut self, command: &Command, name: &'static str) -> Result<(), SessionError> {
        let body = self.command(command, name)?;
        reply::expect_okay(&body).map_err(|error| SessionError::Reply {
            command: name,
            error,
        })
    }

    /// `INIT` at 9600; at the configured rate (a device left there by an earlier session);
    /// after a serial break. Over TCP: `INIT`, twice.
    fn probe(&mut self) -> Result<(), SessionError> {
        let Endpoint::Serial { baud, .. } = &self.config.endpoint else {
            self.link.discard_input();
            for _ in 0..2 {
                if self.try_init(INIT_TIMEOUT_NS)? {
                    return Ok(());
                }
            }
            return Err(SessionError::SilentConnection);
        };
        let configured = baud.bits_per_second();
        for rate in [9600, configured] {
            self.link.set_baud(rate)?;
            self.link.discard_input();
            if self.try_init(INIT_TIMEOUT_NS)? {
                return Ok(());
            }
        }
        self.link.set_baud(9600)?;
        self.link.discard_input();
        if self.link.send_break(Duration::from_millis(250)) {
            match self.link.read_reply(RESET_TIMEOUT_NS) {
                Ok(reply) if matches!(reply::decode_text(reply.bytes), Err(ReplyError::Reset)) => {
                    if self.try_init(INIT_TIMEOUT_NS)? {
                        return Ok(());
                    }
                }
                Ok(_) | Err(LinkError::Timeout { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        Err(SessionError::Silent(configured))
    }

    fn try_init(&mut self, timeout_ns: u64) -> Result<bool, SessionError> {
        self.link.send(&Command::Init, &mut self.scratch)?;
        match self.link.read_reply(timeout_ns) {
            Ok(RawReply { bytes, .. }) => {
                match reply::decode_text(bytes) {
                    Ok(body) => Ok(reply::expect_okay(body).is_ok()),
                    // A reset device answers RESET first, then INIT works.
                    Err(ReplyError::Reset) => {
                        self.link.send(&Command::Init, &mut self.scratch)?;
                        let again = self.link.read_reply(timeout_ns)?;
                        Ok(reply::decode_text(again.bytes)
                            .is_ok_and(|b| reply::expect_okay(b).is_ok()))
                    }
                    Err(_) => {
                        self.link.drain(10_000_000, 200_000_000)?;
                        Ok(false)
                    }
                }
            }
            Err(LinkError::Timeout { .. }) => {
                self.link.drain(10_000_000, 200_000_000)?;
                Ok(false)
            }
            Err(e) => Err(e.into()),
        }
    }

    /// `COMM` to the configured rate (serial lines only: a TCP connection has none, and a
    /// device behind a serial-to-Ethernet adapter must stay at the adapter's rate).
    fn negotiate_rate(&mut self) -> Result<(), SessionError> {
        let Endpoint::Serial { baud: target, .. } = self.config.endpoint else {
            return Ok(());
        };
        // The configuration only allows rates the host can set; never ask for another.
        debug_assert!(target.host_settable());
        self.expect_okay(&Command::Comm(CommSettings::eight_n_one(target)), "COMM")?;
        std::thread::sleep(COMM_SETTLE);
        self.link.set_baud(target.bits_per_second())?;
        self.link.discard_input();
        Ok(())
    }

    fn identify(&mut self) -> Result<(), SessionError> {
        let body = self.command(&Command::Ver(0), "VER")?;
        let version = reply::parse_version(&body).map_err(|error| SessionError::Reply {
            command: "VER",
            error,
        })?;
        let matches = match self.config.kind {
            DeviceKind::Optical => matches!(version.family, Family::Polaris | Family::Vega),
            DeviceKind::Em => version.family == Family::Aurora,
            DeviceKind::Ultrasound | DeviceKind::Imu => false,
        };
        if !matches {
            return Err(SessionError::WrongDevice {
                found: version.family,
                expected: self.config.kind,
            });
        }
        self.family = version.family;
        info!(
            version = version.text.lines().next().unwrap_or(""),
            "device identified"
        );
        if matches!(self.config.reply, NdiReply::Bx2 | NdiReply::Stream) {
            self.mode = match self.api_revision() {
                Ok(revision) if revision.has_bx2() => self.config.reply,
                found => {
                    warn!(
                        revision = ?found,
                        "the device's API revision has no BX2 (G.003 and later do): polling BX"
                    );
                    NdiReply::Bx
                }
            };
        }
        Ok(())
    }

    /// `APIREV`: the device's API revision.
    fn api_revision(&mut self) -> Result<ApiRevision, SessionError> {
        let body = self.command(&Command::Apirev, "APIREV")?;
        reply::parse_api_revision(&body).map_err(|error| SessionError::Reply {
            command: "APIREV",
            error,
        })
    }

    /// `PHRQ` a handle for every passive tool and upload its definition.
    fn load_passive_tools(&mut self) -> Result<(), SessionError> {
        for index in 0..self.config.tools.len() {
            let Some(definition) = self.config.tools[index].definition.clone() else {
                continue;
            };
            let body = self.command(&Command::Phrq, "PHRQ")?;
            let handle = reply::parse_handle(&body).map_err(|error| SessionError::Reply {
                command: "PHRQ",
                error,
            })?;
            for chunk in definition.upload(handle) {
                self.expect_okay(&chunk, "PVWR")?;
            }
            self.handles.push(Assigned {
                handle,
                tool: Some(index),
            });
        }
        Ok(())
    }

    /// `PINIT` and `PENA` every occupied handle that is not initialized, and name the wired
    /// ones: wired tools of the deployment in order, to handles in ascending order.
    fn enable_new_handles(&mut self) -> Result<usize, SessionError> {
        let body = self.command(&Command::Phsr(phsr_option::NOT_INITIALIZED), "PHSR")?;
        let mut entries = reply::parse_phsr(&body).map_err(|error| SessionError::Reply {
            command: "PHSR",
            error,
        })?;
        entries.sort_by_key(|e| e.handle);
        let mut added = 0;
        for entry in entries {
            self.expect_okay(&Command::Pinit(entry.handle), "PINIT")?;
            self.expect_okay(
                &Command::Pena(entry.handle, TrackingPriority::Dynamic),
                "PENA",
            )?;
            if self.handles.iter().any(|a| a.handle == entry.handle) {
                continue;
            }
            let tool = (0..self.config.tools.len()).find(|&t| {
                self.config.tools[t].definition.is_none()
                    && self.handles.iter().all(|a| a.tool != Some(t))
            });
            match tool {
                Some(t) => info!(
                    handle = format_args!("{:02X}", entry.handle),
                    tool = self.config.tools[t].name,
                    "wired tool"
                ),
                None => warn!(
                    handle = format_args!("{:02X}", entry.handle),
                    "a tool the deployment does not name; its data is not published"
                ),
            }
            self.handles.push(Assigned {
                handle: entry.handle,
                tool,
            });
            added += 1;
        }
        Ok(added)
    }

    /// Whether `handle`'s tool was refused ([`Session::refused`]).
    pub fn is_refused(&self, handle: u8) -> bool {
        self.refused.iter().any(|(h, _)| *h == handle)
    }

    /// `PHINF` for every handle of a tool that names its serial or port location, once:
    /// a handle whose tool says otherwise is refused.
    fn verify_identities(&mut self) -> Result<(), SessionError> {
        use posebus_ndi_capi::command::phinf_option;
        for k in 0..self.handles.len() {
            let Assigned { handle, tool } = self.handles[k];
            let Some(t) = tool else { continue };
            let identity = self.config.tools[t].identity.clone();
            if !identity.is_required() || self.verified.contains(&handle) {
                continue;
            }
            let mut options = 0;
            if identity.serial.is_some() {
                options |= phinf_option::TOOL_INFO;
            }
            if identity.port_location.is_some() {
                options |= phinf_option::PORT_LOCATION;
            }
            let body = self.command(&Command::Phinf(handle, options), "PHINF")?;
            let info = reply::parse_phinf(&body, options).map_err(|error| SessionError::Reply {
                command: "PHINF",
                error,
            })?;
            self.verified.push(handle);
            let name = &self.config.tools[t].name;
            // Short, for the health channel's 96 characters: "01 has 3A11F00D, pointer is
            // 3A11F00C".
            let why = match info {
                None => Some(format!("{handle:02X} has no tool, {name} expected")),
                Some(info) => {
                    let serial = identity
                        .serial
                        .as_ref()
                        .filter(|s| !s.eq_ignore_ascii_case(&info.serial))
                        .map(|s| format!("{handle:02X} has {}, {name} is {s}", info.serial));
                    let location = identity
                        .port_location
                        .as_ref()
                        .filter(|l| **l != info.port_location)
                        .map(|l| {
                            format!("{handle:02X} at {:?}, {name} at {l:?}", info.port_location)
                        });
                    serial.or(location)
                }
            };
            match why {
                Some(why) => {
                    warn!(
                        "refusing port handle {why} (serial number or port location, PHINF): a swapped cable? Its data is not published"
                    );
                    self.refused.push((handle, why));
                }
                None => info!(
                    handle = format_args!("{handle:02X}"),
                    tool = name,
                    "tool identity confirmed"
                ),
            }
        }
        Ok(())
    }

    /// A port became occupied while tracking: stop, set up the new handles, resume.
    fn redetect(&mut self) -> Result<(), SessionError> {
        self.expect_okay(&Command::Tstop, "TSTOP")?;
        let added = self.enable_new_handles()?;
        self.verify_identities()?;
        self.expect_okay(
            &Command::Tstart {
                reset_frame_counter: false,
            },
            "TSTART",
        )?;
        self.redetections += added as u64;
        info!(added, "re-detected wired tools");
        Ok(())
    }

    /// One tracking round trip.
    ///
    /// # Errors
    /// Recoverable [`SessionError::Reply`] for a corrupt or refused reply (the line is
    /// drained so the next reply starts clean); [`SessionError::Link`] when the line is lost
    /// or the device does not answer.
    /// Allocation-free while no port becomes occupied (that re-initializes handles).
    pub fn poll(&mut self) -> Result<Polled, SessionError> {
        let name = match self.mode {
            NdiReply::Bx => {
                self.link
                    .send(&Command::Bx(self.options), &mut self.scratch)?;
                "BX"
            }
            NdiReply::Tx => {
                let options = tx::options::TRANSFORMS | tx::options::NOT_NORMALLY_REPORTED;
                self.link.send(&Command::Tx(options), &mut self.scratch)?;
                "TX"
            }
            NdiReply::Bx2 => {
                self.link
                    .send(&Command::Bx2(self.bx2_options()), &mut self.scratch)?;
                "BX2"
            }
            // The device sends every frame unasked.
            NdiReply::Stream => "STREAM",
        };
        let (decoded, t_last_byte_ns, len) =
            match self.link.read_reply(self.config.reply_timeout_ns) {
                Ok(raw) => {
                    let decoded = match (self.mode, raw.binary, raw.stream_id) {
                        (NdiReply::Stream, _, None) => match reply::decode_text(raw.bytes) {
                            Err(error) => Err(error),
                            Ok(_) => Err(ReplyError::Malformed("a reply the stream did not send")),
                        },
                        (NdiReply::Stream, _, Some(id)) if id != STREAM_ID.as_bytes() => {
                            Err(ReplyError::Malformed("a reply of another stream"))
                        }
                        (NdiReply::Bx2 | NdiReply::Stream, true, _) => {
                            self.last = Last::Bx2;
                            bx2::decode_into(raw.bytes, &mut self.bx2).map(|()| {
                                for (frame, bx) in self.bx2.frames().iter().zip(&mut self.frames) {
                                    frame.as_bx(bx);
                                }
                            })
                        }
                        (NdiReply::Bx, true, _) => {
                            self.last = Last::Bx;
                            bx::decode_into(raw.bytes, self.options, &mut self.bx)
                        }
                        (NdiReply::Tx, false, _) => {
                            self.last = Last::Tx;
                            reply::decode_text(raw.bytes)
                                .and_then(|body| tx::decode_into(body, &mut self.tx))
                        }
                        // A text answer to a binary command is an error reply (or garbage).
                        (NdiReply::Bx | NdiReply::Bx2, false, _) => reply::decode_text(raw.bytes)
                            .and(Err(ReplyError::Malformed("text reply to a binary command"))),
                        (NdiReply::Tx, true, _) => Err(ReplyError::Malformed("binary reply to TX")),
                        // The stream's own text: an error it reports each frame.
                        (NdiReply::Stream, false, Some(_)) => reply::decode_text(raw.bytes)
                            .and(Err(ReplyError::Malformed("text in the stream"))),
                    };
                    (decoded, raw.t_last_byte_ns, raw.bytes.len())
                }
                Err(LinkError::Timeout {
                    timeout_ms,
                    received,
                }) if received > 0 => {
                    // A reply that stopped short: drop what came, the next poll starts clean.
                    self.link.drain(10_000_000, 200_000_000)?;
                    warn!(timeout_ms, "truncated reply");
                    return Err(SessionError::Reply {
                        command: name,
                        error: ReplyError::TooShort(received),
                    });
                }
                Err(e) => return Err(e.into()),
            };
        match decoded {
            Ok(()) => {}
            Err(ReplyError::Device(code))
                if self.mode == NdiReply::Bx && self.options & MARKER_OPTIONS != 0 =>
            {
                // Firmware that refuses the marker options: fall back to transforms only.
                warn!(
                    code = format_args!("{code:02X}"),
                    "the device refuses BX:{:04X}; polling transforms only", self.options
                );
                self.options = bx::options::TRANSFORMS | bx::options::NOT_NORMALLY_REPORTED;
                return Err(SessionError::Reply {
                    command: name,
                    error: ReplyError::Device(code),
                });
            }
            Err(error) => {
                self.link.drain(10_000_000, 200_000_000)?;
                return Err(SessionError::Reply {
                    command: name,
                    error,
                });
            }
        }
        let occupied = (0..self.frame_count())
            .any(|i| self.frame(i).system_status() & system_status::PORT_OCCUPIED != 0);
        if occupied {
            self.redetect()?;
        }
        Ok(Polled {
            t_last_byte_ns,
            len,
        })
    }

    /// Frames in the newest tracking reply: one for BX and TX, one per frame type (or
    /// none, when the device had no new frame) for BX2.
    pub fn frame_count(&self) -> usize {
        match self.last {
            Last::Bx | Last::Tx => 1,
            Last::Bx2 => self.bx2.frames().len(),
        }
    }

    /// Frame `index` (below [`frame_count`](Self::frame_count)) of the newest reply.
    pub fn frame(&self, index: usize) -> Tracking<'_> {
        match self.last {
            Last::Bx => Tracking::Bx(&self.bx),
            Last::Tx => Tracking::Tx(&self.tx),
            Last::Bx2 => Tracking::Bx(&self.frames[index]),
        }
    }

    /// The device's own time of frame `index` of the newest reply (BX2), ns since 1970.
    pub fn frame_device_time_ns(&self, index: usize) -> Option<u64> {
        match self.last {
            Last::Bx2 => self.bx2.frames().get(index).map(bx2::Frame::device_time_ns),
            Last::Bx | Last::Tx => None,
        }
    }

    /// Stops tracking (best effort: the session is ending).
    pub fn stop(&mut self) {
        if self.mode == NdiReply::Stream
            && let Err(e) = self.expect_okay(&Command::Ustream(STREAM_ID.to_string()), "USTREAM")
        {
            warn!("USTREAM: {e}");
        }
        if let Err(e) = self.expect_okay(&Command::Tstop, "TSTOP") {
            warn!("TSTOP: {e}");
        }
    }
}
