//! The report's PNG plots: per channel a latency histogram and a time plot (rate and
//! latency per bin), the fusion loop's lateness and compute histograms and time plot, and
//! the clock offset of every device against the host clock (the drift, as a slope).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use posebus_shm_schema::LatencyHistogram;
use posebus_shm_schema::histogram::bucket_range;

use crate::channel::Channel;
use crate::monitor::Monitor;
use crate::report::ReportWriteError;
use crate::stats::Distribution;

/// Bars per histogram.
const BARS: usize = 60;

/// A histogram re-binned into equal bars: `(low ms, high ms, count)`, from the smallest
/// value to the 99.9th percentile; larger values go into the last bar (counted in
/// the returned overflow).
pub fn rebin(values: &[(f64, u64)], bars: usize) -> (Vec<(f64, f64, u64)>, u64) {
    let total: u64 = values.iter().map(|(_, c)| c).sum();
    if total == 0 || bars == 0 {
        return (Vec::new(), 0);
    }
    let lo = values.iter().map(|(v, _)| *v).fold(f64::INFINITY, f64::min);
    let mut seen = 0;
    let mut hi = lo;
    for (v, c) in values {
        seen += c;
        hi = hi.max(*v);
        if seen as f64 >= 0.999 * total as f64 {
            break;
        }
    }
    if hi <= lo {
        hi = lo + lo.abs().max(1e-3) * 0.1;
    }
    let width = (hi - lo) / bars as f64;
    let mut out: Vec<(f64, f64, u64)> = (0..bars)
        .map(|i| (lo + i as f64 * width, lo + (i + 1) as f64 * width, 0))
        .collect();
    let mut overflow = 0;
    for (v, c) in values {
        if *v > hi {
            overflow += c;
        }
        let i = (((v - lo) / width) as usize).min(bars - 1);
        out[i].2 += c;
    }
    (out, overflow)
}

fn distribution_ms(d: &Distribution) -> Vec<(f64, u64)> {
    d.buckets()
        .into_iter()
        .map(|(v, c)| (v as f64 * 1e-6, c))
        .collect()
}

fn engine_histogram_ms(h: &LatencyHistogram) -> Vec<(f64, u64)> {
    h.counts
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| {
            let (lo, hi) = bucket_range(i);
            ((lo + hi) as f64 * 0.5e-6, *c)
        })
        .collect()
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

fn bars_panel(area: &Area, title: &str, values: &[(f64, u64)]) -> Result<(), String> {
    let (bars, overflow) = rebin(values, BARS);
    let Some(first) = bars.first() else {
        return Ok(());
    };
    let (x0, x1) = (first.0, bars.last().map_or(first.1, |b| b.1));
    let top = bars.iter().map(|b| b.2).max().unwrap_or(1).max(1) as f64 * 1.1;
    let caption = if overflow > 0 {
        format!("{title} ({overflow} beyond p99.9 in the last bar)")
    } else {
        title.to_string()
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, 0f64..top)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("ms")
        .y_desc("samples")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(bars.iter().map(|(lo, hi, c)| {
            Rectangle::new(
                [(*lo, 0.0), (*hi, *c as f64)],
                posebus_plot::PALETTE[0].filled(),
            )
        }))
        .map_err(err)?;
    Ok(())
}

/// One line of a time plot.
struct Line<'a> {
    name: &'a str,
    points: Vec<(f64, f64)>,
}

fn lines_panel(area: &Area, title: &str, y_desc: &str, lines: &[Line]) -> Result<(), String> {
    let points = lines.iter().flat_map(|l| l.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, 0f64, f64::NEG_INFINITY);
    for (x, y) in points {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if !x0.is_finite() {
        return Ok(());
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let pad = (y1 - y0) * 0.08;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, (y0 - if y0 < 0.0 { pad } else { 0.0 })..(y1 + pad))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("s since the monitor started")
        .y_desc(y_desc)
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    for (i, line) in lines.iter().enumerate() {
        let colour = posebus_plot::PALETTE[i % posebus_plot::PALETTE.len()];
        chart
            .draw_series(LineSeries::new(
                line.points.iter().copied(),
                colour.stroke_width(2),
            ))
            .map_err(err)?
            .label(line.name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// The file name stem of a channel: its service without `posebus/`, `/` as `_`.
pub fn slug(service: &str) -> String {
    service
        .strip_prefix(posebus_shm_schema::services::PREFIX)
        .unwrap_or(service)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn figure(
    dir: &Path,
    file: &str,
    size: (u32, u32),
    rows: usize,
    draw: impl FnOnce(&[Area]) -> Result<(), String>,
) -> Result<String, ReportWriteError> {
    let path = dir.join(file);
    let plot = |message: String| ReportWriteError::Plot {
        path: path.display().to_string(),
        message,
    };
    posebus_plot::register_font().map_err(|e| plot(e.to_string()))?;
    {
        let root = BitMapBackend::new(&path, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot(err(e)))?;
        let panels = root.split_evenly((rows.max(1), 1));
        draw(&panels).map_err(plot)?;
        root.present().map_err(|e| plot(err(e)))?;
    }
    Ok(file.to_string())
}

fn channel_plots(dir: &Path, c: &Channel) -> Result<Vec<String>, ReportWriteError> {
    let mut written = Vec::new();
    let slug = slug(&c.service);
    let mut panels: Vec<(&str, &Distribution)> = Vec::new();
    if c.end_to_end.count() > 0 {
        panels.push(("end to end (measurement to monitor receive)", &c.end_to_end));
    }
    if c.meas_to_publish.count() > 0 {
        panels.push(("measurement to publish", &c.meas_to_publish));
    }
    if c.publish_to_receive.count() > 0 {
        panels.push(("publish to receive", &c.publish_to_receive));
    }
    if c.intervals.distribution.count() > 0 {
        panels.push(("inter-arrival interval", &c.intervals.distribution));
    }
    if !panels.is_empty() {
        let rows = panels.len();
        written.push(figure(
            dir,
            &format!("{slug}_latency.png"),
            (1000, 300 * rows as u32),
            rows,
            |areas| {
                for (area, (title, d)) in areas.iter().zip(&panels) {
                    bars_panel(
                        area,
                        &format!("{}: {title}", c.service),
                        &distribution_ms(d),
                    )?;
                }
                Ok(())
            },
        )?);
    }
    if !c.timeline.bins.is_empty() {
        let bins = &c.timeline.bins;
        let mut rate = vec![Line {
            name: "received",
            points: bins.iter().map(|b| (b.t_s, b.rate_hz)).collect(),
        }];
        if let Some(expected) = c.expected_rate_hz {
            rate.push(Line {
                name: "configured",
                points: bins.iter().map(|b| (b.t_s, expected)).collect(),
            });
        }
        let latency = [
            Line {
                name: "p50",
                points: bins
                    .iter()
                    .filter_map(|b| Some((b.t_s, b.latency_p50_ms?)))
                    .collect(),
            },
            Line {
                name: "p99",
                points: bins
                    .iter()
                    .filter_map(|b| Some((b.t_s, b.latency_p99_ms?)))
                    .collect(),
            },
        ];
        let what = if c.end_to_end.count() > 0 {
            "end-to-end latency"
        } else if c.meas_to_publish.count() > 0 {
            "measurement to publish"
        } else {
            "publish to receive"
        };
        written.push(figure(
            dir,
            &format!("{slug}_timeline.png"),
            (1000, 600),
            2,
            |areas| {
                lines_panel(&areas[0], &format!("{}: rate", c.service), "Hz", &rate)?;
                lines_panel(&areas[1], &format!("{}: {what}", c.service), "ms", &latency)
            },
        )?);
    }
    Ok(written)
}

/// Writes every plot into `dir`; returns the file names.
///
/// # Errors
/// [`ReportWriteError::Plot`] when the font is missing or a file cannot be drawn.
pub fn write_all(dir: &Path, m: &Monitor) -> Result<Vec<String>, ReportWriteError> {
    let mut written = Vec::new();
    for c in &m.channels {
        written.extend(channel_plots(dir, c)?);
    }
    let f = &m.fusion;
    if f.lateness.total() > 0 {
        written.push(figure(
            dir,
            "fusion_histograms.png",
            (1000, 600),
            2,
            |areas| {
                bars_panel(
                    &areas[0],
                    "fusion loop: wake-up lateness",
                    &engine_histogram_ms(&f.lateness),
                )?;
                bars_panel(
                    &areas[1],
                    "fusion loop: compute time per tick",
                    &engine_histogram_ms(&f.compute),
                )
            },
        )?);
    }
    if !f.timeline.is_empty() {
        let pick = |name, g: fn(&crate::fusion::FusionPoint) -> Option<f64>| Line {
            name,
            points: f
                .timeline
                .iter()
                .filter_map(|p| Some((p.t_s, g(p)?)))
                .collect(),
        };
        let timing = [
            pick("lateness p50", |p| p.lateness_p50_ms),
            pick("lateness max", |p| p.lateness_max_ms),
            pick("compute p50", |p| p.compute_p50_ms),
            pick("compute max", |p| p.compute_max_ms),
        ];
        let counts = [
            pick("skipped periods", |p| Some(p.skipped_periods as f64)),
            pick("overruns", |p| Some(p.overruns as f64)),
        ];
        written.push(figure(
            dir,
            "fusion_timeline.png",
            (1000, 600),
            2,
            |areas| {
                lines_panel(
                    &areas[0],
                    "fusion loop per statistics sample",
                    "ms",
                    &timing,
                )?;
                lines_panel(
                    &areas[1],
                    "fusion loop: missed periods per statistics sample",
                    "periods",
                    &counts,
                )
            },
        )?);
    }
    let drifting: Vec<Line> = m
        .channels
        .iter()
        .filter_map(|c| {
            let d = c.drift.as_ref()?;
            let origin = c.first_ns?.saturating_sub(m.start_ns) as f64 * 1e-9;
            let envelope = d.envelope(m.settings.bin_ns as f64 * 1e-9);
            let start = envelope.first()?.1;
            let points: Vec<(f64, f64)> = envelope
                .into_iter()
                .map(|(h, o)| (origin + h, o - start))
                .collect();
            (points.len() >= 2).then_some(Line {
                name: &c.service,
                points,
            })
        })
        .collect();
    if !drifting.is_empty() {
        written.push(figure(dir, "drift.png", (1000, 450), 1, |areas| {
            lines_panel(
                &areas[0],
                "device clock gained on the host clock (frame counter x nominal period - least delayed arrival per bin)",
                "ms",
                &drifting,
            )
        })?);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rebinning_keeps_every_count_and_puts_the_tail_last() {
        let values: Vec<(f64, u64)> = (0..1000)
            .map(|i| (i as f64 * 0.01, 1))
            .chain([(500.0, 1)])
            .collect();
        let (bars, overflow) = rebin(&values, 10);
        assert_eq!(bars.len(), 10);
        assert_eq!(bars.iter().map(|b| b.2).sum::<u64>(), 1001);
        assert_eq!(overflow, 1);
        assert!(
            bars[9].1 < 10.0,
            "range ends at p99.9, not at the outlier: {bars:?}"
        );
        assert_eq!(rebin(&[], 10).0.len(), 0);
        // One value only: a narrow range around it.
        let (bars, _) = rebin(&[(2.0, 5)], 4);
        assert_eq!(bars.iter().map(|b| b.2).sum::<u64>(), 5);
    }

    #[test]
    fn slugs_are_file_names() {
        assert_eq!(slug("posebus/fused/pointer"), "fused_pointer");
        assert_eq!(slug("posebus/health/ndi-em"), "health_ndi-em");
    }
}
