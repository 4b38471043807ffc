//! The gain checker, for every law: each gain within its documented bounds, and the law stable
//! on the nominal model before it may run.
//!
//! - Cascade PD, SMC and boundary-layer SMC: the closed loop of the law's own code with the
//!   linearised nominal knee (J, K, M, no damping, no gravity), sampled at the control period,
//!   with the actuation delay and the drive's current loop, must have every pole strictly
//!   inside the unit circle ([`closed_loop_poles`]). A continuous-time Routh test would pass any
//!   positive PD gains: what makes kp2 = 10⁴ N·m/rad unstable is the sampling and the delay.
//!   Plain SMC is not linear: its equivalent-control part (k_s = 0) must not diverge, and its
//!   switching torque J·k_s/b1 must fit inside the torque limit (beyond it the law is
//!   bang-bang at the limit).
//! - SOSMCC: the super-twisting conditions (eqs. 24, 25, 29), with φ_max and the bound on |s|
//!   measured on the scenarios (never defaulted: a bound of 0 makes eq. 24 trivially true), a
//!   Routh–Hurwitz test of both observer polynomials (Lemma 2), the surface's poles (eq. 11) and
//!   the torque the super-twisting term asks at the |s| bound.
//!
//! Eqs. 24, 25 and 29 are not invariant under a rescaling of the sliding variable, while the
//! closed loop is: with σ = s/β the super-twisting system of eq. 15 keeps its form with gains
//! k1/√β, k2/β, k3, perturbation bound φ_max/β and |σ| = |s|/β, so the paper's Lyapunov proof
//! (eqs. 16–34) holds for σ whenever the conditions hold for the rescaled gains, for any
//! β > 0. The checker reports the conditions as printed (β = 1) and for the β that satisfies
//! them best; the latter is the verdict. For large k2 eq. 25 as printed asks k1 > k2/√2, which
//! no bounded torque meets; the rescaled form asks k1 > 1.41·√k2, the classical
//! super-twisting proportion.

use crate::controller::{Controller, ControllerKind, Measurement};
use crate::model::{ActuatorModel, NominalModel};
use crate::observer::ObserverGains;
use crate::pd::{CascadePd, PdGains};
use crate::reference::RefSample;
use crate::smc::{ConventionalSmc, SmcGains};
use crate::sosmcc::SosmccGains;
use crate::super_twisting::SuperTwistingGains;
use nalgebra::SMatrix;

/// One checked condition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Condition {
    /// Where it comes from, e.g. "eq. 25" or "bounds".
    pub source: &'static str,
    /// What it asks, in words.
    pub requirement: &'static str,
    /// Whether it holds.
    pub holds: bool,
    /// The checked quantity (e.g. k1).
    pub value: f64,
    /// The bound it is compared with (NaN where a condition has no single bound).
    pub bound: f64,
    /// What the verdict makes of it.
    pub role: Role,
}

/// What a condition decides.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// exod refuses gains that fail it (config, `set-gains`).
    Admission,
    /// The rest of the paper's stability proof (eq. 24 against the measured φ_max): gains that
    /// fail it run, but the proof does not cover them.
    Proof,
    /// Reported for information (the conditions as printed, β = 1).
    Info,
}

impl Condition {
    fn new(source: &'static str, requirement: &'static str, holds: bool, value: f64, bound: f64) -> Self {
        Condition { source, requirement, holds, value, bound, role: Role::Admission }
    }
    fn with_role(mut self, role: Role) -> Self {
        self.role = role;
        self
    }
}

/// Most conditions a report holds.
pub const MAX_CONDITIONS: usize = 20;

/// The checker's verdict on one law's gains: a fixed-capacity list (no allocation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GainReport {
    conditions: [Condition; MAX_CONDITIONS],
    len: usize,
}

impl Default for GainReport {
    fn default() -> Self {
        let c = Condition::new("", "", true, f64::NAN, f64::NAN);
        GainReport { conditions: [c; MAX_CONDITIONS], len: 0 }
    }
}

impl GainReport {
    fn push(&mut self, c: Condition) {
        if self.len < MAX_CONDITIONS {
            self.conditions[self.len] = c;
            self.len += 1;
        }
    }

    /// The conditions checked, in order.
    pub fn conditions(&self) -> &[Condition] {
        &self.conditions[..self.len]
    }

    /// Whether every admission condition holds (exod accepts the gains).
    pub fn all_hold(&self) -> bool {
        self.conditions().iter().all(|c| c.holds || c.role != Role::Admission)
    }

    /// Whether the paper's proof covers the gains too (admission and proof conditions hold).
    pub fn proof_holds(&self) -> bool {
        self.all_hold() && self.conditions().iter().all(|c| c.holds || c.role != Role::Proof)
    }

    /// The first admission condition that fails.
    pub fn first_failure(&self) -> Option<&Condition> {
        self.conditions().iter().find(|c| c.role == Role::Admission && !c.holds)
    }
}

/// The knee the checks linearise about: the controller's nominal J, B, K, M (the load unknown),
/// no cable friction and no gravity (both would only help), sampled at `dt` through `actuator`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckPlant {
    /// Motor-side inertia J, kg·m².
    pub inertia_motor: f64,
    /// Motor-side damping B, N·m·s/rad.
    pub damping_motor: f64,
    /// Spring stiffness K, N·m/rad.
    pub stiffness: f64,
    /// Link inertia M, kg·m².
    pub inertia_link: f64,
    /// Control period, s.
    pub dt: f64,
    /// The drive: delay, torque grid, current loop.
    pub actuator: ActuatorModel,
    /// The law's output limit, N·m.
    pub torque_limit: f64,
}

/// φ_max and the bound on |s| that the super-twisting conditions need, measured on the
/// scenarios (`exod check-gains --measure`), never defaulted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckBounds {
    /// φ_max: bound on |φ| of eq. 15 (the perturbation's derivative plus k3 times it), rad/s⁵.
    pub phi_max: f64,
    /// Largest |s| of the operating region, for eq. 29 (|x1| = |s|^½ there), rad/s³.
    pub s_max: f64,
}

/// Why bounds cannot be used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BoundsError {
    /// φ_max is not a measured positive number: eq. 24 would reduce to k2 > 1/√2.
    PhiMax,
    /// The |s| bound is not a measured positive number: eq. 29 would hold for any k3.
    SMax,
}

impl CheckBounds {
    /// The bounds, refused if they would make a condition trivially true (zero, negative or
    /// not finite).
    pub fn measured(phi_max: f64, s_max: f64) -> Result<Self, BoundsError> {
        if !(phi_max.is_finite() && phi_max > 0.0) {
            return Err(BoundsError::PhiMax);
        }
        if !(s_max.is_finite() && s_max > 0.0) {
            return Err(BoundsError::SMax);
        }
        Ok(CheckBounds { phi_max, s_max })
    }
}

/// One gain's documented range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bound {
    /// The gain.
    pub name: &'static str,
    /// Smallest accepted value.
    pub min: f64,
    /// Largest accepted value.
    pub max: f64,
    /// Why.
    pub why: &'static str,
}

const fn bound(name: &'static str, min: f64, max: f64, why: &'static str) -> Bound {
    Bound { name, min, max, why }
}

/// The cascade PD's gain ranges (SI).
pub const PD_BOUNDS: [Bound; 5] = [
    bound("kp1", 0.0, 1000.0, "rad/rad; beyond, one count of a 14-bit joint encoder moves θ_d by > 20°"),
    bound("kd1", 0.0, 1.0, "s; beyond, the outer derivative dominates kp1 below 1 rad/s"),
    bound("kp2", 0.0, 5000.0, "N·m/rad; beyond 40·K the inner loop is far stiffer than the spring it drives"),
    bound("kd2", 0.0, 100.0, "N·m·s/rad; beyond, the inner damping is 45000× the motor's own B"),
    bound("derivative_cutoff", 1.0, 1e5, "rad/s; also at most the Nyquist rate π/dt"),
];

/// The SMC's (and boundary-layer SMC's) gain ranges.
pub const SMC_BOUNDS: [Bound; 5] = [
    bound("c3", 0.1, 4000.0, "rad/s, the sum of the surface's pole magnitudes: faster is beyond the 1 kHz loop"),
    bound("c1", 1e-6, 1e12, "rad/s³, the product of the surface's poles"),
    bound("k_s", 0.0, 1e9, "rad/s⁴; also J·k_s/b1 at most the torque limit"),
    bound("boundary_layer", 0.0, 1e9, "rad/s³ (units of s); 0 is the conventional sign(s)"),
    bound("velocity_cutoff", 1.0, 1e5, "rad/s; also at most the Nyquist rate π/dt"),
];

/// SOSMCC's gain ranges.
pub const SOSMCC_BOUNDS: [Bound; 6] = [
    bound("k1", 1e-6, 1e9, "(rad/s³)^½/s; also the torque it asks at the |s| bound within the limit"),
    bound("k2", 1e-6, 1e12, "rad/s⁵"),
    bound("k3", 1e-6, 1e3, "1/s; a leak faster than 1000/s forgets z_m within a period"),
    bound("c3", 0.1, 4000.0, "rad/s, the sum of the surface's pole magnitudes"),
    bound("c1", 1e-6, 1e12, "rad/s³, the product of the surface's poles"),
    bound("observer l5", 1e-3, 1e5, "rad/s, the sum of an observer's root magnitudes; also below π/dt"),
];

/// Law `law`'s table of gain ranges (what its check starts with).
pub const fn bounds_table(law: ControllerKind) -> &'static [Bound] {
    match law {
        ControllerKind::Pd => &PD_BOUNDS,
        ControllerKind::Smc | ControllerKind::SmcBl => &SMC_BOUNDS,
        ControllerKind::Sosmcc => &SOSMCC_BOUNDS,
    }
}

/// The rows of law `law`'s bounds table that its tunable gain `gain` (by its wire name,
/// `exo_ipc_types::GainId::name`) enters: most gains are a row themselves; a surface pole
/// through c3 = z + 2ω_p and c1 = z·ω_p² (eq. 11), an observer's bandwidth through its l5.
pub fn bounds_of(law: ControllerKind, gain: &str) -> impl Iterator<Item = &'static Bound> + '_ {
    bounds_table(law).iter().filter(move |b| match gain {
        "surface_z" | "surface_omega_p" => matches!(b.name, "c3" | "c1"),
        "observer_bandwidth1" | "observer_bandwidth2" => b.name == "observer l5",
        "ks" => b.name == "k_s",
        g => b.name == g,
    })
}

fn check_bound(report: &mut GainReport, b: &Bound, value: f64) {
    report.push(Condition::new(
        "bounds",
        b.name,
        value.is_finite() && value >= b.min && value <= b.max,
        value,
        if value < b.min { b.min } else { b.max },
    ));
}

/// Eq. 25's lower bound on k1: (2k2² + 2k2 − 1) / (2√(2k2² − 1)).
pub fn k1_lower_bound(k2: f64) -> f64 {
    (2.0 * k2 * k2 + 2.0 * k2 - 1.0) / (2.0 * libm::sqrt(2.0 * k2 * k2 - 1.0))
}

/// Eq. 29's upper bound on k3 for |x1| = `x1_abs`:
/// 4(k2 + 1)√(2k2² − 1) / ((2k2² + 2k2 − 1)|x1|).
pub fn k3_upper_bound(k2: f64, x1_abs: f64) -> f64 {
    4.0 * (k2 + 1.0) * libm::sqrt(2.0 * k2 * k2 - 1.0) / ((2.0 * k2 * k2 + 2.0 * k2 - 1.0) * x1_abs)
}

/// The super-twisting conditions for the sliding variable normalised by `beta` (σ = s/β):
/// eq. 24 (k2/β > max(1/√2, φ_max/β)), eq. 25 (k1/√β above its bound for k2/β), eq. 29 (k3
/// below its bound for k2/β and |x1| = √(s_max/β)). Returns the three conditions with the
/// values and bounds in the normalised units.
pub fn check_super_twisting(g: &SuperTwistingGains, b: &CheckBounds, beta: f64) -> [Condition; 3] {
    let (k1, k2) = (g.k1 / libm::sqrt(beta), g.k2 / beta);
    let k2_min = libm::fmax(core::f64::consts::FRAC_1_SQRT_2, b.phi_max / beta);
    let k1_min = k1_lower_bound(k2);
    let k3_max = k3_upper_bound(k2, libm::sqrt(libm::fabs(b.s_max / beta)));
    [
        Condition::new("eq. 24", "k2 > max(1/sqrt(2), phi_max)", k2 > k2_min, k2, k2_min),
        Condition::new(
            "eq. 25",
            "k1 > (2 k2^2 + 2 k2 - 1) / (2 sqrt(2 k2^2 - 1))",
            k1_min.is_finite() && k1 > k1_min,
            k1,
            k1_min,
        ),
        Condition::new(
            "eq. 29",
            "0 < k3 < 4 (k2 + 1) sqrt(2 k2^2 - 1) / ((2 k2^2 + 2 k2 - 1) |x1|), |x1| = sqrt(s_max)",
            g.k3 > 0.0 && g.k3 < k3_max,
            g.k3,
            k3_max,
        ),
    ]
}

/// The normalisation β of the sliding variable for which eqs. 24, 25, 29 hold with the
/// largest margin (the smallest of k1/bound25, bound29/k3, k2/bound24 over a logarithmic scan
/// of k2/β from just above 1/√2 to 10⁶), and that margin (> 1: all three hold).
pub fn best_normalisation(g: &SuperTwistingGains, b: &CheckBounds) -> (f64, f64) {
    // (With φ_max = 0 eq. 24 only asks k2/β > 1/√2: the scan then balances eqs. 25 and 29.)
    let mut best = (1.0, f64::NEG_INFINITY);
    if !(g.k2 > 0.0 && g.k2.is_finite()) {
        return best;
    }
    const STEPS: u32 = 4000;
    let (lo, hi) = (libm::log(core::f64::consts::FRAC_1_SQRT_2 * (1.0 + 1e-9)), libm::log(1e6));
    for i in 0..=STEPS {
        let x = libm::exp(lo + (hi - lo) * f64::from(i) / f64::from(STEPS));
        let beta = g.k2 / x;
        let [c24, c25, c29] = check_super_twisting(g, b, beta);
        let margin = libm::fmin(libm::fmin(c24.value / c24.bound, c25.value / c25.bound), c29.bound / c29.value);
        if margin.is_finite() && margin > best.1 {
            best = (beta, margin);
        }
    }
    best
}

/// Whether the polynomial `a` (highest power first) has all roots in the open left half plane,
/// by the Routh–Hurwitz criterion: the first column of the Routh array is all of one sign and
/// non-zero.
pub fn is_hurwitz(a: &[f64; 6]) -> bool {
    if !a.iter().all(|v| v.is_finite()) || a[0] == 0.0 {
        return false;
    }
    const N: usize = 6;
    let mut rows = [[0.0f64; 3]; N];
    for (k, &c) in a.iter().enumerate() {
        rows[k % 2][k / 2] = c;
    }
    for i in 2..N {
        let p = rows[i - 1][0];
        if p == 0.0 {
            return false;
        }
        for j in 0..2 {
            rows[i][j] = (p * rows[i - 2][j + 1] - rows[i - 2][0] * rows[i - 1][j + 1]) / p;
        }
    }
    let s = a[0].signum();
    rows.iter().all(|r| r[0] * s > 0.0)
}

fn hurwitz_condition(source: &'static str, g: &ObserverGains) -> Condition {
    Condition::new(
        source,
        "s^5 + l5 s^4 + l4 s^3 + l3 s^2 + l2 s + l1 Hurwitz (Routh), exponents in (0, 1]",
        is_hurwitz(&g.polynomial()) && g.exponents.values().iter().all(|&v| v > 0.0 && v <= 1.0),
        f64::NAN,
        f64::NAN,
    )
}

/// A bound on the fastest decay rate of an observer: for a Hurwitz polynomial the roots sum to
/// −λ5, so no root's real part is faster than λ5.
fn fastest_root_bound(g: &ObserverGains) -> f64 {
    g.lambda[4]
}

/// The torque a law's discontinuous term can ask for, `torque` N·m, within the drive's `limit`.
fn torque_condition(what: &'static str, torque: f64, limit: f64) -> Condition {
    Condition::new("torque", what, torque.is_finite() && torque <= limit, torque, limit)
}

fn surface_condition(c: &crate::surface::SurfaceGains) -> Condition {
    Condition::new(
        "eq. 11",
        "p^3 + c3 p^2 + c2 p + c1 Hurwitz",
        c.c1 > 0.0 && c.c2 > 0.0 && c.c3 > 0.0 && c.c2 * c.c3 > c.c1,
        f64::NAN,
        f64::NAN,
    )
}

/// The full report for SOSMCC gains: the bounds, eqs. 24 (proof), 25, 29 (admission) for the
/// normalisation that suits eqs. 25 and 29 best, the three as printed (information), both observers (Lemma 2) and their fastest roots
/// against the Nyquist rate, the surface (eq. 11), and the torque the super-twisting term
/// asks at the |s| bound against the torque limit.
pub fn check_sosmcc(g: &SosmccGains, b: &CheckBounds, plant: &CheckPlant) -> GainReport {
    let mut r = GainReport::default();
    let st = g.super_twisting;
    let l5 = libm::fmax(g.observer_unmatched.lambda[4], g.observer_matched.lambda[4]);
    for (bd, v) in SOSMCC_BOUNDS.iter().zip([st.k1, st.k2, st.k3, g.surface.c3, g.surface.c1, l5]) {
        check_bound(&mut r, bd, v);
    }
    // The normalisation that suits eqs. 25 and 29 best (φ_max's part of eq. 24 does not depend
    // on it): these relate the gains to each other and to the |s| bound, and admit them.
    let relations = CheckBounds { phi_max: 0.0, ..*b };
    let (beta, _) = best_normalisation(&st, &relations);
    let [c24, c25, c29] = check_super_twisting(&st, b, beta);
    r.push(c24.with_role(Role::Proof));
    r.push(c25);
    r.push(c29);
    for c in check_super_twisting(&st, b, 1.0) {
        r.push(Condition { source: as_printed(c.source), ..c }.with_role(Role::Info));
    }
    r.push(hurwitz_condition("Lemma 2, observer 1 (eq. 8)", &g.observer_unmatched));
    r.push(hurwitz_condition("Lemma 2, observer 2 (eq. 9)", &g.observer_matched));
    let nyquist = core::f64::consts::PI / plant.dt;
    let fastest = libm::fmax(fastest_root_bound(&g.observer_unmatched), fastest_root_bound(&g.observer_matched));
    r.push(Condition::new(
        "sampling",
        "observers' fastest root (<= l5) below the Nyquist rate pi/dt",
        fastest < nyquist,
        fastest,
        nyquist,
    ));
    r.push(surface_condition(&g.surface));
    let NominalModel { inertia_motor: j, b1, .. } = g.model;
    r.push(torque_condition(
        "super-twisting torque J k1 sqrt(s_max) / b1 within the torque limit",
        j * st.k1 * libm::sqrt(b.s_max) / b1,
        plant.torque_limit,
    ));
    r
}

fn as_printed(source: &'static str) -> &'static str {
    match source {
        "eq. 24" => "eq. 24 as printed",
        "eq. 25" => "eq. 25 as printed",
        _ => "eq. 29 as printed",
    }
}

/// A report with every gain's bound checked, and the law's filter `cutoff` below the Nyquist
/// rate of `dt` (a faster filter than the sampling can carry only passes quantisation through).
fn bounds_and_cutoff<const N: usize>(
    bounds: &[Bound; N],
    values: [f64; N],
    what: &'static str,
    cutoff: f64,
    dt: f64,
) -> GainReport {
    let mut r = GainReport::default();
    for (b, v) in bounds.iter().zip(values) {
        check_bound(&mut r, b, v);
    }
    let nyquist = core::f64::consts::PI / dt;
    r.push(Condition::new("sampling", what, cutoff <= nyquist, cutoff, nyquist));
    r
}

/// The cascade PD's report: the bounds, the derivative cut-off below Nyquist, and the closed
/// loop's poles on the nominal model inside the unit circle.
pub fn check_pd(g: &PdGains, plant: &CheckPlant) -> GainReport {
    let mut r = bounds_and_cutoff(
        &PD_BOUNDS,
        [g.kp1, g.kd1, g.kp2, g.kd2, g.derivative_cutoff],
        "derivative cut-off at most the Nyquist rate pi/dt",
        g.derivative_cutoff,
        plant.dt,
    );
    if r.all_hold() {
        let mut law = CascadePd::new(*g, plant.dt);
        let rho = spectral_radius(plant, &mut LinearLaw::Pd(&mut law));
        r.push(Condition::new(
            "closed loop",
            "poles of the sampled nominal loop (delay, drive lag) inside the unit circle",
            rho < 1.0,
            rho,
            1.0,
        ));
    }
    r
}

/// The SMC's report (boundary layer or not): the bounds, the velocity cut-off below Nyquist,
/// the surface, the switching torque J·k_s/b1 within the torque limit, and the closed loop on
/// the nominal model: with a boundary layer the law is linear inside it and every pole must be
/// inside the unit circle; without one, its equivalent-control part (k_s = 0) must not diverge
/// (|pole| ≤ 1: the switching term has to hold s, not rescue it).
pub fn check_smc(g: &SmcGains, plant: &CheckPlant) -> GainReport {
    let c = &g.surface;
    let mut r = bounds_and_cutoff(
        &SMC_BOUNDS,
        [c.c3, c.c1, g.k_s, g.boundary_layer, g.velocity_cutoff],
        "velocity cut-off at most the Nyquist rate pi/dt",
        g.velocity_cutoff,
        plant.dt,
    );
    r.push(surface_condition(&g.surface));
    let NominalModel { inertia_motor: j, b1, .. } = g.model;
    r.push(torque_condition("switching torque J k_s / b1 within the torque limit", j * g.k_s / b1, plant.torque_limit));
    if r.all_hold() {
        let layer = g.boundary_layer > 0.0;
        let mut linear = *g;
        if !layer {
            linear.k_s = 0.0;
        }
        let mut law = ConventionalSmc::new(linear, plant.dt);
        let rho = spectral_radius(plant, &mut LinearLaw::Smc(&mut law));
        if layer {
            r.push(Condition::new(
                "closed loop",
                "poles of the sampled nominal loop inside the boundary layer within the unit circle",
                rho < 1.0,
                rho,
                1.0,
            ));
        } else {
            r.push(Condition::new(
                "closed loop",
                "poles of the sampled nominal loop under the equivalent control (k_s = 0) at most 1",
                rho <= 1.0 + 1e-6,
                rho,
                1.0,
            ));
        }
    }
    r
}

/// A law that is linear about rest (PD; SMC inside its boundary layer or without k_s).
enum LinearLaw<'a> {
    Pd(&'a mut CascadePd),
    Smc(&'a mut ConventionalSmc),
}

impl LinearLaw<'_> {
    fn state(&self) -> [f64; 4] {
        match self {
            LinearLaw::Pd(l) => l.filter_state(),
            LinearLaw::Smc(l) => l.filter_state(),
        }
    }
    fn set_state(&mut self, s: [f64; 4]) {
        match self {
            LinearLaw::Pd(l) => l.set_filter_state(s),
            LinearLaw::Smc(l) => l.set_filter_state(s),
        }
    }
    fn step(&mut self, m: &Measurement) -> f64 {
        let r = RefSample::default();
        match self {
            LinearLaw::Pd(l) => l.step(m, &r).0,
            LinearLaw::Smc(l) => l.step(m, &r).0,
        }
    }
}

/// Size of the closed-loop state: plant (q, q̇, θ, θ̇, τ_m), the law's four filter states, and
/// the torques in flight (at most the modelled delay).
const N: usize = 5 + 4 + ActuatorModel::MAX_DELAY_PERIODS as usize + 1;

/// The linear nominal knee, continuous time: ẋ = A x + B u.
fn plant_derivative(p: &CheckPlant, x: &[f64; 5], u: f64) -> [f64; 5] {
    let (j, k, m) = (p.inertia_motor, p.stiffness, p.inertia_link);
    let spring = k * (x[2] - x[0]);
    let lag = p.actuator.torque_lag;
    let (torque, dtau) = if lag > 0.0 { (x[4], (u - x[4]) / lag) } else { (u, -x[4] / p.dt) };
    [x[1], spring / m, x[3], (torque - spring - p.damping_motor * x[3]) / j, dtau]
}

/// x after one period under the torque `u` held (RK4 in 32 substeps: exact to ~1e-12 here).
fn plant_step(p: &CheckPlant, x: &[f64; 5], u: f64) -> [f64; 5] {
    let n = 32;
    let h = p.dt / n as f64;
    let mut x = *x;
    let add = |a: &[f64; 5], k: &[f64; 5], s: f64| -> [f64; 5] { core::array::from_fn(|i| a[i] + s * k[i]) };
    for _ in 0..n {
        let k1 = plant_derivative(p, &x, u);
        let k2 = plant_derivative(p, &add(&x, &k1, 0.5 * h), u);
        let k3 = plant_derivative(p, &add(&x, &k2, 0.5 * h), u);
        let k4 = plant_derivative(p, &add(&x, &k3, h), u);
        x = core::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
    }
    x
}

/// The closed loop's state one period on: z = [x, law filters, u(k−1) … u(k−d)], the law
/// stepping on the exact (unquantised) angles, the drive applying the torque of d periods ago.
fn closed_loop_step(p: &CheckPlant, law: &mut LinearLaw, z: &[f64; N]) -> [f64; N] {
    let d = p.actuator.delay_periods.min(ActuatorModel::MAX_DELAY_PERIODS) as usize;
    let x: [f64; 5] = core::array::from_fn(|i| z[i]);
    law.set_state(core::array::from_fn(|i| z[5 + i]));
    let u = law.step(&Measurement { q: x[0], theta: x[2], torque_applied: 0.0 });
    let acting = if d == 0 { u } else { z[9 + d - 1] };
    let x1 = plant_step(p, &x, acting);
    let mut out = [0.0; N];
    out[..5].copy_from_slice(&x1);
    out[5..9].copy_from_slice(&law.state());
    if d > 0 {
        out[9] = u;
        for i in 1..d {
            out[9 + i] = z[9 + i - 1];
        }
    }
    out
}

/// The poles' largest magnitude of the sampled closed loop of `law` on `plant`, by the
/// eigenvalues of the loop's matrix, built column by column from the law's own code (a small
/// excitation keeps a boundary layer linear; the law is affine there).
fn spectral_radius(plant: &CheckPlant, law: &mut LinearLaw) -> f64 {
    let eps = 1e-9;
    let mut m = SMatrix::<f64, N, N>::zeros();
    for c in 0..N {
        let mut z = [0.0; N];
        z[c] = eps;
        let z1 = closed_loop_step(plant, law, &z);
        for (r, v) in z1.iter().enumerate() {
            m[(r, c)] = v / eps;
        }
    }
    if !m.iter().all(|v| v.is_finite()) {
        return f64::INFINITY;
    }
    closed_loop_poles_radius(&m)
}

fn closed_loop_poles_radius(m: &SMatrix<f64, N, N>) -> f64 {
    // A real Schur decomposition with a bounded iteration count: no panic, no endless loop.
    match nalgebra::linalg::Schur::try_new(*m, 1e-14, 10_000) {
        Some(schur) => {
            schur.complex_eigenvalues().iter().map(|c| libm::sqrt(c.re * c.re + c.im * c.im)).fold(0.0, f64::max)
        }
        None => f64::INFINITY,
    }
}

/// The poles' largest magnitude of the sampled nominal closed loop of the PD `g` (for
/// reports and tests).
pub fn pd_closed_loop_radius(g: &PdGains, plant: &CheckPlant) -> f64 {
    spectral_radius(plant, &mut LinearLaw::Pd(&mut CascadePd::new(*g, plant.dt)))
}

/// The same for the SMC `g` (inside its boundary layer, or its equivalent control).
pub fn smc_closed_loop_radius(g: &SmcGains, plant: &CheckPlant) -> f64 {
    let mut linear = *g;
    if linear.boundary_layer <= 0.0 {
        linear.k_s = 0.0;
    }
    spectral_radius(plant, &mut LinearLaw::Smc(&mut ConventionalSmc::new(linear, plant.dt)))
}

/// Whether the observer gains' polynomials are Hurwitz (both), for the config check.
pub fn observers_hurwitz(g: &SosmccGains) -> bool {
    hurwitz_condition("", &g.observer_unmatched).holds && hurwitz_condition("", &g.observer_matched).holds
}

/// The least k1 that eq. 25 admits for `k2` over the normalisations β of s (≈ 1.41·√k2), with
/// the bounds `b` (bisection on the best normalisation's margin).
pub fn least_k1_eq25(k2: f64, b: &CheckBounds) -> f64 {
    let ok = |k1: f64| {
        let g = SuperTwistingGains { k1, k2, k3: 1e-12 };
        let (beta, _) = best_normalisation(&g, b);
        check_super_twisting(&g, b, beta)[1].holds
    };
    let (mut lo, mut hi) = (0.0, 10.0 * libm::sqrt(k2) + 10.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// The super-twisting design the checker accepts for φ_max and |s| ≤ s_max: k2 = margin·φ_max
/// (eq. 24), k1 = margin times the least k1 that eq. 25 allows over the normalisations β
/// (≈ 1.41·√k2), k3 = min(k3, half of eq. 29's bound at that β).
pub fn design_super_twisting(b: &CheckBounds, margin: f64, k3: f64) -> SuperTwistingGains {
    let k2 = margin * b.phi_max;
    let k1 = margin * least_k1_eq25(k2, b);
    let g = SuperTwistingGains { k1, k2, k3: 1e-12 };
    let (beta, _) = best_normalisation(&g, b);
    let [_, _, c29] = check_super_twisting(&g, b, beta);
    SuperTwistingGains { k1, k2, k3: libm::fmin(k3, 0.5 * c29.bound) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::SurfaceGains;

    fn plant() -> CheckPlant {
        CheckPlant {
            inertia_motor: 2.2e-3,
            damping_motor: 0.2,
            stiffness: 114.59,
            inertia_link: 0.1088,
            dt: 1e-3,
            actuator: ActuatorModel { delay_periods: 1, torque_quantum: 0.0075, torque_lag: 0.0005 },
            torque_limit: 15.0,
        }
    }

    /// The paper's k1 = 15 with k2 = 24 fails eq. 25 as printed (bound 17.67); k1 = 18 passes.
    #[test]
    fn paper_gains_fail_eq25_as_printed() {
        let b = CheckBounds::measured(1.0, 1.0).unwrap();
        let [_, c25, _] = check_super_twisting(&SuperTwistingGains::PAPER, &b, 1.0);
        assert_eq!(c25.source, "eq. 25");
        assert!(!c25.holds);
        assert!((c25.bound - 17.67).abs() < 0.01, "{}", c25.bound);
        let g = SuperTwistingGains { k1: 18.0, ..SuperTwistingGains::PAPER };
        assert!(check_super_twisting(&g, &b, 1.0).iter().all(|c| c.holds));
    }

    /// Bounds that would make eq. 24 or 29 trivially true are refused.
    #[test]
    fn defaulted_bounds_are_refused() {
        assert_eq!(CheckBounds::measured(0.0, 10.0), Err(BoundsError::PhiMax));
        assert_eq!(CheckBounds::measured(f64::NAN, 10.0), Err(BoundsError::PhiMax));
        assert_eq!(CheckBounds::measured(5.0, 0.0), Err(BoundsError::SMax));
        assert!(CheckBounds::measured(5.0, 10.0).is_ok());
    }

    /// The normalisation changes the verdict of eq. 25, not of eq. 24's φ_max part: for large
    /// k2 the rescaled eq. 25 asks about 1.41·√k2, as printed about k2/√2.
    #[test]
    fn normalised_eq25_is_the_classical_proportion() {
        let b = CheckBounds::measured(1e6, 1e3).unwrap();
        let g = design_super_twisting(&b, 1.0, 1.0);
        assert!((g.k2 - 1e6).abs() < 1e-6);
        assert!((g.k1 / libm::sqrt(g.k2) - 1.415).abs() < 0.01, "k1 = {}", g.k1);
        let printed = k1_lower_bound(g.k2);
        assert!(printed > 7.0e5, "{printed}");
        // k2 below φ_max fails eq. 24 whatever the normalisation.
        let low = SuperTwistingGains { k1: 1e6, k2: 0.9e6, k3: 1.0 };
        let (beta, _) = best_normalisation(&low, &b);
        assert!(!check_super_twisting(&low, &b, beta)[0].holds);
    }

    /// Routh–Hurwitz agrees with known root sets, including the paper's polynomials.
    #[test]
    fn routh_hurwitz_known_polynomials() {
        assert!(is_hurwitz(&ObserverGains::PAPER_UNMATCHED.polynomial()));
        assert!(is_hurwitz(&ObserverGains::PAPER_MATCHED.polynomial()));
        assert!(is_hurwitz(&[1.0, 14.0, 78.0, 216.0, 297.0, 162.0]));
        assert!(!is_hurwitz(&[1.0, 3.0, 2.0, -2.0, -3.0, -1.0]));
        assert!(!is_hurwitz(&[1.0; 6]));
        assert!(!is_hurwitz(&[1.0, f64::NAN, 1.0, 1.0, 1.0, 1.0]));
        assert!(is_hurwitz(&ObserverGains::PAPER_MATCHED.scaled(40.0).polynomial()));
    }

    /// Eq. 29 binds k3 from above as the operating region grows.
    #[test]
    fn eq29_depends_on_region() {
        let g = SuperTwistingGains::PAPER;
        let small = check_super_twisting(&g, &CheckBounds::measured(1.0, 1.0).unwrap(), 1.0);
        let huge = check_super_twisting(&g, &CheckBounds::measured(1.0, 100.0).unwrap(), 1.0);
        assert!(small[2].holds);
        assert!(!huge[2].holds);
        let needs_big_k2 = check_super_twisting(&g, &CheckBounds::measured(30.0, 1.0).unwrap(), 1.0);
        assert!(!needs_big_k2[0].holds);
    }

    /// A PD that is stable in continuous time for any positive gains is refused when the
    /// sampled loop with the delay is unstable (kp2 = 10⁴ N·m/rad), accepted at moderate gains.
    #[test]
    fn pd_stability_is_the_sampled_loop() {
        let good = PdGains { kp1: 4.0, kd1: 0.02, kp2: 30.0, kd2: 0.3, derivative_cutoff: 300.0 };
        let r = check_pd(&good, &plant());
        assert!(r.all_hold(), "{:?}", r.first_failure());
        let rho = pd_closed_loop_radius(&good, &plant());
        assert!(rho < 1.0 && rho > 0.9, "{rho}");
        let wild = PdGains { kp2: 4900.0, ..good };
        let r = check_pd(&wild, &plant());
        let f = r.first_failure().expect("refused");
        assert_eq!(f.source, "closed loop");
        assert!(f.value > 1.0, "{}", f.value);
        let out_of_range = PdGains { kp2: 1e4, ..good };
        assert_eq!(check_pd(&out_of_range, &plant()).first_failure().unwrap().source, "bounds");
    }

    /// An SMC whose switching torque exceeds the torque limit is refused (k_s = 10¹⁰), and a
    /// boundary layer is checked as the linear loop it is.
    #[test]
    fn smc_switching_torque_and_layer() {
        let model = NominalModel::physical(2.2e-3, 114.59, 0.1088);
        let g = SmcGains {
            surface: SurfaceGains::from_poles(8.0, 48.0),
            k_s: 1e5,
            boundary_layer: 0.0,
            velocity_cutoff: 500.0,
            model,
        };
        let r = check_smc(&g, &plant());
        assert!(r.all_hold(), "{:?}", r.first_failure());
        let huge = SmcGains { k_s: 1e10, ..g };
        let f = *check_smc(&huge, &plant()).first_failure().unwrap();
        assert!(f.source == "bounds" || f.source == "torque", "{f:?}");
        let big = SmcGains { k_s: 2e7, ..g };
        assert_eq!(check_smc(&big, &plant()).first_failure().unwrap().source, "torque");
        // A boundary layer so thin that the layer's gain k_s/φ is a huge linear gain: unstable.
        let thin = SmcGains { boundary_layer: 1e-3, ..g };
        let f = *check_smc(&thin, &plant()).first_failure().unwrap();
        assert_eq!(f.source, "closed loop", "{f:?}");
        let wide = SmcGains { boundary_layer: 1e4, ..g };
        assert!(check_smc(&wide, &plant()).all_hold(), "{:?}", check_smc(&wide, &plant()).first_failure());
    }
}
