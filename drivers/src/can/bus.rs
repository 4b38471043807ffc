//! The one seam between [`CanRig`](super::CanRig) and a CAN interface: [`CanBus`], with the
//! SocketCAN implementation in [`super::socket`] and an in-memory one here ([`MemBus`]) that
//! lets the whole rig (bring-up, cycles, faults) run on a host without AF_CAN, on a virtual
//! clock, against an emulated drive and encoder (any [`MemPeer`], e.g.
//! [`RigEmulator`](super::emu::RigEmulator)).

use std::collections::VecDeque;

use crate::canopen::CanFrame;

/// A received frame and when it arrived (monotonic clock of the bus, ns).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RxFrame {
    /// The frame.
    pub frame: CanFrame,
    /// Arrival time on the bus's monotonic clock ([`CanBus::now_ns`]), ns. On SocketCAN this
    /// is the kernel's receive timestamp (`SO_TIMESTAMPNS`) carried over to the monotonic
    /// clock, so a frame that waited in the socket queue keeps its real arrival time.
    pub t_ns: u64,
}

/// An OS error from the bus: the errno (ENOBUFS, ENETDOWN, ...).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum BusIoError {
    /// Sending failed; the frame was not queued.
    #[error("send failed (errno {0})")]
    Send(i32),
    /// Receiving or waiting failed.
    #[error("receive failed (errno {0})")]
    Receive(i32),
}

/// A CAN interface as the rig uses it: non-blocking send and receive, a bounded wait, and a
/// monotonic clock. Implementations must not allocate in any of these methods.
pub trait CanBus {
    /// Queues one frame for sending without blocking. A frame that cannot be queued is
    /// dropped and reported; the caller never retries it later.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusIoError>;

    /// The next received frame, or `None` if none is waiting. Never blocks.
    fn try_recv(&mut self) -> Result<Option<RxFrame>, BusIoError>;

    /// Blocks until a frame is waiting or the monotonic clock reaches `deadline_ns`, whichever
    /// comes first (returns at once if the deadline has passed). May return early.
    fn wait(&mut self, deadline_ns: u64) -> Result<(), BusIoError>;

    /// The bus's monotonic clock, ns.
    fn now_ns(&self) -> u64;
}

/// The other side of a [`MemBus`]: whatever answers the master's frames (an emulated rig, a
/// scripted test peer).
pub trait MemPeer {
    /// A frame the master sent at `now_ns`; push any frames sent in reply to `out`.
    fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, out: &mut Vec<CanFrame>);

    /// Time passes (called at least every [`MemBus::tick_ns`]); push frames due by `now_ns`.
    fn tick(&mut self, now_ns: u64, out: &mut Vec<CanFrame>);
}

/// A peer that never says anything.
#[derive(Clone, Copy, Debug, Default)]
pub struct SilentPeer;

impl MemPeer for SilentPeer {
    fn on_frame(&mut self, _now_ns: u64, _frame: &CanFrame, _out: &mut Vec<CanFrame>) {}
    fn tick(&mut self, _now_ns: u64, _out: &mut Vec<CanFrame>) {}
}

/// Who put a frame on a [`MemBus`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    /// The master (the rig under test).
    Master,
    /// The peer.
    Peer,
    /// Injected by the test with [`MemBus::inject`].
    Injected,
}

/// One frame of a [`MemBus`]'s log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoggedFrame {
    /// Virtual time, ns.
    pub t_ns: u64,
    /// Who sent it.
    pub origin: Origin,
    /// The frame.
    pub frame: CanFrame,
}

/// An in-memory bus on a virtual clock: frames the master sends go to the peer at once, the
/// peer's answers arrive `latency_ns` later, and time only moves in [`CanBus::wait`] and
/// [`MemBus::advance_to`]. Every frame is logged in order (what a candump would show).
///
/// For tests and host-side tools; it allocates (the log, the queues).
#[derive(Debug)]
pub struct MemBus<P: MemPeer> {
    now: u64,
    rx: VecDeque<RxFrame>,
    out: Vec<CanFrame>,
    /// The peer.
    pub peer: P,
    /// Everything that was on the bus, in order.
    pub log: Vec<LoggedFrame>,
    /// Delay between a peer's frame and its arrival at the master, ns.
    pub latency_ns: u64,
    /// The longest step the clock takes before the peer is ticked again, ns.
    pub tick_ns: u64,
    /// The errno the next sends fail with (ENOBUFS = 105, ENETDOWN = 100), if set; the failed
    /// frames are not delivered.
    pub fail_sends: Option<i32>,
    /// While true, nothing reaches the peer and the peer's frames are lost (a cut bus).
    pub cut: bool,
    last_tick: u64,
}

impl<P: MemPeer> MemBus<P> {
    /// A bus at virtual time 0 with `peer` on the other side, 50 µs latency, 100 µs ticks.
    pub fn new(peer: P) -> Self {
        Self {
            now: 0,
            rx: VecDeque::new(),
            out: Vec::new(),
            peer,
            log: Vec::new(),
            latency_ns: 50_000,
            tick_ns: 100_000,
            fail_sends: None,
            cut: false,
            last_tick: 0,
        }
    }

    fn deliver_peer_output(&mut self) {
        let t = self.now + self.latency_ns;
        for f in self.out.drain(..) {
            if self.cut {
                continue;
            }
            self.log.push(LoggedFrame { t_ns: t, origin: Origin::Peer, frame: f });
            self.rx.push_back(RxFrame { frame: f, t_ns: t });
        }
    }

    /// Puts `frame` in the master's receive queue now (an error frame, a foreign node).
    pub fn inject(&mut self, frame: CanFrame) {
        self.log.push(LoggedFrame { t_ns: self.now, origin: Origin::Injected, frame });
        self.rx.push_back(RxFrame { frame, t_ns: self.now });
    }

    /// Moves the clock forward to `t_ns` (never back), ticking the peer on the way.
    pub fn advance_to(&mut self, t_ns: u64) {
        while self.now < t_ns {
            let step = (t_ns - self.now).min(self.tick_ns.max(1));
            self.now += step;
            if self.now - self.last_tick >= self.tick_ns || self.now == t_ns {
                self.last_tick = self.now;
                let mut out = core::mem::take(&mut self.out);
                self.peer.tick(self.now, &mut out);
                self.out = out;
                self.deliver_peer_output();
            }
        }
    }

    /// The frames the master sent, in order.
    pub fn sent_by_master(&self) -> impl Iterator<Item = &LoggedFrame> {
        self.log.iter().filter(|l| l.origin == Origin::Master)
    }
}

impl<P: MemPeer> CanBus for MemBus<P> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusIoError> {
        if let Some(errno) = self.fail_sends {
            return Err(BusIoError::Send(errno));
        }
        self.log.push(LoggedFrame { t_ns: self.now, origin: Origin::Master, frame: *frame });
        if !self.cut {
            let mut out = core::mem::take(&mut self.out);
            self.peer.on_frame(self.now, frame, &mut out);
            self.out = out;
            self.deliver_peer_output();
        }
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<RxFrame>, BusIoError> {
        match self.rx.front() {
            Some(f) if f.t_ns <= self.now => Ok(self.rx.pop_front()),
            _ => Ok(None),
        }
    }

    fn wait(&mut self, deadline_ns: u64) -> Result<(), BusIoError> {
        while self.now < deadline_ns {
            if let Some(f) = self.rx.front() {
                if f.t_ns <= self.now {
                    return Ok(());
                }
                let t = f.t_ns.min(deadline_ns);
                self.advance_to(t);
                continue;
            }
            let t = (self.now + self.tick_ns).min(deadline_ns);
            self.advance_to(t);
        }
        Ok(())
    }

    fn now_ns(&self) -> u64 {
        self.now
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Echo;
    impl MemPeer for Echo {
        fn on_frame(&mut self, _now: u64, f: &CanFrame, out: &mut Vec<CanFrame>) {
            out.push(CanFrame { id: f.id + 1, ..*f });
        }
        fn tick(&mut self, _now: u64, _out: &mut Vec<CanFrame>) {}
    }

    #[test]
    fn frames_arrive_after_the_latency_and_time_moves_in_wait() {
        let mut bus = MemBus::new(Echo);
        bus.send(&CanFrame::from_array(0x100, [1])).unwrap();
        assert_eq!(bus.try_recv().unwrap(), None);
        bus.wait(1_000_000).unwrap();
        assert_eq!(bus.now_ns(), 50_000);
        let rx = bus.try_recv().unwrap().unwrap();
        assert_eq!((rx.frame.id, rx.t_ns), (0x101, 50_000));
        bus.wait(1_000_000).unwrap();
        assert_eq!(bus.now_ns(), 1_000_000);
        bus.fail_sends = Some(105);
        assert_eq!(bus.send(&CanFrame::from_array(0x100, [])), Err(BusIoError::Send(105)));
        assert_eq!(bus.log.len(), 2);
        bus.fail_sends = None;
        bus.cut = true;
        bus.send(&CanFrame::from_array(0x100, [])).unwrap();
        bus.wait(2_000_000).unwrap();
        assert_eq!(bus.try_recv().unwrap(), None);
    }
}
