//! Clean shutdown on SIGINT and SIGTERM.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A flag set when the process receives SIGINT or SIGTERM.
///
/// The signal handler only stores to an atomic (signal safe); loops poll
/// [`requested`](Self::requested) or pass [`flag`](Self::flag) to
/// [`DeadlineLoop::wait`](crate::DeadlineLoop::wait), whose sleep the signal interrupts.
#[derive(Debug, Clone)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// Installs the handlers for SIGINT and SIGTERM.
    ///
    /// # Errors
    /// The operating system's error if a handler cannot be installed.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(signal, Arc::clone(&flag))?;
        }
        Ok(Self(flag))
    }

    /// A flag no signal sets (for tests and embedded use); [`request`](Self::request) sets it.
    pub fn manual() -> Self {
        Self(Arc::new(AtomicBool::new(false)))
    }

    /// Whether a shutdown was requested.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Requests a shutdown.
    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// The underlying flag.
    pub fn flag(&self) -> &AtomicBool {
        &self.0
    }
}
