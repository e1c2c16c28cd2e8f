//! `posebus-fusion`: the fusion process. Reads as its data path: configuration, channels,
//! real-time setup, then the fixed-rate loop until SIGINT/SIGTERM.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use posebus_config::Deployment;
use posebus_fusion::Fusion;
use posebus_fusion::events::{self, EventLogger};
use posebus_rt::{DeadlineLoop, Shutdown, clock, realtime};
use posebus_shm_schema::HealthState;
use posebus_transport::{HealthReporter, TransportError};
use tracing::info;

/// The posebus fusion engine: fuses the deployment's tracker frames into one pose per tool,
/// published at a fixed rate on `posebus/fused/<tool>`, with loop statistics on
/// `posebus/engine/stats`. Prints a one-line JSON summary on exit.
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
    posebus_rt::logging::init("fusion");
    let args = Args::parse();
    let deployment = match Deployment::load_for_main(args.config.as_deref()) {
        Ok(deployment) => deployment,
        Err(code) => return code,
    };
    posebus_rt::exit::from_run(run(&deployment, args.duration))
}

fn run(deployment: &Deployment, duration_s: Option<f64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-fusion")?;
    let mut health = HealthReporter::open(&node, "fusion")?;
    let (sink, source) = events::channel();
    let transient = |e: &anyhow::Error| {
        e.downcast_ref::<TransportError>()
            .is_some_and(TransportError::is_transient)
    };
    let mut fusion =
        posebus_transport::retry("opening the fusion channels", &shutdown, transient, || {
            Fusion::build(&node, deployment, sink.clone())
        })?;
    let logger = EventLogger::spawn(source, fusion.input_names(), fusion.tool_names())?;
    drop(sink);

    let rt = realtime::apply(&deployment.engine.realtime);
    let mut ticks = DeadlineLoop::starting_now(deployment.engine.period_ns);
    fusion.set_realtime(&rt.status, ticks.next_deadline_ns());
    let until = duration_s.map(|s| clock::now_ns() + (s * 1e9) as u64);
    info!(
        period_ns = deployment.engine.period_ns,
        tools = fusion.tool_names().join(","),
        "fusion loop running"
    );
    health.set_state(HealthState::Streaming, "fusing");

    while let Some(tick) = ticks.wait(shutdown.flag()) {
        fusion.tick(&tick);
        health.counters().published = fusion.stats().poses_published;
        health.tick(tick.woke_ns);
        if until.is_some_and(|end| tick.deadline_ns >= end) {
            break;
        }
    }

    health.set_state(HealthState::Stopping, "shutting down");
    println!("{}", fusion.summary_json());
    // The logger thread ends when the loop's event sink (inside `fusion`) is gone.
    drop(fusion);
    drop(logger);
    Ok(())
}
