//! `posebus-display`: the navigation display (see the library's documentation).
//!
//! Data path: deployment -> one pose reader per tool and a newest-frame reader of the
//! ultrasound video -> at the display rate: read the newest poses and frame, judge each
//! pose with this process's clock, draw -> show in a window, or write PNG snapshots
//! (`--headless`: no display needed, no window is created). Started before the pipeline, it
//! shows (and logs) what it waits for until the poses arrive. With `--summary` it prints a
//! JSON line on exit: frames drawn, the time to read and draw one (`render_ns`),
//! snapshots, what each channel delivered.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use clap::Parser;
use hdrhistogram::Histogram;
use opencv::core::{Mat, Vector};
use opencv::{highgui, imgcodecs};
use posebus_client::PoseReader;
use posebus_config::{Deployment, DeploymentArgs, DeviceKind, NavigationDisplay};
use posebus_display::image::PatientImage;
use posebus_display::layout::{CANVAS_HEIGHT, CANVAS_WIDTH, PixelRect, image_area};
use posebus_display::trail::Trail;
use posebus_display::video::VideoPane;
use posebus_display::{Banner, Layout, Model, Renderer, ToolModel};
use posebus_rt::{DeadlineLoop, Shutdown};
use posebus_shm_schema::clock;
use posebus_shm_schema::{HealthState, UsFrameHeader};
use posebus_transport::{FrameSubscriber, HealthReporter};
use serde::Serialize;
use tracing::{error, info, warn};

/// The posebus navigation display: three orthogonal views of the tracker volume, each
/// tool's status, the target distance and the newest ultrasound frame.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    /// Draw off-screen: no window, no display needed (with --snapshot to see the result).
    #[arg(long)]
    headless: bool,
    /// Write the view to this PNG file (after --after seconds; then exit, unless --every).
    #[arg(long, value_name = "FILE.png")]
    snapshot: Option<PathBuf>,
    /// Seconds after the start at which the snapshot is taken.
    #[arg(
        long,
        value_name = "SECS",
        default_value_t = 1.0,
        requires = "snapshot"
    )]
    after: f64,
    /// Rewrite the snapshot every SECS seconds (replaced whole each time) instead of exiting.
    #[arg(long, value_name = "SECS", requires = "snapshot")]
    every: Option<f64>,
    /// Refresh rate, Hz (default: the deployment's `[display] rate_hz`, else 60).
    #[arg(long, value_name = "HZ")]
    rate_hz: Option<f64>,
    /// Print a JSON summary on stdout when stopping.
    #[arg(long)]
    summary: bool,
}

/// Where the drawn frames go.
enum Output {
    /// A highgui window.
    Window,
    /// Nowhere but the snapshots.
    Headless,
}

/// The checked settings of this run.
struct Settings {
    deployment: Deployment,
    display: NavigationDisplay,
    period_ns: u64,
    output: Output,
    snapshot: Option<Snapshot>,
    duration_ns: Option<u64>,
    summary: bool,
}

struct Snapshot {
    path: PathBuf,
    after_ns: u64,
    every_ns: Option<u64>,
}

const WINDOW: &str = "posebus navigation";

fn main() -> ExitCode {
    posebus_rt::logging::init("display");
    let args = Args::parse();
    let settings = match settings(&args) {
        Ok(s) => s,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(posebus_rt::exit::USAGE);
        }
    };
    posebus_rt::exit::from_run(run(&settings))
}

/// Whether a screen is available to this process (X11 or Wayland).
fn display_available() -> bool {
    ["DISPLAY", "WAYLAND_DISPLAY"]
        .iter()
        .any(|v| std::env::var_os(v).is_some_and(|s| !s.is_empty()))
}

fn seconds(value: f64, flag: &str) -> Result<u64, String> {
    if (0.0..=1e6).contains(&value) {
        Ok((value * 1e9) as u64)
    } else {
        Err(format!("{flag} {value} must be between 0 and 1e6 seconds"))
    }
}

fn settings(args: &Args) -> Result<Settings, String> {
    let deployment = Deployment::load_or_default(args.deployment.config.as_deref())
        .map_err(|e| e.to_string())?;
    let display = deployment.display.clone().unwrap_or_default();
    let rate_hz = args.rate_hz.unwrap_or(display.rate_hz);
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 240.0) {
        return Err(format!(
            "--rate-hz {rate_hz} must be positive and at most 240 Hz"
        ));
    }
    let output = if args.headless {
        Output::Headless
    } else if display_available() {
        Output::Window
    } else {
        return Err(
            "no display to open a window on (DISPLAY and WAYLAND_DISPLAY are unset): \
                    run with --headless --snapshot FILE.png to render off-screen"
                .into(),
        );
    };
    let snapshot = match &args.snapshot {
        None => None,
        Some(path) => {
            if path.extension().and_then(|e| e.to_str()) != Some("png") {
                return Err(format!(
                    "--snapshot {}: the file name must end in .png",
                    path.display()
                ));
            }
            let every_ns = match args.every {
                Some(e) if e > 0.0 => Some(seconds(e, "--every")?),
                Some(e) => return Err(format!("--every {e} must be positive")),
                None => None,
            };
            Some(Snapshot {
                path: path.clone(),
                after_ns: seconds(args.after, "--after")?,
                every_ns,
            })
        }
    };
    let duration_ns = args
        .deployment
        .duration
        .map(|d| seconds(d, "--duration"))
        .transpose()?;
    Ok(Settings {
        deployment,
        display,
        period_ns: (1e9 / rate_hz).round() as u64,
        output,
        snapshot,
        duration_ns,
        summary: args.summary,
    })
}

/// What the display did, for the summary.
struct Counts {
    frames: u64,
    snapshots: u64,
    /// Time to read the channels and draw one frame.
    frame_ns: Histogram<u64>,
}

fn run(s: &Settings) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-display")?;
    let mut health = HealthReporter::open(&node, "display")?;
    let (mut inputs, mut model) = Inputs::open(&node, s)?;
    let mut renderer = Renderer::new(Layout::for_display(&s.display))?;
    let mut screen = Screen::open(s)?;
    let mut counts = Counts {
        frames: 0,
        snapshots: 0,
        frame_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3)?,
    };
    let mut last_banner = None;
    let mut image_loader = s.display.image.clone().map(ImageLoader::new);
    let mut ticks = DeadlineLoop::starting_now(s.period_ns);
    while let Some(tick) = ticks.wait(shutdown.flag()) {
        let now = clock::now_ns();
        health.tick(now);
        if let Some(loader) = &mut image_loader
            && let Some(loaded) = loader.poll(now)
        {
            match loaded {
                Ok(image) => {
                    renderer = Renderer::new(image.layout())?;
                    model.image = Some(Ok(image));
                    image_loader = None;
                }
                Err(why) => model.image = Some(Err(why)),
            }
        }
        inputs.read(&mut model, now);
        model.footer = format!(
            "{:.0} Hz, frame {:.1} ms p50, {} skipped",
            1e9 / s.period_ns as f64,
            counts.frame_ns.value_at_quantile(0.5) as f64 * 1e-6,
            ticks.skipped_periods()
        );
        let banner = model.banner();
        if last_banner.as_ref() != Some(&banner) {
            report(&banner, &mut health);
            last_banner = Some(banner);
        }
        let canvas = renderer.render(&model)?;
        let _ = counts
            .frame_ns
            .record(clock::now_ns().saturating_sub(now).max(1));
        counts.frames += 1;
        let shown = screen.show(canvas, tick.woke_ns)?;
        counts.snapshots += u64::from(shown.snapshot_written);
        if shown.finished || s.duration_ns.is_some_and(|d| now >= screen.start_ns + d) {
            break;
        }
    }
    health.set_state(HealthState::Stopping, "stopping");
    screen.close();
    if s.summary {
        println!("{}", summary(&counts, &ticks, &model, &inputs));
    }
    Ok(())
}

/// The channels the display reads: one latest-value pose reader per tool, the newest
/// frame of the ultrasound video.
struct Inputs {
    readers: Vec<PoseReader>,
    video_frames: Option<FrameSubscriber<UsFrameHeader>>,
    video_area: PixelRect,
}

impl Inputs {
    /// Opens every channel (they need not exist yet: the display then waits for them) and
    /// the model they feed.
    fn open(node: &posebus_transport::Node, s: &Settings) -> anyhow::Result<(Self, Model)> {
        let deployment = &s.deployment;
        let rate_hz = 1e9 / s.period_ns as f64;
        let mut readers = Vec::new();
        let mut tools = Vec::new();
        for tool in &deployment.tools {
            readers.push(PoseReader::open(node, &tool.name)?);
            tools.push(ToolModel::new(
                tool,
                Trail::for_rate(s.display.trail_s, rate_hz),
            ));
        }
        let video = deployment
            .devices
            .iter()
            .find(|d| d.kind == DeviceKind::Ultrasound);
        let video_frames = match video {
            Some(d) => Some(FrameSubscriber::open(node, &d.service(), 1)?),
            None => None,
        };
        let model = Model {
            tools,
            video: video.map(|d| VideoPane::new(&d.name, &d.service())),
            target_mm: s.display.target_mm,
            image: s
                .display
                .image
                .as_ref()
                .map(|image| Err(format!("waiting for the image {}", image.volume.display()))),
            now_ns: clock::now_ns(),
            footer: String::new(),
        };
        let inputs = Self {
            readers,
            video_frames,
            video_area: image_area(Layout::for_display(&s.display).ultrasound),
        };
        Ok((inputs, model))
    }

    /// Brings the model up to date at `now_ns`: the newest pose of each tool, judged now,
    /// and the newest video frame.
    fn read(&mut self, model: &mut Model, now_ns: u64) {
        for (tool, reader) in model.tools.iter_mut().zip(&mut self.readers) {
            tool.update(reader.latest().map(|r| r.pose), reader.publishers(), now_ns);
        }
        if let (Some(subscriber), Some(pane)) = (&mut self.video_frames, &mut model.video) {
            take_newest_frame(subscriber, pane, self.video_area);
        }
        model.now_ns = now_ns;
    }
}

/// Loads the patient's image once its files are there (the simulator of a deployment
/// writes them when it starts), trying again each second while they are missing or cannot
/// be read.
struct ImageLoader {
    image: posebus_config::DisplayImage,
    next_try_ns: u64,
    last_problem: Option<String>,
}

impl ImageLoader {
    const RETRY_NS: u64 = 1_000_000_000;

    fn new(image: posebus_config::DisplayImage) -> Self {
        Self {
            image,
            next_try_ns: 0,
            last_problem: None,
        }
    }

    /// `None` until it is time to try again; then the image, or what keeps it from being
    /// shown (logged when it changes).
    fn poll(&mut self, now_ns: u64) -> Option<Result<PatientImage, String>> {
        if now_ns < self.next_try_ns {
            return None;
        }
        self.next_try_ns = now_ns + Self::RETRY_NS;
        let result = if PatientImage::files_exist(&self.image) {
            PatientImage::load(&self.image)
        } else {
            Err(format!(
                "waiting for the image {} and its registration {}",
                self.image.volume.display(),
                self.image.registration.display()
            ))
        };
        match &result {
            Ok(image) => info!(
                volume = %self.image.volume.display(),
                size = ?image.volume.size(),
                fre_mm = image.registration.fre_mm,
                "image loaded"
            ),
            Err(why) if self.last_problem.as_ref() != Some(why) => {
                warn!("{why}");
                self.last_problem = Some(why.clone());
            }
            Err(_) => {}
        }
        Some(result)
    }
}

/// Where the frames go: the window (if any) and the snapshot file (if asked for).
struct Screen {
    window: bool,
    snapshot: Option<(PathBuf, Option<u64>)>,
    next_snapshot_ns: Option<u64>,
    start_ns: u64,
}

/// What [`Screen::show`] did.
struct Shown {
    snapshot_written: bool,
    /// The window was closed, or the one snapshot asked for is written.
    finished: bool,
}

impl Screen {
    fn open(s: &Settings) -> anyhow::Result<Self> {
        let window = matches!(s.output, Output::Window);
        if window {
            // Resizable, keeping the canvas's proportions (millimetres stay square).
            highgui::named_window(WINDOW, highgui::WINDOW_NORMAL | highgui::WINDOW_KEEPRATIO)
                .context("cannot open the display window")?;
            highgui::resize_window(WINDOW, CANVAS_WIDTH, CANVAS_HEIGHT)?;
        }
        let start_ns = clock::now_ns();
        Ok(Self {
            window,
            snapshot: s
                .snapshot
                .as_ref()
                .map(|snap| (snap.path.clone(), snap.every_ns)),
            next_snapshot_ns: s.snapshot.as_ref().map(|snap| start_ns + snap.after_ns),
            start_ns,
        })
    }

    /// Shows a drawn frame, and writes it when a snapshot is due at `now_ns`.
    fn show(&mut self, canvas: &Mat, now_ns: u64) -> anyhow::Result<Shown> {
        let mut shown = Shown {
            snapshot_written: false,
            finished: false,
        };
        if self.window {
            highgui::imshow(WINDOW, canvas)?;
            let key = highgui::wait_key(1)?;
            let closed = highgui::get_window_property(WINDOW, highgui::WND_PROP_VISIBLE)
                .unwrap_or(0.0)
                < 1.0;
            if closed || key == i32::from(b'q') || key == 27 {
                info!("window closed");
                shown.finished = true;
            }
        }
        if let (Some((path, every_ns)), Some(due)) = (&self.snapshot, self.next_snapshot_ns)
            && now_ns >= due
        {
            write_png(path, canvas)?;
            shown.snapshot_written = true;
            match every_ns {
                Some(every) => self.next_snapshot_ns = Some(now_ns + every),
                None => {
                    info!(path = %path.display(), "snapshot written");
                    shown.finished = true;
                }
            }
        }
        Ok(shown)
    }

    fn close(&self) {
        if self.window {
            let _ = highgui::destroy_all_windows();
        }
    }
}

/// Takes every queued frame and shows the newest (the older ones are released unread).
fn take_newest_frame(
    subscriber: &mut FrameSubscriber<UsFrameHeader>,
    pane: &mut VideoPane,
    area: PixelRect,
) {
    let mut newest = None;
    loop {
        match subscriber.receive() {
            Ok(Some(frame)) => newest = Some(frame),
            Ok(None) => break,
            Err(e) => {
                warn!("cannot receive a video frame: {e:?}");
                break;
            }
        }
    }
    if let Some(frame) = newest {
        pane.show(frame.user_header(), frame.payload(), area);
    }
}

/// Logs a change of the banner and reports it as the display's health.
fn report(banner: &Banner, health: &mut HealthReporter) {
    match banner {
        Banner::Clear => {
            info!("all tools tracked");
            health.set_state(HealthState::Streaming, "all tools tracked");
        }
        Banner::Waiting(what) => {
            info!("{what}");
            health.set_state(HealthState::Connecting, what);
        }
        Banner::Alert(what) => {
            warn!("{what}");
            health.set_state(HealthState::Streaming, what);
        }
    }
}

/// Writes the canvas to `path` whole: to a file beside it, then renamed over it, so a
/// reader never sees half a PNG.
fn write_png(path: &Path, canvas: &Mat) -> anyhow::Result<()> {
    let partial = PathBuf::from(format!("{}.partial.png", path.display()));
    let written = imgcodecs::imwrite(
        partial.to_str().context("the snapshot path is not UTF-8")?,
        canvas,
        &Vector::new(),
    )?;
    anyhow::ensure!(written, "OpenCV could not write {}", partial.display());
    std::fs::rename(&partial, path)
        .with_context(|| format!("cannot write the snapshot {}", path.display()))
}

/// The JSON line printed at the display's exit.
#[derive(Serialize)]
struct Summary<'a> {
    process: &'a str,
    frames: u64,
    skipped_periods: u64,
    snapshots: u64,
    render_ns: RenderTimes,
    tools: Vec<ToolSummary<'a>>,
    video: Option<VideoSummary<'a>>,
}

#[derive(Serialize)]
struct RenderTimes {
    p50: u64,
    p99: u64,
    max: u64,
}

#[derive(Serialize)]
struct ToolSummary<'a> {
    tool: &'a str,
    state: &'a str,
    received: u64,
    rejected: u64,
}

#[derive(Serialize)]
struct VideoSummary<'a> {
    service: &'a str,
    frames_shown: u64,
    received: u64,
    rejected: u64,
    /// Why the newest frame could not be shown, if it could not.
    unsupported: Option<&'a str>,
}

fn summary(counts: &Counts, ticks: &DeadlineLoop, model: &Model, inputs: &Inputs) -> String {
    let q = |p: f64| counts.frame_ns.value_at_quantile(p);
    let summary = Summary {
        process: "display",
        frames: counts.frames,
        skipped_periods: ticks.skipped_periods(),
        snapshots: counts.snapshots,
        render_ns: RenderTimes {
            p50: q(0.5),
            p99: q(0.99),
            max: counts.frame_ns.max(),
        },
        tools: (model.tools.iter().zip(&inputs.readers))
            .map(|(t, r)| ToolSummary {
                tool: &t.name,
                state: t.state.words(),
                received: r.counters().received,
                rejected: r.counters().rejected,
            })
            .collect(),
        video: (inputs.video_frames.as_ref().zip(model.video.as_ref())).map(
            |(subscriber, pane)| VideoSummary {
                service: &pane.service,
                frames_shown: pane.frames_shown,
                received: subscriber.counters().received,
                rejected: subscriber.counters().rejected,
                unsupported: pane.unsupported.as_deref(),
            },
        ),
    };
    serde_json::to_string(&summary).expect("a summary of numbers and names serializes")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Result<Settings, String> {
        let args = Args::try_parse_from(["posebus-display"].iter().chain(args))
            .map_err(|e| e.to_string())?;
        settings(&args)
    }

    #[test]
    fn headless_settings_come_from_the_deployment_and_the_flags() {
        let s = parse(&["--headless", "--snapshot", "v.png", "--after", "2"]).unwrap();
        assert!(matches!(s.output, Output::Headless));
        assert_eq!(s.period_ns, 16_666_667, "the default deployment's 60 Hz");
        let snap = s.snapshot.unwrap();
        assert_eq!((snap.after_ns, snap.every_ns), (2_000_000_000, None));
        assert_eq!(s.display.target_mm, Some([40.0, 0.0, -30.0]));
        let s = parse(&["--headless", "--rate-hz", "30", "--duration", "1.5"]).unwrap();
        assert_eq!(
            (s.period_ns, s.duration_ns),
            (33_333_333, Some(1_500_000_000))
        );
    }

    #[test]
    fn bad_flags_are_refused_with_what_is_wrong() {
        let cases: [(&[&str], &str); 6] = [
            (&["--headless", "--snapshot", "v.jpg"], "must end in .png"),
            (
                &["--headless", "--rate-hz", "0"],
                "--rate-hz 0 must be positive",
            ),
            (&["--headless", "--rate-hz", "NaN"], "must be positive"),
            (
                &["--headless", "--duration=-1"],
                "\"-1\" is not a positive number of seconds",
            ),
            (
                &["--headless", "--snapshot", "v.png", "--every", "0"],
                "--every 0 must be positive",
            ),
            (&["--headless", "--after", "1"], "--snapshot"),
        ];
        for (args, expected) in cases {
            let err = parse(args).err().expect("refused");
            assert!(err.contains(expected), "{args:?}: {err}");
        }
    }
}
