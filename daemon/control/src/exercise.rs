//! The reference of a passive range-of-motion exercise (docs/exercise.md): N repetitions
//! a → b → a, each movement a smooth point-to-point profile, holds at the ends, an approach from
//! where the joint is, and a speed that can be ramped to zero and back (pause, resume, stop)
//! without a step in the reference. Analytic derivatives 0..4 like every [`crate::Reference`]
//! (the surface of eq. 11 needs q_r up to q_r⁽³⁾, the torque law of eq. 13 q_r⁽⁴⁾). Copy, no
//! allocation, no panics on finite input.
//!
//! The reference is a path p(σ) in path time σ and a time warp σ(t) whose rate σ̇ = λ(t) is 1
//! while running and 0 at rest:
//!
//! * each movement from x₀ to x₁ over a duration D is x₀ + (x₁ − x₀)·s(σ/D) with the profile
//!   s: minimum jerk (Flash & Hogan 1985) s(τ) = 10τ³ − 15τ⁴ + 6τ⁵, or cosine
//!   s(τ) = (1 − cos πτ)/2; both start and end at rest;
//! * the rate moves between λ₀ and λ₁ with the minimum-jerk profile over [`RATE_RAMP_S`]:
//!   λ(t) = λ₀ + (λ₁ − λ₀)·s(u), u = (t − t₀)/[`RATE_RAMP_S`];
//! * q_r = p(σ(t)) with its derivatives by Faà di Bruno's formula:
//!   q̇ = p′σ̇, q̈ = p″σ̇² + p′σ̈, q⁽³⁾ = p‴σ̇³ + 3p″σ̇σ̈ + p′σ⁽³⁾,
//!   q⁽⁴⁾ = p⁗σ̇⁴ + 6p‴σ̇²σ̈ + p″(3σ̈² + 4σ̇σ⁽³⁾) + p′σ⁽⁴⁾.
//!
//! So a pause decelerates along the path and stops there (q_r and q̇_r continuous), a resume
//! accelerates from that point (no jump), and a stop is a pause that ends the exercise.

use crate::reference::RefSample;

/// Time the exercise's speed takes to go from running to rest or back, s (pause, resume,
/// stop). Short enough that a pause stops near where it was asked (at most
/// [`Plan::peak_speed`]·[`RATE_RAMP_S`]/2 further along the path), long enough that the
/// deceleration is of the order of the movement's own (1.875·v/0.25 s).
pub const RATE_RAMP_S: f64 = 0.25;

/// The shape of each movement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Profile {
    /// s(τ) = 10τ³ − 15τ⁴ + 6τ⁵: zero speed and acceleration at both ends.
    MinimumJerk,
    /// s(τ) = (1 − cos πτ)/2: zero speed at both ends.
    Cosine,
}

impl Profile {
    /// Peak of s′(τ): the peak speed of a movement over distance X in time D is this·X/D.
    pub fn peak_rate(self) -> f64 {
        match self {
            Profile::MinimumJerk => 1.875,
            Profile::Cosine => core::f64::consts::FRAC_PI_2,
        }
    }

    /// s(τ) and its derivatives 1..4 with respect to τ, τ clamped to [0, 1] (outside the
    /// movement every derivative is zero).
    fn eval(self, tau: f64) -> [f64; 5] {
        if tau <= 0.0 {
            return [0.0; 5];
        }
        if tau >= 1.0 {
            return [1.0, 0.0, 0.0, 0.0, 0.0];
        }
        let t = tau;
        match self {
            Profile::MinimumJerk => {
                let (t2, t3) = (t * t, t * t * t);
                [
                    t3 * (10.0 - 15.0 * t + 6.0 * t2),
                    30.0 * t2 * (1.0 - 2.0 * t + t2),
                    60.0 * t * (1.0 - 3.0 * t + 2.0 * t2),
                    60.0 - 360.0 * t + 360.0 * t2,
                    -360.0 + 720.0 * t,
                ]
            }
            Profile::Cosine => {
                let pi = core::f64::consts::PI;
                let (sn, cs) = libm::sincos(pi * t);
                [
                    0.5 * (1.0 - cs),
                    0.5 * pi * sn,
                    0.5 * pi * pi * cs,
                    -0.5 * pi * pi * pi * sn,
                    -0.5 * pi * pi * pi * pi * cs,
                ]
            }
        }
    }
}

/// Which part of the exercise the reference is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// From where the joint was to `from`.
    Approach,
    /// `from` → `to`.
    Outbound,
    /// At `to`.
    HoldTo,
    /// `to` → `from`.
    Return,
    /// At `from`, before the next repetition.
    HoldFrom,
    /// Every repetition done: at `from`.
    Done,
}

/// What was asked: `repetitions` times `from` → `to` → `from`, each movement `period`/2 long,
/// `hold` at each end (SI: rad, s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plan {
    /// First target a, rad.
    pub from: f64,
    /// Second target b, rad.
    pub to: f64,
    /// One a → b → a movement without the holds, s.
    pub period: f64,
    /// Hold at each end, s.
    pub hold: f64,
    /// Repetitions.
    pub repetitions: u32,
    /// Movement profile.
    pub profile: Profile,
}

impl Plan {
    /// The largest reference speed of the movements (and of the approach), rad/s.
    pub fn peak_speed(&self) -> f64 {
        self.profile.peak_rate() * (self.to - self.from).abs() / (0.5 * self.period)
    }

    /// The largest reference acceleration of the movements (and of the approach), rad/s²:
    /// 5.77·X/D² for minimum jerk (s″ peaks at τ = (3 − √3)/6), π²/2·X/D² for cosine.
    pub fn peak_acceleration(&self) -> f64 {
        let k = match self.profile {
            Profile::MinimumJerk => 10.0 / 3.0_f64.sqrt(),
            Profile::Cosine => 0.5 * core::f64::consts::PI * core::f64::consts::PI,
        };
        let d = 0.5 * self.period;
        k * (self.to - self.from).abs() / (d * d)
    }
}

/// Where the exercise is at one instant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Progress {
    /// The phase.
    pub phase: Phase,
    /// Repetitions completed (the reference back at `from` after a return).
    pub repetitions_done: u32,
}

/// The path p(σ): approach, then the repetitions, in path time σ.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Path {
    plan: Plan,
    start: f64,
    approach: f64,
}

impl Path {
    /// From `start` (where the reference is) to `from`: as long as the movements scaled so that
    /// neither its peak speed nor its peak acceleration exceeds theirs, D·max(X/Δ, √(X/Δ))
    /// for a distance X against the movements' Δ = |to − from| and D = period/2.
    fn new(plan: Plan, start: f64) -> Self {
        let span = (plan.to - plan.from).abs();
        let ratio = (plan.from - start).abs() / span;
        let approach = if ratio > 1e-9 { 0.5 * plan.period * ratio.max(libm::sqrt(ratio)) } else { 0.0 };
        Path { plan, start, approach }
    }

    fn repetition(&self) -> f64 {
        self.plan.period + 2.0 * self.plan.hold
    }

    /// Path time at which the last return ends.
    fn end(&self) -> f64 {
        self.approach + f64::from(self.plan.repetitions) * self.repetition() - self.plan.hold
    }

    /// p and its derivatives in σ, and where σ is.
    fn at(&self, sigma: f64) -> ([f64; 5], Progress) {
        let p = &self.plan;
        let moving = |x0: f64, x1: f64, dur: f64, tau: f64| -> [f64; 5] {
            let s = p.profile.eval(tau);
            let mut d = [x0 + (x1 - x0) * s[0], 0.0, 0.0, 0.0, 0.0];
            let mut scale = 1.0;
            for k in 1..5 {
                scale *= dur;
                d[k] = (x1 - x0) * s[k] / scale;
            }
            d
        };
        let still = |x: f64| [x, 0.0, 0.0, 0.0, 0.0];
        if sigma < self.approach {
            let d = moving(self.start, p.from, self.approach, sigma / self.approach);
            return (d, Progress { phase: Phase::Approach, repetitions_done: 0 });
        }
        if sigma >= self.end() || p.repetitions == 0 {
            return (still(p.from), Progress { phase: Phase::Done, repetitions_done: p.repetitions });
        }
        let r = sigma - self.approach;
        let rep = libm::floor(r / self.repetition());
        let done = (rep as u32).min(p.repetitions);
        let mut u = r - rep * self.repetition();
        let half = 0.5 * p.period;
        let progress = |phase, repetitions_done| Progress { phase, repetitions_done };
        if u < half {
            return (moving(p.from, p.to, half, u / half), progress(Phase::Outbound, done));
        }
        u -= half;
        if u < p.hold {
            return (still(p.to), progress(Phase::HoldTo, done));
        }
        u -= p.hold;
        if u < half {
            return (moving(p.to, p.from, half, u / half), progress(Phase::Return, done));
        }
        (still(p.from), progress(Phase::HoldFrom, done + 1))
    }
}

/// The time warp σ(t): rate λ from λ₀ at t₀ to λ₁ over [`RATE_RAMP_S`], σ(t₀) = σ₀.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Warp {
    t0: f64,
    sigma0: f64,
    from: f64,
    to: f64,
}

impl Warp {
    /// σ and its derivatives 1..4 in t.
    fn at(&self, t: f64) -> [f64; 5] {
        let dt = (t - self.t0).max(0.0);
        let (tr, dl) = (RATE_RAMP_S, self.to - self.from);
        let u = dt / tr;
        // σ = σ₀ + λ₀·Δt + (λ₁ − λ₀)·T·∫₀ᵘ s, with ∫₀ᵘ s = 2.5u⁴ − 3u⁵ + u⁶ for the minimum-jerk
        // s, 1/2 at u = 1.
        // Past the ramp σ advances at the new rate alone (exactly constant at rest).
        let sigma = if u >= 1.0 {
            self.sigma0 + 0.5 * (self.from + self.to) * tr + self.to * (dt - tr)
        } else {
            self.sigma0 + self.from * dt + dl * tr * u * u * u * u * (2.5 - 3.0 * u + u * u)
        };
        let s = Profile::MinimumJerk.eval(u);
        [sigma, self.from + dl * s[0], dl * s[1] / tr, dl * s[2] / (tr * tr), dl * s[3] / (tr * tr * tr)]
    }
}

/// A running exercise: the path and the warp. Start it with [`Exercise::start`]; change its
/// speed with [`Exercise::set_rate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Exercise {
    path: Path,
    warp: Warp,
}

impl Exercise {
    /// The exercise `plan`, started at time `t` from the angle `start` (where the reference
    /// is), running at full speed at once: the approach (and a first movement without one)
    /// starts at rest, so there is no step.
    pub fn start(plan: Plan, start: f64, t: f64) -> Self {
        Exercise { path: Path::new(plan, start), warp: Warp { t0: t, sigma0: 0.0, from: 1.0, to: 1.0 } }
    }

    /// The plan.
    pub fn plan(&self) -> &Plan {
        &self.path.plan
    }

    /// Ramp the speed from what it is at `t` to `rate` (0: at rest, 1: as planned) over
    /// [`RATE_RAMP_S`], continuing from where the reference is.
    pub fn set_rate(&mut self, t: f64, rate: f64) {
        let w = self.warp.at(t);
        self.warp = Warp { t0: t, sigma0: w[0], from: w[1], to: rate.clamp(0.0, 1.0) };
    }

    /// Whether the speed has come to rest (after a [`Exercise::set_rate`] to 0) or the last
    /// repetition is done: the reference stands still from `t` on.
    pub fn is_still(&self, t: f64) -> bool {
        let w = self.warp.at(t);
        (self.warp.to == 0.0 && t - self.warp.t0 >= RATE_RAMP_S) || w[0] >= self.path.end()
    }

    /// q_r and its derivatives 1..4 at `t`.
    pub fn sample(&self, t: f64) -> RefSample {
        let s = self.warp.at(t);
        let (p, _) = self.path.at(s[0]);
        let (s1, s2, s3, s4) = (s[1], s[2], s[3], s[4]);
        RefSample {
            d: [
                p[0],
                p[1] * s1,
                p[2] * s1 * s1 + p[1] * s2,
                p[3] * s1 * s1 * s1 + 3.0 * p[2] * s1 * s2 + p[1] * s3,
                p[4] * s1 * s1 * s1 * s1
                    + 6.0 * p[3] * s1 * s1 * s2
                    + p[2] * (3.0 * s2 * s2 + 4.0 * s1 * s3)
                    + p[1] * s4,
            ],
        }
    }

    /// Where the exercise is at `t`.
    pub fn progress(&self, t: f64) -> Progress {
        self.path.at(self.warp.at(t)[0]).1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEG: f64 = core::f64::consts::PI / 180.0;

    fn plan(profile: Profile, hold: f64) -> Plan {
        Plan { from: 10.0 * DEG, to: 60.0 * DEG, period: 4.0, hold, repetitions: 3, profile }
    }

    /// Each derivative is the finite difference of the one below, everywhere, for both profiles,
    /// through the approach, holds, a pause and a resume: no step in q_r..q_r⁽³⁾.
    #[test]
    fn derivatives_agree_with_finite_differences_through_pause_and_resume() {
        for profile in [Profile::MinimumJerk, Profile::Cosine] {
            let mut x = Exercise::start(plan(profile, 0.5), 0.0, 0.0);
            let h = 1e-6;
            let check = |x: &Exercise, t: f64| {
                let (a, b, m) = (x.sample(t - h), x.sample(t + h), x.sample(t));
                for k in 0..4 {
                    let fd = (b.d[k] - a.d[k]) / (2.0 * h);
                    let tol = 1e-4 * (1.0 + m.d[k + 1].abs());
                    assert!((fd - m.d[k + 1]).abs() < tol, "{profile:?} k={k} t={t}: {fd} vs {}", m.d[k + 1]);
                }
            };
            for t in [0.1, 0.37, 0.9, 1.7, 2.3, 3.1, 4.4, 5.2] {
                check(&x, t);
            }
            x.set_rate(5.3, 0.0);
            for t in [5.31, 5.4, 5.5, 5.6, 6.0] {
                check(&x, t);
            }
            assert!(x.is_still(5.3 + RATE_RAMP_S + 1e-9));
            let held = x.sample(7.0);
            assert_eq!(held.d[1..], [0.0; 4], "paused: still");
            x.set_rate(8.0, 1.0);
            assert_eq!(x.sample(8.0).d[0], held.d[0], "resumed where it paused");
            for t in [8.01, 8.1, 8.2, 8.5, 9.0] {
                check(&x, t);
            }
        }
    }

    /// The counts, phases and targets: approach to a, 3 × (a → b, hold, b → a, hold), done at a.
    #[test]
    fn three_repetitions_count_one_two_three_and_end_at_the_first_target() {
        let p = plan(Profile::MinimumJerk, 0.5);
        let x = Exercise::start(p, 0.0, 100.0);
        // Approach over 10° against a 50° span: 2 s·max(0.2, √0.2) = 0.894 s.
        let approach = 2.0 * 0.2f64.sqrt();
        let at = |dt: f64| x.progress(100.0 + approach + dt);
        assert_eq!(x.progress(100.1).phase, Phase::Approach);
        assert!((x.sample(100.0 + approach).d[0] - p.from).abs() < 1e-12);
        assert_eq!(at(1.0), Progress { phase: Phase::Outbound, repetitions_done: 0 });
        assert_eq!(at(2.2), Progress { phase: Phase::HoldTo, repetitions_done: 0 });
        assert!((x.sample(100.0 + approach + 2.2).d[0] - p.to).abs() < 1e-12);
        assert_eq!(at(3.0), Progress { phase: Phase::Return, repetitions_done: 0 });
        assert_eq!(at(4.7), Progress { phase: Phase::HoldFrom, repetitions_done: 1 });
        assert_eq!(at(5.0 + 1.0), Progress { phase: Phase::Outbound, repetitions_done: 1 });
        assert_eq!(at(10.0 + 4.4), Progress { phase: Phase::Return, repetitions_done: 2 });
        // The last repetition has no final hold: done when its return ends.
        assert_eq!(at(15.0 - 0.5 + 1e-6), Progress { phase: Phase::Done, repetitions_done: 3 });
        assert!(x.is_still(100.0 + approach + 14.6));
        assert!(!x.is_still(100.0 + approach + 14.4));
        assert_eq!(x.sample(1000.0).d, [p.from, 0.0, 0.0, 0.0, 0.0]);
    }

    /// The planned peak speed is the reference's (and the approach stays under it).
    #[test]
    fn the_peak_speed_is_what_the_plan_says() {
        for profile in [Profile::MinimumJerk, Profile::Cosine] {
            let p = plan(profile, 0.0);
            // Approaches shorter and longer than the span.
            for start in [0.0, 9.0 * DEG, 90.0 * DEG] {
                let x = Exercise::start(p, start, 0.0);
                let (mut v, mut a) = (0.0f64, 0.0f64);
                for k in 0..40_000 {
                    let s = x.sample(k as f64 * 1e-3);
                    v = v.max(s.d[1].abs());
                    a = a.max(s.d[2].abs());
                }
                assert!((v - p.peak_speed()).abs() < 1e-3 * p.peak_speed(), "{profile:?} {v} vs {}", p.peak_speed());
                assert!(a <= p.peak_acceleration() * 1.001, "{profile:?} from {start}: {a}");
            }
        }
    }

    /// A pause stops within the ramp, no further along than v·RATE_RAMP_S/2.
    #[test]
    fn a_pause_stops_near_where_it_was_asked() {
        let p = plan(Profile::Cosine, 0.0);
        let mut x = Exercise::start(p, p.from, 0.0);
        let t = 1.0; // mid outbound, at the peak speed
        let q = x.sample(t).d[0];
        x.set_rate(t, 0.0);
        let rest = x.sample(t + RATE_RAMP_S).d[0];
        assert!(rest > q && rest - q <= p.peak_speed() * RATE_RAMP_S / 2.0 + 1e-12, "{}", rest - q);
        assert_eq!(x.sample(t + 10.0).d[0], rest);
        assert_eq!(x.progress(t + 10.0).phase, Phase::Outbound);
    }
}
