//! Opening the exo services over iceoryx2 0.10, identically in every process.
//!
//! The daemon and every client call these functions instead of using the iceoryx2 service
//! builders directly, so that all of them request exactly the same QoS ([`qos`]); iceoryx2
//! rejects an `open` whose requirements the existing service does not meet, which turns a QoS
//! mismatch into a clear setup error.
//!
//! Everything here is setup code (allocates, makes syscalls) and must run before the real-time
//! loop starts. See `docs/ipc.md` for what the per-cycle calls (`loan`/`send`/`receive`) cost.
//!
//! ```no_run
//! use exo_ipc_types::{bus, domain::Domain, StateSample};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let domain = Domain::system(bus::Namespace::default())?; // /run/exo, prefix "exo"
//! domain.prepare()?; // exod: create the runtime directory and the iceoryx2 root
//! let report = bus::cleanup_dead_nodes(&domain)?; // before create_node
//! let node = bus::create_node("exod", &domain)?;
//! let state_pub = bus::open_state_publisher(&node, domain.ns())?;
//! let mut sample = StateSample::new();
//! sample.sequence = 1;
//! state_pub.send_copy(sample).ok(); // never blocks
//! # let _ = report;
//! # Ok(())
//! # }
//! ```
//!
//! # The domain
//!
//! Every node is created in a [`Domain`]: iceoryx2's root is the runtime directory's
//! `iceoryx2/` (0700, exo's user only) and the flavour [`Ipc`] keeps every segment a file
//! there, never in `/dev/shm` (see `flavour.rs` and docs/ipc.md's threat model). Commands do
//! not travel over iceoryx2 but over exod's command socket ([`crate::control`]), where the
//! kernel identifies the sender.
//!
//! # Threads
//!
//! [`Ipc`] (`iceoryx2::service::ipc::Service`) uses iceoryx2's single-threaded policy: ports
//! hold `Rc`s and are neither `Send` nor `Sync`. Create every port in the thread that uses it.
//! The [`BusNode`] itself is `Send`.

use std::sync::atomic::{AtomicU64, Ordering};

use iceoryx2::node::{NodeBuilder, NodeCleanupFailure, NodeState};
use iceoryx2::prelude::{BackpressureStrategy, CallbackProgression, NodeName, ServiceName};
use iceoryx2::signal_handling_mode::SignalHandlingMode;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

pub use iceoryx2::config::Config;
pub use iceoryx2::port::update_connections::UpdateConnections;

use crate::domain::Domain;
use crate::{
    Event, LoggerStatus, StateSample, SupervisorHeartbeat, DEFAULT_PREFIX, EVENTS_SUFFIX, HEARTBEAT_SUFFIX,
    LOGGER_STATUS_SUFFIX, STATE_SUFFIX,
};

/// The iceoryx2 service flavour used for every exo service: inter-process, every segment a
/// file under the domain's iceoryx2 root (a tmpfs), single-threaded ports.
pub type Ipc = crate::flavour::ExoIpc;
/// An iceoryx2 node of the [`Ipc`] flavour.
pub type BusNode = iceoryx2::node::Node<Ipc>;
/// Publisher of [`StateSample`] (exod).
pub type StatePublisher = iceoryx2::port::publisher::Publisher<Ipc, StateSample, ()>;
/// Subscriber of [`StateSample`].
pub type StateSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, StateSample, ()>;
/// A received [`StateSample`] (derefs to it; releases the shared-memory slot on drop).
pub type StateSampleRef = iceoryx2::sample::Sample<Ipc, StateSample, ()>;
/// Publisher of [`Event`] (exod).
pub type EventPublisher = iceoryx2::port::publisher::Publisher<Ipc, Event, ()>;
/// Subscriber of [`Event`].
pub type EventSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, Event, ()>;
/// A received [`Event`].
pub type EventRef = iceoryx2::sample::Sample<Ipc, Event, ()>;
/// Publisher of [`SupervisorHeartbeat`] (the supervisor).
pub type HeartbeatPublisher = iceoryx2::port::publisher::Publisher<Ipc, SupervisorHeartbeat, ()>;
/// Subscriber of [`SupervisorHeartbeat`] (exod).
pub type HeartbeatSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, SupervisorHeartbeat, ()>;
/// Publisher of [`LoggerStatus`] (exo-logger).
pub type LoggerStatusPublisher = iceoryx2::port::publisher::Publisher<Ipc, LoggerStatus, ()>;
/// Subscriber of [`LoggerStatus`] (exod, the supervisor, exoctl, exo-monitor).
pub type LoggerStatusSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, LoggerStatus, ()>;

/// The QoS every exo service is created and opened with.
///
/// Changing a value here changes what a *creating* process sets and what an *opening* process
/// requires (iceoryx2 checks `existing >= required`), so all processes must be rebuilt together.
pub mod qos {
    /// `exo/state`: max publishers: exactly one writer, exod. A SIGKILLed exod's stale port is
    /// removed by the dead-node cleanup before the next exod creates its publisher
    /// (`daemon/tests/access.rs` kills one and starts another).
    pub const STATE_MAX_PUBLISHERS: usize = 1;
    /// `exo/state`: max subscribers (loggers, GUIs, supervisor, CLIs).
    pub const STATE_MAX_SUBSCRIBERS: usize = 16;
    /// `exo/state`: max processes that may have the service open at once.
    pub const STATE_MAX_NODES: usize = 32;
    /// `exo/state`: largest buffer a subscriber may ask for: 4096 samples ≈ 4 s at 1 kHz, so a
    /// logger survives scheduler hiccups.
    pub const STATE_SUBSCRIBER_MAX_BUFFER: usize = 4096;
    /// `exo/state`: samples a subscriber may hold (borrow) at the same time.
    pub const STATE_SUBSCRIBER_MAX_BORROWED: usize = 4;
    /// `exo/state`: samples the publisher may loan at the same time.
    pub const STATE_PUBLISHER_MAX_LOANED: usize = 2;
    /// `exo/state`: history delivered to late subscribers (none: state is a stream).
    pub const STATE_HISTORY: usize = 0;
    /// `exo/state`: shared-memory slots the publisher preallocates.
    ///
    /// iceoryx2's worst case is `max_subscribers × (max_buffer + max_borrowed) + history +
    /// loaned` = 65 602 slots (≈ 69 MB for a 1 KB sample). With safe overflow every subscriber
    /// queue holds a suffix of the most recent samples, so the slots in use are bounded by
    /// `max_buffer + subscribers × borrowed + loaned + history`; this is that bound with the
    /// buffer term doubled as margin (8 258 slots ≈ 9 MB). If it were ever exceeded, `loan`
    /// fails with `OutOfMemory` (the cycle skips publishing) — it never blocks.
    pub const STATE_PREALLOCATED_SAMPLES: usize = 2 * STATE_SUBSCRIBER_MAX_BUFFER
        + STATE_MAX_SUBSCRIBERS * STATE_SUBSCRIBER_MAX_BORROWED
        + STATE_PUBLISHER_MAX_LOANED
        + STATE_HISTORY;

    /// `exo/events`: max publishers: exod alone (as for state).
    pub const EVENTS_MAX_PUBLISHERS: usize = 1;
    /// `exo/events`: max subscribers.
    pub const EVENTS_MAX_SUBSCRIBERS: usize = 16;
    /// `exo/events`: max nodes.
    pub const EVENTS_MAX_NODES: usize = 32;
    /// `exo/events`: largest subscriber buffer.
    pub const EVENTS_SUBSCRIBER_MAX_BUFFER: usize = 256;
    /// `exo/events`: samples a subscriber may borrow at once.
    pub const EVENTS_SUBSCRIBER_MAX_BORROWED: usize = 2;
    /// `exo/events`: samples the publisher may loan at once.
    pub const EVENTS_PUBLISHER_MAX_LOANED: usize = 2;
    /// `exo/events`: the most recent events a late subscriber receives on connection, so a CLI
    /// started after a fault still sees it.
    pub const EVENTS_HISTORY: usize = 16;

    /// `exo/supervisor-heartbeat`: max publishers: the supervisor alone.
    pub const HEARTBEAT_MAX_PUBLISHERS: usize = 1;
    /// `exo/supervisor-heartbeat`: max subscribers (exod, loggers).
    pub const HEARTBEAT_MAX_SUBSCRIBERS: usize = 4;
    /// `exo/supervisor-heartbeat`: max nodes.
    pub const HEARTBEAT_MAX_NODES: usize = 8;
    /// `exo/supervisor-heartbeat`: subscriber buffer (only the newest matters).
    pub const HEARTBEAT_SUBSCRIBER_BUFFER: usize = 4;
    /// `exo/supervisor-heartbeat`: samples a subscriber may borrow at once.
    pub const HEARTBEAT_SUBSCRIBER_MAX_BORROWED: usize = 2;

    /// `exo/logger-status`: max publishers: exo-logger alone (as for state: a second logger
    /// on the prefix cannot publish a status, and a SIGKILLed logger's stale port is removed
    /// by the dead-node cleanup when the next one creates its node).
    pub const LOGGER_STATUS_MAX_PUBLISHERS: usize = 1;
    /// `exo/logger-status`: max subscribers (exod, supervisor, monitors, CLIs).
    pub const LOGGER_STATUS_MAX_SUBSCRIBERS: usize = 16;
    /// `exo/logger-status`: max nodes.
    pub const LOGGER_STATUS_MAX_NODES: usize = 32;
    /// `exo/logger-status`: subscriber buffer (only the newest matters).
    pub const LOGGER_STATUS_SUBSCRIBER_BUFFER: usize = 4;
    /// `exo/logger-status`: the latest status is delivered to a late subscriber (`exoctl
    /// status`, a restarted exod) as soon as the logger next updates its connections.
    pub const LOGGER_STATUS_HISTORY: usize = 1;
}

/// Why a bus setup call failed. iceoryx2's own error values are carried as text: these calls
/// are setup-time only, and callers only log or abort on them.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The service-name prefix given to [`Namespace::new`] is not acceptable.
    #[error("invalid service-name prefix {prefix:?}: {reason}")]
    InvalidPrefix {
        /// The rejected prefix.
        prefix: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// iceoryx2 rejected a service name.
    #[error("invalid service name {name:?}: {reason}")]
    InvalidServiceName {
        /// The rejected name.
        name: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// iceoryx2 rejected a node name.
    #[error("invalid node name {name:?}: {reason}")]
    InvalidNodeName {
        /// The rejected name.
        name: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("cannot create iceoryx2 node {name:?}: {reason}")]
    Node {
        /// The node name.
        name: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The service could not be opened or created (e.g. it exists with incompatible QoS or a
    /// different payload type / protocol version).
    #[error("cannot open or create service {service:?}: {reason}")]
    Service {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// A port could not be created on an open service (e.g. too many subscribers).
    #[error("cannot create {port} on {service:?}: {reason}")]
    Port {
        /// Full service name.
        service: String,
        /// Which kind of port.
        port: &'static str,
        /// iceoryx2's error.
        reason: String,
    },
    /// A subscriber asked for a buffer larger than the service allows.
    #[error("buffer of {requested} samples on {service:?} exceeds the service maximum of {max}")]
    BufferTooLarge {
        /// Full service name.
        service: String,
        /// Requested buffer size.
        requested: usize,
        /// The service's maximum ([`qos`]).
        max: usize,
    },
    /// The list of iceoryx2 nodes could not be read.
    #[error("cannot list iceoryx2 nodes: {0}")]
    NodeList(String),
    /// The domain's file system cannot hold exo's segments.
    #[error("{dir}: {reason}")]
    Space {
        /// The iceoryx2 root.
        dir: String,
        /// What is missing.
        reason: String,
    },
}

/// The service-name prefix under which all exo services live: `"{prefix}/state"`,
/// `"{prefix}/events"`, ... The default is [`DEFAULT_PREFIX`] (`"exo"`); tests use
/// [`Namespace::isolated`] (inside `Domain::isolated`) so that they can run in parallel with each other and with a live
/// daemon.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Namespace {
    prefix: String,
}

impl Namespace {
    /// A namespace with `prefix`: one or more `/`-separated segments of ASCII letters, digits,
    /// `_`, `-` and `.`.
    pub fn new(prefix: impl Into<String>) -> Result<Self, BusError> {
        let prefix = prefix.into();
        let reason = if prefix.is_empty() {
            Some("must not be empty")
        } else if prefix.split('/').any(str::is_empty) {
            Some("segments between '/' must not be empty (no leading, trailing or double '/')")
        } else if !prefix.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.' | b'/')) {
            Some("only ASCII letters, digits, '_', '-', '.' and '/' are allowed")
        } else if prefix.len() + 1 + HEARTBEAT_SUFFIX.len() > ServiceName::max_len() {
            Some("too long for the longest service name")
        } else {
            None
        };
        match reason {
            Some(reason) => Err(BusError::InvalidPrefix { prefix, reason }),
            None => Ok(Namespace { prefix }),
        }
    }

    /// A namespace unique to this process and call, `"exotest/<pid>/<n>/<label>"`, for tests.
    /// `label` is sanitised to the allowed characters.
    pub fn isolated(label: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let label: String = label
            .chars()
            .take(64)
            .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.') { c } else { '_' })
            .collect();
        let label = if label.is_empty() { "t".to_owned() } else { label };
        Namespace { prefix: format!("exotest/{}/{n}/{label}", std::process::id()) }
    }

    /// The prefix, e.g. `"exo"`.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The full service name for `suffix`, e.g. `"exo/state"`.
    pub fn full_name(&self, suffix: &str) -> String {
        format!("{}/{suffix}", self.prefix)
    }

    /// The iceoryx2 [`ServiceName`] for `suffix`.
    pub fn service_name(&self, suffix: &str) -> Result<ServiceName, BusError> {
        let name = self.full_name(suffix);
        ServiceName::new(&name).map_err(|e| BusError::InvalidServiceName { reason: e.to_string(), name })
    }
}

impl Default for Namespace {
    /// The production namespace, [`DEFAULT_PREFIX`].
    fn default() -> Self {
        Namespace { prefix: DEFAULT_PREFIX.to_owned() }
    }
}

/// Creates a node named `name` in `domain` (see [`create_node_with_config`]) and takes the
/// write permission for others off the domain's global management segment (iceoryx2 creates
/// it 0666; it is shared by the domain's nodes, which all run as its owner).
pub fn create_node(name: &str, domain: &Domain) -> Result<BusNode, BusError> {
    let node = create_node_with_config(name, &domain.iceoryx2_config())?;
    restrict_global_segments(&domain.iceoryx2_root());
    Ok(node)
}

fn restrict_global_segments(root: &Path) {
    let Ok(entries) = std::fs::read_dir(root) else { return };
    for entry in entries.flatten() {
        if entry.file_name().to_string_lossy().ends_with(".global_mgmt") {
            let _ = std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// Creates a node named `name` (shown by `iox2 node list`; need not be unique) with `config`.
///
/// The node is created with [`SignalHandlingMode::Disabled`]: iceoryx2 then never treats
/// SIGINT/SIGTERM itself — exo processes own their signal handling.
///
/// With the default config iceoryx2 also removes the resources of dead nodes while creating a
/// node (`global.node.cleanup-dead-nodes-on-creation = true`), silently; call
/// [`cleanup_dead_nodes`] first if you want to know how many there were.
pub fn create_node_with_config(name: &str, config: &Config) -> Result<BusNode, BusError> {
    let node_name = NodeName::new(name)
        .map_err(|e| BusError::InvalidNodeName { name: name.to_owned(), reason: format!("{e:?}") })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .config(config)
        .create::<Ipc>()
        .map_err(|e| BusError::Node { name: name.to_owned(), reason: e.to_string() })
}

/// Outcome of [`cleanup_dead_nodes`]: how many nodes were found in each state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes (their process is gone, e.g. SIGKILLed) whose stale resources — shared memory,
    /// port registrations in services, node files — were removed by this call.
    pub cleaned: usize,
    /// Dead nodes that another process was cleaning up or had just cleaned up.
    pub cleaned_by_other: usize,
    /// Dead nodes that could not be cleaned up (e.g. insufficient permissions, different
    /// iceoryx2 version).
    pub failed: usize,
    /// Live nodes seen.
    pub alive: usize,
    /// Nodes whose state could not be determined (no permission to inspect them).
    pub inaccessible: usize,
    /// Nodes with inconsistent resources (iceoryx2 reports them as undefined).
    pub undefined: usize,
}

/// Finds the nodes of processes that died without cleaning up (SIGKILL, crash, power loss of a
/// container) and removes their stale resources, so that a restarted exod can create its
/// publishers and server again. Uses `Node::<Ipc>::list` and
/// `DeadNodeView::try_remove_stale_resources` (non-blocking: a node another process is cleaning
/// up is counted in [`CleanupReport::cleaned_by_other`]).
///
/// Call it before [`create_node`]: node creation silently performs the same cleanup with the
/// default config, after which this function would report 0.
pub fn cleanup_dead_nodes(domain: &Domain) -> Result<CleanupReport, BusError> {
    cleanup_dead_nodes_with_config(&domain.iceoryx2_config())
}

/// [`cleanup_dead_nodes`] with an explicit iceoryx2 config.
pub fn cleanup_dead_nodes_with_config(config: &Config) -> Result<CleanupReport, BusError> {
    let mut report = CleanupReport::default();
    BusNode::list(config, |state| {
        match state {
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) => report.cleaned += 1,
                Err(
                    NodeCleanupFailure::ResourcesAlreadyCleanedUp
                    | NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode,
                ) => report.cleaned_by_other += 1,
                Err(_) => report.failed += 1,
            },
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Inaccessible(_) => report.inaccessible += 1,
            NodeState::Undefined(_) => report.undefined += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::NodeList(e.to_string()))?;
    Ok(report)
}

fn service_error(ns: &Namespace, suffix: &str, e: impl core::fmt::Display) -> BusError {
    BusError::Service { service: ns.full_name(suffix), reason: e.to_string() }
}

fn port_error(ns: &Namespace, suffix: &str, port: &'static str, e: impl core::fmt::Display) -> BusError {
    BusError::Port { service: ns.full_name(suffix), port, reason: e.to_string() }
}

fn check_buffer(ns: &Namespace, suffix: &str, requested: usize, max: usize) -> Result<(), BusError> {
    if requested > max {
        return Err(BusError::BufferTooLarge { service: ns.full_name(suffix), requested, max });
    }
    Ok(())
}

type StateService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, StateSample, ()>;
type EventsService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Event, ()>;
type HeartbeatService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, SupervisorHeartbeat, ()>;
type LoggerStatusService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, LoggerStatus, ()>;

fn state_service(node: &BusNode, ns: &Namespace) -> Result<StateService, BusError> {
    use qos::*;
    node.service_builder(&ns.service_name(STATE_SUFFIX)?)
        .publish_subscribe::<StateSample>()
        .enable_safe_overflow(true)
        .history_size(STATE_HISTORY)
        .subscriber_max_buffer_size(STATE_SUBSCRIBER_MAX_BUFFER)
        .subscriber_max_borrowed_samples(STATE_SUBSCRIBER_MAX_BORROWED)
        .max_publishers(STATE_MAX_PUBLISHERS)
        .max_subscribers(STATE_MAX_SUBSCRIBERS)
        .max_nodes(STATE_MAX_NODES)
        .open_or_create()
        .map_err(|e| service_error(ns, STATE_SUFFIX, e))
}

fn events_service(node: &BusNode, ns: &Namespace) -> Result<EventsService, BusError> {
    use qos::*;
    node.service_builder(&ns.service_name(EVENTS_SUFFIX)?)
        .publish_subscribe::<Event>()
        .enable_safe_overflow(true)
        .history_size(EVENTS_HISTORY)
        .subscriber_max_buffer_size(EVENTS_SUBSCRIBER_MAX_BUFFER)
        .subscriber_max_borrowed_samples(EVENTS_SUBSCRIBER_MAX_BORROWED)
        .max_publishers(EVENTS_MAX_PUBLISHERS)
        .max_subscribers(EVENTS_MAX_SUBSCRIBERS)
        .max_nodes(EVENTS_MAX_NODES)
        .open_or_create()
        .map_err(|e| service_error(ns, EVENTS_SUFFIX, e))
}

fn heartbeat_service(node: &BusNode, ns: &Namespace) -> Result<HeartbeatService, BusError> {
    use qos::*;
    node.service_builder(&ns.service_name(HEARTBEAT_SUFFIX)?)
        .publish_subscribe::<SupervisorHeartbeat>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(HEARTBEAT_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(HEARTBEAT_SUBSCRIBER_MAX_BORROWED)
        .max_publishers(HEARTBEAT_MAX_PUBLISHERS)
        .max_subscribers(HEARTBEAT_MAX_SUBSCRIBERS)
        .max_nodes(HEARTBEAT_MAX_NODES)
        .open_or_create()
        .map_err(|e| service_error(ns, HEARTBEAT_SUFFIX, e))
}

fn logger_status_service(node: &BusNode, ns: &Namespace) -> Result<LoggerStatusService, BusError> {
    use qos::*;
    node.service_builder(&ns.service_name(LOGGER_STATUS_SUFFIX)?)
        .publish_subscribe::<LoggerStatus>()
        .enable_safe_overflow(true)
        .history_size(LOGGER_STATUS_HISTORY)
        .subscriber_max_buffer_size(LOGGER_STATUS_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(LOGGER_STATUS_MAX_PUBLISHERS)
        .max_subscribers(LOGGER_STATUS_MAX_SUBSCRIBERS)
        .max_nodes(LOGGER_STATUS_MAX_NODES)
        .open_or_create()
        .map_err(|e| service_error(ns, LOGGER_STATUS_SUFFIX, e))
}

/// Opens (or creates) `{ns}/state` and creates exod's publisher.
///
/// Never blocks: the service overflows safely (a full subscriber queue loses its *oldest*
/// sample, visible as a `sequence` gap), and the back-pressure strategy is `DiscardData` as a
/// second guard. The publisher preallocates [`qos::STATE_PREALLOCATED_SAMPLES`] slots.
pub fn open_state_publisher(node: &BusNode, ns: &Namespace) -> Result<StatePublisher, BusError> {
    let service = state_service(node, ns)?;
    service
        .publisher_builder()
        .max_loaned_samples(qos::STATE_PUBLISHER_MAX_LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .override_sample_preallocation(|worst_case| worst_case.min(qos::STATE_PREALLOCATED_SAMPLES))
        .create()
        .map_err(|e| port_error(ns, STATE_SUFFIX, "publisher", e))
}

/// Opens (or creates) `{ns}/state` and creates a subscriber that buffers up to `buffer_size`
/// samples (1..=[`qos::STATE_SUBSCRIBER_MAX_BUFFER`]; 0 is treated as 1). A logger wants the
/// maximum; a display wants a few. Once the buffer is full the oldest samples are overwritten.
pub fn open_state_subscriber(node: &BusNode, ns: &Namespace, buffer_size: usize) -> Result<StateSubscriber, BusError> {
    check_buffer(ns, STATE_SUFFIX, buffer_size, qos::STATE_SUBSCRIBER_MAX_BUFFER)?;
    let service = state_service(node, ns)?;
    service
        .subscriber_builder()
        .buffer_size(buffer_size.max(1))
        .create()
        .map_err(|e| port_error(ns, STATE_SUFFIX, "subscriber", e))
}

/// Opens (or creates) `{ns}/events` and creates exod's event publisher (never blocks, like
/// [`open_state_publisher`]). The last [`qos::EVENTS_HISTORY`] events are replayed to each new
/// subscriber when the publisher next sends or calls `update_connections()`.
pub fn open_events_publisher(node: &BusNode, ns: &Namespace) -> Result<EventPublisher, BusError> {
    let service = events_service(node, ns)?;
    service
        .publisher_builder()
        .max_loaned_samples(qos::EVENTS_PUBLISHER_MAX_LOANED)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| port_error(ns, EVENTS_SUFFIX, "publisher", e))
}

/// Opens (or creates) `{ns}/events` and creates a subscriber buffering up to `buffer_size`
/// events (1..=[`qos::EVENTS_SUBSCRIBER_MAX_BUFFER`]; 0 is treated as 1). It requests the full
/// history that fits its buffer.
pub fn open_events_subscriber(node: &BusNode, ns: &Namespace, buffer_size: usize) -> Result<EventSubscriber, BusError> {
    check_buffer(ns, EVENTS_SUFFIX, buffer_size, qos::EVENTS_SUBSCRIBER_MAX_BUFFER)?;
    let service = events_service(node, ns)?;
    service
        .subscriber_builder()
        .buffer_size(buffer_size.max(1))
        .history_request(qos::EVENTS_HISTORY.min(buffer_size.max(1)))
        .create()
        .map_err(|e| port_error(ns, EVENTS_SUFFIX, "subscriber", e))
}

/// Opens (or creates) `{ns}/supervisor-heartbeat` and creates the supervisor's publisher
/// (never blocks).
pub fn open_heartbeat_publisher(node: &BusNode, ns: &Namespace) -> Result<HeartbeatPublisher, BusError> {
    let service = heartbeat_service(node, ns)?;
    service
        .publisher_builder()
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| port_error(ns, HEARTBEAT_SUFFIX, "publisher", e))
}

/// Opens (or creates) `{ns}/supervisor-heartbeat` and creates a subscriber with a
/// [`qos::HEARTBEAT_SUBSCRIBER_BUFFER`]-sample buffer (drain it and keep the newest).
pub fn open_heartbeat_subscriber(node: &BusNode, ns: &Namespace) -> Result<HeartbeatSubscriber, BusError> {
    let service = heartbeat_service(node, ns)?;
    service
        .subscriber_builder()
        .buffer_size(qos::HEARTBEAT_SUBSCRIBER_BUFFER)
        .create()
        .map_err(|e| port_error(ns, HEARTBEAT_SUFFIX, "subscriber", e))
}

/// Opens (or creates) `{ns}/logger-status` and creates exo-logger's publisher (never blocks).
/// The logger calls `update_connections()` every loop so that a late subscriber gets the
/// latest status ([`qos::LOGGER_STATUS_HISTORY`]) at once.
pub fn open_logger_status_publisher(node: &BusNode, ns: &Namespace) -> Result<LoggerStatusPublisher, BusError> {
    let service = logger_status_service(node, ns)?;
    service
        .publisher_builder()
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| port_error(ns, LOGGER_STATUS_SUFFIX, "publisher", e))
}

/// Opens (or creates) `{ns}/logger-status` and creates a subscriber (drain it and keep the
/// newest). Also returns how many publishers (running loggers) the service has right now, so
/// that a one-shot reader knows whether a status is worth waiting for.
pub fn open_logger_status_subscriber(
    node: &BusNode,
    ns: &Namespace,
) -> Result<(LoggerStatusSubscriber, usize), BusError> {
    let service = logger_status_service(node, ns)?;
    let sub = service
        .subscriber_builder()
        .buffer_size(qos::LOGGER_STATUS_SUBSCRIBER_BUFFER)
        .history_request(qos::LOGGER_STATUS_HISTORY)
        .create()
        .map_err(|e| port_error(ns, LOGGER_STATUS_SUFFIX, "subscriber", e))?;
    Ok((sub, iceoryx2::prelude::PortFactory::dynamic_config(&service).number_of_publishers()))
}

/// Set iceoryx2's own log level from `IOX2_LOG_LEVEL` if given, else to errors only: its
/// warnings (e.g. "no config file was loaded", which is expected with the default config) would
/// otherwise interleave with every exo process's output.
pub fn init_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Free space the domain's file system must have before exod creates its services: twice the
/// state service's data segment (its publisher's preallocation) plus 8 MiB for the events,
/// heartbeat, connection and management segments.
pub const REQUIRED_FREE_BYTES: u64 =
    2 * (qos::STATE_PREALLOCATED_SAMPLES * core::mem::size_of::<StateSample>()) as u64 + (8 << 20);

/// Free space a client (logger, supervisor) needs for its node, port and connection segments:
/// 1 MiB (a 4096-sample subscriber's connection segment is about 100 KiB).
pub const CLIENT_FREE_BYTES: u64 = 1 << 20;

/// Before a process creates iceoryx2 resources: the domain's file system has `needed` bytes
/// free ([`REQUIRED_FREE_BYTES`] for exod, [`CLIENT_FREE_BYTES`] for a client), else a clear
/// error (instead of a SIGBUS when a page of a segment is first touched).
pub fn check_space(domain: &Domain, needed: u64) -> Result<(), BusError> {
    let root = domain.iceoryx2_root();
    let free = free_bytes(&root).map_err(|e| BusError::Space {
        dir: root.display().to_string(),
        reason: format!("cannot read the free space: {e}"),
    })?;
    if free < needed {
        return Err(BusError::Space {
            dir: root.display().to_string(),
            reason: format!("only {} KiB free on its file system, this process needs {} KiB", free >> 10, needed >> 10),
        });
    }
    Ok(())
}

fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(std::io::Error::other)?;
    let mut st: libc::statvfs = unsafe { core::mem::zeroed() };
    // SAFETY: c is NUL-terminated, st a valid out-pointer.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st.f_bavail as u64 * st.f_frsize as u64)
}

/// After exod created its ports: allocates the pages of every segment file of the domain
/// (`fallocate`, keeping the size), so that no later first touch of a page can find the file
/// system full and raise SIGBUS. Returns the bytes reserved; `Err` (ENOSPC) means the file
/// system is full now, reported at start-up instead of as a crash later.
pub fn reserve_segments(domain: &Domain) -> Result<u64, BusError> {
    use std::os::fd::AsRawFd;
    let root = domain.iceoryx2_root();
    let err = |reason: String| BusError::Space { dir: root.display().to_string(), reason };
    let entries = std::fs::read_dir(&root).map_err(|e| err(format!("cannot list: {e}")))?;
    let mut reserved = 0u64;
    for entry in entries.flatten() {
        let Ok(meta) = entry.metadata() else { continue };
        if !meta.is_file() || meta.len() == 0 || meta.permissions().mode() & 0o200 == 0 {
            continue;
        }
        let Ok(file) = std::fs::OpenOptions::new().write(true).open(entry.path()) else { continue };
        // SAFETY: fallocate on an open descriptor; mode 0 allocates without changing the size.
        let rc = unsafe { libc::fallocate(file.as_raw_fd(), 0, 0, meta.len() as libc::off_t) };
        if rc != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EOPNOTSUPP) {
                continue;
            }
            return Err(err(format!(
                "cannot allocate the {} KiB of {}: {e}",
                meta.len() >> 10,
                entry.path().display()
            )));
        }
        reserved += meta.len();
    }
    Ok(reserved)
}
