//! Ultrasound: the simulated water-tank session (`posebus-sim watertank`), its temporal
//! calibration (`posebus calibrate temporal`), and the video driver (`posebus-us`) playing
//! the session's video live, a synthetic 1080p60 stream, and sources that fail.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use posebus_seqfile::Sequence;
use posebus_shm_schema::{Health, HealthState, UsFrameHeader, pixel_format, services};
use posebus_tests::{Namespace, Proc, ReferenceLoop, Watchdog, wait_until};
use posebus_transport::FrameSubscriber;
use posebus_us::source::synthetic_frame_number;
use serde_json::Value;

fn deployment(ns: &Namespace, source: &str, extra: &str, rate_hz: f64) -> String {
    let text = format!(
        "[[devices]]\nname = \"us\"\nkind = \"ultrasound\"\ndriver = \"us\"\nrate_hz = {rate_hz}\nlatency_ms = 40\n[devices.us]\nsource = \"{source}\"\n{extra}\n"
    );
    ns.file("us.toml", &text).display().to_string()
}

fn json(process: &Proc) -> Value {
    serde_json::from_str(process.stdout().trim())
        .unwrap_or_else(|e| panic!("{e}: {}\n{}", process.stdout(), process.stderr()))
}

/// Waits up to `timeout_s` for `process` to exit successfully; the JSON it printed.
fn json_at_exit(process: &mut Proc, timeout_s: u64) -> Value {
    let status = process.wait_timeout(Duration::from_secs(timeout_s));
    assert!(
        status.is_some_and(|s| s.success()),
        "{status:?}\n{}",
        process.stderr()
    );
    json(process)
}

/// What a test consumer saw of the frame channel.
#[derive(Default, Debug)]
struct Seen {
    frames: u64,
    first_device_frame: Option<u64>,
    last_device_frame: u64,
    device_frame_gaps: u64,
    last_t_meas: u64,
    disorder: u64,
    first_at: Option<Instant>,
    last_at: Option<Instant>,
}

impl Seen {
    fn frame(&mut self, header: &UsFrameHeader) {
        let frame = header.stamp.device_frame;
        if self.first_device_frame.is_some() {
            if frame != self.last_device_frame + 1 {
                self.device_frame_gaps += 1;
            }
            if header.stamp.t_meas_ns <= self.last_t_meas {
                self.disorder += 1;
            }
        } else {
            self.first_device_frame = Some(frame);
            self.first_at = Some(Instant::now());
        }
        self.last_at = Some(Instant::now());
        self.last_device_frame = frame;
        self.last_t_meas = header.stamp.t_meas_ns;
        self.frames += 1;
    }

    /// Frames per second of the consumer's clock over the run.
    fn rate_hz(&self) -> f64 {
        let span = match (self.first_at, self.last_at) {
            (Some(a), Some(b)) => (b - a).as_secs_f64(),
            _ => 0.0,
        };
        self.frames.saturating_sub(1) as f64 / span.max(1e-9)
    }
}

#[test]
fn the_water_tank_latency_is_recovered_and_its_video_streams_at_rate_without_loss() {
    let _watchdog = Watchdog::start("water tank", Duration::from_secs(240));
    let ns = Namespace::new("us_tank");
    // 11 s of PAL video at 25 fps, 31.5 ms behind the probe.
    let (dir, session) = water_tank(
        &ns,
        "tank",
        &["--seconds", "11", "--latency-ms", "31.5"],
        120,
    );
    assert_eq!(session["video_frames"], 275);

    // The calibration finds the injected latency.
    let plot = dir.join("lag.png");
    let mut calibrate = ns.spawn(
        "posebus",
        &[
            "calibrate",
            "temporal",
            "--tracker",
            dir.join("tracker.igs.mha").to_str().unwrap(),
            "--tool",
            "ProbeToTracker",
            "--video",
            dir.join("video.igs.mha").to_str().unwrap(),
            "--plot",
            plot.to_str().unwrap(),
        ],
    );
    let result = json_at_exit(&mut calibrate, 60);
    let lag_s = result["lag_s"].as_f64().unwrap();
    assert!((lag_s - 0.0315).abs() < 0.001, "{result}");
    assert!(result["quality"].as_f64().unwrap() > 0.95, "{result}");
    assert_eq!(result["second"]["details"]["frames_without_line"], 0);
    assert!(std::fs::metadata(&plot).unwrap().len() > 10_000);

    // The driver plays the FFV1 file live: every frame, in order, at 25 Hz, and each
    // frame's pixels are exactly the simulator's (FFV1 is lossless).
    let config = deployment(
        &ns,
        &format!("file:{}", dir.join("video.mkv").display()),
        "width = 720\nheight = 576",
        25.0,
    );
    let node = ns.node("tank-test");
    let mut subscriber =
        FrameSubscriber::<UsFrameHeader>::open(&node, &services::device_frames("us"), 8).unwrap();
    let reference = Sequence::read(dir.join("video.igs.mha")).unwrap();
    let mut driver = ns.spawn(
        "posebus-us",
        &["--config", &config, "--duration", "10", "--summary"],
    );
    let mut seen = Seen::default();
    let mut compared = 0;
    let mut mismatched = Vec::new();
    receive_until_exit(&mut driver, &mut subscriber, |frame| {
        let header = *frame.user_header();
        assert_eq!((header.width, header.height), (720, 576));
        assert_eq!(header.format, pixel_format::GRAY8);
        seen.frame(&header);
        if header.stamp.device_frame % 10 == 0 {
            let index = header.stamp.device_frame as usize;
            compared += 1;
            if reference.image(index) != Some(frame.payload()) {
                mismatched.push(index);
            }
        }
    });
    let summary = json_at_exit(&mut driver, 10);
    assert!(
        mismatched.is_empty(),
        "frames differ from the simulator's: {mismatched:?}"
    );
    assert!(compared >= 20, "{compared} frames compared");
    // 10 s at 25 Hz, none lost anywhere: not by the driver, not in the channel.
    assert!((245..=255).contains(&seen.frames), "{seen:?}\n{summary}");
    assert_eq!(summary["frames_dropped"], 0, "{summary}");
    assert_eq!(summary["frames_rejected"], 0, "{summary}");
    assert_eq!(seen.device_frame_gaps, 0, "{seen:?}");
    assert_eq!(seen.disorder, 0, "{seen:?}");
    assert_eq!(subscriber.counters().lost, 0);
    assert_eq!(subscriber.counters().rejected, 0);
    assert!((24.0..26.0).contains(&seen.rate_hz()), "{seen:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_1080p60_stream_is_published_at_rate_and_every_frame_is_whole() {
    let _watchdog = Watchdog::start("1080p60", Duration::from_secs(120));
    let ns = Namespace::new("us_1080");
    let config = deployment(
        &ns,
        "synthetic",
        "width = 1920\nheight = 1080\nformat = \"bgr\"",
        60.0,
    );
    let node = ns.node("hd-test");
    let mut subscriber =
        FrameSubscriber::<UsFrameHeader>::open(&node, &services::device_frames("us"), 8).unwrap();
    let mut driver = ns.spawn(
        "posebus-us",
        &["--config", &config, "--duration", "6", "--summary"],
    );
    let mut seen = Seen::default();
    let mut torn = 0;
    // What this machine allows a 60 Hz loop of an ordinary process meanwhile.
    let reference = ReferenceLoop::ordinary(60.0);
    receive_until_exit(&mut driver, &mut subscriber, |frame| {
        let header = *frame.user_header();
        assert_eq!(frame.payload().len(), 1920 * 1080 * 3);
        // The synthetic source writes the frame number into the pixels themselves.
        if synthetic_frame_number(frame.payload()) != Some(header.stamp.device_frame) {
            torn += 1;
        }
        seen.frame(&header);
    });
    let share = reference.finish();
    let summary = json_at_exit(&mut driver, 10);
    assert_eq!(torn, 0);
    assert_eq!(subscriber.counters().rejected, 0);
    assert_eq!(seen.disorder, 0);
    // Every frame missing from what this consumer saw is accounted for: either the driver
    // could not keep it (reported as dropped) or this consumer fell more than its 8-frame
    // queue (133 ms) behind during a vCPU stall and the channel overwrote it (a gap in the
    // publish sequence, counted as lost).
    let spanned = seen.last_device_frame - seen.first_device_frame.unwrap() + 1;
    let dropped = summary["frames_dropped"].as_u64().unwrap();
    let lost = subscriber.counters().lost;
    assert!(
        spanned - seen.frames >= lost,
        "{seen:?} lost {lost}\n{summary}"
    );
    assert!(
        spanned - seen.frames - lost <= dropped,
        "{seen:?} lost {lost}\n{summary}"
    );
    // These VMs stall for up to a few hundred ms, and other jobs may share the cores: judged
    // against the periods a bare 60 Hz loop ran in the same window (the driver's backlog of
    // 4 frames rides the shorter stalls out).
    eprintln!(
        "1080p60: {:.1} Hz, {} of {spanned} frames; a 60 Hz loop ran {:.1} % of its periods",
        seen.rate_hz(),
        seen.frames,
        100.0 * share
    );
    assert!(
        seen.rate_hz() > 0.85 * share * 60.0,
        "a 60 Hz loop ran {:.0} % of its periods: {seen:?}\n{summary}",
        100.0 * share
    );
    assert!(
        seen.frames as f64 >= 0.9 * share * spanned as f64,
        "a 60 Hz loop ran {:.0} % of its periods: {seen:?}\n{summary}",
        100.0 * share
    );
}

#[test]
fn missing_and_corrupt_sources_are_reported_and_retried_and_a_truncated_file_plays_its_frames() {
    let _watchdog = Watchdog::start("bad sources", Duration::from_secs(120));
    let ns = Namespace::new("us_bad");
    let node = ns.node("bad-test");
    let mut health =
        posebus_transport::Subscriber::<Health>::open(&node, &services::health("us-us"), 16)
            .unwrap();
    let garbage = ns.file("garbage.mkv", &"not a video at all ".repeat(5000));
    for source in [
        "v4l2:/dev/video-posebus-none".to_string(),
        format!("file:{}", garbage.display()),
    ] {
        let config = deployment(&ns, &source, "", 25.0);
        let mut driver = ns.spawn("posebus-us", &["--config", &config, "--summary"]);
        let mut reported = None;
        assert!(
            wait_until(Duration::from_secs(20), || {
                while let Some(h) = health.receive().unwrap() {
                    if h.state() == Some(HealthState::Connecting)
                        && h.detail().contains("cannot open")
                    {
                        reported = Some(h.detail().to_string());
                    }
                }
                reported.is_some()
            }),
            "{source}: no health report\n{}",
            driver.stderr()
        );
        // It keeps trying instead of exiting.
        std::thread::sleep(Duration::from_millis(500));
        assert!(driver.running(), "{source}");
        assert!(driver.terminate().success());
        assert_eq!(json(&driver)["frames_published"], 0);
    }
    // A file cut in the middle plays the frames before the cut, then ends cleanly.
    let (dir, _) = water_tank(&ns, "cut", &["--seconds", "2", "--size", "320x240"], 60);
    let video = dir.join("video.mkv");
    let bytes = std::fs::read(&video).unwrap();
    let cut = dir.join("cut.mkv");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let config = deployment(
        &ns,
        &format!("file:{}", cut.display()),
        "width = 320\nheight = 240",
        50.0,
    );
    let mut driver = ns.spawn("posebus-us", &["--config", &config, "--summary"]);
    let published = json_at_exit(&mut driver, 30)["frames_published"]
        .as_u64()
        .unwrap();
    assert!((10..50).contains(&published), "{published} of 50 frames");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_colour_file_is_retrieved_straight_into_shared_memory_and_one_of_another_size_is_resized() {
    let _watchdog = Watchdog::start("colour file", Duration::from_secs(120));
    let ns = Namespace::new("us_bgr");
    let (dir, _) = water_tank(&ns, "bgr", &["--seconds", "2", "--size", "320x240"], 60);
    let video = format!("file:{}", dir.join("video.mkv").display());
    let reference = Sequence::read(dir.join("video.igs.mha")).unwrap();
    let node = ns.node("bgr-test");
    // The file's own size (OpenCV decodes into the slice), then another one (each frame
    // is decoded, resized and converted into the slice).
    for (width, height) in [(320u32, 240u32), (160, 120)] {
        let config = deployment(
            &ns,
            &video,
            &format!("width = {width}\nheight = {height}\nformat = \"bgr\""),
            50.0,
        );
        let mut subscriber =
            FrameSubscriber::<UsFrameHeader>::open(&node, &services::device_frames("us"), 8)
                .unwrap();
        let mut driver = ns.spawn("posebus-us", &["--config", &config, "--summary"]);
        let mut seen = Seen::default();
        let mut worst_difference = 0u8;
        receive_until_exit(&mut driver, &mut subscriber, |frame| {
            let header = *frame.user_header();
            assert_eq!((header.width, header.height), (width, height));
            assert_eq!(header.format, pixel_format::BGR8);
            seen.frame(&header);
            let pixels = frame.payload();
            // The video is gray: every decoded pixel is gray too.
            assert!(
                pixels.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]),
                "frame {} has colour",
                header.stamp.device_frame
            );
            if width == 320 {
                let gray = reference
                    .image(header.stamp.device_frame as usize)
                    .expect("a reference frame");
                for (bgr, &g) in pixels.chunks_exact(3).zip(gray) {
                    worst_difference = worst_difference.max(bgr[0].abs_diff(g));
                }
            }
        });
        let summary = json_at_exit(&mut driver, 10);
        // All 50 frames, but for those a stall made the driver drop (beyond its 8-frame
        // backlog) or the channel overwrite (beyond this reader's queue of 8): counted.
        let dropped = summary["frames_dropped"].as_u64().unwrap();
        let lost = subscriber.counters().lost;
        let published = seen.frames + lost;
        assert_eq!(published + dropped, 50, "{seen:?}, {lost} lost\n{summary}");
        assert!(
            seen.device_frame_gaps <= dropped + lost,
            "{seen:?}\n{summary}"
        );
        assert_eq!(summary["frames_published"], published, "{summary}");
        assert_eq!(summary["frames_rejected"], 0, "{summary}");
        if width == 320 {
            assert_eq!(summary["frames_resized"], 0, "{summary}");
            assert_eq!(summary["frames_in_place"], published, "{summary}");
            // FFV1 is lossless, and the decoder turns gray into equal channels.
            assert_eq!(worst_difference, 0, "pixels differ from the simulator's");
        } else {
            assert_eq!(summary["frames_resized"], published, "{summary}");
            assert_eq!(summary["frames_in_place"], 0, "{summary}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Receives frames until the driver exits (30 s at most), handing each to `each`.
fn receive_until_exit(
    driver: &mut Proc,
    subscriber: &mut FrameSubscriber<UsFrameHeader>,
    mut each: impl FnMut(&posebus_transport::ReceivedFrame<UsFrameHeader>),
) {
    let end = Instant::now() + Duration::from_secs(30);
    while driver.running() && Instant::now() < end {
        let _ = subscriber.wait(Duration::from_millis(50));
        while let Some(frame) = subscriber.receive().unwrap() {
            each(&frame);
        }
    }
    // What the driver published between the last read and its exit.
    while let Some(frame) = subscriber.receive().unwrap() {
        each(&frame);
    }
}

/// Writes a simulated water-tank session (`posebus-sim watertank ARGS`) into a fresh test
/// folder named `name`, within `timeout_s`; returns the folder and what the simulator
/// says it wrote.
fn water_tank(ns: &Namespace, name: &str, args: &[&str], timeout_s: u64) -> (PathBuf, Value) {
    let dir = ns.path(name);
    let _ = std::fs::remove_dir_all(&dir);
    let mut command = vec!["watertank", "--out", dir.to_str().unwrap()];
    command.extend_from_slice(args);
    let mut sim = ns.spawn("posebus-sim", &command);
    let session = json_at_exit(&mut sim, timeout_s);
    (dir, session)
}
