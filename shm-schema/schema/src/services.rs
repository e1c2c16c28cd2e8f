//! Service names and the quality of service each service is opened with.
//!
//! Both sides of a channel must agree on its settings, so the settings are part of the
//! contract: every process opens a service through [`Topic::QOS`] of its payload type, and
//! no process can open a channel differently.
//!
//! Every pub-sub service is paired with an event service of the same name: the publisher
//! notifies it after each send so consumers can sleep until data arrives.
//!
//! ```
//! use posebus_shm_schema::services::{self, Topic};
//! use posebus_shm_schema::FusedPose;
//! assert_eq!(services::fused("pointer"), "posebus/fused/pointer");
//! assert_eq!(FusedPose::QOS.max_publishers, 1);
//! ```

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;

use crate::{
    EmFrame, EngineStats, FusedPose, Health, ImuSample, InvalidSample, OpticalFrame, PeerClock,
    TruthFrame, UsFrameHeader,
};

/// Every posebus service name starts with this.
pub const PREFIX: &str = "posebus/";
/// Engine statistics.
pub const ENGINE_STATS: &str = "posebus/engine/stats";
/// The simulator's ground truth.
pub const SIM_TRUTH: &str = "posebus/sim/truth";

/// The frames of a tracking device named `device` in the deployment (optical or EM).
pub fn device_frames(device: &str) -> String {
    format!("{PREFIX}{device}/frames")
}

/// The samples of an inertial measurement unit named `device` in the deployment.
///
/// ```
/// assert_eq!(posebus_shm_schema::services::device_samples("imu"), "posebus/imu/samples");
/// ```
pub fn device_samples(device: &str) -> String {
    format!("{PREFIX}{device}/samples")
}

/// The fused poses of the tool named `tool`.
pub fn fused(tool: &str) -> String {
    format!("{PREFIX}fused/{tool}")
}

/// The fused poses of the tool `tool` of the remote deployment `deployment`, as the bridge
/// importing it republishes them here (every time stamp translated into this host's clock).
///
/// ```
/// use posebus_shm_schema::services;
/// assert_eq!(
///     services::remote_fused("theatre", "pointer"),
///     "posebus/remote/theatre/fused/pointer"
/// );
/// ```
pub fn remote_fused(deployment: &str, tool: &str) -> String {
    format!("{PREFIX}remote/{deployment}/fused/{tool}")
}

/// The clock of the remote deployment `deployment` as the bridge importing it measures it
/// ([`PeerClock`]).
pub fn remote_clock(deployment: &str) -> String {
    format!("{PREFIX}remote/{deployment}/clock")
}

/// The health reports of the process named `process`.
pub fn health(process: &str) -> String {
    format!("{PREFIX}health/{process}")
}

/// Settings of a publish-subscribe service. When creating, these are the values; when
/// opening, iceoryx2 treats them as the minimum the existing service must offer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    /// Publishers allowed at once: 1, so a second writer is refused.
    pub max_publishers: usize,
    /// Subscribers allowed at once.
    pub max_subscribers: usize,
    /// Processes (nodes) allowed to open the service at once.
    pub max_nodes: usize,
    /// The largest queue a subscriber may ask for.
    pub subscriber_max_buffer_size: usize,
    /// Samples a late-joining subscriber receives from the past.
    pub history_size: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed_samples: usize,
    /// A full subscriber queue drops its oldest sample instead of blocking the publisher
    /// (always true: a slow consumer never stalls a producer; it sees the gap in `seq`).
    pub safe_overflow: bool,
}

/// Settings of the event service paired with each pub-sub service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventQos {
    /// Notifiers allowed at once (the publisher's).
    pub max_notifiers: usize,
    /// Listeners allowed at once.
    pub max_listeners: usize,
    /// Processes allowed to open the service at once.
    pub max_nodes: usize,
}

/// The event settings of every posebus service.
pub const EVENT_QOS: EventQos = EventQos {
    max_notifiers: 1,
    max_listeners: 16,
    max_nodes: 24,
};

const STREAM_QOS: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 12,
    max_nodes: 24,
    subscriber_max_buffer_size: 128,
    history_size: 1,
    subscriber_max_borrowed_samples: 4,
    safe_overflow: true,
};

/// A payload type with its service settings: the link between a layout and a channel.
pub trait Topic: ZeroCopySend + Copy + Debug + Send + 'static {
    /// The settings every process opens this payload's services with.
    const QOS: PubSubQos;

    /// Checks the sample before use (see [`InvalidSample`]).
    ///
    /// # Errors
    /// The first violation found.
    fn validate(&self) -> Result<(), InvalidSample>;

    /// The per-channel sequence number.
    fn seq(&self) -> u64;

    /// Measurement time of the sample, 0 if it is not a measurement.
    fn t_meas_ns(&self) -> u64;

    /// Called by the publisher right before sending: sets the sequence number and the
    /// publish time.
    fn set_published(&mut self, seq: u64, t_publish_ns: u64);

    /// The iceoryx2 type name of the payload (`posebus.<Type>.v<SCHEMA_VERSION>`), which
    /// every process opening the channel must declare.
    fn iceoryx_type_name() -> &'static str {
        // SAFETY: the derive only returns the literal given to #[type_name].
        unsafe { <Self as ZeroCopySend>::type_name() }
    }
}

/// Implements [`Topic`] for a sample type: its QoS and where its counters live (in a
/// [`Stamp`](crate::Stamp) named `stamp`, or in `seq` / `t_publish_ns` fields of its own, with
/// an optional measurement-time field).
macro_rules! topic {
    ($ty:ty, $qos:expr, stamped) => {
        impl Topic for $ty {
            const QOS: PubSubQos = $qos;
            fn validate(&self) -> Result<(), InvalidSample> {
                <$ty>::validate(self)
            }
            fn seq(&self) -> u64 {
                self.stamp.seq
            }
            fn t_meas_ns(&self) -> u64 {
                self.stamp.t_meas_ns
            }
            fn set_published(&mut self, seq: u64, t_publish_ns: u64) {
                self.stamp.seq = seq;
                self.stamp.t_publish_ns = t_publish_ns;
            }
        }
    };
    ($ty:ty, $qos:expr, own $(, $t_meas:ident)?) => {
        impl Topic for $ty {
            const QOS: PubSubQos = $qos;
            fn validate(&self) -> Result<(), InvalidSample> {
                <$ty>::validate(self)
            }
            fn seq(&self) -> u64 {
                self.seq
            }
            fn t_meas_ns(&self) -> u64 {
                0 $(+ self.$t_meas)?
            }
            fn set_published(&mut self, seq: u64, t_publish_ns: u64) {
                self.seq = seq;
                self.t_publish_ns = t_publish_ns;
            }
        }
    };
}

// 2 s of buffer at 60 Hz for recorders and monitors.
topic!(OpticalFrame, STREAM_QOS, stamped);
topic!(EmFrame, STREAM_QOS, stamped);
// A second of buffer at the simulator's 1 kHz truth rate.
topic!(
    TruthFrame,
    PubSubQos {
        max_subscribers: 4,
        subscriber_max_buffer_size: 1024,
        ..STREAM_QOS
    },
    stamped
);
// A second of buffer at an IMU's 1 kHz: the fusion drains it every tick, a recorder at its
// own pace.
topic!(
    ImuSample,
    PubSubQos {
        subscriber_max_buffer_size: 1024,
        ..STREAM_QOS
    },
    stamped
);
// Half a second of buffer at 1 kHz; latest-value readers ask for a queue of 1.
topic!(
    FusedPose,
    PubSubQos {
        subscriber_max_buffer_size: 512,
        ..STREAM_QOS
    },
    own,
    t_meas_ns
);
topic!(
    EngineStats,
    PubSubQos {
        subscriber_max_buffer_size: 16,
        ..STREAM_QOS
    },
    own
);
topic!(
    Health,
    PubSubQos {
        subscriber_max_buffer_size: 16,
        ..STREAM_QOS
    },
    own
);
topic!(
    PeerClock,
    PubSubQos {
        subscriber_max_buffer_size: 16,
        ..STREAM_QOS
    },
    own
);
// Video frames are large (up to 6 MB): the publisher's pool holds a sample for every slot
// a subscriber may queue or borrow, so queues are short. A recorder keeps up at 60 Hz with
// a queue of 8 (133 ms); a display reads the newest frame.
topic!(
    UsFrameHeader,
    PubSubQos {
        max_subscribers: 6,
        subscriber_max_buffer_size: 8,
        subscriber_max_borrowed_samples: 2,
        ..STREAM_QOS
    },
    stamped
);

/// What a posebus channel carries, known from the type names its service declares: how
/// tools that take any channel (the monitor, the recorder) tell channels apart, including
/// ones that appear after they started.
///
/// ```
/// use posebus_shm_schema::services::{ChannelKind, Topic};
/// use posebus_shm_schema::{FusedPose, UsFrameHeader};
/// assert_eq!(
///     ChannelKind::from_type_name(FusedPose::iceoryx_type_name()),
///     Some(ChannelKind::Fused)
/// );
/// // A video channel is a slice channel: its user header names it.
/// assert_eq!(
///     ChannelKind::from_type_names("[u8]", UsFrameHeader::iceoryx_type_name()),
///     Some(ChannelKind::Ultrasound)
/// );
/// ```
///
/// (Rust-only: not part of the C header.)
///
/// cbindgen:ignore
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ChannelKind {
    /// Optical tracker frames ([`OpticalFrame`]).
    Optical,
    /// EM tracker frames ([`EmFrame`]).
    Em,
    /// Inertial measurement unit samples ([`ImuSample`]).
    Imu,
    /// Ultrasound video frames (a slice channel with a [`UsFrameHeader`]).
    Ultrasound,
    /// Fused poses of one tool ([`FusedPose`]).
    Fused,
    /// The fusion loop's statistics ([`EngineStats`]).
    EngineStats,
    /// A process's health reports ([`Health`]).
    Health,
    /// The simulator's ground truth ([`TruthFrame`]).
    Truth,
    /// A remote deployment's clock as a bridge measures it ([`PeerClock`]).
    PeerClock,
}

impl ChannelKind {
    /// Every kind.
    pub const ALL: [Self; 9] = [
        Self::Optical,
        Self::Em,
        Self::Imu,
        Self::Ultrasound,
        Self::Fused,
        Self::EngineStats,
        Self::Health,
        Self::Truth,
        Self::PeerClock,
    ];

    /// Lower-case name, as in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Optical => "optical",
            Self::Em => "em",
            Self::Imu => "imu",
            Self::Ultrasound => "ultrasound",
            Self::Fused => "fused",
            Self::EngineStats => "engine_stats",
            Self::Health => "health",
            Self::Truth => "truth",
            Self::PeerClock => "peer_clock",
        }
    }

    /// The iceoryx2 type name that identifies the kind: the payload's, or for the video
    /// slice channel its user header's.
    pub fn type_name(self) -> &'static str {
        match self {
            Self::Optical => OpticalFrame::iceoryx_type_name(),
            Self::Em => EmFrame::iceoryx_type_name(),
            Self::Imu => ImuSample::iceoryx_type_name(),
            Self::Ultrasound => UsFrameHeader::iceoryx_type_name(),
            Self::Fused => FusedPose::iceoryx_type_name(),
            Self::EngineStats => EngineStats::iceoryx_type_name(),
            Self::Health => Health::iceoryx_type_name(),
            Self::Truth => TruthFrame::iceoryx_type_name(),
            Self::PeerClock => PeerClock::iceoryx_type_name(),
        }
    }

    /// The kind whose type name is `type_name`.
    pub fn from_type_name(type_name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.type_name() == type_name)
    }

    /// The kind of a pub-sub service from its payload and user-header type names.
    pub fn from_type_names(payload: &str, user_header: &str) -> Option<Self> {
        Self::from_type_name(payload).or_else(|| Self::from_type_name(user_header))
    }

    /// The settings its services are opened with.
    pub fn qos(self) -> PubSubQos {
        match self {
            Self::Optical => OpticalFrame::QOS,
            Self::Em => EmFrame::QOS,
            Self::Imu => ImuSample::QOS,
            Self::Ultrasound => UsFrameHeader::QOS,
            Self::Fused => FusedPose::QOS,
            Self::EngineStats => EngineStats::QOS,
            Self::Health => Health::QOS,
            Self::Truth => TruthFrame::QOS,
            Self::PeerClock => PeerClock::QOS,
        }
    }

    /// Whether its samples are a device's measurements (measurement and arrival times, a
    /// frame counter): what drivers and the simulator publish.
    pub fn is_measurement(self) -> bool {
        matches!(
            self,
            Self::Optical | Self::Em | Self::Imu | Self::Ultrasound | Self::Truth
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_kinds_are_found_by_type_name() {
        for kind in ChannelKind::ALL {
            assert_eq!(
                ChannelKind::from_type_names(kind.type_name(), "()"),
                Some(kind)
            );
        }
        assert_eq!(
            ChannelKind::from_type_names("u8", UsFrameHeader::iceoryx_type_name()),
            Some(ChannelKind::Ultrasound)
        );
        assert_eq!(ChannelKind::from_type_names("posebus.Other.v1", "()"), None);
    }
}
