//! The torque of the identification experiment (docs/identify.md; `exoctl start-identification`): a low-gain hold of the motor
//! angle where the experiment starts, plus a logarithmic chirp that excites both sides of the
//! plant of eq. 1 so that `exod identify` can fit J, B, K, M, m·g·l_c and the cable friction.
//!
//! Why a chirp: eq. 1's motor side is a mass–spring–damper whose terms dominate in different
//! bands — K·(θ − q) below √(K/J) (~36 Hz on the paper's rig), J·θ̈ above it, B·θ̇ around B/J
//! (~15 Hz) — and the link side's M·q̈ shows around the link's own mode (a few Hz) while
//! m·g·l_c·sin q is its static level. A logarithmic sweep gives every octave of the band the
//! same time, so each term is excited where it dominates; its amplitude is bounded and smooth
//! (no torque step into a person's leg, unlike a PRBS), and the velocity amplitude it causes
//! changes across the sweep, which keeps the Coulomb term sgn(θ̇) apart from the viscous B·θ̇
//! (under a single sine both would be in phase). Why a low-gain hold: a stiff law would hold
//! the knee still against the excitation and leave M and m·g·l_c nothing to be seen by; a
//! motor-side (collocated) PD is passive and stays stable whatever the spring and the shank.

use crate::controller::Measurement;
use crate::math::DirtyDerivative;

/// What the experiment is: the excitation's amplitude, band and duration, and the hold's
/// gains. All SI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExcitationParams {
    /// Amplitude of the chirp, N·m.
    pub amplitude: f64,
    /// Duration of the experiment, s (the chirp sweeps over it, fading in and out).
    pub duration: f64,
    /// Lowest frequency of the sweep, Hz.
    pub f_min_hz: f64,
    /// Highest frequency of the sweep, Hz.
    pub f_max_hz: f64,
    /// Length of the half-cosine fade at each end, s.
    pub fade: f64,
    /// Stiffness of the hold on the motor angle, N·m/rad.
    pub kp: f64,
    /// Damping of the hold on the motor speed, N·m·s/rad.
    pub kd: f64,
    /// Cut-off of the motor-speed filter, rad/s.
    pub velocity_cutoff: f64,
}

/// The chirp's amplitude when none is asked for, N·m: well above the cable's Coulomb level
/// (~0.3 N·m) so that the motor side's terms stand out of it, small enough that the knee moves
/// a few degrees around its hold.
pub const DEFAULT_AMPLITUDE_NM: f64 = 1.0;
/// The most of a joint's torque limit the chirp may take (the rest holds the knee).
pub const MAX_AMPLITUDE_FRACTION: f64 = 0.25;
/// The experiment's length when none is asked for, s.
pub const DEFAULT_DURATION_S: f64 = 10.0;
/// The longest experiment, s.
pub const MAX_DURATION_S: f64 = 60.0;
/// The half-cosine fade at each end, s: no torque step into the knee.
pub const FADE_S: f64 = 0.5;

impl ExcitationParams {
    /// The standard experiment of `amplitude` N·m over `duration` s: a sweep of 1–40 Hz (the
    /// link's mode near 5 Hz, the motor side's √(K/J) near 36 Hz), faded over [`FADE_S`], on a
    /// motor-side hold of 20 N·m/rad and 0.5 N·m·s/rad (about a tenth of the cascade PD's: the
    /// knee is free to move, the motor does not drift), the hold's speed filtered at 200 rad/s.
    pub fn standard(amplitude: f64, duration: f64) -> Self {
        Self {
            amplitude,
            duration,
            f_min_hz: 1.0,
            f_max_hz: 40.0,
            fade: FADE_S,
            kp: 20.0,
            kd: 0.8,
            velocity_cutoff: 200.0,
        }
    }
}

/// The experiment in progress on one joint: allocation-free, one [`Excitation::step`] per
/// period.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Excitation {
    p: ExcitationParams,
    dt: f64,
    /// Periods done.
    k: u64,
    /// Periods in all.
    total: u64,
    theta_hold: f64,
    torque_hold: f64,
    speed: DirtyDerivative,
}

/// One period's torque of the experiment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExcitationOutput {
    /// The torque to apply: hold plus excitation, N·m.
    pub torque: f64,
    /// The excitation's part of it, N·m.
    pub excitation: f64,
    /// Fraction of the experiment done, 0..1.
    pub progress: f64,
}

impl Excitation {
    /// The experiment `p` at period `dt`, not started ([`Excitation::start`]).
    pub fn new(p: ExcitationParams, dt: f64) -> Self {
        let total = if dt > 0.0 && p.duration.is_finite() && p.duration > 0.0 {
            libm::round(p.duration / dt) as u64
        } else {
            0
        };
        Self {
            p,
            dt,
            k: 0,
            total,
            theta_hold: 0.0,
            torque_hold: 0.0,
            speed: DirtyDerivative::new(p.velocity_cutoff, dt),
        }
    }

    /// Its parameters.
    pub fn params(&self) -> &ExcitationParams {
        &self.p
    }

    /// Start at measurement `m`, holding its motor angle with `torque` (the torque that held
    /// the knee there: the hold's feed-forward, so that it takes over without a step).
    pub fn start(&mut self, m: &Measurement, torque: f64) {
        self.k = 0;
        self.theta_hold = m.theta;
        self.torque_hold = if torque.is_finite() { torque } else { 0.0 };
        self.speed.reset(m.theta, 0.0);
    }

    /// Whether every period of the experiment has been stepped.
    pub fn done(&self) -> bool {
        self.k >= self.total
    }

    /// The excitation torque at time `t` into the experiment, N·m: a logarithmic chirp
    /// A·w(t)·sin φ(t) with instantaneous frequency f(t) = f_min·(f_max/f_min)^(t/T), so
    /// φ(t) = 2π·f_min·T/ln(f_max/f_min)·((f_max/f_min)^(t/T) − 1), and w a half-cosine fade
    /// over `fade` at both ends (zero outside [0, T]). It excites eq. 1 (motor and link side).
    pub fn chirp(&self, t: f64) -> f64 {
        let p = &self.p;
        let t_end = self.total as f64 * self.dt;
        if !(t >= 0.0 && t <= t_end) || t_end <= 0.0 {
            return 0.0;
        }
        let ratio = p.f_max_hz / p.f_min_hz;
        let ln = libm::log(ratio);
        let phase = if ln.abs() < 1e-12 {
            core::f64::consts::TAU * p.f_min_hz * t
        } else {
            core::f64::consts::TAU * p.f_min_hz * t_end / ln * (libm::exp(ln * t / t_end) - 1.0)
        };
        let edge = t.min(t_end - t);
        let w = if p.fade > 0.0 && edge < p.fade {
            0.5 * (1.0 - libm::cos(core::f64::consts::PI * edge / p.fade))
        } else {
            1.0
        };
        let u = p.amplitude * w * libm::sin(phase);
        if u.is_finite() {
            u
        } else {
            0.0
        }
    }

    /// One period: τ = τ_hold + kp·(θ_hold − θ) − kd·θ̇ + u(t), the low-gain motor-side hold
    /// plus the chirp (the torque eq. 1's motor side sees). Finite for finite input; zero
    /// excitation once the experiment is done.
    pub fn step(&mut self, m: &Measurement) -> ExcitationOutput {
        let speed = self.speed.update(m.theta, self.dt);
        let t = self.k as f64 * self.dt;
        let excitation = self.chirp(t);
        if self.k < self.total {
            self.k += 1;
        }
        let hold = self.torque_hold + self.p.kp * (self.theta_hold - m.theta) - self.p.kd * speed;
        let torque = hold + excitation;
        let progress = if self.total == 0 { 1.0 } else { self.k as f64 / self.total as f64 };
        if torque.is_finite() {
            ExcitationOutput { torque, excitation, progress }
        } else {
            ExcitationOutput { torque: self.torque_hold, excitation: 0.0, progress }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> ExcitationParams {
        ExcitationParams {
            amplitude: 1.0,
            duration: 10.0,
            f_min_hz: 0.5,
            f_max_hz: 40.0,
            fade: 0.5,
            kp: 20.0,
            kd: 1.0,
            velocity_cutoff: 200.0,
        }
    }

    /// The chirp stays within its amplitude, starts and ends at zero, and sweeps: its zero
    /// crossings come faster at the end than at the start, at the frequencies asked for.
    #[test]
    fn chirp_is_bounded_faded_and_sweeps_its_band() {
        let x = Excitation::new(params(), 1e-3);
        let u: Vec<f64> = (0..=10_000).map(|k| x.chirp(k as f64 * 1e-3)).collect();
        assert!(u.iter().all(|v| v.abs() <= 1.0));
        assert!(u[0].abs() < 1e-12 && u[10_000].abs() < 1e-3, "{} {}", u[0], u[10_000]);
        assert_eq!(x.chirp(-0.1), 0.0);
        assert_eq!(x.chirp(10.1), 0.0);
        let crossings = |a: usize, b: usize| u[a..b].windows(2).filter(|w| w[0] * w[1] < 0.0).count();
        // f(t) = 0.5·80^(t/10): 0.5–0.78 Hz over the first second, 25.7–40 Hz over the last.
        let first = crossings(0, 1000) as f64 / 2.0;
        let last = crossings(9000, 10_000) as f64 / 2.0;
        assert!((0.5..=0.9).contains(&first), "{first} Hz in the first second");
        assert!((25.0..=41.0).contains(&last), "{last} Hz in the last second");
    }

    /// The hold takes over with the torque it is given and pulls the motor back to where it
    /// started; once done, the excitation is zero and progress is 1.
    #[test]
    fn hold_starts_without_a_step_and_restores_the_motor_angle() {
        let mut x = Excitation::new(ExcitationParams { duration: 0.01, ..params() }, 1e-3);
        let m = Measurement { q: 0.3, theta: 0.31, torque_applied: 1.4 };
        x.start(&m, 1.4);
        let first = x.step(&m);
        assert!((first.torque - 1.4).abs() < 1e-9, "{first:?}");
        let pushed = x.step(&Measurement { theta: 0.32, ..m });
        assert!(pushed.torque < 1.4 - 0.1, "pulled back: {pushed:?}");
        for _ in 0..20 {
            x.step(&m);
        }
        assert!(x.done());
        let after = x.step(&m);
        assert_eq!((after.excitation, after.progress), (0.0, 1.0));
        let nan = x.step(&Measurement { theta: f64::NAN, ..m });
        assert!(nan.torque.is_finite());
    }
}
