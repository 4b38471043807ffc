//! The monitor's state and key handling, without a terminal.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use exo_client_common::format::event_line;
use exo_ipc_types::{Command, CommandKind, Controller, Event, LoggerStatus, StateSample, ALL_JOINTS, MAX_JOINTS};

/// Length of the plotted history, s.
pub const WINDOW_S: f64 = 10.0;
/// One plotted point per this many seconds of exod time (100 Hz: the rate exod streams state
/// to a watcher).
pub const DECIMATE_S: f64 = WATCH_PERIOD_NS as f64 * 1e-9;
const WATCH_PERIOD_NS: u64 = exo_ipc_types::control::WATCH_PERIOD_MS * 1_000_000;
/// exod counts as not running when no sample came for this long.
pub const STALE_AFTER: Duration = Duration::from_secs(1);
/// Events kept for display.
pub const MAX_EVENTS: usize = 50;

/// The plotted values of one joint at one instant (SI).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct JointPoint {
    /// Joint angle, rad.
    pub q: f64,
    /// Reference, rad.
    pub q_r: f64,
    /// Tracking error e1, rad.
    pub e1: f64,
    /// Torque command, N·m.
    pub torque: f64,
    /// Unmatched disturbance estimate ẑ0.
    pub z0_hat: f64,
    /// Matched disturbance estimate η̂0.
    pub eta0_hat: f64,
}

/// One plotted instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// exod time, s (monotonic).
    pub t: f64,
    /// Meaningful joints.
    pub joint_count: usize,
    /// Per joint.
    pub joints: [JointPoint; MAX_JOINTS],
}

/// What a key press asks the loop to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Nothing (or only the display changed).
    None,
    /// Leave.
    Quit,
    /// Send this command; the label is shown with its reply.
    Send(Box<Command>, String),
}

/// A key, as far as the monitor cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Key {
    /// A character key.
    Char(char),
    /// Arrow left.
    Left,
    /// Arrow right.
    Right,
    /// Arrow up.
    Up,
    /// Arrow down.
    Down,
    /// Escape.
    Esc,
    /// Ctrl-C.
    CtrlC,
}

/// Everything the screen shows.
#[derive(Debug, Clone)]
pub struct App {
    /// Whether control keys (e/d/1/2/3/4) are allowed.
    pub control: bool,
    /// The namespace prefix shown in the title.
    pub prefix: String,
    /// The newest sample.
    pub latest: Option<StateSample>,
    /// When it arrived.
    pub last_rx: Option<Instant>,
    /// Plotted history, oldest first.
    pub history: VecDeque<Point>,
    /// Selected joint.
    pub selected: usize,
    /// Recent events as text, newest last.
    pub events: VecDeque<String>,
    /// The status-line message and when it was set.
    pub message: Option<(String, Instant)>,
    /// Gaps in the watched stream: a sample more than two watch periods after the one before
    /// (exod streams every `WATCH_PERIOD_MS`, so consecutive sequences are that many apart).
    pub gaps: u64,
    /// exod restarts seen.
    pub restarts: u64,
    /// exo-logger's latest status, if one came.
    pub logger: Option<LoggerStatus>,
}

impl App {
    /// An empty monitor.
    pub fn new(control: bool, prefix: &str) -> App {
        App {
            control,
            prefix: prefix.to_owned(),
            latest: None,
            last_rx: None,
            history: VecDeque::new(),
            selected: 0,
            events: VecDeque::new(),
            message: None,
            gaps: 0,
            restarts: 0,
            logger: None,
        }
    }

    /// Whether samples are arriving.
    pub fn exod_running(&self, now: Instant) -> bool {
        self.last_rx.is_some_and(|t| now.saturating_duration_since(t) <= STALE_AFTER)
    }

    /// Number of joints in the latest sample.
    pub fn joint_count(&self) -> usize {
        self.latest.as_ref().map_or(0, |s| s.joints().len())
    }

    /// Feeds a sample received at `now`.
    pub fn on_sample(&mut self, s: &StateSample, now: Instant) {
        if let Some(prev) = &self.latest {
            if s.sequence <= prev.sequence {
                self.restarts += 1;
                self.push_event(format!("exod restarted (sequence {} → {})", prev.sequence, s.sequence));
            } else if s.monotonic_ns.saturating_sub(prev.monotonic_ns) > 2 * WATCH_PERIOD_NS {
                self.gaps += 1;
            }
        }
        let t = s.monotonic_ns as f64 * 1e-9;
        if self.history.back().is_some_and(|p| t < p.t) {
            self.history.clear(); // a clock that went back: start over
        }
        // 1 µs of slack: the difference of two f64 times in s is not exact, and the watched
        // stream's samples are exactly DECIMATE_S apart.
        if self.history.back().is_none_or(|p| t - p.t >= DECIMATE_S - 1e-6) {
            let mut joints = [JointPoint::default(); MAX_JOINTS];
            for (i, j) in s.joints().iter().enumerate() {
                joints[i] = JointPoint {
                    q: j.q,
                    q_r: j.q_r[0],
                    e1: j.e1,
                    torque: j.torque_command,
                    z0_hat: j.z0_hat,
                    eta0_hat: j.eta0_hat,
                };
            }
            self.history.push_back(Point { t, joint_count: s.joints().len(), joints });
        }
        while self.history.front().is_some_and(|p| t - p.t > WINDOW_S) {
            self.history.pop_front();
        }
        self.latest = Some(*s);
        self.last_rx = Some(now);
        let n = self.joint_count();
        if n > 0 && self.selected >= n {
            self.selected = n - 1;
        }
    }

    /// Feeds exo-logger's status.
    pub fn on_logger_status(&mut self, l: &LoggerStatus) {
        self.logger = Some(*l);
    }

    /// Feeds an event.
    pub fn on_event(&mut self, e: &Event) {
        self.push_event(event_line(e));
    }

    fn push_event(&mut self, line: String) {
        self.events.push_back(line);
        while self.events.len() > MAX_EVENTS {
            self.events.pop_front();
        }
    }

    /// Sets the status-line message.
    pub fn set_message(&mut self, text: impl Into<String>, now: Instant) {
        self.message = Some((text.into(), now));
    }

    /// Handles a key press.
    pub fn on_key(&mut self, key: Key, now: Instant) -> Action {
        let joint = u8::try_from(self.selected).unwrap_or(0);
        let control = |app: &mut App, cmd: Command, label: String| {
            if app.control {
                Action::Send(Box::new(cmd), label)
            } else {
                app.set_message(
                    "read-only: start exo-monitor with --control for e/d/1/2/3/4 (s = stop always works)",
                    now,
                );
                Action::None
            }
        };
        match key {
            Key::Char('q') | Key::Esc | Key::CtrlC => Action::Quit,
            Key::Char('s') | Key::Char('S') => {
                Action::Send(Box::new(Command::new(CommandKind::Stop).with_joint(ALL_JOINTS)), "stop".into())
            }
            Key::Char('e') => control(self, Command::new(CommandKind::Enable).with_joint(ALL_JOINTS), "enable".into()),
            Key::Char('d') => {
                control(self, Command::new(CommandKind::Disable).with_joint(ALL_JOINTS), "disable".into())
            }
            Key::Char(c @ ('1' | '2' | '3' | '4')) => {
                let controller = match c {
                    '1' => Controller::Pd,
                    '2' => Controller::Smc,
                    '3' => Controller::Sosmcc,
                    _ => Controller::SmcBl,
                };
                let cmd = Command::new(CommandKind::SetController).with_joint(joint).with_controller(controller);
                control(self, cmd, format!("joint {joint} → {}", controller.name()))
            }
            Key::Left | Key::Up => {
                self.selected = self.selected.saturating_sub(1);
                Action::None
            }
            Key::Right | Key::Down => {
                if self.selected + 1 < self.joint_count() {
                    self.selected += 1;
                }
                Action::None
            }
            Key::Char(_) => Action::None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, joints: u8) -> StateSample {
        let mut s = StateSample::new();
        s.sequence = seq;
        s.monotonic_ns = 1_000_000_000 + seq * 1_000_000;
        s.joint_count = joints;
        s
    }

    #[test]
    fn history_is_decimated_and_bounded_to_the_window() {
        let mut app = App::new(false, "exo");
        let now = Instant::now();
        // The watched stream: every 10th cycle.
        for seq in (10..=20_000).step_by(10) {
            app.on_sample(&sample(seq, 1), now);
        }
        let span = app.history.back().unwrap().t - app.history.front().unwrap().t;
        assert!(span <= WINDOW_S + 1e-9 && span > WINDOW_S - 2.0 * DECIMATE_S, "{span}");
        assert!(app.history.len() <= (WINDOW_S / DECIMATE_S) as usize + 1);
        assert_eq!(app.gaps, 0);
        app.on_sample(&sample(20_050, 1), now);
        assert_eq!(app.gaps, 1, "four watched samples missing");
        app.on_sample(&sample(1, 1), now);
        assert_eq!(app.restarts, 1);
    }

    #[test]
    fn stop_always_works_control_keys_need_control() {
        let now = Instant::now();
        let mut ro = App::new(false, "exo");
        assert!(matches!(ro.on_key(Key::Char('s'), now), Action::Send(c, _) if c.kind() == Ok(CommandKind::Stop)));
        assert_eq!(ro.on_key(Key::Char('e'), now), Action::None);
        assert!(ro.message.as_ref().unwrap().0.contains("--control"));
        assert_eq!(ro.on_key(Key::Char('3'), now), Action::None);
        assert_eq!(ro.on_key(Key::Char('q'), now), Action::Quit);

        let mut rw = App::new(true, "exo");
        rw.on_sample(&sample(1, 2), now);
        rw.on_key(Key::Right, now);
        assert_eq!(rw.selected, 1);
        rw.on_key(Key::Right, now);
        assert_eq!(rw.selected, 1, "no joint 2");
        match rw.on_key(Key::Char('1'), now) {
            Action::Send(c, label) => {
                assert_eq!(
                    (c.kind(), c.joint, c.controller()),
                    (Ok(CommandKind::SetController), 1, Ok(Controller::Pd))
                );
                assert!(label.contains("pd"));
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(rw.on_key(Key::Char('e'), now), Action::Send(c, _) if c.kind() == Ok(CommandKind::Enable)));
        assert!(matches!(rw.on_key(Key::Char('d'), now), Action::Send(c, _) if c.kind() == Ok(CommandKind::Disable)));
        rw.on_key(Key::Left, now);
        assert_eq!(rw.selected, 0);
    }

    #[test]
    fn running_means_a_sample_within_a_second() {
        let t0 = Instant::now();
        let mut app = App::new(false, "exo");
        assert!(!app.exod_running(t0));
        app.on_sample(&sample(1, 1), t0);
        assert!(app.exod_running(t0 + Duration::from_millis(500)));
        assert!(!app.exod_running(t0 + Duration::from_millis(1500)));
    }
}
