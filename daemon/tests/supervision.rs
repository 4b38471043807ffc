//! The supervisor gates motion (docs/safety.md): the real exod with `ipc.require_supervisor`,
//! and a supervisor heartbeat the test controls (fresh, stamped a second ago or ahead, having
//! seen old or future exod state, unhealthy, absent).

mod common;

use common::{
    accepted, open_state, refused, sample_where, setup, supervised, Beat, Beater, Running, SUPERVISOR_TIMEOUT_S,
};
use exo_daemon::safety::fault;
use exo_ipc_types::bus;
use exo_ipc_types::{CommandKind, DaemonMode, ReasonCode, SupervisorStatus};
use std::time::Duration;

const WAIT: Duration = Duration::from_secs(10);

/// Without a fresh, healthy supervisor that has seen recent state, `enable` and
/// `start-trajectory` are refused with `supervisor_missing` and the state says why; with one,
/// they are accepted. Losing it while driving latches supervisor-lost; after the reset the next
/// enable needs it again and is watched again.
#[test]
fn motion_needs_a_fresh_supervisor_and_its_loss_is_watched_from_every_enable() {
    let s = setup("gate", supervised);
    let exod = Running::spawn(common::exod_run(&[], &s.config));
    let node = bus::create_node("exod-test-gate", &s.domain).unwrap();
    let states = open_state(&node, &s.ns);
    let client = common::connect(&s.domain);
    let beater = Beater::start(&s.domain);
    let mut id = 0;
    let mut next = || {
        id += 1;
        id
    };
    let status_is = |want: SupervisorStatus| {
        sample_where(&states, WAIT, |x| x.supervisor() == Ok(want))
            .unwrap_or_else(|| panic!("exod never published supervisor status {want}"))
    };

    let x = status_is(SupervisorStatus::Absent);
    assert_eq!((x.mode(), x.supervisor_age_ns), (Ok(DaemonMode::Disabled), 0));
    let text = refused(&client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
    assert!(text.contains("no fresh supervisor heartbeat") && text.contains("no heartbeat received"), "{text}");
    refused(&client, CommandKind::StartTrajectory, next(), ReasonCode::SupervisorMissing);

    for (beat, status, says) in [
        (Beat::OldStamp, SupervisorStatus::Old, "ms old"),
        (Beat::FutureStamp, SupervisorStatus::Invalid, "future"),
        (Beat::OldSequence, SupervisorStatus::Lagging, "it saw exod sequence"),
        (Beat::AheadSequence, SupervisorStatus::Lagging, "it saw exod sequence"),
        (Beat::Unhealthy, SupervisorStatus::Unhealthy, "unhealthy"),
    ] {
        beater.set(beat);
        status_is(status);
        let text = refused(&client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
        assert!(text.contains(says), "{beat:?}: {text}");
    }
    let x = sample_where(&states, WAIT, |x| x.supervisor() == Ok(SupervisorStatus::Unhealthy)).unwrap();
    assert_eq!((x.mode(), x.fault_bits), (Ok(DaemonMode::Disabled), 0), "nothing was enabled");

    for round in 0..2 {
        beater.set(Beat::Fresh);
        let x = status_is(SupervisorStatus::Fresh);
        assert!(x.supervisor_age_ns <= (SUPERVISOR_TIMEOUT_S * 1e9) as u64, "age {} ns", x.supervisor_age_ns);
        accepted(&client, CommandKind::Enable, next());
        accepted(&client, CommandKind::StartTrajectory, next());
        sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Enabled) && x.joints()[0].is_trajectory_active())
            .expect("tracking");
        // The supervisor dies.
        let silent_at = common::now_ns();
        beater.set(Beat::Silent);
        let x = sample_where(&states, WAIT, |x| x.has_fault(fault::SUPERVISOR_LOST))
            .unwrap_or_else(|| panic!("round {round}: no supervisor-lost fault"));
        assert_eq!(x.supervisor(), Ok(SupervisorStatus::Old), "round {round}");
        eprintln!(
            "round {round}: supervisor-lost latched in the sample stamped {:.1} ms after the heartbeat stopped \
             (ipc.supervisor_timeout_s = {SUPERVISOR_TIMEOUT_S} s; heartbeat age then {:.1} ms)",
            x.monotonic_ns.saturating_sub(silent_at) as f64 / 1e6,
            x.supervisor_age_ns as f64 / 1e6
        );
        accepted(&client, CommandKind::ResetFault, next());
        sample_where(&states, WAIT, |x| x.fault_bits == 0 && x.mode() == Ok(DaemonMode::Disabled)).expect("reset");
        refused(&client, CommandKind::Enable, next(), ReasonCode::SupervisorMissing);
    }
    drop(beater);
    exod.signal(nix::sys::signal::Signal::SIGTERM);
    let (code, err) = exod.finish();
    assert_eq!(code, Some(0), "{err}");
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
    let exod = Running::spawn(common::exod_run(&[], &s.config));
    let node = bus::create_node("exod-test-hold", &s.domain).unwrap();
    let states = open_state(&node, &s.ns);
    let client = common::connect(&s.domain);
    let beater = Beater::start(&s.domain);
    let mut id = 0;
    let mut next = || {
        id += 1;
        id
    };
    let drive = |id1: u64, id2: u64| {
        beater.set(Beat::Fresh);
        sample_where(&states, WAIT, |x| x.supervisor() == Ok(SupervisorStatus::Fresh)).expect("fresh");
        accepted(&client, CommandKind::Enable, id1);
        accepted(&client, CommandKind::StartTrajectory, id2);
        sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Enabled) && x.joints()[0].is_trajectory_active())
            .expect("tracking");
    };
    let cycles = |seconds: f64| (seconds / 0.001) as u64;

    // Under a law: latched, but its stop never lands.
    drive(next(), next());
    beater.set(Beat::Unhealthy);
    let x = sample_where(&states, WAIT, |x| x.has_fault(fault::SUPERVISOR_LOST)).expect("lost under the law");
    assert!(!x.has_fault(fault::PROTECTIVE_STOP));
    accepted(&client, CommandKind::ResetFault, next());
    sample_where(&states, WAIT, |x| x.fault_bits == 0 && x.mode() == Ok(DaemonMode::Disabled)).expect("reset");

    // The supervisor latches and sends its stop: the hold lasts under it.
    drive(next(), next());
    beater.set(Beat::Unhealthy);
    accepted(&client, CommandKind::Stop, next());
    let held = sample_where(&states, WAIT, |x| x.has_fault(fault::PROTECTIVE_STOP)).expect("protective stop");
    let q0 = held.joints()[0].q;
    let until = held.sequence + cycles(4.0 * SUPERVISOR_TIMEOUT_S);
    let mut seen = 0;
    let last = sample_where(&states, WAIT * 2, |x| {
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
    seen += last.sequence - held.sequence;
    assert_eq!(last.supervisor(), Ok(SupervisorStatus::Unhealthy));
    // It falls silent: lost, the hold ramps down to zero torque.
    beater.set(Beat::Silent);
    sample_where(&states, WAIT, |x| x.has_fault(fault::SUPERVISOR_LOST)).expect("lost during the hold");
    sample_where(&states, WAIT, |x| x.joints()[0].torque_command == 0.0).expect("the ramp ends");
    eprintln!("held for {seen} cycles under the latched supervisor, ramped once it fell silent");
    drop(beater);
    exod.signal(nix::sys::signal::Signal::SIGTERM);
    let (code, err) = exod.finish();
    assert_eq!(code, Some(0), "{err}");
}
