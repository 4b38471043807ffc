//! SocketCAN error frames (`linux/can/error.h`): the id carries [`CAN_ERR_FLAG`] and the error
//! classes, the 8 data bytes the details. [`decode_error_frame`] turns one into an
//! [`ErrorFrame`] summary with a [`ErrorSeverity`] for the rig's fault logic.

use super::{CanFrame, DecodeError, CAN_ERR_FLAG};

/// Mask of the error-class bits in an error frame's id.
pub const CAN_ERR_MASK: u32 = 0x1FFF_FFFF;

/// Error classes (bits of an error frame's id).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ErrorClass(pub u32);

impl ErrorClass {
    /// TX timeout (by netdevice driver).
    pub const TX_TIMEOUT: u32 = 0x001;
    /// Lost arbitration; data\[0\] is the bit.
    pub const LOST_ARBITRATION: u32 = 0x002;
    /// Controller problems; data\[1\] details.
    pub const CONTROLLER: u32 = 0x004;
    /// Protocol violations; data\[2\] type, data\[3\] location.
    pub const PROTOCOL: u32 = 0x008;
    /// Transceiver status; data\[4\].
    pub const TRANSCEIVER: u32 = 0x010;
    /// No ACK received on transmission (nobody else on the bus, or all nodes error-passive).
    pub const NO_ACK: u32 = 0x020;
    /// Bus-off.
    pub const BUS_OFF: u32 = 0x040;
    /// Bus error (may flood).
    pub const BUS_ERROR: u32 = 0x080;
    /// The controller was restarted.
    pub const RESTARTED: u32 = 0x100;
    /// TX / RX error counters in data\[6\] / data\[7\].
    pub const COUNTERS: u32 = 0x200;

    /// Whether all bits of `flag` are set.
    pub const fn contains(self, flag: u32) -> bool {
        self.0 & flag == flag
    }
}

/// Controller status (data\[1\] of a [`ErrorClass::CONTROLLER`] error frame).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ControllerStatus(pub u8);

impl ControllerStatus {
    /// RX buffer overflow.
    pub const RX_OVERFLOW: u8 = 0x01;
    /// TX buffer overflow.
    pub const TX_OVERFLOW: u8 = 0x02;
    /// RX error counter reached the warning level (96).
    pub const RX_WARNING: u8 = 0x04;
    /// TX error counter reached the warning level (96).
    pub const TX_WARNING: u8 = 0x08;
    /// RX error-passive (counter > 127).
    pub const RX_PASSIVE: u8 = 0x10;
    /// TX error-passive (counter > 127).
    pub const TX_PASSIVE: u8 = 0x20;
    /// Back to error-active.
    pub const ACTIVE: u8 = 0x40;

    /// Whether all bits of `flag` are set.
    pub const fn contains(self, flag: u8) -> bool {
        self.0 & flag == flag
    }

    /// RX or TX buffer overflow.
    pub const fn overflow(self) -> bool {
        self.0 & (Self::RX_OVERFLOW | Self::TX_OVERFLOW) != 0
    }

    /// RX or TX error warning.
    pub const fn warning(self) -> bool {
        self.0 & (Self::RX_WARNING | Self::TX_WARNING) != 0
    }

    /// RX or TX error-passive.
    pub const fn passive(self) -> bool {
        self.0 & (Self::RX_PASSIVE | Self::TX_PASSIVE) != 0
    }
}

/// Protocol violation details (data\[2\], data\[3\]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ProtocolError {
    /// Type bits: 0x01 bit, 0x02 form, 0x04 stuff, 0x08 dominant bit, 0x10 recessive bit,
    /// 0x20 overload, 0x40 active error announcement, 0x80 error on transmission.
    pub kind: u8,
    /// Location in the frame (`CAN_ERR_PROT_LOC_*`), 0 = unspecified.
    pub location: u8,
}

/// The controller's error counters (with [`ErrorClass::COUNTERS`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ErrorCounters {
    /// Transmit error counter.
    pub tx: u8,
    /// Receive error counter.
    pub rx: u8,
}

/// How bad an error frame is, for fault decisions (ordered).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ErrorSeverity {
    /// Nothing wrong now: lost arbitration, controller restarted, back to error-active.
    Info,
    /// Frames may be getting lost or the bus is degrading: TX timeout, no ACK, protocol or
    /// bus errors, overflow, error warning, transceiver problems.
    Warning,
    /// The controller is error-passive.
    ErrorPassive,
    /// The controller is bus-off: nothing is sent or received.
    BusOff,
}

/// A decoded SocketCAN error frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ErrorFrame {
    /// The classes set in the id.
    pub class: ErrorClass,
    /// With [`ErrorClass::LOST_ARBITRATION`]: the bit where arbitration was lost (0 =
    /// unspecified).
    pub lost_arbitration_bit: Option<u8>,
    /// With [`ErrorClass::CONTROLLER`]: the status bits (else empty).
    pub controller: ControllerStatus,
    /// With [`ErrorClass::PROTOCOL`]: type and location.
    pub protocol: Option<ProtocolError>,
    /// With [`ErrorClass::TRANSCEIVER`]: the status byte (`CAN_ERR_TRX_*`).
    pub transceiver: Option<u8>,
    /// With [`ErrorClass::COUNTERS`]: TX/RX error counters.
    pub counters: Option<ErrorCounters>,
}

impl ErrorFrame {
    /// Bus-off.
    pub const fn is_bus_off(&self) -> bool {
        self.class.contains(ErrorClass::BUS_OFF)
    }

    /// Error-passive (RX or TX).
    pub const fn is_error_passive(&self) -> bool {
        self.class.contains(ErrorClass::CONTROLLER) && self.controller.passive()
    }

    /// The controller recovered (restarted after bus-off, or back to error-active).
    pub const fn is_recovery(&self) -> bool {
        self.class.contains(ErrorClass::RESTARTED)
            || (self.class.contains(ErrorClass::CONTROLLER) && self.controller.contains(ControllerStatus::ACTIVE))
    }

    /// The worst thing this frame reports.
    pub const fn severity(&self) -> ErrorSeverity {
        if self.is_bus_off() {
            return ErrorSeverity::BusOff;
        }
        if self.is_error_passive() {
            return ErrorSeverity::ErrorPassive;
        }
        let warn_classes = ErrorClass::TX_TIMEOUT
            | ErrorClass::PROTOCOL
            | ErrorClass::TRANSCEIVER
            | ErrorClass::NO_ACK
            | ErrorClass::BUS_ERROR;
        let ctrl_warn =
            self.class.contains(ErrorClass::CONTROLLER) && (self.controller.warning() || self.controller.overflow());
        if self.class.0 & warn_classes != 0 || ctrl_warn {
            return ErrorSeverity::Warning;
        }
        ErrorSeverity::Info
    }
}

/// Decodes a SocketCAN error frame (id with [`CAN_ERR_FLAG`], 8 data bytes). Detail fields
/// are only filled for the classes that define them.
pub fn decode_error_frame(frame: &CanFrame) -> Result<ErrorFrame, DecodeError> {
    if frame.id & CAN_ERR_FLAG == 0 {
        return Err(DecodeError::NotAnErrorFrame);
    }
    let d = frame.exact::<8>()?;
    let class = ErrorClass(frame.id & CAN_ERR_MASK);
    Ok(ErrorFrame {
        class,
        lost_arbitration_bit: class.contains(ErrorClass::LOST_ARBITRATION).then_some(d[0]),
        controller: if class.contains(ErrorClass::CONTROLLER) { ControllerStatus(d[1]) } else { ControllerStatus(0) },
        protocol: class.contains(ErrorClass::PROTOCOL).then_some(ProtocolError { kind: d[2], location: d[3] }),
        transceiver: class.contains(ErrorClass::TRANSCEIVER).then_some(d[4]),
        counters: class.contains(ErrorClass::COUNTERS).then_some(ErrorCounters { tx: d[6], rx: d[7] }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::test_util::any_frame;
    use proptest::prelude::*;

    fn err(class: u32, data: [u8; 8]) -> CanFrame {
        CanFrame::from_array(CAN_ERR_FLAG | class, data)
    }

    #[test]
    fn bus_off() {
        let e = decode_error_frame(&err(ErrorClass::BUS_OFF, [0; 8])).unwrap();
        assert!(e.is_bus_off());
        assert_eq!(e.severity(), ErrorSeverity::BusOff);
        assert_eq!(e.class.0, 0x40);
    }

    #[test]
    fn controller_problems() {
        let passive = err(ErrorClass::CONTROLLER, [0, ControllerStatus::TX_PASSIVE, 0, 0, 0, 0, 0, 0]);
        let e = decode_error_frame(&passive).unwrap();
        assert!(e.is_error_passive());
        assert_eq!(e.severity(), ErrorSeverity::ErrorPassive);
        let warn = err(ErrorClass::CONTROLLER, [0, ControllerStatus::RX_WARNING, 0, 0, 0, 0, 0, 0]);
        let e = decode_error_frame(&warn).unwrap();
        assert!(e.controller.warning() && !e.is_error_passive());
        assert_eq!(e.severity(), ErrorSeverity::Warning);
        let ovf = err(ErrorClass::CONTROLLER, [0, ControllerStatus::RX_OVERFLOW, 0, 0, 0, 0, 0, 0]);
        assert_eq!(decode_error_frame(&ovf).unwrap().severity(), ErrorSeverity::Warning);
        let active = err(ErrorClass::CONTROLLER, [0, ControllerStatus::ACTIVE, 0, 0, 0, 0, 0, 0]);
        let e = decode_error_frame(&active).unwrap();
        assert!(e.is_recovery());
        assert_eq!(e.severity(), ErrorSeverity::Info);
        // data[1] without the controller class means nothing
        let e = decode_error_frame(&err(ErrorClass::NO_ACK, [0, 0x30, 0, 0, 0, 0, 0, 0])).unwrap();
        assert_eq!(e.controller, ControllerStatus(0));
        assert!(!e.is_error_passive());
        assert_eq!(e.severity(), ErrorSeverity::Warning);
    }

    #[test]
    fn details_per_class() {
        let all = ErrorClass::LOST_ARBITRATION
            | ErrorClass::PROTOCOL
            | ErrorClass::TRANSCEIVER
            | ErrorClass::COUNTERS
            | ErrorClass::CONTROLLER;
        let e = decode_error_frame(&err(all, [7, 0x10, 0x04, 0x0A, 0x05, 0xEE, 130, 3])).unwrap();
        assert_eq!(e.lost_arbitration_bit, Some(7));
        assert_eq!(e.protocol, Some(ProtocolError { kind: 0x04, location: 0x0A }));
        assert_eq!(e.transceiver, Some(0x05));
        assert_eq!(e.counters, Some(ErrorCounters { tx: 130, rx: 3 }));
        assert_eq!(e.severity(), ErrorSeverity::ErrorPassive);
        let e = decode_error_frame(&err(0, [9; 8])).unwrap();
        assert_eq!(e, ErrorFrame::default());
        assert_eq!(e.severity(), ErrorSeverity::Info);
        for (class, sev) in [
            (ErrorClass::TX_TIMEOUT, ErrorSeverity::Warning),
            (ErrorClass::LOST_ARBITRATION, ErrorSeverity::Info),
            (ErrorClass::PROTOCOL, ErrorSeverity::Warning),
            (ErrorClass::TRANSCEIVER, ErrorSeverity::Warning),
            (ErrorClass::NO_ACK, ErrorSeverity::Warning),
            (ErrorClass::BUS_ERROR, ErrorSeverity::Warning),
            (ErrorClass::RESTARTED, ErrorSeverity::Info),
            (ErrorClass::BUS_OFF | ErrorClass::RESTARTED, ErrorSeverity::BusOff),
        ] {
            assert_eq!(decode_error_frame(&err(class, [0; 8])).unwrap().severity(), sev, "{class:#x}");
        }
        assert!(decode_error_frame(&err(ErrorClass::RESTARTED, [0; 8])).unwrap().is_recovery());
    }

    #[test]
    fn rejects_non_error_frames() {
        assert_eq!(decode_error_frame(&CanFrame::from_array(0x040, [0; 8])), Err(DecodeError::NotAnErrorFrame));
        assert_eq!(
            decode_error_frame(&CanFrame::from_array(CAN_ERR_FLAG | 0x40, [0; 4])),
            Err(DecodeError::BadLength { expected: 8, got: 4 })
        );
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_frames_never_panics(f in any_frame()) {
            if let Ok(e) = decode_error_frame(&f) {
                prop_assert!(f.is_error_frame());
                prop_assert_eq!(e.class.0, f.id & CAN_ERR_MASK);
                prop_assert_eq!(e.is_bus_off(), e.severity() == ErrorSeverity::BusOff);
            }
        }
    }
}
