//! One iceoryx2 node per client and the ports it needs, always through
//! [`exo_ipc_types::bus`], in the exod's [`Domain`] (its runtime directory's iceoryx2 root).
//! Only processes of the domain's owner (user exo) may open it: [`Bus::new`] refuses any other
//! user, root included, up front with one line naming the user to run as (the files another
//! user created there could not be used by exod). Commands and the watched state do not need
//! iceoryx2: see [`crate::command`].
//!
//! Opening a port never needs exod: `bus` opens *or creates* each service with the daemon's
//! QoS, and iceoryx2 connects the ports of a (re)started exod to existing clients by itself.
//! So "connected to exod" means "samples arrive" (state) or "a server answered" (commands),
//! never "the open succeeded". [`retry`] is for long-running clients whose setup can fail
//! transiently (e.g. a service being cleaned up after a crashed exod).

use std::time::{Duration, Instant};

use std::path::PathBuf;

use exo_ipc_types::bus::{self, BusError, BusNode, Namespace};
use exo_ipc_types::domain::{Domain, DomainError};

/// Why a client could not open the iceoryx2 domain.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The runtime directory is missing or belongs to another user.
    #[error(transparent)]
    Domain(#[from] DomainError),
    /// iceoryx2 failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// A client's iceoryx2 node and the namespace (service-name prefix) it talks in.
pub struct Bus {
    node: BusNode,
    ns: Namespace,
}

impl Bus {
    /// Creates a node called `node_name` (e.g. `"exo-logger"`) in `domain`, after checking that
    /// this process's user owns the domain and that its file system has room
    /// ([`bus::CLIENT_FREE_BYTES`]): a full one is a clear error, not a SIGBUS.
    pub fn new(node_name: &str, domain: &Domain) -> Result<Bus, ConnectError> {
        domain.check_iceoryx2_access()?;
        bus::check_space(domain, bus::CLIENT_FREE_BYTES)?;
        Ok(Bus { node: bus::create_node(node_name, domain)?, ns: domain.ns().clone() })
    }

    /// The iceoryx2 node.
    pub fn node(&self) -> &BusNode {
        &self.node
    }

    /// The namespace.
    pub fn ns(&self) -> &Namespace {
        &self.ns
    }

    /// A subscriber of `{ns}/state` buffering `buffer` samples.
    pub fn state_subscriber(&self, buffer: usize) -> Result<bus::StateSubscriber, BusError> {
        bus::open_state_subscriber(&self.node, &self.ns, buffer)
    }

    /// A subscriber of `{ns}/events` buffering `buffer` events (it also gets the recent history).
    pub fn events_subscriber(&self, buffer: usize) -> Result<bus::EventSubscriber, BusError> {
        bus::open_events_subscriber(&self.node, &self.ns, buffer)
    }

    /// The publisher of `{ns}/supervisor-heartbeat`.
    pub fn heartbeat_publisher(&self) -> Result<bus::HeartbeatPublisher, BusError> {
        bus::open_heartbeat_publisher(&self.node, &self.ns)
    }

    /// The publisher of `{ns}/logger-status` (exo-logger).
    pub fn logger_status_publisher(&self) -> Result<bus::LoggerStatusPublisher, BusError> {
        bus::open_logger_status_publisher(&self.node, &self.ns)
    }

    /// A subscriber of `{ns}/logger-status`, and how many loggers publish there now.
    pub fn logger_status_subscriber(&self) -> Result<(bus::LoggerStatusSubscriber, usize), BusError> {
        bus::open_logger_status_subscriber(&self.node, &self.ns)
    }
}

/// Parses a `--prefix` argument into a [`Namespace`] (for clap's `value_parser`).
pub fn parse_prefix(s: &str) -> Result<Namespace, String> {
    Namespace::new(s).map_err(|e| e.to_string())
}

/// The domain of a client's `--runtime-dir` (if given) and `--prefix`: the runtime directory
/// given, else [`exo_ipc_types::domain::default_runtime_dir`].
pub fn domain(runtime_dir: Option<PathBuf>, ns: Namespace) -> Result<Domain, DomainError> {
    match runtime_dir {
        Some(dir) => Domain::new(dir, ns),
        None => Domain::system(ns),
    }
}

/// Sets iceoryx2's log level from `IOX2_LOG_LEVEL`, else to `Error`: its warnings (e.g. "No
/// config file was loaded") are noise for a CLI and would garble a TUI.
pub fn quiet_iceoryx2_logs() {
    use iceoryx2::prelude::{set_log_level_from_env_or, LogLevel};
    set_log_level_from_env_or(LogLevel::Error);
}

/// Calls `attempt` until it succeeds or `give_up()` returns true, sleeping `interval` between
/// attempts and logging failures as warnings, `"{what}: {error}, retrying"` (the first one,
/// then every 30 s). Returns `None` if it gave up.
pub fn retry<T, E: std::fmt::Display>(
    what: &str,
    interval: Duration,
    give_up: &dyn Fn() -> bool,
    mut attempt: impl FnMut() -> Result<T, E>,
) -> Option<T> {
    let mut last_log: Option<Instant> = None;
    let mut failures = 0u64;
    loop {
        if give_up() {
            return None;
        }
        match attempt() {
            Ok(v) => {
                if failures > 0 {
                    tracing::info!("{what}: succeeded after {failures} failed attempts");
                }
                return Some(v);
            }
            Err(e) => {
                failures += 1;
                if last_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(30)) {
                    tracing::warn!("{what}: {e}, retrying every {} ms", interval.as_millis());
                    last_log = Some(Instant::now());
                }
            }
        }
        std::thread::sleep(interval);
    }
}

/// Hands every sample `subscriber` holds now to `f` (a receive error is logged and ends the
/// drain): the long-running subscribers' (exo-foxglove, exo-hmi) loop body.
pub fn drain<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    subscriber: &iceoryx2::port::subscriber::Subscriber<bus::Ipc, T, ()>,
    what: &str,
    mut f: impl FnMut(&T),
) {
    loop {
        match subscriber.receive() {
            Ok(Some(sample)) => f(&sample),
            Ok(None) => break,
            Err(e) => {
                tracing::warn!(error = ?e, "receiving {what}");
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    #[test]
    fn prefix_parser_accepts_good_and_rejects_bad_prefixes() {
        assert_eq!(parse_prefix("exo").unwrap().prefix(), "exo");
        assert_eq!(parse_prefix("lab/exo2").unwrap().full_name("state"), "lab/exo2/state");
        assert!(parse_prefix("").unwrap_err().contains("must not be empty"));
        assert!(parse_prefix("a//b").is_err());
        assert!(parse_prefix("exo bad").is_err());
    }

    #[test]
    fn retry_stops_on_success_or_when_told_to_give_up() {
        let calls = Cell::new(0);
        let got = retry("open", Duration::from_millis(1), &|| false, || {
            calls.set(calls.get() + 1);
            if calls.get() < 3 {
                Err(BusError::NodeList("transient".into()))
            } else {
                Ok(7)
            }
        });
        assert_eq!(got, Some(7));
        assert_eq!(calls.get(), 3);

        let got: Option<()> =
            retry("open", Duration::from_millis(1), &|| true, || Err::<(), _>(BusError::NodeList("x".into())));
        assert_eq!(got, None);
    }
}
