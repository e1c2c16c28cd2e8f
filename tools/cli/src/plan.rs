//! The processes of a deployment, as `posebus up` starts them and `posebus systemd` writes
//! their units.

use std::path::Path;

use posebus_config::{Deployment, Driver};

/// A process of a deployment.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    /// Its name in the status line, in `stop_on_exit` and in unit names.
    pub name: String,
    /// The executable, found beside `posebus`.
    pub exe: &'static str,
    /// Its arguments.
    pub args: Vec<String>,
    /// A viewer (the display, the monitor): it may end on its own (its window closed).
    pub viewer: bool,
}

impl Planned {
    /// Whether it is the simulator, whose emulated devices the drivers open.
    pub fn is_simulator(&self) -> bool {
        self.exe == "posebus-sim"
    }

    fn new(name: impl Into<String>, exe: &'static str, args: Vec<String>) -> Self {
        Self {
            name: name.into(),
            exe,
            args,
            viewer: false,
        }
    }
}

/// The processes of a deployment; the display only when `screen` is available, and the
/// monitor (if any) writing its report into the folder `run` of its report folder.
pub fn plan(
    deployment: &Deployment,
    config: Option<&Path>,
    screen: bool,
    run: &str,
) -> Vec<Planned> {
    let config_args: Vec<String> = config
        .map(|c| vec!["--config".into(), c.display().to_string()])
        .unwrap_or_default();
    let mut plan = Vec::new();
    if deployment.has_simulated_devices() || deployment.emulated_devices().next().is_some() {
        plan.push(Planned::new("sim", "posebus-sim", config_args.clone()));
    }
    for device in &deployment.devices {
        let driver = match device.driver {
            Driver::Ndi(_) => Some(("ndi", "posebus-ndi")),
            Driver::Us(_) => Some(("us", "posebus-us")),
            Driver::Xsens(_) => Some(("imu", "posebus-imu")),
            Driver::Sim => None,
        };
        if let Some((prefix, exe)) = driver {
            let mut args = config_args.clone();
            args.extend(["--device".to_string(), device.name.clone()]);
            plan.push(Planned::new(format!("{prefix}-{}", device.name), exe, args));
        }
    }
    plan.push(Planned::new(
        "fusion",
        "posebus-fusion",
        config_args.clone(),
    ));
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
            "--max-clients".to_string(),
            igtl.max_clients.to_string(),
        ]);
        plan.push(Planned::new("igtl", "posebus", args));
    }
    if deployment.bridge.as_ref().is_some_and(|b| b.enabled) {
        plan.push(Planned::new(
            "bridge",
            "posebus-bridge",
            config_args.clone(),
        ));
    }
    for r in &deployment.robot_loops {
        let mut args = config_args.clone();
        args.extend(["--name".to_string(), r.name.clone()]);
        plan.push(Planned::new(r.name.clone(), "posebus-robot-loop", args));
    }
    if let Some(monitor) = deployment.monitor.as_ref().filter(|m| m.enabled) {
        let mut args = vec!["monitor".to_string()];
        args.extend(config_args.clone());
        args.extend([
            "--report".to_string(),
            monitor.report_dir.join(run).display().to_string(),
        ]);
        plan.push(Planned {
            viewer: true,
            ..Planned::new("monitor", "posebus", args)
        });
    }
    if let Some(recorder) = deployment.recorder.as_ref().filter(|r| r.enabled) {
        let mut args = vec![
            "record".to_string(),
            "--output-dir".to_string(),
            recorder.dir.display().to_string(),
            "--compression".to_string(),
            recorder.compression.clone(),
        ];
        if !recorder.services.is_empty() {
            args.push("--services".to_string());
            args.extend(recorder.services.iter().cloned());
        }
        plan.push(Planned::new("recorder", "posebus", args));
    }
    if deployment.display.as_ref().is_some_and(|d| d.enabled) && screen {
        plan.push(Planned {
            viewer: true,
            ..Planned::new("display", "posebus-display", config_args)
        });
    }
    plan
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(plan: &[Planned]) -> Vec<&str> {
        plan.iter().map(|p| p.name.as_str()).collect()
    }

    #[test]
    fn the_display_is_planned_only_with_a_screen_and_never_stops_the_deployment() {
        let deployment = Deployment::embedded_default();
        let with_screen = plan(&deployment, Some(Path::new("d.toml")), true, "r");
        let display = with_screen.iter().find(|p| p.name == "display").unwrap();
        assert_eq!(display.exe, "posebus-display");
        assert_eq!(display.args, ["--config", "d.toml"]);
        assert!(display.viewer);
        assert!(
            with_screen
                .iter()
                .filter(|p| p.name != "display" && p.name != "monitor")
                .all(|p| !p.viewer)
        );
        let without = plan(&deployment, None, false, "r");
        assert!(!names(&without).contains(&"display"));
        assert_eq!(without.len() + 1, with_screen.len());
    }

    #[test]
    fn a_disabled_or_absent_display_is_not_planned() {
        let mut deployment = Deployment::embedded_default();
        deployment.display.as_mut().unwrap().enabled = false;
        assert!(!names(&plan(&deployment, None, true, "r")).contains(&"display"));
        deployment.display = None;
        assert!(!names(&plan(&deployment, None, true, "r")).contains(&"display"));
    }
}
