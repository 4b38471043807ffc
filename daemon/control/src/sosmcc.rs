//! Second-order sliding-mode composite control (paper section 3): the two finite-time
//! observers (eqs. 8, 9), the surface with the unmatched estimate (eq. 11) and the
//! super-twisting composite torque law (eqs. 10, 13), with an anti-windup keyed to the
//! saturation that really happened.

use crate::controller::{Controller, Measurement, Terms};
use crate::math::sign;
use crate::model::{ActuatorModel, NominalModel};
use crate::observer::{FiniteTimeObserver, ObserverGains};
use crate::reference::RefSample;
use crate::super_twisting::{SuperTwisting, SuperTwistingGains};
use crate::surface::SurfaceGains;

/// Which parts of SOSMCC act: the full law, or one of the ablations that show what each part
/// contributes (`exod simulate` runs all three).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Ablation {
    /// Eqs. 8–13 as they are.
    #[default]
    Full,
    /// The observers' estimates and feed-forward of eq. 13, with the super-twisting u_m of
    /// eq. 10 replaced by the linear surface feedback u_m = −k_lin·s.
    ObserversLinear {
        /// Gain of the linear feedback, 1/s.
        k_lin: f64,
    },
    /// The super-twisting law on the surface without the observers' disturbance estimates
    /// (ẑ0 = ẑ1 = η̂0 = 0 in eqs. 11 and 13; the observers still give x̂2, x̂3, x̂4).
    StaOnly,
}

/// Everything that parameterises SOSMCC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SosmccGains {
    /// Surface coefficients (eq. 11).
    pub surface: SurfaceGains,
    /// Super-twisting gains (eq. 10).
    pub super_twisting: SuperTwistingGains,
    /// Unmatched-disturbance observer (eq. 8).
    pub observer_unmatched: ObserverGains,
    /// Matched-disturbance observer (eq. 9).
    pub observer_matched: ObserverGains,
    /// Nominal model (b1, a3, J).
    pub model: NominalModel,
    /// The drive as the anti-windup sees it.
    pub actuator: ActuatorModel,
    /// Which parts act.
    pub ablation: Ablation,
}

impl SosmccGains {
    /// The paper's gains verbatim (section 5) on the paper's normalisation b1 = 1, a3 = 0.
    pub fn paper(inertia_motor: f64) -> Self {
        Self {
            surface: SurfaceGains::from_poles(2.0, 12.0),
            super_twisting: SuperTwistingGains::PAPER,
            observer_unmatched: ObserverGains::PAPER_UNMATCHED,
            observer_matched: ObserverGains::PAPER_MATCHED,
            model: NominalModel::paper(inertia_motor),
            actuator: ActuatorModel::IDEAL,
            ablation: Ablation::Full,
        }
    }
}

/// Requests remembered: the longest modelled delay plus the period the report lags by.
const HISTORY: usize = ActuatorModel::MAX_DELAY_PERIODS as usize + 2;

/// The SOSMCC law's state.
#[derive(Clone, Copy, Debug)]
pub struct Sosmcc {
    gains: SosmccGains,
    dt: f64,
    unmatched: FiniteTimeObserver,
    matched: FiniteTimeObserver,
    st: SuperTwisting,
    /// The torques asked of the drive, newest first (what the joint controller requested,
    /// before its limit: a limit that acts is a saturation).
    requests: [f64; HISTORY],
    /// The torque the drive reported in the previous period.
    reported_prev: f64,
    /// exp(−dt / T) of the drive's current loop.
    lag_decay: f64,
    /// Whether the last step found the drive short of the request (then z_m was held).
    limited: bool,
    x3_prev: f64,
    x3_measured_prev: f64,
}

impl Sosmcc {
    /// SOSMCC with `gains` at control period `dt`, s.
    pub fn new(gains: SosmccGains, dt: f64) -> Self {
        Self {
            gains,
            dt,
            unmatched: FiniteTimeObserver::new(gains.observer_unmatched),
            matched: FiniteTimeObserver::new(gains.observer_matched),
            st: SuperTwisting::default(),
            requests: [0.0; HISTORY],
            reported_prev: 0.0,
            lag_decay: lag_decay(&gains.actuator, dt),
            limited: false,
            x3_prev: 0.0,
            x3_measured_prev: 0.0,
        }
    }

    /// The gains in use.
    pub fn gains(&self) -> &SosmccGains {
        &self.gains
    }

    /// New gains, keeping the observers' estimates, z_m and the request history: the
    /// estimates stay estimates of the same plant whatever the gains, so a gain change
    /// restarts nothing.
    pub fn set_gains(&mut self, gains: SosmccGains) {
        self.gains = gains;
        self.unmatched.set_gains(gains.observer_unmatched);
        self.matched.set_gains(gains.observer_matched);
        self.lag_decay = lag_decay(&gains.actuator, self.dt);
    }

    /// Continue from `from`'s state (observers, z_m, request history) with these gains.
    pub fn inherit(&mut self, from: &Sosmcc) {
        let gains = self.gains;
        *self = *from;
        self.set_gains(gains);
    }

    /// Take over from the background (the observers ran while another law drove the joint):
    /// keep the observers, restart the super-twisting integral z_m of eq. 10 at 0. While
    /// another law drove the joint, z_m integrated sign(s) of a surface that law did not keep,
    /// and its u_m was never applied: it estimates no perturbation of eq. 14.
    pub fn take_over(&mut self) {
        self.st = SuperTwisting::default();
        self.limited = false;
    }

    /// The unmatched-disturbance observer (eq. 8).
    pub fn observer_unmatched(&self) -> &FiniteTimeObserver {
        &self.unmatched
    }

    /// The matched-disturbance observer (eq. 9).
    pub fn observer_matched(&self) -> &FiniteTimeObserver {
        &self.matched
    }

    /// Whether the last step found the torque the drive delivered short of the request that
    /// produced it (a limit acted; z_m was held in the direction that asks for more).
    pub fn limited(&self) -> bool {
        self.limited
    }

    /// The torque the drive should report now if nothing limited the request that produced
    /// it: that request (`delay_periods` + 1 periods old: the drive latched it at the SYNC
    /// after it was written and held it over the period that just ended) on the drive's
    /// torque grid, through its current loop from what it reported a period ago.
    fn predicted_report(&self) -> f64 {
        let a = &self.gains.actuator;
        let d = (a.delay_periods.min(ActuatorModel::MAX_DELAY_PERIODS) as usize).min(HISTORY - 1);
        let target = quantise(self.requests[d], a.torque_quantum);
        self.lag_decay * self.reported_prev + (1.0 - self.lag_decay) * target
    }
}

fn lag_decay(a: &ActuatorModel, dt: f64) -> f64 {
    if a.torque_lag > 0.0 {
        libm::exp(-dt / a.torque_lag)
    } else {
        0.0
    }
}

fn quantise(x: f64, q: f64) -> f64 {
    if q > 0.0 {
        libm::round(x / q) * q
    } else {
        x
    }
}

impl Controller for Sosmcc {
    /// Start the observers as if the joint were at rest where it is: ẍ2 = ẍ4 = 0 gives
    /// d1 = −b1·x3 (the spring holding gravity) and d2 = a3·x3 − J⁻¹τ (eqs. 2, 3). Starting
    /// them at zero instead would make the first cycles fight a phantom disturbance the size
    /// of gravity, a torque transient at every enable.
    fn reset(&mut self, m: &Measurement, _r: &RefSample) {
        let NominalModel { inertia_motor: j, b1, a3 } = self.gains.model;
        let x3 = m.theta - m.q;
        self.unmatched.reset_with_disturbance(m.q, 0.0, -b1 * x3);
        self.matched.reset_with_disturbance(x3, 0.0, a3 * x3 - m.torque_applied / j);
        self.st = SuperTwisting::default();
        self.requests = [m.torque_applied; HISTORY];
        self.reported_prev = m.torque_applied;
        self.limited = false;
        self.x3_prev = x3;
        self.x3_measured_prev = x3;
    }

    /// One period of eqs. 8–13, with x2 and x4 replaced by the observers' x̂2 and x̂4, x3 by
    /// x̂3, and the nominal model's b1, a3 (b1 = 1, a3 = 0 gives the paper's eq. 13 exactly):
    /// τ = J·((c1 e2 + c2 e3 + c3 e4 + q_r⁽⁴⁾ − u_m)/b1 + a3 x̂3 − η̂0).
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        let g = self.gains;
        let NominalModel { inertia_motor: j, b1, a3 } = g.model;
        let x1 = m.q;
        let x3_measured = m.theta - m.q;
        // Eq. 9 first: it observes x3 with input J⁻¹τ − a3·x3 (τ: the torque applied over the
        // period that just ended). Its x̂3 then stands in for x3 everywhere else: x3 is the
        // difference of two encoders, so it carries the joint encoder's quantisation, which
        // b1 (≈ 10³ s⁻² on a physical shank) and J·a3 ≈ K would pass straight into the
        // surface and the torque.
        let u2 = m.torque_applied / j;
        self.matched.step(x3_measured, u2 - a3 * self.x3_measured_prev, u2 - a3 * x3_measured, self.dt);
        self.x3_measured_prev = x3_measured;
        let x3 = self.matched.measured();
        // Eq. 8: observes x1, input b1·x3.
        self.unmatched.step(x1, b1 * self.x3_prev, b1 * x3, self.dt);
        self.x3_prev = x3;
        let x2 = self.unmatched.rate();
        let x4 = self.matched.rate();
        let (z0, z1, eta0) = match g.ablation {
            Ablation::StaOnly => (0.0, 0.0, 0.0),
            _ => (self.unmatched.disturbance(), self.unmatched.disturbance_rate(), self.matched.disturbance()),
        };

        // Eq. 11 with the unmatched estimate.
        let e = [r.d[0] - x1, r.d[1] - x2, r.d[2] - b1 * x3 - z0, r.d[3] - b1 * x4 - z1];
        let s = g.surface.s(&e);
        // Eq. 10 (or the ablation's linear feedback).
        let u_m = match g.ablation {
            Ablation::ObserversLinear { k_lin } => -k_lin * s,
            _ => self.st.output(&g.super_twisting, s),
        };
        // Eq. 13.
        let sta_torque = -j * u_m / b1;
        let torque = j * ((g.surface.s_dot_known(&e) + r.d[4]) / b1 + a3 * x3 - eta0) + sta_torque;

        // Anti-windup keyed to the saturation that happened: the drive's report against the
        // report the request that produced it should give (delay, torque grid and current
        // loop accounted for). Short of it by more than the grid's rounding, a limit acted:
        // then z_m does not integrate further in the direction that asks for more of it
        // (integrating z_m moves τ by +J k2 sign(s) dt / b1).
        let predicted = self.predicted_report();
        let shortfall = predicted - m.torque_applied;
        let tolerance = 1.01 * g.actuator.torque_quantum + 1e-9 * (1.0 + libm::fabs(predicted));
        self.limited = libm::fabs(shortfall) > tolerance;
        self.reported_prev = m.torque_applied;
        if matches!(g.ablation, Ablation::ObserversLinear { .. }) {
            self.st.z_m = 0.0;
        } else if !(self.limited && sign(shortfall) == sign(s)) {
            self.st.advance(&g.super_twisting, s, self.dt);
        }
        // Until the joint controller says what it asked for, assume the law's torque.
        self.requests.copy_within(0..HISTORY - 1, 1);
        self.requests[0] = torque;

        let terms = Terms {
            e1: e[0],
            s,
            u_m,
            z_m: self.st.z_m,
            x2_hat: x2,
            x4_hat: x4,
            z0_hat: z0,
            z1_hat: z1,
            eta0_hat: eta0,
            sta_torque,
        };
        (torque, terms)
    }

    fn requested(&mut self, torque: f64) {
        self.requests[0] = torque;
    }
}
