//! Geometry: pose conversions and the closed-form rigid fit of marker sets.
//!
//! The fit is Kabsch's SVD solution of `min sum |R m_i + t - y_i|^2` over the visible
//! markers, with the determinant fix that keeps `R` a rotation. Its first-order covariance
//! for isotropic marker noise `sigma` is, with `b_i` the centred model points:
//! `cov(dtheta_body) = sigma^2 (sum |b_i|^2 I - b_i b_i^T)^-1` and
//! `cov(t) = sigma^2 / n I + [R c]x cov(dtheta_world) [R c]x^T` (c the model centroid).

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid pose from a position `[x, y, z]` (mm) and a quaternion `[w, x, y, z]`, which is
/// normalized (callers pass validated, near-unit quaternions).
///
/// ```
/// use posebus_math::geometry::{isometry_from_parts, parts_from_isometry};
/// let pose = isometry_from_parts(&[1.0, 2.0, 3.0], &[1.0, 0.0, 0.0, 0.0]);
/// assert_eq!(parts_from_isometry(&pose), ([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]));
/// ```
pub fn isometry_from_parts(position_mm: &[f64; 3], orientation_wxyz: &[f64; 4]) -> Isometry3<f64> {
    let [w, x, y, z] = *orientation_wxyz;
    Isometry3::from_parts(
        Translation3::new(position_mm[0], position_mm[1], position_mm[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The position (mm) and quaternion `[w, x, y, z]` of a pose, with `w >= 0` (the two
/// quaternions of a rotation are reported in one canonical form).
pub fn parts_from_isometry(pose: &Isometry3<f64>) -> ([f64; 3], [f64; 4]) {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion();
    let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
    (
        [t.x, t.y, t.z],
        [sign * q.w, sign * q.i, sign * q.j, sign * q.k],
    )
}

/// The skew-symmetric matrix of `v`: `skew(v) * u = v x u`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Why a rigid fit is impossible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitError {
    /// Fewer than three markers are visible.
    TooFewMarkers,
    /// The visible markers (model or measured) are collinear or coincide: the rotation
    /// about their line is unobservable.
    Degenerate,
}

impl core::fmt::Display for FitError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::TooFewMarkers => write!(f, "fewer than three markers visible"),
            Self::Degenerate => write!(f, "visible markers are collinear"),
        }
    }
}

impl std::error::Error for FitError {}

/// The result of a rigid fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidFit {
    /// The pose mapping model (tool) coordinates into measured (tracker) coordinates.
    pub tracker_from_tool: Isometry3<f64>,
    /// RMS distance between the fitted model points and the measured points, mm.
    pub rms_mm: f64,
    /// Number of markers used.
    pub markers: u32,
}

/// Smallest spread, in mm, the visible markers need across their second axis for the fit to
/// be well conditioned (a marker set thinner than this is treated as collinear).
const MIN_SPREAD_MM: f64 = 1.0;

/// Fits the pose that maps `model[i]` onto `measured[i]` for every `i` whose bit is set in
/// `visible`. Allocation-free.
///
/// ```
/// use nalgebra::{Isometry3, Vector3};
/// use posebus_math::geometry::fit_rigid;
/// let model = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(50.0, 0.0, 0.0), Vector3::new(0.0, 80.0, 0.0)];
/// let truth = Isometry3::new(Vector3::new(10.0, -20.0, -1500.0), Vector3::new(0.1, 0.2, -0.3));
/// let measured = model.map(|m| truth * nalgebra::Point3::from(m)).map(|p| p.coords);
/// let fit = fit_rigid(&model, &measured, 0b111).unwrap();
/// assert!((fit.tracker_from_tool.translation.vector - truth.translation.vector).norm() < 1e-9);
/// assert!(fit.rms_mm < 1e-9);
/// ```
///
/// # Errors
/// [`FitError::TooFewMarkers`] with fewer than three visible markers,
/// [`FitError::Degenerate`] when they are collinear.
///
/// # Panics
/// If `model` and `measured` differ in length.
pub fn fit_rigid(
    model: &[Vector3<f64>],
    measured: &[Vector3<f64>],
    visible: u32,
) -> Result<RigidFit, FitError> {
    assert_eq!(
        model.len(),
        measured.len(),
        "model and measured marker sets differ in size"
    );
    let used = |i: usize| i < 32 && visible & (1 << i) != 0;
    let n = (0..model.len()).filter(|&i| used(i)).count();
    if n < 3 {
        return Err(FitError::TooFewMarkers);
    }
    let mut model_centroid = Vector3::zeros();
    let mut measured_centroid = Vector3::zeros();
    for i in (0..model.len()).filter(|&i| used(i)) {
        model_centroid += model[i];
        measured_centroid += measured[i];
    }
    model_centroid /= n as f64;
    measured_centroid /= n as f64;

    let mut cross = Matrix3::zeros();
    let mut model_scatter = Matrix3::zeros();
    for i in (0..model.len()).filter(|&i| used(i)) {
        let b = model[i] - model_centroid;
        cross += b * (measured[i] - measured_centroid).transpose();
        model_scatter += b * b.transpose();
    }
    if !spread_ok(&model_scatter, n) {
        return Err(FitError::Degenerate);
    }
    let svd = cross.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(FitError::Degenerate);
    };
    let mut sv = svd.singular_values;
    sv.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if sv[1] <= 1e-9 * sv[0].max(f64::MIN_POSITIVE) {
        return Err(FitError::Degenerate);
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let rotation = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = UnitQuaternion::from_matrix(&rotation);
    let translation = measured_centroid - rotation * model_centroid;
    let pose = Isometry3::from_parts(Translation3::from(translation), rotation);

    let mut squared = 0.0;
    for i in (0..model.len()).filter(|&i| used(i)) {
        squared += (pose.rotation * model[i] + translation - measured[i]).norm_squared();
    }
    Ok(RigidFit {
        tracker_from_tool: pose,
        rms_mm: (squared / n as f64).sqrt(),
        markers: n as u32,
    })
}

/// Whether the second principal spread of the model points is at least [`MIN_SPREAD_MM`].
fn spread_ok(scatter: &Matrix3<f64>, n: usize) -> bool {
    let mut eigen = scatter.symmetric_eigenvalues();
    eigen.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    (eigen[1] / n as f64).max(0.0).sqrt() >= MIN_SPREAD_MM
}

/// First-order covariance of a rigid fit for isotropic marker noise `sigma_mm`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitCovariance {
    /// Covariance of the tool origin's position, tracker frame, mm^2.
    pub position: Matrix3<f64>,
    /// Covariance of the rotation error in the tool (body) frame, rad^2.
    pub rotation_body: Matrix3<f64>,
    /// Cross-covariance position / body rotation, mm rad.
    pub position_rotation: Matrix3<f64>,
}

/// The first-order covariance of [`fit_rigid`]'s result (see the module documentation).
/// Returns `None` for a degenerate marker set. Allocation-free.
pub fn fit_covariance(
    model: &[Vector3<f64>],
    visible: u32,
    tracker_from_tool: &Isometry3<f64>,
    sigma_mm: f64,
) -> Option<FitCovariance> {
    let used = |i: usize| i < 32 && visible & (1 << i) != 0;
    let n = (0..model.len()).filter(|&i| used(i)).count();
    if n < 3 {
        return None;
    }
    let centroid = (0..model.len())
        .filter(|&i| used(i))
        .map(|i| model[i])
        .sum::<Vector3<f64>>()
        / n as f64;
    let mut information = Matrix3::zeros();
    for i in (0..model.len()).filter(|&i| used(i)) {
        let b = model[i] - centroid;
        information += Matrix3::identity() * b.norm_squared() - b * b.transpose();
    }
    let rotation_body = information.try_inverse()? * (sigma_mm * sigma_mm);
    let r = tracker_from_tool.rotation.to_rotation_matrix().into_inner();
    let rotation_world = r * rotation_body * r.transpose();
    let lever = skew(&(r * centroid));
    // dt = mean noise + [R c]x dtheta_world; the two terms are uncorrelated for centred points.
    let position = Matrix3::identity() * (sigma_mm * sigma_mm / n as f64)
        + lever * rotation_world * lever.transpose();
    let position_rotation = lever * rotation_world * r;
    Some(FitCovariance {
        position,
        rotation_body,
        position_rotation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn pointer_model() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.0, 50.0, 0.0),
            Vector3::new(25.0, 100.0, 0.0),
            Vector3::new(-25.0, 135.0, 10.0),
        ]
    }

    fn transform(pose: &Isometry3<f64>, points: &[Vector3<f64>; 4]) -> [Vector3<f64>; 4] {
        points.map(|p| (pose * Point3::from(p)).coords)
    }

    proptest! {
        #[test]
        fn exact_markers_give_the_exact_pose(
            tx in -500.0..500.0f64, ty in -500.0..500.0f64, tz in -2500.0..-500.0f64,
            rx in -3.0..3.0f64, ry in -3.0..3.0f64, rz in -3.0..3.0f64,
        ) {
            let truth = Isometry3::new(Vector3::new(tx, ty, tz), Vector3::new(rx, ry, rz));
            let model = pointer_model();
            let fit = fit_rigid(&model, &transform(&truth, &model), 0b1111).unwrap();
            prop_assert!((fit.tracker_from_tool.translation.vector - truth.translation.vector).norm() < 1e-8);
            prop_assert!(fit.tracker_from_tool.rotation.angle_to(&truth.rotation) < 1e-9);
            prop_assert!(fit.rms_mm < 1e-8);
        }

        #[test]
        fn any_three_of_four_markers_suffice(hidden in 0usize..4) {
            let truth = Isometry3::new(Vector3::new(5.0, 6.0, -1200.0), Vector3::new(0.3, -0.2, 1.0));
            let model = pointer_model();
            let fit = fit_rigid(&model, &transform(&truth, &model), 0b1111 & !(1 << hidden)).unwrap();
            prop_assert_eq!(fit.markers, 3);
            prop_assert!(fit.tracker_from_tool.rotation.angle_to(&truth.rotation) < 1e-9);
        }
    }

    #[test]
    fn a_reflection_is_never_returned() {
        // Mirror-image measurements: the best proper rotation, not a reflection.
        let model = pointer_model();
        let mirrored = model.map(|p| Vector3::new(-p.x, p.y, p.z));
        let fit = fit_rigid(&model, &mirrored, 0b1111).unwrap();
        let r = fit.tracker_from_tool.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_or_collinear_markers_are_refused() {
        let model = pointer_model();
        assert_eq!(
            fit_rigid(&model, &model, 0b0011),
            Err(FitError::TooFewMarkers)
        );
        let line = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.0, 50.0, 0.0),
            Vector3::new(0.0, 100.0, 0.0),
        ];
        assert_eq!(fit_rigid(&line, &line, 0b111), Err(FitError::Degenerate));
    }

    #[test]
    fn covariance_predicts_the_scatter_of_noisy_fits() {
        let model = pointer_model();
        let truth = Isometry3::new(Vector3::new(0.0, 0.0, -1500.0), Vector3::new(0.2, 0.4, 0.1));
        let exact = transform(&truth, &model);
        let sigma = 0.3;
        let noise = Normal::new(0.0, sigma).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let trials = 4000;
        let (mut pos_sq, mut rot_sq) = (0.0, 0.0);
        for _ in 0..trials {
            let noisy = exact.map(|p| p + Vector3::from_fn(|_, _| noise.sample(&mut rng)));
            let fit = fit_rigid(&model, &noisy, 0b1111).unwrap();
            pos_sq += (fit.tracker_from_tool.translation.vector - truth.translation.vector)
                .norm_squared();
            rot_sq += (truth.rotation.inverse() * fit.tracker_from_tool.rotation)
                .scaled_axis()
                .norm_squared();
        }
        let cov = fit_covariance(&model, 0b1111, &truth, sigma).unwrap();
        let (pos_pred, rot_pred) = (cov.position.trace(), cov.rotation_body.trace());
        let (pos_meas, rot_meas) = (pos_sq / trials as f64, rot_sq / trials as f64);
        assert!(
            (pos_meas / pos_pred - 1.0).abs() < 0.1,
            "position {pos_meas} vs {pos_pred}"
        );
        assert!(
            (rot_meas / rot_pred - 1.0).abs() < 0.1,
            "rotation {rot_meas} vs {rot_pred}"
        );
    }
}
