//! IMU-to-tool calibration from a recording of the tool moving freely: the optical
//! tracker's poses of the tool and the IMU's samples, each on its own time stamps.
//!
//! 1. **Time offset**: the lag of the IMU's angular rate magnitude behind the tool's (from
//!    consecutive optical orientations), by [`temporal::estimate_lag`]: magnitudes do not
//!    depend on the unknown rotation.
//! 2. **Rotation** `tool_from_imu`: hand-eye `A X = X B` ([`hand_eye::calibrate`]) on
//!    relative motions over half a second: `A` the tool's rotation from optical poses, `B`
//!    the IMU's, integrated from its rate samples over the same (shifted) interval.
//! 3. **Gyroscope bias**: the mean of what the IMU reads beyond the tool's rate in its frame.
//! 4. **Gravity, accelerometer bias and lever arm**, by linear least squares on
//!    `X f - R^T p'' = ([alpha]x + [omega]x^2) l - R^T g + b`: `f` the specific force (smoothed
//!    over the same window as the optical fits), `R`, `p''`, `omega`, `alpha` from local
//!    quadratic fits of the optical poses, `l` the IMU's origin in the tool frame, `g` gravity
//!    in the tracker frame, `b` the accelerometer bias in the tool frame. The lever arm is
//!    observable only with fast rotation; when its standard deviation (from the fit's
//!    residual) exceeds [`LEVER_ARM_OBSERVABLE_MM`] it is not reported and the system is
//!    solved without it.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

use super::temporal::{LagOptions, Signal, estimate_lag};
use super::{CalibrationError, hand_eye};

/// A lever arm with a larger standard deviation than this is reported as not observable, mm.
pub const LEVER_ARM_OBSERVABLE_MM: f64 = 3.0;
/// The span of the relative motions given to the hand-eye solver, s.
const MOTION_SPAN_S: f64 = 0.5;
/// Half-width of the local fits that give accelerations, s.
const FIT_HALF_WIDTH_S: f64 = 0.15;
/// Half-width of the local fits that give the tool's angular velocity, s.
const RATE_HALF_WIDTH_S: f64 = 0.05;
/// The largest IMU-to-optical lag searched, s.
const MAX_LAG_S: f64 = 0.25;

/// One optical pose of the tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolPose {
    /// Measurement time, s.
    pub t_s: f64,
    /// The tool in the tracker frame.
    pub tracker_from_tool: Isometry3<f64>,
}

/// One IMU sample, in its sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Measurement time, s (the IMU's own stamps on the host clock).
    pub t_s: f64,
    /// Angular velocity, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
    /// Specific force, mm/s^2.
    pub specific_force_mm_s2: Vector3<f64>,
}

/// What [`calibrate`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuCalibration {
    /// How much later the IMU stamps the same motion than the optical tracker, s: subtract
    /// it from the IMU's times to align them.
    pub imu_lag_s: f64,
    /// The lag's score (peak normalized cross-correlation of the rate magnitudes).
    pub lag_quality: f64,
    /// The IMU's sensor frame in the tool frame: its rotation.
    pub tool_from_imu: UnitQuaternion<f64>,
    /// The IMU's origin in the tool frame, mm, when observable.
    pub lever_arm_mm: Option<Vector3<f64>>,
    /// Standard deviation of the lever arm's estimate (its largest axis), mm.
    pub lever_arm_sigma_mm: f64,
    /// Gyroscope bias, IMU frame, rad/s.
    pub gyro_bias_rad_s: Vector3<f64>,
    /// Gravity in the tracker frame, mm/s^2.
    pub gravity_tracker_mm_s2: Vector3<f64>,
    /// Accelerometer bias, IMU frame, mm/s^2.
    pub accel_bias_mm_s2: Vector3<f64>,
    /// RMS of the tool's rate minus the calibrated IMU's, rad/s.
    pub rate_residual_rad_s: f64,
    /// RMS of the specific force model's residual, mm/s^2.
    pub force_residual_mm_s2: f64,
    /// Relative motions the rotation rests on.
    pub motions_used: usize,
}

/// Calibrates the IMU against the tool's optical poses (see the module docs).
///
/// # Errors
/// [`CalibrationError`]: too few poses or samples, too little motion, motions about one
/// axis, or a lag the search cannot find.
pub fn calibrate(
    poses: &[ToolPose],
    imu: &[ImuReading],
) -> Result<ImuCalibration, CalibrationError> {
    if poses.len() < 100 || imu.len() < 100 {
        return Err(CalibrationError::TooFewStations {
            found: poses.len().min(imu.len()),
            needed: 100,
            advice: "record at least 10 s of the tool turning about different axes",
        });
    }
    // 1. The lag, on rate magnitudes.
    let optical_rates = optical_rates(poses);
    let first = Signal::new(
        optical_rates.iter().map(|(t, _)| *t).collect(),
        optical_rates.iter().map(|(_, w)| w.norm()).collect(),
    )
    .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    let second = Signal::new(
        imu.iter().map(|s| s.t_s).collect(),
        imu.iter()
            .map(|s| s.angular_velocity_rad_s.norm())
            .collect(),
    )
    .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    let options = LagOptions {
        max_lag_s: MAX_LAG_S,
        min_swing_first: 0.05,
        min_swing_second: 0.05,
        polarity: Some(super::temporal::Polarity::Same),
        ..LagOptions::default()
    };
    let lag = estimate_lag(&first, &second, &options)
        .map_err(|e| CalibrationError::Degenerate(format!("the rate magnitudes: {e}")))?;
    let imu_lag_s = lag.lag_s;
    let aligned: Vec<ImuReading> = imu
        .iter()
        .map(|s| ImuReading {
            t_s: s.t_s - imu_lag_s,
            ..*s
        })
        .collect();

    // 2. and 3. The rotation from relative motions, then the gyroscope bias with it; once
    // more with the motions integrated less that bias (over half a second, a bias of
    // 0.2 deg/s tilts every motion's axis by a tenth of a degree the same way).
    let (mut x, mut motions_used, mut gyro_bias) =
        (UnitQuaternion::identity(), 0, Vector3::zeros());
    for _ in 0..2 {
        let motions = relative_motions(poses, &aligned, gyro_bias);
        x = hand_eye::calibrate(&motions)?.rotation;
        motions_used = motions.len();
        gyro_bias = mean_rate_excess(&optical_rates, &aligned, &x)?;
    }
    let pairs: Vec<(Vector3<f64>, Vector3<f64>)> = optical_rates
        .iter()
        .filter_map(|(t, w_tool)| {
            interpolate(&aligned, *t, |s| s.angular_velocity_rad_s).map(|w_imu| (*w_tool, w_imu))
        })
        .collect();
    let rate_residual = (pairs
        .iter()
        .map(|(w_tool, w_imu)| (w_tool - x * (w_imu - gyro_bias)).norm_squared())
        .sum::<f64>()
        / pairs.len() as f64)
        .sqrt();

    // 4. Gravity, accelerometer bias and lever arm.
    let rows = force_rows(poses, &aligned, &x);
    if rows.len() < 20 {
        return Err(CalibrationError::TooFewStations {
            found: rows.len(),
            needed: 20,
            advice: "record a longer stretch where the tracker sees the tool throughout",
        });
    }
    let full = solve_force(&rows, true)?;
    let lever_arm_sigma_mm = full.sigma_lever;
    let (solution, lever_arm_mm) = if lever_arm_sigma_mm <= LEVER_ARM_OBSERVABLE_MM {
        let lever = full.lever;
        (full, Some(lever))
    } else {
        (solve_force(&rows, false)?, None)
    };
    Ok(ImuCalibration {
        imu_lag_s,
        lag_quality: lag.quality,
        tool_from_imu: x,
        lever_arm_mm,
        lever_arm_sigma_mm,
        gyro_bias_rad_s: gyro_bias,
        gravity_tracker_mm_s2: solution.gravity,
        accel_bias_mm_s2: x.inverse() * solution.bias_tool,
        rate_residual_rad_s: rate_residual,
        force_residual_mm_s2: solution.residual,
        motions_used,
    })
}

/// Pairs of the same relative motion over half a second, every quarter second: the tool's
/// rotation from its optical poses, the IMU's integrated from its rates less `bias`.
fn relative_motions(
    poses: &[ToolPose],
    imu: &[ImuReading],
    bias: Vector3<f64>,
) -> Vec<(Isometry3<f64>, Isometry3<f64>)> {
    let mut motions = Vec::new();
    let mut i = 0;
    while i < poses.len() {
        let Some(j) = (i..poses.len()).find(|&j| poses[j].t_s >= poses[i].t_s + MOTION_SPAN_S)
        else {
            break;
        };
        if let Some(b) = integrate_rate(imu, poses[i].t_s, poses[j].t_s, bias) {
            let a =
                poses[i].tracker_from_tool.rotation.inverse() * poses[j].tracker_from_tool.rotation;
            motions.push((rotation_only(a), rotation_only(b)));
        }
        let next = poses[i].t_s + MOTION_SPAN_S / 2.0;
        i = (i..poses.len())
            .find(|&k| poses[k].t_s >= next)
            .unwrap_or(poses.len());
    }
    motions
}

/// The mean of what the IMU reads beyond the tool's rate (in the IMU frame): its bias.
fn mean_rate_excess(
    optical_rates: &[(f64, Vector3<f64>)],
    imu: &[ImuReading],
    x: &UnitQuaternion<f64>,
) -> Result<Vector3<f64>, CalibrationError> {
    let excess: Vec<Vector3<f64>> = optical_rates
        .iter()
        .filter_map(|(t, w_tool)| {
            interpolate(imu, *t, |s| s.angular_velocity_rad_s).map(|w| w - x.inverse() * w_tool)
        })
        .collect();
    if excess.is_empty() {
        return Err(CalibrationError::Degenerate(
            "the IMU's samples do not overlap the poses".into(),
        ));
    }
    Ok(excess.iter().sum::<Vector3<f64>>() / excess.len() as f64)
}

fn rotation_only(q: UnitQuaternion<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::identity(), q)
}

/// The tool's angular velocity (tool frame) at each pose with a full window around it: the
/// slope of a local quadratic fit of the rotation vectors (relative to the pose's own
/// orientation) over [`RATE_HALF_WIDTH_S`] each side, which averages the optical noise out.
fn optical_rates(poses: &[ToolPose]) -> Vec<(f64, Vector3<f64>)> {
    let mut rates = Vec::with_capacity(poses.len());
    let mut start = 0;
    for (k, pose) in poses.iter().enumerate() {
        while poses[start].t_s < pose.t_s - RATE_HALF_WIDTH_S {
            start += 1;
        }
        let end = poses[k..]
            .iter()
            .position(|p| p.t_s > pose.t_s + RATE_HALF_WIDTH_S)
            .map_or(poses.len(), |n| k + n);
        let window = &poses[start..end];
        if window.len() < 5
            || window[0].t_s > pose.t_s - 0.8 * RATE_HALF_WIDTH_S
            || window[window.len() - 1].t_s < pose.t_s + 0.8 * RATE_HALF_WIDTH_S
        {
            continue;
        }
        let r0 = pose.tracker_from_tool.rotation;
        let times: Vec<f64> = window.iter().map(|p| p.t_s - pose.t_s).collect();
        let rotations: Vec<Vector3<f64>> = window
            .iter()
            .map(|p| (r0.inverse() * p.tracker_from_tool.rotation).scaled_axis())
            .collect();
        if let Some((_, omega, _)) = quadratic_fit(&times, &rotations) {
            rates.push((pose.t_s, omega));
        }
    }
    rates
}

/// A quantity of the IMU's samples linearly interpolated at `t_s` (`None` outside them).
fn interpolate(
    imu: &[ImuReading],
    t_s: f64,
    value: impl Fn(&ImuReading) -> Vector3<f64>,
) -> Option<Vector3<f64>> {
    let k = imu.partition_point(|s| s.t_s <= t_s);
    if k == 0 || k >= imu.len() {
        return None;
    }
    let (a, b) = (&imu[k - 1], &imu[k]);
    let u = (t_s - a.t_s) / (b.t_s - a.t_s);
    Some(value(a) * (1.0 - u) + value(b) * u)
}

/// The IMU's rotation from `from_s` to `to_s` (its frame), integrated from its rates less
/// `bias`; `None` when the samples do not cover the interval.
fn integrate_rate(
    imu: &[ImuReading],
    from_s: f64,
    to_s: f64,
    bias: Vector3<f64>,
) -> Option<UnitQuaternion<f64>> {
    let start = imu.partition_point(|s| s.t_s <= from_s);
    if start == 0 || imu.last()?.t_s < to_s {
        return None;
    }
    let mut q = UnitQuaternion::identity();
    let mut t = from_s;
    let mut k = start;
    while t < to_s {
        let next = imu.get(k).map_or(to_s, |s| s.t_s.min(to_s));
        let mid = 0.5 * (t + next);
        let w = interpolate(imu, mid, |s| s.angular_velocity_rad_s)? - bias;
        q *= UnitQuaternion::from_scaled_axis(w * (next - t));
        t = next;
        k += 1;
    }
    Some(q)
}

/// One equation of step 4: `lhs = [A_l | -R^T | I] [l; g; b]`.
struct ForceRow {
    /// `[alpha]x + [omega]x^2`.
    lever: Matrix3<f64>,
    /// `R^T` (tool from tracker).
    tool_from_tracker: Matrix3<f64>,
    /// `X f - R^T p''`.
    lhs: Vector3<f64>,
}

/// The equations of step 4 at every pose with a full fitting window: the tool's motion from
/// local quadratic fits of positions and rotation vectors, the IMU's force averaged over
/// the same window.
fn force_rows(poses: &[ToolPose], imu: &[ImuReading], x: &UnitQuaternion<f64>) -> Vec<ForceRow> {
    let mut rows = Vec::new();
    let stride = (poses.len() / 400).max(1);
    for centre in (0..poses.len()).step_by(stride) {
        let t0 = poses[centre].t_s;
        let window: Vec<&ToolPose> = poses
            .iter()
            .filter(|p| (p.t_s - t0).abs() <= FIT_HALF_WIDTH_S)
            .collect();
        if window.len() < 9
            || window
                .first()
                .is_none_or(|p| p.t_s > t0 - 0.8 * FIT_HALF_WIDTH_S)
            || window
                .last()
                .is_none_or(|p| p.t_s < t0 + 0.8 * FIT_HALF_WIDTH_S)
        {
            continue;
        }
        let r0 = poses[centre].tracker_from_tool.rotation;
        let times: Vec<f64> = window.iter().map(|p| p.t_s - t0).collect();
        let positions: Vec<Vector3<f64>> = window
            .iter()
            .map(|p| p.tracker_from_tool.translation.vector)
            .collect();
        let rotations: Vec<Vector3<f64>> = window
            .iter()
            .map(|p| (r0.inverse() * p.tracker_from_tool.rotation).scaled_axis())
            .collect();
        let (Some((_, _, p_acc)), Some((_, omega, alpha))) = (
            quadratic_fit(&times, &positions),
            quadratic_fit(&times, &rotations),
        ) else {
            continue;
        };
        let forces: Vec<Vector3<f64>> = imu
            .iter()
            .filter(|s| (s.t_s - t0).abs() <= FIT_HALF_WIDTH_S)
            .map(|s| s.specific_force_mm_s2)
            .collect();
        let Some((force, _, _)) = quadratic_fit(
            &imu.iter()
                .filter(|s| (s.t_s - t0).abs() <= FIT_HALF_WIDTH_S)
                .map(|s| s.t_s - t0)
                .collect::<Vec<_>>(),
            &forces,
        ) else {
            continue;
        };
        let rt = r0.inverse().to_rotation_matrix().into_inner();
        let w = omega.cross_matrix();
        rows.push(ForceRow {
            lever: alpha.cross_matrix() + w * w,
            tool_from_tracker: rt,
            lhs: x * force - rt * p_acc,
        });
    }
    rows
}

/// Least squares `y(t) = c + v t + a t^2 / 2` per axis: the value, first and second
/// derivatives at `t = 0`.
fn quadratic_fit(
    t: &[f64],
    y: &[Vector3<f64>],
) -> Option<(Vector3<f64>, Vector3<f64>, Vector3<f64>)> {
    if t.len() < 3 {
        return None;
    }
    let design = DMatrix::from_fn(t.len(), 3, |i, j| match j {
        0 => 1.0,
        1 => t[i],
        _ => 0.5 * t[i] * t[i],
    });
    let svd = design.svd(true, true);
    let mut out = [Vector3::zeros(); 3];
    for axis in 0..3 {
        let rhs = DVector::from_iterator(t.len(), y.iter().map(|v| v[axis]));
        let c = svd.solve(&rhs, 1e-12).ok()?;
        for (k, slot) in out.iter_mut().enumerate() {
            slot[axis] = c[k];
        }
    }
    Some((out[0], out[1], out[2]))
}

struct ForceSolution {
    lever: Vector3<f64>,
    sigma_lever: f64,
    gravity: Vector3<f64>,
    bias_tool: Vector3<f64>,
    residual: f64,
}

fn solve_force(rows: &[ForceRow], with_lever: bool) -> Result<ForceSolution, CalibrationError> {
    let offset = if with_lever { 3 } else { 0 };
    let unknowns = offset + 6;
    let mut design = DMatrix::<f64>::zeros(3 * rows.len(), unknowns);
    let mut rhs = DVector::<f64>::zeros(3 * rows.len());
    for (k, row) in rows.iter().enumerate() {
        if with_lever {
            design.view_mut((3 * k, 0), (3, 3)).copy_from(&row.lever);
        }
        design
            .view_mut((3 * k, offset), (3, 3))
            .copy_from(&(-row.tool_from_tracker));
        design
            .view_mut((3 * k, offset + 3), (3, 3))
            .copy_from(&Matrix3::identity());
        rhs.rows_mut(3 * k, 3).copy_from(&row.lhs);
    }
    let svd = design.clone().svd(true, true);
    let smallest = svd.singular_values.min();
    if smallest < 1e-9 * svd.singular_values.max() {
        return Err(CalibrationError::Degenerate(
            "gravity and the accelerometer bias cannot be told apart: turn the tool through larger angles"
                .into(),
        ));
    }
    let solution = svd
        .solve(&rhs, 1e-12)
        .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    let residuals = &design * &solution - &rhs;
    let dof = (rhs.len() - unknowns).max(1) as f64;
    let variance = residuals.norm_squared() / dof;
    let sigma_lever = if with_lever {
        let normal = design.transpose() * &design;
        match normal.try_inverse() {
            Some(inverse) => (0..3)
                .map(|i| (inverse[(i, i)] * variance).sqrt())
                .fold(0.0, f64::max),
            None => f64::INFINITY,
        }
    } else {
        f64::INFINITY
    };
    let v = |i: usize| Vector3::new(solution[i], solution[i + 1], solution[i + 2]);
    Ok(ForceSolution {
        lever: if with_lever { v(0) } else { Vector3::zeros() },
        sigma_lever,
        gravity: v(offset),
        bias_tool: v(offset + 3),
        residual: (residuals.norm_squared() / rows.len() as f64 / 3.0).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9_806.65;

    /// A tool turning about every axis (fast enough for the lever arm) and moving.
    fn tool_pose(t: f64) -> Isometry3<f64> {
        let rotvec = Vector3::new(
            0.6 * (2.1 * t).sin(),
            0.5 * (1.7 * t + 1.0).sin(),
            0.4 * (2.9 * t + 2.0).sin(),
        );
        let p = Vector3::new(80.0 * (0.9 * t).sin(), 50.0 * (1.3 * t).cos(), -1500.0);
        Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_scaled_axis(rotvec),
        )
    }

    fn recording(
        mount: &Isometry3<f64>,
        lag_s: f64,
        gyro_bias: Vector3<f64>,
        accel_bias: Vector3<f64>,
    ) -> (Vec<ToolPose>, Vec<ImuReading>) {
        let gravity = Vector3::new(0.0, -G, 0.0);
        let poses = (0..1200)
            .map(|k| {
                let t = k as f64 / 60.0;
                ToolPose {
                    t_s: t,
                    tracker_from_tool: tool_pose(t),
                }
            })
            .collect();
        let h = 1e-3;
        let imu = (0..20_000)
            .map(|k| {
                let t = k as f64 / 1000.0;
                let at = |t: f64| tool_pose(t) * mount;
                let (before, now, after) = (at(t - h), at(t), at(t + h));
                let acc = (after.translation.vector - 2.0 * now.translation.vector
                    + before.translation.vector)
                    / (h * h);
                let rate = (before.rotation.inverse() * after.rotation).scaled_axis() / (2.0 * h);
                ImuReading {
                    t_s: t + lag_s,
                    angular_velocity_rad_s: rate + gyro_bias,
                    specific_force_mm_s2: now.rotation.inverse() * (acc - gravity) + accel_bias,
                }
            })
            .collect();
        (poses, imu)
    }

    #[test]
    fn a_perfect_imu_gives_back_its_mount_lag_gravity_and_biases() {
        let mount = Isometry3::from_parts(
            Translation3::new(12.0, 35.0, -8.0),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        );
        let gyro_bias = Vector3::new(0.003, -0.002, 0.001);
        let accel_bias = Vector3::new(15.0, -20.0, 10.0);
        let (poses, imu) = recording(&mount, 0.012, gyro_bias, accel_bias);
        let c = calibrate(&poses, &imu).unwrap();
        assert!((c.imu_lag_s - 0.012).abs() < 0.0015, "{c:?}");
        assert!(c.tool_from_imu.angle_to(&mount.rotation) < 0.005, "{c:?}");
        assert!((c.gyro_bias_rad_s - gyro_bias).norm() < 0.002, "{c:?}");
        assert!(
            (c.gravity_tracker_mm_s2 - Vector3::new(0.0, -G, 0.0)).norm() < 30.0,
            "{c:?}"
        );
        assert!((c.accel_bias_mm_s2 - accel_bias).norm() < 30.0, "{c:?}");
        let lever = c.lever_arm_mm.expect("observable with this much rotation");
        assert!((lever - mount.translation.vector).norm() < 5.0, "{c:?}");
    }

    #[test]
    fn motion_about_one_axis_is_refused() {
        let poses: Vec<ToolPose> = (0..1200)
            .map(|k| {
                let t = k as f64 / 60.0;
                ToolPose {
                    t_s: t,
                    tracker_from_tool: Isometry3::from_parts(
                        Translation3::identity(),
                        UnitQuaternion::from_scaled_axis(Vector3::z() * (0.8 * (2.0 * t).sin())),
                    ),
                }
            })
            .collect();
        let imu: Vec<ImuReading> = (0..20_000)
            .map(|k| {
                let t = k as f64 / 1000.0;
                ImuReading {
                    t_s: t,
                    angular_velocity_rad_s: Vector3::z() * (1.6 * (2.0 * t).cos()),
                    specific_force_mm_s2: Vector3::new(0.0, G, 0.0),
                }
            })
            .collect();
        assert!(matches!(
            calibrate(&poses, &imu),
            Err(CalibrationError::Degenerate(_))
        ));
        assert!(calibrate(&poses[..50], &imu).is_err());
    }
}
