//! One-dimensional signals over time, and the tracker's signal: positions projected on
//! their principal axis.

use nalgebra::{Matrix3, Vector3};

use super::TemporalError;

/// A checked 1-D signal: finite values at finite, strictly increasing times.
///
/// ```
/// use posebus_math::calibration::temporal::Signal;
/// let s = Signal::new(vec![0.0, 0.025, 0.05], vec![1.0, 2.0, 1.5]).unwrap();
/// assert_eq!(s.len(), 3);
/// assert!(Signal::new(vec![0.0, 0.0], vec![1.0, 2.0]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Signal {
    t_s: Vec<f64>,
    value: Vec<f64>,
}

impl Signal {
    /// A signal from sample times (s, any origin) and values (any unit).
    ///
    /// # Errors
    /// [`TemporalError::LengthMismatch`], [`TemporalError::NonFinite`] or
    /// [`TemporalError::TimeNotIncreasing`].
    pub fn new(t_s: Vec<f64>, value: Vec<f64>) -> Result<Self, TemporalError> {
        if t_s.len() != value.len() {
            return Err(TemporalError::LengthMismatch {
                times: t_s.len(),
                values: value.len(),
            });
        }
        check_times(&t_s)?;
        if let Some(index) = value.iter().position(|v| !v.is_finite()) {
            return Err(TemporalError::NonFinite {
                index,
                what: "value",
            });
        }
        Ok(Self { t_s, value })
    }

    /// Sample times, s.
    pub fn t_s(&self) -> &[f64] {
        &self.t_s
    }

    /// Sample values, in the signal's unit.
    pub fn value(&self) -> &[f64] {
        &self.value
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether the signal has no sample.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// The median interval between samples, s (`None` with fewer than two samples).
    pub fn median_period_s(&self) -> Option<f64> {
        let mut intervals: Vec<f64> = self.t_s.windows(2).map(|w| w[1] - w[0]).collect();
        if intervals.is_empty() {
            return None;
        }
        let middle = intervals.len() / 2;
        Some(*intervals.select_nth_unstable_by(middle, f64::total_cmp).1)
    }
}

fn check_times(t_s: &[f64]) -> Result<(), TemporalError> {
    if let Some(index) = t_s.iter().position(|t| !t.is_finite()) {
        return Err(TemporalError::NonFinite {
            index,
            what: "time",
        });
    }
    if let Some(i) = t_s.windows(2).position(|w| w[1] <= w[0]) {
        return Err(TemporalError::TimeNotIncreasing { index: i + 1 });
    }
    Ok(())
}

/// The tracker's signal: positions (mm) projected on their first principal axis (the
/// direction of largest variance, the probe's motion axis), relative to their mean.
///
/// The axis' sign is arbitrary in principle; it is fixed here so that its largest
/// component is positive ([`estimate_lag`](super::estimate_lag) tries both signs anyway).
///
/// ```
/// use nalgebra::Vector3;
/// use posebus_math::calibration::temporal::principal_axis_positions;
/// // A probe moving +-10 mm along (0, 0.6, 0.8).
/// let t: Vec<f64> = (0..100).map(|i| i as f64 * 0.1).collect();
/// let p: Vec<Vector3<f64>> = t
///     .iter()
///     .map(|t| Vector3::new(1.0, 2.0, 3.0) + Vector3::new(0.0, 0.6, 0.8) * 10.0 * t.sin())
///     .collect();
/// let s = principal_axis_positions(&t, &p).unwrap();
/// let (lo, hi) = s.value().iter().fold((f64::MAX, f64::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
/// assert!((hi - lo - 20.0).abs() < 0.1);
/// ```
///
/// # Errors
/// [`TemporalError::LengthMismatch`], [`TemporalError::NonFinite`] or
/// [`TemporalError::TimeNotIncreasing`].
pub fn principal_axis_positions(
    t_s: &[f64],
    positions_mm: &[Vector3<f64>],
) -> Result<Signal, TemporalError> {
    if t_s.len() != positions_mm.len() {
        return Err(TemporalError::LengthMismatch {
            times: t_s.len(),
            values: positions_mm.len(),
        });
    }
    check_times(t_s)?;
    if let Some(index) = positions_mm
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(TemporalError::NonFinite {
            index,
            what: "position",
        });
    }
    if positions_mm.is_empty() {
        return Signal::new(Vec::new(), Vec::new());
    }
    let n = positions_mm.len() as f64;
    let mean: Vector3<f64> = positions_mm.iter().sum::<Vector3<f64>>() / n;
    let scatter: Matrix3<f64> = positions_mm
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum();
    let eigen = scatter.symmetric_eigen();
    let largest = eigen.eigenvalues.imax();
    let mut axis: Vector3<f64> = eigen.eigenvectors.column(largest).into_owned();
    if axis[axis.iamax()] < 0.0 {
        axis = -axis;
    }
    let value = positions_mm.iter().map(|p| (p - mean).dot(&axis)).collect();
    Signal::new(t_s.to_vec(), value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signals_are_checked() {
        assert_eq!(
            Signal::new(vec![0.0, 1.0], vec![1.0]),
            Err(TemporalError::LengthMismatch {
                times: 2,
                values: 1
            })
        );
        assert_eq!(
            Signal::new(vec![0.0, f64::NAN], vec![1.0, 2.0]),
            Err(TemporalError::NonFinite {
                index: 1,
                what: "time"
            })
        );
        assert_eq!(
            Signal::new(vec![0.0, 1.0], vec![f64::INFINITY, 2.0]),
            Err(TemporalError::NonFinite {
                index: 0,
                what: "value"
            })
        );
        assert_eq!(
            Signal::new(vec![0.0, 1.0, 0.5], vec![1.0, 2.0, 3.0]),
            Err(TemporalError::TimeNotIncreasing { index: 2 })
        );
        assert!(Signal::new(Vec::new(), Vec::new()).unwrap().is_empty());
    }

    #[test]
    fn the_principal_axis_is_the_motion_axis() {
        let axis = Vector3::new(0.2, -0.3, 0.9).normalize();
        let t: Vec<f64> = (0..400).map(|i| i as f64 * 0.025).collect();
        let positions: Vec<Vector3<f64>> = t
            .iter()
            .enumerate()
            .map(|(i, t)| {
                // Small sideways wobble that the projection must ignore.
                let wobble = Vector3::new(0.3, 0.2, 0.0) * (i as f64 * 1.7).sin();
                Vector3::new(50.0, -20.0, -1400.0) + axis * 15.0 * (2.0 * t).sin() + wobble
            })
            .collect();
        let s = principal_axis_positions(&t, &positions).unwrap();
        let mean_motion = t.iter().map(|t| 15.0 * (2.0 * t).sin()).sum::<f64>() / 400.0;
        for (t, v) in s.t_s().iter().zip(s.value()) {
            assert!(
                (v - (15.0 * (2.0 * t).sin() - mean_motion)).abs() < 0.4,
                "{v}"
            );
        }
        assert!(matches!(
            principal_axis_positions(&t[..3], &positions),
            Err(TemporalError::LengthMismatch { .. })
        ));
        let mut bad = positions.clone();
        bad[7].y = f64::NAN;
        assert_eq!(
            principal_axis_positions(&t, &bad),
            Err(TemporalError::NonFinite {
                index: 7,
                what: "position"
            })
        );
    }
}
