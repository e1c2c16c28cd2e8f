//! A subscriber of a channel whose kind is known only at run time ([`AnySubscriber`]): the
//! recorder, the latency monitor and the status board open whatever channels they find; the
//! fusion opens its devices' channels by their kind.

use core::time::Duration;

use posebus_shm_schema::services::{ChannelKind, Topic};
use posebus_shm_schema::{
    EmFrame, EngineStats, FusedPose, Health, ImuSample, OpticalFrame, PeerClock, Stamp, TruthFrame,
    UsFrameHeader,
};

use crate::{FrameSubscriber, Node, ReceiveCounters, Received, ReceivedFrame, Subscriber};
use crate::{TransportError, frames::FrameHeader};

/// A subscriber of one channel of any [`ChannelKind`].
pub enum AnySubscriber {
    /// Optical tracker frames.
    Optical(Subscriber<OpticalFrame>),
    /// EM tracker frames.
    Em(Subscriber<EmFrame>),
    /// IMU samples.
    Imu(Subscriber<ImuSample>),
    /// Ultrasound video frames.
    Ultrasound(FrameSubscriber<UsFrameHeader>),
    /// Fused poses of one tool.
    Fused(Subscriber<FusedPose>),
    /// The fusion loop's statistics.
    EngineStats(Subscriber<EngineStats>),
    /// A process's health reports.
    Health(Subscriber<Health>),
    /// The simulator's ground truth.
    Truth(Subscriber<TruthFrame>),
    /// A remote deployment's clock, as the bridge importing it measures it.
    PeerClock(Subscriber<PeerClock>),
}

/// A sample an [`AnySubscriber`] received, borrowed from shared memory.
pub enum AnyReceived {
    /// An optical frame.
    Optical(Received<OpticalFrame>),
    /// An EM frame.
    Em(Received<EmFrame>),
    /// An IMU sample.
    Imu(Received<ImuSample>),
    /// A video frame (header and pixels).
    Ultrasound(ReceivedFrame<UsFrameHeader>),
    /// A fused pose.
    Fused(Received<FusedPose>),
    /// Loop statistics.
    EngineStats(Received<EngineStats>),
    /// A health report.
    Health(Received<Health>),
    /// Ground truth.
    Truth(Received<TruthFrame>),
    /// A remote clock's estimate.
    PeerClock(Received<PeerClock>),
}

impl AnyReceived {
    /// The stamp of a stream sample (device frames, video, truth); `None` for the kinds
    /// without one (fused poses, statistics, health).
    pub fn stamp(&self) -> Option<&Stamp> {
        match self {
            Self::Optical(f) => Some(&f.stamp),
            Self::Em(f) => Some(&f.stamp),
            Self::Imu(f) => Some(&f.stamp),
            Self::Ultrasound(f) => Some(&f.user_header().stamp),
            Self::Truth(f) => Some(&f.stamp),
            Self::Fused(_) | Self::EngineStats(_) | Self::Health(_) | Self::PeerClock(_) => None,
        }
    }
}

impl AnySubscriber {
    /// Opens channel `service` of `kind` with a queue of `buffer` samples (`None`: the
    /// deepest the kind's QoS allows).
    ///
    /// # Errors
    /// [`TransportError`], e.g. when `buffer` exceeds what the channel allows.
    pub fn open(
        node: &Node,
        service: &str,
        kind: ChannelKind,
        buffer: Option<usize>,
    ) -> Result<Self, TransportError> {
        fn sub<T: Topic>(
            node: &Node,
            service: &str,
            buffer: Option<usize>,
        ) -> Result<Subscriber<T>, TransportError> {
            Subscriber::open(
                node,
                service,
                buffer.unwrap_or(T::QOS.subscriber_max_buffer_size),
            )
        }
        fn frames<H: FrameHeader>(
            node: &Node,
            service: &str,
            buffer: Option<usize>,
        ) -> Result<FrameSubscriber<H>, TransportError> {
            FrameSubscriber::open(
                node,
                service,
                buffer.unwrap_or(H::QOS.subscriber_max_buffer_size),
            )
        }
        Ok(match kind {
            ChannelKind::Optical => Self::Optical(sub(node, service, buffer)?),
            ChannelKind::Em => Self::Em(sub(node, service, buffer)?),
            ChannelKind::Imu => Self::Imu(sub(node, service, buffer)?),
            ChannelKind::Ultrasound => Self::Ultrasound(frames(node, service, buffer)?),
            ChannelKind::Fused => Self::Fused(sub(node, service, buffer)?),
            ChannelKind::EngineStats => Self::EngineStats(sub(node, service, buffer)?),
            ChannelKind::Health => Self::Health(sub(node, service, buffer)?),
            ChannelKind::Truth => Self::Truth(sub(node, service, buffer)?),
            ChannelKind::PeerClock => Self::PeerClock(sub(node, service, buffer)?),
        })
    }

    /// The channel's kind.
    pub fn kind(&self) -> ChannelKind {
        match self {
            Self::Optical(_) => ChannelKind::Optical,
            Self::Em(_) => ChannelKind::Em,
            Self::Imu(_) => ChannelKind::Imu,
            Self::Ultrasound(_) => ChannelKind::Ultrasound,
            Self::Fused(_) => ChannelKind::Fused,
            Self::EngineStats(_) => ChannelKind::EngineStats,
            Self::Health(_) => ChannelKind::Health,
            Self::Truth(_) => ChannelKind::Truth,
            Self::PeerClock(_) => ChannelKind::PeerClock,
        }
    }

    /// The next valid sample, if any (as [`Subscriber::receive`]). Allocation-free.
    ///
    /// # Errors
    /// iceoryx2's [`ReceiveError`](iceoryx2::port::ReceiveError).
    pub fn receive(&mut self) -> Result<Option<AnyReceived>, iceoryx2::port::ReceiveError> {
        Ok(match self {
            Self::Optical(s) => s.receive()?.map(AnyReceived::Optical),
            Self::Em(s) => s.receive()?.map(AnyReceived::Em),
            Self::Imu(s) => s.receive()?.map(AnyReceived::Imu),
            Self::Ultrasound(s) => s.receive()?.map(AnyReceived::Ultrasound),
            Self::Fused(s) => s.receive()?.map(AnyReceived::Fused),
            Self::EngineStats(s) => s.receive()?.map(AnyReceived::EngineStats),
            Self::Health(s) => s.receive()?.map(AnyReceived::Health),
            Self::Truth(s) => s.receive()?.map(AnyReceived::Truth),
            Self::PeerClock(s) => s.receive()?.map(AnyReceived::PeerClock),
        })
    }

    /// Sleeps until the publisher signals new data or `timeout` passes.
    ///
    /// # Errors
    /// iceoryx2's listener error (e.g. interrupted by a signal).
    pub fn wait(
        &self,
        timeout: Duration,
    ) -> Result<(), iceoryx2::port::listener::ListenerWaitError> {
        match self {
            Self::Optical(s) => s.wait(timeout),
            Self::Em(s) => s.wait(timeout),
            Self::Imu(s) => s.wait(timeout),
            Self::Ultrasound(s) => s.wait(timeout),
            Self::Fused(s) => s.wait(timeout),
            Self::EngineStats(s) => s.wait(timeout),
            Self::Health(s) => s.wait(timeout),
            Self::Truth(s) => s.wait(timeout),
            Self::PeerClock(s) => s.wait(timeout),
        }
    }

    /// The counters so far.
    pub fn counters(&self) -> &ReceiveCounters {
        match self {
            Self::Optical(s) => s.counters(),
            Self::Em(s) => s.counters(),
            Self::Imu(s) => s.counters(),
            Self::Ultrasound(s) => s.counters(),
            Self::Fused(s) => s.counters(),
            Self::EngineStats(s) => s.counters(),
            Self::Health(s) => s.counters(),
            Self::Truth(s) => s.counters(),
            Self::PeerClock(s) => s.counters(),
        }
    }

    /// Number of publishers connected to the channel now.
    pub fn publishers(&self) -> usize {
        match self {
            Self::Optical(s) => s.publishers(),
            Self::Em(s) => s.publishers(),
            Self::Imu(s) => s.publishers(),
            Self::Ultrasound(s) => s.publishers(),
            Self::Fused(s) => s.publishers(),
            Self::EngineStats(s) => s.publishers(),
            Self::Health(s) => s.publishers(),
            Self::Truth(s) => s.publishers(),
            Self::PeerClock(s) => s.publishers(),
        }
    }
}
