//! `posebus`: the command line of a posebus host.
//!
//! - `posebus up` starts a whole deployment from one TOML file (or the embedded default) as
//!   child processes, shows a live status line per second, and stops them all cleanly.
//! - `posebus list` lists posebus services and nodes (alive or dead).
//! - `posebus echo SERVICE` prints a channel's samples, as text or JSON lines.
//! - `posebus check` resolves a deployment file and reports the first problem.
//! - `posebus calibrate` and `posebus evaluate`: the spatial and temporal calibrations and
//!   the thesis' evaluation.
//! - `posebus igtl` serves the fused poses and ultrasound frames over OpenIGTLink.
//! - `posebus bridge` runs the deployment's Zenoh bridge to other hosts.
//! - `posebus monitor` shows every channel's timing live, or writes a report.
//! - `posebus record`, `replay`, `fuse-offline` and `inspect` work with MCAP recordings.

mod bridge;
mod calibrate;
mod calibrate_imu;
mod echo;
mod evaluate;
mod evaluate_recording;
mod fuse_offline;
mod igtl;
mod inspect;
mod json;
mod list;
mod live;
mod monitor;
mod plan;
mod record;
mod register;
mod replay;
mod status;
mod systemd;
mod temporal;
mod up;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// posebus: hard-timed acquisition and sensor fusion for surgical navigation.
#[derive(Parser)]
#[command(name = "posebus", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start a deployment (default: the embedded simulated one) and show its status live.
    Up(up::Args),
    /// List posebus services and nodes.
    List(list::Args),
    /// Print the samples of a service.
    Echo(echo::Args),
    /// Spatial calibration: OTS-EM hand-eye (A X = Y B) or pivot.
    #[command(subcommand)]
    Calibrate(calibrate::Calibration),
    /// Register a model (an image, a phantom) to a reference from touched landmarks.
    #[command(subcommand)]
    Register(register::Registration),
    /// Reproduce the thesis' evaluation on simulated data.
    #[command(subcommand)]
    Evaluate(evaluate::Experiment),
    /// Serve fused poses and ultrasound frames over OpenIGTLink (3D Slicer).
    Igtl(igtl::Args),
    /// Run the deployment's Zenoh bridge (`[bridge]`): export its poses to other hosts,
    /// import theirs with their clocks translated (the `posebus-bridge` binary).
    Bridge(bridge::Args),
    /// Live latency view of every channel, or a headless report (`--report DIR`).
    Monitor(monitor::Args),
    /// Record channels to an MCAP file.
    Record(record::Args),
    /// Publish a recording (MCAP or PLUS sequence file) back into shared memory.
    Replay(replay::Args),
    /// Run the fusion over a recording without shared memory and write the fused poses.
    FuseOffline(fuse_offline::Args),
    /// Channels, message counts, time range, rates and gaps of a recording.
    Inspect(inspect::Args),
    /// Write systemd units for a deployment's processes and a target grouping them.
    Systemd(systemd::Args),
    /// Check a deployment file without starting anything.
    Check {
        /// Deployment file (default: the embedded default deployment).
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    posebus_rt::logging::init("posebus");
    match Cli::parse().command {
        Command::Up(args) => up::run(&args),
        Command::List(args) => list::run(&args),
        Command::Echo(args) => echo::run(&args),
        Command::Evaluate(experiment) => evaluate::run(&experiment),
        Command::Calibrate(calibration) => calibrate::run(&calibration),
        Command::Register(registration) => match register::run(&registration) {
            Ok(()) => ExitCode::SUCCESS,
            Err(message) => {
                eprintln!("{message}");
                ExitCode::from(posebus_rt::exit::USAGE)
            }
        },
        Command::Igtl(args) => igtl::run(&args),
        Command::Bridge(args) => bridge::run(&args),
        Command::Monitor(args) => monitor::run(&args),
        Command::Record(args) => record::run(&args),
        Command::Replay(args) => replay::run(&args),
        Command::FuseOffline(args) => fuse_offline::run(&args),
        Command::Inspect(args) => inspect::run(&args),
        Command::Systemd(args) => systemd::run(&args),
        Command::Check { config } => check(config),
    }
}

fn check(config: Option<PathBuf>) -> ExitCode {
    match posebus_config::Deployment::load_or_default(config.as_deref()) {
        Ok(d) => {
            println!(
                "{}: ok ({} devices, {} tools, {} robot loops, engine at {} Hz)",
                d.origin,
                d.devices.len(),
                d.tools.len(),
                d.robot_loops.len(),
                1e9 / d.engine.period_ns as f64
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{e}");
            ExitCode::from(2)
        }
    }
}
