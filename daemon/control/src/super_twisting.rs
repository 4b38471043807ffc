//! The super-twisting law of eq. 10: u_m = −k1 |s|^½ sign(s) + z_m, ż_m = −k2 sign(s) − k3 z_m.

use crate::math::sign;

/// Gains k1, k2, k3 of eq. 10.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuperTwistingGains {
    /// k1 (proportional, on |s|^½).
    pub k1: f64,
    /// k2 (integral of sign(s)).
    pub k2: f64,
    /// k3 (leak of z_m).
    pub k3: f64,
}

impl SuperTwistingGains {
    /// The paper's k1 = 15, k2 = 24, k3 = 1 (section 5). Fails eq. 25.
    pub const PAPER: SuperTwistingGains = SuperTwistingGains { k1: 15.0, k2: 24.0, k3: 1.0 };
}

/// The super-twisting state z_m.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SuperTwisting {
    /// z_m of eq. 10.
    pub z_m: f64,
}

impl SuperTwisting {
    /// u_m of eq. 10 for the current `s`.
    #[inline]
    pub fn output(&self, g: &SuperTwistingGains, s: f64) -> f64 {
        -g.k1 * libm::sqrt(libm::fabs(s)) * sign(s) + self.z_m
    }

    /// z_m of eq. 10 advanced over `dt`. The leak −k3 z_m is integrated implicitly, so the
    /// update stays stable for any k3·dt.
    #[inline]
    pub fn advance(&mut self, g: &SuperTwistingGains, s: f64, dt: f64) {
        self.z_m = (self.z_m - dt * g.k2 * sign(s)) / (1.0 + dt * g.k3);
    }
}

/// The accuracy the sampled super-twisting law reaches on its own (Levant: |s| = O(dt²) for
/// a sampling step dt): the largest |s| after convergence of ṡ = u_m + w, eq. 10 evaluated every
/// `dt` on the sampled s and acting `delay_periods` periods later (as the drive latches it),
/// with a perturbation whose derivative reaches `phi` (w = (φ/ω)·sin(ωt), the worst of a few
/// ω). This is the band the theory predicts for the real loop when the perturbation it meets
/// is bounded by `phi`, measurement noise aside.
pub fn sampled_band(g: &SuperTwistingGains, dt: f64, delay_periods: u32, phi: f64) -> f64 {
    let mut worst = 0.0f64;
    let d = (delay_periods as usize).min(8);
    for omega in [2.0, 20.0, 200.0] {
        let mut st = SuperTwisting::default();
        let mut s = 0.0;
        let mut pending = [0.0f64; 9];
        let steps = 40_000usize;
        let inner = 10;
        let h = dt / inner as f64;
        for k in 0..steps {
            let u = st.output(g, s);
            st.advance(g, s, dt);
            pending.copy_within(0..8, 1);
            pending[0] = u;
            let acting = pending[d];
            for i in 0..inner {
                let t = (k * inner + i) as f64 * h;
                s += h * (acting + phi / omega * libm::sin(omega * t));
            }
            if k > steps / 2 {
                worst = worst.max(libm::fabs(s));
            }
        }
    }
    worst
}
