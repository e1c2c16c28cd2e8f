//! `posebus evaluate occlusion|distortion|imu|moving --out DIR`: the thesis' experiments,
//! the OTS+IMU evaluation and the moved camera or field generator, on simulated data (see the posebus-evaluate crate), with a progress
//! bar; `occlusion` and `imu` also on a user's own recording (`--recording F.mcap`, in
//! `evaluate_recording`).

use std::path::PathBuf;
use std::process::ExitCode;

use indicatif::{ProgressBar, ProgressStyle};
use posebus_evaluate::dataset::{Setup, THESIS_CLASSES};
use posebus_evaluate::experiment::Tuning;
use posebus_evaluate::recorded::Experiment as OnRecording;

use crate::evaluate_recording::RecordingArgs;
use tracing::error;

/// Which experiment.
#[derive(clap::Subcommand)]
pub enum Experiment {
    /// Experiment 1: occlusions of 1, 2 or 3 markers, SF vs NSF vs EM alone.
    Occlusion(Args),
    /// Experiment 2: the same under a strong static EM distortion field.
    Distortion(Args),
    /// OTS+IMU: full occlusions of 0.5, 1 and 2 s, the 1 kHz output between camera frames
    /// and sudden motion; OTS+IMU against NSF, SF and constant-velocity extrapolation.
    Imu(ImuArgs),
    /// The camera or the EM field generator moved during a run: SF with a fixed
    /// camera-to-generator calibration against SF through the generator's own markers, and
    /// NSF, over full occlusions after the move.
    Moving(MovingArgs),
}

/// Arguments of `posebus evaluate moving`.
#[derive(clap::Args)]
pub struct MovingArgs {
    /// Output directory (results.json, report.md).
    #[arg(long)]
    out: PathBuf,
    /// Seed of every simulated recording.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Recordings (the thesis' 30-trajectory class mix, in turn), each played in every case.
    #[arg(long, default_value_t = 30)]
    recordings: usize,
}

fn run_moving(args: &MovingArgs) -> ExitCode {
    if args.recordings == 0 {
        eprintln!("--recordings must be at least 1");
        return ExitCode::from(2);
    }
    let bar = progress_bar("moving", args.recordings * 3, "runs");
    let evaluation = posebus_evaluate::moving::evaluate(
        &Setup::thesis(),
        args.recordings,
        args.seed,
        |done, _| bar.set_position(done as u64),
    );
    bar.finish();
    written(
        posebus_evaluate::moving::write(&evaluation, &args.out),
        &args.out,
    )
}

/// Arguments of `posebus evaluate imu`.
#[derive(clap::Args)]
pub struct ImuArgs {
    /// Output directory (results.json, report.md, plots/).
    #[arg(long)]
    out: PathBuf,
    /// Seed of every simulated recording.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Recordings per case (trajectory classes in turn: eight-shaped, circles, curve lines,
    /// sinusoids, random; as many velocity steps).
    #[arg(long, default_value_t = 10)]
    recordings: usize,
    /// One recording per case (a quick check).
    #[arg(long)]
    quick: bool,
    #[command(flatten)]
    recorded: RecordingArgs,
}

fn progress_bar(name: &str, total: usize, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{msg}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{elapsed}})"
        ))
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(format!("evaluate {name}"));
    bar
}

fn written(result: Result<(), posebus_evaluate::EvaluateError>, out: &std::path::Path) -> ExitCode {
    match result {
        Ok(()) => {
            println!("{}", out.join("report.md").display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            error!("{e}");
            ExitCode::from(1)
        }
    }
}

fn run_imu(args: &ImuArgs) -> ExitCode {
    if args.recorded.recording().is_some() {
        return crate::evaluate_recording::run(OnRecording::Imu, &args.recorded, &args.out);
    }
    let recordings = if args.quick { 1 } else { args.recordings };
    if recordings == 0 {
        eprintln!("--recordings must be at least 1");
        return ExitCode::from(2);
    }
    let bar = progress_bar("imu", recordings * 5, "runs");
    let evaluation =
        posebus_evaluate::imu::evaluate(&Setup::thesis(), recordings, args.seed, |done, _| {
            bar.set_position(done as u64)
        });
    bar.finish();
    written(
        posebus_evaluate::imu_report::write(&evaluation, &args.out),
        &args.out,
    )
}

/// Arguments of `posebus evaluate`.
#[derive(clap::Args)]
pub struct Args {
    /// Output directory (results.json, report.md, plots/).
    #[arg(long)]
    out: PathBuf,
    /// Seed of every simulated recording.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// One short recording per class (a quick check, not the thesis protocol).
    #[arg(long)]
    quick: bool,
    /// Only without `--recording` (the recording's own deployment sets the tuning there).
    #[command(flatten)]
    recorded: RecordingArgs,
    /// Filter process noise: linear acceleration density, mm/s^2/sqrt(Hz).
    #[arg(long, default_value_t = Tuning::DEFAULT.accel_mm_s2)]
    accel_mm_s2: f64,
    /// Filter process noise: angular acceleration density, deg/s^2/sqrt(Hz).
    #[arg(long, default_value_t = Tuning::DEFAULT.angular_accel_deg_s2)]
    angular_accel_deg_s2: f64,
}

pub fn run(experiment: &Experiment) -> ExitCode {
    let (name, args, mut setup) = match experiment {
        Experiment::Occlusion(args) => ("occlusion", args, Setup::thesis()),
        Experiment::Distortion(args) => ("distortion", args, posebus_evaluate::distortion_setup()),
        Experiment::Imu(args) => return run_imu(args),
        Experiment::Moving(args) => return run_moving(args),
    };
    if args.recorded.recording().is_some() {
        if name != "occlusion" {
            eprintln!("--recording: only the occlusion and imu experiments run on a recording");
            return ExitCode::from(2);
        }
        return crate::evaluate_recording::run(OnRecording::Occlusion, &args.recorded, &args.out);
    }
    if !(args.accel_mm_s2 > 0.0 && args.angular_accel_deg_s2 > 0.0) {
        eprintln!("the process noise densities must be positive");
        return ExitCode::from(2);
    }
    let mut classes = THESIS_CLASSES.to_vec();
    if args.quick {
        setup.duration_s = 10.0;
        classes.iter_mut().for_each(|(_, n)| *n = 1);
    }
    let tuning = Tuning {
        accel_mm_s2: args.accel_mm_s2,
        angular_accel_deg_s2: args.angular_accel_deg_s2,
    };
    let total: usize = classes.iter().map(|(_, n)| n).sum();
    let bar = progress_bar(name, total, "recordings");
    let evaluation =
        posebus_evaluate::occlusion(name, &setup, &classes, args.seed, &tuning, |done, _| {
            bar.set_position(done as u64)
        });
    bar.finish();
    written(posebus_evaluate::write(&evaluation, &args.out), &args.out)
}
