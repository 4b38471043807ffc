//! candump's `-L` log format, one frame per line: `(1700000000.123456) vcan0 181#3702A0860100`.
//! Standard ids have 3 hex digits, extended ones 8, error frames 8 with the error flag
//! (`20000040#...`), remote frames `R`.

use crate::canopen::{CanFrame, CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG};
use std::fmt::Write as _;

/// One candump `-L` line for `frame` received at `wall_ns` (ns since the epoch) on `ifname`,
/// without the newline.
pub fn format_line(wall_ns: u64, ifname: &str, frame: &CanFrame) -> String {
    let mut s = String::with_capacity(48);
    let _ = write!(s, "({}.{:06}) {} ", wall_ns / 1_000_000_000, (wall_ns % 1_000_000_000) / 1000, ifname);
    s.push_str(&format_frame(frame));
    s
}

/// The `ID#DATA` part.
pub fn format_frame(frame: &CanFrame) -> String {
    let mut s = String::with_capacity(24);
    if frame.id & CAN_ERR_FLAG != 0 {
        let _ = write!(s, "{:08X}#", frame.id & (CAN_ERR_FLAG | 0x1FFF_FFFF));
    } else if frame.id & CAN_EFF_FLAG != 0 {
        let _ = write!(s, "{:08X}#", frame.id & 0x1FFF_FFFF);
    } else {
        let _ = write!(s, "{:03X}#", frame.id & 0x7FF);
    }
    if frame.id & CAN_RTR_FLAG != 0 && frame.id & CAN_ERR_FLAG == 0 {
        s.push('R');
        return s;
    }
    for b in frame.payload() {
        let _ = write!(s, "{b:02X}");
    }
    s
}

/// Parses a candump `-L` line: (wall time ns, interface, frame).
pub fn parse_line(line: &str) -> Option<(u64, String, CanFrame)> {
    let mut it = line.split_whitespace();
    let ts = it.next()?.strip_prefix('(')?.strip_suffix(')')?;
    let (sec, usec) = ts.split_once('.')?;
    let wall = sec.parse::<u64>().ok()? * 1_000_000_000 + usec.parse::<u64>().ok()? * 1000;
    let ifname = it.next()?.to_string();
    Some((wall, ifname, parse_frame(it.next()?)?))
}

/// Parses `ID#DATA` (`ID#R` for remote frames).
pub fn parse_frame(s: &str) -> Option<CanFrame> {
    let (id, data) = s.split_once('#')?;
    let mut raw = u32::from_str_radix(id, 16).ok()?;
    if id.len() == 8 && raw & CAN_ERR_FLAG == 0 {
        raw |= CAN_EFF_FLAG;
    }
    if data.starts_with('R') {
        return Some(CanFrame { id: raw | CAN_RTR_FLAG, len: 0, data: [0; 8] });
    }
    if data.len() % 2 != 0 || data.len() > 16 {
        return None;
    }
    let mut bytes = [0u8; 8];
    for (i, b) in bytes.iter_mut().enumerate().take(data.len() / 2) {
        *b = u8::from_str_radix(data.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(CanFrame { id: raw, len: (data.len() / 2) as u8, data: bytes })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_roundtrip() {
        for (f, text) in [
            (CanFrame::from_array(0x181, [0x37, 0x02, 1, 2, 3, 4]), "181#370201020304"),
            (CanFrame::from_array(0x080, []), "080#"),
            (CanFrame::from_array(CAN_ERR_FLAG | 0x40, [0; 8]), "20000040#0000000000000000"),
            (CanFrame::from_array(CAN_EFF_FLAG | 0x1ABCDEF0, [0xA5]), "1ABCDEF0#A5"),
        ] {
            assert_eq!(format_frame(&f), text);
            let line = format_line(1_700_000_000_123_456_000, "vcan0", &f);
            assert_eq!(line, format!("(1700000000.123456) vcan0 {text}"));
            assert_eq!(parse_line(&line), Some((1_700_000_000_123_456_000, "vcan0".into(), f)));
        }
        assert_eq!(parse_frame("456#R").unwrap().id, 0x456 | CAN_RTR_FLAG);
        assert_eq!(parse_frame("12#1"), None);
        assert_eq!(parse_line("garbage"), None);
    }
}
