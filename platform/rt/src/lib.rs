//! Process infrastructure shared by every posebus process: fixed-rate loops on absolute
//! deadlines of the host clock (the contract's time base, `posebus_shm_schema::clock`), the
//! real-time setup (CPU pinning, `SCHED_FIFO`, `mlockall`), clean shutdown on SIGINT/SIGTERM,
//! retried setup steps, exit codes and logging, private directories and atomically written
//! files ([`files`]), and the counting allocator that proves a hot
//! path allocates nothing ([`alloc_count`]).
//!
//! Setup functions may allocate, log and fail; [`DeadlineLoop::wait`] and
//! [`DeadlineLoop::tick_at`] are callable from a real-time loop (no allocation, no locks).
#![deny(missing_docs)]

pub mod alloc_count;
mod deadline;
pub mod exit;
pub mod files;
pub mod logging;
pub mod realtime;
mod retry;
mod shutdown;

pub use deadline::{DeadlineLoop, Tick};
pub use realtime::{RealtimeRequest, RealtimeSetup, RealtimeStatus};
pub use retry::retry;
pub use shutdown::Shutdown;
