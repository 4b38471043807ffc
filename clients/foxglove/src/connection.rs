//! One Foxglove client: the WebSocket handshake, its subscriptions, and the messages the bus
//! thread queued for it.
//!
//! Each client has its own thread, and a bounded queue between the bus thread and it
//! ([`CLIENT_QUEUE`] messages). The bus thread never waits for a client: when the queue is
//! full it drops the message for that client and counts it ([`Shared::dropped`]). This thread
//! stops taking from the queue while the socket does not take what was written (a client that
//! does not read), so a stalled client costs its own messages and nothing else.

use std::io::{ErrorKind, Read};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::http::{HeaderValue, StatusCode};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Error as WsError, Message, WebSocket};

use exo_ipc_types::JointGains;

use crate::protocol::{self, Channel, ClientError, ClientOp, Level, SUBPROTOCOL};

/// Messages queued for one client: ~1 s of exod's state at full rate.
pub const CLIENT_QUEUE: usize = 1024;

/// The largest message a client may send: a subscribe for every channel is ~100 bytes.
pub const MAX_CLIENT_MESSAGE: usize = 64 * 1024;

/// How long a new connection has to complete the handshake (a silent one is dropped).
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// How often the thread looks at the socket when nothing is queued.
const POLL: Duration = Duration::from_millis(2);

/// How long a closing connection waits for the client to take the close frame and go.
const LINGER: Duration = Duration::from_secs(1);

/// Messages written to the socket before one flush.
const BATCH: usize = 64;

/// A message for the clients subscribed to its channel.
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// The channel.
    pub channel: Channel,
    /// When exo-foxglove received it, ns since the Unix epoch (Message Data's receive time).
    pub receive_ns: u64,
    /// The JSON message.
    pub payload: Arc<[u8]>,
}

/// What the bus thread and a client's thread share.
#[derive(Debug)]
pub struct Shared {
    /// The client's address.
    pub peer: SocketAddr,
    subscribed: [AtomicBool; 3],
    /// Messages the bus thread dropped for this client (its queue was full).
    pub dropped: AtomicU64,
    closed: AtomicBool,
}

impl Shared {
    /// For a client at `peer`, subscribed to nothing.
    pub fn new(peer: SocketAddr) -> Shared {
        Shared { peer, subscribed: Default::default(), dropped: AtomicU64::new(0), closed: AtomicBool::new(false) }
    }

    /// Whether the client has a subscription to `channel`.
    pub fn subscribed(&self, channel: Channel) -> bool {
        self.subscribed[channel.index()].load(Ordering::Relaxed)
    }

    /// Whether the connection has ended.
    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Relaxed)
    }
}

fn ws_config() -> WebSocketConfig {
    WebSocketConfig::default()
        .read_buffer_size(16 * 1024)
        .write_buffer_size(64 * 1024)
        .max_write_buffer_size(4 << 20)
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE))
}

/// Accepts the handshake only for a client offering [`SUBPROTOCOL`], and selects it.
#[allow(clippy::result_large_err)] // tungstenite's callback type
fn select_subprotocol(request: &Request, mut response: Response) -> Result<Response, ErrorResponse> {
    let offered = request
        .headers()
        .get_all("Sec-WebSocket-Protocol")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == SUBPROTOCOL);
    if !offered {
        let mut refusal = ErrorResponse::new(Some(format!("this server speaks the {SUBPROTOCOL} subprotocol only\n")));
        *refusal.status_mut() = StatusCode::BAD_REQUEST;
        return Err(refusal);
    }
    response.headers_mut().insert("Sec-WebSocket-Protocol", HeaderValue::from_static(SUBPROTOCOL));
    Ok(response)
}

/// Does the handshake on `stream` and sends `serverInfo` and `advertise`.
pub fn handshake(stream: TcpStream, server_info: &str, advertise: &str) -> Result<WebSocket<TcpStream>, String> {
    let _ = stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT));
    let _ = stream.set_write_timeout(Some(HANDSHAKE_TIMEOUT));
    let _ = stream.set_nodelay(true);
    let mut ws = tungstenite::accept_hdr_with_config(stream, select_subprotocol, Some(ws_config()))
        .map_err(|e| format!("handshake failed: {e}"))?;
    ws.send(Message::text(server_info)).map_err(|e| format!("sending serverInfo: {e}"))?;
    ws.send(Message::text(advertise)).map_err(|e| format!("sending advertise: {e}"))?;
    ws.get_mut().set_nonblocking(true).map_err(|e| format!("cannot make the socket non-blocking: {e}"))?;
    Ok(ws)
}

/// Where a connection reads the parameters: exod's gains, or why not (one call per
/// `getParameters`, on the client's own thread).
pub type GainsSource = Arc<dyn Fn() -> Result<Vec<JointGains>, String> + Send + Sync>;

/// A connected client.
pub struct Connection {
    ws: WebSocket<TcpStream>,
    shared: Arc<Shared>,
    gains: GainsSource,
    /// The client's subscription id per channel.
    subscriptions: [Option<u32>; 3],
    /// Written to the socket but not yet taken by it.
    pending: bool,
    /// Messages written.
    pub sent: u64,
}

fn would_block(e: &WsError) -> bool {
    matches!(e, WsError::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut))
}

impl Connection {
    /// A client that completed the [`handshake`], its parameters read from `gains`.
    pub fn new(ws: WebSocket<TcpStream>, shared: Arc<Shared>, gains: GainsSource) -> Connection {
        Connection { ws, shared, gains, subscriptions: [None; 3], pending: false, sent: 0 }
    }

    /// Serves the client until it goes, the bus thread drops its queue, or `stop`; returns why
    /// it ended.
    pub fn run(&mut self, queue: &Receiver<Outgoing>, stop: &AtomicBool) -> String {
        let end = self.serve(queue, stop);
        self.shared.closed.store(true, Ordering::Relaxed);
        for s in &self.shared.subscribed {
            s.store(false, Ordering::Relaxed);
        }
        end
    }

    fn serve(&mut self, queue: &Receiver<Outgoing>, stop: &AtomicBool) -> String {
        loop {
            if stop.load(Ordering::Relaxed) {
                self.close(CloseCode::Away, "exo-foxglove is stopping");
                return "exo-foxglove stopping".to_owned();
            }
            if let Some(end) = self.read_all() {
                return end;
            }
            if self.pending {
                match self.ws.flush() {
                    Ok(()) => self.pending = false,
                    Err(e) if would_block(&e) => {
                        std::thread::sleep(POLL);
                        continue;
                    }
                    Err(e) => return ended(e),
                }
            }
            let first = match queue.recv_timeout(POLL) {
                Ok(m) => m,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => {
                    self.close(CloseCode::Away, "exo-foxglove is stopping");
                    return "exo-foxglove stopping".to_owned();
                }
            };
            if let Some(end) = self.write(first) {
                return end;
            }
            for _ in 1..BATCH {
                match queue.try_recv() {
                    Ok(m) => {
                        if let Some(end) = self.write(m) {
                            return end;
                        }
                    }
                    Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
                }
            }
            match self.ws.flush() {
                Ok(()) => {}
                Err(e) if would_block(&e) => self.pending = true,
                Err(e) => return ended(e),
            }
        }
    }

    /// Handles everything the client sent; `Some(why)` if the connection is over.
    fn read_all(&mut self) -> Option<String> {
        loop {
            match self.ws.read() {
                Ok(Message::Text(text)) => self.on_text(text.as_str()),
                Ok(Message::Binary(_)) => self.refuse(&ClientError::Binary),
                Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_) | Message::Close(_)) => {}
                Err(e) if would_block(&e) => return None,
                Err(WsError::Capacity(_)) => {
                    // The rest of the frame is unread: the stream cannot be parsed further.
                    let e = ClientError::TooBig { limit: MAX_CLIENT_MESSAGE };
                    self.refuse(&e);
                    self.close(CloseCode::Size, "message too big");
                    return Some(e.to_string());
                }
                Err(e) => return Some(ended(e)),
            }
        }
    }

    fn on_text(&mut self, text: &str) {
        match protocol::parse_client(text) {
            Ok(ClientOp::Subscribe(subs)) => {
                for s in subs {
                    self.subscribe(s.id, s.channel_id);
                }
            }
            Ok(ClientOp::Unsubscribe(ids)) => {
                for id in ids {
                    self.unsubscribe(id);
                }
            }
            // Asked of exod each time: the values are what exod has now, never a copy kept here.
            Ok(ClientOp::GetParameters { names, id }) => match (self.gains)() {
                Ok(joints) => {
                    self.send_text(protocol::parameter_values(&protocol::parameters(&joints), &names, id.as_deref()))
                }
                Err(e) => self.send_text(protocol::status_for(
                    Level::Error,
                    &format!("cannot read exod's parameters: {e}"),
                    id.as_deref(),
                )),
            },
            Ok(ClientOp::SetParameters { id }) => self.send_text(protocol::status_for(
                Level::Error,
                "parameters are read-only here: set gains with `exoctl set-gains` (role engineer), which exod checks",
                id.as_deref(),
            )),
            Err(e) => self.refuse(&e),
        }
    }

    fn subscribe(&mut self, id: u32, channel_id: u64) {
        let Some(channel) = Channel::from_id(channel_id) else {
            return self.status(Level::Error, &format!("subscription {id}: no channel {channel_id}"));
        };
        if self.subscriptions.contains(&Some(id)) {
            return self.status(Level::Error, &format!("subscription id {id} is in use"));
        }
        if let Some(other) = self.subscriptions[channel.index()] {
            return self.status(Level::Error, &format!("channel {channel_id} is already subscribed as {other}"));
        }
        self.subscriptions[channel.index()] = Some(id);
        self.shared.subscribed[channel.index()].store(true, Ordering::Relaxed);
    }

    fn unsubscribe(&mut self, id: u32) {
        match self.subscriptions.iter().position(|s| *s == Some(id)) {
            Some(i) => {
                self.subscriptions[i] = None;
                self.shared.subscribed[i].store(false, Ordering::Relaxed);
            }
            None => self.status(Level::Error, &format!("no subscription {id}")),
        }
    }

    fn refuse(&mut self, e: &ClientError) {
        self.status(Level::Error, &e.to_string());
    }

    /// Queues a `status`; a socket that does not take it now gets it with the next flush.
    fn status(&mut self, level: Level, message: &str) {
        self.send_text(protocol::status(level, message));
    }

    /// Queues a text message; a socket that does not take it now gets it with the next flush.
    fn send_text(&mut self, text: String) {
        match self.ws.send(Message::text(text)) {
            Err(e) if would_block(&e) => self.pending = true,
            _ => {}
        }
    }

    /// Writes `m` if the client is subscribed to its channel; `Some(why)` if the connection is
    /// over.
    fn write(&mut self, m: Outgoing) -> Option<String> {
        let subscription = self.subscriptions[m.channel.index()]?;
        let frame = protocol::message_data(subscription, m.receive_ns, &m.payload);
        match self.ws.write(Message::Binary(frame.into())) {
            Ok(()) => self.sent += 1,
            // Buffered: it goes out with a later flush.
            Err(e) if would_block(&e) => {
                self.sent += 1;
                self.pending = true;
            }
            Err(WsError::WriteBufferFull(_)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                self.pending = true;
            }
            Err(e) => return Some(ended(e)),
        }
        None
    }

    /// Sends a close frame, gives the socket a moment to take it, and reads what the client
    /// still sends until it closes (or [`LINGER`]): closing a socket with unread data resets
    /// the connection, and the client might lose the close frame and the status before it.
    fn close(&mut self, code: CloseCode, reason: &str) {
        let _ = self.ws.close(Some(CloseFrame { code, reason: reason.into() }));
        let deadline = Instant::now() + LINGER;
        while Instant::now() < deadline {
            match self.ws.flush() {
                Err(e) if would_block(&e) => std::thread::sleep(POLL),
                _ => break,
            }
        }
        let socket = self.ws.get_mut();
        let _ = socket.shutdown(Shutdown::Write);
        let mut discard = [0u8; 4096];
        while Instant::now() < deadline {
            match socket.read(&mut discard) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) => {
                    std::thread::sleep(POLL)
                }
                Err(_) => break,
            }
        }
    }
}

fn ended(e: WsError) -> String {
    match e {
        WsError::ConnectionClosed | WsError::AlreadyClosed => "closed by the client".to_owned(),
        e => e.to_string(),
    }
}
