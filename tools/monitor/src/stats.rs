//! Pure statistics of one channel: distributions of durations, inter-arrival intervals,
//! per-bin time series and sequence bookkeeping. No clock, no I/O: every time is a value
//! the caller passes in (nanoseconds of the host's `CLOCK_MONOTONIC`).

use hdrhistogram::Histogram;
use serde::Serialize;

/// The largest duration a [`Distribution`] resolves (1000 s); larger values count as this.
pub const MAX_DURATION_NS: u64 = 1_000_000_000_000;

/// A distribution of durations in nanoseconds (an HDR histogram, 2 significant digits:
/// every value is kept to within 1 %).
#[derive(Debug, Clone)]
pub struct Distribution {
    histogram: Histogram<u64>,
}

impl Default for Distribution {
    fn default() -> Self {
        Self::new()
    }
}

/// Percentiles of a [`Distribution`], in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    /// Number of values.
    pub count: u64,
    /// Smallest value.
    pub min_ms: f64,
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest value.
    pub max_ms: f64,
    /// Mean.
    pub mean_ms: f64,
    /// Standard deviation.
    pub stddev_ms: f64,
}

fn ms(ns: f64) -> f64 {
    ns * 1e-6
}

impl Distribution {
    /// An empty distribution.
    pub fn new() -> Self {
        Self {
            histogram: Histogram::new_with_bounds(1, MAX_DURATION_NS, 2)
                .expect("constant, valid histogram bounds"),
        }
    }

    /// Records one duration (values above [`MAX_DURATION_NS`] count as that).
    pub fn record(&mut self, value_ns: u64) {
        self.histogram.saturating_record(value_ns.max(1));
    }

    /// Number of recorded values.
    pub fn count(&self) -> u64 {
        self.histogram.len()
    }

    /// The value at quantile `q` (0..=1), ns; `None` if empty.
    pub fn quantile_ns(&self, q: f64) -> Option<u64> {
        (self.count() > 0).then(|| self.histogram.value_at_quantile(q))
    }

    /// Percentiles in milliseconds; `None` if empty.
    pub fn percentiles(&self) -> Option<Percentiles> {
        let h = &self.histogram;
        (!h.is_empty()).then(|| Percentiles {
            count: h.len(),
            min_ms: ms(h.min() as f64),
            p50_ms: ms(h.value_at_quantile(0.5) as f64),
            p90_ms: ms(h.value_at_quantile(0.9) as f64),
            p99_ms: ms(h.value_at_quantile(0.99) as f64),
            max_ms: ms(h.max() as f64),
            mean_ms: ms(h.mean()),
            stddev_ms: ms(h.stdev()),
        })
    }

    /// `(value_ns, count)` of every recorded bucket, smallest first (for histogram plots).
    pub fn buckets(&self) -> Vec<(u64, u64)> {
        self.histogram
            .iter_recorded()
            .map(|v| (v.value_iterated_to(), v.count_at_value()))
            .collect()
    }
}

/// Inter-arrival intervals of a stream: the differences of consecutive time stamps.
#[derive(Debug, Clone, Default)]
pub struct Intervals {
    last_ns: Option<u64>,
    /// The intervals seen.
    pub distribution: Distribution,
}

impl Intervals {
    /// Adds the time stamp of the next sample; a stamp not after the previous one (a
    /// publisher restart, a repeated stamp) records no interval.
    pub fn push(&mut self, t_ns: u64) {
        if let Some(last) = self.last_ns
            && t_ns > last
        {
            self.distribution.record(t_ns - last);
        }
        self.last_ns = Some(t_ns);
    }

    /// Forgets the previous stamp (after a publisher restart).
    pub fn restart(&mut self) {
        self.last_ns = None;
    }
}

/// The rate of a stream over the span of its samples: `(samples - 1) / (last - first)`,
/// Hz; `None` with fewer than two samples or no span.
pub fn rate_hz(samples: u64, first_ns: u64, last_ns: u64) -> Option<f64> {
    (samples >= 2 && last_ns > first_ns)
        .then(|| (samples - 1) as f64 / ((last_ns - first_ns) as f64 * 1e-9))
}

/// Frames missing between two consecutive device frame counters (0 when consecutive;
/// a counter that did not advance or went backwards is a restart or a repeat, not a gap).
pub fn frame_gap(previous: u64, next: u64) -> u64 {
    next.saturating_sub(previous).saturating_sub(1)
}

/// One bin of a channel's time series.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeBin {
    /// Start of the bin, seconds since the monitor started.
    pub t_s: f64,
    /// Samples received in the bin.
    pub samples: u64,
    /// Samples per second in the bin.
    pub rate_hz: f64,
    /// Median of the channel's main latency in the bin, ms (`None`: no samples).
    pub latency_p50_ms: Option<f64>,
    /// 99th percentile of the main latency, ms.
    pub latency_p99_ms: Option<f64>,
    /// Largest main latency, ms.
    pub latency_max_ms: Option<f64>,
}

/// The value at quantile `q` of `sorted` (nearest rank), `None` if empty.
pub fn nearest_rank(sorted: &[u64], q: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (q.clamp(0.0, 1.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

/// A time series in fixed bins: samples and a latency per bin.
#[derive(Debug, Clone)]
pub struct Timeline {
    origin_ns: u64,
    bin_ns: u64,
    current_bin: u64,
    samples: u64,
    latencies: Vec<u64>,
    /// The closed bins.
    pub bins: Vec<TimeBin>,
}

impl Timeline {
    /// A timeline with bins of `bin_ns` starting at `origin_ns`.
    pub fn new(origin_ns: u64, bin_ns: u64) -> Self {
        Self {
            origin_ns,
            bin_ns: bin_ns.max(1),
            current_bin: 0,
            samples: 0,
            latencies: Vec::new(),
            bins: Vec::new(),
        }
    }

    fn bin_of(&self, t_ns: u64) -> u64 {
        t_ns.saturating_sub(self.origin_ns) / self.bin_ns
    }

    /// Closes every bin that ends before `now_ns` (empty bins included).
    pub fn advance(&mut self, now_ns: u64) {
        let bin = self.bin_of(now_ns);
        while self.current_bin < bin {
            self.close();
        }
    }

    fn close(&mut self) {
        self.latencies.sort_unstable();
        let to_ms = |v: Option<u64>| v.map(|v| v as f64 * 1e-6);
        self.bins.push(TimeBin {
            t_s: (self.current_bin * self.bin_ns) as f64 * 1e-9,
            samples: self.samples,
            rate_hz: self.samples as f64 / (self.bin_ns as f64 * 1e-9),
            latency_p50_ms: to_ms(nearest_rank(&self.latencies, 0.5)),
            latency_p99_ms: to_ms(nearest_rank(&self.latencies, 0.99)),
            latency_max_ms: to_ms(self.latencies.last().copied()),
        });
        self.samples = 0;
        self.latencies.clear();
        self.current_bin += 1;
    }

    /// Counts a sample received at `t_ns` with latency `latency_ns` (if the channel has one).
    pub fn push(&mut self, t_ns: u64, latency_ns: Option<u64>) {
        self.advance(t_ns);
        self.samples += 1;
        if let Some(l) = latency_ns {
            self.latencies.push(l);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_uniform_distribution_are_within_one_percent() {
        let mut d = Distribution::new();
        for us in 1..=1000u64 {
            d.record(us * 1_000);
        }
        let p = d.percentiles().unwrap();
        assert_eq!(p.count, 1000);
        assert!((p.p50_ms - 0.5).abs() < 0.5 * 0.01, "{p:?}");
        assert!((p.p99_ms - 0.99).abs() < 0.99 * 0.01, "{p:?}");
        assert!((p.max_ms - 1.0).abs() < 0.01, "{p:?}");
        assert!((p.mean_ms - 0.5005).abs() < 0.01, "{p:?}");
        assert!(Distribution::new().percentiles().is_none());
        let total: u64 = d.buckets().iter().map(|(_, c)| c).sum();
        assert_eq!(total, 1000);
    }

    #[test]
    fn intervals_skip_restarts_and_repeats() {
        let mut i = Intervals::default();
        for t in [100, 200, 300, 300, 250, 450] {
            i.push(t);
        }
        // 100, 100, then a repeat and a step back (none), then 200.
        assert_eq!(i.distribution.count(), 3);
        assert_eq!(i.distribution.quantile_ns(1.0), Some(200));
    }

    #[test]
    fn rate_counts_intervals_over_the_span() {
        assert_eq!(rate_hz(61, 0, 1_000_000_000), Some(60.0));
        assert_eq!(rate_hz(1, 0, 1_000_000_000), None);
        assert_eq!(rate_hz(5, 10, 10), None);
    }

    #[test]
    fn frame_gaps_count_missing_frames_only() {
        assert_eq!(frame_gap(10, 11), 0);
        assert_eq!(frame_gap(10, 14), 3);
        assert_eq!(frame_gap(10, 10), 0);
        assert_eq!(frame_gap(10, 2), 0);
    }

    #[test]
    fn timeline_bins_count_samples_and_close_empty_bins() {
        let s = 1_000_000_000;
        let mut t = Timeline::new(10 * s, s);
        for k in 0..10 {
            t.push(10 * s + k * 100_000_000, Some((k + 1) * 1_000_000));
        }
        // Nothing in the second bin, one sample in the third.
        t.push(12 * s + 5, None);
        t.advance(13 * s);
        assert_eq!(t.bins.len(), 3);
        assert_eq!(t.bins[0].samples, 10);
        assert_eq!(t.bins[0].rate_hz, 10.0);
        assert_eq!(t.bins[0].latency_p50_ms, Some(5.0));
        assert_eq!(t.bins[0].latency_max_ms, Some(10.0));
        assert_eq!(t.bins[1].samples, 0);
        assert_eq!(t.bins[1].latency_p50_ms, None);
        assert_eq!(t.bins[2].samples, 1);
        assert_eq!(t.bins[2].t_s, 2.0);
    }

    #[test]
    fn nearest_rank_picks_the_ranked_value() {
        let v = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10];
        assert_eq!(nearest_rank(&v, 0.5), Some(5));
        assert_eq!(nearest_rank(&v, 0.99), Some(10));
        assert_eq!(nearest_rank(&v, 0.0), Some(1));
        assert_eq!(nearest_rank(&[], 0.5), None);
    }
}
