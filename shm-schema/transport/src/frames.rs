//! Channels of large frames (ultrasound video): a byte slice with a typed header.
//!
//! A frame service carries `[u8]` payloads with the header type `H` as iceoryx2's user
//! header, opened with `H::QOS`. The publisher loans a slice of the frame's size and lets
//! the caller write the pixels in place ([`FramePublisher::publish_in_place`]), so a frame
//! crosses into shared memory once and is never copied again; subscribers borrow it.

use core::mem::MaybeUninit;
use core::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use posebus_shm_schema::InvalidSample;
use posebus_shm_schema::clock;
use posebus_shm_schema::services::Topic;

use crate::{
    Node, PublishError, ReceiveCounters, SubscriberPorts, TransportError, event_port_error,
    open_event, service_error, service_name, with_qos,
};

/// A received frame: borrowed from shared memory (`user_header()` is the header,
/// `payload()` the bytes).
pub type ReceivedFrame<H> = Sample<ipc::Service, [u8], H>;

/// A frame header: a [`Topic`] whose samples also check the payload that comes with them.
pub trait FrameHeader: Topic + Default {
    /// Checks the header and that `payload` is what it describes.
    ///
    /// # Errors
    /// The first violation found.
    fn validate_frame(&self, payload: &[u8]) -> Result<(), InvalidSample>;
}

impl FrameHeader for posebus_shm_schema::UsFrameHeader {
    fn validate_frame(&self, payload: &[u8]) -> Result<(), InvalidSample> {
        posebus_shm_schema::UsFrameHeader::validate_frame(self, payload)
    }
}

fn open_frame_service<H: FrameHeader>(
    node: &Node,
    name: &str,
) -> Result<PubSubFactory<ipc::Service, [u8], H>, TransportError> {
    with_qos(
        node.service_builder(&service_name(name)?)
            .publish_subscribe::<[u8]>()
            .user_header::<H>(),
        H::QOS,
    )
    .open_or_create()
    .map_err(|e| service_error(name, e))
}

/// The one publisher of a frame channel.
pub struct FramePublisher<H: FrameHeader> {
    service: PubSubFactory<ipc::Service, [u8], H>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], H>,
    notifier: Notifier<ipc::Service>,
    max_frame_bytes: usize,
    next_seq: u64,
}

impl<H: FrameHeader> FramePublisher<H> {
    /// Opens channel `name` as its publisher, for frames of at most `max_frame_bytes`. The
    /// shared-memory pool (one frame per slot subscribers may hold) is allocated here.
    ///
    /// # Errors
    /// [`TransportError`], e.g. when another process already publishes on the channel.
    pub fn open(node: &Node, name: &str, max_frame_bytes: usize) -> Result<Self, TransportError> {
        let service = open_frame_service::<H>(node, name)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            .create()
            .map_err(|e| TransportError::Port {
                port: "publisher",
                service: name.to_string(),
                reason: format!("{e:?}"),
                transient: true,
            })?;
        let notifier = open_event(node, name)?
            .notifier_builder()
            .create()
            .map_err(|e| event_port_error("notifier", name, e))?;
        Ok(Self {
            service,
            publisher,
            notifier,
            max_frame_bytes,
            next_seq: 0,
        })
    }

    /// The largest frame this publisher can send, bytes.
    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_bytes
    }

    /// Loans a frame of `len` bytes in shared memory, lets `fill` write the header and the
    /// pixels in place, then numbers, stamps (publish time), sends it and wakes the
    /// listeners. When `fill` fails nothing is sent and no sequence number is used.
    ///
    /// # Safety
    /// When `fill` returns `Ok`, it must have initialized every byte of the slice it was
    /// given (the subscribers read all of them).
    ///
    /// # Errors
    /// [`FramePublishError`].
    pub unsafe fn publish_in_place<E>(
        &mut self,
        len: usize,
        fill: impl FnOnce(&mut H, &mut [MaybeUninit<u8>]) -> Result<(), E>,
    ) -> Result<u64, FramePublishError<E>> {
        if len > self.max_frame_bytes {
            return Err(FramePublishError::TooLarge {
                len,
                max: self.max_frame_bytes,
            });
        }
        let mut slot = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| FramePublishError::Publish(PublishError::Loan(e)))?;
        let mut header = H::default();
        fill(&mut header, slot.payload_mut()).map_err(FramePublishError::Fill)?;
        let seq = self.next_seq;
        self.next_seq += 1;
        header.set_published(seq, clock::now_ns());
        *slot.user_header_mut() = header;
        // SAFETY: the caller's `fill` initialized every byte (this function's contract).
        let frame = unsafe { slot.assume_init() };
        frame
            .send()
            .map_err(|e| FramePublishError::Publish(PublishError::Send(e)))?;
        let _ = self.notifier.notify();
        Ok(seq)
    }

    /// Copies `header` and `pixels` into a loaned frame and sends it (for sources that
    /// produce their frames in their own memory, such as a simulator or a replay).
    ///
    /// # Errors
    /// [`FramePublishError`].
    pub fn publish_copy(
        &mut self,
        header: &H,
        pixels: &[u8],
    ) -> Result<u64, FramePublishError<core::convert::Infallible>> {
        // SAFETY: the whole slice is written from `pixels`, which has its length.
        unsafe {
            self.publish_in_place(pixels.len(), |h, slot| {
                *h = *header;
                for (dst, src) in slot.iter_mut().zip(pixels) {
                    dst.write(*src);
                }
                Ok(())
            })
        }
    }

    /// Sequence number the next frame will get.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Number of subscribers connected now.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// Why a frame was not published.
#[derive(Debug, thiserror::Error)]
pub enum FramePublishError<E> {
    /// The frame exceeds the size the publisher was opened for.
    #[error("a frame of {len} bytes exceeds the channel's {max} bytes")]
    TooLarge {
        /// The frame's size.
        len: usize,
        /// The largest frame of the publisher.
        max: usize,
    },
    /// The caller's fill function failed (nothing was sent).
    #[error("the frame could not be filled: {0}")]
    Fill(E),
    /// Loaning or sending failed.
    #[error(transparent)]
    Publish(PublishError),
}

/// A subscriber of a frame channel: validates each frame (header and payload size),
/// counts rejections, tracks sequence gaps and publisher restarts.
pub struct FrameSubscriber<H: FrameHeader> {
    ports: SubscriberPorts<[u8], H>,
}

impl<H: FrameHeader> FrameSubscriber<H> {
    /// Opens channel `name` with a queue of `buffer` frames (1 for a newest-frame reader).
    ///
    /// # Errors
    /// [`TransportError`], e.g. when `buffer` exceeds what the channel allows.
    pub fn open(node: &Node, name: &str, buffer: usize) -> Result<Self, TransportError> {
        let service = open_frame_service::<H>(node, name)?;
        let ports = SubscriberPorts::open(
            node,
            name,
            service,
            buffer,
            H::QOS.subscriber_max_buffer_size,
        )?;
        Ok(Self { ports })
    }

    /// The next valid frame, if any. Invalid frames are counted and skipped.
    ///
    /// # Errors
    /// iceoryx2's [`ReceiveError`](iceoryx2::port::ReceiveError).
    pub fn receive(&mut self) -> Result<Option<ReceivedFrame<H>>, iceoryx2::port::ReceiveError> {
        while let Some(frame) = self.ports.subscriber.receive()? {
            let header = frame.user_header();
            let checked = header
                .validate_frame(frame.payload())
                .map(|()| header.seq());
            if self.ports.accept(checked, frame.origin()) {
                return Ok(Some(frame));
            }
        }
        Ok(None)
    }

    /// Sleeps until the publisher signals a new frame or `timeout` passes.
    ///
    /// # Errors
    /// iceoryx2's listener error (e.g. interrupted by a signal).
    pub fn wait(
        &self,
        timeout: Duration,
    ) -> Result<(), iceoryx2::port::listener::ListenerWaitError> {
        self.ports.wait(timeout)
    }

    /// The counters so far.
    pub fn counters(&self) -> &ReceiveCounters {
        self.ports.counters()
    }

    /// Number of publishers connected to the channel now.
    pub fn publishers(&self) -> usize {
        self.ports.publishers()
    }
}

#[cfg(test)]
mod tests {
    use posebus_shm_schema::{Name, UsFrameHeader, pixel_format};

    use super::*;
    use crate::create_node_with_prefix;

    fn header(width: u32, height: u32) -> UsFrameHeader {
        let mut h = UsFrameHeader::EMPTY;
        h.device = Name::new("us").unwrap();
        h.width = width;
        h.height = height;
        h.stride_bytes = width;
        h.format = pixel_format::GRAY8;
        h.stamp.t_meas_ns = clock::now_ns() - 1000;
        h.stamp.t_arrival_ns = clock::now_ns();
        h.stamp.provenance = posebus_shm_schema::provenance::LIVE;
        h
    }

    #[test]
    fn frames_arrive_whole_and_bad_ones_are_counted() {
        let prefix = "posebus_test_frames_";
        let node = create_node_with_prefix("frames", prefix).unwrap();
        let name = "posebus/us-test/frames";
        let mut publisher = FramePublisher::<UsFrameHeader>::open(&node, name, 64).unwrap();
        let mut subscriber = FrameSubscriber::<UsFrameHeader>::open(&node, name, 4).unwrap();

        let pixels: Vec<u8> = (0..32).collect();
        assert_eq!(publisher.publish_copy(&header(8, 4), &pixels).unwrap(), 0);
        // A header that does not match its payload is rejected by the subscriber.
        assert_eq!(publisher.publish_copy(&header(8, 5), &pixels).unwrap(), 1);
        // Too large for the channel: refused by the publisher, no sequence number used.
        assert!(matches!(
            publisher.publish_copy(&header(10, 10), &[0; 100]),
            Err(FramePublishError::TooLarge { len: 100, max: 64 })
        ));
        // A failing fill sends nothing.
        let failed = unsafe { publisher.publish_in_place(32, |_, _| Err("no frame")) };
        assert!(matches!(failed, Err(FramePublishError::Fill("no frame"))));
        assert_eq!(publisher.publish_copy(&header(4, 8), &pixels).unwrap(), 2);

        let first = subscriber.receive().unwrap().expect("a frame");
        assert_eq!(first.payload(), &pixels[..]);
        assert_eq!(first.user_header().stamp.seq, 0);
        assert!(first.user_header().stamp.t_publish_ns >= first.user_header().stamp.t_arrival_ns);
        drop(first);
        let third = subscriber.receive().unwrap().expect("a frame");
        assert_eq!(third.user_header().stamp.seq, 2);
        assert_eq!(third.user_header().height, 8);
        assert!(subscriber.receive().unwrap().is_none());
        assert_eq!(subscriber.counters().rejected, 1);
        assert_eq!(subscriber.counters().received, 2);
        // The rejected frame counts as a gap in the sequence.
        assert_eq!(subscriber.counters().lost, 1);
        drop(third);
        drop((subscriber, publisher, node));
        crate::remove_namespace_files(prefix);
    }
}
