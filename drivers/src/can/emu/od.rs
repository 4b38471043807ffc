//! A small CANopen object dictionary for the emulated nodes, with the CiA 301 rules the
//! master's configuration has to follow: access rights, sizes, and the disable–map–enable
//! discipline of PDO communication and mapping records. The emulated node then produces and
//! consumes PDOs by whatever mapping the master actually configured.

use crate::canopen::sdo::SdoSize;
use crate::canopen::CanFrame;

/// Abort: object does not exist.
pub const ABORT_NO_OBJECT: u32 = 0x0602_0000;
/// Abort: sub-index does not exist.
pub const ABORT_NO_SUBINDEX: u32 = 0x0609_0011;
/// Abort: write to a read-only object.
pub const ABORT_READ_ONLY: u32 = 0x0601_0002;
/// Abort: read of a write-only object.
pub const ABORT_WRITE_ONLY: u32 = 0x0601_0001;
/// Abort: length of service parameter does not match.
pub const ABORT_LENGTH: u32 = 0x0607_0010;
/// Abort: invalid value for parameter.
pub const ABORT_VALUE: u32 = 0x0609_0030;
/// Abort: value too high.
pub const ABORT_TOO_HIGH: u32 = 0x0609_0031;
/// Abort: object cannot be mapped.
pub const ABORT_NOT_MAPPABLE: u32 = 0x0604_0041;
/// Abort: mapping exceeds the PDO length.
pub const ABORT_PDO_LENGTH: u32 = 0x0604_0042;
/// Abort: not in the present device state (e.g. mapping a PDO that is valid).
pub const ABORT_STATE: u32 = 0x0800_0022;

/// Access right of an entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Read only (the device changes it).
    Ro,
    /// Read / write.
    Rw,
    /// Constant.
    Const,
}

/// One object dictionary entry (an expedited-size value).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OdEntry {
    /// Index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// Size.
    pub size: SdoSize,
    /// Access.
    pub access: Access,
    /// May be mapped into a PDO.
    pub mappable: bool,
    /// Current value (low `size` bytes).
    pub value: u32,
    /// Power-on value.
    pub default: u32,
}

/// An object dictionary.
#[derive(Clone, Debug, Default)]
pub struct Od {
    entries: Vec<OdEntry>,
}

/// RPDO or TPDO.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dir {
    /// Received by the node.
    Rx,
    /// Transmitted by the node.
    Tx,
}

fn mask(size: SdoSize) -> u32 {
    match size {
        SdoSize::One => 0xFF,
        SdoSize::Two => 0xFFFF,
        SdoSize::Four => u32::MAX,
    }
}

impl Od {
    /// An empty dictionary.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) an entry.
    pub fn add(&mut self, index: u16, sub: u8, size: SdoSize, access: Access, mappable: bool, default: u32) {
        let e =
            OdEntry { index, sub, size, access, mappable, value: default & mask(size), default: default & mask(size) };
        match self.entries.iter_mut().find(|x| x.index == index && x.sub == sub) {
            Some(x) => *x = e,
            None => self.entries.push(e),
        }
    }

    /// The entry, or the abort code for its absence.
    pub fn find(&self, index: u16, sub: u8) -> Result<&OdEntry, u32> {
        match self.entries.iter().find(|e| e.index == index && e.sub == sub) {
            Some(e) => Ok(e),
            None if self.entries.iter().any(|e| e.index == index) => Err(ABORT_NO_SUBINDEX),
            None => Err(ABORT_NO_OBJECT),
        }
    }

    /// The value (0 if absent).
    pub fn get(&self, index: u16, sub: u8) -> u32 {
        self.find(index, sub).map_or(0, |e| e.value)
    }

    /// Sets a value without any check (the device itself, or a checked SDO write).
    pub fn set(&mut self, index: u16, sub: u8, value: u32) {
        if let Some(e) = self.entries.iter_mut().find(|e| e.index == index && e.sub == sub) {
            e.value = value & mask(e.size);
        }
    }

    /// Every entry with `lo <= index <= hi` back to its power-on value.
    pub fn reset_range(&mut self, lo: u16, hi: u16) {
        for e in &mut self.entries {
            if (lo..=hi).contains(&e.index) {
                e.value = e.default;
            }
        }
    }

    /// Adds the communication and mapping records of PDO `number` (1-based).
    pub fn add_pdo(&mut self, dir: Dir, number: u16, cob_id: u32, transmission: u8, mapping: &[u32]) {
        let (comm, map) = match dir {
            Dir::Rx => (0x1400 + number - 1, 0x1600 + number - 1),
            Dir::Tx => (0x1800 + number - 1, 0x1A00 + number - 1),
        };
        self.add(comm, 0, SdoSize::One, Access::Const, false, 2);
        self.add(comm, 1, SdoSize::Four, Access::Rw, false, cob_id);
        self.add(comm, 2, SdoSize::One, Access::Rw, false, u32::from(transmission));
        self.add(map, 0, SdoSize::One, Access::Rw, false, mapping.len() as u32);
        for i in 1..=8u8 {
            self.add(map, i, SdoSize::Four, Access::Rw, false, mapping.get(usize::from(i) - 1).copied().unwrap_or(0));
        }
    }

    /// Which PDO record an index is: (direction, communication?, number 1..).
    fn pdo_record(index: u16) -> Option<(Dir, bool, u16)> {
        match index {
            0x1400..=0x15FF => Some((Dir::Rx, true, index - 0x1400 + 1)),
            0x1600..=0x17FF => Some((Dir::Rx, false, index - 0x1600 + 1)),
            0x1800..=0x19FF => Some((Dir::Tx, true, index - 0x1800 + 1)),
            0x1A00..=0x1BFF => Some((Dir::Tx, false, index - 0x1A00 + 1)),
            _ => None,
        }
    }

    fn comm_index(dir: Dir, number: u16) -> u16 {
        match dir {
            Dir::Rx => 0x1400 + number - 1,
            Dir::Tx => 0x1800 + number - 1,
        }
    }

    fn map_index(dir: Dir, number: u16) -> u16 {
        match dir {
            Dir::Rx => 0x1600 + number - 1,
            Dir::Tx => 0x1A00 + number - 1,
        }
    }

    fn pdo_valid(&self, dir: Dir, number: u16) -> bool {
        self.get(Self::comm_index(dir, number), 1) & 0x8000_0000 == 0
    }

    fn check_mapping_entry(&self, dir: Dir, entry: u32) -> Result<u32, u32> {
        let (index, sub, bits) = ((entry >> 16) as u16, (entry >> 8) as u8, entry as u8);
        let e = self.find(index, sub).map_err(|_| ABORT_NOT_MAPPABLE)?;
        let direction_ok = match dir {
            Dir::Rx => e.access == Access::Rw,
            Dir::Tx => true,
        };
        if !e.mappable || !direction_ok || u32::from(e.size.bytes()) * 8 != u32::from(bits) {
            return Err(ABORT_NOT_MAPPABLE);
        }
        Ok(u32::from(bits))
    }

    /// An SDO write of `value` (`size` bytes) to `index`:`sub` by the rules: access, size, and
    /// for PDO records the CiA 301 order (disable the PDO, clear the mapping, map, set the
    /// count, enable). Returns the abort code if the write is refused.
    pub fn sdo_write(&mut self, index: u16, sub: u8, value: u32, size: SdoSize) -> Result<(), u32> {
        let e = *self.find(index, sub)?;
        if e.access != Access::Rw {
            return Err(ABORT_READ_ONLY);
        }
        if e.size != size {
            return Err(ABORT_LENGTH);
        }
        if let Some((dir, comm, number)) = Self::pdo_record(index) {
            if comm {
                self.check_comm_write(dir, number, sub, value)?;
            } else {
                self.check_map_write(dir, number, sub, value)?;
            }
        }
        self.set(index, sub, value);
        Ok(())
    }

    fn check_comm_write(&self, dir: Dir, number: u16, sub: u8, value: u32) -> Result<(), u32> {
        match sub {
            1 => {
                let cur = self.get(Self::comm_index(dir, number), 1);
                let (cur_valid, new_valid) = (cur & 0x8000_0000 == 0, value & 0x8000_0000 == 0);
                if value & 0x2000_0000 != 0 || (new_valid && value & 0x7FF == 0) || value & 0x1FFF_F800 != 0 {
                    return Err(ABORT_VALUE);
                }
                if cur_valid && new_valid && (cur & 0x7FF) != (value & 0x7FF) {
                    // Changing the id of a valid PDO: it must be disabled first.
                    return Err(ABORT_VALUE);
                }
                Ok(())
            }
            2 => {
                if value <= 240 || value == 254 || value == 255 {
                    Ok(())
                } else {
                    Err(ABORT_VALUE)
                }
            }
            _ => Err(ABORT_READ_ONLY),
        }
    }

    fn check_map_write(&self, dir: Dir, number: u16, sub: u8, value: u32) -> Result<(), u32> {
        if self.pdo_valid(dir, number) {
            return Err(ABORT_STATE);
        }
        let map = Self::map_index(dir, number);
        if sub == 0 {
            if value > 8 {
                return Err(ABORT_TOO_HIGH);
            }
            let mut bits = 0;
            for i in 1..=value as u8 {
                bits += self.check_mapping_entry(dir, self.get(map, i))?;
            }
            if bits > 64 {
                return Err(ABORT_PDO_LENGTH);
            }
            return Ok(());
        }
        if self.get(map, 0) != 0 {
            return Err(ABORT_STATE);
        }
        if value != 0 {
            self.check_mapping_entry(dir, value)?;
        }
        Ok(())
    }

    /// An SDO read: the value and its size, or the abort code.
    pub fn sdo_read(&self, index: u16, sub: u8) -> Result<(u32, SdoSize), u32> {
        let e = self.find(index, sub)?;
        Ok((e.value, e.size))
    }

    /// The mapped (index, sub, bytes) of a PDO.
    fn mapping(&self, dir: Dir, number: u16) -> impl Iterator<Item = (u16, u8, usize)> + '_ {
        let map = Self::map_index(dir, number);
        let n = self.get(map, 0).min(8) as u8;
        (1..=n).map(move |i| {
            let e = self.get(map, i);
            ((e >> 16) as u16, (e >> 8) as u8, usize::from(e as u8 / 8))
        })
    }

    /// TPDO `number`'s frame from the current values, if the PDO is valid and its
    /// transmission type says to send on SYNC number `sync_count` (types 1..=240).
    pub fn tpdo_on_sync(&self, number: u16, sync_count: u64) -> Option<CanFrame> {
        let comm = Self::comm_index(Dir::Tx, number);
        self.find(comm, 1).ok()?;
        if !self.pdo_valid(Dir::Tx, number) {
            return None;
        }
        let t = u64::from(self.get(comm, 2));
        if !(1..=240).contains(&t) || !sync_count.is_multiple_of(t) {
            return None;
        }
        let mut data = [0u8; 8];
        let mut len = 0usize;
        for (index, sub, bytes) in self.mapping(Dir::Tx, number) {
            let v = self.get(index, sub).to_le_bytes();
            for &b in v.iter().take(bytes) {
                if len < 8 {
                    data[len] = b;
                    len += 1;
                }
            }
        }
        Some(CanFrame { id: self.get(comm, 1) & 0x7FF, len: len as u8, data })
    }

    /// Whether `frame` is one of this node's valid RPDOs: `Some(Ok(written))` with the objects
    /// it wrote, `Some(Err(()))` for a length mismatch (the frame is not processed).
    pub fn rpdo_receive(&mut self, frame: &CanFrame, written: &mut Vec<(u16, u8)>) -> Option<Result<(), ()>> {
        for number in 1..=4u16 {
            let comm = Self::comm_index(Dir::Rx, number);
            if self.find(comm, 1).is_err() || !self.pdo_valid(Dir::Rx, number) {
                continue;
            }
            if self.get(comm, 1) & 0x7FF != frame.id {
                continue;
            }
            let entries: Vec<(u16, u8, usize)> = self.mapping(Dir::Rx, number).collect();
            let len: usize = entries.iter().map(|e| e.2).sum();
            if len != usize::from(frame.len) {
                return Some(Err(()));
            }
            let mut at = 0;
            for (index, sub, bytes) in entries {
                let mut b = [0u8; 4];
                b[..bytes].copy_from_slice(&frame.data[at..at + bytes]);
                at += bytes;
                self.set(index, sub, u32::from_le_bytes(b));
                written.push((index, sub));
            }
            return Some(Ok(()));
        }
        None
    }

    /// The transmission type of RPDO `number`.
    pub fn rpdo_transmission(&self, number: u16) -> u8 {
        self.get(Self::comm_index(Dir::Rx, number), 2) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::pdo::{configure, drive_tpdo1_config, DRIVE_NODE};

    fn drive_od() -> Od {
        let mut od = Od::new();
        od.add(0x6041, 0, SdoSize::Two, Access::Ro, true, 0x0250);
        od.add(0x6064, 0, SdoSize::Four, Access::Ro, true, 0x1234);
        od.add(0x6040, 0, SdoSize::Two, Access::Rw, true, 0);
        od.add(0x1017, 0, SdoSize::Two, Access::Rw, false, 0);
        od.add_pdo(Dir::Tx, 1, 0x4000_0181, 255, &[0x6041_0010]);
        od.add_pdo(Dir::Rx, 1, 0x201, 255, &[0x6040_0010]);
        od
    }

    #[test]
    fn the_contract_sequence_is_accepted_and_produces_the_pdo() {
        let mut od = drive_od();
        for w in configure(&drive_tpdo1_config(DRIVE_NODE)).unwrap().iter() {
            od.sdo_write(w.index, w.subindex, w.value, w.size).unwrap();
        }
        let f = od.tpdo_on_sync(1, 1).unwrap();
        assert_eq!((f.id, f.payload()), (0x181, &[0x50, 0x02, 0x34, 0x12, 0, 0][..]));
    }

    #[test]
    fn out_of_order_configuration_is_aborted() {
        let mut od = drive_od();
        // mapping while the PDO is valid
        assert_eq!(od.sdo_write(0x1A00, 0, 0, SdoSize::One), Err(ABORT_STATE));
        assert_eq!(od.sdo_write(0x1A00, 1, 0x6064_0020, SdoSize::Four), Err(ABORT_STATE));
        // changing the COB-ID of a valid PDO
        assert_eq!(od.sdo_write(0x1800, 1, 0x4000_0182, SdoSize::Four), Err(ABORT_VALUE));
        od.sdo_write(0x1800, 1, 0xC000_0181, SdoSize::Four).unwrap();
        // entries while the count is not 0
        assert_eq!(od.sdo_write(0x1A00, 1, 0x6064_0020, SdoSize::Four), Err(ABORT_STATE));
        od.sdo_write(0x1A00, 0, 0, SdoSize::One).unwrap();
        assert_eq!(od.sdo_write(0x1A00, 1, 0x6064_0010, SdoSize::Four), Err(ABORT_NOT_MAPPABLE));
        assert_eq!(od.sdo_write(0x1A00, 1, 0x1017_0010, SdoSize::Four), Err(ABORT_NOT_MAPPABLE));
        assert_eq!(od.sdo_write(0x1600, 1, 0x6041_0010, SdoSize::Four), Err(ABORT_STATE)); // RPDO valid
        od.sdo_write(0x1A00, 1, 0x6064_0020, SdoSize::Four).unwrap();
        od.sdo_write(0x1A00, 2, 0x6064_0020, SdoSize::Four).unwrap();
        od.sdo_write(0x1A00, 3, 0x6064_0020, SdoSize::Four).unwrap();
        assert_eq!(od.sdo_write(0x1A00, 0, 3, SdoSize::One), Err(ABORT_PDO_LENGTH));
        assert_eq!(od.sdo_write(0x1A00, 0, 9, SdoSize::One), Err(ABORT_TOO_HIGH));
        // access and sizes
        assert_eq!(od.sdo_write(0x6041, 0, 1, SdoSize::Two), Err(ABORT_READ_ONLY));
        assert_eq!(od.sdo_write(0x6040, 0, 1, SdoSize::Four), Err(ABORT_LENGTH));
        assert_eq!(od.sdo_write(0x7000, 0, 1, SdoSize::Four), Err(ABORT_NO_OBJECT));
        assert_eq!(od.sdo_read(0x6041, 3), Err(ABORT_NO_SUBINDEX));
        assert_eq!(od.sdo_write(0x1800, 2, 241, SdoSize::One), Err(ABORT_VALUE));
        // a disabled TPDO sends nothing; RPDO length mismatch is reported
        assert!(od.tpdo_on_sync(1, 1).is_none());
        let mut w = vec![];
        assert_eq!(od.rpdo_receive(&CanFrame::from_array(0x201, [1, 2, 3]), &mut w), Some(Err(())));
        assert_eq!(od.rpdo_receive(&CanFrame::from_array(0x201, [0x0F, 0]), &mut w), Some(Ok(())));
        assert_eq!((od.get(0x6040, 0), w), (0x000F, vec![(0x6040, 0)]));
        assert_eq!(od.rpdo_receive(&CanFrame::from_array(0x202, [0x0F, 0]), &mut vec![]), None);
    }
}
