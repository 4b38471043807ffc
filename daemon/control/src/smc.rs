//! Conventional sliding-mode control, the paper's second baseline: the surface of eq. 11
//! without the disturbance estimates, and the reaching law ṡ = −k_s sign(s).

use crate::controller::{Controller, Measurement, Terms};
use crate::math::{sign, DirtyDerivative};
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
}

impl Controller for ConventionalSmc {
    fn reset(&mut self, m: &Measurement, _r: &RefSample) {
        self.dq.reset(m.q, 0.0);
        self.dx3.reset(m.theta - m.q, 0.0);
    }

    /// s = c1 e1 + c2 e2 + c3 e3 + e4 with e3 = q̈_r − b1 x3, e4 = q_r⁽³⁾ − b1 x4 (eq. 11
    /// without ẑ0, ẑ1), and the torque that makes ṡ = −k_s sign(s) on the nominal model:
    /// τ = J·((c1 e2 + c2 e3 + c3 e4 + q_r⁽⁴⁾ + k_s sign(s))/b1 + a3 x3).
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        let g = &self.gains;
        let NominalModel { inertia_motor: j, b1, a3 } = g.model;
        let x3 = m.theta - m.q;
        let x2 = self.dq.update(m.q, self.dt);
        let x4 = self.dx3.update(x3, self.dt);
        let e = [r.d[0] - m.q, r.d[1] - x2, r.d[2] - b1 * x3, r.d[3] - b1 * x4];
        let s = g.surface.s(&e);
        let torque = j * ((g.surface.s_dot_known(&e) + r.d[4] + g.k_s * sign(s)) / b1 + a3 * x3);
        (torque, Terms { e1: e[0], s, x2_hat: x2, x4_hat: x4, ..Terms::default() })
    }
}
