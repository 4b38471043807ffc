//! The supervisor gates motion (docs/safety.md): the real exod with `ipc.require_supervisor`,
//! and a supervisor heartbeat the test controls (fresh, stamped a second ago or ahead, having
//! seen old or future exod state, unhealthy, absent).

mod common;

use common::{
    accepted, open_state, refused, sample_where, setup, supervised, Beat, Beater, Running, SUPERVISOR_TIMEOUT_S,
};
use exo_daemon::safety::fault;
use exo_ipc_types::bus;
use exo_ipc_types::control::Socket;
use exo_ipc_types::StateSample;
use exo_ipc_types::{CommandKind, DaemonMode, ReasonCode, SupervisorStatus};
use std::cell::Cell;
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(10);

/// exod on `setup`'s config, its state stream, its command socket, a heartbeat the test
/// controls and the ids of the test's commands. Fields drop in order: the beater first, exod's
/// subscriber before its node.
struct Supervised {
    beater: Beater,
    client: Socket,
    states: bus::StateSubscriber,
    _node: bus::BusNode,
    exod: Running,
    id: Cell<u64>,
}

impl Supervised {
    fn start(s: &common::Setup, label: &str) -> Supervised {
        let exod = Running::spawn(common::exod_run(&[], &s.config));
        let node = bus::create_node(&format!("exod-test-{label}"), &s.domain).unwrap();
        let states = open_state(&node, &s.ns);
        let client = common::connect(&s.domain);
        let beater = Beater::start(&s.domain);
        Supervised { beater, client, states, _node: node, exod, id: Cell::new(0) }
    }

    /// The next command's request id.
    fn next(&self) -> u64 {
        self.id.set(self.id.get() + 1);
        self.id.get()
    }

    /// The first sample satisfying `done` (none within `WAIT`: None).
    fn sample_where(&self, done: impl Fn(&StateSample) -> bool) -> Option<StateSample> {
        sample_where(&self.states, WAIT, done)
    }

    /// A fresh heartbeat, then enable and start the trajectory; returns the first sample that
    /// showed the supervisor fresh.
    fn drive(&self) -> StateSample {
        self.beater.set(Beat::Fresh);
        let fresh = self.sample_where(|x| x.supervisor() == Ok(SupervisorStatus::Fresh)).expect("fresh");
        accepted(&self.client, CommandKind::Enable, self.next());
        accepted(&self.client, CommandKind::StartTrajectory, self.next());
        self.sample_where(|x| x.mode() == Ok(DaemonMode::Enabled) && x.joints()[0].is_trajectory_active())
            .expect("tracking");
        fresh
    }

    /// The beater stops, exod gets SIGTERM and must end cleanly.
    fn finish(self) {
        let Supervised { beater, exod, .. } = self;
        drop(beater);
        exod.signal(nix::sys::signal::Signal::SIGTERM);
        let (code, err) = exod.finish();
        assert_eq!(code, Some(0), "{err}");
    }
}

/// Without a fresh, healthy supervisor that has seen recent state, `enable` and
/// `start-trajectory` are refused with `supervisor_missing` and the state says why; with one,
/// they are accepted. Losing it while driving latches supervisor-lost; after the reset the next
/// enable needs it again and is watched again.
#[test]
fn motion_needs_a_fresh_supervisor_and_its_loss_is_watched_from_every_enable() {
    let s = setup("gate", supervised);
    let rig = Supervised::start(&s, "gate");
    let (client, beater, next) = (&rig.client, &rig.beater, || rig.next());
    let status_is = |want: SupervisorStatus| {
        rig.sample_where(|x| x.supervisor() == Ok(want))
            .unwrap_or_else(|| panic!("exod never published supervisor status {want}"))
    };

    let x = status_is(SupervisorStatus::Absent);
    assert_eq!((x.mode(), x.supervisor_age_ns), (Ok(DaemonMode::Disabled), 0));
    let text = refused(client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
    assert!(text.contains("no fresh supervisor heartbeat") && text.contains("no heartbeat received"), "{text}");
    refused(client, CommandKind::StartTrajectory, next(), ReasonCode::SupervisorMissing);

    for (beat, status, says) in [
        (Beat::OldStamp, SupervisorStatus::Old, "ms old"),
        (Beat::FutureStamp, SupervisorStatus::Invalid, "future"),
        (Beat::OldSequence, SupervisorStatus::Lagging, "it saw exod sequence"),
        (Beat::AheadSequence, SupervisorStatus::Lagging, "it saw exod sequence"),
        (Beat::Unhealthy, SupervisorStatus::Unhealthy, "unhealthy"),
    ] {
        beater.set(beat);
        status_is(status);
        let text = refused(client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
        assert!(text.contains(says), "{beat:?}: {text}");
    }
    let x = rig.sample_where(|x| x.supervisor() == Ok(SupervisorStatus::Unhealthy)).unwrap();
    assert_eq!((x.mode(), x.fault_bits), (Ok(DaemonMode::Disabled), 0), "nothing was enabled");

    for round in 0..2 {
        let x = rig.drive();
        assert!(x.supervisor_age_ns <= (SUPERVISOR_TIMEOUT_S * 1e9) as u64, "age {} ns", x.supervisor_age_ns);
        // The supervisor dies.
        let silent_at = common::now_ns();
        beater.set(Beat::Silent);
        let x = rig
            .sample_where(|x| x.has_fault(fault::SUPERVISOR_LOST))
            .unwrap_or_else(|| panic!("round {round}: no supervisor-lost fault"));
        assert_eq!(x.supervisor(), Ok(SupervisorStatus::Old), "round {round}");
        eprintln!(
            "round {round}: supervisor-lost latched in the sample stamped {:.1} ms after the heartbeat stopped \
             (ipc.supervisor_timeout_s = {SUPERVISOR_TIMEOUT_S} s; heartbeat age then {:.1} ms)",
            x.monotonic_ns.saturating_sub(silent_at) as f64 / 1e6,
            x.supervisor_age_ns as f64 / 1e6
        );
        accepted(client, CommandKind::ResetFault, next());
        rig.sample_where(|x| x.fault_bits == 0 && x.mode() == Ok(DaemonMode::Disabled)).expect("reset");
        refused(client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
    }
    rig.finish();
}

/// The supervisor's protective stop is a hold (stop category 2, docs/safety.md) that lasts under
/// the supervisor that asked for it: latched, it beats unhealthy and still watches, so exod does
/// not also declare it lost and ramp the hold down (a ramp would let a loaded shank fall). If it
/// falls silent during the hold it is lost: the hold ramps down. Under a law, an unhealthy
/// supervisor whose stop never lands is lost within the timeout, and the law ramps down.
#[test]
fn a_protective_stop_holds_under_the_latched_supervisor_and_ramps_when_it_falls_silent() {
    let g = common::my_group();
    let s = setup("hold", |t| {
        let shipped = "supervisor = [\"exo-supervisor\"]";
        assert!(t.contains(shipped), "the shipped config has {shipped}");
        // This process's stops are the supervisor's (protective).
        supervised(t).replace(shipped, &format!("supervisor = [\"{g}\"]"))
    });
    let rig = Supervised::start(&s, "hold");
    let (client, beater, next) = (&rig.client, &rig.beater, || rig.next());
    let cycles = |seconds: f64| (seconds / 0.001) as u64;

    // Under a law: latched, but its stop never lands.
    rig.drive();
    beater.set(Beat::Unhealthy);
    let x = rig.sample_where(|x| x.has_fault(fault::SUPERVISOR_LOST)).expect("lost under the law");
    assert!(!x.has_fault(fault::PROTECTIVE_STOP));
    accepted(client, CommandKind::ResetFault, next());
    rig.sample_where(|x| x.fault_bits == 0 && x.mode() == Ok(DaemonMode::Disabled)).expect("reset");

    // The supervisor latches and sends its stop: the hold lasts under it.
    rig.drive();
    beater.set(Beat::Unhealthy);
    accepted(client, CommandKind::Stop, next());
    let held = rig.sample_where(|x| x.has_fault(fault::PROTECTIVE_STOP)).expect("protective stop");
    let q0 = held.joints()[0].q;
    let until = held.sequence + cycles(4.0 * SUPERVISOR_TIMEOUT_S);
    let last = sample_where(&rig.states, WAIT * 2, |x| {
        let j = x.joints()[0];
        assert!(
            !x.has_fault(fault::SUPERVISOR_LOST) && x.has_fault(fault::PROTECTIVE_STOP),
            "the hold ramped at sequence {} ({} cycles after the stop): faults {:#x}",
            x.sequence,
            x.sequence - held.sequence,
            x.fault_bits
        );
        assert!(j.torque_command != 0.0 && (j.q - q0).abs() < 1f64.to_radians(), "held: {j:?}");
        x.sequence >= until
    })
    .expect("4 timeouts of the hold");
    let held_cycles = last.sequence - held.sequence;
    assert_eq!(last.supervisor(), Ok(SupervisorStatus::Unhealthy));
    // It falls silent: lost, the hold ramps down to zero torque.
    beater.set(Beat::Silent);
    rig.sample_where(|x| x.has_fault(fault::SUPERVISOR_LOST)).expect("lost during the hold");
    rig.sample_where(|x| x.joints()[0].torque_command == 0.0).expect("the ramp ends");
    eprintln!("held for {held_cycles} cycles under the latched supervisor, ramped once it fell silent");
    rig.finish();
}
