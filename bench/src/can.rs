//! CAN: the bus-load budget of exod's cycle (pure arithmetic), and a minimal raw SocketCAN
//! socket for the turnaround reference (`exo-can-echo`) and its measurement (`exo-bench
//! can-rtt`).
//!
//! # Bus load
//!
//! Per 1 kHz cycle on one bus: one SYNC (shared by all joints) and, per joint, the drive's
//! RPDO1 (exod → drive), the drive's TPDO1 and TPDO2 and the joint encoder's TPDO1 (the wire
//! contract in `drivers/src/canopen/pdo.rs`); heartbeats (every node's, and exod's own) are
//! amortised over their period. [`bus_load`] charges every frame the classic-CAN worst case of
//! an 8-byte data frame, 135 bits (11-bit identifier, maximal bit stuffing, 3-bit interframe
//! space); [`frame_bits_worst_case`] gives the worst case for a given data length, which
//! [`BusPlan::WIRE_CONTRACT`] uses for the real frame lengths.

use std::ffi::CString;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};

use nix::libc;

/// Worst-case length of a classic CAN data frame with an 11-bit identifier and `data_bytes`
/// (0..=8) bytes, in bits, including the 3-bit interframe space and maximal stuffing
/// (Davis et al. 2007: 47 + 8n + ⌊(34 + 8n − 1)/4⌋). 8 bytes → 135 bits, 0 bytes → 55.
pub const fn frame_bits_worst_case(data_bytes: u32) -> u32 {
    let n = if data_bytes > 8 { 8 } else { data_bytes };
    34 + 8 * n + 13 + (34 + 8 * n - 1) / 4
}

/// The worst case of an 8-byte frame, the figure [`bus_load`] charges every frame.
pub const WORST_CASE_FRAME_BITS: u32 = frame_bits_worst_case(8);

/// What one bus carries for a set of joints, in bits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusPlan {
    /// The SYNC frame, once per cycle for the whole bus.
    pub sync_bits: f64,
    /// Cyclic PDO frames of one joint per cycle (RPDO1 + drive TPDO1 + TPDO2 + encoder TPDO1).
    pub pdo_bits_per_joint: f64,
    /// CANopen nodes per joint (drive and joint encoder), each producing a heartbeat.
    pub nodes_per_joint: f64,
    /// One heartbeat frame.
    pub heartbeat_bits: f64,
    /// Heartbeat period of every node (`node_heartbeat_period_s`, default 0.05 s).
    pub node_heartbeat_period_s: f64,
    /// Period of exod's own heartbeat (`master_heartbeat_period_s`, default 0.05 s).
    pub master_heartbeat_period_s: f64,
}

impl BusPlan {
    /// Every frame charged 135 bits; 2 nodes per joint; heartbeats every 50 ms (the CAN rig's
    /// defaults).
    pub const WORST_CASE: BusPlan = BusPlan {
        sync_bits: WORST_CASE_FRAME_BITS as f64,
        pdo_bits_per_joint: 4.0 * WORST_CASE_FRAME_BITS as f64,
        nodes_per_joint: 2.0,
        heartbeat_bits: WORST_CASE_FRAME_BITS as f64,
        node_heartbeat_period_s: 0.05,
        master_heartbeat_period_s: 0.05,
    };

    /// The frames at their real lengths, each at its worst-case stuffing: SYNC 0 bytes,
    /// RPDO1 4, drive TPDO1 6, TPDO2 6, encoder TPDO1 4, heartbeat 1.
    pub const WIRE_CONTRACT: BusPlan = BusPlan {
        sync_bits: frame_bits_worst_case(0) as f64,
        pdo_bits_per_joint: (frame_bits_worst_case(4)
            + frame_bits_worst_case(6)
            + frame_bits_worst_case(6)
            + frame_bits_worst_case(4)) as f64,
        nodes_per_joint: 2.0,
        heartbeat_bits: frame_bits_worst_case(1) as f64,
        node_heartbeat_period_s: 0.05,
        master_heartbeat_period_s: 0.05,
    };

    /// Bits on the bus per cycle of `period_s` for `joints` joints.
    pub fn bits_per_cycle(&self, joints: usize, period_s: f64) -> f64 {
        let n = joints as f64;
        let hb = |period: f64| if period > 0.0 { self.heartbeat_bits * period_s / period } else { 0.0 };
        self.sync_bits
            + hb(self.master_heartbeat_period_s)
            + n * (self.pdo_bits_per_joint + self.nodes_per_joint * hb(self.node_heartbeat_period_s))
    }

    /// The fraction of the bus's capacity (1.0 = 100 %) that `joints` joints use at a cycle
    /// of `period_s` on a `bitrate` bit/s bus.
    pub fn load(&self, joints: usize, period_s: f64, bitrate: f64) -> f64 {
        if !(period_s > 0.0 && bitrate > 0.0) {
            return f64::INFINITY;
        }
        self.bits_per_cycle(joints, period_s) / (period_s * bitrate)
    }

    /// The most joints whose load stays at or below `max_load` (0 if not even one fits).
    pub fn max_joints(&self, period_s: f64, bitrate: f64, max_load: f64) -> usize {
        (0..=127).take_while(|&n| self.load(n, period_s, bitrate) <= max_load).last().unwrap_or(0)
    }
}

/// The fraction of a `bitrate` bit/s classic CAN bus (1.0 = 100 %) that `joints` joints use at
/// a control period of `period_s`, every frame charged the 8-byte worst case of 135 bits
/// ([`BusPlan::WORST_CASE`]). This is the check a configuration validator should run against
/// a configured ceiling (e.g. reject a bus plan above 0.7).
pub fn bus_load(joints: usize, period_s: f64, bitrate: f64) -> f64 {
    BusPlan::WORST_CASE.load(joints, period_s, bitrate)
}

/// The CAN id of SYNC.
pub const SYNC_ID: u32 = 0x080;
/// The CAN id the reference answers on (RPDO1 of node 1, what exod sends after SYNC).
pub const ANSWER_ID: u32 = 0x201;

/// `SIOCGSTAMPNS`: the kernel receive timestamp (CLOCK_REALTIME) of the last frame read.
const SIOCGSTAMPNS: libc::c_ulong = 0x8907;

/// One received classic CAN frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Frame {
    /// CAN id (11-bit).
    pub id: u32,
    /// Data length.
    pub len: u8,
    /// Data.
    pub data: [u8; 8],
}

/// A raw CAN socket bound to one interface, receiving only the given ids.
#[derive(Debug)]
pub struct RawCan {
    fd: OwnedFd,
}

fn check(r: libc::c_int) -> io::Result<libc::c_int> {
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r)
    }
}

impl RawCan {
    /// Open a raw socket on `ifname` that receives only standard frames with an id in `ids`.
    pub fn open(ifname: &str, ids: &[u32]) -> io::Result<Self> {
        // SAFETY: plain socket(2); the result is checked and owned below.
        let raw = check(unsafe { libc::socket(libc::PF_CAN, libc::SOCK_RAW, libc::CAN_RAW) })?;
        // SAFETY: `raw` is a fresh descriptor that nothing else owns.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let name =
            CString::new(ifname).map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "NUL in interface name"))?;
        // SAFETY: `name` is a valid C string.
        let index = unsafe { libc::if_nametoindex(name.as_ptr()) };
        if index == 0 {
            return Err(io::Error::last_os_error());
        }
        let filters: Vec<libc::can_filter> = ids
            .iter()
            .map(|&id| libc::can_filter {
                can_id: id,
                can_mask: libc::CAN_SFF_MASK | libc::CAN_EFF_FLAG | libc::CAN_RTR_FLAG,
            })
            .collect();
        // SAFETY: the pointer and length describe `filters`, alive for the call.
        check(unsafe {
            libc::setsockopt(
                fd.as_raw_fd(),
                libc::SOL_CAN_RAW,
                libc::CAN_RAW_FILTER,
                filters.as_ptr().cast(),
                std::mem::size_of_val(filters.as_slice()) as libc::socklen_t,
            )
        })?;
        // SAFETY: sockaddr_can is plain old data; all-zero is a valid value.
        let mut addr: libc::sockaddr_can = unsafe { std::mem::zeroed() };
        addr.can_family = libc::AF_CAN as libc::sa_family_t;
        addr.can_ifindex = index as libc::c_int;
        // SAFETY: `addr` is a sockaddr_can of the size given.
        check(unsafe {
            libc::bind(
                fd.as_raw_fd(),
                (&addr as *const libc::sockaddr_can).cast(),
                std::mem::size_of::<libc::sockaddr_can>() as libc::socklen_t,
            )
        })?;
        Ok(RawCan { fd })
    }

    /// Send one standard frame (`data.len()` ≤ 8).
    pub fn send(&self, id: u32, data: &[u8]) -> io::Result<()> {
        // SAFETY: can_frame is plain old data; all-zero is a valid value.
        let mut f: libc::can_frame = unsafe { std::mem::zeroed() };
        let n = data.len().min(8);
        f.can_id = id;
        f.can_dlc = n as u8;
        f.data[..n].copy_from_slice(&data[..n]);
        // SAFETY: writes exactly one can_frame from `f`.
        let w = unsafe {
            libc::write(
                self.fd.as_raw_fd(),
                (&f as *const libc::can_frame).cast(),
                std::mem::size_of::<libc::can_frame>(),
            )
        };
        if w == std::mem::size_of::<libc::can_frame>() as isize {
            Ok(())
        } else if w < 0 {
            Err(io::Error::last_os_error())
        } else {
            Err(io::Error::new(io::ErrorKind::WriteZero, "short CAN write"))
        }
    }

    /// Receive one frame (blocks).
    pub fn recv(&self) -> io::Result<Frame> {
        // SAFETY: can_frame is plain old data; all-zero is a valid value.
        let mut f: libc::can_frame = unsafe { std::mem::zeroed() };
        // SAFETY: reads at most one can_frame into `f`.
        let r = unsafe {
            libc::read(
                self.fd.as_raw_fd(),
                (&mut f as *mut libc::can_frame).cast(),
                std::mem::size_of::<libc::can_frame>(),
            )
        };
        if r < 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(Frame { id: f.can_id & libc::CAN_SFF_MASK, len: f.can_dlc.min(8), data: f.data })
    }

    /// Wait until a frame can be read, at most `timeout_ms`; `false` on timeout.
    pub fn wait_readable(&self, timeout_ms: i32) -> io::Result<bool> {
        let mut p = libc::pollfd { fd: self.fd.as_raw_fd(), events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd.
        let r = check(unsafe { libc::poll(&mut p, 1, timeout_ms) })?;
        Ok(r > 0)
    }

    /// The kernel's receive timestamp of the last frame read (CLOCK_REALTIME), ns.
    pub fn last_rx_timestamp_ns(&self) -> io::Result<u64> {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: SIOCGSTAMPNS fills one timespec.
        check(unsafe { libc::ioctl(self.fd.as_raw_fd(), SIOCGSTAMPNS as _, &mut ts) })?;
        Ok(ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worst_case_frame_lengths() {
        assert_eq!(frame_bits_worst_case(8), 135);
        assert_eq!(frame_bits_worst_case(0), 55);
        assert_eq!(frame_bits_worst_case(1), 65);
        assert_eq!(frame_bits_worst_case(4), 95);
        assert_eq!(frame_bits_worst_case(6), 115);
    }

    #[test]
    fn one_joint_at_1khz_1mbit() {
        // 135 (SYNC) + 2.7 (exod heartbeat / 50) + 540 (4 PDOs) + 5.4 (2 heartbeats / 50).
        let l = bus_load(1, 0.001, 1e6);
        assert!((l - 0.6831).abs() < 1e-4, "{l}");
        assert_eq!(BusPlan::WORST_CASE.max_joints(0.001, 1e6, 1.0), 1);
        assert!(bus_load(2, 0.001, 1e6) > 1.0);
        // At their real lengths two joints fit (barely).
        assert_eq!(BusPlan::WIRE_CONTRACT.max_joints(0.001, 1e6, 1.0), 2);
        assert!(bus_load(1, 0.0, 1e6).is_infinite());
    }
}
