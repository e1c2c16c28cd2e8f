//! Building blocks shared by every sample: names, poses and time stamps.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::*;

use crate::NAME_LEN;
use crate::validate::{InvalidSample, check_pose};

/// A short UTF-8 name (tool, device, process), NUL-padded to [`NAME_LEN`] bytes.
///
/// # Example
/// ```
/// use posebus_shm_schema::Name;
/// let name = Name::new("pointer").unwrap();
/// assert_eq!(name.as_str(), Some("pointer"));
/// assert!(Name::new("a name that is far too long to fit in 32 bytes").is_err());
/// ```
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, Hash, ZeroCopySend, Pod, Zeroable)]
#[type_name("posebus.Name.v1")]
pub struct Name {
    /// The UTF-8 bytes, followed by NUL bytes up to the end.
    pub bytes: [u8; NAME_LEN],
}

/// Why a string cannot be a [`Name`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NameError {
    /// Longer than [`NAME_LEN`] bytes.
    TooLong,
    /// Empty, or contains a NUL byte.
    Invalid,
}

impl core::fmt::Display for NameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            NameError::TooLong => write!(f, "name is longer than {NAME_LEN} bytes"),
            NameError::Invalid => write!(f, "name is empty or contains a NUL byte"),
        }
    }
}

// Hand-written rather than thiserror: the schema crate depends on nothing but iceoryx2.
impl std::error::Error for NameError {}

impl Name {
    /// The empty name (all NUL), used for unused slots.
    pub const EMPTY: Self = Self {
        bytes: [0; NAME_LEN],
    };

    /// Makes a name from a string of 1 to [`NAME_LEN`] bytes without NUL.
    ///
    /// # Errors
    /// [`NameError::TooLong`] or [`NameError::Invalid`].
    pub fn new(s: &str) -> Result<Self, NameError> {
        if s.len() > NAME_LEN {
            return Err(NameError::TooLong);
        }
        if s.is_empty() || s.as_bytes().contains(&0) {
            return Err(NameError::Invalid);
        }
        let mut bytes = [0; NAME_LEN];
        bytes[..s.len()].copy_from_slice(s.as_bytes());
        Ok(Self { bytes })
    }

    /// The name as a string, or `None` if the bytes are not UTF-8 followed by NUL padding.
    pub fn as_str(&self) -> Option<&str> {
        let len = self.bytes.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
        if self.bytes[len..].iter().any(|&b| b != 0) {
            return None;
        }
        core::str::from_utf8(&self.bytes[..len]).ok()
    }

    /// Whether this is the empty name.
    pub fn is_empty(&self) -> bool {
        self.bytes[0] == 0
    }
}

impl core::fmt::Debug for Name {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.as_str() {
            Some(s) => write!(f, "{s:?}"),
            None => write!(f, "{:?}", self.bytes),
        }
    }
}

/// A rigid transform: a position in millimetres and a unit quaternion `(w, x, y, z)`.
///
/// As a field named `a_from_b` it maps coordinates of frame `b` into frame `a`:
/// `p_a = R(q) * p_b + position_mm`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("posebus.Pose.v1")]
pub struct Pose {
    /// Translation in millimetres.
    pub position_mm: [f64; 3],
    /// Unit quaternion `(w, x, y, z)`.
    pub orientation_wxyz: [f64; 4],
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        position_mm: [0.0; 3],
        orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };

    /// Checks that the values are finite, within range, and the quaternion is unit.
    ///
    /// # Errors
    /// The first violation found, naming `field`.
    pub fn validate(&self, field: &'static str) -> Result<(), InvalidSample> {
        check_pose(self, field)
    }
}

/// The time stamps and counters every stream sample carries (see "Time" in DESIGN.md).
///
/// All times are nanoseconds of the host's `CLOCK_MONOTONIC`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, Pod, Zeroable)]
#[type_name("posebus.Stamp.v1")]
pub struct Stamp {
    /// Per-channel sequence number: 0 for the first sample a publisher sends, +1 for each
    /// next one. A gap means samples were lost; a smaller number means the publisher restarted.
    pub seq: u64,
    /// Best estimate of when the physical measurement happened (device frame counter through
    /// a jitter filter, minus the device latency found by temporal calibration).
    pub t_meas_ns: u64,
    /// When the driver read the bytes of this sample from the device.
    pub t_arrival_ns: u64,
    /// When the sample was handed to shared memory.
    pub t_publish_ns: u64,
    /// The device's own frame counter, unwrapped to 64 bits (0 if the device has none).
    pub device_frame: u64,
}

impl Stamp {
    /// All zero: the publisher fills `seq` and `t_publish_ns`, the driver the rest.
    pub const ZERO: Self = Self {
        seq: 0,
        t_meas_ns: 0,
        t_arrival_ns: 0,
        t_publish_ns: 0,
        device_frame: 0,
    };

    /// Checks the time order: a measurement happens before its arrival, which happens before
    /// its publication, and none of them is zero.
    ///
    /// # Errors
    /// [`InvalidSample::TimeOrder`] or [`InvalidSample::MissingTime`].
    pub fn validate(&self) -> Result<(), InvalidSample> {
        if self.t_meas_ns == 0 || self.t_arrival_ns == 0 || self.t_publish_ns == 0 {
            return Err(InvalidSample::MissingTime);
        }
        if self.t_meas_ns > self.t_arrival_ns || self.t_arrival_ns > self.t_publish_ns {
            return Err(InvalidSample::TimeOrder);
        }
        Ok(())
    }
}
