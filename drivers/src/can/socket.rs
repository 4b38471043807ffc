//! [`CanBus`] on a SocketCAN raw socket (`can0`, `vcan0`): non-blocking, error frames
//! enabled, kernel receive timestamps (`SO_TIMESTAMPNS`) carried over to the monotonic clock,
//! and a nanosecond `ppoll` for the in-period deadline. Nothing here allocates after
//! [`SocketCanBus::open`].
//!
//! Only Linux with AF_CAN can open one; everything above this module is tested without it
//! through [`MemBus`](super::bus::MemBus).

use std::io;
use std::os::fd::{AsFd, AsRawFd};
use std::time::UNIX_EPOCH;

use nix::poll::{PollFd, PollFlags};
use nix::sys::time::TimeSpec;
use nix::time::{clock_gettime, ClockId};
use socketcan::{CanSocket, Socket, SocketOptions};

use super::bus::{BusIoError, CanBus, RxFrame};
use crate::canopen::CanFrame;

/// Every SocketCAN error class (`CAN_ERR_MASK`): bus-off, controller problems, restarts, ...
pub const ALL_ERROR_CLASSES: u32 = 0x1FFF_FFFF;

/// The oldest a received frame is taken to be, ns: far beyond any healthy queueing (one cycle),
/// below the default heartbeat timeout (0.25 s).
const MAX_RX_AGE_NS: u64 = 100_000_000;

/// The monotonic clock, ns.
pub fn monotonic_ns() -> u64 {
    clock_gettime(ClockId::CLOCK_MONOTONIC).map(timespec_ns).unwrap_or(0)
}

/// The wall clock (CLOCK_REALTIME), ns since the Unix epoch.
pub fn realtime_ns() -> u64 {
    clock_gettime(ClockId::CLOCK_REALTIME).map(timespec_ns).unwrap_or(0)
}

fn timespec_ns(t: TimeSpec) -> u64 {
    (t.tv_sec().max(0) as u64).saturating_mul(1_000_000_000).saturating_add(t.tv_nsec().max(0) as u64)
}

/// Options for [`SocketCanBus::open_with`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SocketOpts {
    /// Error classes delivered as error frames (0: none).
    pub error_mask: u32,
    /// Receive the frames this socket sends itself.
    pub recv_own: bool,
}

impl Default for SocketOpts {
    fn default() -> Self {
        Self { error_mask: ALL_ERROR_CLASSES, recv_own: false }
    }
}

/// A non-blocking raw CAN socket behind [`CanBus`].
#[derive(Debug)]
pub struct SocketCanBus {
    sock: CanSocket,
    ifname: String,
}

fn errno(e: &io::Error) -> i32 {
    e.raw_os_error().unwrap_or(nix::libc::EIO)
}

/// The codec's frame from the kernel's.
fn from_socketcan(f: &socketcan::CanFrame) -> CanFrame {
    let raw: &nix::libc::can_frame = f.as_ref();
    CanFrame { id: raw.can_id, len: raw.can_dlc.min(8), data: raw.data }
}

/// The kernel's frame from the codec's (flags in the id are kept: an error frame stays one).
fn to_socketcan(f: &CanFrame) -> socketcan::CanFrame {
    let mut raw = socketcan::frame::can_frame_default();
    raw.can_id = f.id;
    raw.can_dlc = f.len.min(8);
    raw.data = f.data;
    for b in raw.data.iter_mut().skip(usize::from(raw.can_dlc)) {
        *b = 0;
    }
    socketcan::CanFrame::from(raw)
}

impl SocketCanBus {
    /// Opens `ifname` with every error class enabled and without receiving its own frames.
    pub fn open(ifname: &str) -> io::Result<Self> {
        Self::open_with(ifname, SocketOpts::default())
    }

    /// Opens `ifname` non-blocking with receive timestamps and `opts`.
    pub fn open_with(ifname: &str, opts: SocketOpts) -> io::Result<Self> {
        let sock = CanSocket::open(ifname)?;
        sock.set_nonblocking(true)?;
        sock.set_error_filter(opts.error_mask)?;
        sock.set_recv_own_msgs(opts.recv_own)?;
        sock.set_recv_timestamp(true)?;
        Ok(Self { sock, ifname: ifname.to_string() })
    }

    /// The interface name.
    pub fn interface(&self) -> &str {
        &self.ifname
    }

    /// The raw file descriptor (to poll several sockets at once).
    pub fn raw_fd(&self) -> i32 {
        self.sock.as_raw_fd()
    }

    /// The next frame with its kernel receive time on the wall clock (ns since the epoch),
    /// or `None` if nothing is waiting.
    pub fn try_recv_wall(&mut self) -> Result<Option<(CanFrame, u64)>, BusIoError> {
        match self.sock.read_frame_with_timestamps() {
            Ok((f, ts)) => {
                let wall = ts
                    .socket
                    .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                    .map(|d| d.as_nanos() as u64)
                    .unwrap_or_else(realtime_ns);
                Ok(Some((from_socketcan(&f), wall)))
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock || e.kind() == io::ErrorKind::Interrupted => Ok(None),
            Err(e) => Err(BusIoError::Receive(errno(&e))),
        }
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusIoError> {
        self.sock.write_frame(&to_socketcan(frame)).map_err(|e| BusIoError::Send(errno(&e)))
    }

    fn try_recv(&mut self) -> Result<Option<RxFrame>, BusIoError> {
        let Some((frame, wall)) = self.try_recv_wall()? else {
            return Ok(None);
        };
        // Carry the kernel's wall-clock arrival time over to the monotonic clock. The age is
        // bounded: a wall-clock step between arrival and read (NTP, `date -s`) must not make a
        // fresh heartbeat look an hour old (a false timeout); a backward step saturates at 0.
        // A frame really older than the bound only follows a stall the overrun stop has
        // already acted on.
        let mono = monotonic_ns();
        let age = realtime_ns().saturating_sub(wall).min(MAX_RX_AGE_NS);
        Ok(Some(RxFrame { frame, t_ns: mono.saturating_sub(age) }))
    }

    fn wait(&mut self, deadline_ns: u64) -> Result<(), BusIoError> {
        let now = monotonic_ns();
        if now >= deadline_ns {
            return Ok(());
        }
        let left = deadline_ns - now;
        let ts = TimeSpec::new((left / 1_000_000_000) as _, (left % 1_000_000_000) as _);
        let mut fds = [PollFd::new(self.sock.as_fd(), PollFlags::POLLIN)];
        match nix::poll::ppoll(&mut fds, Some(ts), None) {
            Ok(_) | Err(nix::errno::Errno::EINTR) => Ok(()),
            Err(e) => Err(BusIoError::Receive(e as i32)),
        }
    }

    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// Waits until one of `buses` has a frame waiting or `timeout_ns` passed (for tools that
/// serve several sockets from one thread; allocates).
pub fn wait_readable(buses: &[&SocketCanBus], timeout_ns: u64) -> Result<(), BusIoError> {
    let ts = TimeSpec::new((timeout_ns / 1_000_000_000) as _, (timeout_ns % 1_000_000_000) as _);
    let mut fds: Vec<PollFd<'_>> = buses.iter().map(|b| PollFd::new(b.sock.as_fd(), PollFlags::POLLIN)).collect();
    match nix::poll::ppoll(&mut fds, Some(ts), None) {
        Ok(_) | Err(nix::errno::Errno::EINTR) => Ok(()),
        Err(e) => Err(BusIoError::Receive(e as i32)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_convert_both_ways() {
        for f in [
            CanFrame::from_array(0x181, [1, 2, 3, 4, 5, 6]),
            CanFrame::from_array(0x080, []),
            CanFrame::from_array(crate::canopen::CAN_ERR_FLAG | 0x40, [0; 8]),
        ] {
            assert_eq!(from_socketcan(&to_socketcan(&f)), f);
        }
        assert!(monotonic_ns() > 0 && realtime_ns() > 1_600_000_000_000_000_000);
    }

    #[test]
    fn opening_a_missing_interface_fails_cleanly() {
        // This host may have no AF_CAN at all; either way it is an error, not a panic.
        assert!(SocketCanBus::open("exo-no-such-if").is_err());
    }
}
