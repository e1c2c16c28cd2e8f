//! The evaluation's outputs: `results.json` (every figure) and `report.md` (tables laid out
//! like the thesis' tables 3.3 and 3.4: min and max of the RMSE over the lag).

use std::fmt::Write as _;

use serde_json::{Map, Value, json};

use crate::Evaluation;
use crate::experiment::{Algorithm, Condition};

fn rounded(values: Vec<f64>) -> Value {
    Value::Array(
        values
            .into_iter()
            .map(|v| json!((v * 1e4).round() / 1e4))
            .collect(),
    )
}

fn condition_json(c: &Condition) -> Value {
    json!({
        "rmse_mm": rounded(c.mm.rmse()),
        "rmse_deg": rounded(c.deg.rmse()),
        "ci95_mm": rounded(c.mm.ci95()),
        "ci95_deg": rounded(c.deg.ci95()),
        "n": c.mm.count(),
    })
}

/// `results.json`: `classes.<class>.<window>.<hidden>.<algorithm>.{rmse_mm, rmse_deg,
/// ci95_mm, ci95_deg}` (arrays over the lag since the occlusion began), plus the setup.
pub fn results_json(e: &Evaluation) -> Value {
    let mut classes = Map::new();
    for (class, by_window) in &e.results {
        let mut windows = Map::new();
        for (window, by_hidden) in by_window {
            let mut hidden = Map::new();
            for (h, by_algorithm) in by_hidden {
                let algorithms: Map<String, Value> = by_algorithm
                    .iter()
                    .map(|(a, c)| (a.key().to_string(), condition_json(c)))
                    .collect();
                hidden.insert(h.to_string(), Value::Object(algorithms));
            }
            windows.insert(window.to_string(), Value::Object(hidden));
        }
        classes.insert(class.clone(), Value::Object(windows));
    }
    json!({
        "experiment": e.experiment,
        "seed": e.seed,
        "recordings": e.recordings,
        "reference": "ground truth of the simulator",
        "setup": e.setup,
        "tuning": e.tuning,
        "windows": e.windows,
        "em_alone_rmse_mm_over_all_samples": e.em_rmse_mm,
        "classes": Value::Object(classes),
    })
}

fn min_max(values: &[f64]) -> String {
    let min = values.iter().copied().fold(f64::INFINITY, f64::min);
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let digits = |v: f64| {
        if v < 10.0 {
            format!("{v:.2}")
        } else {
            format!("{v:.1}")
        }
    };
    format!("{}-{}", digits(min), digits(max))
}

const CLASS_ORDER: [(&str, &str); 9] = [
    ("arcs", "arcs"),
    ("circles", "circles"),
    ("curve_lines", "curve lines"),
    ("straight_lines", "straight lines"),
    ("eight_shaped", "eight-shaped"),
    ("random", "random"),
    ("rectangles", "rectangles"),
    ("sinusoids", "sinusoids"),
    ("overall", "**overall**"),
];

/// One table: rows = classes, columns = hidden markers x algorithms, cells min-max over lag.
fn table(e: &Evaluation, window: usize, rotation: bool, algorithms: &[Algorithm]) -> String {
    let hidden: Vec<usize> = e
        .results
        .get("overall")
        .and_then(|w| w.get(&window))
        .map(|h| h.keys().copied().collect())
        .unwrap_or_default();
    let mut out = String::from("| trajectory |");
    for h in &hidden {
        for a in algorithms {
            write!(out, " {h} hidden {} |", a.key()).unwrap();
        }
    }
    out.push_str("\n|---|");
    for _ in 0..hidden.len() * algorithms.len() {
        out.push_str("---|");
    }
    out.push('\n');
    for (key, label) in CLASS_ORDER {
        let Some(by_hidden) = e.results.get(key).and_then(|w| w.get(&window)) else {
            continue;
        };
        write!(out, "| {label} |").unwrap();
        for h in &hidden {
            for a in algorithms {
                let cell = by_hidden
                    .get(h)
                    .and_then(|m| m.get(a))
                    .map(|c| if rotation { c.deg.rmse() } else { c.mm.rmse() });
                write!(
                    out,
                    " {} |",
                    cell.map(|v| min_max(&v)).unwrap_or_else(|| "-".into())
                )
                .unwrap();
            }
        }
        out.push('\n');
    }
    out
}

/// `report.md`.
pub fn report_md(e: &Evaluation) -> String {
    let s = &e.setup;
    let mut out = format!("# posebus evaluate {}\n\n", e.experiment);
    writeln!(
        out,
        "{} simulated recordings of {} s at {} Hz (both trackers), seed {}. Reference: the simulator's ground truth.\n",
        e.recordings, s.duration_s, s.rate_hz, e.seed
    )
    .unwrap();
    writeln!(out, "Noise: optical per marker and axis {:?} mm (tracker x, y, z); EM {} mm and {} deg per axis; the filters' calibration X and Y each off by {} mm and {} deg.", s.optical_sigma_mm, s.em_sigma_mm, s.em_sigma_deg, s.calibration_error_mm, s.calibration_error_deg).unwrap();
    writeln!(out, "Filter process noise: {} mm/s^2/sqrt(Hz), {} deg/s^2/sqrt(Hz). EM alone, RMSE over every sample: {:.2} mm.\n", e.tuning.accel_mm_s2, e.tuning.angular_accel_deg_s2, e.em_rmse_mm).unwrap();
    out.push_str("Cells: RMSE over the occlusion window, minimum-maximum over the lag since the occlusion began. SF = optical with EM aiding, NSF = optical only.\n\n");
    for w in &e.windows {
        writeln!(
            out,
            "## {} windows of {} samples per recording\n",
            w.count, w.length
        )
        .unwrap();
        writeln!(
            out,
            "### Translation RMSE (mm), as in the thesis' table 3.3\n"
        )
        .unwrap();
        out.push_str(&table(e, w.length, false, &[Algorithm::Sf, Algorithm::Nsf]));
        writeln!(
            out,
            "\n### Rotation RMSE (degrees), as in the thesis' table 3.4\n"
        )
        .unwrap();
        out.push_str(&table(e, w.length, true, &[Algorithm::Sf, Algorithm::Nsf]));
        writeln!(out, "\n### EM alone through the calibration (independent of the occlusion), translation (mm)\n").unwrap();
        out.push_str(&table(e, w.length, false, &[Algorithm::Em]));
        out.push('\n');
    }
    out.push_str(
        "Plots of RMSE against lag with 95 % confidence bands: `plots/<class>_w<window>.png`.\n",
    );
    out
}
