//! The live terminal view (ratatui): a header with the namespace and whether the monitor
//! waits for the pipeline, a table with one row per channel, and the fusion loop's figures.
//! It draws a [`Report`] built from the monitor's state, so the view and `latency.json`
//! show the same numbers.

use std::time::Duration;

use ratatui::Frame;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::Line;
use ratatui::widgets::{Block, Borders, Paragraph, Row, Table};

use crate::liveness::ChannelState;
use crate::report::{ChannelReport, Report};
use crate::stats::Percentiles;

/// Whether the user pressed `q`, Esc or Ctrl-C (reads pending key events, never blocks).
///
/// # Errors
/// The terminal's error.
pub fn quit_requested() -> std::io::Result<bool> {
    while event::poll(Duration::ZERO)? {
        if let Event::Key(key) = event::read()?
            && key.kind == KeyEventKind::Press
        {
            let ctrl_c =
                key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL);
            if ctrl_c || matches!(key.code, KeyCode::Char('q') | KeyCode::Esc) {
                return Ok(true);
            }
        }
    }
    Ok(false)
}

fn f1(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.1}"))
}

fn p50_p99(p: &Option<Percentiles>) -> String {
    p.map_or("-".to_string(), |p| {
        format!("{:.2}/{:.2}", p.p50_ms, p.p99_ms)
    })
}

fn state_style(state: ChannelState) -> Style {
    match state {
        ChannelState::Live => Style::default().fg(Color::Green),
        ChannelState::Waiting => Style::default().fg(Color::Yellow),
        ChannelState::Silent => Style::default().fg(Color::Magenta),
        ChannelState::Dead => Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
    }
}

/// The cells of one channel's row.
pub fn row_cells(service: &str, c: &ChannelReport) -> Vec<String> {
    let rate = match c.expected_rate_hz {
        Some(e) => format!("{}/{e:.0}", f1(c.rate_hz)),
        None => f1(c.rate_hz),
    };
    vec![
        service
            .strip_prefix(posebus_shm_schema::services::PREFIX)
            .unwrap_or(service)
            .to_string(),
        c.state.as_str().to_string(),
        rate,
        c.jitter_ms.map_or("-".into(), |j| format!("{j:.2}")),
        p50_p99(&c.meas_to_publish_ms),
        p50_p99(&c.publish_to_receive_ms),
        p50_p99(&c.end_to_end_ms),
        format!("{}/{}", c.lost, c.device_frame_gaps),
        match (&c.drift, &c.peer_clock) {
            (Some(d), _) => format!("{:+.2}", d.ms_per_min),
            (None, Some(p)) => p
                .drift_ms_per_min
                .map_or("-".into(), |d| format!("{d:+.3}")),
            (None, None) => "-".into(),
        },
    ]
}

/// A line about a remote deployment's clock: offset, bound and drift.
pub fn peer_clock_line(p: &crate::channel::PeerClockSummary) -> String {
    let state = if p.peer_lost {
        "LOST"
    } else if p.synchronized {
        "synchronized"
    } else {
        "measuring"
    };
    let drift = match (
        p.drift_ms_per_min,
        p.drift_sigma_ms_per_min,
        p.drift_bound_ms_per_min,
    ) {
        (Some(d), Some(s), Some(b)) => format!("drift {d:+.3} ms/min (bound {b:.3}, sigma {s:.3})"),
        _ => "drift not yet estimated".to_string(),
    };
    format!(
        "clock of {}: {state}, offset {:+.3} ms (bound {:.3} ms, sigma {:.4} ms), {drift}, \
         round trip {:.3} ms, {} exchanges, {} lost",
        p.peer,
        p.offset_ms,
        p.offset_bound_ms,
        p.offset_sigma_ms,
        p.min_round_trip_ms,
        p.exchanges,
        p.lost_exchanges
    )
}

/// Draws the whole view.
pub fn draw(frame: &mut Frame, report: &Report, waiting: bool) {
    let peer_clocks: Vec<Line> = report
        .channels
        .values()
        .filter_map(|c| c.peer_clock.as_ref())
        .map(|p| Line::raw(peer_clock_line(p)))
        .collect();
    let [header, table, fusion, footer] = Layout::vertical([
        Constraint::Length(3),
        Constraint::Min(5),
        Constraint::Length(5 + peer_clocks.len() as u16),
        Constraint::Length(1),
    ])
    .areas(frame.area());

    let status = if waiting {
        Line::styled(
            "WAITING for the pipeline: no sample on any channel yet",
            Style::default()
                .fg(Color::Yellow)
                .add_modifier(Modifier::BOLD),
        )
    } else {
        let live = report
            .channels
            .values()
            .filter(|c| c.state == ChannelState::Live)
            .count();
        Line::raw(format!(
            "{live} of {} channels live; monitor CPU {:.2}% of a core",
            report.channels.len(),
            report.monitor_cpu.percent_of_core
        ))
    };
    frame.render_widget(
        Paragraph::new(vec![
            Line::raw(format!(
                "posebus monitor | {} | namespace {:?} | {:.0} s",
                report.deployment, report.namespace, report.duration_s
            )),
            status,
        ])
        .block(Block::default().borders(Borders::BOTTOM)),
        header,
    );

    let titles = [
        "channel",
        "state",
        "rate Hz",
        "jitter ms",
        "meas->pub ms",
        "pub->recv ms",
        "end-to-end ms",
        "lost/gaps",
        "drift ms/min",
    ];
    let rows = report
        .channels
        .iter()
        .map(|(service, c)| Row::new(row_cells(service, c)).style(state_style(c.state)));
    let widths = [
        Constraint::Length(22),
        Constraint::Length(8),
        Constraint::Length(12),
        Constraint::Length(9),
        Constraint::Length(13),
        Constraint::Length(13),
        Constraint::Length(13),
        Constraint::Length(10),
        Constraint::Length(12),
    ];
    frame.render_widget(
        Table::new(rows, widths)
            .header(Row::new(titles).style(Style::default().add_modifier(Modifier::BOLD)))
            .block(Block::default().title("channels (latencies p50/p99)")),
        table,
    );

    let mut fusion_lines = match &report.fusion {
        None => vec![Line::raw("no engine statistics yet")],
        Some(f) => {
            let pct = |h: &Option<crate::fusion::HistogramSummary>| {
                h.map_or("-".to_string(), |h| {
                    format!(
                        "p50 {:.3} p99 {:.3} max {:.3} ms",
                        h.p50_ms, h.p99_ms, h.max_ms
                    )
                })
            };
            vec![
                Line::raw(format!(
                    "period {:.3} ms, {} ticks, skipped {} ({:.2}%), overruns {}, rt: {}",
                    f.summary.period_ms,
                    f.summary.ticks,
                    f.summary.skipped_periods,
                    100.0 * f.summary.skipped_share,
                    f.summary.overruns,
                    if f.summary.realtime.is_empty() {
                        "none".to_string()
                    } else {
                        f.summary.realtime.join("+")
                    }
                )),
                Line::raw(format!("wake-up lateness {}", pct(&f.summary.lateness))),
                Line::raw(format!("compute per tick {}", pct(&f.summary.compute))),
            ]
        }
    };
    fusion_lines.extend(peer_clocks);
    frame.render_widget(
        Paragraph::new(fusion_lines)
            .block(Block::default().borders(Borders::TOP).title("fusion loop")),
        fusion,
    );
    frame.render_widget(Paragraph::new("q, Esc or Ctrl-C quits"), footer);
}

#[cfg(test)]
mod tests {
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    use super::*;
    use crate::monitor::{Monitor, Settings};

    #[test]
    fn the_view_shows_waiting_and_every_expected_channel() {
        let prefix = format!("posebus_monitor_view_{}_", std::process::id());
        // SAFETY: the test sets the variable before any thread of its own reads it.
        unsafe { std::env::set_var(posebus_transport::PREFIX_ENV, &prefix) };
        let d = posebus_config::Deployment::embedded_default();
        let m = Monitor::new(&d, Settings::default(), 1).unwrap();
        let report = crate::report::build(&m, 2_000_000_001, Vec::new());
        let mut terminal = Terminal::new(TestBackend::new(140, 40)).unwrap();
        terminal.draw(|f| draw(f, &report, m.waiting())).unwrap();
        let text: String = terminal
            .backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect();
        assert!(text.contains("WAITING for the pipeline"), "{text}");
        for service in [
            "optical/frames",
            "us/frames",
            "fused/pointer",
            "engine/stats",
        ] {
            assert!(text.contains(service), "{service} missing");
        }
        drop(m);
        posebus_transport::remove_namespace_files(&prefix);
    }

    #[test]
    fn a_row_shows_rate_against_the_configured_one() {
        let d = posebus_config::Deployment::embedded_default();
        let e = crate::channel::expected_channels(&d);
        let optical = e
            .iter()
            .find(|e| e.service == "posebus/optical/frames")
            .unwrap();
        let mut c = crate::channel::Channel::new(
            &optical.service,
            optical.kind,
            Some(optical),
            0,
            1_000_000_000,
            100.0,
        );
        // Received over half a second (the first half of the samples in a burst, after a
        // stall), stamped over a second: the rate is counted over the stamps.
        c.first_ns = Some(500_000_000);
        c.last_ns = Some(1_000_000_000);
        c.stamp_span_ns = Some((0, 1_000_000_000));
        c.samples = 61;
        let r = crate::report::channel_report(&c, 0, 1_000_000_000);
        let cells = row_cells("posebus/optical/frames", &r);
        assert_eq!(cells[0], "optical/frames");
        assert_eq!(cells[2], "60.0/60");
    }

    #[test]
    fn a_bridges_import_is_expected_and_its_clock_shown() {
        let mut d = posebus_config::Deployment::embedded_default();
        d.bridge = Some(posebus_config::Bridge {
            enabled: true,
            name: "robot".into(),
            mode: posebus_config::BridgeMode::Peer,
            listen: vec![],
            connect: vec!["tcp/10.0.0.1:7447".into()],
            export: vec![],
            import: vec!["theatre".into()],
            clock_exchange_hz: 20.0,
        });
        let expected = crate::channel::expected_channels(&d);
        let clock = expected
            .iter()
            .find(|e| e.service == "posebus/remote/theatre/clock")
            .expect("the imported deployment's clock is expected");
        assert_eq!(clock.kind, crate::channel::ChannelKind::PeerClock);
        assert!(
            expected
                .iter()
                .any(|e| e.service == "posebus/health/bridge")
        );
        let summary = crate::channel::PeerClockSummary {
            peer: "theatre".into(),
            offset_ms: 250.5,
            offset_bound_ms: 0.3,
            offset_sigma_ms: 0.003,
            drift_ms_per_min: Some(2.02),
            drift_sigma_ms_per_min: Some(0.02),
            drift_bound_ms_per_min: Some(2.1),
            min_round_trip_ms: 0.2,
            exchanges: 280,
            lost_exchanges: 0,
            synchronized: true,
            peer_lost: false,
        };
        let line = peer_clock_line(&summary);
        assert!(
            line.contains("clock of theatre: synchronized, offset +250.500 ms (bound 0.300 ms"),
            "{line}"
        );
        assert!(line.contains("drift +2.020 ms/min (bound 2.100"), "{line}");
        let lost = peer_clock_line(&crate::channel::PeerClockSummary {
            peer_lost: true,
            ..summary
        });
        assert!(lost.contains("LOST"), "{lost}");
    }
}
