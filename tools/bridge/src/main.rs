//! `posebus-bridge`: the deployment's `[bridge]` on Zenoh. Exports this deployment's fused
//! poses under `posebus/<name>/`, answers clock exchanges, and for each imported deployment
//! measures its clock and republishes its poses on `posebus/remote/<name>/fused/<tool>`.

use std::process::ExitCode;
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::Context;
use clap::Parser;
use posebus_bridge::import::SharedEstimate;
use posebus_bridge::{Counters, ExportClock, export, import, session, wire};
use posebus_config::{Bridge, BridgeExport, Deployment, DeploymentArgs};
use posebus_rt::Shutdown;
use posebus_shm_schema::{EngineStats, FusedPose, HealthState, clock, services};
use posebus_transport::HealthReporter;
use serde::Serialize;
use tracing::{error, info, warn};

/// The Zenoh bridge of a deployment (its `[bridge]` table).
#[derive(Parser, Debug)]
#[command(name = "posebus-bridge", version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// Print a JSON summary of the run on stdout when stopping.
    #[arg(long)]
    summary: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    posebus_rt::logging::init("posebus-bridge");
    let deployment = match args.deployment.load("posebus-bridge") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let Some(bridge) = deployment.bridge.clone() else {
        eprintln!(
            "posebus-bridge: {}: the deployment has no [bridge] table",
            deployment.origin
        );
        return ExitCode::from(posebus_rt::exit::USAGE);
    };
    let export_clock = match ExportClock::from_env() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("posebus-bridge: {e}");
            return ExitCode::from(posebus_rt::exit::USAGE);
        }
    };
    posebus_rt::exit::from_run(run(&args, &deployment, &bridge, export_clock))
}

fn run(
    args: &Args,
    deployment: &Deployment,
    bridge: &Bridge,
    export_clock: ExportClock,
) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    if let Some(shifted) = export_clock.0 {
        warn!(?shifted, "test hook: exporting with a shifted clock");
    }
    let node = posebus_transport::create_node("posebus-bridge")?;
    let mut health = HealthReporter::open(&node, "bridge")?;
    health.set_state(HealthState::Connecting, "opening the Zenoh session");
    let session = session::open(bridge)
        .map_err(|e| anyhow::anyhow!("cannot open the Zenoh session: {e}"))
        .with_context(|| format!("listen {:?}, connect {:?}", bridge.listen, bridge.connect))?;
    info!(name = bridge.name, listen = ?bridge.listen, connect = ?bridge.connect, zid = %session.zid(), "Zenoh session open");
    let counters = Arc::new(Counters::default());
    let mut threads: Vec<JoinHandle<anyhow::Result<()>>> = Vec::new();

    // Export: one thread per channel, and the clock answered on Zenoh's own thread.
    let clock_queryable =
        export::answer_clock_exchanges(&session, &bridge.name, export_clock, counters.clone())?;
    let mut exports: Vec<(String, String, BridgeExport)> = Vec::new();
    if bridge.export.contains(&BridgeExport::Fused) {
        for tool in &deployment.tools {
            let key = wire::fused_key(&bridge.name, &tool.name);
            exports.push((services::fused(&tool.name), key, BridgeExport::Fused));
        }
    }
    if bridge.export.contains(&BridgeExport::Stats) {
        let service = services::ENGINE_STATS.to_string();
        exports.push((service, wire::stats_key(&bridge.name), BridgeExport::Stats));
    }
    for (service, key, kind) in exports {
        let (session, counters, stop) = (session.clone(), counters.clone(), shutdown.clone());
        threads.push(spawn(
            &format!("export-{}", threads.len()),
            move || match kind {
                BridgeExport::Fused => export::export_channel::<FusedPose>(
                    &session,
                    &service,
                    &key,
                    export_clock,
                    |c| Counters::bump(&c.exported_poses),
                    &counters,
                    &stop,
                ),
                BridgeExport::Stats => export::export_channel::<EngineStats>(
                    &session,
                    &service,
                    &key,
                    export_clock,
                    |c| Counters::bump(&c.exported_stats),
                    &counters,
                    &stop,
                ),
            },
        )?);
    }

    // Import: per deployment, a thread measuring its clock and one republishing its poses.
    for peer in &bridge.import {
        let estimate = SharedEstimate::default();
        let (session_c, peer_c, estimate_c, stop) = (
            session.clone(),
            peer.clone(),
            estimate.clone(),
            shutdown.clone(),
        );
        let rate_hz = bridge.clock_exchange_hz;
        threads.push(spawn(&format!("clock-{peer}"), move || {
            import::measure_clock(&session_c, &peer_c, rate_hz, &estimate_c, &stop)
        })?);
        let (session, peer, counters, stop) = (
            session.clone(),
            peer.clone(),
            counters.clone(),
            shutdown.clone(),
        );
        threads.push(spawn(&format!("import-{peer}"), move || {
            import::import_poses(&session, &peer, &estimate, &counters, &stop)
        })?);
    }

    health.set_state(
        HealthState::Streaming,
        &format!(
            "{} on Zenoh: {} exported, {} imported",
            bridge.name,
            threads.len() - 2 * bridge.import.len(),
            bridge.import.len()
        ),
    );
    let until = args.deployment.until_ns(clock::now_ns());
    while !shutdown.requested() && until.is_none_or(|end| clock::now_ns() < end) {
        if threads.iter().any(JoinHandle::is_finished) {
            break;
        }
        let _ = clock::sleep_ns(100_000_000, || shutdown.requested());
        let now = clock::now_ns();
        let report = health.counters();
        report.published =
            Counters::get(&counters.exported_poses) + Counters::get(&counters.imported);
        report.rejected = Counters::get(&counters.rejected)
            + Counters::get(&counters.future)
            + Counters::get(&counters.bad_clock_queries);
        report.errors = Counters::get(&counters.put_errors);
        health.tick(now);
    }
    shutdown.request();
    health.set_state(HealthState::Stopping, "stopping");
    let mut failure = None;
    for thread in threads {
        match thread.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                error!("{e:#}");
                failure.get_or_insert(e);
            }
            Err(_) => {
                failure.get_or_insert(anyhow::anyhow!("a bridge thread panicked"));
            }
        }
    }
    if args.summary {
        println!("{}", serde_json::to_string(&Summary::of(&counters))?);
    }
    drop(clock_queryable);
    let _ = zenoh::Wait::wait(session.close());
    failure.map_or(Ok(()), Err)
}

fn spawn(
    name: &str,
    f: impl FnOnce() -> anyhow::Result<()> + Send + 'static,
) -> std::io::Result<JoinHandle<anyhow::Result<()>>> {
    std::thread::Builder::new().name(name.to_string()).spawn(f)
}

/// `--summary`: what the bridge counted.
#[derive(Serialize)]
struct Summary {
    exported_poses: u64,
    exported_stats: u64,
    put_errors: u64,
    clock_replies: u64,
    bad_clock_queries: u64,
    imported: u64,
    rejected: u64,
    unsynchronized: u64,
    future: u64,
    remote_gaps: u64,
}

impl Summary {
    fn of(c: &Counters) -> Self {
        Self {
            exported_poses: Counters::get(&c.exported_poses),
            exported_stats: Counters::get(&c.exported_stats),
            put_errors: Counters::get(&c.put_errors),
            clock_replies: Counters::get(&c.clock_replies),
            bad_clock_queries: Counters::get(&c.bad_clock_queries),
            imported: Counters::get(&c.imported),
            rejected: Counters::get(&c.rejected),
            unsynchronized: Counters::get(&c.unsynchronized),
            future: Counters::get(&c.future),
            remote_gaps: Counters::get(&c.remote_gaps),
        }
    }
}
