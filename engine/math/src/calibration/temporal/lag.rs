//! The lag between two signals of the same motion, by normalized cross-correlation (or SSD)
//! on a common 1 ms grid.
//!
//! Both signals are resampled once by linear interpolation on one grid of step
//! [`LagOptions::resolution_s`] anchored at the first signal's time; a candidate lag of `m`
//! grid steps then pairs first-signal grid point `i` with second-signal grid point `i + m`,
//! which is exactly resampling the shifted second signal on the first's grid.
//!
//! Unbiased by construction: within one search stage every candidate is scored on the
//! same first-signal window (the times where every candidate of the stage overlaps), and
//! the NCC normalizes the second signal per window (Pearson correlation), so a candidate
//! neither gains nor loses by how much of the recordings it overlaps.
//!
//! Stages: a coarse search over `+-max_lag_s` in steps of about the slower stream's sample
//! period, a fine search at one grid step around the best coarse candidate (following the
//! peak if it lies at the fine range's border), then parabolic refinement of the peak.

use super::{Signal, Stream, TemporalError};

/// The most grid samples one signal may be resampled to (5.5 hours at 1 ms).
const MAX_GRID_SAMPLES: f64 = 20_000_000.0;

/// The two percentiles whose difference is a signal's swing (robust to a few outliers).
const SWING_PERCENTILES: (f64, f64) = (0.02, 0.98);

/// How two candidate alignments are compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LagMetric {
    /// Normalized cross-correlation (Pearson correlation over the overlap): score in
    /// `[-1, 1]`, 1 for signals equal up to scale and offset.
    #[default]
    Ncc,
    /// Sum of squared differences of the signals, each normalized `(x - mean) / std` over
    /// its resampled extent, averaged over the overlap (mean squared difference `msd`):
    /// score `1 - msd / 2`, 1 for identical normalized signals, 0 for uncorrelated ones.
    /// Unlike NCC it also penalizes a change of amplitude or offset between the signals.
    Ssd,
}

/// Whether the second signal moves with the first or against it (e.g. the probe goes up
/// and the tank bottom's depth in the image goes down).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Polarity {
    /// The second signal rises when the first rises.
    Same,
    /// The second signal falls when the first rises.
    Inverted,
}

impl Polarity {
    /// `+1.0` or `-1.0`: the factor the second signal is compared with.
    pub fn sign(self) -> f64 {
        match self {
            Polarity::Same => 1.0,
            Polarity::Inverted => -1.0,
        }
    }
}

/// Options of [`estimate_lag`]. The defaults are the water-tank calibration's: the tracker
/// (mm) first, the ultrasound line depth (px) second.
#[derive(Debug, Clone, PartialEq)]
pub struct LagOptions {
    /// Candidate lags span `-max_lag_s ..= max_lag_s`, s. Default 0.5.
    pub max_lag_s: f64,
    /// Grid step and fine-search step, s. Default 0.001.
    pub resolution_s: f64,
    /// Coarse-search step, s; `None` (default): the median sample period of the slower
    /// stream, rounded to the grid.
    pub coarse_step_s: Option<f64>,
    /// How candidates are scored. Default NCC.
    pub metric: LagMetric,
    /// `None` (default): try both polarities and keep the better; `Some`: only that one.
    pub polarity: Option<Polarity>,
    /// The first signal must swing at least this much (2nd to 98th percentile) over the
    /// usable time, in its unit. Default 8.0 (mm of tracked probe motion).
    pub min_swing_first: f64,
    /// The same for the second signal. Default 30.0 (px of line depth).
    pub min_swing_second: f64,
    /// Samples each signal needs, in total and where the signals overlap. Default 30.
    pub min_samples: usize,
    /// The overlap that every candidate lag must leave, s. Default 5.0 (about five periods
    /// of the motion are needed; record 10-20 s).
    pub min_overlap_s: f64,
    /// Whether to return every score computed (for plotting). Default false.
    pub keep_curve: bool,
}

impl Default for LagOptions {
    fn default() -> Self {
        Self {
            max_lag_s: 0.5,
            resolution_s: 0.001,
            coarse_step_s: None,
            metric: LagMetric::Ncc,
            polarity: None,
            min_swing_first: 8.0,
            min_swing_second: 30.0,
            min_samples: 30,
            min_overlap_s: 5.0,
            keep_curve: false,
        }
    }
}

impl LagOptions {
    /// Checks every option's range (they are rejected, never clamped).
    ///
    /// # Errors
    /// [`TemporalError::InvalidOption`] naming the first bad option.
    pub fn validate(&self) -> Result<(), TemporalError> {
        let invalid = |option, why| Err(TemporalError::InvalidOption { option, why });
        if !(self.resolution_s.is_finite() && self.resolution_s > 0.0) {
            return invalid("resolution_s", "a positive number of seconds");
        }
        let steps = self.max_lag_s / self.resolution_s;
        if !(self.max_lag_s.is_finite() && (2.0..=1e6).contains(&steps)) {
            return invalid(
                "max_lag_s",
                "positive, 2 to 1e6 times resolution_s (e.g. 0.5 s)",
            );
        }
        if let Some(step) = self.coarse_step_s
            && !(step.is_finite() && step > 0.0)
        {
            return invalid("coarse_step_s", "a positive number of seconds");
        }
        if !(self.min_swing_first.is_finite() && self.min_swing_first >= 0.0) {
            return invalid("min_swing_first", "zero or positive");
        }
        if !(self.min_swing_second.is_finite() && self.min_swing_second >= 0.0) {
            return invalid("min_swing_second", "zero or positive");
        }
        if self.min_samples < 3 {
            return invalid("min_samples", "at least 3");
        }
        if !(self.min_overlap_s.is_finite() && self.min_overlap_s >= 0.0) {
            return invalid("min_overlap_s", "zero or positive seconds");
        }
        Ok(())
    }
}

/// One scored candidate lag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagScore {
    /// The candidate, s.
    pub lag_s: f64,
    /// Its score (higher is better, see [`LagMetric`]).
    pub score: f64,
}

/// The result of [`estimate_lag`].
#[derive(Debug, Clone, PartialEq)]
pub struct LagEstimate {
    /// How much later the second stream stamps the same motion than the first, s. To
    /// align the streams, subtract it from the second stream's timestamps.
    pub lag_s: f64,
    /// The score at the best grid candidate: the peak NCC in `[-1, 1]` (above ~0.9 for a
    /// good calibration), or the SSD score `1 - msd / 2` (see [`LagMetric`]).
    pub quality: f64,
    /// The polarity that won (or the one imposed by the options).
    pub polarity: Polarity,
    /// The best score of the other polarity when both were tried: close to `quality`
    /// means the motion was too regular (sinusoidal) to tell the polarities apart.
    pub other_polarity_quality: Option<f64>,
    /// The coarse-search step used, s.
    pub coarse_step_s: f64,
    /// Length of the overlap the peak was scored on, s.
    pub overlap_s: f64,
    /// Grid samples in that overlap.
    pub overlap_samples: usize,
    /// Samples of the first signal in that overlap.
    pub first_samples: usize,
    /// Samples of the second signal in that overlap (at the best lag).
    pub second_samples: usize,
    /// Every candidate scored for the winning polarity, by increasing lag (coarse and
    /// fine; where both scored a lag, the fine score), when
    /// [`LagOptions::keep_curve`] is set.
    pub curve: Option<Vec<LagScore>>,
}

/// Estimates how much later `second` shows the motion of `first` (see the module docs for
/// the method). Signals may have any rates and time ranges; their values any unit.
///
/// ```
/// use posebus_math::calibration::temporal::{LagOptions, Polarity, Signal, estimate_lag};
/// let motion = |t: f64| 20.0 * (1.9 * t).sin() + 8.0 * (3.1 * t).cos();
/// let tracker_t: Vec<f64> = (0..600).map(|i| i as f64 / 40.0).collect();
/// let tracker = Signal::new(tracker_t.clone(), tracker_t.iter().map(|&t| motion(t)).collect()).unwrap();
/// // The video stamps each frame 60 ms late; its line depth moves against the probe.
/// let video_t: Vec<f64> = (0..170).map(|i| i as f64 / 11.5 + 0.060).collect();
/// let depth: Vec<f64> = video_t.iter().map(|&t| 300.0 - 2.5 * motion(t - 0.060)).collect();
/// let video = Signal::new(video_t, depth).unwrap();
/// let found = estimate_lag(&tracker, &video, &LagOptions::default()).unwrap();
/// assert!((found.lag_s - 0.060).abs() < 0.001);
/// assert_eq!(found.polarity, Polarity::Inverted);
/// ```
///
/// # Errors
/// [`TemporalError::InvalidOption`], [`TemporalError::TooFewSamples`],
/// [`TemporalError::OverlapTooShort`], [`TemporalError::SpanTooLong`],
/// [`TemporalError::TooLittleMotion`], [`TemporalError::PeakAtSearchEdge`] or
/// [`TemporalError::NoPeak`]. Non-finite data cannot reach it: [`Signal`] refuses it.
pub fn estimate_lag(
    first: &Signal,
    second: &Signal,
    options: &LagOptions,
) -> Result<LagEstimate, TemporalError> {
    options.validate()?;
    for (stream, signal) in [(Stream::First, first), (Stream::Second, second)] {
        if signal.len() < options.min_samples {
            return Err(TemporalError::TooFewSamples {
                stream,
                found: signal.len(),
                needed: options.min_samples,
            });
        }
    }
    let grid = Grid::new(first, second, options)?;
    let coarse_step_s = options.coarse_step_s.unwrap_or_else(|| {
        let period = |s: &Signal| s.median_period_s().unwrap_or(options.resolution_s);
        period(first).max(period(second))
    });
    let coarse_step = ((coarse_step_s / grid.dt).round() as i64).clamp(1, grid.max_lag);

    let coarse_candidates: Vec<i64> = (-(grid.max_lag / coarse_step)..=grid.max_lag / coarse_step)
        .map(|k| k * coarse_step)
        .collect();
    let coarse = grid
        .stage(-grid.max_lag, grid.max_lag, &coarse_candidates)
        .ok_or(TemporalError::OverlapTooShort {
            overlap_s: 0.0,
            needed_s: options.min_overlap_s,
        })?;
    let coarse_overlap_s = (coarse.window.len() - 1) as f64 * grid.dt;
    if coarse_overlap_s < options.min_overlap_s {
        return Err(TemporalError::OverlapTooShort {
            overlap_s: coarse_overlap_s,
            needed_s: options.min_overlap_s,
        });
    }

    let polarities: &[Polarity] = match options.polarity {
        Some(Polarity::Same) => &[Polarity::Same],
        Some(Polarity::Inverted) => &[Polarity::Inverted],
        None => &[Polarity::Same, Polarity::Inverted],
    };
    let mut peaks: Vec<Peak> = polarities
        .iter()
        .filter_map(|&polarity| grid.peak(&coarse, coarse_step, polarity, options.metric))
        .collect();
    peaks.sort_by(|a, b| b.best_score.total_cmp(&a.best_score));
    let other_polarity_quality = (peaks.len() > 1).then(|| peaks[1].best_score);
    let best = peaks.into_iter().next().ok_or(TemporalError::NoPeak)?;
    if best.best_lag.abs() >= grid.max_lag {
        return Err(TemporalError::PeakAtSearchEdge {
            lag_s: best.best_lag as f64 * grid.dt,
            max_lag_s: grid.max_lag as f64 * grid.dt,
        });
    }

    let (t1, t2) = (first.t_s(), second.t_s());
    let window_start_s = grid.origin_s + best.fine.window.start as f64 * grid.dt;
    let window_end_s = grid.origin_s + (best.fine.window.end - 1) as f64 * grid.dt;
    let lag_grid_s = best.best_lag as f64 * grid.dt;
    let first_samples = count_within(t1, window_start_s, window_end_s);
    let second_samples = count_within(t2, window_start_s + lag_grid_s, window_end_s + lag_grid_s);
    for (stream, found) in [
        (Stream::First, first_samples),
        (Stream::Second, second_samples),
    ] {
        if found < options.min_samples {
            return Err(TemporalError::TooFewSamples {
                stream,
                found,
                needed: options.min_samples,
            });
        }
    }

    let curve = options
        .keep_curve
        .then(|| curve(&coarse, &best, options.metric, grid.dt));
    Ok(LagEstimate {
        lag_s: (best.best_lag as f64 + best.refinement) * grid.dt,
        quality: best.best_score,
        polarity: best.polarity,
        other_polarity_quality,
        coarse_step_s: coarse_step as f64 * grid.dt,
        overlap_s: (best.fine.window.len() - 1) as f64 * grid.dt,
        overlap_samples: best.fine.window.len(),
        first_samples,
        second_samples,
        curve,
    })
}

/// Every score of `peak`'s polarity by increasing lag: the fine stage's, then the coarse
/// stage's at the lags the fine stage did not score.
fn curve(coarse: &Stage, peak: &Peak, metric: LagMetric, dt: f64) -> Vec<LagScore> {
    let sign = peak.polarity.sign();
    let scores = |stage: &Stage| {
        stage
            .candidates
            .iter()
            .zip(&stage.sums)
            .map(|(&lag, sums)| (lag, sums.score(metric, sign)))
            .collect::<Vec<_>>()
    };
    let fine_lags = peak.fine.candidates[0]..=peak.fine.candidates[peak.fine.candidates.len() - 1];
    let mut points = scores(&peak.fine);
    points.extend(
        scores(coarse)
            .into_iter()
            .filter(|(lag, _)| !fine_lags.contains(lag)),
    );
    points.sort_by_key(|&(lag, _)| lag);
    points
        .into_iter()
        .map(|(lag, score)| LagScore {
            lag_s: lag as f64 * dt,
            score,
        })
        .collect()
}

/// Samples of sorted times within `[from, to]`.
fn count_within(t_s: &[f64], from: f64, to: f64) -> usize {
    t_s.partition_point(|&t| t <= to) - t_s.partition_point(|&t| t < from)
}

/// Both signals, normalized, on one grid: `first[i]` is the first signal at
/// `origin_s + i dt`, `second[j - second_offset]` the second signal at `origin_s + j dt`.
struct Grid {
    origin_s: f64,
    dt: f64,
    /// The search range, grid steps.
    max_lag: i64,
    first: Vec<f64>,
    second: Vec<f64>,
    second_offset: i64,
}

/// The sums a score is computed from, over one window.
#[derive(Clone, Copy)]
struct Sums {
    n: f64,
    sx: f64,
    sxx: f64,
    sy: f64,
    syy: f64,
    sxy: f64,
}

impl Sums {
    /// The score of the second signal times `sign` against the first (higher is better);
    /// NaN where undefined (a flat window).
    fn score(&self, metric: LagMetric, sign: f64) -> f64 {
        match metric {
            LagMetric::Ncc => {
                let var_x = self.sxx - self.sx * self.sx / self.n;
                let var_y = self.syy - self.sy * self.sy / self.n;
                let cov = self.sxy - self.sx * self.sy / self.n;
                // Tiny variances are rounding noise of a flat window.
                if var_x <= 1e-12 * self.n || var_y <= 1e-12 * self.n {
                    return f64::NAN;
                }
                sign * cov / (var_x * var_y).sqrt()
            }
            LagMetric::Ssd => {
                let msd = (self.sxx - 2.0 * sign * self.sxy + self.syy) / self.n;
                1.0 - 0.5 * msd
            }
        }
    }
}

/// Candidates scored on one common window of first-signal grid points.
struct Stage {
    window: std::ops::Range<usize>,
    candidates: Vec<i64>,
    sums: Vec<Sums>,
}

/// One polarity's result: the fine stage around its peak.
struct Peak {
    polarity: Polarity,
    fine: Stage,
    best_lag: i64,
    best_score: f64,
    /// Parabolic refinement, grid steps in `[-0.5, 0.5]`.
    refinement: f64,
}

impl Grid {
    fn new(first: &Signal, second: &Signal, options: &LagOptions) -> Result<Self, TemporalError> {
        let dt = options.resolution_s;
        let max_lag = (options.max_lag_s / dt).round() as i64;
        let max_lag_s = max_lag as f64 * dt;
        let (t1, t2) = (first.t_s(), second.t_s());
        let (t1_start, t1_end) = (t1[0], t1[t1.len() - 1]);
        let (t2_start, t2_end) = (t2[0], t2[t2.len() - 1]);
        // Only the first-signal times that overlap the second at some candidate lag.
        let origin_s = t1_start.max(t2_start - max_lag_s);
        let end_s = t1_end.min(t2_end + max_lag_s);
        if end_s - origin_s < options.min_overlap_s.max(2.0 * dt) {
            return Err(TemporalError::OverlapTooShort {
                overlap_s: (end_s - origin_s - 2.0 * max_lag_s).max(0.0),
                needed_s: options.min_overlap_s,
            });
        }
        let span_s = end_s - origin_s + 2.0 * max_lag_s;
        if span_s / dt > MAX_GRID_SAMPLES {
            return Err(TemporalError::SpanTooLong {
                span_s,
                max_s: MAX_GRID_SAMPLES * dt,
            });
        }
        let first_len = ((end_s - origin_s) / dt).floor() as usize + 1;
        let second_from = ((t2_start.max(origin_s - max_lag_s) - origin_s) / dt).ceil() as i64;
        let second_to = ((t2_end.min(end_s + max_lag_s) - origin_s) / dt).floor() as i64;
        let second_len = (second_to - second_from + 1).max(0) as usize;
        let mut first_grid = resample(first, origin_s, dt, 0, first_len);
        let mut second_grid = resample(second, origin_s, dt, second_from, second_len);
        for (stream, grid, needed) in [
            (Stream::First, &mut first_grid, options.min_swing_first),
            (Stream::Second, &mut second_grid, options.min_swing_second),
        ] {
            let swing = swing(grid);
            if swing < needed {
                return Err(TemporalError::TooLittleMotion {
                    stream,
                    swing,
                    needed,
                });
            }
            normalize(grid);
        }
        Ok(Self {
            origin_s,
            dt,
            max_lag,
            first: first_grid,
            second: second_grid,
            second_offset: second_from,
        })
    }

    /// The first-signal grid points where every lag in `lag_from..=lag_to` overlaps.
    fn window(&self, lag_from: i64, lag_to: i64) -> Option<std::ops::Range<usize>> {
        let second_to = self.second_offset + self.second.len() as i64 - 1;
        let start = (self.second_offset - lag_from).max(0);
        let end = (second_to - lag_to).min(self.first.len() as i64 - 1);
        (end > start).then(|| start as usize..end as usize + 1)
    }

    /// Scores `candidates` (within `lag_from..=lag_to`) on the window common to that range.
    fn stage(&self, lag_from: i64, lag_to: i64, candidates: &[i64]) -> Option<Stage> {
        let window = self.window(lag_from, lag_to)?;
        let x = &self.first[window.clone()];
        let (sx, sxx) = x.iter().fold((0.0, 0.0), |(s, ss), v| (s + v, ss + v * v));
        let sums = candidates
            .iter()
            .map(|&lag| {
                let from = (window.start as i64 + lag - self.second_offset) as usize;
                let y = &self.second[from..from + x.len()];
                let (sy, syy, sxy) = window_sums(x, y);
                Sums {
                    n: x.len() as f64,
                    sx,
                    sxx,
                    sy,
                    syy,
                    sxy,
                }
            })
            .collect();
        Some(Stage {
            window,
            candidates: candidates.to_vec(),
            sums,
        })
    }

    /// The peak of one polarity: the best coarse candidate, then the fine search around it
    /// (moved along while the best fine candidate is at the fine range's border), then the
    /// parabola through the best fine candidate and its neighbours.
    fn peak(
        &self,
        coarse: &Stage,
        coarse_step: i64,
        polarity: Polarity,
        metric: LagMetric,
    ) -> Option<Peak> {
        let sign = polarity.sign();
        let best = |stage: &Stage| {
            (0..stage.candidates.len())
                .map(|i| (i, stage.sums[i].score(metric, sign)))
                .filter(|(_, s)| s.is_finite())
                .max_by(|a, b| a.1.total_cmp(&b.1))
        };
        let (coarse_best, _) = best(coarse)?;
        let mut centre = coarse.candidates[coarse_best];
        let mut moves_left = 2 * (self.max_lag / coarse_step) + 2;
        let (fine, k, best_score) = loop {
            let from = (centre - coarse_step).max(-self.max_lag);
            let to = (centre + coarse_step).min(self.max_lag);
            let candidates: Vec<i64> = (from..=to).collect();
            let fine = self.stage(from, to, &candidates)?;
            let (k, best_score) = best(&fine)?;
            let best_lag = candidates[k];
            let at_border =
                (best_lag == from && from > -self.max_lag) || (best_lag == to && to < self.max_lag);
            // Each move goes a coarse step further; the bound only guards against noise
            // making the walk go back and forth.
            if at_border && moves_left > 0 {
                centre = best_lag;
                moves_left -= 1;
                continue;
            }
            break (fine, k, best_score);
        };
        let score = |i: usize| fine.sums[i].score(metric, sign);
        let refinement = if k > 0 && k + 1 < fine.candidates.len() {
            parabolic_offset(score(k - 1), best_score, score(k + 1))
        } else {
            0.0
        };
        Some(Peak {
            polarity,
            best_lag: fine.candidates[k],
            fine,
            best_score,
            refinement,
        })
    }
}

/// The vertex of the parabola through `(-1, before)`, `(0, peak)`, `(1, after)`, with
/// `peak` the largest: `(before - after) / (2 (before - 2 peak + after))`, in `[-0.5, 0.5]`.
fn parabolic_offset(before: f64, peak: f64, after: f64) -> f64 {
    let curvature = before - 2.0 * peak + after;
    let offset = (before - after) / (2.0 * curvature);
    if curvature < 0.0 && offset.is_finite() {
        offset.clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// Sums of `y`, `y^2` and `x y`, with independent accumulators so that the loop
/// vectorizes (the fine search runs it ~1000 times over ~20000 samples).
fn window_sums(x: &[f64], y: &[f64]) -> (f64, f64, f64) {
    const LANES: usize = 8;
    let (mut sy, mut syy, mut sxy) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
    let (x_chunks, y_chunks) = (x.chunks_exact(LANES), y.chunks_exact(LANES));
    let (x_rest, y_rest) = (x_chunks.remainder(), y_chunks.remainder());
    for (xs, ys) in x_chunks.zip(y_chunks) {
        for lane in 0..LANES {
            sy[lane] += ys[lane];
            syy[lane] += ys[lane] * ys[lane];
            sxy[lane] += xs[lane] * ys[lane];
        }
    }
    let (mut sy, mut syy, mut sxy) = (
        sy.iter().sum::<f64>(),
        syy.iter().sum::<f64>(),
        sxy.iter().sum::<f64>(),
    );
    for (xv, yv) in x_rest.iter().zip(y_rest) {
        sy += yv;
        syy += yv * yv;
        sxy += xv * yv;
    }
    (sy, syy, sxy)
}

/// The signal linearly interpolated at `origin_s + (offset + j) dt` for `j in 0..len`
/// (held constant beyond its ends, which only rounding reaches).
fn resample(signal: &Signal, origin_s: f64, dt: f64, offset: i64, len: usize) -> Vec<f64> {
    let (t, v) = (signal.t_s(), signal.value());
    let mut out = Vec::with_capacity(len);
    if t.len() < 2 {
        out.resize(len, v.first().copied().unwrap_or(0.0));
        return out;
    }
    let mut k = 0;
    for j in 0..len {
        let time = origin_s + (offset + j as i64) as f64 * dt;
        while k + 2 < t.len() && t[k + 1] <= time {
            k += 1;
        }
        let fraction = ((time - t[k]) / (t[k + 1] - t[k])).clamp(0.0, 1.0);
        out.push(v[k] + fraction * (v[k + 1] - v[k]));
    }
    out
}

/// Distance between the 2nd and 98th percentiles.
fn swing(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut sorted = values.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    at(SWING_PERCENTILES.1) - at(SWING_PERCENTILES.0)
}

/// `(x - mean) / std` in place; a flat signal is only centred.
fn normalize(values: &mut [f64]) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    let scale = if var > 0.0 && var.is_finite() {
        1.0 / var.sqrt()
    } else {
        0.0
    };
    for v in values {
        *v = (*v - mean) * scale;
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::test_support::Noise;

    /// Probe motion along its axis, mm: a sinusoid of ~2.8 s period with a slow drift of
    /// its phase (quasi-periodic, like a hand or a robot repeating a stroke).
    fn sinusoid_like(t: f64) -> f64 {
        20.0 * (std::f64::consts::TAU * t / 2.8 + 0.3 * (0.4 * t).sin()).sin()
    }

    /// An irregular motion: three incommensurate sines (~5 slow periods over 15 s).
    fn irregular(t: f64) -> f64 {
        use std::f64::consts::TAU;
        14.0 * (TAU * 0.31 * t).sin()
            + 9.0 * (TAU * 0.53 * t + 1.0).sin()
            + 5.0 * (TAU * 0.87 * t + 2.0).sin()
    }

    /// How one stream sees the motion.
    #[derive(Clone, Copy)]
    struct Sensor {
        rate_hz: f64,
        start_s: f64,
        duration_s: f64,
        /// Added to every stamp (the stream's latency).
        lag_s: f64,
        /// Standard deviation of the stamps' jitter, s.
        jitter_s: f64,
        /// Value = scale * motion + offset + noise.
        scale: f64,
        offset: f64,
        noise: f64,
    }

    const TRACKER: Sensor = Sensor {
        rate_hz: 40.0,
        start_s: 7417.2,
        duration_s: 16.0,
        lag_s: 0.0,
        jitter_s: 0.001,
        scale: 1.0,
        offset: -1400.0,
        noise: 0.1,
    };

    const VIDEO: Sensor = Sensor {
        rate_hz: 11.5,
        start_s: 7417.7,
        duration_s: 14.5,
        lag_s: 0.0,
        jitter_s: 0.0015,
        scale: 2.5,
        offset: 300.0,
        noise: 0.25,
    };

    fn record(motion: fn(f64) -> f64, sensor: Sensor, noise: &mut Noise) -> Signal {
        let n = (sensor.duration_s * sensor.rate_hz) as usize;
        let (mut t_s, mut value) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let true_t = sensor.start_s + i as f64 / sensor.rate_hz;
            // Clipped at 3 sigma so that the stamps stay increasing.
            let jitter = sensor.jitter_s * noise.normal().clamp(-3.0, 3.0);
            t_s.push(true_t + sensor.lag_s + jitter);
            value.push(
                sensor.scale * motion(true_t - 7417.0)
                    + sensor.offset
                    + sensor.noise * noise.normal(),
            );
        }
        Signal::new(t_s, value).unwrap()
    }

    fn pair(motion: fn(f64) -> f64, video: Sensor, seed: u64) -> (Signal, Signal) {
        let mut noise = Noise::new(seed);
        (
            record(motion, TRACKER, &mut noise),
            record(motion, video, &mut noise),
        )
    }

    fn assert_lag(found: &LagEstimate, lag_s: f64, polarity: Polarity) {
        let error_ms = (found.lag_s - lag_s) * 1e3;
        assert!(
            error_ms.abs() < 1.0,
            "lag {:.4} s for {lag_s} s: {error_ms:.3} ms off",
            found.lag_s
        );
        assert_eq!(found.polarity, polarity);
        assert!(found.quality > 0.97, "{}", found.quality);
    }

    #[test]
    fn recovers_a_lag_of_a_quasi_periodic_motion() {
        let video = Sensor {
            lag_s: 0.0374,
            ..VIDEO
        };
        let (tracker, us) = pair(sinusoid_like, video, 1);
        let found = estimate_lag(&tracker, &us, &LagOptions::default()).unwrap();
        assert_lag(&found, 0.0374, Polarity::Same);
        assert!(
            (found.coarse_step_s - 0.087).abs() < 1e-9,
            "{}",
            found.coarse_step_s
        );
        assert!(
            found.second_samples > 150 && found.first_samples > 500,
            "{found:?}"
        );
        assert!(
            found.overlap_s > 13.0 && found.overlap_samples > 13_000,
            "{found:?}"
        );
    }

    #[test]
    fn recovers_a_negative_lag_of_an_irregular_motion_at_25_hz() {
        let video = Sensor {
            lag_s: -0.120,
            rate_hz: 25.0,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, video, 2);
        let found = estimate_lag(&tracker, &us, &LagOptions::default()).unwrap();
        assert_lag(&found, -0.120, Polarity::Same);
        assert!((found.coarse_step_s - 0.040).abs() < 1e-9);
    }

    #[test]
    fn recovers_a_zero_lag() {
        let (tracker, us) = pair(irregular, VIDEO, 3);
        let found = estimate_lag(&tracker, &us, &LagOptions::default()).unwrap();
        assert_lag(&found, 0.0, Polarity::Same);
    }

    #[test]
    fn finds_the_line_depth_moving_against_the_probe() {
        for (motion, seed) in [(irregular as fn(f64) -> f64, 4), (sinusoid_like, 5)] {
            let video = Sensor {
                lag_s: 0.0374,
                scale: -2.5,
                ..VIDEO
            };
            let (tracker, us) = pair(motion, video, seed);
            let found = estimate_lag(&tracker, &us, &LagOptions::default()).unwrap();
            assert_lag(&found, 0.0374, Polarity::Inverted);
            let other = found.other_polarity_quality.unwrap();
            assert!(other < found.quality - 0.1, "{other} vs {}", found.quality);
        }
    }

    #[test]
    fn swapping_the_streams_negates_the_lag() {
        let video = Sensor {
            lag_s: 0.0374,
            scale: -2.5,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, video, 6);
        let options = LagOptions {
            min_swing_first: 30.0,
            min_swing_second: 8.0,
            ..LagOptions::default()
        };
        let found = estimate_lag(&us, &tracker, &options).unwrap();
        assert_lag(&found, -0.0374, Polarity::Inverted);
    }

    #[test]
    fn ssd_agrees_with_ncc() {
        for (scale, polarity) in [(2.5, Polarity::Same), (-2.5, Polarity::Inverted)] {
            let video = Sensor {
                lag_s: -0.0626,
                scale,
                ..VIDEO
            };
            let (tracker, us) = pair(irregular, video, 7);
            let options = LagOptions {
                metric: LagMetric::Ssd,
                ..LagOptions::default()
            };
            let found = estimate_lag(&tracker, &us, &options).unwrap();
            assert_lag(&found, -0.0626, polarity);
        }
    }

    #[test]
    fn an_imposed_polarity_is_kept() {
        let video = Sensor {
            lag_s: 0.0374,
            scale: -2.5,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, video, 8);
        let options = LagOptions {
            polarity: Some(Polarity::Inverted),
            ..LagOptions::default()
        };
        let found = estimate_lag(&tracker, &us, &options).unwrap();
        assert_lag(&found, 0.0374, Polarity::Inverted);
        assert_eq!(found.other_polarity_quality, None);
        // The wrong polarity imposed: the match is poor, and said so.
        let options = LagOptions {
            polarity: Some(Polarity::Same),
            ..LagOptions::default()
        };
        match estimate_lag(&tracker, &us, &options) {
            Ok(wrong) => assert!(wrong.quality < 0.8, "{wrong:?}"),
            Err(e) => assert!(matches!(e, TemporalError::PeakAtSearchEdge { .. }), "{e}"),
        }
    }

    #[test]
    fn the_curve_holds_every_score_by_increasing_lag() {
        let video = Sensor {
            lag_s: 0.0374,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, video, 9);
        let options = LagOptions {
            keep_curve: true,
            ..LagOptions::default()
        };
        let found = estimate_lag(&tracker, &us, &options).unwrap();
        let curve = found.curve.unwrap();
        assert!(curve.windows(2).all(|w| w[0].lag_s < w[1].lag_s));
        assert!((curve[0].lag_s + 0.435).abs() < 1e-9, "{}", curve[0].lag_s);
        let best = curve
            .iter()
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .unwrap();
        assert!((best.lag_s - 0.037).abs() < 1.5e-3 && best.score == found.quality);
        assert!(curve.iter().all(|p| (-1.0..=1.0).contains(&p.score)));
    }

    #[test]
    fn too_little_motion_is_refused() {
        let small = |t: f64| 0.15 * irregular(t); // ~ 6 mm swing
        let (tracker, us) = pair(
            small,
            Sensor {
                scale: 20.0,
                ..VIDEO
            },
            10,
        );
        assert!(matches!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::TooLittleMotion { stream: Stream::First, swing, needed: 8.0 })
                if swing > 3.0 && swing < 8.0
        ));
        let (tracker, us) = pair(
            irregular,
            Sensor {
                scale: 0.5,
                ..VIDEO
            },
            11,
        );
        assert!(matches!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::TooLittleMotion {
                stream: Stream::Second,
                needed: 30.0,
                ..
            })
        ));
    }

    #[test]
    fn short_or_sparse_recordings_are_refused() {
        let sparse = Sensor {
            rate_hz: 1.5,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, sparse, 12);
        assert_eq!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::TooFewSamples {
                stream: Stream::Second,
                found: us.len(),
                needed: 30
            })
        );
        // Enough samples in total, too few where the streams overlap.
        let late = Sensor {
            start_s: TRACKER.start_s + 13.0,
            rate_hz: 10.0,
            duration_s: 10.0,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, late, 13);
        let options = LagOptions {
            min_overlap_s: 1.0,
            ..LagOptions::default()
        };
        assert!(matches!(
            estimate_lag(&tracker, &us, &options),
            Err(TemporalError::TooFewSamples {
                stream: Stream::Second,
                ..
            })
        ));
        assert!(matches!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::OverlapTooShort { overlap_s, needed_s: 5.0 }) if overlap_s < 3.0
        ));
        // No overlap at all.
        let after = Sensor {
            start_s: TRACKER.start_s + 30.0,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, after, 14);
        assert!(matches!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::OverlapTooShort { overlap_s: 0.0, .. })
        ));
    }

    #[test]
    fn a_lag_beyond_the_search_range_is_refused() {
        let video = Sensor {
            lag_s: 0.8,
            ..VIDEO
        };
        let (tracker, us) = pair(irregular, video, 15);
        assert!(matches!(
            estimate_lag(&tracker, &us, &LagOptions::default()),
            Err(TemporalError::PeakAtSearchEdge { lag_s, max_lag_s: 0.5 }) if lag_s == 0.5
        ));
        let wider = LagOptions {
            max_lag_s: 1.2,
            ..LagOptions::default()
        };
        assert_lag(
            &estimate_lag(&tracker, &us, &wider).unwrap(),
            0.8,
            Polarity::Same,
        );
    }

    #[test]
    fn bad_options_are_refused() {
        let (tracker, us) = pair(irregular, VIDEO, 16);
        let bad = [
            LagOptions {
                max_lag_s: -0.5,
                ..LagOptions::default()
            },
            LagOptions {
                max_lag_s: f64::NAN,
                ..LagOptions::default()
            },
            LagOptions {
                resolution_s: 0.0,
                ..LagOptions::default()
            },
            LagOptions {
                resolution_s: 0.4,
                ..LagOptions::default()
            },
            LagOptions {
                coarse_step_s: Some(-1.0),
                ..LagOptions::default()
            },
            LagOptions {
                min_swing_first: f64::INFINITY,
                ..LagOptions::default()
            },
            LagOptions {
                min_samples: 1,
                ..LagOptions::default()
            },
            LagOptions {
                min_overlap_s: -1.0,
                ..LagOptions::default()
            },
        ];
        for options in bad {
            assert!(
                matches!(
                    estimate_lag(&tracker, &us, &options),
                    Err(TemporalError::InvalidOption { .. })
                ),
                "{options:?}"
            );
        }
    }

    #[test]
    fn the_parabola_refines_between_grid_points() {
        assert_eq!(parabolic_offset(0.5, 1.0, 0.5), 0.0);
        // Samples of -(x - 0.3)^2 at -1, 0, 1.
        let f = |x: f64| -(x - 0.3) * (x - 0.3);
        assert!((parabolic_offset(f(-1.0), f(0.0), f(1.0)) - 0.3).abs() < 1e-12);
        assert_eq!(parabolic_offset(1.0, 1.0, 1.0), 0.0);
    }

    proptest! {
        // Fixed seed: the noise makes a rare case miss 1 ms (the errors are at the
        // Cramer-Rao bound of the noise, ~0.3 ms at 10 Hz); CI must not flicker.
        #![proptest_config(ProptestConfig {
            cases: 24,
            rng_seed: proptest::test_runner::RngSeed::Fixed(20_240_611),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn recovers_any_lag_at_any_rates(
            lag_ms in -400.0..400.0f64,
            tracker_hz in 20.0..120.0f64,
            video_hz in 10.0..30.0f64,
            inverted in any::<bool>(),
            seed in 0..1000u64,
        ) {
            let mut noise = Noise::new(seed);
            let tracker = record(irregular, Sensor { rate_hz: tracker_hz, ..TRACKER }, &mut noise);
            let video = Sensor {
                rate_hz: video_hz,
                lag_s: lag_ms * 1e-3,
                scale: if inverted { -2.5 } else { 2.5 },
                ..VIDEO
            };
            let us = record(irregular, video, &mut noise);
            let found = estimate_lag(&tracker, &us, &LagOptions::default()).unwrap();
            prop_assert!((found.lag_s * 1e3 - lag_ms).abs() < 1.0, "{} ms for {lag_ms} ms", found.lag_s * 1e3);
            prop_assert_eq!(found.polarity, if inverted { Polarity::Inverted } else { Polarity::Same });
        }

        #[test]
        fn never_panics_on_odd_signals(
            first in prop::collection::vec((0.0001..0.2f64, -1e6..1e6f64), 0..80),
            second in prop::collection::vec((0.0001..0.2f64, -1e300..1e300f64), 0..80),
            max_lag_s in 0.01..2.0f64,
        ) {
            let signal = |samples: &[(f64, f64)]| {
                let mut t = 0.0;
                let (t_s, value) = samples.iter().map(|&(dt, v)| { t += dt; (t, v) }).unzip();
                Signal::new(t_s, value).unwrap()
            };
            let options = LagOptions {
                max_lag_s,
                min_swing_first: 0.0,
                min_swing_second: 0.0,
                min_samples: 3,
                min_overlap_s: 0.0,
                ..LagOptions::default()
            };
            let _ = estimate_lag(&signal(&first), &signal(&second), &options);
        }
    }
}
