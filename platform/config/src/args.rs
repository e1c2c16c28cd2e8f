//! The command-line arguments every posebus process takes: which deployment, and for how
//! long ([`DeploymentArgs`], flattened into each binary's clap arguments).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::{Deployment, Driver};

/// `--config FILE` and `--duration SECS`.
///
/// ```
/// use clap::Parser;
///
/// #[derive(Parser)]
/// struct Args {
///     #[command(flatten)]
///     deployment: posebus_config::DeploymentArgs,
/// }
///
/// let args = Args::parse_from(["posebus-x", "--duration", "2.5"]);
/// assert_eq!(args.deployment.duration, Some(2.5));
/// assert_eq!(args.deployment.load("posebus-x").unwrap().engine.period_ns, 1_000_000);
/// assert!(Args::try_parse_from(["posebus-x", "--duration", "-1"]).is_err());
/// ```
#[derive(Debug, Clone, Default, clap::Args)]
pub struct DeploymentArgs {
    /// Deployment file (default: the embedded default deployment).
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long, global = true, value_parser = positive_seconds)]
    pub duration: Option<f64>,
}

impl DeploymentArgs {
    /// The deployment, resolved and checked. A bad one is printed on stderr as
    /// `<process>: <file>:<line>:<column>: <what is wrong>` (no logger needs to be running)
    /// and becomes exit code 2.
    ///
    /// # Errors
    /// The exit code to return when the deployment cannot be used.
    pub fn load(&self, process: &str) -> Result<Deployment, ExitCode> {
        load_for_process(self.config.as_deref(), process)
    }

    /// When the run is to end on the host clock (`None`: run until stopped), counted from
    /// `start_ns`.
    pub fn until_ns(&self, start_ns: u64) -> Option<u64> {
        self.duration.map(|s| start_ns + (s * 1e9) as u64)
    }
}

/// What a driver process takes: the deployment, the device to drive, and whether to print
/// a summary of the run.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct DriverArgs {
    /// The deployment, and how long to run.
    #[command(flatten)]
    pub deployment: DeploymentArgs,
    /// The device to drive (default: the deployment's only device of this driver).
    #[arg(long)]
    pub device: Option<String>,
    /// Print a JSON summary of the run on stdout when stopping.
    #[arg(long)]
    pub summary: bool,
}

impl DriverArgs {
    /// The deployment and the name of the device to drive (`--device`, else the only one
    /// whose driver `drives` accepts). What is wrong is printed as by
    /// [`DeploymentArgs::load`].
    ///
    /// # Errors
    /// The exit code to return when the deployment or the device cannot be used.
    pub fn load(
        &self,
        process: &str,
        drives: impl Fn(&Driver) -> bool,
    ) -> Result<(Deployment, String), ExitCode> {
        let deployment = self.deployment.load(process)?;
        match deployment.driven_device(self.device.as_deref(), drives) {
            Ok(device) => Ok((deployment, device)),
            Err(advice) => {
                eprintln!("{process}: {advice}");
                Err(ExitCode::from(posebus_rt::exit::USAGE))
            }
        }
    }
}

/// The deployment at `path` (the embedded default for `None`), or its error printed on
/// stderr as `<process>: <file>:<line>:<column>: <what is wrong>` and exit code 2: for
/// commands that take `--config` but not `--duration`.
///
/// # Errors
/// The exit code to return when the deployment cannot be used.
pub fn load_for_process(path: Option<&Path>, process: &str) -> Result<Deployment, ExitCode> {
    Deployment::load_or_default(path).map_err(|e| {
        eprintln!("{process}: {e}");
        ExitCode::from(posebus_rt::exit::USAGE)
    })
}

fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 => Ok(s),
        _ => Err(format!("{text:?} is not a positive number of seconds")),
    }
}
