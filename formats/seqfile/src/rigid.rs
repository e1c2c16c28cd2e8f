//! Transforms as rigid motions: a recorded 4x4 matrix checked and turned into an
//! [`Isometry3`], and back.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};

use crate::frame::{TransformRecord, TransformStatus};

/// How far a recorded matrix may be from a rigid motion and still be taken as one: the
/// largest deviation of `RᵀR` from the identity and of the bottom row from `0 0 0 1`.
/// Real PLUS recordings, written with six significant digits, deviate by up to about 5e-4.
pub const DEFAULT_RIGID_TOLERANCE: f64 = 1e-2;

/// Why a recorded matrix is not a rigid motion.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum RigidTransformError {
    /// A number of the matrix is NaN or infinite.
    #[error("the matrix holds a NaN or infinite number")]
    NotFinite,
    /// The bottom row is not `0 0 0 1`.
    #[error("the bottom row is off `0 0 0 1` by {deviation}")]
    BottomRow {
        /// The largest deviation of an entry.
        deviation: f64,
    },
    /// The upper-left 3x3 block is not orthonormal (it scales or shears).
    #[error("the rotation part is not orthonormal: RᵀR is off the identity by {deviation}")]
    NotOrthonormal {
        /// The largest deviation of an entry of `RᵀR` from the identity.
        deviation: f64,
    },
    /// The upper-left 3x3 block mirrors (its determinant is negative).
    #[error("the rotation part is a reflection (determinant {determinant})")]
    Reflection {
        /// The determinant of the 3x3 block.
        determinant: f64,
    },
}

impl TransformRecord {
    /// The transform as a rigid motion, re-orthonormalized (the nearest rotation to the
    /// recorded 3x3 block), if it is one within [`DEFAULT_RIGID_TOLERANCE`].
    ///
    /// # Errors
    /// A [`RigidTransformError`] saying why the matrix is not rigid.
    pub fn to_isometry(&self) -> Result<Isometry3<f64>, RigidTransformError> {
        self.to_isometry_with_tolerance(DEFAULT_RIGID_TOLERANCE)
    }

    /// As [`to_isometry`](Self::to_isometry) with another tolerance.
    ///
    /// # Errors
    /// A [`RigidTransformError`] saying why the matrix is not rigid.
    pub fn to_isometry_with_tolerance(
        &self,
        tolerance: f64,
    ) -> Result<Isometry3<f64>, RigidTransformError> {
        let m = &self.matrix;
        if m.iter().any(|x| !x.is_finite()) {
            return Err(RigidTransformError::NotFinite);
        }
        let bottom = [m[12].abs(), m[13].abs(), m[14].abs(), (m[15] - 1.0).abs()];
        let deviation = bottom.into_iter().fold(0.0, f64::max);
        if deviation > tolerance {
            return Err(RigidTransformError::BottomRow { deviation });
        }
        let block = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let deviation = (block.transpose() * block - Matrix3::identity()).amax();
        if deviation > tolerance {
            return Err(RigidTransformError::NotOrthonormal { deviation });
        }
        let determinant = block.determinant();
        if determinant <= 0.0 {
            return Err(RigidTransformError::Reflection { determinant });
        }
        // The nearest rotation in the Frobenius norm is U Vᵀ of the block's SVD; the block is
        // nearly orthonormal with a positive determinant, so U Vᵀ is a proper rotation.
        let svd = block.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(RigidTransformError::NotOrthonormal { deviation });
        };
        let rotation = Rotation3::from_matrix_unchecked(u * v_t);
        Ok(Isometry3::from_parts(
            Translation3::new(m[3], m[7], m[11]),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ))
    }

    /// The record of a rigid motion with the given status.
    pub fn from_isometry(pose: &Isometry3<f64>, status: Option<TransformStatus>) -> Self {
        let h = pose.to_homogeneous();
        let mut matrix = [0.0; 16];
        for (row, chunk) in matrix.chunks_exact_mut(4).enumerate() {
            for (column, slot) in chunk.iter_mut().enumerate() {
                *slot = h[(row, column)];
            }
        }
        TransformRecord { matrix, status }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn record(matrix: [f64; 16]) -> TransformRecord {
        TransformRecord {
            matrix,
            status: Some(TransformStatus::Ok),
        }
    }

    #[test]
    fn a_recorded_rotation_becomes_the_same_isometry() {
        let pose = Isometry3::new(
            Vector3::new(199.1, -30.1, 7.7),
            Vector3::new(0.3, -1.2, 2.0),
        );
        let back = TransformRecord::from_isometry(&pose, None)
            .to_isometry()
            .expect("rigid");
        assert!((back.to_homogeneous() - pose.to_homogeneous()).amax() < 1e-12);
    }

    #[test]
    fn six_digit_matrices_are_reorthonormalized() {
        // StylusToTracker of WaterTankBottomTranslationTrackerBuffer, frame 0.
        let m = [
            -0.0644998,
            -0.560623,
            -0.825585,
            505.42,
            -0.997898,
            0.0363462,
            0.0535242,
            -128.476,
            2.84176e-005,
            0.827331,
            -0.561751,
            77.9115,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        let pose = record(m).to_isometry().expect("rigid");
        let r = pose.rotation.to_rotation_matrix().into_inner();
        assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12);
        assert!((r[(1, 0)] - m[4]).abs() < 1e-4);
        assert_eq!(
            pose.translation.vector,
            Vector3::new(505.42, -128.476, 77.9115)
        );
    }

    #[test]
    fn scaled_mirrored_or_projective_matrices_are_refused() {
        let mut scaled = [0.0; 16];
        for i in [0, 5, 10] {
            scaled[i] = 0.2;
        }
        scaled[15] = 1.0;
        assert!(matches!(
            record(scaled).to_isometry(),
            Err(RigidTransformError::NotOrthonormal { .. })
        ));
        let mut mirrored = [0.0; 16];
        (mirrored[0], mirrored[5], mirrored[10], mirrored[15]) = (1.0, 1.0, -1.0, 1.0);
        assert!(matches!(
            record(mirrored).to_isometry(),
            Err(RigidTransformError::Reflection { .. })
        ));
        let mut projective = mirrored;
        (projective[10], projective[14]) = (1.0, 0.5);
        assert!(matches!(
            record(projective).to_isometry(),
            Err(RigidTransformError::BottomRow { .. })
        ));
        let mut nan = projective;
        nan[3] = f64::NAN;
        assert_eq!(
            record(nan).to_isometry(),
            Err(RigidTransformError::NotFinite)
        );
    }
}
