//! The gain checker: the super-twisting stability conditions (eqs. 24, 25, 29) and a
//! Routh–Hurwitz test of both observer polynomials (Lemma 2), as a structured report.

use crate::observer::ObserverGains;
use crate::sosmcc::SosmccGains;
use crate::super_twisting::SuperTwistingGains;

/// One checked condition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Condition {
    /// Where it comes from, e.g. "eq. 25".
    pub source: &'static str,
    /// What it asks, in words.
    pub requirement: &'static str,
    /// Whether it holds.
    pub holds: bool,
    /// The checked quantity (e.g. k1).
    pub value: f64,
    /// The bound it is compared with (NaN where a condition has no single bound).
    pub bound: f64,
}

/// The checker's verdict on a set of SOSMCC gains.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GainReport {
    /// Eq. 24, eq. 25, eq. 29, observer 1 Hurwitz, observer 2 Hurwitz, surface poles stable.
    pub conditions: [Condition; 6],
}

impl GainReport {
    /// Whether every condition holds.
    pub fn all_hold(&self) -> bool {
        self.conditions.iter().all(|c| c.holds)
    }
}

/// What the stability proof needs to know about the closed loop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CheckBounds {
    /// φ_max: bound on the perturbation of eq. 15 (|φ| ≤ φ_max), for eq. 24.
    pub phi_max: f64,
    /// Largest |s| in the operating region, for eq. 29 (|x1| = |s|^½ there).
    pub s_max: f64,
}

impl Default for CheckBounds {
    /// φ_max = 0 (eq. 24 then reduces to k2 > 1/√2) and |s| ≤ 1.
    fn default() -> Self {
        Self { phi_max: 0.0, s_max: 1.0 }
    }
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

/// The super-twisting conditions, eqs. 24, 25 and 29.
pub fn check_super_twisting(g: &SuperTwistingGains, b: &CheckBounds) -> [Condition; 3] {
    let k2_min = libm::fmax(core::f64::consts::FRAC_1_SQRT_2, b.phi_max);
    let k1_min = k1_lower_bound(g.k2);
    let k3_max = k3_upper_bound(g.k2, libm::sqrt(libm::fabs(b.s_max)));
    [
        Condition {
            source: "eq. 24",
            requirement: "k2 > max(1/sqrt(2), phi_max)",
            holds: g.k2 > k2_min,
            value: g.k2,
            bound: k2_min,
        },
        Condition {
            source: "eq. 25",
            requirement: "k1 > (2 k2^2 + 2 k2 - 1) / (2 sqrt(2 k2^2 - 1))",
            holds: k1_min.is_finite() && g.k1 > k1_min,
            value: g.k1,
            bound: k1_min,
        },
        Condition {
            source: "eq. 29",
            requirement: "0 < k3 < 4 (k2 + 1) sqrt(2 k2^2 - 1) / ((2 k2^2 + 2 k2 - 1) |x1|), |x1| = sqrt(s_max)",
            holds: g.k3 > 0.0 && g.k3 < k3_max,
            value: g.k3,
            bound: k3_max,
        },
    ]
}

/// Whether the monic-or-not polynomial `a` (highest power first) has all roots in the open
/// left half plane, by the Routh–Hurwitz criterion: the first column of the Routh array is
/// all of one sign and non-zero.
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
    Condition {
        source,
        requirement: "s^5 + l5 s^4 + l4 s^3 + l3 s^2 + l2 s + l1 Hurwitz (Routh), exponents in (0, 1]",
        holds: is_hurwitz(&g.polynomial()) && g.exponents.values().iter().all(|&v| v > 0.0 && v <= 1.0),
        value: f64::NAN,
        bound: f64::NAN,
    }
}

/// The full report for SOSMCC gains: eqs. 24, 25, 29, both observers (Lemma 2) and the
/// surface (eq. 11: c1, c2, c3 > 0 and c2 c3 > c1, the Routh test of p³ + c3 p² + c2 p + c1).
pub fn check_sosmcc(g: &SosmccGains, b: &CheckBounds) -> GainReport {
    let [c24, c25, c29] = check_super_twisting(&g.super_twisting, b);
    let c = g.surface;
    let surface_ok = c.c1 > 0.0 && c.c2 > 0.0 && c.c3 > 0.0 && c.c2 * c.c3 > c.c1;
    GainReport {
        conditions: [
            c24,
            c25,
            c29,
            hurwitz_condition("Lemma 2, observer 1 (eq. 8)", &g.observer_unmatched),
            hurwitz_condition("Lemma 2, observer 2 (eq. 9)", &g.observer_matched),
            Condition {
                source: "eq. 11",
                requirement: "p^3 + c3 p^2 + c2 p + c1 Hurwitz",
                holds: surface_ok,
                value: f64::NAN,
                bound: f64::NAN,
            },
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's k1 = 15 with k2 = 24 fails eq. 25 (bound 17.67); k1 = 18 passes.
    #[test]
    fn paper_gains_fail_eq25() {
        let mut g = SosmccGains::paper(2.2e-3);
        let r = check_sosmcc(&g, &CheckBounds::default());
        assert!(!r.all_hold());
        let c25 = r.conditions[1];
        assert_eq!(c25.source, "eq. 25");
        assert!(!c25.holds);
        assert!((c25.bound - 17.67).abs() < 0.01, "{}", c25.bound);
        assert!(r.conditions[0].holds && r.conditions[2].holds);
        g.super_twisting.k1 = 18.0;
        assert!(check_sosmcc(&g, &CheckBounds::default()).all_hold());
    }

    /// Routh–Hurwitz agrees with known root sets, including the paper's polynomials.
    #[test]
    fn routh_hurwitz_known_polynomials() {
        assert!(is_hurwitz(&ObserverGains::PAPER_UNMATCHED.polynomial()));
        assert!(is_hurwitz(&ObserverGains::PAPER_MATCHED.polynomial()));
        // (s+3)^4 (s+2) = s^5 + 14 s^4 + 78 s^3 + 216 s^2 + 297 s + 162.
        assert!(is_hurwitz(&[1.0, 14.0, 78.0, 216.0, 297.0, 162.0]));
        // (s-1)(s+1)^4: one root in the right half plane.
        assert!(!is_hurwitz(&[1.0, 3.0, 2.0, -2.0, -3.0, -1.0]));
        // s^5 + s^4 + s^3 + s^2 + s + 1 has roots on the imaginary axis.
        assert!(!is_hurwitz(&[1.0; 6]));
        assert!(!is_hurwitz(&[1.0, f64::NAN, 1.0, 1.0, 1.0, 1.0]));
        // Scaling by a bandwidth keeps stability.
        assert!(is_hurwitz(&ObserverGains::PAPER_MATCHED.scaled(40.0).polynomial()));
    }

    /// Eq. 29 binds k3 from above as the operating region grows.
    #[test]
    fn eq29_depends_on_region() {
        let g = SuperTwistingGains::PAPER;
        let small = check_super_twisting(&g, &CheckBounds { phi_max: 0.0, s_max: 1.0 });
        let huge = check_super_twisting(&g, &CheckBounds { phi_max: 0.0, s_max: 100.0 });
        assert!(small[2].holds);
        assert!(!huge[2].holds);
        let needs_big_k2 = check_super_twisting(&g, &CheckBounds { phi_max: 30.0, s_max: 1.0 });
        assert!(!needs_big_k2[0].holds);
    }
}
