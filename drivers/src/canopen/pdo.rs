//! PDOs: the SDO write sequence that (re)configures one PDO the CiA 301 way, and exod's PDO
//! wire contract with the drive and the joint encoder.
//!
//! # The wire contract
//!
//! | node | PDO | COB-ID | content (little-endian) | length |
//! | --- | --- | --- | --- | --- |
//! | drive, CiA 402 (node 1) | RPDO1 | 0x200 + n | controlword 0x6040 (u16), target torque 0x6071 (i16, ‰ of rated torque 0x6076) | 4 |
//! | drive | TPDO1, every SYNC | 0x180 + n | statusword 0x6041 (u16), position actual 0x6064 (i32, increments) | 6 |
//! | drive | TPDO2, every SYNC | 0x280 + n | velocity actual 0x606C (i32), torque actual 0x6077 (i16, ‰) | 6 |
//! | joint encoder, CiA 406 (node 2) | TPDO1, every SYNC | 0x180 + n | position value 0x6004 (u32, counts) | 4 |
//!
//! A frame of the right COB-ID and the wrong length is rejected with
//! [`DecodeError::BadLength`]; nothing is read past a frame's length.

use super::sdo::{SdoSize, SdoWrite};
use super::{CanFrame, DecodeError, NodeId, CAN_SFF_MASK};

/// The drive's node id in exod's default configuration.
pub const DRIVE_NODE: NodeId = match NodeId::new(1) {
    Some(n) => n,
    None => unreachable!(),
};
/// The joint encoder's node id in exod's default configuration.
pub const ENCODER_NODE: NodeId = match NodeId::new(2) {
    Some(n) => n,
    None => unreachable!(),
};

/// COB-ID bit 31: the PDO does not exist / is disabled.
pub const COB_ID_INVALID: u32 = 0x8000_0000;
/// COB-ID bit 30: no RTR allowed on this PDO.
pub const COB_ID_NO_RTR: u32 = 0x4000_0000;

/// Transmission type: synchronous, every SYNC (TPDO: sample and send on each SYNC).
pub const TRANSMISSION_SYNC_EVERY: u8 = 1;
/// Transmission type: event-driven, manufacturer specific (RPDO: act on reception).
pub const TRANSMISSION_EVENT_MANUFACTURER: u8 = 254;
/// Transmission type: event-driven, device profile specific (RPDO: act on reception).
pub const TRANSMISSION_EVENT_PROFILE: u8 = 255;

/// Which direction a PDO goes, seen from the node.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PdoKind {
    /// Receive PDO: the node consumes it (communication 0x1400 + k, mapping 0x1600 + k).
    Rpdo,
    /// Transmit PDO: the node produces it (communication 0x1800 + k, mapping 0x1A00 + k).
    Tpdo,
}

impl PdoKind {
    /// Index of PDO `number`'s communication parameter record (1-based number).
    pub const fn communication_index(self, number: u16) -> u16 {
        let base = match self {
            Self::Rpdo => 0x1400,
            Self::Tpdo => 0x1800,
        };
        base + number.saturating_sub(1)
    }

    /// Index of PDO `number`'s mapping parameter record (1-based number).
    pub const fn mapping_index(self, number: u16) -> u16 {
        let base = match self {
            Self::Rpdo => 0x1600,
            Self::Tpdo => 0x1A00,
        };
        base + number.saturating_sub(1)
    }
}

/// One mapped object: `index`:`subindex`, `bits` long.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoMapping {
    /// Object index.
    pub index: u16,
    /// Sub-index.
    pub subindex: u8,
    /// Length in bits (8, 16, 32 for the objects here).
    pub bits: u8,
}

impl PdoMapping {
    /// A mapping entry.
    pub const fn new(index: u16, subindex: u8, bits: u8) -> Self {
        Self { index, subindex, bits }
    }

    /// The mapping entry's value as written to 0x1600/0x1A00 sub 1..:
    /// `index << 16 | subindex << 8 | bits`.
    pub const fn entry(self) -> u32 {
        (self.index as u32) << 16 | (self.subindex as u32) << 8 | self.bits as u32
    }

    /// The mapping for an entry value.
    pub const fn from_entry(entry: u32) -> Self {
        Self { index: (entry >> 16) as u16, subindex: (entry >> 8) as u8, bits: entry as u8 }
    }
}

/// How one PDO is to be configured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoConfig<'a> {
    /// RPDO or TPDO.
    pub kind: PdoKind,
    /// PDO number, 1..=512 (RPDO1 is 1, at 0x1400 / 0x1600).
    pub number: u16,
    /// 11-bit COB-ID.
    pub cob_id: u32,
    /// Transmission type (sub 2 of the communication record).
    pub transmission_type: u8,
    /// Set bit 30 (no RTR) in the COB-ID written: what most devices expect for TPDOs.
    pub no_rtr: bool,
    /// The mapped objects, in frame order: at most 8 entries, at most 64 bits in all.
    pub mapping: &'a [PdoMapping],
}

/// Why a [`PdoConfig`] cannot be turned into a write sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PdoConfigError {
    /// The PDO number is outside 1..=512.
    #[error("PDO number {0} outside 1..=512")]
    BadNumber(u16),
    /// The COB-ID is 0 or not an 11-bit id.
    #[error("COB-ID {0:#x} is not an 11-bit id")]
    BadCobId(u32),
    /// More than 8 mapping entries.
    #[error("{0} mapping entries (at most 8)")]
    TooManyEntries(usize),
    /// The mapped objects do not fit in 8 bytes.
    #[error("{0} mapped bits (at most 64)")]
    TooManyBits(u32),
    /// A mapping entry of length 0.
    #[error("mapping entry {0} has length 0")]
    EmptyEntry(usize),
}

/// The most SDO writes one PDO configuration takes: 5 + 8 mapping entries.
pub const MAX_PDO_WRITES: usize = 13;

/// The SDO writes that configure one PDO, in order; iterate it or take [`PdoWrites::as_slice`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoWrites {
    writes: [SdoWrite; MAX_PDO_WRITES],
    len: usize,
}

impl PdoWrites {
    /// The writes, in the order they must be done.
    pub fn as_slice(&self) -> &[SdoWrite] {
        &self.writes[..self.len.min(MAX_PDO_WRITES)]
    }

    /// Iterates the writes in order.
    pub fn iter(&self) -> core::slice::Iter<'_, SdoWrite> {
        self.as_slice().iter()
    }

    fn push(&mut self, w: SdoWrite) {
        if let Some(slot) = self.writes.get_mut(self.len) {
            *slot = w;
            self.len += 1;
        }
    }
}

impl<'a> IntoIterator for &'a PdoWrites {
    type Item = &'a SdoWrite;
    type IntoIter = core::slice::Iter<'a, SdoWrite>;
    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// The standard sequence for (re)configuring a PDO (CiA 301 §7.5.2.35 ff.):
///
/// 1. communication sub 1 = COB-ID | bit 31: disable the PDO;
/// 2. communication sub 2 = transmission type;
/// 3. mapping sub 0 = 0: disable the mapping;
/// 4. mapping sub 1..=n = `index << 16 | subindex << 8 | bits`;
/// 5. mapping sub 0 = n;
/// 6. communication sub 1 = COB-ID (bit 31 clear): enable the PDO.
///
/// Write them in order (in Pre-operational), stopping at the first abort.
pub fn configure(cfg: &PdoConfig<'_>) -> Result<PdoWrites, PdoConfigError> {
    if !(1..=512).contains(&cfg.number) {
        return Err(PdoConfigError::BadNumber(cfg.number));
    }
    if cfg.cob_id == 0 || cfg.cob_id & !CAN_SFF_MASK != 0 {
        return Err(PdoConfigError::BadCobId(cfg.cob_id));
    }
    if cfg.mapping.len() > 8 {
        return Err(PdoConfigError::TooManyEntries(cfg.mapping.len()));
    }
    let mut bits = 0u32;
    for (i, m) in cfg.mapping.iter().enumerate() {
        if m.bits == 0 {
            return Err(PdoConfigError::EmptyEntry(i));
        }
        bits += u32::from(m.bits);
    }
    if bits > 64 {
        return Err(PdoConfigError::TooManyBits(bits));
    }
    let comm = cfg.kind.communication_index(cfg.number);
    let map = cfg.kind.mapping_index(cfg.number);
    let cob = cfg.cob_id | if cfg.no_rtr { COB_ID_NO_RTR } else { 0 };
    let mut w = PdoWrites { writes: [SdoWrite::u8(0, 0, 0); MAX_PDO_WRITES], len: 0 };
    w.push(SdoWrite::u32(comm, 1, cob | COB_ID_INVALID));
    w.push(SdoWrite::u8(comm, 2, cfg.transmission_type));
    w.push(SdoWrite::u8(map, 0, 0));
    for (i, m) in cfg.mapping.iter().enumerate() {
        w.push(SdoWrite { index: map, subindex: i as u8 + 1, value: m.entry(), size: SdoSize::Four });
    }
    w.push(SdoWrite::u8(map, 0, cfg.mapping.len() as u8));
    w.push(SdoWrite::u32(comm, 1, cob));
    Ok(w)
}

/// Drive RPDO1 mapping: controlword 0x6040, target torque 0x6071.
pub const DRIVE_RPDO1_MAPPING: [PdoMapping; 2] = [PdoMapping::new(0x6040, 0, 16), PdoMapping::new(0x6071, 0, 16)];
/// Drive TPDO1 mapping: statusword 0x6041, position actual value 0x6064.
pub const DRIVE_TPDO1_MAPPING: [PdoMapping; 2] = [PdoMapping::new(0x6041, 0, 16), PdoMapping::new(0x6064, 0, 32)];
/// Drive TPDO2 mapping: velocity actual value 0x606C, torque actual value 0x6077.
pub const DRIVE_TPDO2_MAPPING: [PdoMapping; 2] = [PdoMapping::new(0x606C, 0, 32), PdoMapping::new(0x6077, 0, 16)];
/// Joint encoder TPDO1 mapping: position value 0x6004.
pub const ENCODER_TPDO1_MAPPING: [PdoMapping; 1] = [PdoMapping::new(0x6004, 0, 32)];

/// Drive RPDO1 (0x200 + n, acted on at reception).
pub const fn drive_rpdo1_config(node: NodeId) -> PdoConfig<'static> {
    PdoConfig {
        kind: PdoKind::Rpdo,
        number: 1,
        cob_id: node.cob_id(0x200),
        transmission_type: TRANSMISSION_EVENT_PROFILE,
        no_rtr: false,
        mapping: &DRIVE_RPDO1_MAPPING,
    }
}

/// Drive TPDO1 (0x180 + n, every SYNC).
pub const fn drive_tpdo1_config(node: NodeId) -> PdoConfig<'static> {
    PdoConfig {
        kind: PdoKind::Tpdo,
        number: 1,
        cob_id: node.cob_id(0x180),
        transmission_type: TRANSMISSION_SYNC_EVERY,
        no_rtr: true,
        mapping: &DRIVE_TPDO1_MAPPING,
    }
}

/// Drive TPDO2 (0x280 + n, every SYNC).
pub const fn drive_tpdo2_config(node: NodeId) -> PdoConfig<'static> {
    PdoConfig {
        kind: PdoKind::Tpdo,
        number: 2,
        cob_id: node.cob_id(0x280),
        transmission_type: TRANSMISSION_SYNC_EVERY,
        no_rtr: true,
        mapping: &DRIVE_TPDO2_MAPPING,
    }
}

/// Joint encoder TPDO1 (0x180 + n, every SYNC).
pub const fn encoder_tpdo1_config(node: NodeId) -> PdoConfig<'static> {
    PdoConfig {
        kind: PdoKind::Tpdo,
        number: 1,
        cob_id: node.cob_id(0x180),
        transmission_type: TRANSMISSION_SYNC_EVERY,
        no_rtr: true,
        mapping: &ENCODER_TPDO1_MAPPING,
    }
}

fn expect_id(frame: &CanFrame, id: u32) -> Result<(), DecodeError> {
    if frame.id == id {
        Ok(())
    } else {
        Err(DecodeError::UnexpectedId { id: frame.id })
    }
}

/// Drive RPDO1: what exod sends each cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveRpdo1 {
    /// Controlword 0x6040.
    pub controlword: u16,
    /// Target torque 0x6071, per mille of rated torque 0x6076.
    pub target_torque: i16,
}

impl DriveRpdo1 {
    /// The frame for `node`.
    pub const fn encode(&self, node: NodeId) -> CanFrame {
        let [c0, c1] = self.controlword.to_le_bytes();
        let [t0, t1] = self.target_torque.to_le_bytes();
        CanFrame::from_array(node.cob_id(0x200), [c0, c1, t0, t1])
    }

    /// Decodes the frame (for drive emulators).
    pub fn decode(frame: &CanFrame, node: NodeId) -> Result<Self, DecodeError> {
        expect_id(frame, node.cob_id(0x200))?;
        let [c0, c1, t0, t1] = frame.exact::<4>()?;
        Ok(Self { controlword: u16::from_le_bytes([c0, c1]), target_torque: i16::from_le_bytes([t0, t1]) })
    }
}

/// Drive TPDO1: statusword and position, sampled at SYNC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveTpdo1 {
    /// Statusword 0x6041.
    pub statusword: u16,
    /// Position actual value 0x6064, motor increments.
    pub position: i32,
}

impl DriveTpdo1 {
    /// Decodes the frame from `node`.
    pub fn decode(frame: &CanFrame, node: NodeId) -> Result<Self, DecodeError> {
        expect_id(frame, node.cob_id(0x180))?;
        let [s0, s1, p0, p1, p2, p3] = frame.exact::<6>()?;
        Ok(Self { statusword: u16::from_le_bytes([s0, s1]), position: i32::from_le_bytes([p0, p1, p2, p3]) })
    }

    /// The frame `node` sends (for drive emulators).
    pub const fn encode(&self, node: NodeId) -> CanFrame {
        let [s0, s1] = self.statusword.to_le_bytes();
        let [p0, p1, p2, p3] = self.position.to_le_bytes();
        CanFrame::from_array(node.cob_id(0x180), [s0, s1, p0, p1, p2, p3])
    }
}

/// Drive TPDO2: velocity and torque, sampled at SYNC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveTpdo2 {
    /// Velocity actual value 0x606C (drive velocity units; increments/s with the default
    /// factor group).
    pub velocity: i32,
    /// Torque actual value 0x6077, per mille of rated torque 0x6076.
    pub torque: i16,
}

impl DriveTpdo2 {
    /// Decodes the frame from `node`.
    pub fn decode(frame: &CanFrame, node: NodeId) -> Result<Self, DecodeError> {
        expect_id(frame, node.cob_id(0x280))?;
        let [v0, v1, v2, v3, t0, t1] = frame.exact::<6>()?;
        Ok(Self { velocity: i32::from_le_bytes([v0, v1, v2, v3]), torque: i16::from_le_bytes([t0, t1]) })
    }

    /// The frame `node` sends (for drive emulators).
    pub const fn encode(&self, node: NodeId) -> CanFrame {
        let [v0, v1, v2, v3] = self.velocity.to_le_bytes();
        let [t0, t1] = self.torque.to_le_bytes();
        CanFrame::from_array(node.cob_id(0x280), [v0, v1, v2, v3, t0, t1])
    }
}

/// Joint encoder TPDO1: the single-turn position value, sampled at SYNC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EncoderTpdo1 {
    /// Position value 0x6004, counts.
    pub position: u32,
}

impl EncoderTpdo1 {
    /// Decodes the frame from `node`.
    pub fn decode(frame: &CanFrame, node: NodeId) -> Result<Self, DecodeError> {
        expect_id(frame, node.cob_id(0x180))?;
        let b = frame.exact::<4>()?;
        Ok(Self { position: u32::from_le_bytes(b) })
    }

    /// The frame `node` sends (for encoder emulators).
    pub const fn encode(&self, node: NodeId) -> CanFrame {
        CanFrame::from_array(node.cob_id(0x180), self.position.to_le_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::test_util::any_frame;
    use crate::canopen::CAN_RTR_FLAG;
    use proptest::prelude::*;

    fn tuples(w: &PdoWrites) -> Vec<(u16, u8, u32, u8)> {
        w.iter().map(|w| (w.index, w.subindex, w.value, w.size.bytes())).collect()
    }

    #[test]
    fn drive_tpdo1_sequence() {
        let w = configure(&drive_tpdo1_config(DRIVE_NODE)).unwrap();
        assert_eq!(
            tuples(&w),
            vec![
                (0x1800, 1, 0xC000_0181, 4),
                (0x1800, 2, 1, 1),
                (0x1A00, 0, 0, 1),
                (0x1A00, 1, 0x6041_0010, 4),
                (0x1A00, 2, 0x6064_0020, 4),
                (0x1A00, 0, 2, 1),
                (0x1800, 1, 0x4000_0181, 4),
            ]
        );
        assert_eq!((&w).into_iter().count(), 7);
    }

    #[test]
    fn other_contract_sequences() {
        let w = configure(&drive_rpdo1_config(DRIVE_NODE)).unwrap();
        assert_eq!(
            tuples(&w),
            vec![
                (0x1400, 1, 0x8000_0201, 4),
                (0x1400, 2, 255, 1),
                (0x1600, 0, 0, 1),
                (0x1600, 1, 0x6040_0010, 4),
                (0x1600, 2, 0x6071_0010, 4),
                (0x1600, 0, 2, 1),
                (0x1400, 1, 0x0000_0201, 4),
            ]
        );
        let w = configure(&drive_tpdo2_config(DRIVE_NODE)).unwrap();
        assert_eq!(w.as_slice()[0], SdoWrite::u32(0x1801, 1, 0xC000_0281));
        assert_eq!(w.as_slice()[3], SdoWrite::u32(0x1A01, 1, 0x606C_0020));
        assert_eq!(w.as_slice()[4], SdoWrite::u32(0x1A01, 2, 0x6077_0010));
        let w = configure(&encoder_tpdo1_config(ENCODER_NODE)).unwrap();
        assert_eq!(
            tuples(&w),
            vec![
                (0x1800, 1, 0xC000_0182, 4),
                (0x1800, 2, 1, 1),
                (0x1A00, 0, 0, 1),
                (0x1A00, 1, 0x6004_0020, 4),
                (0x1A00, 0, 1, 1),
                (0x1800, 1, 0x4000_0182, 4),
            ]
        );
    }

    #[test]
    fn config_limits() {
        let eight = [PdoMapping::new(0x2000, 1, 8); 8];
        let mut cfg = PdoConfig { mapping: &eight, ..drive_tpdo1_config(DRIVE_NODE) };
        assert_eq!(configure(&cfg).unwrap().as_slice().len(), MAX_PDO_WRITES);
        let nine = [PdoMapping::new(0x2000, 1, 8); 9];
        cfg.mapping = &nine;
        assert_eq!(configure(&cfg), Err(PdoConfigError::TooManyEntries(9)));
        let fat = [PdoMapping::new(0x2000, 1, 32); 3];
        cfg.mapping = &fat;
        assert_eq!(configure(&cfg), Err(PdoConfigError::TooManyBits(96)));
        let empty = [PdoMapping::new(0x2000, 1, 0)];
        cfg.mapping = &empty;
        assert_eq!(configure(&cfg), Err(PdoConfigError::EmptyEntry(0)));
        cfg.mapping = &[];
        assert_eq!(configure(&cfg).unwrap().as_slice().len(), 5);
        cfg.number = 0;
        assert_eq!(configure(&cfg), Err(PdoConfigError::BadNumber(0)));
        cfg.number = 513;
        assert_eq!(configure(&cfg), Err(PdoConfigError::BadNumber(513)));
        cfg.number = 512;
        assert_eq!(configure(&cfg).unwrap().as_slice()[0].index, 0x19FF);
        cfg.cob_id = 0x800;
        assert_eq!(configure(&cfg), Err(PdoConfigError::BadCobId(0x800)));
        cfg.cob_id = 0;
        assert_eq!(configure(&cfg), Err(PdoConfigError::BadCobId(0)));
    }

    #[test]
    fn mapping_entries() {
        let m = PdoMapping::new(0x6064, 0, 32);
        assert_eq!(m.entry(), 0x6064_0020);
        assert_eq!(PdoMapping::from_entry(0x6064_0020), m);
    }

    #[test]
    fn contract_frames_decode() {
        let f = CanFrame::from_array(0x181, [0x37, 0x06, 0x40, 0xE2, 0x01, 0x00]);
        assert_eq!(DriveTpdo1::decode(&f, DRIVE_NODE), Ok(DriveTpdo1 { statusword: 0x0637, position: 123_456 }));
        let f = CanFrame::from_array(0x181, [0x37, 0x06, 0xFF, 0xFF, 0xFF, 0xFF]);
        assert_eq!(DriveTpdo1::decode(&f, DRIVE_NODE).unwrap().position, -1);
        let f = CanFrame::from_array(0x281, [0x18, 0xFC, 0xFF, 0xFF, 0x0C, 0xFE]);
        assert_eq!(DriveTpdo2::decode(&f, DRIVE_NODE), Ok(DriveTpdo2 { velocity: -1000, torque: -500 }));
        let f = CanFrame::from_array(0x182, [0x00, 0x00, 0x02, 0x00]);
        assert_eq!(EncoderTpdo1::decode(&f, ENCODER_NODE), Ok(EncoderTpdo1 { position: 0x20000 }));
        let r = DriveRpdo1 { controlword: 0x000F, target_torque: -250 };
        let f = r.encode(DRIVE_NODE);
        assert_eq!((f.id, f.payload()), (0x201, &[0x0F, 0x00, 0x06, 0xFF][..]));
        assert_eq!(DriveRpdo1::decode(&f, DRIVE_NODE), Ok(r));
    }

    #[test]
    fn wrong_length_or_id_is_rejected() {
        let long = CanFrame::from_array(0x181, [0; 8]);
        assert_eq!(DriveTpdo1::decode(&long, DRIVE_NODE), Err(DecodeError::BadLength { expected: 6, got: 8 }));
        let short = CanFrame::from_array(0x281, [0; 5]);
        assert_eq!(DriveTpdo2::decode(&short, DRIVE_NODE), Err(DecodeError::BadLength { expected: 6, got: 5 }));
        let enc = CanFrame::from_array(0x182, [0; 3]);
        assert_eq!(EncoderTpdo1::decode(&enc, ENCODER_NODE), Err(DecodeError::BadLength { expected: 4, got: 3 }));
        let garbage_len = CanFrame { id: 0x182, len: 255, data: [0; 8] };
        assert!(EncoderTpdo1::decode(&garbage_len, ENCODER_NODE).is_err());
        // drive TPDO1 and encoder TPDO1 share the function code; the node tells them apart
        let enc = CanFrame::from_array(0x182, [0; 4]);
        assert_eq!(DriveTpdo1::decode(&enc, DRIVE_NODE), Err(DecodeError::UnexpectedId { id: 0x182 }));
        let rtr = CanFrame { id: 0x181 | CAN_RTR_FLAG, len: 6, data: [0; 8] };
        assert!(DriveTpdo1::decode(&rtr, DRIVE_NODE).is_err());
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_frames_never_panics(f in any_frame(), node in 1u8..=127) {
            let node = NodeId::new(node).unwrap();
            if let Ok(v) = DriveTpdo1::decode(&f, node) { prop_assert_eq!(v.encode(node), f); }
            if let Ok(v) = DriveTpdo2::decode(&f, node) { prop_assert_eq!(v.encode(node), f); }
            if let Ok(v) = EncoderTpdo1::decode(&f, node) { prop_assert_eq!(v.encode(node), f); }
            if let Ok(v) = DriveRpdo1::decode(&f, node) { prop_assert_eq!(v.encode(node), f); }
        }

        #[test]
        fn pdo_frames_roundtrip(sw in any::<u16>(), pos in any::<i32>(), vel in any::<i32>(),
                                tq in any::<i16>(), enc in any::<u32>()) {
            let a = DriveTpdo1 { statusword: sw, position: pos };
            prop_assert_eq!(DriveTpdo1::decode(&a.encode(DRIVE_NODE), DRIVE_NODE), Ok(a));
            let b = DriveTpdo2 { velocity: vel, torque: tq };
            prop_assert_eq!(DriveTpdo2::decode(&b.encode(DRIVE_NODE), DRIVE_NODE), Ok(b));
            let c = EncoderTpdo1 { position: enc };
            prop_assert_eq!(EncoderTpdo1::decode(&c.encode(ENCODER_NODE), ENCODER_NODE), Ok(c));
            let d = DriveRpdo1 { controlword: sw, target_torque: tq };
            prop_assert_eq!(DriveRpdo1::decode(&d.encode(DRIVE_NODE), DRIVE_NODE), Ok(d));
        }

        #[test]
        fn configure_never_panics(number in any::<u16>(), cob in any::<u32>(), tt in any::<u8>(),
                                  entries in proptest::collection::vec((any::<u16>(), any::<u8>(), any::<u8>()), 0..12)) {
            let mapping: Vec<PdoMapping> = entries.iter().map(|&(i, s, b)| PdoMapping::new(i, s, b)).collect();
            for kind in [PdoKind::Rpdo, PdoKind::Tpdo] {
                let cfg = PdoConfig { kind, number, cob_id: cob, transmission_type: tt, no_rtr: true, mapping: &mapping };
                if let Ok(w) = configure(&cfg) {
                    let s = w.as_slice();
                    prop_assert_eq!(s.len(), 5 + mapping.len());
                    prop_assert!(s[0].value & COB_ID_INVALID != 0);
                    prop_assert!(s[s.len() - 1].value & COB_ID_INVALID == 0);
                }
            }
        }
    }
}
