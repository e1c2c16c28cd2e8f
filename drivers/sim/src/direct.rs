//! Direct mode: the simulated devices publish their frames straight into the channels, as
//! a driver would after reading them from the device, at each device's own frame rate.
//!
//! Frame `k` of a device is measured at `t0 + k * period` (host time; the period includes
//! the device's clock drift) and published `latency` later, stamped with its measurement
//! time, its arrival time (the moment it is published) and `k` as the device frame counter.
//! Ground truth goes to `posebus/sim/truth` at its own rate.

use anyhow::Context as _;
use posebus_config::{Deployment, DeviceKind};
use posebus_math::geometry::parts_from_isometry;
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_shm_schema::{
    EmFrame, HealthState, Name, OpticalFrame, Pose, TruthFrame, TruthTool, provenance, services,
};
use posebus_transport::{HealthReporter, Node, Publisher};
use tracing::{info, warn};

use posebus_scene::Scene;
use posebus_scene::frames::{em_sensor, optical_tool};

/// A frame more than this late is not sent: the simulator jumps to the current frame (as a
/// polled device would after the host stalled) and counts the frames it skipped.
const MAX_BACKLOG_NS: u64 = 1_000_000_000;

/// The process name of the simulator (health channel `posebus/health/sim`).
pub const PROCESS: &str = "sim";

enum DevicePublisher {
    Optical(Publisher<OpticalFrame>),
    Em(Publisher<EmFrame>),
}

struct DeviceState {
    /// Index in [`Scene::devices`].
    scene_index: usize,
    publisher: DevicePublisher,
    name: Name,
    period_ns: f64,
    latency_ns: u64,
    next_frame: u64,
}

impl DeviceState {
    fn t_meas_ns(&self, t0_ns: u64, frame: u64) -> u64 {
        t0_ns + (frame as f64 * self.period_ns).round() as u64
    }
}

/// The running direct-mode simulator.
pub struct DirectSim {
    scene: Scene,
    devices: Vec<DeviceState>,
    tool_names: Vec<Name>,
    sensor_names: Vec<Name>,
    truth: Publisher<TruthFrame>,
    truth_period_ns: u64,
    next_truth: u64,
    health: HealthReporter,
    t0_ns: u64,
    optical: OpticalFrame,
    em: EmFrame,
    truth_frame: TruthFrame,
    skipped_frames: u64,
}

impl DirectSim {
    /// Opens a channel for every device the simulator publishes directly and the truth
    /// channel. Time zero of the scene is `t0_ns` (host clock).
    ///
    /// # Errors
    /// When the deployment has no scene, or a channel cannot be opened (e.g. another
    /// process already publishes a device's frames).
    pub fn open(node: &Node, deployment: &Deployment, t0_ns: u64) -> anyhow::Result<Self> {
        let scene = Scene::new(deployment)?;
        let health = HealthReporter::open(node, PROCESS)?;
        let mut devices = Vec::new();
        for (scene_index, model) in scene.devices.iter().enumerate() {
            if !model.direct {
                continue;
            }
            let service = services::device_frames(&model.name);
            let publisher = match model.kind {
                DeviceKind::Optical => DevicePublisher::Optical(Publisher::open(node, &service)?),
                DeviceKind::Em => DevicePublisher::Em(Publisher::open(node, &service)?),
                // Video devices have no simulator model (the configuration refuses one), and an
                // IMU is only emulated on its wire.
                DeviceKind::Ultrasound | DeviceKind::Imu => continue,
            };
            info!(device = model.name, %service, rate_hz = model.rate_hz, "simulating device");
            devices.push(DeviceState {
                scene_index,
                publisher,
                name: Name::new(&model.name).context("device name")?,
                period_ns: model.frame_period_ns(),
                latency_ns: model.latency_ns,
                next_frame: 0,
            });
        }
        let tool_names = scene
            .tools
            .iter()
            .map(|t| Name::new(&t.name))
            .collect::<Result<_, _>>()
            .context("tool name")?;
        let sensor_names = scene
            .tools
            .iter()
            .map(|t| Name::new(t.em.as_ref().map(|(_, s)| s.as_str()).unwrap_or(&t.name)))
            .collect::<Result<_, _>>()
            .context("sensor name")?;
        let truth = Publisher::open(node, services::SIM_TRUTH)?;
        Ok(Self {
            truth_period_ns: (1e9 / scene.truth_rate_hz).round() as u64,
            scene,
            devices,
            tool_names,
            sensor_names,
            truth,
            next_truth: 0,
            health,
            t0_ns,
            optical: OpticalFrame::EMPTY,
            em: EmFrame::EMPTY,
            truth_frame: TruthFrame::EMPTY,
            skipped_frames: 0,
        })
    }

    /// Publishes everything due until `shutdown` is requested or `until_ns` passes.
    pub fn run(&mut self, shutdown: &Shutdown, until_ns: Option<u64>) {
        self.health.set_state(HealthState::Streaming, "simulating");
        loop {
            let now = clock::now_ns();
            self.publish_due(now);
            self.health.tick(now);
            if until_ns.is_some_and(|end| now >= end) {
                break;
            }
            let next = self.next_due_ns().min(until_ns.unwrap_or(u64::MAX));
            if clock::sleep_until_ns(next, || shutdown.requested()).is_err() || shutdown.requested()
            {
                break;
            }
        }
        self.health
            .set_state(HealthState::Stopping, "shutting down");
    }

    fn next_due_ns(&self) -> u64 {
        let devices = self
            .devices
            .iter()
            .map(|d| d.t_meas_ns(self.t0_ns, d.next_frame) + d.latency_ns);
        let truth = self.t0_ns + self.next_truth * self.truth_period_ns;
        devices.chain(std::iter::once(truth)).min().unwrap_or(truth)
    }

    fn publish_due(&mut self, now: u64) {
        for index in 0..self.devices.len() {
            loop {
                let device = &mut self.devices[index];
                let t_meas = device.t_meas_ns(self.t0_ns, device.next_frame);
                if t_meas + device.latency_ns > now {
                    break;
                }
                if now - t_meas > MAX_BACKLOG_NS {
                    let behind = ((now - self.t0_ns) as f64 / device.period_ns) as u64;
                    self.skipped_frames += behind.saturating_sub(device.next_frame);
                    device.next_frame = behind.max(device.next_frame + 1);
                    warn!(
                        skipped = self.skipped_frames,
                        "simulator fell behind by more than 1 s; skipping frames"
                    );
                    continue;
                }
                let frame = device.next_frame;
                device.next_frame += 1;
                self.publish_frame(index, frame, t_meas, now);
            }
        }
        while self.t0_ns + self.next_truth * self.truth_period_ns <= now {
            let t = self.t0_ns + self.next_truth * self.truth_period_ns;
            if now - t > MAX_BACKLOG_NS {
                self.next_truth = (now - self.t0_ns) / self.truth_period_ns;
                continue;
            }
            self.publish_truth(self.next_truth, t, now);
            self.next_truth += 1;
        }
    }

    fn scene_time_s(&self, t_ns: u64) -> f64 {
        (t_ns - self.t0_ns) as f64 * 1e-9
    }

    fn publish_frame(&mut self, index: usize, frame: u64, t_meas: u64, now: u64) {
        let t_s = self.scene_time_s(t_meas);
        let stamp = posebus_shm_schema::Stamp {
            seq: 0,
            t_meas_ns: t_meas,
            t_arrival_ns: now,
            t_publish_ns: 0,
            device_frame: frame,
            provenance: provenance::SIMULATED,
            reserved: 0,
        };
        let device = &mut self.devices[index];
        let scene_index = device.scene_index;
        let published = match &mut device.publisher {
            DevicePublisher::Optical(publisher) => {
                let out = &mut self.optical;
                *out = OpticalFrame::EMPTY;
                out.stamp = stamp;
                out.device = device.name;
                let names = &self.tool_names;
                self.scene.measure_optical(scene_index, t_s, |m| {
                    out.tools[out.tool_count as usize] = optical_tool(names[m.tool], &m);
                    out.tool_count += 1;
                });
                publisher.publish(out)
            }
            DevicePublisher::Em(publisher) => {
                let out = &mut self.em;
                *out = EmFrame::EMPTY;
                out.stamp = stamp;
                out.device = device.name;
                let names = &self.sensor_names;
                self.scene.measure_em(scene_index, t_s, |c| {
                    out.sensors[out.sensor_count as usize] = em_sensor(names[c.tool], &c);
                    out.sensor_count += 1;
                });
                publisher.publish(out)
            }
        };
        match published {
            Ok(_) => self.health.counters().published += 1,
            Err(e) => {
                self.health.counters().errors += 1;
                warn!("cannot publish a frame: {e}");
            }
        }
    }

    fn publish_truth(&mut self, step: u64, t: u64, now: u64) {
        let t_s = self.scene_time_s(t);
        let out = &mut self.truth_frame;
        *out = TruthFrame::EMPTY;
        out.stamp = posebus_shm_schema::Stamp {
            seq: 0,
            t_meas_ns: t,
            t_arrival_ns: now,
            t_publish_ns: 0,
            device_frame: step,
            provenance: provenance::SIMULATED,
            reserved: 0,
        };
        for tool in 0..self.scene.tools.len() {
            let Some(motion) = self.scene.truth(tool, t_s) else {
                continue;
            };
            let (position_mm, orientation_wxyz) = parts_from_isometry(&motion.tracker_from_tool);
            out.tools[out.tool_count as usize] = TruthTool {
                tracker_from_tool: Pose {
                    position_mm,
                    orientation_wxyz,
                },
                velocity_mm_s: motion.velocity_mm_s.into(),
                angular_velocity_rad_s: motion.angular_velocity_rad_s.into(),
                name: self.tool_names[tool],
                hidden_markers: self.scene.hidden_markers(tool, t_s),
                reserved: 0,
            };
            out.tool_count += 1;
        }
        if self.truth.publish(out).is_err() {
            self.health.counters().errors += 1;
        }
    }
}
