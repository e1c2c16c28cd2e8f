//! `posebus-ndi`: drives one NDI device of a deployment and publishes its frames.

use std::process::ExitCode;

use anyhow::Context as _;
use clap::Parser;
use posebus_config::{Deployment, DeploymentArgs, Driver};
use posebus_ndi::driver::{NdiDriver, process_name};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;

/// The posebus driver for NDI Combined API trackers (Polaris, Vega, Aurora).
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// The device to drive (default: the deployment's only NDI device).
    #[arg(long)]
    device: Option<String>,
    /// Print a JSON summary of the run on stdout when stopping.
    #[arg(long)]
    summary: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let deployment = match args.deployment.load("posebus-ndi") {
        Ok(deployment) => deployment,
        Err(code) => return code,
    };
    let device =
        match deployment.driven_device(args.device.as_deref(), |d| matches!(d, Driver::Ndi(_))) {
            Ok(device) => device,
            Err(advice) => {
                eprintln!("posebus-ndi: {advice}");
                return ExitCode::from(posebus_rt::exit::USAGE);
            }
        };
    posebus_rt::logging::init(&process_name(&device));
    posebus_rt::exit::from_run(run(&deployment, &device, &args))
}

fn run(deployment: &Deployment, device: &str, args: &Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node(&process_name(device))?;
    let mut driver = NdiDriver::open(&node, deployment, device)?;
    // Kept alive for the run: it holds the process's real-time requests.
    let _realtime = driver.apply_realtime();
    let until = args.deployment.until_ns(clock::now_ns());
    let summary = driver.run(&shutdown, until);
    if args.summary {
        println!("{}", serde_json::to_string(&summary).context("summary")?);
    }
    Ok(())
}
