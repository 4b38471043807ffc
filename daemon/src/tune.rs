//! The equal-effort gain search (`exod tune`): for each law, the same number of grid points
//! and the same criterion — the worst RMS tracking error over the four scenarios, among the
//! points that never trip the daemon's safety monitor — so that no baseline is tuned to lose. SOSMCC's grid follows the paper's design method: both
//! observer polynomials keep the paper's root pattern scaled by a bandwidth, the surface keeps
//! its poles, and k1 sits 10 % above eq. 25's bound for the chosen k2.

use crate::config::{Config, JointConfig};
use crate::simulate::{run, RunSpec, Scenario};
use exo_control::gains::k1_lower_bound;
use exo_control::ControllerKind;

/// One evaluated grid point.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// The joint configuration tried.
    pub joint: JointConfig,
    /// RMS error per scenario (ALL order), degrees.
    pub rms_deg: [f64; 4],
    /// The criterion: the worst of them (infinite if a run diverged).
    pub score: f64,
    /// The largest control total variation over the scenarios, N·m/s (chattering).
    pub tv_max: f64,
    /// The first safety fault any of its runs raised: such a point is not admissible, whatever
    /// its error (it is ranked after every point that ran clean).
    pub fault: Option<String>,
    /// Human-readable values of the searched parameters.
    pub label: String,
}

/// Levels per searched parameter (4 parameters each: 4⁴ = 256 points per law).
const LEVELS: usize = 4;

fn grid<const N: usize>(axes: [[f64; LEVELS]; N]) -> Vec<[f64; N]> {
    let total = LEVELS.pow(N as u32);
    (0..total)
        .map(|mut i| {
            core::array::from_fn(|a| {
                let v = axes[a][i % LEVELS];
                i /= LEVELS;
                v
            })
        })
        .collect()
}

/// The candidates for `kind` around the joint `base`.
pub fn candidates(base: &JointConfig, kind: ControllerKind) -> Vec<(JointConfig, String)> {
    match kind {
        ControllerKind::Pd => {
            grid([[16.0, 32.0, 64.0, 128.0], [0.0, 0.01, 0.05, 0.2], [50.0, 100.0, 200.0, 400.0], [0.3, 1.0, 3.0, 8.0]])
                .into_iter()
                .map(|[kp1, kd1, kp2, kd2]| {
                    let mut j = base.clone();
                    j.controller = crate::config::ControllerName::Pd;
                    j.pd.kp1 = kp1;
                    j.pd.kd1 = kd1;
                    j.pd.kp2 = kp2;
                    j.pd.kd2 = kd2;
                    (j, format!("kp1={kp1} kd1={kd1} kp2={kp2} kd2={kd2}"))
                })
                .collect()
        }
        ControllerKind::Smc => grid([
            [48.0, 96.0, 192.0, 384.0],
            [16.0, 64.0, 256.0, 1024.0],
            [3e4, 3e5, 3e6, 3e7],
            [250.0, 1000.0, 4000.0, 8000.0],
        ])
        .into_iter()
        .map(|[wp, z, ks, vc]| {
            let mut j = base.clone();
            j.controller = crate::config::ControllerName::Smc;
            j.smc.omega_p = wp;
            j.smc.z = z;
            j.smc.k_s = ks;
            j.smc.velocity_cutoff = vc;
            (j, format!("omega_p={wp} z={z} k_s={ks} velocity_cutoff={vc}"))
        })
        .collect(),
        ControllerKind::Sosmcc => grid([
            [20.0, 40.0, 80.0, 160.0],
            [80.0, 160.0, 320.0, 640.0],
            [48.0, 96.0, 192.0, 384.0],
            [2e1, 2e2, 2e3, 2e4],
        ])
        .into_iter()
        .map(|[bw1, bw2, wp, k2]| {
            let mut j = base.clone();
            j.controller = crate::config::ControllerName::Sosmcc;
            let s = &mut j.sosmcc;
            s.observer_unmatched.bandwidth = bw1;
            s.observer_matched.bandwidth = bw2;
            // The paper's surface shape, z = ω_p / 6, at a chosen speed.
            s.omega_p = wp;
            s.z = wp / 6.0;
            s.k2 = k2;
            s.k1 = (1.1 * k1_lower_bound(k2) * 100.0).round() / 100.0;
            let k1 = s.k1;
            (j, format!("bw1={bw1} bw2={bw2} omega_p={wp} z={} k2={k2} k1={k1}", wp / 6.0))
        })
        .collect(),
    }
}

/// Evaluate every candidate on all four scenarios for `duration` s, on `threads` threads.
pub fn search(config: &Config, kind: ControllerKind, duration: f64, threads: usize) -> Vec<Candidate> {
    let cands = candidates(&config.joints[0], kind);
    let threads = threads.max(1);
    let mut out: Vec<Candidate> = std::thread::scope(|scope| {
        let chunks: Vec<_> = cands.chunks(cands.len().div_ceil(threads)).collect();
        let handles: Vec<_> = chunks
            .into_iter()
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|(joint, label)| {
                            let mut rms_deg = [0.0; 4];
                            let mut tv_max = 0.0f64;
                            let mut fault = None;
                            for (slot, &scenario) in rms_deg.iter_mut().zip(Scenario::ALL.iter()) {
                                let r = run(config, joint, &RunSpec { scenario, kind, duration, mismatch: 0.0 });
                                tv_max = tv_max.max(r.summary.control_tv_nm_per_s);
                                fault = fault.or(r.summary.fault.map(|f| format!("{}: {f}", scenario.name())));
                                *slot = if r.summary.rms_error_deg.is_finite() {
                                    r.summary.rms_error_deg
                                } else {
                                    f64::INFINITY
                                };
                            }
                            let score = rms_deg.iter().cloned().fold(0.0, f64::max);
                            Candidate { joint: joint.clone(), rms_deg, score, tv_max, fault, label: label.clone() }
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_default()).collect()
    });
    out.sort_by(|a, b| {
        (a.fault.is_some(), a.score).partial_cmp(&(b.fault.is_some(), b.score)).unwrap_or(std::cmp::Ordering::Equal)
    });
    out
}
