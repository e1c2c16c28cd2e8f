//! Process infrastructure shared by every posebus process: the host clock, fixed-rate loops
//! on absolute deadlines, the real-time setup (CPU pinning, `SCHED_FIFO`, `mlockall`) and
//! clean shutdown on SIGINT/SIGTERM.
//!
//! Setup functions may allocate, log and fail; [`clock::now_ns`], [`DeadlineLoop::wait`] and
//! [`DeadlineLoop::tick_at`] are callable from a real-time loop (no allocation, no locks).
#![deny(missing_docs)]

pub mod clock;
mod deadline;
pub mod exit;
pub mod logging;
pub mod realtime;
mod shutdown;

pub use deadline::{DeadlineLoop, Tick};
pub use realtime::{RealtimeRequest, RealtimeSetup, RealtimeStatus};
pub use shutdown::Shutdown;
