//! Checks the raw file and resolves it into a [`Deployment`].
//!
//! Bad values are rejected, never clamped. Each error points at the offending value.

use std::collections::HashSet;
use std::ops::Range;
use std::path::{Path, PathBuf};

use posebus_shm_schema::{MAX_EM_SENSORS, MAX_MARKERS_PER_TOOL, MAX_TOOLS, NAME_LEN};
use toml::Spanned;

use crate::calibration_file::CalibrationFile;
use crate::defaults;
use crate::raw;
use crate::*;

/// The accepted range of a number: `(min, max]`, or `[min, max]` when `min_inclusive`;
/// `rule` says it in words for the error message.
#[derive(Clone, Copy)]
struct Bounds {
    min: f64,
    min_inclusive: bool,
    max: f64,
    rule: &'static str,
}

impl Bounds {
    /// `(min, max]`.
    const fn above(min: f64, max: f64, rule: &'static str) -> Self {
        Self {
            min,
            min_inclusive: false,
            max,
            rule,
        }
    }

    /// `[min, max]`.
    const fn within(min: f64, max: f64, rule: &'static str) -> Self {
        Self {
            min,
            min_inclusive: true,
            max,
            rule,
        }
    }
}

const MARKER_SIGMA_BOUNDS: Bounds = Bounds::above(0.0, 100.0, "positive and at most 100 mm");

struct Checker<'a> {
    text: &'a str,
    origin: &'a str,
}

impl Checker<'_> {
    /// A path given in the file: relative paths are relative to the file's folder.
    /// A path of the display's image or the scene's phantom: beside the file, and for the
    /// embedded default (which has no folder) in the run-time directory.
    fn beside_file_or_runtime(&self, path: &str) -> PathBuf {
        if self.origin == crate::DEFAULT_ORIGIN && Path::new(path).is_relative() {
            runtime_dir().join(path)
        } else {
            self.beside_file(path)
        }
    }

    fn beside_file(&self, path: &str) -> PathBuf {
        let origin = Path::new(self.origin);
        match origin.parent() {
            Some(folder) if origin.is_file() && !folder.as_os_str().is_empty() => folder.join(path),
            _ => PathBuf::from(path),
        }
    }

    fn at(&self, span: Range<usize>, message: impl Into<String>) -> ConfigError {
        let (line, column) = line_column(self.text, span.start);
        ConfigError::At {
            origin: self.origin.to_string(),
            line,
            column,
            message: message.into(),
        }
    }

    fn whole(&self, message: impl Into<String>) -> ConfigError {
        ConfigError::Whole {
            origin: self.origin.to_string(),
            message: message.into(),
        }
    }

    /// A number within `bounds`.
    fn number(&self, value: &Spanned<f64>, key: &str, bounds: Bounds) -> Result<f64, ConfigError> {
        let Bounds {
            min,
            min_inclusive,
            max,
            rule,
        } = bounds;
        let v = *value.get_ref();
        let above = if min_inclusive { v >= min } else { v > min };
        if v.is_finite() && above && v <= max {
            Ok(v)
        } else {
            Err(self.at(value.span(), format!("{key} must be {rule}")))
        }
    }

    fn optional(
        &self,
        value: &Option<Spanned<f64>>,
        default: f64,
        key: &str,
        bounds: Bounds,
    ) -> Result<f64, ConfigError> {
        match value {
            Some(v) => self.number(v, key, bounds),
            None => Ok(default),
        }
    }

    fn name(&self, value: &Spanned<String>, key: &str) -> Result<String, ConfigError> {
        let name = value.get_ref();
        let ok = !name.is_empty()
            && name.len() <= NAME_LEN
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if ok {
            Ok(name.clone())
        } else {
            Err(self.at(
                value.span(),
                format!(
                    "{key} {name:?} must be 1 to {NAME_LEN} characters of a-z, A-Z, 0-9, '-' or '_'"
                ),
            ))
        }
    }

    fn vector3(&self, value: &Spanned<Vec<f64>>, key: &str) -> Result<[f64; 3], ConfigError> {
        match value.get_ref().as_slice() {
            [x, y, z] if [x, y, z].iter().all(|v| v.is_finite()) => Ok([*x, *y, *z]),
            _ => Err(self.at(
                value.span(),
                format!("{key} must be three finite numbers [x, y, z]"),
            )),
        }
    }

    /// One number for every axis or `[x, y, z]`, each within `bounds`.
    fn per_axis(
        &self,
        value: &Spanned<raw::PerAxis>,
        key: &str,
        bounds: Bounds,
    ) -> Result<[f64; 3], ConfigError> {
        let each = match value.get_ref() {
            raw::PerAxis::One(v) => [*v; 3],
            raw::PerAxis::Each(v) => match v.as_slice() {
                [x, y, z] => [*x, *y, *z],
                _ => {
                    return Err(self.at(
                        value.span(),
                        format!("{key} must be one number or three [x, y, z]"),
                    ));
                }
            },
        };
        for v in each {
            self.number(&Spanned::new(value.span(), v), key, bounds)?;
        }
        Ok(each)
    }

    fn pose(&self, value: &raw::Pose, key: &str) -> Result<PoseConfig, ConfigError> {
        let position_mm = self.vector3(&value.position_mm, &format!("{key}.position_mm"))?;
        let q = value.orientation_wxyz.get_ref();
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if q.len() != 4 || !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return Err(self.at(
                value.orientation_wxyz.span(),
                format!("{key}.orientation_wxyz must be a unit quaternion [w, x, y, z]"),
            ));
        }
        Ok(PoseConfig {
            position_mm,
            orientation_wxyz: [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm],
        })
    }

    fn realtime(
        &self,
        value: &Option<raw::Realtime>,
        key: &str,
    ) -> Result<RealtimeRequest, ConfigError> {
        let Some(rt) = value else {
            return Ok(RealtimeRequest::default());
        };
        let cpu = match &rt.cpu {
            Some(cpu) if *cpu.get_ref() >= 0 => Some(*cpu.get_ref() as usize),
            Some(cpu) => {
                return Err(self.at(
                    cpu.span(),
                    format!("{key}.cpu must be a CPU number (0, 1, ...)"),
                ));
            }
            None => None,
        };
        let fifo_priority = match &rt.fifo_priority {
            Some(p) if (1..=99).contains(p.get_ref()) => Some(*p.get_ref() as i32),
            Some(p) => return Err(self.at(p.span(), format!("{key}.fifo_priority must be 1..=99"))),
            None => None,
        };
        let cpu_dma_latency_us = match &rt.cpu_dma_latency_us {
            Some(us) if (0..=1_000_000).contains(us.get_ref()) => Some(*us.get_ref() as u32),
            Some(us) => {
                return Err(self.at(
                    us.span(),
                    format!("{key}.cpu_dma_latency_us must be 0..=1000000"),
                ));
            }
            None => None,
        };
        Ok(RealtimeRequest {
            cpu,
            fifo_priority,
            lock_memory: rt.lock_memory.unwrap_or(false),
            cpu_dma_latency_us,
        })
    }
}

fn unique(
    checker: &Checker,
    seen: &mut HashSet<String>,
    value: &Spanned<String>,
    what: &str,
) -> Result<(), ConfigError> {
    if seen.insert(value.get_ref().clone()) {
        Ok(())
    } else {
        Err(checker.at(
            value.span(),
            format!("{what} {:?} is defined twice", value.get_ref()),
        ))
    }
}

pub(crate) fn resolve(
    file: raw::File,
    text: &str,
    origin: &str,
) -> Result<Deployment, ConfigError> {
    let c = Checker { text, origin };
    let engine = resolve_engine(&c, file.engine.as_ref())?;
    let devices = resolve_devices(&c, &file.devices)?;
    let tools = resolve_tools(&c, &file.tools, &devices)?;
    let scene = match &file.scene {
        Some(scene) => Some(resolve_scene(&c, scene, &tools)?),
        None => None,
    };
    if scene.is_none() && devices.iter().any(|d| matches!(d.driver, Driver::Sim)) {
        return Err(c.whole(
            "a device has driver = \"sim\" but there is no [scene] section describing what it sees",
        ));
    }
    let mut robot_loops = Vec::new();
    let mut names = HashSet::new();
    for (i, raw_loop) in file.robot_loops.iter().enumerate() {
        let key = format!("robot_loops[{i}]");
        let tool = c.name(&raw_loop.tool, &format!("{key}.tool"))?;
        if !tools.iter().any(|t| t.name == tool) {
            return Err(c.at(
                raw_loop.tool.span(),
                format!("{key}.tool {tool:?} is not a tool of this deployment"),
            ));
        }
        let name = match &raw_loop.name {
            Some(name) => {
                unique(&c, &mut names, name, "robot loop")?;
                c.name(name, &format!("{key}.name"))?
            }
            None if file.robot_loops.len() == 1 => "robot-loop".to_string(),
            None => format!("robot-loop-{i}"),
        };
        robot_loops.push(RobotLoop {
            name,
            tool,
            rate_hz: c.optional(
                &raw_loop.rate_hz,
                defaults::ROBOT_LOOP_RATE_HZ,
                &format!("{key}.rate_hz"),
                Bounds::above(0.0, 20_000.0, "positive and at most 20000 Hz"),
            )?,
            phase_ns: (c.optional(
                &raw_loop.phase_us,
                defaults::ROBOT_LOOP_PHASE_US,
                &format!("{key}.phase_us"),
                Bounds::within(0.0, 1e6, "between 0 and 1e6 us"),
            )? * 1e3)
                .round() as u64,
            realtime: c.realtime(&raw_loop.realtime, &format!("{key}.realtime"))?,
            accept_provenance: match &raw_loop.accept {
                None => posebus_shm_schema::provenance::LIVE,
                Some(names) => {
                    let mut bits = 0;
                    for name in names {
                        bits |= posebus_shm_schema::provenance::parse(name.get_ref()).ok_or_else(
                            || {
                                c.at(
                                    name.span(),
                                    format!(
                                        "{key}.accept: {:?} is not a provenance (live, \
                                         emulated, simulated, replay)",
                                        name.get_ref()
                                    ),
                                )
                            },
                        )?;
                    }
                    if bits == 0 {
                        return Err(c.at(
                            raw_loop.tool.span(),
                            format!("{key}.accept is empty: the loop would act on nothing"),
                        ));
                    }
                    bits
                }
            },
        });
    }
    let igtl = match &file.igtl {
        None => None,
        Some(raw) => Some(IgtlServer {
            bind: raw
                .bind
                .as_ref()
                .map_or_else(|| defaults::IGTL_BIND.to_string(), |b| b.get_ref().clone()),
            port: match &raw.port {
                None => defaults::IGTL_PORT,
                Some(p) => u16::try_from(*p.get_ref())
                    .ok()
                    .filter(|p| *p > 0)
                    .ok_or_else(|| c.at(p.span(), "igtl.port must be between 1 and 65535"))?,
            },
            rate_hz: c.optional(
                &raw.rate_hz,
                defaults::IGTL_RATE_HZ,
                "igtl.rate_hz",
                Bounds::above(0.0, 1000.0, "positive and at most 1000 Hz"),
            )?,
            max_clients: match &raw.max_clients {
                None => defaults::IGTL_MAX_CLIENTS,
                Some(n) => u32::try_from(*n.get_ref())
                    .ok()
                    .filter(|n| (1..=1024).contains(n))
                    .ok_or_else(|| c.at(n.span(), "igtl.max_clients must be between 1 and 1024"))?,
            },
        }),
    };
    let bridge = match &file.bridge {
        Some(raw) => Some(resolve_bridge(&c, raw)?),
        None => None,
    };
    let display = match &file.display {
        Some(raw) => Some(resolve_display(&c, raw)?),
        None => None,
    };
    let monitor = match &file.monitor {
        None => None,
        Some(raw) => Some(LatencyMonitor {
            enabled: raw.enabled.unwrap_or(true),
            report_dir: match &raw.report_dir {
                None => crate::runtime_dir().join("monitor"),
                Some(d) if d.get_ref().trim().is_empty() => {
                    return Err(c.at(d.span(), "monitor.report_dir must not be empty"));
                }
                Some(d) => c.beside_file(d.get_ref()),
            },
        }),
    };
    let recorder = match &file.recorder {
        None => None,
        Some(raw) => Some(resolve_recorder(&c, raw)?),
    };
    let supervision = match &file.supervision {
        None => Supervision::default(),
        Some(raw) => resolve_supervision(&c, raw)?,
    };
    Ok(Deployment {
        origin: origin.to_string(),
        engine,
        devices,
        tools,
        scene,
        robot_loops,
        igtl,
        bridge,
        display,
        monitor,
        recorder,
        supervision,
    })
}

fn resolve_recorder(c: &Checker, raw: &raw::Recorder) -> Result<Recorder, ConfigError> {
    if raw.dir.get_ref().trim().is_empty() {
        return Err(c.at(raw.dir.span(), "recorder.dir must not be empty"));
    }
    let compression = match &raw.compression {
        None => "zstd".to_string(),
        Some(name) if ["none", "lz4", "zstd"].contains(&name.get_ref().as_str()) => {
            name.get_ref().clone()
        }
        Some(name) => {
            return Err(c.at(
                name.span(),
                "recorder.compression must be \"none\", \"lz4\" or \"zstd\"",
            ));
        }
    };
    let mut services = Vec::new();
    for pattern in raw.services.iter().flatten() {
        if pattern.get_ref().trim().is_empty() {
            return Err(c.at(pattern.span(), "recorder.services: an empty pattern"));
        }
        services.push(pattern.get_ref().clone());
    }
    Ok(Recorder {
        enabled: raw.enabled.unwrap_or(true),
        dir: c.beside_file(raw.dir.get_ref()),
        services,
        compression,
    })
}

/// A Zenoh TCP locator, `tcp/<host>:<port>` (the bridge is built with the TCP transport
/// only).
fn is_tcp_locator(locator: &str) -> bool {
    locator.strip_prefix("tcp/").is_some_and(|address| {
        address
            .rsplit_once(':')
            .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok())
    })
}

fn resolve_bridge(c: &Checker, raw: &raw::Bridge) -> Result<Bridge, ConfigError> {
    // A tool's name rule: one Zenoh key chunk, none of its special characters.
    let name = c.name(&raw.name, "bridge.name")?;
    let mode = match raw.mode.as_ref().map(|m| (m.get_ref().as_str(), m.span())) {
        None | Some(("peer", _)) => BridgeMode::Peer,
        Some(("client", _)) => BridgeMode::Client,
        Some((_, span)) => {
            return Err(c.at(span, "bridge.mode must be \"peer\" or \"client\""));
        }
    };
    let locators = |list: &Option<Vec<Spanned<String>>>, key: &str| {
        let mut out = Vec::new();
        for locator in list.iter().flatten() {
            if !is_tcp_locator(locator.get_ref()) {
                return Err(c.at(
                    locator.span(),
                    format!(
                        "{key}: {:?} is not a TCP locator \"tcp/<host>:<port>\"",
                        locator.get_ref()
                    ),
                ));
            }
            out.push(locator.get_ref().clone());
        }
        Ok(out)
    };
    let listen = match &raw.listen {
        None => vec![defaults::BRIDGE_LISTEN.to_string()],
        Some(_) => locators(&raw.listen, "bridge.listen")?,
    };
    let connect = locators(&raw.connect, "bridge.connect")?;
    if mode == BridgeMode::Client && connect.is_empty() {
        return Err(c.at(
            raw.name.span(),
            "bridge.mode = \"client\" needs bridge.connect: the router to connect to",
        ));
    }
    let export = match &raw.export {
        None => vec![BridgeExport::Fused],
        Some(list) => {
            let mut out = Vec::new();
            for stream in list {
                let kind = match stream.get_ref().as_str() {
                    "fused" => BridgeExport::Fused,
                    "stats" => BridgeExport::Stats,
                    _ => {
                        return Err(c.at(
                            stream.span(),
                            "bridge.export: the streams are \"fused\" and \"stats\"",
                        ));
                    }
                };
                if !out.contains(&kind) {
                    out.push(kind);
                }
            }
            out
        }
    };
    let mut import = Vec::new();
    for peer in raw.import.iter().flatten() {
        let peer_name = c.name(peer, "bridge.import:")?;
        if peer_name == name {
            return Err(c.at(
                peer.span(),
                "bridge.import names this deployment itself (bridge.name)",
            ));
        }
        if import.contains(&peer_name) {
            return Err(c.at(peer.span(), "bridge.import names a deployment twice"));
        }
        import.push(peer_name);
    }
    Ok(Bridge {
        enabled: raw.enabled.unwrap_or(true),
        name,
        mode,
        listen,
        connect,
        export,
        import,
        clock_exchange_hz: c.optional(
            &raw.clock_exchange_hz,
            defaults::BRIDGE_CLOCK_EXCHANGE_HZ,
            "bridge.clock_exchange_hz",
            Bounds::above(0.0, 1000.0, "positive and at most 1000 Hz"),
        )?,
    })
}

fn resolve_supervision(c: &Checker, s: &raw::Supervision) -> Result<Supervision, ConfigError> {
    let ms = |value: &Option<Spanned<f64>>, default: f64, key: &str| {
        c.optional(
            value,
            default,
            key,
            Bounds::above(0.0, 3_600_000.0, "positive and at most 3600000 ms"),
        )
        .map(defaults::ns_from_ms)
    };
    let restart_backoff_ns = ms(
        &s.restart_backoff_ms,
        defaults::RESTART_BACKOFF_MS,
        "supervision.restart_backoff_ms",
    )?;
    let restart_backoff_max_ns = ms(
        &s.restart_backoff_max_ms,
        defaults::RESTART_BACKOFF_MAX_MS,
        "supervision.restart_backoff_max_ms",
    )?;
    if restart_backoff_max_ns < restart_backoff_ns {
        let span = s
            .restart_backoff_max_ms
            .as_ref()
            .or(s.restart_backoff_ms.as_ref())
            .map_or(0..0, |v| v.span());
        return Err(c.at(
            span,
            "supervision.restart_backoff_max_ms must be at least restart_backoff_ms",
        ));
    }
    let mut stop_on_exit = Vec::new();
    for name in s.stop_on_exit.iter().flatten() {
        stop_on_exit.push(c.name(name, "supervision.stop_on_exit")?);
    }
    Ok(Supervision {
        hung_after_ns: ms(
            &s.hung_after_ms,
            defaults::HUNG_AFTER_MS,
            "supervision.hung_after_ms",
        )?,
        restart_backoff_ns,
        restart_backoff_max_ns,
        stop_on_exit,
    })
}

fn resolve_display(c: &Checker, d: &raw::Display) -> Result<NavigationDisplay, ConfigError> {
    let defaults = NavigationDisplay::default();
    let corner = |value: &Option<Spanned<Vec<f64>>>, key: &str, default: [f64; 3]| match value {
        Some(v) => c.vector3(v, key),
        None => Ok(default),
    };
    let volume_min_mm = corner(
        &d.volume_min_mm,
        "display.volume_min_mm",
        defaults.volume_min_mm,
    )?;
    let volume_max_mm = corner(
        &d.volume_max_mm,
        "display.volume_max_mm",
        defaults.volume_max_mm,
    )?;
    if (0..3).any(|k| volume_max_mm[k] - volume_min_mm[k] < 1.0) {
        let span = d
            .volume_max_mm
            .as_ref()
            .or(d.volume_min_mm.as_ref())
            .map_or(0..0, |v| v.span());
        return Err(c.at(
            span,
            "display.volume_max_mm must exceed display.volume_min_mm by at least 1 mm on every axis",
        ));
    }
    Ok(NavigationDisplay {
        enabled: d.enabled.unwrap_or(true),
        rate_hz: c.optional(
            &d.rate_hz,
            defaults.rate_hz,
            "display.rate_hz",
            Bounds::above(0.0, 240.0, "positive and at most 240 Hz"),
        )?,
        target_mm: match &d.target_mm {
            Some(v) => Some(c.vector3(v, "display.target_mm")?),
            None => None,
        },
        volume_min_mm,
        volume_max_mm,
        trail_s: c.optional(
            &d.trail_s,
            defaults.trail_s,
            "display.trail_s",
            Bounds::within(0.0, 10.0, "between 0 and 10 s"),
        )?,
        image: resolve_display_image(c, d)?,
    })
}

fn resolve_display_image(
    c: &Checker,
    d: &raw::Display,
) -> Result<Option<DisplayImage>, ConfigError> {
    let Some(volume) = &d.image else {
        let stray = (d.registration.as_ref().map(Spanned::span))
            .or(d.window.as_ref().map(Spanned::span))
            .or(d.level.as_ref().map(Spanned::span));
        if let Some(span) = stray {
            return Err(c.at(
                span,
                "display.registration, window and level are for an image: set display.image",
            ));
        }
        return Ok(None);
    };
    let path = |value: &Spanned<String>, key: &str| {
        if value.get_ref().trim().is_empty() {
            Err(c.at(value.span(), format!("{key} must not be empty")))
        } else {
            Ok(c.beside_file_or_runtime(value.get_ref()))
        }
    };
    let registration = d.registration.as_ref().ok_or_else(|| {
        c.at(
            volume.span(),
            "display.image needs display.registration: the registration file placing it on \
             a reference tool (posebus register landmarks --out REG.toml)",
        )
    })?;
    let number = |value: &Option<Spanned<f64>>, key: &str, bounds: Bounds| match value {
        Some(v) => c.number(v, key, bounds).map(Some),
        None => Ok(None),
    };
    Ok(Some(DisplayImage {
        volume: path(volume, "display.image")?,
        registration: path(registration, "display.registration")?,
        window: number(
            &d.window,
            "display.window",
            Bounds::above(0.0, 1e9, "positive"),
        )?,
        level: number(
            &d.level,
            "display.level",
            Bounds::within(-1e9, 1e9, "between -1e9 and 1e9"),
        )?,
    }))
}

fn resolve_engine(c: &Checker, engine: Option<&raw::Engine>) -> Result<Engine, ConfigError> {
    let empty = raw::Engine::default();
    let e = engine.unwrap_or(&empty);
    let rate = c.optional(
        &e.rate_hz,
        defaults::ENGINE_RATE_HZ,
        "engine.rate_hz",
        Bounds::above(0.0, 20_000.0, "positive and at most 20000 Hz"),
    )?;
    let valid_for_ms = c.optional(
        &e.valid_for_ms,
        defaults::VALID_FOR_MS,
        "engine.valid_for_ms",
        Bounds::above(0.0, 60_000.0, "positive and at most 60000 ms"),
    )?;
    let stats_rate = c.optional(
        &e.stats_rate_hz,
        defaults::STATS_RATE_HZ,
        "engine.stats_rate_hz",
        Bounds::above(0.0, 1000.0, "positive and at most 1000 Hz"),
    )?;
    let estimator = e.estimator.unwrap_or(EstimatorKind::Ukf);
    let process = ProcessNoiseConfig {
        accel_mm_s2: c.optional(
            &e.process_accel_mm_s2,
            defaults::PROCESS_ACCEL_MM_S2,
            "engine.process_accel_mm_s2",
            Bounds::above(0.0, 1e7, "positive and at most 1e7"),
        )?,
        angular_accel_rad_s2: c
            .optional(
                &e.process_angular_accel_deg_s2,
                defaults::PROCESS_ANGULAR_ACCEL_DEG_S2,
                "engine.process_angular_accel_deg_s2",
                Bounds::above(0.0, 1e7, "positive and at most 1e7"),
            )?
            .to_radians(),
    };
    Ok(Engine {
        period_ns: (1e9 / rate).round() as u64,
        valid_for_ns: defaults::ns_from_ms(valid_for_ms),
        estimator,
        process,
        stats_period_ns: (1e9 / stats_rate).round() as u64,
        realtime: c.realtime(&e.realtime, "engine.realtime")?,
        filter: resolve_filter(c, e.filter.as_ref())?,
        imu: resolve_imu_fusion(c, e.imu.as_ref())?,
    })
}

fn resolve_imu_fusion(c: &Checker, imu: Option<&raw::ImuFusion>) -> Result<ImuFusion, ConfigError> {
    use defaults::imu as d;
    let empty = raw::ImuFusion::default();
    let f = imu.unwrap_or(&empty);
    let positive = |value: &Option<Spanned<f64>>, default: f64, key: &str, max: f64| {
        c.optional(
            value,
            default,
            &format!("engine.imu.{key}"),
            Bounds::above(0.0, max, "positive and not absurdly large"),
        )
    };
    let g = posebus_shm_schema::STANDARD_GRAVITY_MM_S2;
    let walk = |instability: f64| instability / d::BIAS_INSTABILITY_TIME_S.sqrt();
    Ok(ImuFusion {
        gyro_noise_rad_s_rt_hz: positive(
            &f.gyro_noise_deg_s_rt_hz,
            d::GYRO_NOISE_DEG_S_RT_HZ,
            "gyro_noise_deg_s_rt_hz",
            100.0,
        )?
        .to_radians(),
        accel_noise_mm_s2_rt_hz: positive(
            &f.accel_noise_ug_rt_hz,
            d::ACCEL_NOISE_UG_RT_HZ,
            "accel_noise_ug_rt_hz",
            1e6,
        )? * 1e-6
            * g,
        gyro_bias_walk: walk(
            positive(
                &f.gyro_bias_instability_deg_h,
                d::GYRO_BIAS_INSTABILITY_DEG_H,
                "gyro_bias_instability_deg_h",
                1e6,
            )? / 3600.0,
        )
        .to_radians(),
        accel_bias_walk: walk(
            positive(
                &f.accel_bias_instability_ug,
                d::ACCEL_BIAS_INSTABILITY_UG,
                "accel_bias_instability_ug",
                1e6,
            )? * 1e-6
                * g,
        ),
        gyro_bias_sigma_rad_s: positive(
            &f.gyro_bias_sigma_deg_s,
            d::GYRO_BIAS_SIGMA_DEG_S,
            "gyro_bias_sigma_deg_s",
            100.0,
        )?
        .to_radians(),
        accel_bias_sigma_mm_s2: positive(
            &f.accel_bias_sigma_mg,
            d::ACCEL_BIAS_SIGMA_MG,
            "accel_bias_sigma_mg",
            1e4,
        )? * 1e-3
            * g,
        scale_factor: c.optional(
            &f.scale_factor,
            d::SCALE_FACTOR,
            "engine.imu.scale_factor",
            Bounds::within(0.0, 0.1, "between 0 and 0.1"),
        )?,
        timeout_ns: defaults::ns_from_ms(positive(
            &f.timeout_ms,
            d::TIMEOUT_MS,
            "timeout_ms",
            10_000.0,
        )?),
        valid_error_mm: positive(&f.valid_error_mm, d::VALID_ERROR_MM, "valid_error_mm", 1e4)?,
        valid_error_rad: positive(
            &f.valid_error_deg,
            d::VALID_ERROR_DEG,
            "valid_error_deg",
            180.0,
        )?
        .to_radians(),
    })
}

fn resolve_filter(c: &Checker, filter: Option<&raw::Filter>) -> Result<FilterTuning, ConfigError> {
    use defaults::filter as d;
    let empty = raw::Filter::default();
    let f = filter.unwrap_or(&empty);
    let positive = |value: &Option<Spanned<f64>>, default: f64, key: &str, max: f64| {
        c.optional(
            value,
            default,
            &format!("engine.filter.{key}"),
            Bounds::above(0.0, max, "positive and not absurdly large"),
        )
    };
    let optical_timeout_ms = positive(
        &f.optical_timeout_ms,
        d::OPTICAL_TIMEOUT_NS as f64 / 1e6,
        "optical_timeout_ms",
        60_000.0,
    )?;
    let reset_after_rejected_frames = match &f.reset_after_rejected_frames {
        None => d::RESET_AFTER_REJECTED_FRAMES,
        Some(n) => u32::try_from(*n.get_ref())
            .ok()
            .filter(|n| (1..=1000).contains(n))
            .ok_or_else(|| {
                c.at(
                    n.span(),
                    "engine.filter.reset_after_rejected_frames must be 1 to 1000",
                )
            })?,
    };
    Ok(FilterTuning {
        marker_gate: positive(&f.marker_gate, d::MARKER_GATE, "marker_gate", 1e6)?,
        pose_gate: positive(&f.pose_gate, d::POSE_GATE, "pose_gate", 1e6)?,
        optical_timeout_ns: defaults::ns_from_ms(optical_timeout_ms),
        initial_velocity_sigma_mm_s: positive(
            &f.initial_velocity_sigma_mm_s,
            d::INITIAL_VELOCITY_SIGMA_MM_S,
            "initial_velocity_sigma_mm_s",
            1e6,
        )?,
        initial_angular_velocity_sigma_rad_s: positive(
            &f.initial_angular_velocity_sigma_rad_s,
            d::INITIAL_ANGULAR_VELOCITY_SIGMA_RAD_S,
            "initial_angular_velocity_sigma_rad_s",
            1e3,
        )?,
        reset_position_sigma_mm: positive(
            &f.reset_position_sigma_mm,
            d::RESET_POSITION_SIGMA_MM,
            "reset_position_sigma_mm",
            1e6,
        )?,
        reset_after_rejected_frames,
        rigid_rms_tolerance: positive(
            &f.rigid_rms_tolerance,
            d::RIGID_RMS_TOLERANCE,
            "rigid_rms_tolerance",
            1e3,
        )?,
        discrepancy_tau_s: positive(
            &f.discrepancy_tau_s,
            d::DISCREPANCY_TAU_S,
            "discrepancy_tau_s",
            3600.0,
        )?,
        distortion_gain: c.optional(
            &f.distortion_gain,
            d::DISTORTION_GAIN,
            "engine.filter.distortion_gain",
            Bounds::within(0.0, 100.0, "between 0 and 100"),
        )?,
    })
}

fn resolve_devices(c: &Checker, raw_devices: &[raw::Device]) -> Result<Vec<Device>, ConfigError> {
    let mut devices = Vec::new();
    let mut names = HashSet::new();
    for (i, d) in raw_devices.iter().enumerate() {
        let key = format!("devices[{i}]");
        unique(c, &mut names, &d.name, "device")?;
        let name = c.name(&d.name, &format!("{key}.name"))?;
        let kind = *d.kind.get_ref();
        let default_rate = match kind {
            DeviceKind::Optical => defaults::OPTICAL_RATE_HZ,
            DeviceKind::Em => defaults::EM_RATE_HZ,
            DeviceKind::Ultrasound => defaults::VIDEO_RATE_HZ,
            DeviceKind::Imu => defaults::IMU_RATE_HZ,
        };
        let rate_hz = c.optional(
            &d.rate_hz,
            default_rate,
            &format!("{key}.rate_hz"),
            Bounds::above(0.0, 2_000.0, "positive and at most 2000 Hz"),
        )?;
        let latency_ms = c.optional(
            &d.latency_ms,
            defaults::DEVICE_LATENCY_MS,
            &format!("{key}.latency_ms"),
            Bounds::within(0.0, 10_000.0, "between 0 and 10000 ms"),
        )?;
        let default_silent_ms = latency_ms + defaults::SILENT_AFTER_FRAME_PERIODS * 1e3 / rate_hz;
        let silent_after_ms = c.optional(
            &d.silent_after_ms,
            default_silent_ms,
            &format!("{key}.silent_after_ms"),
            Bounds::above(0.0, 60_000.0, "positive and at most 60000 ms"),
        )?;
        let emulate = match d.sim.as_ref().and_then(|s| s.model.as_ref()) {
            Some(model) => Some(resolve_emulated_model(c, model, kind, rate_hz, &key)?),
            None => None,
        };
        let is_video = kind == DeviceKind::Ultrasound;
        if is_video != (*d.driver.get_ref() == raw::DriverName::Us) {
            return Err(c.at(
                d.driver.span(),
                format!("{key}: kind = \"ultrasound\" goes with driver = \"us\", and only it"),
            ));
        }
        if let (Some(us), false) = (&d.us, is_video) {
            return Err(c.at(us.source.span(), format!("{key}.us is for driver = \"us\"")));
        }
        if is_video && d.sim.is_some() {
            return Err(c.at(
                d.driver.span(),
                format!("{key}.sim: the simulator does not play video devices (use a file source)"),
            ));
        }
        let driver = match d.driver.get_ref() {
            raw::DriverName::Us => {
                let Some(us) = &d.us else {
                    return Err(c.at(
                        d.driver.span(),
                        format!(
                            "{key} has driver = \"us\" but no [devices.us] table with its source"
                        ),
                    ));
                };
                Driver::Us(resolve_us(c, us, &key)?)
            }
            raw::DriverName::Sim => {
                if d.ndi.is_some() {
                    return Err(c.at(
                        d.driver.span(),
                        format!("{key}.ndi is for driver = \"ndi\""),
                    ));
                }
                if emulate.is_some() {
                    return Err(c.at(
                        d.driver.span(),
                        format!("{key}.sim.model is for devices with driver = \"ndi\" or \"xsens\" that the simulator emulates"),
                    ));
                }
                if kind == DeviceKind::Imu {
                    return Err(c.at(
                        d.driver.span(),
                        format!("{key}: the simulator plays an IMU on its wire only: driver = \"xsens\" with [devices.sim] model = \"mti-300\""),
                    ));
                }
                Driver::Sim
            }
            raw::DriverName::Ndi => {
                let Some(ndi) = &d.ndi else {
                    return Err(c.at(
                        d.driver.span(),
                        format!(
                            "{key} has driver = \"ndi\" but no [devices.ndi] table with its port or host"
                        ),
                    ));
                };
                if kind == DeviceKind::Imu {
                    return Err(c.at(
                        d.driver.span(),
                        format!("{key}: kind = \"imu\" goes with driver = \"xsens\""),
                    ));
                }
                Driver::Ndi(resolve_ndi(c, ndi, &key, d.driver.span())?)
            }
            raw::DriverName::Xsens => {
                let Some(xsens) = &d.xsens else {
                    return Err(c.at(
                        d.driver.span(),
                        format!(
                            "{key} has driver = \"xsens\" but no [devices.xsens] table with its port"
                        ),
                    ));
                };
                if kind != DeviceKind::Imu {
                    return Err(c.at(
                        d.kind.span(),
                        format!("{key}: driver = \"xsens\" reads an IMU: kind = \"imu\""),
                    ));
                }
                Driver::Xsens(resolve_xsens(c, xsens, &key, rate_hz, d.driver.span())?)
            }
        };
        if let (Some(xsens), false) = (&d.xsens, matches!(driver, Driver::Xsens(_))) {
            return Err(c.at(
                xsens.port.span(),
                format!("{key}.xsens is for driver = \"xsens\""),
            ));
        }
        let sim = match (&d.sim, &driver) {
            (None, Driver::Ndi(_) | Driver::Us(_) | Driver::Xsens(_)) => None,
            (sim, _) => Some(resolve_sim_model(c, sim.as_ref(), kind, &key, emulate)?),
        };
        let marker_sigma_mm = match &d.marker_sigma_mm {
            Some(v) if kind == DeviceKind::Optical => {
                Some(c.per_axis(v, &format!("{key}.marker_sigma_mm"), MARKER_SIGMA_BOUNDS)?)
            }
            Some(v) => {
                return Err(c.at(
                    v.span(),
                    format!("{key}.marker_sigma_mm is for optical devices (their markers' noise)"),
                ));
            }
            None => None,
        };
        let generator_tool = match &d.generator_tool {
            Some(tool) if kind == DeviceKind::Em => {
                Some(c.name(tool, &format!("{key}.generator_tool"))?)
            }
            Some(tool) => {
                return Err(c.at(
                    tool.span(),
                    format!("{key}.generator_tool is for EM devices (the optical tool on the field generator)"),
                ));
            }
            None => None,
        };
        devices.push(Device {
            name,
            kind,
            rate_hz,
            latency_ns: defaults::ns_from_ms(latency_ms),
            silent_after_ns: defaults::ns_from_ms(silent_after_ms),
            driver,
            sim,
            marker_sigma_mm,
            generator_tool,
        });
    }
    Ok(devices)
}

fn resolve_sim_model(
    c: &Checker,
    sim: Option<&raw::SimDevice>,
    kind: DeviceKind,
    key: &str,
    emulate: Option<EmulatedModel>,
) -> Result<SimDevice, ConfigError> {
    let noise_mm = match sim.and_then(|s| s.noise_mm.as_ref()) {
        Some(n) => {
            let v = c.vector3(n, &format!("{key}.sim.noise_mm"))?;
            if v.iter().any(|x| *x < 0.0) {
                return Err(c.at(n.span(), format!("{key}.sim.noise_mm must not be negative")));
            }
            v
        }
        None => match kind {
            DeviceKind::Optical => defaults::SIM_OPTICAL_NOISE_MM,
            DeviceKind::Em | DeviceKind::Ultrasound | DeviceKind::Imu => defaults::SIM_EM_NOISE_MM,
        },
    };
    let errors = sim.and_then(|s| s.errors.as_ref());
    let imu_errors = match (kind, errors) {
        (DeviceKind::Imu, None) => Some(match emulate {
            Some(EmulatedModel::Mti(model)) => model.errors(),
            _ => ImuErrorModel::MTI_300,
        }),
        (DeviceKind::Imu, Some(e)) => Some(match e.get_ref().as_str() {
            "datasheet" => match emulate {
                Some(EmulatedModel::Mti(model)) => model.errors(),
                _ => ImuErrorModel::MTI_300,
            },
            "none" => ImuErrorModel::NONE,
            other => {
                return Err(c.at(
                    e.span(),
                    format!(
                        "{key}.sim.errors {other:?} is unknown: \"datasheet\" (the model's noise, bias and scale errors) or \"none\" (a perfect IMU)"
                    ),
                ));
            }
        }),
        (_, Some(e)) => {
            return Err(c.at(e.span(), format!("{key}.sim.errors is for IMU devices")));
        }
        (_, None) => None,
    };
    let noise_deg = c.optional(
        &sim.and_then(|s| s.noise_deg.clone()),
        defaults::SIM_NOISE_DEG,
        &format!("{key}.sim.noise_deg"),
        Bounds::within(0.0, 90.0, "between 0 and 90 degrees"),
    )?;
    let clock_drift_ppm = c.optional(
        &sim.and_then(|s| s.clock_drift_ppm.clone()),
        defaults::SIM_CLOCK_DRIFT_PPM,
        &format!("{key}.sim.clock_drift_ppm"),
        Bounds::within(-10_000.0, 10_000.0, "between -10000 and 10000 ppm"),
    )?;
    Ok(SimDevice {
        noise_mm,
        noise_rad: noise_deg.to_radians(),
        clock_drift_ppm,
        emulate,
        imu_errors,
    })
}

/// `[devices.sim] model`: the device an emulator plays, which must measure what the device's
/// kind says and reach its rate.
fn resolve_emulated_model(
    c: &Checker,
    model: &Spanned<String>,
    kind: DeviceKind,
    rate_hz: f64,
    key: &str,
) -> Result<EmulatedModel, ConfigError> {
    let name = model.get_ref().as_str();
    let (emulated, model_kind, max_rate_hz) = if let Some(ndi) = NdiModel::parse(name) {
        (EmulatedModel::Ndi(ndi), ndi.kind(), ndi.max_rate_hz())
    } else if let Some(mti) = MtiModel::parse(name) {
        (
            EmulatedModel::Mti(mti),
            DeviceKind::Imu,
            f64::from(posebus_xbus::output::HIGH_RATE_HZ),
        )
    } else {
        return Err(c.at(
            model.span(),
            format!(
                "{key}.sim.model {name:?} is unknown (known: polaris, vega, vega-xt, lyra, aurora, mti-300)"
            ),
        ));
    };
    if model_kind != kind {
        return Err(c.at(
            model.span(),
            format!("{key}.sim.model {name:?} does not measure what kind says"),
        ));
    }
    if rate_hz > max_rate_hz {
        return Err(c.at(
            model.span(),
            format!(
                "{key}.sim.model {name:?} tracks at up to {max_rate_hz} Hz, the device says rate_hz = {rate_hz}"
            ),
        ));
    }
    Ok(emulated)
}

/// Line rates an MTi can be set to that Linux can set on a serial port.
const XSENS_HOST_RATES: [u32; 7] = [9600, 19200, 38400, 57600, 115_200, 230_400, 460_800];

fn resolve_xsens(
    c: &Checker,
    xsens: &raw::XsensDevice,
    key: &str,
    rate_hz: f64,
    table: Range<usize>,
) -> Result<XsensDevice, ConfigError> {
    let path = PathBuf::from(xsens.port.get_ref());
    if path.as_os_str().is_empty() {
        return Err(c.at(
            xsens.port.span(),
            format!("{key}.xsens.port must not be empty"),
        ));
    }
    let port = if path.is_relative() {
        runtime_dir().join(path)
    } else {
        path
    };
    let (baud, baud_span) = match &xsens.baud {
        None => (defaults::XSENS_BAUD, table.clone()),
        Some(b) => {
            let settable = u32::try_from(*b.get_ref())
                .ok()
                .filter(|r| XSENS_HOST_RATES.contains(r) || [921_600, 2_000_000].contains(r));
            match settable {
                Some(r) => (r, b.span()),
                None => {
                    return Err(c.at(
                        b.span(),
                        format!(
                            "{key}.xsens.baud {} is not a rate an MTi and a Linux serial port share (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 2000000)",
                            b.get_ref()
                        ),
                    ));
                }
            }
        }
    };
    let orientation = xsens.orientation.unwrap_or(false);
    let rate = rate_hz as u16;
    if f64::from(rate) != rate_hz {
        return Err(c.at(
            table,
            format!("{key}.rate_hz {rate_hz}: an MTi's output rate is a whole number of Hz"),
        ));
    }
    let outputs = posebus_xbus::output::imu_outputs(rate, orientation)
        .map_err(|e| c.at(table.clone(), format!("{key}.rate_hz: {e}")))?;
    let data_len = posebus_xbus::output::mtdata2_len(&outputs);
    posebus_xbus::output::check_line(data_len, u32::from(rate), baud)
        .map_err(|e| c.at(baud_span, format!("{key}.xsens.baud: {e}")))?;
    let reply_timeout_ms = c.optional(
        &xsens.reply_timeout_ms,
        defaults::XSENS_REPLY_TIMEOUT_MS,
        &format!("{key}.xsens.reply_timeout_ms"),
        Bounds::above(0.0, 60_000.0, "positive and at most 60000 ms"),
    )?;
    let realtime = match &xsens.realtime {
        Some(_) => c.realtime(&xsens.realtime, &format!("{key}.xsens.realtime"))?,
        None => RealtimeRequest {
            fifo_priority: Some(defaults::NDI_FIFO_PRIORITY),
            lock_memory: true,
            ..RealtimeRequest::default()
        },
    };
    Ok(XsensDevice {
        port,
        baud,
        orientation,
        reply_timeout_ns: defaults::ns_from_ms(reply_timeout_ms),
        realtime,
    })
}

fn resolve_us(c: &Checker, us: &raw::UsDevice, key: &str) -> Result<UsDevice, ConfigError> {
    let text = us.source.get_ref();
    let source = if text == "synthetic" {
        VideoSource::Synthetic
    } else if let Some(device) = text.strip_prefix("v4l2:") {
        VideoSource::V4l2(PathBuf::from(device))
    } else if let Some(path) = text.strip_prefix("file:") {
        let path = c.beside_file(path);
        if !path.is_file() {
            return Err(c.at(
                us.source.span(),
                format!("{key}.us.source: no video file {}", path.display()),
            ));
        }
        VideoSource::File {
            path,
            looped: us.looped.unwrap_or(false),
        }
    } else {
        return Err(c.at(
            us.source.span(),
            format!(
                "{key}.us.source {text:?} is unknown (known: \"v4l2:/dev/videoN\", \"file:PATH\", \"synthetic\")"
            ),
        ));
    };
    if us.looped.is_some() && !matches!(source, VideoSource::File { .. }) {
        return Err(c.at(
            us.source.span(),
            format!("{key}.us.loop is for file sources"),
        ));
    }
    let side = |value: &Option<Spanned<i64>>, default: u32, name: &str| match value {
        None => Ok(default),
        Some(v) => match u32::try_from(*v.get_ref()) {
            Ok(n) if (1..=posebus_shm_schema::MAX_IMAGE_SIDE).contains(&n) => Ok(n),
            _ => Err(c.at(
                v.span(),
                format!(
                    "{key}.us.{name} must be between 1 and {} pixels",
                    posebus_shm_schema::MAX_IMAGE_SIDE
                ),
            )),
        },
    };
    let width = side(&us.width, defaults::VIDEO_WIDTH, "width")?;
    let height = side(&us.height, defaults::VIDEO_HEIGHT, "height")?;
    let format = us.format.unwrap_or(PixelFormat::Gray8);
    let spacing_mm = match &us.spacing_mm {
        None => [0.0; 2],
        Some(v) => match v.get_ref().as_slice() {
            [x, y] if x.is_finite() && y.is_finite() && *x >= 0.0 && *y >= 0.0 => [*x, *y],
            _ => {
                return Err(c.at(
                    v.span(),
                    format!("{key}.us.spacing_mm must be two non-negative numbers (x, y)"),
                ));
            }
        },
    };
    let realtime = match &us.realtime {
        Some(_) => c.realtime(&us.realtime, &format!("{key}.us.realtime"))?,
        None => RealtimeRequest {
            fifo_priority: Some(defaults::VIDEO_FIFO_PRIORITY),
            ..RealtimeRequest::default()
        },
    };
    Ok(UsDevice {
        source,
        width,
        height,
        format,
        spacing_mm,
        realtime,
    })
}

/// Line rates an NDI device can be switched to that Linux can set on a serial port.
const NDI_HOST_RATES: [u32; 7] = [9600, 19200, 38400, 57600, 115200, 230400, 921600];

fn resolve_ndi(
    c: &Checker,
    ndi: &raw::NdiDevice,
    key: &str,
    table: Range<usize>,
) -> Result<NdiDevice, ConfigError> {
    let link = match (&ndi.port, &ndi.host) {
        (Some(port), None) => {
            if let Some(tcp_port) = &ndi.tcp_port {
                return Err(c.at(
                    tcp_port.span(),
                    format!("{key}.ndi.tcp_port is for a device with a host, not a serial port"),
                ));
            }
            resolve_serial(c, port, ndi.baud.as_ref(), key)?
        }
        (None, Some(host)) => {
            if let Some(baud) = &ndi.baud {
                return Err(c.at(
                    baud.span(),
                    format!(
                        "{key}.ndi.baud is for a serial port: over TCP there is no line rate to negotiate (an adapter's serial side is set on the adapter)"
                    ),
                ));
            }
            resolve_tcp(c, host, ndi.tcp_port.as_ref(), key)?
        }
        (Some(port), Some(_)) => {
            return Err(c.at(
                port.span(),
                format!(
                    "{key}.ndi has both port (a serial line) and host (a TCP connection): give one"
                ),
            ));
        }
        (None, None) => {
            return Err(c.at(
                table,
                format!(
                    "{key}.ndi needs port = \"/dev/ttyUSB0\" (a serial line) or host = \"NAME-OR-ADDRESS\" (a Vega or Lyra on Ethernet)"
                ),
            ));
        }
    };
    let reply = ndi.reply.unwrap_or(NdiReply::Bx);
    let reply_timeout_ms = c.optional(
        &ndi.reply_timeout_ms,
        defaults::NDI_REPLY_TIMEOUT_MS,
        &format!("{key}.ndi.reply_timeout_ms"),
        Bounds::above(0.0, 60_000.0, "positive and at most 60000 ms"),
    )?;
    let realtime = match &ndi.realtime {
        Some(_) => c.realtime(&ndi.realtime, &format!("{key}.ndi.realtime"))?,
        None => RealtimeRequest {
            fifo_priority: Some(defaults::NDI_FIFO_PRIORITY),
            lock_memory: true,
            ..RealtimeRequest::default()
        },
    };
    Ok(NdiDevice {
        link,
        reply,
        marker_positions: ndi
            .marker_positions
            .unwrap_or(defaults::NDI_MARKER_POSITIONS),
        reply_timeout_ns: defaults::ns_from_ms(reply_timeout_ms),
        realtime,
    })
}

fn resolve_serial(
    c: &Checker,
    port: &Spanned<String>,
    baud: Option<&Spanned<i64>>,
    key: &str,
) -> Result<NdiLink, ConfigError> {
    let path = PathBuf::from(port.get_ref());
    if path.as_os_str().is_empty() {
        return Err(c.at(port.span(), format!("{key}.ndi.port must not be empty")));
    }
    let path = if path.is_relative() {
        runtime_dir().join(path)
    } else {
        path
    };
    let baud = match baud {
        None => defaults::NDI_BAUD,
        Some(b) => match u32::try_from(*b.get_ref()) {
            Ok(rate) if NDI_HOST_RATES.contains(&rate) => rate,
            Ok(14_400 | 1_228_739) => {
                return Err(c.at(
                    b.span(),
                    format!(
                        "{key}.ndi.baud {}: the device has this rate but Linux cannot set it on a serial port (use one of {NDI_HOST_RATES:?})",
                        b.get_ref()
                    ),
                ));
            }
            _ => {
                return Err(c.at(
                    b.span(),
                    format!("{key}.ndi.baud must be one of {NDI_HOST_RATES:?}"),
                ));
            }
        },
    };
    Ok(NdiLink::Serial { port: path, baud })
}

fn resolve_tcp(
    c: &Checker,
    host: &Spanned<String>,
    tcp_port: Option<&Spanned<i64>>,
    key: &str,
) -> Result<NdiLink, ConfigError> {
    let name = host.get_ref().trim();
    // A name or an address, resolved when the driver connects (a .local name only
    // resolves while the device is on the network): here only its form is checked.
    let is_address = name.parse::<std::net::IpAddr>().is_ok();
    let is_name = !name.is_empty()
        && name.len() <= 253
        && name.trim_end_matches('.').split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && label
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-')
                && !label.starts_with('-')
                && !label.ends_with('-')
        });
    if name != host.get_ref() || !(is_address || is_name) {
        return Err(c.at(
            host.span(),
            format!(
                "{key}.ndi.host {:?} is neither an address nor a host name (such as \"P9-12345.local\" or \"192.168.1.20\")",
                host.get_ref()
            ),
        ));
    }
    let port = match tcp_port {
        None => defaults::NDI_TCP_PORT,
        Some(p) => match u16::try_from(*p.get_ref()) {
            Ok(port) if port > 0 => port,
            _ => {
                return Err(c.at(
                    p.span(),
                    format!("{key}.ndi.tcp_port must be between 1 and 65535"),
                ));
            }
        },
    };
    Ok(NdiLink::Tcp {
        host: name.to_string(),
        port,
    })
}

fn resolve_tools(
    c: &Checker,
    raw_tools: &[raw::Tool],
    devices: &[Device],
) -> Result<Vec<Tool>, ConfigError> {
    let mut tools = Vec::new();
    let mut names = HashSet::new();
    for (i, t) in raw_tools.iter().enumerate() {
        let key = format!("tools[{i}]");
        if i >= MAX_TOOLS {
            return Err(c.at(
                t.name.span(),
                format!("at most {MAX_TOOLS} tools per deployment"),
            ));
        }
        unique(c, &mut names, &t.name, "tool")?;
        let name = c.name(&t.name, &format!("{key}.name"))?;
        let Some(optical) = &t.optical_device else {
            tools.push(resolve_em_only_tool(c, t, &key, name, devices)?);
            continue;
        };
        let optical_device = c.name(optical, &format!("{key}.optical_device"))?;
        match devices.iter().find(|d| d.name == optical_device) {
            Some(d) if d.kind == DeviceKind::Optical => {}
            Some(_) => {
                return Err(c.at(
                    optical.span(),
                    format!("{key}.optical_device {optical_device:?} is not an optical device"),
                ));
            }
            None => {
                return Err(c.at(
                    optical.span(),
                    format!(
                        "{key}.optical_device {optical_device:?} is not a device of this deployment"
                    ),
                ));
            }
        }
        let rom = match &t.rom {
            Some(rom) => Some(resolve_rom(c, rom, &key)?),
            None => None,
        };
        let markers_mm = match (&t.markers_mm, &rom) {
            (Some(typed), None) => resolve_markers(c, typed, &key)?,
            // A file whose layout cannot be read: uploaded as it is, the typed markers used.
            (Some(typed), Some((_, None))) => resolve_markers(c, typed, &key)?,
            (Some(typed), Some((path, Some(from_rom)))) => {
                let markers = resolve_markers(c, typed, &key)?;
                let agree = markers.len() == from_rom.len()
                    && markers.iter().zip(from_rom).all(|(a, b)| {
                        (0..3).all(|k| (a[k] - b[k]).abs() <= ROM_MARKER_TOLERANCE_MM)
                    });
                if !agree {
                    return Err(c.at(
                        typed.span(),
                        format!(
                            "{key}.markers_mm {} disagree with the markers of {} {} (by more than {ROM_MARKER_TOLERANCE_MM} mm, in the file's order): drop markers_mm to use the file's, or fix one of them",
                            geometry_text(&markers),
                            path.display(),
                            geometry_text(from_rom)
                        ),
                    ));
                }
                markers
            }
            (None, Some((path, Some(from_rom)))) => {
                let span = t.rom.as_ref().map(|r| r.span()).unwrap_or_default();
                check_geometry(c, from_rom, span, &format!("{key}.rom {}", path.display()))?;
                from_rom.clone()
            }
            (None, Some((path, None))) => {
                return Err(c.at(
                    t.rom.as_ref().map(|r| r.span()).unwrap_or_default(),
                    format!(
                        "{key}.rom {}: its marker geometry cannot be read; give markers_mm",
                        path.display()
                    ),
                ));
            }
            (None, None) => {
                return Err(c.at(
                    t.name.span(),
                    format!(
                        "{key} needs markers_mm (the marker geometry, mm), or a rom to read it from"
                    ),
                ));
            }
        };
        let rom = rom.map(|(path, _)| path);
        // The tool's own, else its tracker's, else the default.
        let marker_sigma_mm = match &t.marker_sigma_mm {
            Some(v) => c.per_axis(v, &format!("{key}.marker_sigma_mm"), MARKER_SIGMA_BOUNDS)?,
            None => devices
                .iter()
                .find(|d| d.name == optical_device)
                .and_then(|d| d.marker_sigma_mm)
                .unwrap_or([defaults::MARKER_SIGMA_MM; 3]),
        };
        let em = resolve_tool_em(c, t, &key, devices, false)?;
        let tip_mm = match &t.tip_mm {
            Some(v) => Some(c.vector3(v, &format!("{key}.tip_mm"))?),
            None => None,
        };
        let em_only_valid_ms = c.optional(
            &t.em_only_valid_ms,
            defaults::EM_ONLY_VALID_MS,
            &format!("{key}.em_only_valid_ms"),
            Bounds::within(0.0, 3_600_000.0, "between 0 and 3600000 ms"),
        )?;
        tools.push(Tool {
            name,
            optical_device: Some(optical_device),
            markers_mm,
            marker_sigma_mm,
            em,
            rom,
            tip_mm,
            em_only_valid_ns: defaults::ns_from_ms(em_only_valid_ms),
            identity: resolve_identity(c, t.serial.as_ref(), t.port_location.as_ref(), &key, "")?,
            imu_device: resolve_tool_imu(c, t, &key, devices)?,
            imu_calibration: resolve_imu_calibration(c, t, &key)?,
            reference: None,
            process: resolve_tool_process(c, t, &key)?,
            ultrasound: resolve_tool_ultrasound(c, t, &key, devices)?,
        });
    }
    resolve_references(c, raw_tools, &mut tools)?;
    check_generator_tools(c, devices, &tools)?;
    for device in devices {
        let (count, max) = match device.kind {
            DeviceKind::Optical => (
                tools.iter().filter(|t| t.seen_by(&device.name)).count(),
                MAX_TOOLS,
            ),
            DeviceKind::Em => (
                tools
                    .iter()
                    .filter(|t| t.em.as_ref().is_some_and(|e| e.device == device.name))
                    .count(),
                MAX_EM_SENSORS,
            ),
            DeviceKind::Imu => (
                tools
                    .iter()
                    .filter(|t| t.imu_device.as_deref() == Some(&device.name))
                    .count(),
                1,
            ),
            DeviceKind::Ultrasound => continue,
        };
        if device.kind == DeviceKind::Imu && count > max {
            return Err(c.whole(format!(
                "IMU {:?} is the imu_device of {count} tools; an IMU is mounted on one",
                device.name
            )));
        }
        if count > max {
            return Err(c.whole(format!(
                "device {:?} has {count} tools; a frame holds at most {max}",
                device.name
            )));
        }
    }
    Ok(tools)
}

/// Each tool's `reference`: another tool of the deployment.
fn resolve_references(
    c: &Checker,
    raw_tools: &[raw::Tool],
    tools: &mut [Tool],
) -> Result<(), ConfigError> {
    for (i, t) in raw_tools.iter().enumerate() {
        let Some(reference) = &t.reference else {
            continue;
        };
        let key = format!("tools[{i}].reference");
        let name = c.name(reference, &key)?;
        if name == tools[i].name {
            return Err(c.at(
                reference.span(),
                format!("{key}: tool {name:?} cannot be its own reference"),
            ));
        }
        if !tools.iter().any(|other| other.name == name) {
            return Err(c.at(
                reference.span(),
                format!("{key} {name:?} is not a tool of this deployment"),
            ));
        }
        tools[i].reference = Some(name);
    }
    Ok(())
}

/// A tool's own process noise (`process_accel_mm_s2` and `process_angular_accel_deg_s2`,
/// both or neither).
fn resolve_tool_process(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
) -> Result<Option<ProcessNoiseConfig>, ConfigError> {
    match (&t.process_accel_mm_s2, &t.process_angular_accel_deg_s2) {
        (None, None) => Ok(None),
        (Some(a), Some(w)) => {
            let bounds = || Bounds::above(0.0, 1e7, "positive and at most 1e7");
            Ok(Some(ProcessNoiseConfig {
                accel_mm_s2: c.number(a, &format!("{key}.process_accel_mm_s2"), bounds())?,
                angular_accel_rad_s2: c
                    .number(w, &format!("{key}.process_angular_accel_deg_s2"), bounds())?
                    .to_radians(),
            }))
        }
        (Some(v), None) | (None, Some(v)) => Err(c.at(
            v.span(),
            format!(
                "{key}: give both process_accel_mm_s2 and process_angular_accel_deg_s2, or neither"
            ),
        )),
    }
}

/// The IMU mounted on a tool (`imu_device`): an IMU of the deployment.
fn resolve_tool_ultrasound(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
    devices: &[Device],
) -> Result<Option<ProbeImage>, ConfigError> {
    let Some(u) = &t.ultrasound else {
        return Ok(None);
    };
    let name = c.name(&u.device, &format!("{key}.ultrasound.device"))?;
    let us = match devices.iter().find(|d| d.name == name) {
        Some(Device {
            driver: Driver::Us(us),
            ..
        }) => us,
        Some(_) => {
            return Err(c.at(
                u.device.span(),
                format!("{key}.ultrasound.device {name:?} is not an ultrasound device"),
            ));
        }
        None => {
            return Err(c.at(
                u.device.span(),
                format!("{key}.ultrasound.device {name:?} is not a device of this deployment"),
            ));
        }
    };
    if !us.spacing_mm.iter().all(|s| *s > 0.0) {
        return Err(c.at(
            u.device.span(),
            format!(
                "{key}.ultrasound: the device {name:?} has no pixel spacing (its us.spacing_mm), \
                 so its image has no size in millimetres"
            ),
        ));
    }
    Ok(Some(ProbeImage {
        device: name,
        probe_from_image: c.pose(
            &u.probe_from_image,
            &format!("{key}.ultrasound.probe_from_image"),
        )?,
        size_mm: [
            f64::from(us.width) * us.spacing_mm[0],
            f64::from(us.height) * us.spacing_mm[1],
        ],
    }))
}

fn resolve_tool_imu(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
    devices: &[Device],
) -> Result<Option<String>, ConfigError> {
    let Some(imu) = &t.imu_device else {
        return Ok(None);
    };
    let name = c.name(imu, &format!("{key}.imu_device"))?;
    if t.em_device.is_some() {
        return Err(c.at(
            imu.span(),
            format!(
                "{key} has an EM coil and an IMU: the fusion aids a tool with one or the other, \
                 not both yet"
            ),
        ));
    }
    match devices.iter().find(|d| d.name == name) {
        Some(d) if d.kind == DeviceKind::Imu => Ok(Some(name)),
        Some(_) => Err(c.at(
            imu.span(),
            format!("{key}.imu_device {name:?} is not an IMU (kind = \"imu\")"),
        )),
        None => Err(c.at(
            imu.span(),
            format!("{key}.imu_device {name:?} is not a device of this deployment"),
        )),
    }
}

/// The IMU calibration of a tool (`[tools.imu_calibration] file`), loaded and checked.
fn resolve_imu_calibration(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
) -> Result<Option<crate::imu_calibration_file::ImuCalibration>, ConfigError> {
    let Some(calibration) = &t.imu_calibration else {
        return Ok(None);
    };
    if t.imu_device.is_none() {
        return Err(c.at(
            calibration.file.span(),
            format!("{key}.imu_calibration needs {key}.imu_device"),
        ));
    }
    let path = c.beside_file(calibration.file.get_ref());
    crate::imu_calibration_file::ImuCalibrationFile::load(&path, t.name.get_ref()).map(Some)
}

/// The EM sensor of a tool (`em_device`, `em_sensor`, `em_dof`, `em_calibration` and the
/// coil's identity), if it has one. An EM-only tool (`em_only`) must have one, and its
/// calibration is completed: `tool_from_coil` defaults to the identity (the tool frame is
/// the sensor's), `optical_from_em` too when the deployment has no optical device.
fn resolve_tool_em(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
    devices: &[Device],
    em_only: bool,
) -> Result<Option<ToolEm>, ConfigError> {
    let five_dof = match &t.em_dof {
        None => false,
        Some(dof) if t.em_device.is_none() => {
            return Err(c.at(dof.span(), format!("{key}.em_dof needs {key}.em_device")));
        }
        Some(dof) => match dof.get_ref() {
            5 => true,
            6 => false,
            _ => {
                return Err(c.at(
                    dof.span(),
                    format!(
                        "{key}.em_dof must be 5 (a single-coil sensor: position and axis) or 6"
                    ),
                ));
            }
        },
    };
    let em = match (&t.em_device, &t.em_sensor) {
        (None, None) => {
            if t.em_calibration.is_some() {
                return Err(c.at(
                    t.name.span(),
                    format!("{key}.em_calibration needs {key}.em_device and {key}.em_sensor"),
                ));
            }
            None
        }
        (Some(device), Some(sensor)) => {
            let device_name = c.name(device, &format!("{key}.em_device"))?;
            match devices.iter().find(|d| d.name == device_name) {
                Some(d) if d.kind == DeviceKind::Em => {}
                Some(_) => {
                    return Err(c.at(
                        device.span(),
                        format!("{key}.em_device {device_name:?} is not an EM device"),
                    ));
                }
                None => {
                    return Err(c.at(
                        device.span(),
                        format!(
                            "{key}.em_device {device_name:?} is not a device of this deployment"
                        ),
                    ));
                }
            }
            let on_generator = devices
                .iter()
                .find(|d| d.name == device_name)
                .and_then(|d| d.generator_tool.as_deref());
            let calibration = match (&t.em_calibration, em_only) {
                (Some(cal), _) => Some(resolve_calibration(
                    c,
                    cal,
                    &format!("{key}.em_calibration"),
                    t.name.get_ref(),
                    em_only,
                    on_generator,
                )?),
                (None, false) => None,
                (None, true) => Some(EmCalibration {
                    tool_from_coil: PoseConfig::IDENTITY,
                    optical_from_em: PoseConfig::IDENTITY,
                    generator_relative: false,
                    em_sigma_mm: defaults::EM_SIGMA_MM,
                    em_sigma_rad: defaults::EM_SIGMA_DEG.to_radians(),
                    calibration_sigma_mm: defaults::CALIBRATION_SIGMA_MM.max(1e-3),
                    calibration_sigma_rad: defaults::CALIBRATION_SIGMA_DEG.max(1e-3).to_radians(),
                }),
            };
            Some(ToolEm {
                identity: resolve_identity(
                    c,
                    t.em_serial.as_ref(),
                    t.em_port_location.as_ref(),
                    key,
                    "em_",
                )?,
                device: device_name,
                sensor: c.name(sensor, &format!("{key}.em_sensor"))?,
                five_dof,
                calibration,
            })
        }
        (Some(device), None) => {
            return Err(c.at(
                device.span(),
                format!("{key}.em_device needs {key}.em_sensor (the coil's name)"),
            ));
        }
        (None, Some(sensor)) => {
            return Err(c.at(
                sensor.span(),
                format!("{key}.em_sensor needs {key}.em_device"),
            ));
        }
    };
    Ok(em)
}

/// An EM-only tool: no `optical_device`, so no markers, tool definition or optical identity;
/// an EM sensor it is fused from alone.
fn resolve_em_only_tool(
    c: &Checker,
    t: &raw::Tool,
    key: &str,
    name: String,
    devices: &[Device],
) -> Result<Tool, ConfigError> {
    let optical_only = [
        ("markers_mm", t.markers_mm.as_ref().map(|m| m.span())),
        ("rom", t.rom.as_ref().map(|r| r.span())),
        (
            "marker_sigma_mm",
            t.marker_sigma_mm.as_ref().map(|m| m.span()),
        ),
        ("serial", t.serial.as_ref().map(|s| s.span())),
        ("port_location", t.port_location.as_ref().map(|p| p.span())),
    ];
    if let Some((field, Some(span))) = optical_only.iter().find(|(_, span)| span.is_some()) {
        return Err(c.at(
            span.clone(),
            format!(
                "{key}.{field} belongs to an optical tool: give {key}.optical_device, or drop it for an EM-only tool"
            ),
        ));
    }
    let Some(em) = resolve_tool_em(c, t, key, devices, true)? else {
        return Err(c.at(
            t.name.span(),
            format!(
                "{key} needs optical_device (and markers), or em_device and em_sensor for an EM-only tool"
            ),
        ));
    };
    let calibration = em
        .calibration
        .expect("an EM-only tool's calibration is completed");
    let has_optical = devices.iter().any(|d| d.kind == DeviceKind::Optical);
    let given_y = t
        .em_calibration
        .as_ref()
        .is_some_and(|cal| cal.optical_from_em.is_some() || cal.generator_from_em.is_some());
    if has_optical && !given_y {
        return Err(c.at(
            t.name.span(),
            format!(
                "{key} is EM-only in a deployment with an optical device: give {key}.em_calibration.optical_from_em so its poses are in the optical tracker's frame like every other tool's"
            ),
        ));
    }
    if em.five_dof {
        // Nothing measures the roll about the coil's axis: a tool origin off that axis
        // would have no known position.
        let x = &calibration.tool_from_coil;
        let axis = rotate_z(&x.orientation_wxyz);
        let p = x.position_mm;
        let along = p[0] * axis[0] + p[1] * axis[1] + p[2] * axis[2];
        let off = (0..3)
            .map(|k| (p[k] - along * axis[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        if off > 0.01 {
            return Err(c.at(
                t.name.span(),
                format!(
                    "{key}: a 5-DoF sensor does not measure its roll, so the tool origin must lie on the coil's axis; tool_from_coil puts it {off:.3} mm off"
                ),
            ));
        }
    }
    let tip_mm = match &t.tip_mm {
        Some(v) => Some(c.vector3(v, &format!("{key}.tip_mm"))?),
        None => None,
    };
    if t.em_only_valid_ms.is_some() {
        return Err(c.at(
            t.em_only_valid_ms.as_ref().map(|v| v.span()).unwrap_or_default(),
            format!(
                "{key}.em_only_valid_ms bounds an optical tool's poses on EM data alone; an EM-only tool's poses are valid for [engine] valid_for_ms"
            ),
        ));
    }
    Ok(Tool {
        name,
        optical_device: None,
        markers_mm: Vec::new(),
        marker_sigma_mm: [defaults::MARKER_SIGMA_MM; 3],
        em: Some(em),
        rom: None,
        tip_mm,
        em_only_valid_ns: 0,
        identity: ToolIdentity::default(),
        imu_device: resolve_tool_imu(c, t, key, devices)?,
        imu_calibration: resolve_imu_calibration(c, t, key)?,
        reference: None,
        process: resolve_tool_process(c, t, key)?,
        ultrasound: resolve_tool_ultrasound(c, t, key, devices)?,
    })
}

/// The z axis of the rotation `(w, x, y, z)`: its third column.
fn rotate_z(q: &[f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = *q;
    [
        2.0 * (x * z + w * y),
        2.0 * (y * z - w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

fn resolve_calibration(
    c: &Checker,
    cal: &raw::EmCalibration,
    key: &str,
    tool: &str,
    em_only: bool,
    on_generator: Option<&str>,
) -> Result<EmCalibration, ConfigError> {
    if let Some(generator) = on_generator {
        return resolve_generator_calibration(c, cal, key, em_only, generator, tool);
    }
    if let Some(g) = &cal.generator_from_em {
        return Err(c.at(
            g.position_mm.span(),
            format!("{key}.generator_from_em needs the EM device's generator_tool (the optical tool on the field generator)"),
        ));
    }
    // X and Y from a calibration file (relative paths from the deployment file's folder), or
    // given inline.
    let (tool_from_coil, optical_from_em, residual) = match (
        &cal.file,
        &cal.tool_from_coil,
        &cal.optical_from_em,
    ) {
        (Some(file), _, _) if em_only => {
            return Err(c.at(
                    file.span(),
                    format!(
                        "{key}.file: an EM-only tool takes its calibration inline (optical_from_em, and tool_from_coil if the tool frame is not the sensor's); a calibration file holds another tool's coil"
                    ),
                ));
        }
        (None, x, y) if em_only => {
            let or_identity = |pose: &Option<raw::Pose>, name: &str| match pose {
                Some(p) => c.pose(p, &format!("{key}.{name}")),
                None => Ok(PoseConfig::IDENTITY),
            };
            (
                or_identity(x, "tool_from_coil")?,
                or_identity(y, "optical_from_em")?,
                None,
            )
        }
        (Some(file), None, None) => {
            let (loaded, residual) = load_calibration_file(c, file, key, tool)?;
            if let Some(generator) = &loaded.y_relative_to {
                return Err(c.at(
                    file.span(),
                    format!("{key}.file: its y is relative to the field generator's tool {generator:?}: name that tool as the EM device's generator_tool"),
                ));
            }
            (
                loaded.tool_from_coil,
                loaded.optical_from_em,
                Some(residual),
            )
        }
        (None, Some(x), Some(y)) => (
            c.pose(x, &format!("{key}.tool_from_coil"))?,
            c.pose(y, &format!("{key}.optical_from_em"))?,
            None,
        ),
        (Some(file), _, _) => {
            return Err(c.at(
                file.span(),
                format!("{key}: give either file or tool_from_coil and optical_from_em, not both"),
            ));
        }
        _ => {
            return Err(c.whole(format!(
                "{key} needs file = \"...\" or both tool_from_coil and optical_from_em"
            )));
        }
    };
    with_noise(
        c,
        cal,
        key,
        tool_from_coil,
        optical_from_em,
        false,
        residual,
    )
}

/// The calibration of a coil whose EM device has a generator tool: X and the EM frame in
/// the generator tool's frame, inline (`generator_from_em`) or from a file calibrated
/// relative to that tool (`y_relative_to`).
fn resolve_generator_calibration(
    c: &Checker,
    cal: &raw::EmCalibration,
    key: &str,
    em_only: bool,
    generator: &str,
    tool: &str,
) -> Result<EmCalibration, ConfigError> {
    let why = "its EM device has a generator_tool: give tool_from_coil and generator_from_em (the EM frame in the generator tool's frame), or a file calibrated relative to that tool (posebus calibrate hand-eye --live does so)";
    if let Some(y) = &cal.optical_from_em {
        return Err(c.at(
            y.position_mm.span(),
            format!("{key}.optical_from_em: {why}"),
        ));
    }
    let (tool_from_coil, generator_from_em, residual) = match (&cal.file, &cal.generator_from_em) {
        (Some(file), None) if cal.tool_from_coil.is_none() => {
            let (loaded, residual) = load_calibration_file(c, file, key, tool)?;
            if loaded.y_relative_to.as_deref() != Some(generator) {
                let relative_to = loaded
                    .y_relative_to
                    .as_deref()
                    .map_or("the camera".to_string(), |g| format!("{g:?}"));
                return Err(c.at(
                    file.span(),
                    format!(
                        "{key}.file: its y is relative to {relative_to}, not to the generator tool {generator:?}: calibrate again with the generator's tool in view"
                    ),
                ));
            }
            (
                loaded.tool_from_coil,
                loaded.optical_from_em,
                Some(residual),
            )
        }
        (None, Some(g)) => {
            // An EM-only tool's frame may be its sensor's.
            let tool_from_coil = match &cal.tool_from_coil {
                Some(x) => c.pose(x, &format!("{key}.tool_from_coil"))?,
                None if em_only => PoseConfig::IDENTITY,
                None => return Err(c.whole(format!("{key}: {why}"))),
            };
            let g = c.pose(g, &format!("{key}.generator_from_em"))?;
            (tool_from_coil, g, None)
        }
        _ => return Err(c.whole(format!("{key}: {why}"))),
    };
    with_noise(
        c,
        cal,
        key,
        tool_from_coil,
        generator_from_em,
        true,
        residual,
    )
}

/// A calibration file beside the deployment, checked for `tool`, and its residual RMS per
/// axis (mm, degrees), which bounds the chain's uncertainty.
fn load_calibration_file(
    c: &Checker,
    file: &Spanned<String>,
    key: &str,
    tool: &str,
) -> Result<(crate::calibration_file::LoadedCalibration, (f64, f64)), ConfigError> {
    let path = c.beside_file(file.get_ref());
    let loaded = CalibrationFile::load(&path, tool)
        .map_err(|e| c.at(file.span(), format!("{key}.file: {e}")))?;
    let per_axis = |rms: f64| rms / 3f64.sqrt();
    let residual = (per_axis(loaded.rms_mm), per_axis(loaded.rms_deg));
    Ok((loaded, residual))
}

/// The calibration with its noise: the EM's (`em_sigma_*`, default the device class's) and
/// the chain's (`calibration_sigma_*`, default the file's residual, else the default).
fn with_noise(
    c: &Checker,
    cal: &raw::EmCalibration,
    key: &str,
    tool_from_coil: PoseConfig,
    optical_from_em: PoseConfig,
    generator_relative: bool,
    residual: Option<(f64, f64)>,
) -> Result<EmCalibration, ConfigError> {
    let sigma = |value: &Option<Spanned<f64>>, default: f64, name: &str| {
        c.optional(
            value,
            default,
            &format!("{key}.{name}"),
            Bounds::above(0.0, 100.0, "positive and at most 100"),
        )
    };
    let (default_mm, default_deg) = residual.unwrap_or((
        defaults::CALIBRATION_SIGMA_MM,
        defaults::CALIBRATION_SIGMA_DEG,
    ));
    Ok(EmCalibration {
        tool_from_coil,
        optical_from_em,
        generator_relative,
        em_sigma_mm: sigma(&cal.em_sigma_mm, defaults::EM_SIGMA_MM, "em_sigma_mm")?,
        em_sigma_rad: sigma(&cal.em_sigma_deg, defaults::EM_SIGMA_DEG, "em_sigma_deg")?
            .to_radians(),
        calibration_sigma_mm: sigma(
            &cal.calibration_sigma_mm,
            default_mm.max(1e-3),
            "calibration_sigma_mm",
        )?,
        calibration_sigma_rad: sigma(
            &cal.calibration_sigma_deg,
            default_deg.max(1e-3),
            "calibration_sigma_deg",
        )?
        .to_radians(),
    })
}

/// Each EM device's `generator_tool`: an optical tool of the deployment (no IMU), not one
/// of the device's own coils.
fn check_generator_tools(
    c: &Checker,
    devices: &[Device],
    tools: &[Tool],
) -> Result<(), ConfigError> {
    for d in devices {
        let Some(name) = &d.generator_tool else {
            continue;
        };
        let Some(tool) = tools.iter().find(|t| &t.name == name) else {
            return Err(c.whole(format!(
                "device {:?}: generator_tool {name:?} is not a tool of this deployment",
                d.name
            )));
        };
        if tool.optical_device.is_none() || tool.imu_device.is_some() {
            return Err(c.whole(format!(
                "device {:?}: generator_tool {name:?} must be an optical tool without an IMU",
                d.name
            )));
        }
        if tool.em.as_ref().is_some_and(|e| e.device == d.name) {
            return Err(c.whole(format!(
                "device {:?}: generator_tool {name:?} carries a coil of that device",
                d.name
            )));
        }
    }
    Ok(())
}

/// Marker positions, mm, tool frame.
type Geometry = Vec<[f64; 3]>;

/// `serial` (8 hex digits) and `port_location` (up to 14 printable characters), with
/// `prefix` (`em_` for the coil's).
fn resolve_identity(
    c: &Checker,
    serial: Option<&Spanned<String>>,
    port_location: Option<&Spanned<String>>,
    key: &str,
    prefix: &str,
) -> Result<ToolIdentity, ConfigError> {
    let serial = match serial {
        Some(s) if s.get_ref().len() == 8 && s.get_ref().bytes().all(|b| b.is_ascii_hexdigit()) => {
            Some(s.get_ref().to_ascii_uppercase())
        }
        Some(s) => {
            return Err(c.at(
                s.span(),
                format!("{key}.{prefix}serial must be 8 hex digits, as PHINF reports it"),
            ));
        }
        None => None,
    };
    let port_location = match port_location {
        Some(p)
            if !p.get_ref().trim().is_empty()
                && p.get_ref().len() <= 14
                && p.get_ref().bytes().all(|b| (0x20..=0x7E).contains(&b)) =>
        {
            Some(p.get_ref().trim_end().to_string())
        }
        Some(p) => {
            return Err(c.at(
                p.span(),
                format!(
                    "{key}.{prefix}port_location must be 1 to 14 printable characters, as PHINF reports it"
                ),
            ));
        }
        None => None,
    };
    Ok(ToolIdentity {
        serial,
        port_location,
    })
}

/// A tool definition file: its path, and the marker geometry it holds when its layout can
/// be read (`None`: it is uploaded as it is, and the deployment must type the markers).
fn resolve_rom(
    c: &Checker,
    rom: &Spanned<String>,
    key: &str,
) -> Result<(PathBuf, Option<Geometry>), ConfigError> {
    let path = c.beside_file(rom.get_ref());
    let bytes = std::fs::read(&path)
        .map_err(|e| c.at(rom.span(), format!("{key}.rom {}: {e}", path.display())))?;
    if bytes.is_empty() || bytes.len() > 1024 {
        return Err(c.at(
            rom.span(),
            format!(
                "{key}.rom {} has {} bytes: an NDI tool definition has 1 to 1024",
                path.display(),
                bytes.len()
            ),
        ));
    }
    let geometry = posebus_ndi_capi::rom::RomContents::read(&bytes)
        .ok()
        .map(|contents| {
            contents
                .markers_mm
                .iter()
                .map(|m| m.map(f64::from))
                .collect()
        });
    Ok((path, geometry))
}

fn resolve_markers(
    c: &Checker,
    markers: &Spanned<Vec<Vec<f64>>>,
    key: &str,
) -> Result<Vec<[f64; 3]>, ConfigError> {
    let list = markers.get_ref();
    if list.len() < 3 || list.len() > MAX_MARKERS_PER_TOOL {
        return Err(c.at(
            markers.span(),
            format!("{key}.markers_mm must list 3 to {MAX_MARKERS_PER_TOOL} markers"),
        ));
    }
    let mut out = Vec::new();
    for m in list {
        match m.as_slice() {
            [x, y, z] if [x, y, z].iter().all(|v| v.is_finite()) => out.push([*x, *y, *z]),
            _ => return Err(c.at(
                markers.span(),
                format!(
                    "{key}.markers_mm: every marker must be three finite numbers [x, y, z] in mm"
                ),
            )),
        }
    }
    check_geometry(c, &out, markers.span(), &format!("{key}.markers_mm"))?;
    Ok(out)
}

/// The markers must be apart and span a plane; `what` names them in the error.
fn check_geometry(
    c: &Checker,
    out: &[[f64; 3]],
    span: Range<usize>,
    what: &str,
) -> Result<(), ConfigError> {
    let markers_span = || span.clone();
    // The markers must span a plane (at least 1 mm off their best-fit line), or the tool's
    // rotation about that line cannot be measured.
    let n = out.len() as f64;
    let mean = [0, 1, 2].map(|k| out.iter().map(|m| m[k]).sum::<f64>() / n);
    let first = out
        .iter()
        .map(|m| [m[0] - mean[0], m[1] - mean[1], m[2] - mean[2]])
        .max_by(|a, b| norm(a).total_cmp(&norm(b)))
        .unwrap();
    let axis_len = norm(&first);
    let off_line = out
        .iter()
        .map(|m| {
            let d = [m[0] - mean[0], m[1] - mean[1], m[2] - mean[2]];
            if axis_len == 0.0 {
                return 0.0;
            }
            let cross = [
                d[1] * first[2] - d[2] * first[1],
                d[2] * first[0] - d[0] * first[2],
                d[0] * first[1] - d[1] * first[0],
            ];
            norm(&cross) / axis_len
        })
        .fold(0.0, f64::max);
    for (i, a) in out.iter().enumerate() {
        if out[..i]
            .iter()
            .any(|b| norm(&[a[0] - b[0], a[1] - b[1], a[2] - b[2]]) < 1.0)
        {
            return Err(c.at(
                markers_span(),
                format!("{what}: markers {i} and another are closer than 1 mm"),
            ));
        }
    }
    if off_line < 1.0 {
        return Err(c.at(markers_span(), format!("{what}: the markers are collinear; the tool's rotation about their line could not be measured")));
    }
    Ok(())
}

/// Typed markers and those of the tool definition may differ by this much, mm (the file
/// holds 32-bit floats; a typed copy rounds them).
const ROM_MARKER_TOLERANCE_MM: f64 = 0.05;

/// Formats a geometry for an error message.
fn geometry_text(markers: &[[f64; 3]]) -> String {
    let points: Vec<String> = markers
        .iter()
        .map(|m| format!("[{}, {}, {}]", m[0], m[1], m[2]))
        .collect();
    format!("[{}]", points.join(", "))
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn resolve_scene(c: &Checker, scene: &raw::Scene, tools: &[Tool]) -> Result<Scene, ConfigError> {
    let truth_rate_hz = c.optional(
        &scene.truth_rate_hz,
        defaults::SCENE_TRUTH_RATE_HZ,
        "scene.truth_rate_hz",
        Bounds::above(0.0, 10_000.0, "positive and at most 10000 Hz"),
    )?;
    let optical_from_em = match &scene.optical_from_em {
        Some(p) => c.pose(p, "scene.optical_from_em")?,
        None => PoseConfig {
            position_mm: defaults::SCENE_OPTICAL_FROM_EM_MM,
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
        },
    };
    let distortion = match &scene.distortion {
        Some(d) => Some(Distortion {
            center_mm: c.vector3(&d.center_mm, "scene.distortion.center_mm")?,
            radius_mm: c.number(
                &d.radius_mm,
                "scene.distortion.radius_mm",
                Bounds::above(0.0, 10_000.0, "positive and at most 10000 mm"),
            )?,
            offset_mm: c.vector3(&d.offset_mm, "scene.distortion.offset_mm")?,
            rotation_rad: c
                .optional(
                    &d.rotation_deg,
                    0.0,
                    "scene.distortion.rotation_deg",
                    Bounds::within(-90.0, 90.0, "between -90 and 90 degrees"),
                )?
                .to_radians(),
        }),
        None => None,
    };
    let mut scene_tools = Vec::new();
    let mut seen = HashSet::new();
    for (i, s) in scene.tools.iter().enumerate() {
        let key = format!("scene.tools[{i}]");
        unique(c, &mut seen, &s.tool, "scene tool")?;
        let tool = s.tool.get_ref().clone();
        if !tools.iter().any(|t| t.name == tool) {
            return Err(c.at(
                s.tool.span(),
                format!("{key}.tool {tool:?} is not a tool of this deployment"),
            ));
        }
        scene_tools.push(SceneTool {
            tool,
            trajectory: s.trajectory,
            period_s: c.optional(
                &s.period_s,
                defaults::SCENE_PERIOD_S,
                &format!("{key}.period_s"),
                Bounds::above(0.0, 3600.0, "positive and at most 3600 s"),
            )?,
            amplitude_mm: c.optional(
                &s.amplitude_mm,
                defaults::SCENE_AMPLITUDE_MM,
                &format!("{key}.amplitude_mm"),
                Bounds::within(0.0, 2000.0, "between 0 and 2000 mm"),
            )?,
            center_mm: match &s.center_mm {
                Some(v) => c.vector3(v, &format!("{key}.center_mm"))?,
                None => defaults::SCENE_CENTER_MM,
            },
            rotation_amplitude_rad: c
                .optional(
                    &s.rotation_amplitude_deg,
                    defaults::SCENE_ROTATION_AMPLITUDE_DEG,
                    &format!("{key}.rotation_amplitude_deg"),
                    Bounds::within(0.0, 90.0, "between 0 and 90 degrees"),
                )?
                .to_radians(),
            tool_from_imu: match &s.tool_from_imu {
                Some(p) => c.pose(p, &format!("{key}.tool_from_imu"))?,
                None => PoseConfig::IDENTITY,
            },
            tool_from_coil: match &s.tool_from_coil {
                Some(p) => c.pose(p, &format!("{key}.tool_from_coil"))?,
                // An EM-only tool's frame is its sensor's.
                None if tools
                    .iter()
                    .any(|t| t.name == *s.tool.get_ref() && t.is_em_only()) =>
                {
                    PoseConfig::IDENTITY
                }
                None => PoseConfig {
                    position_mm: defaults::SCENE_TOOL_FROM_COIL_MM,
                    orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
                },
            },
            tip_mm: match &s.tip_mm {
                Some(v) => c.vector3(v, &format!("{key}.tip_mm"))?,
                None => defaults::SCENE_TIP_MM,
            },
        });
    }
    let mut occlusions = Vec::new();
    for (i, o) in scene.occlusions.iter().enumerate() {
        let key = format!("scene.occlusions[{i}]");
        let Some(tool_index) = tools.iter().position(|t| t.name == *o.tool.get_ref()) else {
            return Err(c.at(
                o.tool.span(),
                format!(
                    "{key}.tool {:?} is not a tool of this deployment",
                    o.tool.get_ref()
                ),
            ));
        };
        let marker_count = tools[tool_index].markers_mm.len();
        let hidden_mask = match o.hidden.get_ref() {
            raw::Hidden::Word(w) if w == "all" => (1u32 << marker_count) - 1,
            raw::Hidden::Markers(list)
                if !list.is_empty()
                    && list.iter().all(|&m| m >= 0 && (m as usize) < marker_count) =>
            {
                list.iter().fold(0, |mask, &m| mask | (1 << m))
            }
            _ => {
                return Err(c.at(
                    o.hidden.span(),
                    format!(
                        "{key}.hidden must be \"all\" or a list of marker indices 0..{}",
                        marker_count - 1
                    ),
                ));
            }
        };
        let start_s = c.number(
            &o.start_s,
            &format!("{key}.start_s"),
            Bounds::within(0.0, 1e6, "between 0 and 1e6 s"),
        )?;
        let duration_s = c.number(
            &o.duration_s,
            &format!("{key}.duration_s"),
            Bounds::above(0.0, 1e6, "positive"),
        )?;
        let every_s = match &o.every_s {
            Some(e) => Some(c.number(
                e,
                &format!("{key}.every_s"),
                Bounds::above(duration_s, 1e6, "longer than duration_s"),
            )?),
            None => None,
        };
        occlusions.push(Occlusion {
            tool_index,
            start_s,
            duration_s,
            every_s,
            hidden_mask,
        });
    }
    Ok(Scene {
        seed: scene.seed.unwrap_or(defaults::SCENE_SEED),
        truth_rate_hz,
        optical_from_em,
        distortion,
        tools: scene_tools,
        occlusions,
        camera_moves: resolve_camera_moves(c, &scene.camera_moves, "scene.camera_moves")?,
        generator_moves: resolve_camera_moves(c, &scene.generator_moves, "scene.generator_moves")?,
        phantom: match &scene.phantom {
            Some(p) => Some(resolve_phantom(c, p, tools)?),
            None => None,
        },
    })
}

fn resolve_phantom(c: &Checker, p: &raw::Phantom, tools: &[Tool]) -> Result<Phantom, ConfigError> {
    let reference = p.reference.get_ref().clone();
    if !tools.iter().any(|t| t.name == reference) {
        return Err(c.at(
            p.reference.span(),
            format!("scene.phantom.reference {reference:?} is not a tool of this deployment"),
        ));
    }
    let path = |value: &Option<Spanned<String>>, key: &str, default: &str| match value {
        Some(v) if v.get_ref().trim().is_empty() => {
            Err(c.at(v.span(), format!("scene.phantom.{key} must not be empty")))
        }
        Some(v) => Ok(c.beside_file_or_runtime(v.get_ref())),
        None => Ok(c.beside_file_or_runtime(default)),
    };
    Ok(Phantom {
        reference,
        reference_from_model: c.pose(
            &p.reference_from_model,
            "scene.phantom.reference_from_model",
        )?,
        spacing_mm: c.optional(
            &p.spacing_mm,
            defaults::PHANTOM_SPACING_MM,
            "scene.phantom.spacing_mm",
            Bounds::within(0.25, 10.0, "between 0.25 and 10 mm"),
        )?,
        registration_fle_mm: c.optional(
            &p.registration_fle_mm,
            defaults::PHANTOM_FLE_MM,
            "scene.phantom.registration_fle_mm",
            Bounds::within(0.0, 10.0, "between 0 and 10 mm"),
        )?,
        volume: path(&p.volume, "volume", "phantom.mha")?,
        model_points: path(&p.model_points, "model_points", "phantom-points.json")?,
        registration: path(&p.registration, "registration", "phantom-registration.toml")?,
    })
}

fn resolve_camera_moves(
    c: &Checker,
    moves: &[raw::CameraMove],
    table: &str,
) -> Result<Vec<CameraMove>, ConfigError> {
    let mut resolved: Vec<CameraMove> = Vec::new();
    for (i, m) in moves.iter().enumerate() {
        let key = format!("{table}[{i}]");
        let start_s = c.number(
            &m.start_s,
            &format!("{key}.start_s"),
            Bounds::within(0.0, 86_400.0, "between 0 and 86400 s"),
        )?;
        let duration_s = c.optional(
            &m.duration_s,
            defaults::SCENE_CAMERA_MOVE_S,
            &format!("{key}.duration_s"),
            Bounds::within(0.0, 60.0, "between 0 and 60 s"),
        )?;
        if let Some(before) = resolved.last()
            && start_s < before.start_s + before.duration_s
        {
            return Err(c.at(
                m.start_s.span(),
                format!(
                    "{key}.start_s {start_s} s: the move before it lasts until {} s",
                    before.start_s + before.duration_s
                ),
            ));
        }
        let rotation_deg = match &m.rotation_deg {
            Some(v) => c.vector3(v, &format!("{key}.rotation_deg"))?,
            None => [0.0; 3],
        };
        resolved.push(CameraMove {
            start_s,
            duration_s,
            position_mm: c.vector3(&m.position_mm, &format!("{key}.position_mm"))?,
            rotation_rad: rotation_deg.map(f64::to_radians),
        });
    }
    Ok(resolved)
}
