//! Logging setup shared by every posebus binary: `tracing` to stderr, level from
//! `RUST_LOG` (default `info`), each line tagged with the process name.
//!
//! A full-screen view (the live `posebus monitor`) draws on the terminal stderr goes to:
//! while it holds the log ([`hold`]), lines are kept instead of written, and written after
//! it, so none is lost and none tears the view.

use std::collections::VecDeque;
use std::io::Write;
use std::sync::Mutex;

/// Lines kept while the log is held; older ones are counted and dropped.
const HELD_LINES: usize = 1000;

/// The held lines (`None`: not held, lines go straight to stderr).
static HELD: Mutex<Option<Held>> = Mutex::new(None);

struct Held {
    lines: VecDeque<Vec<u8>>,
    dropped: u64,
}

/// Installs the stderr logger. Call once, first thing in `main`.
pub fn init(process: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| LogLine(Vec::new()))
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

/// Keeps log lines off the terminal until the guard is dropped, then writes them (the
/// newest [`HELD_LINES`], with a count of any older ones dropped).
#[must_use = "the log is released when the guard is dropped"]
pub fn hold() -> LogHold {
    let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
    held.get_or_insert_with(|| Held {
        lines: VecDeque::new(),
        dropped: 0,
    });
    LogHold { _private: () }
}

/// The guard of [`hold`].
pub struct LogHold {
    _private: (),
}

impl Drop for LogHold {
    fn drop(&mut self) {
        let held = HELD.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(held) = held {
            let mut stderr = std::io::stderr().lock();
            if held.dropped > 0 {
                let _ = writeln!(stderr, "({} older log lines dropped)", held.dropped);
            }
            for line in held.lines {
                let _ = stderr.write_all(&line);
            }
        }
    }
}

/// One formatted event: written whole when the formatter is done with it.
struct LogLine(Vec<u8>);

impl Write for LogLine {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogLine {
    fn drop(&mut self) {
        let line = std::mem::take(&mut self.0);
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        match held.as_mut() {
            Some(held) => {
                if held.lines.len() == HELD_LINES {
                    held.lines.pop_front();
                    held.dropped += 1;
                }
                held.lines.push_back(line);
            }
            None => {
                drop(held);
                let _ = std::io::stderr().write_all(&line);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_lines_are_kept_in_order_and_bounded() {
        let guard = hold();
        for i in 0..HELD_LINES + 5 {
            let mut line = LogLine(Vec::new());
            writeln!(line, "line {i}").unwrap();
        }
        {
            let mut held = HELD.lock().unwrap();
            let held = held.as_mut().expect("held");
            assert_eq!(held.dropped, 5);
            assert_eq!(held.lines.len(), HELD_LINES);
            assert_eq!(held.lines.front().unwrap(), b"line 5\n");
            // Not written to the test's stderr at the release.
            held.lines.clear();
            held.dropped = 0;
        }
        drop(guard);
        assert!(HELD.lock().unwrap().is_none());
    }
}
