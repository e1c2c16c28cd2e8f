//! Sample validation: what a consumer checks before it uses a sample.
//!
//! Shared memory can hold anything a buggy or foreign writer put there. Every consumer calls
//! the sample's `validate()` and counts a rejection instead of using a bad value. The error is
//! `Copy` and holds no strings, so the check costs nothing on a hot path.

use crate::{MAX_COORDINATE_MM, Pose, UNIT_QUATERNION_TOLERANCE};

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InvalidSample {
    /// A value that must be finite is NaN or infinite.
    NonFinite {
        /// The field holding it.
        field: &'static str,
    },
    /// A value lies outside its physical range (e.g. a coordinate beyond 100 m).
    OutOfRange {
        /// The field holding it.
        field: &'static str,
    },
    /// A quaternion's norm differs from 1 by more than [`UNIT_QUATERNION_TOLERANCE`].
    NotUnitQuaternion {
        /// The field holding it.
        field: &'static str,
    },
    /// A count exceeds the fixed capacity of its array.
    CountTooLarge {
        /// The count field.
        field: &'static str,
    },
    /// A bit mask names slots beyond its count.
    MaskBeyondCount {
        /// The mask field.
        field: &'static str,
    },
    /// A name is not UTF-8 followed by NUL padding, or is empty where one is required.
    BadName {
        /// The name field.
        field: &'static str,
    },
    /// A required time stamp is zero.
    MissingTime,
    /// Time stamps are out of order (measurement after arrival, or arrival after publish).
    TimeOrder,
    /// An enumeration field holds an unknown value.
    UnknownValue {
        /// The field holding it.
        field: &'static str,
    },
}

impl core::fmt::Display for InvalidSample {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::NonFinite { field } => write!(f, "{field} is not finite"),
            Self::OutOfRange { field } => write!(f, "{field} is out of range"),
            Self::NotUnitQuaternion { field } => write!(f, "{field} is not a unit quaternion"),
            Self::CountTooLarge { field } => write!(f, "{field} exceeds its capacity"),
            Self::MaskBeyondCount { field } => write!(f, "{field} names slots beyond its count"),
            Self::BadName { field } => write!(f, "{field} is not a valid name"),
            Self::MissingTime => write!(f, "a required time stamp is zero"),
            Self::TimeOrder => write!(f, "time stamps are out of order"),
            Self::UnknownValue { field } => write!(f, "{field} holds an unknown value"),
        }
    }
}

impl std::error::Error for InvalidSample {}

pub(crate) fn check_finite(values: &[f64], field: &'static str) -> Result<(), InvalidSample> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(InvalidSample::NonFinite { field })
    }
}

/// Finite values, each of magnitude at most `bound`.
pub(crate) fn check_bounded(
    values: &[f64],
    bound: f64,
    field: &'static str,
) -> Result<(), InvalidSample> {
    check_finite(values, field)?;
    if values.iter().all(|v| v.abs() <= bound) {
        Ok(())
    } else {
        Err(InvalidSample::OutOfRange { field })
    }
}

pub(crate) fn check_point(p: &[f64; 3], field: &'static str) -> Result<(), InvalidSample> {
    check_bounded(p, MAX_COORDINATE_MM, field)
}

/// A finite quaternion whose norm is 1 within [`UNIT_QUATERNION_TOLERANCE`].
pub(crate) fn check_unit_quaternion(
    q: &[f64; 4],
    field: &'static str,
) -> Result<(), InvalidSample> {
    check_finite(q, field)?;
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() <= UNIT_QUATERNION_TOLERANCE {
        Ok(())
    } else {
        Err(InvalidSample::NotUnitQuaternion { field })
    }
}

pub(crate) fn check_pose(pose: &Pose, field: &'static str) -> Result<(), InvalidSample> {
    check_point(&pose.position_mm, field)?;
    check_unit_quaternion(&pose.orientation_wxyz, field)
}

pub(crate) fn check_count(
    count: u32,
    capacity: usize,
    field: &'static str,
) -> Result<(), InvalidSample> {
    if count as usize <= capacity {
        Ok(())
    } else {
        Err(InvalidSample::CountTooLarge { field })
    }
}

pub(crate) fn check_mask(mask: u32, count: u32, field: &'static str) -> Result<(), InvalidSample> {
    let allowed = if count >= 32 {
        u32::MAX
    } else {
        (1u32 << count) - 1
    };
    if mask & !allowed == 0 {
        Ok(())
    } else {
        Err(InvalidSample::MaskBeyondCount { field })
    }
}

pub(crate) fn check_name(name: &crate::Name, field: &'static str) -> Result<(), InvalidSample> {
    match name.as_str() {
        Some(s) if !s.is_empty() => Ok(()),
        _ => Err(InvalidSample::BadName { field }),
    }
}
