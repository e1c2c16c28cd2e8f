//! When to poll: so that each poll reaches the device just after its next frame exists.
//!
//! A poll that arrives too early returns the frame already fetched and costs a whole reply
//! on the line (14 ms for three tools with marker positions at 230400 baud, most of a
//! 60 Hz period), so aiming early loses frames; aiming late adds latency. Every poll says
//! on which side of the frame's start it arrived: a new frame means the frame existed when
//! the command arrived (an upper bound on its start), a repeated frame means the next one
//! did not exist yet (a lower bound). `PollPhase` keeps recent bounds, each moved to the
//! frame being aimed at with the frame period, and aims at the tightest upper bound,
//! probing a little earlier only while the bounds are far apart. Bounds age out, so the
//! aim follows the device clock's drift against the host's.

use std::collections::VecDeque;

/// Upper bounds kept (frames): recent enough to follow drift, enough to ignore one late
/// wake-up of the host.
const UPPER_WINDOW: u64 = 128;
/// Lower bounds kept (frames): repeats are rare once the phase is found, so they are kept
/// longer (8.5 s at 60 Hz: a device clock 100 ppm off moves its frames 0.9 ms meanwhile).
const LOWER_WINDOW: u64 = 512;

/// The phase of a device's frames as seen by the polls.
#[derive(Debug, Clone)]
pub struct PollPhase {
    /// (frame, host time the poll reached the device): frame existed then.
    upper: VecDeque<(u64, u64)>,
    /// (frame, time): the frame after `frame` did not exist yet.
    lower: VecDeque<(u64, u64)>,
    /// How much earlier than the tightest upper bound to probe, ns.
    probe_ns: f64,
    /// The device's nominal frame period, ns.
    period_ns: f64,
}

impl PollPhase {
    /// A phase tracker for frames `period_ns` apart that probes `probe_ns` early while the
    /// bounds are loose.
    pub fn new(period_ns: f64, probe_ns: f64) -> Self {
        Self {
            upper: VecDeque::with_capacity(UPPER_WINDOW as usize + 1),
            lower: VecDeque::with_capacity(LOWER_WINDOW as usize + 1),
            probe_ns,
            period_ns,
        }
    }

    /// A poll that reached the device at `arrived_ns` returned `frame` for the first time.
    pub fn fetched(&mut self, frame: u64, arrived_ns: u64) {
        push(&mut self.upper, frame, arrived_ns, UPPER_WINDOW);
        self.lower
            .retain(|(f, _)| frame.saturating_sub(*f) < LOWER_WINDOW);
    }

    /// A poll that reached the device at `arrived_ns` returned `frame` again.
    pub fn repeated(&mut self, frame: u64, arrived_ns: u64) {
        push(&mut self.lower, frame, arrived_ns, LOWER_WINDOW);
        // Frame + 1 did not exist at `arrived_ns`: an upper bound that says it did was
        // moved forward with a period shorter than the device's (its clock runs slow
        // against the host's). Without this, the aim would stay on it, and every poll
        // would repeat, until it aged out of the window.
        let period_ns = self.period_ns;
        self.upper.retain(|&(f, t)| {
            t as f64 + (frame + 1 - f.min(frame + 1)) as f64 * period_ns > arrived_ns as f64
        });
    }

    /// Forgets everything (a new session, a restarted frame counter).
    pub fn reset(&mut self) {
        self.upper.clear();
        self.lower.clear();
    }

    /// When a poll should reach the device to fetch `frame`; `None` before any frame was
    /// fetched (or after a repeat contradicted every bound).
    pub fn aim(&self, frame: u64) -> Option<f64> {
        let period_ns = self.period_ns;
        let at =
            |(f, t): (u64, u64), target: u64| t as f64 + (target as f64 - f as f64) * period_ns;
        let upper = self
            .upper
            .iter()
            .map(|&b| at(b, frame))
            .fold(f64::INFINITY, f64::min);
        if !upper.is_finite() {
            return None;
        }
        // A repeat of frame f bounds the start of frame f + 1 from below.
        let lower = self
            .lower
            .iter()
            .map(|&(f, t)| at((f + 1, t), frame))
            .fold(f64::NEG_INFINITY, f64::max);
        if upper - lower <= 2.0 * self.probe_ns {
            // The start is pinned down: aim at the known upper bound.
            Some(upper)
        } else {
            Some(upper - self.probe_ns)
        }
    }
}

fn push(bounds: &mut VecDeque<(u64, u64)>, frame: u64, t_ns: u64, window: u64) {
    bounds.push_back((frame, t_ns));
    while bounds
        .front()
        .is_some_and(|(f, _)| frame.saturating_sub(*f) >= window)
    {
        bounds.pop_front();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: f64 = 16_666_667.0;

    /// A device whose frame k starts at `phase + k * period * (1 + drift)`, polled as
    /// `PollPhase` aims (with some late wake-ups): counts repeats and how late each fetch
    /// was.
    fn simulate(phase_ns: f64, drift: f64, frames: u64) -> (u64, f64) {
        let device_period = PERIOD * (1.0 + drift);
        let mut pacing = PollPhase::new(PERIOD, 250_000.0);
        let mut repeats = 0;
        let mut worst_late: f64 = 0.0;
        let mut arrive = phase_ns + 5e6;
        let mut fetched = 0u64;
        let mut next = 0u64;
        while fetched < frames {
            let current = ((arrive - phase_ns) / device_period).floor() as u64;
            if current < next {
                repeats += 1;
                pacing.repeated(current, arrive as u64);
                arrive += 1e6;
                continue;
            }
            pacing.fetched(current, arrive as u64);
            if fetched > 200 {
                worst_late = worst_late.max(arrive - (phase_ns + current as f64 * device_period));
            }
            fetched += 1;
            next = current + 1;
            // Every 7th wake-up is 80 us late, as a host's are.
            let late = if fetched.is_multiple_of(7) {
                80_000.0
            } else {
                0.0
            };
            arrive = pacing.aim(next).unwrap_or(arrive + 1e6) + late;
        }
        (repeats, worst_late)
    }

    #[test]
    fn the_aim_converges_on_the_frame_start_with_few_repeats() {
        // Device clocks 100 ppm slow or fast against the host's, and exact. A slow one
        // costs a repeat every second or so (its bounds, moved on with the nominal period,
        // come out early until a repeat contradicts them): 62 in 3000 frames here.
        for drift in [-100e-6, 0.0, 100e-6] {
            for phase in [0.0, 3e6, 11.5e6] {
                let (repeats, worst_late) = simulate(phase, drift, 3000);
                assert!(
                    repeats <= 80,
                    "phase {phase}, drift {drift}: {repeats} repeats"
                );
                assert!(
                    worst_late < 1.2e6,
                    "phase {phase}, drift {drift}: fetched {worst_late} ns late"
                );
            }
        }
    }

    #[test]
    fn nothing_to_aim_at_before_the_first_frame() {
        let mut pacing = PollPhase::new(PERIOD, 250_000.0);
        assert_eq!(pacing.aim(1), None);
        pacing.fetched(10, 1_000_000_000);
        assert_eq!(pacing.aim(11), Some(1_000_000_000.0 + PERIOD - 250_000.0));
        pacing.reset();
        assert_eq!(pacing.aim(11), None);
    }
}
