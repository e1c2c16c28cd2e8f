//! Exit codes of posebus binaries: 0 on success, 1 for a runtime failure (logged), 2 for bad
//! configuration or usage.

use std::process::ExitCode;

/// Bad configuration or usage.
pub const USAGE: u8 = 2;

/// The exit code of a binary's `run`: success, or the error logged (with its causes, the
/// alternate `{:#}` form) and 1.
pub fn from_run<E: std::fmt::Display>(result: Result<(), E>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::from(1)
        }
    }
}
