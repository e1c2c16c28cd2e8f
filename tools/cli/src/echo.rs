//! `posebus echo SERVICE`: prints a channel's samples, as text or one JSON object per line.
//!
//! The payload type is read from the service itself (its iceoryx2 type name), so any posebus
//! channel can be echoed by name. The subscriber only reads: the publisher never waits for it.

use std::io::Write as _;
use std::process::ExitCode;
use std::time::Duration;

use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_shm_schema::services::Topic;
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, Health, ImuSample, OpticalFrame, PeerClock, TruthFrame, status,
};
use posebus_transport::iceoryx2::prelude::*;
use posebus_transport::{Node, Subscriber};
use serde_json::Value;
use tracing::{error, info};

use crate::json;

/// Arguments of `posebus echo`.
#[derive(clap::Args)]
pub struct Args {
    /// Service name, e.g. `posebus/fused/pointer` (see `posebus list`).
    service: String,
    /// Stop after this many samples.
    #[arg(long)]
    count: Option<u64>,
    /// One JSON object per line instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(args: &Args) -> ExitCode {
    match echo(args) {
        Ok(code) => code,
        Err(e) => {
            error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

fn echo(args: &Args) -> anyhow::Result<ExitCode> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-echo")?;
    let config = posebus_transport::ipc_config()?;
    let name = ServiceName::new(&args.service)
        .map_err(|e| anyhow::anyhow!("invalid service name {:?}: {e:?}", args.service))?;
    let mut announced = false;
    let type_name = loop {
        match ipc::Service::details(&name, &config, MessagingPattern::PublishSubscribe) {
            Ok(Some(details)) => {
                break details
                    .static_details
                    .publish_subscribe()
                    .message_type_details()
                    .payload
                    .type_name()
                    .to_string();
            }
            Ok(None) if !shutdown.requested() => {
                if !announced {
                    info!(
                        "waiting for {} to appear (posebus list shows what exists)",
                        args.service
                    );
                    announced = true;
                }
                let _ = clock::sleep_ns(200_000_000, || shutdown.requested());
            }
            Ok(None) => return Ok(ExitCode::SUCCESS),
            Err(e) => anyhow::bail!("cannot look up {}: {e:?}", args.service),
        }
    };
    let text = |v: Value| v.to_string();
    match type_name.as_str() {
        t if t == FusedPose::iceoryx_type_name() => {
            print_samples::<FusedPose>(&node, args, &shutdown, json::fused, fused_text)
        }
        t if t == OpticalFrame::iceoryx_type_name() => print_samples::<OpticalFrame>(
            &node,
            args,
            &shutdown,
            |f, _| json::optical(f),
            move |f, _| text(json::optical(f)),
        ),
        t if t == EmFrame::iceoryx_type_name() => print_samples::<EmFrame>(
            &node,
            args,
            &shutdown,
            |f, _| json::em(f),
            move |f, _| text(json::em(f)),
        ),
        t if t == ImuSample::iceoryx_type_name() => print_samples::<ImuSample>(
            &node,
            args,
            &shutdown,
            |s, _| json::imu(s),
            move |s, _| text(json::imu(s)),
        ),
        t if t == EngineStats::iceoryx_type_name() => print_samples::<EngineStats>(
            &node,
            args,
            &shutdown,
            |s, _| json::stats(s),
            move |s, _| text(json::stats(s)),
        ),
        t if t == Health::iceoryx_type_name() => {
            print_samples::<Health>(&node, args, &shutdown, |h, _| json::health(h), health_text)
        }
        t if t == TruthFrame::iceoryx_type_name() => print_samples::<TruthFrame>(
            &node,
            args,
            &shutdown,
            |f, _| json::truth(f),
            move |f, _| text(json::truth(f)),
        ),
        t if t == PeerClock::iceoryx_type_name() => print_samples::<PeerClock>(
            &node,
            args,
            &shutdown,
            |c, _| json::peer_clock(c),
            move |c, _| text(json::peer_clock(c)),
        ),
        other => anyhow::bail!(
            "{} carries {other:?}, which this posebus build does not know (another schema version?)",
            args.service
        ),
    }
}

fn fused_text(p: &FusedPose, received_ns: u64) -> String {
    let [x, y, z] = p.tracker_from_tool.position_mm;
    let [qw, qx, qy, qz] = p.tracker_from_tool.orientation_wxyz;
    let names: Vec<_> = status::names(p.status).collect();
    let age = if p.t_meas_ns == 0 {
        "-".to_string()
    } else {
        format!("{:.1} ms", p.age_at(received_ns) as f64 * 1e-6)
    };
    format!(
        "#{} {} pos [{x:.2} {y:.2} {z:.2}] mm q [{qw:.4} {qx:.4} {qy:.4} {qz:.4}] {} markers {}/{} age {age} {} ({})",
        p.seq,
        p.tool.as_str().unwrap_or("?"),
        names.join("+"),
        p.markers_used,
        p.markers_total,
        if p.is_valid_at(received_ns) {
            "VALID"
        } else {
            "NOT VALID"
        },
        posebus_shm_schema::provenance::names(p.provenance)
            .collect::<Vec<_>>()
            .join("+"),
    )
}

fn health_text(h: &Health, _: u64) -> String {
    format!(
        "{} pid {} {} published {} rejected {} errors {} reconnects {} {}",
        h.process.as_str().unwrap_or("?"),
        h.pid,
        h.state().map(|s| s.as_str()).unwrap_or("?"),
        h.published,
        h.rejected,
        h.errors,
        h.reconnects,
        h.detail()
    )
}

fn print_samples<T: Topic>(
    node: &Node,
    args: &Args,
    shutdown: &Shutdown,
    to_json: impl Fn(&T, u64) -> Value,
    to_text: impl Fn(&T, u64) -> String,
) -> anyhow::Result<ExitCode> {
    let buffer = T::QOS.subscriber_max_buffer_size.min(256);
    let mut subscriber = Subscriber::<T>::open(node, &args.service, buffer)?;
    let stdout = std::io::stdout();
    let mut printed = 0u64;
    while !shutdown.requested() && args.count.is_none_or(|n| printed < n) {
        let _ = subscriber.wait(Duration::from_millis(200));
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow::anyhow!("receive failed: {e:?}"))?
        {
            let received = clock::now_ns();
            let line = if args.json {
                to_json(&sample, received).to_string()
            } else {
                to_text(&sample, received)
            };
            if let Err(e) = writeln!(stdout.lock(), "{line}") {
                // A closed pipe (`| head`) is a normal way to stop.
                return if e.kind() == std::io::ErrorKind::BrokenPipe {
                    Ok(ExitCode::SUCCESS)
                } else {
                    Err(e.into())
                };
            }
            printed += 1;
            if args.count.is_some_and(|n| printed >= n) {
                break;
            }
        }
    }
    let c = subscriber.counters();
    if c.rejected > 0 || c.lost > 0 {
        info!(
            rejected = c.rejected,
            lost = c.lost,
            "samples rejected by validation or lost while printing"
        );
    }
    Ok(ExitCode::SUCCESS)
}
