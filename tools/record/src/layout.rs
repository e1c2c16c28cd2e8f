//! The raw layouts of the posebus samples, as MCAP schema records describe them.
//!
//! Every recorded channel carries the sample's own bytes (its `#[repr(C)]` layout, little
//! endian) so a replay reproduces exactly what crossed shared memory. The schema record of
//! such a channel is named after the sample's type name (`posebus.FusedPose.v4`: the version
//! in the name is how a file of another schema version is recognized and refused) and its
//! data is a JSON description of the layout: size, alignment and every field with its offset
//! and type, nested types included, so a reader in any language can decode the bytes.
//!
//! Reading raw bytes back is a checked copy ([`RawSample::from_bytes`]): the length must be
//! the type's size, the bytes are copied into a value and the sample's own validation runs on
//! it. That every bit pattern is a value and that a sample has no padding is
//! `bytemuck::Pod`, derived on the schema's types (the derive refuses padding and non-plain
//! fields). The layout tables, which other languages read, are checked against the compiled
//! types at compile time: every entry's offset is the field's `offset_of!`, its declared type
//! has the size of the real field and the same scalar (or nested struct), and the fields tile
//! each struct exactly. A table that disagrees with its struct does not compile.

use core::mem::{align_of, offset_of, size_of};

use posebus_shm_schema::{
    EmFrame, EmSensor, EngineStats, FusedPose, HISTOGRAM_BUCKETS, Health, ImuSample, InputStats,
    InvalidSample, LatencyHistogram, MAX_EM_SENSORS, MAX_MARKERS_PER_TOOL, MAX_STRAY_MARKERS,
    MAX_TOOLS, NAME_LEN, Name, OpticalFrame, OpticalTool, PeerClock, Pose, ReferencePose, Stamp,
    ToolStats, TruthFrame, TruthTool, UsFrameHeader, services::Topic,
};
use serde_json::{Value, json};

/// The schema encoding of the raw channels: a JSON description of a `repr(C)` layout.
pub const RAW_SCHEMA_ENCODING: &str = "posebus.layout.v1+json";
/// The message encoding of the raw channels: the sample's `repr(C)` bytes, little endian
/// (ultrasound: the header's bytes, then the pixels).
pub const RAW_MESSAGE_ENCODING: &str = "posebus.repr-c";

/// A scalar of a layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scalar {
    /// Unsigned byte.
    U8,
    /// Unsigned 32-bit integer.
    U32,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 64-bit integer.
    U64,
    /// Signed 64-bit integer.
    I64,
    /// 64-bit IEEE float.
    F64,
}

impl Scalar {
    const fn same(self, other: Scalar) -> bool {
        self as u8 == other as u8
    }

    const fn size(self) -> usize {
        match self {
            Scalar::U8 => 1,
            Scalar::U32 | Scalar::I32 => 4,
            Scalar::U64 | Scalar::I64 | Scalar::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::U8 => "u8",
            Scalar::U32 => "u32",
            Scalar::I32 => "i32",
            Scalar::U64 => "u64",
            Scalar::I64 => "i64",
            Scalar::F64 => "f64",
        }
    }
}

/// The type of a field: a scalar, an array of scalars, or a (array of) nested struct.
#[derive(Debug, Clone, Copy)]
pub enum FieldType {
    /// One scalar.
    Scalar(Scalar),
    /// `[scalar; n]`.
    Array(Scalar, usize),
    /// `[[scalar; inner]; outer]`.
    Matrix(Scalar, usize, usize),
    /// A nested struct.
    Struct(&'static TypeLayout),
    /// `[struct; n]`.
    StructArray(&'static TypeLayout, usize),
}

impl FieldType {
    /// Size in bytes.
    pub const fn size(&self) -> usize {
        match *self {
            FieldType::Scalar(s) => s.size(),
            FieldType::Array(s, n) => s.size() * n,
            FieldType::Matrix(s, outer, inner) => s.size() * outer * inner,
            FieldType::Struct(t) => t.size,
            FieldType::StructArray(t, n) => t.size * n,
        }
    }

    /// What the field is made of: its scalar, or its nested struct.
    pub const fn leaf(&self) -> Leaf {
        match *self {
            FieldType::Scalar(s) | FieldType::Array(s, _) | FieldType::Matrix(s, _, _) => {
                Leaf::Scalar(s)
            }
            FieldType::Struct(t) | FieldType::StructArray(t, _) => Leaf::Struct(t.type_name),
        }
    }

    fn describe(&self) -> String {
        match *self {
            FieldType::Scalar(s) => s.name().to_string(),
            FieldType::Array(s, n) => format!("{}[{n}]", s.name()),
            FieldType::Matrix(s, outer, inner) => format!("{}[{outer}][{inner}]", s.name()),
            FieldType::Struct(t) => t.type_name.to_string(),
            FieldType::StructArray(t, n) => format!("{}[{n}]", t.type_name),
        }
    }
}

/// What a field is made of, once arrays are looked through.
#[derive(Debug, Clone, Copy)]
pub enum Leaf {
    /// A scalar.
    Scalar(Scalar),
    /// A laid-out struct, by type name.
    Struct(&'static str),
}

impl Leaf {
    /// Equality, usable in constants.
    pub const fn same(self, other: Leaf) -> bool {
        match (self, other) {
            (Leaf::Scalar(a), Leaf::Scalar(b)) => a.same(b),
            (Leaf::Struct(a), Leaf::Struct(b)) => {
                let (a, b) = (a.as_bytes(), b.as_bytes());
                if a.len() != b.len() {
                    return false;
                }
                let mut i = 0;
                while i < a.len() {
                    if a[i] != b[i] {
                        return false;
                    }
                    i += 1;
                }
                true
            }
            _ => false,
        }
    }
}

/// The types a recorded field may have: integers, floats, and arrays and laid-out structs
/// of those, with what they are made of (for the compile-time check of the tables). The
/// laid-out structs get their implementation from their `layout!` table.
pub trait Plain: bytemuck::Pod {
    /// The scalar or struct it is made of.
    const LEAF: Leaf;
}

macro_rules! plain_scalar {
    ($($ty:ty => $scalar:ident),*) => {$(
        impl Plain for $ty {
            const LEAF: Leaf = Leaf::Scalar(Scalar::$scalar);
        }
    )*};
}
plain_scalar!(u8 => U8, u32 => U32, i32 => I32, u64 => U64, i64 => I64, f64 => F64);

impl<T: Plain, const N: usize> Plain for [T; N] {
    const LEAF: Leaf = T::LEAF;
}

/// Whether a layout entry `ty` describes a real field of type `F` (the accessor only names
/// the field's type; it is never called).
#[doc(hidden)]
pub const fn entry_matches<T, F: Plain>(_field: fn(&T) -> &F, ty: FieldType) -> bool {
    size_of::<F>() == ty.size() && F::LEAF.same(ty.leaf())
}

/// A field of a layout.
#[derive(Debug, Clone, Copy)]
pub struct Field {
    /// Field name, as in the Rust struct and the C header.
    pub name: &'static str,
    /// Offset from the start of the struct, bytes.
    pub offset: usize,
    /// Its type.
    pub ty: FieldType,
}

/// The layout of one `repr(C)` struct.
#[derive(Debug, Clone, Copy)]
pub struct TypeLayout {
    /// The iceoryx2 type name (`posebus.<Type>.v<version>`).
    pub type_name: &'static str,
    /// `size_of`.
    pub size: usize,
    /// `align_of`.
    pub align: usize,
    /// The fields in declaration order.
    pub fields: &'static [Field],
}

impl TypeLayout {
    /// Whether the fields tile the struct exactly: in offset order, each starting where the
    /// previous ended, the last ending at `size` (no padding anywhere).
    pub const fn is_dense(&self) -> bool {
        let mut end = 0;
        let mut i = 0;
        while i < self.fields.len() {
            if self.fields[i].offset != end {
                return false;
            }
            end += self.fields[i].ty.size();
            i += 1;
        }
        end == self.size
    }

    /// The JSON description of this layout and every type nested in it (the schema data of
    /// a raw channel).
    pub fn describe(&self) -> Value {
        let mut types = serde_json::Map::new();
        self.collect_nested(&mut types);
        json!({
            "type_name": self.type_name,
            "byte_order": "little",
            "size": self.size,
            "align": self.align,
            "fields": self.fields_json(),
            "types": types,
        })
    }

    fn fields_json(&self) -> Vec<Value> {
        self.fields
            .iter()
            .map(|f| json!({"name": f.name, "offset": f.offset, "type": f.ty.describe()}))
            .collect()
    }

    fn collect_nested(&self, types: &mut serde_json::Map<String, Value>) {
        for field in self.fields {
            if let FieldType::Struct(t) | FieldType::StructArray(t, _) = field.ty
                && !types.contains_key(t.type_name)
            {
                types.insert(
                    t.type_name.to_string(),
                    json!({"size": t.size, "align": t.align, "fields": t.fields_json()}),
                );
                t.collect_nested(types);
            }
        }
    }
}

macro_rules! layout {
    ($name:ident, $ty:ty, $type_name:literal, { $($field:ident : $fty:expr),* $(,)? }) => {
        #[doc = concat!("The layout of `", stringify!($ty), "` (`", $type_name, "`).")]
        pub const $name: TypeLayout = TypeLayout {
            type_name: $type_name,
            size: size_of::<$ty>(),
            align: align_of::<$ty>(),
            fields: &[$(Field { name: stringify!($field), offset: offset_of!($ty, $field), ty: $fty }),*],
        };
        const _: () = assert!($name.is_dense(), concat!("the layout table of ", stringify!($ty), " does not tile the struct"));
        $(const _: () = assert!(
            entry_matches(|v: &$ty| &v.$field, $fty),
            concat!("the layout entry of ", stringify!($ty), "::", stringify!($field),
                " does not match the field's type (size or scalar), or the field is not plain data"),
        );)*
        impl Plain for $ty {
            const LEAF: Leaf = Leaf::Struct($type_name);
        }
    };
}

use FieldType::{Array, Matrix, Struct, StructArray};
const U32: FieldType = FieldType::Scalar(Scalar::U32);
const I32: FieldType = FieldType::Scalar(Scalar::I32);
const U64: FieldType = FieldType::Scalar(Scalar::U64);
const I64: FieldType = FieldType::Scalar(Scalar::I64);
const F64: FieldType = FieldType::Scalar(Scalar::F64);

layout!(NAME, Name, "posebus.Name.v4", { bytes: Array(Scalar::U8, NAME_LEN) });
layout!(POSE, Pose, "posebus.Pose.v4", {
    position_mm: Array(Scalar::F64, 3),
    orientation_wxyz: Array(Scalar::F64, 4),
});
layout!(STAMP, Stamp, "posebus.Stamp.v4", {
    seq: U64, t_meas_ns: U64, t_arrival_ns: U64, t_publish_ns: U64, device_frame: U64,
    provenance: U32, reserved: U32,
});
layout!(OPTICAL_TOOL, OpticalTool, "posebus.OpticalTool.v4", {
    tracker_from_tool: Struct(&POSE),
    rms_error_mm: F64,
    markers_mm: Matrix(Scalar::F64, MAX_MARKERS_PER_TOOL, 3),
    name: Struct(&NAME),
    port_handle: U32, port_status: U32, flags: U32, marker_count: U32,
    marker_visible: U32, marker_out_of_volume: U32,
});
layout!(OPTICAL_FRAME, OpticalFrame, "posebus.OpticalFrame.v4", {
    stamp: Struct(&STAMP),
    tools: StructArray(&OPTICAL_TOOL, MAX_TOOLS),
    stray_markers_mm: Matrix(Scalar::F64, MAX_STRAY_MARKERS, 3),
    device: Struct(&NAME),
    tool_count: U32, stray_count: U32, system_status: U32, reserved: U32,
});
layout!(EM_SENSOR, EmSensor, "posebus.EmSensor.v4", {
    tracker_from_sensor: Struct(&POSE),
    error_rms_mm: F64,
    name: Struct(&NAME),
    port_handle: U32, port_status: U32, flags: U32, reserved: U32,
});
layout!(EM_FRAME, EmFrame, "posebus.EmFrame.v4", {
    stamp: Struct(&STAMP),
    sensors: StructArray(&EM_SENSOR, MAX_EM_SENSORS),
    device: Struct(&NAME),
    sensor_count: U32, system_status: U32,
});
layout!(IMU_SAMPLE, ImuSample, "posebus.ImuSample.v4", {
    stamp: Struct(&STAMP),
    angular_velocity_rad_s: Array(Scalar::F64, 3),
    specific_force_mm_s2: Array(Scalar::F64, 3),
    delta_q_wxyz: Array(Scalar::F64, 4),
    delta_v_mm_s: Array(Scalar::F64, 3),
    orientation_wxyz: Array(Scalar::F64, 4),
    device_time_ns: U64,
    device: Struct(&NAME),
    status_word: U32, flags: U32,
});
layout!(TRUTH_TOOL, TruthTool, "posebus.TruthTool.v4", {
    tracker_from_tool: Struct(&POSE),
    velocity_mm_s: Array(Scalar::F64, 3),
    angular_velocity_rad_s: Array(Scalar::F64, 3),
    name: Struct(&NAME),
    hidden_markers: U32, reserved: U32,
});
layout!(TRUTH_FRAME, TruthFrame, "posebus.TruthFrame.v4", {
    stamp: Struct(&STAMP),
    tools: StructArray(&TRUTH_TOOL, MAX_TOOLS),
    tool_count: U32, reserved: U32,
});
layout!(REFERENCE_POSE, ReferencePose, "posebus.ReferencePose.v4", {
    reference: Struct(&NAME),
    reference_from_tool: Struct(&POSE),
    covariance: Array(Scalar::F64, posebus_shm_schema::POSE_COVARIANCE_LEN),
    t_meas_ns: U64, valid: U32, status: U32,
});
layout!(FUSED_POSE, FusedPose, "posebus.FusedPose.v4", {
    seq: U64, t_pose_ns: U64, t_tick_ns: U64, t_publish_ns: U64, t_meas_ns: U64,
    t_arrival_ns: U64, device_frame: U64, measurement_age_ns: U64, valid_for_ns: U64,
    tracker_from_tool: Struct(&POSE),
    velocity_mm_s: Array(Scalar::F64, 3),
    angular_velocity_rad_s: Array(Scalar::F64, 3),
    covariance: Array(Scalar::F64, posebus_shm_schema::COVARIANCE_LEN),
    em_discrepancy_mm: F64, em_discrepancy_rad: F64,
    tool: Struct(&NAME),
    status: U32, markers_used: U32, markers_total: U32, valid: U32,
    provenance: U32, reserved: U32,
    reference: Struct(&REFERENCE_POSE),
});
layout!(HISTOGRAM, LatencyHistogram, "posebus.LatencyHistogram.v4", {
    counts: Array(Scalar::U64, HISTOGRAM_BUCKETS),
});
layout!(INPUT_STATS, InputStats, "posebus.InputStats.v4", {
    received: U64, rejected: U64, lost: U64, restarts: U64, out_of_order: U64,
    last_t_meas_ns: U64, publishers: U32, reserved: U32, service: Struct(&NAME),
});
layout!(TOOL_STATS, ToolStats, "posebus.ToolStats.v4", {
    fused: U64, markers_rejected: U64, em_rejected: U64, too_old: U64, replays: U64,
    resets: U64, tool: Struct(&NAME),
});
layout!(ENGINE_STATS, EngineStats, "posebus.EngineStats.v4", {
    seq: U64, t_publish_ns: U64, t_start_ns: U64, period_ns: U64, ticks: U64,
    skipped_periods: U64, overruns: U64, lateness_last_ns: U64, lateness_max_ns: U64,
    compute_last_ns: U64, compute_max_ns: U64, poses_published: U64,
    lateness: Struct(&HISTOGRAM), compute: Struct(&HISTOGRAM),
    inputs: StructArray(&INPUT_STATS, posebus_shm_schema::MAX_INPUTS),
    tools: StructArray(&TOOL_STATS, MAX_TOOLS),
    input_count: U32, tool_count: U32, rt_flags: U32, cpu: I32, priority: I32, reserved: U32,
});
layout!(HEALTH, Health, "posebus.Health.v4", {
    seq: U64, t_publish_ns: U64, t_start_ns: U64, published: U64, rejected: U64,
    errors: U64, reconnects: U64, process: Struct(&NAME),
    detail: Array(Scalar::U8, posebus_shm_schema::HEALTH_DETAIL_LEN),
    pid: U32, state: U32,
});
layout!(PEER_CLOCK, PeerClock, "posebus.PeerClock.v4", {
    seq: U64, t_publish_ns: U64, t_estimate_ns: U64, t_last_exchange_ns: U64,
    offset_ns: I64, offset_bound_ns: U64, offset_sigma_ns: F64, drift_ms_per_min: F64,
    drift_sigma_ms_per_min: F64, drift_bound_ms_per_min: F64, min_round_trip_ns: U64, exchanges: U64, lost_exchanges: U64,
    exchanges_used: U32, flags: U32, peer: Struct(&NAME),
});
layout!(US_FRAME_HEADER, UsFrameHeader, "posebus.UsFrameHeader.v4", {
    stamp: Struct(&STAMP),
    spacing_mm: Array(Scalar::F64, 2),
    dropped_total: U64,
    device: Struct(&NAME),
    width: U32, height: U32, stride_bytes: U32, format: U32,
});

/// Why recorded bytes could not be read back as a sample.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The bytes are not the size of the type.
    #[error("{type_name}: {len} bytes, the layout has {expected}")]
    Length {
        /// The type.
        type_name: &'static str,
        /// Bytes given.
        len: usize,
        /// Bytes the layout needs.
        expected: usize,
    },
    /// The bytes make a sample that fails the sample's validation.
    #[error("{type_name}: invalid sample: {reason}")]
    Invalid {
        /// The type.
        type_name: &'static str,
        /// The first violation.
        reason: InvalidSample,
    },
}

/// A sample type whose bytes are recorded: its layout (checked to be `Self`'s by
/// `raw_sample!`) and a checked conversion from bytes.
pub trait RawSample: Plain {
    /// The layout table.
    const LAYOUT: &'static TypeLayout;

    /// The sample's own validation.
    ///
    /// # Errors
    /// The first violation found.
    fn check(&self) -> Result<(), InvalidSample>;

    /// The sample's bytes (its whole `repr(C)` representation; it has no padding).
    fn as_bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// A sample from recorded bytes: length checked, copied, then validated.
    ///
    /// # Errors
    /// [`DecodeError`] for a wrong length or an invalid sample.
    fn from_bytes(bytes: &[u8]) -> Result<Self, DecodeError> {
        let value = Self::from_bytes_unvalidated(bytes)?;
        value.check().map_err(|reason| DecodeError::Invalid {
            type_name: Self::LAYOUT.type_name,
            reason,
        })?;
        Ok(value)
    }

    /// Like [`from_bytes`](Self::from_bytes) without the validation (for an ultrasound
    /// header, whose validation needs its pixels).
    ///
    /// # Errors
    /// [`DecodeError::Length`].
    fn from_bytes_unvalidated(bytes: &[u8]) -> Result<Self, DecodeError> {
        if bytes.len() != size_of::<Self>() {
            return Err(DecodeError::Length {
                type_name: Self::LAYOUT.type_name,
                len: bytes.len(),
                expected: size_of::<Self>(),
            });
        }
        // Recorded bytes need not be aligned for `Self`: read them unaligned (a copy).
        Ok(bytemuck::pod_read_unaligned(bytes))
    }
}

macro_rules! raw_sample {
    ($ty:ty, $layout:expr) => {
        const _: () = assert!(
            <$ty as Plain>::LEAF.same(Leaf::Struct($layout.type_name))
                && $layout.size == size_of::<$ty>(),
            concat!(
                stringify!($layout),
                " is not the table of ",
                stringify!($ty)
            ),
        );
        impl RawSample for $ty {
            const LAYOUT: &'static TypeLayout = &$layout;
            fn check(&self) -> Result<(), InvalidSample> {
                <$ty as Topic>::validate(self)
            }
        }
    };
}

raw_sample!(OpticalFrame, OPTICAL_FRAME);
raw_sample!(EmFrame, EM_FRAME);
raw_sample!(ImuSample, IMU_SAMPLE);
raw_sample!(TruthFrame, TRUTH_FRAME);
raw_sample!(FusedPose, FUSED_POSE);
raw_sample!(EngineStats, ENGINE_STATS);
raw_sample!(Health, HEALTH);
raw_sample!(PeerClock, PEER_CLOCK);
raw_sample!(UsFrameHeader, US_FRAME_HEADER);

/// The version in a type name `posebus.<Type>.v<N>`, if it has that form.
pub fn schema_version_of(type_name: &str) -> Option<u32> {
    let rest = type_name.strip_prefix("posebus.")?;
    let (_, version) = rest.rsplit_once(".v")?;
    version.parse().ok()
}

#[cfg(test)]
mod tests {
    use posebus_shm_schema::services::Topic;
    use posebus_transport::iceoryx2::prelude::ZeroCopySend;

    use super::*;

    fn type_name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: the derive returns the literal of #[type_name].
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn the_tables_name_the_compiled_types() {
        assert_eq!(NAME.type_name, type_name::<Name>());
        assert_eq!(POSE.type_name, type_name::<Pose>());
        assert_eq!(STAMP.type_name, type_name::<Stamp>());
        assert_eq!(OPTICAL_TOOL.type_name, type_name::<OpticalTool>());
        assert_eq!(EM_SENSOR.type_name, type_name::<EmSensor>());
        assert_eq!(TRUTH_TOOL.type_name, type_name::<TruthTool>());
        assert_eq!(REFERENCE_POSE.type_name, type_name::<ReferencePose>());
        assert_eq!(HISTOGRAM.type_name, type_name::<LatencyHistogram>());
        assert_eq!(INPUT_STATS.type_name, type_name::<InputStats>());
        assert_eq!(TOOL_STATS.type_name, type_name::<ToolStats>());
        assert_eq!(OPTICAL_FRAME.type_name, OpticalFrame::iceoryx_type_name());
        assert_eq!(EM_FRAME.type_name, EmFrame::iceoryx_type_name());
        assert_eq!(IMU_SAMPLE.type_name, ImuSample::iceoryx_type_name());
        assert_eq!(TRUTH_FRAME.type_name, TruthFrame::iceoryx_type_name());
        assert_eq!(FUSED_POSE.type_name, FusedPose::iceoryx_type_name());
        assert_eq!(ENGINE_STATS.type_name, EngineStats::iceoryx_type_name());
        assert_eq!(HEALTH.type_name, Health::iceoryx_type_name());
        assert_eq!(
            US_FRAME_HEADER.type_name,
            UsFrameHeader::iceoryx_type_name()
        );
    }

    #[test]
    fn bytes_round_trip_and_are_checked() {
        let mut pose = FusedPose::EMPTY;
        pose.tool = Name::new("pointer").unwrap();
        pose.t_publish_ns = 5;
        pose.covariance[13] = 1.5;
        let back = FusedPose::from_bytes(pose.as_bytes()).unwrap();
        assert_eq!(back, pose);
        assert!(matches!(
            FusedPose::from_bytes(&pose.as_bytes()[1..]),
            Err(DecodeError::Length { .. })
        ));
        let mut bad = pose;
        bad.status = 0;
        assert!(matches!(
            FusedPose::from_bytes(bad.as_bytes()),
            Err(DecodeError::Invalid { .. })
        ));
    }

    #[test]
    fn the_description_names_every_field_and_nested_type() {
        let text = OPTICAL_FRAME.describe();
        assert_eq!(text["size"], size_of::<OpticalFrame>());
        assert_eq!(text["fields"][1]["type"], "posebus.OpticalTool.v4[16]");
        assert!(text["types"]["posebus.Pose.v4"]["fields"].is_array());
        assert!(text["types"]["posebus.Name.v4"].is_object());
    }

    #[test]
    fn versions_are_read_from_type_names() {
        assert_eq!(schema_version_of("posebus.FusedPose.v1"), Some(1));
        assert_eq!(schema_version_of("posebus.FusedPose.v12"), Some(12));
        assert_eq!(schema_version_of("foxglove.PoseInFrame"), None);
    }
}
