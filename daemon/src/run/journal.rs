//! What exod's log says about the events the control thread posts through its ring: the bus
//! thread logs each one as it publishes it (the control thread never formats or logs), with
//! who caused it (the kernel's uid, the role it was accepted under, the origin label).
//!
//! Levels: a fault raised is a warning (`journalctl -p warning` lists them); a fault cleared, a
//! mode change, a law or gain change, a trajectory start or stop, an exercise's start, pause,
//! resume, stop, completion or abort are info; exo-logger degraded
//! is a warning, recovered info; a command applied at a cycle boundary (replay's record, the
//! verdict is already logged by the command port) is debug.

use crate::safety::fault;
use exo_ipc_types::{Controller, DaemonMode, Event, EventKind, ExerciseState, GainId};
use tracing::{debug, info, warn};

fn mode_name(raw: f64) -> &'static str {
    DaemonMode::from_raw(raw as u8).map_or("?", DaemonMode::name)
}

fn controller_name(raw: f64) -> &'static str {
    Controller::from_raw(raw as u8).map_or("?", Controller::name)
}

/// Logs `e` (stamped by the bus thread: its sender's uid is exod's own for what exod did).
pub(super) fn log_event(e: &Event) {
    let Ok(kind) = e.kind() else {
        return warn!(kind = e.kind, sequence = e.sequence, "event of an unknown kind");
    };
    let uid = e.sender_uid;
    let role = e.role().map_or("?", |r| r.name());
    let origin = e.origin_lossy();
    let origin = origin.as_ref();
    let joint = e.joint().map_or(-1, i32::from);
    let reason = e.reason_lossy();
    match kind {
        EventKind::FaultRaised => {
            let fault = fault::name(e.code);
            warn!(fault, %reason, uid, role, origin, "fault raised");
        }
        EventKind::FaultCleared => {
            let fault = fault::name(e.code);
            info!(fault, uid, role, origin, "fault cleared");
        }
        EventKind::ModeChanged => {
            let (from, to) = (mode_name(e.old_value), mode_name(e.new_value));
            info!(from, to, uid, role, origin, "mode changed");
        }
        EventKind::ControllerChanged => {
            let (from, to) = (controller_name(e.old_value), controller_name(e.new_value));
            info!(joint, from, to, uid, role, origin, "controller changed");
        }
        EventKind::ParameterChanged => {
            let gain = u16::try_from(e.code).ok().and_then(|g| GainId::from_raw(g).ok()).map_or("?", GainId::name);
            let (old, new) = (e.old_value, e.new_value);
            info!(joint, gain, old, new, uid, role, origin, "gain changed");
        }
        EventKind::TrajectoryChanged => {
            if e.new_value != 0.0 {
                info!(joint, uid, role, origin, "trajectory started");
            } else {
                info!(joint, uid, role, origin, "trajectory stopped, holding");
            }
        }
        EventKind::ExerciseChanged => {
            let state = |raw: f64| ExerciseState::from_raw(raw as u8).map_or("?", ExerciseState::name);
            let (from, to, repetitions_done) = (state(e.old_value), state(e.new_value), e.code);
            info!(joint, from, to, repetitions_done, %reason, uid, role, origin, "exercise changed");
        }
        EventKind::CommandApplied => {
            let (cycle, reason_code) = (e.old_value as u64, e.new_value as u32);
            debug!(code = e.code, joint, cycle, reason_code, uid, role, origin, "command applied");
        }
        EventKind::StopTaken => {
            let (arrived_in_cycle, taken_in_cycle) = (e.old_value as u64, e.new_value as u64);
            info!(arrived_in_cycle, taken_in_cycle, uid, role, origin, "stop taken");
        }
        EventKind::ExerciseSession => {
            let (from_deg, to_deg, repetitions) = (e.old_value.to_degrees(), e.new_value.to_degrees(), e.code);
            info!(joint, from_deg, to_deg, repetitions, %reason, uid, role, origin, "exercise session");
        }
        EventKind::CommandRejected => warn!(code = e.code, %reason, uid, role, origin, "command rejected"),
        EventKind::DaemonStarted => info!(protocol = e.code, session = %format_args!("{:016x}", e.session), "started"),
        EventKind::LoggerDegraded => {
            let (samples_dropped, mib_free) = (e.old_value as u64, e.new_value / 1048576.0);
            let mib_free = (mib_free * 10.0).round() / 10.0;
            warn!(%reason, samples_dropped, mib_free, "exo-logger is DEGRADED: the log drops what it receives");
        }
        EventKind::LoggerRecovered => {
            let samples_dropped = e.old_value as u64;
            info!(samples_dropped, "exo-logger records again");
        }
    }
}
