//! The routes, the accept loop and the browsers' WebSocket connections.
//!
//! | route | who | what |
//! |---|---|---|
//! | `GET /`, `/app.js`, `/style.css` | anyone | the page |
//! | `GET /ws` | anyone (same origin) | the live stream; `{"type":"stop"}` stops the knee |
//! | `POST /api/stop` | anyone (same origin) | `stop` to exod; the reply |
//! | `GET /api/me` | anyone | the logged-in user and role, or the viewer |
//! | `GET /api/status` | anyone | state samples seen, browsers with their sent/dropped counts |
//! | `POST /api/login`, `/api/logout` | anyone (same origin) | a session cookie |
//! | `GET /api/rig` | anyone | the rig's limits |
//! | `GET /api/profiles`, `POST /api/profiles` | therapist, engineer | patient profiles |
//! | `POST /api/exercise` | therapist, engineer | `start_exercise` from a profile; exod's reply |
//! | `POST /api/command` | therapist, engineer | `enable`, `disable`, `stop_trajectory`, `reset_fault`, `pause_exercise`, `resume_exercise`, `stop_exercise` |
//! | `GET /api/summary`, `/api/summary.csv` | therapist, engineer | the last exercise's summary |
//!
//! Every `POST` and the WebSocket handshake must come from this site's own page (`Origin`,
//! [`Request::same_origin`]) and every `POST` must be `application/json`: with the
//! `SameSite=Strict` cookie that is the CSRF defence. Every mutating action is audited.

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exo_client_common::command::{CommandSender, DEFAULT_TIMEOUT};
use exo_client_common::format::reply_text;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind};
use serde_json::{json, Value};
use tungstenite::protocol::Role as WsRole;
use tungstenite::{Message, WebSocket};

use crate::audit::Audit;
use crate::auth::{LoginLimiter, Role, Session, Sessions, Users};
use crate::exercise::ExerciseRequest;
use crate::http::{accept_websocket, read_request, ReadError, Request, Response, REQUEST_TIMEOUT};
use crate::live::{Browser, Live};
use crate::profiles::{Profile, ProfileError, Store};
use crate::rig::Rig;

/// The session cookie's name.
pub const COOKIE: &str = "exo_hmi_session";
/// At most this many connections are served at once; more go to the stop lane.
pub const MAX_CONNECTIONS: usize = 64;
/// Connections beyond [`MAX_CONNECTIONS`] waiting for the stop lane; more are refused.
pub const STOP_LANE_BACKLOG: usize = 8;
/// How long a connection on the stop lane may take to send its request.
pub const STOP_LANE_REQUEST_TIMEOUT: Duration = Duration::from_secs(1);
/// The WebSocket's kernel send buffer, bytes (~1 s of the page's state).
pub const SEND_BUFFER: usize = 32 * 1024;
/// Longest WebSocket message a browser may send.
pub const MAX_WS_MESSAGE: usize = 4096;

const INDEX: &str = include_str!("web/index.html");
const APP_JS: &str = include_str!("web/app.js");
const STYLE: &str = include_str!("web/style.css");

/// Everything a request handler needs.
pub struct Hmi {
    /// exod's domain.
    pub domain: Domain,
    /// The rig's limits.
    pub rig: Rig,
    /// The accounts.
    pub users: Users,
    /// Logged-in sessions.
    pub sessions: Sessions,
    /// Failed logins.
    pub limiter: LoginLimiter,
    /// The audit trail.
    pub audit: Audit,
    /// Patient profiles.
    pub profiles: Store,
    /// The bus thread's fan-out.
    pub live: Live,
    /// `; Secure` on the cookie (served behind TLS).
    pub secure_cookie: bool,
    /// The stop's own connection to exod: a stop never queues behind another command.
    stop_lane: Mutex<CommandSender>,
    /// Every other command's connection.
    command_lane: Mutex<CommandSender>,
}

impl Hmi {
    /// The shared state of a server.
    #[allow(clippy::too_many_arguments)]
    pub fn new(domain: Domain, rig: Rig, users: Users, audit: Audit, profiles: Store, secure_cookie: bool) -> Hmi {
        let stop_lane = Mutex::new(CommandSender::new(&domain, "exo-hmi"));
        let command_lane = Mutex::new(CommandSender::new(&domain, "exo-hmi"));
        Hmi {
            domain,
            rig,
            users,
            sessions: Sessions::default(),
            limiter: LoginLimiter::default(),
            audit,
            profiles,
            live: Live::default(),
            secure_cookie,
            stop_lane,
            command_lane,
        }
    }

    fn session(&self, req: &Request) -> Option<Session> {
        req.cookie(COOKIE).and_then(|t| self.sessions.get(t))
    }

    /// Sends `stop` to exod on the stop lane and audits it; the reply for the page.
    fn stop(&self, who: Option<&Session>, peer: &str, via: &str) -> Response {
        let (user, role) = who.map_or(("-", "viewer"), |s| (s.user.as_str(), s.role.name()));
        let result = self
            .stop_lane
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .send_and_wait(Command::new(CommandKind::Stop), DEFAULT_TIMEOUT);
        let (status, body, outcome) = match result {
            Ok(r) if r.is_accepted() => (200, json!({"accepted": true, "reply": reply_text(&r)}), "ok".to_owned()),
            Ok(r) => (409, json!({"accepted": false, "reply": reply_text(&r)}), reply_text(&r)),
            Err(e) => (502, json!({"accepted": false, "reply": e.to_string()}), e.to_string()),
        };
        self.audit.record(user, role, peer, "stop", via, &outcome);
        Response::json(status, &body)
    }
}

impl Hmi {
    /// Sends `cmd` on the command lane for `s` and audits it; exod's verdict for the page.
    fn command(&self, cmd: Command, s: &Session, peer: &str, detail: &str) -> Response {
        let action = CommandKind::from_raw(cmd.kind).map(|k| k.name()).unwrap_or("command");
        let result = self.command_lane.lock().unwrap_or_else(|p| p.into_inner()).send_and_wait(cmd, DEFAULT_TIMEOUT);
        let (status, body, outcome) = match result {
            Ok(r) if r.is_accepted() => (200, json!({"accepted": true, "reply": reply_text(&r)}), "ok".to_owned()),
            Ok(r) => (409, json!({"accepted": false, "reply": reply_text(&r)}), reply_text(&r)),
            Err(e) => (502, json!({"accepted": false, "reply": e.to_string()}), e.to_string()),
        };
        self.audit.record(&s.user, s.role.name(), peer, action, detail, &outcome);
        Response::json(status, &body)
    }
}

/// Binds `listen`: the listener and the address bound (the port chosen for port 0).
pub fn bind(listen: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let l = TcpListener::bind(listen)?;
    l.set_nonblocking(true)?;
    let a = l.local_addr()?;
    Ok((l, a))
}

/// Serves connections on `listener` until `stop`, one thread each. Beyond
/// [`MAX_CONNECTIONS`] (browsers' WebSockets hold theirs) the STOP must still work: those
/// connections are taken one at a time by the stop lane, which serves `POST /api/stop` only.
pub fn serve(hmi: &Arc<Hmi>, listener: TcpListener, stop: &Arc<AtomicBool>) {
    let live = Arc::new(AtomicUsize::new(0));
    let (overflow, lane) = std::sync::mpsc::sync_channel::<(TcpStream, SocketAddr)>(STOP_LANE_BACKLOG);
    let lane_hmi = hmi.clone();
    let spawned = std::thread::Builder::new().name("hmi-stop-lane".into()).spawn(move || {
        for (stream, peer) in lane {
            stop_lane(&lane_hmi, stream, peer);
        }
    });
    if let Err(e) = spawned {
        tracing::error!(error = %e, "cannot start the stop lane: beyond {MAX_CONNECTIONS} connections a STOP is refused");
    }
    while !stop.load(Ordering::SeqCst) {
        let (stream, peer) = match listener.accept() {
            Ok(c) => c,
            Err(e) => {
                if e.kind() != std::io::ErrorKind::WouldBlock {
                    tracing::warn!(error = %e, "accept failed");
                }
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        if live.load(Ordering::SeqCst) >= MAX_CONNECTIONS {
            let _ = stream.set_nonblocking(false);
            if overflow.try_send((stream, peer)).is_err() {
                tracing::warn!(%peer, max = MAX_CONNECTIONS, "refused: too many connections, the stop lane is full");
            }
            continue;
        }
        let _ = stream.set_nonblocking(false);
        live.fetch_add(1, Ordering::SeqCst);
        let (hmi, live2, stop) = (hmi.clone(), live.clone(), stop.clone());
        let spawned = std::thread::Builder::new().name("hmi-conn".into()).spawn(move || {
            connection(&hmi, stream, peer, &stop);
            live2.fetch_sub(1, Ordering::SeqCst);
        });
        if let Err(e) = spawned {
            live.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!(%peer, error = %e, "cannot start a connection thread");
        }
    }
}

/// A connection beyond [`MAX_CONNECTIONS`]: a STOP is served (with every check of
/// [`route`]), anything else is told to come back.
fn stop_lane(hmi: &Hmi, mut stream: TcpStream, peer: SocketAddr) {
    let resp = match read_request(&mut stream, peer, STOP_LANE_REQUEST_TIMEOUT) {
        Ok(req) if req.method == "POST" && req.path == "/api/stop" => route(hmi, &req),
        Ok(_) => {
            tracing::warn!(%peer, max = MAX_CONNECTIONS, "refused: too many connections (only a STOP is served)");
            Response::error(503, &format!("{MAX_CONNECTIONS} connections are open: only POST /api/stop is served"))
        }
        Err(ReadError::Bad(status, why)) => Response::error(status, &why),
        Err(ReadError::Io(e)) => return tracing::debug!(%peer, error = %e, "reading a request on the stop lane"),
    };
    let _ = resp.write(&mut stream);
}

fn connection(hmi: &Hmi, mut stream: TcpStream, peer: SocketAddr, stop: &AtomicBool) {
    let req = match read_request(&mut stream, peer, REQUEST_TIMEOUT) {
        Ok(r) => r,
        Err(ReadError::Bad(status, why)) => {
            let _ = Response::error(status, &why).write(&mut stream);
            return;
        }
        Err(ReadError::Io(e)) => return tracing::debug!(%peer, error = %e, "reading a request"),
    };
    if req.path == "/ws" {
        return websocket(hmi, req, stream, stop);
    }
    let resp = route(hmi, &req);
    let _ = resp.write(&mut stream);
}

fn body_json(req: &Request) -> Result<Value, Response> {
    serde_json::from_slice(&req.body).map_err(|e| Response::error(400, &format!("the body is not JSON: {e}")))
}

/// Answers one HTTP request.
pub fn route(hmi: &Hmi, req: &Request) -> Response {
    let peer = req.peer.ip().to_string();
    if req.method == "POST" {
        if !req.same_origin() {
            hmi.audit.record("-", "-", &peer, &req.path, "", "refused: cross-origin or no Origin");
            return Response::error(403, "cross-origin request refused (Origin must be this site)");
        }
        if !req.header("content-type").is_some_and(|c| c.starts_with("application/json")) {
            return Response::error(415, "send application/json");
        }
    }
    let session = hmi.session(req);
    match (req.method.as_str(), req.path.as_str()) {
        ("GET", "/") => Response::file("text/html; charset=utf-8", INDEX),
        ("GET", "/app.js") => Response::file("text/javascript; charset=utf-8", APP_JS),
        ("GET", "/style.css") => Response::file("text/css; charset=utf-8", STYLE),
        ("GET", "/api/me") => Response::json(
            200,
            &match &session {
                Some(s) => json!({"user": s.user, "role": s.role.name()}),
                None => json!({"user": null, "role": Role::Viewer.name()}),
            },
        ),
        ("GET", "/api/status") => Response::json(
            200,
            &json!({"samples": hmi.live.samples.load(Ordering::Relaxed), "browsers": hmi.live.browsers_json()}),
        ),
        ("GET", "/api/rig") => Response::json(200, &serde_json::to_value(hmi.rig).unwrap_or_default()),
        ("POST", "/api/stop") => hmi.stop(session.as_ref(), &peer, "http"),
        ("POST", "/api/login") => login(hmi, req, &peer),
        ("POST", "/api/logout") => {
            if let (Some(t), Some(s)) = (req.cookie(COOKIE), &session) {
                hmi.sessions.close(t);
                hmi.audit.record(&s.user, s.role.name(), &peer, "logout", "", "ok");
            }
            Response::json(200, &json!({"ok": true})).with("Set-Cookie", cookie(hmi, "", 0))
        }
        ("GET", "/api/profiles") => match therapist(&session) {
            Err(r) => r,
            Ok(_) => Response::json(200, &serde_json::to_value(hmi.profiles.list()).unwrap_or_default()),
        },
        ("POST", "/api/profiles") => match therapist(&session) {
            Err(r) => r,
            Ok(s) => save_profile(hmi, req, s, &peer),
        },
        ("POST", "/api/exercise") => match therapist(&session) {
            Err(r) => r,
            Ok(s) => start_exercise(hmi, req, s, &peer),
        },
        ("POST", "/api/command") => match therapist(&session) {
            Err(r) => r,
            Ok(s) => operate(hmi, req, s, &peer),
        },
        ("GET", "/api/summary" | "/api/summary.csv") => match therapist(&session) {
            Err(r) => r,
            Ok(_) => match hmi.live.summary.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
                None => Response::error(404, "no exercise has run since exo-hmi started"),
                Some(sum) if req.path.ends_with(".csv") => Response::file("text/csv; charset=utf-8", &sum.csv())
                    .with("Content-Disposition", format!("attachment; filename=\"exercise-{}.csv\"", sum.profile)),
                Some(sum) => Response::file("text/html; charset=utf-8", &sum.html()),
            },
        },
        (
            _,
            "/" | "/app.js" | "/style.css" | "/api/me" | "/api/status" | "/api/rig" | "/api/stop" | "/api/login"
            | "/api/logout" | "/api/profiles" | "/api/exercise" | "/api/command" | "/api/summary" | "/api/summary.csv",
        ) => Response::error(405, "method not allowed"),
        _ => Response::error(404, "no such page"),
    }
}

fn therapist(session: &Option<Session>) -> Result<&Session, Response> {
    match session {
        None => Err(Response::error(401, "log in as a therapist")),
        Some(s) if s.role >= Role::Therapist => Ok(s),
        Some(_) => Err(Response::error(403, "a therapist's login is needed")),
    }
}

fn cookie(hmi: &Hmi, token: &str, max_age: u64) -> String {
    let secure = if hmi.secure_cookie { "; Secure" } else { "" };
    format!("{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict; Max-Age={max_age}{secure}")
}

fn login(hmi: &Hmi, req: &Request, peer: &str) -> Response {
    let v = match body_json(req) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let (Some(user), Some(password)) = (v["user"].as_str(), v["password"].as_str()) else {
        return Response::error(400, "send {\"user\": ..., \"password\": ...}");
    };
    let keys = [format!("ip:{peer}"), format!("user:{user}")];
    let now = Instant::now();
    if let Err(wait) = hmi.limiter.check(&keys, now) {
        hmi.audit.record(user, "-", peer, "login", "", "refused: rate limited");
        return Response::error(429, &format!("too many failed logins: try again in {wait} s"))
            .with("Retry-After", wait.to_string());
    }
    let Some(u) = hmi.users.verify(user, password) else {
        hmi.limiter.failed(&keys, now);
        hmi.audit.record(user, "-", peer, "login", "", "refused: wrong user or password");
        return Response::error(401, "wrong user name or password");
    };
    let token = match hmi.sessions.open(u) {
        Ok(t) => t,
        Err(e) => return Response::error(503, &format!("cannot make a session: {e}")),
    };
    hmi.audit.record(&u.name, u.role.name(), peer, "login", "", "ok");
    Response::json(200, &json!({"user": u.name, "role": u.role.name()}))
        .with("Set-Cookie", cookie(hmi, &token, crate::auth::SESSION_LIFETIME.as_secs()))
}

fn save_profile(hmi: &Hmi, req: &Request, s: &Session, peer: &str) -> Response {
    let p: Profile = match serde_json::from_slice(&req.body) {
        Ok(p) => p,
        Err(e) => return Response::error(400, &format!("not a profile: {e}")),
    };
    let (status, outcome) = match hmi.profiles.save(&p, &hmi.rig) {
        Ok(()) => (200, "ok".to_owned()),
        Err(e @ ProfileError::Invalid(_)) => (422, e.to_string()),
        Err(e) => (503, e.to_string()),
    };
    hmi.audit.record(&s.user, s.role.name(), peer, "save_profile", &p.id, &outcome);
    if status == 200 {
        Response::json(200, &json!({"saved": p.id}))
    } else {
        Response::error(status, &outcome)
    }
}

fn start_exercise(hmi: &Hmi, req: &Request, s: &Session, peer: &str) -> Response {
    let r: ExerciseRequest = match serde_json::from_slice(&req.body) {
        Ok(r) => r,
        Err(e) => return Response::error(400, &format!("not an exercise: {e}")),
    };
    let profile = match hmi.profiles.get(&r.profile) {
        Ok(p) => p,
        Err(e) => return Response::error(404, &e.to_string()),
    };
    let spec = match r.spec(&profile) {
        Ok(x) => x,
        Err(e) => return Response::error(422, &e),
    };
    *hmi.live.exercise_profile.lock().unwrap_or_else(|p| p.into_inner()) = profile.id.clone();
    let detail = format!("{}: {} x {}..{} deg, {} s", profile.id, r.repetitions, r.from_deg, r.to_deg, r.period_s);
    hmi.command(Command::new(CommandKind::StartExercise).with_joint(0).with_exercise(spec), s, peer, &detail)
}

/// The commands `POST /api/command` sends, by name.
const OPERATIONS: [CommandKind; 7] = [
    CommandKind::Enable,
    CommandKind::Disable,
    CommandKind::StopTrajectory,
    CommandKind::ResetFault,
    CommandKind::PauseExercise,
    CommandKind::ResumeExercise,
    CommandKind::StopExercise,
];

fn operate(hmi: &Hmi, req: &Request, s: &Session, peer: &str) -> Response {
    let v = match body_json(req) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let name = v["kind"].as_str().unwrap_or("");
    let Some(kind) = OPERATIONS.iter().copied().find(|k| k.name() == name) else {
        let names: Vec<&str> = OPERATIONS.iter().map(|k| k.name()).collect();
        return Response::error(400, &format!("kind {name:?}: one of {}", names.join(", ")));
    };
    hmi.command(Command::new(kind).with_joint(0), s, peer, "")
}

/// The reply to a browser's WebSocket message: only `stop` and `ping` are understood, anything
/// else gets an error and moves nothing.
fn ws_message(hmi: &Hmi, session: Option<&Session>, peer: &str, text: &str) -> Value {
    let v: Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => return json!({"type": "error", "message": format!("not JSON: {e}")}),
    };
    match v.get("type").and_then(Value::as_str) {
        Some("stop") => {
            let r = hmi.stop(session, peer, "websocket");
            let body: Value = serde_json::from_slice(&r.body).unwrap_or_default();
            json!({"type": "stop_reply", "accepted": body["accepted"], "reply": body["reply"]})
        }
        Some("ping") => json!({"type": "pong"}),
        Some(other) => json!({"type": "error", "message": format!("unknown message type {other:?} (stop, ping)")}),
        None => json!({"type": "error", "message": "a message is {\"type\": \"stop\" | \"ping\"}"}),
    }
}

fn websocket(hmi: &Hmi, req: Request, mut stream: TcpStream, stop: &AtomicBool) {
    let peer = req.peer.to_string();
    if !req.same_origin() {
        hmi.audit.record("-", "-", &req.peer.ip().to_string(), "websocket", "", "refused: cross-origin or no Origin");
        let _ = Response::error(403, "cross-origin WebSocket refused (Origin must be this site)").write(&mut stream);
        return;
    }
    if let Err(why) = accept_websocket(&req, &mut stream) {
        let _ = Response::error(400, &why).write(&mut stream);
        return;
    }
    let session = hmi.session(&req);
    // Short reads so that one thread both pushes the stream and hears the browser; a browser
    // that does not take what is written within the write timeout is dropped.
    let _ = stream.set_read_timeout(Some(Duration::from_millis(20)));
    // A small send buffer: a browser that stops reading backs up here within seconds (and
    // is dropped, counted) instead of after megabytes of stale state.
    let _ = nix::sys::socket::setsockopt(&stream, nix::sys::socket::sockopt::SndBuf, &SEND_BUFFER);
    let _ = stream.set_write_timeout(Some(Duration::from_secs(5)));
    let config = tungstenite::protocol::WebSocketConfig::default()
        .max_message_size(Some(MAX_WS_MESSAGE))
        .max_frame_size(Some(MAX_WS_MESSAGE));
    let mut ws = WebSocket::from_raw_socket(stream, WsRole::Server, Some(config));
    let (browser, rx) = Browser::new(peer.clone());
    hmi.live.register(browser.clone());
    tracing::info!(%peer, user = session.as_ref().map_or("-", |s| s.user.as_str()), "browser connected");
    let end = loop {
        if stop.load(Ordering::Relaxed) {
            let _ = ws.close(None);
            let _ = ws.flush();
            break "exo-hmi is stopping".to_owned();
        }
        let mut wrote = Ok(false);
        while let Ok(m) = rx.try_recv() {
            wrote = ws.write(Message::text(m.to_string())).map(|()| true);
            if wrote.is_err() {
                break;
            }
        }
        if let Err(e) = wrote.and_then(|w| if w { ws.flush() } else { Ok(()) }) {
            break format!("write: {e}");
        }
        match ws.read() {
            Ok(Message::Text(t)) => {
                let reply = ws_message(hmi, session.as_ref(), &req.peer.ip().to_string(), t.as_str());
                if let Err(e) = ws.send(Message::text(reply.to_string())) {
                    break format!("write: {e}");
                }
            }
            Ok(Message::Binary(_)) => {
                let reply = json!({"type": "error", "message": "binary messages are not understood; send JSON text"});
                if let Err(e) = ws.send(Message::text(reply.to_string())) {
                    break format!("write: {e}");
                }
            }
            Ok(Message::Close(_)) => break "closed by the browser".to_owned(),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(e) => break e.to_string(),
        }
    };
    browser.close();
    tracing::info!(%peer, sent = browser.sent(), dropped = browser.dropped(), "browser gone: {end}");
}
