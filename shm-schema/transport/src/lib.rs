//! The one transport layer of posebus: opens every iceoryx2 service with the QoS of the
//! schema ([`Topic::QOS`]), so no process can open a channel differently.
//!
//! - [`create_node`] makes a node in the deployment's namespace (the `POSEBUS_IPC_PREFIX`
//!   environment variable; tests set a unique one so parallel runs never collide) and cleans
//!   up the resources of processes that died (`kill -9`) before it.
//! - [`Publisher`] sends samples zero-copy, numbers them (`seq`), stamps the publish time
//!   and wakes listeners through the paired event service.
//! - [`Subscriber`] receives, validates (counting rejections instead of passing bad values
//!   on), and tracks sequence gaps and publisher restarts.
//!
//! Setup (`open`) allocates and may fail with a descriptive error; `publish` and `receive`
//! do not allocate and are callable from a real-time tick.
//!
//! ```
//! use posebus_shm_schema::{FusedPose, Name};
//! use posebus_transport::{Publisher, Subscriber, create_node_with_prefix};
//!
//! let node = create_node_with_prefix("doc", "posebus_doc_transport_").unwrap();
//! let mut publisher = Publisher::<FusedPose>::open(&node, "posebus/fused/doc").unwrap();
//! let mut subscriber = Subscriber::<FusedPose>::open(&node, "posebus/fused/doc", 8).unwrap();
//!
//! let mut pose = FusedPose::EMPTY;
//! pose.tool = Name::new("doc").unwrap();
//! publisher.publish(&mut pose).unwrap();
//! let sample = subscriber.receive().unwrap().expect("one sample");
//! assert_eq!(sample.seq, 0);
//! assert_eq!(subscriber.counters().received, 1);
//! ```
#![deny(missing_docs)]

mod any;
mod frames;
mod health;

pub use any::{AnyReceived, AnySubscriber};
pub use frames::{FrameHeader, FramePublishError, FramePublisher, FrameSubscriber, ReceivedFrame};
pub use health::{HEALTH_PERIOD_NS, HealthReporter};

use core::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use posebus_shm_schema::InvalidSample;
use posebus_shm_schema::clock;
use posebus_shm_schema::services::{EVENT_QOS, Topic};

pub use iceoryx2;

/// The environment variable that selects the iceoryx2 namespace (resource prefix) of a
/// deployment. Unset: iceoryx2's default, shared with its own tools.
pub const PREFIX_ENV: &str = "POSEBUS_IPC_PREFIX";

/// A posebus node: one per process.
pub type Node = iceoryx2::node::Node<ipc::Service>;

/// A node whose ports may move between threads (iceoryx2's `ipc_threadsafe`, on the same
/// shared memory as [`Node`]'s): for a [`Publisher`] driven from another library's
/// callbacks (the Zenoh bridge's import).
pub type ThreadSafeNode = iceoryx2::node::Node<ipc_threadsafe::Service>;

/// A received sample: borrowed from shared memory, dereferences to the payload.
pub type Received<T> = Sample<ipc::Service, T, ()>;

/// Errors while opening a node or a channel. Setup-time only: they carry the names
/// needed to act on them.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The namespace prefix or a name is not usable by iceoryx2.
    #[error("invalid name {name:?}: {reason}")]
    InvalidName {
        /// The offending name.
        name: String,
        /// Why iceoryx2 refused it.
        reason: String,
    },
    /// The node could not be created.
    #[error("cannot create the iceoryx2 node {name:?}: {reason}")]
    Node {
        /// The node name.
        name: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The service could not be opened or created.
    #[error("cannot open channel {service}: {reason}")]
    Service {
        /// The service name.
        service: String,
        /// iceoryx2's error, with a hint where one helps.
        reason: String,
        /// Whether retrying later can succeed (a race with another process creating or
        /// removing the service), as opposed to a mismatch that needs a fix.
        transient: bool,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create a {port} on {service}: {reason}")]
    Port {
        /// Which kind of port.
        port: &'static str,
        /// The service name.
        service: String,
        /// iceoryx2's error, with a hint where one helps.
        reason: String,
        /// Whether retrying later can succeed (e.g. the previous publisher is shutting down).
        transient: bool,
    },
}

impl TransportError {
    /// Whether retrying the same operation later can succeed.
    pub fn is_transient(&self) -> bool {
        match self {
            Self::Service { transient, .. } | Self::Port { transient, .. } => *transient,
            Self::InvalidName { .. } | Self::Node { .. } => false,
        }
    }
}

/// The iceoryx2 configuration of this deployment: iceoryx2's defaults, with the resource
/// prefix taken from [`PREFIX_ENV`] when set.
///
/// # Errors
/// [`TransportError::InvalidName`] if the prefix is not a valid file name.
pub fn ipc_config() -> Result<Config, TransportError> {
    match std::env::var(PREFIX_ENV) {
        Ok(prefix) if !prefix.is_empty() => config_with_prefix(&prefix),
        _ => Ok(Config::default()),
    }
}

fn config_with_prefix(prefix: &str) -> Result<Config, TransportError> {
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|e| TransportError::InvalidName {
            name: prefix.to_string(),
            reason: format!("{e:?}"),
        })?;
    Ok(config)
}

/// Creates this process's node in the deployment's namespace (see [`ipc_config`]).
/// Creating a node removes the resources of nodes whose process died.
///
/// # Errors
/// [`TransportError`] if the name or prefix is invalid or iceoryx2 refuses the node.
pub fn create_node(name: &str) -> Result<Node, TransportError> {
    build_node(name, &ipc_config()?)
}

/// Like [`create_node`] with an explicit namespace prefix (tests, embedded use).
///
/// # Errors
/// [`TransportError`] if the name or prefix is invalid or iceoryx2 refuses the node.
pub fn create_node_with_prefix(name: &str, prefix: &str) -> Result<Node, TransportError> {
    build_node(name, &config_with_prefix(prefix)?)
}

/// Like [`create_node`] for a [`ThreadSafeNode`].
///
/// # Errors
/// [`TransportError`] if the name or prefix is invalid or iceoryx2 refuses the node.
pub fn create_threadsafe_node(name: &str) -> Result<ThreadSafeNode, TransportError> {
    build_node(name, &ipc_config()?)
}

fn build_node<S: iceoryx2::service::Service>(
    name: &str,
    config: &Config,
) -> Result<iceoryx2::node::Node<S>, TransportError> {
    let node_name = NodeName::new(name).map_err(|e| TransportError::InvalidName {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config)
        // Processes handle SIGINT/SIGTERM themselves (posebus_rt::Shutdown).
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| TransportError::Node {
            name: name.to_string(),
            reason: format!("{e:?}"),
        })
}

/// Removes the resources (shared memory, port registrations) of every node of the
/// deployment's namespace whose process died, so a killed publisher's channel is free for
/// its restart and no shared memory is left behind. Returns how many dead nodes were
/// removed. Lists every node: for a housekeeping thread, not a real-time loop.
///
/// # Errors
/// [`TransportError`] if the namespace's configuration is invalid or the nodes cannot be
/// listed.
pub fn remove_dead_nodes() -> Result<usize, TransportError> {
    remove_dead_nodes_in(&ipc_config()?)
}

/// [`remove_dead_nodes`] in the namespace of `config`.
///
/// # Errors
/// [`TransportError`] if the nodes cannot be listed.
pub fn remove_dead_nodes_in(config: &Config) -> Result<usize, TransportError> {
    let mut dead = Vec::new();
    Node::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::Node {
        name: "(listing nodes)".to_string(),
        reason: format!("{e:?}"),
    })?;
    // A node another process removed meanwhile is not an error.
    Ok(dead
        .into_iter()
        .filter_map(|view| view.try_remove_stale_resources().ok())
        .count())
}

pub(crate) fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| TransportError::InvalidName {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })
}

/// Opens (or creates) the pub-sub service `name` for payload `T` with `T::QOS`.
///
/// # Errors
/// [`TransportError::Service`], e.g. when another process opened it with another layout
/// (a different schema version).
pub fn open_service<T: Topic>(
    node: &Node,
    name: &str,
) -> Result<PubSubFactory<ipc::Service, T, ()>, TransportError> {
    open_service_in(node, name)
}

fn open_service_in<S: iceoryx2::service::Service, T: Topic>(
    node: &iceoryx2::node::Node<S>,
    name: &str,
) -> Result<PubSubFactory<S, T, ()>, TransportError> {
    with_qos(
        node.service_builder(&service_name(name)?)
            .publish_subscribe::<T>(),
        T::QOS,
    )
    .open_or_create()
    .map_err(|e| service_error(name, e))
}

/// `builder` with every setting of `qos`: the one place a channel's QoS is applied.
pub(crate) fn with_qos<P, H, S: iceoryx2::service::Service>(
    builder: iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>,
    qos: posebus_shm_schema::services::PubSubQos,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>
where
    P: core::fmt::Debug + IceoryxSend + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    builder
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
        .history_size(qos.history_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .enable_safe_overflow(qos.safe_overflow)
}

/// A subscriber port that could not be created on `service` with a queue of `buffer`
/// (the channel allows `max`).
pub(crate) fn subscriber_port_error(
    service: &str,
    buffer: usize,
    max: usize,
    error: impl core::fmt::Debug,
) -> TransportError {
    TransportError::Port {
        port: "subscriber",
        service: service.to_string(),
        reason: format!("{error:?} (queue of {buffer} asked, the channel allows {max})"),
        transient: false,
    }
}

fn service_error(
    name: &str,
    e: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
) -> TransportError {
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeCreateError as Create, PublishSubscribeOpenError as Open,
        PublishSubscribeOpenOrCreateError as Either,
    };
    let hint = match e {
        Either::PublishSubscribeOpenError(Open::IncompatibleTypes) => {
            " (another process uses a different sample layout: rebuild every process from one schema version)"
        }
        _ => "",
    };
    let transient = matches!(
        e,
        Either::PublishSubscribeOpenError(
            Open::DoesNotExist
                | Open::HangsInCreation
                | Open::IsMarkedForDestruction
                | Open::ServiceInCorruptedState
        ) | Either::PublishSubscribeCreateError(
            Create::AlreadyExists
                | Create::IsBeingCreatedByAnotherInstance
                | Create::HangsInCreation
        ) | Either::SystemInFlux
    );
    TransportError::Service {
        service: name.to_string(),
        reason: format!("{e:?}{hint}"),
        transient,
    }
}

pub(crate) fn open_event<S: iceoryx2::service::Service>(
    node: &iceoryx2::node::Node<S>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, TransportError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(EVENT_QOS.max_notifiers)
        .max_listeners(EVENT_QOS.max_listeners)
        .max_nodes(EVENT_QOS.max_nodes)
        .open_or_create()
        .map_err(|e| TransportError::Service {
            service: format!("{name} (event)"),
            reason: format!("{e:?}"),
            transient: true,
        })
}

/// A notifier or listener that could not be created: usually a port of a process that is
/// exiting, so worth retrying.
pub(crate) fn event_port_error(
    port: &'static str,
    service: &str,
    error: impl core::fmt::Debug,
) -> TransportError {
    TransportError::Port {
        port,
        service: service.to_string(),
        reason: format!("{error:?}"),
        transient: true,
    }
}

/// Why a sample could not be published. `Copy` and string-free: counted on a hot path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PublishError {
    /// No shared-memory sample could be loaned.
    #[error("cannot loan a sample: {0:?}")]
    Loan(iceoryx2::port::LoanError),
    /// The sample could not be delivered.
    #[error("cannot send a sample: {0:?}")]
    Send(iceoryx2::port::SendError),
}

/// The one publisher of a channel: sends zero-copy, numbers the samples, stamps the publish
/// time and wakes the channel's listeners. On a [`Node`] it stays on its thread; opened on a
/// [`ThreadSafeNode`] ([`Publisher::open_threadsafe`]) it is `Send` and `Sync`.
pub struct Publisher<T: Topic, S: iceoryx2::service::Service = ipc::Service> {
    service: PubSubFactory<S, T, ()>,
    publisher: iceoryx2::port::publisher::Publisher<S, T, ()>,
    notifier: Notifier<S>,
    next_seq: u64,
}

impl<T: Topic> Publisher<T> {
    /// Opens channel `name` as its publisher. Only one publisher per channel is allowed.
    ///
    /// # Errors
    /// [`TransportError`]; in particular a [`TransportError::Port`] when another process
    /// already publishes on the channel.
    pub fn open(node: &Node, name: &str) -> Result<Self, TransportError> {
        Self::open_in(node, name)
    }
}

impl<T: Topic> Publisher<T, ipc_threadsafe::Service> {
    /// Like [`Publisher::open`] on a [`ThreadSafeNode`]: a publisher that may be moved to
    /// and used from any thread (one at a time).
    ///
    /// # Errors
    /// As [`Publisher::open`].
    pub fn open_threadsafe(node: &ThreadSafeNode, name: &str) -> Result<Self, TransportError> {
        Self::open_in(node, name)
    }
}

impl<T: Topic, S: iceoryx2::service::Service> Publisher<T, S> {
    fn open_in(node: &iceoryx2::node::Node<S>, name: &str) -> Result<Self, TransportError> {
        let service = open_service_in::<S, T>(node, name)?;
        let publisher = service.publisher_builder().create().map_err(|e| TransportError::Port {
            port: "publisher",
            service: name.to_string(),
            reason: match e {
                iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    "another process already publishes on this channel (one publisher per channel)".to_string()
                }
                e => format!("{e:?}"),
            },
            // The other publisher may be a process that is exiting.
            transient: true,
        })?;
        let notifier = open_event(node, name)?
            .notifier_builder()
            .create()
            .map_err(|e| event_port_error("notifier", name, e))?;
        Ok(Self {
            service,
            publisher,
            notifier,
            next_seq: 0,
        })
    }

    /// Sets `sample`'s sequence number and publish time, copies it into a loaned
    /// shared-memory sample, sends it and wakes the listeners. Returns the sequence number.
    /// Allocation-free.
    ///
    /// # Errors
    /// [`PublishError`]; the sequence number is consumed anyway, so subscribers see the loss.
    pub fn publish(&mut self, sample: &mut T) -> Result<u64, PublishError> {
        let seq = self.next_seq;
        self.next_seq += 1;
        let slot = self.publisher.loan_uninit().map_err(PublishError::Loan)?;
        sample.set_published(seq, clock::now_ns());
        slot.write_payload(*sample)
            .send()
            .map_err(PublishError::Send)?;
        // Nobody listening is not an error; a failed wake-up only delays a sleeping reader
        // until its timeout, it loses no data.
        let _ = self.notifier.notify();
        Ok(seq)
    }

    /// Sequence number the next sample will get.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Number of subscribers connected now.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// What a [`Subscriber`] counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReceiveCounters {
    /// Samples received and accepted.
    pub received: u64,
    /// Samples rejected by validation.
    pub rejected: u64,
    /// Samples lost according to the sequence numbers (overflowed while this subscriber
    /// was slow, or never delivered).
    pub lost: u64,
    /// Times the publisher changed (restarted driver) or its sequence went backwards.
    pub restarts: u64,
    /// The newest rejection reason.
    pub last_rejection: Option<InvalidSample>,
}

/// What every subscriber has, whatever its payload: the iceoryx2 service and subscriber,
/// the paired listener, the sequence tracking and the counters. [`Subscriber`] and
/// [`FrameSubscriber`] add how their samples are received and checked.
pub(crate) struct SubscriberPorts<P, H>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized + 'static,
    H: ZeroCopySend + core::fmt::Debug,
{
    service: PubSubFactory<ipc::Service, P, H>,
    pub(crate) subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, P, H>,
    listener: Listener<ipc::Service>,
    last: Option<(iceoryx2::identifiers::UniquePublisherId, u64)>,
    counters: ReceiveCounters,
}

impl<P, H> SubscriberPorts<P, H>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized + 'static,
    H: ZeroCopySend + core::fmt::Debug,
{
    /// A subscriber of `service` (channel `name`) with a queue of `buffer` samples, and its
    /// listener.
    pub(crate) fn open(
        node: &Node,
        name: &str,
        service: PubSubFactory<ipc::Service, P, H>,
        buffer: usize,
        max_buffer: usize,
    ) -> Result<Self, TransportError> {
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| subscriber_port_error(name, buffer, max_buffer, e))?;
        let listener = open_event(node, name)?
            .listener_builder()
            .create()
            .map_err(|e| event_port_error("listener", name, e))?;
        Ok(Self {
            service,
            subscriber,
            listener,
            last: None,
            counters: ReceiveCounters::default(),
        })
    }

    /// Books a received sample: rejected (`checked` is its validation error), or accepted
    /// with its sequence number from `publisher` (losses and publisher restarts counted).
    /// Whether to hand it out.
    pub(crate) fn accept(
        &mut self,
        checked: Result<u64, InvalidSample>,
        publisher: iceoryx2::identifiers::UniquePublisherId,
    ) -> bool {
        let seq = match checked {
            Ok(seq) => seq,
            Err(why) => {
                self.counters.rejected += 1;
                self.counters.last_rejection = Some(why);
                return false;
            }
        };
        let counters = &mut self.counters;
        match self.last {
            Some((last_publisher, last_seq)) if last_publisher == publisher && seq > last_seq => {
                counters.lost += seq - last_seq - 1;
            }
            Some(_) => counters.restarts += 1,
            None => {}
        }
        self.last = Some((publisher, seq));
        counters.received += 1;
        true
    }

    /// Sleeps on the listener until a wake-up or `timeout`; returns at once when samples
    /// are already queued, consuming the pending wake-ups so that the next wait sleeps.
    pub(crate) fn wait(
        &self,
        timeout: Duration,
    ) -> Result<(), iceoryx2::port::listener::ListenerWaitError> {
        if self.subscriber.has_samples().unwrap_or(false) {
            self.listener.try_wait(|_| {})?;
            return Ok(());
        }
        self.listener.timed_wait(|_| {}, timeout).map(|_| ())
    }

    pub(crate) fn counters(&self) -> &ReceiveCounters {
        &self.counters
    }

    pub(crate) fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }
}

/// A subscriber of a channel that validates every sample and tracks sequence gaps.
pub struct Subscriber<T: Topic> {
    ports: SubscriberPorts<T, ()>,
    name: String,
}

impl<T: Topic> Subscriber<T> {
    /// Opens channel `name` as a subscriber with a queue of `buffer` samples (1 for a
    /// latest-value reader; at most the channel's `subscriber_max_buffer_size`). The
    /// channel may exist before its publisher does: samples flow once it appears.
    ///
    /// # Errors
    /// [`TransportError`], e.g. when `buffer` exceeds what the channel allows.
    pub fn open(node: &Node, name: &str, buffer: usize) -> Result<Self, TransportError> {
        let service = open_service::<T>(node, name)?;
        let ports = SubscriberPorts::open(
            node,
            name,
            service,
            buffer,
            T::QOS.subscriber_max_buffer_size,
        )?;
        Ok(Self {
            ports,
            name: name.to_string(),
        })
    }

    /// The next valid sample, if any. Invalid samples are counted and skipped; transport
    /// errors are returned. Allocation-free.
    ///
    /// # Errors
    /// iceoryx2's [`ReceiveError`](iceoryx2::port::ReceiveError).
    pub fn receive(&mut self) -> Result<Option<Received<T>>, iceoryx2::port::ReceiveError> {
        while let Some(sample) = self.ports.subscriber.receive()? {
            let checked = sample.validate().map(|()| sample.seq());
            if self.ports.accept(checked, sample.origin()) {
                return Ok(Some(sample));
            }
        }
        Ok(None)
    }

    /// The next valid sample, copied out of shared memory first and validated as the copy:
    /// what was checked is what the caller holds, whatever the publisher's memory says
    /// later. For consumers that act on a sample (a robot). Allocation-free.
    ///
    /// # Errors
    /// iceoryx2's [`ReceiveError`](iceoryx2::port::ReceiveError).
    pub fn receive_copy(&mut self) -> Result<Option<T>, iceoryx2::port::ReceiveError>
    where
        T: Copy,
    {
        while let Some(sample) = self.ports.subscriber.receive()? {
            let copy: T = *sample;
            let checked = copy.validate().map(|()| copy.seq());
            if self.ports.accept(checked, sample.origin()) {
                return Ok(Some(copy));
            }
        }
        Ok(None)
    }

    /// Sleeps until the publisher signals new data or `timeout` passes (whichever first).
    /// Returns immediately if samples are already queued.
    ///
    /// # Errors
    /// iceoryx2's listener error (e.g. interrupted by a signal).
    pub fn wait(
        &self,
        timeout: Duration,
    ) -> Result<(), iceoryx2::port::listener::ListenerWaitError> {
        self.ports.wait(timeout)
    }

    /// The counters so far.
    pub fn counters(&self) -> &ReceiveCounters {
        self.ports.counters()
    }

    /// Number of publishers connected to the channel now.
    pub fn publishers(&self) -> usize {
        self.ports.publishers()
    }

    /// The channel's service name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

/// Removes every file of the iceoryx2 namespace `prefix` (shared memory in `/dev/shm` and
/// the files under iceoryx2's root directory). For tests that give each run its own
/// namespace: call it only once no process uses the namespace any more.
pub fn remove_namespace_files(prefix: &str) {
    let root = Config::default().global.root_path().to_string();
    let mut dirs = vec![
        std::path::PathBuf::from("/dev/shm"),
        std::path::PathBuf::from(&root),
    ];
    let mut index = 0;
    while index < dirs.len() {
        let dir = dirs[index].clone();
        index += 1;
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() && path.starts_with(&root) {
                dirs.push(path);
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(path);
            }
        }
    }
}
