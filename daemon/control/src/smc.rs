//! Conventional sliding-mode control, the paper's second baseline: the surface of eq. 11
//! without the disturbance estimates, and the reaching law ṡ = −k_s sign(s); and the
//! boundary-layer SMC practitioners use instead, ṡ = −k_s sat(s/φ).

use crate::controller::{Controller, Measurement, Terms};
use crate::math::{sign, DirtyDerivative};

/// sign(s) (φ = 0) or sat(s/φ), the reaching law's switching function.
#[inline]
fn switching(s: f64, phi: f64) -> f64 {
    if phi > 0.0 {
        (s / phi).clamp(-1.0, 1.0)
    } else {
        sign(s)
    }
}
use crate::model::NominalModel;
use crate::reference::RefSample;
use crate::surface::SurfaceGains;

/// Gains of the conventional SMC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SmcGains {
    /// Surface coefficients (eq. 11).
    pub surface: SurfaceGains,
    /// Reaching-law gain k_s (ṡ = −k_s sign(s)).
    pub k_s: f64,
    /// Width φ of the boundary layer, in units of s (0: the conventional sign(s)). Inside
    /// |s| < φ the reaching law is the linear −(k_s/φ)·s: no chattering, a band of width φ.
    pub boundary_layer: f64,
    /// Cut-off of the velocity filters, rad/s.
    pub velocity_cutoff: f64,
    /// Nominal model (b1, a3, J).
    pub model: NominalModel,
}

/// The conventional SMC's state: filtered velocities of q and x3 (no observers).
#[derive(Clone, Copy, Debug)]
pub struct ConventionalSmc {
    gains: SmcGains,
    dt: f64,
    dq: DirtyDerivative,
    dx3: DirtyDerivative,
}

impl ConventionalSmc {
    /// SMC with `gains` at period `dt`.
    pub fn new(gains: SmcGains, dt: f64) -> Self {
        let d = DirtyDerivative::new(gains.velocity_cutoff, dt);
        Self { gains, dt, dq: d, dx3: d }
    }

    /// The gains in use.
    pub fn gains(&self) -> &SmcGains {
        &self.gains
    }

    /// The filters' state, for the gain checker's linearisation.
    pub(crate) fn filter_state(&self) -> [f64; 4] {
        let ([a0, a1], [b0, b1]) = (self.dq.state(), self.dx3.state());
        [a0, a1, b0, b1]
    }

    /// Set the filters' state.
    pub(crate) fn set_filter_state(&mut self, s: [f64; 4]) {
        self.dq.set_state([s[0], s[1]]);
        self.dx3.set_state([s[2], s[3]]);
    }

    /// Start the velocity filters at q̇ = `x2`, θ̇ − q̇ = `x4` (estimates from elsewhere).
    pub fn seed_rates(&mut self, m: &Measurement, x2: f64, x4: f64) {
        self.dq.reset(m.q, x2);
        self.dx3.reset(m.theta - m.q, x4);
    }

    /// Continue from `from`'s velocity filters with these gains.
    pub fn inherit(&mut self, from: &ConventionalSmc) {
        let gains = self.gains;
        *self = *from;
        self.set_gains(gains);
    }

    /// New gains, keeping the filtered velocities (re-tuned to the new cut-off).
    pub fn set_gains(&mut self, gains: SmcGains) {
        self.gains = gains;
        self.dq.set_cutoff(gains.velocity_cutoff, self.dt);
        self.dx3.set_cutoff(gains.velocity_cutoff, self.dt);
    }
}

impl Controller for ConventionalSmc {
    fn reset(&mut self, m: &Measurement, _r: &RefSample) {
        self.dq.reset(m.q, 0.0);
        self.dx3.reset(m.theta - m.q, 0.0);
    }

    /// s = c1 e1 + c2 e2 + c3 e3 + e4 with e3 = q̈_r − b1 x3, e4 = q_r⁽³⁾ − b1 x4 (eq. 11
    /// without ẑ0, ẑ1), and the torque that makes ṡ = −k_s sign(s) (or −k_s sat(s/φ)) on the
    /// nominal model (eq. 13 with u_m = −k_s sign(s), η̂0 = 0):
    /// τ = J·((c1 e2 + c2 e3 + c3 e4 + q_r⁽⁴⁾ + k_s sign(s))/b1 + a3 x3).
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        let g = &self.gains;
        let NominalModel { inertia_motor: j, b1, a3 } = g.model;
        let x3 = m.theta - m.q;
        let x2 = self.dq.update(m.q, self.dt);
        let x4 = self.dx3.update(x3, self.dt);
        let e = [r.d[0] - m.q, r.d[1] - x2, r.d[2] - b1 * x3, r.d[3] - b1 * x4];
        let s = g.surface.s(&e);
        let torque = j * ((g.surface.s_dot_known(&e) + r.d[4] + g.k_s * switching(s, g.boundary_layer)) / b1 + a3 * x3);
        (torque, Terms { e1: e[0], s, x2_hat: x2, x4_hat: x4, ..Terms::default() })
    }
}
