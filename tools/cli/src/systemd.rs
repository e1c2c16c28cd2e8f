//! `posebus systemd --config FILE --out DIR`: writes one systemd service per process of a
//! deployment (the processes `posebus up` starts) and `posebus.target`, which groups them.
//!
//! Every service is `Type=notify`: the process says `READY=1` when it streams and pings
//! `WATCHDOG=1` from its main loop (see `posebus_transport::HealthReporter`), so systemd
//! restarts a process that crashed (`Restart=on-failure`) or hung (`WatchdogSec=`, the
//! deployment's `supervision.hung_after_ms`). Processes that ask for real-time scheduling in
//! the deployment get it from the unit too (`CPUAffinity=`, `CPUSchedulingPolicy=fifo`,
//! `LimitRTPRIO=`, `LimitMEMLOCK=infinity`), as the kernel requires of an unprivileged
//! process. All share the runtime directory `/run/posebus` (the emulators' pseudo-terminals,
//! reports), kept while any of them runs. The navigation display is not written: it belongs
//! to a desktop session, not to the system manager.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use posebus_config::{Deployment, Driver};
use posebus_rt::RealtimeRequest;

use crate::plan::{Planned, plan};

/// Arguments of `posebus systemd`.
#[derive(clap::Args)]
pub struct Args {
    /// Deployment file (default: the embedded default deployment); the units name it by
    /// its absolute path.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The folder to write the units into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Where the posebus executables are (default: the folder of this `posebus`).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Run the services as this user (`User=`; in the `dialout` group for serial ports).
    #[arg(long)]
    user: Option<String>,
}

/// The name of the target that groups a deployment's services.
pub const TARGET: &str = "posebus.target";

/// The runtime directory every service shares, under `/run`.
const RUNTIME_DIRECTORY: &str = "posebus";

pub fn run(args: &Args) -> ExitCode {
    let deployment =
        match posebus_config::load_for_process(args.config.as_deref(), "posebus systemd") {
            Ok(d) => d,
            Err(code) => return code,
        };
    match write_units(args, &deployment) {
        Ok(written) => {
            for path in &written {
                println!("{}", path.display());
            }
            eprintln!(
                "posebus systemd: {} files in {}; install with `cp {}/* /etc/systemd/system/ && \
                 systemctl daemon-reload && systemctl start {TARGET}`",
                written.len(),
                args.out.display(),
                args.out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("posebus systemd: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn write_units(args: &Args, deployment: &Deployment) -> anyhow::Result<Vec<PathBuf>> {
    let config = args
        .config
        .as_deref()
        .map(|c| std::fs::canonicalize(c).with_context(|| format!("resolving {}", c.display())))
        .transpose()?;
    let bin_dir = match &args.bin_dir {
        Some(dir) => std::path::absolute(dir)?,
        None => std::env::current_exe()?
            .parent()
            .context("the posebus executable has no directory")?
            .to_path_buf(),
    };
    let units = units(
        deployment,
        config.as_deref(),
        &bin_dir,
        args.user.as_deref(),
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut written = Vec::new();
    for (name, text) in units {
        let path = args.out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// The unit name of a planned process.
fn service_name(planned: &Planned) -> String {
    format!("posebus-{}.service", planned.name)
}

/// Every unit of the deployment as (file name, text): the services, then the target.
fn units(
    deployment: &Deployment,
    config: Option<&Path>,
    bin_dir: &Path,
    user: Option<&str>,
) -> Vec<(String, String)> {
    let processes: Vec<Planned> = plan(deployment, config, false, SERVICE_RUN);
    let simulator = processes
        .iter()
        .find(|p| p.is_simulator())
        .map(service_name);
    let mut units: Vec<(String, String)> = processes
        .iter()
        .map(|p| {
            let after = match (&simulator, p.name.as_str()) {
                (_, "sim") => None,
                // Consumers of fused poses start once the fusion is ready.
                (_, "igtl" | "bridge" | "monitor" | "recorder") => {
                    Some("posebus-fusion.service".to_string())
                }
                _ if deployment.robot_loops.iter().any(|r| r.name == p.name) => {
                    Some("posebus-fusion.service".to_string())
                }
                (Some(sim), _) => Some(sim.clone()),
                (None, _) => None,
            };
            let service = Service {
                planned: p,
                exec: bin_dir.join(p.exe),
                runtime_report: default_report_dir(deployment, p),
                after,
                realtime: realtime_of(deployment, p),
                user,
                origin: &deployment.origin,
                restart_sec_ms: deployment.supervision.restart_backoff_ns / 1_000_000,
                watchdog_ms: deployment.supervision.hung_after_ns / 1_000_000,
            };
            (service_name(p), service.text())
        })
        .collect();
    let wants: Vec<String> = processes.iter().map(service_name).collect();
    let mut target = String::new();
    let _ = writeln!(target, "# Written by `posebus systemd`.");
    let _ = writeln!(target, "[Unit]");
    let _ = writeln!(
        target,
        "Description=posebus deployment {}",
        deployment.origin
    );
    let _ = writeln!(target, "Wants={}", wants.join(" "));
    let _ = writeln!(target);
    let _ = writeln!(target, "[Install]");
    let _ = writeln!(target, "WantedBy=multi-user.target");
    units.push((TARGET.to_string(), target));
    units
}

/// The report folder the monitor is given, when it is the default one (the deployment names
/// none): under the runtime directory.
fn default_report_dir(deployment: &Deployment, planned: &Planned) -> Option<PathBuf> {
    let monitor = deployment.monitor.as_ref()?;
    let default = posebus_config::runtime_dir().join("monitor");
    (planned.name == "monitor" && monitor.report_dir == default).then(|| default.join(SERVICE_RUN))
}

/// `path` relative to the runtime base it was made in (`<base>/posebus-<prefix>/...` ->
/// `posebus-<prefix>/...`).
fn runtime_relative(path: &Path) -> String {
    let runtime = posebus_config::runtime_dir();
    let base = runtime.parent().unwrap_or(Path::new("/"));
    path.strip_prefix(base)
        .unwrap_or(path)
        .display()
        .to_string()
}

/// The monitor's report subfolder under systemd (`posebus up` names one per run).
const SERVICE_RUN: &str = "service";

/// The real-time request a planned process makes of the deployment.
fn realtime_of(deployment: &Deployment, planned: &Planned) -> Option<RealtimeRequest> {
    let request = if planned.name == "fusion" {
        Some(deployment.engine.realtime)
    } else if let Some(r) = deployment
        .robot_loops
        .iter()
        .find(|r| r.name == planned.name)
    {
        Some(r.realtime)
    } else {
        deployment
            .devices
            .iter()
            .find(|d| {
                planned
                    .name
                    .split_once('-')
                    .is_some_and(|(_, n)| n == d.name)
            })
            .and_then(|d| match &d.driver {
                Driver::Ndi(ndi) => Some(ndi.realtime),
                Driver::Us(us) => Some(us.realtime),
                Driver::Xsens(xsens) => Some(xsens.realtime),
                Driver::Sim => None,
            })
    };
    request.filter(|r| r.cpu.is_some() || r.fifo_priority.is_some() || r.lock_memory)
}

struct Service<'a> {
    planned: &'a Planned,
    exec: PathBuf,
    /// The monitor's report folder when it is the default one under the runtime directory.
    runtime_report: Option<PathBuf>,
    after: Option<String>,
    realtime: Option<RealtimeRequest>,
    user: Option<&'a str>,
    origin: &'a str,
    restart_sec_ms: u64,
    watchdog_ms: u64,
}

impl Service<'_> {
    fn text(&self) -> String {
        let p = self.planned;
        let mut t = String::new();
        let mut line = |s: String| {
            t.push_str(&s);
            t.push('\n');
        };
        line("# Written by `posebus systemd`.".into());
        line("[Unit]".into());
        line(format!(
            "Description=posebus {} (deployment {})",
            p.name, self.origin
        ));
        line(format!("PartOf={TARGET}"));
        if let Some(after) = &self.after {
            line(format!("After={after}"));
        }
        line(String::new());
        line("[Service]".into());
        line("Type=notify".into());
        line("NotifyAccess=main".into());
        let mut exec = quote(&self.exec.display().to_string());
        for arg in &p.args {
            exec.push(' ');
            match &self.runtime_report {
                // The monitor's default report folder is in the runtime directory the unit
                // gets (`%t` is /run for a system unit), not the one of whoever ran this.
                Some(default) if Path::new(arg) == default.as_path() => {
                    exec.push_str("%t/");
                    exec.push_str(RUNTIME_DIRECTORY);
                    exec.push('/');
                    exec.push_str(&quote(&runtime_relative(default)));
                }
                _ => exec.push_str(&quote(arg)),
            }
        }
        line(format!("ExecStart={exec}"));
        line("Restart=on-failure".into());
        line(format!("RestartSec={}ms", self.restart_sec_ms));
        line(format!("WatchdogSec={}ms", self.watchdog_ms));
        line("TimeoutStartSec=60s".into());
        line("TimeoutStopSec=5s".into());
        line(format!("RuntimeDirectory={RUNTIME_DIRECTORY}"));
        line("RuntimeDirectoryMode=0700".into());
        line("RuntimeDirectoryPreserve=yes".into());
        if let Some(user) = self.user {
            line(format!("User={user}"));
            if p.exe == "posebus-ndi" {
                line("SupplementaryGroups=dialout".into());
            }
        }
        if let Some(rt) = &self.realtime {
            if let Some(cpu) = rt.cpu {
                line(format!("CPUAffinity={cpu}"));
            }
            if let Some(priority) = rt.fifo_priority {
                line("CPUSchedulingPolicy=fifo".into());
                line(format!("CPUSchedulingPriority={priority}"));
                line(format!("LimitRTPRIO={priority}"));
            }
            if rt.lock_memory {
                line("LimitMEMLOCK=infinity".into());
            }
        }
        line(String::new());
        line("[Install]".into());
        line(format!("WantedBy={TARGET}"));
        t
    }
}

/// One word of a unit's command line: quoted when it holds a space or a quote, `%`
/// doubled (systemd's specifier character).
fn quote(word: &str) -> String {
    let word = word.replace('%', "%%");
    if word.contains([' ', '\t', '"', '\'', '\\']) {
        format!("\"{}\"", word.replace('\\', "\\\\").replace('"', "\\\""))
    } else {
        word
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_units() -> Vec<(String, String)> {
        units(
            &Deployment::embedded_default(),
            Some(Path::new("/etc/posebus/or 50%.toml")),
            Path::new("/opt/posebus/bin"),
            Some("tracking"),
        )
    }

    fn unit<'a>(units: &'a [(String, String)], name: &str) -> &'a str {
        &units.iter().find(|(n, _)| n == name).unwrap().1
    }

    #[test]
    fn every_process_but_the_display_has_a_notify_unit_with_a_watchdog_in_the_target() {
        let deployment = Deployment::embedded_default();
        let units = default_units();
        let planned = plan(&deployment, None, true, "r");
        let target = unit(&units, TARGET);
        for p in planned.iter().filter(|p| p.name != "display") {
            let text = unit(&units, &service_name(p));
            assert!(text.contains("Type=notify\n"), "{text}");
            assert!(text.contains("WatchdogSec=3000ms\n"), "{text}");
            assert!(text.contains("Restart=on-failure\n"), "{text}");
            assert!(text.contains("RuntimeDirectory=posebus\n"), "{text}");
            assert!(text.contains(&format!("PartOf={TARGET}\n")), "{text}");
            assert!(target.contains(&service_name(p)), "{target}");
        }
        assert!(units.iter().all(|(n, _)| !n.contains("display")));
        assert_eq!(units.len(), planned.len());
    }

    #[test]
    fn the_fusion_unit_carries_the_deployment_s_real_time_request() {
        let units = default_units();
        let fusion = unit(&units, "posebus-fusion.service");
        for directive in [
            "CPUAffinity=1\n",
            "CPUSchedulingPolicy=fifo\n",
            "CPUSchedulingPriority=80\n",
            "LimitRTPRIO=80\n",
            "LimitMEMLOCK=infinity\n",
            "User=tracking\n",
        ] {
            assert!(fusion.contains(directive), "{directive} missing:\n{fusion}");
        }
        assert!(
            fusion.contains(
                "ExecStart=/opt/posebus/bin/posebus-fusion --config \"/etc/posebus/or 50%%.toml\"\n"
            ),
            "{fusion}"
        );
        let sim = unit(&units, "posebus-sim.service");
        assert!(!sim.contains("CPUScheduling"), "{sim}");
        assert!(!sim.contains("After="), "{sim}");
        let driver = unit(&units, "posebus-ndi-optical.service");
        assert!(driver.contains("After=posebus-sim.service\n"), "{driver}");
        assert!(driver.contains("SupplementaryGroups=dialout\n"), "{driver}");
    }

    #[test]
    fn the_default_monitor_reports_into_the_unit_s_runtime_directory() {
        let units = default_units();
        let monitor = unit(&units, "posebus-monitor.service");
        let prefix = std::env::var("POSEBUS_IPC_PREFIX").unwrap_or_else(|_| "default".into());
        assert!(
            monitor.contains(&format!(
                "ExecStart=/opt/posebus/bin/posebus monitor --config \"/etc/posebus/or 50%%.toml\" \
                 --report %t/posebus/posebus-{prefix}/monitor/service\n"
            )),
            "{monitor}"
        );
    }

    /// `systemd/` holds the units of the default deployment for binaries in /usr/local/bin.
    #[test]
    fn the_checked_in_units_are_the_default_deployment_s() {
        // The checked-in units are written outside any namespace.
        if std::env::var_os("POSEBUS_IPC_PREFIX").is_some() {
            return;
        }
        let folder = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../systemd");
        let generated = units(
            &Deployment::embedded_default(),
            None,
            Path::new("/usr/local/bin"),
            None,
        );
        let mut checked_in: Vec<String> = std::fs::read_dir(&folder)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n != "README.md")
            .collect();
        checked_in.sort();
        let mut names: Vec<String> = generated.iter().map(|(n, _)| n.clone()).collect();
        names.sort();
        assert_eq!(
            checked_in, names,
            "regenerate: posebus systemd --out systemd --bin-dir /usr/local/bin"
        );
        for (name, text) in &generated {
            let file = std::fs::read_to_string(folder.join(name)).unwrap();
            assert_eq!(
                &file, text,
                "{name} is stale: posebus systemd --out systemd --bin-dir /usr/local/bin"
            );
        }
    }

    #[test]
    fn command_words_are_quoted_for_systemd() {
        assert_eq!(quote("plain"), "plain");
        assert_eq!(quote("a b"), "\"a b\"");
        assert_eq!(quote("50%"), "50%%");
        assert_eq!(quote("say \"hi\""), "\"say \\\"hi\\\"\"");
    }
}
