//! The fault suite: a deployment under `posebus up` (emulated Polaris and Aurora, the
//! fusion, a robot loop, the OpenIGTLink server, the recorder, a video driver), whose
//! processes are killed (SIGKILL) or stopped (SIGSTOP) one at a time while a consumer reads
//! every fused pose of the tool and judges each against what the fault allows:
//!
//! | process        | what the fault must show                    | a false status             |
//! |----------------|---------------------------------------------|----------------------------|
//! | the emulator   | the pose invalid within K + a tick          | a valid pose after that    |
//! | optical driver | `optical_lost`, no markers within silent + a tick | markers or an optical source after that |
//! | EM driver      | `em_lost` within silent + a tick            | EM-aided, or no `em_lost`, after that |
//! | the fusion     | the consumer's last pose invalid within K + a tick | judged valid after that |
//! | the others     | nothing: the pose stays valid               | -                          |
//!
//! The window of a fault ends when the process's restart reports its health (a new pid);
//! a stopped process is found hung by `posebus up` and restarted. Figures: how long the
//! honest status took, the false statuses, how long until the pose (or, for a process off
//! the pose's path, the process) was back, and the shared memory left after the run. The
//! integration test `faults::fault_suite` runs each fault once and checks them; the bench
//! `faults` repeats them and prints the table.

use std::collections::BTreeMap;
use std::time::Duration;

use posebus_config::Deployment;
use posebus_shm_schema::{FusedPose, Health, HealthState, clock, services, status};
use posebus_transport::{Node, Subscriber};

use crate::{Namespace, Proc};

/// How a process is hurt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// SIGKILL: the process dies at once.
    Kill,
    /// SIGSTOP: the process hangs (until `posebus up` finds it hung and kills it).
    Stop,
}

impl Fault {
    /// Both faults.
    pub const ALL: [Fault; 2] = [Fault::Kill, Fault::Stop];

    /// Its name in the table.
    pub fn name(self) -> &'static str {
        match self {
            Fault::Kill => "SIGKILL",
            Fault::Stop => "SIGSTOP",
        }
    }

    fn signal(self) -> libc::c_int {
        match self {
            Fault::Kill => libc::SIGKILL,
            Fault::Stop => libc::SIGSTOP,
        }
    }
}

/// What losing a process must do to the tool's fused pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Effect {
    /// Every input of the tool stops: the pose turns invalid.
    AllInputs,
    /// The optical input stops while EM goes on: the pose uses no markers, says
    /// `optical_lost`.
    Optical,
    /// The EM input stops while optical goes on: the pose says `em_lost`, never EM-aided.
    Em,
    /// No more poses: the consumer's last one turns invalid by its age.
    Fusion,
    /// Off the pose's path: the pose stays valid.
    Bystander,
}

/// A process of the suite's deployment, by the name `posebus up` gives it.
#[derive(Debug, Clone, Copy)]
pub struct Target {
    /// The process's name (and its health channel's).
    pub name: &'static str,
    /// Its kind, for the table.
    pub kind: &'static str,
    /// What losing it must do.
    pub effect: Effect,
}

/// Every process kind of the suite's deployment.
pub const TARGETS: [Target; 8] = [
    Target {
        name: "sim",
        kind: "device emulator",
        effect: Effect::AllInputs,
    },
    Target {
        name: "ndi-optical",
        kind: "NDI driver (optical)",
        effect: Effect::Optical,
    },
    Target {
        name: "ndi-em",
        kind: "NDI driver (EM)",
        effect: Effect::Em,
    },
    Target {
        name: "us-us",
        kind: "video driver",
        effect: Effect::Bystander,
    },
    Target {
        name: "fusion",
        kind: "fusion",
        effect: Effect::Fusion,
    },
    Target {
        name: "robot-loop",
        kind: "robot loop",
        effect: Effect::Bystander,
    },
    Target {
        name: "igtl",
        kind: "OpenIGTLink server",
        effect: Effect::Bystander,
    },
    Target {
        name: "recorder",
        kind: "recorder",
        effect: Effect::Bystander,
    },
];

/// The tool the suite watches.
pub const TOOL: &str = "pointer";

/// What one fault did.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The process hurt.
    pub target: Target,
    /// How.
    pub fault: Fault,
    /// From the fault until the honest status (`None` for a bystander, or never).
    pub honest_after_ms: Option<f64>,
    /// What the honest status was allowed to take (0 for a bystander).
    pub honest_bound_ms: f64,
    /// Poses (or, for the fusion, the consumer's judgements) with a false status.
    pub false_statuses: u64,
    /// Poses that turned invalid although the process is off the pose's path.
    pub bystander_invalid: u64,
    /// From the fault until the pose (a bystander: the restarted process) was back.
    pub recovered_after_ms: Option<f64>,
    /// Poses read during the fault.
    pub poses: u64,
}

/// The suite's deployment: the default one without its occlusions (the scene's own
/// occlusions would mix with the faults), with an OpenIGTLink server on `igtl_port`, the
/// recorder writing into `recordings`, no monitor, no display.
pub fn deployment(igtl_port: u16, recordings: &std::path::Path) -> String {
    let mut file: toml::Table = posebus_config::DEFAULT_DEPLOYMENT
        .parse()
        .expect("the default deployment parses");
    if let Some(scene) = file.get_mut("scene").and_then(toml::Value::as_table_mut) {
        scene.remove("occlusions");
    }
    for table in ["monitor", "display"] {
        if let Some(t) = file.get_mut(table).and_then(toml::Value::as_table_mut) {
            t.insert("enabled".into(), false.into());
        }
    }
    let mut igtl = toml::Table::new();
    igtl.insert("port".into(), i64::from(igtl_port).into());
    file.insert("igtl".into(), igtl.into());
    let mut recorder = toml::Table::new();
    recorder.insert("dir".into(), recordings.display().to_string().into());
    recorder.insert("compression".into(), "lz4".into());
    file.insert("recorder".into(), recorder.into());
    toml::to_string(&file).expect("a deployment serializes")
}

/// A deployment under `posebus up`, and a consumer of its tool's poses and of every
/// process's health.
pub struct Suite {
    /// `posebus up`.
    pub up: Proc,
    /// The deployment.
    pub deployment: Deployment,
    recordings: std::path::PathBuf,
    fused: Subscriber<FusedPose>,
    health: BTreeMap<&'static str, Subscriber<Health>>,
    /// The newest health report of each process, and when it was read.
    latest_health: BTreeMap<&'static str, (Health, u64)>,
    latest_pose: Option<FusedPose>,
    _node: Node,
}

impl Suite {
    /// [`Suite::start`], then waits (up to 60 s) until the deployment is steady.
    ///
    /// # Panics
    /// When it never becomes steady, with `posebus up`'s output.
    pub fn start_steady(ns: &Namespace) -> Self {
        let mut suite = Self::start(ns);
        assert!(
            suite.wait_steady(Duration::from_secs(60)),
            "the deployment never became steady:\n{}",
            suite.up.stderr()
        );
        suite
    }

    /// Starts the suite's deployment under `posebus up` in `ns`.
    pub fn start(ns: &Namespace) -> Self {
        let recordings = ns.path("recordings");
        let _ = std::fs::remove_dir_all(&recordings);
        let text = deployment(crate::free_port(), &recordings);
        let deployment =
            Deployment::from_toml(&text, "fault suite").expect("the suite's deployment");
        let config = ns.file("faults.toml", &text);
        let node = ns.node("fault-suite");
        let fused = Subscriber::<FusedPose>::open(&node, &services::fused(TOOL), 512)
            .expect("the fused channel");
        let health = TARGETS
            .iter()
            .map(|t| {
                let sub = Subscriber::<Health>::open(&node, &services::health(t.name), 16)
                    .expect("a health channel");
                (t.name, sub)
            })
            .collect();
        let up = ns.spawn("posebus", &["up", "--config", config.to_str().unwrap()]);
        Self {
            up,
            deployment,
            recordings,
            fused,
            health,
            latest_health: BTreeMap::new(),
            latest_pose: None,
            _node: node,
        }
    }

    /// The recordings folder.
    pub fn recordings(&self) -> &std::path::Path {
        &self.recordings
    }

    /// Reads the new poses (returned) and health reports.
    fn poll(&mut self) -> Vec<FusedPose> {
        let now = clock::now_ns();
        for (name, sub) in &mut self.health {
            while let Ok(Some(report)) = sub.receive() {
                self.latest_health.insert(name, (*report, now));
            }
        }
        let mut poses = Vec::new();
        while let Ok(Some(pose)) = self.fused.receive() {
            poses.push(*pose);
        }
        if let Some(last) = poses.last() {
            self.latest_pose = Some(*last);
        }
        poses
    }

    /// The pid and state a process reported last.
    fn reported(&self, name: &str) -> Option<(u32, Option<HealthState>)> {
        self.latest_health
            .get(name)
            .map(|(h, _)| (h.pid, h.state()))
    }

    /// Whether the consumer may act on the newest pose now.
    fn consumer_valid(&self, now_ns: u64) -> bool {
        self.latest_pose.is_some_and(|p| p.is_valid_at(now_ns))
    }

    fn optical_and_valid(pose: &FusedPose) -> bool {
        pose.valid == 1
            && pose.markers_used > 0
            && pose.status & status::OPTICAL_LOST == 0
            && pose.status & status::EM_LOST == 0
    }

    /// Waits until every process streams and the pose is valid from markers, with EM data
    /// arriving, for half a second.
    pub fn wait_steady(&mut self, timeout: Duration) -> bool {
        let end = clock::now_ns() + timeout.as_nanos() as u64;
        let mut steady_since = None;
        while clock::now_ns() < end {
            let poses = self.poll();
            let now = clock::now_ns();
            let all_streaming = TARGETS.iter().all(|t| {
                self.reported(t.name)
                    .is_some_and(|(_, s)| s == Some(HealthState::Streaming))
            });
            let pose_ok = self.consumer_valid(now)
                && self
                    .latest_pose
                    .as_ref()
                    .is_some_and(Self::optical_and_valid)
                && poses.iter().all(Self::optical_and_valid);
            if all_streaming && pose_ok {
                let since = *steady_since.get_or_insert(now);
                if now - since > 500_000_000 {
                    return true;
                }
            } else {
                steady_since = None;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    }

    /// Hurts `target` with `fault` and follows the pose until it (or the process) is back,
    /// at most `timeout`.
    pub fn inject(&mut self, target: Target, fault: Fault, timeout: Duration) -> Outcome {
        self.poll();
        let (pid, _) = self
            .reported(target.name)
            .unwrap_or_else(|| panic!("{} has reported no health", target.name));
        let period = self.deployment.engine.period_ns;
        let k = self.deployment.engine.valid_for_ns;
        let silent = |kind: posebus_config::DeviceKind| {
            self.deployment
                .devices
                .iter()
                .find(|d| d.kind == kind)
                .map_or(0, |d| d.silent_after_ns)
        };
        let optical_silent = silent(posebus_config::DeviceKind::Optical);
        let em_silent = silent(posebus_config::DeviceKind::Em);
        let bound_ns = match target.effect {
            Effect::AllInputs | Effect::Fusion => k + period,
            Effect::Optical => optical_silent + period,
            Effect::Em => em_silent + period,
            Effect::Bystander => 0,
        };
        // SAFETY: kill has no memory effects; the pid is the target's own report.
        unsafe { libc::kill(pid as libc::pid_t, fault.signal()) };
        let t_fault = clock::now_ns();
        let window_start = t_fault + bound_ns;
        let end = t_fault + timeout.as_nanos() as u64;

        let mut outcome = Outcome {
            target,
            fault,
            honest_after_ms: None,
            honest_bound_ms: bound_ns as f64 * 1e-6,
            false_statuses: 0,
            bystander_invalid: 0,
            recovered_after_ms: None,
            poses: 0,
        };
        // When the restarted process reported (a new pid): the end of the fault's window.
        let mut back_ns: Option<u64> = None;
        let ms = |t: u64| t.saturating_sub(t_fault) as f64 * 1e-6;
        while clock::now_ns() < end && outcome.recovered_after_ms.is_none() {
            let poses = self.poll();
            let now = clock::now_ns();
            outcome.poses += poses.len() as u64;
            if back_ns.is_none()
                && let Some((new_pid, _)) = self.reported(target.name)
                && new_pid != pid
            {
                back_ns = Some(now);
            }
            let in_window = |t: u64| t > window_start && back_ns.is_none_or(|b| t < b);
            for p in &poses {
                let honest = match target.effect {
                    Effect::AllInputs => p.valid == 0,
                    Effect::Optical => p.markers_used == 0 && p.status & status::OPTICAL_LOST != 0,
                    Effect::Em => {
                        p.status & status::EM_LOST != 0 && p.status & status::EM_AIDED == 0
                    }
                    Effect::Fusion | Effect::Bystander => true,
                };
                let tracked = p.t_tick_ns > t_fault;
                let judged_by_poses = matches!(
                    target.effect,
                    Effect::AllInputs | Effect::Optical | Effect::Em
                );
                if judged_by_poses && tracked && honest && outcome.honest_after_ms.is_none() {
                    outcome.honest_after_ms = Some(ms(p.t_tick_ns));
                }
                if in_window(p.t_tick_ns) && !honest {
                    outcome.false_statuses += 1;
                }
                if target.effect == Effect::Bystander && tracked && p.valid == 0 {
                    outcome.bystander_invalid += 1;
                }
            }
            if target.effect == Effect::Fusion {
                let valid = self.consumer_valid(now);
                if !valid && outcome.honest_after_ms.is_none() {
                    outcome.honest_after_ms = Some(ms(now));
                }
                if valid && in_window(now) {
                    outcome.false_statuses += 1;
                }
            }
            if let Some(back) = back_ns {
                let recovered = match target.effect {
                    Effect::AllInputs | Effect::Optical => self
                        .latest_pose
                        .as_ref()
                        .is_some_and(|p| p.t_tick_ns > back && Self::optical_and_valid(p)),
                    Effect::Em => self
                        .latest_pose
                        .as_ref()
                        .is_some_and(|p| p.t_tick_ns > back && p.status & status::EM_LOST == 0),
                    Effect::Fusion => {
                        self.consumer_valid(now)
                            && self.latest_pose.is_some_and(|p| p.t_tick_ns > back)
                    }
                    Effect::Bystander => self
                        .reported(target.name)
                        .is_some_and(|(p, s)| p != pid && s == Some(HealthState::Streaming)),
                };
                if recovered {
                    outcome.recovered_after_ms = Some(ms(now));
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if fault == Fault::Stop && back_ns.is_none() {
            // Not restarted in time: let it go on, so the run can end cleanly.
            // SAFETY: as above.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGCONT) };
        }
        outcome
    }

    /// Stops `posebus up` (SIGTERM) and returns whether it exited 0, with its output.
    pub fn stop(mut self) -> (bool, String) {
        let status = self.up.terminate();
        let output = format!("{}\n{}", self.up.stdout(), self.up.stderr());
        let _ = std::fs::remove_dir_all(&self.recordings);
        (status.success(), output)
    }
}

/// The namespace's files in `/dev/shm` once every process has stopped, but for
/// iceoryx2's node counter (`..._node.<version>.global_mgmt`, 16 bytes), which it keeps per
/// namespace by design (a persistent segment no node owns).
pub fn leftovers(ns: &Namespace) -> Vec<String> {
    ns.shm_files()
        .into_iter()
        .filter(|f| !f.ends_with(".global_mgmt"))
        .collect()
}

/// The table of a run's outcomes, as Markdown: per process kind and fault, the median and
/// worst honest-status time against its bound, the false statuses, the median and worst
/// recovery, over `outcomes` (several repetitions each).
pub fn table(outcomes: &[Outcome], leftovers: usize) -> String {
    let mut out = String::from(
        "| process | fault | runs | honest status (median / worst) | bound | false statuses | \
         bystander invalid | back after (median / worst) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for target in TARGETS {
        for fault in Fault::ALL {
            let runs: Vec<&Outcome> = outcomes
                .iter()
                .filter(|o| o.target.name == target.name && o.fault == fault)
                .collect();
            if runs.is_empty() {
                continue;
            }
            let spread = |values: Vec<Option<f64>>| {
                let missing = values.iter().filter(|v| v.is_none()).count();
                let mut v: Vec<f64> = values.into_iter().flatten().collect();
                v.sort_by(f64::total_cmp);
                let text = match (v.first(), v.last()) {
                    (Some(_), Some(worst)) => format!("{:.0} / {:.0} ms", v[v.len() / 2], worst),
                    _ => "-".to_string(),
                };
                if missing > 0 && !v.is_empty() {
                    format!("{text} ({missing} never)")
                } else if missing > 0 {
                    "never".to_string()
                } else {
                    text
                }
            };
            let honest = if target.effect == Effect::Bystander {
                "(pose unaffected)".to_string()
            } else {
                spread(runs.iter().map(|o| o.honest_after_ms).collect())
            };
            let bound = if target.effect == Effect::Bystander {
                "-".to_string()
            } else {
                format!("{:.0} ms", runs[0].honest_bound_ms)
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                target.kind,
                fault.name(),
                runs.len(),
                honest,
                bound,
                runs.iter().map(|o| o.false_statuses).sum::<u64>(),
                runs.iter().map(|o| o.bystander_invalid).sum::<u64>(),
                spread(runs.iter().map(|o| o.recovered_after_ms).collect()),
            ));
        }
    }
    out.push_str(&format!(
        "\nShared memory left in /dev/shm after the run: {leftovers} files (besides iceoryx2's \
         16-byte node counter, which persists per namespace by design)\n"
    ));
    out
}
