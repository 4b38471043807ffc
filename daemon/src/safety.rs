//! The daemon's own safety layer (docs/safety.md): limits checked every cycle before the
//! torque leaves, each breach a latched fault with a graded reaction. Nothing here trusts the
//! other processes: it runs on the control thread, on what the encoders show.

use crate::config::LimitsConfig;

/// Fault codes as bit indices: the one fault table is [`exo_ipc_types::Fault`] (names,
/// meanings, reactions); these are its values under the names the loop uses.
pub mod fault {
    use exo_ipc_types::Fault;

    /// Too many consecutive overruns of the control period.
    pub const OVERRUN: u32 = Fault::Overrun.bit_index();
    /// A non-finite value appeared in a reading or a control step.
    pub const NON_FINITE: u32 = Fault::NonFinite.bit_index();
    /// The rig reported a sensor timeout (a PDO missing too often).
    pub const SENSOR_TIMEOUT: u32 = Fault::SensorTimeout.bit_index();
    /// The rig reported a drive fault (statusword fault bit, EMCY).
    pub const DRIVE: u32 = Fault::DriveFault.bit_index();
    /// A node's heartbeat stopped.
    pub const HEARTBEAT: u32 = Fault::HeartbeatTimeout.bit_index();
    /// The bus reported an error (bus-off, error passive, controller problem).
    pub const BUS: u32 = Fault::BusError.bit_index();
    /// Sending or receiving on the bus failed (ENOBUFS, ENETDOWN, ...).
    pub const IO: u32 = Fault::BusIo.bit_index();
    /// A protective stop was commanded (the supervisor).
    pub const PROTECTIVE_STOP: u32 = Fault::ProtectiveStop.bit_index();
    /// The supervisor's heartbeat stopped while the drive was enabled.
    pub const SUPERVISOR_LOST: u32 = Fault::SupervisorLost.bit_index();
    /// The joint reached its soft range-of-motion limit.
    pub const ROM_SOFT: u32 = Fault::RomSoft.bit_index();
    /// The joint crossed its hard range-of-motion limit.
    pub const ROM_HARD: u32 = Fault::RomHard.bit_index();
    /// The joint moved faster than allowed.
    pub const VELOCITY: u32 = Fault::OverSpeed.bit_index();
    /// The interaction torque K·(θ − q) exceeded its limit.
    pub const INTERACTION: u32 = Fault::InteractionTorque.bit_index();
    /// The tracking error exceeded its speed-scaled limit.
    pub const FOLLOWING: u32 = Fault::FollowingError.bit_index();
    /// Motor and joint encoders disagree by more than the spring can deflect.
    pub const PLAUSIBILITY: u32 = Fault::EncoderDisagreement.bit_index();
    /// An encoder jumped (implied speed above anything physical).
    pub const ENCODER_JUMP: u32 = Fault::EncoderJump.bit_index();
    /// The joint encoder froze while the motor moved.
    pub const ENCODER_FROZEN: u32 = Fault::EncoderFrozen.bit_index();
    /// The previous exod did not end cleanly (a crash, the watchdog's kill, SIGKILL): latched at
    /// start, so that the first enable needs an operator's reset.
    pub const UNCLEAN_RESTART: u32 = Fault::UncleanRestart.bit_index();
    /// Number of fault codes.
    pub const COUNT: u32 = Fault::ALL.len() as u32;

    /// Name of a fault code, for people (the table's name, `unknown` for anything else).
    pub fn name(bit: u32) -> &'static str {
        Fault::from_bit(bit).map_or("unknown", Fault::name)
    }
}

pub use exo_ipc_types::Reaction;

/// The reaction each fault gets (the table in exo-ipc-types; docs/safety.md gives the reasons).
/// An unknown code is cut.
pub fn reaction(bit: u32) -> Reaction {
    exo_ipc_types::Fault::from_bit(bit).map_or(Reaction::Cut, |f| f.reaction())
}

/// The limits whose breach during a ramp or in transparent mode escalates to a cut: with the
/// torque prescribed (a ramp) or nearly none (transparent), nothing gentler is left to try.
pub const CUT_WHILE_STOPPING: u64 = 1 << fault::ROM_HARD | 1 << fault::VELOCITY | 1 << fault::INTERACTION;

/// A joint's limits in SI, from its `[joint.limits]` (given in degrees at the edge).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Soft range of motion (min, max), rad.
    pub rom_soft: (f64, f64),
    /// Hard range of motion (min, max), rad.
    pub rom_hard: (f64, f64),
    /// Largest joint speed, rad/s.
    pub max_velocity: f64,
    /// Largest torque slew, N·m/s.
    pub max_torque_rate: f64,
    /// Largest interaction torque K·|θ − q|, N·m.
    pub max_interaction_torque: f64,
    /// Following error allowed at standstill, rad.
    pub following_floor: f64,
    /// Additional following error per unit of reference speed, s.
    pub following_per_speed: f64,
    /// Largest deflection θ − q the spring can show, rad (beyond it an encoder lies).
    pub max_deflection: f64,
    /// Largest change of an encoder in one period, rad.
    pub max_step: f64,
    /// Cycles the joint encoder may stay unchanged while the motor moves `freeze_motion`.
    pub freeze_cycles: u32,
    /// Motor motion that must show at the joint, rad.
    pub freeze_motion: f64,
    /// Spring stiffness K for the interaction torque, N·m/rad.
    pub stiffness: f64,
    /// Coulomb friction to compensate in transparent mode, N·m.
    pub friction_compensation: f64,
    /// The patient's largest knee speed, rad/s (infinite without a patient envelope), checked
    /// against the speed over [`SPEED_WINDOW`] cycles: a one-cycle difference of the 14-bit
    /// joint encoder moves in steps of 22°/s, which would trip a patient's 30°/s on noise; over
    /// 20 ms the step is 1.1°/s. The one-cycle check against `max_velocity` (the runaway) stays.
    pub max_patient_speed: f64,
}

/// Cycles over which the patient's speed is measured (see [`Limits::max_patient_speed`]).
pub const SPEED_WINDOW: usize = 20;

/// A patient envelope in SI, as exod enforces it (the wire's [`exo_ipc_types::PatientEnvelope`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Envelope {
    /// Range of motion (min, max), rad.
    pub rom: (f64, f64),
    /// Largest knee speed, rad/s.
    pub max_speed: f64,
    /// Largest interaction torque, N·m.
    pub max_interaction_torque: f64,
}

impl Limits {
    /// From the configuration (degrees) and the joint's nominal stiffness.
    pub fn from_config(c: &LimitsConfig, stiffness: f64) -> Self {
        let r = f64::to_radians;
        Self {
            rom_soft: (r(c.rom_soft_deg[0]), r(c.rom_soft_deg[1])),
            rom_hard: (r(c.rom_hard_deg[0]), r(c.rom_hard_deg[1])),
            max_velocity: r(c.max_velocity_deg_s),
            max_torque_rate: c.max_torque_rate_nm_s,
            max_interaction_torque: c.max_interaction_torque_nm,
            following_floor: r(c.following_error_floor_deg),
            following_per_speed: c.following_error_per_speed_s,
            max_deflection: r(c.max_deflection_deg),
            max_step: r(c.max_encoder_step_deg),
            freeze_cycles: c.encoder_freeze_cycles,
            freeze_motion: r(c.encoder_freeze_motion_deg),
            stiffness,
            friction_compensation: c.friction_compensation_nm,
            max_patient_speed: f64::INFINITY,
        }
    }

    /// These limits with a patient's envelope on top, the stricter of the two on each: the soft
    /// range of motion narrowed to the patient's (its breach is `rom_soft`, transparent, like
    /// the rig's), the interaction torque the smaller (`interaction_torque`, a ramp), the
    /// patient's speed checked over [`SPEED_WINDOW`] cycles (`over_speed`, a cut). The hard
    /// range and the one-cycle over-speed stay the rig's.
    pub fn with_envelope(&self, e: &Envelope) -> Self {
        Self {
            rom_soft: (self.rom_soft.0.max(e.rom.0), self.rom_soft.1.min(e.rom.1)),
            max_interaction_torque: self.max_interaction_torque.min(e.max_interaction_torque),
            max_patient_speed: self.max_patient_speed.min(e.max_speed),
            ..*self
        }
    }

    /// Why `e` is not within these limits, if it is not (or is empty, not positive, not
    /// finite).
    pub fn envelope_refusal(&self, e: &Envelope) -> Option<String> {
        let deg = f64::to_degrees;
        let finite = [e.rom.0, e.rom.1, e.max_speed, e.max_interaction_torque].iter().all(|v| v.is_finite());
        if !finite {
            Some("the envelope holds a value that is not a finite number".into())
        } else if e.rom.0 >= e.rom.1 || e.max_speed <= 0.0 || e.max_interaction_torque <= 0.0 {
            Some("the envelope is empty: its range of motion, speed and torque must be positive".into())
        } else if e.rom.0 < self.rom_soft.0 - 1e-9 || e.rom.1 > self.rom_soft.1 + 1e-9 {
            Some(format!(
                "envelope range {:.1}..{:.1}° beyond the rig's rom_soft_deg {:.1}..{:.1}°",
                deg(e.rom.0),
                deg(e.rom.1),
                deg(self.rom_soft.0),
                deg(self.rom_soft.1)
            ))
        } else if e.max_speed > self.max_velocity + 1e-9 {
            Some(format!(
                "envelope speed {:.1}°/s above the rig's max_velocity_deg_s {:.1}",
                deg(e.max_speed),
                deg(self.max_velocity)
            ))
        } else if e.max_interaction_torque > self.max_interaction_torque + 1e-9 {
            Some(format!(
                "envelope torque {:.2} N·m above the rig's max_interaction_torque_nm {:.2}",
                e.max_interaction_torque, self.max_interaction_torque
            ))
        } else {
            None
        }
    }
}

/// What one joint's monitor remembers between cycles.
#[derive(Clone, Copy, Debug, Default)]
pub struct Monitor {
    /// The last measured (fresh) (q, θ).
    prev: Option<(f64, f64)>,
    /// Held readings since it.
    held_for: u32,
    frozen_for: u32,
    theta_at_freeze: f64,
    /// Joint speed from the encoder, rad/s.
    pub velocity: f64,
    /// Motor speed from the encoder, rad/s.
    pub motor_velocity: f64,
    /// The last [`SPEED_WINDOW`] joint readings (a ring), for the patient's speed.
    window: [f64; SPEED_WINDOW],
    window_at: usize,
    window_len: usize,
    /// Joint speed over the window, rad/s (0 until it is full).
    pub window_velocity: f64,
}

impl Monitor {
    /// Sensor checks, every cycle whatever the mode: plausibility through the spring, jumps,
    /// a frozen joint encoder. Returns the fault code of the first breach.
    ///
    /// A held reading (`fresh` false: a PDO missed its deadline and the rig repeats the last
    /// value) says nothing new about speed, jumps or a frozen encoder; how long readings stay
    /// held is the rig's sensor timeout. The next fresh reading is compared with the last fresh
    /// one over the cycles between them: a knee that moved 0.15° across four held cycles moved
    /// at a fifth of the speed a one-cycle difference would say (a false over-speed stop on a
    /// loaded bus).
    pub fn check_sensors(&mut self, l: &Limits, q: f64, theta: f64, fresh: bool, dt: f64) -> Option<u32> {
        if !(q.is_finite() && theta.is_finite()) {
            return Some(fault::NON_FINITE);
        }
        let plausible = (theta - q).abs() <= l.max_deflection;
        if !fresh && self.prev.is_some() {
            self.held_for = self.held_for.saturating_add(1);
            return (!plausible).then_some(fault::PLAUSIBILITY);
        }
        let Some((pq, pt)) = self.prev.replace((q, theta)) else {
            self.theta_at_freeze = theta;
            return (!plausible).then_some(fault::PLAUSIBILITY);
        };
        let cycles = 1 + std::mem::take(&mut self.held_for);
        let span = f64::from(cycles) * dt;
        self.velocity = (q - pq) / span;
        self.motor_velocity = (theta - pt) / span;
        let max_step = l.max_step * f64::from(cycles);
        if (q - pq).abs() > max_step || (theta - pt).abs() > max_step {
            return Some(fault::ENCODER_JUMP);
        }
        if !plausible {
            return Some(fault::PLAUSIBILITY);
        }
        if q == pq {
            self.frozen_for = self.frozen_for.saturating_add(cycles);
            if self.frozen_for >= l.freeze_cycles && (theta - self.theta_at_freeze).abs() > l.freeze_motion {
                return Some(fault::ENCODER_FROZEN);
            }
        } else {
            self.frozen_for = 0;
            self.theta_at_freeze = theta;
        }
        None
    }

    /// Record this cycle's joint reading (every cycle, held or fresh: the window spans
    /// [`SPEED_WINDOW`] periods of time either way) and update the speed over the window.
    pub fn track(&mut self, q: f64, dt: f64) {
        if !q.is_finite() {
            return;
        }
        let oldest = self.window[self.window_at];
        self.window[self.window_at] = q;
        self.window_at = (self.window_at + 1) % SPEED_WINDOW;
        if self.window_len == SPEED_WINDOW {
            self.window_velocity = (q - oldest) / (SPEED_WINDOW as f64 * dt);
        } else {
            self.window_len += 1;
        }
    }

    /// Motion checks, every cycle in which the drive can produce torque: hard and soft range
    /// of motion, speed, interaction torque, and, given a reference `(q_r, q̇_r)` the knee is
    /// meant to follow, the speed-scaled following error. Returns the mask of every breached
    /// limit (fault bits).
    pub fn check_motion(&self, l: &Limits, q: f64, theta: f64, reference: Option<(f64, f64)>) -> u64 {
        let mut breached = 0u64;
        let mut flag = |bit: u32, breach: bool| breached |= u64::from(breach) << bit;
        flag(fault::ROM_HARD, q < l.rom_hard.0 || q > l.rom_hard.1);
        flag(fault::VELOCITY, self.velocity.abs() > l.max_velocity || self.window_velocity.abs() > l.max_patient_speed);
        flag(fault::INTERACTION, (l.stiffness * (theta - q)).abs() > l.max_interaction_torque);
        if let Some((q_r, dq_r)) = reference {
            flag(fault::FOLLOWING, (q_r - q).abs() > l.following_floor + l.following_per_speed * dq_r.abs());
        }
        flag(fault::ROM_SOFT, q < l.rom_soft.0 || q > l.rom_soft.1);
        breached
    }

    /// Torque for transparent mode: the cable's Coulomb friction in the direction the motor
    /// moves, so the person feels the spring, not the transmission.
    pub fn transparent_torque(&self, l: &Limits) -> f64 {
        l.friction_compensation * (self.motor_velocity / 0.02).tanh()
    }
}

/// Whether a fault's cause is visible in the current reading (then a reset is refused):
/// non-finite encoders, a deflection the spring cannot produce, a position past the hard
/// limits.
pub fn cause_present(l: &Limits, q: f64, theta: f64) -> Option<u32> {
    if !(q.is_finite() && theta.is_finite()) {
        Some(fault::NON_FINITE)
    } else if (theta - q).abs() > l.max_deflection {
        Some(fault::PLAUSIBILITY)
    } else if q < l.rom_hard.0 || q > l.rom_hard.1 {
        Some(fault::ROM_HARD)
    } else {
        None
    }
}

/// Limit the change of torque from `previous` to `wanted` to `max_rate`·dt.
pub fn slew(previous: f64, wanted: f64, max_rate: f64, dt: f64) -> f64 {
    let step = max_rate * dt;
    wanted.clamp(previous - step, previous + step)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            rom_soft: (-0.1, 1.7),
            rom_hard: (-0.2, 1.9),
            max_velocity: 3.0,
            max_torque_rate: 500.0,
            max_interaction_torque: 20.0,
            following_floor: 0.08,
            following_per_speed: 0.1,
            max_deflection: 0.2,
            max_step: 0.03,
            freeze_cycles: 50,
            freeze_motion: 0.01,
            stiffness: 114.59,
            friction_compensation: 0.3,
            max_patient_speed: f64::INFINITY,
        }
    }

    /// A patient's envelope narrows the limits where it is stricter and never widens them; the
    /// patient's speed is measured over the window, not from one noisy difference; an envelope
    /// beyond the rig's limits is refused.
    #[test]
    fn the_stricter_of_patient_and_rig_applies() {
        let l = limits();
        let bit = |b: u32| 1u64 << b;
        let e = Envelope { rom: (0.2, 1.0), max_speed: 0.5, max_interaction_torque: 5.0 };
        let p = l.with_envelope(&e);
        assert_eq!(p.rom_soft, (0.2, 1.0));
        assert_eq!((p.max_interaction_torque, p.max_patient_speed), (5.0, 0.5));
        assert_eq!((p.rom_hard, p.max_velocity), (l.rom_hard, l.max_velocity));
        let wide = Envelope { rom: (-1.0, 3.0), max_speed: 9.0, max_interaction_torque: 99.0 };
        assert_eq!(l.with_envelope(&wide).rom_soft, l.rom_soft, "never wider than the rig's");
        assert_eq!(l.with_envelope(&wide).max_interaction_torque, l.max_interaction_torque);
        assert!(l.envelope_refusal(&wide).unwrap().contains("rom_soft_deg"));
        assert!(l.envelope_refusal(&Envelope { max_speed: 9.0, ..e }).unwrap().contains("max_velocity_deg_s"));
        assert!(l.envelope_refusal(&Envelope { max_interaction_torque: 21.0, ..e }).unwrap().contains("torque"));
        assert!(l.envelope_refusal(&Envelope { rom: (1.0, 0.2), ..e }).unwrap().contains("empty"));
        assert!(l.envelope_refusal(&Envelope { max_speed: f64::NAN, ..e }).unwrap().contains("finite"));
        assert_eq!(l.envelope_refusal(&e), None);

        let m = Monitor::default();
        assert_eq!(m.check_motion(&p, 0.5, 0.52, None), 0);
        assert_eq!(m.check_motion(&p, 1.05, 1.07, None), bit(fault::ROM_SOFT), "outside the patient's range");
        assert_eq!(m.check_motion(&l, 1.05, 1.07, None), 0, "inside the rig's");
        assert_eq!(m.check_motion(&p, 0.5, 0.55, None), bit(fault::INTERACTION), "5.7 N·m > the patient's 5");
        // 0.6 rad/s over the window: above the patient's 0.5, far below the rig's 3.
        let mut m = Monitor::default();
        for k in 0..=SPEED_WINDOW {
            m.track(0.5 + 0.6e-3 * k as f64, 1e-3);
        }
        assert!((m.window_velocity - 0.6).abs() < 1e-9, "{}", m.window_velocity);
        assert_eq!(m.check_motion(&p, 0.5, 0.5, None), bit(fault::VELOCITY));
        assert_eq!(m.check_motion(&l, 0.5, 0.5, None), 0);
    }

    /// Held readings are no measurement: the fresh reading after them is compared with the
    /// last fresh one over the cycles between (seen on vcan: q held 4 cycles, then 0.15° on,
    /// read as 154°/s against a 120°/s limit, a false over-speed stop). A real jump or a real
    /// speed is still caught across them.
    #[test]
    fn speed_and_jumps_are_measured_across_held_readings() {
        let (l, dt) = (limits(), 1e-3);
        let mut m = Monitor::default();
        assert_eq!(m.check_sensors(&l, 0.1, 0.11, true, dt), None);
        for _ in 0..4 {
            assert_eq!(m.check_sensors(&l, 0.1, 0.11, false, dt), None);
        }
        // 4 mrad in 5 cycles: 0.8 rad/s, not the 4 rad/s one cycle would say (limit 3).
        assert_eq!(m.check_sensors(&l, 0.104, 0.114, true, dt), None);
        assert!((m.velocity - 0.8).abs() < 1e-9, "{}", m.velocity);
        assert_eq!(m.check_motion(&l, 0.104, 0.114, None) & (1 << fault::VELOCITY), 0);
        // The same move between two fresh readings is over the limit.
        assert_eq!(m.check_sensors(&l, 0.108, 0.118, true, dt), None);
        assert_ne!(m.check_motion(&l, 0.108, 0.118, None) & (1 << fault::VELOCITY), 0);
        // A step beyond five cycles' worth (0.15 rad) across held readings is a jump.
        for _ in 0..4 {
            assert_eq!(m.check_sensors(&l, 0.108, 0.118, false, dt), None);
        }
        assert_eq!(m.check_sensors(&l, 0.27, 0.28, true, dt), Some(fault::ENCODER_JUMP));
    }

    /// Each sensor check fires on its own breach and not on a normal reading.
    #[test]
    fn sensor_checks() {
        let l = limits();
        let mut m = Monitor::default();
        assert_eq!(m.check_sensors(&l, 0.1, 0.11, true, 1e-3), None);
        assert_eq!(m.check_sensors(&l, 0.1001, 0.1102, true, 1e-3), None);
        assert_eq!(m.check_sensors(&l, 0.2, 0.21, true, 1e-3), Some(fault::ENCODER_JUMP));
        let mut m = Monitor::default();
        assert_eq!(m.check_sensors(&l, 0.1, 0.35, true, 1e-3), Some(fault::PLAUSIBILITY));
        let mut m = Monitor::default();
        let mut got = None;
        for k in 0..100 {
            got = got.or(m.check_sensors(&l, 0.1, 0.1 + k as f64 * 1e-3, true, 1e-3));
        }
        assert_eq!(got, Some(fault::ENCODER_FROZEN), "joint encoder stuck while the motor turns");
        let mut m = Monitor::default();
        for _ in 0..100 {
            assert_eq!(m.check_sensors(&l, 0.1, 0.11, true, 1e-3), None, "both still: holding, not frozen");
        }
        assert_eq!(Monitor::default().check_sensors(&l, f64::NAN, 0.0, true, 1e-3), Some(fault::NON_FINITE));
    }

    /// Each motion check fires on its own breach; following error only with a reference.
    #[test]
    fn motion_checks() {
        let l = limits();
        let m = Monitor::default();
        let bit = |b: u32| 1u64 << b;
        assert_eq!(m.check_motion(&l, 0.5, 0.52, Some((0.5, 0.1))), 0);
        assert_eq!(m.check_motion(&l, 2.0, 2.0, Some((2.0, 0.0))), bit(fault::ROM_HARD) | bit(fault::ROM_SOFT));
        assert_eq!(m.check_motion(&l, 1.8, 1.8, Some((1.8, 0.0))), bit(fault::ROM_SOFT));
        assert_eq!(m.check_motion(&l, 0.5, 0.7, Some((0.5, 0.0))), bit(fault::INTERACTION));
        assert_eq!(m.check_motion(&l, 0.5, 0.5, Some((0.6, 0.0))), bit(fault::FOLLOWING));
        assert_eq!(m.check_motion(&l, 0.5, 0.5, None), 0, "no reference, no following error");
        assert_eq!(m.check_motion(&l, 0.5, 0.5, Some((0.6, 1.0))), 0, "the limit grows with speed");
        let fast = Monitor { velocity: 4.0, ..Monitor::default() };
        assert_eq!(fast.check_motion(&l, 0.5, 0.5, None), bit(fault::VELOCITY));
    }

    /// The slew limit bounds the torque step; the reactions are graded.
    #[test]
    fn slew_and_reactions() {
        assert_eq!(slew(0.0, 10.0, 500.0, 1e-3), 0.5);
        assert_eq!(slew(0.0, -10.0, 500.0, 1e-3), -0.5);
        assert_eq!(slew(1.0, 1.2, 500.0, 1e-3), 1.2);
        assert_eq!(reaction(fault::ROM_SOFT), Reaction::Transparent);
        assert_eq!(reaction(fault::FOLLOWING), Reaction::Hold);
        assert_eq!(reaction(fault::INTERACTION), Reaction::Ramp);
        assert_eq!(reaction(fault::PLAUSIBILITY), Reaction::Cut);
        assert_eq!(reaction(99), Reaction::Cut, "an unknown code is cut");
        for b in 0..fault::COUNT {
            assert_ne!(fault::name(b), "unknown");
        }
    }
}
