//! `posebus up`: starts a deployment's processes as children and stops them all cleanly.
//!
//! The simulator (when it plays or emulates a device), one `posebus-ndi` per NDI device, the
//! fusion engine and each robot loop run as separate processes, found next to the `posebus` executable. They inherit this
//! process's environment (so `POSEBUS_IPC_PREFIX` selects the namespace), get SIGTERM when
//! `posebus up` ends (also if it is killed), and are given 5 s to stop before SIGKILL.

use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};

use anyhow::Context as _;
use posebus_config::{Deployment, Driver};
use posebus_rt::{Shutdown, clock};
use tracing::{error, info, warn};

use crate::status::StatusBoard;

/// Arguments of `posebus up`.
#[derive(clap::Args)]
pub struct Args {
    /// Deployment file (default: the embedded default deployment: simulator, fusion, robot loop).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop everything after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
}

/// How long children get to exit after SIGTERM before they are killed.
const STOP_GRACE_NS: u64 = 5_000_000_000;

struct Process {
    name: String,
    child: Child,
}

pub fn run(args: &Args) -> ExitCode {
    let deployment = match Deployment::load_or_default(args.config.as_deref()) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::from(2);
        }
    };
    if args.duration.is_some_and(|d| d.is_nan() || d <= 0.0) {
        eprintln!("--duration must be positive");
        return ExitCode::from(2);
    }
    match up(args, &deployment) {
        Ok(code) => code,
        Err(e) => {
            error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

/// The processes of a deployment: (name, executable, arguments).
fn plan(
    deployment: &Deployment,
    config: Option<&Path>,
) -> Vec<(String, &'static str, Vec<String>)> {
    let config_args: Vec<String> = config
        .map(|c| vec!["--config".into(), c.display().to_string()])
        .unwrap_or_default();
    let mut plan = Vec::new();
    if deployment.has_simulated_devices() || deployment.emulated_devices().next().is_some() {
        plan.push(("sim".to_string(), "posebus-sim", config_args.clone()));
    }
    for device in &deployment.devices {
        let driver = match device.driver {
            Driver::Ndi(_) => Some(("ndi", "posebus-ndi")),
            Driver::Us(_) => Some(("us", "posebus-us")),
            Driver::Sim => None,
        };
        if let Some((prefix, exe)) = driver {
            let mut args = config_args.clone();
            args.extend(["--device".to_string(), device.name.clone()]);
            plan.push((format!("{prefix}-{}", device.name), exe, args));
        }
    }
    plan.push(("fusion".to_string(), "posebus-fusion", config_args.clone()));
    if let Some(igtl) = &deployment.igtl {
        let mut args = vec!["igtl".to_string()];
        args.extend(config_args.clone());
        args.extend([
            "--bind".to_string(),
            igtl.bind.clone(),
            "--port".to_string(),
            igtl.port.to_string(),
            "--rate-hz".to_string(),
            igtl.rate_hz.to_string(),
        ]);
        plan.push(("igtl".to_string(), "posebus", args));
    }
    for r in &deployment.robot_loops {
        let mut args = config_args.clone();
        args.extend(["--name".to_string(), r.name.clone()]);
        plan.push((r.name.clone(), "posebus-robot-loop", args));
    }
    plan
}

fn up(args: &Args, deployment: &Deployment) -> anyhow::Result<ExitCode> {
    let shutdown = Shutdown::install()?;
    let bin_dir = std::env::current_exe()?
        .parent()
        .context("the posebus executable has no directory")?
        .to_path_buf();
    let plan = plan(deployment, args.config.as_deref());
    for (_, exe, _) in &plan {
        let path = bin_dir.join(exe);
        anyhow::ensure!(
            path.exists(),
            "{} not found next to posebus: build the whole workspace (cargo build --release --workspace)",
            path.display()
        );
    }
    let node = posebus_transport::create_node("posebus-up")?;
    let names: Vec<String> = plan.iter().map(|(name, _, _)| name.clone()).collect();
    let mut board = StatusBoard::open(&node, deployment, &names)?;

    let mut processes = Vec::new();
    for (name, exe, exe_args) in plan {
        let mut command = Command::new(bin_dir.join(exe));
        command.args(&exe_args).stdin(Stdio::null());
        // SAFETY: prctl is async-signal-safe; the child gets SIGTERM if `posebus up` dies.
        unsafe {
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        match command.spawn() {
            Ok(child) => processes.push(Process { name, child }),
            Err(e) => {
                stop_all(&mut processes);
                anyhow::bail!("cannot start {exe}: {e}");
            }
        }
    }
    let started: Vec<String> = processes
        .iter()
        .map(|p| format!("{} (pid {})", p.name, p.child.id()))
        .collect();
    println!(
        "posebus up: {}: started {}; Ctrl-C stops",
        deployment.origin,
        started.join(", ")
    );

    let start = clock::now_ns();
    let until = args.duration.map(|s| start + (s * 1e9) as u64);
    let mut next_line = start + 1_000_000_000;
    let mut failure = None;
    while !shutdown.requested() && until.is_none_or(|end| clock::now_ns() < end) {
        let _ = clock::sleep_ns(50_000_000, || shutdown.requested());
        board.poll();
        let now = clock::now_ns();
        if now >= next_line {
            println!("{}", board.line((now - start) as f64 * 1e-9));
            next_line += 1_000_000_000;
        }
        if let Some(exited) = processes.iter_mut().find_map(|p| {
            p.child
                .try_wait()
                .ok()
                .flatten()
                .map(|s| (p.name.clone(), s))
        }) {
            failure = Some(format!("{} exited unexpectedly ({})", exited.0, exited.1));
            break;
        }
    }
    if let Some(f) = &failure {
        error!("{f}; stopping the deployment");
    }
    let clean = stop_all(&mut processes);
    match (failure, clean) {
        (None, true) => Ok(ExitCode::SUCCESS),
        (None, false) => Ok(ExitCode::from(1)),
        (Some(_), _) => Ok(ExitCode::from(1)),
    }
}

/// Sends SIGTERM to every running child, waits up to [`STOP_GRACE_NS`], kills the rest.
/// Returns whether every child exited successfully.
fn stop_all(processes: &mut [Process]) -> bool {
    for p in processes.iter_mut() {
        if p.child.try_wait().ok().flatten().is_none() {
            // SAFETY: kill with a valid pid and signal.
            unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
        }
    }
    let deadline = clock::now_ns() + STOP_GRACE_NS;
    let mut clean = true;
    for p in processes.iter_mut() {
        let status = loop {
            match p.child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) if clock::now_ns() < deadline => {
                    let _ = clock::sleep_ns(20_000_000, || false);
                }
                _ => break None,
            }
        };
        match status {
            Some(s) if s.success() => info!("{} stopped", p.name),
            Some(s) => {
                warn!("{} stopped with {s}", p.name);
                clean = false;
            }
            None => {
                warn!("{} did not stop within 5 s: killing it", p.name);
                let _ = p.child.kill();
                let _ = p.child.wait();
                clean = false;
            }
        }
    }
    clean
}
