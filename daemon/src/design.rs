//! SOSMCC's design quantities from the runs, and the gain checker's text for people
//! (`exod check-gains`, report.md): the perturbation bound φ_max and the |s| bound that
//! eqs. 24 and 29 need, measured on the scenarios (never defaulted), and the band the sampled
//! super-twisting law reaches at the control step.

use crate::config::{Config, JointConfig};
use crate::simulate::{self, convergence_time, Law, Run, RunSpec};
use exo_control::gains::{best_normalisation, CheckBounds, GainReport, Role};
use exo_control::super_twisting::sampled_band;
use exo_control::ControllerKind;
use std::fmt::Write as _;

/// φ_max and the |s| bound measured on SOSMCC's runs (the full law, label "sosmcc", every
/// scenario and variation that ran without a fault), after each run's convergence:
///
/// - the perturbation of eq. 14, p = (η̂0 − d2) + c2(ẑ0 − d1) + c3(ẑ1 − ż̂0) − ż̂1, from the
///   simulated plant's true d1, d2 and the observers' estimates (their rates by differences
///   over one period), and φ = ṗ + k3·p (eq. 15); φ_max = max |φ|;
/// - the |s| bound = max |s|.
///
/// None if no such run.
pub fn measure_bounds(runs: &[Run], joint: &JointConfig) -> Option<(f64, f64)> {
    let g = joint.sosmcc_gains();
    let (c2, c3, k3) = (g.surface.c2, g.surface.c3, g.super_twisting.k3);
    let mut phi_max = 0.0f64;
    let mut s_max = 0.0f64;
    let mut any = false;
    for r in runs.iter().filter(|r| r.summary.controller == "sosmcc" && r.summary.safety_fault.is_none()) {
        let from = convergence_time(&r.samples).unwrap_or(f64::INFINITY);
        let x = &r.samples;
        let mut p_prev: Option<f64> = None;
        for k in 1..x.len() {
            let dt = x[k].t - x[k - 1].t;
            let (a, b) = (&x[k - 1].terms, &x[k].terms);
            let z0_rate = (b.z0_hat - a.z0_hat) / dt;
            let z1_rate = (b.z1_hat - a.z1_hat) / dt;
            let p = (b.eta0_hat - x[k].d2) + c2 * (b.z0_hat - x[k].d1) + c3 * (b.z1_hat - z0_rate) - z1_rate;
            if x[k].t >= from {
                any = true;
                s_max = s_max.max(b.s.abs());
                if let Some(pp) = p_prev {
                    phi_max = phi_max.max(((p - pp) / dt + k3 * p).abs());
                }
                p_prev = Some(p);
            }
        }
    }
    (any && phi_max.is_finite() && s_max.is_finite()).then_some((phi_max, s_max))
}

/// Run SOSMCC on the whole suite and measure the bounds there.
pub fn measure_on_suite(config: &Config, threads: usize) -> Option<(f64, f64)> {
    let joint = &config.joints[0];
    let specs: Vec<RunSpec> = simulate::suite(config)
        .into_iter()
        .map(|(scenario, variation)| RunSpec {
            scenario,
            variation,
            law: Law::of(ControllerKind::Sosmcc, joint),
            duration: config.experiments.duration_s,
            start_after: 0.0,
        })
        .collect();
    measure_bounds(&simulate::run_all(config, &specs, threads), joint)
}

/// The band the sampled super-twisting law reaches with the joint's SOSMCC gains at step `dt`
/// and the modelled actuation delay, against a perturbation that meets eq. 24 with the margin
/// the gains leave (|ẇ| up to k2/2).
pub fn predicted_band(joint: &JointConfig, dt: f64) -> f64 {
    let g = joint.sosmcc_gains();
    sampled_band(&g.super_twisting, dt, g.actuator.delay_periods, 0.5 * g.super_twisting.k2)
}

fn report_text(out: &mut String, report: &GainReport) {
    for c in report.conditions() {
        let verdict = match (c.holds, c.role) {
            (true, _) => "holds",
            (false, Role::Info) => "fails",
            (false, _) => "FAILS",
        };
        let info = match c.role {
            Role::Admission => "",
            Role::Proof => " (the paper's proof)",
            Role::Info => " (for information)",
        };
        if c.bound.is_nan() {
            let _ = writeln!(out, "  {verdict:5}  {:30} {}{info}", c.source, c.requirement);
        } else {
            let _ = writeln!(
                out,
                "  {verdict:5}  {:30} {}: value {:.6e} vs bound {:.6e}{info}",
                c.source, c.requirement, c.value, c.bound
            );
        }
    }
}

/// Whether the checked gains are admitted (every admission condition holds), and whether the
/// paper's proof covers them too.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Verdict {
    /// exod accepts them.
    pub admitted: bool,
    /// Eq. 24 against the measured φ_max holds as well.
    pub proven: bool,
}

impl Verdict {
    const ALL: Verdict = Verdict { admitted: true, proven: true };
    fn and(self, r: &GainReport) -> Verdict {
        Verdict { admitted: self.admitted && r.all_hold(), proven: self.proven && r.proof_holds() }
    }
    const REFUSED: Verdict = Verdict { admitted: false, proven: false };
}

fn joint_text(out: &mut String, j: &JointConfig, dt: f64, bounds: Option<(f64, f64)>) -> Verdict {
    let mut all = Verdict::ALL;
    for kind in ControllerKind::ALL {
        let mut joint = j.clone();
        if let (ControllerKind::Sosmcc, Some((phi, s))) = (kind, bounds) {
            (joint.sosmcc.design.phi_max, joint.sosmcc.design.s_max) = (phi, s);
        }
        let _ = write!(out, "{} gains of joint {:?}", kind.name(), j.name);
        if kind == ControllerKind::Sosmcc {
            let d = &joint.sosmcc.design;
            let st = joint.sosmcc_gains().super_twisting;
            let _ = write!(
                out,
                ": k1 = {}, k2 = {}, k3 = {}; phi_max = {:.4e}, |s| <= {:.4e}",
                st.k1, st.k2, st.k3, d.phi_max, d.s_max
            );
            if let Ok(b) = CheckBounds::measured(d.phi_max, d.s_max) {
                let (beta, _) = best_normalisation(&st, &CheckBounds { phi_max: 0.0, ..b });
                let _ = write!(
                    out,
                    "; eqs. 24, 25, 29 on sigma = s / beta, beta = {beta:.4e} (values and bounds in sigma's units)"
                );
            }
        }
        let _ = writeln!(out);
        match joint.report(kind, dt) {
            Ok(r) => {
                report_text(out, &r);
                all = all.and(&r);
            }
            Err(e) => {
                let _ = writeln!(out, "  REFUSED {e}");
                all = Verdict::REFUSED;
            }
        }
    }
    all
}

/// `exod check-gains` for every joint of `config`: every law's conditions, SOSMCC with
/// `bounds` (φ_max, |s| bound) or the configured design bounds. Returns the text and the
/// verdict.
pub fn check_text(config: &Config, bounds: Option<(f64, f64)>) -> (String, Verdict) {
    let dt = config.control_loop.control_dt();
    let mut out = String::new();
    let mut all = Verdict::ALL;
    for j in &config.joints {
        let v = joint_text(&mut out, j, dt, bounds);
        all = Verdict { admitted: all.admitted && v.admitted, proven: all.proven && v.proven };
    }
    (out, all)
}

/// The same for the paper's verbatim SOSMCC gains (section 5) on joint 0's model.
pub fn check_paper_text(config: &Config, bounds: Option<(f64, f64)>) -> (String, Verdict) {
    let dt = config.control_loop.control_dt();
    let joint = simulate::paper_variants(&config.joints[0]).remove(0).joint;
    let mut j = joint.clone();
    if let Some((phi, s)) = bounds {
        (j.sosmcc.design.phi_max, j.sosmcc.design.s_max) = (phi, s);
    }
    let mut out = String::from("the paper's gains (section 5): ");
    let st = j.sosmcc_gains().super_twisting;
    let d = &j.sosmcc.design;
    let _ = writeln!(
        out,
        "k1 = {}, k2 = {}, k3 = {}; phi_max = {:.4e}, |s| <= {:.4e}",
        st.k1, st.k2, st.k3, d.phi_max, d.s_max
    );
    match j.report(ControllerKind::Sosmcc, dt) {
        Ok(r) => {
            report_text(&mut out, &r);
            (out, Verdict::ALL.and(&r))
        }
        Err(e) => {
            let _ = writeln!(out, "  REFUSED {e}");
            (out, Verdict::REFUSED)
        }
    }
}
