//! Retrying a setup step that can fail for a while (another process still starting or
//! stopping).

use posebus_shm_schema::clock;

use crate::Shutdown;

/// Runs `attempt` until it succeeds, its error is not `transient`, or a shutdown is
/// requested; logs each failure and backs off from 100 ms to 2 s between tries. For setup
/// only (it sleeps and logs).
///
/// # Errors
/// The last error, when it is not transient or a shutdown was requested.
pub fn retry<T, E: core::fmt::Display>(
    what: &str,
    shutdown: &Shutdown,
    transient: impl Fn(&E) -> bool,
    mut attempt: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let mut backoff_ms = 100;
    loop {
        match attempt() {
            Ok(value) => return Ok(value),
            Err(e) if transient(&e) && !shutdown.requested() => {
                tracing::warn!("{what}: {e}; retrying in {backoff_ms} ms");
                let _ = clock::sleep_ns(backoff_ms * 1_000_000, || shutdown.requested());
                backoff_ms = (backoff_ms * 2).min(2_000);
            }
            Err(e) => return Err(e),
        }
    }
}
