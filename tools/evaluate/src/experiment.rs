//! The occlusion experiment of the thesis, run offline on simulated recordings.
//!
//! For each recording and window length, windows are slid over it (the thesis: 27 windows
//! of 9 samples, 13 of 19) and 1, 2 or all 3 markers are hidden inside each. Three
//! algorithms run on identical data:
//! - SF: the filter with EM aiding (optical + EM through the calibration, with the OTS-EM
//!   discrepancy),
//! - NSF: the same filter without EM data,
//! - EM: the EM pose alone, mapped through the calibration (`Y B X^-1`).
//!
//! Errors are taken against the ground truth (the thesis, with real data, used the
//! un-occluded optical pose as its reference) at every lag since the occlusion began:
//! translation error (mm) and rotation error (degrees). Per lag the RMSE and the 95 %
//! confidence half-width of the RMSE are reported; the half-width comes from the delta
//! method on the mean squared error (`1.96 sd(e^2) / (2 sqrt(n) RMSE)`).

use std::collections::BTreeMap;

use nalgebra::Isometry3;
use posebus_config::TrajectoryKind;
use posebus_math::estimator::{EmObservation, MeasurementStamp, OpticalObservation, PoseEstimator};
use posebus_math::tool_filter::{EmAiding, FilterSettings, ToolFilter, defaults};
use posebus_math::ukf::ProcessNoise;

use crate::dataset::{Recording, Sample, Setup, class_key};

/// A window length and how many windows are slid over a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Windows {
    /// Samples per window.
    pub length: usize,
    /// Windows per recording.
    pub count: usize,
}

/// The thesis' windows: 27 of 9 samples and 13 of 19 samples.
pub const THESIS_WINDOWS: [Windows; 2] = [
    Windows {
        length: 9,
        count: 27,
    },
    Windows {
        length: 19,
        count: 13,
    },
];

/// Samples before the first window, for the filters to converge.
pub const LEAD_IN: usize = 20;

/// The compared algorithms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Algorithm {
    /// Optical with EM aiding.
    Sf,
    /// Optical only.
    Nsf,
    /// EM alone through the calibration.
    Em,
}

impl Algorithm {
    /// Every algorithm, in report order.
    pub const ALL: [Self; 3] = [Self::Sf, Self::Nsf, Self::Em];

    /// Its key in results (`SF`, `NSF`, `EM`).
    pub fn key(self) -> &'static str {
        match self {
            Self::Sf => "SF",
            Self::Nsf => "NSF",
            Self::Em => "EM",
        }
    }
}

/// Filter tuning of the evaluated filters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Tuning {
    /// White-noise acceleration density, mm/s^2 per sqrt(Hz).
    pub accel_mm_s2: f64,
    /// White-noise angular acceleration density, degrees/s^2 per sqrt(Hz).
    pub angular_accel_deg_s2: f64,
}

impl Tuning {
    /// The deployment defaults.
    pub const DEFAULT: Self = Self {
        accel_mm_s2: 300.0,
        angular_accel_deg_s2: 30.0,
    };
}

/// Sums of squared errors and of their squares, per lag.
#[derive(Debug, Clone, PartialEq)]
pub struct LagMoments {
    sum_sq: Vec<f64>,
    sum_4: Vec<f64>,
    n: Vec<u64>,
}

impl LagMoments {
    fn new(lags: usize) -> Self {
        Self {
            sum_sq: vec![0.0; lags],
            sum_4: vec![0.0; lags],
            n: vec![0; lags],
        }
    }

    fn add(&mut self, lag: usize, error: f64) {
        let sq = error * error;
        self.sum_sq[lag] += sq;
        self.sum_4[lag] += sq * sq;
        self.n[lag] += 1;
    }

    fn merge(&mut self, other: &Self) {
        for lag in 0..self.n.len() {
            self.sum_sq[lag] += other.sum_sq[lag];
            self.sum_4[lag] += other.sum_4[lag];
            self.n[lag] += other.n[lag];
        }
    }

    /// RMSE per lag.
    pub fn rmse(&self) -> Vec<f64> {
        (0..self.n.len())
            .map(|l| (self.sum_sq[l] / self.n[l].max(1) as f64).sqrt())
            .collect()
    }

    /// 95 % confidence half-width of the RMSE per lag (delta method).
    pub fn ci95(&self) -> Vec<f64> {
        (0..self.n.len())
            .map(|l| {
                let n = self.n[l].max(1) as f64;
                let mean = self.sum_sq[l] / n;
                let variance = (self.sum_4[l] / n - mean * mean).max(0.0);
                if mean <= 0.0 {
                    0.0
                } else {
                    1.96 * (variance / n).sqrt() / (2.0 * mean.sqrt())
                }
            })
            .collect()
    }

    /// Number of errors per lag (the same at every lag).
    pub fn count(&self) -> u64 {
        self.n.first().copied().unwrap_or(0)
    }
}

/// Translation and rotation errors of one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct Condition {
    /// Translation errors, mm.
    pub mm: LagMoments,
    /// Rotation errors, degrees.
    pub deg: LagMoments,
}

impl Condition {
    fn new(lags: usize) -> Self {
        Self {
            mm: LagMoments::new(lags),
            deg: LagMoments::new(lags),
        }
    }

    fn add(&mut self, lag: usize, estimate: &Isometry3<f64>, truth: &Isometry3<f64>) {
        self.mm.add(
            lag,
            (estimate.translation.vector - truth.translation.vector).norm(),
        );
        self.deg.add(
            lag,
            estimate.rotation.angle_to(&truth.rotation).to_degrees(),
        );
    }

    fn merge(&mut self, other: &Self) {
        self.mm.merge(&other.mm);
        self.deg.merge(&other.deg);
    }
}

/// Results: class key (and `overall`) -> window length -> hidden markers -> algorithm.
pub type Results =
    BTreeMap<String, BTreeMap<usize, BTreeMap<usize, BTreeMap<Algorithm, Condition>>>>;

/// The settings of the SF or NSF filter for a recording.
pub fn filter_settings(
    setup: &Setup,
    recording: &Recording,
    tuning: &Tuning,
    em: bool,
) -> FilterSettings {
    let calibration = em.then_some((recording.calibrated_x, recording.calibrated_y));
    settings_with(setup, calibration, tuning)
}

/// The settings of a filter aided by EM through the calibration `(X, Y)` (SF), or not
/// (`None`: NSF).
pub fn settings_with(
    setup: &Setup,
    calibration: Option<(Isometry3<f64>, Isometry3<f64>)>,
    tuning: &Tuning,
) -> FilterSettings {
    let aiding = calibration.map(|(x, y)| EmAiding {
        tool_from_coil: x,
        optical_from_em: y,
        sigma_mm: setup.em_sigma_mm,
        sigma_rad: setup.em_sigma_deg.to_radians(),
        calibration_sigma_mm: setup.calibration_error_mm,
        calibration_sigma_rad: setup.calibration_error_deg.to_radians(),
        discrepancy_tau_s: defaults::DISCREPANCY_TAU_S,
        distortion_gain: defaults::DISTORTION_GAIN,
        five_dof: false,
    });
    let mut settings = FilterSettings::new(setup.marker_sigma_mm(), aiding);
    settings.process = ProcessNoise {
        accel_mm_s2: tuning.accel_mm_s2,
        angular_accel_rad_s2: tuning.angular_accel_deg_s2.to_radians(),
    };
    settings
}

fn feed(filter: &mut ToolFilter, sample: &Sample, visible: u32) {
    filter.optical(&OpticalObservation {
        stamp: MeasurementStamp::at(sample.t_ns),
        markers_mm: sample.markers_mm,
        visible,
        device_pose: None,
    });
    filter.em(&EmObservation {
        stamp: MeasurementStamp::at(sample.t_ns),
        tracker_from_sensor: sample.coil,
        error_rms_mm: sample.em_error_rms_mm,
        optical_from_em: None,
    });
}

/// The first sample of window `k` of `windows` over `samples` samples.
pub fn window_start(windows: &Windows, k: usize, samples: usize) -> usize {
    let step = (samples - LEAD_IN - windows.length) / windows.count;
    LEAD_IN + k * step
}

/// The markers hidden in window `k` when `hidden` of `markers` are: a different set per
/// window, so every marker is hidden in turn.
pub fn hidden_mask(k: usize, hidden: usize, markers: usize) -> u32 {
    (0..hidden).fold(0, |mask, j| mask | (1 << ((k + j) % markers)))
}

/// Evaluates one recording under every condition.
pub fn evaluate(
    setup: &Setup,
    recording: &Recording,
    windows: &[Windows],
    tuning: &Tuning,
) -> BTreeMap<usize, BTreeMap<usize, BTreeMap<Algorithm, Condition>>> {
    let geometry = setup.geometry();
    let markers = geometry.len();
    let all = (1u32 << markers) - 1;
    let samples = &recording.samples;
    let mut sf = ToolFilter::new(&geometry, filter_settings(setup, recording, tuning, true));
    let mut nsf = ToolFilter::new(&geometry, filter_settings(setup, recording, tuning, false));
    // Snapshots of the un-occluded filters at every window start.
    let starts: std::collections::BTreeSet<usize> = windows
        .iter()
        .flat_map(|w| (0..w.count).map(move |k| window_start(w, k, samples.len())))
        .collect();
    let mut snapshots = BTreeMap::new();
    for (i, sample) in samples.iter().enumerate() {
        if starts.contains(&i) {
            snapshots.insert(i, (sf.clone(), nsf.clone()));
        }
        feed(&mut sf, sample, all);
        feed(&mut nsf, sample, all);
    }
    let em_pose = |s: &Sample| recording.calibrated_y * s.coil * recording.calibrated_x.inverse();
    let mut out = BTreeMap::new();
    for w in windows {
        let by_hidden: &mut BTreeMap<usize, BTreeMap<Algorithm, Condition>> =
            out.entry(w.length).or_default();
        for hidden in 1..=markers {
            let by_algorithm = by_hidden.entry(hidden).or_default();
            for algorithm in Algorithm::ALL {
                by_algorithm
                    .entry(algorithm)
                    .or_insert_with(|| Condition::new(w.length));
            }
            for k in 0..w.count {
                let start = window_start(w, k, samples.len());
                let visible = all & !hidden_mask(k, hidden, markers);
                let (sf_base, nsf_base) = &snapshots[&start];
                for (algorithm, base) in [(Algorithm::Sf, sf_base), (Algorithm::Nsf, nsf_base)] {
                    let mut filter = base.clone();
                    for lag in 0..w.length {
                        let sample = &samples[start + lag];
                        feed(&mut filter, sample, visible);
                        let estimate = filter
                            .estimate(sample.t_ns)
                            .expect("initialized before the first window");
                        by_algorithm.get_mut(&algorithm).unwrap().add(
                            lag,
                            &estimate.tracker_from_tool,
                            &sample.truth,
                        );
                    }
                }
                for lag in 0..w.length {
                    let sample = &samples[start + lag];
                    by_algorithm.get_mut(&Algorithm::Em).unwrap().add(
                        lag,
                        &em_pose(sample),
                        &sample.truth,
                    );
                }
            }
        }
    }
    out
}

/// Adds one recording's results to the class and `overall` totals.
pub fn accumulate(
    results: &mut Results,
    class: TrajectoryKind,
    recording: &BTreeMap<usize, BTreeMap<usize, BTreeMap<Algorithm, Condition>>>,
) {
    for key in [class_key(class), "overall".to_string()] {
        let by_window = results.entry(key).or_default();
        for (window, by_hidden) in recording {
            for (hidden, by_algorithm) in by_hidden {
                for (algorithm, condition) in by_algorithm {
                    let slot = by_window
                        .entry(*window)
                        .or_default()
                        .entry(*hidden)
                        .or_default()
                        .entry(*algorithm)
                        .or_insert_with(|| Condition::new(*window));
                    slot.merge(condition);
                }
            }
        }
    }
}

/// The mean EM-alone position error over every sample of `recordings` (a measure of the EM
/// field's distortion), mm.
pub fn em_rmse_mm(recordings: &[Recording]) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for r in recordings {
        for s in &r.samples {
            let pose = r.calibrated_y * s.coil * r.calibrated_x.inverse();
            sum += (pose.translation.vector - s.truth.translation.vector).norm_squared();
            n += 1;
        }
    }
    (sum / n.max(1) as f64).sqrt()
}
