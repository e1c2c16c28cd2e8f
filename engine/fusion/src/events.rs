//! Notable events of the loop, logged by a helper thread so the real-time thread never
//! formats or writes a log line: the tick hands a small `Copy` event to a bounded crossbeam
//! channel with `try_send` (no allocation, never blocks; a full channel drops the event and
//! counts it).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tracing::{info, warn};

/// Something the loop wants logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A publisher appeared on input `input`.
    InputConnected {
        /// Input index.
        input: usize,
    },
    /// Input `input` has no publisher any more.
    InputLost {
        /// Input index.
        input: usize,
    },
    /// Tool `tool` turned valid.
    ToolValid {
        /// Tool index.
        tool: usize,
    },
    /// Tool `tool` turned invalid (stale or never seen).
    ToolInvalid {
        /// Tool index.
        tool: usize,
    },
    /// The measurement queue was full: a measurement of input `input` was dropped.
    QueueFull {
        /// Input index.
        input: usize,
    },
}

/// The sending side, owned by the loop.
#[derive(Clone)]
pub struct EventSink {
    sender: Sender<Event>,
    dropped: Arc<AtomicU64>,
}

impl EventSink {
    /// Hands an event to the logger thread without blocking or allocating.
    pub fn emit(&self, event: Event) {
        if let Err(TrySendError::Full(_)) = self.sender.try_send(event) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The receiving side, until [`EventLogger::spawn`] hands it to the logger thread.
pub struct EventSource {
    receiver: Receiver<Event>,
    dropped: Arc<AtomicU64>,
}

/// A connected sink and source (the sink goes to the loop, the source to the logger).
pub fn channel() -> (EventSink, EventSource) {
    let (sender, receiver) = crossbeam_channel::bounded(256);
    let dropped = Arc::new(AtomicU64::new(0));
    (
        EventSink {
            sender,
            dropped: Arc::clone(&dropped),
        },
        EventSource { receiver, dropped },
    )
}

impl EventSink {
    /// A sink whose events nobody logs (tests, benchmarks).
    pub fn discarding() -> Self {
        channel().0
    }
}

/// The logger thread. It ends once every [`EventSink`] is dropped.
pub struct EventLogger {
    handle: Option<JoinHandle<()>>,
}

impl EventLogger {
    /// Starts the thread; `inputs` and `tools` name the indices in log lines.
    ///
    /// # Errors
    /// If the thread cannot be spawned.
    pub fn spawn(
        source: EventSource,
        inputs: Vec<String>,
        tools: Vec<String>,
    ) -> std::io::Result<Self> {
        let handle = std::thread::Builder::new()
            .name("fusion-events".into())
            .spawn(move || log_events(&source.receiver, &inputs, &tools, &source.dropped))?;
        Ok(Self {
            handle: Some(handle),
        })
    }
}

impl Drop for EventLogger {
    fn drop(&mut self) {
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}

fn log_events(
    receiver: &Receiver<Event>,
    inputs: &[String],
    tools: &[String],
    dropped: &AtomicU64,
) {
    let input = |i: usize| inputs.get(i).map(String::as_str).unwrap_or("?");
    let tool = |i: usize| tools.get(i).map(String::as_str).unwrap_or("?");
    for event in receiver {
        match event {
            Event::InputConnected { input: i } => info!("input {} connected", input(i)),
            Event::InputLost { input: i } => warn!(
                "input {} has no publisher: waiting for it (its tools will turn invalid)",
                input(i)
            ),
            Event::ToolValid { tool: t } => info!("tool {} valid", tool(t)),
            Event::ToolInvalid { tool: t } => {
                warn!("tool {} INVALID: no fresh measurement", tool(t))
            }
            Event::QueueFull { input: i } => warn!(
                "measurement queue full: dropped a measurement of {}",
                input(i)
            ),
        }
    }
    let lost = dropped.load(Ordering::Relaxed);
    if lost > 0 {
        warn!("{lost} loop events were not logged (the log channel was full)");
    }
}
