//! SOSMCC's torque law (eq. 13) on the exact model: it makes ṡ = u_m (eq. 14 with perfect
//! estimates), and its anti-windup acts on real saturation only.

use exo_control::controller::{AnyController, Controller, JointController, Measurement};
use exo_control::model::{ActuatorModel, NominalModel};
use exo_control::observer::{Exponents, ObserverGains};
use exo_control::sosmcc::{Sosmcc, SosmccGains};
use exo_control::super_twisting::SuperTwistingGains;
use exo_control::surface::SurfaceGains;
use exo_control::Reference;

const J: f64 = 2.2e-3;
const K: f64 = 114.59;
const M: f64 = 0.1088;

fn gains(actuator: ActuatorModel) -> SosmccGains {
    let obs = |l: [f64; 5], w: f64| {
        ObserverGains { lambda: l, exponents: Exponents::Homogeneous { gamma: -0.02 }, substeps: 10 }.scaled(w)
    };
    SosmccGains {
        surface: SurfaceGains::from_poles(16.0, 96.0),
        super_twisting: SuperTwistingGains { k1: 500.0, k2: 1e5, k3: 1.0 },
        observer_unmatched: obs([162.0, 297.0, 216.0, 78.0, 17.0], 40.0),
        observer_matched: obs([81.0, 108.0, 164.0, 66.0, 16.0], 160.0),
        model: NominalModel::physical(J, K, M),
        actuator,
        ablation: Default::default(),
    }
}

/// The exact model of eqs. 2, 3 with b1 = K/M, a3 = K/J + K/M and no disturbance, advanced by
/// `dt` under a constant torque (RK4).
fn exact_step(x: [f64; 4], tau: f64, dt: f64) -> [f64; 4] {
    let (b1, a3) = (K / M, K / J + K / M);
    let f = |x: [f64; 4]| [x[1], b1 * x[2], x[3], tau / J - a3 * x[2]];
    let n = 20;
    let h = dt / n as f64;
    let mut x = x;
    for _ in 0..n {
        let add = |a: [f64; 4], k: [f64; 4], s: f64| -> [f64; 4] { core::array::from_fn(|i| a[i] + s * k[i]) };
        let k1 = f(x);
        let k2 = f(add(x, k1, 0.5 * h));
        let k3 = f(add(x, k2, 0.5 * h));
        let k4 = f(add(x, k3, h));
        x = core::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
    }
    x
}

/// On the exact model, with the torque acting at once and exact measurements, eq. 13 gives
/// ṡ = u_m (eq. 14 with the estimation errors gone): the change of s over each period is
/// dt·u_m of that period, to within 2 % of u_m's size, from a 1° start (u_m large) through
/// convergence.
#[test]
fn torque_law_makes_s_dot_equal_u_m_on_the_exact_model() {
    let dt = 1e-4;
    let ideal = ActuatorModel { delay_periods: 0, torque_quantum: 0.0, torque_lag: 0.0 };
    let mut law = Sosmcc::new(gains(ideal), dt);
    let r = Reference::constant(0.0);
    let mut x = [1f64.to_radians(), 0.0, 0.0, 0.0];
    law.reset(&Measurement { q: x[0], theta: x[0] + x[2], torque_applied: 0.0 }, &r.sample(0.0));
    let mut tau = 0.0;
    let mut prev: Option<(f64, f64)> = None;
    let (mut residual, mut size, mut n) = (0.0f64, 0.0f64, 0);
    for k in 0..20_000 {
        let t = k as f64 * dt;
        let m = Measurement { q: x[0], theta: x[0] + x[2], torque_applied: tau };
        let (torque, terms) = law.step(&m, &r.sample(t));
        // From 0.2 s the observers (started from rest at the true state) have settled.
        if let Some((s_prev, u_prev)) = prev {
            if t > 0.2 {
                let s_dot = (terms.s - s_prev) / dt;
                residual = residual.max((s_dot - u_prev).abs());
                size = size.max(u_prev.abs());
                n += 1;
            }
        }
        prev = Some((terms.s, terms.u_m));
        tau = torque;
        x = exact_step(x, tau, dt);
    }
    assert!(n > 0 && size > 1e3, "u_m must be exercised: max |u_m| = {size}");
    assert!(residual < 0.02 * size, "max |ds/dt - u_m| = {residual} vs max |u_m| = {size}");
}

/// The anti-windup holds z_m only when the drive really fell short of the request: a drive that
/// latches one period later, puts the torque on its 7.5 mN·m grid and delivers it through a
/// 0.5 ms current loop never reads as a saturation, however the requests move; the same drive
/// behind a ±0.2 N·m limit does, and only while the limit acts.
#[test]
fn anti_windup_sees_only_real_saturation() {
    let dt = 1e-3;
    let actuator = ActuatorModel { delay_periods: 1, torque_quantum: 0.0075, torque_lag: 5e-4 };
    for limit in [f64::INFINITY, 0.2] {
        let law = AnyController::Sosmcc(Sosmcc::new(gains(actuator), dt));
        // The joint controller's own limit out of the way: only the drive limits here.
        let mut c = JointController::new(law, 1e9, dt, 0.2);
        // A reference that swings fast: the requests move by up to ~1 N·m per period.
        let r = Reference::from_degrees(0.0, &[(2.0, 20.0, 0.0), (0.5, 90.0, 1.0)]).unwrap();
        let m0 = Measurement { q: 0.0, theta: 0.0, torque_applied: 0.0 };
        c.reset(&m0, &r.sample(0.0));
        let (mut queue, mut actual) = ([0.0f64; 2], 0.0f64);
        let a = (-dt / 5e-4f64).exp();
        let (mut limited, mut limiting, mut peak) = (0, 0, 0.0f64);
        for k in 0..3000 {
            // The drive: what was written two cycles ago (latched one period later), limited,
            // on the grid, through the lag; reported on the grid.
            let target = (queue[0].clamp(-limit, limit) / 0.0075).round() * 0.0075;
            limiting += usize::from(queue[0].abs() > limit);
            actual = a * actual + (1.0 - a) * target;
            let reported = (actual / 0.0075).round() * 0.0075;
            let m = Measurement { q: 0.0, theta: 0.0, torque_applied: reported };
            let out = c.step(&m, &r.sample(k as f64 * dt));
            if let AnyController::Sosmcc(s) = c.law() {
                limited += usize::from(s.limited());
            }
            queue = [queue[1], out.torque];
            peak = peak.max(out.torque.abs());
        }
        assert!(peak > 0.5, "the requests must move: peak {peak}");
        if limit.is_infinite() {
            assert_eq!(limited, 0, "no limit acted, yet {limited} periods read as saturated");
        } else {
            assert!(limiting > 100 && limited > limiting / 2, "limit acted {limiting} periods, detected {limited}");
            assert!(limited <= limiting + 2 * 3000 / 100, "detected {limited} vs acting {limiting}");
        }
    }
}
