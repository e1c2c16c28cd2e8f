//! The MTi's counters unwrapped: the 16-bit packet counter and the 10 kHz sample time,
//! which wraps after exactly a day on the 100-series (864 000 000 ticks) and at 2^32 on
//! the others.

/// Ticks of the 10 kHz sample time per second.
pub const TICKS_PER_S: u64 = 10_000;
/// Where the 100-series' sample time wraps: a day of ticks.
pub const DAY_WRAP: u64 = 864_000_000;
const U32_WRAP: u64 = 1 << 32;

/// Unwraps the packet counter and the sample time of consecutive samples.
#[derive(Debug, Clone, Default)]
pub struct CounterUnwrap {
    last_counter: Option<u16>,
    counter: u64,
    last_time: Option<u32>,
    time: u64,
}

impl CounterUnwrap {
    /// Forgets everything (a new session: the counters restart).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// The counter unwrapped to 64 bits (each step forward taken mod 2^16).
    pub fn counter(&mut self, raw: u16) -> u64 {
        if let Some(last) = self.last_counter {
            self.counter += u64::from(raw.wrapping_sub(last));
        } else {
            self.counter = u64::from(raw);
        }
        self.last_counter = Some(raw);
        self.counter
    }

    /// The sample time unwrapped, ticks. A value below the previous one wrapped, at a day
    /// when the previous one was below a day's ticks and the step that gives is short (at
    /// most a minute), else at 2^32.
    pub fn sample_time(&mut self, raw: u32) -> u64 {
        let raw64 = u64::from(raw);
        match self.last_time {
            None => self.time = raw64,
            Some(last) if raw >= last => self.time += raw64 - u64::from(last),
            Some(last) => {
                let last = u64::from(last);
                let by_day = (last < DAY_WRAP).then(|| raw64 + DAY_WRAP - last);
                let step = match by_day {
                    Some(step) if step <= 60 * TICKS_PER_S => step,
                    _ => raw64 + U32_WRAP - last,
                };
                self.time += step;
            }
        }
        self.last_time = Some(raw);
        self.time
    }
}

/// Device time over which each lower envelope of the arrivals is taken, ns.
const DRIFT_BLOCK_NS: u64 = 1_000_000_000;

/// How much faster the device's clock runs than the host's, from the lower envelope of
/// `arrival - device time` in blocks of a second of device time: delays only ever add to
/// an arrival, so each block's smallest offset is where its samples land undelayed, and the
/// offset's slope between the first whole block and the newest is the drift.
#[derive(Debug, Clone, Default)]
pub struct DriftMeter {
    /// The first whole block's envelope: (device ns, offset ns).
    first: Option<(u64, f64)>,
    /// The newest whole block's envelope.
    newest: Option<(u64, f64)>,
    /// The open block: its start (device ns) and its smallest offset so far.
    block: Option<(u64, (u64, f64))>,
}

impl DriftMeter {
    /// Forgets everything (a new session).
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Adds a sample taken at `device_ns` (device clock) that arrived at `arrival_ns`.
    pub fn add(&mut self, device_ns: u64, arrival_ns: u64) {
        let offset = arrival_ns as f64 - device_ns as f64;
        match &mut self.block {
            Some((start, _)) if device_ns >= *start + DRIFT_BLOCK_NS => {
                let (_, envelope) = self.block.take().expect("an open block");
                if self.first.is_none() {
                    self.first = Some(envelope);
                } else {
                    self.newest = Some(envelope);
                }
                self.block = Some((device_ns, (device_ns, offset)));
            }
            Some((_, (at, smallest))) => {
                if offset < *smallest {
                    (*at, *smallest) = (device_ns, offset);
                }
            }
            None => self.block = Some((device_ns, (device_ns, offset))),
        }
    }

    /// The drift in parts per million (positive: the device's clock runs fast), once two
    /// whole blocks are in.
    pub fn ppm(&self) -> Option<f64> {
        let ((d0, o0), (d1, o1)) = (self.first?, self.newest?);
        if d1 <= d0 {
            return None;
        }
        // host = device / (1 + drift) + c: the offset falls by drift / (1 + drift) per ns.
        let slope = (o1 - o0) / (d1 - d0) as f64;
        Some(-slope / (1.0 + slope) * 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drift_is_found_under_delays() {
        let mut meter = DriftMeter::default();
        let drift = 50e-6;
        // 400 Hz for 10 s; every arrival delayed by up to 3 ms, a few by 100 ms.
        for k in 0..4000u64 {
            let device_ns = 7_000_000_000 + k * 2_500_000;
            let host = device_ns as f64 / (1.0 + drift);
            let delay = ((k * 7919) % 3000) as f64 * 1e3 + if k % 500 == 3 { 1e8 } else { 0.0 };
            meter.add(device_ns, (host + 1e9 + delay) as u64);
        }
        let ppm = meter.ppm().unwrap();
        assert!((ppm - 50.0).abs() < 5.0, "{ppm}");
        meter.reset();
        assert_eq!(meter.ppm(), None);
    }

    #[test]
    fn both_counters_unwrap_across_their_wraps() {
        let mut u = CounterUnwrap::default();
        assert_eq!(u.counter(65_534), 65_534);
        assert_eq!(u.counter(65_535), 65_535);
        assert_eq!(u.counter(1), 65_537, "a lost sample across the wrap");
        // The day wrap of the 100-series: 25 ticks a sample at 400 Hz.
        assert_eq!(u.sample_time(863_999_975), 863_999_975);
        assert_eq!(u.sample_time(0), 864_000_000);
        assert_eq!(u.sample_time(25), 864_000_025);
        // The 2^32 wrap of the others.
        let mut u = CounterUnwrap::default();
        assert_eq!(u.sample_time(u32::MAX - 9), u64::from(u32::MAX) - 9);
        assert_eq!(u.sample_time(0), 1 << 32);
        u.reset();
        assert_eq!(u.sample_time(7), 7);
    }
}
