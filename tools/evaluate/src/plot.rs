//! PNG plots of RMSE against the lag since the occlusion began, SF against NSF (and EM
//! alone), with 95 % confidence bands: one figure per class and window length, a row per
//! number of hidden markers, translation on the left and rotation on the right.

use std::path::Path;

use plotters::prelude::*;

use crate::EvaluateError;
use crate::experiment::{Algorithm, Condition, LagMoments};

fn colour(a: Algorithm) -> RGBColor {
    match a {
        Algorithm::Sf => posebus_plot::PALETTE[0],
        Algorithm::Nsf => posebus_plot::PALETTE[1],
        Algorithm::Em => posebus_plot::REFERENCE_GREY,
    }
}

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    unit: &str,
    curves: &[(Algorithm, &LagMoments)],
) -> Result<(), EvaluateError> {
    let draw = |e: DrawingAreaErrorKind<DB::ErrorType>| EvaluateError::Plot(e.to_string());
    let lags = curves.first().map(|(_, m)| m.rmse().len()).unwrap_or(1);
    let top = curves
        .iter()
        .flat_map(|(_, m)| m.rmse().into_iter().zip(m.ci95()).map(|(r, c)| r + c))
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.1;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(52)
        .build_cartesian_2d(0f64..(lags - 1).max(1) as f64, 0f64..top)
        .map_err(draw)?;
    chart
        .configure_mesh()
        .x_desc("lag since occlusion start (samples)")
        .y_desc(format!("RMSE ({unit})"))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(draw)?;
    for (algorithm, moments) in curves {
        let (rmse, ci) = (moments.rmse(), moments.ci95());
        let c = colour(*algorithm);
        let mut band: Vec<(f64, f64)> = rmse
            .iter()
            .zip(&ci)
            .enumerate()
            .map(|(l, (r, h))| (l as f64, r + h))
            .collect();
        band.extend(
            rmse.iter()
                .zip(&ci)
                .enumerate()
                .rev()
                .map(|(l, (r, h))| (l as f64, (r - h).max(0.0))),
        );
        chart
            .draw_series(std::iter::once(Polygon::new(band, c.mix(0.18))))
            .map_err(draw)?;
        chart
            .draw_series(LineSeries::new(
                rmse.iter().enumerate().map(|(l, r)| (l as f64, *r)),
                c.stroke_width(2),
            ))
            .map_err(draw)?
            .label(algorithm.key())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(draw)?;
    Ok(())
}

/// Writes the figure of one class and window length.
///
/// # Errors
/// [`EvaluateError`] if the font is missing or the file cannot be written.
pub fn figure(
    path: &Path,
    title: &str,
    by_hidden: &std::collections::BTreeMap<usize, std::collections::BTreeMap<Algorithm, Condition>>,
) -> Result<(), EvaluateError> {
    posebus_plot::register_font().map_err(|e| EvaluateError::Font(e.to_string()))?;
    let rows = by_hidden.len().max(1);
    let root = BitMapBackend::new(path, (1400, 360 * rows as u32 + 60)).into_drawing_area();
    let draw = |e: DrawingAreaErrorKind<_>| EvaluateError::Plot(format!("{}: {e}", path.display()));
    root.fill(&WHITE).map_err(draw)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(draw)?;
    let panels = root.split_evenly((rows, 2));
    for (row, (hidden, by_algorithm)) in by_hidden.iter().enumerate() {
        let curves = |rotation: bool| -> Vec<(Algorithm, &LagMoments)> {
            by_algorithm
                .iter()
                .map(|(a, c)| (*a, if rotation { &c.deg } else { &c.mm }))
                .collect()
        };
        panel(
            &panels[2 * row],
            &format!("{hidden} marker(s) hidden: translation"),
            "mm",
            &curves(false),
        )?;
        panel(
            &panels[2 * row + 1],
            &format!("{hidden} marker(s) hidden: rotation"),
            "deg",
            &curves(true),
        )?;
    }
    root.present().map_err(draw)?;
    Ok(())
}
