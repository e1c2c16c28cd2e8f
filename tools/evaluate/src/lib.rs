//! The thesis' evaluation of its fusion, reproduced on simulated data.
//!
//! - Experiment 1 (occlusion, [`occlusion`]): the thesis' mix of 30 freehand trajectories of
//!   30 s at 10 Hz (3 arcs, 3 circles, 7 curve lines, 5 straight lines, 3 eight-shaped,
//!   3 random, 3 rectangles, 3 sinusoids), windows of 9 and 19 samples hiding 1, 2 or all 3
//!   markers, SF against NSF against EM alone.
//! - Experiment 2 (distortion, [`distortion_setup`]): the same with a strong static EM
//!   distortion field around the working volume.
//!
//! - Moving the camera or the field generator ([`moving`]): SF with a fixed
//!   camera-to-generator calibration against SF through the generator's own markers.
//! - The OTS+IMU evaluation ([`imu`]): full occlusions of 0.5 to 2 s, the 1 kHz output
//!   between camera frames and sudden motion, OTS+IMU against NSF, SF and constant-velocity
//!   extrapolation.
//!
//! Everything is offline and deterministic for a seed: the same recordings, filters and
//! figures every run. [`write`] produces `results.json`, `report.md` and `plots/*.png`.

pub mod dataset;
pub mod experiment;
pub mod imu;
pub mod imu_report;
pub mod moving;
pub mod plot;
pub mod recorded;
pub mod recorded_report;
pub mod report;

use std::path::Path;

use posebus_config::{Distortion, TrajectoryKind};

use crate::dataset::{Setup, record};
use crate::experiment::{
    Results, THESIS_WINDOWS, Tuning, Windows, accumulate, em_rmse_mm, evaluate,
};

/// Errors of an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    /// The output directory or a file cannot be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The font for plot labels is missing.
    #[error("no font for the plots: {0}")]
    Font(String),
    /// A plot could not be drawn.
    #[error("cannot draw a plot: {0}")]
    Plot(String),
}

/// A finished evaluation.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// `occlusion` or `distortion`.
    pub experiment: &'static str,
    /// The seed of every recording.
    pub seed: u64,
    /// What was simulated.
    pub setup: Setup,
    /// The filters' tuning.
    pub tuning: Tuning,
    /// The windows slid over each recording.
    pub windows: Vec<Windows>,
    /// Number of recordings.
    pub recordings: usize,
    /// RMSE of the EM pose alone over every sample, mm.
    pub em_rmse_mm: f64,
    /// The figures.
    pub results: Results,
}

/// Runs the occlusion experiment over `classes` (class, number of recordings) and calls
/// `progress(done, total)` after each recording.
pub fn occlusion(
    experiment: &'static str,
    setup: &Setup,
    classes: &[(TrajectoryKind, usize)],
    seed: u64,
    tuning: &Tuning,
    mut progress: impl FnMut(usize, usize),
) -> Evaluation {
    let total: usize = classes.iter().map(|(_, n)| n).sum();
    let mut results = Results::new();
    let mut recordings = Vec::new();
    let mut index = 0;
    for &(class, count) in classes {
        for _ in 0..count {
            let recording = record(setup, class, index, seed);
            let figures = evaluate(setup, &recording, &THESIS_WINDOWS, tuning);
            accumulate(&mut results, class, &figures);
            recordings.push(recording);
            index += 1;
            progress(index, total);
        }
    }
    Evaluation {
        experiment,
        seed,
        setup: setup.clone(),
        tuning: *tuning,
        windows: THESIS_WINDOWS.to_vec(),
        recordings: total,
        em_rmse_mm: em_rmse_mm(&recordings),
        results,
    }
}

/// Experiment 2: a strong static distortion (steel near the field generator) over the
/// working volume: EM alone is off by about 18 mm RMS there (the thesis measured 18.64 mm
/// against the vendor's 1.6 mm in a clean field).
pub fn distortion_setup() -> Setup {
    let mut setup = Setup::thesis();
    // The working volume is around (0, 0, -300) mm in the EM frame.
    setup.distortion = Some(Distortion {
        center_mm: [60.0, -40.0, -280.0],
        radius_mm: 110.0,
        offset_mm: [18.0, 12.0, -16.0],
        rotation_rad: 4f64.to_radians(),
    });
    setup
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> EvaluateError + '_ {
    move |source| EvaluateError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `results.json`, `report.md` and `plots/<class>_w<window>.png` into `dir`.
///
/// # Errors
/// [`EvaluateError`] if a file cannot be written or the plot font is missing.
pub fn write(evaluation: &Evaluation, dir: &Path) -> Result<(), EvaluateError> {
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots).map_err(io(&plots))?;
    let json_path = dir.join("results.json");
    let json =
        serde_json::to_string_pretty(&report::results_json(evaluation)).expect("results serialize");
    std::fs::write(&json_path, json).map_err(io(&json_path))?;
    let md_path = dir.join("report.md");
    std::fs::write(&md_path, report::report_md(evaluation)).map_err(io(&md_path))?;
    for (class, by_window) in &evaluation.results {
        for (window, by_hidden) in by_window {
            let path = plots.join(format!("{class}_w{window}.png"));
            let title = format!(
                "{} ({}): {}-sample occlusions, RMSE vs lag, 95% CI",
                class.replace('_', " "),
                evaluation.experiment,
                window
            );
            plot::figure(&path, &title, by_hidden)?;
        }
    }
    Ok(())
}
