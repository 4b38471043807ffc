//! Convergence of the finite-time observer (Lemma 2, eqs. 8, 9) on known signals.

use exo_control::observer::{Exponents, FiniteTimeObserver, ObserverGains};

/// Errors after `settle` seconds of observing y = a sin(ω t) + b1·x3 model with u = 0:
/// the observer must recover ẏ and the "disturbance" ÿ. Returns the max errors of
/// (rate, disturbance) over the last part of the run.
fn observe_sine(gains: ObserverGains, quantum: f64, seconds: f64) -> (f64, f64) {
    let dt = 1e-3;
    let (a, w) = (0.3, 2.0);
    let mut o = FiniteTimeObserver::new(gains);
    o.reset(0.0, 0.0);
    let mut worst = (0.0f64, 0.0f64);
    let n = (seconds / dt) as usize;
    for k in 1..=n {
        let t = k as f64 * dt;
        let y = a * (w * t).sin();
        let yq = if quantum > 0.0 { (y / quantum).floor() * quantum + 0.5 * quantum } else { y };
        o.step(yq, 0.0, 0.0, dt);
        let tn = t;
        if tn > 0.5 * seconds {
            worst.0 = worst.0.max((o.rate() - a * w * (w * tn).cos()).abs());
            worst.1 = worst.1.max((o.disturbance() + a * w * w * (w * tn).sin()).abs());
        }
    }
    worst
}

/// The homogeneous exponents 1 + iγ converge on a sampled sine with the paper's λ scaled to a
/// bandwidth, both observers; error well below the signal's own size (0.6 rad/s, 1.2 rad/s²).
#[test]
fn homogeneous_reading_converges() {
    for g in [ObserverGains::PAPER_UNMATCHED, ObserverGains::PAPER_MATCHED] {
        let (rate, dist) = observe_sine(g.scaled(10.0), 0.0, 10.0);
        assert!(rate < 1e-3 && dist < 1e-2, "rate {rate} dist {dist}");
    }
}

/// Lemma 2 read as printed ((6−i)γ + 1 on row i) does not converge to comparable accuracy.
#[test]
fn printed_reading_does_not_converge() {
    let mut g = ObserverGains::PAPER_UNMATCHED.scaled(10.0);
    let (hr, hd) = observe_sine(g, 0.0, 10.0);
    g.exponents = Exponents::Printed { gamma: -2.0 / 15.0 };
    let (pr, pd) = observe_sine(g, 0.0, 10.0);
    assert!(pr > 10.0 * hr && pd > 10.0 * hd, "printed {pr} {pd} vs homogeneous {hr} {hd}");
}

/// With the configured 17-bit joint encoder's quantisation (and the configured γ = −0.02)
/// the estimates stay bounded and useful: rate within 1 % and disturbance within 10 % of the
/// signal's own amplitude (0.6 rad/s, 1.2 rad/s²). The paper's γ = −2/15 amplifies the
/// quantisation more (the low exponents have unbounded gain near zero error).
#[test]
fn converges_with_quantisation() {
    let q = core::f64::consts::TAU / 131072.0;
    let g = ObserverGains { exponents: Exponents::Homogeneous { gamma: -0.02 }, ..ObserverGains::PAPER_UNMATCHED }
        .scaled(10.0);
    let (rate, dist) = observe_sine(g, q, 10.0);
    assert!(rate < 0.006 && dist < 0.12, "rate {rate} dist {dist}");
    let paper_gamma = ObserverGains::PAPER_UNMATCHED.scaled(10.0);
    let (prate, pdist) = observe_sine(paper_gamma, q, 10.0);
    assert!(pdist > dist, "paper γ {prate} {pdist} vs {rate} {dist}");
}

/// The exponents of the two readings, as the spec lists them.
#[test]
fn exponent_values() {
    let h = Exponents::PAPER.values();
    let want = [13.0 / 15.0, 11.0 / 15.0, 3.0 / 5.0, 7.0 / 15.0, 1.0 / 3.0];
    for (a, b) in h.iter().zip(want) {
        assert!((a - b).abs() < 1e-12);
    }
    let p = Exponents::Printed { gamma: -2.0 / 15.0 }.values();
    for (a, b) in p.iter().zip(want.iter().rev()) {
        assert!((a - b).abs() < 1e-12);
    }
}

/// The time after which every estimation error stays below `eps` (of an initial error of 1 in
/// the measured state), observing a constant signal the observer's model describes exactly.
fn settling_times(exponents: Exponents, eps: &[f64]) -> Vec<f64> {
    let g = ObserverGains { exponents, substeps: 10, ..ObserverGains::PAPER_UNMATCHED }.scaled(10.0);
    let mut o = FiniteTimeObserver::new(g);
    o.reset(1.0, 0.0);
    let dt = 1e-4;
    let mut last_above = vec![0.0; eps.len()];
    for k in 1..=40_000 {
        o.step(0.0, 0.0, 0.0, dt);
        let err = [o.measured(), o.rate(), o.disturbance(), o.disturbance_rate(), o.disturbance_accel()]
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        for (i, &e) in eps.iter().enumerate() {
            if err >= e {
                last_above[i] = k as f64 * dt;
            }
        }
    }
    last_above
}

/// Lemma 2's observer converges in finite time, the linear one (γ = 0) only exponentially: the
/// exponential observer needs about the same extra time for every further decade of accuracy
/// (t ≈ ln(1/ε)/σ: at least 50 ms per decade here), while the homogeneous one (γ = −2/15) gets
/// from 10⁻² to 10⁻⁶ in a tenth of that time: its settling time has a finite limit as ε → 0.
#[test]
fn finite_time_versus_exponential_convergence() {
    let eps = [1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6];
    let linear = settling_times(Exponents::Homogeneous { gamma: -1e-12 }, &eps);
    let finite = settling_times(Exponents::Homogeneous { gamma: -2.0 / 15.0 }, &eps);
    assert!(linear.windows(2).all(|w| w[1] - w[0] > 0.05), "linear {linear:?}");
    let (tail_linear, tail_finite) = (linear[5] - linear[1], finite[5] - finite[1]);
    assert!(tail_finite < 0.1 * tail_linear, "finite {finite:?} linear {linear:?}");
    assert!(finite[5] < linear[5], "finite {finite:?} linear {linear:?}");
}
