//! A remote clock from four-timestamp exchanges (pure: no I/O, no clock reading).
//!
//! An exchange is NTP's: the asker sends at `t1` (its clock), the replier receives at `t2`
//! and replies at `t3` (its clock), the asker receives at `t4`. With the remote clock's
//! offset `θ = remote - local`, the exchange measures
//! `θ̂ = ((t2 - t1) + (t3 - t4)) / 2` and its round trip `δ = (t4 - t1) - (t3 - t2)`.
//! Both one-way delays are unknown but not negative, so the true offset lies within
//! `θ̂ ± δ/2`: a slow exchange (queued somewhere) is a poor one.
//!
//! [`ClockEstimator`] keeps the exchanges of a window (default 120 s), uses the faster half
//! of their round trips, and fits `θ(t) = θ₀ + β (t - t_ref)` by least squares (the drift
//! `β` once they span [`DRIFT_MIN_SPAN_NS`]; the mean before). What it reports:
//! - the offset at the newest exchange used, and the drift (thesis' unit: ms per minute);
//! - a hard bound on the offset's error: each exchange's error is within half its round
//!   trip, and the fitted offset is a fixed linear combination `Σ wᵢ θ̂ᵢ` of the exchanges'
//!   offsets (exact for a linear clock), so its error is within `Σ |wᵢ| δᵢ / 2`;
//! - the standard deviations of offset and drift from the fit's residuals (how much the
//!   delays' asymmetry varies, not its constant part, which no exchange can see).

use std::collections::VecDeque;

/// The exchanges needed before the first estimate.
pub const MIN_EXCHANGES: usize = 5;
/// The exchanges must span this long (local time) before the drift is estimated.
pub const DRIFT_MIN_SPAN_NS: u64 = 5_000_000_000;
/// The default window of exchanges kept.
pub const DEFAULT_WINDOW_NS: u64 = 120_000_000_000;
/// Nanoseconds per minute over milliseconds per nanosecond: a drift (ns/ns) in ms/min.
const MS_PER_MIN_PER_RATIO: f64 = 60_000.0;

/// One four-timestamp exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    /// Query sent (local clock).
    pub t1_ns: u64,
    /// Query received (remote clock).
    pub t2_ns: u64,
    /// Reply sent (remote clock).
    pub t3_ns: u64,
    /// Reply received (local clock).
    pub t4_ns: u64,
}

impl Exchange {
    /// The exchange's times if they are ordered (`t1 <= t4`, `t2 <= t3`); `None` otherwise
    /// (a reply to another query, a corrupt one).
    pub fn new(t1_ns: u64, t2_ns: u64, t3_ns: u64, t4_ns: u64) -> Option<Self> {
        let exchange = Self {
            t1_ns,
            t2_ns,
            t3_ns,
            t4_ns,
        };
        (t1_ns <= t4_ns && t2_ns <= t3_ns && exchange.t3_ns - exchange.t2_ns <= t4_ns - t1_ns)
            .then_some(exchange)
    }

    /// Its measured offset (remote minus local), ns.
    pub fn offset_ns(&self) -> f64 {
        let sum = (i128::from(self.t2_ns) - i128::from(self.t1_ns))
            + (i128::from(self.t3_ns) - i128::from(self.t4_ns));
        sum as f64 / 2.0
    }

    /// Its round trip without the replier's own time, ns.
    pub fn round_trip_ns(&self) -> u64 {
        (self.t4_ns - self.t1_ns) - (self.t3_ns - self.t2_ns)
    }

    /// The local time it refers to: the middle of `t1..t4`.
    pub fn local_midpoint_ns(&self) -> u64 {
        self.t1_ns + (self.t4_ns - self.t1_ns) / 2
    }
}

/// A remote clock relative to the local one: `remote = local + offset + drift (local -
/// t_ref)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockModel {
    /// The local time the offset refers to.
    pub t_ref_ns: u64,
    /// Remote minus local at `t_ref_ns`, ns.
    pub offset_ns: f64,
    /// How many ns the remote clock gains per local ns.
    pub drift: f64,
}

impl ClockModel {
    /// The same clocks.
    pub const IDENTITY: Self = Self {
        t_ref_ns: 0,
        offset_ns: 0.0,
        drift: 0.0,
    };

    /// Remote minus local at local time `local_ns`.
    pub fn offset_at(&self, local_ns: u64) -> f64 {
        self.offset_ns + self.drift * (i128::from(local_ns) - i128::from(self.t_ref_ns)) as f64
    }

    /// The remote clock's reading at local time `local_ns` (0 if it would be negative).
    pub fn remote_of_local(&self, local_ns: u64) -> u64 {
        saturate(i128::from(local_ns) + self.offset_at(local_ns).round() as i128)
    }

    /// The local time at which the remote clock read `remote_ns` (0 if it would be
    /// negative).
    pub fn local_of_remote(&self, remote_ns: u64) -> u64 {
        // remote - t_ref = (local - t_ref)(1 + drift) + offset
        let since_ref = (i128::from(remote_ns) - i128::from(self.t_ref_ns)) as f64 - self.offset_ns;
        saturate(i128::from(self.t_ref_ns) + (since_ref / (1.0 + self.drift)).round() as i128)
    }

    /// The drift in ms per minute.
    pub fn drift_ms_per_min(&self) -> f64 {
        self.drift * MS_PER_MIN_PER_RATIO
    }
}

fn saturate(value: i128) -> u64 {
    u64::try_from(value.max(0)).unwrap_or(u64::MAX)
}

/// What a [`ClockEstimator`] concludes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockEstimate {
    /// The fitted clock.
    pub model: ClockModel,
    /// A hard bound on the offset's error at `model.t_ref_ns`, ns (see the module docs).
    pub offset_bound_ns: f64,
    /// The offset's standard deviation from the residuals, ns.
    pub offset_sigma_ns: f64,
    /// The drift's standard deviation from the residuals (ns per ns; 0 when not estimated).
    pub drift_sigma: f64,
    /// A hard bound on the drift's error (ns per ns; 0 when not estimated): the slope is
    /// `Σ vᵢ θ̂ᵢ`, so its error is within `Σ |vᵢ| δᵢ / 2`.
    pub drift_bound: f64,
    /// Whether the drift was estimated (else it is 0).
    pub drift_estimated: bool,
    /// The smallest round trip used, ns.
    pub min_round_trip_ns: u64,
    /// The exchanges used.
    pub used: usize,
}

/// Collects exchanges and fits the remote clock.
#[derive(Debug, Clone)]
pub struct ClockEstimator {
    window_ns: u64,
    exchanges: VecDeque<Exchange>,
}

impl Default for ClockEstimator {
    fn default() -> Self {
        Self::new(DEFAULT_WINDOW_NS)
    }
}

impl ClockEstimator {
    /// An estimator keeping `window_ns` of exchanges.
    pub fn new(window_ns: u64) -> Self {
        Self {
            window_ns,
            exchanges: VecDeque::new(),
        }
    }

    /// Adds an exchange and forgets those older than the window.
    pub fn add(&mut self, exchange: Exchange) {
        self.exchanges.push_back(exchange);
        let newest = exchange.t4_ns;
        while self
            .exchanges
            .front()
            .is_some_and(|e| newest.saturating_sub(e.t4_ns) > self.window_ns)
        {
            self.exchanges.pop_front();
        }
    }

    /// The exchanges in the window.
    pub fn len(&self) -> usize {
        self.exchanges.len()
    }

    /// Whether the window is empty.
    pub fn is_empty(&self) -> bool {
        self.exchanges.is_empty()
    }

    /// The fit, once [`MIN_EXCHANGES`] exchanges are in the window.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        if self.exchanges.len() < MIN_EXCHANGES {
            return None;
        }
        let mut round_trips: Vec<u64> =
            self.exchanges.iter().map(Exchange::round_trip_ns).collect();
        round_trips.sort_unstable();
        // The lower median: with as many slow exchanges as fast ones, only the fast are used.
        let median = round_trips[(round_trips.len() - 1) / 2];
        let used: Vec<&Exchange> = self
            .exchanges
            .iter()
            .filter(|e| e.round_trip_ns() <= median)
            .collect();
        let t_ref_ns = used.iter().map(|e| e.local_midpoint_ns()).max()?;
        let n = used.len() as f64;
        // Times relative to the newest exchange used, in seconds (well conditioned).
        let xs: Vec<f64> = used
            .iter()
            .map(|e| (i128::from(e.local_midpoint_ns()) - i128::from(t_ref_ns)) as f64 * 1e-9)
            .collect();
        let ys: Vec<f64> = used.iter().map(|e| e.offset_ns()).collect();
        let half_round_trips: Vec<f64> = used
            .iter()
            .map(|e| e.round_trip_ns() as f64 / 2.0)
            .collect();
        let x_mean = xs.iter().sum::<f64>() / n;
        let sxx: f64 = xs.iter().map(|x| (x - x_mean).powi(2)).sum();
        let span_ns = (xs.iter().copied().fold(0.0, f64::min).abs() * 1e9) as u64;
        let drift_estimated = span_ns >= DRIFT_MIN_SPAN_NS && used.len() >= 2 * MIN_EXCHANGES;
        // Offset at x = 0 as Σ wᵢ yᵢ, slope (ns per s) as Σ vᵢ yᵢ.
        let (weights, slope_weights): (Vec<f64>, Vec<f64>) = xs
            .iter()
            .map(|x| {
                if drift_estimated {
                    let v = (x - x_mean) / sxx;
                    (1.0 / n - x_mean * v, v)
                } else {
                    (1.0 / n, 0.0)
                }
            })
            .unzip();
        let offset_ns: f64 = weights.iter().zip(&ys).map(|(w, y)| w * y).sum();
        let slope_ns_per_s: f64 = slope_weights.iter().zip(&ys).map(|(v, y)| v * y).sum();
        let offset_bound_ns = weights
            .iter()
            .zip(&half_round_trips)
            .map(|(w, h)| w.abs() * h)
            .sum();
        let drift_bound_ns_per_s: f64 = slope_weights
            .iter()
            .zip(&half_round_trips)
            .map(|(v, h)| v.abs() * h)
            .sum();
        let fitted = |x: f64| offset_ns + slope_ns_per_s * x;
        let dof = if drift_estimated { n - 2.0 } else { n - 1.0 };
        let residual_variance = xs
            .iter()
            .zip(&ys)
            .map(|(x, y)| (y - fitted(*x)).powi(2))
            .sum::<f64>()
            / dof.max(1.0);
        let offset_sigma_ns =
            (residual_variance * weights.iter().map(|w| w * w).sum::<f64>()).sqrt();
        let drift_sigma = if drift_estimated {
            (residual_variance / sxx).sqrt() * 1e-9
        } else {
            0.0
        };
        Some(ClockEstimate {
            model: ClockModel {
                t_ref_ns,
                offset_ns,
                drift: slope_ns_per_s * 1e-9,
            },
            offset_bound_ns,
            offset_sigma_ns,
            drift_sigma,
            drift_bound: drift_bound_ns_per_s * 1e-9,
            drift_estimated,
            min_round_trip_ns: round_trips[0],
            used: used.len(),
        })
    }
}

impl ClockEstimate {
    /// The drift's standard deviation in ms per minute.
    pub fn drift_sigma_ms_per_min(&self) -> f64 {
        self.drift_sigma * MS_PER_MIN_PER_RATIO
    }

    /// The bound on the drift's error in ms per minute.
    pub fn drift_bound_ms_per_min(&self) -> f64 {
        self.drift_bound * MS_PER_MIN_PER_RATIO
    }
}

/// A clock shifted from the host's by an offset and a drift from an anchor time: the
/// clock of a simulated other host, for tests (`POSEBUS_BRIDGE_TEST_CLOCK`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftedClock {
    /// The shift at the anchor, ns.
    pub offset_ns: f64,
    /// The ns gained per host ns.
    pub drift: f64,
    /// The host time the offset refers to.
    pub anchor_ns: u64,
}

impl ShiftedClock {
    /// Reads `offset_ms=<ms>,drift_ms_per_min=<ms/min>[,anchor_ns=<ns>]` (the anchor
    /// defaults to `now_ns`).
    ///
    /// # Errors
    /// What is wrong with the text.
    pub fn parse(text: &str, now_ns: u64) -> Result<Self, String> {
        let mut clock = Self {
            offset_ns: 0.0,
            drift: 0.0,
            anchor_ns: now_ns,
        };
        for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("{part:?} is not key=value"))?;
            let number = |v: &str| {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| format!("{key}: {v:?} is not a number"))
            };
            match key {
                "offset_ms" => clock.offset_ns = number(value)? * 1e6,
                "drift_ms_per_min" => clock.drift = number(value)? / MS_PER_MIN_PER_RATIO,
                "anchor_ns" => {
                    clock.anchor_ns = value
                        .parse()
                        .map_err(|_| format!("anchor_ns: {value:?} is not a time in ns"))?;
                }
                _ => {
                    return Err(format!(
                        "unknown key {key:?} (offset_ms, drift_ms_per_min, anchor_ns)"
                    ));
                }
            }
        }
        Ok(clock)
    }

    /// This clock's reading when the host clock reads `host_ns`.
    pub fn from_host(&self, host_ns: u64) -> u64 {
        ClockModel {
            t_ref_ns: self.anchor_ns,
            offset_ns: self.offset_ns,
            drift: self.drift,
        }
        .remote_of_local(host_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exchanges every 50 ms against a remote clock `model`, with one-way delays `out(i)`
    /// and `back(i)` and 20 us in the replier.
    fn exchanges(
        model: ClockModel,
        count: u64,
        start_ns: u64,
        out: impl Fn(u64) -> u64,
        back: impl Fn(u64) -> u64,
    ) -> Vec<Exchange> {
        (0..count)
            .map(|i| {
                let t1 = start_ns + i * 50_000_000;
                let t2_local = t1 + out(i);
                let t3_local = t2_local + 20_000;
                let t4 = t3_local + back(i);
                Exchange::new(
                    t1,
                    model.remote_of_local(t2_local),
                    model.remote_of_local(t3_local),
                    t4,
                )
                .unwrap()
            })
            .collect()
    }

    const START: u64 = 1_000_000_000_000;

    fn truth() -> ClockModel {
        // 250 ms ahead at START, gaining 2 ms per minute (the thesis' PCs drifted 1-2).
        ClockModel {
            t_ref_ns: START,
            offset_ns: 250e6,
            drift: 2.0 / 60_000.0,
        }
    }

    #[test]
    fn symmetric_delays_give_the_offset_and_the_drift() {
        let mut estimator = ClockEstimator::default();
        for e in exchanges(truth(), 400, START, |_| 100_000, |_| 100_000) {
            estimator.add(e);
        }
        let estimate = estimator.estimate().unwrap();
        let t = estimate.model.t_ref_ns;
        assert!(
            (estimate.model.offset_ns - truth().offset_at(t)).abs() < 2.0,
            "{estimate:?}"
        );
        assert!(
            (estimate.model.drift_ms_per_min() - 2.0).abs() < 1e-6,
            "{estimate:?}"
        );
        assert!(estimate.drift_estimated);
        // Every exchange's round trip is 200 us: the bound is at least half of it.
        assert!(estimate.offset_bound_ns >= 100_000.0 - 1.0, "{estimate:?}");
    }

    #[test]
    fn asymmetric_and_jittered_delays_stay_within_the_bound() {
        // Out 50-450 us, back 30-230 us, varying: the error is never beyond the bound.
        let out = |i: u64| 50_000 + (i * 7919 % 400) * 1000;
        let back = |i: u64| 30_000 + (i * 104_729 % 200) * 1000;
        let mut estimator = ClockEstimator::default();
        for (i, e) in exchanges(truth(), 600, START, out, back)
            .into_iter()
            .enumerate()
        {
            estimator.add(e);
            if let Some(estimate) = estimator.estimate() {
                let error = estimate.model.offset_ns - truth().offset_at(estimate.model.t_ref_ns);
                assert!(
                    error.abs() <= estimate.offset_bound_ns,
                    "exchange {i}: error {error} ns beyond the bound {estimate:?}"
                );
                let drift_error = estimate.model.drift - truth().drift;
                assert!(
                    !estimate.drift_estimated || drift_error.abs() <= estimate.drift_bound,
                    "exchange {i}: drift error {drift_error} beyond the bound {estimate:?}"
                );
            }
        }
        let estimate = estimator.estimate().unwrap();
        assert!(
            (estimate.model.drift_ms_per_min() - 2.0).abs() < 0.1,
            "{estimate:?}"
        );
        // Only the faster half is used (and the exchanges tied with its slowest).
        assert!((300..=320).contains(&estimate.used), "{estimate:?}");
    }

    #[test]
    fn slow_exchanges_are_left_out() {
        // Every other exchange waits 20 ms on the way back (a queue): the fit ignores them.
        let back = |i: u64| {
            if i.is_multiple_of(2) {
                100_000
            } else {
                20_000_000
            }
        };
        let mut estimator = ClockEstimator::default();
        for e in exchanges(truth(), 200, START, |_| 100_000, back) {
            estimator.add(e);
        }
        let estimate = estimator.estimate().unwrap();
        let error = estimate.model.offset_ns - truth().offset_at(estimate.model.t_ref_ns);
        assert!(error.abs() < 1_000.0, "{error} {estimate:?}");
        // 200 us, less the replier's 20 us as the drifting remote clock counts them.
        assert!(
            estimate.min_round_trip_ns.abs_diff(200_000) <= 1,
            "{estimate:?}"
        );
    }

    #[test]
    fn the_drift_waits_for_a_span_and_old_exchanges_leave_the_window() {
        let mut estimator = ClockEstimator::new(10_000_000_000);
        let all = exchanges(truth(), 400, START, |_| 100_000, |_| 100_000);
        for e in &all[..4] {
            estimator.add(*e);
        }
        assert!(estimator.estimate().is_none());
        for e in &all[4..50] {
            estimator.add(*e);
        }
        let early = estimator.estimate().unwrap();
        assert!(!early.drift_estimated);
        assert_eq!(early.model.drift, 0.0);
        for e in &all[50..] {
            estimator.add(*e);
        }
        // 10 s of exchanges every 50 ms.
        assert!(
            (199..=202).contains(&estimator.len()),
            "{}",
            estimator.len()
        );
        assert!(estimator.estimate().unwrap().drift_estimated);
    }

    #[test]
    fn translation_inverts_the_model_and_disordered_exchanges_are_refused() {
        let model = truth();
        for local in [START, START + 7_777_777_777, START - 123_456_789] {
            let remote = model.remote_of_local(local);
            assert!(model.local_of_remote(remote).abs_diff(local) <= 1);
        }
        assert_eq!(ClockModel::IDENTITY.local_of_remote(42), 42);
        assert!(Exchange::new(10, 5, 6, 9).is_none()); // t4 before t1
        assert!(Exchange::new(10, 6, 5, 20).is_none()); // t3 before t2
        assert!(Exchange::new(10, 0, 100, 20).is_none()); // replier longer than the round trip
    }

    #[test]
    fn the_test_clock_parses_and_shifts() {
        let clock = ShiftedClock::parse("offset_ms=250, drift_ms_per_min=2", START).unwrap();
        assert_eq!(clock.from_host(START), START + 250_000_000);
        // A minute later the shift has grown by 2 ms.
        let minute = 60_000_000_000;
        assert_eq!(
            clock.from_host(START + minute),
            START + minute + 252_000_000
        );
        assert!(ShiftedClock::parse("offset=1", START).is_err());
        assert!(ShiftedClock::parse("offset_ms=x", START).is_err());
        assert!(ShiftedClock::parse("offset_ms", START).is_err());
        assert_eq!(
            ShiftedClock::parse("anchor_ns=5", START).unwrap().anchor_ns,
            5
        );
    }
}
