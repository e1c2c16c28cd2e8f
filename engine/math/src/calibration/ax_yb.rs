//! The OTS-EM calibration `A_i X = Y B_i` (robot-world / hand-eye form).
//!
//! `A_i` is the optical pose of the tool's marker frame (optical <- tool), `B_i` the EM pose
//! of its coil (EM <- coil), taken at station `i` with the tool still. Unknowns:
//! `X` = tool <- coil and `Y` = optical <- EM.
//!
//! 1. Closed form (Shah 2013, as OpenCV's `calibrateRobotWorldHandEye` SHAH): from
//!    `R_A R_X = R_Y R_B`, `vec(R_X) = (R_B (x) R_A)^T vec(R_Y)`, so `vec(R_X)` and
//!    `vec(R_Y)` are the first right and left singular vectors of `T = sum R_Bi (x) R_Ai`;
//!    each is projected onto SO(3). Translations from the stacked least squares
//!    `[R_Ai  -I] [t_X; t_Y] = R_Y t_Bi - t_Ai`.
//! 2. Robust start: least median of squares over closed forms of random 4-station subsets
//!    (seeded, so the result is reproducible), which tolerates up to half the stations
//!    being wrong (a distorted EM field, a tool that moved).
//! 3. Joint refinement of both rotations and translations (Gauss-Newton with Levenberg
//!    damping) on the residual `E_i = (A_i X)^-1 Y B_i`, with Huber weights; stations whose
//!    normalized residual exceeds the chi-square 0.999 bound are rejected and reported.
//! 4. Statistics: translation and rotation RMS of the inliers, per-station residuals and the
//!    leave-one-out error (the deletion formula of least squares at the solution).
//!
//! Degenerate station sets are refused with what to collect instead: fewer than 3 stations,
//! rotations all about one axis, too little rotation between stations.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
    Vector6,
};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

use super::{CalibrationError, axes_spread, nearest_rotation, relative_axes};

/// One calibration station: the tool still, seen by both trackers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Station {
    /// Optical pose of the tool's marker frame (optical <- tool).
    pub a: Isometry3<f64>,
    /// EM pose of the coil (EM <- coil).
    pub b: Isometry3<f64>,
}

/// The residual of one station under a calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StationResidual {
    /// Translation disagreement, mm.
    pub translation_mm: f64,
    /// Rotation disagreement, degrees.
    pub rotation_deg: f64,
    /// Whether the station was used (not rejected as an outlier).
    pub used: bool,
}

/// A finished `A X = Y B` calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct AxYb {
    /// X: tool <- coil.
    pub x: Isometry3<f64>,
    /// Y: optical <- EM.
    pub y: Isometry3<f64>,
    /// Translation residual RMS of the used stations, mm.
    pub rms_mm: f64,
    /// Rotation residual RMS of the used stations, degrees.
    pub rms_deg: f64,
    /// Leave-one-out translation error RMS, mm.
    pub loo_mm: f64,
    /// Leave-one-out rotation error RMS, degrees.
    pub loo_deg: f64,
    /// Every station's residual, in input order.
    pub residuals: Vec<StationResidual>,
}

impl AxYb {
    /// Number of stations used.
    pub fn used(&self) -> usize {
        self.residuals.iter().filter(|r| r.used).count()
    }

    /// Indices of the rejected stations.
    pub fn rejected(&self) -> Vec<usize> {
        self.residuals
            .iter()
            .enumerate()
            .filter(|(_, r)| !r.used)
            .map(|(i, _)| i)
            .collect()
    }
}

/// Fewer stations are refused.
pub const MIN_STATIONS: usize = 3;
/// Relative rotations smaller than this carry no information about the axes (rad).
const MIN_RELATIVE_ANGLE: f64 = 0.1745; // 10 degrees
/// Chi-square bound (6 degrees of freedom, p = 0.999) of a station's normalized residual.
const REJECT_CHI2: f64 = 22.46;
/// Huber threshold on the normalized residual norm (sqrt of the 6-dof 0.95 quantile).
const HUBER: f64 = 3.55;
/// Median of the chi distribution with 3 degrees of freedom: turns the median residual
/// norm into a per-axis standard deviation.
const CHI3_MEDIAN: f64 = 1.538;

/// `Shah`'s closed form on `stations` (no checks).
pub fn closed_form(stations: &[Station]) -> (Isometry3<f64>, Isometry3<f64>) {
    let mut t = SMatrix::<f64, 9, 9>::zeros();
    for s in stations {
        let ra = s.a.rotation.to_rotation_matrix().into_inner();
        let rb = s.b.rotation.to_rotation_matrix().into_inner();
        t += rb.kronecker(&ra);
    }
    let svd = t.svd(true, true);
    let (u, v_t) = (svd.u.expect("u requested"), svd.v_t.expect("v_t requested"));
    let first = svd.singular_values.imax();
    let unvec = |v: SVector<f64, 9>| Matrix3::from_column_slice(v.as_slice());
    let mut rx = unvec(v_t.row(first).transpose());
    let mut ry = unvec(u.column(first).into_owned());
    // The singular vectors' common sign: both rotations must have a positive determinant.
    if rx.determinant() < 0.0 {
        rx = -rx;
        ry = -ry;
    }
    let rx = nearest_rotation(&rx);
    let ry = nearest_rotation(&ry);
    // [R_A  -I] [t_X; t_Y] = R_Y t_B - t_A, stacked.
    let n = stations.len();
    let mut m = DMatrix::<f64>::zeros(3 * n, 6);
    let mut rhs = DVector::<f64>::zeros(3 * n);
    for (i, s) in stations.iter().enumerate() {
        let ra = s.a.rotation.to_rotation_matrix().into_inner();
        m.view_mut((3 * i, 0), (3, 3)).copy_from(&ra);
        m.view_mut((3 * i, 3), (3, 3))
            .copy_from(&(-Matrix3::identity()));
        rhs.rows_mut(3 * i, 3)
            .copy_from(&(ry * s.b.translation.vector - s.a.translation.vector));
    }
    let solution = m
        .svd(true, true)
        .solve(&rhs, 1e-12)
        .unwrap_or_else(|_| DVector::zeros(6));
    let tx = Vector3::new(solution[0], solution[1], solution[2]);
    let ty = Vector3::new(solution[3], solution[4], solution[5]);
    let rotation = |r: Matrix3<f64>| {
        UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(r))
    };
    (
        Isometry3::from_parts(Translation3::from(tx), rotation(rx)),
        Isometry3::from_parts(Translation3::from(ty), rotation(ry)),
    )
}

/// The disagreement `(A X)^-1 Y B` of one station as (translation mm, rotation vector rad).
fn disagreement(
    s: &Station,
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let e = (s.a * x).inverse() * (y * s.b);
    (e.translation.vector, e.rotation.scaled_axis())
}

fn residual(s: &Station, x: &Isometry3<f64>, y: &Isometry3<f64>) -> StationResidual {
    let (t, r) = disagreement(s, x, y);
    StationResidual {
        translation_mm: t.norm(),
        rotation_deg: r.norm().to_degrees(),
        used: true,
    }
}

fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Per-axis noise scales (mm, rad) from the median residual norms of `used` stations.
fn scales(
    stations: &[Station],
    used: &[bool],
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
) -> (f64, f64) {
    let (mut t, mut r) = (Vec::new(), Vec::new());
    for (s, _) in stations.iter().zip(used).filter(|(_, u)| **u) {
        let (dt, dr) = disagreement(s, x, y);
        t.push(dt.norm());
        r.push(dr.norm());
    }
    (
        (median(t) / CHI3_MEDIAN).max(1e-6),
        (median(r) / CHI3_MEDIAN).max(1e-8),
    )
}

fn normalized(
    s: &Station,
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    scale: (f64, f64),
) -> Vector6<f64> {
    let (t, r) = disagreement(s, x, y);
    let mut v = Vector6::zeros();
    v.fixed_rows_mut::<3>(0).copy_from(&(t / scale.0));
    v.fixed_rows_mut::<3>(3).copy_from(&(r / scale.1));
    v
}

/// `t` moved by the local step `d = [translation; rotation vector]`.
fn step(t: &Isometry3<f64>, d: &SVector<f64, 6>) -> Isometry3<f64> {
    t * Isometry3::new(
        d.fixed_rows::<3>(0).into_owned(),
        d.fixed_rows::<3>(3).into_owned(),
    )
}

fn perturbed(
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    d: &SVector<f64, 12>,
) -> (Isometry3<f64>, Isometry3<f64>) {
    (
        step(x, &d.fixed_rows::<6>(0).into_owned()),
        step(y, &d.fixed_rows::<6>(6).into_owned()),
    )
}

/// Jacobian (6 x 12) of a station's normalized residual, by forward differences.
fn jacobian(
    s: &Station,
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    scale: (f64, f64),
    r0: &Vector6<f64>,
) -> SMatrix<f64, 6, 12> {
    const H: f64 = 1e-7;
    let mut j = SMatrix::<f64, 6, 12>::zeros();
    for k in 0..12 {
        let mut d = SVector::<f64, 12>::zeros();
        d[k] = H;
        let (xp, yp) = perturbed(x, y, &d);
        j.set_column(k, &((normalized(s, &xp, &yp, scale) - r0) / H));
    }
    j
}

/// Weighted Gauss-Newton with Levenberg damping over the `used` stations.
fn refine(
    stations: &[Station],
    used: &[bool],
    mut x: Isometry3<f64>,
    mut y: Isometry3<f64>,
    scale: (f64, f64),
) -> (Isometry3<f64>, Isometry3<f64>) {
    let weight = |r: &Vector6<f64>| {
        let u = r.norm();
        if u <= HUBER { 1.0 } else { HUBER / u }
    };
    let cost = |x: &Isometry3<f64>, y: &Isometry3<f64>| -> f64 {
        stations
            .iter()
            .zip(used)
            .filter(|(_, u)| **u)
            .map(|(s, _)| {
                let u = normalized(s, x, y, scale).norm();
                if u <= HUBER {
                    0.5 * u * u
                } else {
                    HUBER * (u - 0.5 * HUBER)
                }
            })
            .sum()
    };
    let mut lambda = 1e-6;
    let mut current = cost(&x, &y);
    for _ in 0..50 {
        let mut h = SMatrix::<f64, 12, 12>::zeros();
        let mut g = SVector::<f64, 12>::zeros();
        for (s, _) in stations.iter().zip(used).filter(|(_, u)| **u) {
            let r = normalized(s, &x, &y, scale);
            let j = jacobian(s, &x, &y, scale, &r);
            let w = weight(&r);
            h += j.transpose() * j * w;
            g += j.transpose() * r * w;
        }
        let mut improved = false;
        for _ in 0..10 {
            let damped = h
                + SMatrix::<f64, 12, 12>::from_diagonal(&h.diagonal()) * lambda
                + SMatrix::<f64, 12, 12>::identity() * 1e-12;
            let Some(delta) = damped.cholesky().map(|c| -c.solve(&g)) else {
                lambda *= 10.0;
                continue;
            };
            let (xn, yn) = perturbed(&x, &y, &delta);
            let next = cost(&xn, &yn);
            if next <= current {
                (x, y, current) = (xn, yn, next);
                lambda = (lambda * 0.3).max(1e-12);
                improved = delta.norm() > 1e-12;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (x, y)
}

/// Leave-one-out errors of the used stations by the deletion formula of least squares at
/// the solution: `r_i(-i) = (I - H_ii)^-1 r_i`, `H_ii = J_i (J^T J)^-1 J_i^T`.
fn leave_one_out(
    stations: &[Station],
    used: &[bool],
    x: &Isometry3<f64>,
    y: &Isometry3<f64>,
    scale: (f64, f64),
) -> (f64, f64) {
    let mut rows = Vec::new();
    let mut information = SMatrix::<f64, 12, 12>::zeros();
    for (s, _) in stations.iter().zip(used).filter(|(_, u)| **u) {
        let r = normalized(s, x, y, scale);
        let j = jacobian(s, x, y, scale, &r);
        information += j.transpose() * j;
        rows.push((r, j));
    }
    let Some(inverse) = information.try_inverse() else {
        return (f64::NAN, f64::NAN);
    };
    let (mut t2, mut r2) = (0.0, 0.0);
    for (r, j) in &rows {
        let hat = j * inverse * j.transpose();
        let deleted = (SMatrix::<f64, 6, 6>::identity() - hat)
            .try_inverse()
            .map(|m| m * r)
            .unwrap_or(*r);
        t2 += (deleted.fixed_rows::<3>(0) * scale.0).norm_squared();
        r2 += (deleted.fixed_rows::<3>(3) * scale.1).norm_squared();
    }
    let n = rows.len().max(1) as f64;
    ((t2 / n).sqrt(), (r2 / n).sqrt().to_degrees())
}

fn check_geometry(stations: &[Station]) -> Result<(), CalibrationError> {
    if stations.len() < MIN_STATIONS {
        return Err(CalibrationError::TooFewStations {
            found: stations.len(),
            needed: MIN_STATIONS,
            advice: "collect 10 to 20 stations, rotating the tool 20-90 degrees between them about different axes",
        });
    }
    let median_norm = |f: &dyn Fn(&Station) -> f64| median(stations.iter().map(f).collect());
    let (a_distance, b_distance) = (
        median_norm(&|s| s.a.translation.vector.norm()),
        median_norm(&|s| s.b.translation.vector.norm()),
    );
    for (name, distance) in [("a (optical)", a_distance), ("b (EM)", b_distance)] {
        if distance < 5.0 {
            return Err(CalibrationError::Units(format!(
                "the {name} poses are a median {distance:.3} from their tracker's origin: that looks like metres; give translations in millimetres"
            )));
        }
    }
    let rotations: Vec<UnitQuaternion<f64>> = stations.iter().map(|s| s.a.rotation).collect();
    let axes = relative_axes(&rotations, MIN_RELATIVE_ANGLE);
    if axes.is_empty() {
        return Err(CalibrationError::Degenerate(
            "no two stations differ by 10 degrees or more in orientation: rotate the tool 20-90 degrees between stations".into(),
        ));
    }
    if axes_spread(&axes) < 0.02 {
        return Err(CalibrationError::Degenerate(
            "every rotation between stations is about (nearly) the same axis: rotate the tool about at least two different axes".into(),
        ));
    }
    Ok(())
}

/// Least median of squares over closed forms of random 4-station subsets (and of all
/// stations): the start that tolerates up to half the stations being wrong.
fn robust_start(stations: &[Station], seed: u64) -> (Isometry3<f64>, Isometry3<f64>) {
    let score = |x: &Isometry3<f64>, y: &Isometry3<f64>| {
        // One millimetre weighs like one degree.
        median(
            stations
                .iter()
                .map(|s| residual(s, x, y))
                .map(|r| r.translation_mm.powi(2) + r.rotation_deg.powi(2))
                .collect(),
        )
    };
    let mut best = closed_form(stations);
    let mut best_score = score(&best.0, &best.1);
    if stations.len() >= 6 {
        let mut rng = StdRng::seed_from_u64(seed);
        for _ in 0..200 {
            let mut pick = [0usize; 4];
            for k in 0..4 {
                pick[k] = loop {
                    let i = rng.random_range(0..stations.len());
                    if !pick[..k].contains(&i) {
                        break i;
                    }
                };
            }
            let subset: Vec<Station> = pick.iter().map(|&i| stations[i]).collect();
            let candidate = closed_form(&subset);
            let s = score(&candidate.0, &candidate.1);
            if s < best_score {
                (best, best_score) = (candidate, s);
            }
        }
    }
    best
}

/// Calibrates `A X = Y B` from `stations` (see the module documentation); `seed` fixes the
/// robust start's sampling.
///
/// # Errors
/// [`CalibrationError`] for too few or degenerate stations, metres instead of millimetres,
/// or when more than half the stations disagree with the rest.
pub fn calibrate(stations: &[Station], seed: u64) -> Result<AxYb, CalibrationError> {
    check_geometry(stations)?;
    let (mut x, mut y) = robust_start(stations, seed);
    let mut used = vec![true; stations.len()];
    // Stations far beyond the robust spread never enter the refinement.
    let spread = median(
        stations
            .iter()
            .map(|s| residual(s, &x, &y))
            .map(|r| (r.translation_mm.powi(2) + r.rotation_deg.powi(2)).sqrt())
            .collect(),
    );
    for (u, s) in used.iter_mut().zip(stations) {
        let r = residual(s, &x, &y);
        *u = (r.translation_mm.powi(2) + r.rotation_deg.powi(2)).sqrt() <= 5.0 * spread.max(1e-9);
    }
    let mut scale = scales(stations, &used, &x, &y);
    for _ in 0..5 {
        (x, y) = refine(stations, &used, x, y, scale);
        scale = scales(stations, &used, &x, &y);
        let next: Vec<bool> = stations
            .iter()
            .map(|s| normalized(s, &x, &y, scale).norm_squared() <= REJECT_CHI2)
            .collect();
        if next == used {
            break;
        }
        used = next;
    }
    let count = used.iter().filter(|u| **u).count();
    if count < MIN_STATIONS.max(stations.len().div_ceil(2)) {
        return Err(CalibrationError::Inconsistent(format!(
            "only {count} of {} stations agree with each other: the EM field may be distorted or the tool moved during a station; collect the stations again away from metal",
            stations.len()
        )));
    }
    let used_stations: Vec<Station> = stations
        .iter()
        .zip(&used)
        .filter(|(_, u)| **u)
        .map(|(s, _)| *s)
        .collect();
    check_geometry(&used_stations)?;
    let residuals: Vec<StationResidual> = stations
        .iter()
        .zip(&used)
        .map(|(s, u)| StationResidual {
            used: *u,
            ..residual(s, &x, &y)
        })
        .collect();
    let inliers = residuals.iter().filter(|r| r.used);
    let n = count as f64;
    let (t2, r2) = inliers.fold((0.0, 0.0), |(t, r), s| {
        (t + s.translation_mm.powi(2), r + s.rotation_deg.powi(2))
    });
    let (loo_mm, loo_deg) = leave_one_out(stations, &used, &x, &y, scale);
    Ok(AxYb {
        x,
        y,
        rms_mm: (t2 / n).sqrt(),
        rms_deg: (r2 / n).sqrt(),
        loo_mm,
        loo_deg,
        residuals,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::Noise;

    fn truth() -> (Isometry3<f64>, Isometry3<f64>) {
        (
            Isometry3::new(Vector3::new(5.0, 30.0, -8.0), Vector3::new(0.1, -0.2, 0.3)),
            Isometry3::new(
                Vector3::new(20.0, -10.0, -1200.0),
                Vector3::new(0.05, 0.1, -0.4),
            ),
        )
    }

    /// Stations of a tool turned about varied axes around (0, 0, -1500).
    fn stations(n: usize, noise: Option<(f64, f64, f64, f64)>, seed: u64) -> Vec<Station> {
        let (x, y) = truth();
        let mut rng = Noise::new(seed);
        (0..n)
            .map(|i| {
                let k = i as f64;
                let a = Isometry3::new(
                    Vector3::new(
                        60.0 * (0.7 * k).sin(),
                        50.0 * (1.3 * k).cos(),
                        -1500.0 + 40.0 * (0.4 * k).sin(),
                    ),
                    Vector3::new(
                        0.6 * (0.9 * k).sin(),
                        0.5 * (1.7 * k + 1.0).cos(),
                        0.7 * (0.5 * k + 2.0).sin(),
                    ),
                );
                let mut b = y.inverse() * a * x;
                let mut a_measured = a;
                if let Some((optical_mm, em_mm, optical_rad, em_rad)) = noise {
                    a_measured = Isometry3::from_parts(
                        Translation3::from(a.translation.vector + rng.vector(optical_mm)),
                        a.rotation * UnitQuaternion::from_scaled_axis(rng.vector(optical_rad)),
                    );
                    b = Isometry3::from_parts(
                        Translation3::from(b.translation.vector + rng.vector(em_mm)),
                        b.rotation * UnitQuaternion::from_scaled_axis(rng.vector(em_rad)),
                    );
                }
                Station { a: a_measured, b }
            })
            .collect()
    }

    fn errors(c: &AxYb) -> (f64, f64, f64, f64) {
        let (x, y) = truth();
        let ex = x.inverse() * c.x;
        let ey = y.inverse() * c.y;
        (
            ex.translation.vector.norm(),
            ex.rotation.angle().to_degrees(),
            ey.translation.vector.norm(),
            ey.rotation.angle().to_degrees(),
        )
    }

    #[test]
    fn noise_free_stations_give_x_and_y_exactly() {
        let (x, y) = truth();
        let (cx, cy) = closed_form(&stations(8, None, 1));
        assert!(
            (cx.translation.vector - x.translation.vector).norm() < 1e-9
                && cx.rotation.angle_to(&x.rotation) < 1e-9
        );
        assert!(
            (cy.translation.vector - y.translation.vector).norm() < 1e-9
                && cy.rotation.angle_to(&y.rotation) < 1e-9
        );
        let c = calibrate(&stations(8, None, 1), 1).unwrap();
        let (tx, rx, ty, ry) = errors(&c);
        assert!(
            tx < 1e-9 && rx < 1e-9 && ty < 1e-9 && ry < 1e-9,
            "{tx} {rx} {ty} {ry}"
        );
        assert_eq!(c.used(), 8);
    }

    #[test]
    fn twenty_noisy_stations_calibrate_within_bounds() {
        // Polaris-class optical pose noise (0.15 mm, 0.05 deg per axis) and Aurora-class EM
        // noise (0.35 mm, 0.17 deg per axis).
        let noise = Some((0.15, 0.35, 0.05f64.to_radians(), 0.17f64.to_radians()));
        let c = calibrate(&stations(20, noise, 2), 2).unwrap();
        let (tx, rx, ty, ry) = errors(&c);
        assert!(
            tx < 1.0 && rx < 0.3 && ty < 1.5 && ry < 0.3,
            "X {tx} mm {rx} deg, Y {ty} mm {ry} deg"
        );
        assert_eq!(c.used(), 20);
        assert!(
            c.rms_mm < 1.5 && c.rms_deg < 0.6,
            "{} mm {} deg",
            c.rms_mm,
            c.rms_deg
        );
        assert!(
            c.loo_mm >= c.rms_mm && c.loo_mm < 2.0 * c.rms_mm + 0.5,
            "loo {} vs rms {}",
            c.loo_mm,
            c.rms_mm
        );
    }

    #[test]
    fn stations_corrupted_by_distortion_are_rejected_and_the_rest_calibrate() {
        let noise = Some((0.15, 0.35, 0.05f64.to_radians(), 0.17f64.to_radians()));
        let mut s = stations(20, noise, 3);
        // A piece of metal near four stations: their EM poses are off by 8-15 mm and 3 degrees.
        for (k, i) in [2usize, 7, 11, 16].into_iter().enumerate() {
            let shift = Vector3::new(8.0 + 2.0 * k as f64, -6.0, 5.0);
            s[i].b = Isometry3::from_parts(
                Translation3::from(s[i].b.translation.vector + shift),
                s[i].b.rotation * UnitQuaternion::from_scaled_axis(Vector3::new(0.05, 0.0, 0.0)),
            );
        }
        let c = calibrate(&s, 3).unwrap();
        assert_eq!(c.rejected(), vec![2, 7, 11, 16]);
        let (tx, rx, ty, ry) = errors(&c);
        assert!(
            tx < 1.0 && rx < 0.3 && ty < 1.5 && ry < 0.3,
            "X {tx} mm {rx} deg, Y {ty} mm {ry} deg"
        );
    }

    #[test]
    fn degenerate_station_sets_are_refused_with_advice() {
        let s = stations(2, None, 4);
        assert!(matches!(
            calibrate(&s, 4),
            Err(CalibrationError::TooFewStations { .. })
        ));
        // Rotations about one axis only.
        let (x, y) = truth();
        let planar: Vec<Station> = (0..10)
            .map(|i| {
                let a = Isometry3::new(
                    Vector3::new(10.0 * i as f64, 0.0, -1500.0),
                    Vector3::new(0.0, 0.0, 0.3 * i as f64),
                );
                Station {
                    a,
                    b: y.inverse() * a * x,
                }
            })
            .collect();
        let err = calibrate(&planar, 4).unwrap_err();
        assert!(err.to_string().contains("two different axes"), "{err}");
        // Metres instead of millimetres.
        let metres: Vec<Station> = stations(10, None, 4)
            .into_iter()
            .map(|s| Station {
                a: Isometry3::from_parts(
                    Translation3::from(s.a.translation.vector / 1000.0),
                    s.a.rotation,
                ),
                b: s.b,
            })
            .collect();
        assert!(matches!(
            calibrate(&metres, 4),
            Err(CalibrationError::Units(_))
        ));
    }
}
