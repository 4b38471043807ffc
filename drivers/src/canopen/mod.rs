//! A pure CANopen codec for exod's rig: frames in, typed values out, and back.
//!
//! No I/O, no allocation, no panics on any input: every decoder takes a [`CanFrame`] with
//! arbitrary contents and returns a typed [`DecodeError`] for anything it does not accept. The
//! SocketCAN layer that converts to and from the kernel's `struct can_frame` comes later and
//! lives elsewhere; this module only knows [`CanFrame`].
//!
//! - [`nmt`]: NMT commands, SYNC, heartbeat / boot-up.
//! - [`sdo`]: expedited SDO client frames, abort codes, and a one-transfer state machine.
//! - [`pdo`]: the SDO write sequence that (re)configures a PDO, and exod's PDO wire contract.
//! - [`emcy`]: EMCY frames.
//! - [`cia402`]: CiA 402 statusword states, controlword commands, and the enable sequencer.
//! - [`units`]: SI joint-side quantities to and from wire units.
//! - [`error_frame`]: SocketCAN error frames (bus-off, error-passive, ...).
//!
//! Conventions: ids are 11-bit CANopen COB-IDs. A frame with any of the SocketCAN flag bits
//! ([`CAN_EFF_FLAG`], [`CAN_RTR_FLAG`], [`CAN_ERR_FLAG`]) set never matches a CANopen COB-ID
//! (error frames go to [`error_frame`]). Multi-byte values are little-endian (CiA 301).

pub mod cia402;
pub mod emcy;
pub mod error_frame;
pub mod nmt;
pub mod pdo;
pub mod sdo;
pub mod units;

/// SocketCAN: the id is a 29-bit extended id (never used by CANopen here).
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// SocketCAN: remote transmission request.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// SocketCAN: error frame; the rest of the id holds the error classes.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Mask of an 11-bit standard id.
pub const CAN_SFF_MASK: u32 = 0x0000_07FF;

/// One classic CAN frame as this codec sees it.
///
/// `id` is the 11-bit standard id, or [`CAN_ERR_FLAG`] plus error classes for an error frame
/// (the SocketCAN flag bits are kept as they are). `len` is the data length 0..=8; a larger
/// `len` is invalid and every decoder rejects it. Bytes of `data` beyond `len` are ignored by
/// decoders, by `==` and by `Hash`, and zero in every frame this codec builds.
#[derive(Clone, Copy, Debug, Default)]
pub struct CanFrame {
    /// 11-bit standard id, or [`CAN_ERR_FLAG`] | error classes.
    pub id: u32,
    /// Number of valid bytes in `data`, 0..=8.
    pub len: u8,
    /// Payload; only `data[..len]` is meaningful.
    pub data: [u8; 8],
}

impl CanFrame {
    /// A frame with `id` and `payload`, or `None` if the payload is longer than 8 bytes.
    pub fn new(id: u32, payload: &[u8]) -> Option<Self> {
        if payload.len() > 8 {
            return None;
        }
        let mut data = [0u8; 8];
        data[..payload.len()].copy_from_slice(payload);
        Some(Self { id, len: payload.len() as u8, data })
    }

    /// A frame with a fixed-size payload (at most 8 bytes, checked at compile time).
    pub const fn from_array<const N: usize>(id: u32, payload: [u8; N]) -> Self {
        const { assert!(N <= 8, "a CAN frame carries at most 8 bytes") };
        let mut data = [0u8; 8];
        let mut i = 0;
        while i < N {
            data[i] = payload[i];
            i += 1;
        }
        Self { id, len: N as u8, data }
    }

    /// The valid bytes, `data[..len]` (all 8 if `len` is out of range; decoders check
    /// [`CanFrame::len`] first).
    pub fn payload(&self) -> &[u8] {
        let n = usize::from(self.len).min(8);
        &self.data[..n]
    }

    /// Whether this is a SocketCAN error frame.
    pub const fn is_error_frame(&self) -> bool {
        self.id & CAN_ERR_FLAG != 0
    }

    /// Whether any SocketCAN flag bit (extended, RTR, error) is set.
    pub const fn has_flags(&self) -> bool {
        self.id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG) != 0
    }

    /// The payload as exactly `N` bytes, if `len == N`.
    pub(crate) fn exact<const N: usize>(&self) -> Result<[u8; N], DecodeError> {
        if usize::from(self.len) != N {
            return Err(DecodeError::BadLength { expected: N as u8, got: self.len });
        }
        let mut out = [0u8; N];
        out.copy_from_slice(&self.data[..N]);
        Ok(out)
    }
}

impl PartialEq for CanFrame {
    fn eq(&self, other: &Self) -> bool {
        self.id == other.id && self.len == other.len && self.payload() == other.payload()
    }
}

impl Eq for CanFrame {}

impl core::hash::Hash for CanFrame {
    fn hash<H: core::hash::Hasher>(&self, state: &mut H) {
        self.id.hash(state);
        self.len.hash(state);
        self.payload().hash(state);
    }
}

/// A CANopen node id, 1..=127.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

impl NodeId {
    /// `Some` for 1..=127, `None` otherwise (0 is the NMT broadcast address, not a node).
    pub const fn new(id: u8) -> Option<Self> {
        if id >= 1 && id <= 127 {
            Some(Self(id))
        } else {
            None
        }
    }

    /// The raw id, 1..=127.
    pub const fn get(self) -> u8 {
        self.0
    }

    /// The node id in the low 7 bits of `cob_id` if `cob_id` is `base + node` for a node
    /// 1..=127 (flags set: `None`).
    pub const fn from_cob_id(cob_id: u32, base: u32) -> Option<Self> {
        if cob_id & !CAN_SFF_MASK != 0 || cob_id <= base || cob_id > base + 127 {
            return None;
        }
        Some(Self((cob_id - base) as u8))
    }

    /// `base + node`.
    pub const fn cob_id(self, base: u32) -> u32 {
        base + self.0 as u32
    }
}

/// Why a frame was not accepted by a decoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The frame's id is not one this decoder handles (wrong COB-ID, or flag bits set).
    #[error("unexpected CAN id {id:#x}")]
    UnexpectedId {
        /// The id of the frame.
        id: u32,
    },
    /// The frame has the wrong data length for this kind of frame.
    #[error("bad data length {got} (expected {expected})")]
    BadLength {
        /// The length this frame kind has.
        expected: u8,
        /// The frame's `len`.
        got: u8,
    },
    /// An NMT frame carried a command specifier that is not an NMT command.
    #[error("unknown NMT command {0:#04x}")]
    UnknownNmtCommand(u8),
    /// A node id outside 1..=127 where a node id is required.
    #[error("invalid node id {0}")]
    InvalidNodeId(u8),
    /// A heartbeat carried a state byte that is not an NMT state.
    #[error("unknown NMT state {0:#04x}")]
    UnknownNmtState(u8),
    /// An SDO response with a command specifier this client does not understand.
    #[error("unsupported SDO command byte {0:#04x}")]
    UnsupportedSdoCommand(u8),
    /// Not a SocketCAN error frame (the error flag is clear).
    #[error("not an error frame")]
    NotAnErrorFrame,
}

/// What a COB-ID is in CANopen's predefined connection set (CiA 301).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CobKind {
    /// 0x000: NMT command.
    Nmt,
    /// 0x080: SYNC.
    Sync,
    /// 0x081..=0x0FF: EMCY of a node.
    Emcy(NodeId),
    /// 0x100: TIME.
    Time,
    /// TPDO1..4 of a node (0x180 / 0x280 / 0x380 / 0x480 + node).
    Tpdo {
        /// PDO number, 1..=4.
        number: u8,
        /// The producing node.
        node: NodeId,
    },
    /// RPDO1..4 of a node (0x200 / 0x300 / 0x400 / 0x500 + node).
    Rpdo {
        /// PDO number, 1..=4.
        number: u8,
        /// The consuming node.
        node: NodeId,
    },
    /// 0x580 + node: SDO server to client (responses).
    SdoResponse(NodeId),
    /// 0x600 + node: SDO client to server (requests).
    SdoRequest(NodeId),
    /// 0x700 + node: heartbeat / boot-up / node guarding.
    Heartbeat(NodeId),
    /// A SocketCAN error frame.
    Error,
    /// Anything else: extended or RTR frames, unassigned ids.
    Other,
}

/// Classifies a frame id by the predefined connection set. Never panics.
pub const fn classify(id: u32) -> CobKind {
    if id & CAN_ERR_FLAG != 0 {
        return CobKind::Error;
    }
    if id & !CAN_SFF_MASK != 0 {
        return CobKind::Other;
    }
    match id {
        0x000 => return CobKind::Nmt,
        0x080 => return CobKind::Sync,
        0x100 => return CobKind::Time,
        _ => {}
    }
    let function = id & 0x780;
    let node = match NodeId::new((id & 0x7F) as u8) {
        Some(n) => n,
        None => return CobKind::Other,
    };
    match function {
        0x080 => CobKind::Emcy(node),
        0x180 => CobKind::Tpdo { number: 1, node },
        0x200 => CobKind::Rpdo { number: 1, node },
        0x280 => CobKind::Tpdo { number: 2, node },
        0x300 => CobKind::Rpdo { number: 2, node },
        0x380 => CobKind::Tpdo { number: 3, node },
        0x400 => CobKind::Rpdo { number: 3, node },
        0x480 => CobKind::Tpdo { number: 4, node },
        0x500 => CobKind::Rpdo { number: 4, node },
        0x580 => CobKind::SdoResponse(node),
        0x600 => CobKind::SdoRequest(node),
        0x700 => CobKind::Heartbeat(node),
        _ => CobKind::Other,
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::CanFrame;
    use proptest::prelude::*;

    /// Any frame at all, including invalid lengths and flag bits, biased towards CANopen ids.
    pub fn any_frame() -> impl Strategy<Value = CanFrame> {
        let id = prop_oneof![
            any::<u32>(),
            0u32..0x800,
            (0u32..0x800).prop_map(|i| i | super::CAN_ERR_FLAG),
            (0u32..0x800).prop_map(|i| i | super::CAN_RTR_FLAG),
        ];
        let len = prop_oneof![0u8..=8, any::<u8>()];
        (id, len, any::<[u8; 8]>()).prop_map(|(id, len, data)| CanFrame { id, len, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn frame_constructors() {
        let f = CanFrame::new(0x123, &[1, 2, 3]).unwrap();
        assert_eq!(f, CanFrame { id: 0x123, len: 3, data: [1, 2, 3, 0, 0, 0, 0, 0] });
        assert_eq!(f.payload(), &[1, 2, 3]);
        assert_eq!(CanFrame::from_array(0x123, [1, 2, 3]), f);
        assert!(CanFrame::new(0x123, &[0; 9]).is_none());
        assert_eq!(CanFrame::new(0x1, &[]).unwrap().payload(), &[] as &[u8]);
        let bad = CanFrame { id: 0, len: 200, data: [7; 8] };
        assert_eq!(bad.payload().len(), 8);
        assert_eq!(bad.exact::<8>(), Err(DecodeError::BadLength { expected: 8, got: 200 }));
    }

    #[test]
    fn node_ids() {
        assert!(NodeId::new(0).is_none());
        assert!(NodeId::new(128).is_none());
        assert_eq!(NodeId::new(127).unwrap().get(), 127);
        let n = NodeId::new(5).unwrap();
        assert_eq!(n.cob_id(0x580), 0x585);
        assert_eq!(NodeId::from_cob_id(0x585, 0x580), Some(n));
        assert_eq!(NodeId::from_cob_id(0x580, 0x580), None);
        assert_eq!(NodeId::from_cob_id(0x600, 0x580), None);
        assert_eq!(NodeId::from_cob_id(0x585 | CAN_RTR_FLAG, 0x580), None);
    }

    #[test]
    fn classify_predefined_connection_set() {
        let n1 = NodeId::new(1).unwrap();
        let n2 = NodeId::new(2).unwrap();
        assert_eq!(classify(0x000), CobKind::Nmt);
        assert_eq!(classify(0x080), CobKind::Sync);
        assert_eq!(classify(0x081), CobKind::Emcy(n1));
        assert_eq!(classify(0x100), CobKind::Time);
        assert_eq!(classify(0x181), CobKind::Tpdo { number: 1, node: n1 });
        assert_eq!(classify(0x182), CobKind::Tpdo { number: 1, node: n2 });
        assert_eq!(classify(0x201), CobKind::Rpdo { number: 1, node: n1 });
        assert_eq!(classify(0x281), CobKind::Tpdo { number: 2, node: n1 });
        assert_eq!(classify(0x581), CobKind::SdoResponse(n1));
        assert_eq!(classify(0x601), CobKind::SdoRequest(n1));
        assert_eq!(classify(0x701), CobKind::Heartbeat(n1));
        assert_eq!(classify(0x700), CobKind::Other);
        assert_eq!(classify(0x180), CobKind::Other);
        assert_eq!(classify(0x181 | CAN_RTR_FLAG), CobKind::Other);
        assert_eq!(classify(0x181 | CAN_EFF_FLAG), CobKind::Other);
        assert_eq!(classify(CAN_ERR_FLAG | 0x40), CobKind::Error);
    }

    proptest! {
        #[test]
        fn classify_never_panics_and_roundtrips(id in any::<u32>()) {
            match classify(id) {
                CobKind::Tpdo { number, node } => {
                    prop_assert!((1..=4).contains(&number));
                    prop_assert_eq!(id & 0x7F, u32::from(node.get()));
                }
                CobKind::Heartbeat(node) => prop_assert_eq!(node.cob_id(0x700), id),
                CobKind::SdoResponse(node) => prop_assert_eq!(node.cob_id(0x580), id),
                _ => {}
            }
        }

        #[test]
        fn new_frame_payload_roundtrip(id in any::<u32>(), bytes in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::new(id, &bytes).unwrap();
            prop_assert_eq!(f.payload(), &bytes[..]);
        }
    }
}
