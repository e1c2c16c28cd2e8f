//! The monitor's I/O: finds the channels (the deployment's, plus any posebus channel of a
//! known type that appears in the live service list), subscribes, drains, follows liveness
//! and feeds the statistics. The loop that sleeps is [`crate::acquire`].

use std::collections::{BTreeMap, BTreeSet};

use posebus_config::Deployment;
use posebus_shm_schema::HealthState;
use posebus_shm_schema::services::{self, EVENT_QOS, PREFIX};
use posebus_transport::iceoryx2::node::NodeView;
use posebus_transport::iceoryx2::port::listener::Listener;
use posebus_transport::iceoryx2::prelude::*;
use posebus_transport::iceoryx2::service::static_config::messaging_pattern::MessagingPattern;
use posebus_transport::{HealthReporter, Node, TransportError};

use crate::channel::{Channel, ChannelKind, ExpectedChannel, ReceiveMode, expected_channels};
use crate::fusion::FusionWindow;
use crate::liveness::ChannelState;

/// A channel changing state, for the report's event list and the log.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StateChange {
    /// Seconds since the monitor started.
    pub t_s: f64,
    /// The channel.
    pub service: String,
    /// Its new state.
    pub state: ChannelState,
    /// Why, in words.
    pub detail: String,
}

/// Settings of the monitor.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Width of the time-plot bins, ns.
    pub bin_ns: u64,
    /// Channels at or below this configured rate wake the monitor through their event
    /// service; faster ones are drained at each poll.
    pub event_max_rate_hz: f64,
    /// The poll interval, ns.
    pub poll_ns: u64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            bin_ns: 1_000_000_000,
            event_max_rate_hz: 30.0,
            poll_ns: 20_000_000,
        }
    }
}

/// One service seen in the live list.
struct Listed {
    kind: Option<ChannelKind>,
    type_name: String,
    dead_nodes: BTreeSet<String>,
}

/// Everything the monitor watches.
pub struct Monitor {
    node: Node,
    /// This monitor's own health, when it runs as a deployment's process, and its service
    /// (not watched: the monitor does not judge itself).
    health: Option<(HealthReporter, String)>,
    ipc_config: Config,
    /// The deployment's origin (file or embedded default).
    pub origin: String,
    /// The iceoryx2 namespace prefix (empty: iceoryx2's default).
    pub namespace: String,
    /// The settings.
    pub settings: Settings,
    expected: Vec<ExpectedChannel>,
    /// The channels, in the order they were found.
    pub channels: Vec<Channel>,
    /// The fusion loop's figures.
    pub fusion: FusionWindow,
    /// State changes, oldest first.
    pub events: Vec<StateChange>,
    /// posebus pub-sub services of a type the monitor does not read: service -> type name.
    pub unmonitored: BTreeMap<String, String>,
    /// When the monitor started, ns.
    pub start_ns: u64,
    /// When the first sample of any channel arrived, ns.
    pub first_sample_ns: Option<u64>,
    /// How many of the deployment's channels exist now.
    pub present: usize,
    /// Errors of the service listing, counted.
    pub list_errors: u64,
}

/// Why the monitor could not start.
#[derive(Debug, thiserror::Error)]
pub enum MonitorStartError {
    /// The node or namespace could not be set up.
    #[error(transparent)]
    Transport(#[from] TransportError),
}

impl Monitor {
    /// A monitor of `deployment` in this process's namespace (`POSEBUS_IPC_PREFIX`).
    ///
    /// # Errors
    /// [`MonitorStartError`] when the node cannot be created.
    pub fn new(
        deployment: &Deployment,
        settings: Settings,
        now_ns: u64,
    ) -> Result<Self, MonitorStartError> {
        let ipc_config = posebus_transport::ipc_config()?;
        let node = posebus_transport::create_node("posebus-monitor")?;
        let expected = expected_channels(deployment);
        let channels = expected
            .iter()
            .map(|e| {
                Channel::new(
                    &e.service,
                    e.kind,
                    Some(e),
                    now_ns,
                    settings.bin_ns,
                    settings.event_max_rate_hz,
                )
            })
            .collect();
        Ok(Self {
            node,
            health: None,
            namespace: std::env::var(posebus_transport::PREFIX_ENV).unwrap_or_default(),
            ipc_config,
            origin: deployment.origin.clone(),
            settings,
            expected,
            channels,
            fusion: FusionWindow::default(),
            events: Vec::new(),
            unmonitored: BTreeMap::new(),
            start_ns: now_ns,
            first_sample_ns: None,
            present: 0,
            list_errors: 0,
        })
    }

    /// Number of channels the deployment lists.
    pub fn expected_count(&self) -> usize {
        self.expected.len()
    }

    /// Whether the monitor is still waiting for the pipeline (no sample on any channel).
    pub fn waiting(&self) -> bool {
        self.first_sample_ns.is_none()
    }

    fn list(&mut self) -> BTreeMap<String, Listed> {
        let mut listed: BTreeMap<String, Listed> = BTreeMap::new();
        let result = ipc::Service::list(&self.ipc_config, |service| {
            let name = service.static_details.name().as_str().to_string();
            if !name.starts_with(PREFIX) {
                return CallbackProgression::Continue;
            }
            let dead: Vec<String> = service
                .dynamic_details
                .iter()
                .flat_map(|d| d.nodes.iter())
                .filter_map(|n| match n {
                    NodeState::Dead(view) => Some(
                        view.details()
                            .as_ref()
                            .map(|d| d.name().as_str().to_string())
                            .unwrap_or_else(|| "(unnamed)".to_string()),
                    ),
                    _ => None,
                })
                .collect();
            let entry = listed.entry(name).or_insert_with(|| Listed {
                kind: None,
                type_name: String::new(),
                dead_nodes: BTreeSet::new(),
            });
            entry.dead_nodes.extend(dead);
            if let MessagingPattern::PublishSubscribe(ps) =
                service.static_details.messaging_pattern()
            {
                let details = ps.message_type_details();
                let payload = details.payload.type_name().to_string();
                let header = details.user_header.type_name().to_string();
                entry.kind = ChannelKind::from_type_names(&payload, &header);
                entry.type_name = if entry.kind == Some(ChannelKind::Ultrasound) {
                    header
                } else {
                    payload
                };
            }
            CallbackProgression::Continue
        });
        if result.is_err() {
            self.list_errors += 1;
        }
        listed
    }

    /// Lists the live services: opens the channels that appeared (the deployment's and new
    /// ones of a known type) and returns a listener for each newly opened channel that
    /// wakes the monitor (index into [`channels`](Self::channels)); records which channels
    /// have a dead node attached; then updates every channel's liveness.
    pub fn discover(&mut self, now_ns: u64) -> Vec<(usize, Listener<ipc::Service>)> {
        let listed = self.list();
        // Channels found live that the deployment does not list.
        for (name, l) in &listed {
            if self.health.as_ref().is_some_and(|(_, own)| own == name) {
                continue;
            }
            let Some(kind) = l.kind else {
                if !l.type_name.is_empty() {
                    self.unmonitored.insert(name.clone(), l.type_name.clone());
                }
                continue;
            };
            if !self.channels.iter().any(|c| &c.service == name) {
                self.channels.push(Channel::new(
                    name,
                    kind,
                    None,
                    self.start_ns,
                    self.settings.bin_ns,
                    self.settings.event_max_rate_hz,
                ));
            }
        }
        self.present = self
            .expected
            .iter()
            .filter(|e| listed.get(&e.service).is_some_and(|l| l.kind.is_some()))
            .count();
        let mut listeners = Vec::new();
        for index in 0..self.channels.len() {
            let channel = &mut self.channels[index];
            let entry = listed.get(&channel.service);
            if !channel.is_open() && entry.is_some_and(|l| l.kind == Some(channel.kind)) {
                match channel.open(&self.node, now_ns) {
                    Ok(()) => {
                        tracing::info!("{}: subscribed", channel.service);
                        if channel.mode == ReceiveMode::Event {
                            match open_listener(&self.node, &channel.service) {
                                Ok(l) => listeners.push((index, l)),
                                Err(e) => {
                                    tracing::warn!(
                                        "{}: no event listener ({e}); polling it",
                                        channel.service
                                    );
                                    channel.mode = ReceiveMode::Poll;
                                }
                            }
                        }
                    }
                    Err(e) => {
                        let text = e.to_string();
                        if channel.open_error.as_deref() != Some(text.as_str()) {
                            tracing::warn!("{}: cannot subscribe: {text}", channel.service);
                        }
                        channel.open_error = Some(text);
                    }
                }
            }
            let dead = entry.and_then(|l| l.dead_nodes.iter().next().cloned());
            let t_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
            if let Some(state) = channel.update_state(now_ns, dead) {
                let detail = match state {
                    ChannelState::Live => "samples arrive".to_string(),
                    ChannelState::Waiting => "no sample yet".to_string(),
                    ChannelState::Silent => "no sample for 10 periods, publisher attached".into(),
                    ChannelState::Dead => match &channel.dead_node {
                        Some(n) => format!("no sample; node {n:?} is dead"),
                        None => "no sample; no publisher".to_string(),
                    },
                };
                tracing::info!("{}: {} ({detail})", channel.service, state.as_str());
                self.events.push(StateChange {
                    t_s,
                    service: channel.service.clone(),
                    state,
                    detail,
                });
            }
        }
        listeners
    }

    /// Takes every queued sample of every open channel.
    pub fn drain(&mut self, now_ns: u64) {
        for index in 0..self.channels.len() {
            self.drain_channel(index, now_ns);
        }
    }

    /// Takes every queued sample of the channels at `indices`.
    pub fn drain_only(&mut self, indices: &[usize], now_ns: u64) {
        for &index in indices {
            if index < self.channels.len() {
                self.drain_channel(index, now_ns);
            }
        }
    }

    fn drain_channel(&mut self, index: usize, now_ns: u64) {
        let channel = &mut self.channels[index];
        if channel.drain(now_ns) > 0 && self.first_sample_ns.is_none() {
            self.first_sample_ns = Some(now_ns);
        }
        for stats in channel.stats_received.drain(..) {
            let t_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
            self.fusion.push(stats, t_s);
        }
    }
}

/// A listener on the event service paired with `service`, opened with the schema's event
/// settings.
fn open_listener(node: &Node, service: &str) -> Result<Listener<ipc::Service>, String> {
    let name = ServiceName::new(service).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .event()
        .max_notifiers(EVENT_QOS.max_notifiers)
        .max_listeners(EVENT_QOS.max_listeners)
        .max_nodes(EVENT_QOS.max_nodes)
        .open_or_create()
        .map_err(|e| format!("{e:?}"))?
        .listener_builder()
        .create()
        .map_err(|e| format!("{e:?}"))
}

impl Monitor {
    /// Reports this monitor's health on `posebus/health/<process>` (and to systemd), as a
    /// process of the deployment does; [`acquire`](crate::acquire) keeps it current.
    ///
    /// # Errors
    /// [`TransportError`] if the health channel cannot be opened (another process of that
    /// name runs).
    pub fn report_health_as(&mut self, process: &str) -> Result<(), TransportError> {
        let mut health = HealthReporter::open(&self.node, process)?;
        health.set_state(HealthState::Streaming, "watching the deployment");
        self.health = Some((health, services::health(process)));
        Ok(())
    }

    /// Keeps the health report current (once a second) and the service manager's watchdog
    /// fed. Cheap when not due.
    pub fn tick_health(&mut self, now_ns: u64) {
        if let Some((health, _)) = &mut self.health {
            health.tick(now_ns);
        }
    }
}
