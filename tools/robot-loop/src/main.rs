//! `posebus-robot-loop`: an example robot control loop.
//!
//! On its own fixed-rate deadlines (default 1 kHz) it reads the newest fused pose of one
//! tool, and servoes a commanded position towards the tool while the pose is valid; the
//! moment the pose is not valid (stale, never seen) it holds the command. It counts every
//! kind of read and, on exit, prints a JSON summary with the receive-latency percentiles.

use std::process::ExitCode;

use clap::Parser;
use hdrhistogram::Histogram;
use nalgebra::Vector3;
use posebus_client::{Freshness, PoseReader};
use posebus_config::{Deployment, DeploymentArgs, RealtimeRequest};
use posebus_rt::{DeadlineLoop, Shutdown, realtime};
use posebus_shm_schema::clock;
use posebus_shm_schema::{HealthState, provenance};
use posebus_transport::HealthReporter;
use serde::Serialize;
use std::time::Duration;
use tracing::{error, info};

/// Example robot control loop reading a tool's fused pose at a fixed rate.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// Which `[[robot_loops]]` entry to run (default: the first).
    #[arg(long)]
    name: Option<String>,
    /// Tool to read (overrides the deployment).
    #[arg(long)]
    tool: Option<String>,
    /// Loop rate in Hz (overrides the deployment).
    #[arg(long)]
    rate: Option<f64>,
    /// Act on poses fused from this kind of data too: live, emulated, simulated, replay
    /// (repeatable; replaces the deployment's `accept`, whose default is live only).
    #[arg(long = "accept", value_name = "PROVENANCE", value_parser = parse_provenance)]
    accept: Vec<u32>,
}

fn parse_provenance(name: &str) -> Result<u32, String> {
    posebus_shm_schema::provenance::parse(name)
        .ok_or_else(|| format!("{name:?}: live, emulated, simulated or replay"))
}

/// The resolved settings of this loop.
struct Settings {
    name: String,
    tool: String,
    period_ns: u64,
    phase_ns: u64,
    realtime: RealtimeRequest,
    /// The K this loop holds poses to: its deployment's.
    max_valid_for_ns: u64,
    /// The provenance bits it acts on.
    accept_provenance: u32,
}

fn settings(args: &Args) -> Result<Settings, String> {
    let deployment = Deployment::load_or_default(args.deployment.config.as_deref())
        .map_err(|e| e.to_string())?;
    let entry = match &args.name {
        Some(name) => Some(
            deployment
                .robot_loops
                .iter()
                .find(|r| &r.name == name)
                .ok_or(format!(
                    "no robot loop named {name:?} in {}",
                    deployment.origin
                ))?,
        ),
        None => deployment.robot_loops.first(),
    };
    let tool = args
        .tool
        .clone()
        .or(entry.map(|e| e.tool.clone()))
        .ok_or("no tool: give --tool or a [[robot_loops]] entry")?;
    let rate = args.rate.or(entry.map(|e| e.rate_hz)).unwrap_or(1000.0);
    if rate.is_nan() || rate <= 0.0 || rate > 20_000.0 {
        return Err(format!(
            "--rate {rate} must be positive and at most 20000 Hz"
        ));
    }
    Ok(Settings {
        name: entry
            .map(|e| e.name.clone())
            .unwrap_or_else(|| "robot-loop".into()),
        tool,
        period_ns: (1e9 / rate).round() as u64,
        phase_ns: entry.map(|e| e.phase_ns).unwrap_or(250_000),
        realtime: entry.map(|e| e.realtime).unwrap_or_default(),
        max_valid_for_ns: deployment.engine.valid_for_ns,
        accept_provenance: if args.accept.is_empty() {
            entry.map_or(provenance::LIVE, |e| e.accept_provenance)
        } else {
            args.accept.iter().fold(0, |bits, b| bits | b)
        },
    })
}

fn main() -> ExitCode {
    posebus_rt::logging::init("robot-loop");
    let args = Args::parse();
    let settings = match settings(&args) {
        Ok(s) => s,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(posebus_rt::exit::USAGE);
        }
    };
    posebus_rt::exit::from_run(run(&settings, args.deployment.duration))
}

/// What the loop counted.
struct Counts {
    ticks: u64,
    new_poses: u64,
    valid: u64,
    stale: u64,
    invalid: u64,
    from_the_future: u64,
    /// Reads of a pose fused from data the loop does not accept (a simulator, a replay).
    not_accepted: u64,
    no_data: u64,
    receive_latency: Histogram<u64>,
    end_to_end: Histogram<u64>,
    lateness: Histogram<u64>,
}

fn histogram() -> Histogram<u64> {
    // 1 ns .. 60 s at 3 significant digits, allocated once; recording never allocates.
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid histogram bounds")
}

fn run(settings: &Settings, duration_s: Option<f64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node(&format!("posebus-{}", settings.name))?;
    let mut health = HealthReporter::open(&node, &settings.name)?;
    // This loop's own K: the deployment's, whatever a publisher's poses claim.
    let mut reader = PoseReader::open(&node, &settings.tool)?
        .with_max_valid_for(Duration::from_nanos(settings.max_valid_for_ns))
        .accepting(settings.accept_provenance);
    let rt = realtime::apply(&settings.realtime);
    let mut counts = Counts {
        ticks: 0,
        new_poses: 0,
        valid: 0,
        stale: 0,
        invalid: 0,
        from_the_future: 0,
        not_accepted: 0,
        no_data: 0,
        receive_latency: histogram(),
        end_to_end: histogram(),
        lateness: histogram(),
    };
    let mut command_mm = Vector3::zeros();
    const MAX_STEP_MM: f64 = 0.5; // per tick: 500 mm/s at 1 kHz

    let mut ticks = DeadlineLoop::starting_now_with_phase(settings.period_ns, settings.phase_ns);
    let until = duration_s.map(|s| clock::now_ns() + (s * 1e9) as u64);
    info!(tool = settings.tool, period_ns = settings.period_ns, fifo = ?rt.status.fifo_priority, "robot loop running");
    health.set_state(HealthState::Streaming, "reading poses");
    while let Some(tick) = ticks.wait(shutdown.flag()) {
        counts.ticks += 1;
        counts.lateness.saturating_record(tick.lateness_ns().max(1));
        match reader.latest() {
            None => counts.no_data += 1,
            Some(reading) => {
                if reading.is_new {
                    counts.new_poses += 1;
                    counts
                        .receive_latency
                        .saturating_record(reading.receive_latency_ns().max(1));
                    if let Some(latency) = reading.end_to_end_latency_ns() {
                        counts.end_to_end.saturating_record(latency.max(1));
                    }
                }
                match reading.freshness() {
                    Freshness::Valid => {
                        counts.valid += 1;
                        // Servo the command towards the tool, rate-limited.
                        let target = Vector3::from(reading.pose.tracker_from_tool.position_mm);
                        let step = target - command_mm;
                        command_mm += step * (MAX_STEP_MM / step.norm().max(MAX_STEP_MM));
                    }
                    // Never act on an old or unknown pose: hold the command.
                    Freshness::Stale { .. } => counts.stale += 1,
                    Freshness::Invalid { .. } => counts.invalid += 1,
                    Freshness::FromTheFuture { .. } => counts.from_the_future += 1,
                    Freshness::NotAccepted { .. } => counts.not_accepted += 1,
                }
            }
        }
        health.counters().published = counts.valid;
        health.counters().rejected = reader.counters().rejected;
        health.tick(tick.woke_ns);
        if until.is_some_and(|end| tick.deadline_ns >= end) {
            break;
        }
    }
    health.set_state(HealthState::Stopping, "shutting down");
    println!(
        "{}",
        summary(settings, &counts, &ticks, &reader, &command_mm)
    );
    Ok(())
}

/// Quantiles of a latency histogram, ns (`null` in the JSON when nothing was measured).
#[derive(Serialize)]
struct Percentiles {
    p50: u64,
    p90: u64,
    p99: u64,
    max: u64,
    count: u64,
}

fn percentiles(h: &Histogram<u64>) -> Option<Percentiles> {
    (!h.is_empty()).then(|| Percentiles {
        p50: h.value_at_quantile(0.5),
        p90: h.value_at_quantile(0.9),
        p99: h.value_at_quantile(0.99),
        max: h.max(),
        count: h.len(),
    })
}

/// The JSON line printed at the loop's exit.
#[derive(Serialize)]
struct Summary<'a> {
    process: &'a str,
    tool: &'a str,
    period_ns: u64,
    ticks: u64,
    skipped_periods: u64,
    new_poses: u64,
    reads: Reads,
    poses: PoseCounts,
    receive_latency_ns: Option<Percentiles>,
    end_to_end_latency_ns: Option<Percentiles>,
    lateness_ns: Option<Percentiles>,
    final_command_mm: [f64; 3],
}

/// What each read of the pose found.
#[derive(Serialize)]
struct Reads {
    valid: u64,
    stale: u64,
    invalid: u64,
    from_the_future: u64,
    not_accepted: u64,
    no_data: u64,
}

/// The pose channel's counters.
#[derive(Serialize)]
struct PoseCounts {
    received: u64,
    rejected: u64,
    overwritten_unread: u64,
    publisher_restarts: u64,
}

fn summary(
    settings: &Settings,
    c: &Counts,
    ticks: &DeadlineLoop,
    reader: &PoseReader,
    command: &Vector3<f64>,
) -> String {
    let r = reader.counters();
    let summary = Summary {
        process: &settings.name,
        tool: &settings.tool,
        period_ns: settings.period_ns,
        ticks: c.ticks,
        skipped_periods: ticks.skipped_periods(),
        new_poses: c.new_poses,
        reads: Reads {
            valid: c.valid,
            stale: c.stale,
            invalid: c.invalid,
            from_the_future: c.from_the_future,
            not_accepted: c.not_accepted,
            no_data: c.no_data,
        },
        poses: PoseCounts {
            received: r.received,
            rejected: r.rejected,
            overwritten_unread: r.lost,
            publisher_restarts: r.restarts,
        },
        receive_latency_ns: percentiles(&c.receive_latency),
        end_to_end_latency_ns: percentiles(&c.end_to_end),
        lateness_ns: percentiles(&c.lateness),
        final_command_mm: [command.x, command.y, command.z],
    };
    serde_json::to_string(&summary).expect("a summary of numbers and names serializes")
}
