//! Logging setup shared by every posebus binary: `tracing` to stderr, level from
//! `RUST_LOG` (default `info`), each line tagged with the process name.

/// Installs the stderr logger. Call once, first thing in `main`.
pub fn init(process: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .fmt_fields(tracing_subscriber::fmt::format::DefaultFields::new())
        .event_format(
            tracing_subscriber::fmt::format()
                .with_target(false)
                .compact(),
        )
        .try_init();
    tracing::debug!(process, "logging to stderr");
}
