//! Sending a [`Command`] to exod and waiting for its [`CommandReply`].
//!
//! iceoryx2 0.10 loses the request of a client that goes away before exod's server has polled
//! once after the client appeared (docs/ipc.md), and the client side never blocks
//! (`DiscardData`): so every command is followed by a bounded wait for its reply, and "no
//! reply in time" is a failure. A request sent while no server is connected reaches nobody;
//! [`InFlight::poll`] then sends it again (same request id) every [`RESEND_INTERVAL`] until a
//! server is there or the caller gives up. A request that reached a server is never re-sent
//! (it could run twice).
//!
//! Every send stamps the command with the sender's `CLOCK_MONOTONIC` ([`crate::clock::monotonic_ns`]): exod
//! rejects a command older than its `ipc.command_max_age_s`, so a stale command stream (a client
//! that hung between building and sending, a queue that delivered late) never moves the knee. A
//! re-send to a server that was not there yet gets a fresh stamp: exod never saw the first one.

use std::time::{Duration, Instant};

use exo_ipc_types::bus::{BusError, CommandClient, PendingReply};
use exo_ipc_types::{Command, CommandReply};

use crate::clock::monotonic_ns;
use crate::connect::Bus;

/// How often a request that reached no server is sent again.
pub const RESEND_INTERVAL: Duration = Duration::from_millis(50);

/// Default reply timeout of the CLIs.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(2);

/// Why no reply was obtained.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// No command server (exod) was connected at any attempt within the timeout.
    #[error("exod is not running (no command server within {:.1} s)", .0.as_secs_f64())]
    NoServer(Duration),
    /// The request reached a server but no reply came within the timeout.
    #[error("exod is not running or not answering (no reply within {:.1} s)", .0.as_secs_f64())]
    Timeout(Duration),
    /// Opening the client failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// iceoryx2 refused to send the request.
    #[error("cannot send the command: {0}")]
    Send(String),
    /// iceoryx2 failed while receiving the reply.
    #[error("cannot receive the reply: {0}")]
    Receive(String),
}

impl CommandError {
    /// Whether the error means "exod did not answer" (as opposed to a local failure).
    pub fn is_not_running(&self) -> bool {
        matches!(self, CommandError::NoServer(_) | CommandError::Timeout(_))
    }
}

/// A command client with an origin name and request-id counter. Create it once and keep it:
/// a long-lived client is connected to exod's server before it sends anything.
pub struct CommandSender {
    client: CommandClient,
    origin: String,
    id_base: u64,
    counter: u64,
}

impl CommandSender {
    /// Opens a command client on `bus`; commands go out with `origin` (e.g. `"exo-supervisor"`).
    pub fn new(bus: &Bus, origin: &str) -> Result<CommandSender, BusError> {
        Ok(CommandSender {
            client: bus.command_client()?,
            origin: origin.to_owned(),
            // pid in the high half: request ids of concurrent clients do not collide.
            id_base: u64::from(std::process::id()) << 32,
            counter: 0,
        })
    }

    /// The origin written into every command.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Stamps `cmd` with a fresh request id, this sender's origin and the time of issue, and sends
    /// it. Returns at once; poll the result.
    pub fn start(&mut self, mut cmd: Command) -> Result<InFlight, CommandError> {
        self.counter = self.counter.wrapping_add(1);
        cmd.request_id = self.id_base | (self.counter & 0xFFFF_FFFF);
        cmd.set_origin(&self.origin);
        let mut inflight =
            InFlight { cmd, pending: None, started: Instant::now(), last_send: Instant::now(), reached: false };
        inflight.send(&self.client)?;
        Ok(inflight)
    }

    /// Polls `inflight` (see [`InFlight::poll`]).
    pub fn poll(&self, inflight: &mut InFlight) -> Result<Option<CommandReply>, CommandError> {
        inflight.poll(&self.client)
    }

    /// Sends `cmd` and waits up to `timeout` for its reply, polling every 0.5 ms.
    pub fn send_and_wait(&mut self, cmd: Command, timeout: Duration) -> Result<CommandReply, CommandError> {
        let mut inflight = self.start(cmd)?;
        loop {
            if let Some(reply) = self.poll(&mut inflight)? {
                return Ok(reply);
            }
            if inflight.elapsed() >= timeout {
                return Err(inflight.timeout_error(timeout));
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

/// A command on its way: the pending request and what is needed to send it again.
pub struct InFlight {
    cmd: Command,
    pending: Option<PendingReply>,
    started: Instant,
    last_send: Instant,
    reached: bool,
}

impl InFlight {
    fn send(&mut self, client: &CommandClient) -> Result<(), CommandError> {
        self.pending = None; // frees its request slot first
                             // Stamped at each send: only a send that reached no server is ever repeated.
        self.cmd.issued_ns = monotonic_ns();
        let pending = client.send_copy(self.cmd).map_err(|e| CommandError::Send(format!("{e:?}")))?;
        self.last_send = Instant::now();
        if pending.number_of_server_connections() > 0 {
            self.reached = true;
        }
        self.pending = Some(pending);
        Ok(())
    }

    /// The command as sent (with its request id, origin and time of issue).
    pub fn command(&self) -> &Command {
        &self.cmd
    }

    /// The request id.
    pub fn request_id(&self) -> u64 {
        self.cmd.request_id
    }

    /// Time since the first send.
    pub fn elapsed(&self) -> Duration {
        self.started.elapsed()
    }

    /// Whether any send reached a connected server.
    pub fn reached_server(&self) -> bool {
        self.reached
    }

    /// The error to report when giving up after `timeout`.
    pub fn timeout_error(&self, timeout: Duration) -> CommandError {
        if self.reached {
            CommandError::Timeout(timeout)
        } else {
            CommandError::NoServer(timeout)
        }
    }

    /// Returns the reply if it arrived; re-sends the request if it has not reached a server yet
    /// and [`RESEND_INTERVAL`] has passed. Never blocks.
    pub fn poll(&mut self, client: &CommandClient) -> Result<Option<CommandReply>, CommandError> {
        if let Some(pending) = &self.pending {
            while let Some(reply) = pending.receive().map_err(|e| CommandError::Receive(format!("{e:?}")))? {
                if reply.request_id == self.cmd.request_id {
                    return Ok(Some(*reply));
                }
            }
        }
        if !self.reached && self.last_send.elapsed() >= RESEND_INTERVAL {
            self.send(client)?;
        }
        Ok(None)
    }
}
