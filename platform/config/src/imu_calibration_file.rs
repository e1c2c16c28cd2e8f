//! IMU calibration files: what `posebus calibrate imu --out F.toml` writes and a deployment
//! references (`[tools.imu_calibration] file = "..."`).
//!
//! ```toml
//! tool = "pointer"
//! imu = "posebus/imu/samples"
//! tool_from_imu = { orientation_wxyz = [0.9962, 0.001, 0.0866, -0.001], position_mm = [8.4, 40.5, -5.1] }
//! imu_lag_s = -0.0013
//! lag_quality = 0.98
//! gyro_bias_rad_s = [-0.0014, 0.0032, -0.0015]
//! accel_bias_mm_s2 = [2.7, 16.3, -0.3]
//! gravity_tracker_mm_s2 = [-18.0, -9794.5, -15.4]
//! ```
//!
//! `position_mm` (the lever arm) is left out when the recording did not determine it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{ConfigError, read_toml};

/// Standard gravity, mm/s^2.
const G: f64 = posebus_shm_schema::STANDARD_GRAVITY_MM_S2;
/// How far the calibrated gravity may be from standard gravity (local gravity varies by
/// 0.5 %, an accelerometer's scale by a fraction of a percent).
const GRAVITY_TOLERANCE: f64 = 0.02;
/// The lag correlation's least quality for a calibration to be trusted.
const MIN_LAG_QUALITY: f64 = 0.8;

/// The IMU's mount in the tool frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Unit quaternion `(w, x, y, z)`: the IMU's sensor frame in the tool frame.
    pub orientation_wxyz: [f64; 4],
    /// The IMU's origin in the tool frame, mm, when the calibration determined it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_mm: Option<[f64; 3]>,
}

/// The contents of an IMU calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuCalibrationFile {
    /// The tool it calibrates (checked against the tool that references it).
    pub tool: String,
    /// The IMU's channel in the recording it came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imu: Option<String>,
    /// The IMU's mount.
    pub tool_from_imu: Mount,
    /// How much later the IMU stamped the same motion than the optical tracker, s.
    pub imu_lag_s: f64,
    /// The lag correlation's peak (normalized cross-correlation).
    pub lag_quality: f64,
    /// Gyroscope bias at calibration, IMU frame, rad/s.
    pub gyro_bias_rad_s: [f64; 3],
    /// Accelerometer bias at calibration, IMU frame, mm/s^2.
    pub accel_bias_mm_s2: [f64; 3],
    /// Gravity in the optical tracker's frame, mm/s^2.
    pub gravity_tracker_mm_s2: [f64; 3],
}

/// A checked IMU calibration, as the deployment uses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuCalibration {
    /// The IMU's sensor frame in the tool frame (unit quaternion `(w, x, y, z)`).
    pub orientation_wxyz: [f64; 4],
    /// The IMU's origin in the tool frame, mm, if known.
    pub position_mm: Option<[f64; 3]>,
    /// How much later the IMU stamps the same motion than the optical tracker, s.
    pub imu_lag_s: f64,
    /// Gyroscope bias at calibration, rad/s (the filter's initial estimate).
    pub gyro_bias_rad_s: [f64; 3],
    /// Accelerometer bias at calibration, mm/s^2.
    pub accel_bias_mm_s2: [f64; 3],
    /// Gravity in the tracker frame, mm/s^2.
    pub gravity_tracker_mm_s2: [f64; 3],
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

impl ImuCalibrationFile {
    /// The file's text, with a header saying what it is.
    pub fn to_toml(&self) -> String {
        let body = toml::to_string(self).expect("a calibration serializes");
        format!(
            "# posebus IMU-to-tool calibration, written by `posebus calibrate imu`.\n# tool_from_imu: the IMU's sensor frame in the tool frame (position_mm: its origin, mm, when observable).\n{body}"
        )
    }

    /// Checks the values of a calibration of `tool`.
    ///
    /// # Errors
    /// What is wrong, for a message that names the file.
    pub fn check(&self, tool: &str) -> Result<ImuCalibration, String> {
        if self.tool != tool {
            return Err(format!(
                "this calibration is for tool {:?}, not {tool:?}",
                self.tool
            ));
        }
        let q = self.tool_from_imu.orientation_wxyz;
        let all_finite = q
            .iter()
            .chain(self.gyro_bias_rad_s.iter())
            .chain(self.accel_bias_mm_s2.iter())
            .chain(self.gravity_tracker_mm_s2.iter())
            .chain(self.tool_from_imu.position_mm.iter().flatten())
            .chain([self.imu_lag_s, self.lag_quality].iter())
            .all(|v| v.is_finite());
        if !all_finite {
            return Err("it holds a value that is not a finite number".into());
        }
        let q_norm = norm(&q);
        if (q_norm - 1.0).abs() > 1e-3 {
            return Err(format!(
                "tool_from_imu.orientation_wxyz is not a unit quaternion (norm {q_norm:.4})"
            ));
        }
        if let Some(p) = self.tool_from_imu.position_mm
            && norm(&p) > 1000.0
        {
            return Err(format!(
                "tool_from_imu.position_mm {p:?} puts the IMU more than a metre from the tool"
            ));
        }
        if self.imu_lag_s.abs() > 0.5 {
            return Err(format!(
                "imu_lag_s {} is beyond half a second",
                self.imu_lag_s
            ));
        }
        if self.lag_quality < MIN_LAG_QUALITY {
            return Err(format!(
                "lag_quality {:.3} is below {MIN_LAG_QUALITY}: the rates did not match well",
                self.lag_quality
            ));
        }
        let g = norm(&self.gravity_tracker_mm_s2);
        if (g / G - 1.0).abs() > GRAVITY_TOLERANCE {
            return Err(format!(
                "gravity_tracker_mm_s2 has a magnitude of {g:.0} mm/s^2, not {G} within {} %",
                GRAVITY_TOLERANCE * 100.0
            ));
        }
        if norm(&self.gyro_bias_rad_s) > 0.2 {
            return Err("gyro_bias_rad_s is beyond 0.2 rad/s (11 deg/s)".into());
        }
        if norm(&self.accel_bias_mm_s2) > G {
            return Err("accel_bias_mm_s2 is beyond 1 g".into());
        }
        Ok(ImuCalibration {
            orientation_wxyz: q.map(|v| v / q_norm),
            position_mm: self.tool_from_imu.position_mm,
            imu_lag_s: self.imu_lag_s,
            gyro_bias_rad_s: self.gyro_bias_rad_s,
            accel_bias_mm_s2: self.accel_bias_mm_s2,
            gravity_tracker_mm_s2: self.gravity_tracker_mm_s2,
        })
    }

    /// Reads and checks an IMU calibration file for `tool`.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file (and line and column for syntax errors) when it cannot
    /// be read, is malformed, holds implausible values or belongs to another tool.
    pub fn load(path: &Path, tool: &str) -> Result<ImuCalibration, ConfigError> {
        let file: Self = read_toml(path)?;
        file.check(tool).map_err(|message| ConfigError::Whole {
            origin: path.display().to_string(),
            message: format!("{message} (calibrate again: posebus calibrate imu)"),
        })
    }
}
