//! `posebus-sim`: plays the simulated devices of a deployment, live: publishes the frames of
//! every `driver = "sim"` device and the ground truth, and emulates every NDI device that
//! has a `[devices.sim]` model on a pseudo-terminal at its `port` (or on its `host` and
//! `tcp_port`); or (`posebus-sim ndi`)
//! emulates one NDI device alone, with faults on request.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use posebus_config::{Deployment, DeploymentArgs, Driver, EmulatedModel, MtiModel, NdiModel};
use posebus_rt::Shutdown;
use posebus_shm_schema::clock;
use posebus_sim::direct::{DirectSim, PROCESS};
use posebus_sim::mti::device::MtiClock;
use posebus_sim::mti::{self, MtiOptions};
use posebus_sim::ndi::{self, EmulatorOptions, Endpoint, Fault};
use posebus_sim::watertank::WaterTank;
use posebus_sim::watertank_files::write_session;
use tracing::{error, info};

/// The posebus scene simulator.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    deployment: DeploymentArgs,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Emulate one NDI device (Polaris, Vega, Vega XT, Lyra, Aurora) on a pseudo-terminal
    /// or a TCP port.
    Ndi(NdiArgs),
    /// Emulate one Xsens MTi inertial unit (on its deployment tool) on a pseudo-terminal.
    Mti(MtiArgs),
    /// Write an NDI tool definition (.rom) for a marker geometry, for the emulator (which
    /// recognizes an uploaded tool by its file); a real device's tools come with NDI's
    /// files.
    Rom(RomArgs),
    /// Write a simulated water-tank ultrasound session (tracker and video with a known
    /// video latency) as PLUS sequence files and an FFV1 video, then print what it wrote
    /// as JSON.
    Watertank(WatertankArgs),
}

#[derive(clap::Args)]
struct MtiArgs {
    /// Make this path a link to the terminal (the driver's `port`; default: the
    /// deployment device's).
    #[arg(long)]
    link: Option<PathBuf>,
    /// The deployment device it plays (default: the first emulated MTi).
    #[arg(long)]
    device: Option<String>,
    /// The deployment whose scene drives it (same as --config).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// The first packet counter (e.g. 65000 to see it wrap).
    #[arg(long, default_value_t = 0)]
    counter_start: u16,
    /// The first 10 kHz sample time (e.g. 863990000 to see it wrap after a day).
    #[arg(long, default_value_t = 0)]
    time_start: u32,
    /// Inject a line fault: KIND@START_S+DURATION_S, KIND one of bit-flip, drop-byte,
    /// truncate, silence, hang-up, garbage (repeatable).
    #[arg(long = "fault")]
    faults: Vec<Fault>,
}

#[derive(clap::Args)]
struct RomArgs {
    /// The file to write.
    #[arg(long)]
    out: PathBuf,
    /// Marker positions, mm, tool frame: X,Y,Z;X,Y,Z;... (3 to 20).
    #[arg(long)]
    markers: String,
    /// The part number written into it.
    #[arg(long)]
    part: String,
    /// Its markers emit (an active wireless tool) instead of reflecting.
    #[arg(long)]
    active: bool,
    /// Tool main type (1 reference, 2 probe, ...).
    #[arg(long, default_value_t = 2)]
    main_type: u8,
}

#[derive(clap::Args)]
struct WatertankArgs {
    /// The folder to write tracker.igs.mha, video.igs.mha and video.mkv into.
    #[arg(long)]
    out: PathBuf,
    /// Seconds of motion.
    #[arg(long, default_value_t = 15.0)]
    seconds: f64,
    /// The video's latency behind the probe's motion, ms.
    #[arg(long, default_value_t = 40.0)]
    latency_ms: f64,
    /// Video frames per second.
    #[arg(long, default_value_t = 25.0)]
    fps: f64,
    /// Tracker samples per second.
    #[arg(long, default_value_t = 60.0)]
    tracker_hz: f64,
    /// Image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "720x576", value_parser = parse_size)]
    size: (u32, u32),
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once('x')
        .ok_or_else(|| format!("{text:?}: expected WIDTHxHEIGHT"))?;
    let side = |v: &str| {
        v.parse::<u32>()
            .ok()
            .filter(|n| (16..=4096).contains(n))
            .ok_or_else(|| format!("{text:?}: sides of 16 to 4096 pixels"))
    };
    Ok((side(w)?, side(h)?))
}

#[derive(clap::Args)]
struct NdiArgs {
    /// The model to play.
    #[arg(long, value_parser = parse_model)]
    model: NdiModel,
    /// Make this path a link to the terminal (the driver's `port`).
    #[arg(long, required_unless_present = "listen", conflicts_with = "listen")]
    link: Option<PathBuf>,
    /// Serve the device on this TCP address instead, HOST:PORT (the driver's `host` and
    /// `tcp_port`; a Vega listens on 8765).
    #[arg(long, value_parser = parse_listen)]
    listen: Option<(String, u16)>,
    /// The deployment device it plays (default: the first device the model can be).
    #[arg(long)]
    device: Option<String>,
    /// The deployment whose scene drives it (same as --config).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Start the frame counter here (e.g. 4294967000 to see it wrap).
    #[arg(long, default_value_t = 0)]
    frame_start: u32,
    /// Inject a fault: KIND@START_S+DURATION_S, KIND one of bit-flip, drop-byte, truncate,
    /// silence, hang-up, garbage, frame-jump, half-open (TCP) (repeatable).
    #[arg(long = "fault")]
    faults: Vec<Fault>,
    /// Plug a wired tool in late: TOOL@SECONDS (repeatable).
    #[arg(long = "plug", value_parser = parse_plug)]
    plugs: Vec<(String, f64)>,
    /// Plug two wired tools into each other's ports: TOOL,TOOL (a swapped cable; each gets
    /// the other's port handle).
    #[arg(long, value_parser = parse_swap)]
    swap: Option<(String, String)>,
}

fn parse_model(name: &str) -> Result<NdiModel, String> {
    NdiModel::parse(name).ok_or_else(|| format!("{name:?}: polaris, vega, vega-xt, lyra or aurora"))
}

fn parse_listen(text: &str) -> Result<(String, u16), String> {
    let (host, port) = text
        .rsplit_once(':')
        .ok_or_else(|| format!("{text:?}: expected HOST:PORT, e.g. 127.0.0.1:8765"))?;
    let port = port
        .parse::<u16>()
        .map_err(|_| format!("{text:?}: the port is a number up to 65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err(format!("{text:?}: expected HOST:PORT, e.g. 127.0.0.1:8765"));
    }
    Ok((host.to_string(), port))
}

fn parse_swap(text: &str) -> Result<(String, String), String> {
    let (a, b) = text
        .split_once(',')
        .filter(|(a, b)| !a.is_empty() && !b.is_empty() && a != b)
        .ok_or_else(|| format!("{text:?}: expected TOOL,TOOL (two different tools)"))?;
    Ok((a.to_string(), b.to_string()))
}

fn parse_plug(text: &str) -> Result<(String, f64), String> {
    let (tool, at) = text
        .split_once('@')
        .ok_or_else(|| format!("{text:?}: expected TOOL@SECONDS"))?;
    let at: f64 = at
        .parse()
        .ok()
        .filter(|s: &f64| s.is_finite() && *s >= 0.0)
        .ok_or_else(|| format!("{text:?}: expected TOOL@SECONDS"))?;
    Ok((tool.to_string(), at))
}

fn main() -> ExitCode {
    posebus_rt::logging::init(PROCESS);
    let args = Args::parse();
    if let Some(Command::Watertank(tank)) = &args.command {
        return posebus_rt::exit::from_run(watertank(tank));
    }
    if let Some(Command::Rom(rom)) = &args.command {
        return posebus_rt::exit::from_run(write_rom(rom));
    }
    let mut deployment_args = args.deployment.clone();
    if let Some(
        Command::Ndi(NdiArgs {
            scene: Some(scene), ..
        })
        | Command::Mti(MtiArgs {
            scene: Some(scene), ..
        }),
    ) = &args.command
    {
        deployment_args.config = Some(scene.clone());
    }
    let deployment = match deployment_args.load(PROCESS) {
        Ok(deployment) => deployment,
        Err(code) => return code,
    };
    let until = args.deployment.until_ns(clock::now_ns());
    posebus_rt::exit::from_run(match args.command {
        Some(Command::Ndi(ndi)) => emulate_one(&deployment, ndi, until),
        Some(Command::Mti(mti)) => emulate_mti(&deployment, mti, until),
        Some(Command::Watertank(_) | Command::Rom(_)) => unreachable!("handled above"),
        None => run(&deployment, until),
    })
}

/// Direct devices and truth on this thread, each emulated device on its own.
fn run(deployment: &Deployment, until: Option<u64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let node = posebus_transport::create_node("posebus-sim")?;
    let t0 = clock::now_ns();
    let mut sim = DirectSim::open(&node, deployment, t0)?;
    if let Some(phantom) = deployment.scene.as_ref().and_then(|s| s.phantom.clone()) {
        // Beside the streams, which must not wait for it (a volume takes a moment to make).
        let seed = deployment.scene.as_ref().map_or(0, |s| s.seed);
        std::thread::Builder::new()
            .name("phantom".into())
            .spawn(move || match posebus_sim::phantom::write(&phantom, seed) {
                Ok(()) => info!(volume = %phantom.volume.display(), "phantom written"),
                Err(e) => error!("cannot write the phantom: {e:#}"),
            })
            .context("starting the phantom's thread")?;
    }
    let emulators: Vec<_> = deployment
        .emulated_devices()
        .map(|(device, model)| {
            let (deployment, stop) = (deployment.clone(), shutdown.clone());
            let name = device.name.clone();
            let emulate: Box<dyn FnOnce() -> anyhow::Result<()> + Send> =
                match (model, &device.driver) {
                    (EmulatedModel::Ndi(model), Driver::Ndi(ndi)) => {
                        let options = EmulatorOptions {
                            model,
                            device: device.name.clone(),
                            endpoint: Endpoint::of(&ndi.link),
                            frame_start: 0,
                            faults: Vec::new(),
                            late_plugs: Vec::new(),
                            swapped: None,
                            scene_t0_ns: t0,
                        };
                        Box::new(move || ndi::run(&deployment, &options, &stop, until).map(drop))
                    }
                    (EmulatedModel::Mti(model), _) => {
                        let options = MtiOptions::of(&deployment, &device.name, model, t0)?;
                        Box::new(move || mti::run(&deployment, &options, &stop, until).map(drop))
                    }
                    (EmulatedModel::Ndi(_), _) => {
                        unreachable!("an NDI model goes with an NDI driver")
                    }
                };
            let shutdown = shutdown.clone();
            std::thread::Builder::new()
                .name(format!("emulate-{name}"))
                .spawn(move || {
                    let result = emulate();
                    if let Err(e) = &result {
                        error!(device = name, "emulator failed: {e:#}");
                        shutdown.request();
                    }
                    result
                })
                .context("starting an emulator thread")
        })
        .collect::<anyhow::Result<_>>()?;
    sim.run(&shutdown, until);
    shutdown.request();
    for emulator in emulators {
        emulator
            .join()
            .map_err(|_| anyhow::anyhow!("an emulator thread panicked"))??;
    }
    Ok(())
}

fn emulate_one(deployment: &Deployment, args: NdiArgs, until: Option<u64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let device = match args.device {
        Some(name) => name,
        None => deployment
            .devices
            .iter()
            .find(|d| d.kind == args.model.kind() && d.sim.is_some())
            .map(|d| d.name.clone())
            .with_context(|| {
                format!(
                    "no device in {} that a {} could be",
                    deployment.origin,
                    args.model.as_str()
                )
            })?,
    };
    let options = EmulatorOptions {
        model: args.model,
        device,
        endpoint: match (args.link, args.listen) {
            (Some(link), _) => Endpoint::Terminal(link),
            (None, Some((host, port))) => Endpoint::Listen { host, port },
            (None, None) => unreachable!("clap requires --link or --listen"),
        },
        frame_start: args.frame_start,
        faults: args.faults,
        late_plugs: args.plugs,
        swapped: args.swap,
        scene_t0_ns: clock::now_ns(),
    };
    ndi::run(deployment, &options, &shutdown, until)?;
    Ok(())
}

fn emulate_mti(deployment: &Deployment, args: MtiArgs, until: Option<u64>) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let (device, model) = match &args.device {
        Some(name) => {
            let model = deployment
                .emulated_devices()
                .find_map(|(d, m)| match m {
                    EmulatedModel::Mti(m) if d.name == *name => Some(m),
                    _ => None,
                })
                .unwrap_or(MtiModel::Mti300);
            (name.clone(), model)
        }
        None => deployment
            .emulated_devices()
            .find_map(|(d, m)| match m {
                EmulatedModel::Mti(m) => Some((d.name.clone(), m)),
                EmulatedModel::Ndi(_) => None,
            })
            .with_context(|| format!("no emulated MTi in {}", deployment.origin))?,
    };
    let mut options = MtiOptions::of(deployment, &device, model, clock::now_ns())?;
    if let Some(link) = args.link {
        options.link = link;
    }
    options.clock = MtiClock {
        counter_start: args.counter_start,
        time_start: args.time_start,
        ..options.clock
    };
    options.faults = args.faults;
    mti::run(deployment, &options, &shutdown, until)?;
    Ok(())
}

fn write_rom(args: &RomArgs) -> anyhow::Result<()> {
    use posebus_ndi_capi::rom::{MARKER_ACTIVE, MARKER_PASSIVE_SPHERE, RomContents};
    let markers_mm = args
        .markers
        .split(';')
        .map(|m| {
            let v: Vec<f32> = m
                .split(',')
                .map(|x| x.trim().parse::<f32>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--markers: {m:?} is not X,Y,Z"))?;
            match v.as_slice() {
                [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
                _ => anyhow::bail!("--markers: {m:?} is not X,Y,Z"),
            }
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    anyhow::ensure!(
        (3..=20).contains(&markers_mm.len()),
        "--markers: 3 to 20 markers, not {}",
        markers_mm.len()
    );
    let contents = RomContents {
        main_type: args.main_type,
        subtype: 0,
        normals: vec![[0.0, 0.0, 1.0]; markers_mm.len()],
        min_markers: 3,
        max_marker_error_mm: 0.5,
        manufacturer: "posebus".into(),
        part_number: args.part.clone(),
        marker_type: if args.active {
            MARKER_ACTIVE
        } else {
            MARKER_PASSIVE_SPHERE
        },
        markers_mm,
    };
    posebus_rt::files::write_atomically(&args.out, &contents.encode())
        .with_context(|| format!("writing {}", args.out.display()))?;
    Ok(())
}

fn watertank(args: &WatertankArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be positive"
    );
    anyhow::ensure!(
        args.latency_ms.is_finite() && args.latency_ms.abs() < 10_000.0,
        "--latency-ms must be finite and below 10 s"
    );
    anyhow::ensure!(
        args.fps > 0.0 && args.fps <= 240.0 && args.tracker_hz > 0.0 && args.tracker_hz <= 1000.0,
        "--fps must be in (0, 240] and --tracker-hz in (0, 1000]"
    );
    let tank = WaterTank {
        width: args.size.0,
        height: args.size.1,
        fps: args.fps,
        tracker_hz: args.tracker_hz,
        latency_s: args.latency_ms * 1e-3,
        seed: args.seed,
        ..WaterTank::default()
    };
    let files = write_session(&tank, args.seconds, &args.out)?;
    let summary = serde_json::json!({
        "latency_s": tank.latency_s,
        "tool": "ProbeToTracker",
        "tracker": files.tracker,
        "video": files.video,
        "video_file": files.video_file,
        "tracker_samples": files.tracker_samples,
        "video_frames": files.video_frames,
    });
    println!("{summary}");
    Ok(())
}
