//! The finite-time state observer of Lemma 2 (paper eqs. 7, 8, 9), one generic type used twice:
//! the unmatched-disturbance observer (eq. 8) observes x1 with input b1·x3, the matched one
//! (eq. 9) observes x3 with input J⁻¹τ − a3·x3.

use crate::math::{pow_positive, sign};

/// The exponents ν on the five correction terms, top row (x̂ of the measured state) first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Exponents {
    /// Row i (i = 1..5 from the top) carries 1 + iγ, the homogeneous choice that the
    /// finite-time proof of Perruquetti et al. (IEEE TAC 2008) needs; γ ∈ (−1/5, 0).
    /// With the paper's γ = −2/15: 13/15, 11/15, 3/5, 7/15, 1/3. The default.
    Homogeneous {
        /// γ = −p/q.
        gamma: f64,
    },
    /// Row i carries (m+n+1−i)γ + 1 = (6−i)γ + 1, Lemma 2 as printed (the reverse order).
    /// Kept to show that it does not converge (see the tests).
    Printed {
        /// γ = −p/q.
        gamma: f64,
    },
    /// Any five exponents in (0, 1], top row first.
    Custom([f64; 5]),
}

impl Exponents {
    /// The paper's γ = −2/15 with the homogeneous reading.
    pub const PAPER: Exponents = Exponents::Homogeneous { gamma: -2.0 / 15.0 };

    /// The five exponents, top row first.
    pub fn values(&self) -> [f64; 5] {
        match *self {
            Exponents::Homogeneous { gamma } => core::array::from_fn(|i| 1.0 + (i as f64 + 1.0) * gamma),
            Exponents::Printed { gamma } => core::array::from_fn(|i| 1.0 + (5.0 - i as f64) * gamma),
            Exponents::Custom(v) => v,
        }
    }
}

/// Gains of one observer: `lambda[j-1]` = λ·,j of the paper, the coefficients of the Hurwitz
/// polynomial p(s) = s⁵ + λ5 s⁴ + λ4 s³ + λ3 s² + λ2 s + λ1 (Lemma 2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObserverGains {
    /// λ1..λ5.
    pub lambda: [f64; 5],
    /// Exponents of the correction terms.
    pub exponents: Exponents,
    /// Explicit-Euler substeps per control period (≥ 1).
    pub substeps: u32,
}

impl ObserverGains {
    /// Observer 1 (unmatched, eq. 8) with the paper's λ1,j = 162, 297, 216, 78, 17.
    pub const PAPER_UNMATCHED: ObserverGains =
        ObserverGains { lambda: [162.0, 297.0, 216.0, 78.0, 17.0], exponents: Exponents::PAPER, substeps: 10 };
    /// Observer 2 (matched, eq. 9) with the paper's λ2,j = 81, 108, 164, 66, 16.
    pub const PAPER_MATCHED: ObserverGains =
        ObserverGains { lambda: [81.0, 108.0, 164.0, 66.0, 16.0], exponents: Exponents::PAPER, substeps: 10 };

    /// The same polynomial with every root multiplied by `omega`: λj → λj·ω^(6−j). This keeps
    /// Hurwitz stability and the root pattern while setting the observer's bandwidth.
    pub fn scaled(mut self, omega: f64) -> Self {
        let mut p = 1.0;
        for j in (0..5).rev() {
            p *= omega;
            self.lambda[j] *= p;
        }
        self
    }

    /// The coefficients of p(s), highest power first: [1, λ5, λ4, λ3, λ2, λ1].
    pub fn polynomial(&self) -> [f64; 6] {
        let l = self.lambda;
        [1.0, l[4], l[3], l[2], l[1], l[0]]
    }
}

/// The observer's state: x̂ of the measured state, x̂ of its derivative, and the lumped
/// disturbance with its first two derivatives (φ̂0, φ̂1, φ̂2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FiniteTimeObserver {
    gains: ObserverGains,
    nu: [f64; 5],
    /// [x̂a, x̂b, φ̂0, φ̂1, φ̂2].
    state: [f64; 5],
    /// The measurement of the previous step, the start of the interpolation.
    y_prev: f64,
}

impl FiniteTimeObserver {
    /// A new observer resting at zero.
    pub fn new(gains: ObserverGains) -> Self {
        Self { gains, nu: gains.exponents.values(), state: [0.0; 5], y_prev: 0.0 }
    }

    /// The gains in use.
    pub fn gains(&self) -> &ObserverGains {
        &self.gains
    }

    /// New gains; the estimates stay (they estimate the same signals whatever the gains).
    pub fn set_gains(&mut self, gains: ObserverGains) {
        self.gains = gains;
        self.nu = gains.exponents.values();
    }

    /// Start from a measured value `y` and derivative estimate `dy`, disturbances unknown (0).
    pub fn reset(&mut self, y: f64, dy: f64) {
        self.reset_with_disturbance(y, dy, 0.0);
    }

    /// Start from `y`, `dy` and a disturbance estimate `d` (its derivatives 0).
    pub fn reset_with_disturbance(&mut self, y: f64, dy: f64, d: f64) {
        self.state = [y, dy, if d.is_finite() { d } else { 0.0 }, 0.0, 0.0];
        self.y_prev = y;
    }

    /// Advance one control period `dt` (eqs. 8, 9) from the previous sample to the new
    /// measurement `y`, with the known input of the second row going linearly from `u0` to
    /// `u1` over the period. Afterwards the state estimates the instant of `y`.
    ///
    /// Discretisation: explicit Euler in `gains.substeps` steps, comparing the estimate with
    /// the measurement interpolated linearly between samples. Holding the new sample over the
    /// whole period instead would feed the observer a staircase whose edges it reads as
    /// disturbance curvature: its ẑ0 error then grows with the bandwidth instead of shrinking
    /// (see the tests). Non-finite inputs leave the state untouched; a state that turns
    /// non-finite restarts from the measurement.
    pub fn step(&mut self, y: f64, u0: f64, u1: f64, dt: f64) {
        if !(y.is_finite() && u0.is_finite() && u1.is_finite() && dt.is_finite()) {
            return;
        }
        let n = self.gains.substeps.max(1);
        let h = dt / n as f64;
        let l = self.gains.lambda;
        for i in 0..n {
            let f = (i as f64 + 0.5) / n as f64;
            let yi = self.y_prev + f * (y - self.y_prev);
            let u = u0 + f * (u1 - u0);
            let c = self.corrections(yi - self.state[0]);
            let x = self.state;
            // Row i: λ_{6-i} sig(e)^{ν_i}, top (i = 1) first.
            self.state[0] += h * (x[1] + l[4] * c[0]);
            self.state[1] += h * (x[2] + u + l[3] * c[1]);
            self.state[2] += h * (x[3] + l[2] * c[2]);
            self.state[3] += h * (x[4] + l[1] * c[3]);
            self.state[4] += h * (l[0] * c[4]);
        }
        self.y_prev = y;
        if !self.state.iter().all(|v| v.is_finite()) {
            self.reset(y, 0.0);
        }
    }

    /// sig(e)^νᵢ for the five rows. The homogeneous exponents are 1 + jγ, so one `pow` gives
    /// them all: |e|^(1+jγ) = |e|·(|e|^γ)^j, five times cheaper on the 1 kHz path.
    fn corrections(&self, e: f64) -> [f64; 5] {
        let a = libm::fabs(e);
        if a == 0.0 {
            return [0.0; 5];
        }
        let sg = sign(e);
        match self.gains.exponents {
            Exponents::Homogeneous { gamma } | Exponents::Printed { gamma } => {
                let g = pow_positive(a, gamma);
                let mut p = [0.0; 5];
                let mut acc = a;
                for v in p.iter_mut() {
                    acc *= g;
                    *v = sg * acc;
                }
                // p[j-1] = sig(e)^(1+jγ); map rows to j.
                if matches!(self.gains.exponents, Exponents::Homogeneous { .. }) {
                    p
                } else {
                    [p[4], p[3], p[2], p[1], p[0]]
                }
            }
            Exponents::Custom(_) => core::array::from_fn(|i| sg * pow_positive(a, self.nu[i])),
        }
    }

    /// Estimate of the measured state (x̂1 or x̂3).
    pub fn measured(&self) -> f64 {
        self.state[0]
    }
    /// Estimate of its derivative (x̂2 or x̂4).
    pub fn rate(&self) -> f64 {
        self.state[1]
    }
    /// Estimate of the lumped disturbance (ẑ0 = d̂1 or η̂0 = d̂2).
    pub fn disturbance(&self) -> f64 {
        self.state[2]
    }
    /// Estimate of the disturbance's first derivative (ẑ1 or η̂1).
    pub fn disturbance_rate(&self) -> f64 {
        self.state[3]
    }
    /// Estimate of the disturbance's second derivative (ẑ2 or η̂2).
    pub fn disturbance_accel(&self) -> f64 {
        self.state[4]
    }
}
