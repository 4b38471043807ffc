//! The fault table: every fault exod latches, what it means, and how exod reacts (the stop
//! category of IEC 60204-1). exod's safety layer, exoctl, exo-monitor and the event stream all
//! read it from here; docs/safety.md explains each choice (and a test there checks that the
//! document's table is this one).

use crate::codes::Fault;

/// How exod reacts to a fault, ordered by how much authority it leaves the motor: a reaction
/// later in this order overrides one in progress, never the reverse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Reaction {
    /// Stop category 2: the drive stays enabled and holds the knee where it is with the hold
    /// law (a cascade PD at the current angle), so a loaded shank is not dropped.
    Hold,
    /// Not a stop: friction compensation only, the drive stays enabled, so the person can move
    /// the knee back out of the soft range-of-motion limit without fighting the motor.
    Transparent,
    /// Stop category 1: the torque ramps to zero over `loop.stop_ramp_s`, then the drive is
    /// disabled.
    Ramp,
    /// Stop category 0: zero torque in the detecting cycle and the drive disabled at once.
    Cut,
}

impl Reaction {
    /// The IEC 60204-1 stop category (0, 1, 2), or `None` for [`Reaction::Transparent`]
    /// (which is not a stop).
    pub const fn stop_category(self) -> Option<u8> {
        match self {
            Reaction::Cut => Some(0),
            Reaction::Ramp => Some(1),
            Reaction::Hold => Some(2),
            Reaction::Transparent => None,
        }
    }

    /// Stable lower-case name: `cut`, `ramp`, `hold`, `transparent`.
    pub const fn name(self) -> &'static str {
        match self {
            Reaction::Cut => "cut",
            Reaction::Ramp => "ramp",
            Reaction::Hold => "hold",
            Reaction::Transparent => "transparent",
        }
    }
}

impl Fault {
    /// The bit index in [`crate::StateSample::fault_bits`] (= the raw value).
    pub const fn bit_index(self) -> u32 {
        self.to_raw() as u32
    }

    /// The bit mask in [`crate::StateSample::fault_bits`].
    pub const fn mask(self) -> u64 {
        1u64 << self.to_raw()
    }

    /// The fault of bit index `bit`, if it is one.
    pub fn from_bit(bit: u32) -> Option<Fault> {
        u8::try_from(bit).ok().and_then(|b| Fault::from_raw(b).ok())
    }

    /// The faults set in `bits`, ascending; a set bit that is no known fault is `Err(bit)`.
    pub fn in_bits(bits: u64) -> impl Iterator<Item = Result<Fault, u32>> {
        (0..64u32).filter(move |b| bits & (1u64 << b) != 0).map(|b| Fault::from_bit(b).ok_or(b))
    }

    /// What the fault means, for people; at most [`crate::EVENT_REASON_LEN`] bytes (it is the
    /// `reason` of the fault's events).
    pub const fn meaning(self) -> &'static str {
        match self {
            Fault::Overrun => "loop.overrun_limit control periods missed in a row",
            Fault::NonFinite => "NaN or Inf in an encoder reading or the law's output",
            Fault::SensorTimeout => "a PDO missed rig.can.missing_pdo_limit cycles in a row",
            Fault::DriveFault => "the drive reported a fault or left Operation enabled",
            Fault::HeartbeatTimeout => "a CANopen node's heartbeat is older than its timeout",
            Fault::BusError => "bus-off, error passive, overflow or a foreign producer",
            Fault::BusIo => "sending or receiving on the bus failed",
            Fault::ProtectiveStop => "exo-supervisor commanded a protective stop",
            Fault::SupervisorLost => "no healthy supervisor heartbeat within the timeout",
            Fault::RomSoft => "the knee is outside limits.rom_soft_deg",
            Fault::RomHard => "the knee is outside limits.rom_hard_deg",
            Fault::OverSpeed => "the knee is faster than limits.max_velocity_deg_s",
            Fault::InteractionTorque => "K·|θ − q| above limits.max_interaction_torque_nm",
            Fault::FollowingError => "|q_r − q| above the speed-scaled following limit",
            Fault::EncoderDisagreement => "|θ − q| beyond what the spring can deflect",
            Fault::EncoderJump => "an encoder moved more than max_encoder_step_deg in 1 cycle",
            Fault::EncoderFrozen => "the joint encoder froze while the motor moved",
            Fault::UncleanRestart => "the previous exod ended uncleanly (crash, kill, watchdog)",
        }
    }

    /// How exod reacts (docs/safety.md gives the reason for each).
    pub const fn reaction(self) -> Reaction {
        match self {
            Fault::ProtectiveStop | Fault::FollowingError => Reaction::Hold,
            Fault::RomSoft => Reaction::Transparent,
            Fault::SupervisorLost | Fault::InteractionTorque => Reaction::Ramp,
            Fault::Overrun
            | Fault::NonFinite
            | Fault::SensorTimeout
            | Fault::DriveFault
            | Fault::HeartbeatTimeout
            | Fault::BusError
            | Fault::BusIo
            | Fault::RomHard
            | Fault::OverSpeed
            | Fault::EncoderDisagreement
            | Fault::EncoderJump
            | Fault::EncoderFrozen
            | Fault::UncleanRestart => Reaction::Cut,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EVENT_REASON_LEN;

    #[test]
    fn bits_are_the_codes_and_meanings_fit_an_event() {
        for (i, f) in Fault::ALL.iter().enumerate() {
            assert_eq!(f.bit_index() as usize, i, "{f}: codes are contiguous bit indices");
            assert_eq!(Fault::from_bit(f.bit_index()), Some(*f));
            assert!(f.meaning().len() <= EVENT_REASON_LEN, "{f}: {} bytes", f.meaning().len());
        }
        assert_eq!(Fault::from_bit(18), None);
        assert_eq!(Fault::from_bit(300), None);
        let got: Vec<_> = Fault::in_bits(Fault::RomHard.mask() | 1 << 40 | 1).collect();
        assert_eq!(got, [Ok(Fault::Overrun), Ok(Fault::RomHard), Err(40)]);
    }

    #[test]
    fn reactions_are_ordered_by_the_authority_they_leave_the_motor() {
        assert!(Reaction::Hold < Reaction::Transparent);
        assert!(Reaction::Transparent < Reaction::Ramp);
        assert!(Reaction::Ramp < Reaction::Cut);
        let cats: Vec<_> = [Reaction::Cut, Reaction::Ramp, Reaction::Hold, Reaction::Transparent]
            .iter()
            .map(|r| r.stop_category())
            .collect();
        assert_eq!(cats, [Some(0), Some(1), Some(2), None]);
    }
}
