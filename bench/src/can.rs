//! CAN: a minimal raw SocketCAN socket for the turnaround reference (`exo-can-echo`) and its
//! measurement (`exo-bench can-rtt`). The bus-load budget is exod's own,
//! `exo_drivers::can::config::BusPlan` (`exo-bench bus-load` prints it).

use std::ffi::CString;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};

use nix::libc;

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
