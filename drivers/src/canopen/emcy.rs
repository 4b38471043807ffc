//! EMCY (CiA 301): 0x080 + node (node 1..=127; 0x080 itself is SYNC), 8 bytes: error code
//! (u16), error register (0x1001, u8), 5 manufacturer-specific bytes.

use super::{CanFrame, DecodeError, NodeId};

/// Base COB-ID of EMCY frames, plus the node id.
pub const EMCY_BASE: u32 = 0x080;

/// Error register (0x1001) bit: generic error (set whenever any error is present).
pub const ERR_REG_GENERIC: u8 = 0x01;
/// Error register bit: current.
pub const ERR_REG_CURRENT: u8 = 0x02;
/// Error register bit: voltage.
pub const ERR_REG_VOLTAGE: u8 = 0x04;
/// Error register bit: temperature.
pub const ERR_REG_TEMPERATURE: u8 = 0x08;
/// Error register bit: communication error (overrun, error state).
pub const ERR_REG_COMMUNICATION: u8 = 0x10;
/// Error register bit: device profile specific.
pub const ERR_REG_PROFILE: u8 = 0x20;
/// Error register bit: manufacturer specific.
pub const ERR_REG_MANUFACTURER: u8 = 0x80;

/// A decoded EMCY frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emcy {
    /// The node that sent it.
    pub node: NodeId,
    /// CiA 301 / device-profile error code; 0x0000 means "error reset or no error".
    pub error_code: u16,
    /// The node's error register 0x1001.
    pub error_register: u8,
    /// Manufacturer-specific bytes.
    pub manufacturer: [u8; 5],
}

impl Emcy {
    /// Whether this EMCY announces that the errors were cleared (error code 0x0000).
    pub const fn is_reset(&self) -> bool {
        self.error_code == 0
    }

    /// The frame (for emulators and tests).
    pub const fn encode(&self) -> CanFrame {
        let [c0, c1] = self.error_code.to_le_bytes();
        let m = self.manufacturer;
        CanFrame::from_array(self.node.cob_id(EMCY_BASE), [c0, c1, self.error_register, m[0], m[1], m[2], m[3], m[4]])
    }
}

/// Decodes an EMCY frame: id 0x081..=0x0FF, exactly 8 bytes.
pub fn decode_emcy(frame: &CanFrame) -> Result<Emcy, DecodeError> {
    let node = NodeId::from_cob_id(frame.id, EMCY_BASE).ok_or(DecodeError::UnexpectedId { id: frame.id })?;
    let d = frame.exact::<8>()?;
    Ok(Emcy {
        node,
        error_code: u16::from_le_bytes([d[0], d[1]]),
        error_register: d[2],
        manufacturer: [d[3], d[4], d[5], d[6], d[7]],
    })
}

/// A short description of an error code: the exact CiA 301 communication codes, else its
/// class (high byte, or high nibble).
pub const fn describe_error_code(code: u16) -> &'static str {
    match code {
        0x0000 => "error reset or no error",
        0x8110 => "CAN overrun (objects lost)",
        0x8120 => "CAN in error passive mode",
        0x8130 => "life guard error or heartbeat error",
        0x8140 => "recovered from bus off",
        0x8150 => "CAN-ID collision",
        0x8210 => "PDO not processed due to length error",
        0x8220 => "PDO length exceeded",
        0x8230 => "DAM MPDO not processed, destination object not available",
        0x8240 => "unexpected SYNC data length",
        0x8250 => "RPDO timeout",
        _ => match code >> 8 {
            0x10 => "generic error",
            0x20 => "current",
            0x21 => "current, device input side",
            0x22 => "current inside the device",
            0x23 => "current, device output side",
            0x30 => "voltage",
            0x31 => "mains voltage",
            0x32 => "voltage inside the device",
            0x33 => "output voltage",
            0x40 => "temperature",
            0x41 => "ambient temperature",
            0x42 => "device temperature",
            0x50 => "device hardware",
            0x60 => "device software",
            0x61 => "internal software",
            0x62 => "user software",
            0x63 => "data set",
            0x70 => "additional modules",
            0x80 => "monitoring",
            0x81 => "communication",
            0x82 => "protocol error",
            0x90 => "external error",
            0xF0 => "additional functions",
            0xFF => "device specific",
            _ => "unknown error code",
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::test_util::any_frame;
    use proptest::prelude::*;

    #[test]
    fn emcy_decodes() {
        let f = CanFrame::from_array(0x081, [0x10, 0x23, 0x03, 1, 2, 3, 4, 5]);
        let e = decode_emcy(&f).unwrap();
        assert_eq!(e.node.get(), 1);
        assert_eq!((e.error_code, e.error_register, e.manufacturer), (0x2310, 0x03, [1, 2, 3, 4, 5]));
        assert!(!e.is_reset());
        assert_eq!(e.encode(), f);
        assert_eq!(describe_error_code(e.error_code), "current, device output side");
        let reset = CanFrame::from_array(0x0FF, [0; 8]);
        let r = decode_emcy(&reset).unwrap();
        assert!(r.is_reset());
        assert_eq!(r.node.get(), 127);
    }

    #[test]
    fn sync_and_bad_frames_are_not_emcy() {
        assert_eq!(decode_emcy(&CanFrame::from_array(0x080, [0; 8])), Err(DecodeError::UnexpectedId { id: 0x080 }));
        assert_eq!(decode_emcy(&CanFrame::from_array(0x080, [])), Err(DecodeError::UnexpectedId { id: 0x080 }));
        assert_eq!(decode_emcy(&CanFrame::from_array(0x100, [0; 8])), Err(DecodeError::UnexpectedId { id: 0x100 }));
        assert_eq!(
            decode_emcy(&CanFrame::from_array(0x081, [0; 7])),
            Err(DecodeError::BadLength { expected: 8, got: 7 })
        );
    }

    #[test]
    fn error_codes_describe() {
        assert_eq!(describe_error_code(0x8130), "life guard error or heartbeat error");
        assert_eq!(describe_error_code(0x4210), "device temperature");
        assert_eq!(describe_error_code(0xFF01), "device specific");
        assert_eq!(describe_error_code(0x0101), "unknown error code");
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_frames_never_panics(f in any_frame()) {
            if let Ok(e) = decode_emcy(&f) {
                prop_assert_eq!(e.encode(), f);
                let _ = describe_error_code(e.error_code);
            }
        }
    }
}
