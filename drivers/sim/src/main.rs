//! `posebus-sim`: plays the simulated devices of a deployment, live.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use posebus_config::Deployment;
use posebus_rt::{Shutdown, clock};
use posebus_sim::direct::{DirectSim, PROCESS};

/// The posebus scene simulator: publishes the frames of every device with `driver = "sim"`
/// and the ground truth (`posebus/sim/truth`) until stopped.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Deployment file (default: the embedded default deployment).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
}

fn main() -> ExitCode {
    posebus_rt::logging::init(PROCESS);
    let args = Args::parse();
    let deployment = match Deployment::load_for_main(args.config.as_deref()) {
        Ok(deployment) => deployment,
        Err(code) => return code,
    };
    posebus_rt::exit::from_run(run(&deployment, args.duration))
}

fn run(deployment: &Deployment, duration_s: Option<f64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-sim")?;
    let mut sim = DirectSim::open(&node, deployment)?;
    let until = duration_s.map(|s| clock::now_ns() + (s * 1e9) as u64);
    sim.run(&shutdown, until);
    Ok(())
}
