//! `posebus fuse-offline FILE.mcap -o OUT.mcap`: runs the live fusion's per-tick code over a
//! recording, in stamp order and without shared memory, and writes the fused poses (the
//! logic is in `posebus-record` and `posebus-fusion`).

use std::path::PathBuf;
use std::process::ExitCode;

use posebus_config::load_for_process;
use posebus_record::offline::{OfflineError, fuse_offline};
use posebus_record::{Compression, WriterOptions};

/// Arguments of `posebus fuse-offline`.
#[derive(clap::Args)]
pub struct Args {
    /// The recording (MCAP).
    file: PathBuf,
    /// Where to write the fused poses (MCAP).
    #[arg(short = 'o', long)]
    output: PathBuf,
    /// Deployment file whose tools and engine settings to use (default: the embedded
    /// default deployment).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Chunk compression: none, lz4 or zstd.
    #[arg(long, default_value = "zstd")]
    compression: Compression,
}

pub fn run(args: &Args) -> ExitCode {
    let deployment = match load_for_process(args.config.as_deref(), "posebus fuse-offline") {
        Ok(d) => d,
        Err(code) => return code,
    };
    let options = WriterOptions {
        compression: args.compression,
        ..WriterOptions::default()
    };
    match fuse_offline(&args.file, &deployment, &args.output, options) {
        Ok(summary) => {
            for problem in &summary.problems {
                eprintln!("{}: {problem}", args.file.display());
            }
            println!(
                "{}",
                serde_json::json!({
                    "output": args.output.display().to_string(),
                    "frames": summary.frames,
                    "frames_dropped": summary.frames_dropped,
                    "poses": summary.poses,
                    "problems": summary.problems.len(),
                })
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{}: {e}", args.file.display());
            match &e {
                OfflineError::Read(read) => ExitCode::from(crate::replay::exit_code(read)),
                OfflineError::Deployment(_) | OfflineError::NoInput(_) => ExitCode::from(2),
                OfflineError::Write(_) => ExitCode::from(1),
            }
        }
    }
}
