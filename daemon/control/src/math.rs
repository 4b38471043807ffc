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
    sign(x) * libm::pow(libm::fabs(x), a)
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
