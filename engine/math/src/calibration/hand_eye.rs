//! Hand-eye calibration `A X = X B` (Park and Martin 1994), for IMU-to-tool rotation and
//! similar problems: `A_k` and `B_k` are the same motions seen in two frames (relative
//! motions between stations), `X` the fixed transform between the frames.
//!
//! Rotation: with `alpha_k = log(R_Ak)` and `beta_k = log(R_Bk)`, the rotation axes satisfy
//! `alpha_k = R_X beta_k`; the least-squares rotation is `R_X = (M^T M)^(-1/2) M^T` with
//! `M = sum beta_k alpha_k^T`. Translation: the stacked least squares
//! `(R_Ak - I) t_X = R_X t_Bk - t_Ak`.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

use super::{CalibrationError, axes_spread, nearest_rotation};

/// Motions smaller than this carry no axis information (rad).
const MIN_ANGLE: f64 = 0.0873; // 5 degrees

/// Solves `A_k X = X B_k` for `X` from pairs of the same relative motion.
///
/// # Errors
/// [`CalibrationError`] with fewer than two usable motions or motions about one axis.
pub fn calibrate(
    motions: &[(Isometry3<f64>, Isometry3<f64>)],
) -> Result<Isometry3<f64>, CalibrationError> {
    let usable: Vec<&(Isometry3<f64>, Isometry3<f64>)> = motions
        .iter()
        .filter(|(a, b)| a.rotation.angle() > MIN_ANGLE && b.rotation.angle() > MIN_ANGLE)
        .collect();
    if usable.len() < 2 {
        return Err(CalibrationError::TooFewStations {
            found: usable.len(),
            needed: 2,
            advice: "collect motions that rotate at least 5 degrees, about at least two different axes",
        });
    }
    let axes: Vec<Vector3<f64>> = usable
        .iter()
        .map(|(a, _)| a.rotation.scaled_axis().normalize())
        .collect();
    if axes_spread(&axes) < 0.02 {
        return Err(CalibrationError::Degenerate("every motion rotates about (nearly) the same axis: rotate about at least two different axes".into()));
    }
    let m: Matrix3<f64> = usable
        .iter()
        .map(|(a, b)| b.rotation.scaled_axis() * a.rotation.scaled_axis().transpose())
        .sum();
    // R_X = (M^T M)^(-1/2) M^T, computed as the nearest rotation to M^T.
    let rotation = nearest_rotation(&m.transpose());
    let mut lhs = DMatrix::<f64>::zeros(3 * usable.len(), 3);
    let mut rhs = DVector::<f64>::zeros(3 * usable.len());
    for (k, (a, b)) in usable.iter().enumerate() {
        let ra = a.rotation.to_rotation_matrix().into_inner();
        lhs.view_mut((3 * k, 0), (3, 3))
            .copy_from(&(ra - Matrix3::identity()));
        rhs.rows_mut(3 * k, 3)
            .copy_from(&(rotation * b.translation.vector - a.translation.vector));
    }
    let t = lhs
        .svd(true, true)
        .solve(&rhs, 1e-12)
        .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    let rotation =
        UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(rotation));
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        rotation,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_x_from_exact_motions() {
        let x = Isometry3::new(Vector3::new(12.0, -4.0, 30.0), Vector3::new(0.3, -0.1, 0.2));
        let motions: Vec<_> = [
            Vector3::new(0.5, 0.1, 0.0),
            Vector3::new(0.0, 0.6, 0.2),
            Vector3::new(-0.3, 0.2, 0.7),
        ]
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let a = Isometry3::new(Vector3::new(10.0 * i as f64, 5.0, -3.0), *r);
            (a, x.inverse() * a * x)
        })
        .collect();
        let found = calibrate(&motions).unwrap();
        assert!((found.translation.vector - x.translation.vector).norm() < 1e-9);
        assert!(found.rotation.angle_to(&x.rotation) < 1e-9);
    }

    #[test]
    fn motions_about_one_axis_are_refused() {
        let x = Isometry3::identity();
        let motions: Vec<_> = (1..5)
            .map(|i| {
                let a = Isometry3::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.2 * i as f64));
                (a, x.inverse() * a * x)
            })
            .collect();
        assert!(matches!(
            calibrate(&motions),
            Err(CalibrationError::Degenerate(_))
        ));
    }
}
