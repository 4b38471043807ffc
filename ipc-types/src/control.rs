//! exod's command socket: how commands reach exod with the kernel's word on who sent them.
//!
//! A unix `SOCK_SEQPACKET` socket at [`Domain::socket_path`](crate::domain::Domain::socket_path)
//! (`<runtime_dir>/exod.<prefix>.sock`, mode 0660, group exo). Every packet is one payload of
//! this crate, its type given by its length (all distinct, pinned in `tests/layout.rs`) and
//! checked by its leading `protocol_version`:
//!
//! | direction | packet | when |
//! |---|---|---|
//! | client → exod | [`Command`] (192 B) | any time; [`CommandKind::Watch`](crate::CommandKind::Watch) subscribes this connection |
//! | exod → client | [`CommandReply`] (112 B) | one per command, in order |
//! | exod → client | [`JointGains`] (336 B) | one per joint asked for, before the reply that accepts a [`CommandKind::GetGains`](crate::CommandKind::GetGains) |
//! | exod → client | [`StateSample`] (1024 B) | every [`WATCH_PERIOD_MS`] after `watch` |
//! | exod → client | [`Event`] (152 B) | every event after `watch` |
//! | exod → client | [`LoggerStatus`] (136 B) | after `watch` exo-logger's latest (if one came in the last [`LOGGER_STATUS_FRESH_MS`]), then each one exod receives |
//!
//! exod reads the peer's uid, gid and pid (`SO_PEERCRED`) and supplementary groups
//! (`SO_PEERGROUPS`) from the kernel when it accepts the connection: what the payload says
//! about its sender (`origin`) is only a label. Every socket here is non-blocking: exod's bus
//! thread never waits for a client, a full client queue loses packets (a state `sequence` gap
//! shows it) and never stalls exod.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
use std::path::Path;
use std::time::Duration;

use crate::{Command, CommandReply, Event, JointGains, LoggerStatus, StateSample};

/// Period of the state samples exod streams to a watching connection (100 Hz: a display's
/// rate; the 1 kHz stream is iceoryx2's `state` service).
pub const WATCH_PERIOD_MS: u64 = 10;

/// A watcher gets exo-logger's latest status at once only if exod received it this recently
/// (the logger publishes one every second): an older one is from a logger that is gone.
pub const LOGGER_STATUS_FRESH_MS: u64 = 3000;

/// Largest packet on the socket (a [`StateSample`]); receive buffers need this much.
pub const MAX_PACKET: usize = core::mem::size_of::<StateSample>();

/// A payload that travels on the socket as its raw bytes.
///
/// # Safety
/// The type is `#[repr(C)]`, `Copy`, has no implicit padding (pinned in `tests/layout.rs`) and
/// every bit pattern is a valid value (integers, floats and byte arrays only).
pub unsafe trait Packet: Copy {
    /// The payload's bytes.
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: the trait's contract: no padding, so every byte is initialised.
        unsafe { core::slice::from_raw_parts((self as *const Self).cast::<u8>(), core::mem::size_of::<Self>()) }
    }

    /// The payload in `bytes`, if they are exactly its size.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != core::mem::size_of::<Self>() {
            return None;
        }
        // SAFETY: the length matches and every bit pattern is valid (the trait's contract).
        Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}

// SAFETY: all six are repr(C), integers/floats/byte arrays only, no implicit padding
// (compile-time size pins in lib.rs, offsets in tests/layout.rs).
unsafe impl Packet for Command {}
// SAFETY: as above.
unsafe impl Packet for CommandReply {}
// SAFETY: as above.
unsafe impl Packet for StateSample {}
// SAFETY: as above.
unsafe impl Packet for Event {}
// SAFETY: as above.
unsafe impl Packet for LoggerStatus {}
// SAFETY: as above.
unsafe impl Packet for JointGains {}

/// What a client received from exod.
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(clippy::large_enum_variant)] // one at a time, on the stack of a client
pub enum FromExod {
    /// The answer to one command.
    Reply(CommandReply),
    /// A state sample (watching connections).
    State(StateSample),
    /// An event (watching connections).
    Event(Event),
    /// exo-logger's status, as exod received it (watching connections).
    Logger(LoggerStatus),
    /// One joint's gains (the answer to a `get_gains`, before its reply).
    Gains(JointGains),
}

impl FromExod {
    /// Decodes one packet by its length. `None` for anything else (a packet of another
    /// protocol version has another length or is caught by `has_current_protocol`).
    pub fn decode(bytes: &[u8]) -> Option<FromExod> {
        match bytes.len() {
            n if n == core::mem::size_of::<CommandReply>() => CommandReply::from_bytes(bytes).map(FromExod::Reply),
            n if n == core::mem::size_of::<StateSample>() => StateSample::from_bytes(bytes).map(FromExod::State),
            n if n == core::mem::size_of::<Event>() => Event::from_bytes(bytes).map(FromExod::Event),
            n if n == core::mem::size_of::<LoggerStatus>() => LoggerStatus::from_bytes(bytes).map(FromExod::Logger),
            n if n == core::mem::size_of::<JointGains>() => JointGains::from_bytes(bytes).map(FromExod::Gains),
            _ => None,
        }
    }
}

/// A peer's identity, as the kernel reported it when the connection was made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    /// Process id.
    pub pid: u32,
    /// User id.
    pub uid: u32,
    /// Primary group id.
    pub gid: u32,
    /// Supplementary group ids (`SO_PEERGROUPS`).
    pub groups: Vec<u32>,
}

impl Peer {
    /// Whether the peer is a member of group `gid` (primary or supplementary).
    pub fn in_group(&self, gid: u32) -> bool {
        self.gid == gid || self.groups.contains(&gid)
    }
}

fn cvt(rc: libc::c_int) -> std::io::Result<libc::c_int> {
    if rc < 0 {
        Err(std::io::Error::last_os_error())
    } else {
        Ok(rc)
    }
}

fn sockaddr(path: &Path) -> std::io::Result<(libc::sockaddr_un, libc::socklen_t)> {
    let bytes = path.as_os_str().as_bytes();
    let mut addr: libc::sockaddr_un = unsafe { core::mem::zeroed() };
    if bytes.len() >= addr.sun_path.len() {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "socket path too long"));
    }
    addr.sun_family = libc::AF_UNIX as libc::sa_family_t;
    for (dst, src) in addr.sun_path.iter_mut().zip(bytes) {
        *dst = *src as libc::c_char;
    }
    let len = core::mem::size_of::<libc::sa_family_t>() + bytes.len() + 1;
    Ok((addr, len as libc::socklen_t))
}

fn seqpacket() -> std::io::Result<OwnedFd> {
    // SAFETY: socket() returns a new descriptor or -1.
    let fd = cvt(unsafe {
        libc::socket(libc::AF_UNIX, libc::SOCK_SEQPACKET | libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC, 0)
    })?;
    // SAFETY: fd is a fresh descriptor we own.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

/// Waits until `fd` is readable or `timeout` passes (`poll`). Returns whether it is.
fn wait_readable(fd: &OwnedFd, timeout: Duration) -> std::io::Result<bool> {
    let mut p = libc::pollfd { fd: fd.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    // SAFETY: one valid pollfd.
    match unsafe { libc::poll(&mut p, 1, ms) } {
        n if n < 0 => {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                Ok(false)
            } else {
                Err(e)
            }
        }
        0 => Ok(false),
        _ => Ok(true),
    }
}

/// One end of a connection on the command socket. Non-blocking.
#[derive(Debug)]
pub struct Socket {
    fd: OwnedFd,
}

/// Outcome of [`Socket::recv`].
#[derive(Debug, PartialEq, Eq)]
pub enum Received {
    /// A packet of this many bytes is in the buffer.
    Packet(usize),
    /// Nothing waiting.
    Nothing,
    /// The peer closed the connection.
    Closed,
}

impl AsRawFd for Socket {
    /// The descriptor, for a client's own `poll`/`epoll` loop (it is non-blocking).
    fn as_raw_fd(&self) -> std::os::fd::RawFd {
        self.fd.as_raw_fd()
    }
}

impl Socket {
    /// Connects to the command socket at `path`. Never waits: a listener whose backlog is full
    /// gives `WouldBlock`.
    pub fn connect(path: &Path) -> std::io::Result<Socket> {
        let fd = seqpacket()?;
        let (addr, len) = sockaddr(path)?;
        // SAFETY: addr is a valid sockaddr_un of length len.
        cvt(unsafe { libc::connect(fd.as_raw_fd(), (&addr as *const libc::sockaddr_un).cast(), len) })?;
        Ok(Socket { fd })
    }

    /// Sends one packet without waiting. `Ok(false)`: the peer's queue is full, nothing sent.
    pub fn send(&self, packet: &impl Packet) -> std::io::Result<bool> {
        let bytes = packet.as_bytes();
        // SAFETY: bytes is a valid buffer of its length.
        let n = unsafe {
            libc::send(self.fd.as_raw_fd(), bytes.as_ptr().cast(), bytes.len(), libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL)
        };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            return if e.kind() == std::io::ErrorKind::WouldBlock { Ok(false) } else { Err(e) };
        }
        Ok(true)
    }

    /// Receives one packet into `buf` without waiting. A packet longer than `buf` is cut
    /// (`MSG_TRUNC` reports its real length, which then exceeds `buf.len()`).
    pub fn recv(&self, buf: &mut [u8]) -> std::io::Result<Received> {
        // SAFETY: buf is a valid, writable buffer of its length.
        let n = unsafe {
            libc::recv(self.fd.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len(), libc::MSG_DONTWAIT | libc::MSG_TRUNC)
        };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            return if e.kind() == std::io::ErrorKind::WouldBlock { Ok(Received::Nothing) } else { Err(e) };
        }
        Ok(if n == 0 { Received::Closed } else { Received::Packet(n as usize) })
    }

    /// Waits until a packet (or the end of the connection) can be received, at most `timeout`.
    pub fn wait_readable(&self, timeout: Duration) -> std::io::Result<bool> {
        wait_readable(&self.fd, timeout)
    }

    /// The peer's credentials as the kernel recorded them at `connect`.
    pub fn peer(&self) -> std::io::Result<Peer> {
        let fd = self.fd.as_raw_fd();
        let mut cred: libc::ucred = unsafe { core::mem::zeroed() };
        let mut len = core::mem::size_of::<libc::ucred>() as libc::socklen_t;
        // SAFETY: cred is a valid out-buffer of len bytes.
        cvt(unsafe {
            libc::getsockopt(fd, libc::SOL_SOCKET, libc::SO_PEERCRED, (&mut cred as *mut libc::ucred).cast(), &mut len)
        })?;
        let mut groups = vec![0 as libc::gid_t; 64];
        loop {
            let mut len = (groups.len() * core::mem::size_of::<libc::gid_t>()) as libc::socklen_t;
            // SAFETY: groups is a valid out-buffer of len bytes.
            let rc = unsafe {
                libc::getsockopt(fd, libc::SOL_SOCKET, libc::SO_PEERGROUPS, groups.as_mut_ptr().cast(), &mut len)
            };
            if rc == 0 {
                groups.truncate(len as usize / core::mem::size_of::<libc::gid_t>());
                break;
            }
            let e = std::io::Error::last_os_error();
            // ERANGE: len now says how much is needed.
            if e.raw_os_error() == Some(libc::ERANGE) && (len as usize) > groups.len() * 4 {
                groups.resize(len as usize / core::mem::size_of::<libc::gid_t>(), 0);
                continue;
            }
            return Err(e);
        }
        Ok(Peer { pid: cred.pid as u32, uid: cred.uid, gid: cred.gid, groups })
    }
}

/// exod's listening command socket. Non-blocking.
#[derive(Debug)]
pub struct Listener {
    fd: OwnedFd,
}

impl Listener {
    /// Binds `path` (removing a stale socket file first: the caller holds the prefix lock, so no
    /// other exod can be listening there), makes it mode `mode` and listens.
    pub fn bind(path: &Path, mode: u32) -> std::io::Result<Listener> {
        use std::os::unix::fs::{FileTypeExt, PermissionsExt};
        if let Ok(meta) = std::fs::symlink_metadata(path) {
            if !meta.file_type().is_socket() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    format!("{} exists and is not a socket", path.display()),
                ));
            }
            std::fs::remove_file(path)?;
        }
        let fd = seqpacket()?;
        let (addr, len) = sockaddr(path)?;
        // SAFETY: addr is a valid sockaddr_un of length len.
        cvt(unsafe { libc::bind(fd.as_raw_fd(), (&addr as *const libc::sockaddr_un).cast(), len) })?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))?;
        // SAFETY: fd is a bound socket.
        cvt(unsafe { libc::listen(fd.as_raw_fd(), 64) })?;
        Ok(Listener { fd })
    }

    /// Accepts one waiting connection, if any, without waiting.
    pub fn accept(&self) -> std::io::Result<Option<Socket>> {
        // SAFETY: accept4 with null address pointers returns a new descriptor or -1.
        let fd = unsafe {
            libc::accept4(
                self.fd.as_raw_fd(),
                core::ptr::null_mut(),
                core::ptr::null_mut(),
                libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC,
            )
        };
        if fd < 0 {
            let e = std::io::Error::last_os_error();
            return match e.raw_os_error() {
                Some(libc::EAGAIN) => Ok(None),
                // The client gave up between connect and accept: nothing to do.
                Some(libc::ECONNABORTED | libc::EPROTO | libc::EINTR) => Ok(None),
                _ => Err(e),
            };
        }
        // SAFETY: fd is a fresh descriptor we own.
        Ok(Some(Socket { fd: unsafe { OwnedFd::from_raw_fd(fd) } }))
    }
}

/// Connections the [`Server`] keeps at once; one more is told `busy` and closed.
pub const MAX_CONNECTIONS: usize = 64;
/// Connections one user may hold at once: no single user can crowd out the others' `stop`.
pub const MAX_CONNECTIONS_PER_USER: usize = 8;
/// Packets taken from one connection per [`Server::poll`]: a flooding client gets its share of
/// the bus thread, never all of it.
pub const MAX_PACKETS_PER_POLL: usize = 8;

/// One connection of a [`Server`], for as long as it is open: a later connection in the same
/// slot has another id, so a reply that comes late never reaches another client.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConnId {
    slot: usize,
    generation: u64,
}

#[derive(Debug)]
struct Conn {
    socket: Socket,
    peer: Peer,
    generation: u64,
    /// Nothing more is read from it until [`Server::release`].
    held: bool,
    watching: bool,
    /// Sample time (`monotonic_ns`) from which the next state sample goes to a watcher.
    next_state_ns: u64,
}

/// What [`Server`] counted (for exod's status and the tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServerCounters {
    /// Connections accepted.
    pub accepted: u64,
    /// Connections refused (too many, or the peer's credentials unreadable).
    pub refused: u64,
    /// Packets not delivered because a client's queue was full.
    pub dropped: u64,
    /// Packets received that were not a [`Command`] (wrong length).
    pub malformed: u64,
}

/// exod's end of the command socket: accepts connections with the kernel's identity of each
/// peer, takes commands, answers them and streams state and events to watchers. Every call is
/// non-blocking and bounded (see [`MAX_PACKETS_PER_POLL`], [`MAX_CONNECTIONS`]).
#[derive(Debug)]
pub struct Server {
    listener: Listener,
    conns: Vec<Option<Conn>>,
    counters: ServerCounters,
    buf: Box<[u8; MAX_PACKET + 1]>,
    generations: u64,
}

impl Server {
    /// Binds the command socket at `path`, mode 0660 (the runtime directory's group may
    /// connect). The caller holds the prefix lock.
    pub fn bind(path: &Path) -> std::io::Result<Server> {
        Ok(Server {
            listener: Listener::bind(path, 0o660)?,
            conns: (0..MAX_CONNECTIONS).map(|_| None).collect(),
            counters: ServerCounters::default(),
            buf: Box::new([0; MAX_PACKET + 1]),
            generations: 0,
        })
    }

    /// What was counted so far.
    pub fn counters(&self) -> ServerCounters {
        self.counters
    }

    /// Open connections.
    pub fn connections(&self) -> usize {
        self.conns.iter().flatten().count()
    }

    /// The peer of connection `id`.
    pub fn peer(&self, id: ConnId) -> Option<&Peer> {
        self.conn(id).map(|c| &c.peer)
    }

    fn conn(&self, id: ConnId) -> Option<&Conn> {
        self.conns.get(id.slot)?.as_ref().filter(|c| c.generation == id.generation)
    }

    fn conn_mut(&mut self, id: ConnId) -> Option<&mut Conn> {
        self.conns.get_mut(id.slot)?.as_mut().filter(|c| c.generation == id.generation)
    }

    /// Reads nothing more from connection `id` until [`Server::release`]: for a command answered
    /// later (by exod's control thread), so that the connection's next command, which may be
    /// answered at once, waits in the client's own socket queue instead of overtaking it. Every
    /// connection gets one reply per command, in the order it sent them.
    pub fn hold(&mut self, id: ConnId) {
        if let Some(c) = self.conn_mut(id) {
            c.held = true;
        }
    }

    /// Reads connection `id` again (its held command was answered).
    pub fn release(&mut self, id: ConnId) {
        if let Some(c) = self.conn_mut(id) {
            c.held = false;
        }
    }

    /// Accepts what connects, then takes up to [`MAX_PACKETS_PER_POLL`] commands from every
    /// connection not held and hands each to `on_command`, which answers it (now, with
    /// [`Server::reply`], or later, having [held](Server::hold) the connection). A packet that is not a command is answered with
    /// `protocol_mismatch` (request id 0); a closed connection is dropped. Returns the number
    /// of commands taken.
    pub fn poll(&mut self, mut on_command: impl FnMut(&mut Server, ConnId, Command)) -> usize {
        self.accept_all();
        let mut taken = 0;
        for i in 0..self.conns.len() {
            for _ in 0..MAX_PACKETS_PER_POLL {
                let Some(conn) = self.conns[i].as_ref().filter(|c| !c.held) else { break };
                let id = ConnId { slot: i, generation: conn.generation };
                match conn.socket.recv(&mut self.buf[..]) {
                    Ok(Received::Packet(n)) => match Command::from_bytes(&self.buf[..n.min(self.buf.len())]) {
                        Some(cmd) if n == core::mem::size_of::<Command>() => {
                            taken += 1;
                            on_command(self, id, cmd);
                        }
                        _ => {
                            self.counters.malformed += 1;
                            let text = format!(
                                "a packet of {n} bytes is not a command of protocol {} ({} bytes)",
                                crate::PROTOCOL_VERSION,
                                core::mem::size_of::<Command>()
                            );
                            self.reply(id, &CommandReply::reject(0, crate::ReasonCode::ProtocolMismatch, &text));
                        }
                    },
                    Ok(Received::Nothing) => break,
                    Ok(Received::Closed) | Err(_) => {
                        self.conns[i] = None;
                        break;
                    }
                }
            }
        }
        taken
    }

    fn accept_all(&mut self) {
        // Bounded: at most one round of MAX_CONNECTIONS accepts per poll.
        for _ in 0..MAX_CONNECTIONS {
            let socket = match self.listener.accept() {
                Ok(Some(s)) => s,
                Ok(None) | Err(_) => return,
            };
            self.counters.accepted += 1;
            let peer = match socket.peer() {
                Ok(p) => p,
                Err(_) => {
                    self.counters.refused += 1;
                    continue;
                }
            };
            let same_user = self.conns.iter().flatten().filter(|c| c.peer.uid == peer.uid).count();
            let free = self.conns.iter().position(Option::is_none);
            let why = if same_user >= MAX_CONNECTIONS_PER_USER {
                Some(format!("uid {} already holds {MAX_CONNECTIONS_PER_USER} connections", peer.uid))
            } else if free.is_none() {
                Some(format!("exod already serves {MAX_CONNECTIONS} connections"))
            } else {
                None
            };
            match (why, free) {
                (None, Some(slot)) => {
                    self.generations += 1;
                    let generation = self.generations;
                    self.conns[slot] =
                        Some(Conn { socket, peer, generation, held: false, watching: false, next_state_ns: 0 });
                }
                (why, _) => {
                    self.counters.refused += 1;
                    let text = why.unwrap_or_default();
                    let _ = socket.send(&CommandReply::reject(0, crate::ReasonCode::Busy, &text));
                }
            }
        }
    }

    /// Sends one joint's gains on connection `id` (before the reply to its `get_gains`).
    pub fn send_gains(&mut self, id: ConnId, gains: &JointGains) {
        if self.conn(id).is_some() {
            self.send_to(id.slot, gains);
        }
    }

    /// Sends `reply` on connection `id` (dropped, and counted, if its queue is full).
    pub fn reply(&mut self, id: ConnId, reply: &CommandReply) {
        if self.conn(id).is_some() {
            self.send_to(id.slot, reply);
        }
    }

    /// Makes connection `id` a watcher: it gets the state stream and every event from now on.
    pub fn watch(&mut self, id: ConnId) {
        if let Some(c) = self.conn_mut(id) {
            c.watching = true;
        }
    }

    /// Hands state sample `s` to every watcher due one ([`WATCH_PERIOD_MS`] apart in sample
    /// time).
    pub fn publish_state(&mut self, s: &StateSample) {
        for i in 0..self.conns.len() {
            let due = matches!(&self.conns[i], Some(c) if c.watching && s.monotonic_ns >= c.next_state_ns);
            if due {
                self.send_to(i, s);
                if let Some(c) = &mut self.conns[i] {
                    c.next_state_ns = s.monotonic_ns + WATCH_PERIOD_MS * 1_000_000;
                }
            }
        }
    }

    /// Hands event `e` to every watcher.
    pub fn publish_event(&mut self, e: &Event) {
        self.send_to_watchers(e);
    }

    /// Hands exo-logger's status `l` to every watcher.
    pub fn publish_logger_status(&mut self, l: &LoggerStatus) {
        self.send_to_watchers(l);
    }

    /// Sends exo-logger's status `l` on connection `id` (a new watcher).
    pub fn send_logger_status(&mut self, id: ConnId, l: &LoggerStatus) {
        if self.conn(id).is_some() {
            self.send_to(id.slot, l);
        }
    }

    fn send_to_watchers(&mut self, packet: &impl Packet) {
        for i in 0..self.conns.len() {
            if matches!(&self.conns[i], Some(c) if c.watching) {
                self.send_to(i, packet);
            }
        }
    }

    fn send_to(&mut self, i: usize, packet: &impl Packet) {
        let Some(Some(c)) = self.conns.get(i) else { return };
        match c.socket.send(packet) {
            Ok(true) => {}
            Ok(false) => self.counters.dropped += 1,
            Err(_) => self.conns[i] = None,
        }
    }
}
