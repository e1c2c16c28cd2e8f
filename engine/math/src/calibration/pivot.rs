//! Pivot calibration: the tool tip in the tool frame and the pivot point in the tracker
//! frame, from poses of a tool rotated about its tip held in a divot.
//!
//! Each pose `(R_i, t_i)` (tracker <- tool) satisfies `R_i tip + t_i = pivot`; stacked,
//! `[R_i  -I] [tip; pivot] = -t_i`, solved by SVD with a rank check (the poses must rotate
//! about at least two axes). [`calibrate_ransac`] draws minimal subsets first so that poses
//! taken while the tip slipped are rejected.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

use super::{CalibrationError, axes_spread, relative_axes};

/// A finished pivot calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Pivot {
    /// The tip in the tool frame, mm.
    pub tip_mm: Vector3<f64>,
    /// The pivot point in the tracker frame, mm.
    pub pivot_mm: Vector3<f64>,
    /// RMS distance between each pose's tip and the pivot, mm.
    pub rms_mm: f64,
    /// Per-pose distances, mm.
    pub residuals_mm: Vec<f64>,
    /// Per pose: whether it was used.
    pub used: Vec<bool>,
}

fn check(poses: &[Isometry3<f64>]) -> Result<(), CalibrationError> {
    if poses.len() < 3 {
        return Err(CalibrationError::TooFewStations {
            found: poses.len(),
            needed: 3,
            advice: "collect 20 or more poses while pivoting the tool 20-40 degrees in every direction about its tip",
        });
    }
    let rotations: Vec<UnitQuaternion<f64>> = poses.iter().map(|p| p.rotation).collect();
    let axes = relative_axes(&rotations, 0.0873);
    if axes.is_empty() || axes_spread(&axes) < 0.02 {
        return Err(CalibrationError::Degenerate(
            "the poses do not pivot about two different axes: tilt the tool 20-40 degrees in two directions (a cone), not in one plane".into(),
        ));
    }
    Ok(())
}

fn solve(poses: &[&Isometry3<f64>]) -> Result<(Vector3<f64>, Vector3<f64>), CalibrationError> {
    let mut m = DMatrix::<f64>::zeros(3 * poses.len(), 6);
    let mut rhs = DVector::<f64>::zeros(3 * poses.len());
    for (i, p) in poses.iter().enumerate() {
        m.view_mut((3 * i, 0), (3, 3))
            .copy_from(&p.rotation.to_rotation_matrix().into_inner());
        m.view_mut((3 * i, 3), (3, 3))
            .copy_from(&(-Matrix3::identity()));
        rhs.rows_mut(3 * i, 3).copy_from(&(-p.translation.vector));
    }
    let svd = m.svd(true, true);
    let largest = svd.singular_values.max();
    if svd.singular_values.min() < 1e-6 * largest {
        return Err(CalibrationError::Degenerate(
            "the pivot equations are rank deficient: tilt the tool in two directions".into(),
        ));
    }
    let x = svd
        .solve(&rhs, 1e-12)
        .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    Ok((
        Vector3::new(x[0], x[1], x[2]),
        Vector3::new(x[3], x[4], x[5]),
    ))
}

fn finish(poses: &[Isometry3<f64>], used: Vec<bool>) -> Result<Pivot, CalibrationError> {
    let chosen: Vec<&Isometry3<f64>> = poses
        .iter()
        .zip(&used)
        .filter(|(_, u)| **u)
        .map(|(p, _)| p)
        .collect();
    let (tip_mm, pivot_mm) = solve(&chosen)?;
    let residuals_mm: Vec<f64> = poses
        .iter()
        .map(|p| (p.rotation * tip_mm + p.translation.vector - pivot_mm).norm())
        .collect();
    let (sum, n) = residuals_mm
        .iter()
        .zip(&used)
        .filter(|(_, u)| **u)
        .fold((0.0, 0), |(s, n), (r, _)| (s + r * r, n + 1));
    Ok(Pivot {
        tip_mm,
        pivot_mm,
        rms_mm: (sum / n.max(1) as f64).sqrt(),
        residuals_mm,
        used,
    })
}

/// Algebraic least squares over every pose.
///
/// ```
/// use nalgebra::{Isometry3, Point3, Vector3};
/// use posebus_math::calibration::pivot::calibrate;
/// let tip = Vector3::new(0.0, 0.0, -150.0);
/// let pivot = Vector3::new(10.0, 20.0, -1400.0);
/// let poses: Vec<Isometry3<f64>> = [(0.3, 0.0), (0.0, 0.3), (-0.3, 0.1), (0.1, -0.3)]
///     .iter()
///     .map(|&(a, b)| {
///         let r = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(a, b, 0.0));
///         Isometry3::from_parts((pivot - r * tip).into(), r)
///     })
///     .collect();
/// let found = calibrate(&poses).unwrap();
/// assert!((found.tip_mm - tip).norm() < 1e-9 && found.rms_mm < 1e-9);
/// ```
///
/// # Errors
/// [`CalibrationError`] for too few poses or poses that do not pivot about two axes.
pub fn calibrate(poses: &[Isometry3<f64>]) -> Result<Pivot, CalibrationError> {
    check(poses)?;
    finish(poses, vec![true; poses.len()])
}

/// RANSAC: minimal subsets of three poses, consensus within `inlier_mm` of the pivot, then
/// least squares over the largest consensus. `seed` fixes the sampling.
///
/// # Errors
/// [`CalibrationError`] as [`calibrate`], or when fewer than half the poses agree.
pub fn calibrate_ransac(
    poses: &[Isometry3<f64>],
    inlier_mm: f64,
    seed: u64,
) -> Result<Pivot, CalibrationError> {
    check(poses)?;
    let mut rng = StdRng::seed_from_u64(seed);
    let mut best: Option<Vec<bool>> = None;
    let mut best_count = 0;
    for _ in 0..300 {
        let mut pick = [0usize; 3];
        for k in 0..3 {
            pick[k] = loop {
                let i = rng.random_range(0..poses.len());
                if !pick[..k].contains(&i) {
                    break i;
                }
            };
        }
        let subset: Vec<&Isometry3<f64>> = pick.iter().map(|&i| &poses[i]).collect();
        let Ok((tip, pivot)) = solve(&subset) else {
            continue;
        };
        let used: Vec<bool> = poses
            .iter()
            .map(|p| (p.rotation * tip + p.translation.vector - pivot).norm() <= inlier_mm)
            .collect();
        let count = used.iter().filter(|u| **u).count();
        if count > best_count {
            (best, best_count) = (Some(used), count);
        }
    }
    let used = best.filter(|_| best_count * 2 >= poses.len()).ok_or_else(|| {
        CalibrationError::Inconsistent(format!(
            "no pivot point explains half of the {} poses within {inlier_mm} mm: hold the tip still in the divot while pivoting",
            poses.len()
        ))
    })?;
    finish(poses, used)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::Noise;

    fn poses(n: usize, noise: f64, seed: u64) -> (Vec<Isometry3<f64>>, Vector3<f64>, Vector3<f64>) {
        let tip = Vector3::new(2.0, -3.0, -160.0);
        let pivot = Vector3::new(30.0, -20.0, -1450.0);
        let mut rng = Noise::new(seed);
        let poses = (0..n)
            .map(|i| {
                let k = i as f64;
                let r = UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.4 * (0.8 * k).sin(),
                    0.4 * (0.8 * k).cos(),
                    0.2 * (0.3 * k).sin(),
                ));
                Isometry3::from_parts((pivot - r * tip + rng.vector(noise)).into(), r)
            })
            .collect();
        (poses, tip, pivot)
    }

    #[test]
    fn recovers_a_known_tip_and_pivot() {
        let (p, tip, pivot) = poses(30, 0.2, 1);
        let found = calibrate(&p).unwrap();
        assert!((found.tip_mm - tip).norm() < 0.5 && (found.pivot_mm - pivot).norm() < 0.5);
        assert!(found.rms_mm > 0.1 && found.rms_mm < 0.5, "{}", found.rms_mm);
    }

    #[test]
    fn ransac_rejects_poses_where_the_tip_slipped() {
        let (mut p, tip, _) = poses(30, 0.2, 2);
        for i in [3, 9, 14, 22, 27] {
            p[i].translation.vector += Vector3::new(6.0, -4.0, 3.0);
        }
        let plain = calibrate(&p).unwrap();
        let robust = calibrate_ransac(&p, 1.5, 2).unwrap();
        assert_eq!(robust.used.iter().filter(|u| !**u).count(), 5);
        assert!(
            (robust.tip_mm - tip).norm() < 0.5,
            "{}",
            (robust.tip_mm - tip).norm()
        );
        assert!((plain.tip_mm - tip).norm() > (robust.tip_mm - tip).norm());
    }

    #[test]
    fn poses_in_one_plane_are_refused() {
        let tip = Vector3::new(0.0, 0.0, -150.0);
        let planar: Vec<Isometry3<f64>> = (0..10)
            .map(|i| {
                let r = UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.05 * i as f64 - 0.25,
                    0.0,
                    0.0,
                ));
                Isometry3::from_parts((Vector3::new(0.0, 0.0, -1400.0) - r * tip).into(), r)
            })
            .collect();
        assert!(matches!(
            calibrate(&planar),
            Err(CalibrationError::Degenerate(_))
        ));
        assert!(matches!(
            calibrate(&planar[..2]),
            Err(CalibrationError::TooFewStations { .. })
        ));
    }
}
