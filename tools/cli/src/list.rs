//! `posebus list`: the posebus services and the nodes (processes) of this host's namespace.

use std::process::ExitCode;

use posebus_shm_schema::services::PREFIX;
use posebus_transport::iceoryx2::node::NodeView;
use posebus_transport::iceoryx2::prelude::*;
use tracing::error;

/// Arguments of `posebus list`.
#[derive(clap::Args)]
pub struct Args {
    /// Remove the resources of dead nodes now (otherwise the next node created does it).
    #[arg(long)]
    cleanup: bool,
}

pub fn run(args: &Args) -> ExitCode {
    match list(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

struct ServiceRow {
    name: String,
    pattern: &'static str,
    detail: String,
}

fn list(args: &Args) -> anyhow::Result<()> {
    let config = posebus_transport::ipc_config()?;
    let mut rows = Vec::new();
    ipc::Service::list(&config, |service| {
        let name = service.static_details.name().as_str().to_string();
        if name.starts_with(PREFIX) {
            let nodes = service.dynamic_details.as_ref().map(|d| d.nodes.len()).unwrap_or(0);
            let (pattern, detail) = match service.static_details.messaging_pattern() {
                posebus_transport::iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(ps) => {
                    ("pub-sub", format!("{} ({} B), {nodes} nodes", ps.message_type_details().payload.type_name(), ps.message_type_details().payload.size()))
                }
                posebus_transport::iceoryx2::service::static_config::messaging_pattern::MessagingPattern::Event(_) => ("event", format!("{nodes} nodes")),
                _ => ("other", format!("{nodes} nodes")),
            };
            rows.push(ServiceRow { name, pattern, detail });
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list services: {e:?}"))?;
    rows.sort_by(|a, b| (&a.name, a.pattern).cmp(&(&b.name, b.pattern)));
    println!("services:");
    if rows.is_empty() {
        println!(
            "  (none: is a deployment running with the same {}?)",
            posebus_transport::PREFIX_ENV
        );
    }
    for row in &rows {
        println!("  {:<36} {:<8} {}", row.name, row.pattern, row.detail);
    }

    println!("nodes:");
    let mut dead = 0_usize;
    Node::<ipc::Service>::list(&config, |state| {
        match &state {
            NodeState::Alive(view) => println!("  alive  {}", describe(view.details())),
            NodeState::Dead(view) => {
                println!("  DEAD   {}", describe(view.details()));
                dead += 1;
            }
            NodeState::Inaccessible(id) => println!("  inaccessible {id:?} (another user?)"),
            NodeState::Undefined(id) => println!("  undefined {id:?}"),
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list nodes: {e:?}"))?;
    if dead > 0 {
        if args.cleanup {
            let removed = posebus_transport::remove_dead_nodes_in(&config)?;
            println!("  removed the resources of {removed} dead node(s)");
        } else {
            println!(
                "  (dead nodes' resources are removed when the next posebus process starts, or with --cleanup)"
            );
        }
    }
    Ok(())
}

fn describe(details: &Option<posebus_transport::iceoryx2::node::NodeDetails>) -> String {
    match details {
        Some(d) => format!("{} ({})", d.name().as_str(), d.executable()),
        None => "(no details)".to_string(),
    }
}
