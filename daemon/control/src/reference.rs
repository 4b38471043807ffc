//! Reference trajectories with analytic derivatives 0..4 (the surface of eq. 11 needs q_r up
//! to q_r⁽³⁾, the torque law of eq. 13 needs q_r⁽⁴⁾).

/// The reference and its derivatives at one instant: `d[k]` = q_r⁽ᵏ⁾, rad/sᵏ.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RefSample {
    /// q_r, q̇_r, q̈_r, q_r⁽³⁾, q_r⁽⁴⁾.
    pub d: [f64; 5],
}

/// Most sine components a [`Reference`] holds (fixed, so it never allocates).
pub const MAX_SINES: usize = 8;

/// One component a·sin(ω t + φ).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sine {
    /// Amplitude, rad.
    pub amplitude: f64,
    /// Angular frequency, rad/s.
    pub omega: f64,
    /// Phase, rad.
    pub phase: f64,
}

/// q_r(t) = offset + Σ aᵢ sin(ωᵢ t + φᵢ), with analytic derivatives; optionally started from
/// rest ([`Reference::from_rest`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reference {
    offset: f64,
    sines: [Sine; MAX_SINES],
    count: usize,
    /// The start from rest: its duration, s (0: none), and the angle it starts at, rad.
    rest_s: f64,
    rest_q: f64,
}

/// Why a reference could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReferenceError {
    /// More than [`MAX_SINES`] components.
    TooManySines,
    /// A value was NaN or infinite.
    NotFinite,
}

impl Reference {
    /// The paper's knee reference (section 5): q_r = 20 sin(0.5 t − 0.5π) + 20 degrees,
    /// from 0° to 40° with period 4π s, starting at rest at 0°.
    pub fn paper_knee() -> Self {
        let d = core::f64::consts::PI / 180.0;
        Self::from_degrees(20.0, &[(20.0, 0.5, -0.5 * core::f64::consts::PI)]).unwrap_or(Self::constant(20.0 * d))
    }

    /// A constant reference (holding a posture), rad.
    pub fn constant(q: f64) -> Self {
        Self {
            offset: if q.is_finite() { q } else { 0.0 },
            sines: [Sine::default(); MAX_SINES],
            count: 0,
            rest_s: 0.0,
            rest_q: 0.0,
        }
    }

    /// A sum of sines given at the edge in degrees: `offset_deg + Σ amp_deg sin(ω t + φ)`,
    /// each component `(amp_deg, omega_rad_per_s, phase_rad)`.
    pub fn from_degrees(offset_deg: f64, sines: &[(f64, f64, f64)]) -> Result<Self, ReferenceError> {
        let d = core::f64::consts::PI / 180.0;
        let mut r = Self::constant(0.0);
        if sines.len() > MAX_SINES {
            return Err(ReferenceError::TooManySines);
        }
        if !offset_deg.is_finite() {
            return Err(ReferenceError::NotFinite);
        }
        r.offset = offset_deg * d;
        for (slot, &(a, w, p)) in r.sines.iter_mut().zip(sines) {
            if !(a.is_finite() && w.is_finite() && p.is_finite()) {
                return Err(ReferenceError::NotFinite);
            }
            *slot = Sine { amplitude: a * d, omega: w, phase: p };
        }
        r.count = sines.len();
        Ok(r)
    }

    /// The same trajectory shifted so that it starts (t = 0) at `q0`, rad.
    pub fn starting_at(mut self, q0: f64) -> Self {
        let now = self.sample(0.0).d[0];
        if q0.is_finite() {
            self.offset += q0 - now;
            self.rest_q += q0 - now;
        }
        self
    }

    /// The same trajectory, started from rest: over the first `duration` s it blends from its
    /// starting angle, held still, into itself, q_r = g(0) + w(t/T)·(g(t) − g(0)) with the
    /// smoothstep w(u) = 126u⁵ − 420u⁶ + 540u⁷ − 315u⁸ + 70u⁹, whose derivatives up to the 4th
    /// vanish at both ends. So q_r..q_r⁽⁴⁾ (what eqs. 11 and 13 feed forward) start at zero,
    /// where a knee at rest is, and join the trajectory without a step. A trajectory that
    /// starts moving asks a resting knee for a velocity it does not have: every law then
    /// answers the jump in ė and ë with a torque transient at enable. A non-positive or
    /// non-finite `duration` leaves the trajectory as it is.
    pub fn from_rest(mut self, duration: f64) -> Self {
        if duration.is_finite() && duration > 0.0 {
            self.rest_q = self.sines_at(0.0).d[0];
            self.rest_s = duration;
        }
        self
    }

    /// q_r and its first four derivatives at time `t`, s.
    pub fn sample(&self, t: f64) -> RefSample {
        let g = self.sines_at(t);
        if !(self.rest_s > 0.0 && t < self.rest_s) {
            return g;
        }
        // Leibniz: (w·h)⁽ⁿ⁾ = Σ C(n,k) w⁽ᵏ⁾ h⁽ⁿ⁻ᵏ⁾ with h = g − g(0).
        let w = smoothstep_c4(t.max(0.0) / self.rest_s, self.rest_s);
        let mut h = g.d;
        h[0] -= self.rest_q;
        const C: [[f64; 5]; 5] = [
            [1.0, 0.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 0.0, 0.0, 0.0],
            [1.0, 2.0, 1.0, 0.0, 0.0],
            [1.0, 3.0, 3.0, 1.0, 0.0],
            [1.0, 4.0, 6.0, 4.0, 1.0],
        ];
        let mut d: [f64; 5] = core::array::from_fn(|n| (0..=n).map(|k| C[n][k] * w[k] * h[n - k]).sum());
        d[0] += self.rest_q;
        RefSample { d }
    }

    /// The sum of sines and its derivatives at `t`.
    fn sines_at(&self, t: f64) -> RefSample {
        let mut d = [self.offset, 0.0, 0.0, 0.0, 0.0];
        for s in &self.sines[..self.count] {
            let (sn, cs) = libm::sincos(s.omega * t + s.phase);
            let w = s.omega;
            let a = s.amplitude;
            d[0] += a * sn;
            d[1] += a * w * cs;
            d[2] -= a * w * w * sn;
            d[3] -= a * w * w * w * cs;
            d[4] += a * w * w * w * w * sn;
        }
        RefSample { d }
    }
}

/// w(u) = 126u⁵ − 420u⁶ + 540u⁷ − 315u⁸ + 70u⁹ on u = t/T ∈ [0, 1] and its derivatives with
/// respect to t up to the 4th (w⁽ᵏ⁾(u)/Tᵏ).
fn smoothstep_c4(u: f64, t_total: f64) -> [f64; 5] {
    let u = u.clamp(0.0, 1.0);
    let mut c = [0.0, 0.0, 0.0, 0.0, 0.0, 126.0, -420.0, 540.0, -315.0, 70.0];
    let mut out = [0.0; 5];
    let mut scale = 1.0;
    for (k, slot) in out.iter_mut().enumerate() {
        *slot = c.iter().rev().fold(0.0, |acc, &ci| acc * u + ci) / scale;
        // Differentiate in place: c_i ← (i + 1)·c_{i+1}.
        for i in 0..c.len() - 1 {
            c[i] = (i + 1) as f64 * c[i + 1];
        }
        c[c.len() - 1] = 0.0;
        if k < 4 {
            scale *= t_total;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's reference spans 0°..40°, starts at rest, and its derivatives agree with
    /// finite differences of the lower derivative.
    #[test]
    fn paper_reference_shape_and_derivatives() {
        let r = Reference::paper_knee();
        let deg = 180.0 / core::f64::consts::PI;
        let s0 = r.sample(0.0);
        assert!((s0.d[0] * deg).abs() < 1e-12 && s0.d[1].abs() < 1e-12);
        let top = r.sample(2.0 * core::f64::consts::PI);
        assert!((top.d[0] * deg - 40.0).abs() < 1e-9);
        let h = 1e-5;
        for t in [0.3, 1.7, 5.0, 11.2] {
            let a = r.sample(t - h);
            let b = r.sample(t + h);
            let m = r.sample(t);
            for k in 0..4 {
                let fd = (b.d[k] - a.d[k]) / (2.0 * h);
                assert!((fd - m.d[k + 1]).abs() < 1e-6, "k={k} t={t}");
            }
        }
    }

    /// Started from rest, the reference and its derivatives 1..4 are zero at t = 0 (where a
    /// knee at rest is), it joins the trajectory exactly at the end of the blend, and its
    /// derivatives agree with finite differences throughout (no step anywhere).
    #[test]
    fn a_reference_started_from_rest_starts_still_and_joins_smoothly() {
        let moving = Reference::from_degrees(20.0, &[(15.0, 6.0, 0.3), (5.0, 12.0, -1.0)]).unwrap();
        assert!(moving.sample(0.0).d[1].abs() > 1.0, "the test needs a trajectory that starts moving");
        let r = moving.from_rest(1.0);
        let s0 = r.sample(0.0);
        assert!((s0.d[0] - moving.sample(0.0).d[0]).abs() < 1e-12);
        for k in 1..5 {
            assert!(s0.d[k].abs() < 1e-9, "q_r^({k})(0) = {}", s0.d[k]);
        }
        for t in [1.0, 1.3, 4.0] {
            assert_eq!(r.sample(t), moving.sample(t));
        }
        let (end, join) = (r.sample(1.0 - 1e-9), moving.sample(1.0));
        for k in 0..5 {
            assert!((end.d[k] - join.d[k]).abs() < 1e-5 * (1.0 + join.d[k].abs()), "q_r^({k}) steps at the join");
        }
        let h = 1e-6;
        for t in [1e-3, 0.2, 0.5, 0.77, 1.0 - 2e-6] {
            let (a, b, m) = (r.sample(t - h), r.sample(t + h), r.sample(t));
            for k in 0..4 {
                let fd = (b.d[k] - a.d[k]) / (2.0 * h);
                assert!(
                    (fd - m.d[k + 1]).abs() < 1e-4 * (1.0 + m.d[k + 1].abs()),
                    "k={k} t={t}: {fd} vs {}",
                    m.d[k + 1]
                );
            }
        }
        // Shifted to start elsewhere, it still starts there at rest.
        let shifted = r.starting_at(0.5);
        assert!((shifted.sample(0.0).d[0] - 0.5).abs() < 1e-12 && shifted.sample(0.0).d[1].abs() < 1e-9);
    }

    /// Bad edge input is rejected, not silently used.
    #[test]
    fn rejects_bad_sines() {
        assert_eq!(Reference::from_degrees(f64::NAN, &[]), Err(ReferenceError::NotFinite));
        assert_eq!(Reference::from_degrees(0.0, &[(1.0, f64::INFINITY, 0.0)]), Err(ReferenceError::NotFinite));
        assert_eq!(Reference::from_degrees(0.0, &[(1.0, 1.0, 0.0); 9]), Err(ReferenceError::TooManySines));
    }
}
