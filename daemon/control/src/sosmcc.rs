//! Second-order sliding-mode composite control (paper section 3): the two finite-time
//! observers (eqs. 8, 9), the surface with the unmatched estimate (eq. 11) and the
//! super-twisting composite torque law (eqs. 10, 13).

use crate::controller::{Controller, Measurement, Terms};
use crate::math::sign;
use crate::model::NominalModel;
use crate::observer::{FiniteTimeObserver, ObserverGains};
use crate::reference::RefSample;
use crate::super_twisting::{SuperTwisting, SuperTwistingGains};
use crate::surface::SurfaceGains;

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
        }
    }
}

/// The SOSMCC law's state.
#[derive(Clone, Copy, Debug)]
pub struct Sosmcc {
    gains: SosmccGains,
    dt: f64,
    unmatched: FiniteTimeObserver,
    matched: FiniteTimeObserver,
    st: SuperTwisting,
    last_requested: f64,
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
            last_requested: 0.0,
            x3_prev: 0.0,
            x3_measured_prev: 0.0,
        }
    }

    /// The gains in use.
    pub fn gains(&self) -> &SosmccGains {
        &self.gains
    }

    /// The unmatched-disturbance observer (eq. 8).
    pub fn observer_unmatched(&self) -> &FiniteTimeObserver {
        &self.unmatched
    }

    /// The matched-disturbance observer (eq. 9).
    pub fn observer_matched(&self) -> &FiniteTimeObserver {
        &self.matched
    }
}

impl Controller for Sosmcc {
    /// Start the observers as if the joint were at rest where it is: ẍ2 = ẍ4 = 0 gives
    /// d1 = −b1·x3 (the spring holding gravity) and d2 = a3·x3 − J⁻¹τ. Starting them at zero
    /// instead would make the first cycles fight a phantom disturbance the size of gravity, a
    /// torque transient at every enable and every switch to SOSMCC.
    fn reset(&mut self, m: &Measurement, _r: &RefSample) {
        let NominalModel { inertia_motor: j, b1, a3 } = self.gains.model;
        let x3 = m.theta - m.q;
        self.unmatched.reset_with_disturbance(m.q, 0.0, -b1 * x3);
        self.matched.reset_with_disturbance(x3, 0.0, a3 * x3 - m.torque_applied / j);
        self.st = SuperTwisting::default();
        self.last_requested = m.torque_applied;
        self.x3_prev = m.theta - m.q;
        self.x3_measured_prev = self.x3_prev;
    }

    /// One period of eqs. 8–13, with x2 and x4 replaced by the observers' x̂2 and x̂4 and the
    /// nominal model's b1, a3 (b1 = 1, a3 = 0 gives the paper's eq. 13 exactly):
    /// τ = J·((c1 e2 + c2 e3 + c3 e4 + q_r⁽⁴⁾ − u_m)/b1 + a3 x3 − η̂0).
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        let g = &self.gains;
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
        let z0 = self.unmatched.disturbance();
        let z1 = self.unmatched.disturbance_rate();
        let x4 = self.matched.rate();
        let eta0 = self.matched.disturbance();

        // Eq. 11 with the unmatched estimate.
        let e = [r.d[0] - x1, r.d[1] - x2, r.d[2] - b1 * x3 - z0, r.d[3] - b1 * x4 - z1];
        let s = g.surface.s(&e);
        // Eq. 10.
        let u_m = self.st.output(&g.super_twisting, s);
        // Eq. 13.
        let torque = j * ((g.surface.s_dot_known(&e) + r.d[4] - u_m) / b1 + a3 * x3 - eta0);

        // Anti-windup: when the torque applied fell short of what was asked (a limit acted,
        // or the drive is disabled), do not integrate z_m further in the direction that
        // asks for more of it (integrating z_m moves τ by +J k2 sign(s) dt / b1).
        let shortfall = self.last_requested - m.torque_applied;
        let limited = libm::fabs(shortfall) > 1e-9 * (1.0 + libm::fabs(self.last_requested));
        if !(limited && sign(shortfall) == sign(s)) {
            self.st.advance(&g.super_twisting, s, self.dt);
        }
        self.last_requested = torque;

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
        };
        (torque, terms)
    }
}
