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
    /// The torque that was finally asked of the drive for this period (during a transfer the
    /// blend of the outgoing and the incoming law, before the torque limit), for laws that
    /// compare it with what the drive delivered.
    fn requested(&mut self, _torque: f64) {}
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
    /// Whether the law's torque is discontinuous: the conventional SMC's reaching term
    /// k_s sign(s) (eq. 13 with u_m = −k_s sign(s)) switches every few periods, so its torque
    /// has no instantaneous value to hold, only the average of its switching (its equivalent
    /// control), which exists only while it goes on switching.
    fn chatters(&self) -> bool {
        match self {
            AnyController::Smc(c) | AnyController::SmcBl(c) => c.gains().boundary_layer <= 0.0,
            AnyController::Pd(_) | AnyController::Sosmcc(_) => false,
        }
    }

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
}

/// Time constant of the average of the applied torque a transfer from a continuous law holds, s.
pub const TRANSFER_SMOOTHING_S: f64 = 0.02;

/// The range of the transfer time a switch takes (`transfer_s` of exod.toml), s. Shorter than
/// 0.05 s, the incoming law has its full authority before the motor-side swing the outgoing
/// law left has decayed (the motor on the spring rings at ~36 Hz, damped over ~2J/B ≈ 22 ms):
/// into the cascade PD the interaction torque trips at 0.02 and 0.03 s. Longer than 0.5 s, a
/// held torque has the joint for longer than the reference's own changes of torque take; every
/// ordered pair is bumpless at both ends (daemon/tests/switching.rs).
pub const TRANSFER_S_RANGE: (f64, f64) = (0.05, 0.5);

/// One joint's controller as the loop runs it: the active law, its torque limit, SOSMCC's
/// observers kept running while another law is active, and the bumpless transfer.
///
/// A switch between laws (or to new gains) is a transfer of bounded time T (`transfer_s`):
/// the torque is (1 − w)·τ_out + w·τ_in, the incoming law's share w rising from 0 to 1 as
/// 3x² − 2x³ (x = t/T: no step in the torque or its rate at either end), both laws running
/// from the measured state. τ_out, the outgoing law's part, is its torque in use, held (the
/// 20 ms average of the applied torque: a continuous law's last value), unless the outgoing law
/// chatters (the conventional SMC): then it keeps running, and its part is its own switching
/// torque, its chatter fading with its share. Held instead, its average loses the support the
/// switching gave (the cable's friction averages differently when the motor stops swinging)
/// and the knee sags out of the following limit; running a continuous outgoing law instead
/// would mix two feedback loops, and a blend of two stabilising laws need not stabilise (the
/// cascade PD blended with a running SOSMCC oscillates into the interaction limit). The
/// incoming law starts from the estimates in use: SOSMCC from the observers that kept running
/// in the background (or, for new gains, from its own), restarting its super-twisting integral
/// z_m (it integrated a surface the other law did not keep); a baseline from SOSMCC's
/// estimates of the rates, or, for new gains, from its own filters. A switch during a transfer
/// starts a new one from the torque in use then.
///
/// The hold after a fault (stop category 2, [`JointController::hold_with`]) is not a blend: the
/// safe law has its full authority from its first period and only the constant difference from
/// the torque in use fades over T (see [`Handover::Offset`]).
#[derive(Clone, Copy, Debug)]
pub struct JointController {
    law: AnyController,
    /// SOSMCC, stepped every period while another law is active: its observers follow the
    /// joint, so that a switch to it starts from warm estimates.
    background: Option<Sosmcc>,
    torque_limit: f64,
    /// Periods a transfer lasts.
    transfer_periods: u32,
    /// The transfer in progress, if any.
    transfer: Option<Transfer>,
    restart: bool,
    /// The applied torque low-passed over [`TRANSFER_SMOOTHING_S`]: what a transfer holds.
    smoothed: f64,
    smoothing: f64,
}

/// A transfer in progress.
#[derive(Clone, Copy, Debug)]
struct Transfer {
    handover: Handover,
    /// The torque in use when the transfer began.
    held: f64,
    /// Periods done.
    done: u32,
}

/// How a transfer hands the torque over, the incoming law's share w rising as [`blend_weight`].
// Inline, not boxed: exo-control has no heap; the transfer was as large before (the outgoing law).
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug)]
enum Handover {
    /// (1 − w)·τ_out + w·τ_in: a switch asked for while tracking. `outgoing` is the outgoing
    /// law, still running, if it chatters; else its part is the held torque.
    Blend { outgoing: Option<AnyController> },
    /// τ_in + (1 − w)·(τ_held − τ_in,first): the hold after a fault. Blended, the safe law
    /// would brake the motion that faulted with a fraction of its authority for the first
    /// tens of ms (a knee caught at 40°/s ran on into the interaction limit); here it has all
    /// of it from its first period, the faulted law does not run on, and only the constant
    /// difference from the torque in use fades (no step in the torque).
    Offset { offset: Option<f64> },
}

/// The incoming law's share of the torque `x` of the way through a transfer: 3x² − 2x³, which
/// starts and ends with zero rate (the torque's rate has no step at either end).
fn blend_weight(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl JointController {
    /// A joint running `law`, with output limited to ±`torque_limit` N·m, period `dt` and
    /// transfers of `transfer_s` s (at least one period).
    pub fn new(law: AnyController, torque_limit: f64, dt: f64, transfer_s: f64) -> Self {
        Self {
            law,
            background: None,
            torque_limit,
            transfer_periods: (libm::round(transfer_s / dt) as u32).max(1),
            transfer: None,
            restart: false,
            smoothed: 0.0,
            smoothing: libm::exp(-dt / TRANSFER_SMOOTHING_S),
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

    /// Restart the active law (and the background observers) from the measurement, ending any
    /// transfer (e.g. when enabling).
    pub fn reset(&mut self, m: &Measurement, r: &RefSample) {
        self.law.reset(m, r);
        if let Some(b) = self.background.as_mut() {
            b.reset(m, r);
        }
        self.transfer = None;
        self.restart = false;
        self.smoothed = m.torque_applied;
    }

    /// Switch to `law` (another law, or the same law with new gains) at the next step: a
    /// transfer from the law in charge now (see [`JointController`]).
    pub fn switch_to(&mut self, law: AnyController, m: &Measurement, r: &RefSample) {
        let old = self.hand_to(law, m, r);
        let outgoing = old.chatters().then_some(old);
        self.transfer = Some(Transfer { handover: Handover::Blend { outgoing }, held: self.smoothed, done: 0 });
    }

    /// Hand the joint to the safe `law` after a fault (a category-2 hold): full authority from
    /// the next step, the torque in use fading out as an offset over the transfer time
    /// ([`Handover::Offset`]).
    pub fn hold_with(&mut self, law: AnyController, m: &Measurement, r: &RefSample) {
        self.hand_to(law, m, r);
        self.transfer = Some(Transfer { handover: Handover::Offset { offset: None }, held: self.smoothed, done: 0 });
    }

    /// Makes `law` the active one, started from the estimates in use (see [`JointController`]);
    /// returns the law it replaced.
    fn hand_to(&mut self, mut law: AnyController, m: &Measurement, r: &RefSample) -> AnyController {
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
        old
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
            return zero;
        }
        if self.restart {
            self.reset(m, r);
        }
        self.smoothed = self.smoothing * self.smoothed + (1.0 - self.smoothing) * m.torque_applied;
        let (raw, terms) = self.law.step(m, r);
        if let Some(b) = self.background.as_mut() {
            let _ = b.step(m, r);
        }
        if !raw.is_finite() {
            self.restart = true;
            return zero;
        }
        let wanted = match self.transfer.as_mut() {
            Some(t) => {
                t.done += 1;
                let w = blend_weight(f64::from(t.done) / f64::from(self.transfer_periods));
                let wanted = match &mut t.handover {
                    Handover::Blend { outgoing } => {
                        let outgoing = outgoing.as_mut().map_or(t.held, |o| o.step(m, r).0);
                        (1.0 - w) * outgoing + w * raw
                    }
                    Handover::Offset { offset } => raw + (1.0 - w) * *offset.get_or_insert(t.held - raw),
                };
                if t.done >= self.transfer_periods {
                    self.transfer = None;
                }
                wanted
            }
            None => raw,
        };
        if !wanted.is_finite() {
            self.restart = true;
            return zero;
        }
        self.law.requested(wanted);
        if let Some(b) = self.background.as_mut() {
            b.requested(wanted);
        }
        let torque = clamp_sym(wanted, self.torque_limit);
        Output { torque, non_finite: false, saturated: torque != wanted, terms }
    }
}
