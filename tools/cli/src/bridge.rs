//! `posebus bridge`: the deployment's Zenoh bridge, the `posebus-bridge` binary beside this
//! one (Zenoh's dependency tree stays out of the command line's).

use std::os::unix::process::CommandExt;
use std::process::{Command, ExitCode};

/// The arguments are `posebus-bridge`'s (`--config`, `--duration`, `--summary`).
#[derive(clap::Args, Debug)]
#[command(disable_help_flag = true)]
pub struct Args {
    /// Passed to `posebus-bridge` (see `posebus bridge --help`).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    args: Vec<String>,
}

/// Replaces this process with `posebus-bridge`.
pub fn run(args: &Args) -> ExitCode {
    let exe = match std::env::current_exe() {
        Ok(me) => me.with_file_name("posebus-bridge"),
        Err(e) => {
            eprintln!("posebus bridge: cannot find this executable: {e}");
            return ExitCode::FAILURE;
        }
    };
    let error = Command::new(&exe).args(&args.args).exec();
    eprintln!("posebus bridge: cannot run {}: {error}", exe.display());
    ExitCode::FAILURE
}
