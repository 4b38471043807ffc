//! The one controller interface shared by SOSMCC and its baselines, and the per-joint wrapper
//! that makes switching bumpless and keeps the output finite and bounded.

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
    /// The super-twisting term's part of the torque, −J·u_m/b1 (eq. 13), N·m.
    pub sta_torque: f64,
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
    /// The torque that was finally asked of the drive for this period (the law's own plus any
    /// transfer offset, before the torque limit), for laws that compare it with what the
    /// drive delivered.
    fn requested(&mut self, _torque: f64) {}
    /// Move the law's internal state so that its torque is `dtau` higher from now on (a
    /// switch starts from the torque in use); false if the law has no state that can.
    fn absorb(&mut self, _dtau: f64) -> bool {
        false
    }
}

/// Which law a joint runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerKind {
    /// Cascade PD (the paper's first baseline).
    Pd,
    /// Conventional sliding-mode control (the second baseline).
    Smc,
    /// Sliding-mode control with a boundary layer (what practitioners use).
    SmcBl,
    /// Second-order sliding-mode composite control (the paper's method).
    Sosmcc,
}

impl ControllerKind {
    /// Every law, baselines first.
    pub const ALL: [ControllerKind; 4] =
        [ControllerKind::Pd, ControllerKind::Smc, ControllerKind::SmcBl, ControllerKind::Sosmcc];

    /// The law's name in files, commands and reports.
    pub fn name(&self) -> &'static str {
        match self {
            ControllerKind::Pd => "pd",
            ControllerKind::Smc => "smc",
            ControllerKind::SmcBl => "smc_bl",
            ControllerKind::Sosmcc => "sosmcc",
        }
    }
}

/// Any of the laws, statically dispatched (no heap, no vtable).
#[derive(Clone, Copy, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum AnyController {
    /// Cascade PD.
    Pd(CascadePd),
    /// Conventional SMC.
    Smc(ConventionalSmc),
    /// Boundary-layer SMC.
    SmcBl(ConventionalSmc),
    /// SOSMCC.
    Sosmcc(Sosmcc),
}

impl AnyController {
    /// Which law this is.
    pub fn kind(&self) -> ControllerKind {
        match self {
            AnyController::Pd(_) => ControllerKind::Pd,
            AnyController::Smc(_) => ControllerKind::Smc,
            AnyController::SmcBl(_) => ControllerKind::SmcBl,
            AnyController::Sosmcc(_) => ControllerKind::Sosmcc,
        }
    }

    /// Take over the running state of `from` if it is the same law (a gain change): filters,
    /// observers and integrator continue; returns whether it did.
    fn inherit(&mut self, from: &AnyController) -> bool {
        match (self, from) {
            (AnyController::Pd(a), AnyController::Pd(b)) => a.inherit(b),
            // The two SMCs share their surface and filters: either continues from the other's.
            (AnyController::Smc(a) | AnyController::SmcBl(a), AnyController::Smc(b) | AnyController::SmcBl(b)) => {
                a.inherit(b)
            }
            (AnyController::Sosmcc(a), AnyController::Sosmcc(b)) => a.inherit(b),
            _ => return false,
        }
        true
    }
}

impl AnyController {
    /// After a reset, start the baselines' velocity filters from SOSMCC's estimates of q̇ and
    /// θ̇ − q̇ instead of from rest (the joint is moving when a switch comes).
    fn seed_rates(&mut self, m: &Measurement, r: &RefSample, x2: f64, x4: f64) {
        match self {
            AnyController::Pd(c) => c.seed_rates(m, r, x2, x4),
            AnyController::Smc(c) | AnyController::SmcBl(c) => c.seed_rates(m, x2, x4),
            AnyController::Sosmcc(_) => {}
        }
    }
}

impl Controller for AnyController {
    fn reset(&mut self, m: &Measurement, r: &RefSample) {
        match self {
            AnyController::Pd(c) => c.reset(m, r),
            AnyController::Smc(c) | AnyController::SmcBl(c) => c.reset(m, r),
            AnyController::Sosmcc(c) => c.reset(m, r),
        }
    }
    fn step(&mut self, m: &Measurement, r: &RefSample) -> (f64, Terms) {
        match self {
            AnyController::Pd(c) => c.step(m, r),
            AnyController::Smc(c) | AnyController::SmcBl(c) => c.step(m, r),
            AnyController::Sosmcc(c) => c.step(m, r),
        }
    }
    fn requested(&mut self, torque: f64) {
        if let AnyController::Sosmcc(c) = self {
            c.requested(torque)
        }
    }
    fn absorb(&mut self, dtau: f64) -> bool {
        match self {
            AnyController::Sosmcc(c) => c.absorb(dtau),
            _ => false,
        }
    }
}

/// Time constant of the torque average a live switch starts from, s.
pub const TRANSFER_SMOOTHING_S: f64 = 0.02;

/// One joint's controller as the loop runs it: the active law, its torque limit, SOSMCC's
/// observers kept running while another law is active, and the bumpless transfer.
///
/// A switch between laws (or to new gains) is bumpless: the torque right after it is the
/// torque the old law was giving, on average over the last 20 ms (a chattering law has no
/// meaningful instantaneous value: starting from one of its peaks and holding it while it
/// decays would wind the spring; for a smooth law the average is its last value). The new law
/// starts from the estimates in use: SOSMCC from the observers that kept running in the
/// background (or, for new gains, from its own), a baseline with new gains from its own
/// filters; SOSMCC taken over from the background restarts its super-twisting integral z_m
/// (it integrated a surface the other law did not keep). SOSMCC takes the difference between
/// that torque and its own first torque into its matched-disturbance estimate η̂0, which its
/// observer then removes at its own speed ([`Sosmcc`]'s `absorb`: eqs. 9, 13, 14); the
/// baselines, without such a state, carry it as an offset that decays with time constant
/// `transfer_tau`.
#[derive(Clone, Copy, Debug)]
pub struct JointController {
    law: AnyController,
    /// SOSMCC, stepped every period while another law is active: its observers follow the
    /// joint, so that a switch to it starts from warm estimates.
    background: Option<Sosmcc>,
    torque_limit: f64,
    transfer_decay: f64,
    offset: f64,
    pending_transfer: bool,
    restart: bool,
    /// The output torque low-passed over ~20 ms: where a transfer starts from.
    smoothed: f64,
    smoothing: f64,
    /// The last output torque (where the 20 ms average restarts from).
    last: f64,
}

impl JointController {
    /// A joint running `law`, with output limited to ±`torque_limit` N·m, period `dt` and
    /// bumpless transfer time constant `transfer_tau` s.
    pub fn new(law: AnyController, torque_limit: f64, dt: f64, transfer_tau: f64) -> Self {
        let transfer_decay = if transfer_tau > 0.0 { libm::exp(-dt / transfer_tau) } else { 0.0 };
        Self {
            law,
            background: None,
            torque_limit,
            transfer_decay,
            offset: 0.0,
            pending_transfer: false,
            restart: false,
            smoothed: 0.0,
            smoothing: libm::exp(-dt / TRANSFER_SMOOTHING_S),
            last: 0.0,
        }
    }

    /// The same, with `observers` (a SOSMCC instance) run in the background whenever the
    /// active law is not SOSMCC.
    pub fn with_observers(mut self, observers: Sosmcc) -> Self {
        if self.law.kind() != ControllerKind::Sosmcc {
            self.background = Some(observers);
        }
        self
    }

    /// The active law.
    pub fn law(&self) -> &AnyController {
        &self.law
    }

    /// SOSMCC's state whichever law is active (the active law or the background observers).
    pub fn sosmcc(&self) -> Option<&Sosmcc> {
        match &self.law {
            AnyController::Sosmcc(s) => Some(s),
            _ => self.background.as_ref(),
        }
    }

    /// Restart the active law (and the background observers) from the measurement with no
    /// offset (e.g. when enabling).
    pub fn reset(&mut self, m: &Measurement, r: &RefSample) {
        self.law.reset(m, r);
        if let Some(b) = self.background.as_mut() {
            b.reset(m, r);
        }
        self.offset = 0.0;
        self.pending_transfer = false;
        self.restart = false;
        self.smoothed = m.torque_applied;
        self.last = m.torque_applied;
    }

    /// Switch to `law` (another law, or the same law with new gains) at the next step,
    /// bumplessly with respect to the torque this controller has been giving.
    pub fn switch_to(&mut self, mut law: AnyController, m: &Measurement, r: &RefSample) {
        let running = match (&law, &self.background) {
            (AnyController::Sosmcc(_), Some(b)) if self.law.kind() != ControllerKind::Sosmcc => {
                let mut b = *b;
                b.take_over();
                AnyController::Sosmcc(b)
            }
            _ => self.law,
        };
        if !law.inherit(&running) {
            law.reset(m, r);
            let observers = match &running {
                AnyController::Sosmcc(s) => Some(s),
                _ => self.background.as_ref(),
            };
            if let Some(o) = observers {
                law.seed_rates(m, r, o.observer_unmatched().rate(), o.observer_matched().rate());
            }
        }
        let old = core::mem::replace(&mut self.law, law);
        self.background = match (old, law.kind()) {
            (_, ControllerKind::Sosmcc) => None,
            (AnyController::Sosmcc(s), _) => Some(s),
            _ => self.background,
        };
        self.pending_transfer = true;
    }

    /// New gains for a law that is not active: SOSMCC's go to the background observers at
    /// once (their estimates kept); the others' only matter at a switch, which brings them.
    pub fn store_inactive(&mut self, law: &AnyController) {
        if let (AnyController::Sosmcc(new), Some(b)) = (law, self.background.as_mut()) {
            b.set_gains(*new.gains());
        }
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
            self.last = 0.0;
            return zero;
        }
        if self.restart {
            self.reset(m, r);
        }
        let (raw, terms) = self.law.step(m, r);
        if let Some(b) = self.background.as_mut() {
            let _ = b.step(m, r);
        }
        if !raw.is_finite() {
            self.restart = true;
            self.last = 0.0;
            return zero;
        }
        let mut raw = raw;
        if self.pending_transfer {
            // Start from the torque in use: the old law's 20 ms average. The law's own torque
            // from now on is `target` if its state took the difference (from the next period
            // its state carries it), else its raw torque plus a decaying offset.
            let target = self.smoothed;
            if self.law.absorb(target - raw) {
                raw = target;
            }
            self.offset = target - raw;
            self.pending_transfer = false;
        } else {
            self.offset *= self.transfer_decay;
        }
        let wanted = raw + self.offset;
        if !wanted.is_finite() {
            self.restart = true;
            self.last = 0.0;
            return zero;
        }
        self.law.requested(wanted);
        if let Some(b) = self.background.as_mut() {
            b.requested(wanted);
        }
        let torque = clamp_sym(wanted, self.torque_limit);
        self.smoothed = self.smoothing * self.smoothed + (1.0 - self.smoothing) * torque;
        self.last = torque;
        Output { torque, non_finite: false, saturated: torque != wanted, terms }
    }
}
