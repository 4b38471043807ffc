//! Bumpless switching between every ordered pair of laws, mid-trajectory on the simulated rig
//! (issue 12 §4): the daemon's control loop with the simulated knee, as daemon/tests/control_loop.rs
//! runs it; and what a gain change for a law that is not active answers.

use exo_control::controller::TRANSFER_S_RANGE;
use exo_control::ControllerKind;
use exo_daemon::config::Config;
use exo_daemon::control_loop::{origin_bytes, ControlLoop, GainChange, GainChanges, RtCommand, RtRequest, Sender};
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_ipc_types::{ReasonCode, StateSample};

#[path = "common/events.rs"]
mod events;
use events::Events;

fn one_gain(id: u16, old: f64, new: f64) -> GainChanges {
    let mut g = GainChanges::default();
    g.push(GainChange { id, old, new }).unwrap();
    g
}

fn request(command: RtCommand) -> RtRequest {
    RtRequest { id: 1, command, origin: origin_bytes("test"), sender: Sender::EXOD }
}

/// A loop running `from` on the simulated knee, enabled and tracking for `seconds`.
fn tracking(cfg: &Config, from: ControllerKind, seconds: f64) -> (ControlLoop<SimRig>, Events) {
    let mut cfg = cfg.clone();
    cfg.joints[0].controller = from.into();
    let dt = cfg.control_loop.period_s;
    let plant = Plant::new(cfg.plant, LoadParams::default(), 0.0);
    let rig = SimRig::new(vec![plant], dt, cfg.plant.actuation_delay_periods as usize);
    let mut lp = ControlLoop::new(rig, &cfg);
    let mut ev = Events::default();
    let mut s = StateSample::new();
    for _ in 0..5 {
        lp.cycle(0, &mut ev, &mut s);
    }
    assert_eq!(lp.apply(&request(RtCommand::Enable), &mut ev).reason, ReasonCode::Ok);
    assert_eq!(lp.apply(&request(RtCommand::StartTrajectory), &mut ev).reason, ReasonCode::Ok);
    for _ in 0..(seconds / dt) as usize {
        lp.cycle(0, &mut ev, &mut s);
    }
    (lp, ev)
}

/// The largest torque step of `kind`'s own output over 2 s once it has been tracking for 3 s:
/// what the law does without any switch (SMC chatters by design).
fn steady_max_step(cfg: &Config, kind: ControllerKind) -> f64 {
    let (mut lp, mut ev) = tracking(cfg, kind, 3.0);
    let mut s = StateSample::new();
    let mut prev = lp.law_output(0).unwrap().torque;
    let mut worst = 0.0f64;
    for _ in 0..2000 {
        lp.cycle(0, &mut ev, &mut s);
        let out = lp.law_output(0).unwrap().torque;
        worst = worst.max((out - prev).abs());
        prev = out;
    }
    worst
}

/// When a switch comes, s into the trajectory: rising slowly (1 s, ~5°/s), fast (3 s, ~7°/s),
/// at the top (6.2 s) and falling (9.3 s). A switch that is bumpless at one instant can fault
/// at another (the state the old law leaves varies along the trajectory and within its own
/// limit cycle): every pair is tried at each.
const SWITCH_AT_S: [f64; 4] = [1.0, 3.0, 6.2, 9.3];

/// Each of `pairs` (from, to), switched at each of [`SWITCH_AT_S`]: no
/// fault for 2 s after, and no torque step of the law output at the switch or after it exceeds
/// the slew limit, or, where a law chatters by design (the conventional SMC), the largest step
/// the old or the new law takes on its own when no switch happens (30 % margin: its extremes
/// vary from window to window); the step at the switch itself is no bigger than one the old
/// law takes by itself. Returns what failed.
fn switch_failures(cfg: &Config, pairs: &[(ControllerKind, ControllerKind)]) -> Vec<String> {
    let dt = cfg.control_loop.period_s;
    let slew = cfg.joints[0].limits.max_torque_rate_nm_s * dt;
    let own: Vec<f64> = ControllerKind::ALL.iter().map(|&k| steady_max_step(cfg, k)).collect();
    let own_of = |k: ControllerKind| own[ControllerKind::ALL.iter().position(|&x| x == k).unwrap()];
    let mut failures = Vec::new();
    for (&(from, to), at) in pairs.iter().flat_map(|p| SWITCH_AT_S.iter().map(move |at| (p, *at))) {
        let max_step = slew.max(1.3 * own_of(from).max(own_of(to)));
        let (mut lp, mut ev) = tracking(cfg, from, at);
        let before = lp.law_output(0).unwrap().torque;
        let law = cfg.joints[0].build(to, dt);
        let reply = lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gains: GainChanges::default() }), &mut ev);
        assert_eq!(reply.reason, ReasonCode::Ok);
        let mut s = StateSample::new();
        let mut prev = before;
        let mut worst = 0.0f64;
        for k in 0..2000 {
            lp.cycle(0, &mut ev, &mut s);
            let out = lp.law_output(0).unwrap().torque;
            if k == 0 {
                // No bigger than a step the old law takes by itself (its output moves with
                // the quantised encoders every period).
                let step = (out - before).abs();
                if step > own_of(from) + 0.01 {
                    failures.push(format!("{from:?} -> {to:?} at {at} s: {before} then {out}"));
                }
            }
            worst = worst.max((out - prev).abs());
            prev = out;
            if s.fault_bits != 0 {
                failures.push(format!("{from:?} -> {to:?} at {at} s: fault {:#x} {k} cycles after", s.fault_bits));
                break;
            }
        }
        if worst > max_step {
            failures.push(format!("{from:?} -> {to:?} at {at} s: a torque step of {worst} N·m (allowed {max_step})"));
        }
    }
    failures
}

/// Every ordered pair of the four laws.
fn all_pairs() -> Vec<(ControllerKind, ControllerKind)> {
    let pairs: Vec<_> = ControllerKind::ALL
        .into_iter()
        .flat_map(|to| ControllerKind::ALL.into_iter().filter(move |&from| from != to).map(move |from| (from, to)))
        .collect();
    assert_eq!(pairs.len(), 12);
    pairs
}

/// Every ordered pair of the four laws switches bumplessly with the shipped transfer time,
/// also out of the conventional SMC, whose chatter leaves the motor side swinging (the spring
/// ±5 N·m at ~100 Hz): it keeps switching while its share of the torque fades
/// (`JointController`'s transfer); held at its average instead, the knee sags past the
/// following limit or the interaction torque trips.
#[test]
fn switches_between_laws_are_bumpless() {
    let failures = switch_failures(&Config::default_config(), &all_pairs());
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Every ordered pair switches bumplessly at both ends of the transfer time exod accepts
/// (`joint.transfer_s`, [`TRANSFER_S_RANGE`]).
#[test]
fn switches_are_bumpless_over_the_accepted_transfer_times() {
    let mut failures = Vec::new();
    for t in [TRANSFER_S_RANGE.0, TRANSFER_S_RANGE.1] {
        let mut cfg = Config::default_config();
        cfg.joints[0].transfer_s = t;
        failures.extend(switch_failures(&cfg, &all_pairs()).into_iter().map(|f| format!("transfer_s = {t}: {f}")));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// New gains for the active law apply at once (bumplessly); for a law that is not active the
/// reply says so, and the active law keeps running.
#[test]
fn gains_for_a_law_that_is_not_active_say_so() {
    let cfg = Config::default_config();
    let dt = cfg.control_loop.period_s;
    let (mut lp, mut ev) = tracking(&cfg, ControllerKind::Sosmcc, 1.0);
    let mut pd = cfg.joints[0].clone();
    pd.pd.kp1 *= 1.1;
    let law = pd.build(ControllerKind::Pd, dt);
    let reply = lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gains: one_gain(8, 4.0, 4.4) }), &mut ev);
    assert_eq!(reply.reason, ReasonCode::Ok);
    assert!(reply.text.contains("pd is not the active law"), "{}", reply.text);
    assert_eq!(lp.controller(0).unwrap().law().kind(), ControllerKind::Sosmcc);
    let mut sos = cfg.joints[0].clone();
    sos.sosmcc.k2 *= 1.1;
    let law = sos.build(ControllerKind::Sosmcc, dt);
    let reply = lp.apply(&request(RtCommand::SetLaw { joint: 0, law, gains: one_gain(2, 1.0, 1.1) }), &mut ev);
    assert_eq!(reply.text, "applied");
}
