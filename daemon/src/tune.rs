//! The equal-effort gain search (`exod tune`): for every law ~250 grid points and one
//! criterion, robustness included: the worst RMS tracking error over the paper's four
//! scenarios, each on the nominal plant, with J, K, B ±30 % and with the noisy encoder (16 runs
//! per point), among the points that the gain checker accepts and that never trip the daemon's
//! safety monitor in them. A point that is only good on the nominal plant, or sits on a stability edge
//! that ±30 % crosses, loses. No baseline is tuned to lose: each gets the same number of points
//! and the same runs, and its grid was moved until the optimum was inside it.

use crate::config::{Config, ControllerName, JointConfig};
use crate::simulate::{run, suite, Law, RunSpec, Scenario, Variation};
use exo_control::gains::{least_k1_eq25, CheckBounds};
use exo_control::ControllerKind;

/// One evaluated grid point.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// The joint configuration tried.
    pub joint: JointConfig,
    /// The criterion: the worst RMS error over the runs, deg (infinite if a run diverged).
    pub score: f64,
    /// Where the worst was.
    pub worst_at: String,
    /// The largest control total variation over the runs, N·m/s (chattering).
    pub tv_max: f64,
    /// Why it is not admissible: the gain checker refused it, or a run tripped the safety
    /// monitor (ranked after every admissible point, whatever its error).
    pub refused: Option<String>,
    /// Human-readable values of the searched parameters.
    pub label: String,
}

fn grid<const N: usize>(axes: [&[f64]; N]) -> Vec<[f64; N]> {
    let total: usize = axes.iter().map(|a| a.len()).product();
    (0..total)
        .map(|mut i| {
            core::array::from_fn(|a| {
                let v = axes[a][i % axes[a].len()];
                i /= axes[a].len();
                v
            })
        })
        .collect()
}

/// The least k1 that eq. 25 admits for `k2` over the normalisations of s (≈ 1.41·√k2), times
/// 1.1: SOSMCC's k1 follows k2 by the design rule rather than being searched.
pub fn k1_for(k2: f64) -> f64 {
    let b = CheckBounds { phi_max: 1e-12, s_max: 1e-12 };
    (1.1 * least_k1_eq25(k2, &b) * 100.0).round() / 100.0
}

/// The candidates for `kind` around the joint `base`.
pub fn candidates(base: &JointConfig, kind: ControllerKind) -> Vec<(JointConfig, String)> {
    let with = |f: &dyn Fn(&mut JointConfig) -> String| {
        let mut j = base.clone();
        j.controller = ControllerName::from(kind);
        let label = f(&mut j);
        (j, label)
    };
    match kind {
        ControllerKind::Pd => grid([
            &[16.0, 32.0, 64.0][..],
            &[0.0, 0.02, 0.08],
            &[50.0, 100.0, 200.0],
            &[0.25, 0.5, 1.0],
            &[100.0, 300.0, 1000.0],
        ])
        .into_iter()
        .map(|[kp1, kd1, kp2, kd2, dc]| {
            with(&|j| {
                (j.pd.kp1, j.pd.kd1, j.pd.kp2, j.pd.kd2, j.pd.derivative_cutoff) = (kp1, kd1, kp2, kd2, dc);
                format!("kp1={kp1} kd1={kd1} kp2={kp2} kd2={kd2} derivative_cutoff={dc}")
            })
        })
        .collect(),
        ControllerKind::Smc | ControllerKind::SmcBl => {
            // k_s up to the switching torque the checker allows (J·k_s/b1 ≤ 15 N·m: 7.2e6), the
            // velocity filters up to the Nyquist rate (3142 rad/s).
            let layers: &[f64] = if kind == ControllerKind::Smc { &[0.0] } else { &[1e3, 1e4, 1e5] };
            let (wps, kss, vcs): (&[f64], &[f64], &[f64]) = if kind == ControllerKind::Smc {
                (&[24.0, 48.0, 96.0, 192.0], &[3e5, 1e6, 3e6, 7e6], &[250.0, 1000.0, 2000.0, 3000.0])
            } else {
                (&[48.0, 96.0, 192.0], &[1e6, 3e6, 7e6], &[1000.0, 2000.0, 3000.0])
            };
            let zs: &[f64] =
                if kind == ControllerKind::Smc { &[16.0, 64.0, 256.0, 1024.0] } else { &[16.0, 64.0, 256.0] };
            grid([wps, zs, kss, vcs, layers])
                .into_iter()
                .map(|[wp, z, ks, vc, phi]| {
                    with(&|j| {
                        let s = if kind == ControllerKind::Smc { &mut j.smc } else { &mut j.smc_bl };
                        (s.omega_p, s.z, s.k_s, s.velocity_cutoff, s.boundary_layer) = (wp, z, ks, vc, phi);
                        format!("omega_p={wp} z={z} k_s={ks} velocity_cutoff={vc} boundary_layer={phi}")
                    })
                })
                .collect()
        }
        ControllerKind::Sosmcc => grid([
            &[20.0, 40.0, 80.0, 160.0][..],
            &[40.0, 80.0, 120.0, 160.0],
            &[24.0, 48.0, 96.0, 192.0],
            &[1e4, 1e5, 1e6, 1e7],
        ])
        .into_iter()
        .map(|[bw1, bw2, wp, k2]| {
            with(&|j| {
                let s = &mut j.sosmcc;
                s.observer_unmatched.bandwidth = bw1;
                s.observer_matched.bandwidth = bw2;
                // The paper's surface shape, z = ω_p / 6, at a chosen speed.
                s.omega_p = wp;
                s.z = wp / 6.0;
                s.k2 = k2;
                s.k1 = k1_for(k2);
                format!("bw1={bw1} bw2={bw2} omega_p={wp} z={} k2={k2} k1={}", wp / 6.0, s.k1)
            })
        })
        .collect(),
    }
}

/// The runs of the criterion: the paper's scenarios × (nominal, ±mismatch, noisy encoder).
pub fn criterion_cases(config: &Config) -> Vec<(Scenario, Variation)> {
    suite(config).into_iter().filter(|(s, _)| Scenario::PAPER.contains(s)).collect()
}

/// Score one joint configuration for `kind`: (worst RMS, where, largest TV, why refused).
pub fn score(
    config: &Config,
    joint: &JointConfig,
    kind: ControllerKind,
    duration: f64,
) -> (f64, String, f64, Option<String>) {
    if let Err(e) = joint.check(kind, config.control_loop.control_dt()) {
        return (f64::INFINITY, String::new(), 0.0, Some(format!("gain checker: {e}")));
    }
    let (mut worst, mut at, mut tv, mut refused) = (0.0f64, String::new(), 0.0f64, None);
    for (scenario, variation) in criterion_cases(config) {
        let spec = RunSpec { scenario, variation, law: Law::of(kind, joint), duration, start_after: 0.0 };
        let r = run(config, &spec);
        tv = tv.max(r.summary.control_tv_nm_s);
        if refused.is_none() {
            refused = r.summary.safety_fault.map(|f| format!("{}: {f}", r.summary.scenario));
        }
        let rms = if r.summary.rms_error_deg.is_finite() { r.summary.rms_error_deg } else { f64::INFINITY };
        if rms > worst {
            (worst, at) = (rms, r.summary.scenario.clone());
        }
        if refused.is_some() {
            break;
        }
    }
    (worst, at, tv, refused)
}

/// Evaluate every candidate for `duration` s per run, on `threads` threads; best first.
pub fn search(config: &Config, kind: ControllerKind, duration: f64, threads: usize) -> Vec<Candidate> {
    let cands = candidates(&config.joints[0], kind);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<Candidate> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads.max(1))
            .map(|_| {
                scope.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some((joint, label)) = cands.get(i) else { break };
                        let (score, worst_at, tv_max, refused) = score(config, joint, kind, duration);
                        done.push(Candidate {
                            joint: joint.clone(),
                            score,
                            worst_at,
                            tv_max,
                            refused,
                            label: label.clone(),
                        });
                    }
                    done
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_default()).collect()
    });
    out.sort_by(|a, b| {
        (a.refused.is_some(), a.score).partial_cmp(&(b.refused.is_some(), b.score)).unwrap_or(std::cmp::Ordering::Equal)
    });
    out
}
