//! The tool state of the thesis' filter and its manifold operations.
//!
//! `X = (p, v, q, w)`: position (mm, tracker frame), linear velocity (mm/s, tracker frame),
//! orientation (unit quaternion, tracker <- tool) and angular velocity (rad/s, tool frame):
//! 13 numbers, 12 degrees of freedom. Errors live in the 12-dimensional tangent space
//! `d = [dp, dv, dtheta, dw]`, with the rotation error in the tool (body) frame:
//!
//! - boxplus: `X [+] d = (p + dp, v + dv, q * Exp(dtheta), w + dw)`
//! - boxminus: `Y [-] X = (pY - pX, vY - vX, Log(qX^-1 * qY), wY - wX)`
//!
//! `Log` returns the shortest rotation, so `q` and `-q` (the same rotation) give the same
//! error. Everything is `f64`: in `f32` the exponential map treats angles below ~2.4e-7 rad
//! as zero and sigma points collapse.

use nalgebra::{Isometry3, SVector, Translation3, UnitQuaternion, Vector3};

/// A tangent-space error `[dp, dv, dtheta, dw]`.
pub type Tangent = SVector<f64, 12>;

/// Index of the position block in a [`Tangent`].
pub const P: usize = 0;
/// Index of the velocity block.
pub const V: usize = 3;
/// Index of the rotation block (tool frame).
pub const THETA: usize = 6;
/// Index of the angular-velocity block (tool frame).
pub const W: usize = 9;

/// The state of one tracked tool (see the module documentation).
///
/// ```
/// use nalgebra::{UnitQuaternion, Vector3};
/// use posebus_math::state::{Tangent, ToolState};
/// let x = ToolState::at_rest(Vector3::new(0.0, 0.0, -1500.0), UnitQuaternion::identity());
/// let d = Tangent::from_fn(|i, _| 0.01 * (i as f64 + 1.0));
/// let y = x.boxplus(&d);
/// assert!((y.boxminus(&x) - d).norm() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolState {
    /// Position of the tool origin, tracker frame, mm.
    pub position_mm: Vector3<f64>,
    /// Linear velocity, tracker frame, mm/s.
    pub velocity_mm_s: Vector3<f64>,
    /// Orientation: tracker <- tool.
    pub orientation: UnitQuaternion<f64>,
    /// Angular velocity, tool frame, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
}

impl ToolState {
    /// A tool at `position_mm` with `orientation`, not moving.
    pub fn at_rest(position_mm: Vector3<f64>, orientation: UnitQuaternion<f64>) -> Self {
        Self {
            position_mm,
            velocity_mm_s: Vector3::zeros(),
            orientation,
            angular_velocity_rad_s: Vector3::zeros(),
        }
    }

    /// `self [+] d`.
    pub fn boxplus(&self, d: &Tangent) -> Self {
        Self {
            position_mm: self.position_mm + d.fixed_rows::<3>(P),
            velocity_mm_s: self.velocity_mm_s + d.fixed_rows::<3>(V),
            orientation: self.orientation
                * UnitQuaternion::from_scaled_axis(d.fixed_rows::<3>(THETA).into_owned()),
            angular_velocity_rad_s: self.angular_velocity_rad_s + d.fixed_rows::<3>(W),
        }
    }

    /// `self [-] base`: the tangent error that takes `base` to `self`.
    pub fn boxminus(&self, base: &Self) -> Tangent {
        let mut d = Tangent::zeros();
        d.fixed_rows_mut::<3>(P)
            .copy_from(&(self.position_mm - base.position_mm));
        d.fixed_rows_mut::<3>(V)
            .copy_from(&(self.velocity_mm_s - base.velocity_mm_s));
        d.fixed_rows_mut::<3>(THETA)
            .copy_from(&(base.orientation.inverse() * self.orientation).scaled_axis());
        d.fixed_rows_mut::<3>(W)
            .copy_from(&(self.angular_velocity_rad_s - base.angular_velocity_rad_s));
        d
    }

    /// The constant-velocity process model over `dt_s` seconds:
    /// `p' = p + v dt, v' = v, q' = q * Exp(w dt), w' = w`.
    pub fn predict(&self, dt_s: f64) -> Self {
        Self {
            position_mm: self.position_mm + self.velocity_mm_s * dt_s,
            velocity_mm_s: self.velocity_mm_s,
            orientation: self.orientation
                * UnitQuaternion::from_scaled_axis(self.angular_velocity_rad_s * dt_s),
            angular_velocity_rad_s: self.angular_velocity_rad_s,
        }
    }

    /// The pose tracker <- tool.
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position_mm), self.orientation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn state(values: &[f64; 13]) -> ToolState {
        ToolState {
            position_mm: Vector3::new(values[0], values[1], values[2]),
            velocity_mm_s: Vector3::new(values[3], values[4], values[5]),
            orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                values[6], values[7], values[8],
            )),
            angular_velocity_rad_s: Vector3::new(values[9], values[10], values[11]),
        }
    }

    proptest! {
        #[test]
        fn boxplus_then_boxminus_returns_the_error(
            base in proptest::array::uniform13(-3.0..3.0f64),
            d in proptest::array::uniform12(-1.5..1.5f64),
        ) {
            let x = state(&base);
            let d = Tangent::from_row_slice(&d);
            prop_assert!((x.boxplus(&d).boxminus(&x) - d).norm() < 1e-9);
        }

        #[test]
        fn boxminus_then_boxplus_returns_the_state(
            a in proptest::array::uniform13(-3.0..3.0f64),
            b in proptest::array::uniform13(-3.0..3.0f64),
        ) {
            let (x, y) = (state(&a), state(&b));
            let back = x.boxplus(&y.boxminus(&x));
            prop_assert!((back.position_mm - y.position_mm).norm() < 1e-9);
            prop_assert!(back.orientation.angle_to(&y.orientation) < 1e-9);
        }

        #[test]
        fn q_and_minus_q_are_the_same_state(a in proptest::array::uniform13(-3.0..3.0f64)) {
            let x = state(&a);
            let mut flipped = x;
            flipped.orientation = UnitQuaternion::new_unchecked(-x.orientation.into_inner());
            prop_assert!(flipped.boxminus(&x).norm() < 1e-9);
            prop_assert!(x.boxminus(&flipped).norm() < 1e-9);
        }
    }

    #[test]
    fn prediction_integrates_constant_velocities() {
        let mut x = ToolState::at_rest(Vector3::zeros(), UnitQuaternion::identity());
        x.velocity_mm_s = Vector3::new(100.0, 0.0, 0.0);
        x.angular_velocity_rad_s = Vector3::new(0.0, 0.0, 1.0);
        let y = (0..100).fold(x, |s, _| s.predict(0.01));
        assert!((y.position_mm.x - 100.0).abs() < 1e-9);
        assert!((y.orientation.angle() - 1.0).abs() < 1e-9);
    }
}
