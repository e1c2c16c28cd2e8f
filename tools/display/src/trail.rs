//! The recent path of a tool's tip: a ring buffer of time-stamped points, allocated once.

use std::collections::VecDeque;

/// The tip positions of the last `window_ns`, oldest first, at most `capacity` of them.
///
/// ```
/// use posebus_display::trail::Trail;
/// let mut trail = Trail::new(1_000_000_000, 4);
/// trail.push(0, [0.0; 3]);
/// trail.push(600_000_000, [1.0, 0.0, 0.0]);
/// trail.push(1_200_000_000, [2.0, 0.0, 0.0]);
/// let xs: Vec<f64> = trail.points(1_200_000_000).map(|p| p[0]).collect();
/// assert_eq!(xs, [1.0, 2.0]); // the first point is older than the window
/// ```
#[derive(Debug, Clone)]
pub struct Trail {
    window_ns: u64,
    points: VecDeque<(u64, [f64; 3])>,
}

impl Trail {
    /// A trail of the last `window_ns` holding at most `capacity` points (at least one).
    pub fn new(window_ns: u64, capacity: usize) -> Self {
        Self {
            window_ns,
            points: VecDeque::with_capacity(capacity.max(1)),
        }
    }

    /// A trail of `window_s` seconds for points added at `rate_hz` (with room to spare).
    pub fn for_rate(window_s: f64, rate_hz: f64) -> Self {
        let capacity = (window_s * rate_hz).ceil().max(0.0) as usize + 2;
        Self::new((window_s * 1e9) as u64, capacity)
    }

    /// Adds a point at `t_ns`; drops the oldest when full, and those older than the window.
    /// A point older than the newest is ignored (time only moves forward). Never allocates.
    pub fn push(&mut self, t_ns: u64, point_mm: [f64; 3]) {
        if self.points.back().is_some_and(|(t, _)| *t > t_ns) {
            return;
        }
        if self.points.len() == self.points.capacity() {
            self.points.pop_front();
        }
        self.points.push_back((t_ns, point_mm));
        while self
            .points
            .front()
            .is_some_and(|(t, _)| t_ns - t > self.window_ns)
        {
            self.points.pop_front();
        }
    }

    /// The points no older than the window at `now_ns`, oldest first.
    pub fn points(&self, now_ns: u64) -> impl Iterator<Item = [f64; 3]> + '_ {
        self.points
            .iter()
            .filter(move |(t, _)| now_ns.saturating_sub(*t) <= self.window_ns)
            .map(|(_, p)| *p)
    }

    /// Forgets every point (the tool stopped being tracked: its path is broken).
    pub fn clear(&mut self) {
        self.points.clear();
    }

    /// The number of points held.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether no point is held.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_trail_drops_its_oldest_point_without_growing() {
        let mut trail = Trail::new(u64::MAX, 3);
        let capacity = trail.points.capacity();
        for i in 0..10u32 {
            trail.push(u64::from(i), [f64::from(i), 0.0, 0.0]);
        }
        assert_eq!(trail.points.capacity(), capacity, "no reallocation");
        let xs: Vec<f64> = trail.points(9).map(|p| p[0]).collect();
        assert_eq!(xs[xs.len() - 1], 9.0);
        assert_eq!(xs.len(), trail.len());
        assert!(xs.windows(2).all(|w| w[0] < w[1]), "oldest first");
    }

    #[test]
    fn points_age_out_and_time_never_runs_backwards() {
        let mut trail = Trail::for_rate(1.0, 60.0);
        trail.push(5_000_000_000, [1.0; 3]);
        trail.push(4_000_000_000, [9.0; 3]);
        assert_eq!(trail.len(), 1, "an older point is ignored");
        assert_eq!(trail.points(5_500_000_000).count(), 1);
        assert_eq!(
            trail.points(6_500_000_000).count(),
            0,
            "older than the window"
        );
        trail.clear();
        assert!(trail.is_empty());
    }
}
