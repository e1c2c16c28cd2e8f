//! The bridge's wire format on Zenoh (pure: no I/O).
//!
//! - **Keys.** A deployment named `<name>` (its `[bridge] name`) publishes under
//!   `posebus/<name>/`: `fused/<tool>` (every fused pose), `engine/stats` (the fusion loop's
//!   statistics) and answers clock exchanges on the queryable `clock`.
//! - **Samples.** The payload is the schema's `#[repr(C)]` layout, byte for byte as in
//!   `posebus_schema.h` (little-endian: the bridge is built for little-endian hosts only).
//!   Its Zenoh encoding is `application/octet-stream;<type name>`, the iceoryx2 type name
//!   with the schema version (`posebus.FusedPose.v4`), so any reader can check what it
//!   holds before it reads it. Time stamps are in the exporting bridge's clock.
//! - **Clock exchanges.** A query on `posebus/<name>/clock` carries the asker's send time
//!   `t1` (8 bytes, little-endian u64 ns); the reply carries `t1` back, then the exporting
//!   bridge's receive time `t2` and reply time `t3` (24 bytes), with the encoding
//!   `application/octet-stream;posebus.ClockReply.v1`. The asker notes `t4` when the reply
//!   arrives (see [`crate::clock`]).

use bytemuck::Pod;
use posebus_shm_schema::services::Topic;

#[cfg(target_endian = "big")]
compile_error!("the bridge's wire format is the schema's little-endian layout");

/// The first chunk of every posebus key expression.
pub const ROOT: &str = "posebus";

/// The type name of a clock exchange's reply.
pub const CLOCK_REPLY_TYPE: &str = "posebus.ClockReply.v1";

/// The key of a tool's fused poses.
///
/// ```
/// assert_eq!(posebus_bridge::wire::fused_key("theatre", "pointer"), "posebus/theatre/fused/pointer");
/// ```
pub fn fused_key(deployment: &str, tool: &str) -> String {
    format!("{ROOT}/{deployment}/fused/{tool}")
}

/// The key expression matching every fused pose of a deployment.
pub fn all_fused_key(deployment: &str) -> String {
    format!("{ROOT}/{deployment}/fused/*")
}

/// The key of a deployment's engine statistics.
pub fn stats_key(deployment: &str) -> String {
    format!("{ROOT}/{deployment}/engine/stats")
}

/// The key of a deployment's clock queryable.
pub fn clock_key(deployment: &str) -> String {
    format!("{ROOT}/{deployment}/clock")
}

/// The tool a fused-pose key names (its last chunk), if the key is one of `deployment`'s.
pub fn tool_of_key<'k>(deployment: &str, key: &'k str) -> Option<&'k str> {
    key.strip_prefix(ROOT)?
        .strip_prefix('/')?
        .strip_prefix(deployment)?
        .strip_prefix("/fused/")
        .filter(|tool| !tool.is_empty() && !tool.contains('/'))
}

/// The encoding string of a payload of type `T`: `application/octet-stream;<type name>`.
pub fn encoding_of<T: Topic>() -> String {
    encoding_with_schema(T::iceoryx_type_name())
}

/// The encoding string with `schema` as its schema.
pub fn encoding_with_schema(schema: &str) -> String {
    format!("application/octet-stream;{schema}")
}

/// Why a received sample was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The encoding names another type (another schema version, another kind of sample).
    #[error("the sample's encoding is {found:?}, not {expected:?}")]
    Encoding {
        /// What the sample said.
        found: String,
        /// What was expected.
        expected: String,
    },
    /// The payload is not one sample's size.
    #[error("the payload is {found} bytes, not {expected}")]
    Length {
        /// Its size.
        found: usize,
        /// The layout's size.
        expected: usize,
    },
    /// The sample decoded but failed the schema's validation.
    #[error("the sample is invalid: {0}")]
    Invalid(#[from] posebus_shm_schema::InvalidSample),
}

/// The payload bytes of `sample`.
pub fn encode<T: Topic + Pod>(sample: &T) -> &[u8] {
    bytemuck::bytes_of(sample)
}

/// Decodes and validates a sample of type `T` whose encoding string is `encoding`.
///
/// # Errors
/// [`WireError`]: another type, a truncated or oversized payload, or an invalid sample.
pub fn decode<T: Topic + Pod>(encoding: &str, payload: &[u8]) -> Result<T, WireError> {
    let expected = encoding_of::<T>();
    if encoding != expected {
        return Err(WireError::Encoding {
            found: encoding.to_string(),
            expected,
        });
    }
    if payload.len() != core::mem::size_of::<T>() {
        return Err(WireError::Length {
            found: payload.len(),
            expected: core::mem::size_of::<T>(),
        });
    }
    // The payload need not be aligned: read it into an aligned value.
    let sample: T = bytemuck::pod_read_unaligned(payload);
    sample.validate()?;
    Ok(sample)
}

/// A clock exchange's reply: the asker's `t1` echoed, the replier's `t2` and `t3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockReply {
    /// The asker's send time (its clock).
    pub t1_ns: u64,
    /// When the query arrived (the replier's clock).
    pub t2_ns: u64,
    /// When the reply left (the replier's clock).
    pub t3_ns: u64,
}

impl ClockReply {
    /// Its 24 bytes.
    pub fn to_bytes(&self) -> [u8; 24] {
        let mut out = [0; 24];
        out[..8].copy_from_slice(&self.t1_ns.to_le_bytes());
        out[8..16].copy_from_slice(&self.t2_ns.to_le_bytes());
        out[16..].copy_from_slice(&self.t3_ns.to_le_bytes());
        out
    }

    /// Reads a reply; `None` unless it is exactly 24 bytes.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        let field = |i: usize| Some(u64::from_le_bytes(bytes.get(i..i + 8)?.try_into().ok()?));
        (bytes.len() == 24).then_some(())?;
        Some(Self {
            t1_ns: field(0)?,
            t2_ns: field(8)?,
            t3_ns: field(16)?,
        })
    }
}

/// Reads a clock query's `t1`; `None` unless it is exactly 8 bytes.
pub fn clock_query_t1(bytes: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(bytes.try_into().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_shm_schema::{FusedPose, Health};
    use proptest::prelude::*;

    fn pose() -> FusedPose {
        crate::test_pose(1_000, 2_000, 3_000)
    }

    #[test]
    fn a_pose_round_trips_and_its_encoding_names_type_and_version() {
        let pose = pose();
        let encoding = encoding_of::<FusedPose>();
        assert_eq!(encoding, "application/octet-stream;posebus.FusedPose.v4");
        assert_eq!(decode::<FusedPose>(&encoding, encode(&pose)), Ok(pose));
        // Unaligned payloads are read as well.
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(encode(&pose));
        assert_eq!(decode::<FusedPose>(&encoding, &shifted[1..]), Ok(pose));
    }

    #[test]
    fn another_type_a_wrong_length_or_an_invalid_pose_is_refused() {
        let pose = pose();
        let bytes = encode(&pose);
        let health = encoding_of::<Health>();
        assert!(matches!(
            decode::<FusedPose>(&health, bytes),
            Err(WireError::Encoding { .. })
        ));
        let v3 = encoding_with_schema("posebus.FusedPose.v3");
        assert!(matches!(
            decode::<FusedPose>(&v3, bytes),
            Err(WireError::Encoding { .. })
        ));
        let encoding = encoding_of::<FusedPose>();
        for len in [0, bytes.len() - 1, bytes.len() + 1] {
            let mut payload = bytes.to_vec();
            payload.resize(len, 0);
            assert!(matches!(
                decode::<FusedPose>(&encoding, &payload),
                Err(WireError::Length { .. })
            ));
        }
        let mut bad = pose;
        bad.tracker_from_tool.position_mm[0] = f64::NAN;
        assert!(matches!(
            decode::<FusedPose>(&encoding, encode(&bad)),
            Err(WireError::Invalid(_))
        ));
    }

    #[test]
    fn fused_keys_name_their_tool() {
        assert_eq!(
            tool_of_key("theatre", &fused_key("theatre", "pointer")),
            Some("pointer")
        );
        assert_eq!(tool_of_key("theatre", "posebus/theatre/fused/"), None);
        assert_eq!(tool_of_key("theatre", "posebus/other/fused/pointer"), None);
        assert_eq!(tool_of_key("theatre", "posebus/theatre/fused/a/b"), None);
        assert_eq!(tool_of_key("theatre", "posebus/theatre2/fused/a"), None);
    }

    proptest! {
        #[test]
        fn clock_replies_round_trip_and_other_lengths_are_refused(
            t1 in any::<u64>(), t2 in any::<u64>(), t3 in any::<u64>(),
            garbage in proptest::collection::vec(any::<u8>(), 0..40),
        ) {
            let reply = ClockReply { t1_ns: t1, t2_ns: t2, t3_ns: t3 };
            prop_assert_eq!(ClockReply::from_bytes(&reply.to_bytes()), Some(reply));
            prop_assert_eq!(ClockReply::from_bytes(&garbage).is_some(), garbage.len() == 24);
            prop_assert_eq!(clock_query_t1(&garbage).is_some(), garbage.len() == 8);
        }

        #[test]
        fn garbage_never_decodes_as_a_pose_unless_it_is_one(
            bytes in proptest::collection::vec(any::<u8>(), 0..2000),
        ) {
            let encoding = encoding_of::<FusedPose>();
            if let Ok(pose) = decode::<FusedPose>(&encoding, &bytes) {
                prop_assert!(pose.validate().is_ok());
            }
        }
    }
}
