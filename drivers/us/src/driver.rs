//! The video driver's loop: open the source, then grab, stamp, retrieve into a loaned
//! shared-memory frame and publish; reopen with backoff when the source fails.

use std::time::Duration;

use anyhow::Context as _;
use hdrhistogram::Histogram;
use posebus_config::{Deployment, Device, Driver, UsDevice, VideoSource};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_shm_schema::{HealthState, Name, UsFrameHeader, provenance};
use posebus_transport::{FramePublishError, FramePublisher, HealthReporter, Node};
use serde::Serialize;
use tracing::{info, warn};

use crate::source::{SourceError, VideoInput};

const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// The health channel name of the driver of `device`.
pub fn process_name(device: &str) -> String {
    format!("us-{device}")
}

/// What a run did (printed as JSON with `--summary`).
#[derive(Debug, Default, Clone, Serialize)]
pub struct Summary {
    /// The device.
    pub device: String,
    /// The source (device path, file, or "synthetic frames").
    pub source: String,
    /// Frame size and format published.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// "gray" or "bgr".
    pub format: String,
    /// Seconds of streaming.
    pub streaming_s: f64,
    /// Frames published.
    pub frames_published: u64,
    /// Frames the source delivered that were lost (late grabs, skipped to stay live).
    pub frames_dropped: u64,
    /// Frames grabbed but not published: they did not decode or convert.
    pub frames_rejected: u64,
    /// Frames that arrived in another size and were resized.
    pub frames_resized: u64,
    /// Frames OpenCV's retrieve wrote straight into shared memory (colour frames of the
    /// configured size); the others were decoded, then converted or resized into it.
    pub frames_in_place: u64,
    /// Frames that could not be loaned or sent.
    pub publish_errors: u64,
    /// Times the source was opened again after failing.
    pub reopens: u64,
    /// Frames published per second of streaming.
    pub rate_hz: f64,
    /// Median time from the grab to the frame in shared memory (retrieve, convert,
    /// publish), us.
    pub grab_to_publish_us_p50: f64,
    /// 99th percentile of the same, us.
    pub grab_to_publish_us_p99: f64,
}

/// The driver of one video device.
pub struct UsDriver {
    device: Device,
    config: UsDevice,
    name: Name,
    publisher: FramePublisher<UsFrameHeader>,
    health: HealthReporter,
    summary: Summary,
    latency_ns: Histogram<u64>,
    /// Frames lost by earlier openings of the source, and frames grabbed but not published.
    lost_before: u64,
}

impl UsDriver {
    /// Where its frames come from: a capture device is live, a video file a replay, the
    /// driver's own pattern simulated.
    fn provenance(&self) -> u32 {
        match self.config.source {
            VideoSource::V4l2(_) => provenance::LIVE,
            VideoSource::File { .. } => provenance::REPLAY,
            VideoSource::Synthetic => provenance::SIMULATED,
        }
    }
}

impl UsDriver {
    /// Opens the frame channel and the health channel of video device `name`.
    ///
    /// # Errors
    /// When the device is not a video device of the deployment or a channel cannot be
    /// opened.
    pub fn open(node: &Node, deployment: &Deployment, name: &str) -> anyhow::Result<Self> {
        let device = deployment
            .device(name)
            .with_context(|| format!("no device {name:?} in {}", deployment.origin))?
            .clone();
        let Driver::Us(config) = &device.driver else {
            anyhow::bail!("device {name:?} does not have driver = \"us\"");
        };
        let config = config.clone();
        let frame_bytes =
            config.width as usize * config.height as usize * config.format.bytes_per_pixel();
        let publisher = FramePublisher::open(node, &device.service(), frame_bytes)?;
        let health = HealthReporter::open(node, &process_name(name))?;
        Ok(Self {
            summary: Summary {
                device: name.to_string(),
                width: config.width,
                height: config.height,
                format: match config.format {
                    posebus_config::PixelFormat::Gray8 => "gray".into(),
                    posebus_config::PixelFormat::Bgr8 => "bgr".into(),
                },
                ..Summary::default()
            },
            name: Name::new(name).context("device name")?,
            device,
            config,
            publisher,
            health,
            latency_ns: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds"),
            lost_before: 0,
        })
    }

    /// Applies the device's real-time scheduling request to the calling thread (logged when
    /// refused); keep the result alive while running.
    pub fn apply_realtime(&self) -> posebus_rt::realtime::RealtimeSetup {
        posebus_rt::realtime::apply(&self.config.realtime)
    }

    /// Streams (reopening the source when it fails) until `shutdown`, `until_ns`, or the
    /// end of a file that does not loop.
    pub fn run(&mut self, shutdown: &Shutdown, until_ns: Option<u64>) -> Summary {
        let mut backoff = BACKOFF_MIN;
        let mut opened = 0u64;
        let over = || shutdown.requested() || until_ns.is_some_and(|end| clock::now_ns() >= end);
        let mut streaming_ns = 0;
        while !over() {
            let state = if opened == 0 {
                HealthState::Connecting
            } else {
                HealthState::Reconnecting
            };
            let mut input = match VideoInput::open(&self.config, self.device.rate_hz) {
                Ok(input) => input,
                Err(e) => {
                    warn!("{}: {e}", self.device.name);
                    self.health.counters().errors += 1;
                    self.health.set_state(state, &e.to_string());
                    self.health.tick(clock::now_ns());
                    sleep_unless(shutdown, backoff);
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    continue;
                }
            };
            if opened > 0 {
                self.summary.reopens += 1;
                self.health.counters().reconnects += 1;
            }
            opened += 1;
            self.summary.source = input.describe().to_string();
            info!(
                device = self.device.name,
                source = input.describe(),
                "streaming"
            );
            self.health.set_state(
                HealthState::Streaming,
                &format!(
                    "{}x{} from {}",
                    self.config.width,
                    self.config.height,
                    input.describe()
                ),
            );
            let started = clock::now_ns();
            let result = self.stream(&mut input, shutdown, until_ns);
            streaming_ns += clock::now_ns() - started;
            self.summary.frames_resized += input.resized_frames;
            self.summary.frames_in_place += input.in_place_frames;
            // Counted here, not per frame: drops right before the end of a file reach no
            // frame header.
            self.summary.frames_dropped += input.dropped_total();
            self.lost_before += input.dropped_total();
            if clock::now_ns() - started > 1_000_000_000 {
                // It streamed for a while: a fresh failure, retried soon.
                backoff = BACKOFF_MIN;
            }
            match result {
                Ok(()) => break,
                Err(e) => {
                    warn!("{}: {e}; reopening", self.device.name);
                    self.health.counters().errors += 1;
                    self.health.set_state(HealthState::Faulted, &e.to_string());
                    sleep_unless(shutdown, backoff);
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                }
            }
        }
        self.health
            .set_state(HealthState::Stopping, "shutting down");
        self.summary.streaming_s = streaming_ns as f64 * 1e-9;
        if self.summary.streaming_s > 0.0 {
            self.summary.rate_hz = self.summary.frames_published as f64 / self.summary.streaming_s;
        }
        self.summary.grab_to_publish_us_p50 = self.latency_ns.value_at_quantile(0.5) as f64 / 1e3;
        self.summary.grab_to_publish_us_p99 = self.latency_ns.value_at_quantile(0.99) as f64 / 1e3;
        self.summary.clone()
    }

    /// Publishes frames until stopped or the file ends (`Ok`), or the source fails.
    fn stream(
        &mut self,
        input: &mut VideoInput,
        shutdown: &Shutdown,
        until_ns: Option<u64>,
    ) -> Result<(), SourceError> {
        let stop = || shutdown.requested() || until_ns.is_some_and(|end| clock::now_ns() >= end);
        let frame_bytes = input.frame_bytes();
        let stride_bytes = input.row_bytes() as u32;
        loop {
            self.health.tick(clock::now_ns());
            let Some(grabbed) = input.grab(&stop)? else {
                return Ok(());
            };
            let header = UsFrameHeader {
                stamp: posebus_shm_schema::Stamp {
                    t_meas_ns: grabbed.t_capture_ns.saturating_sub(self.device.latency_ns),
                    t_arrival_ns: grabbed.t_arrival_ns,
                    device_frame: grabbed.source_frame,
                    provenance: self.provenance(),
                    ..posebus_shm_schema::Stamp::ZERO
                },
                spacing_mm: self.config.spacing_mm,
                dropped_total: self.lost_before + input.dropped_total(),
                device: self.name,
                width: self.config.width,
                height: self.config.height,
                stride_bytes,
                format: self.config.format.schema_value(),
            };
            // SAFETY: `retrieve_into` writes every byte of the slice when it returns Ok.
            let sent = unsafe {
                self.publisher.publish_in_place(frame_bytes, |h, pixels| {
                    *h = header;
                    input.retrieve_into(pixels)
                })
            };
            match sent {
                Ok(_) => {
                    self.summary.frames_published += 1;
                    self.health.counters().published += 1;
                    let _ = self
                        .latency_ns
                        .record((clock::now_ns() - grabbed.t_arrival_ns).max(1));
                }
                Err(FramePublishError::Fill(e)) => {
                    // A frame the readers will never see: lost as far as they know.
                    self.lost_before += 1;
                    self.summary.frames_rejected += 1;
                    self.health.counters().rejected += 1;
                    warn!("{}: {e}", self.device.name);
                }
                Err(e) => {
                    self.lost_before += 1;
                    self.summary.publish_errors += 1;
                    self.health.counters().errors += 1;
                    warn!("{}: {e}", self.device.name);
                }
            }
        }
    }
}

fn sleep_unless(shutdown: &Shutdown, duration: Duration) {
    let _ = clock::sleep_ns(duration.as_nanos() as u64, || shutdown.requested());
}
