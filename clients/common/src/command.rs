//! Talking to exod over its command socket: commands and their replies, and the watched state
//! and event stream. Every client (exoctl, exo-monitor, exo-supervisor, a web HMI) uses
//! [`CommandSender`]; nothing else knows the socket.
//!
//! ```no_run
//! use exo_client_common::command::{CommandSender, DEFAULT_TIMEOUT};
//! use exo_ipc_types::{bus::Namespace, domain::Domain, Command, CommandKind};
//!
//! let domain = Domain::system(Namespace::default()).unwrap();
//! let mut exod = CommandSender::new(&domain, "my-hmi");
//! let reply = exod.send_and_wait(Command::new(CommandKind::Enable), DEFAULT_TIMEOUT).unwrap();
//! println!("{}", reply.reason_text());
//! exod.watch().unwrap(); // then: exod.next_packet() yields state (100 Hz) and events
//! ```
//!
//! exod learns who sends from the kernel (`SO_PEERCRED`), so the client's user decides what it
//! may do (docs/ipc.md, "Roles"); `origin` is only a label for people. The client in turn checks
//! that the process answering on the socket is the exod holding the prefix lock (the lock file
//! names its pid). A command is sent once: on a connected socket it waits in exod's queue even
//! if this process exits right after. A command sent while no exod listens is sent again every
//! [`RESEND_INTERVAL`] until one does or the caller gives up; one whose connection broke before
//! the reply is never sent again (it may have run).
//!
//! Every send stamps the command with the sender's `CLOCK_MONOTONIC`
//! ([`crate::clock::monotonic_ns`]): exod rejects a command older than its
//! `ipc.command_max_age_s`, so a stale command stream never moves the knee.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use exo_ipc_types::control::{FromExod, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::{effective_uid, user_name, Domain, DomainError};
use exo_ipc_types::{Command, CommandKind, CommandReply, Event, JointGains, LoggerStatus, ReasonCode, StateSample};

use crate::clock::monotonic_ns;

/// How often a command that reached no exod is sent again.
pub const RESEND_INTERVAL: Duration = Duration::from_millis(50);

/// Default reply timeout of the CLIs.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(2);

/// State samples and events kept for [`CommandSender::next_packet`] (4 s of watched state).
const STREAM_QUEUE: usize = 512;
/// Replies kept until their command is polled.
const MAX_KEPT_REPLIES: usize = 64;
/// Joint gains kept until their get-gains is answered (every joint, twice).
const MAX_KEPT_GAINS: usize = 2 * exo_ipc_types::MAX_JOINTS;

/// Why no reply was obtained.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// No exod listened on the socket at any attempt within the timeout.
    #[error("exod is not running (nothing listens on {socket} within {:.1} s)", .timeout.as_secs_f64())]
    NoServer {
        /// The socket.
        socket: String,
        /// How long we tried.
        timeout: Duration,
    },
    /// The command reached exod but no reply came within the timeout.
    #[error("exod is not answering (no reply within {:.1} s)", .0.as_secs_f64())]
    Timeout(Duration),
    /// exod closed the connection before it answered (it stopped or restarted): the command
    /// may or may not have run.
    #[error("exod closed the connection before answering (it stopped or restarted); check `exoctl status`")]
    Closed,
    /// This user may not connect to the socket at all.
    #[error(
        "permission denied on {socket}: user {user} may not talk to exod; only members of the socket's group \
         {group} (and root) may: sudo usermod -aG {group} {user}, then log in again"
    )]
    Permission {
        /// The socket.
        socket: String,
        /// This process's user.
        user: String,
        /// The socket's group.
        group: String,
    },
    /// The process on the socket is not the exod holding the prefix lock.
    #[error("the process answering on {socket} (pid {pid}) is not the exod holding {lock} ({holder})")]
    Impostor {
        /// The socket.
        socket: String,
        /// The peer's pid.
        pid: u32,
        /// The lock file.
        lock: String,
        /// What the lock says.
        holder: String,
    },
    /// The runtime directory or the lock file could not be read.
    #[error(transparent)]
    Domain(#[from] DomainError),
    /// The socket failed.
    #[error("exod's command socket {socket}: {source}")]
    Socket {
        /// The socket.
        socket: String,
        /// Why.
        source: std::io::Error,
    },
    /// exod accepted a get-gains but not every joint's gains arrived.
    #[error(
        "exod answered with {got} of {expected} joints' gains (its queue for this connection overflowed); ask again"
    )]
    Incomplete {
        /// Joints received.
        got: usize,
        /// Joints exod answered for.
        expected: usize,
    },
    /// exod refused this connection (too many clients): its reason.
    #[error("exod refused the connection: {0}")]
    Refused(String),
}

impl CommandError {
    /// Whether the error means "exod did not answer" (as opposed to a local failure or a
    /// refusal).
    pub fn is_not_running(&self) -> bool {
        matches!(self, CommandError::NoServer { .. } | CommandError::Timeout(_) | CommandError::Closed)
    }
}

/// The name of group `gid` from the group database, or the number as text.
fn group_name(gid: u32) -> String {
    nix::unistd::Group::from_gid(gid.into()).ok().flatten().map_or_else(|| gid.to_string(), |g| g.name)
}

/// A connection to exod that has been checked: the peer is the lock holder.
struct Connection {
    socket: Socket,
    session: u64,
    /// Requests sent on this connection and not answered yet.
    outstanding: Vec<u64>,
}

/// One client's connection to exod: commands with replies, and (after [`CommandSender::watch`])
/// the state and event stream. Create it once and keep it.
pub struct CommandSender {
    domain: Domain,
    origin: String,
    id_base: u64,
    counter: u64,
    conn: Option<Connection>,
    last_connect: Option<Instant>,
    /// Replies that arrived, by request id, and requests whose connection broke.
    replies: Vec<(u64, Result<CommandReply, ()>)>,
    /// Joint gains that arrived (before the reply to their get-gains), by request id.
    gains: Vec<JointGains>,
    stream: VecDeque<Watched>,
    watch_wanted: bool,
    refused: Option<String>,
    buf: Box<[u8; MAX_PACKET + 1]>,
}

impl CommandSender {
    /// A client of `domain`'s exod; commands go out with `origin` (e.g. `"exo-supervisor"`).
    /// Connects on first use.
    pub fn new(domain: &Domain, origin: &str) -> CommandSender {
        CommandSender {
            domain: domain.clone(),
            origin: origin.to_owned(),
            // pid in the high half: request ids of concurrent clients do not collide.
            id_base: u64::from(std::process::id()) << 32,
            counter: 0,
            conn: None,
            last_connect: None,
            replies: Vec::new(),
            gains: Vec::new(),
            stream: VecDeque::new(),
            watch_wanted: false,
            refused: None,
            buf: Box::new([0; MAX_PACKET + 1]),
        }
    }

    /// The origin written into every command.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The session id of the exod this client is connected to (from its lock), if connected.
    pub fn session(&self) -> Option<u64> {
        self.conn.as_ref().map(|c| c.session)
    }

    fn socket_text(&self) -> String {
        self.domain.socket_path().display().to_string()
    }

    /// Connects if not connected. `Ok(false)`: no exod listens (yet).
    fn connect(&mut self) -> Result<bool, CommandError> {
        if self.conn.is_some() {
            return Ok(true);
        }
        self.last_connect = Some(Instant::now());
        let path = self.domain.socket_path();
        let socket = match Socket::connect(&path) {
            Ok(s) => s,
            Err(e) => {
                return match e.raw_os_error() {
                    Some(libc::ENOENT | libc::ECONNREFUSED | libc::EAGAIN) => Ok(false),
                    Some(libc::EACCES | libc::EPERM) => {
                        // The socket's group, or the runtime directory's when even that is
                        // closed to this user (both are exod's group on a rig).
                        let group = std::fs::metadata(&path)
                            .or_else(|_| std::fs::metadata(self.domain.runtime_dir()))
                            .map(|m| group_name(std::os::unix::fs::MetadataExt::gid(&m)))
                            .unwrap_or_else(|_| "exo".to_owned());
                        Err(CommandError::Permission {
                            socket: self.socket_text(),
                            user: user_name(effective_uid()),
                            group,
                        })
                    }
                    _ => Err(CommandError::Socket { socket: self.socket_text(), source: e }),
                };
            }
        };
        let server = socket.peer().map_err(|source| CommandError::Socket { socket: self.socket_text(), source })?;
        let holder = self.domain.holder()?;
        let Some(holder) = holder.filter(|h| h.pid == server.pid) else {
            return Err(CommandError::Impostor {
                socket: self.socket_text(),
                pid: server.pid,
                lock: self.domain.lock_path().display().to_string(),
                holder: holder.map_or_else(|| "held by nobody".to_owned(), |h| h.to_string()),
            });
        };
        self.conn = Some(Connection { socket, session: holder.session, outstanding: Vec::new() });
        if self.watch_wanted {
            // A new connection of a watcher watches again (after an exod restart).
            let cmd = self.stamp(Command::new(CommandKind::Watch));
            self.send_now(&cmd)?;
        }
        Ok(true)
    }

    fn stamp(&mut self, mut cmd: Command) -> Command {
        self.counter = self.counter.wrapping_add(1);
        cmd.request_id = self.id_base | (self.counter & 0xFFFF_FFFF);
        cmd.set_origin(&self.origin);
        cmd.issued_ns = monotonic_ns();
        cmd
    }

    /// Sends `cmd` on the open connection. `Ok(false)`: not connected.
    fn send_now(&mut self, cmd: &Command) -> Result<bool, CommandError> {
        let Some(conn) = &mut self.conn else { return Ok(false) };
        match conn.socket.send(cmd) {
            Ok(true) => {
                conn.outstanding.push(cmd.request_id);
                Ok(true)
            }
            // exod's queue for us is full: as if not sent yet, try again later.
            Ok(false) => Ok(false),
            Err(_) => {
                self.lost_connection();
                Ok(false)
            }
        }
    }

    fn lost_connection(&mut self) {
        if let Some(conn) = self.conn.take() {
            for id in conn.outstanding {
                self.keep_reply(id, Err(()));
            }
        }
    }

    /// Reads everything exod has sent, without waiting.
    fn drain(&mut self) -> Result<(), CommandError> {
        loop {
            let received = match &self.conn {
                Some(c) => c.socket.recv(&mut self.buf[..]),
                None => return Ok(()),
            };
            match received {
                Ok(Received::Packet(n)) => match FromExod::decode(&self.buf[..n.min(self.buf.len())]) {
                    Some(FromExod::Reply(r)) if r.request_id == 0 && r.reason_code() == Ok(ReasonCode::Busy) => {
                        // Not an answer to a command of ours: exod refuses the connection.
                        self.refused = Some(r.reason_text_lossy().into_owned());
                    }
                    Some(FromExod::Reply(r)) => {
                        if let Some(c) = &mut self.conn {
                            c.outstanding.retain(|&id| id != r.request_id);
                        }
                        self.keep_reply(r.request_id, Ok(r));
                    }
                    Some(FromExod::State(s)) => self.queue(Watched::State(Box::new(s))),
                    Some(FromExod::Event(e)) => self.queue(Watched::Event(e)),
                    Some(FromExod::Logger(l)) => self.queue(Watched::Logger(l)),
                    Some(FromExod::Gains(g)) => {
                        // Only a get-gains' answers are kept, and not without bound.
                        if self.gains.len() >= MAX_KEPT_GAINS {
                            let _ = self.gains.remove(0);
                        }
                        self.gains.push(g);
                    }
                    None => {}
                },
                Ok(Received::Nothing) => return Ok(()),
                Ok(Received::Closed) | Err(_) => {
                    self.lost_connection();
                    return match self.refused.take() {
                        Some(why) => Err(CommandError::Refused(why)),
                        None => Ok(()),
                    };
                }
            }
        }
    }

    /// Stamps `cmd` with a fresh request id, this sender's origin and the time of issue, and sends
    /// it (connecting first if needed). Returns at once; poll the result.
    pub fn start(&mut self, cmd: Command) -> Result<InFlight, CommandError> {
        let cmd = self.stamp(cmd);
        let mut inflight = InFlight { cmd, started: Instant::now(), sent: false };
        if self.connect()? {
            inflight.sent = self.send_now(&inflight.cmd)?;
        }
        Ok(inflight)
    }

    /// Returns the reply of `inflight` if it arrived. A command not sent yet (no exod listened)
    /// is sent again, freshly stamped, once [`RESEND_INTERVAL`] has passed. Never blocks.
    pub fn poll(&mut self, inflight: &mut InFlight) -> Result<Option<CommandReply>, CommandError> {
        self.drain()?;
        let id = inflight.cmd.request_id;
        if let Some(i) = self.replies.iter().position(|(r, _)| *r == id) {
            return match self.replies.swap_remove(i).1 {
                Ok(reply) => Ok(Some(reply)),
                Err(()) => Err(CommandError::Closed),
            };
        }
        if !inflight.sent && self.last_connect.is_none_or(|t| t.elapsed() >= RESEND_INTERVAL) && self.connect()? {
            inflight.cmd.issued_ns = monotonic_ns();
            inflight.sent = self.send_now(&inflight.cmd)?;
        }
        Ok(None)
    }

    /// Sends `cmd` and waits up to `timeout` for its reply.
    pub fn send_and_wait(&mut self, cmd: Command, timeout: Duration) -> Result<CommandReply, CommandError> {
        let mut inflight = self.start(cmd)?;
        loop {
            if let Some(reply) = self.poll(&mut inflight)? {
                return Ok(reply);
            }
            if inflight.elapsed() >= timeout {
                return Err(self.timeout_error(&inflight, timeout));
            }
            self.wait(Duration::from_millis(5));
        }
    }

    /// Asks exod for every law's gains of `joint` ([`exo_ipc_types::ALL_JOINTS`]: of every
    /// joint) as it has them now, and waits up to `timeout`. `Ok` holds exod's reply and, if it
    /// accepted, one [`JointGains`] per joint in joint order; [`CommandError::Incomplete`] if
    /// some did not arrive (the connection's queue overflowed).
    pub fn get_gains(&mut self, joint: u8, timeout: Duration) -> Result<(CommandReply, Vec<JointGains>), CommandError> {
        let reply = self.send_and_wait(Command::new(CommandKind::GetGains).with_joint(joint), timeout)?;
        let mut got: Vec<JointGains> = Vec::new();
        self.gains.retain(|g| {
            let ours = g.request_id == reply.request_id;
            if ours {
                got.push(*g);
            }
            !ours
        });
        if !reply.is_accepted() {
            return Ok((reply, Vec::new()));
        }
        got.sort_by_key(|g| g.joint);
        let expected = got.first().map_or(1, |g| usize::from(g.joint_count));
        if got.len() != expected || got.iter().any(|g| !g.has_current_protocol()) {
            return Err(CommandError::Incomplete { got: got.len(), expected });
        }
        Ok((reply, got))
    }

    /// The error to report when giving up on `inflight` after `timeout`.
    pub fn timeout_error(&self, inflight: &InFlight, timeout: Duration) -> CommandError {
        if inflight.sent {
            CommandError::Timeout(timeout)
        } else {
            CommandError::NoServer { socket: self.socket_text(), timeout }
        }
    }

    /// Waits until exod sent something or `timeout` passed (a sleep while not connected).
    pub fn wait(&self, timeout: Duration) {
        match &self.conn {
            Some(c) => {
                let _ = c.socket.wait_readable(timeout);
            }
            None => std::thread::sleep(timeout.min(RESEND_INTERVAL)),
        }
    }

    /// Subscribes this connection to exod's state (every
    /// [`WATCH_PERIOD_MS`](exo_ipc_types::control::WATCH_PERIOD_MS)) and events; after a
    /// reconnection it watches again by itself. Read them with [`CommandSender::next_packet`].
    pub fn watch(&mut self) -> Result<(), CommandError> {
        self.watch_wanted = true;
        if self.conn.is_some() {
            let cmd = self.stamp(Command::new(CommandKind::Watch));
            self.send_now(&cmd)?;
        } else {
            self.connect()?;
        }
        Ok(())
    }

    /// The next state sample, event or logger status exod streamed, if any (never blocks; connects when not
    /// connected, at most every [`RESEND_INTERVAL`]).
    pub fn next_packet(&mut self) -> Result<Option<Watched>, CommandError> {
        if self.conn.is_none() && self.last_connect.is_none_or(|t| t.elapsed() >= RESEND_INTERVAL) {
            self.connect()?;
        }
        self.drain()?;
        Ok(self.stream.pop_front())
    }

    /// Replies nobody asks for (a watch's, a command the caller gave up on) must not pile up.
    fn keep_reply(&mut self, id: u64, reply: Result<CommandReply, ()>) {
        if self.replies.len() >= MAX_KEPT_REPLIES {
            let _ = self.replies.remove(0);
        }
        self.replies.push((id, reply));
    }

    fn queue(&mut self, w: Watched) {
        if self.stream.len() >= STREAM_QUEUE {
            self.stream.pop_front();
        }
        self.stream.push_back(w);
    }

    /// Whether a connection to exod is open.
    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }
}

/// What a watching connection receives.
#[derive(Debug, Clone, PartialEq)]
pub enum Watched {
    /// A state sample (boxed: 1 KB).
    State(Box<StateSample>),
    /// An event.
    Event(Event),
    /// exo-logger's status (on `watch` its latest, if exod has a recent one, then each new one).
    Logger(LoggerStatus),
}

/// A command on its way.
pub struct InFlight {
    cmd: Command,
    started: Instant,
    sent: bool,
}

impl InFlight {
    /// The command as sent (with its request id, origin and time of issue).
    pub fn command(&self) -> &Command {
        &self.cmd
    }

    /// The request id.
    pub fn request_id(&self) -> u64 {
        self.cmd.request_id
    }

    /// Time since the first attempt.
    pub fn elapsed(&self) -> Duration {
        self.started.elapsed()
    }

    /// Whether it was sent to a listening exod.
    pub fn reached_server(&self) -> bool {
        self.sent
    }
}
