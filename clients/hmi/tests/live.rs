//! exo-hmi end to end against exod on the simulated rig: the page, the live stream, the STOP,
//! logins, profiles, the CSRF checks, bad WebSocket messages and a slow browser. The browser
//! itself is driven in `browser.rs`.

mod support;

use std::net::{SocketAddr, TcpStream};
use std::time::Instant;

use serde_json::{json, Value};
use support::{login, post, start, start_with, Rig, GENEROUS, PASSWORD};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

type Ws = WebSocket<TcpStream>;

fn ws_with_origin(addr: SocketAddr, origin: &str) -> Result<Ws, String> {
    let mut req = format!("ws://{addr}/ws").into_client_request().unwrap();
    req.headers_mut().insert("Origin", origin.parse().unwrap());
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(GENEROUS)).unwrap();
    tungstenite::client(req, stream).map(|(ws, _)| ws).map_err(|e| e.to_string())
}

fn ws(addr: SocketAddr) -> Ws {
    ws_with_origin(addr, &format!("http://{addr}")).expect("the WebSocket handshake")
}

/// The next JSON message of `type` `kind`.
fn next_of(ws: &mut Ws, kind: &str) -> Value {
    let deadline = Instant::now() + GENEROUS;
    loop {
        assert!(Instant::now() < deadline, "no {kind} message");
        if let Message::Text(t) = ws.read().expect("a message") {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["type"] == kind {
                return v;
            }
        }
    }
}

/// The first state message for which `f` holds.
fn state_until(ws: &mut Ws, f: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + GENEROUS;
    loop {
        assert!(Instant::now() < deadline, "no such state");
        let v = next_of(ws, "state");
        if f(&v) {
            return v;
        }
    }
}

fn audit(rig: &Rig) -> Vec<Value> {
    std::fs::read_to_string(&rig.audit).unwrap_or_default().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn the_page_has_its_hooks_and_the_stream_is_live_decimated_and_in_degrees() {
    let rig = start("hmi-live");
    let page = support::http(rig.addr, "GET", "/", &[], None);
    assert_eq!(page.status, 200);
    for id in [
        "mode",
        "knee-angle-deg",
        "reference-angle-deg",
        "interaction-torque-nm",
        "faults",
        "supervisor",
        "stop-button",
        "exercise-progress",
    ] {
        assert!(page.body.contains(&format!("data-testid=\"{id}\"")), "the page has {id}");
    }
    let csp = page.header("content-security-policy").unwrap();
    assert!(csp.contains("default-src 'self'"), "{csp}");
    assert_eq!(support::http(rig.addr, "GET", "/app.js", &[], None).status, 200);

    // exod's shipped config starts the trajectory at start-up: the knee moves.
    let mut w = ws(rig.addr);
    let first = state_until(&mut w, |v| v["mode"] == "enabled" && v["knee_angle_deg"].is_number());
    let mut last_t = first["t"].as_f64().unwrap();
    let mut moved = false;
    for _ in 0..100 {
        let s = next_of(&mut w, "state");
        let t = s["t"].as_f64().unwrap();
        // Decimated to 50 Hz by exod's time: consecutive messages are >= 20 ms apart.
        assert!(t - last_t >= 0.020 - 1e-9, "{t} after {last_t}");
        last_t = t;
        moved |= (s["knee_angle_deg"].as_f64().unwrap() - first["knee_angle_deg"].as_f64().unwrap()).abs() > 0.5;
        assert!(s["interaction_torque_nm"].is_number() && s["reference_angle_deg"].is_number(), "{s}");
        assert!(s["supervisor"].as_str().unwrap().starts_with("absent"), "{s}");
        assert_eq!(s["faults"], json!([]), "{s}");
    }
    assert!(moved, "the knee angle changed over 100 messages");
    assert!(rig.hmi.stderr.text().is_empty() || !rig.hmi.stderr.text().contains("ERROR"));
}

#[test]
fn stop_needs_no_login_puts_exod_in_stopping_and_is_audited_but_not_from_another_site() {
    let rig = start("hmi-stop");
    let mut w = ws(rig.addr);
    state_until(&mut w, |v| v["mode"] == "enabled");

    // A page of another site (or a request without Origin) cannot stop, let alone move, the knee.
    let foreign = support::http(rig.addr, "POST", "/api/stop", &["Origin: http://evil.example".into()], Some("{}"));
    assert_eq!(foreign.status, 403, "{foreign:?}");
    let none = support::http(rig.addr, "POST", "/api/stop", &[], Some("{}"));
    assert_eq!(none.status, 403, "{none:?}");
    let not_json = support::http(rig.addr, "POST", "/api/stop", &[support::origin(rig.addr)], None);
    assert_eq!(not_json.status, 415, "{not_json:?}");
    // Still enabled: none of them reached exod.
    state_until(&mut w, |v| v["mode"] == "enabled");

    let r = post(rig.addr, "/api/stop", "{}", None);
    assert_eq!(r.status, 200, "{r:?}");
    assert_eq!(r.json()["accepted"], true, "{r:?}");
    state_until(&mut w, |v| v["mode"] == "stopping");
    // The page's fallback: the stop over the WebSocket.
    w.send(Message::text("{\"type\": \"stop\"}")).unwrap();
    assert_eq!(next_of(&mut w, "stop_reply")["accepted"], true);
    assert_eq!(audit(&rig).iter().filter(|e| e["action"] == "stop" && e["outcome"] == "ok").count(), 2);
    let a = audit(&rig);
    assert!(a.iter().any(|e| e["action"] == "stop" && e["user"] == "-" && e["outcome"] == "ok"), "{a:?}");
    assert!(a.iter().any(|e| e["action"] == "/api/stop" && e["outcome"].as_str().unwrap().contains("cross-origin")));
    assert!(rig.exod.stderr.text().contains("stop"), "exod logged the stop");
}

#[test]
fn with_every_connection_taken_by_browsers_a_stop_still_reaches_exod() {
    use exo_hmi::server::MAX_CONNECTIONS;
    let rig = start("hmi-stop-lane");
    // MAX_CONNECTIONS browsers, each read to the end on a thread of its own (a browser that
    // does not read is dropped, which would free its slot); the first one's modes come here.
    let (modes_tx, modes) = std::sync::mpsc::channel();
    for i in 0..MAX_CONNECTIONS {
        let mut w = ws(rig.addr);
        let tx = (i == 0).then(|| modes_tx.clone());
        std::thread::spawn(move || {
            while let Ok(m) = w.read() {
                if let (Some(tx), Message::Text(t)) = (&tx, m) {
                    let v: Value = serde_json::from_str(t.as_str()).unwrap();
                    if v["type"] == "state" {
                        let _ = tx.send(v["mode"].as_str().unwrap_or("").to_owned());
                    }
                }
            }
        });
    }
    let mode_until = |want: &str| {
        let deadline = Instant::now() + GENEROUS;
        while modes.recv_timeout(GENEROUS).expect("the first browser's stream") != want {
            assert!(Instant::now() < deadline, "mode never {want}");
        }
    };
    mode_until("enabled");
    // The limit is reached: another browser, or the page itself, is turned away...
    let refused = ws_with_origin(rig.addr, &format!("http://{}", rig.addr)).map(|_| ()).unwrap_err();
    assert!(refused.contains("503"), "{refused}");
    let page = support::http(rig.addr, "GET", "/", &[], None);
    assert_eq!(page.status, 503, "{page:?}");
    assert!(page.body.contains("only POST /api/stop is served"), "{page:?}");
    // ...with the checks of every POST still made, and the STOP served: exod is stopping.
    let foreign = support::http(rig.addr, "POST", "/api/stop", &["Origin: http://evil.example".into()], Some("{}"));
    assert_eq!(foreign.status, 403, "{foreign:?}");
    let r = post(rig.addr, "/api/stop", "{}", None);
    assert_eq!(r.status, 200, "{r:?}");
    assert_eq!(r.json()["accepted"], true, "{r:?}");
    mode_until("stopping");
    assert!(audit(&rig).iter().any(|e| e["action"] == "stop" && e["outcome"] == "ok"));
}

#[test]
fn logins_are_checked_rate_limited_and_give_a_strict_httponly_cookie() {
    let rig = start("hmi-login");
    let me = support::http(rig.addr, "GET", "/api/me", &[], None).json();
    assert_eq!(me["role"], "viewer");
    assert_eq!(support::http(rig.addr, "GET", "/api/profiles", &[], None).status, 401);

    let wrong = login(rig.addr, "ann", "not her password").unwrap_err();
    assert_eq!(wrong.status, 401);
    assert!(wrong.header("set-cookie").is_none());
    assert_eq!(login(rig.addr, "nobody", PASSWORD).unwrap_err().status, 401);

    let r = post(rig.addr, "/api/login", &json!({"user": "ann", "password": PASSWORD}).to_string(), None);
    assert_eq!(r.status, 200, "{r:?}");
    let set = r.header("set-cookie").unwrap();
    for attr in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(set.contains(attr), "{set}");
    }
    let cookie = set.split(';').next().unwrap().to_owned();
    let me = support::http(rig.addr, "GET", "/api/me", &[format!("Cookie: {cookie}")], None).json();
    assert_eq!((me["user"].as_str(), me["role"].as_str()), (Some("ann"), Some("therapist")));
    // A forged cookie is nobody.
    let forged =
        support::http(rig.addr, "GET", "/api/me", &[format!("Cookie: exo_hmi_session={}", "0".repeat(64))], None);
    assert_eq!(forged.json()["role"], "viewer");

    // Five failures from one address in a minute (two above, three here): the sixth attempt is
    // refused unchecked, even with the right password.
    for _ in 0..3 {
        assert_eq!(login(rig.addr, "eve", "guess").unwrap_err().status, 401);
    }
    let limited = login(rig.addr, "eve", PASSWORD).unwrap_err();
    assert_eq!(limited.status, 429, "{limited:?}");
    assert!(limited.json()["error"].as_str().unwrap().contains("too many failed logins"));
    let wait: u64 = limited.header("retry-after").unwrap().parse().unwrap();
    assert!((1..=60).contains(&wait), "{wait}");

    let a = audit(&rig);
    assert!(a.iter().any(|e| e["action"] == "login" && e["user"] == "ann" && e["outcome"] == "ok"));
    assert!(a.iter().any(|e| e["action"] == "login" && e["outcome"] == "refused: rate limited"));

    let out = post(rig.addr, "/api/logout", "{}", Some(&cookie));
    assert_eq!(out.status, 200);
    let me = support::http(rig.addr, "GET", "/api/me", &[format!("Cookie: {cookie}")], None).json();
    assert_eq!(me["role"], "viewer", "the session ended with the logout");
}

#[test]
fn a_therapist_saves_profiles_within_the_rig_and_another_site_cannot() {
    let rig = start("hmi-profiles");
    let cookie = login(rig.addr, "ann", PASSWORD).unwrap();
    let p = json!({"id": "P-0042", "rom_deg": [10.0, 60.0], "max_speed_deg_s": 30.0,
                   "max_interaction_torque_nm": 8.0, "notes": "week 3"});
    let r = post(rig.addr, "/api/profiles", &p.to_string(), Some(&cookie));
    assert_eq!(r.status, 200, "{r:?}");
    let mut wide = p.clone();
    wide["id"] = json!("P-0043");
    wide["rom_deg"] = json!([0.0, 100.0]);
    let r = post(rig.addr, "/api/profiles", &wide.to_string(), Some(&cookie));
    assert_eq!(r.status, 422, "{r:?}");
    assert!(r.json()["error"].as_str().unwrap().contains("outside the rig's -5..95°"), "{r:?}");
    let foreign = support::http(
        rig.addr,
        "POST",
        "/api/profiles",
        &["Origin: http://evil.example".into(), format!("Cookie: {cookie}")],
        Some(&p.to_string()),
    );
    assert_eq!(foreign.status, 403);
    assert_eq!(post(rig.addr, "/api/profiles", &p.to_string(), None).status, 401);

    // An engineer may what a therapist may.
    let eve = login(rig.addr, "eve", PASSWORD).unwrap();
    let mut q = p.clone();
    q["id"] = json!("P-0044");
    assert_eq!(post(rig.addr, "/api/profiles", &q.to_string(), Some(&eve)).status, 200);
    let list = support::http(rig.addr, "GET", "/api/profiles", &[format!("Cookie: {cookie}")], None).json();
    assert_eq!(list, json!([p, q]));
    assert!(rig.dir.join("patients/P-0042.json").is_file());
    let a = audit(&rig);
    assert!(a.iter().any(|e| e["action"] == "save_profile" && e["user"] == "ann" && e["detail"] == "P-0042"));
    assert!(a.iter().any(|e| e["action"] == "save_profile" && e["detail"] == "P-0043" && e["outcome"] != "ok"));
}

#[test]
fn malformed_websocket_messages_get_an_error_and_nothing_moves() {
    let rig = start("hmi-badws");
    assert!(ws_with_origin(rig.addr, "http://evil.example").unwrap_err().contains("403"));
    let mut w = ws(rig.addr);
    state_until(&mut w, |v| v["mode"] == "enabled");
    for (m, says) in [
        (Message::text("not json"), "not JSON"),
        (Message::text("{\"type\": \"enable\"}"), "unknown message type"),
        (Message::text("[1, 2]"), "a message is"),
        (Message::binary(vec![0u8, 1, 2]), "binary"),
    ] {
        w.send(m).unwrap();
        let e = next_of(&mut w, "error");
        assert!(e["message"].as_str().unwrap().contains(says), "{e}");
    }
    w.send(Message::text("{\"type\": \"ping\"}")).unwrap();
    next_of(&mut w, "pong");
    // A message larger than the limit ends the connection; the server lives on.
    let _ = w.send(Message::text("x".repeat(64 * 1024)));
    let mut w = ws(rig.addr);
    // Still enabled and tracking after all of that: nothing reached exod.
    for _ in 0..25 {
        assert_eq!(next_of(&mut w, "state")["mode"], "enabled");
    }
    assert!(!audit(&rig).iter().any(|e| e["action"] == "stop"));
}

#[test]
fn a_browser_that_stops_reading_loses_its_own_messages_and_nobody_elses() {
    let rig = start("hmi-slow");
    let stalled = ws(rig.addr);
    let peer = format!("peer={}", stalled.get_ref().local_addr().unwrap());
    nix::sys::socket::setsockopt(stalled.get_ref(), nix::sys::socket::sockopt::RcvBuf, &4096).unwrap();
    let mut reader = ws(rig.addr);
    let deadline = Instant::now() + GENEROUS;
    let mut last_t = 0.0;
    let mut after_drops = 0;
    while after_drops < 50 {
        assert!(Instant::now() < deadline, "the stalled browser never dropped: {}", rig.hmi.stderr.text());
        let s = next_of(&mut reader, "state");
        let t = s["t"].as_f64().unwrap();
        assert!(t > last_t, "the reader's stream goes on");
        last_t = t;
        if after_drops > 0 || rig.hmi.stderr.text().lines().any(|l| l.contains("browser too slow") && l.contains(&peer))
        {
            after_drops += 1;
        }
    }
    drop(stalled);
    let gone = rig.hmi.stderr.wait_for(|l| l.contains("browser gone") && l.contains(&peer)).expect("its end is logged");
    let dropped: u64 = gone.split("dropped=").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    assert!(dropped > 0, "{gone}");
}

#[test]
fn add_user_refuses_short_passwords_and_bad_names_and_bad_arguments_exit_2() {
    let dir = std::env::temp_dir().join(format!("exo-hmi-args-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let users = dir.join("users");
    assert_eq!(support::add_user(&users, "therapist", "ann", "short").0, Some(2));
    assert_eq!(support::add_user(&users, "therapist", "a b", PASSWORD).0, Some(2));
    assert_eq!(support::add_user(&users, "viewer", "ann", PASSWORD).0, Some(2));
    assert!(!users.exists(), "nothing written for a refused user");
    std::fs::write(&users, "ann therapist not-a-hash\n").unwrap();
    let users_arg = users.display().to_string();
    let audit_arg = dir.join("no/such/dir/audit.log").display().to_string();
    let exod_config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/exod.toml");
    for args in [
        &["--listen", "localhost"][..],
        &["--prefix", "a//b"],
        &["--exod-config", "/nonexistent"],
        &["--exod-config", exod_config, "--users", &users_arg],
        &["--exod-config", exod_config, "--users", "/nonexistent", "--audit", &audit_arg],
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-hmi")).args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A user that cannot reach exod is refused up front, before it listens: exit 3 and one line
/// saying why. As root the domain is made another user's (root is refused like exo-logger);
/// as anyone else exod's command socket is made unwritable (root would pass that check).
#[test]
fn a_user_that_cannot_reach_exod_is_refused_up_front_with_exit_3() {
    use std::os::unix::fs::PermissionsExt;
    let domain = exo_ipc_types::domain::Domain::isolated("hmi-unreachable");
    std::fs::create_dir_all(domain.runtime_dir()).unwrap();
    let why = if nix::unistd::geteuid().is_root() {
        let root = domain.iceoryx2_root();
        std::fs::create_dir_all(&root).unwrap();
        nix::unistd::chown(&root, Some(nix::unistd::Uid::from_raw(65534)), None).unwrap();
        "belongs to user"
    } else {
        domain.check_iceoryx2_access().unwrap();
        let socket = domain.socket_path();
        std::fs::write(&socket, "").unwrap();
        std::fs::set_permissions(&socket, std::fs::Permissions::from_mode(0o000)).unwrap();
        "cannot reach exod's command socket"
    };
    let mut p = std::process::Command::new(env!("CARGO_BIN_EXE_exo-hmi"));
    p.args(["--listen", "127.0.0.1:0", "--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .args(["--exod-config", concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/exod.toml")]);
    let mut hmi = support::Running::spawn(p);
    let deadline = Instant::now() + GENEROUS;
    while hmi.is_running() {
        assert!(hmi.stdout.find(|l| l.contains("listening")).is_none(), "it listens: {}", hmi.stderr.text());
        assert!(Instant::now() < deadline, "it neither exited nor listened");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let (code, err) = hmi.stop();
    assert_eq!(code, Some(3), "{err}");
    assert!(err.contains(why) && err.trim().lines().count() == 1, "{err}");
    let _ = std::fs::remove_dir_all(domain.runtime_dir());
}

#[test]
fn an_exercise_goes_to_exod_with_the_profiles_envelope_and_its_verdict_comes_back_audited() {
    let rig = start("hmi-exercise");
    let cookie = login(rig.addr, "ann", PASSWORD).unwrap();
    let none = support::http(rig.addr, "GET", "/api/summary.csv", &[format!("Cookie: {cookie}")], None);
    assert_eq!(none.status, 404, "no summary before an exercise ran");
    let p = json!({"id": "P-7", "rom_deg": [10.0, 60.0], "max_speed_deg_s": 30.0, "max_interaction_torque_nm": 8.0});
    assert_eq!(post(rig.addr, "/api/profiles", &p.to_string(), Some(&cookie)).status, 200);
    let ex = json!({"profile": "P-7", "from_deg": 20.0, "to_deg": 50.0, "repetitions": 3, "period_s": 4.0});
    assert_eq!(post(rig.addr, "/api/exercise", &ex.to_string(), None).status, 401, "a viewer cannot");
    let mut unknown = ex.clone();
    unknown["profile"] = json!("P-8");
    assert_eq!(post(rig.addr, "/api/exercise", &unknown.to_string(), Some(&cookie)).status, 404);
    let mut square = ex.clone();
    square["shape"] = json!("square");
    assert_eq!(post(rig.addr, "/api/exercise", &square.to_string(), Some(&cookie)).status, 422);

    // exod answers (accepts, or says why not): the reply is its own.
    let r = post(rig.addr, "/api/exercise", &ex.to_string(), Some(&cookie));
    assert!(r.status == 200 || r.status == 409, "{r:?}");
    let reply = r.json()["reply"].as_str().unwrap().to_owned();
    assert!(reply == "accepted" || reply.starts_with("rejected: "), "{reply}");
    // exod decides from exo-hmi's user's groups: without the operator's group, enable is
    // refused and the reason comes back.
    let operator = nix::unistd::Group::from_name("exo-operator").unwrap().map(|g| g.gid);
    let member = operator.is_some_and(|g| nix::unistd::getgroups().unwrap().contains(&g));
    let enable = post(rig.addr, "/api/command", &json!({"kind": "enable"}).to_string(), Some(&cookie));
    if member {
        assert_eq!(enable.status, 200, "{enable:?}");
    } else {
        assert_eq!(enable.status, 409, "{enable:?}");
        assert!(enable.json()["reply"].as_str().unwrap().contains("enable needs role operator"), "{enable:?}");
    }
    let bad = post(rig.addr, "/api/command", &json!({"kind": "set_gains"}).to_string(), Some(&cookie));
    assert_eq!(bad.status, 400, "only the operator's commands: {bad:?}");
    let a = audit(&rig);
    assert!(
        a.iter().any(|e| e["action"] == "start_exercise"
            && e["user"] == "ann"
            && e["detail"].as_str().unwrap().starts_with("P-7: 3 x 20..50")),
        "{a:?}"
    );
    assert!(rig.exod.stderr.text().contains("start_exercise"), "exod logged the command: {}", rig.exod.stderr.text());
}

#[test]
fn behind_the_tls_proxy_the_cookie_is_secure() {
    let rig = start_with("hmi-secure", &["--secure-cookie"]);
    let r = post(rig.addr, "/api/login", &json!({"user": "ann", "password": PASSWORD}).to_string(), None);
    assert!(r.header("set-cookie").unwrap().contains("; Secure"), "{r:?}");
}

#[test]
fn an_active_fault_is_shown_by_name_with_what_exod_does_and_what_to_do() {
    // This user's group as the supervisor's: exo-hmi's stop (its user is the test's) becomes a
    // protective stop, a latched fault.
    let group = nix::unistd::Group::from_gid(nix::unistd::getgid()).unwrap().unwrap().name;
    let rig = support::start_full(
        "hmi-fault",
        &[],
        &[("supervisor = [\"exo-supervisor\"]", format!("supervisor = [\"{group}\"]"))],
    );
    let mut w = ws(rig.addr);
    state_until(&mut w, |v| v["mode"] == "enabled");
    assert_eq!(post(rig.addr, "/api/stop", "{}", None).status, 200);
    let s = state_until(&mut w, |v| !v["faults"].as_array().unwrap().is_empty());
    let f = &s["faults"][0];
    assert_eq!(f["name"], "protective_stop", "{s}");
    assert_eq!(f["meaning"], exo_ipc_types::Fault::ProtectiveStop.meaning());
    assert_eq!(f["reaction"], "hold");
    assert!(f["advice"].as_str().unwrap().contains("supervisor"), "{f}");
}
