//! `posebus monitor`: the latency monitor. Without `--report` a live terminal view of every
//! channel until `q`; with `--report DIR` headless, writing `DIR/latency.json` and PNG
//! plots at the end of `--duration` or on SIGINT/SIGTERM (exit 0 either way). The work is
//! in the `posebus-monitor` crate.

use std::path::PathBuf;
use std::process::ExitCode;

use posebus_config::DeploymentArgs;
use posebus_monitor::Options;
use posebus_rt::Shutdown;
use tracing::error;

/// Arguments of `posebus monitor`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// Run headless and write `DIR/latency.json` and PNG plots into this directory.
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// Time-plot bin width and live refresh interval, seconds.
    #[arg(long, value_name = "SECS", default_value_t = 1.0)]
    interval: f64,
}

pub fn run(args: &Args) -> ExitCode {
    let deployment = match args.deployment.load("posebus monitor") {
        Ok(d) => d,
        Err(code) => return code,
    };
    if !(args.interval.is_finite() && args.interval > 0.0) {
        eprintln!("posebus monitor: --interval must be a positive number of seconds");
        return ExitCode::from(posebus_rt::exit::USAGE);
    }
    let options = Options {
        deployment,
        report_dir: args.report.clone(),
        duration_ns: args.deployment.duration.map(|s| (s * 1e9) as u64),
        interval_ns: (args.interval * 1e9) as u64,
    };
    let shutdown = match Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            error!("cannot install signal handlers: {e}");
            return ExitCode::from(1);
        }
    };
    let result = if options.report_dir.is_some() {
        posebus_monitor::run_report(&options, &shutdown).map(|report| {
            println!(
                "posebus monitor: {} channels over {:.1} s; report in {}",
                report.channels.len(),
                report.duration_s,
                args.report
                    .as_ref()
                    .map_or(String::new(), |d| d.display().to_string())
            );
        })
    } else {
        posebus_monitor::run_live(&options, &shutdown)
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("{e}");
            ExitCode::from(1)
        }
    }
}
