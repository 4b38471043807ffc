//! The flexible-joint knee of eq. 1 as a simulated plant: motor side J, B, Bowden-cable
//! friction that grows with the cable tension and cable slack (backlash), the torsion spring K,
//! the shank's inertia and gravity with an optional end load, the drive's torque loop, external
//! disturbances (the paper's profile, a patient's velocity-dependent resistance), and encoders
//! that round to their counts on top of Gaussian noise.
//!
//! ```text
//! J θ̈ + B θ̇ + K·slack(θ − q) + F_c(τ_s)·tanh(θ̇/v_s) = τ_m + w2(t)   (motor side, eq. 1)
//! M q̈ + G(q) = K·slack(θ − q) + w1(t, q̇)                              (link side, eq. 1)
//! T τ̇_m = τ − τ_m                                                      (drive torque loop)
//! ```
//! with M = m l_c² + I_c + m_L l_L², G(q) = (m l_c + m_L l_L) g sin q, q from the vertical
//! (shank hanging), V = 0 for a single joint, τ_s = K·slack(θ − q) the torque the cable
//! carries and F_c(τ_s) = μκ·max(2rF, |τ_s|) the capstan friction of the cable pair (below).

use serde::Deserialize;

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.806_65;

/// Motor side of eq. 1, referred to the joint.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotorParams {
    /// J, kg·m².
    pub inertia: f64,
    /// B, N·m·s/rad.
    pub damping: f64,
}

/// The torsion spring at the knee.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpringParams {
    /// K, N·m/rad.
    pub stiffness: f64,
}

/// The double Bowden cable between motor and spring.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CableParams {
    /// Pre-load F, N.
    pub preload: f64,
    /// Pulley radius r, m.
    pub pulley_radius: f64,
    /// Friction coefficient μ.
    pub friction_coefficient: f64,
    /// Total curvature (wrap angle) κ of the sheath, rad.
    pub curvature: f64,
    /// Velocity scale v_s of the smoothed sign, rad/s.
    pub friction_smoothing: f64,
    /// Total slack of the cable pair, rad at the joint (backlash: no torque passes while
    /// |θ − q| is inside half of it).
    pub backlash: f64,
}

impl CableParams {
    /// The Coulomb level at rest 2Frμκ, N·m: both cables taut at the pre-load F.
    pub fn coulomb(&self) -> f64 {
        2.0 * self.preload * self.pulley_radius * self.friction_coefficient * self.curvature
    }

    /// The friction level while the pair carries the torque `tau_s`, N·m (eq. 1's sgn(w)2Frμκ
    /// with the tension it really sees). Each sheath takes μκ of its cable's tension (the
    /// capstan law, linearised); the tensions are F ± τ_s/2r while both cables are taut, so
    /// their sum stays 2F, and once |τ_s| > 2rF the slack side carries nothing and the sum is
    /// |τ_s|/r. Friction thus grows with the transmitted torque past the pre-load.
    pub fn friction(&self, tau_s: f64) -> f64 {
        self.friction_coefficient * self.curvature * (2.0 * self.preload * self.pulley_radius).max(tau_s.abs())
    }
}

/// The drive's torque loop as the knee sees it.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DriveParams {
    /// Time constant T of the current loop, s: the motor torque follows its target as a
    /// first-order lag (0: at once).
    #[serde(default)]
    pub torque_lag_s: f64,
    /// Resolution of the torque target and of the torque the drive reports, N·m at the joint
    /// (CiA 402 carries both in ‰ of the rated torque; 0: not quantised).
    #[serde(default)]
    pub torque_quantum_nm: f64,
}

/// The shank (link side of eq. 1).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkParams {
    /// Segment mass m, kg.
    pub mass: f64,
    /// Knee-to-centre-of-mass distance l_c, m.
    pub com_distance: f64,
    /// Inertia about the centre of mass I_c, kg·m².
    pub inertia_com: f64,
}

/// A point load at the end of the shank.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LoadParams {
    /// Load mass m_L, kg.
    pub mass: f64,
    /// Knee-to-load distance l_L, m.
    pub distance: f64,
}

/// Encoder resolutions, counts per joint revolution, and their noise.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EncoderParams {
    /// Joint encoder, counts per revolution of the knee.
    pub joint_counts_per_rev: f64,
    /// Motor encoder, counts per revolution of the knee (motor counts × gear × pulley ratio).
    pub motor_counts_per_rev: f64,
    /// Standard deviation of the joint encoder's noise, counts (added before rounding).
    #[serde(default)]
    pub joint_noise_counts: f64,
    /// Standard deviation of the motor encoder's noise, counts (added before rounding).
    #[serde(default)]
    pub motor_noise_counts: f64,
}

/// Everything that defines the simulated knee (the `[plant]` part of the config).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantParams {
    /// Motor side.
    pub motor: MotorParams,
    /// Torsion spring.
    pub spring: SpringParams,
    /// Bowden cable.
    pub cable: CableParams,
    /// Shank.
    pub link: LinkParams,
    /// Encoders.
    pub encoders: EncoderParams,
    /// The drive's torque loop (absent: ideal, unquantised).
    #[serde(default)]
    pub drive: DriveParams,
    /// RK4 substeps per control period.
    pub substeps: u32,
    /// Control periods between writing a torque and its taking effect (the drive latches
    /// its cyclic target at the next SYNC: 1).
    pub actuation_delay_periods: u32,
}

impl PlantParams {
    /// Link inertia about the knee with `load`, kg·m².
    pub fn link_inertia(&self, load: &LoadParams) -> f64 {
        let l = &self.link;
        l.mass * l.com_distance * l.com_distance + l.inertia_com + load.mass * load.distance * load.distance
    }

    /// Gravity moment arm × weight, (m l_c + m_L l_L) g, N·m.
    pub fn gravity_torque_max(&self, load: &LoadParams) -> f64 {
        (self.link.mass * self.link.com_distance + load.mass * load.distance) * GRAVITY
    }

    /// The same plant with J, K and B scaled by `1 + f` (model mismatch experiments).
    pub fn mismatched(mut self, f: f64) -> Self {
        self.motor.inertia *= 1.0 + f;
        self.motor.damping *= 1.0 + f;
        self.spring.stiffness *= 1.0 + f;
        self
    }

    /// The same plant with both encoders' noise set to `counts` (standard deviation).
    pub fn with_encoder_noise(mut self, counts: f64) -> Self {
        self.encoders.joint_noise_counts = counts;
        self.encoders.motor_noise_counts = counts;
        self
    }

    /// Why these parameters cannot describe a plant, if they cannot.
    pub fn validate(&self) -> Result<(), &'static str> {
        let positive = [
            (self.motor.inertia, "motor.inertia must be > 0"),
            (self.spring.stiffness, "spring.stiffness must be > 0"),
            (self.link.mass, "link.mass must be > 0"),
            (self.link.com_distance, "link.com_distance must be > 0"),
            (self.cable.friction_smoothing, "cable.friction_smoothing must be > 0"),
            (self.encoders.joint_counts_per_rev, "encoders.joint_counts_per_rev must be > 0"),
            (self.encoders.motor_counts_per_rev, "encoders.motor_counts_per_rev must be > 0"),
        ];
        for (v, msg) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(msg);
            }
        }
        let non_negative = [
            (self.motor.damping, "motor.damping must be >= 0"),
            (self.link.inertia_com, "link.inertia_com must be >= 0"),
            (self.cable.preload, "cable.preload must be >= 0"),
            (self.cable.pulley_radius, "cable.pulley_radius must be >= 0"),
            (self.cable.friction_coefficient, "cable.friction_coefficient must be >= 0"),
            (self.cable.curvature, "cable.curvature must be >= 0"),
            (self.cable.backlash, "cable.backlash must be >= 0"),
            (self.encoders.joint_noise_counts, "encoders.joint_noise_counts must be >= 0"),
            (self.encoders.motor_noise_counts, "encoders.motor_noise_counts must be >= 0"),
            (self.drive.torque_lag_s, "drive.torque_lag_s must be >= 0"),
            (self.drive.torque_quantum_nm, "drive.torque_quantum_nm must be >= 0"),
        ];
        for (v, msg) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(msg);
            }
        }
        if self.actuation_delay_periods > 100 {
            return Err("actuation_delay_periods must be <= 100");
        }
        if self.substeps == 0 || self.substeps > 1000 {
            return Err("substeps must be in 1..=1000");
        }
        if self.encoders.joint_noise_counts > 1000.0 || self.encoders.motor_noise_counts > 1000.0 {
            return Err("encoders noise must be <= 1000 counts");
        }
        if self.drive.torque_lag_s > 0.1 {
            return Err("drive.torque_lag_s must be <= 0.1 s");
        }
        Ok(())
    }
}

/// External disturbances.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Disturbance {
    /// None.
    #[default]
    None,
    /// The paper's profile (section 5) with amplitude `a` N·m: 0 for t < 5 s, `a` for
    /// 5 ≤ t < 15 s, `a`·sin(t − 15) after.
    PaperProfile {
        /// Amplitude, N·m.
        amplitude: f64,
    },
    /// A patient's velocity-dependent resistance from t = 5 s (the paper's onset): the torque
    /// −peak·tanh(q̇ / velocity_scale) opposes the knee's motion, growing with speed and
    /// bounded by `peak` (spasticity: a velocity-dependent increase of the stretch reflex).
    Spasticity {
        /// Largest resisting torque, N·m.
        peak: f64,
        /// Speed at which the resistance reaches 76 % of `peak`, rad/s.
        velocity_scale: f64,
    },
    /// A push of `amplitude` N·m held from `start` for `duration` s (e.g. a patient pressing
    /// against the shank).
    Pulse {
        /// Torque, N·m.
        amplitude: f64,
        /// Start, s.
        start: f64,
        /// Duration, s.
        duration: f64,
    },
}

/// A patient's velocity-dependent resistance, as configured (`[experiments] spasticity`).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpasticityParams {
    /// Largest resisting torque, N·m.
    pub peak_nm: f64,
    /// Speed at which the resistance reaches tanh(1) = 76 % of the peak, rad/s.
    pub velocity_scale_rad_s: f64,
}

impl SpasticityParams {
    /// The link-side disturbance it is.
    pub fn disturbance(&self) -> Disturbance {
        Disturbance::Spasticity { peak: self.peak_nm, velocity_scale: self.velocity_scale_rad_s }
    }
}

/// When the paper's disturbances set in (section 5: "0, t < 5").
pub const DISTURBANCE_ONSET_S: f64 = 5.0;

impl Disturbance {
    /// The torque at time `t` (s) on a joint moving at `velocity` (rad/s), N·m.
    pub fn at(&self, t: f64, velocity: f64) -> f64 {
        match *self {
            Disturbance::None => 0.0,
            Disturbance::PaperProfile { amplitude } => {
                if t < DISTURBANCE_ONSET_S {
                    0.0
                } else if t < 15.0 {
                    amplitude
                } else {
                    amplitude * (t - 15.0).sin()
                }
            }
            Disturbance::Spasticity { peak, velocity_scale } => {
                if t < DISTURBANCE_ONSET_S || velocity_scale <= 0.0 {
                    0.0
                } else {
                    -peak * (velocity / velocity_scale).tanh()
                }
            }
            Disturbance::Pulse { amplitude, start, duration } => {
                if t >= start && t < start + duration {
                    amplitude
                } else {
                    0.0
                }
            }
        }
    }
}

/// One knee's true state and its environment.
#[derive(Clone, Copy, Debug)]
pub struct Plant {
    p: PlantParams,
    link_inertia: f64,
    gravity: f64,
    /// Link-side disturbance w1 (paper's unmatched disturbance source).
    pub w1: Disturbance,
    /// Motor-side disturbance w2, added to the input torque (the paper's matched one).
    pub w2: Disturbance,
    /// [q, q̇, θ, θ̇, τ_m]: τ_m is the torque the drive's current loop delivers.
    state: [f64; 5],
    t: f64,
    /// Plant time at which w1 and w2 start their profiles.
    disturbance_origin: f64,
    /// The encoders' noise of the current sample, rad (drawn once per period, so that every
    /// read of one period agrees).
    noise: (f64, f64),
    rng: u64,
}

/// The plant's true state, for logging and for scoring estimators.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlantTruth {
    /// Time, s.
    pub t: f64,
    /// q, rad.
    pub q: f64,
    /// q̇, rad/s.
    pub dq: f64,
    /// θ, rad.
    pub theta: f64,
    /// θ̇, rad/s.
    pub dtheta: f64,
    /// q̈ under the last torque, rad/s².
    pub ddq: f64,
    /// θ̈ under the last torque, rad/s².
    pub ddtheta: f64,
    /// Torque transmitted by the spring, N·m.
    pub spring_torque: f64,
    /// Torque the drive delivers now (τ_m, after its current loop), N·m.
    pub motor_torque: f64,
}

/// The seed of the encoders' noise when none is given: runs are reproducible.
pub const DEFAULT_NOISE_SEED: u64 = 0x5EED_0FE4_C0DE;

impl Plant {
    /// A knee at rest at angle `q0` (rad) with `load` at its end.
    pub fn new(p: PlantParams, load: LoadParams, q0: f64) -> Self {
        let gravity = p.gravity_torque_max(&load);
        // Start in static equilibrium: the spring holds gravity at q0.
        let hold = gravity * q0.sin() / p.spring.stiffness;
        let slack = 0.5 * p.cable.backlash * hold.signum();
        let theta0 = q0 + if hold == 0.0 { 0.0 } else { hold + slack };
        let mut plant = Self {
            link_inertia: p.link_inertia(&load),
            gravity,
            p,
            w1: Disturbance::None,
            w2: Disturbance::None,
            state: [q0, 0.0, theta0, 0.0, 0.0],
            t: 0.0,
            disturbance_origin: 0.0,
            noise: (0.0, 0.0),
            rng: DEFAULT_NOISE_SEED,
        };
        plant.draw_noise();
        plant
    }

    /// Restart the encoders' noise from `seed`.
    pub fn seed_noise(&mut self, seed: u64) {
        self.rng = seed;
        self.draw_noise();
    }

    fn draw_noise(&mut self) {
        let e = &self.p.encoders;
        let count = |counts: f64| core::f64::consts::TAU / counts;
        let mut draw = |sigma: f64, counts: f64| {
            if sigma > 0.0 {
                sigma * count(counts) * crate::noise::gaussian(&mut self.rng)
            } else {
                0.0
            }
        };
        self.noise =
            (draw(e.joint_noise_counts, e.joint_counts_per_rev), draw(e.motor_noise_counts, e.motor_counts_per_rev));
    }

    /// Start the disturbance profiles (w1, w2) from now instead of from t = 0: an experiment
    /// on the CAN rig begins when the drive is enabled, not when the emulator powers on.
    pub fn start_disturbances_now(&mut self) {
        self.disturbance_origin = self.t;
    }

    /// Link inertia M about the knee, kg·m².
    pub fn link_inertia(&self) -> f64 {
        self.link_inertia
    }

    /// The parameters.
    pub fn params(&self) -> &PlantParams {
        &self.p
    }

    /// The cable slack: no torque while |δ| is within half the backlash.
    fn slack(&self, delta: f64) -> f64 {
        let h = 0.5 * self.p.cable.backlash;
        if delta > h {
            delta - h
        } else if delta < -h {
            delta + h
        } else {
            0.0
        }
    }

    fn derivatives(&self, x: &[f64; 5], tau: f64, t: f64) -> ([f64; 5], f64) {
        let [q, dq, theta, dtheta, tau_m] = *x;
        let spring = self.p.spring.stiffness * self.slack(theta - q);
        let friction = self.p.cable.friction(spring) * (dtheta / self.p.cable.friction_smoothing).tanh();
        let t = t - self.disturbance_origin;
        let lag = self.p.drive.torque_lag_s;
        let (torque, dtau) = if lag > 0.0 { (tau_m, (tau - tau_m) / lag) } else { (tau, 0.0) };
        let ddtheta =
            (torque + self.w2.at(t, dtheta) - self.p.motor.damping * dtheta - friction - spring) / self.p.motor.inertia;
        let ddq = (spring - self.gravity * q.sin() + self.w1.at(t, dq)) / self.link_inertia;
        ([dq, ddq, dtheta, ddtheta, dtau], spring)
    }

    /// Advance by `dt` under the torque target `tau` held constant (RK4 in `substeps` steps),
    /// then draw the encoders' noise of the new sample.
    pub fn advance(&mut self, tau: f64, dt: f64) {
        let tau = if tau.is_finite() { tau } else { 0.0 };
        let n = self.p.substeps.max(1);
        let h = dt / n as f64;
        for _ in 0..n {
            let x = self.state;
            let t = self.t;
            let add = |a: &[f64; 5], k: &[f64; 5], s: f64| -> [f64; 5] { core::array::from_fn(|i| a[i] + s * k[i]) };
            let (k1, _) = self.derivatives(&x, tau, t);
            let (k2, _) = self.derivatives(&add(&x, &k1, 0.5 * h), tau, t + 0.5 * h);
            let (k3, _) = self.derivatives(&add(&x, &k2, 0.5 * h), tau, t + 0.5 * h);
            let (k4, _) = self.derivatives(&add(&x, &k3, h), tau, t + h);
            self.state = core::array::from_fn(|i| x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
            self.t += h;
        }
        if self.p.drive.torque_lag_s == 0.0 {
            self.state[4] = tau;
        }
        self.draw_noise();
    }

    /// The encoders' readings before rounding: the true (q, θ) plus this sample's noise, rad.
    pub fn sensed(&self) -> (f64, f64) {
        (self.state[0] + self.noise.0, self.state[2] + self.noise.1)
    }

    /// What the two encoders show now: (q, θ) with noise, rounded to the nearest count.
    pub fn encoders(&self) -> (f64, f64) {
        let quantise = |x: f64, counts: f64| {
            let step = core::f64::consts::TAU / counts;
            (x / step).round() * step
        };
        let (q, theta) = self.sensed();
        (quantise(q, self.p.encoders.joint_counts_per_rev), quantise(theta, self.p.encoders.motor_counts_per_rev))
    }

    /// The torque the drive delivers now, N·m (its current loop's output).
    pub fn motor_torque(&self) -> f64 {
        self.state[4]
    }

    /// The true state now, with accelerations under the torque target `tau`.
    pub fn truth(&self, tau: f64) -> PlantTruth {
        let (d, spring) = self.derivatives(&self.state, tau, self.t);
        PlantTruth {
            t: self.t,
            q: self.state[0],
            dq: self.state[1],
            theta: self.state[2],
            dtheta: self.state[3],
            ddq: d[1],
            ddtheta: d[3],
            spring_torque: spring,
            motor_torque: self.state[4],
        }
    }

    /// Simulated time, s.
    pub fn time(&self) -> f64 {
        self.t
    }
}
