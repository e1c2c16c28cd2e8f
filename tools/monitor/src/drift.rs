//! Clock drift between a device's frame counter and the host clock (the thesis' experiment
//! 1, reported in milliseconds per minute).
//!
//! The device's own time of frame `n` is `n × nominal period` (the period its model or the
//! deployment states: the device's clock is what ticks the counter). Against it stands the
//! host's arrival time of the frame. Arrival = device time × (host seconds per device
//! second) + offset + a delay that is never negative (polling, transfer, scheduling and the
//! VM's stalls), so the slope is fitted by least squares of arrival on device time through
//! the lower envelope (the least-delayed arrival of each quarter second) with one-sided
//! outlier rejection: arrivals far above the line are delayed ones and are dropped, then
//! the line is fitted again. A counter that restarts (publisher restart, the
//! device reset) starts a new segment with its own offset; the slope is pooled over all
//! segments.
//!
//! Sign: positive drift means the device's clock runs fast (its frame counter gains on the
//! host clock), in milliseconds gained per minute of host time.

use serde::Serialize;

/// Fewer points than this (after rejection) give no estimate.
pub const MIN_POINTS: usize = 10;
/// A shorter span of device time gives no estimate, s.
pub const MIN_SPAN_S: f64 = 2.0;
/// The fit uses the least-delayed arrival of each bin of this much device time: a polling
/// driver's arrivals carry a delay that changes with its poll phase, which would bend a fit
/// of all of them over a short run.
const ENVELOPE_BIN_S: f64 = 0.25;
/// Rejection threshold above the median residual, in robust standard deviations.
const REJECT_SIGMAS: f64 = 3.0;
/// Smallest robust spread used for rejection (arrival times are not better than this), s.
const MIN_SPREAD_S: f64 = 50e-6;

/// The fitted drift of one device.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DriftEstimate {
    /// Milliseconds the device clock gains on the host clock per minute (negative: loses).
    pub ms_per_min: f64,
    /// The same in parts per million.
    pub ppm: f64,
    /// The nominal frame period the device time is built from, ms.
    pub nominal_period_ms: f64,
    /// Points in the final fit.
    pub points: usize,
    /// Points not in the final fit: above the lower envelope, or rejected as delayed.
    pub rejected: usize,
    /// Segments (counter restarts + 1).
    pub segments: usize,
    /// Device time spanned by the fitted points, s.
    pub span_s: f64,
    /// RMS of the residuals of the final fit, ms.
    pub residual_rms_ms: f64,
}

/// Accumulates `(device frame, host arrival)` pairs of one device.
#[derive(Debug, Clone)]
pub struct DriftEstimator {
    nominal_period_ns: f64,
    /// Per segment: (device time, host time) in seconds since the segment's first point.
    segments: Vec<Vec<(f64, f64)>>,
    origin: Option<(u64, u64)>,
    last_frame: Option<u64>,
}

impl DriftEstimator {
    /// An estimator for a device whose frame counter ticks every `nominal_period_ns`.
    pub fn new(nominal_period_ns: f64) -> Self {
        Self {
            nominal_period_ns,
            segments: Vec::new(),
            origin: None,
            last_frame: None,
        }
    }

    /// The nominal period, ns.
    pub fn nominal_period_ns(&self) -> f64 {
        self.nominal_period_ns
    }

    /// Adds one frame. A frame counter that did not advance is a repeat (ignored); one that
    /// went backwards, or `restarted` (the publisher changed), starts a new segment.
    pub fn push(&mut self, device_frame: u64, host_arrival_ns: u64, restarted: bool) {
        match self.last_frame {
            Some(last) if device_frame == last && !restarted => return,
            Some(last) if device_frame < last || restarted => self.origin = None,
            _ => {}
        }
        self.last_frame = Some(device_frame);
        let (frame0, host0) = match self.origin {
            Some(o) => o,
            None => {
                self.origin = Some((device_frame, host_arrival_ns));
                self.segments.push(Vec::new());
                (device_frame, host_arrival_ns)
            }
        };
        let device_s = (device_frame - frame0) as f64 * self.nominal_period_ns * 1e-9;
        let host_s = host_arrival_ns.wrapping_sub(host0) as i64 as f64 * 1e-9;
        if let Some(segment) = self.segments.last_mut() {
            segment.push((device_s, host_s));
        }
    }

    /// The offset of the device clock against the host clock over time, for a time plot:
    /// per bin of `bin_s` of host time, `(bin start s since the segment began, largest
    /// device time − host time in the bin, ms)`. The largest offset is the least delayed
    /// arrival, so the curve follows the clocks and not the delays; its slope is the drift.
    pub fn envelope(&self, bin_s: f64) -> Vec<(f64, f64)> {
        let mut out: Vec<(f64, f64)> = Vec::new();
        for segment in &self.segments {
            let mut bins: std::collections::BTreeMap<i64, f64> = std::collections::BTreeMap::new();
            for (d, h) in segment {
                let offset = (d - h) * 1e3;
                let best = bins.entry((h / bin_s).floor() as i64).or_insert(offset);
                *best = best.max(offset);
            }
            out.extend(bins.into_iter().map(|(b, best)| (b as f64 * bin_s, best)));
        }
        out
    }

    /// The drift, or `None` with too few points or too short a span.
    pub fn estimate(&self) -> Option<DriftEstimate> {
        fit(&self.segments, self.nominal_period_ns)
    }
}

/// Pooled within-segment least squares of host time on device time: the slope.
fn slope(segments: &[Vec<(f64, f64)>], keep: &[Vec<bool>]) -> Option<(f64, Vec<(f64, f64)>)> {
    let mut sxy = 0.0;
    let mut sxx = 0.0;
    let mut means = Vec::with_capacity(segments.len());
    for (points, keep) in segments.iter().zip(keep) {
        let kept = || points.iter().zip(keep).filter(|(_, k)| **k).map(|(p, _)| p);
        let n = kept().count();
        if n == 0 {
            means.push((0.0, 0.0));
            continue;
        }
        let mx = kept().map(|p| p.0).sum::<f64>() / n as f64;
        let my = kept().map(|p| p.1).sum::<f64>() / n as f64;
        for (x, y) in kept() {
            sxy += (x - mx) * (y - my);
            sxx += (x - mx) * (x - mx);
        }
        means.push((mx, my));
    }
    (sxx > 0.0).then(|| (sxy / sxx, means))
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_unstable_by(f64::total_cmp);
    values[values.len() / 2]
}

/// The least-delayed point of every [`ENVELOPE_BIN_S`] of device time, per segment: the
/// only points the fit may use.
fn envelope_points(segments: &[Vec<(f64, f64)>]) -> Vec<Vec<bool>> {
    segments
        .iter()
        .map(|points| {
            let mut best: std::collections::BTreeMap<i64, usize> = Default::default();
            for (i, (d, h)) in points.iter().enumerate() {
                let bin = (d / ENVELOPE_BIN_S).floor() as i64;
                let entry = best.entry(bin).or_insert(i);
                let (bd, bh) = points[*entry];
                if h - d < bh - bd {
                    *entry = i;
                }
            }
            let mut candidate = vec![false; points.len()];
            for i in best.into_values() {
                candidate[i] = true;
            }
            candidate
        })
        .collect()
}

fn fit(segments: &[Vec<(f64, f64)>], nominal_period_ns: f64) -> Option<DriftEstimate> {
    let candidate = envelope_points(segments);
    let mut keep = candidate.clone();
    let residuals = |b: f64, means: &[(f64, f64)]| -> Vec<Vec<f64>> {
        segments
            .iter()
            .zip(means)
            .map(|(points, (mx, my))| {
                points
                    .iter()
                    .map(|(x, y)| y - (my + b * (x - mx)))
                    .collect()
            })
            .collect()
    };
    let (mut b, mut means) = slope(segments, &keep)?;
    for _ in 0..6 {
        let r = residuals(b, &means);
        let mut kept: Vec<f64> = r
            .iter()
            .zip(&keep)
            .flat_map(|(r, k)| r.iter().zip(k).filter(|(_, k)| **k).map(|(r, _)| *r))
            .collect();
        if kept.len() < MIN_POINTS {
            return None;
        }
        let med = median(&mut kept);
        let mut deviations: Vec<f64> = kept.iter().map(|r| (r - med).abs()).collect();
        let spread = (1.4826 * median(&mut deviations)).max(MIN_SPREAD_S);
        let limit = med + REJECT_SIGMAS * spread;
        let mut changed = false;
        for ((r, k), c) in r.iter().zip(keep.iter_mut()).zip(&candidate) {
            for ((r, k), c) in r.iter().zip(k.iter_mut()).zip(c) {
                let next = *c && *r <= limit;
                changed |= next != *k;
                *k = next;
            }
        }
        (b, means) = slope(segments, &keep)?;
        if !changed {
            break;
        }
    }
    let r = residuals(b, &means);
    let kept: Vec<f64> = r
        .iter()
        .zip(&keep)
        .flat_map(|(r, k)| r.iter().zip(k).filter(|(_, k)| **k).map(|(r, _)| *r))
        .collect();
    let points = kept.len();
    let total: usize = segments.iter().map(Vec::len).sum();
    let span_s: f64 = segments
        .iter()
        .zip(&keep)
        .map(|(s, k)| {
            let xs = s.iter().zip(k).filter(|(_, k)| **k).map(|(p, _)| p.0);
            let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            });
            if hi > lo { hi - lo } else { 0.0 }
        })
        .sum();
    if points < MIN_POINTS || span_s < MIN_SPAN_S || b <= 0.0 {
        return None;
    }
    // b = host seconds per device second; the device gains (1/b - 1) s per host second.
    let gain = 1.0 / b - 1.0;
    let rms = (kept.iter().map(|r| r * r).sum::<f64>() / points as f64).sqrt();
    Some(DriftEstimate {
        ms_per_min: gain * 60_000.0,
        ppm: gain * 1e6,
        nominal_period_ms: nominal_period_ns * 1e-6,
        points,
        rejected: total - points,
        segments: segments.len(),
        span_s,
        residual_rms_ms: rms * 1e3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of a device at `rate_hz` whose clock runs `ppm` fast, arriving with a delay
    /// from `delay(i)`, ns.
    fn feed(e: &mut DriftEstimator, rate_hz: f64, ppm: f64, n: u64, delay: impl Fn(u64) -> u64) {
        let host_period = 1e9 / rate_hz / (1.0 + ppm * 1e-6);
        for i in 0..n {
            let t = 5_000_000_000 + (i as f64 * host_period) as u64 + delay(i);
            e.push(1000 + i, t, false);
        }
    }

    #[test]
    fn a_fast_device_clock_gains_its_ppm_in_ms_per_minute() {
        let mut e = DriftEstimator::new(1e9 / 60.0);
        feed(&mut e, 60.0, 100.0, 600, |i| (i * 7919 % 1000) * 1000);
        let d = e.estimate().unwrap();
        // 100 ppm = 6 ms per minute.
        assert!((d.ms_per_min - 6.0).abs() < 0.3, "{d:?}");
        assert!((d.ppm - 100.0).abs() < 5.0, "{d:?}");
        assert_eq!(d.segments, 1);
    }

    #[test]
    fn a_slow_device_clock_drifts_negative() {
        let mut e = DriftEstimator::new(25e6);
        feed(&mut e, 40.0, -250.0, 400, |_| 300_000);
        let d = e.estimate().unwrap();
        assert!((d.ms_per_min + 15.0).abs() < 0.1, "{d:?}");
    }

    #[test]
    fn delayed_arrivals_are_rejected_not_fitted() {
        let mut e = DriftEstimator::new(1e9 / 60.0);
        // Every 20th frame is stalled by 100..200 ms late in the run (a VM stall): without
        // rejection the slope would bend.
        feed(&mut e, 60.0, 0.0, 900, |i| {
            if i % 20 == 0 && i > 450 {
                100_000_000 + i * 100_000
            } else {
                (i % 3) * 200_000
            }
        });
        let d = e.estimate().unwrap();
        assert!(d.ms_per_min.abs() < 0.2, "{d:?}");
        assert!(d.rejected >= 22, "{d:?}");
    }

    #[test]
    fn restarts_start_segments_and_repeats_are_ignored() {
        let mut e = DriftEstimator::new(1e7);
        let host_period = 1e7 / (1.0 + 200e-6);
        for i in 0..300u64 {
            let t = 1_000_000_000 + (i as f64 * host_period) as u64;
            e.push(i, t, false);
            e.push(i, t + 3_000_000, false); // a repeated frame number
        }
        // The device restarts its counter from 0 ten seconds later.
        for i in 0..300u64 {
            let t = 20_000_000_000 + (i as f64 * host_period) as u64;
            e.push(i, t, false);
        }
        let d = e.estimate().unwrap();
        assert_eq!(d.segments, 2);
        assert_eq!(d.points + d.rejected, 600);
        assert!((d.ppm - 200.0).abs() < 2.0, "{d:?}");
    }

    #[test]
    fn the_envelope_follows_the_clock_not_the_delays() {
        let mut e = DriftEstimator::new(1e7);
        // 100 frames a second, 500 ppm fast, every other frame 20 ms late.
        let host_period = 1e7 / (1.0 + 500e-6);
        for i in 0..999u64 {
            let late = if i % 2 == 1 { 20_000_000 } else { 0 };
            e.push(i, (i as f64 * host_period) as u64 + late, false);
        }
        let env = e.envelope(1.0);
        assert_eq!(env.len(), 10);
        // 0.5 ms gained per second, with no trace of the 20 ms delays.
        for (k, (t, offset)) in env.iter().enumerate() {
            assert_eq!(*t, k as f64);
            assert!((offset - 0.5 * k as f64).abs() < 0.52, "{env:?}");
        }
        assert!(env[9].1 > 4.0, "{env:?}");
    }

    #[test]
    fn too_few_points_or_too_short_a_span_give_no_estimate() {
        let mut e = DriftEstimator::new(1e9 / 60.0);
        feed(&mut e, 60.0, 0.0, 5, |_| 0);
        assert!(e.estimate().is_none());
        let mut e = DriftEstimator::new(1e9 / 60.0);
        feed(&mut e, 60.0, 0.0, 60, |_| 0); // one second
        assert!(e.estimate().is_none());
    }
}
