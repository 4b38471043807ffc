//! What exod makes of the supervisor's heartbeat (docs/safety.md, "The supervisor gates
//! motion"). Runs on the bus thread, owns no port and no clock: it is fed heartbeats, exod's
//! latest state sequence and the monotonic time, and answers three questions: the status to
//! publish ([`SupervisorStatus`]), whether a command that starts motion is refused, and whether
//! the supervisor was lost while the drive is driven.
//!
//! A heartbeat is *fresh* only if it is of this protocol, healthy, stamped (its `monotonic_ns`,
//! CLOCK_MONOTONIC of the same host) at most `ipc.supervisor_timeout_s` ago and not in exod's
//! future, and its `last_seen_exod_sequence` is not ahead of exod's latest sample (it watched
//! another exod session) nor behind it by more than the cycles of `ipc.supervisor_timeout_s`. A
//! heartbeat that fails any of this replaces a fresh one: motion needs a fresh one.
//!
//! Losing the supervisor depends on what drives the knee ([`Driven`]). Under the laws it is lost
//! once no fresh heartbeat came for `ipc.supervisor_timeout_s`, an unhealthy one included: a
//! supervisor that latched sends its stop at once, and the timeout is its stop's time to land
//! (the backstop if it does not). After a fault (a hold, transparency, a ramp) a supervisor that
//! still beats and watches, healthy or latched, is there: the hold its own protective stop asked
//! for goes on under its watch; only one that is gone (silent, stamped too old, lagging, of
//! another protocol) is lost.

use crate::control_loop::RtCommand;
use crate::desk::FUTURE_TOLERANCE_NS;
use exo_ipc_types::{SupervisorHeartbeat, SupervisorStatus};

/// The newest heartbeat: its stamp and what was wrong with it.
#[derive(Clone, Copy, Debug)]
struct Newest {
    stamp_ns: u64,
    /// `None`: it passed every check when it arrived (it may grow old since).
    problem: Option<SupervisorStatus>,
    last_seen: u64,
    exod_sequence: u64,
    /// Of this protocol, not from the future, and it has seen exod's recent state: the
    /// supervisor watches this exod, healthy or latched.
    watching: bool,
}

/// What drives the knee in a published sample, for the supervisor-lost decision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Driven {
    /// Nothing: the torque is off.
    No,
    /// A law's motion: mode enabled or stopping (or not readable).
    ByLaw,
    /// What a fault left driving: a hold, transparency, a fault's ramp.
    AfterFault,
}

/// The supervisor as exod sees it.
#[derive(Clone, Debug)]
pub struct SupervisorWatch {
    required: bool,
    timeout_ns: u64,
    max_lag: u64,
    newest: Option<Newest>,
    /// The stamp of the newest heartbeat that was fresh when it arrived.
    last_fresh_ns: Option<u64>,
    armed: bool,
    loss_reported: bool,
}

impl SupervisorWatch {
    /// A watch with `ipc.require_supervisor`, `ipc.supervisor_timeout_s` and the loop period.
    pub fn new(required: bool, timeout_s: f64, period_s: f64) -> Self {
        SupervisorWatch {
            required,
            timeout_ns: (timeout_s * 1e9) as u64,
            max_lag: (timeout_s / period_s).ceil() as u64,
            newest: None,
            last_fresh_ns: None,
            armed: false,
            loss_reported: false,
        }
    }

    /// Takes a heartbeat received at `now_ns`, when exod's latest published sample had
    /// `exod_sequence`.
    pub fn on_heartbeat(&mut self, hb: &SupervisorHeartbeat, now_ns: u64, exod_sequence: u64) {
        let last_seen = hb.last_seen_exod_sequence;
        let invalid = !hb.has_current_protocol() || hb.monotonic_ns > now_ns.saturating_add(FUTURE_TOLERANCE_NS);
        let lagging = last_seen > exod_sequence || exod_sequence - last_seen > self.max_lag;
        let problem = if invalid {
            Some(SupervisorStatus::Invalid)
        } else if !hb.is_healthy() {
            Some(SupervisorStatus::Unhealthy)
        } else if lagging {
            Some(SupervisorStatus::Lagging)
        } else {
            None
        };
        let watching = !invalid && !lagging;
        self.newest = Some(Newest { stamp_ns: hb.monotonic_ns, problem, last_seen, exod_sequence, watching });
        if problem.is_none() {
            self.last_fresh_ns = Some(hb.monotonic_ns);
        }
    }

    /// The status at `now_ns`.
    pub fn status(&self, now_ns: u64) -> SupervisorStatus {
        match self.newest {
            None => SupervisorStatus::Absent,
            Some(Newest { problem: Some(p), .. }) => p,
            Some(n) if now_ns.saturating_sub(n.stamp_ns) > self.timeout_ns => SupervisorStatus::Old,
            Some(_) => SupervisorStatus::Fresh,
        }
    }

    /// The newest heartbeat's age at `now_ns` (0 if there is none), ns.
    pub fn age_ns(&self, now_ns: u64) -> u64 {
        self.newest.map_or(0, |n| now_ns.saturating_sub(n.stamp_ns))
    }

    /// Why `command` is refused at `now_ns`, if it is: motion needs a fresh supervisor when one
    /// is required.
    pub fn refusal(&self, command: &RtCommand, now_ns: u64) -> Option<String> {
        let motion = matches!(
            command,
            RtCommand::Enable | RtCommand::StartTrajectory | RtCommand::StartExercise(_) | RtCommand::ResumeExercise
        );
        if !self.required || !motion {
            return None;
        }
        let ms = |ns: u64| ns as f64 / 1e6;
        let why = match (self.status(now_ns), self.newest) {
            (SupervisorStatus::Fresh, _) => return None,
            (SupervisorStatus::Absent, _) | (_, None) => "no heartbeat received".to_string(),
            (SupervisorStatus::Old, Some(n)) => {
                format!(
                    "newest {:.0} ms old, limit {:.0} ms",
                    ms(now_ns.saturating_sub(n.stamp_ns)),
                    ms(self.timeout_ns)
                )
            }
            (SupervisorStatus::Unhealthy, _) => "it reports unhealthy".to_string(),
            (SupervisorStatus::Lagging, Some(n)) => {
                format!("it saw exod sequence {}, exod was at {}", n.last_seen, n.exod_sequence)
            }
            (SupervisorStatus::Invalid, _) => "other protocol or stamped in the future".to_string(),
        };
        Some(format!("no fresh supervisor heartbeat: {why}"))
    }

    /// Whether the supervisor watches what drives the knee at `now_ns` (see the module docs):
    /// under a law, a fresh heartbeat within the timeout; after a fault, a heartbeat within the
    /// timeout from a supervisor that watches exod's state, healthy or latched.
    fn watches(&self, driven: Driven, now_ns: u64) -> bool {
        let within = |stamp: u64| now_ns.saturating_sub(stamp) <= self.timeout_ns;
        match driven {
            Driven::No => true,
            Driven::ByLaw => self.last_fresh_ns.is_some_and(within),
            Driven::AfterFault => self.newest.is_some_and(|n| n.watching && within(n.stamp_ns)),
        }
    }

    /// Called for every published sample: whether the supervisor-lost stop is due now. Loss is
    /// watched from every start of driving when the supervisor is required, else from the first
    /// fresh heartbeat while driving; it is reported once per driving episode.
    pub fn loss_due(&mut self, driven: Driven, now_ns: u64) -> bool {
        if driven == Driven::No {
            self.armed = false;
            self.loss_reported = false;
            return false;
        }
        self.armed |= self.required || self.status(now_ns).is_fresh();
        if self.armed && !self.watches(driven, now_ns) && !self.loss_reported {
            self.loss_reported = true;
            return true;
        }
        false
    }

    /// The loss reported by [`SupervisorWatch::loss_due`] could not be handed over: report it
    /// again next time.
    pub fn loss_not_delivered(&mut self) {
        self.loss_reported = false;
    }

    /// Whether the supervision the configuration asks for holds (for the systemd watchdog):
    /// nothing is required, or the supervisor watches what drives the knee.
    pub fn holds(&self, driven: Driven, now_ns: u64) -> bool {
        !self.required || self.watches(driven, now_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const NOW: u64 = 1_000_000 * MS;

    fn beat(stamp: u64, last_seen: u64) -> SupervisorHeartbeat {
        let mut hb = SupervisorHeartbeat::new();
        hb.set_healthy(true);
        hb.monotonic_ns = stamp;
        hb.last_seen_exod_sequence = last_seen;
        hb
    }

    fn watch() -> SupervisorWatch {
        SupervisorWatch::new(true, 0.2, 0.001)
    }

    #[test]
    fn fresh_only_when_every_check_passes() {
        let mut w = watch();
        assert_eq!(w.status(NOW), SupervisorStatus::Absent);
        w.on_heartbeat(&beat(NOW - 5 * MS, 990), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Fresh);
        assert_eq!(w.age_ns(NOW), 5 * MS);
        // It grows old by its own stamp.
        assert_eq!(w.status(NOW + 195 * MS), SupervisorStatus::Fresh);
        assert_eq!(w.status(NOW + 206 * MS), SupervisorStatus::Old);
        // A stamp already too old when it arrives (a replay, a stalled supervisor).
        w.on_heartbeat(&beat(NOW - 300 * MS, 990), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Old);
        // Stamped in exod's future.
        w.on_heartbeat(&beat(NOW + 50 * MS, 990), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Invalid);
        // Has not seen exod's state for more than 0.2 s of cycles, or saw another session.
        w.on_heartbeat(&beat(NOW, 799), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Lagging);
        w.on_heartbeat(&beat(NOW, 800), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Fresh);
        w.on_heartbeat(&beat(NOW, 1001), NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Lagging);
        // Unhealthy, or another protocol.
        let mut hb = beat(NOW, 1000);
        hb.set_healthy(false);
        w.on_heartbeat(&hb, NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Unhealthy);
        let mut hb = beat(NOW, 1000);
        hb.protocol_version = 2;
        w.on_heartbeat(&hb, NOW, 1000);
        assert_eq!(w.status(NOW), SupervisorStatus::Invalid);
    }

    #[test]
    fn motion_is_refused_without_a_fresh_supervisor_when_required() {
        let mut w = watch();
        let text = w.refusal(&RtCommand::Enable, NOW).unwrap();
        assert!(text.contains("no heartbeat"), "{text}");
        assert!(w.refusal(&RtCommand::StartTrajectory, NOW).is_some());
        assert!(w.refusal(&RtCommand::ResumeExercise, NOW).is_some(), "resuming an exercise is motion");
        let cfg = crate::config::Config::default_config();
        let limits = crate::safety::Limits::from_config(&cfg.joints[0].limits, 1.0);
        let envelope = crate::safety::Envelope { rom: (0.0, 1.0), max_speed: 1.0, max_interaction_torque: 1.0 };
        let plan = exo_control::exercise::Plan {
            from: 0.1,
            to: 0.5,
            period: 4.0,
            hold: 0.0,
            repetitions: 1,
            profile: exo_control::exercise::Profile::Cosine,
        };
        let start = crate::control_loop::ExerciseRequest {
            joint: 0,
            plan,
            envelope,
            limits,
            wire: exo_ipc_types::ExerciseSpec::NONE,
        };
        assert!(w.refusal(&RtCommand::StartExercise(start), NOW).is_some(), "starting an exercise is motion");
        assert!(w.refusal(&RtCommand::PauseExercise, NOW).is_none());
        assert!(w.refusal(&RtCommand::Disable, NOW).is_none(), "only motion is gated");
        assert!(w.refusal(&RtCommand::Stop, NOW).is_none());
        w.on_heartbeat(&beat(NOW, 10), NOW, 10);
        assert!(w.refusal(&RtCommand::Enable, NOW).is_none());
        let text = w.refusal(&RtCommand::Enable, NOW + 500 * MS).unwrap();
        assert!(text.contains("500 ms old"), "{text}");
        assert!(text.len() <= exo_ipc_types::REPLY_REASON_LEN, "{text}");
        let free = SupervisorWatch::new(false, 0.2, 0.001);
        assert!(free.refusal(&RtCommand::Enable, NOW).is_none());
    }

    use Driven::{AfterFault, ByLaw, No};

    #[test]
    fn loss_is_armed_at_every_enable_and_reported_once() {
        let mut w = watch();
        w.on_heartbeat(&beat(NOW, 1), NOW, 1);
        assert!(!w.loss_due(ByLaw, NOW), "fresh while driving");
        assert!(w.loss_due(ByLaw, NOW + 300 * MS), "stale while driving");
        assert!(!w.loss_due(ByLaw, NOW + 301 * MS), "once");
        assert!(!w.loss_due(No, NOW + 302 * MS), "not driving (the stop latched)");
        // A fresh supervisor, a new enable, lost again: reported again.
        w.on_heartbeat(&beat(NOW + 400 * MS, 1), NOW + 400 * MS, 1);
        assert!(!w.loss_due(ByLaw, NOW + 400 * MS));
        assert!(w.loss_due(ByLaw, NOW + 700 * MS));
        // Armed at the enable even if no heartbeat ever came (the gate makes that a race).
        let mut w = watch();
        assert!(w.loss_due(ByLaw, NOW));
        // A handover that failed is reported again.
        w.loss_not_delivered();
        assert!(w.loss_due(ByLaw, NOW));
    }

    /// A supervisor that latches beats unhealthy and sends its stop. Under a law it is lost
    /// once its last fresh beat is older than the timeout (its stop's time to land); in the
    /// hold its stop asked for it is there while it beats and watches; gone, it is lost.
    #[test]
    fn a_latched_supervisor_still_watches_a_hold_and_is_lost_under_a_law() {
        let unhealthy = |stamp: u64, seen: u64| {
            let mut hb = beat(stamp, seen);
            hb.set_healthy(false);
            hb
        };
        let mut w = watch();
        w.on_heartbeat(&beat(NOW, 1000), NOW, 1000);
        w.on_heartbeat(&unhealthy(NOW + 10 * MS, 1010), NOW + 10 * MS, 1010);
        assert!(!w.loss_due(ByLaw, NOW + 150 * MS), "its stop may still be landing");
        assert!(w.loss_due(ByLaw, NOW + 201 * MS), "no stop landed within the timeout: lost");

        let mut w = watch();
        w.on_heartbeat(&beat(NOW, 1000), NOW, 1000);
        w.on_heartbeat(&unhealthy(NOW + 10 * MS, 1010), NOW + 10 * MS, 1010);
        assert!(!w.loss_due(ByLaw, NOW + 20 * MS));
        for k in 3..300 {
            let t = NOW + k * 10 * MS;
            w.on_heartbeat(&unhealthy(t, 1000 + k * 10), t, 1000 + k * 10);
            assert!(!w.loss_due(AfterFault, t + 5 * MS), "the hold under a latched supervisor, {k}0 ms");
            assert!(w.holds(AfterFault, t + 5 * MS), "and the watchdog is fed");
        }
        let last = NOW + 2990 * MS;
        assert!(!w.holds(ByLaw, last), "a law is never driven under an unhealthy supervisor");
        assert!(w.loss_due(AfterFault, last + 201 * MS), "it fell silent during the hold");
        assert!(!w.holds(AfterFault, last + 201 * MS));

        // A latched supervisor that no longer sees exod's state (it saw 700, exod is at 1000)
        // does not watch the hold.
        let mut w = watch();
        w.on_heartbeat(&unhealthy(NOW, 700), NOW, 1000);
        assert!(w.loss_due(AfterFault, NOW));
    }

    #[test]
    fn not_required_watches_a_supervisor_once_seen_while_driving() {
        let mut w = SupervisorWatch::new(false, 0.2, 0.001);
        assert!(!w.loss_due(ByLaw, NOW), "no supervisor: the simulated rig runs alone");
        w.on_heartbeat(&beat(NOW, 1), NOW, 1);
        assert!(!w.loss_due(ByLaw, NOW));
        assert!(w.loss_due(ByLaw, NOW + 300 * MS), "seen, then lost");
        assert!(w.holds(ByLaw, NOW + 300 * MS), "nothing required: the watchdog does not care");
    }

    #[test]
    fn supervision_holds_for_the_watchdog() {
        let mut w = watch();
        assert!(w.holds(No, NOW), "torque off");
        assert!(!w.holds(ByLaw, NOW), "driving without a supervisor");
        assert!(!w.holds(AfterFault, NOW), "a hold without a supervisor");
        w.on_heartbeat(&beat(NOW, 1), NOW, 1);
        assert!(w.holds(ByLaw, NOW));
        assert!(!w.holds(ByLaw, NOW + 300 * MS));
    }
}
