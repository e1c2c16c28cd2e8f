//! `posebus-ndi`: drives one NDI device of a deployment and publishes its frames.

use std::process::ExitCode;

use anyhow::Context as _;
use clap::Parser;
use posebus_config::{Deployment, Driver, DriverArgs};
use posebus_ndi::driver::{NdiDriver, process_name};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;

/// The posebus driver for NDI Combined API trackers (Polaris, Vega, Aurora).
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    driver: DriverArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let (deployment, device) = match args
        .driver
        .load("posebus-ndi", |d| matches!(d, Driver::Ndi(_)))
    {
        Ok(driven) => driven,
        Err(code) => return code,
    };
    posebus_rt::logging::init(&process_name(&device));
    posebus_rt::exit::from_run(run(&deployment, &device, &args.driver))
}

fn run(deployment: &Deployment, device: &str, args: &DriverArgs) -> anyhow::Result<()> {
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
