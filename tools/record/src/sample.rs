//! The sample kinds a recording holds, owned samples, and their two encodings (raw bytes and
//! Foxglove views).

use posebus_shm_schema::services::Topic;
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, Health, ImuSample, OpticalFrame, PeerClock, TruthFrame,
    UsFrameHeader, em_flags, pixel_format, status, tool_flags,
};

use crate::foxglove::{self, View};
use crate::layout::{self, DecodeError, RawSample, TypeLayout};

pub use posebus_shm_schema::services::ChannelKind;

/// What a recording needs of a channel kind beyond the schema's: the layout of its raw
/// sample and its Foxglove views.
pub trait Recorded {
    /// The layout of the recorded sample (of the header, for ultrasound).
    fn layout(self) -> &'static TypeLayout;
    /// The Foxglove views written for this kind.
    fn views(self) -> &'static [View];
    /// The raw schema data: the layout description (with the pixel payload for ultrasound).
    fn schema_data(self) -> Vec<u8>;
}

impl Recorded for ChannelKind {
    fn layout(self) -> &'static TypeLayout {
        match self {
            ChannelKind::Optical => &layout::OPTICAL_FRAME,
            ChannelKind::Em => &layout::EM_FRAME,
            ChannelKind::Imu => &layout::IMU_SAMPLE,
            ChannelKind::Truth => &layout::TRUTH_FRAME,
            ChannelKind::Fused => &layout::FUSED_POSE,
            ChannelKind::EngineStats => &layout::ENGINE_STATS,
            ChannelKind::Health => &layout::HEALTH,
            ChannelKind::PeerClock => &layout::PEER_CLOCK,
            ChannelKind::Ultrasound => &layout::US_FRAME_HEADER,
        }
    }

    fn views(self) -> &'static [View] {
        match self {
            ChannelKind::Fused => &[View::PoseInFrame, View::FrameTransform],
            ChannelKind::Optical | ChannelKind::Em | ChannelKind::Truth => &[View::FrameTransform],
            ChannelKind::Ultrasound => &[View::RawImage],
            // Foxglove has no well-known IMU message: the raw layout is recorded.
            ChannelKind::Imu => &[],
            ChannelKind::EngineStats | ChannelKind::Health => &[View::Log],
            ChannelKind::PeerClock => &[],
        }
    }

    fn schema_data(self) -> Vec<u8> {
        let mut value = self.layout().describe();
        if self == ChannelKind::Ultrasound {
            value["payload"] = serde_json::json!(
                "after the header: height rows of stride_bytes bytes (format 1 = GRAY8, 2 = BGR8)"
            );
        }
        value.to_string().into_bytes()
    }
}

/// An owned sample of any kind.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// An optical frame.
    Optical(Box<OpticalFrame>),
    /// An EM frame.
    Em(Box<EmFrame>),
    /// An IMU sample.
    Imu(Box<ImuSample>),
    /// A ground-truth frame.
    Truth(Box<TruthFrame>),
    /// A fused pose.
    Fused(Box<FusedPose>),
    /// Engine statistics.
    Stats(Box<EngineStats>),
    /// A health report.
    Health(Box<Health>),
    /// A remote clock's estimate.
    PeerClock(Box<PeerClock>),
    /// An ultrasound frame: header and pixels.
    Us(Box<UsFrameHeader>, Vec<u8>),
}

impl Sample {
    /// The kind.
    pub fn kind(&self) -> ChannelKind {
        match self {
            Sample::Optical(_) => ChannelKind::Optical,
            Sample::Em(_) => ChannelKind::Em,
            Sample::Imu(_) => ChannelKind::Imu,
            Sample::Truth(_) => ChannelKind::Truth,
            Sample::Fused(_) => ChannelKind::Fused,
            Sample::Stats(_) => ChannelKind::EngineStats,
            Sample::Health(_) => ChannelKind::Health,
            Sample::PeerClock(_) => ChannelKind::PeerClock,
            Sample::Us(..) => ChannelKind::Ultrasound,
        }
    }

    /// Measurement time, 0 if the sample is not a measurement.
    pub fn t_meas_ns(&self) -> u64 {
        match self {
            Sample::Optical(s) => s.t_meas_ns(),
            Sample::Em(s) => s.t_meas_ns(),
            Sample::Imu(s) => s.t_meas_ns(),
            Sample::Truth(s) => s.t_meas_ns(),
            Sample::Fused(s) => s.t_meas_ns(),
            Sample::Stats(s) => s.t_meas_ns(),
            Sample::Health(s) => s.t_meas_ns(),
            Sample::PeerClock(s) => s.t_meas_ns(),
            Sample::Us(h, _) => h.t_meas_ns(),
        }
    }

    /// When the sample was published.
    pub fn t_publish_ns(&self) -> u64 {
        match self {
            Sample::Optical(s) => s.stamp.t_publish_ns,
            Sample::Em(s) => s.stamp.t_publish_ns,
            Sample::Imu(s) => s.stamp.t_publish_ns,
            Sample::Truth(s) => s.stamp.t_publish_ns,
            Sample::Fused(s) => s.t_publish_ns,
            Sample::Stats(s) => s.t_publish_ns,
            Sample::Health(s) => s.t_publish_ns,
            Sample::PeerClock(s) => s.t_publish_ns,
            Sample::Us(h, _) => h.stamp.t_publish_ns,
        }
    }

    /// The per-channel sequence number.
    pub fn seq(&self) -> u64 {
        match self {
            Sample::Optical(s) => s.seq(),
            Sample::Em(s) => s.seq(),
            Sample::Imu(s) => s.seq(),
            Sample::Truth(s) => s.seq(),
            Sample::Fused(s) => s.seq(),
            Sample::Stats(s) => s.seq(),
            Sample::Health(s) => s.seq(),
            Sample::PeerClock(s) => s.seq(),
            Sample::Us(h, _) => h.seq(),
        }
    }

    /// The MCAP publish time: the measurement time, or the publish time of samples that
    /// are no measurement.
    pub fn mcap_publish_time(&self) -> u64 {
        match self.t_meas_ns() {
            0 => self.t_publish_ns(),
            t => t,
        }
    }

    /// Appends the raw bytes (the `repr(C)` sample; header then pixels for ultrasound).
    pub fn write_raw(&self, out: &mut Vec<u8>) {
        match self {
            Sample::Optical(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Em(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Imu(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Truth(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Fused(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Stats(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Health(s) => out.extend_from_slice(s.as_bytes()),
            Sample::PeerClock(s) => out.extend_from_slice(s.as_bytes()),
            Sample::Us(h, pixels) => {
                out.extend_from_slice(h.as_bytes());
                out.extend_from_slice(pixels);
            }
        }
    }

    /// A sample of kind `kind` from its raw bytes: length-checked copy, then validated.
    ///
    /// # Errors
    /// [`DecodeError`].
    pub fn from_raw(kind: ChannelKind, bytes: &[u8]) -> Result<Sample, DecodeError> {
        Ok(match kind {
            ChannelKind::Optical => Sample::Optical(Box::new(OpticalFrame::from_bytes(bytes)?)),
            ChannelKind::Em => Sample::Em(Box::new(EmFrame::from_bytes(bytes)?)),
            ChannelKind::Imu => Sample::Imu(Box::new(ImuSample::from_bytes(bytes)?)),
            ChannelKind::Truth => Sample::Truth(Box::new(TruthFrame::from_bytes(bytes)?)),
            ChannelKind::Fused => Sample::Fused(Box::new(FusedPose::from_bytes(bytes)?)),
            ChannelKind::EngineStats => Sample::Stats(Box::new(EngineStats::from_bytes(bytes)?)),
            ChannelKind::Health => Sample::Health(Box::new(Health::from_bytes(bytes)?)),
            ChannelKind::PeerClock => Sample::PeerClock(Box::new(PeerClock::from_bytes(bytes)?)),
            ChannelKind::Ultrasound => {
                let size = layout::US_FRAME_HEADER.size;
                if bytes.len() < size {
                    return Err(DecodeError::Length {
                        type_name: layout::US_FRAME_HEADER.type_name,
                        len: bytes.len(),
                        expected: size,
                    });
                }
                let header = UsFrameHeader::from_bytes_unvalidated(&bytes[..size])?;
                let pixels = &bytes[size..];
                header
                    .validate_frame(pixels)
                    .map_err(|reason| DecodeError::Invalid {
                        type_name: layout::US_FRAME_HEADER.type_name,
                        reason,
                    })?;
                Sample::Us(Box::new(header), pixels.to_vec())
            }
        })
    }

    /// The Foxglove messages of view `view` of this sample (none, one, or one per tool).
    pub fn view(&self, view: View, mut emit: impl FnMut(Vec<u8>)) {
        let t = self.mcap_publish_time();
        match (self, view) {
            (Sample::Fused(p), View::PoseInFrame) if p.status & status::NOT_INITIALIZED == 0 => {
                emit(foxglove::pose_in_frame(t, "tracker", &p.tracker_from_tool));
            }
            (Sample::Fused(p), View::FrameTransform) if p.status & status::NOT_INITIALIZED == 0 => {
                let tool = p.tool.as_str().unwrap_or("tool");
                emit(foxglove::frame_transform(
                    t,
                    "tracker",
                    tool,
                    &p.tracker_from_tool,
                ));
            }
            (Sample::Optical(f), View::FrameTransform) => {
                let device = f.device.as_str().unwrap_or("optical");
                for tool in f.tools() {
                    if tool.flags & tool_flags::TRANSFORM_VALID != 0 {
                        let name = tool.name.as_str().unwrap_or("tool");
                        emit(foxglove::frame_transform(
                            t,
                            device,
                            name,
                            &tool.tracker_from_tool,
                        ));
                    }
                }
            }
            (Sample::Em(f), View::FrameTransform) => {
                let device = f.device.as_str().unwrap_or("em");
                for sensor in f.sensors() {
                    if sensor.flags & em_flags::POSE_VALID != 0 {
                        let name = sensor.name.as_str().unwrap_or("sensor");
                        emit(foxglove::frame_transform(
                            t,
                            device,
                            name,
                            &sensor.tracker_from_sensor,
                        ));
                    }
                }
            }
            (Sample::Truth(f), View::FrameTransform) => {
                for tool in f.tools() {
                    let name = format!("truth/{}", tool.name.as_str().unwrap_or("tool"));
                    emit(foxglove::frame_transform(
                        t,
                        "tracker",
                        &name,
                        &tool.tracker_from_tool,
                    ));
                }
            }
            (Sample::Us(h, pixels), View::RawImage) => {
                let encoding = match h.format {
                    pixel_format::BGR8 => "bgr8",
                    _ => "mono8",
                };
                emit(foxglove::raw_image(
                    t,
                    h.device.as_str().unwrap_or("us"),
                    (h.width, h.height, h.stride_bytes),
                    encoding,
                    pixels,
                ));
            }
            (Sample::Health(h), View::Log) => {
                let state = h.state();
                let message = format!(
                    "{}: {} (published {}, rejected {}, errors {}, reconnects {})",
                    state.map(|s| s.as_str()).unwrap_or("unknown state"),
                    h.detail(),
                    h.published,
                    h.rejected,
                    h.errors,
                    h.reconnects
                );
                emit(foxglove::log(
                    t,
                    foxglove::level_of(state),
                    h.process.as_str().unwrap_or("?"),
                    &message,
                ));
            }
            (Sample::Stats(s), View::Log) => {
                let level = if s.overruns > 0 {
                    foxglove::Level::Warning
                } else {
                    foxglove::Level::Info
                };
                let message = format!(
                    "ticks {}, skipped {}, overruns {}, poses {}, lateness max {} ns, compute max {} ns",
                    s.ticks,
                    s.skipped_periods,
                    s.overruns,
                    s.poses_published,
                    s.lateness_max_ns,
                    s.compute_max_ns
                );
                emit(foxglove::log(t, level, "fusion", &message));
            }
            _ => {}
        }
    }
}
