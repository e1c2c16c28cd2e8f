//! The input-driven (deterministic) tick schedule: ticks follow the measurement stamps, not
//! the wall clock.
//!
//! The ticks lie on the same grid as the live loop's (multiples of the period), starting at
//! the first grid time at or after the oldest first measurement. Tick `t` runs once every
//! input that takes part has delivered a frame measured after `t` (so every measurement
//! taken at or before `t` is queued) or has finished; when every input has finished, the
//! remaining ticks run up to the first grid time at or after the newest measurement.
//!
//! Which measurements a tick fuses then depends only on the stamps, never on when the
//! frames arrived: the live process fed by a replay and an offline run over the file give
//! the same ticks with the same inputs. For that, a frame measured before an earlier frame
//! of the same input is dropped (counted as out of order) in this mode: it could otherwise
//! be fused or not depending on timing. Allocation-free after [`InputClock::new`].

#[derive(Debug, Clone, Copy, Default)]
struct Progress {
    /// A publisher is connected (live) / the recording has frames of this input (offline).
    active: bool,
    seen: bool,
    finished: bool,
    first_ns: u64,
    last_ns: u64,
}

/// The schedule (see the module documentation).
#[derive(Debug, Clone)]
pub struct InputClock {
    period_ns: u64,
    inputs: Vec<Progress>,
    next_tick_ns: Option<u64>,
    newest_ns: u64,
}

impl InputClock {
    /// A schedule of period `period_ns` over `inputs` inputs.
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn new(period_ns: u64, inputs: usize) -> Self {
        assert!(period_ns > 0, "the period must be positive");
        Self {
            period_ns,
            inputs: vec![Progress::default(); inputs],
            next_tick_ns: None,
            newest_ns: 0,
        }
    }

    /// Says whether input `input` has a source now (a publisher, or frames in a file). An
    /// input with a source that has not delivered a frame holds the ticks back.
    pub fn set_active(&mut self, input: usize, active: bool) {
        self.inputs[input].active = active;
    }

    /// Records a frame of `input` measured at `t_meas_ns`. Returns `false` if the frame is
    /// older than an earlier frame of the input: it must be dropped.
    pub fn observe(&mut self, input: usize, t_meas_ns: u64) -> bool {
        let p = &mut self.inputs[input];
        if p.seen && t_meas_ns < p.last_ns {
            return false;
        }
        if !p.seen {
            p.seen = true;
            p.first_ns = t_meas_ns;
        }
        p.last_ns = t_meas_ns;
        self.newest_ns = self.newest_ns.max(t_meas_ns);
        true
    }

    /// Whether `input` has delivered a frame.
    pub fn seen(&self, input: usize) -> bool {
        self.inputs[input].seen
    }

    /// Input `input` will deliver nothing more.
    pub fn finish(&mut self, input: usize) {
        self.inputs[input].finished = true;
    }

    fn round_up(&self, t_ns: u64) -> u64 {
        t_ns.div_ceil(self.period_ns) * self.period_ns
    }

    fn waiting(p: &Progress) -> bool {
        (p.active || p.seen) && !p.finished
    }

    /// The next tick that may run now, if any (and advances past it).
    pub fn next_tick(&mut self) -> Option<u64> {
        let t = match self.next_tick_ns {
            Some(t) => t,
            None => {
                // The first tick needs the first frame of every input that takes part.
                if self.inputs.iter().any(|p| Self::waiting(p) && !p.seen) {
                    return None;
                }
                let first = self
                    .inputs
                    .iter()
                    .filter(|p| p.seen)
                    .map(|p| p.first_ns)
                    .min()?;
                let t = self.round_up(first);
                self.next_tick_ns = Some(t);
                t
            }
        };
        let ready = if self.inputs.iter().any(Self::waiting) {
            self.inputs
                .iter()
                .all(|p| !Self::waiting(p) || p.last_ns > t)
        } else {
            t <= self.round_up(self.newest_ns)
        };
        if !ready {
            return None;
        }
        self.next_tick_ns = Some(t + self.period_ns);
        Some(t)
    }

    /// Whether every input that took part has finished and every tick has run.
    pub fn done(&self) -> bool {
        self.next_tick_ns
            .is_some_and(|t| t > self.round_up(self.newest_ns))
            && !self.inputs.iter().any(Self::waiting)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tick_waits_for_every_active_input_to_pass_it() {
        let mut clock = InputClock::new(10, 2);
        clock.set_active(0, true);
        clock.set_active(1, true);
        assert!(clock.observe(0, 25));
        assert_eq!(clock.next_tick(), None, "input 1 has not started");
        assert!(clock.observe(1, 12));
        // First tick: the grid time at or after the oldest first frame (12 -> 20).
        assert_eq!(clock.next_tick(), None, "input 1 has not passed 20");
        assert!(clock.observe(1, 31));
        assert_eq!(clock.next_tick(), Some(20));
        assert_eq!(clock.next_tick(), None, "input 0 has not passed 30");
        assert!(!clock.observe(0, 24), "older than its predecessor: dropped");
        assert!(clock.observe(0, 40));
        assert_eq!(clock.next_tick(), Some(30));
        assert_eq!(clock.next_tick(), None);
        clock.finish(1);
        clock.finish(0);
        assert!(!clock.done());
        assert_eq!(clock.next_tick(), Some(40), "the tick of the newest frame");
        assert_eq!(clock.next_tick(), None);
        assert!(clock.done());
    }

    #[test]
    fn an_input_without_a_source_does_not_hold_the_ticks() {
        let mut clock = InputClock::new(10, 2);
        clock.set_active(0, true);
        assert!(clock.observe(0, 10));
        assert!(clock.observe(0, 21));
        assert_eq!(clock.next_tick(), Some(10));
        assert_eq!(clock.next_tick(), Some(20));
        assert_eq!(clock.next_tick(), None);
    }
}
