//! `exod simulate`: the paper's experiments (section 5) offline. The same control-crate code
//! the daemon runs closes the loop around the simulated rig on a virtual clock: one
//! [`Rig::begin_cycle`] per period, so a 30 s run takes milliseconds.

use crate::config::{Config, JointConfig};
use crate::control_loop::{fault, origin_bytes, ControlLoop, EventSink, RtCommand, RtRequest, Sender};
use exo_control::controller::Terms;
use exo_control::{ControllerKind, Reference};
use exo_drivers::plant::{Disturbance, LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_ipc_types::{Event, EventKind, StateSample};
use serde::Serialize;

/// One of the paper's scenarios.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// No load, no external disturbance.
    NoLoad,
    /// A load at the end of the shank.
    Load,
    /// A link-side (unmatched) disturbance with the paper's profile.
    Unmatched,
    /// The paper's matched disturbance at the control input.
    Matched,
}

impl Scenario {
    /// All four, in the paper's order.
    pub const ALL: [Scenario; 4] = [Scenario::NoLoad, Scenario::Load, Scenario::Unmatched, Scenario::Matched];

    /// The name used in files and JSON.
    pub fn name(&self) -> &'static str {
        match self {
            Scenario::NoLoad => "no-load",
            Scenario::Load => "load",
            Scenario::Unmatched => "unmatched",
            Scenario::Matched => "matched",
        }
    }
}

/// The name of a controller kind in files and JSON.
pub fn controller_name(k: ControllerKind) -> &'static str {
    match k {
        ControllerKind::Pd => "pd",
        ControllerKind::Smc => "smc",
        ControllerKind::Sosmcc => "sosmcc",
    }
}

/// One sample of a run, for the CSV and the figures.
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
    /// Torque commanded, N·m.
    pub torque: f64,
    /// Controller terms.
    pub terms: Terms,
    /// True lumped unmatched disturbance d1 w.r.t. the controller's nominal model, rad/s².
    pub d1: f64,
    /// True lumped matched disturbance d2 w.r.t. the nominal model, rad/s².
    pub d2: f64,
}

/// The figures of merit of one run (summary.json's fields).
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    /// Scenario name.
    pub scenario: String,
    /// Controller name (a variant label may follow, e.g. "sosmcc-paper").
    pub controller: String,
    /// RMS of q_r − q, degrees.
    pub rms_error_deg: f64,
    /// Max |q_r − q|, degrees.
    pub max_abs_error_deg: f64,
    /// Max |q_r − q| after the first 2 s, degrees.
    pub max_abs_error_after_2s_deg: f64,
    /// First time after which |q_r − q| stays below 0.5°, s (the duration if never).
    pub convergence_time_s: f64,
    /// Total variation of τ divided by the duration, N·m/s (chattering).
    pub control_tv_nm_per_s: f64,
    /// RMS torque, N·m.
    pub rms_torque_nm: f64,
    /// RMS of ẑ0 − d1, rad/s² (SOSMCC only).
    pub d1_estimate_rms_error: Option<f64>,
    /// RMS of η̂0 − d2, rad/s² (SOSMCC only).
    pub d2_estimate_rms_error: Option<f64>,
    /// The first fault the daemon's safety monitor raised, if any ("name at t s").
    pub fault: Option<String>,
}

/// What one run produced.
pub struct Run {
    /// Its summary.
    pub summary: RunSummary,
    /// Every sample (one per period).
    pub samples: Vec<Sample>,
}

/// How a run is set up.
#[derive(Clone, Copy, Debug)]
pub struct RunSpec {
    /// Which scenario.
    pub scenario: Scenario,
    /// Which law.
    pub kind: ControllerKind,
    /// Simulated duration, s.
    pub duration: f64,
    /// Plant J, K, B scaled by 1 + mismatch relative to the controller's nominal values.
    pub mismatch: f64,
}

const DEG: f64 = 180.0 / core::f64::consts::PI;

/// Run one experiment: joint 0 of `config` with its gains for `spec.kind`, against the
/// simulated knee of `config.plant` in `spec.scenario`. It is the daemon's own control loop
/// ([`ControlLoop`]: the law, the limits and the safety monitor) on a virtual clock: enabled and
/// started at t = 0, one cycle per period, as fast as the CPU goes. A run that trips the safety
/// monitor carries the fault in its summary, and the knee's motion after it (under the fault's
/// reaction: a cut, a ramp or a hold).
pub fn run(config: &Config, joint: &JointConfig, spec: &RunSpec) -> Run {
    let dt = config.control_loop.control_dt();
    let exp = &config.experiments;
    let load = if spec.scenario == Scenario::Load { exp.load } else { LoadParams::default() };
    let mut plant = Plant::new(config.plant.mismatched(spec.mismatch), load, Reference::paper_knee().sample(0.0).d[0]);
    match spec.scenario {
        Scenario::Unmatched => plant.w1 = Disturbance::PaperProfile { amplitude: exp.unmatched_amplitude_nm },
        Scenario::Matched => plant.w2 = Disturbance::PaperProfile { amplitude: exp.matched_amplitude_nm },
        _ => {}
    }
    let rig = SimRig::new(vec![plant], dt, config.plant.actuation_delay_periods as usize);
    let nominal = match spec.kind {
        ControllerKind::Smc => joint.nominal(joint.smc.normalisation),
        _ => joint.nominal(joint.sosmcc.normalisation),
    };
    let mut one = config.clone();
    one.joints = vec![JointConfig { controller: spec.kind.into(), ..joint.clone() }];
    let mut lp = ControlLoop::new(rig, &one);
    let mut events = FirstFault::default();
    let origin = origin_bytes("simulate");
    for command in [RtCommand::Enable, RtCommand::StartTrajectory] {
        lp.apply(&RtRequest { id: 0, command, origin, sender: Sender::EXOD }, &mut events);
    }
    let steps = (spec.duration / dt).round() as usize;
    let mut samples = Vec::with_capacity(steps);
    let mut state = StateSample::new();
    for k in 0..steps {
        let t = (k + 1) as f64 * dt;
        lp.cycle((t * 1e9) as u64, &mut events, &mut state);
        let truth = lp.rig().truth(0).unwrap_or_default();
        let applied = lp.rig().applied(0);
        let js = &state.joints[0];
        let x3 = truth.theta - truth.q;
        samples.push(Sample {
            t,
            q_r: js.q_r[0],
            q: truth.q,
            theta: truth.theta,
            torque: js.torque_command,
            terms: Terms {
                e1: js.e1,
                s: js.s,
                u_m: js.u_m,
                z_m: js.z_m,
                x2_hat: js.x2_hat,
                x4_hat: js.x4_hat,
                z0_hat: js.z0_hat,
                z1_hat: js.z1_hat,
                eta0_hat: js.eta0_hat,
            },
            d1: truth.ddq - nominal.b1 * x3,
            d2: (truth.ddtheta - truth.ddq) - applied / nominal.inertia_motor + nominal.a3 * x3,
        });
    }
    let mut summary = summarise(spec, &samples);
    summary.fault = events.0.map(|(code, ns)| format!("{} at {:.3} s", fault::name(code), ns as f64 * 1e-9));
    Run { summary, samples }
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

fn rms(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

fn summarise(spec: &RunSpec, samples: &[Sample]) -> RunSummary {
    let err = |s: &Sample| (s.q_r - s.q) * DEG;
    let max_abs = |it: &mut dyn Iterator<Item = f64>| it.fold(0.0f64, |m, x| m.max(x.abs()));
    let convergence = samples
        .iter()
        .rposition(|s| err(s).abs() >= 0.5)
        .map(|i| samples.get(i + 1).map_or(spec.duration, |s| s.t))
        .unwrap_or(0.0);
    let tv: f64 = samples.windows(2).map(|w| (w[1].torque - w[0].torque).abs()).sum::<f64>() / spec.duration;
    let sosmcc = spec.kind == ControllerKind::Sosmcc;
    RunSummary {
        scenario: spec.scenario.name().into(),
        controller: controller_name(spec.kind).into(),
        rms_error_deg: rms(samples.iter().map(err)),
        max_abs_error_deg: max_abs(&mut samples.iter().map(err)),
        max_abs_error_after_2s_deg: max_abs(&mut samples.iter().filter(|s| s.t > 2.0).map(err)),
        convergence_time_s: convergence,
        control_tv_nm_per_s: tv,
        rms_torque_nm: rms(samples.iter().map(|s| s.torque)),
        d1_estimate_rms_error: sosmcc.then(|| rms(samples.iter().map(|s| s.terms.z0_hat - s.d1))),
        d2_estimate_rms_error: sosmcc.then(|| rms(samples.iter().map(|s| s.terms.eta0_hat - s.d2))),
        fault: None,
    }
}

/// The paper's own gains, verbatim, as joint configurations to compare against (section 5):
/// SOSMCC with b1 = 1, unscaled λ, k1 = 15; the same with k1 = 18 (satisfying eq. 25); the
/// cascade PD's no-load gains read as SI; conventional SMC with k_s = 30 on b1 = 1.
pub fn paper_variants(joint: &JointConfig) -> Vec<(&'static str, ControllerKind, JointConfig)> {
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
    vec![
        ("sosmcc-paper", ControllerKind::Sosmcc, sos),
        ("sosmcc-paper-k1-18", ControllerKind::Sosmcc, sos18),
        ("pd-paper", ControllerKind::Pd, pd),
        ("smc-paper", ControllerKind::Smc, smc),
    ]
}

/// Run every job, spread over `threads` threads, keeping the jobs' order.
pub fn run_all(config: &Config, jobs: &[(String, JointConfig, RunSpec)], threads: usize) -> Vec<Run> {
    let threads = threads.clamp(1, jobs.len().max(1));
    let per = jobs.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = jobs
            .chunks(per)
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|(label, joint, spec)| {
                            let mut r = run(config, joint, spec);
                            r.summary.controller = label.clone();
                            r
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("a simulation thread panicked")).collect()
    })
}
