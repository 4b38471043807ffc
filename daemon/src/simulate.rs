//! `exod simulate`: the paper's experiments and the ones that test its claims, offline. The
//! same control-crate code the daemon runs closes the loop around the simulated rig on a
//! virtual clock: one [`Rig::begin_cycle`] per period, so a 20 s run takes milliseconds.
//!
//! A run is a scenario (what the knee does and what disturbs it), a variation of the plant
//! (nominal, J/K/B ±30 %, a noisy encoder) and a law (the four laws, SOSMCC's ablations, the
//! paper's verbatim gains).

use crate::config::{Config, JointConfig};
use crate::control_loop::{fault, origin_bytes, ControlLoop, EventSink, GainChanges, RtCommand, RtRequest, Sender};
use exo_control::controller::{AnyController, Terms};
use exo_control::sosmcc::{Ablation, Sosmcc};
use exo_control::{ControllerKind, Reference};
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_ipc_types::{Event, EventKind, StateSample};
use serde::Serialize;

/// What the knee does and what disturbs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scenario {
    /// The paper's reference, no load, no external disturbance.
    NoLoad,
    /// A load at the end of the shank (the controller is not told).
    Load,
    /// A patient's velocity-dependent resistance on the link side (unmatched), from 5 s.
    Unmatched,
    /// The paper's matched disturbance profile at the control input.
    Matched,
    /// The paper's reference with the knee starting this many degrees above it.
    Offset(f64),
    /// A gait-like knee trajectory (0–60°, one cycle per `[experiments] gait_cycle_s`), started
    /// from rest: its first cycle blends in from the standing knee ([`gait_reference`]).
    Gait,
    /// A push on the shank the law's torque limit cannot match: the limit acts.
    Saturation,
}

impl Scenario {
    /// The scenario's name in files and JSON.
    pub fn name(&self) -> String {
        match self {
            Scenario::NoLoad => "no-load".into(),
            Scenario::Load => "load".into(),
            Scenario::Unmatched => "unmatched".into(),
            Scenario::Matched => "matched".into(),
            Scenario::Offset(d) => format!("offset-{d}"),
            Scenario::Gait => "gait".into(),
            Scenario::Saturation => "saturation".into(),
        }
    }

    /// The paper's four (section 5), in its order.
    pub const PAPER: [Scenario; 4] = [Scenario::NoLoad, Scenario::Load, Scenario::Unmatched, Scenario::Matched];

    /// Whether an external disturbance or load acts (the claims compare laws there).
    pub fn disturbed(&self) -> bool {
        matches!(self, Scenario::Load | Scenario::Unmatched | Scenario::Matched)
    }
}

/// The plant as it differs from the controller's nominal model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Variation {
    /// As configured.
    Nominal,
    /// J, K and B of the plant × (1 + f).
    Mismatch(f64),
    /// Both encoders with this much Gaussian noise, counts.
    NoisyEncoder(f64),
}

impl Variation {
    /// The suffix of the run's scenario name ("" for nominal).
    pub fn suffix(&self) -> String {
        match self {
            Variation::Nominal => String::new(),
            Variation::Mismatch(f) => format!("/J,K,B{:+.0}%", f * 100.0),
            Variation::NoisyEncoder(_) => "/noisy-encoder".into(),
        }
    }
}

/// The mismatch of a run as summary.json writes it.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Mismatch {
    /// Relative error of the plant's J.
    #[serde(rename = "J")]
    pub j: f64,
    /// Of K.
    #[serde(rename = "K")]
    pub k: f64,
    /// Of B.
    #[serde(rename = "B")]
    pub b: f64,
}

/// The name of a controller kind in files and JSON.
pub fn controller_name(k: ControllerKind) -> &'static str {
    k.name()
}

/// One sample of a run, for the CSV, the figures and the statistics.
#[derive(Clone, Copy, Debug, Default)]
pub struct Sample {
    /// Time, s.
    pub t: f64,
    /// Reference q_r, rad.
    pub q_r: f64,
    /// True joint angle q, rad.
    pub q: f64,
    /// True motor angle θ, rad.
    pub theta: f64,
    /// Torque written to the drive, N·m.
    pub torque: f64,
    /// The law's terms.
    pub terms: Terms,
    /// True lumped unmatched disturbance d1 w.r.t. the controller's nominal model, rad/s².
    pub d1: f64,
    /// True lumped matched disturbance d2 w.r.t. the nominal model and the reported torque,
    /// rad/s².
    pub d2: f64,
}

/// The figures of merit of one run: summary.json's `runs[]`, exactly the fields issue 14 names.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    /// Scenario name (with the variation, e.g. "load/J,K,B-30%").
    pub scenario: String,
    /// Controller name (a variant label may follow, e.g. "sosmcc-paper").
    pub controller: String,
    /// The plant's J, K, B relative to the nominal values, or null.
    pub mismatch: Option<Mismatch>,
    /// How far above the reference the knee started, deg.
    pub initial_offset_deg: f64,
    /// RMS of q_r − q over the run, deg.
    pub rms_error_deg: f64,
    /// Max |q_r − q| after the first 2 s, deg.
    pub max_error_after_2s_deg: f64,
    /// The time from which |q_r − q| < 0.5° for the rest of the run, s; null if never.
    pub convergence_s: Option<f64>,
    /// Total variation of the torque over the run per second, N·m/s (chattering).
    pub control_tv_nm_s: f64,
    /// Median of |s| after convergence (laws with a surface), rad/s³.
    pub s_abs_p50: Option<f64>,
    /// 99th percentile of |s| after convergence.
    pub s_abs_p99: Option<f64>,
    /// RMS of the super-twisting term's torque over the RMS torque (laws with one).
    pub sta_torque_share: Option<f64>,
    /// The first fault the daemon's safety monitor raised, or null.
    pub safety_fault: Option<String>,
}

/// What one run produced.
pub struct Run {
    /// Its summary.
    pub summary: RunSummary,
    /// Every sample (one per period).
    pub samples: Vec<Sample>,
    /// How many periods the SOSMCC anti-windup found the drive short of the request.
    pub limited_periods: usize,
}

/// One law to run: its label, kind, gains and (for SOSMCC) which parts act.
#[derive(Clone, Debug)]
pub struct Law {
    /// The controller name in the outputs.
    pub label: String,
    /// Which law.
    pub kind: ControllerKind,
    /// The joint configuration with its gains.
    pub joint: JointConfig,
    /// SOSMCC's ablation (Full for the other laws).
    pub ablation: Ablation,
}

impl Law {
    /// `kind` with `joint`'s gains, named as the law.
    pub fn of(kind: ControllerKind, joint: &JointConfig) -> Self {
        Law { label: kind.name().into(), kind, joint: joint.clone(), ablation: Ablation::Full }
    }
}

/// How a run is set up.
#[derive(Clone, Debug)]
pub struct RunSpec {
    /// Which scenario.
    pub scenario: Scenario,
    /// How the plant differs from the nominal model.
    pub variation: Variation,
    /// Which law.
    pub law: Law,
    /// Simulated duration, s.
    pub duration: f64,
    /// How long after the enable the trajectory starts, s (0: both at t = 0, the paper's
    /// experiment). The disturbances count from the enable, as the emulated drive's do on the
    /// CAN rig, where the operator starts the trajectory a round trip after enabling: a run
    /// compared sample by sample with a rig's log needs that rig's delay.
    pub start_after: f64,
}

const DEG: f64 = 180.0 / core::f64::consts::PI;

/// A normal-gait knee flexion curve (deg against the fraction of the gait cycle), as six
/// harmonics: fitted to the key values of Perry & Burnfield (Gait Analysis, 2nd ed., 2010,
/// ch. 5: 5° at initial contact, ~18° loading-response peak at 12 %, ~5° in terminal stance,
/// ~38° at toe-off (62 %), 60° peak flexion in initial swing (72 %), back to 5°), within 1.5° of
/// each; 5.6° to 59°. Mean, then (amplitude, phase) of harmonics 1..6.
pub const GAIT_KNEE_DEG: (f64, [(f64, f64); 6]) = (
    22.095,
    [(19.8233, -3.103), (14.4787, -1.193), (3.994, -0.1961), (0.8164, -1.769), (0.5305, -0.9718), (0.174, -1.7023)],
);

/// The gait-like reference with a cycle of `cycle_s` seconds, started from rest: the knee
/// stands at the curve's initial-contact angle, and over the first cycle the reference blends
/// from standing still into the gait ([`Reference::from_rest`]; its speed stays under the
/// gait's own peak). The curve itself starts at 21°/s: taken as it is, it asks a knee at rest
/// for a speed it does not have, and every law answers the first period with a torque
/// transient (the knee is strapped in: a gait starts from standing).
pub fn gait_reference(cycle_s: f64) -> Reference {
    gait_cycle(cycle_s).from_rest(cycle_s)
}

/// The gait curve itself, periodic from t = 0.
fn gait_cycle(cycle_s: f64) -> Reference {
    let (mean, h) = GAIT_KNEE_DEG;
    let w = core::f64::consts::TAU / cycle_s;
    let sines: Vec<(f64, f64, f64)> = h.iter().enumerate().map(|(k, &(a, p))| (a, w * (k + 1) as f64, p)).collect();
    Reference::from_degrees(mean, &sines).unwrap_or_else(|_| Reference::constant(mean / DEG))
}

/// The largest speed of a reference over one period `t_max`, rad/s.
fn peak_speed(r: &Reference, t_max: f64) -> f64 {
    (0..2000).map(|i| r.sample(t_max * i as f64 / 2000.0).d[1].abs()).fold(0.0, f64::max)
}

/// Keeps the first fault a run raised, with its time.
#[derive(Default)]
struct FirstFault(Option<(u32, u64)>);

impl EventSink for FirstFault {
    fn emit(&mut self, e: Event) -> bool {
        if e.kind() == Ok(EventKind::FaultRaised) && self.0.is_none() {
            self.0 = Some((e.code, e.monotonic_ns));
        }
        true
    }
}

/// Run one experiment: joint 0 with `spec.law`, against the simulated knee of `config.plant`
/// in `spec.scenario` and `spec.variation`. It is the daemon's own control loop
/// ([`ControlLoop`]: the law, the limits and the safety monitor) on a virtual clock: enabled
/// at t = 0 and started `spec.start_after` later (0 by default), one cycle per period. A run that trips the safety monitor carries the
/// fault in its summary, and the knee's motion after it (under the fault's reaction: a cut, a ramp or a hold).
///
/// Limits that only make sense for the paper's slow trajectory follow the scenario: the
/// following-error floor grows by the initial offset (else a 10° start is a fault, not an
/// experiment), and the over-speed limit is 1.5× the gait reference's peak speed in the gait
/// scenario (the paper's passive trajectory peaks at 10°/s, a gait at ~310°/s); in the
/// saturation scenario the torque limit is the scenario's and the following-error floor grows
/// by its allowance.
pub fn run(config: &Config, spec: &RunSpec) -> Run {
    let dt = config.control_loop.control_dt();
    let exp = &config.experiments;
    let law = &spec.law;
    let mut joint = law.joint.clone();
    joint.controller = law.kind.into();
    let (reference, anchored, offset) = match spec.scenario {
        Scenario::Offset(d) => (Reference::paper_knee(), false, d),
        Scenario::Gait => (gait_reference(exp.gait_cycle_s), false, 0.0),
        _ => (Reference::paper_knee(), true, 0.0),
    };
    if offset > 0.0 {
        joint.limits.following_error_floor_deg += offset;
    }
    if spec.scenario == Scenario::Gait {
        let peak = peak_speed(&gait_cycle(exp.gait_cycle_s), exp.gait_cycle_s) * DEG;
        joint.limits.max_velocity_deg_s = joint.limits.max_velocity_deg_s.max(1.5 * peak);
    }
    if spec.scenario == Scenario::Saturation {
        // The push moves the knee while the limit holds the torque: a following error that
        // the experiment is about, not a fault to stop it.
        joint.torque_limit_nm = exp.saturation.torque_limit_nm;
        joint.limits.following_error_floor_deg += exp.saturation.following_allowance_deg;
    }
    let load = if spec.scenario == Scenario::Load { exp.load } else { LoadParams::default() };
    let mut params = config.plant;
    match spec.variation {
        Variation::Mismatch(f) => params = params.mismatched(f),
        Variation::NoisyEncoder(c) => params = params.with_encoder_noise(c),
        Variation::Nominal => {}
    }
    let mut plant = Plant::new(params, load, reference.sample(0.0).d[0] + offset / DEG);
    match spec.scenario {
        Scenario::Unmatched => plant.w1 = exp.unmatched(),
        Scenario::Matched => plant.w2 = exp.matched(),
        Scenario::Saturation => plant.w1 = exp.push(),
        _ => {}
    }
    let rig = SimRig::new(vec![plant], dt, config.plant.actuation_delay_periods as usize);
    let nominal = match law.kind {
        ControllerKind::Smc => joint.nominal(joint.smc.normalisation),
        ControllerKind::SmcBl => joint.nominal(joint.smc_bl.normalisation),
        _ => joint.nominal(joint.sosmcc.normalisation),
    };
    let mut one = config.clone();
    one.joints = vec![joint.clone()];
    let mut lp = ControlLoop::new(rig, &one);
    lp.set_trajectory(0, reference, anchored);
    let mut events = FirstFault::default();
    let origin = origin_bytes("simulate");
    if law.ablation != Ablation::Full {
        let mut g = joint.sosmcc_gains();
        g.ablation = law.ablation;
        let ablated = AnyController::Sosmcc(Sosmcc::new(g, dt));
        lp.apply(
            &RtRequest {
                id: 0,
                command: RtCommand::SetLaw { joint: 0, law: ablated, gains: GainChanges::default() },
                origin,
                sender: Sender::EXOD,
            },
            &mut events,
        );
    }
    let steps = (spec.duration / dt).round() as usize;
    let start_step = (spec.start_after / dt).round() as usize;
    let mut samples = Vec::with_capacity(steps);
    let mut state = StateSample::new();
    let mut limited_periods = 0;
    lp.apply(&RtRequest { id: 0, command: RtCommand::Enable, origin, sender: Sender::EXOD }, &mut events);
    for k in 0..steps {
        if k == start_step {
            let command = RtCommand::StartTrajectory;
            lp.apply(&RtRequest { id: 0, command, origin, sender: Sender::EXOD }, &mut events);
        }
        let t = (k + 1) as f64 * dt;
        lp.cycle((t * 1e9) as u64, &mut events, &mut state);
        let truth = lp.rig().truth(0).unwrap_or_default();
        let reported = lp.rig().reported(0);
        let terms = lp.law_output(0).map(|o| o.terms).unwrap_or_default();
        if lp.controller(0).and_then(|c| c.sosmcc()).is_some_and(|s| s.limited()) {
            limited_periods += 1;
        }
        let x3 = truth.theta - truth.q;
        samples.push(Sample {
            t,
            q_r: state.joints[0].q_r[0],
            q: truth.q,
            theta: truth.theta,
            torque: state.joints[0].torque_command,
            terms,
            d1: truth.ddq - nominal.b1 * x3,
            d2: (truth.ddtheta - truth.ddq) - reported / nominal.inertia_motor + nominal.a3 * x3,
        });
    }
    let fault_at = events.0.map_or(f64::INFINITY, |(_, ns)| ns as f64 * 1e-9);
    let mut summary = summarise(spec, offset, &samples, fault_at);
    summary.safety_fault = events.0.map(|(code, _)| fault::name(code).to_string());
    Run { summary, samples, limited_periods }
}

fn rms(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

/// The `q`-quantile of `v` (sorted in place), or None if empty.
pub fn quantile(v: &mut [f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    Some(v[((v.len() - 1) as f64 * q).round() as usize])
}

/// The time from which |e| < 0.5° to the end of `samples`, s (0 if always), None if the last
/// sample is off or there are none.
pub fn convergence_time(samples: &[Sample]) -> Option<f64> {
    let err = |s: &Sample| ((s.q_r - s.q) * DEG).abs();
    match samples.iter().rposition(|s| err(s) >= 0.5) {
        None if samples.is_empty() => None,
        None => Some(0.0),
        Some(i) => samples.get(i + 1).map(|s| s.t),
    }
}

fn has_surface(k: ControllerKind) -> bool {
    k != ControllerKind::Pd
}

pub(crate) fn summarise(spec: &RunSpec, offset: f64, samples: &[Sample], fault_at: f64) -> RunSummary {
    let err = |s: &Sample| (s.q_r - s.q) * DEG;
    // What the law did: the samples while it drove the knee, before a fault's reaction (a
    // category-2 hold converges by itself: that is not the law's convergence, nor its |s|).
    // The fault's own cycle is the reaction's (1 µs: the clock is whole nanoseconds).
    let driven = &samples[..samples.partition_point(|s| s.t < fault_at - 1e-6)];
    // A law the safety monitor stopped did not converge "from then on", whatever its error
    // was before the fault.
    let convergence = if fault_at.is_finite() { None } else { convergence_time(driven) };
    let tv: f64 = samples.windows(2).map(|w| (w[1].torque - w[0].torque).abs()).sum::<f64>() / spec.duration;
    // |s| and the STA's share once the law has converged (the second half of the time it drove
    // the knee if it never did);
    // none if the law drove the knee for less than 0.1 s.
    let settled = convergence.unwrap_or(0.5 * driven.last().map_or(0.0, |s| s.t));
    let mut after: Vec<&Sample> = driven.iter().filter(|s| s.t >= settled).collect();
    if after.is_empty() {
        after = driven.iter().collect();
    }
    if driven.last().is_none_or(|s| s.t < 0.1) {
        after.clear();
    }
    let law = &spec.law;
    let surface = has_surface(law.kind);
    let mut s_abs: Vec<f64> = if surface { after.iter().map(|s| s.terms.s.abs()).collect() } else { Vec::new() };
    let sta = law.kind == ControllerKind::Sosmcc && !matches!(law.ablation, Ablation::ObserversLinear { .. });
    let mismatch = match spec.variation {
        Variation::Mismatch(f) => Some(Mismatch { j: f, k: f, b: f }),
        _ => None,
    };
    RunSummary {
        scenario: format!("{}{}", spec.scenario.name(), spec.variation.suffix()),
        controller: law.label.clone(),
        mismatch,
        initial_offset_deg: offset,
        rms_error_deg: rms(samples.iter().map(err)),
        max_error_after_2s_deg: samples.iter().filter(|s| s.t > 2.0).map(|s| err(s).abs()).fold(0.0, f64::max),
        convergence_s: convergence,
        control_tv_nm_s: tv,
        s_abs_p50: quantile(&mut s_abs.clone(), 0.5),
        s_abs_p99: quantile(&mut s_abs, 0.99),
        sta_torque_share: (sta && !after.is_empty())
            .then(|| rms(after.iter().map(|s| s.terms.sta_torque)) / rms(after.iter().map(|s| s.torque)).max(1e-12)),
        safety_fault: None,
    }
}

/// The paper's own gains, verbatim, as laws to compare against (section 5): SOSMCC with
/// b1 = 1, unscaled λ, k1 = 15; the same with k1 = 18 (satisfying eq. 25); the cascade PD's
/// no-load gains read as SI; conventional SMC with k_s = 30 on b1 = 1.
pub fn paper_variants(joint: &JointConfig) -> Vec<Law> {
    use crate::config::{ExponentReading, Normalisation};
    let mut sos = joint.clone();
    let s = &mut sos.sosmcc;
    s.normalisation = Normalisation::Paper;
    s.z = 2.0;
    s.omega_p = 12.0;
    (s.k1, s.k2, s.k3) = (15.0, 24.0, 1.0);
    for (o, l) in [
        (&mut s.observer_unmatched, [162.0, 297.0, 216.0, 78.0, 17.0]),
        (&mut s.observer_matched, [81.0, 108.0, 164.0, 66.0, 16.0]),
    ] {
        o.lambda = l;
        o.bandwidth = 1.0;
        o.gamma = -2.0 / 15.0;
        o.exponents = ExponentReading::Homogeneous;
    }
    let mut sos18 = sos.clone();
    sos18.sosmcc.k1 = 18.0;
    let mut pd = joint.clone();
    (pd.pd.kp1, pd.pd.kd1, pd.pd.kp2, pd.pd.kd2) = (0.48, 0.005, 0.36, 0.01);
    let mut smc = joint.clone();
    smc.smc.normalisation = Normalisation::Paper;
    (smc.smc.z, smc.smc.omega_p, smc.smc.k_s) = (2.0, 12.0, 30.0);
    let named = |label: &str, kind, joint| Law { label: label.into(), kind, joint, ablation: Ablation::Full };
    vec![
        named("sosmcc-paper", ControllerKind::Sosmcc, sos),
        named("sosmcc-paper-k1-18", ControllerKind::Sosmcc, sos18),
        named("pd-paper", ControllerKind::Pd, pd),
        named("smc-paper", ControllerKind::Smc, smc),
    ]
}

/// SOSMCC with the super-twisting gains the paper's proof asks for on this plant, everything
/// else as configured: k2 = 1.1·φ_max (eq. 24 with the measured `design.phi_max`) and k1 1.1×
/// the least that eq. 25 admits, over the normalisations of s (`sosmcc-eq24-25`) and as
/// printed (`sosmcc-eq24-25-printed`, k1 > k2/√2). They show what the proof's gains do with a
/// bounded torque.
pub fn proof_variants(joint: &JointConfig) -> Vec<Law> {
    use exo_control::gains::{design_super_twisting, k1_lower_bound, CheckBounds};
    let d = joint.sosmcc.design;
    let Ok(bounds) = CheckBounds::measured(d.phi_max, d.s_max) else { return Vec::new() };
    let st = design_super_twisting(&bounds, 1.1, joint.sosmcc.k3);
    let mut rescaled = joint.clone();
    (rescaled.sosmcc.k1, rescaled.sosmcc.k2, rescaled.sosmcc.k3) = (st.k1, st.k2, st.k3);
    let mut printed = rescaled.clone();
    printed.sosmcc.k1 = 1.1 * k1_lower_bound(st.k2);
    let named =
        |label: &str, joint| Law { label: label.into(), kind: ControllerKind::Sosmcc, joint, ablation: Ablation::Full };
    vec![named("sosmcc-eq24-25", rescaled), named("sosmcc-eq24-25-printed", printed)]
}

/// SOSMCC's ablations (issue 14 §4): the observers with linear surface feedback
/// u_m = −k_lin·s instead of the super-twisting term (`[joint.sosmcc] ablation_k_lin`), and the
/// super-twisting term without the observers' disturbance estimates.
pub fn ablations(joint: &JointConfig) -> Vec<Law> {
    let k_lin = joint.sosmcc.ablation_k_lin;
    vec![
        Law {
            label: "sosmcc-observers-linear".into(),
            kind: ControllerKind::Sosmcc,
            joint: joint.clone(),
            ablation: Ablation::ObserversLinear { k_lin },
        },
        Law {
            label: "sosmcc-sta-only".into(),
            kind: ControllerKind::Sosmcc,
            joint: joint.clone(),
            ablation: Ablation::StaOnly,
        },
    ]
}

/// Every (scenario, variation) of the suite: the paper's four, each nominal, J/K/B ±30 % and
/// with the noisy encoder; the two offsets, the gait and the saturation scenario nominal.
pub fn suite(config: &Config) -> Vec<(Scenario, Variation)> {
    let e = &config.experiments;
    let mut out = Vec::new();
    for s in Scenario::PAPER {
        for v in [
            Variation::Nominal,
            Variation::Mismatch(e.mismatch),
            Variation::Mismatch(-e.mismatch),
            Variation::NoisyEncoder(e.noisy_encoder_counts),
        ] {
            out.push((s, v));
        }
    }
    for o in e.initial_offsets_deg {
        out.push((Scenario::Offset(o), Variation::Nominal));
    }
    out.push((Scenario::Gait, Variation::Nominal));
    out.push((Scenario::Saturation, Variation::Nominal));
    out
}

/// Run every spec, spread over `threads` threads, keeping their order.
pub fn run_all(config: &Config, specs: &[RunSpec], threads: usize) -> Vec<Run> {
    in_parallel(specs, threads, |spec| run(config, spec))
}

/// `f` of every job on `threads` threads, in the jobs' order. Each thread takes the next job
/// not yet taken: an SOSMCC run costs many PD runs, and fixed shares would leave one core idle
/// while the other finishes the observers' runs.
fn in_parallel<J: Sync, T: Send>(jobs: &[J], threads: usize, f: impl Fn(&J) -> T + Sync) -> Vec<T> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, T)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads.clamp(1, jobs.len().max(1)))
            .map(|_| {
                scope.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { return mine };
                        mine.push((i, f(job)));
                    }
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("a simulation thread panicked")).collect()
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

/// One point of the sliding-band study: a law's |s| after convergence at one control step.
#[derive(Clone, Debug, Serialize)]
pub struct BandPoint {
    /// The law.
    pub controller: String,
    /// The control step, s.
    pub dt: f64,
    /// 99th percentile of |s| after 2 s, rad/s³.
    pub s_abs_p99: f64,
    /// The safety fault of the run, if any.
    pub safety_fault: Option<String>,
}

/// The control steps of the band study, s.
pub const BAND_STEPS: [f64; 4] = [2e-3, 1e-3, 5e-4, 2.5e-4];

/// How the sliding band scales with the control step: SOSMCC (super-twisting: O(dt²)) and the
/// conventional SMC (first order: O(dt)) on the nominal plant with ideal sensors and an ideal
/// drive (exact angles, no current-loop lag, no torque grid, the one-period latch kept, so the
/// delay shrinks with the step), no load, no disturbance, the paper's reference, 6 s each.
/// Quantisation and noise would put a floor under the band that does not scale with dt: the
/// real plant's band is in the runs.
pub fn band_scaling(config: &Config, threads: usize) -> Vec<BandPoint> {
    let mut specs = Vec::new();
    let mut configs = Vec::new();
    for dt in BAND_STEPS {
        let mut c = config.clone();
        c.control_loop.period_s = dt;
        c.control_loop.control_dt_s = None;
        let e = &mut c.plant.encoders;
        (e.joint_counts_per_rev, e.motor_counts_per_rev) = (1e15, 1e15);
        (e.joint_noise_counts, e.motor_noise_counts) = (0.0, 0.0);
        c.plant.drive.torque_lag_s = 0.0;
        c.plant.drive.torque_quantum_nm = 0.0;
        c.plant.cable.friction_coefficient = 0.0;
        c.plant.cable.backlash = 0.0;
        // Enough RK4 substeps at the longest step for the motor mode, fewer at the short ones.
        c.plant.substeps = ((dt / 2e-4).ceil() as u32).max(1);
        let j = &mut c.joints[0];
        j.actuator.torque_lag_s = 0.0;
        j.actuator.torque_quantum_nm = 0.0;
        // The SMC's velocity filters at a fixed fraction of the Nyquist rate, so that their lag
        // shrinks with the step as the sampling's does.
        j.smc.velocity_cutoff = 0.25 * core::f64::consts::PI / dt;
        configs.push(c);
    }
    for (i, c) in configs.iter().enumerate() {
        for kind in [ControllerKind::Sosmcc, ControllerKind::Smc] {
            specs.push((
                i,
                RunSpec {
                    scenario: Scenario::NoLoad,
                    variation: Variation::Nominal,
                    law: Law::of(kind, &c.joints[0]),
                    duration: 6.0,
                    start_after: 0.0,
                },
            ));
        }
    }
    in_parallel(&specs, threads, |(i, spec)| {
        let c = &configs[*i];
        let r = run(c, spec);
        let mut s: Vec<f64> = r.samples.iter().filter(|x| x.t > 2.0).map(|x| x.terms.s.abs()).collect();
        BandPoint {
            controller: spec.law.label.clone(),
            dt: c.control_loop.period_s,
            s_abs_p99: quantile(&mut s, 0.99).unwrap_or(f64::NAN),
            safety_fault: r.summary.safety_fault,
        }
    })
}

/// The slope of log |s| against log dt of `controller`'s points that ran without a fault (least
/// squares): 2 for a second-order sliding band, 1 for a first-order one.
pub fn band_slope(points: &[BandPoint], controller: &str) -> Option<f64> {
    let pts: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.controller == controller && p.safety_fault.is_none())
        .filter(|p| p.s_abs_p99 > 0.0 && p.s_abs_p99.is_finite())
        .map(|p| (p.dt.ln(), p.s_abs_p99.ln()))
        .collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    Some(sxy / sxx)
}

#[cfg(test)]
mod tests {
    use super::in_parallel;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::time::{Duration, Instant};

    /// Results come back in the jobs' order whichever thread computed them: job 0 waits until
    /// another thread has taken job 1, and job 1 until jobs 2..6 are done, so the thread with
    /// job 1 finishes last and the other computes everything else.
    #[test]
    fn results_keep_the_jobs_order() {
        let (started1, others) = (AtomicBool::new(false), AtomicUsize::new(0));
        let wait = |cond: &dyn Fn() -> bool| {
            let t = Instant::now();
            while !cond() {
                assert!(t.elapsed() < Duration::from_secs(60), "the other thread never came");
                std::thread::yield_now();
            }
        };
        let jobs: Vec<usize> = (0..6).collect();
        let out = in_parallel(&jobs, 2, |&j| {
            match j {
                0 => wait(&|| started1.load(Ordering::SeqCst)),
                1 => {
                    started1.store(true, Ordering::SeqCst);
                    wait(&|| others.load(Ordering::SeqCst) == 4);
                }
                _ => {
                    others.fetch_add(1, Ordering::SeqCst);
                }
            }
            j * 10
        });
        assert_eq!(out, vec![0, 10, 20, 30, 40, 50]);
        assert_eq!(in_parallel(&jobs, 1, |&j| j * 10), out);
    }
}
