//! `posebus inspect FILE`: channels, message counts, time range, rates, gaps, and what is
//! missing or damaged (the logic is in `posebus-record`).

use std::path::PathBuf;
use std::process::ExitCode;

use posebus_record::inspect::inspect;

/// Arguments of `posebus inspect`.
#[derive(clap::Args)]
pub struct Args {
    /// The recording (MCAP).
    file: PathBuf,
}

pub fn run(args: &Args) -> ExitCode {
    match inspect(&args.file) {
        Ok(inspection) => {
            print!("{}", inspection.render());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{}: {e}", args.file.display());
            ExitCode::from(crate::replay::exit_code(&e))
        }
    }
}
