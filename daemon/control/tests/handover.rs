//! The hold after a fault (a category-2 stop) hands the joint to the safe law at its full
//! authority from the first period, with no step in the torque (`JointController::hold_with`);
//! a switch asked for while tracking blends the two laws' torques instead (`switch_to`).

use exo_control::controller::{AnyController, JointController, Measurement};
use exo_control::pd::{CascadePd, PdGains};
use exo_control::reference::RefSample;

const DT: f64 = 1e-3;
/// Transfer time, s: 100 periods.
const TRANSFER_S: f64 = 0.1;

fn pd() -> AnyController {
    AnyController::Pd(CascadePd::new(
        PdGains { kp1: 30.0, kd1: 0.05, kp2: 200.0, kd2: 1.0, derivative_cutoff: 200.0 },
        DT,
    ))
}

/// A cascade PD of other gains holding the knee off its reference until its torque is steady,
/// then handed over to the safe law by `hand_over`; returns the torque in use before, the first
/// torque after, and how much the torque 20 periods later differs between a knee that stays
/// where it was and one that moves away at 2°/s from the second period on (the motion that
/// faulted, in the hold's case).
fn hand_over(hand_over: impl Fn(&mut JointController, AnyController, &Measurement, &RefSample)) -> (f64, f64, f64) {
    let running = CascadePd::new(PdGains { kp1: 20.0, kd1: 0.08, kp2: 150.0, kd2: 1.5, derivative_cutoff: 150.0 }, DT);
    let mut c = JointController::new(AnyController::Pd(running), 15.0, DT, TRANSFER_S);
    let off = RefSample { d: [0.101, 0.0, 0.0, 0.0, 0.0] };
    let mut m = Measurement { q: 0.1, theta: 0.1005, torque_applied: 0.0 };
    c.reset(&m, &off);
    for _ in 0..500 {
        m.torque_applied = c.step(&m, &off).torque;
    }
    let before = m.torque_applied;
    let hold = RefSample { d: [m.q, 0.0, 0.0, 0.0, 0.0] };
    hand_over(&mut c, pd(), &m, &hold);
    let first = c.step(&m, &hold).torque;
    let (mut still, mut moving) = (c, c);
    let (mut at_rest, mut away) = (0.0, 0.0);
    let speed = 2f64.to_radians();
    for k in 1..=20 {
        let moved = Measurement { q: m.q + speed * k as f64 * DT, theta: m.theta + speed * k as f64 * DT, ..m };
        at_rest = still.step(&m, &hold).torque;
        away = moving.step(&moved, &hold).torque;
    }
    (before, first, away - at_rest)
}

#[test]
fn the_hold_after_a_fault_has_the_safe_laws_full_authority_from_its_first_period() {
    let (before, first, held_response) = hand_over(|c, law, m, r| c.hold_with(law, m, r));
    let (_, blend_first, blended_response) = hand_over(|c, law, m, r| c.switch_to(law, m, r));
    // No step in the torque either way.
    assert!(before.abs() > 0.05, "the law had a torque in use: {before}");
    for t in [first, blend_first] {
        assert!((t - before).abs() < 0.02 * before.abs(), "torque in use {before}, first after the hand-over {t}");
    }
    // The safe law brakes the motion (its torque opposes it) with all of its authority: 20 ms
    // into a 100 ms blend the incoming law has about a tenth of it (3x² − 2x³ at 0.2 is 0.104).
    assert!(held_response < 0.0, "the hold brakes a knee moving away: {held_response}");
    assert!(
        held_response.abs() > 5.0 * blended_response.abs(),
        "the hold answers the motion with {held_response} N·m, a blend with {blended_response} N·m"
    );
}
