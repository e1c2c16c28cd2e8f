//! The emulated NDI device: its command interpreter, port handles, frame counter and
//! tracking replies, driven by the scene. No I/O: the runner ([`super::run`]) moves bytes.

use posebus_config::{Deployment, NdiModel};
use posebus_math::geometry::parts_from_isometry;
use posebus_ndi_capi::bx::{self, MarkerInfo, MarkerPositions};
use posebus_ndi_capi::command::{Command, CommandError, TrackingPriority, phsr_option};
use posebus_ndi_capi::reply::{self, PhsrEntry};
use posebus_ndi_capi::rom::{RomImage, ToolDefinition};
use posebus_ndi_capi::tx::{self, TxHandle, TxStatus};
use posebus_ndi_capi::{
    Baud, BxHandle, BxReply, HandleStatus, MAX_TOOL_MARKERS, Transform, port_status, system_status,
};

use super::EmulatorOptions;
use posebus_scene::{Scene, ToolMarkers};

/// CAPI error codes the emulator answers with.
mod error_code {
    /// The command is not valid in the current mode (e.g. `BX` before `TSTART`).
    pub const INVALID_MODE: u8 = 0x0C;
    /// The port handle does not exist or is not in the state the command needs.
    pub const INVALID_HANDLE: u8 = 0x0A;
    /// No port handle is free.
    pub const NO_HANDLE_LEFT: u8 = 0x0D;
    /// The reply option is not supported by this model.
    pub const INVALID_REPLY_OPTION: u8 = 0x06;
    /// The tool definition is unusable (nothing written).
    pub const BAD_TOOL_DEFINITION: u8 = 0x13;
}

/// Where a port handle's tool comes from.
#[derive(Clone)]
enum Source {
    /// A wired tool (active optical tool, Aurora coil) on a physical port.
    Wired,
    /// A wireless (passive) tool: its definition is uploaded with `PVWR`.
    Passive(RomImage),
}

#[derive(Clone)]
struct Port {
    handle: u8,
    source: Source,
    /// Index of the scene tool it tracks (`None`: a definition of no tool in the scene).
    tool: Option<usize>,
    occupied: bool,
    initialized: bool,
    enabled: bool,
}

impl Port {
    fn status(&self) -> u32 {
        let mut status = 0;
        if self.occupied {
            status |= port_status::OCCUPIED;
        }
        if self.initialized {
            status |= port_status::INITIALIZED;
        }
        if self.enabled {
            status |= port_status::ENABLED;
        }
        status
    }
}

/// A wired tool that is plugged in at some time after start.
#[derive(Debug, Clone, Copy)]
pub struct LatePlug {
    /// Scene tool index.
    pub tool: usize,
    /// When, ns since the emulator started.
    pub at_ns: u64,
}

/// What the device sends back for one command.
#[derive(Debug)]
pub struct Response {
    /// The reply bytes.
    pub bytes: Vec<u8>,
    /// Switch the line to this rate once the reply is sent (after `COMM`).
    pub switch_to: Option<Baud>,
}

/// One emulated device.
pub struct EmulatedDevice {
    model: NdiModel,
    /// Index of the device in [`Scene::devices`].
    scene_device: usize,
    /// The rate the device's serial line is at.
    pub line: Baud,
    tracking: bool,
    period_ns: f64,
    latency_ns: u64,
    /// Host time of frame 0, ns.
    origin_ns: u64,
    /// Scene time zero, ns (host clock).
    scene_t0_ns: u64,
    frame_start: u32,
    ports: Vec<Port>,
    late: Vec<LatePlug>,
    /// Tools of the scene this device can see, and their definitions (passive tools).
    tools: Vec<(usize, Option<ToolDefinition>)>,
    pending_status: u16,
    /// The scene measured for the newest frame polled.
    cache: Option<MeasuredFrame>,
    /// Commands answered, errors answered.
    pub counters: DeviceCounters,
}

/// The scene as the device measured it in one frame.
#[derive(Debug)]
struct MeasuredFrame {
    index: u64,
    /// Optical devices: the markers of each tool in view.
    optical: Vec<ToolMarkers>,
    /// Aurora: each coil in the field (scene tool index, transform with its RMS error).
    coils: Vec<(usize, posebus_ndi_capi::Transform)>,
}

/// What the device did, for the emulator's log.
#[derive(Debug, Default, Clone, Copy)]
pub struct DeviceCounters {
    /// Commands answered.
    pub commands: u64,
    /// Commands answered with `ERRORxx`.
    pub errors: u64,
    /// Tracking replies sent.
    pub tracking_replies: u64,
}

impl EmulatedDevice {
    /// A device at power-on (9600 baud, not tracking) playing `options.model` for scene
    /// device `scene_device`. Its frame counter starts at `options.frame_start` at `now_ns`.
    ///
    /// # Errors
    /// When a tool definition file of the deployment cannot be read.
    pub fn new(
        options: &EmulatorOptions,
        deployment: &Deployment,
        scene: &Scene,
        scene_device: usize,
        now_ns: u64,
        late: Vec<LatePlug>,
    ) -> anyhow::Result<Self> {
        let model = options.model;
        let device = &scene.devices[scene_device];
        let mut tools = Vec::new();
        for (index, tool) in scene.tools.iter().enumerate() {
            let seen = match model {
                NdiModel::Aurora => tool.em.as_ref().is_some_and(|(d, _)| *d == device.name),
                NdiModel::Polaris | NdiModel::Vega | NdiModel::VegaXt | NdiModel::Lyra => {
                    tool.optical_device == device.name
                }
            };
            if !seen {
                continue;
            }
            let definition = match deployment.tools[index].rom.as_ref() {
                Some(path) if model != NdiModel::Aurora => {
                    let bytes = std::fs::read(path)
                        .map_err(|e| anyhow::anyhow!("tool definition {}: {e}", path.display()))?;
                    Some(ToolDefinition::new(&bytes)?)
                }
                _ => None,
            };
            tools.push((index, definition));
        }
        let mut emulated = Self {
            model,
            scene_device,
            line: Baud::B9600,
            tracking: false,
            period_ns: device.frame_period_ns(),
            latency_ns: device.latency_ns,
            origin_ns: now_ns,
            scene_t0_ns: options.scene_t0_ns,
            frame_start: options.frame_start,
            ports: Vec::new(),
            late,
            tools,
            pending_status: 0,
            cache: None,
            counters: DeviceCounters::default(),
        };
        emulated.power_on(now_ns);
        Ok(emulated)
    }

    /// Handles of the wired tools present from the start; passive tools get theirs from
    /// `PHRQ`.
    fn power_on(&mut self, now_ns: u64) {
        self.ports.clear();
        self.tracking = false;
        let wired: Vec<usize> = self
            .tools
            .iter()
            .filter(|(_, definition)| definition.is_none())
            .map(|(tool, _)| *tool)
            .collect();
        for tool in wired {
            let plugged_late = self.late.iter().any(|l| l.tool == tool);
            if !plugged_late {
                self.add_wired(tool);
            }
        }
        self.plug_due(now_ns);
    }

    fn first_handle(&self) -> u8 {
        match self.model {
            NdiModel::Aurora => 0x0A,
            NdiModel::Polaris | NdiModel::Vega | NdiModel::VegaXt | NdiModel::Lyra => 0x01,
        }
    }

    fn free_handle(&self) -> Option<u8> {
        (self.first_handle()..=0xFE).find(|h| self.ports.iter().all(|p| p.handle != *h))
    }

    fn add_wired(&mut self, tool: usize) {
        if let Some(handle) = self.free_handle() {
            self.ports.push(Port {
                handle,
                source: Source::Wired,
                tool: Some(tool),
                occupied: true,
                initialized: false,
                enabled: false,
            });
        }
    }

    /// Plugs in the wired tools whose time has come (reported in the system status).
    fn plug_due(&mut self, now_ns: u64) {
        let since_start = now_ns.saturating_sub(self.origin_ns);
        let due: Vec<LatePlug> = self
            .late
            .iter()
            .copied()
            .filter(|l| l.at_ns <= since_start)
            .collect();
        if due.is_empty() {
            return;
        }
        self.late.retain(|l| l.at_ns > since_start);
        for plug in due {
            self.add_wired(plug.tool);
            self.pending_status |= system_status::PORT_OCCUPIED;
        }
    }

    /// Answers one command line (`\r` included) received at `now_ns`.
    pub fn respond(&mut self, scene: &mut Scene, line: &[u8], now_ns: u64) -> Response {
        self.plug_due(now_ns);
        self.counters.commands += 1;
        let command = match Command::parse(line) {
            Ok(command) => command,
            Err(e) => return self.error(device_code(&e)),
        };
        let mut switch_to = None;
        let body: Result<Vec<u8>, u8> = match command {
            Command::Init => {
                self.tracking = false;
                for port in &mut self.ports {
                    port.initialized = false;
                    port.enabled = false;
                }
                Ok(b"OKAY".to_vec())
            }
            Command::Comm(settings) => {
                switch_to = Some(settings.baud);
                Ok(b"OKAY".to_vec())
            }
            Command::Ver(_) => Ok(self.version().into_bytes()),
            Command::Phrq => self.phrq(),
            Command::Pvwr {
                handle,
                address,
                data,
            } => self.setup(|device| {
                let port = device.port_mut(handle)?;
                match &mut port.source {
                    Source::Passive(image) => image
                        .write(address, &data)
                        .map_err(|_| error_code::INVALID_REPLY_OPTION)?,
                    Source::Wired => return Err(error_code::INVALID_HANDLE),
                }
                Ok(b"OKAY".to_vec())
            }),
            Command::Phf(handle) => {
                let before = self.ports.len();
                self.ports
                    .retain(|p| p.handle != handle || matches!(p.source, Source::Wired));
                if self.ports.len() < before {
                    Ok(b"OKAY".to_vec())
                } else {
                    Err(error_code::INVALID_HANDLE)
                }
            }
            Command::Phsr(option) => Ok(self.phsr(option)),
            Command::Pinit(handle) => self.setup(|device| device.pinit(handle)),
            Command::Pena(handle, priority) => self.setup(|device| {
                let _ = priority == TrackingPriority::Dynamic;
                let port = device.port_mut(handle)?;
                if !port.initialized {
                    return Err(error_code::INVALID_HANDLE);
                }
                port.enabled = true;
                Ok(b"OKAY".to_vec())
            }),
            Command::Tstart {
                reset_frame_counter,
            } => {
                if reset_frame_counter {
                    self.origin_ns = now_ns;
                    self.frame_start = 0;
                    self.cache = None;
                }
                self.tracking = true;
                Ok(b"OKAY".to_vec())
            }
            Command::Tstop => {
                self.tracking = false;
                Ok(b"OKAY".to_vec())
            }
            Command::Beep(_) => Ok(b"1".to_vec()),
            Command::Bx(options) => {
                if !self.tracking {
                    Err(error_code::INVALID_MODE)
                } else if !self.supports(options) {
                    Err(error_code::INVALID_REPLY_OPTION)
                } else {
                    let reply = self.bx(scene, options, now_ns);
                    self.counters.tracking_replies += 1;
                    let mut bytes = Vec::with_capacity(256);
                    bx::encode(&reply, options, &mut bytes);
                    return Response {
                        bytes,
                        switch_to: None,
                    };
                }
            }
            Command::Tx(options) => {
                if !self.tracking {
                    Err(error_code::INVALID_MODE)
                } else {
                    self.counters.tracking_replies += 1;
                    Ok(tx::encode(&self.tx(scene, options, now_ns)))
                }
            }
        };
        match body {
            Ok(body) => {
                let mut bytes = Vec::with_capacity(body.len() + 5);
                reply::encode_text(&body, &mut bytes);
                Response { bytes, switch_to }
            }
            Err(code) => self.error(code),
        }
    }

    fn error(&mut self, code: u8) -> Response {
        self.counters.errors += 1;
        let mut bytes = Vec::new();
        reply::encode_text(format!("ERROR{code:02X}").as_bytes(), &mut bytes);
        Response {
            bytes,
            switch_to: None,
        }
    }

    /// Commands that configure tools are refused while tracking.
    fn setup(
        &mut self,
        command: impl FnOnce(&mut Self) -> Result<Vec<u8>, u8>,
    ) -> Result<Vec<u8>, u8> {
        if self.tracking {
            Err(error_code::INVALID_MODE)
        } else {
            command(self)
        }
    }

    fn port_mut(&mut self, handle: u8) -> Result<&mut Port, u8> {
        self.ports
            .iter_mut()
            .find(|p| p.handle == handle)
            .ok_or(error_code::INVALID_HANDLE)
    }

    fn supports(&self, options: u16) -> bool {
        let optical_only = bx::options::TOOL_AND_MARKER_INFO
            | bx::options::MARKER_POSITIONS
            | bx::options::PASSIVE_STRAY
            | bx::options::SINGLE_STRAY;
        self.model != NdiModel::Aurora || options & optical_only == 0
    }

    fn version(&self) -> String {
        let name = match self.model {
            NdiModel::Polaris => "Polaris Spectra",
            NdiModel::Vega => "Polaris Vega",
            NdiModel::VegaXt => "Polaris Vega XT",
            NdiModel::Lyra => "Polaris Lyra",
            NdiModel::Aurora => "Aurora",
        };
        format!(
            "{name} Control Firmware\nposebus emulated device (posebus-sim ndi)\nFreeze Tag: {name} Rev 000.001\n"
        )
    }

    fn phrq(&mut self) -> Result<Vec<u8>, u8> {
        if self.tracking {
            return Err(error_code::INVALID_MODE);
        }
        if self.model == NdiModel::Aurora {
            return Err(error_code::INVALID_HANDLE);
        }
        let handle = self.free_handle().ok_or(error_code::NO_HANDLE_LEFT)?;
        self.ports.push(Port {
            handle,
            source: Source::Passive(RomImage::default()),
            tool: None,
            occupied: true,
            initialized: false,
            enabled: false,
        });
        Ok(format!("{handle:02X}").into_bytes())
    }

    fn pinit(&mut self, handle: u8) -> Result<Vec<u8>, u8> {
        let tools = &self.tools;
        let port = self
            .ports
            .iter_mut()
            .find(|p| p.handle == handle)
            .ok_or(error_code::INVALID_HANDLE)?;
        if !port.occupied {
            return Err(error_code::INVALID_HANDLE);
        }
        if let Source::Passive(image) = &port.source {
            if !image.is_written() {
                return Err(error_code::BAD_TOOL_DEFINITION);
            }
            // The device recognizes the tool by its definition.
            port.tool = tools
                .iter()
                .find(|(_, definition)| {
                    definition
                        .as_ref()
                        .is_some_and(|d| d.padded() == image.bytes())
                })
                .map(|(tool, _)| *tool);
        }
        port.initialized = true;
        Ok(b"OKAY".to_vec())
    }

    fn phsr(&self, option: u8) -> Vec<u8> {
        let entries: Vec<PhsrEntry> = self
            .ports
            .iter()
            .filter(|p| match option {
                phsr_option::NOT_INITIALIZED => p.occupied && !p.initialized,
                phsr_option::NOT_ENABLED => p.initialized && !p.enabled,
                phsr_option::ENABLED => p.enabled,
                phsr_option::TO_FREE => false,
                _ => true,
            })
            .map(|p| PhsrEntry {
                handle: p.handle,
                status: p.status() as u16,
            })
            .collect();
        reply::encode_phsr(&entries)
    }

    /// The newest frame available at `now_ns`: its unwrapped index and host time.
    fn current_frame(&self, now_ns: u64) -> (u64, u64) {
        let since = now_ns.saturating_sub(self.origin_ns + self.latency_ns) as f64;
        let index = (since / self.period_ns).floor() as u64;
        let at = self.origin_ns + (index as f64 * self.period_ns).round() as u64;
        (index, at)
    }

    /// Jumps the frame counter forward by `seconds` of frames (no time passes); returns by
    /// how many frames.
    pub fn jump_frames(&mut self, seconds: f64) -> u32 {
        let frames = (seconds * 1e9 / self.period_ns).round() as u32;
        self.frame_start = self.frame_start.wrapping_add(frames);
        self.cache = None;
        frames
    }

    fn frame_number(&self, index: u64) -> u32 {
        // The device's 32-bit counter wraps.
        self.frame_start.wrapping_add(index as u32)
    }

    /// Measures the scene for the current frame once; repeated polls of one frame get the
    /// same data.
    fn measure(&mut self, scene: &mut Scene, now_ns: u64) -> u64 {
        let (index, at_ns) = self.current_frame(now_ns);
        if self
            .cache
            .as_ref()
            .is_some_and(|frame| frame.index == index)
        {
            return index;
        }
        let t_s = at_ns.saturating_sub(self.scene_t0_ns) as f64 * 1e-9;
        let mut optical = Vec::new();
        let mut coils = Vec::new();
        match self.model {
            NdiModel::Aurora => scene.measure_em(self.scene_device, t_s, |c| {
                let (position, orientation) = parts_from_isometry(&c.tracker_from_sensor);
                coils.push((c.tool, to_transform(position, orientation, c.error_rms_mm)));
            }),
            NdiModel::Polaris | NdiModel::Vega | NdiModel::VegaXt | NdiModel::Lyra => {
                scene.measure_optical(self.scene_device, t_s, |m| optical.push(m));
            }
        }
        self.cache = Some(MeasuredFrame {
            index,
            optical,
            coils,
        });
        index
    }

    fn bx(&mut self, scene: &mut Scene, options: u16, now_ns: u64) -> BxReply {
        let index = self.measure(scene, now_ns);
        let frame = self.frame_number(index);
        let MeasuredFrame { optical, coils, .. } = self.cache.as_ref().expect("measured");
        let mut reply = BxReply {
            system_status: std::mem::take(&mut self.pending_status),
            ..BxReply::default()
        };
        for port in &self.ports {
            if !port.enabled {
                // Initialized or occupied handles that are not enabled are reported
                // disabled only when asked for those not normally reported.
                if options & bx::options::NOT_NORMALLY_REPORTED != 0 && port.occupied {
                    reply
                        .handles
                        .push(BxHandle::new(port.handle, HandleStatus::Disabled));
                }
                continue;
            }
            let mut handle = BxHandle::new(port.handle, HandleStatus::Missing);
            handle.port_status = port.status();
            handle.frame_number = frame;
            match self.model {
                NdiModel::Aurora => {
                    if let Some((_, transform)) =
                        coils.iter().find(|(tool, _)| Some(*tool) == port.tool)
                    {
                        handle.status = HandleStatus::Valid;
                        handle.transform = Some(*transform);
                    } else {
                        handle.port_status |= port_status::OUT_OF_VOLUME;
                    }
                }
                NdiModel::Polaris | NdiModel::Vega | NdiModel::VegaXt | NdiModel::Lyra => {
                    let seen = optical.iter().find(|m| Some(m.tool) == port.tool);
                    fill_optical(&mut handle, seen, options);
                }
            }
            reply.handles.push(handle);
        }
        reply
    }

    fn tx(&mut self, scene: &mut Scene, options: u16, now_ns: u64) -> tx::TxReply {
        // The same measurement as BX, in the text format (transforms only).
        let wanted = bx::options::TRANSFORMS | (options & tx::options::NOT_NORMALLY_REPORTED);
        let reply = self.bx(scene, wanted, now_ns);
        tx::TxReply {
            handles: reply
                .handles
                .iter()
                .map(|h| TxHandle {
                    handle: h.handle,
                    status: match (h.status, h.transform) {
                        (HandleStatus::Valid, Some(t)) => TxStatus::Valid(t),
                        (HandleStatus::Disabled, _) => TxStatus::Disabled,
                        _ => TxStatus::Missing,
                    },
                    port_status: h.port_status,
                    frame_number: h.frame_number,
                })
                .collect(),
            system_status: reply.system_status,
        }
    }
}

fn device_code(error: &CommandError) -> u8 {
    error.device_code()
}

fn to_transform(position: [f64; 3], orientation: [f64; 4], rms_mm: f64) -> Transform {
    Transform {
        quaternion: orientation.map(|q| q as f32),
        translation_mm: position.map(|p| p as f32),
        rms_error_mm: rms_mm as f32,
    }
}

/// A passive/active optical tool's part of the reply: the device's transform when it has
/// one, the per-marker status, and the seen markers' positions in definition order.
fn fill_optical(handle: &mut BxHandle, seen: Option<&ToolMarkers>, options: u16) {
    let Some(m) = seen else {
        handle.port_status |= port_status::OUT_OF_VOLUME;
        if options & bx::options::TOOL_AND_MARKER_INFO != 0 {
            handle.marker_info = Some(MarkerInfo::default());
        }
        if options & bx::options::MARKER_POSITIONS != 0 {
            handle.markers = Some(MarkerPositions::default());
        }
        return;
    };
    if let Some((pose, rms)) = m.device_pose {
        let (position, orientation) = parts_from_isometry(&pose);
        handle.status = HandleStatus::Valid;
        handle.transform = Some(to_transform(position, orientation, rms));
    } else if m.visible == 0 {
        handle.port_status |= port_status::OUT_OF_VOLUME;
    }
    if m.visible != 0 && m.visible.count_ones() < m.marker_count as u32 {
        handle.port_status |= port_status::PARTIALLY_IN_VOLUME;
    }
    let count = m.marker_count.min(MAX_TOOL_MARKERS);
    if options & bx::options::TOOL_AND_MARKER_INFO != 0 {
        let mut info = MarkerInfo::default();
        for (i, status) in info.status.iter_mut().enumerate().take(count) {
            *status = if m.visible & (1 << i) != 0 {
                bx::MARKER_USED
            } else {
                bx::MARKER_MISSING
            };
        }
        handle.marker_info = Some(info);
    }
    if options & bx::options::MARKER_POSITIONS != 0 {
        let mut positions = MarkerPositions::default();
        for i in (0..count).filter(|i| m.visible & (1 << i) != 0) {
            let p = m.markers_mm[i];
            positions.positions_mm[positions.count as usize] = [p.x as f32, p.y as f32, p.z as f32];
            positions.count += 1;
        }
        handle.markers = Some(positions);
    }
}
