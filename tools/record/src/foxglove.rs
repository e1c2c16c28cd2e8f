//! The human-readable side of a recording: Foxglove's well-known message types as JSON, with
//! their JSON schemas, so Foxglove shows poses, transforms, images and logs without plugins.
//!
//! The schemas are written from the field lists of Foxglove's schema definitions:
//! `foxglove.PoseInFrame`, `foxglove.FrameTransform`, `foxglove.RawImage` and `foxglove.Log`
//! (schema encoding `jsonschema`, message encoding `json`; `bytes` fields are base64 strings).
//! Foxglove's 3-D panel works in metres: positions are converted from millimetres.

use base64::Engine as _;
use posebus_shm_schema::{HealthState, Pose};
use serde_json::{Value, json};

/// The schema encoding of the Foxglove channels.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// The message encoding of the Foxglove channels.
pub const MESSAGE_ENCODING: &str = "json";

/// One of the Foxglove message types a recording writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum View {
    /// `foxglove.PoseInFrame` (topic suffix `/pose`).
    PoseInFrame,
    /// `foxglove.FrameTransform` (topic suffix `/tf`).
    FrameTransform,
    /// `foxglove.RawImage` (topic suffix `/image`).
    RawImage,
    /// `foxglove.Log` (topic suffix `/log`).
    Log,
}

impl View {
    /// The schema name.
    pub fn schema_name(self) -> &'static str {
        match self {
            View::PoseInFrame => "foxglove.PoseInFrame",
            View::FrameTransform => "foxglove.FrameTransform",
            View::RawImage => "foxglove.RawImage",
            View::Log => "foxglove.Log",
        }
    }

    /// The topic of this view of service `service`.
    pub fn topic(self, service: &str) -> String {
        let suffix = match self {
            View::PoseInFrame => "pose",
            View::FrameTransform => "tf",
            View::RawImage => "image",
            View::Log => "log",
        };
        format!("{service}/{suffix}")
    }

    /// The JSON schema.
    pub fn schema(self) -> Value {
        let (title, description, properties, required): (_, _, Value, &[&str]) = match self {
            View::PoseInFrame => (
                "foxglove.PoseInFrame",
                "A timestamped pose for an object or reference frame in 3D space",
                json!({
                    "timestamp": time_schema(),
                    "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
                    "pose": {
                        "title": "foxglove.Pose", "type": "object",
                        "description": "Pose in 3D space",
                        "properties": {"position": vector3_schema(), "orientation": quaternion_schema()},
                    },
                }),
                &["timestamp", "frame_id", "pose"],
            ),
            View::FrameTransform => (
                "foxglove.FrameTransform",
                "A transform between two reference frames in 3D space",
                json!({
                    "timestamp": time_schema(),
                    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
                    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
                    "translation": vector3_schema(),
                    "rotation": quaternion_schema(),
                }),
                &[
                    "timestamp",
                    "parent_frame_id",
                    "child_frame_id",
                    "translation",
                    "rotation",
                ],
            ),
            View::RawImage => (
                "foxglove.RawImage",
                "A raw image",
                json!({
                    "timestamp": time_schema(),
                    "frame_id": {"type": "string", "description": "Frame of reference for the image"},
                    "width": {"type": "integer", "minimum": 0, "description": "Image width"},
                    "height": {"type": "integer", "minimum": 0, "description": "Image height"},
                    "encoding": {"type": "string", "description": "Encoding of the raw image data (mono8, bgr8, ...)"},
                    "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
                    "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
                }),
                &[
                    "timestamp",
                    "frame_id",
                    "width",
                    "height",
                    "encoding",
                    "step",
                    "data",
                ],
            ),
            View::Log => (
                "foxglove.Log",
                "A log message",
                json!({
                    "timestamp": time_schema(),
                    "level": {
                        "title": "foxglove.LogLevel", "type": "integer",
                        "description": "Log level",
                        "oneOf": [
                            {"title": "UNKNOWN", "const": 0}, {"title": "DEBUG", "const": 1},
                            {"title": "INFO", "const": 2}, {"title": "WARNING", "const": 3},
                            {"title": "ERROR", "const": 4}, {"title": "FATAL", "const": 5},
                        ],
                    },
                    "message": {"type": "string", "description": "Log message"},
                    "name": {"type": "string", "description": "Process or node name"},
                    "file": {"type": "string", "description": "Filename"},
                    "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
                }),
                &["timestamp", "level", "message", "name", "file", "line"],
            ),
        };
        json!({
            "title": title,
            "description": description,
            "$comment": "Generated by posebus from the Foxglove schema field lists",
            "type": "object",
            "properties": properties,
            "required": required,
        })
    }
}

fn time_schema() -> Value {
    json!({
        "type": "object", "title": "time",
        "description": "Timestamp of the message (host CLOCK_MONOTONIC)",
        "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    })
}

fn vector3_schema() -> Value {
    json!({
        "title": "foxglove.Vector3", "type": "object", "description": "metres",
        "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
    })
}

fn quaternion_schema() -> Value {
    json!({
        "title": "foxglove.Quaternion", "type": "object",
        "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
    })
}

/// A Foxglove `time` of a host time in nanoseconds.
pub fn time(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

fn position_m(pose: &Pose) -> Value {
    let [x, y, z] = pose.position_mm.map(|v| v * 1e-3);
    json!({"x": x, "y": y, "z": z})
}

fn orientation(pose: &Pose) -> Value {
    let [w, x, y, z] = pose.orientation_wxyz;
    json!({"x": x, "y": y, "z": z, "w": w})
}

/// A `foxglove.PoseInFrame`.
pub fn pose_in_frame(t_ns: u64, frame_id: &str, pose: &Pose) -> Vec<u8> {
    json!({
        "timestamp": time(t_ns),
        "frame_id": frame_id,
        "pose": {"position": position_m(pose), "orientation": orientation(pose)},
    })
    .to_string()
    .into_bytes()
}

/// A `foxglove.FrameTransform` from `parent` to `child` (`child` coordinates into `parent`).
pub fn frame_transform(t_ns: u64, parent: &str, child: &str, parent_from_child: &Pose) -> Vec<u8> {
    json!({
        "timestamp": time(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": position_m(parent_from_child),
        "rotation": orientation(parent_from_child),
    })
    .to_string()
    .into_bytes()
}

/// A `foxglove.RawImage` of 8-bit pixels (`mono8` or `bgr8`).
pub fn raw_image(
    t_ns: u64,
    frame_id: &str,
    (width, height, step): (u32, u32, u32),
    encoding: &str,
    pixels: &[u8],
) -> Vec<u8> {
    // Written by hand around the base64 text: a 400 kB frame is not worth a JSON tree.
    let data = base64::engine::general_purpose::STANDARD.encode(pixels);
    let head = json!({
        "timestamp": time(t_ns),
        "frame_id": frame_id,
        "width": width,
        "height": height,
        "encoding": encoding,
        "step": step,
    })
    .to_string();
    let mut out = Vec::with_capacity(head.len() + data.len() + 16);
    out.extend_from_slice(&head.as_bytes()[..head.len() - 1]);
    out.extend_from_slice(b",\"data\":\"");
    out.extend_from_slice(data.as_bytes());
    out.extend_from_slice(b"\"}");
    out
}

/// Foxglove log levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Level {
    /// INFO.
    Info = 2,
    /// WARNING.
    Warning = 3,
    /// ERROR.
    Error = 4,
}

/// The log level of a health state.
pub fn level_of(state: Option<HealthState>) -> Level {
    match state {
        Some(HealthState::Faulted) | None => Level::Error,
        Some(HealthState::Reconnecting | HealthState::Connecting) => Level::Warning,
        Some(_) => Level::Info,
    }
}

/// A `foxglove.Log`.
pub fn log(t_ns: u64, level: Level, name: &str, message: &str) -> Vec<u8> {
    json!({
        "timestamp": time(t_ns),
        "level": level as u8,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    })
    .to_string()
    .into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_image_message_is_json_with_base64_pixels() {
        let bytes = raw_image(1_500_000_000, "us", (2, 2, 2), "mono8", &[0, 1, 2, 255]);
        let value: Value = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(value["timestamp"]["sec"], 1);
        assert_eq!(value["timestamp"]["nsec"], 500_000_000);
        assert_eq!(value["data"], "AAEC/w==");
        assert_eq!(value["step"], 2);
    }

    #[test]
    fn poses_are_in_metres_with_xyzw_quaternions() {
        let pose = Pose {
            position_mm: [1000.0, -20.0, 3.0],
            orientation_wxyz: [0.5, 0.5, -0.5, 0.5],
        };
        let value: Value =
            serde_json::from_slice(&frame_transform(7, "tracker", "pointer", &pose)).unwrap();
        assert_eq!(value["translation"]["x"], 1.0);
        assert_eq!(value["rotation"]["w"], 0.5);
        assert_eq!(value["rotation"]["y"], -0.5);
        assert_eq!(value["child_frame_id"], "pointer");
    }

    #[test]
    fn every_schema_requires_its_properties() {
        for view in [
            View::PoseInFrame,
            View::FrameTransform,
            View::RawImage,
            View::Log,
        ] {
            let schema = view.schema();
            assert_eq!(schema["title"], view.schema_name());
            for field in schema["required"].as_array().unwrap() {
                assert!(schema["properties"][field.as_str().unwrap()].is_object());
            }
        }
    }
}
