//! `posebus record -o FILE.mcap`: records channels to an MCAP file that Foxglove opens and
//! `posebus replay` plays back (the logic is in `posebus-record`).

use std::io::{IsTerminal as _, Write as _};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use posebus_record::recorder::{self, Progress, RecordOptions};
use posebus_record::{Compression, WriterOptions};
use posebus_rt::Shutdown;
use posebus_shm_schema::{HealthState, clock};
use posebus_transport::HealthReporter;
use tracing::{error, warn};

/// Arguments of `posebus record`.
#[derive(clap::Args)]
pub struct Args {
    /// The file to write (MCAP).
    #[arg(
        short = 'o',
        long,
        required_unless_present = "output_dir",
        conflicts_with = "output_dir"
    )]
    output: Option<PathBuf>,
    /// Write `DIR/recording-<unix seconds>-<pid>.mcap` instead (a new file at each start, as
    /// under `posebus up`, so a restarted recorder never overwrites a cut-short recording).
    #[arg(long, value_name = "DIR")]
    output_dir: Option<PathBuf>,
    /// Services to record (`*` matches anything, e.g. `posebus/fused/*`); default: every
    /// posebus service, found again every half second.
    #[arg(long, num_args = 1..)]
    services: Vec<String>,
    /// Stop after this many seconds (otherwise Ctrl-C / SIGTERM, which finalize the file).
    #[arg(long)]
    duration: Option<f64>,
    /// Chunk compression: none, lz4 or zstd.
    #[arg(long, default_value = "zstd")]
    compression: Compression,
    /// Write only the raw channels, no Foxglove views.
    #[arg(long)]
    no_views: bool,
}

pub fn run(args: &Args) -> ExitCode {
    if args.duration.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
        eprintln!("--duration must be a positive number of seconds");
        return ExitCode::from(2);
    }
    match record(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error!("{e:#}");
            ExitCode::from(1)
        }
    }
}

fn show(progress: &Progress, tty: bool) {
    let line = format!(
        "recording {:.0} s: {} channels, {} samples ({} messages), {:.1} MB, lost {}",
        progress.elapsed_ns as f64 * 1e-9,
        progress.channels,
        progress.samples,
        progress.messages_written,
        progress.file_bytes as f64 / 1e6,
        progress.lost
    );
    let mut err = std::io::stderr().lock();
    let _ = if tty {
        write!(err, "\r{line}   ")
    } else {
        writeln!(err, "{line}")
    };
    let _ = err.flush();
}

/// The file to record into: `--output`, or a new name in `--output-dir`.
fn output_path(args: &Args) -> anyhow::Result<PathBuf> {
    if let Some(path) = &args.output {
        return Ok(path.clone());
    }
    let dir = args
        .output_dir
        .as_ref()
        .expect("clap requires --output or --output-dir");
    posebus_rt::files::create_private_dir(dir)
        .with_context(|| format!("creating {}", dir.display()))?;
    let unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    Ok(dir.join(format!("recording-{unix_s}-{}.mcap", std::process::id())))
}

fn record(args: &Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    // Past a file-size limit (`ulimit -f`) a write then fails (EFBIG) as on a full disk, and
    // the recorder reports it, instead of being killed by SIGXFSZ unannounced.
    // SAFETY: setting a signal's disposition to "ignore" has no preconditions.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    let node = posebus_transport::create_node("posebus-record")?;
    let output = output_path(args)?;
    // Reported like every process of a deployment; a second recorder beside the
    // deployment's records without reporting.
    let mut health = match HealthReporter::open(&node, "recorder") {
        Ok(mut health) => {
            health.set_state(HealthState::Streaming, "recording");
            Some(health)
        }
        Err(e) => {
            warn!("the recorder's health is not reported: {e}");
            None
        }
    };
    let options = RecordOptions {
        patterns: args.services.clone(),
        duration_ns: args.duration.map(|d| (d * 1e9) as u64),
        writer: WriterOptions {
            compression: args.compression,
            views: !args.no_views,
            ..WriterOptions::default()
        },
    };
    let tty = std::io::stderr().is_terminal();
    let summary = recorder::record(&node, &output, &options, shutdown.flag(), |p| {
        if let Some(health) = &mut health {
            health.counters().published = p.messages_written;
            health.tick(clock::now_ns());
        }
        show(p, tty)
    })?;
    if let Some(health) = &mut health {
        health.set_state(HealthState::Stopping, "recording finalized");
    }
    if tty {
        eprintln!();
    }
    let seconds = summary.elapsed_ns as f64 * 1e-9;
    for c in &summary.channels {
        eprintln!(
            "  {:<32} {:>8} received {:>6} lost {:>4} rejected{}",
            c.service,
            c.received,
            c.lost,
            c.rejected,
            if c.dropped_at_stop > 0 {
                format!(
                    " ({} of the lost still queued at the stop)",
                    c.dropped_at_stop
                )
            } else {
                String::new()
            }
        );
    }
    eprintln!(
        "wrote {} ({:.1} MB, {} messages) in {:.1} s: {:.2} MB/s, {:.0} samples/s, {} lost",
        summary.path.display(),
        summary.file_bytes as f64 / 1e6,
        summary.messages_written,
        seconds,
        summary.payload_bytes as f64 / 1e6 / seconds.max(1e-9),
        summary.samples as f64 / seconds.max(1e-9),
        summary.lost
    );
    println!(
        "{}",
        serde_json::json!({
            "file": summary.path.display().to_string(),
            "seconds": seconds,
            "samples": summary.samples,
            "messages_written": summary.messages_written,
            "payload_bytes": summary.payload_bytes,
            "file_bytes": summary.file_bytes,
            "lost": summary.lost,
            "channels": summary.channels.iter().map(|c| serde_json::json!({
                "service": c.service, "received": c.received, "lost": c.lost,
                "dropped_at_stop": c.dropped_at_stop,
                "rejected": c.rejected, "restarts": c.restarts,
            })).collect::<Vec<_>>(),
        })
    );
    Ok(())
}
