//! `posebus replay FILE`: publishes a recording's driver channels (or a PLUS sequence
//! file's transforms and images) back into shared memory (the logic is in
//! `posebus-record`).

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use posebus_record::ReadError;
use posebus_record::plus::PlusNames;
use posebus_record::replay::{self, ReplayError, ReplayOptions, ReplayProgress, Speed};
use posebus_rt::Shutdown;

/// Arguments of `posebus replay`.
#[derive(clap::Args)]
pub struct Args {
    /// The recording (MCAP), or a PLUS sequence file (.mha, .nrrd).
    file: PathBuf,
    /// Pace: a factor of the recorded pace (1 = original timing) or `max` (as fast as
    /// possible, recorded stamps kept).
    #[arg(long, default_value = "1")]
    speed: Speed,
    /// Start again at the end until Ctrl-C (paced replays).
    #[arg(long = "loop")]
    looped: bool,
    /// Services to replay (`*` matches anything); default: every driver channel.
    #[arg(long, num_args = 1..)]
    services: Vec<String>,
    /// Wait for an input-driven fusion (`posebus-fusion --deterministic`) and never send
    /// more than it has taken in plus a small window: lossless at any speed.
    #[arg(long)]
    lockstep: bool,
    /// Before the first sample, wait up to this many seconds until every channel has a
    /// subscriber (e.g. `posebus record`, which finds channels as they appear).
    #[arg(long)]
    wait_subscribers: Option<f64>,
    /// PLUS files: the optical device whose channel carries the transforms.
    #[arg(long, default_value = "optical")]
    optical_device: String,
    /// PLUS files: the ultrasound device whose channel carries the images.
    #[arg(long, default_value = "us")]
    us_device: String,
}

/// The exit code of a read error: 2 for a file this posebus cannot use, 1 for I/O.
pub fn exit_code(e: &ReadError) -> u8 {
    match e {
        ReadError::Io(..) => 1,
        ReadError::NotMcap(_)
        | ReadError::SchemaVersion { .. }
        | ReadError::LayoutMismatch { .. } => 2,
    }
}

fn is_mcap(path: &Path) -> bool {
    let mut magic = [0u8; 8];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .is_ok()
        && magic[..5] == *b"\x89MCAP"
}

pub fn run(args: &Args) -> ExitCode {
    let result = (|| -> Result<replay::ReplaySummary, ReplayError> {
        let shutdown = Shutdown::install().map_err(|e| ReplayError::Signals(e.to_string()))?;
        let node = posebus_transport::create_node("posebus-replay")?;
        let options = ReplayOptions {
            speed: args.speed,
            looped: args.looped,
            patterns: args.services.clone(),
            lockstep: args.lockstep,
            wait_subscribers_ns: args.wait_subscribers.map(|s| (s.max(0.0) * 1e9) as u64),
            ..ReplayOptions::default()
        };
        let progress = |p: &ReplayProgress| {
            eprintln!(
                "replaying: {} samples, {:.1} s of the recording",
                p.published,
                p.recorded_ns as f64 * 1e-9
            );
        };
        if is_mcap(&args.file) {
            replay::replay_mcap(&node, &args.file, &options, shutdown.flag(), progress)
        } else {
            let names = PlusNames {
                optical_device: args.optical_device.clone(),
                us_device: args.us_device.clone(),
            };
            replay::replay_plus(
                &node,
                &args.file,
                &names,
                &options,
                shutdown.flag(),
                progress,
            )
        }
    })();
    match result {
        Ok(summary) => {
            for problem in &summary.problems {
                eprintln!("{}: {problem}", args.file.display());
            }
            println!(
                "{}",
                serde_json::json!({
                    "published": summary.published,
                    "passes": summary.passes,
                    "seconds": summary.elapsed_ns as f64 * 1e-9,
                    "stamp_shift_ns": summary.stamp_shift_ns.to_string(),
                    "problems": summary.problems.len(),
                })
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{}: {e}", args.file.display());
            let code = match &e {
                ReplayError::Read(read) => exit_code(read),
                ReplayError::Usage(_) | ReplayError::Sequence(_) | ReplayError::Nothing(_) => 2,
                _ => 1,
            };
            ExitCode::from(code)
        }
    }
}
