//! The supervisor's loop, and [`Watch`], its decision logic without I/O.
//!
//! Every millisecond: drain exod's state samples (buffer 256) and check each one; check the
//! deadline; manage the Stop request; publish the heartbeat when due (every
//! `heartbeat_period`, 10 ms by default). Policy:
//!
//! * **Envelope breach** (any [`Violation`](crate::envelope::Violation)) → latch, send `Stop`.
//! * **Missed deadline** (no sample for `deadline` after samples had been flowing) → send
//!   `Stop`; latch too if the last sample said torque may be on (mode `enabled` or `stopping`).
//!   A silent exod that was `disabled` or `fault` (e.g. `systemctl restart exod`) is only
//!   reported — and the heartbeat says unhealthy until its samples return.
//! * **Latched** → the heartbeat is unhealthy for good; `Stop` is re-sent every `stop_retry`
//!   until exod accepts it, and again whenever exod is seen `enabled` afterwards. The latch is
//!   never cleared by this process and nothing but `Stop` is ever sent (never `ResetFault`); with
//!   `latch_file` it is written to disk and a restarted supervisor starts latched.
//! * Before the first sample exod counts as not alive (heartbeat unhealthy); the first sample
//!   sends `READY=1` to systemd (a no-op outside systemd).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exo_client_common::clock::{monotonic_ns, realtime_ns, utc_rfc3339};
use exo_client_common::command::{CommandSender, InFlight};
use exo_client_common::connect::{retry, Bus};
use exo_client_common::format::{logger_status_line, mode_name, reply_text};
use exo_client_common::session::{Admission, SessionGate};
use exo_ipc_types::domain::{Domain, DomainError};
use exo_ipc_types::{Command, CommandKind, DaemonMode, StateSample, SupervisorHeartbeat};

use crate::config::SupervisorConfig;
use crate::envelope::{check, Envelope, LastReadings, Violation};

/// Origin written into the supervisor's commands.
pub const ORIGIN: &str = "exo-supervisor";
/// Subscriber buffer for exod's state (0.25 s at 1 kHz).
pub const STATE_BUFFER: usize = 256;

/// What [`Watch`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum Finding {
    /// The first sample ever: exod is connected.
    Connected,
    /// The sequence went back: exod restarted.
    Restarted {
        /// Last sequence of the previous session.
        after: u64,
    },
    /// Envelope violations in one sample.
    Breach {
        /// The sample's sequence.
        sequence: u64,
        /// What was violated.
        violations: Vec<Violation>,
    },
    /// No sample within the deadline.
    DeadlineMissed {
        /// Time since the last sample.
        silent: Duration,
        /// Whether torque may be on (last mode enabled/stopping/unknown): then it latched.
        torque_possible: bool,
    },
    /// Samples came back after a missed deadline.
    Resumed,
}

/// The supervisor's state and decisions, fed with samples and clock ticks.
#[derive(Debug, Clone)]
pub struct Watch {
    envelopes: Vec<Envelope>,
    deadline: Duration,
    prev: Option<StateSample>,
    readings: LastReadings,
    last_rx: Option<Instant>,
    silent: bool,
    latch: Option<String>,
}

impl Watch {
    /// A watch with `envelopes` and `deadline`, latched from the start if `latch` is given.
    pub fn new(envelopes: Vec<Envelope>, deadline: Duration, latch: Option<String>) -> Watch {
        Watch {
            envelopes,
            deadline,
            prev: None,
            readings: LastReadings::default(),
            last_rx: None,
            silent: false,
            latch,
        }
    }

    /// Feeds one sample received at `now`.
    pub fn on_sample(&mut self, s: &StateSample, now: Instant) -> Vec<Finding> {
        let mut out = Vec::new();
        match &self.prev {
            None => out.push(Finding::Connected),
            Some(p) if s.sequence <= p.sequence => out.push(Finding::Restarted { after: p.sequence }),
            Some(_) => {}
        }
        if self.silent {
            self.silent = false;
            out.push(Finding::Resumed);
        }
        let violations = check(&self.envelopes, &self.readings, s);
        self.readings.record(s);
        if !violations.is_empty() {
            if self.latch.is_none() {
                let more =
                    if violations.len() > 1 { format!(" (+{} more)", violations.len() - 1) } else { String::new() };
                self.latch = Some(format!("envelope breach at sequence {}: {}{more}", s.sequence, violations[0]));
            }
            out.push(Finding::Breach { sequence: s.sequence, violations });
        }
        self.prev = Some(*s);
        self.last_rx = Some(now);
        out
    }

    /// Checks the deadline at `now` (after draining the samples that arrived).
    pub fn on_tick(&mut self, now: Instant) -> Option<Finding> {
        let last_rx = self.last_rx?;
        let silent = now.saturating_duration_since(last_rx);
        if self.silent || silent <= self.deadline {
            return None;
        }
        self.silent = true;
        let mode = self.prev.as_ref().map(|p| DaemonMode::from_raw(p.mode));
        // In `fault` exod may still drive the knee (a stop-category-2 hold, transparency, a
        // fault's ramp): the torque it last commanded says so.
        let driving = self.prev.as_ref().is_some_and(|p| p.joints().iter().any(|j| j.torque_command != 0.0));
        let torque_possible = match mode {
            Some(Ok(DaemonMode::Disabled)) => false,
            Some(Ok(DaemonMode::Fault)) => driving,
            _ => true,
        };
        if torque_possible && self.latch.is_none() {
            self.latch = Some(format!(
                "state deadline missed: no sample from exod for {} ms (deadline {} ms) with mode {}",
                silent.as_millis(),
                self.deadline.as_millis(),
                self.prev.as_ref().map(|p| mode_name(p.mode)).unwrap_or_default()
            ));
        }
        Some(Finding::DeadlineMissed { silent, torque_possible })
    }

    /// The latched fault, if any.
    pub fn latch(&self) -> Option<&str> {
        self.latch.as_deref()
    }

    /// Whether exod's samples are arriving within the deadline.
    pub fn exod_alive(&self, now: Instant) -> bool {
        self.last_rx.is_some_and(|t| now.saturating_duration_since(t) <= self.deadline)
    }

    /// The heartbeat's `healthy`: nothing latched and exod alive.
    pub fn healthy(&self, now: Instant) -> bool {
        self.latch.is_none() && self.exod_alive(now)
    }

    /// The last sample's sequence (0 before the first).
    pub fn last_sequence(&self) -> u64 {
        self.prev.as_ref().map_or(0, |p| p.sequence)
    }

    /// The last sample's raw mode.
    pub fn last_mode(&self) -> Option<u8> {
        self.prev.as_ref().map(|p| p.mode)
    }
}

/// Reads a persisted latch: `Some(reason)` if the file exists.
pub fn read_latch(path: &Path) -> std::io::Result<Option<String>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(format!("latched by an earlier run ({}): {}", path.display(), text.trim()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    }
}

/// Writes the latch file atomically (temporary file, then rename).
pub fn write_latch(path: &Path, reason: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, format!("{} {reason}\n", utc_rfc3339(realtime_ns())))?;
    std::fs::rename(&tmp, path)
}

fn notify_status(status: &str) {
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(status)]);
}

/// Why `run` could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The latch file exists but cannot be read.
    #[error("cannot read the latch file {path}: {source}")]
    LatchFile {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// This user may not open exod's iceoryx2 domain.
    #[error(transparent)]
    Access(DomainError),
}

/// Log lines of one kind at most once per interval, counting the ones left out.
struct Throttle {
    last: Option<Instant>,
    every: Duration,
    suppressed: u64,
}

impl Throttle {
    fn new(every: Duration) -> Throttle {
        Throttle { last: None, every, suppressed: 0 }
    }

    /// `Some(suffix)` if a line may be logged now (the suffix tells how many were left out).
    fn ready(&mut self) -> Option<String> {
        if self.last.is_none_or(|t| t.elapsed() >= self.every) {
            self.last = Some(Instant::now());
            let suffix = match std::mem::take(&mut self.suppressed) {
                0 => String::new(),
                n => format!(" ({n} similar lines left out)"),
            };
            Some(suffix)
        } else {
            self.suppressed += 1;
            None
        }
    }
}

/// Runs the supervisor on `domain`'s exod until `stop` is set.
pub fn run(cfg: &SupervisorConfig, domain: &Domain, stop: &AtomicBool) -> Result<(), RunError> {
    let ns = domain.ns();
    let who = ORIGIN;
    let latch = match &cfg.latch_file {
        Some(p) => read_latch(p).map_err(|source| RunError::LatchFile { path: p.display().to_string(), source })?,
        None => None,
    };
    if let Some(l) = &latch {
        tracing::warn!("starting LATCHED: {l}");
    }
    let give_up = || stop.load(Ordering::SeqCst);
    let every = Duration::from_millis(500);
    // The wrong user is refused at once, not retried: it would never work.
    if let Err(e @ DomainError::WrongUser { .. }) = domain.check_iceoryx2_access() {
        return Err(RunError::Access(e));
    }
    let Some(bus) = retry("create iceoryx2 node", every, &give_up, || Bus::new(who, domain)) else {
        return Ok(());
    };
    let Some(states) = retry("open state subscriber", every, &give_up, || bus.state_subscriber(STATE_BUFFER)) else {
        return Ok(());
    };
    let Some(heartbeats) = retry("open heartbeat publisher", every, &give_up, || bus.heartbeat_publisher()) else {
        return Ok(());
    };
    let mut sender = CommandSender::new(domain, ORIGIN);
    let mut gate = SessionGate::new(domain);
    let mut foreign_log = Throttle::new(Duration::from_secs(10));
    let Some((logger, _)) = retry("open logger-status subscriber", every, &give_up, || bus.logger_status_subscriber())
    else {
        return Ok(());
    };
    let mut logger_notice: Option<String> = None;
    tracing::info!(
        "watching {} (deadline {} ms, heartbeat every {} ms, config {})",
        ns.full_name("state"),
        cfg.deadline.as_millis(),
        cfg.heartbeat_period.as_millis(),
        cfg.source
    );

    let mut watch = Watch::new(cfg.envelopes.clone(), cfg.deadline, latch);
    let mut hb = SupervisorHeartbeat::new();
    let mut next_hb = Instant::now();
    let mut inflight: Option<InFlight> = None;
    let mut last_attempt: Option<Instant> = None;
    let mut stop_accepted_at: Option<Instant> = None;
    let mut one_shot_stop = false;
    let mut ready_sent = false;
    let mut last_status = String::new();
    let mut receive_log = Throttle::new(Duration::from_secs(10));
    let mut stop_log = Throttle::new(Duration::from_secs(10));
    let mut breach_log = Throttle::new(Duration::from_secs(1));
    let stop_timeout = cfg.stop_retry.max(Duration::from_millis(500));

    while !stop.load(Ordering::SeqCst) {
        let was_latched = watch.latch().is_some();
        loop {
            let sample = match states.receive() {
                Ok(Some(s)) => *s,
                Ok(None) => break,
                Err(e) => {
                    if let Some(more) = receive_log.ready() {
                        tracing::warn!("receiving state failed: {e:?}{more}");
                    }
                    break;
                }
            };
            match gate.admit(sample.session) {
                Admission::Foreign => {
                    // Not from the exod holding the lock: never judged, never counted as alive.
                    if let Some(more) = foreign_log.ready() {
                        tracing::warn!(
                            "IGNORING samples of session {:016x}: not the exod holding {}{more}",
                            sample.session,
                            domain.lock_path().display()
                        );
                    }
                    continue;
                }
                Admission::NewSession => tracing::info!("watching exod session {:016x}", sample.session),
                Admission::Admitted => {}
            }
            let now = Instant::now();
            for f in watch.on_sample(&sample, now) {
                match f {
                    Finding::Connected => {
                        tracing::info!(
                            "exod connected (sequence {}, mode {})",
                            sample.sequence,
                            mode_name(sample.mode)
                        );
                        if !ready_sent {
                            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
                            ready_sent = true;
                        }
                    }
                    Finding::Restarted { after } => {
                        tracing::warn!("exod restarted (sequence {after} → {})", sample.sequence)
                    }
                    Finding::Resumed => tracing::info!("exod's samples are back (sequence {})", sample.sequence),
                    Finding::Breach { sequence, violations } => {
                        if let Some(more) = breach_log.ready() {
                            let all: Vec<String> = violations.iter().map(ToString::to_string).collect();
                            tracing::error!("BREACH at sequence {sequence}: {}{more}", all.join("; "));
                        }
                    }
                    Finding::DeadlineMissed { .. } => {}
                }
            }
            if watch.latch().is_some()
                && sample.mode == DaemonMode::Enabled.to_raw()
                && stop_accepted_at.is_some_and(|t| t.elapsed() >= cfg.stop_retry)
            {
                tracing::warn!("exod is enabled again while the supervisor is latched: stopping it again");
                stop_accepted_at = None;
            }
        }
        let now = Instant::now();
        if let Some(Finding::DeadlineMissed { silent, torque_possible }) = watch.on_tick(now) {
            tracing::error!(
                "DEADLINE MISSED: no state sample for {} ms (deadline {} ms){}",
                silent.as_millis(),
                cfg.deadline.as_millis(),
                if torque_possible { "; latching" } else { "; exod was not driving torque, not latching" }
            );
            one_shot_stop = true;
        }
        if !was_latched {
            if let Some(reason) = watch.latch() {
                tracing::error!("LATCHED: {reason}; sending Stop");
                stop_accepted_at = None;
                last_attempt = None;
                if let Some(p) = &cfg.latch_file {
                    if let Err(e) = write_latch(p, reason) {
                        tracing::error!("cannot write the latch file {}: {e}", p.display());
                    }
                }
            }
        }

        // The Stop request.
        if let Some(f) = &mut inflight {
            match sender.poll(f) {
                Ok(Some(reply)) => {
                    tracing::info!("Stop (request {:#x}): {}", f.request_id(), reply_text(&reply));
                    if reply.is_accepted() && watch.latch().is_some() {
                        stop_accepted_at = Some(Instant::now());
                    }
                    inflight = None;
                }
                Ok(None) if f.elapsed() >= stop_timeout => {
                    if let Some(more) = stop_log.ready() {
                        tracing::warn!("Stop: {}{more}", sender.timeout_error(f, stop_timeout));
                    }
                    inflight = None;
                }
                Ok(None) => {}
                Err(e) => {
                    if let Some(more) = stop_log.ready() {
                        tracing::warn!("Stop: {e}{more}");
                    }
                    inflight = None;
                }
            }
        }
        let want_stop = (watch.latch().is_some() && stop_accepted_at.is_none()) || one_shot_stop;
        if inflight.is_none() && want_stop && last_attempt.is_none_or(|t| t.elapsed() >= cfg.stop_retry) {
            one_shot_stop = false;
            last_attempt = Some(Instant::now());
            match sender.start(Command::new(CommandKind::Stop)) {
                Ok(f) => inflight = Some(f),
                Err(e) => {
                    if let Some(more) = stop_log.ready() {
                        tracing::error!("cannot send Stop: {e}{more}");
                    }
                }
            }
        }

        // The black box: a notice, not a reason to stop (the log is not a safety function).
        while let Ok(Some(l)) = logger.receive() {
            match (&logger_notice, l.is_healthy()) {
                (None, false) => {
                    tracing::warn!("NOTICE: {}; exod keeps driving without a black box", logger_status_line(&l))
                }
                (Some(_), true) => {
                    tracing::info!("exo-logger records again ({} samples dropped in all)", l.samples_dropped)
                }
                _ => {}
            }
            logger_notice = (!l.is_healthy()).then(|| format!("logger DEGRADED: {}", l.reason_lossy()));
        }

        // The heartbeat.
        let now = Instant::now();
        if now >= next_hb {
            hb.sequence += 1;
            hb.monotonic_ns = monotonic_ns();
            hb.set_healthy(watch.healthy(now));
            hb.last_seen_exod_sequence = watch.last_sequence();
            let _ = heartbeats.send_copy(hb);
            next_hb += cfg.heartbeat_period;
            if next_hb < now {
                next_hb = now + cfg.heartbeat_period;
            }
            let mut status = match watch.latch() {
                Some(l) => format!("LATCHED: {l}"),
                None if watch.exod_alive(now) => "healthy".to_owned(),
                None => "waiting for exod's state".to_owned(),
            };
            if let Some(notice) = &logger_notice {
                status = format!("{status}; {notice}");
            }
            if status != last_status {
                notify_status(&status);
                last_status = status;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    tracing::info!("stopping (heartbeat ends; exod treats that as a missing supervisor)");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env() -> Vec<Envelope> {
        vec![Envelope {
            q_min: -0.2,
            q_max: 2.0,
            max_velocity: 3.5,
            max_motor_torque: 15.0,
            stiffness: 100.0,
            max_interaction_torque: 15.0,
            max_deflection: 0.2,
        }]
    }

    fn sample(seq: u64, q: f64, mode: DaemonMode) -> StateSample {
        let mut s = StateSample::new();
        s.sequence = seq;
        s.monotonic_ns = seq * 1_000_000;
        s.joint_count = 1;
        s.set_mode(mode);
        s.joints[0].q = q;
        s.joints[0].theta = q;
        s
    }

    #[test]
    fn healthy_only_with_fresh_samples_and_no_latch() {
        let t0 = Instant::now();
        let mut w = Watch::new(env(), Duration::from_millis(50), None);
        assert!(!w.healthy(t0), "exod not seen yet");
        assert_eq!(w.on_sample(&sample(1, 0.3, DaemonMode::Enabled), t0), vec![Finding::Connected]);
        assert!(w.healthy(t0 + Duration::from_millis(10)));
        assert_eq!(w.last_sequence(), 1);
        assert!(!w.healthy(t0 + Duration::from_millis(60)), "stale");
    }

    #[test]
    fn a_breach_latches_for_good() {
        let t0 = Instant::now();
        let mut w = Watch::new(env(), Duration::from_millis(50), None);
        w.on_sample(&sample(1, 0.3, DaemonMode::Enabled), t0);
        let f = w.on_sample(&sample(2, 2.5 * 0.001 + 0.3, DaemonMode::Enabled), t0);
        assert!(f.is_empty(), "2.5 rad/s is fine: {f:?}");
        let f = w.on_sample(&sample(3, 2.1, DaemonMode::Enabled), t0);
        assert!(matches!(&f[..], [Finding::Breach { sequence: 3, violations }] if violations.len() == 2), "{f:?}");
        assert!(w.latch().unwrap().contains("range of motion"), "{:?}", w.latch());
        // Good samples afterwards do not clear it.
        w.on_sample(&sample(4, 2.1, DaemonMode::Disabled), t0);
        w.on_sample(&sample(5, 0.3, DaemonMode::Disabled), t0);
        w.on_sample(&sample(6, 0.3, DaemonMode::Disabled), t0);
        assert!(w.latch().unwrap().contains("sequence 3"), "the first reason is kept");
        assert!(!w.healthy(t0));
    }

    #[test]
    fn a_missed_deadline_latches_only_if_torque_may_be_on() {
        let t0 = Instant::now();
        let mut w = Watch::new(env(), Duration::from_millis(50), None);
        assert_eq!(w.on_tick(t0 + Duration::from_secs(9)), None, "no deadline before exod was seen");
        w.on_sample(&sample(1, 0.3, DaemonMode::Disabled), t0);
        assert_eq!(w.on_tick(t0 + Duration::from_millis(40)), None);
        let f = w.on_tick(t0 + Duration::from_millis(80)).unwrap();
        assert!(matches!(f, Finding::DeadlineMissed { torque_possible: false, .. }));
        assert!(w.latch().is_none());
        assert_eq!(w.on_tick(t0 + Duration::from_millis(90)), None, "reported once");
        let f = w.on_sample(&sample(1, 0.3, DaemonMode::Enabled), t0 + Duration::from_millis(100));
        assert_eq!(f, vec![Finding::Restarted { after: 1 }, Finding::Resumed]);
        assert!(w.healthy(t0 + Duration::from_millis(100)));

        let f = w.on_tick(t0 + Duration::from_millis(200)).unwrap();
        assert!(matches!(f, Finding::DeadlineMissed { torque_possible: true, .. }));
        assert!(w.latch().unwrap().contains("deadline missed"), "{:?}", w.latch());

        // A fault that still drives the knee (exod's stop-category-2 hold) may have torque on.
        for (torque, possible) in [(0.0, false), (2.5, true)] {
            let mut w = Watch::new(env(), Duration::from_millis(50), None);
            let mut s = sample(1, 0.3, DaemonMode::Fault);
            s.joints[0].torque_command = torque;
            w.on_sample(&s, t0);
            let f = w.on_tick(t0 + Duration::from_millis(80)).unwrap();
            assert!(
                matches!(f, Finding::DeadlineMissed { torque_possible, .. } if torque_possible == possible),
                "{torque}"
            );
            assert_eq!(w.latch().is_some(), possible);
        }
    }

    #[test]
    fn a_persisted_latch_is_there_from_the_start_and_survives_a_write_read_cycle() {
        let dir = std::env::temp_dir().join(format!("exo-supervisor-latch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("latch");
        let _ = std::fs::remove_file(&path);
        assert_eq!(read_latch(&path).unwrap(), None);
        write_latch(&path, "envelope breach").unwrap();
        let l = read_latch(&path).unwrap().unwrap();
        assert!(l.contains("envelope breach") && l.contains("earlier run"), "{l}");
        let w = Watch::new(env(), Duration::from_millis(50), Some(l));
        assert!(!w.healthy(Instant::now()));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
