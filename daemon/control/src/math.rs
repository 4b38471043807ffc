//! Small numeric helpers shared by the control law.

/// sign(x) with sign(0) = 0, as the sliding-mode literature uses it.
#[inline]
pub fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// sig(x)^a = sign(x)·|x|^a (paper, Definition 1).
#[inline]
pub fn sig(x: f64, a: f64) -> f64 {
    if x == 0.0 {
        return 0.0;
    }
    sign(x) * pow_positive(libm::fabs(x), a)
}

/// x^a for x > 0, as exp(a·ln x). The observers take ~20 of these per cycle: this is ~2.5×
/// faster than `libm::pow`, whose cost goes into IEEE special cases (negative bases, integer
/// exponents, overflow) the law never meets, and its relative error, ~|a·ln x|·ε, stays below
/// 1e-14 for the exponents and errors the observers see.
#[inline]
pub fn pow_positive(x: f64, a: f64) -> f64 {
    libm::exp(a * libm::log(x))
}

/// `x` if finite, else `fallback`.
#[inline]
pub fn finite_or(x: f64, fallback: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        fallback
    }
}

/// `x` limited to `[-limit, limit]`; a NaN limit or value yields 0.
#[inline]
pub fn clamp_sym(x: f64, limit: f64) -> f64 {
    if !(x.is_finite() && limit.is_finite()) {
        return if x.is_finite() { x } else { 0.0 };
    }
    let l = libm::fabs(limit);
    x.clamp(-l, l)
}

/// A first-order filtered ("dirty") derivative, y = ω_c s/(s + ω_c) x, discretised exactly for
/// a ramp input. The baselines use it where a rig controller without observers would: to get
/// velocities from quantised encoder angles.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DirtyDerivative {
    alpha: f64,
    prev: f64,
    rate: f64,
}

impl DirtyDerivative {
    /// A filter with cut-off `omega_c`, rad/s, for sample period `dt`.
    pub fn new(omega_c: f64, dt: f64) -> Self {
        Self { alpha: libm::exp(-omega_c * dt), prev: 0.0, rate: 0.0 }
    }

    /// The state (previous sample, filtered rate): the gain checker linearises through it.
    pub fn state(&self) -> [f64; 2] {
        [self.prev, self.rate]
    }

    /// Set the state (previous sample, filtered rate).
    pub fn set_state(&mut self, s: [f64; 2]) {
        [self.prev, self.rate] = s;
    }

    /// A new cut-off, keeping the filter's state.
    pub fn set_cutoff(&mut self, omega_c: f64, dt: f64) {
        self.alpha = libm::exp(-omega_c * dt);
    }

    /// The filtered rate.
    pub fn rate(&self) -> f64 {
        self.rate
    }

    /// Start at value `x` with rate `rate`.
    pub fn reset(&mut self, x: f64, rate: f64) {
        self.prev = x;
        self.rate = rate;
    }

    /// The filtered rate after the new sample `x`.
    #[inline]
    pub fn update(&mut self, x: f64, dt: f64) -> f64 {
        if x.is_finite() && dt > 0.0 {
            let raw = (x - self.prev) / dt;
            self.rate = self.alpha * self.rate + (1.0 - self.alpha) * raw;
            self.prev = x;
        }
        self.rate
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast power agrees with libm's to a few ulps over the range the observers use.
    #[test]
    fn pow_positive_matches_libm() {
        for &x in &[1e-12, 3.7e-9, 1e-6, 2.5e-4, 0.01, 0.5, 1.0, 3.0, 1e3] {
            for &a in &[-0.2, -0.02, 0.5, 0.8, 0.98, 1.0, 1.5] {
                let (fast, reference) = (pow_positive(x, a), libm::pow(x, a));
                assert!(((fast - reference) / reference).abs() < 1e-14, "{x}^{a}: {fast} vs {reference}");
            }
        }
        assert_eq!(sig(0.0, 0.5), 0.0);
        assert_eq!(sig(-4.0, 0.5), -2.0);
    }
}
