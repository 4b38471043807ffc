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
