//! The CiA 402 statusword decoding and the master-side `Sequencer`, driven by arbitrary
//! sequences of (statusword, target, fault-reset request).
//!
//! Checks the promises of `drivers/src/canopen/cia402.rs`: Enable operation only with target
//! Enabled and only from Switched on / Operation enabled; Disable voltage whenever the target
//! is Disabled or the drive is not in a state the enable sequence walks through; a fault reset
//! only in Fault, only after an explicit request that was not dropped, and only as a rising
//! edge of bit 7; a request is dropped by the first call in a state other than Fault.
#![no_main]

use arbitrary::{Arbitrary, Unstructured};
use exo_drivers::canopen::cia402::*;
use libfuzzer_sys::fuzz_target;

fn check_statusword(sw: u16) {
    let s = Statusword(sw);
    let state = s.state();
    assert_eq!(state, DriveState::from_statusword(sw));
    // Only the bits of the standard masks decide the state.
    assert_eq!(state, DriveState::from_statusword(sw & 0x6F));
    assert_eq!(state.is_fault(), matches!(state, DriveState::Fault | DriveState::FaultReactionActive));
    if state.is_fault() {
        assert!(s.fault(), "{sw:#06x}: a fault state without the fault bit");
    }
    if state.is_enabled() {
        assert_eq!(state, DriveState::OperationEnabled);
        let need = SW_READY_TO_SWITCH_ON | SW_SWITCHED_ON | SW_OPERATION_ENABLED | SW_QUICK_STOP;
        assert_eq!(sw & need, need, "{sw:#06x}: enabled without its bits");
        assert_eq!(sw & (SW_FAULT | SW_SWITCH_ON_DISABLED), 0, "{sw:#06x}: enabled with fault/disabled bits");
    }
    assert_eq!(s.fault(), sw & SW_FAULT != 0);
    assert_eq!(s.voltage_enabled(), sw & SW_VOLTAGE_ENABLED != 0);
    assert_eq!(s.warning(), sw & SW_WARNING != 0);
    assert_eq!(s.remote(), sw & SW_REMOTE != 0);
    assert_eq!(s.target_reached(), sw & SW_TARGET_REACHED != 0);
    assert_eq!(s.internal_limit(), sw & SW_INTERNAL_LIMIT != 0);
}

/// A statusword biased towards the ones a drive really shows.
fn statusword(u: &mut Unstructured<'_>) -> arbitrary::Result<u16> {
    const REAL: [u16; 9] = [0x0000, 0x0040, 0x0021, 0x0023, 0x0027, 0x0007, 0x000F, 0x0008, 0x0031];
    let raw = u16::arbitrary(u)?;
    Ok(if raw & 0x8000 != 0 { REAL[usize::from(raw as u8) % REAL.len()] | (raw & 0x0E90) } else { raw })
}

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    let mut seq = Sequencer::new();
    assert_eq!(seq.last_controlword(), CW_DISABLE_VOLTAGE);
    assert!(!seq.fault_reset_pending());
    // The request as the docs describe it: set by request_fault_reset, cleared by a reset
    // sent or by a call outside Fault.
    let mut requested = false;
    let mut last = CW_DISABLE_VOLTAGE;
    let _ = (|| -> arbitrary::Result<()> {
        while !u.is_empty() {
            let sw = statusword(&mut u)?;
            check_statusword(sw);
            let flags = u8::arbitrary(&mut u)?;
            let target = if flags & 1 != 0 { Target::Enabled } else { Target::Disabled };
            if flags & 2 != 0 {
                seq.request_fault_reset();
                requested = true;
            }
            assert_eq!(seq.fault_reset_pending(), requested);
            let state = Statusword(sw).state();
            let cw = seq.next(state, target);
            assert_eq!(seq.last_controlword(), cw);
            assert!(
                [CW_DISABLE_VOLTAGE, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_FAULT_RESET].contains(&cw),
                "controlword {cw:#06x} is none of the commands"
            );
            if cw == CW_ENABLE_OPERATION {
                assert_eq!(target, Target::Enabled, "Enable operation without the enable request");
                assert!(matches!(state, DriveState::SwitchedOn | DriveState::OperationEnabled), "from {state:?}");
            }
            if cw & CW_FAULT_RESET != 0 {
                assert_eq!(state, DriveState::Fault, "fault reset outside Fault");
                assert!(requested, "fault reset without a request");
                assert_eq!(last & CW_FAULT_RESET, 0, "fault reset bit high twice in a row: no rising edge");
                assert_eq!(cw, CW_FAULT_RESET);
                requested = false;
            }
            if target == Target::Disabled {
                assert!(cw == CW_DISABLE_VOLTAGE || cw == CW_FAULT_RESET, "{cw:#06x} with target Disabled");
            }
            match state {
                DriveState::NotReadyToSwitchOn
                | DriveState::QuickStopActive
                | DriveState::FaultReactionActive
                | DriveState::Unknown => assert_eq!(cw, CW_DISABLE_VOLTAGE, "in {state:?}"),
                DriveState::Fault => assert!(cw == CW_DISABLE_VOLTAGE || cw == CW_FAULT_RESET),
                DriveState::SwitchOnDisabled if target == Target::Enabled => assert_eq!(cw, CW_SHUTDOWN),
                DriveState::ReadyToSwitchOn if target == Target::Enabled => assert_eq!(cw, CW_SWITCH_ON),
                _ => {}
            }
            if state != DriveState::Fault {
                requested = false;
            }
            assert_eq!(seq.fault_reset_pending(), requested, "request state after a call in {state:?}");
            // A pending request with bit 7 low would be a reset at the next call in Fault; one
            // with bit 7 high waits a cycle for the edge. Either way it is only kept in Fault.
            if seq.fault_reset_pending() {
                assert_eq!(state, DriveState::Fault);
            }
            last = cw;
        }
        Ok(())
    })();
});
