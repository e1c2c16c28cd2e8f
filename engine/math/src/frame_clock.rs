//! Measurement times from the device's frame counter.
//!
//! A polled tracker's replies reach the host late by a varying amount: the time from the
//! device's frame to the next poll, the serial transfer, the host's scheduling (and on these
//! VMs, stalls of the whole machine). The frame counter is the device's own clock. Arrival
//! time is a linear function of the frame number plus a delay that is never negative, so
//! this filter fits a line `t = a + b * frame` over a sliding window of recent frames: the
//! slope `b` (the device's frame period in host time, clock drift included) by least squares
//! with one-sided outlier rejection, the intercept `a` by the lower envelope of the window
//! (the smallest `t - b * frame`), which is where a sample lands when nothing delayed it.
//!
//! Every sample gets a time: gaps in the frame numbers are fine (the fit is in frame
//! numbers), a 32-bit counter that wraps is unwrapped, and a counter that jumps backwards
//! (the device was reset), or a sample that arrives far (half a second) or well (three
//! periods) before the line says it was measured (the counter jumped forward), restarts the
//! fit. A sample that arrives long after the line (two periods, at least 20 ms) waited: the
//! host or the link stalled and
//! the device's frames queued up (a stopped or suspended reader, a stalled network). It is
//! stamped by the line, when the counter says it was taken, not when it finally came, and
//! kept out of the fit. Only when samples keep arriving that late for a second (not a queue
//! draining, but a counter that stopped while time went on) does the fit restart; until then
//! the line stamps them early, which makes them look older, never fresher, than they are.
//! Times are strictly increasing and never later than the arrival.
//!
//! A device that stamps its frames with its own clock (BX2's frame time) gives a second
//! witness: between two samples its clock and its counter must advance by the same number
//! of frame periods. When they disagree (the counter jumped or was reset while the clock
//! went on, or the clock was stepped), the fit restarts at once, without waiting for the
//! arrivals to contradict the line.

/// Frames in the default fitting window (about 2 s at 60 Hz); a faster device takes a longer
/// one (the window should span a second or more: [`FrameClock`]'s parameter).
pub const WINDOW: usize = 128;

/// Fewer samples than this: the slope is the nominal period, not fitted.
const MIN_FIT: usize = 8;

/// Once the window is full, the slope is fitted again every this many samples.
const SLOPE_REFIT_EVERY: u32 = 16;

/// A sample this far off the current line restarts the fit (while the line rests on less
/// than half a window; after that only an early one), ns.
const RESTART_AFTER_NS: f64 = 500e6;

/// A sample later than the line by this many frame periods, and at least
/// [`WAITED_AFTER_NS`], waited (the host or the link stalled, or the frames queued up): it
/// is stamped by the line and kept out of the fit, whose least squares a run of such
/// samples at the window's end would tilt. (A poll's own delay is at most about a period.)
const WAITED_AFTER_PERIODS: f64 = 2.0;
const WAITED_AFTER_NS: f64 = 20e6;

/// Samples that keep arriving far late for this long (host time from the first of them)
/// restart the fit: the counter stopped while time went on, ns.
const LATE_RESTART_NS: u64 = 1_000_000_000;

/// A sample that arrives this many frame periods before the line says it was measured
/// restarts the fit (once the line rests on a few samples): delays only make samples late,
/// so the counter jumped forward without the time passing (a device hiccup), and the old
/// line would stamp the new frames late.
const EARLY_RESTART_PERIODS: f64 = 3.0;

/// What happened to one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// Fitted as usual.
    Fitted,
    /// The first sample, or the first after a restart: its time is its arrival.
    Started,
    /// The 32-bit frame counter wrapped around.
    Wrapped,
    /// The counter went backwards or the sample was far off the line: the fit restarted.
    Restarted,
    /// The sample arrived far later than the line says it was measured (it waited in a
    /// queue while the host or the link stalled): stamped by the line, not by its arrival.
    Waited,
}

/// One filtered sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Filtered {
    /// The device frame number, unwrapped to 64 bits.
    pub frame: u64,
    /// The filtered arrival time, ns (subtract the device latency for the measurement time).
    pub t_ns: u64,
    /// What happened.
    pub event: Event,
}

/// The frame-counter time filter of one device. Allocation-free after construction.
#[derive(Debug, Clone)]
pub struct FrameClock<const W: usize = WINDOW> {
    nominal_period_ns: f64,
    frames: [u64; W],
    times: [u64; W],
    len: usize,
    next: usize,
    last_raw: Option<u32>,
    wraps: u64,
    last_frame: u64,
    last_out: u64,
    restarts: u64,
    /// The device time of the previous sample (BX2), ns.
    last_device_ns: Option<u64>,
    /// Restarts because the device's clock and counter disagreed.
    disagreements: u64,
    /// Arrival of the first of the samples arriving far late in a row (0: none).
    late_since_ns: u64,
    /// Samples that waited ([`Event::Waited`]).
    waited: u64,
    /// The line through the window, `(intercept, slope)` relative to the newest sample,
    /// computed when a sample is pushed: `None` while the window is empty.
    line: Option<(f64, f64)>,
    /// Samples pushed since the slope was last fitted.
    slope_age: u32,
    scratch: [f64; W],
}

impl<const W: usize> FrameClock<W> {
    /// A filter for a device whose frames are nominally `nominal_period_ns` apart.
    pub fn new(nominal_period_ns: f64) -> Self {
        Self {
            nominal_period_ns,
            frames: [0; W],
            times: [0; W],
            len: 0,
            next: 0,
            last_raw: None,
            wraps: 0,
            last_frame: 0,
            last_out: 0,
            restarts: 0,
            last_device_ns: None,
            disagreements: 0,
            late_since_ns: 0,
            waited: 0,
            line: None,
            slope_age: 0,
            scratch: [0.0; W],
        }
    }

    /// How often the fit restarted (counter reset or a jump off the line).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// How many samples arrived far later than they were measured and were stamped by the
    /// line ([`Event::Waited`]).
    pub fn waited(&self) -> u64 {
        self.waited
    }

    /// The fitted frame period, ns (the nominal one until enough samples are in).
    pub fn period_ns(&self) -> f64 {
        self.line.map_or(self.nominal_period_ns, |(_, b)| b)
    }

    /// How often the fit restarted because the device's own clock and its frame counter
    /// disagreed ([`FrameClock::filter_timed`]).
    pub fn disagreements(&self) -> u64 {
        self.disagreements
    }

    /// Forgets everything (a new session with the device).
    pub fn reset(&mut self) {
        self.len = 0;
        self.next = 0;
        self.line = None;
        self.last_raw = None;
        self.wraps = 0;
        self.last_device_ns = None;
        self.late_since_ns = 0;
    }

    /// [`FrameClock::filter`] with the device's own time of the frame (BX2), ns: when the
    /// counter advanced by another number of frame periods than the device's clock (more
    /// than one period apart, or 1 % of a long gap), or the clock went back, the fit
    /// restarts at this sample.
    pub fn filter_timed(&mut self, raw_frame: u32, device_ns: u64, arrival_ns: u64) -> Filtered {
        let previous = self.last_device_ns.replace(device_ns);
        if let (Some(previous), Some(last_raw)) = (previous, self.last_raw)
            && raw_frame != last_raw
        {
            let by_counter = f64::from(raw_frame.wrapping_sub(last_raw));
            let disagree = match device_ns.checked_sub(previous) {
                None => true,
                Some(elapsed) => {
                    let by_clock = elapsed as f64 / self.nominal_period_ns;
                    (by_counter - by_clock).abs() > 1.0_f64.max(0.01 * by_clock)
                }
            };
            if disagree {
                self.disagreements += 1;
                self.restart();
                self.last_raw = None;
                self.wraps = 0;
                let mut filtered = self.filter(raw_frame, arrival_ns);
                filtered.event = Event::Restarted;
                return filtered;
            }
        }
        self.filter(raw_frame, arrival_ns)
    }

    /// Filters one sample: the device's 32-bit frame number and the host arrival time.
    /// A repeated frame number (polled faster than the device's frame rate) gets the time it
    /// got before.
    pub fn filter(&mut self, raw_frame: u32, arrival_ns: u64) -> Filtered {
        let mut event = Event::Fitted;
        let frame = match self.last_raw {
            None => {
                event = Event::Started;
                u64::from(raw_frame)
            }
            Some(last) if raw_frame < last => {
                if last - raw_frame > u32::MAX / 2 {
                    self.wraps += 1;
                    event = Event::Wrapped;
                    (self.wraps << 32) | u64::from(raw_frame)
                } else {
                    // Backwards by less than half the range: the device restarted its counter.
                    self.restart();
                    event = Event::Restarted;
                    u64::from(raw_frame)
                }
            }
            Some(_) => (self.wraps << 32) | u64::from(raw_frame),
        };
        self.last_raw = Some(raw_frame);
        if self.len > 0 && frame == self.last_frame {
            return Filtered {
                frame,
                t_ns: self.last_out,
                event,
            };
        }
        if let Some(predicted) = self.predict(frame) {
            let late_ns = arrival_ns as f64 - predicted;
            let waited_after = (WAITED_AFTER_PERIODS * self.nominal_period_ns).max(WAITED_AFTER_NS);
            // (Once the line rests on half a window: before, one delayed sample can tilt it,
            // and the arrivals must be able to correct it.)
            if late_ns > waited_after && self.len >= W / 2 {
                if self.late_since_ns == 0 {
                    self.late_since_ns = arrival_ns;
                }
                if arrival_ns.saturating_sub(self.late_since_ns) < LATE_RESTART_NS {
                    // It waited in a queue: the counter says when it was taken. (Kept out of
                    // the fit: a queue's samples are late by ever less, and would tilt it.)
                    self.waited += 1;
                    let t_ns = (predicted.round().max(0.0) as u64)
                        .min(arrival_ns)
                        .max(self.last_out + 1);
                    self.last_frame = frame;
                    self.last_out = t_ns;
                    return Filtered {
                        frame,
                        t_ns,
                        event: Event::Waited,
                    };
                }
                // Late for a second: not a queue, the counter stopped while time went on.
                self.restart();
                event = Event::Restarted;
            } else if late_ns.abs() > RESTART_AFTER_NS
                || (self.len >= MIN_FIT
                    && -late_ns > EARLY_RESTART_PERIODS * self.nominal_period_ns)
            {
                self.restart();
                event = Event::Restarted;
            }
        }
        self.late_since_ns = 0;
        self.push(frame, arrival_ns);
        let fitted = match self.predict(frame) {
            Some(t) if self.len >= 2 => t.round().max(0.0) as u64,
            _ => arrival_ns,
        };
        // Never after the arrival; strictly after the previous output.
        let mut t_ns = fitted.min(arrival_ns);
        if self.len >= 2 && t_ns <= self.last_out {
            t_ns = self.last_out + 1;
        }
        if self.len == 1 && event == Event::Fitted {
            event = Event::Started;
        }
        self.last_frame = frame;
        self.last_out = t_ns;
        Filtered { frame, t_ns, event }
    }

    fn restart(&mut self) {
        self.len = 0;
        self.next = 0;
        self.line = None;
        self.restarts += 1;
    }

    fn push(&mut self, frame: u64, t_ns: u64) {
        self.frames[self.next] = frame;
        self.times[self.next] = t_ns;
        self.next = (self.next + 1) % W;
        self.len = (self.len + 1).min(W);
        // The slope (the device's period in host time) changes as slowly as the clocks drift:
        // once the window is full it is fitted again every few samples, the intercept (the
        // lower envelope) at every one.
        self.slope_age += 1;
        let slope = match self.line {
            Some((_, slope)) if self.len == W && self.slope_age < SLOPE_REFIT_EVERY => slope,
            _ => {
                self.slope_age = 0;
                self.fit_slope()
            }
        };
        self.line = Some((self.intercept(slope), slope));
    }

    /// The newest sample, the origin of the fit (keeps the numbers small).
    fn origin(&self) -> (u64, u64) {
        let newest = (self.next + W - 1) % W;
        (self.frames[newest], self.times[newest])
    }

    fn predict(&self, frame: u64) -> Option<f64> {
        let (a, b) = self.line?;
        let (f0, t0) = self.origin();
        Some(t0 as f64 + a + b * (frame as f64 - f0 as f64))
    }

    /// The window's point `i` relative to [`Self::origin`]: (frames, ns).
    fn point(&self, i: usize) -> (f64, f64) {
        let (f0, t0) = self.origin();
        (
            self.frames[i] as f64 - f0 as f64,
            self.times[i] as f64 - t0 as f64,
        )
    }

    /// The slope of the line through the window (the nominal period while it holds fewer
    /// than [`MIN_FIT`] samples): least squares, again without the samples far above the
    /// first line.
    fn fit_slope(&mut self) -> f64 {
        if self.len < MIN_FIT {
            return self.nominal_period_ns;
        }
        let Some(first) = least_squares(self.len, |i| self.point(i), |_| true) else {
            return self.nominal_period_ns;
        };
        // Delays only make samples late: drop the samples far above the first line (three
        // robust deviations, at least 1 ms), then fit again.
        let residual = |i: usize| {
            let (x, y) = self.point(i);
            y - (first.0 + first.1 * x)
        };
        let mut scratch = self.scratch;
        for (i, slot) in scratch.iter_mut().enumerate().take(self.len) {
            *slot = residual(i);
        }
        let median = quantile(&mut scratch[..self.len], 0.5);
        for slot in scratch.iter_mut().take(self.len) {
            *slot = (*slot - median).abs();
        }
        let mad = quantile(&mut scratch[..self.len], 0.5);
        let limit = median + (3.0 * 1.4826 * mad).max(1e6);
        least_squares(self.len, |i| self.point(i), |i| residual(i) <= limit)
            .map_or(first.1, |(_, b)| b)
    }

    /// The intercept of the line of slope `slope` through the window's lower envelope,
    /// relative to [`Self::origin`].
    fn intercept(&self, slope: f64) -> f64 {
        (0..self.len)
            .map(|i| {
                let (x, y) = self.point(i);
                y - slope * x
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Least-squares line `y = a + b x` through the points `i < n` that `keep`.
fn least_squares(
    n: usize,
    point: impl Fn(usize) -> (f64, f64),
    keep: impl Fn(usize) -> bool,
) -> Option<(f64, f64)> {
    let (mut count, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for i in (0..n).filter(|&i| keep(i)) {
        let (x, y) = point(i);
        count += 1.0;
        sx += x;
        sy += y;
    }
    if count < 2.0 {
        return None;
    }
    let (mx, my) = (sx / count, sy / count);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for i in (0..n).filter(|&i| keep(i)) {
        let (x, y) = point(i);
        sxx += (x - mx) * (x - mx);
        sxy += (x - mx) * (y - my);
    }
    if sxx <= 0.0 {
        return None;
    }
    let b = sxy / sxx;
    Some((my - b * mx, b))
}

/// The `q` quantile of `values` (reorders them).
fn quantile(values: &mut [f64], q: f64) -> f64 {
    let k = ((values.len() - 1) as f64 * q).round() as usize;
    *values.select_nth_unstable_by(k, |a, b| a.total_cmp(b)).1
}

#[cfg(test)]
mod timed_tests {
    use super::*;

    #[test]
    fn a_counter_that_jumps_while_the_device_clock_goes_on_restarts_the_fit_at_once() {
        let period = 16_666_667.0;
        let mut clock: FrameClock = FrameClock::new(period);
        let device = |k: u64| 1_700_000_000_000_000_000 + (k as f64 * period) as u64;
        let arrival = |k: u64| 1_000_000_000 + (k as f64 * period) as u64 + 3_000_000;
        for k in 0..50u64 {
            let f = clock.filter_timed(k as u32, device(k), arrival(k));
            assert_ne!(f.event, Event::Restarted, "frame {k}");
        }
        assert_eq!(clock.disagreements(), 0);
        // The counter jumps by 1000 frames; the device's clock says one frame passed.
        let f = clock.filter_timed(1050, device(50), arrival(50));
        assert_eq!(f.event, Event::Restarted);
        assert_eq!(clock.disagreements(), 1);
        // The new line goes on from there: frames after the jump are not stamped late.
        for k in 51..80u64 {
            let f = clock.filter_timed((k + 1000) as u32, device(k), arrival(k));
            assert_ne!(f.event, Event::Restarted, "frame {k}");
            assert!(arrival(k) - f.t_ns < 5_000_000, "frame {k}: {f:?}");
        }
        // Gaps in the counter that the clock confirms are fine (missed frames).
        let f = clock.filter_timed(1090, device(90), arrival(90));
        assert_ne!(f.event, Event::Restarted);
        // A clock stepped back restarts too.
        let f = clock.filter_timed(1091, device(10), arrival(91));
        assert_eq!(f.event, Event::Restarted);
        assert_eq!(clock.disagreements(), 2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: f64 = 1e9 / 60.0;

    /// A device at 60 Hz with a clock 50 ppm fast, polled every `poll` frames, with delays
    /// from `delay(k)`.
    fn run(
        clock: &mut FrameClock,
        frames: impl Iterator<Item = u32>,
        delay: impl Fn(u32) -> f64,
    ) -> Vec<(u32, Filtered, u64)> {
        let t0 = 5e9;
        frames
            .map(|f| {
                let exact = t0 + f as f64 * PERIOD * (1.0 - 50e-6);
                let arrival = (exact + 2e6 + delay(f)) as u64;
                (f, clock.filter(f, arrival), exact as u64)
            })
            .collect()
    }

    #[test]
    fn delays_and_stalls_are_filtered_out() {
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        // Poll-phase delays up to one frame, and a 230 ms stall every 300 frames.
        let out = run(&mut clock, (0..2000).step_by(2), |f| {
            let phase = (f as f64 * 0.618).fract() * PERIOD;
            if f % 300 == 0 { phase + 230e6 } else { phase }
        });
        // After the window filled, every time is within 1 ms of the exact frame time plus the
        // 2 ms fixed delay (the arrivals spread over 17 ms, and 230 ms).
        for (f, filtered, exact) in out.iter().skip(WINDOW) {
            let error = filtered.t_ns as f64 - (*exact as f64 + 2e6);
            assert!(error.abs() < 1e6, "frame {f}: {error} ns");
        }
        assert_eq!(clock.restarts(), 0);
        // The fitted period is the device's, to a fraction of a percent over one window.
        let relative = clock.period_ns() / (PERIOD * (1.0 - 50e-6)) - 1.0;
        assert!(relative.abs() < 2e-3, "period off by {relative}");
    }

    #[test]
    fn the_counter_wraps_without_a_restart() {
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        let start = u32::MAX - 100;
        let frames = (0..300u32).map(|k| start.wrapping_add(k));
        let t0 = 1e9;
        let mut last = 0;
        let mut wrapped = 0;
        for (k, f) in frames.enumerate() {
            let out = clock.filter(f, (t0 + k as f64 * PERIOD) as u64 + 1_000_000);
            if out.event == Event::Wrapped {
                wrapped += 1;
                assert_eq!(out.frame, 1 << 32);
            }
            assert!(out.t_ns > last);
            last = out.t_ns;
        }
        assert_eq!((wrapped, clock.restarts()), (1, 0));
    }

    #[test]
    fn a_counter_reset_restarts_and_keeps_every_sample() {
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        let mut times = Vec::new();
        for k in 0..100u32 {
            times.push(clock.filter(1000 + k, 1_000_000_000 + u64::from(k) * 16_666_667));
        }
        // The device was re-initialized: frames start again at 0, a second later.
        let restarted = clock.filter(0, 3_000_000_000);
        assert_eq!(restarted.event, Event::Restarted);
        assert_eq!(restarted.t_ns, 3_000_000_000);
        for k in 1..50u32 {
            let out = clock.filter(k, 3_000_000_000 + u64::from(k) * 16_666_667);
            assert!(out.t_ns > restarted.t_ns);
        }
        assert_eq!(clock.restarts(), 1);
    }

    #[test]
    fn a_counter_jumping_forward_never_stamps_later_than_arrival_and_follows_the_new_line() {
        // Small (a third of a second) and large (a minute) jumps of the counter while the
        // device's real frames go on at 60 Hz.
        for jump in [20u32, 3600] {
            let mut clock: FrameClock = FrameClock::new(PERIOD);
            let arrival = |k: u64| 1_000_000_000 + k * 16_666_667 + 2_000_000;
            let mut last = 0;
            for k in 0..400u64 {
                let frame = 500 + k as u32 + if k >= 200 { jump } else { 0 };
                let out = clock.filter(frame, arrival(k));
                assert!(
                    out.t_ns <= arrival(k),
                    "jump {jump}, frame {k}: later than arrival"
                );
                assert!(out.t_ns > last, "jump {jump}, frame {k}: not increasing");
                last = out.t_ns;
                if k >= 210 {
                    // A few frames after the jump, back on the (shifted) line.
                    let lag = arrival(k) - out.t_ns;
                    assert!(
                        lag < 5_000_000,
                        "jump {jump}, frame {k}: {lag} ns behind arrival"
                    );
                }
            }
        }
    }

    #[test]
    fn frames_that_waited_out_a_stall_are_stamped_by_the_counter() {
        // 60 Hz, 2 ms delay; the reader stalls for 1.5 s at frame 300 and then reads the 90
        // queued frames at once, 0.1 ms apart.
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        let exact = |k: u64| 1_000_000_000 + k * 16_666_667;
        let resume = exact(390) + 2_000_000;
        for k in 0..500u64 {
            let arrival = if (300..390).contains(&k) {
                resume + (k - 300) * 100_000
            } else {
                exact(k) + 2_000_000
            };
            let out = clock.filter(500 + k as u32, arrival);
            if k >= WINDOW as u64 {
                let error = out.t_ns as f64 - (exact(k) + 2_000_000) as f64;
                assert!(error.abs() < 1e6, "frame {k}: {error} ns from its time");
            }
            if (300..360).contains(&k) {
                assert_eq!(out.event, Event::Waited, "frame {k}");
            }
        }
        assert_eq!(clock.restarts(), 0);
        assert!(clock.waited() >= 60, "{} waited", clock.waited());
    }

    #[test]
    fn a_counter_that_stops_while_time_goes_on_restarts_after_a_second() {
        // The counter pauses for 3 s, then goes on from where it stopped: every frame after
        // is late by 3 s. They are stamped early (older, never fresher, than they are) for a
        // second, then the fit restarts on the new line.
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        let mut last = 0;
        for k in 0..400u64 {
            let pause = if k >= 200 { 3_000_000_000 } else { 0 };
            let arrival = 1_000_000_000 + k * 16_666_667 + 2_000_000 + pause;
            let out = clock.filter(500 + k as u32, arrival);
            assert!(out.t_ns <= arrival && out.t_ns > last, "frame {k}");
            last = out.t_ns;
            if k >= 200 + 70 {
                assert!(
                    arrival - out.t_ns < 5_000_000,
                    "frame {k}: {} ns behind",
                    arrival - out.t_ns
                );
            }
        }
        assert_eq!(clock.restarts(), 1);
    }

    #[test]
    fn a_repeated_frame_gets_the_same_time() {
        let mut clock: FrameClock = FrameClock::new(PERIOD);
        let a = clock.filter(10, 1_000_000_000);
        let b = clock.filter(10, 1_005_000_000);
        assert_eq!(a.t_ns, b.t_ns);
    }
}
