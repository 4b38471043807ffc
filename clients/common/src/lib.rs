//! What the exo clients (`exo-logger`, `exo-supervisor`, `exo-monitor`, `exoctl`) share.
//!
//! * [`connect`]: one iceoryx2 node per client and its ports, opened only through
//!   [`exo_ipc_types::bus`] (so every client asks for the daemon's QoS) in exod's domain, which
//!   only its owner may open; a retry loop for long-running clients, the `--prefix` parser and
//!   the domain of `--runtime-dir`.
//! * [`command`]: exod's command socket, the one way every client sends a
//!   [`Command`](exo_ipc_types::Command) and waits for its
//!   [`CommandReply`](exo_ipc_types::CommandReply) (blocking for CLIs, pollable
//!   ([`command::InFlight`]) for loops that must not stall), and watches state and events.
//! * [`format`]: human-readable joint state, modes, faults and durations (degrees only here,
//!   at the edge).
//! * [`json`]: the JSON form of state samples, events and gap records, with their JSON
//!   schemas (the MCAP log and `exoctl status --json` use it).
//! * [`session`]: the session gate: samples are admitted only from the exod holding the prefix
//!   lock.
//! * [`clock`]: CLOCK_MONOTONIC / CLOCK_REALTIME in nanoseconds and UTC timestamps.
//! * [`signals`]: a SIGTERM/SIGINT flag for graceful shutdown.
//! * `fake` (feature `fake-daemon`, tests only): a fake exod that publishes state at 1 kHz and
//!   answers commands in an isolated namespace.

pub mod clock;
pub mod command;
pub mod connect;
#[cfg(feature = "fake-daemon")]
pub mod fake;
pub mod format;
pub mod json;
pub mod session;
pub mod signals;
