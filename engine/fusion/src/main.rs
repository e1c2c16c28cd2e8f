//! `posebus-fusion`: the fusion process. Reads as its data path: configuration, channels,
//! real-time setup, then the fixed-rate loop until SIGINT/SIGTERM (or, with
//! `--deterministic`, the input-driven loop until its inputs end).

use std::process::ExitCode;

use clap::Parser;
use posebus_config::{Deployment, DeploymentArgs};
use posebus_fusion::events::{self, EventLogger};
use posebus_fusion::{Fusion, InputDrivenPoll};
use posebus_rt::{DeadlineLoop, Shutdown, realtime};
use posebus_shm_schema::HealthState;
use posebus_shm_schema::clock;
use posebus_transport::{HealthReporter, TransportError};
use tracing::info;

/// The posebus fusion engine: fuses the deployment's tracker frames into one pose per tool,
/// published at a fixed rate on `posebus/fused/<tool>`, with loop statistics on
/// `posebus/engine/stats`. Prints a one-line JSON summary on exit.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// Input-driven mode for replays: ticks follow the measurement stamps instead of the
    /// clock, and the process ends once every input that delivered frames has gone. Fed by
    /// `posebus replay --speed max --lockstep`, it publishes the poses `posebus
    /// fuse-offline` computes from the same recording, bit for bit (except `t_publish_ns`).
    #[arg(long)]
    deterministic: bool,
}

fn main() -> ExitCode {
    posebus_rt::logging::init("fusion");
    let args = Args::parse();
    let deployment = match args.deployment.load("posebus-fusion") {
        Ok(deployment) => deployment,
        Err(code) => return code,
    };
    posebus_rt::exit::from_run(run(&deployment, &args))
}

fn run(deployment: &Deployment, args: &Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-fusion")?;
    let mut health = HealthReporter::open(&node, "fusion")?;
    let (sink, source) = events::channel();
    let transient = |e: &anyhow::Error| {
        e.downcast_ref::<TransportError>()
            .is_some_and(TransportError::is_transient)
    };
    let mut fusion =
        posebus_rt::retry("opening the fusion channels", &shutdown, transient, || {
            Fusion::build(&node, deployment, sink.clone())
        })?;
    let logger = EventLogger::spawn(source, fusion.input_names(), fusion.tool_names())?;
    drop(sink);
    // Spawned before the real-time setup, so it runs at ordinary priority.
    let housekeeping = spawn_dead_node_removal(&shutdown)?;

    if args.deterministic {
        fusion.set_input_driven();
    }
    // The input-driven mode runs as fast as its inputs come (a replay at full speed): no
    // SCHED_FIFO for a loop that may compute for long stretches, no pinning.
    let rt = (!args.deterministic).then(|| realtime::apply(&deployment.engine.realtime));
    let mut ticks = DeadlineLoop::starting_now(deployment.engine.period_ns);
    let rt_status = rt.as_ref().map(|rt| rt.status).unwrap_or_default();
    fusion.set_realtime(&rt_status, ticks.next_deadline_ns());
    let until = args.deployment.until_ns(clock::now_ns());
    info!(
        period_ns = deployment.engine.period_ns,
        tools = fusion.tool_names().join(","),
        "fusion loop running"
    );
    health.set_state(HealthState::Streaming, "fusing");

    if args.deterministic {
        info!("input-driven: ticks follow the measurement stamps until the inputs end");
        while !shutdown.requested() && until.is_none_or(|end| clock::now_ns() < end) {
            match fusion.poll_input_driven() {
                InputDrivenPoll::Done => break,
                InputDrivenPoll::Progressed => {}
                InputDrivenPoll::Idle => {
                    let _ = clock::sleep_ns(200_000, || shutdown.requested());
                }
            }
            health.counters().published = fusion.stats().poses_published;
            health.tick(clock::now_ns());
        }
    }
    while !args.deterministic
        && let Some(tick) = ticks.wait(shutdown.flag())
    {
        fusion.tick(&tick);
        health.counters().published = fusion.stats().poses_published;
        health.tick(tick.woke_ns);
        if until.is_some_and(|end| tick.deadline_ns >= end) {
            break;
        }
    }

    health.set_state(HealthState::Stopping, "shutting down");
    println!("{}", serde_json::to_string(&fusion.summary())?);
    // The logger thread ends when the loop's event sink (inside `fusion`) is gone.
    drop(fusion);
    drop(logger);
    shutdown.request();
    let _ = housekeeping.join();
    Ok(())
}

/// Once a second, off the loop's thread: removes the resources of nodes whose process died
/// (a killed driver), so its channel is free for the restart and none of its shared memory
/// stays behind. (A dead input is judged lost by its silence, in the loop, either way.)
fn spawn_dead_node_removal(shutdown: &Shutdown) -> std::io::Result<std::thread::JoinHandle<()>> {
    let shutdown = shutdown.clone();
    std::thread::Builder::new()
        .name("dead-nodes".into())
        .spawn(move || {
            while clock::sleep_ns(1_000_000_000, || shutdown.requested()).is_ok()
                && !shutdown.requested()
            {
                match posebus_transport::remove_dead_nodes() {
                    Ok(0) => {}
                    Ok(n) => info!("removed the resources of {n} dead node(s)"),
                    Err(e) => tracing::warn!("cannot remove dead nodes: {e}"),
                }
            }
        })
}
