//! `posebus register landmarks`: registers a model (an image, a phantom's drawing) to a
//! reference frame from landmarks touched with a tracked stylus
//! ([`posebus_math::calibration::landmarks`]), from a PLUS recording of the touches or live
//! (`--live`: the running deployment's fused poses of the stylus relative to its reference
//! tool). Prints JSON; `--out REG.toml` writes the registration file.

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};
use posebus_config::registration_file::{FilePose, RegistrationFile};
use posebus_math::calibration::landmarks::{
    self, HoldSettings, Matching, RegistrationError, target_registration_error,
};
use posebus_seqfile::Sequence;
use serde::Deserialize;
use serde_json::json;

/// Which registration.
#[derive(clap::Subcommand)]
pub enum Registration {
    /// A model registered from touched landmarks: the stylus held still on each in turn.
    Landmarks(LandmarkArgs),
}

/// How holds are matched to model points.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum MatchArg {
    /// The landmarks were touched in the model's order (pauses in between are skipped).
    Order,
    /// In any order: the correspondence is searched for.
    Any,
}

/// Arguments of `posebus register landmarks`.
#[derive(clap::Args)]
pub struct LandmarkArgs {
    /// A PLUS sequence file (.igs.mha, .seq.mha, .nrrd) with the stylus's (and the
    /// reference's) transforms.
    #[arg(long, required_unless_present = "live", conflicts_with = "live")]
    recording: Option<PathBuf>,
    /// Read the running deployment's fused poses of the stylus (`--tool`, a tool of the
    /// deployment) relative to its reference tool for `--duration` seconds, touching each
    /// landmark meanwhile and holding still on it for a second or more.
    #[arg(long)]
    live: bool,
    /// Live: the deployment (default: the embedded default deployment).
    #[arg(long, requires = "live")]
    config: Option<PathBuf>,
    /// Live: how long to read, s.
    #[arg(long, default_value_t = 60.0, requires = "live")]
    duration: f64,
    /// The stylus's transform in the file (`StylusToTracker`, or `Stylus`); live, the
    /// stylus tool's name.
    #[arg(long)]
    tool: String,
    /// The reference's transform: the tip is taken relative to it (the patient's frame).
    /// Live, the tool's own `reference`.
    #[arg(long, conflicts_with = "live")]
    relative_to: Option<String>,
    /// The stylus tip in the stylus's frame, mm (`X,Y,Z`, as a pivot calibration finds it);
    /// live, the tool's `tip_mm` by default.
    #[arg(long, value_parser = parse_point)]
    tip: Option<Vector3<f64>>,
    /// The model's landmarks: JSON `{"points": [{"name": "...", "position_mm": [x, y, z]}]}`.
    #[arg(long)]
    model_points: PathBuf,
    /// How the touches match the model's points.
    #[arg(long = "match", value_enum, default_value = "order")]
    matching: MatchArg,
    /// Largest difference between a pairwise distance of the touches and of the model, mm.
    #[arg(long, default_value_t = 5.0)]
    tolerance_mm: f64,
    /// A target in the model's frame (`X,Y,Z`, mm): the expected TRE there is reported.
    #[arg(long, value_parser = parse_point)]
    target: Option<Vector3<f64>>,
    /// Write the registration here (TOML).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn parse_point(text: &str) -> Result<Vector3<f64>, String> {
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{text:?}: {e}"))?;
    match values.as_slice() {
        [x, y, z] if values.iter().all(|v| v.is_finite()) => Ok(Vector3::new(*x, *y, *z)),
        _ => Err(format!("{text:?} is not three finite numbers X,Y,Z")),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelPoints {
    points: Vec<ModelPoint>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelPoint {
    name: String,
    position_mm: [f64; 3],
}

/// Runs the registration; `Err` holds what to tell the user.
pub fn run(registration: &Registration) -> Result<(), String> {
    let Registration::Landmarks(args) = registration;
    let model: ModelPoints = serde_json::from_str(
        &std::fs::read_to_string(&args.model_points)
            .map_err(|e| format!("{}: {e}", args.model_points.display()))?,
    )
    .map_err(|e| format!("{}: {e}", args.model_points.display()))?;
    if model
        .points
        .iter()
        .any(|p| !p.position_mm.iter().all(|v| v.is_finite()))
    {
        return Err(format!(
            "{}: a position is not finite",
            args.model_points.display()
        ));
    }
    let points: Vec<Vector3<f64>> = model
        .points
        .iter()
        .map(|p| Vector3::from(p.position_mm))
        .collect();
    let (reference, (times, tips, frames_left_out)) = if args.live {
        live_tip_path(args)?
    } else {
        let reference = args.relative_to.clone().unwrap_or_else(|| "Tracker".into());
        (reference, tip_path(args)?)
    };
    let holds = landmarks::holds(&times, &tips, &HoldSettings::default());
    let positions: Vec<Vector3<f64>> = holds.iter().map(|h| h.position_mm).collect();
    let matching = match args.matching {
        MatchArg::Order => Matching::InOrder,
        MatchArg::Any => Matching::Any,
    };
    let r =
        landmarks::register(&points, &positions, matching, args.tolerance_mm).map_err(
            |e| match e {
                RegistrationError::TooFew { .. } | RegistrationError::NoCorrespondence { .. } => {
                    format!(
                        "{e} ({} holds found in {} frames)",
                        holds.len(),
                        times.len()
                    )
                }
                _ => e.to_string(),
            },
        )?;
    let q = r.reference_from_model.rotation;
    let t = r.reference_from_model.translation.vector;
    let residuals: Vec<_> = model
        .points
        .iter()
        .zip(&r.residuals_mm)
        .zip(&r.holds)
        .map(|((p, residual), &h)| {
            json!({
                "name": p.name,
                "residual_mm": residual,
                "touched_mm": [holds[h].position_mm.x, holds[h].position_mm.y, holds[h].position_mm.z],
                "held_s": [holds[h].start_s, holds[h].end_s],
            })
        })
        .collect();
    let tre = args.target.map(|target| {
        let at = r.reference_from_model * Point3::from(target);
        json!({
            "target_mm": [target.x, target.y, target.z],
            "target_in_reference_mm": [at.x, at.y, at.z],
            "tre_mm": target_registration_error(&points, r.fle_mm, &target),
        })
    });
    let out = json!({
        "reference": reference,
        "reference_from_model": {
            "position_mm": [t.x, t.y, t.z],
            "orientation_wxyz": [q.w, q.i, q.j, q.k],
        },
        "fre_mm": r.fre_mm,
        "fle_mm": if r.fle_mm.is_finite() { json!(r.fle_mm) } else { json!(null) },
        "landmarks_found": r.holds.len(),
        "holds_found": holds.len(),
        "holds_skipped": holds.len() - r.holds.len(),
        "residuals_mm": r.residuals_mm,
        "landmarks": residuals,
        "frames": times.len(),
        "frames_left_out": frames_left_out,
        "target": tre,
    });
    if let Some(path) = &args.out {
        let file = RegistrationFile {
            reference,
            fre_mm: r.fre_mm,
            landmarks: r.holds.len(),
            reference_from_model: FilePose {
                position_mm: [t.x, t.y, t.z],
                orientation_wxyz: [q.w, q.i, q.j, q.k],
            },
        };
        file.check()
            .map_err(|why| format!("the registration is not usable: {why}"))?;
        posebus_rt::files::write_atomically(path, file.to_toml().as_bytes())
            .map_err(|e| format!("writing {}: {e}", path.display()))?;
    }
    println!("{out}");
    Ok(())
}

/// The stylus tip's path: times (s), positions (mm), and how many frames were left out.
type TipPath = (Vec<f64>, Vec<Vector3<f64>>, usize);

/// The stylus tip's path (relative to the reference if given), from the frames where every
/// transform used is OK, in time order.
fn tip_path(args: &LandmarkArgs) -> Result<TipPath, String> {
    let path: &Path = args
        .recording
        .as_deref()
        .expect("clap: --recording or --live");
    let tip = args
        .tip
        .ok_or("--tip X,Y,Z is needed with --recording (the stylus tip in its frame, mm)")?;
    let sequence = Sequence::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let tool = crate::temporal::transform_name(&sequence, &args.tool)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let reference = (args.relative_to.as_deref())
        .map(|r| crate::temporal::transform_name(&sequence, r))
        .transpose()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut samples: Vec<(f64, Vector3<f64>)> = Vec::new();
    let mut left_out = 0;
    for frame in sequence.frames() {
        let pose = |name: &str| {
            frame
                .transform(name)
                .filter(|r| r.is_ok())
                .and_then(|r| r.to_isometry().ok())
        };
        let tip = Point3::from(tip);
        let at = match (&reference, pose(&tool)) {
            (None, Some(stylus)) => Some((stylus * tip).coords),
            (Some(r), Some(stylus)) => pose(r).map(|r| (r.inverse() * stylus * tip).coords),
            (_, None) => None,
        };
        match (frame.timestamp_s(), at) {
            (Some(t), Some(p)) if t.is_finite() => samples.push((t, p)),
            _ => left_out += 1,
        }
    }
    samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    samples.dedup_by(|b, a| {
        let same = b.0 <= a.0;
        left_out += usize::from(same);
        same
    });
    if samples.is_empty() {
        return Err(format!(
            "{}: no frame where {tool}{} is OK",
            path.display(),
            reference
                .as_deref()
                .map(|r| format!(" and {r}"))
                .unwrap_or_default()
        ));
    }
    let (times, tips) = samples.into_iter().unzip();
    Ok((times, tips, left_out))
}

/// Live: the reference's name and the tip's path relative to it, from the fused poses of
/// the stylus read for `--duration` s: one per new measurement (of the older of the two
/// tools), at its measurement time, when the reference-relative pose is valid as read (the
/// others are counted as left out).
fn live_tip_path(args: &LandmarkArgs) -> Result<(String, TipPath), String> {
    use posebus_shm_schema::provenance;
    let (deployment, index) =
        crate::live::deployment_and_tool(args.config.as_deref(), &args.tool, args.duration)?;
    let tool = &deployment.tools[index];
    let reference = tool.reference.clone().ok_or_else(|| {
        format!(
            "tool {:?} has no reference tool: give it one (reference = \"...\" in its [[tools]] table)",
            args.tool
        )
    })?;
    let tip = match (args.tip, tool.tip_mm) {
        (Some(tip), _) => tip,
        (None, Some(tip)) => Vector3::from(tip),
        (None, None) => {
            return Err(format!(
                "tool {:?} has no tip_mm (posebus calibrate pivot finds it); or give --tip X,Y,Z",
                args.tool
            ));
        }
    };
    let shutdown = posebus_rt::Shutdown::install().map_err(|e| e.to_string())?;
    let node = posebus_transport::create_node("posebus-register").map_err(|e| e.to_string())?;
    // Registration from an emulated or simulated deployment is a rehearsal, not refused.
    let mut reader = posebus_client::PoseReader::open_with_queue(&node, &tool.name, 512)
        .map_err(|e| e.to_string())?
        .accepting(provenance::ALL);
    eprintln!(
        "reading {} relative to {reference} for {} s: touch each landmark and hold still on it",
        tool.name, args.duration
    );
    let end = std::time::Instant::now() + std::time::Duration::from_secs_f64(args.duration);
    let (mut times, mut tips, mut left_out) = (Vec::new(), Vec::new(), 0);
    let mut last_measured = 0;
    while std::time::Instant::now() < end && !shutdown.requested() {
        let reading = reader
            .wait_next(std::time::Duration::from_millis(100))
            .map_err(|e| e.to_string())?;
        let Some(reading) = reading else {
            continue;
        };
        // One sample per new measurement: the poses between two are predictions of it.
        let measured = reading.pose.reference.t_meas_ns;
        if measured == last_measured {
            continue;
        }
        last_measured = measured;
        match reading.reference_from_tool() {
            Some(pose) => {
                times.push(measured as f64 * 1e-9);
                tips.push((pose * Point3::from(tip)).coords);
            }
            None => left_out += 1,
        }
    }
    if times.is_empty() {
        return Err(format!(
            "no valid pose of {} relative to {reference} in {} s ({left_out} invalid): is the deployment running?",
            tool.name, args.duration
        ));
    }
    Ok((
        reference,
        (times.clone(), smoothed(&times, &tips), left_out),
    ))
}

/// Half the window of the live path's moving average, s.
const LIVE_SMOOTHING_HALF_WIDTH_S: f64 = 0.15;

/// The tip's path averaged over a moving window of 0.3 s. Each live sample carries the
/// whole chain's noise (both tools' markers, the tip's lever arm: about a millimetre along
/// the camera's viewing axis with a Polaris-class tracker), where a PLUS recording's
/// (tracker-filtered, 20 Hz) samples carry a fraction of it; averaged, a hand held still on a
/// landmark stays within the hold detector's 2 mm.
fn smoothed(times: &[f64], tips: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(tips.len());
    let (mut from, mut to) = (0, 0);
    for &t in times {
        while times[from] < t - LIVE_SMOOTHING_HALF_WIDTH_S {
            from += 1;
        }
        while to < times.len() && times[to] <= t + LIVE_SMOOTHING_HALF_WIDTH_S {
            to += 1;
        }
        out.push(tips[from..to].iter().sum::<Vector3<f64>>() / (to - from) as f64);
    }
    out
}
