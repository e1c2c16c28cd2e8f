//! A fixed-rate loop on absolute deadlines with an explicit overrun policy.
//!
//! Deadlines lie on a fixed grid `first + k * period`. The loop sleeps until the next one
//! with `clock_nanosleep(TIMER_ABSTIME)`. When it wakes up after one or more later deadlines
//! have already passed (an overrun, or the hypervisor stalled the vCPU), it runs one tick for
//! the newest deadline that has passed and counts the earlier ones as skipped: it never
//! runs a burst of catch-up ticks and never produces two outputs with one stamp.

use core::sync::atomic::{AtomicBool, Ordering};

use posebus_shm_schema::clock;

/// One tick of a [`DeadlineLoop`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Index of the period on the grid since the first deadline (strictly increasing).
    pub index: u64,
    /// The deadline this tick stands for: its time stamp.
    pub deadline_ns: u64,
    /// The deadline the loop slept until (earlier than `deadline_ns` when periods were
    /// skipped).
    pub due_ns: u64,
    /// When the loop woke up (at or after the deadline).
    pub woke_ns: u64,
    /// Periods skipped right before this tick.
    pub skipped: u64,
}

impl Tick {
    /// How late the loop woke up: `woke_ns - due_ns`, the same measure as `cyclictest`'s
    /// latency (it includes the skipped periods).
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.due_ns)
    }
}

/// A fixed-rate loop on absolute deadlines (see the module documentation).
///
/// ```
/// use posebus_rt::DeadlineLoop;
/// let mut lp = DeadlineLoop::new(1_000_000, 10_000_000); // 1 kHz from t = 10 ms
/// let t = lp.tick_at(10_000_050);
/// assert_eq!((t.index, t.deadline_ns, t.skipped), (0, 10_000_000, 0));
/// let t = lp.tick_at(13_500_000); // woke 2.5 periods late: deadlines 11 and 12 ms skipped
/// assert_eq!((t.index, t.deadline_ns, t.skipped), (3, 13_000_000, 2));
/// assert_eq!(t.lateness_ns(), 2_500_000);
/// assert_eq!(lp.skipped_periods(), 2);
/// ```
#[derive(Debug, Clone)]
pub struct DeadlineLoop {
    period_ns: u64,
    first_deadline_ns: u64,
    next_deadline_ns: u64,
    ticks: u64,
    skipped_periods: u64,
}

impl DeadlineLoop {
    /// A loop with the given period whose first deadline is `first_deadline_ns`.
    ///
    /// # Panics
    /// If `period_ns` is zero (a configuration error caught before any loop is built).
    pub fn new(period_ns: u64, first_deadline_ns: u64) -> Self {
        assert!(period_ns > 0, "a deadline loop needs a positive period");
        Self {
            period_ns,
            first_deadline_ns,
            next_deadline_ns: first_deadline_ns,
            ticks: 0,
            skipped_periods: 0,
        }
    }

    /// A loop whose first deadline is one period from now, aligned to the period grid
    /// (multiples of the period on `CLOCK_MONOTONIC`, so loops of one host share a grid).
    pub fn starting_now(period_ns: u64) -> Self {
        Self::starting_now_with_phase(period_ns, 0)
    }

    /// Like [`starting_now`](Self::starting_now), with every deadline `phase_ns` after the
    /// grid: a consumer running `phase_ns` behind the fusion engine's ticks reads each pose
    /// right after it is published instead of just before.
    pub fn starting_now_with_phase(period_ns: u64, phase_ns: u64) -> Self {
        let now = clock::now_ns();
        Self::new(
            period_ns,
            (now / period_ns + 1) * period_ns + phase_ns % period_ns,
        )
    }

    /// The loop period.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The first deadline.
    pub fn first_deadline_ns(&self) -> u64 {
        self.first_deadline_ns
    }

    /// The deadline the next [`wait`](Self::wait) sleeps until.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_deadline_ns
    }

    /// Ticks returned so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Periods skipped so far.
    pub fn skipped_periods(&self) -> u64 {
        self.skipped_periods
    }

    /// Sleeps until the next deadline and returns its tick, or `None` once `stop` is set
    /// (checked before sleeping and when a signal interrupts the sleep).
    pub fn wait(&mut self, stop: &AtomicBool) -> Option<Tick> {
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        clock::sleep_until_ns(self.next_deadline_ns, || stop.load(Ordering::Relaxed)).ok()?;
        Some(self.tick_at(clock::now_ns()))
    }

    /// The bookkeeping of [`wait`](Self::wait) for a wake-up at `woke_ns`, without sleeping:
    /// picks the newest deadline that has passed, counts skipped ones, advances the grid.
    pub fn tick_at(&mut self, woke_ns: u64) -> Tick {
        let due = self.next_deadline_ns;
        let skipped = woke_ns.saturating_sub(due) / self.period_ns;
        let deadline_ns = due + skipped * self.period_ns;
        self.next_deadline_ns = deadline_ns + self.period_ns;
        self.ticks += 1;
        self.skipped_periods += skipped;
        Tick {
            index: (deadline_ns - self.first_deadline_ns) / self.period_ns,
            deadline_ns,
            due_ns: due,
            woke_ns: woke_ns.max(deadline_ns),
            skipped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_period_is_either_ticked_or_skipped() {
        let mut lp = DeadlineLoop::new(1_000, 0);
        let mut wake = 0;
        let mut last_index = None;
        for step in 0..10_000u64 {
            // Irregular wake-ups: mostly on time, sometimes several periods late.
            wake = wake.max(lp.next_deadline_ns()) + (step * 7919 % 13) * 300;
            let tick = lp.tick_at(wake);
            assert!(tick.deadline_ns <= wake);
            assert!(
                wake - tick.deadline_ns < 1_000,
                "runs the newest due deadline"
            );
            if let Some(last) = last_index {
                assert_eq!(
                    tick.index,
                    last + 1 + tick.skipped,
                    "no deadline lost or repeated"
                );
            }
            last_index = Some(tick.index);
        }
        assert_eq!(lp.ticks() + lp.skipped_periods(), last_index.unwrap() + 1);
    }

    #[test]
    fn a_real_loop_keeps_its_rate() {
        let stop = AtomicBool::new(false);
        let mut lp = DeadlineLoop::starting_now(1_000_000);
        let start = lp.next_deadline_ns();
        let mut last = None;
        for _ in 0..200 {
            let tick = lp.wait(&stop).unwrap();
            assert!(tick.woke_ns >= tick.deadline_ns);
            if let Some(prev) = last {
                assert!(tick.index > prev);
            }
            last = Some(tick.index);
        }
        let elapsed = lp.next_deadline_ns() - start;
        assert_eq!(elapsed / 1_000_000, lp.ticks() + lp.skipped_periods());
    }

    #[test]
    fn wait_returns_none_once_stopped() {
        let stop = AtomicBool::new(true);
        assert!(DeadlineLoop::starting_now(1_000_000).wait(&stop).is_none());
    }
}
