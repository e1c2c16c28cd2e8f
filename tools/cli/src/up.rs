//! `posebus up`: starts a deployment's processes as children and stops them all cleanly.
//!
//! The simulator (when it plays or emulates a device), one driver per NDI or video device,
//! the fusion engine, each robot loop, and the OpenIGTLink server, the recorder and the
//! headless monitor when the deployment has them run as separate processes (see
//! [`crate::plan`]), found next to the `posebus` executable. They inherit this process's
//! environment (so `POSEBUS_IPC_PREFIX` selects the namespace; not a service manager's
//! notify socket), get SIGTERM when `posebus up` ends (also if it is killed), and are
//! given 5 s to stop before SIGKILL. The resources of children that died are removed.
//!
//! The navigation display (`[display]` in the deployment) is started only when a screen is
//! available (`DISPLAY` or `WAYLAND_DISPLAY` set); without one `posebus up` says so and runs
//! the rest (`posebus-display --headless --snapshot FILE.png` renders the view off-screen).
//! Supervision (`[supervision]` in the deployment): a process that ends is restarted after
//! a backoff (250 ms, doubling while it keeps ending within 10 s of its start, up to 8 s),
//! unless it is named in `stop_on_exit`, whose end stops the deployment. A streaming
//! process whose health reports stop (hung, e.g. stopped with SIGSTOP) is killed after
//! `hung_after_ms` and restarted. The viewers (the display, the monitor) ending with
//! success (a window closed) are left ended.

use std::net::ToSocketAddrs as _;
use std::os::unix::process::CommandExt as _;
use std::path::Path;
use std::process::{Child, Command, ExitCode, Stdio};

use anyhow::Context as _;
use posebus_config::{Deployment, DeploymentArgs, Driver, NdiLink};
use posebus_rt::Shutdown;
use posebus_shm_schema::{HealthState, clock};
use tracing::{error, info, warn};

use crate::plan::{Planned, plan};
use crate::status::StatusBoard;

/// Arguments of `posebus up`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
}

/// How long children get to exit after SIGTERM before they are killed.
const STOP_GRACE_NS: u64 = 5_000_000_000;

struct Process {
    planned: Planned,
    child: Child,
    /// When the running child started, host clock.
    started_ns: u64,
    restarts: u32,
    /// The wait before the next restart.
    backoff_ns: u64,
    /// When the ended child is to be started again (`None`: it runs).
    restart_at_ns: Option<u64>,
}

/// Whether a screen is available to the display (X11 or Wayland).
fn screen_available() -> bool {
    ["DISPLAY", "WAYLAND_DISPLAY"]
        .iter()
        .any(|v| std::env::var_os(v).is_some_and(|s| !s.is_empty()))
}

pub fn run(args: &Args) -> ExitCode {
    let deployment = match args.deployment.load("posebus up") {
        Ok(d) => d,
        Err(code) => return code,
    };
    match up(args, &deployment) {
        Ok(code) => code,
        Err(e) => {
            error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

/// The name of this run's monitor report folder: unique per host and start.
fn run_name() -> String {
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format!("run-{unix_s}-{}", std::process::id())
}

fn up(args: &Args, deployment: &Deployment) -> anyhow::Result<ExitCode> {
    let shutdown = Shutdown::install()?;
    let bin_dir = std::env::current_exe()?
        .parent()
        .context("the posebus executable has no directory")?
        .to_path_buf();
    let screen = screen_available();
    if deployment.display.as_ref().is_some_and(|d| d.enabled) && !screen {
        info!(
            "no screen (DISPLAY and WAYLAND_DISPLAY are unset): the navigation display is not started; \
             `posebus-display --headless --snapshot view.png` renders it off-screen"
        );
    }
    let plan = plan(
        deployment,
        args.deployment.config.as_deref(),
        screen,
        &run_name(),
    );
    for Planned { exe, .. } in &plan {
        let path = bin_dir.join(exe);
        anyhow::ensure!(
            path.exists(),
            "{} not found next to posebus: build the whole workspace (cargo build --release --workspace)",
            path.display()
        );
    }
    let node = posebus_transport::create_node("posebus-up")?;
    if let Some(p) = plan.iter().find(|p| p.name == "monitor") {
        info!(
            "the latency monitor writes its report to {} when the deployment stops",
            p.args.last().map_or("?", String::as_str)
        );
    }
    let names: Vec<String> = plan.iter().map(|p| p.name.clone()).collect();
    let mut board = StatusBoard::open(&node, deployment, &names)?;

    for name in &deployment.supervision.stop_on_exit {
        anyhow::ensure!(
            plan.iter().any(|p| &p.name == name),
            "supervision.stop_on_exit names {name:?}, which is not a process of this deployment \
             (they are: {})",
            plan.iter()
                .map(|p| p.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let supervision = &deployment.supervision;
    let mut processes: Vec<Process> = Vec::new();
    for planned in plan {
        match start(&bin_dir, &planned, deployment) {
            Ok(child) => processes.push(Process {
                planned,
                child,
                started_ns: clock::now_ns(),
                restarts: 0,
                backoff_ns: supervision.restart_backoff_ns,
                restart_at_ns: None,
            }),
            Err(e) => {
                stop_all(&mut processes);
                anyhow::bail!("cannot start {}: {e}", planned.exe);
            }
        }
    }
    let started: Vec<String> = processes
        .iter()
        .map(|p| format!("{} (pid {})", p.planned.name, p.child.id()))
        .collect();
    println!(
        "posebus up: {}: started {}; Ctrl-C stops",
        deployment.origin,
        started.join(", ")
    );

    let start = clock::now_ns();
    let until = args.deployment.until_ns(start);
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
        if let Some(f) = supervise(&mut processes, &mut board, deployment, &bin_dir, now) {
            failure = Some(f);
            break;
        }
    }
    if let Some(f) = &failure {
        error!("{f}; stopping the deployment");
    }
    let clean = stop_all(&mut processes);
    // A child killed at the stop (or earlier, and not restarted) leaves no shared memory.
    remove_dead_nodes();
    match (failure, clean) {
        (None, true) => Ok(ExitCode::SUCCESS),
        (None, false) => Ok(ExitCode::from(1)),
        (Some(_), _) => Ok(ExitCode::from(1)),
    }
}

/// One round of supervision at `now`: ended processes restarted (or the deployment
/// stopped, for those in `stop_on_exit`), hung ones killed, due restarts made. Returns why
/// the deployment must stop, if it must.
fn supervise(
    processes: &mut Vec<Process>,
    board: &mut StatusBoard,
    deployment: &Deployment,
    bin_dir: &Path,
    now: u64,
) -> Option<String> {
    let supervision = &deployment.supervision;
    let mut index = 0;
    while index < processes.len() {
        let p = &mut processes[index];
        let name = p.planned.name.clone();
        if let Some(at) = p.restart_at_ns {
            if now >= at {
                match start(bin_dir, &p.planned, deployment) {
                    Ok(child) => {
                        p.child = child;
                        p.started_ns = clock::now_ns();
                        p.restart_at_ns = None;
                        info!(
                            "{name} restarted (pid {}, restart {})",
                            p.child.id(),
                            p.restarts
                        );
                    }
                    Err(e) => {
                        warn!("cannot restart {name}: {e}");
                        p.restart_at_ns = Some(now + p.backoff_ns);
                    }
                }
            }
            index += 1;
            continue;
        }
        match p.child.try_wait() {
            Ok(Some(status)) if p.planned.viewer && status.success() => {
                info!("{name} ended; the deployment keeps running");
                board.forget(&name);
                processes.remove(index);
                continue;
            }
            Ok(Some(status)) => {
                // Its channels are freed for the restart, its shared memory released.
                remove_dead_nodes();
                if supervision.stop_on_exit.contains(&name) {
                    return Some(format!("{name} exited unexpectedly ({status})"));
                }
                // A process that ran a while before failing starts again from the first
                // backoff; one that keeps failing waits longer each time.
                if now.saturating_sub(p.started_ns) > RESTART_RESET_NS {
                    p.backoff_ns = supervision.restart_backoff_ns;
                } else if p.restarts > 0 {
                    p.backoff_ns = (2 * p.backoff_ns).min(supervision.restart_backoff_max_ns);
                }
                p.restarts += 1;
                p.restart_at_ns = Some(now + p.backoff_ns);
                warn!(
                    "{name} exited ({status}); restarting it in {} ms",
                    p.backoff_ns / 1_000_000
                );
                board.supervised(&name, "restarting", p.restarts);
            }
            Ok(None) => {
                let hung = board.health_of(&name, now).is_some_and(|(report, silent)| {
                    report.state() == Some(HealthState::Streaming)
                        && silent > supervision.hung_after_ns
                });
                if hung {
                    warn!(
                        "{name} is hung (no health report for {} ms while streaming): killing it",
                        supervision.hung_after_ns / 1_000_000
                    );
                    let _ = p.child.kill();
                    board.supervised(&name, "hung", p.restarts);
                }
            }
            Err(e) => warn!("cannot check {name}: {e}"),
        }
        index += 1;
    }
    None
}

fn remove_dead_nodes() {
    match posebus_transport::remove_dead_nodes() {
        Ok(0) => {}
        Ok(n) => info!("removed the resources of {n} dead node(s)"),
        Err(e) => warn!("cannot remove dead nodes: {e}"),
    }
}

/// A process that ran this long before it ended (well past a start-up: it was working, not
/// failing to start) gets the first backoff again.
const RESTART_RESET_NS: u64 = 10_000_000_000;

/// Starts a planned process, next to `posebus` in `bin_dir`; for the simulator, returns once
/// its emulated devices' links exist, so that the drivers started next find them.
fn start(bin_dir: &Path, planned: &Planned, deployment: &Deployment) -> std::io::Result<Child> {
    let mut command = Command::new(bin_dir.join(planned.exe));
    command.args(&planned.args).stdin(Stdio::null());
    // The service manager of `posebus up` (if any) supervises `posebus up`, not its children.
    for variable in ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"] {
        command.env_remove(variable);
    }
    // SAFETY: prctl is async-signal-safe; the child gets SIGTERM if `posebus up` dies.
    unsafe {
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = command.spawn()?;
    if planned.is_simulator() {
        wait_for_emulated_links(deployment, &mut child);
    }
    Ok(child)
}

/// How long `posebus up` waits for the simulator to create its emulated devices' links.
const EMULATOR_START_NS: u64 = 10_000_000_000;

/// Waits until every emulated device can be reached (its terminal's link exists, its TCP
/// port accepts a connection), the simulator exits or [`EMULATOR_START_NS`] passes (then
/// the drivers start anyway and report what they find).
fn wait_for_emulated_links(deployment: &Deployment, simulator: &mut std::process::Child) {
    /// Where an emulated device is reached.
    enum Reach<'a> {
        /// A terminal's link.
        Terminal(&'a Path),
        /// A TCP port.
        Tcp(&'a str, u16),
    }
    let endpoints: Vec<Reach<'_>> = deployment
        .emulated_devices()
        .filter_map(|(device, _)| match &device.driver {
            Driver::Ndi(ndi) => Some(match &ndi.link {
                NdiLink::Serial { port, .. } => Reach::Terminal(port),
                NdiLink::Tcp { host, port } => Reach::Tcp(host, *port),
            }),
            Driver::Xsens(xsens) => Some(Reach::Terminal(&xsens.port)),
            Driver::Sim | Driver::Us(_) => None,
        })
        .collect();
    let reachable = |endpoint: &Reach<'_>| match *endpoint {
        Reach::Terminal(port) => port.exists(),
        // The emulator serves one connection at a time: this one closes at once.
        Reach::Tcp(host, port) => (host, port)
            .to_socket_addrs()
            .ok()
            .and_then(|mut addresses| addresses.next())
            .is_some_and(|address| {
                std::net::TcpStream::connect_timeout(
                    &address,
                    std::time::Duration::from_millis(100),
                )
                .is_ok()
            }),
    };
    let deadline = clock::now_ns() + EMULATOR_START_NS;
    while !endpoints.iter().all(reachable)
        && clock::now_ns() < deadline
        && simulator.try_wait().ok().flatten().is_none()
    {
        let _ = clock::sleep_ns(10_000_000, || false);
    }
}

/// Stops every child: first everything but the simulator, then the simulator, whose
/// emulated devices the drivers read (a device that vanished before its driver stopped
/// would look like a pulled cable to the driver). Returns whether every child exited
/// successfully.
fn stop_all(processes: &mut [Process]) -> bool {
    let simulators = processes
        .iter()
        .take_while(|p| p.planned.is_simulator())
        .count();
    let (simulator, others) = processes.split_at_mut(simulators);
    let others_clean = stop_wave(others);
    stop_wave(simulator) && others_clean
}

/// Sends SIGTERM to every running child of `processes`, waits up to [`STOP_GRACE_NS`],
/// kills the rest. Returns whether every one exited successfully.
fn stop_wave(processes: &mut [Process]) -> bool {
    // A process waiting to be restarted has already been reported and is not restarted.
    let running = |p: &&mut Process| p.restart_at_ns.is_none();
    for p in processes.iter_mut().filter(running) {
        if p.child.try_wait().ok().flatten().is_none() {
            // SAFETY: kill with a valid pid and signal.
            unsafe { libc::kill(p.child.id() as libc::pid_t, libc::SIGTERM) };
        }
    }
    let deadline = clock::now_ns() + STOP_GRACE_NS;
    let mut clean = true;
    for p in processes.iter_mut().filter(running) {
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
            Some(s) if s.success() => info!("{} stopped", p.planned.name),
            Some(s) => {
                warn!("{} stopped with {s}", p.planned.name);
                clean = false;
            }
            None => {
                warn!("{} did not stop within 5 s: killing it", p.planned.name);
                let _ = p.child.kill();
                let _ = p.child.wait();
                clean = false;
            }
        }
    }
    clean
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_monitor_reports_into_a_folder_of_its_own_and_never_stops_the_deployment() {
        let mut deployment = Deployment::embedded_default();
        let planned = plan(&deployment, None, false, "run-1-2");
        let monitor = planned.iter().find(|p| p.name == "monitor").unwrap();
        let report = deployment
            .monitor
            .as_ref()
            .unwrap()
            .report_dir
            .join("run-1-2");
        assert_eq!(monitor.exe, "posebus");
        assert_eq!(
            monitor.args,
            ["monitor", "--report", report.to_str().unwrap()]
        );
        assert!(monitor.viewer);
        assert_ne!(run_name(), "");
        deployment.monitor.as_mut().unwrap().enabled = false;
        let planned = plan(&deployment, None, false, "r");
        assert!(planned.iter().all(|p| p.name != "monitor"));
    }
}
