//! Cascade PD, the paper's first baseline: an outer PD on the joint error gives the desired
//! motor angle, an inner PD on the motor-angle error gives the torque.

use crate::controller::{Controller, Measurement, Terms};
use crate::math::DirtyDerivative;
use crate::reference::RefSample;

/// Gains of the cascade PD (SI: kp1 rad/rad, kd1 s, kp2 N·m/rad, kd2 N·m·s/rad).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PdGains {
    /// Outer proportional gain.
    pub kp1: f64,
    /// Outer derivative gain, s.
    pub kd1: f64,
    /// Inner proportional gain, N·m/rad.
    pub kp2: f64,
    /// Inner derivative gain, N·m·s/rad.
    pub kd2: f64,
    /// Cut-off of the derivative filters, rad/s.
    pub derivative_cutoff: f64,
}

/// The cascade PD's state: the two error-derivative filters.
#[derive(Clone, Copy, Debug)]
pub struct CascadePd {
    gains: PdGains,
    dt: f64,
    d_outer: DirtyDerivative,
    d_inner: DirtyDerivative,
}

impl CascadePd {
    /// Cascade PD with `gains` at period `dt`.
    pub fn new(gains: PdGains, dt: f64) -> Self {
        let d = DirtyDerivative::new(gains.derivative_cutoff, dt);
        Self { gains, dt, d_outer: d, d_inner: d }
    }

    /// The gains in use.
    pub fn gains(&self) -> &PdGains {
        &self.gains
    }

    /// New gains, keeping the derivative filters' state (re-tuned to the new cut-off).
    pub fn set_gains(&mut self, gains: PdGains) {
        self.gains = gains;
        self.d_outer.set_cutoff(gains.derivative_cutoff, self.dt);
        self.d_inner.set_cutoff(gains.derivative_cutoff, self.dt);
    }

    /// The filters' state, for the gain checker's linearisation.
    pub(crate) fn filter_state(&self) -> [f64; 4] {
        let ([a0, a1], [b0, b1]) = (self.d_outer.state(), self.d_inner.state());
        [a0, a1, b0, b1]
    }

    /// Set the filters' state.
    pub(crate) fn set_filter_state(&mut self, s: [f64; 4]) {
        self.d_outer.set_state([s[0], s[1]]);
        self.d_inner.set_state([s[2], s[3]]);
    }

    /// Start the derivative filters from q̇ = `x2`, θ̇ − q̇ = `x4` (estimates from elsewhere):
    /// ė = q̇_r − q̇, ε̇ = θ̇_d − θ̇ with θ̇_d ≈ q̇_r + kp1·ė.
    pub fn seed_rates(&mut self, m: &Measurement, r: &RefSample, x2: f64, x4: f64) {
        let e = r.d[0] - m.q;
        let de = r.d[1] - x2;
        self.d_outer.reset(e, de);
        let eps = r.d[0] + self.gains.kp1 * e - m.theta;
        self.d_inner.reset(eps, r.d[1] + self.gains.kp1 * de - (x2 + x4));
    }

    /// Continue from `from`'s derivative filters with these gains.
    pub fn inherit(&mut self, from: &CascadePd) {
        let gains = self.gains;
        *self = *from;
        self.set_gains(gains);
    }

    fn motor_setpoint(&mut self, m: &Measurement, r: &RefSample) -> (f64, f64) {
        let e = r.d[0] - m.q;
        let de = self.d_outer.update(e, self.dt);
        (e, r.d[0] + self.gains.kp1 * e + self.gains.kd1 * de)
    }
}

impl Controller for CascadePd {
    fn reset(&mut self, m: &Measurement, r: &RefSample) {
        let e = r.d[0] - m.q;
        self.d_outer.reset(e, 0.0);
        let theta_d = r.d[0] + self.gains.kp1 * e;
        self.d_inner.reset(theta_d - m.theta, 0.0);
    }

    /// θ_d = q_r + kp1 e + kd1 ė (outer, e = q_r − q), τ = kp2 ε + kd2 ε̇ (inner,
    /// ε = θ_d − θ): the paper's cascade PD (section 5, "the inner ring PD controller to get
    /// the desired motor rotation angle, and then ... the outer ring PD controller to get the
    /// motor output torque"; no equation number). The reference feeds forward into θ_d so
    /// that, unloaded, the motor moves with the reference and the outer loop only corrects.
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        let (e, theta_d) = self.motor_setpoint(m, r);
        let eps = theta_d - m.theta;
        let deps = self.d_inner.update(eps, self.dt);
        let torque = self.gains.kp2 * eps + self.gains.kd2 * deps;
        (torque, Terms { e1: e, ..Terms::default() })
    }
}
