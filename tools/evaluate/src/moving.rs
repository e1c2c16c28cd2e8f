//! Moving the camera or the EM field generator during a run: SF with the fixed
//! camera-to-generator calibration (Y) against SF through the field generator's own optical
//! markers (the thesis' chain through ODRF_EMTS), and NSF.
//!
//! Each recording is one of the thesis' trajectories (the experiment-1 class mix, 30 s at
//! 10 Hz, the same noise and calibration errors), played three times: nothing moved; the
//! camera moved at 10 s (over 0.5 s by 40, -20, 8 mm and 3.2 degrees, as a bumped cart);
//! the field generator moved the same way. A four-marker reference on the generator is seen
//! by the camera throughout. From 0.5 s after the move on, windows of 1.9 s (the thesis'
//! longer window) hide all of the pointer's markers, and each method's error against the
//! truth (in the camera's frame) is taken over them; the static case uses the same windows.
//!
//! With a fixed Y, the EM frame's place in the camera's frame is wrong after either move,
//! and the optical-EM discrepancy the filter learnt before the occlusion no longer holds.
//! Through the generator's markers, Y is the generator tool's live pose chained with the
//! calibrated generator-to-EM transform, so it follows both moves.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use posebus_math::MAX_MARKERS;
use posebus_math::estimator::{
    EmObservation, LiveY, MeasurementStamp, OpticalObservation, PoseEstimator,
};
use posebus_math::tool_filter::{FilterSettings, ToolFilter};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde_json::json;

use crate::dataset::{self, Setup, THESIS_CLASSES, gaussian, perturbed};
use crate::experiment::{Tuning, settings_with};
use crate::{EvaluateError, io};

/// When the move starts, s into the recording.
pub const MOVE_START_S: f64 = 10.0;
/// How long it takes, s.
pub const MOVE_DURATION_S: f64 = 0.5;
/// The move's translation, mm (in the moved frame before the move).
pub const MOVE_MM: [f64; 3] = [40.0, -20.0, 8.0];
/// The move's rotation vector, degrees.
pub const MOVE_DEG: [f64; 3] = [0.0, 3.0, 1.2];
/// The occlusion windows: all markers hidden for this many samples (1.9 s at 10 Hz).
pub const WINDOW_SAMPLES: usize = 19;
/// The first window starts this long after the move ends, s.
pub const SETTLE_S: f64 = 0.5;
/// The field generator's reference: markers in its frame, mm.
pub const GENERATOR_MARKERS_MM: [[f64; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [80.0, 0.0, 0.0],
    [0.0, 90.0, 0.0],
    [70.0, 70.0, 25.0],
];

/// What was moved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Case {
    /// Nothing.
    Still,
    /// The optical tracker's base.
    CameraMoved,
    /// The EM field generator (and the reference on it).
    GeneratorMoved,
}

impl Case {
    /// Every case, in report order.
    pub const ALL: [Case; 3] = [Case::Still, Case::CameraMoved, Case::GeneratorMoved];

    /// Its key in results.
    pub fn key(self) -> &'static str {
        match self {
            Case::Still => "still",
            Case::CameraMoved => "camera_moved",
            Case::GeneratorMoved => "generator_moved",
        }
    }
}

/// The methods compared.
pub const METHODS: [&str; 3] = ["SF_fixed_Y", "SF_generator_markers", "NSF"];

/// Errors of one method in one case, over every occluded sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Errors {
    sum_sq_mm: f64,
    sum_sq_deg: f64,
    max_mm: f64,
    n: usize,
}

impl Errors {
    fn add(&mut self, estimate: &Isometry3<f64>, truth: &Isometry3<f64>) {
        let mm = (estimate.translation.vector - truth.translation.vector).norm();
        let deg = estimate.rotation.angle_to(&truth.rotation).to_degrees();
        self.sum_sq_mm += mm * mm;
        self.sum_sq_deg += deg * deg;
        self.max_mm = self.max_mm.max(mm);
        self.n += 1;
    }

    /// RMS position error, mm.
    pub fn rmse_mm(&self) -> f64 {
        (self.sum_sq_mm / self.n.max(1) as f64).sqrt()
    }

    /// RMS rotation error, degrees.
    pub fn rmse_deg(&self) -> f64 {
        (self.sum_sq_deg / self.n.max(1) as f64).sqrt()
    }

    /// The largest position error, mm.
    pub fn max_mm(&self) -> f64 {
        self.max_mm
    }

    /// Occluded samples counted.
    pub fn samples(&self) -> usize {
        self.n
    }
}

/// The finished evaluation.
#[derive(Debug, Clone)]
pub struct MovingEvaluation {
    /// The seed of every recording.
    pub seed: u64,
    /// Recordings per case.
    pub recordings: usize,
    /// Occlusion windows per recording.
    pub windows: usize,
    /// Case -> method -> errors.
    pub results: BTreeMap<Case, BTreeMap<&'static str, Errors>>,
}

/// A pose that glides from the identity to `end` over the move (smoothstep in time).
fn glide(t_s: f64, end: &Isometry3<f64>) -> Isometry3<f64> {
    let u = ((t_s - MOVE_START_S) / MOVE_DURATION_S).clamp(0.0, 1.0);
    let s = u * u * (3.0 - 2.0 * u);
    Isometry3::from_parts(
        Translation3::from(end.translation.vector * s),
        UnitQuaternion::identity().slerp(&end.rotation, s),
    )
}

/// The first sample of each occlusion window.
fn window_starts(setup: &Setup) -> Vec<usize> {
    let first = ((MOVE_START_S + MOVE_DURATION_S + SETTLE_S) * setup.rate_hz).ceil() as usize;
    let step = WINDOW_SAMPLES + (setup.rate_hz * 0.1).round() as usize;
    (first..)
        .step_by(step)
        .take_while(|s| s + WINDOW_SAMPLES <= setup.samples())
        .collect()
}

/// The filters of one run, cloned at each window's start.
#[derive(Clone)]
struct Filters {
    sf_fixed: ToolFilter,
    sf_generator: ToolFilter,
    nsf: ToolFilter,
    generator: ToolFilter,
}

/// One sample of everything the camera and the EM tracker measure.
struct Measured {
    t_ns: u64,
    /// The pointer's true pose in the camera's frame.
    truth: Isometry3<f64>,
    markers: [Vector3<f64>; MAX_MARKERS],
    generator_markers: [Vector3<f64>; MAX_MARKERS],
    coil: Isometry3<f64>,
    em_error_rms_mm: f64,
}

impl Filters {
    fn feed(&mut self, m: &Measured, pointer_visible: u32, generator_from_em: &Isometry3<f64>) {
        let stamp = MeasurementStamp::at(m.t_ns);
        let optical = |markers: [Vector3<f64>; MAX_MARKERS], visible: u32| OpticalObservation {
            stamp,
            markers_mm: markers,
            visible,
            device_pose: None,
        };
        self.generator.optical(&optical(
            m.generator_markers,
            (1 << GENERATOR_MARKERS_MM.len()) - 1,
        ));
        for filter in [&mut self.sf_fixed, &mut self.sf_generator, &mut self.nsf] {
            filter.optical(&optical(m.markers, pointer_visible));
        }
        let em = EmObservation {
            stamp,
            tracker_from_sensor: m.coil,
            error_rms_mm: m.em_error_rms_mm,
            optical_from_em: None,
        };
        self.sf_fixed.em(&em);
        // Y now: the generator's markers, fed up to here, place the EM frame.
        if let Some((tracker_from_generator, generator_covariance)) =
            self.generator.optical_pose_at(m.t_ns)
        {
            self.sf_generator.em(&EmObservation {
                optical_from_em: Some(LiveY {
                    optical_from_em: tracker_from_generator * generator_from_em,
                    tracker_from_generator,
                    generator_covariance,
                }),
                ..em
            });
        }
    }
}

/// Runs the evaluation: `recordings` of the thesis' class mix (in turn) per case.
pub fn evaluate(
    setup: &Setup,
    recordings: usize,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> MovingEvaluation {
    let classes: Vec<_> = THESIS_CLASSES
        .iter()
        .flat_map(|(class, n)| std::iter::repeat_n(*class, *n))
        .collect();
    let starts = window_starts(setup);
    let mut results: BTreeMap<Case, BTreeMap<&'static str, Errors>> = BTreeMap::new();
    let total = recordings * Case::ALL.len();
    for index in 0..recordings {
        let recording = dataset::record(setup, classes[index % classes.len()], index, seed);
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_6e4e_0000 ^ index as u64);
        // The generator's reference, 150 mm beside the field generator's origin, and its
        // calibration (the thesis' A relative to ODRF_EMTS) with the setup's error.
        let generator_from_em = Isometry3::translation(0.0, -150.0, 0.0);
        let calibrated_generator_from_em = perturbed(
            &generator_from_em,
            setup.calibration_error_mm,
            setup.calibration_error_deg,
            &mut rng,
        );
        for (n, case) in Case::ALL.into_iter().enumerate() {
            let errors = run_case(
                setup,
                &recording,
                case,
                &generator_from_em,
                &calibrated_generator_from_em,
                &starts,
                &mut StdRng::seed_from_u64(seed ^ ((index as u64) << 8) ^ n as u64),
            );
            let by_method = results.entry(case).or_default();
            for (method, e) in METHODS.iter().zip(errors) {
                let total = by_method.entry(method).or_default();
                total.sum_sq_mm += e.sum_sq_mm;
                total.sum_sq_deg += e.sum_sq_deg;
                total.max_mm = total.max_mm.max(e.max_mm);
                total.n += e.n;
            }
            progress(index * Case::ALL.len() + n + 1, total);
        }
    }
    MovingEvaluation {
        seed,
        recordings,
        windows: starts.len(),
        results,
    }
}

/// The generator reference's filter: optical only, and a small process noise (it is still
/// but for a move), as the live test's deployment gives it.
fn generator_settings(setup: &Setup) -> FilterSettings {
    let mut settings = FilterSettings::new(setup.marker_sigma_mm(), None);
    settings.process = posebus_math::ukf::ProcessNoise {
        accel_mm_s2: 5.0,
        angular_accel_rad_s2: 0.5f64.to_radians(),
    };
    settings
}

/// One recording's trajectory in one case: the measurements, the filters, the errors of
/// [`METHODS`] over the occlusion windows.
fn run_case(
    setup: &Setup,
    recording: &dataset::Recording,
    case: Case,
    generator_from_em: &Isometry3<f64>,
    calibrated_generator_from_em: &Isometry3<f64>,
    starts: &[usize],
    rng: &mut StdRng,
) -> [Errors; 3] {
    let x = crate::dataset::pose_of(&setup.tool_from_coil);
    // The room is the camera's frame before any move.
    let room_from_em_at_start = crate::dataset::pose_of(&setup.optical_from_em);
    let moved = Isometry3::from_parts(
        Translation3::from(Vector3::from(MOVE_MM)),
        UnitQuaternion::from_scaled_axis(Vector3::from(MOVE_DEG.map(f64::to_radians))),
    );
    let geometry = setup.geometry();
    let generator_geometry: Vec<Vector3<f64>> = (GENERATOR_MARKERS_MM.iter())
        .map(|m| Vector3::from(*m))
        .collect();
    let mut noisy_markers = |points: &mut dyn Iterator<Item = Vector3<f64>>| {
        let mut out = [Vector3::zeros(); MAX_MARKERS];
        for (slot, p) in out.iter_mut().zip(points) {
            *slot = p + Vector3::from_fn(|axis, _| setup.optical_sigma_mm[axis] * gaussian(rng));
        }
        out
    };
    let measured: Vec<Measured> = (recording.samples.iter())
        .map(|s| {
            let t_s = s.t_ns as f64 * 1e-9;
            let (room_from_camera, room_from_em) = match case {
                Case::Still => (Isometry3::identity(), room_from_em_at_start),
                Case::CameraMoved => (glide(t_s, &moved), room_from_em_at_start),
                Case::GeneratorMoved => (
                    Isometry3::identity(),
                    room_from_em_at_start * glide(t_s, &moved),
                ),
            };
            // The recording's truth is the pointer's pose in the room.
            let camera_from_room = room_from_camera.inverse();
            let truth = camera_from_room * s.truth;
            let camera_from_generator =
                camera_from_room * room_from_em * generator_from_em.inverse();
            let markers =
                noisy_markers(&mut geometry.iter().map(|m| (truth * Point3::from(*m)).coords));
            let generator_markers = noisy_markers(
                &mut generator_geometry
                    .iter()
                    .map(|m| (camera_from_generator * Point3::from(*m)).coords),
            );
            // The EM pose: the recording's noise, in the (possibly moved) EM frame.
            let exact_in_start_em = room_from_em_at_start.inverse() * s.truth * x;
            let noise = exact_in_start_em.inverse() * s.coil;
            let coil = room_from_em.inverse() * s.truth * x * noise;
            Measured {
                t_ns: s.t_ns,
                truth,
                markers,
                generator_markers,
                coil,
                em_error_rms_mm: s.em_error_rms_mm,
            }
        })
        .collect();
    let tuning = Tuning::DEFAULT;
    let sf = |y| settings_with(setup, Some((recording.calibrated_x, y)), &tuning);
    let mut filters = Filters {
        sf_fixed: ToolFilter::new(&geometry, sf(recording.calibrated_y)),
        // Its Y comes with each EM pose; the fixed one is not used.
        sf_generator: ToolFilter::new(&geometry, sf(recording.calibrated_y)),
        nsf: ToolFilter::new(&geometry, settings_with(setup, None, &tuning)),
        generator: ToolFilter::new(&generator_geometry, generator_settings(setup)),
    };
    let all = (1u32 << geometry.len()) - 1;
    let mut errors: [Errors; 3] = Default::default();
    let mut next = starts.iter().peekable();
    for (i, m) in measured.iter().enumerate() {
        if next.peek() == Some(&&i) {
            next.next();
            let mut occluded = filters.clone();
            for sample in &measured[i..i + WINDOW_SAMPLES] {
                occluded.feed(sample, 0, calibrated_generator_from_em);
                for (e, filter) in errors.iter_mut().zip([
                    &mut occluded.sf_fixed,
                    &mut occluded.sf_generator,
                    &mut occluded.nsf,
                ]) {
                    if let Some(estimate) = filter.estimate(sample.t_ns) {
                        e.add(&estimate.tracker_from_tool, &sample.truth);
                    }
                }
            }
        }
        filters.feed(m, all, calibrated_generator_from_em);
    }
    errors
}

/// `results.json` of an evaluation.
pub fn results_json(e: &MovingEvaluation) -> serde_json::Value {
    let cases: serde_json::Map<String, serde_json::Value> = (e.results.iter())
        .map(|(case, by_method)| {
            let methods: serde_json::Map<String, serde_json::Value> = (by_method.iter())
                .map(|(method, errors)| {
                    (
                        method.to_string(),
                        json!({
                            "rmse_mm": errors.rmse_mm(),
                            "max_mm": errors.max_mm(),
                            "rmse_deg": errors.rmse_deg(),
                            "samples": errors.samples(),
                        }),
                    )
                })
                .collect();
            (case.key().to_string(), methods.into())
        })
        .collect();
    json!({
        "experiment": "moving",
        "seed": e.seed,
        "recordings": e.recordings,
        "windows_per_recording": e.windows,
        "move": {
            "start_s": MOVE_START_S,
            "duration_s": MOVE_DURATION_S,
            "position_mm": MOVE_MM,
            "rotation_deg": MOVE_DEG,
        },
        "window_s": WINDOW_SAMPLES as f64 / Setup::thesis().rate_hz,
        "cases": cases,
    })
}

/// `report.md` of an evaluation.
pub fn report_md(e: &MovingEvaluation) -> String {
    let mut md = format!(
        "# Moving the camera or the field generator\n\n{} recordings of the thesis' \
         trajectory mix (seed {}), each played with nothing moved, the camera moved and the \
         field generator moved (at {MOVE_START_S} s, over {MOVE_DURATION_S} s, by {MOVE_MM:?} \
         mm and {MOVE_DEG:?} degrees); {} windows of {} samples per recording with all of the \
         pointer's markers hidden, from {SETTLE_S} s after the move.\n\n\
         Position error during the occlusions, RMS (max), mm; rotation RMS, degrees.\n\n\
         | case | SF, fixed Y | SF, Y through the generator's markers | NSF |\n|---|---|---|---|\n",
        e.recordings, e.seed, e.windows, WINDOW_SAMPLES
    );
    for (case, by_method) in &e.results {
        let cell = |method: &str| {
            by_method.get(method).map_or("-".to_string(), |x| {
                format!(
                    "{:.2} ({:.2}), {:.2} deg",
                    x.rmse_mm(),
                    x.max_mm(),
                    x.rmse_deg()
                )
            })
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            case.key(),
            cell(METHODS[0]),
            cell(METHODS[1]),
            cell(METHODS[2])
        ));
    }
    md
}

/// Writes `results.json` and `report.md` into `dir`.
///
/// # Errors
/// [`EvaluateError::Io`] when a file cannot be written.
pub fn write(e: &MovingEvaluation, dir: &Path) -> Result<(), EvaluateError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let json_path = dir.join("results.json");
    let json = serde_json::to_string_pretty(&results_json(e)).expect("results serialize");
    std::fs::write(&json_path, json).map_err(io(&json_path))?;
    let md_path = dir.join("report.md");
    std::fs::write(&md_path, report_md(e)).map_err(io(&md_path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn through_the_generator_s_markers_sf_keeps_its_static_accuracy_after_a_move() {
        let mut setup = Setup::thesis();
        setup.duration_s = 20.0;
        let e = evaluate(&setup, 3, 1, |_, _| {});
        let rmse = |case: Case, method: &str| e.results[&case][method].rmse_mm();
        let still = rmse(Case::Still, "SF_generator_markers");
        for case in [Case::CameraMoved, Case::GeneratorMoved] {
            let live = rmse(case, "SF_generator_markers");
            let fixed = rmse(case, "SF_fixed_Y");
            assert!(
                live < 1.5 * still + 0.3,
                "{case:?}: {live} mm against {still} mm still"
            );
            assert!(
                fixed > 2.0 * live,
                "{case:?}: fixed Y {fixed} mm, live {live} mm"
            );
        }
        // Nothing moved: the fixed and the live Y agree.
        let fixed_still = rmse(Case::Still, "SF_fixed_Y");
        assert!(
            (fixed_still - still).abs() < 0.5 * still,
            "{fixed_still} / {still}"
        );
        assert!(e.results[&Case::Still]["SF_fixed_Y"].samples() > 0);
        let md = report_md(&e);
        assert!(md.contains("| camera_moved |"), "{md}");
    }
}
