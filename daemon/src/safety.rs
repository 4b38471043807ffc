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
        }
    }
}

/// What one joint's monitor remembers between cycles.
#[derive(Clone, Copy, Debug, Default)]
pub struct Monitor {
    prev: Option<(f64, f64)>,
    frozen_for: u32,
    theta_at_freeze: f64,
    /// Joint speed from the encoder, rad/s.
    pub velocity: f64,
    /// Motor speed from the encoder, rad/s.
    pub motor_velocity: f64,
}

impl Monitor {
    /// Sensor checks, every cycle whatever the mode: plausibility through the spring, jumps,
    /// a frozen joint encoder. Returns the fault code of the first breach.
    pub fn check_sensors(&mut self, l: &Limits, q: f64, theta: f64, dt: f64) -> Option<u32> {
        if !(q.is_finite() && theta.is_finite()) {
            return Some(fault::NON_FINITE);
        }
        let Some((pq, pt)) = self.prev.replace((q, theta)) else {
            self.theta_at_freeze = theta;
            return ((theta - q).abs() > l.max_deflection).then_some(fault::PLAUSIBILITY);
        };
        self.velocity = (q - pq) / dt;
        self.motor_velocity = (theta - pt) / dt;
        if (q - pq).abs() > l.max_step || (theta - pt).abs() > l.max_step {
            return Some(fault::ENCODER_JUMP);
        }
        if (theta - q).abs() > l.max_deflection {
            return Some(fault::PLAUSIBILITY);
        }
        if q == pq {
            self.frozen_for += 1;
            if self.frozen_for >= l.freeze_cycles && (theta - self.theta_at_freeze).abs() > l.freeze_motion {
                return Some(fault::ENCODER_FROZEN);
            }
        } else {
            self.frozen_for = 0;
            self.theta_at_freeze = theta;
        }
        None
    }

    /// Motion checks, every cycle in which the drive can produce torque: hard and soft range
    /// of motion, speed, interaction torque, and, given a reference `(q_r, q̇_r)` the knee is
    /// meant to follow, the speed-scaled following error. Returns the mask of every breached
    /// limit (fault bits).
    pub fn check_motion(&self, l: &Limits, q: f64, theta: f64, reference: Option<(f64, f64)>) -> u64 {
        let mut breached = 0u64;
        let mut flag = |bit: u32, breach: bool| breached |= u64::from(breach) << bit;
        flag(fault::ROM_HARD, q < l.rom_hard.0 || q > l.rom_hard.1);
        flag(fault::VELOCITY, self.velocity.abs() > l.max_velocity);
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
        }
    }

    /// Each sensor check fires on its own breach and not on a normal reading.
    #[test]
    fn sensor_checks() {
        let l = limits();
        let mut m = Monitor::default();
        assert_eq!(m.check_sensors(&l, 0.1, 0.11, 1e-3), None);
        assert_eq!(m.check_sensors(&l, 0.1001, 0.1102, 1e-3), None);
        assert_eq!(m.check_sensors(&l, 0.2, 0.21, 1e-3), Some(fault::ENCODER_JUMP));
        let mut m = Monitor::default();
        assert_eq!(m.check_sensors(&l, 0.1, 0.35, 1e-3), Some(fault::PLAUSIBILITY));
        let mut m = Monitor::default();
        let mut got = None;
        for k in 0..100 {
            got = got.or(m.check_sensors(&l, 0.1, 0.1 + k as f64 * 1e-3, 1e-3));
        }
        assert_eq!(got, Some(fault::ENCODER_FROZEN), "joint encoder stuck while the motor turns");
        let mut m = Monitor::default();
        for _ in 0..100 {
            assert_eq!(m.check_sensors(&l, 0.1, 0.11, 1e-3), None, "both still: holding, not frozen");
        }
        assert_eq!(Monitor::default().check_sensors(&l, f64::NAN, 0.0, 1e-3), Some(fault::NON_FINITE));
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
