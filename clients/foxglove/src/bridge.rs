//! The bus thread: exod's iceoryx2 streams in, one queue per Foxglove client out.
//!
//! Like exo-logger it drains its subscribers every millisecond and admits only the samples and
//! events of the exod holding the prefix lock ([`SessionGate`]). A message is turned into JSON
//! once, only if some client is subscribed to its channel and due for it, and is handed to
//! each such client's queue without waiting: a full queue drops the message for that client
//! and counts it. The state is decimated per client: a client gets a sample only if it is at
//! least `1 / max_rate_hz` after the last one it got (by exod's time of the cycle), so at the
//! default 100 Hz every tenth sample of exod's 1 kHz loop; `max_rate_hz = 0` is the full rate.

use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use exo_client_common::clock::{monotonic_ns, realtime_ns};
use exo_client_common::command::CommandSender;
use exo_client_common::connect::{retry, Bus};
use exo_client_common::format::reply_text;
use exo_client_common::json::{EventJson, LogJson, StateJson};
use exo_client_common::session::{Admission, SessionGate};
use exo_ipc_types::bus::{qos, Ipc};
use exo_ipc_types::domain::{Domain, DomainError};
use exo_ipc_types::{Event, JointGains, StateSample, ALL_JOINTS};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ZeroCopySend;

use crate::connection::{self, Connection, GainsSource, Outgoing, Shared, CLIENT_QUEUE};
use crate::protocol::{self, Channel};

const WHO: &str = "exo-foxglove";

/// At most this many clients at once; more are refused (each has a thread and a queue).
pub const MAX_CLIENTS: usize = 16;

/// How `exo-foxglove` runs.
#[derive(Debug, Clone)]
pub struct Config {
    /// The domain (runtime directory and prefix) of the exod to show.
    pub domain: Domain,
    /// Most state samples per second per client; 0: every sample.
    pub max_rate_hz: f64,
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// This user may not open exod's iceoryx2 domain.
    #[error(transparent)]
    Access(DomainError),
    /// The listening socket.
    #[error("cannot listen: {0}")]
    Listen(std::io::Error),
}

/// One client as the bus thread sees it.
struct Client {
    shared: Arc<Shared>,
    queue: SyncSender<Outgoing>,
    /// exod's time from which the next state sample is due for it.
    state_due_ns: u64,
    /// Whether its queue was full at the last message (to log the start and end of a stall).
    stalled: bool,
}

impl Client {
    /// Queues `m` without waiting; false if the connection is gone.
    fn offer(&mut self, m: &Outgoing) -> bool {
        match self.queue.try_send(m.clone()) {
            Ok(()) => {
                if self.stalled {
                    self.stalled = false;
                    tracing::info!(peer = %self.shared.peer, dropped = self.dropped(), "client caught up");
                }
                true
            }
            Err(TrySendError::Full(_)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                if !self.stalled {
                    self.stalled = true;
                    tracing::warn!(peer = %self.shared.peer, queue = CLIENT_QUEUE, "client too slow: dropping messages for it");
                }
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }

    fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }
}

/// The state decimation period, ns (0: every sample).
pub fn state_period_ns(max_rate_hz: f64) -> u64 {
    if max_rate_hz > 0.0 {
        (1e9 / max_rate_hz).round() as u64
    } else {
        0
    }
}

/// Whether a sample of exod's time `t_ns` is due for a client whose next one is due at
/// `*due_ns`; if so, the one after is due a period later.
pub fn state_due(due_ns: &mut u64, t_ns: u64, period_ns: u64) -> bool {
    if t_ns < *due_ns {
        return false;
    }
    *due_ns = t_ns.saturating_add(period_ns);
    true
}

/// Accepts connections on `listener` until `stop`: each one gets a thread that does the
/// handshake and then registers the client with the bus thread through `register`.
fn accept_loop(
    listener: TcpListener,
    register: Sender<(Arc<Shared>, SyncSender<Outgoing>)>,
    stop: Arc<AtomicBool>,
    domain: Domain,
) {
    let prefix = domain.ns().prefix().to_owned();
    // One connection to exod for every client's getParameters (its request ids are this
    // process's: a second sender would repeat them, and exod refuses a replay).
    let exod = std::sync::Mutex::new(CommandSender::new(&domain, WHO));
    let gains: GainsSource = Arc::new(move || exod_gains(&mut exod.lock().unwrap_or_else(|e| e.into_inner())));
    let session_id = realtime_ns().to_string();
    let server_info = Arc::<str>::from(protocol::server_info(&prefix, &session_id));
    let advertise = Arc::<str>::from(protocol::advertise());
    let live = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    while !stop.load(Ordering::Relaxed) {
        let (stream, peer) = match listener.accept() {
            Ok(c) => c,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
            Err(e) => {
                tracing::warn!(error = %e, "accept failed");
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        if live.load(Ordering::SeqCst) >= MAX_CLIENTS {
            tracing::warn!(%peer, max = MAX_CLIENTS, "refused: too many clients");
            drop(stream);
            continue;
        }
        let _ = stream.set_nonblocking(false);
        live.fetch_add(1, Ordering::SeqCst);
        let (register, stop, live) = (register.clone(), stop.clone(), live.clone());
        let (server_info, advertise, gains) = (server_info.clone(), advertise.clone(), gains.clone());
        let spawned = std::thread::Builder::new().name("foxglove-client".into()).spawn(move || {
            serve_client(stream, peer, (&server_info, &advertise), gains, &register, &stop);
            live.fetch_sub(1, Ordering::SeqCst);
        });
        if let Err(e) = spawned {
            tracing::warn!(%peer, error = %e, "cannot start a client thread");
        }
    }
}

/// How long a `getParameters` waits for exod's answer.
const GAINS_TIMEOUT: Duration = Duration::from_secs(2);

/// Every joint's gains as exod has them now (`get_gains` on its command socket, role read: the
/// source of `exoctl get-gains`), or why not.
fn exod_gains(exod: &mut CommandSender) -> Result<Vec<JointGains>, String> {
    match exod.get_gains(ALL_JOINTS, GAINS_TIMEOUT) {
        Ok((reply, joints)) if reply.is_accepted() => Ok(joints),
        Ok((reply, _)) => Err(reply_text(&reply)),
        Err(e) => Err(e.to_string()),
    }
}

fn serve_client(
    stream: std::net::TcpStream,
    peer: SocketAddr,
    (server_info, advertise): (&str, &str),
    gains: GainsSource,
    register: &Sender<(Arc<Shared>, SyncSender<Outgoing>)>,
    stop: &AtomicBool,
) {
    let ws = match connection::handshake(stream, server_info, advertise) {
        Ok(ws) => ws,
        Err(e) => return tracing::info!(%peer, "{e}"),
    };
    let shared = Arc::new(Shared::new(peer));
    let (queue, rx) = mpsc::sync_channel(CLIENT_QUEUE);
    if register.send((shared.clone(), queue)).is_err() {
        return;
    }
    tracing::info!(%peer, "client connected");
    let mut conn = Connection::new(ws, shared.clone(), gains);
    let end = conn.run(&rx, stop);
    tracing::info!(%peer, sent = conn.sent, dropped = shared.dropped.load(Ordering::Relaxed), "client gone: {end}");
}

/// The bus thread's state.
struct Fanout {
    clients: Vec<Client>,
    period_ns: u64,
    gate: SessionGate,
}

impl Fanout {
    /// Whether a message of `session` comes from the exod holding the prefix lock.
    fn admits(&mut self, session: u64) -> bool {
        self.gate.admit(session) != Admission::Foreign
    }

    fn wants(&self, channel: Channel) -> bool {
        self.clients.iter().any(|c| c.shared.subscribed(channel))
    }

    fn state(&mut self, sample: &StateSample) {
        if !self.wants(Channel::State) {
            return;
        }
        let t = sample.monotonic_ns;
        let period = self.period_ns;
        let mut payload: Option<Outgoing> = None;
        for c in &mut self.clients {
            if !c.shared.subscribed(Channel::State) || !state_due(&mut c.state_due_ns, t, period) {
                continue;
            }
            let m = payload.get_or_insert_with(|| Outgoing {
                channel: Channel::State,
                receive_ns: realtime_ns(),
                payload: json_bytes(&StateJson::from(sample)),
            });
            c.offer(m);
        }
    }

    fn event(&mut self, event: &Event) {
        let receive_ns = realtime_ns();
        if self.wants(Channel::Events) {
            let m = Outgoing { channel: Channel::Events, receive_ns, payload: json_bytes(&EventJson::from(event)) };
            self.fan(&m);
        }
        if self.wants(Channel::Faults) {
            // When it happened on the wall clock: the event history reaches a new subscriber late.
            let happened = receive_ns.saturating_sub(monotonic_ns().saturating_sub(event.monotonic_ns));
            if let Some(log) = LogJson::of_fault(event, happened) {
                self.fan(&Outgoing { channel: Channel::Faults, receive_ns, payload: json_bytes(&log) });
            }
        }
    }

    fn fan(&mut self, m: &Outgoing) {
        for c in &mut self.clients {
            if c.shared.subscribed(m.channel) {
                c.offer(m);
            }
        }
    }
}

/// Hands every sample `subscriber` holds now to `f`.
fn drain<T: std::fmt::Debug + ZeroCopySend>(subscriber: &Subscriber<Ipc, T, ()>, what: &str, mut f: impl FnMut(&T)) {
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

fn json_bytes<T: serde::Serialize>(v: &T) -> Arc<[u8]> {
    serde_json::to_vec(v).unwrap_or_default().into()
}

/// The default port: Foxglove's own default for a WebSocket connection.
pub const DEFAULT_PORT: u16 = 8765;

/// What to listen on: `--listen ADDR:PORT` if given, else `--port PORT` (default
/// [`DEFAULT_PORT`]) on 127.0.0.1, the loopback: the view has no authentication.
pub fn listen_addr(listen: Option<SocketAddr>, port: Option<u16>) -> SocketAddr {
    listen.unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], port.unwrap_or(DEFAULT_PORT))))
}

/// Binds `listen` and returns the listener and the address bound (the port chosen for port 0).
pub fn bind(listen: SocketAddr) -> Result<(TcpListener, SocketAddr), BridgeError> {
    let listener = TcpListener::bind(listen).map_err(BridgeError::Listen)?;
    listener.set_nonblocking(true).map_err(BridgeError::Listen)?;
    let addr = listener.local_addr().map_err(BridgeError::Listen)?;
    Ok((listener, addr))
}

/// Serves Foxglove clients on `listener` from exod's streams until `stop`.
pub fn run(cfg: &Config, listener: TcpListener, stop: &Arc<AtomicBool>) -> Result<(), BridgeError> {
    if let Err(e @ DomainError::WrongUser { .. }) = cfg.domain.check_iceoryx2_access() {
        return Err(BridgeError::Access(e));
    }
    let give_up = || stop.load(Ordering::SeqCst);
    let retry_every = Duration::from_millis(500);
    let Some(bus) = retry("create iceoryx2 node", retry_every, &give_up, || Bus::new(WHO, &cfg.domain)) else {
        return Ok(());
    };
    // Drained every millisecond; the logger's buffer (~4 s at 1 kHz): a stall of this thread
    // loses nothing that short.
    let Some(states) = retry("open state subscriber", retry_every, &give_up, || {
        bus.state_subscriber(qos::STATE_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(());
    };
    let Some(events) = retry("open events subscriber", retry_every, &give_up, || {
        bus.events_subscriber(qos::EVENTS_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(());
    };

    let (register, registered): (Sender<_>, Receiver<_>) = mpsc::channel();
    let acceptor = {
        let (stop, domain) = (stop.clone(), cfg.domain.clone());
        std::thread::Builder::new()
            .name("foxglove-accept".into())
            .spawn(move || accept_loop(listener, register, stop, domain))
            .map_err(BridgeError::Listen)?
    };
    let mut f = Fanout {
        clients: Vec::new(),
        period_ns: state_period_ns(cfg.max_rate_hz),
        gate: SessionGate::new(&cfg.domain),
    };
    while !stop.load(Ordering::SeqCst) {
        while let Ok((shared, queue)) = registered.try_recv() {
            f.clients.push(Client { shared, queue, state_due_ns: 0, stalled: false });
        }
        drain(&states, "state", |sample| {
            if f.admits(sample.session) {
                f.state(sample);
            }
        });
        drain(&events, "events", |event| {
            if f.admits(event.session) {
                f.event(event);
            }
        });
        f.clients.retain(|c| !c.shared.is_closed());
        std::thread::sleep(Duration::from_millis(1));
    }
    // Dropping the queues ends the client threads (each closes its connection).
    drop(f);
    let _ = acceptor.join();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_is_the_loopback_at_8765() {
        assert_eq!(listen_addr(None, None), "127.0.0.1:8765".parse().unwrap());
        assert_eq!(listen_addr(None, Some(9000)), "127.0.0.1:9000".parse().unwrap());
        assert_eq!(listen_addr(Some("0.0.0.0:1".parse().unwrap()), None), "0.0.0.0:1".parse().unwrap());
    }

    #[test]
    fn at_100_hz_every_tenth_millisecond_sample_is_due_and_at_0_every_one() {
        let period = state_period_ns(100.0);
        assert_eq!(period, 10_000_000);
        let mut due = 0;
        let sent: Vec<u64> = (1..=100u64).filter(|&i| state_due(&mut due, i * 1_000_000, period)).collect();
        assert_eq!(sent, (1..=100).step_by(10).collect::<Vec<_>>());
        let mut due = 0;
        assert!((1..=100u64).all(|i| state_due(&mut due, i * 1_000_000, state_period_ns(0.0))));
    }
}
