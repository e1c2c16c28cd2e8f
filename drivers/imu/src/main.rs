//! `posebus-imu`: drives one Xsens MTi of a deployment and publishes its samples.

use std::process::ExitCode;

use anyhow::Context as _;
use clap::Parser;
use posebus_config::{Deployment, Driver, DriverArgs};
use posebus_imu::driver::{ImuDriver, process_name};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;

/// The posebus driver for Xsens MTi inertial measurement units.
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
        .load("posebus-imu", |d| matches!(d, Driver::Xsens(_)))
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
    let mut driver = ImuDriver::open(&node, deployment, device)?;
    // Kept alive for the run: it holds the process's real-time requests.
    let _realtime = driver.apply_realtime();
    let until = args.deployment.until_ns(clock::now_ns());
    let summary = driver.run(&shutdown, until);
    if args.summary {
        println!("{}", serde_json::to_string(&summary).context("summary")?);
    }
    Ok(())
}
