//! The fusion loop's figures over the monitor's window, from the engine's own statistics
//! (`posebus/engine/stats`): wake-up lateness and compute time per tick (its cumulative
//! histograms, differenced between the first and the newest sample of the window), overruns
//! and skipped periods. Pure: statistics samples in, figures out.

use posebus_shm_schema::{EngineStats, LatencyHistogram, rt_flags};
use serde::Serialize;

/// Percentiles of one of the engine's histograms, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HistogramSummary {
    /// Ticks counted.
    pub count: u64,
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Upper bound of the largest bucket holding a value.
    pub max_ms: f64,
}

/// Percentiles of `h`, `None` when empty.
pub fn summarize(h: &LatencyHistogram) -> Option<HistogramSummary> {
    let q = |q: f64| h.quantile(q).map(|v| v as f64 * 1e-6);
    Some(HistogramSummary {
        count: h.total(),
        p50_ms: q(0.5)?,
        p90_ms: q(0.9)?,
        p99_ms: q(0.99)?,
        max_ms: h.max_bound()? as f64 * 1e-6,
    })
}

/// One statistics sample on the fusion time plot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FusionPoint {
    /// Seconds since the monitor started (receive time).
    pub t_s: f64,
    /// Median wake-up lateness since the previous sample, ms.
    pub lateness_p50_ms: Option<f64>,
    /// Largest bucket of the lateness since the previous sample, ms.
    pub lateness_max_ms: Option<f64>,
    /// Median compute time since the previous sample, ms.
    pub compute_p50_ms: Option<f64>,
    /// Largest bucket of the compute time since the previous sample, ms.
    pub compute_max_ms: Option<f64>,
    /// Ticks since the previous sample.
    pub ticks: u64,
    /// Periods skipped since the previous sample.
    pub skipped_periods: u64,
    /// Overruns since the previous sample.
    pub overruns: u64,
}

/// The fusion loop's figures over the window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FusionSummary {
    /// Statistics samples received.
    pub stats_samples: u64,
    /// The window the figures cover (between the first and newest statistics sample), s;
    /// 0 with one sample (the figures are then since the engine started).
    pub window_s: f64,
    /// The loop period, ms.
    pub period_ms: f64,
    /// Ticks run in the window.
    pub ticks: u64,
    /// Periods skipped in the window.
    pub skipped_periods: u64,
    /// `skipped / (ticks + skipped)`.
    pub skipped_share: f64,
    /// Ticks whose work ended after the next deadline, in the window.
    pub overruns: u64,
    /// Wake-up lateness (wake-up minus deadline) of the window's ticks.
    pub lateness: Option<HistogramSummary>,
    /// Compute time (drain, fuse, publish) of the window's ticks.
    pub compute: Option<HistogramSummary>,
    /// Largest lateness since the engine started, ms.
    pub lateness_max_since_start_ms: f64,
    /// Largest compute time since the engine started, ms.
    pub compute_max_since_start_ms: f64,
    /// Poses published in the window (all tools).
    pub poses_published: u64,
    /// Times the engine restarted during the window (the window restarts with it).
    pub engine_restarts: u64,
    /// The real-time setup: pinned, fifo, memory_locked, input_driven.
    pub realtime: Vec<&'static str>,
    /// CPU the loop is pinned to (-1: not pinned).
    pub cpu: i32,
    /// `SCHED_FIFO` priority (0: not real-time).
    pub priority: i32,
    /// The engine's per-input counters at the newest sample (cumulative).
    pub inputs: Vec<InputSummary>,
}

/// The engine's counters of one input.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InputSummary {
    /// The input's service.
    pub service: String,
    /// Accepted samples.
    pub received: u64,
    /// Rejected samples.
    pub rejected: u64,
    /// Samples lost (sequence gaps).
    pub lost: u64,
    /// Publisher restarts.
    pub restarts: u64,
    /// Samples older than what was already fused.
    pub out_of_order: u64,
}

/// Accumulates the engine's statistics samples.
#[derive(Debug, Clone)]
pub struct FusionWindow {
    first: Option<Box<EngineStats>>,
    previous: Option<Box<EngineStats>>,
    samples: u64,
    engine_restarts: u64,
    /// One point per statistics sample (after the first).
    pub timeline: Vec<FusionPoint>,
    /// The window's lateness histogram (for the plot).
    pub lateness: LatencyHistogram,
    /// The window's compute histogram (for the plot).
    pub compute: LatencyHistogram,
}

impl Default for FusionWindow {
    fn default() -> Self {
        Self {
            first: None,
            previous: None,
            samples: 0,
            engine_restarts: 0,
            timeline: Vec::new(),
            lateness: LatencyHistogram::EMPTY,
            compute: LatencyHistogram::EMPTY,
        }
    }
}

impl FusionWindow {
    /// Adds a statistics sample received `t_s` seconds after the monitor started.
    pub fn push(&mut self, s: Box<EngineStats>, t_s: f64) {
        self.samples += 1;
        let restarted = self
            .previous
            .as_ref()
            .is_some_and(|p| p.t_start_ns != s.t_start_ns || s.ticks < p.ticks);
        if restarted {
            self.engine_restarts += 1;
            self.first = None;
            self.previous = None;
        }
        if let Some(p) = &self.previous {
            let late = s.lateness.since(&p.lateness);
            let compute = s.compute.since(&p.compute);
            let ms = |v: Option<u64>| v.map(|v| v as f64 * 1e-6);
            self.timeline.push(FusionPoint {
                t_s,
                lateness_p50_ms: ms(late.quantile(0.5)),
                lateness_max_ms: ms(late.max_bound()),
                compute_p50_ms: ms(compute.quantile(0.5)),
                compute_max_ms: ms(compute.max_bound()),
                ticks: s.ticks.saturating_sub(p.ticks),
                skipped_periods: s.skipped_periods.saturating_sub(p.skipped_periods),
                overruns: s.overruns.saturating_sub(p.overruns),
            });
        }
        let first = self.first.get_or_insert_with(|| s.clone());
        if self.samples > 1 && first.seq != s.seq {
            self.lateness = s.lateness.since(&first.lateness);
            self.compute = s.compute.since(&first.compute);
        } else {
            self.lateness = s.lateness;
            self.compute = s.compute;
        }
        self.previous = Some(s);
    }

    /// The figures, `None` before the first statistics sample.
    pub fn summary(&self) -> Option<FusionSummary> {
        let last = self.previous.as_ref()?;
        let first = self.first.as_ref()?;
        let windowed = first.seq != last.seq;
        let delta = |f: fn(&EngineStats) -> u64| {
            if windowed {
                f(last).saturating_sub(f(first))
            } else {
                f(last)
            }
        };
        let ticks = delta(|s| s.ticks);
        let skipped = delta(|s| s.skipped_periods);
        let flags = [
            (rt_flags::PINNED, "pinned"),
            (rt_flags::FIFO, "fifo"),
            (rt_flags::MEMORY_LOCKED, "memory_locked"),
            (rt_flags::INPUT_DRIVEN, "input_driven"),
        ];
        Some(FusionSummary {
            stats_samples: self.samples,
            window_s: if windowed {
                last.t_publish_ns.saturating_sub(first.t_publish_ns) as f64 * 1e-9
            } else {
                0.0
            },
            period_ms: last.period_ns as f64 * 1e-6,
            ticks,
            skipped_periods: skipped,
            skipped_share: skipped as f64 / (ticks + skipped).max(1) as f64,
            overruns: delta(|s| s.overruns),
            lateness: summarize(&self.lateness),
            compute: summarize(&self.compute),
            lateness_max_since_start_ms: last.lateness_max_ns as f64 * 1e-6,
            compute_max_since_start_ms: last.compute_max_ns as f64 * 1e-6,
            poses_published: delta(|s| s.poses_published),
            engine_restarts: self.engine_restarts,
            realtime: flags
                .iter()
                .filter(|(bit, _)| last.rt_flags & bit != 0)
                .map(|(_, name)| *name)
                .collect(),
            cpu: last.cpu,
            priority: last.priority,
            inputs: last
                .inputs()
                .iter()
                .map(|i| InputSummary {
                    service: i.service.as_str().unwrap_or("?").to_string(),
                    received: i.received,
                    rejected: i.rejected,
                    lost: i.lost,
                    restarts: i.restarts,
                    out_of_order: i.out_of_order,
                })
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(seq: u64, ticks: u64, skipped: u64, lateness_us: &[u64]) -> Box<EngineStats> {
        let mut s = Box::new(EngineStats::EMPTY);
        s.seq = seq;
        s.t_start_ns = 1;
        s.t_publish_ns = 1_000_000_000 + seq * 100_000_000;
        s.period_ns = 1_000_000;
        s.ticks = ticks;
        s.skipped_periods = skipped;
        s.overruns = skipped / 2;
        for us in lateness_us {
            s.lateness.record(us * 1_000);
            s.compute.record(20_000);
        }
        s.rt_flags = rt_flags::FIFO | rt_flags::PINNED;
        s
    }

    #[test]
    fn the_window_is_the_difference_of_the_first_and_newest_sample() {
        let mut w = FusionWindow::default();
        assert!(w.summary().is_none());
        // Before the window: 100 ticks with 10 ms lateness (a stall at start-up).
        w.push(stats(0, 100, 4, &[10_000; 100]), 0.0);
        let mut later = stats(1, 300, 10, &[10_000; 100]);
        for _ in 0..200 {
            later.lateness.record(50_000);
        }
        w.push(later, 0.1);
        let s = w.summary().unwrap();
        assert_eq!(s.ticks, 200);
        assert_eq!(s.skipped_periods, 6);
        assert_eq!(s.overruns, 3);
        let lateness = s.lateness.unwrap();
        assert_eq!(lateness.count, 200);
        assert!((lateness.p50_ms - 0.05).abs() < 0.003, "{lateness:?}");
        assert!((s.window_s - 0.1).abs() < 1e-9);
        assert_eq!(s.realtime, ["pinned", "fifo"]);
        assert_eq!(w.timeline.len(), 1);
        assert_eq!(w.timeline[0].ticks, 200);
    }

    #[test]
    fn an_engine_restart_restarts_the_window() {
        let mut w = FusionWindow::default();
        w.push(stats(0, 1000, 0, &[10]), 0.0);
        w.push(stats(1, 2000, 0, &[10]), 0.1);
        let mut restarted = stats(0, 50, 0, &[30]);
        restarted.t_start_ns = 99;
        w.push(restarted, 0.2);
        let s = w.summary().unwrap();
        assert_eq!(s.engine_restarts, 1);
        assert_eq!(s.ticks, 50);
        assert_eq!(s.window_s, 0.0);
    }
}
