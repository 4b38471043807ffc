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
        if frame.len > 0 {
            let _ = write!(s, "{}", frame.len.min(8));
        }
        return s;
    }
    for b in frame.payload() {
        let _ = write!(s, "{b:02X}");
    }
    s
}

/// Parses a candump `-L` line: (wall time ns, interface, frame). `None` for anything candump
/// does not write (a time that overflows, a µs field that is not six digits).
pub fn parse_line(line: &str) -> Option<(u64, String, CanFrame)> {
    let mut it = line.split_whitespace();
    let ts = it.next()?.strip_prefix('(')?.strip_suffix(')')?;
    let (sec, usec) = ts.split_once('.')?;
    if !digits(sec) || !digits(usec) || usec.len() != 6 {
        return None;
    }
    let wall = sec.parse::<u64>().ok()?.checked_mul(1_000_000_000)?.checked_add(usec.parse::<u64>().ok()? * 1000)?;
    let ifname = it.next()?.to_string();
    Some((wall, ifname, parse_frame(it.next()?)?))
}

fn digits(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit())
}

/// Parses `ID#DATA` (`ID#R` or `ID#R<len>` for remote frames) as candump writes it: 3 hex
/// digits for a standard id (≤ 0x7FF), 8 for an extended id (≤ 0x1FFFFFFF) or an error frame
/// (0x2000_0000 | class); anything else is `None`.
pub fn parse_frame(s: &str) -> Option<CanFrame> {
    let (id, data) = s.split_once('#')?;
    if !id.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let raw = u32::from_str_radix(id, 16).ok()?;
    let raw = match id.len() {
        3 if raw <= 0x7FF => raw,
        8 if raw & !CAN_ERR_FLAG <= 0x1FFF_FFFF => {
            if raw & CAN_ERR_FLAG == 0 {
                raw | CAN_EFF_FLAG
            } else {
                raw
            }
        }
        _ => return None,
    };
    if let Some(len) = data.strip_prefix('R') {
        let len = match len.as_bytes() {
            [] => 0,
            [d @ b'0'..=b'8'] => d - b'0',
            _ => return None,
        };
        if raw & CAN_ERR_FLAG != 0 {
            return None;
        }
        return Some(CanFrame { id: raw | CAN_RTR_FLAG, len, data: [0; 8] });
    }
    if data.len() % 2 != 0 || data.len() > 16 || !data.bytes().all(|b| b.is_ascii_hexdigit()) {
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
        assert_eq!(parse_frame("456#R3").unwrap().len, 3);
        assert_eq!(parse_frame("12#1"), None);
        assert_eq!(parse_line("garbage"), None);
    }

    /// What the fuzz target found: inputs candump never writes are rejected, not misread.
    #[test]
    fn malformed_lines_are_rejected() {
        assert_eq!(parse_line("(99999999999999.000000) vcan0 123#"), None);
        assert_eq!(parse_line("(1.5) vcan0 123#"), None);
        assert_eq!(parse_line("(+1.000000) vcan0 123#"), None);
        for bad in ["5212#", "FFF#", "FFFFFFFF#", "20000040#R", "123#+F", "123#R00", "+23#", "12#", "1234#"] {
            assert_eq!(parse_frame(bad), None, "{bad}");
        }
        assert!(parse_frame("7FF#").is_some() && parse_frame("1FFFFFFF#").is_some());
    }
}
