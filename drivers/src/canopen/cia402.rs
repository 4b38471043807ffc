//! CiA 402 (drives): the power state machine as the statusword (0x6041) shows it, the
//! controlword (0x6040) commands, and [`Sequencer`], the master side that walks a drive to
//! Operation enabled or back to disabled.
//!
//! Safety rules of the sequencer: it never issues a fault reset by itself (only after
//! [`Sequencer::request_fault_reset`], and then as one rising edge of bit 7), and it never
//! commands Enable operation unless the target is [`Target::Enabled`].

/// Statusword bit 0: ready to switch on.
pub const SW_READY_TO_SWITCH_ON: u16 = 0x0001;
/// Statusword bit 1: switched on.
pub const SW_SWITCHED_ON: u16 = 0x0002;
/// Statusword bit 2: operation enabled.
pub const SW_OPERATION_ENABLED: u16 = 0x0004;
/// Statusword bit 3: fault.
pub const SW_FAULT: u16 = 0x0008;
/// Statusword bit 4: voltage enabled.
pub const SW_VOLTAGE_ENABLED: u16 = 0x0010;
/// Statusword bit 5: quick stop (active low: 0 = quick stop in progress).
pub const SW_QUICK_STOP: u16 = 0x0020;
/// Statusword bit 6: switch on disabled.
pub const SW_SWITCH_ON_DISABLED: u16 = 0x0040;
/// Statusword bit 7: warning.
pub const SW_WARNING: u16 = 0x0080;
/// Statusword bit 9: remote (the controlword is obeyed).
pub const SW_REMOTE: u16 = 0x0200;
/// Statusword bit 10: target reached.
pub const SW_TARGET_REACHED: u16 = 0x0400;
/// Statusword bit 11: internal limit active.
pub const SW_INTERNAL_LIMIT: u16 = 0x0800;

/// Controlword: Shutdown (to Ready to switch on).
pub const CW_SHUTDOWN: u16 = 0x0006;
/// Controlword: Switch on (to Switched on); also Disable operation from Operation enabled.
pub const CW_SWITCH_ON: u16 = 0x0007;
/// Controlword: Disable operation (Operation enabled to Switched on), same bits as Switch on.
pub const CW_DISABLE_OPERATION: u16 = 0x0007;
/// Controlword: Enable operation (to Operation enabled).
pub const CW_ENABLE_OPERATION: u16 = 0x000F;
/// Controlword: Disable voltage (to Switch on disabled; the power stage is off).
pub const CW_DISABLE_VOLTAGE: u16 = 0x0000;
/// Controlword: Quick stop (Operation enabled to Quick stop active).
pub const CW_QUICK_STOP: u16 = 0x0002;
/// Controlword bit 7: fault reset, acting on its rising edge.
pub const CW_FAULT_RESET: u16 = 0x0080;

/// The CiA 402 power state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriveState {
    /// Not ready to switch on (initialising; moves on by itself).
    NotReadyToSwitchOn,
    /// Switch on disabled: the power stage is off.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on: power stage on, no torque.
    SwitchedOn,
    /// Operation enabled: the drive follows its target.
    OperationEnabled,
    /// Quick stop active.
    QuickStopActive,
    /// Fault reaction active.
    FaultReactionActive,
    /// Fault: the power stage is off until a fault reset.
    Fault,
    /// A statusword that matches none of the states.
    Unknown,
}

impl DriveState {
    /// The state a statusword shows (standard masks 0x4F / 0x6F).
    pub const fn from_statusword(sw: u16) -> Self {
        match sw & 0x4F {
            0x00 => return Self::NotReadyToSwitchOn,
            0x40 => return Self::SwitchOnDisabled,
            0x0F => return Self::FaultReactionActive,
            0x08 => return Self::Fault,
            _ => {}
        }
        match sw & 0x6F {
            0x21 => Self::ReadyToSwitchOn,
            0x23 => Self::SwitchedOn,
            0x27 => Self::OperationEnabled,
            0x07 => Self::QuickStopActive,
            _ => Self::Unknown,
        }
    }

    /// Whether the drive applies torque (follows its target) in this state.
    pub const fn is_enabled(self) -> bool {
        matches!(self, Self::OperationEnabled)
    }

    /// Whether this is Fault or Fault reaction active.
    pub const fn is_fault(self) -> bool {
        matches!(self, Self::Fault | Self::FaultReactionActive)
    }
}

/// A statusword with its bits named.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Statusword(pub u16);

impl Statusword {
    /// The power state.
    pub const fn state(self) -> DriveState {
        DriveState::from_statusword(self.0)
    }
    /// Bit 3, fault.
    pub const fn fault(self) -> bool {
        self.0 & SW_FAULT != 0
    }
    /// Bit 4, voltage enabled.
    pub const fn voltage_enabled(self) -> bool {
        self.0 & SW_VOLTAGE_ENABLED != 0
    }
    /// Bit 7, warning.
    pub const fn warning(self) -> bool {
        self.0 & SW_WARNING != 0
    }
    /// Bit 9, remote.
    pub const fn remote(self) -> bool {
        self.0 & SW_REMOTE != 0
    }
    /// Bit 10, target reached.
    pub const fn target_reached(self) -> bool {
        self.0 & SW_TARGET_REACHED != 0
    }
    /// Bit 11, internal limit active.
    pub const fn internal_limit(self) -> bool {
        self.0 & SW_INTERNAL_LIMIT != 0
    }
}

/// Where the master wants the drive to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// Power stage off (Switch on disabled).
    Disabled,
    /// Operation enabled.
    Enabled,
}

/// The master side of the CiA 402 state machine: once per cycle, given the drive's state
/// (from its latest statusword) and the target, [`Sequencer::next`] gives the controlword to
/// send.
///
/// - Target [`Target::Enabled`]: Switch on disabled → Shutdown, Ready to switch on → Switch on,
///   Switched on → Enable operation, Operation enabled → Enable operation (hold).
/// - Target [`Target::Disabled`]: Disable voltage from every state (the power stage goes off at
///   once and the joint is free; no deceleration ramp).
/// - Not ready to switch on, Quick stop active, Fault reaction active, Fault, unknown
///   statusword: Disable voltage, whatever the target (a quick stop is left through Switch on
///   disabled, never straight back to Operation enabled).
/// - Fault: a fault reset (bit 7) only after [`Sequencer::request_fault_reset`], as one rising
///   edge (0x0080 once, then Disable voltage again). A request is consumed by the next call:
///   it is dropped if the drive is not in Fault then, so a stale request can never reset a
///   later fault.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sequencer {
    last: u16,
    reset_requested: bool,
}

impl Sequencer {
    /// A sequencer whose last controlword was Disable voltage.
    pub const fn new() -> Self {
        Self { last: CW_DISABLE_VOLTAGE, reset_requested: false }
    }

    /// Ask for one fault reset at the next call of [`Sequencer::next`].
    pub fn request_fault_reset(&mut self) {
        self.reset_requested = true;
    }

    /// Whether a fault reset request is waiting.
    pub const fn fault_reset_pending(&self) -> bool {
        self.reset_requested
    }

    /// The controlword returned by the last [`Sequencer::next`].
    pub const fn last_controlword(&self) -> u16 {
        self.last
    }

    /// The controlword to send now.
    pub fn next(&mut self, state: DriveState, target: Target) -> u16 {
        let cw = if state == DriveState::Fault {
            if self.reset_requested && self.last & CW_FAULT_RESET == 0 {
                self.reset_requested = false;
                CW_FAULT_RESET
            } else {
                // No request, or bit 7 is still high from the previous cycle: bring it low
                // first so that the requested reset is a real rising edge next time.
                CW_DISABLE_VOLTAGE
            }
        } else {
            self.reset_requested = false;
            match (target, state) {
                (Target::Enabled, DriveState::SwitchOnDisabled) => CW_SHUTDOWN,
                (Target::Enabled, DriveState::ReadyToSwitchOn) => CW_SWITCH_ON,
                (Target::Enabled, DriveState::SwitchedOn | DriveState::OperationEnabled) => CW_ENABLE_OPERATION,
                _ => CW_DISABLE_VOLTAGE,
            }
        };
        self.last = cw;
        cw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn statuswords_decode() {
        let cases = [
            (0x0000, DriveState::NotReadyToSwitchOn),
            (0x0250, DriveState::SwitchOnDisabled),
            (0x0040, DriveState::SwitchOnDisabled),
            (0x0231, DriveState::ReadyToSwitchOn),
            (0x0233, DriveState::SwitchedOn),
            (0x0237, DriveState::OperationEnabled),
            (0x1637, DriveState::OperationEnabled),
            (0x0217, DriveState::QuickStopActive),
            (0x021F, DriveState::FaultReactionActive),
            (0x0218, DriveState::Fault),
            (0x0238, DriveState::Fault),
            (0x0001, DriveState::Unknown),
            (0x0061, DriveState::Unknown),
        ];
        for (sw, state) in cases {
            assert_eq!(DriveState::from_statusword(sw), state, "{sw:#06x}");
        }
        let sw = Statusword(0x0EB7);
        assert_eq!(sw.state(), DriveState::OperationEnabled);
        assert!(sw.warning() && sw.remote() && sw.target_reached() && sw.internal_limit());
        assert!(sw.voltage_enabled() && !sw.fault());
        assert!(DriveState::Fault.is_fault() && !DriveState::OperationEnabled.is_fault());
    }

    /// A CiA 402 drive: applies a controlword to a state (the device side).
    fn drive_step(state: DriveState, cw: u16, prev_cw: u16) -> DriveState {
        use DriveState::*;
        let reset_edge = cw & 0x80 != 0 && prev_cw & 0x80 == 0;
        match state {
            NotReadyToSwitchOn => SwitchOnDisabled,
            FaultReactionActive => Fault,
            Fault if reset_edge => SwitchOnDisabled,
            Fault => Fault,
            _ if cw & 0x80 != 0 => state,
            _ if cw & 0x02 == 0 => SwitchOnDisabled, // disable voltage
            _ if cw & 0x06 == 0x02 => match state {
                OperationEnabled => QuickStopActive,
                QuickStopActive => QuickStopActive,
                _ => SwitchOnDisabled,
            },
            QuickStopActive => {
                if cw & 0x0F == 0x0F {
                    OperationEnabled
                } else {
                    QuickStopActive
                }
            }
            _ => match cw & 0x0F {
                0x06 | 0x0E => ReadyToSwitchOn,
                0x07 if state == SwitchOnDisabled => SwitchOnDisabled,
                0x07 => SwitchedOn,
                0x0F if state == SwitchedOn || state == OperationEnabled => OperationEnabled,
                0x0F if state == ReadyToSwitchOn => OperationEnabled,
                _ => state,
            },
        }
    }

    #[test]
    fn enables_in_three_steps_and_disables_in_one() {
        let mut seq = Sequencer::new();
        let mut st = DriveState::SwitchOnDisabled;
        let mut sent = vec![];
        for _ in 0..3 {
            let cw = seq.next(st, Target::Enabled);
            sent.push(cw);
            st = drive_step(st, cw, 0);
        }
        assert_eq!(sent, vec![CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION]);
        assert_eq!(st, DriveState::OperationEnabled);
        assert_eq!(seq.next(st, Target::Enabled), CW_ENABLE_OPERATION);
        assert_eq!(seq.next(st, Target::Disabled), CW_DISABLE_VOLTAGE);
        assert_eq!(drive_step(st, CW_DISABLE_VOLTAGE, 0), DriveState::SwitchOnDisabled);
    }

    #[test]
    fn quick_stop_is_left_through_switch_on_disabled() {
        let mut seq = Sequencer::new();
        assert_eq!(seq.next(DriveState::QuickStopActive, Target::Enabled), CW_DISABLE_VOLTAGE);
        assert_eq!(seq.next(DriveState::NotReadyToSwitchOn, Target::Enabled), CW_DISABLE_VOLTAGE);
        assert_eq!(seq.next(DriveState::Unknown, Target::Enabled), CW_DISABLE_VOLTAGE);
        assert_eq!(seq.next(DriveState::FaultReactionActive, Target::Enabled), CW_DISABLE_VOLTAGE);
    }

    #[test]
    fn fault_reset_only_on_request_as_one_edge() {
        let mut seq = Sequencer::new();
        for _ in 0..10 {
            assert_eq!(seq.next(DriveState::Fault, Target::Enabled), CW_DISABLE_VOLTAGE);
        }
        seq.request_fault_reset();
        assert!(seq.fault_reset_pending());
        assert_eq!(seq.next(DriveState::Fault, Target::Enabled), CW_FAULT_RESET);
        assert!(!seq.fault_reset_pending());
        // the drive has not left Fault yet: bit 7 goes low again, no second reset
        assert_eq!(seq.next(DriveState::Fault, Target::Enabled), CW_DISABLE_VOLTAGE);
        assert_eq!(seq.next(DriveState::Fault, Target::Enabled), CW_DISABLE_VOLTAGE);
        // a request right after a reset waits one cycle for bit 7 to be low
        seq.request_fault_reset();
        assert_eq!(seq.next(DriveState::Fault, Target::Disabled), CW_FAULT_RESET);
        seq.request_fault_reset();
        assert_eq!(seq.next(DriveState::Fault, Target::Disabled), CW_DISABLE_VOLTAGE);
        assert_eq!(seq.next(DriveState::Fault, Target::Disabled), CW_FAULT_RESET);
        // a request while not in Fault is dropped, not kept for a later fault
        seq.request_fault_reset();
        assert_eq!(seq.next(DriveState::SwitchOnDisabled, Target::Disabled), CW_DISABLE_VOLTAGE);
        assert!(!seq.fault_reset_pending());
        assert_eq!(seq.next(DriveState::Fault, Target::Disabled), CW_DISABLE_VOLTAGE);
    }

    fn any_state() -> impl Strategy<Value = DriveState> {
        any::<u16>().prop_map(DriveState::from_statusword)
    }

    proptest! {
        #[test]
        fn statusword_decoding_is_total(sw in any::<u16>()) {
            let st = DriveState::from_statusword(sw);
            // only bits 0..=3, 5, 6 matter
            prop_assert_eq!(DriveState::from_statusword(sw & 0x6F), st);
        }

        #[test]
        fn never_resets_a_fault_by_itself(steps in proptest::collection::vec((any_state(), any::<bool>()), 0..64)) {
            let mut seq = Sequencer::new();
            for (st, en) in steps {
                let cw = seq.next(st, if en { Target::Enabled } else { Target::Disabled });
                prop_assert_eq!(cw & CW_FAULT_RESET, 0);
            }
        }

        #[test]
        fn never_enables_unless_asked(steps in proptest::collection::vec((any_state(), any::<bool>()), 0..64)) {
            let mut seq = Sequencer::new();
            for (st, reset) in steps {
                if reset { seq.request_fault_reset(); }
                let cw = seq.next(st, Target::Disabled);
                prop_assert!(cw == CW_DISABLE_VOLTAGE || cw == CW_FAULT_RESET, "cw {:#06x}", cw);
            }
        }

        #[test]
        fn resets_are_single_edges_on_request_in_fault(
            steps in proptest::collection::vec((any_state(), any::<bool>(), any::<bool>()), 0..64)
        ) {
            let mut seq = Sequencer::new();
            let mut prev = seq.last_controlword();
            let mut requests = 0u32;
            let mut resets = 0u32;
            for (st, en, req) in steps {
                if req { seq.request_fault_reset(); requests += 1; }
                let cw = seq.next(st, if en { Target::Enabled } else { Target::Disabled });
                if cw & CW_FAULT_RESET != 0 {
                    resets += 1;
                    prop_assert_eq!(st, DriveState::Fault);
                    prop_assert_eq!(prev & CW_FAULT_RESET, 0, "not a rising edge");
                    prop_assert_eq!(cw, CW_FAULT_RESET);
                }
                if cw == CW_ENABLE_OPERATION {
                    prop_assert!(en && matches!(st, DriveState::SwitchedOn | DriveState::OperationEnabled));
                }
                prev = cw;
            }
            prop_assert!(resets <= requests);
        }

        #[test]
        fn reaches_operation_enabled_from_any_state_after_one_reset(start in any_state()) {
            let mut seq = Sequencer::new();
            let mut st = start;
            let mut prev = 0;
            seq.request_fault_reset();
            for _ in 0..8 {
                if st == DriveState::Unknown { st = DriveState::SwitchOnDisabled; }
                let cw = seq.next(st, Target::Enabled);
                if st == DriveState::Fault && cw == CW_DISABLE_VOLTAGE && !seq.fault_reset_pending() {
                    seq.request_fault_reset();
                }
                st = drive_step(st, cw, prev);
                prev = cw;
            }
            prop_assert_eq!(st, DriveState::OperationEnabled);
        }
    }
}
