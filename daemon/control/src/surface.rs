//! The sliding surface of eq. 11, s = c1 e1 + c2 e2 + c3 e3 + e4.

/// Coefficients c1, c2, c3 of eq. 11.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceGains {
    /// c1, s⁻³.
    pub c1: f64,
    /// c2, s⁻².
    pub c2: f64,
    /// c3, s⁻¹.
    pub c3: f64,
}

impl SurfaceGains {
    /// The paper's pole placement (section 5): on s = 0 the error obeys
    /// (p + ω_p)²(p + z) = 0, so c1 = z ω_p², c2 = 2 ω_p z + ω_p², c3 = z + 2 ω_p.
    /// The paper's z = 2, ω_p = 12 give c1 = 288, c2 = 192, c3 = 26.
    pub fn from_poles(z: f64, omega_p: f64) -> Self {
        Self { c1: z * omega_p * omega_p, c2: 2.0 * omega_p * z + omega_p * omega_p, c3: z + 2.0 * omega_p }
    }

    /// s of eq. 11 for the errors e = [e1, e2, e3, e4].
    #[inline]
    pub fn s(&self, e: &[f64; 4]) -> f64 {
        self.c1 * e[0] + self.c2 * e[1] + self.c3 * e[2] + e[3]
    }

    /// c1 ė1 + c2 ė2 + c3 ė3 with ė1 = e2, ė2 = e3, ė3 = e4 (eq. 13's feed-forward part).
    #[inline]
    pub fn s_dot_known(&self, e: &[f64; 4]) -> f64 {
        self.c1 * e[1] + self.c2 * e[2] + self.c3 * e[3]
    }
}
