//! Drawing the monitor with ratatui (degrees for angles, SI otherwise).

use std::time::{Duration, Instant};

use exo_client_common::format::{controller_label, fault_text, fmt_ns, joint_mode_name, mode_name, supervisor_text};
use exo_ipc_types::{DaemonMode, SupervisorStatus};
use ratatui::layout::{Alignment, Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Chart, Dataset, GraphType, LegendPosition, Paragraph, Wrap};
use ratatui::Frame;

use crate::app::{App, JointPoint, WINDOW_S};

/// How long a status-line message stays.
const MESSAGE_FOR: Duration = Duration::from_secs(8);

/// The text of the not-running banner.
pub const NOT_RUNNING: &str = "exod is not running — waiting…";

/// Draws the whole screen.
pub fn render(frame: &mut Frame, app: &App, now: Instant) {
    let [header, charts, values, events, footer] = Layout::vertical([
        Constraint::Length(3),
        Constraint::Min(8),
        Constraint::Length(4),
        Constraint::Length(5),
        Constraint::Length(1),
    ])
    .areas(frame.area());
    render_header(frame, header, app, now);
    if app.latest.is_none() {
        render_waiting(frame, charts, app);
    } else {
        render_charts(frame, charts, app);
    }
    render_values(frame, values, app);
    render_events(frame, events, app);
    render_footer(frame, footer, app, now);
}

fn render_header(frame: &mut Frame, area: Rect, app: &App, now: Instant) {
    let bold = Style::new().add_modifier(Modifier::BOLD);
    let mut spans = Vec::new();
    if !app.exod_running(now) {
        spans.push(Span::styled(NOT_RUNNING, Style::new().fg(Color::Yellow).add_modifier(Modifier::BOLD)));
        if let Some(t) = app.last_rx {
            spans
                .push(Span::raw(format!(" (last sample {:.1} s ago)", now.saturating_duration_since(t).as_secs_f64())));
        }
    } else if let Some(s) = &app.latest {
        let mode_style = match s.mode() {
            Ok(DaemonMode::Enabled) => Style::new().fg(Color::Green),
            Ok(DaemonMode::Fault) => Style::new().fg(Color::Red),
            Ok(DaemonMode::Stopping) => Style::new().fg(Color::Yellow),
            _ => Style::new(),
        }
        .add_modifier(Modifier::BOLD);
        spans.push(Span::raw("mode "));
        spans.push(Span::styled(mode_name(s.mode).to_uppercase(), mode_style));
        if let Some(j) = s.joints().get(app.selected) {
            spans.push(Span::raw("  controller "));
            spans.push(Span::styled(controller_label(j.controller), bold));
            spans.push(Span::raw(format!(
                "  joint {}/{} ({})",
                app.selected,
                s.joints().len(),
                joint_mode_name(j.mode)
            )));
            if j.is_trajectory_active() {
                spans.push(Span::raw(" trajectory"));
            }
        }
        spans.push(Span::raw("  faults "));
        let faults = fault_text(s.fault_bits);
        let fault_style =
            if s.fault_bits == 0 { Style::new() } else { Style::new().fg(Color::Red).add_modifier(Modifier::BOLD) };
        spans.push(Span::styled(faults, fault_style));
        spans.push(Span::raw("  supervisor "));
        let supervisor_style = match s.supervisor() {
            Ok(SupervisorStatus::Fresh | SupervisorStatus::Absent) => Style::new(),
            _ => Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
        };
        spans.push(Span::styled(supervisor_text(s), supervisor_style));
        if s.is_no_rt() {
            spans
                .push(Span::styled("  no_rt: NOT REAL-TIME", Style::new().fg(Color::Red).add_modifier(Modifier::BOLD)));
        }
    }
    if let Some(l) = app.logger.as_ref().filter(|l| !l.is_healthy()) {
        spans.push(Span::styled(
            format!("  LOGGER DEGRADED: {} samples dropped ({})", l.samples_dropped, l.reason_lossy()),
            Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
        ));
    }
    let title = format!(" exo-monitor — {} {}", app.prefix, if app.control { "[control] " } else { "[read-only] " });
    let p = Paragraph::new(Line::from(spans)).block(Block::default().borders(Borders::ALL).title(title));
    frame.render_widget(p, area);
}

fn render_waiting(frame: &mut Frame, area: Rect, app: &App) {
    let text = vec![
        Line::from(""),
        Line::from(Span::styled(NOT_RUNNING, Style::new().fg(Color::Yellow).add_modifier(Modifier::BOLD))),
        Line::from(""),
        Line::from(format!(
            "no state sample on {}/state yet; the monitor connects as soon as exod publishes",
            app.prefix
        )),
    ];
    let p = Paragraph::new(text).alignment(Alignment::Center).block(Block::default().borders(Borders::ALL));
    frame.render_widget(p, area);
}

fn series(app: &App, f: impl Fn(&JointPoint) -> f64) -> Vec<(f64, f64)> {
    let t_end = app.history.back().map_or(0.0, |p| p.t);
    app.history
        .iter()
        .filter(|p| app.selected < p.joint_count)
        .map(|p| (p.t - t_end, f(&p.joints[app.selected])))
        .filter(|(_, y)| y.is_finite())
        .collect()
}

fn bounds(data: &[&[(f64, f64)]]) -> [f64; 2] {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for d in data {
        for &(_, y) in d.iter() {
            lo = lo.min(y);
            hi = hi.max(y);
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        return [-1.0, 1.0];
    }
    let span = (hi - lo).max(1e-6);
    let pad = span * 0.1;
    if hi - lo < 1e-6 {
        return [lo - 1.0, hi + 1.0];
    }
    [lo - pad, hi + pad]
}

/// One plotted line: name, colour, points.
type Series<'a> = (&'a str, Color, &'a [(f64, f64)]);

fn chart<'a>(title: &'a str, unit: &'a str, sets: Vec<Series<'a>>) -> Chart<'a> {
    let all: Vec<&[(f64, f64)]> = sets.iter().map(|s| s.2).collect();
    let [lo, hi] = bounds(&all);
    let datasets = sets
        .into_iter()
        .map(|(name, color, data)| {
            Dataset::default()
                .name(name)
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::new().fg(color))
                .data(data)
        })
        .collect();
    Chart::new(datasets)
        .block(Block::default().borders(Borders::ALL).title(format!(" {title} [{unit}] ")))
        .x_axis(Axis::default().bounds([-WINDOW_S, 0.0]).labels(vec![Line::from("-10 s"), Line::from("now")]))
        .y_axis(
            Axis::default()
                .bounds([lo, hi])
                .labels(vec![Line::from(format!("{lo:.2}")), Line::from(format!("{hi:.2}"))]),
        )
        .legend_position(Some(LegendPosition::TopRight))
        .hidden_legend_constraints((Constraint::Ratio(1, 2), Constraint::Ratio(1, 2)))
}

fn render_charts(frame: &mut Frame, area: Rect, app: &App) {
    let [top, bottom] = Layout::vertical([Constraint::Percentage(55), Constraint::Percentage(45)]).areas(area);
    let [error_area, torque_area, dist_area] =
        Layout::horizontal([Constraint::Ratio(1, 3), Constraint::Ratio(1, 3), Constraint::Ratio(1, 3)]).areas(bottom);
    let q = series(app, |p| p.q.to_degrees());
    let q_r = series(app, |p| p.q_r.to_degrees());
    let e = series(app, |p| p.e1.to_degrees());
    let tau = series(app, |p| p.torque);
    let z0 = series(app, |p| p.z0_hat);
    let eta0 = series(app, |p| p.eta0_hat);
    frame.render_widget(
        chart("q and q_r", "deg", vec![("q", Color::Cyan, q.as_slice()), ("q_r", Color::Yellow, q_r.as_slice())]),
        top,
    );
    frame.render_widget(chart("error e1", "deg", vec![("e1", Color::Red, e.as_slice())]), error_area);
    frame.render_widget(chart("torque", "N·m", vec![("τ", Color::Green, tau.as_slice())]), torque_area);
    frame.render_widget(
        chart(
            "disturbance estimates",
            "rad/s²",
            vec![("z0_hat", Color::Magenta, z0.as_slice()), ("eta0_hat", Color::Blue, eta0.as_slice())],
        ),
        dist_area,
    );
}

fn render_values(frame: &mut Frame, area: Rect, app: &App) {
    let mut lines = Vec::new();
    if let Some(s) = &app.latest {
        if let Some(j) = s.joints().get(app.selected) {
            lines.push(Line::from(format!(
                "q {:.2}°  q_r {:.2}°  e1 {:.3}°  τ {:.3} N·m  θ−q {:.3}°  z0_hat {:.4}  eta0_hat {:.4}  s {:.4}{}{}",
                j.q.to_degrees(),
                j.q_r[0].to_degrees(),
                j.e1.to_degrees(),
                j.torque_command,
                (j.theta - j.q).to_degrees(),
                j.z0_hat,
                j.eta0_hat,
                j.s,
                if j.is_saturated() { "  SATURATED" } else { "" },
                if j.is_non_finite() { "  NON-FINITE" } else { "" },
            )));
        }
        let t = &s.timing;
        let overrun_style = if t.overruns > 0 { Style::new().fg(Color::Yellow) } else { Style::new() };
        lines.push(Line::from(vec![
            Span::raw(format!(
                "cycles {}  wake latency p99.9 {}  max {}  compute p99.9 {}  ",
                t.cycles,
                fmt_ns(t.wake_latency_ns.p999),
                fmt_ns(t.wake_latency_ns.max),
                fmt_ns(t.compute_ns.p999)
            )),
            Span::styled(format!("overruns {} (consecutive {})", t.overruns, t.consecutive_overruns), overrun_style),
            Span::raw(format!("  seq {}  gaps {}  restarts {}", s.sequence, app.gaps, app.restarts)),
        ]));
    }
    let p = Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" values / loop timing "));
    frame.render_widget(p, area);
}

fn render_events(frame: &mut Frame, area: Rect, app: &App) {
    let rows = usize::from(area.height.saturating_sub(2));
    let lines: Vec<Line> = app.events.iter().rev().take(rows).rev().map(|e| Line::from(e.as_str())).collect();
    let p =
        Paragraph::new(lines).wrap(Wrap { trim: true }).block(Block::default().borders(Borders::ALL).title(" events "));
    frame.render_widget(p, area);
}

fn render_footer(frame: &mut Frame, area: Rect, app: &App, now: Instant) {
    let keys = if app.control {
        "s stop  e enable  d disable  1 PD  2 SMC  3 SOSMCC  ←/→ joint  q quit"
    } else {
        "s stop  ←/→ joint  q quit  (read-only: --control for e/d/1/2/3)"
    };
    let mut spans = vec![Span::styled(keys, Style::new().add_modifier(Modifier::REVERSED))];
    if let Some((msg, at)) = &app.message {
        if now.saturating_duration_since(*at) <= MESSAGE_FOR {
            spans.push(Span::raw("  "));
            spans.push(Span::styled(msg.clone(), Style::new().add_modifier(Modifier::BOLD)));
        }
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}
