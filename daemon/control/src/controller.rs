//! The one controller interface shared by SOSMCC and the two baselines, and the per-joint
//! wrapper that makes switching bumpless and keeps the output finite and bounded.

use crate::math::clamp_sym;
use crate::pd::CascadePd;
use crate::reference::RefSample;
use crate::smc::ConventionalSmc;
use crate::sosmcc::Sosmcc;

/// What the controller sees of one joint each cycle (SI, joint side).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Measurement {
    /// Joint angle q = x1, rad.
    pub q: f64,
    /// Motor angle θ referred to the joint, rad (x3 = θ − q).
    pub theta: f64,
    /// The torque that was applied during the period that just ended, N·m (after the
    /// daemon's limits): the matched observer's input J⁻¹τ.
    pub torque_applied: f64,
}

/// Internal terms of a step, for logging and the published state. Terms a controller does not
/// have are 0.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Terms {
    /// Tracking error e1 = q_r − q, rad.
    pub e1: f64,
    /// Sliding variable s (eq. 11).
    pub s: f64,
    /// Super-twisting output u_m (eq. 10).
    pub u_m: f64,
    /// Super-twisting integral state z_m (eq. 10).
    pub z_m: f64,
    /// Estimate x̂2 of q̇, rad/s.
    pub x2_hat: f64,
    /// Estimate x̂4 of θ̇ − q̇, rad/s.
    pub x4_hat: f64,
    /// Estimate ẑ0 of the unmatched disturbance d1, rad/s².
    pub z0_hat: f64,
    /// Estimate ẑ1 of ḋ1, rad/s³.
    pub z1_hat: f64,
    /// Estimate η̂0 of the matched disturbance d2, rad/s².
    pub eta0_hat: f64,
}

/// A controller's output for one cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Output {
    /// Motor torque, N·m, referred to the joint. Always finite.
    pub torque: f64,
    /// Whether the raw law produced a non-finite value this cycle (then `torque` is 0 and the
    /// controller restarted from the measurement).
    pub non_finite: bool,
    /// Whether the torque was limited.
    pub saturated: bool,
    /// Internal terms.
    pub terms: Terms,
}

/// A joint controller: one step per control period.
pub trait Controller {
    /// Restart from the current measurement, as if the joint had been at rest there.
    fn reset(&mut self, m: &Measurement, r: &RefSample);
    /// One control period: the raw torque law and its terms (may be non-finite or unbounded;
    /// [`JointController`] guards the output).
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms);
}

/// Which law a joint runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerKind {
    /// Cascade PD (the paper's first baseline).
    Pd,
    /// Conventional sliding-mode control (the second baseline).
    Smc,
    /// Second-order sliding-mode composite control (the paper's method).
    Sosmcc,
}

/// Any of the three laws, statically dispatched (no heap, no vtable).
#[derive(Clone, Copy, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum AnyController {
    /// Cascade PD.
    Pd(CascadePd),
    /// Conventional SMC.
    Smc(ConventionalSmc),
    /// SOSMCC.
    Sosmcc(Sosmcc),
}

impl AnyController {
    /// Which law this is.
    pub fn kind(&self) -> ControllerKind {
        match self {
            AnyController::Pd(_) => ControllerKind::Pd,
            AnyController::Smc(_) => ControllerKind::Smc,
            AnyController::Sosmcc(_) => ControllerKind::Sosmcc,
        }
    }
}

impl Controller for AnyController {
    fn reset(&mut self, m: &Measurement, r: &RefSample) {
        match self {
            AnyController::Pd(c) => c.reset(m, r),
            AnyController::Smc(c) => c.reset(m, r),
            AnyController::Sosmcc(c) => c.reset(m, r),
        }
    }
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        match self {
            AnyController::Pd(c) => c.step(m, r),
            AnyController::Smc(c) => c.step(m, r),
            AnyController::Sosmcc(c) => c.step(m, r),
        }
    }
}

/// Time constant of the torque average a live switch starts from, s.
pub const TRANSFER_SMOOTHING_S: f64 = 0.02;

/// One joint's controller as the loop runs it: the active law, its torque limit, and the
/// bumpless-transfer offset.
///
/// Switching laws live would step the torque (each law has its own internal state), so at a
/// switch the difference between the torque the old law was applying and the new law's first
/// torque is kept as an offset that decays with time constant `transfer_tau`: the motor sees a
/// continuous torque and the new law takes over smoothly. "The torque the old law was applying"
/// is its output averaged over 20 ms: a chattering law (SMC) has no meaningful instantaneous
/// value, and holding one of its peaks for `transfer_tau` would wind the spring.
#[derive(Clone, Copy, Debug)]
pub struct JointController {
    law: AnyController,
    torque_limit: f64,
    transfer_decay: f64,
    offset: f64,
    pending_transfer: bool,
    restart: bool,
    /// The output torque low-passed over ~20 ms: where a transfer starts from.
    smoothed: f64,
    smoothing: f64,
}

impl JointController {
    /// A joint running `law`, with output limited to ±`torque_limit` N·m, period `dt` and
    /// bumpless transfer time constant `transfer_tau` s.
    pub fn new(law: AnyController, torque_limit: f64, dt: f64, transfer_tau: f64) -> Self {
        let transfer_decay = if transfer_tau > 0.0 { libm::exp(-dt / transfer_tau) } else { 0.0 };
        Self {
            law,
            torque_limit,
            transfer_decay,
            offset: 0.0,
            pending_transfer: false,
            restart: false,
            smoothed: 0.0,
            smoothing: libm::exp(-dt / TRANSFER_SMOOTHING_S),
        }
    }

    /// The active law.
    pub fn law(&self) -> &AnyController {
        &self.law
    }

    /// Restart the active law from the measurement with no offset (e.g. when enabling).
    pub fn reset(&mut self, m: &Measurement, r: &RefSample) {
        self.law.reset(m, r);
        self.offset = 0.0;
        self.pending_transfer = false;
        self.restart = false;
    }

    /// Switch to `law` at the next step, bumplessly with respect to the torque this controller
    /// has been giving (its 20 ms average).
    pub fn switch_to(&mut self, mut law: AnyController, m: &Measurement, r: &RefSample) {
        law.reset(m, r);
        self.law = law;
        self.pending_transfer = true;
    }

    /// One control period: a finite torque within ±torque_limit.
    ///
    /// A non-finite measurement gives zero torque without touching the law's state; the law
    /// restarts from the next finite measurement. A finite measurement that still makes the
    /// law produce a non-finite torque also gives zero torque and restarts the law from it.
    pub fn step(&mut self, m: &Measurement, r: &RefSample) -> Output {
        let zero = Output { torque: 0.0, non_finite: true, saturated: false, terms: Terms::default() };
        if !(m.q.is_finite()
            && m.theta.is_finite()
            && m.torque_applied.is_finite()
            && r.d.iter().all(|v| v.is_finite()))
        {
            self.restart = true;
            return zero;
        }
        if self.restart {
            self.reset(m, r);
        }
        let (raw, terms) = self.law.step(m, r);
        if !raw.is_finite() {
            self.restart = true;
            return zero;
        }
        if self.pending_transfer {
            self.offset = self.smoothed - raw;
            self.pending_transfer = false;
        } else {
            self.offset *= self.transfer_decay;
        }
        let wanted = raw + self.offset;
        let torque = clamp_sym(wanted, self.torque_limit);
        self.smoothed = self.smoothing * self.smoothed + (1.0 - self.smoothing) * torque;
        Output { torque, non_finite: false, saturated: torque != wanted, terms }
    }
}
