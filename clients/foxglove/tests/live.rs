//! exo-foxglove end to end: exod on the simulated rig in a domain of its own, exo-foxglove as a
//! child process on a port the system chose, and a WebSocket client speaking
//! `foxglove.websocket.v1` to it.
//!
//! exod is the workspace's binary beside this test's (`target/<profile>/exod`): `cargo test
//! --workspace` builds it; alone, build it first (`cargo build --profile ci -p exo-daemon --bin
//! exod`). A missing exod fails the test, it never skips it.

use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::Command as Process;
use std::time::{Duration, Instant};

use exo_client_common::command::CommandSender;
use exo_client_common::json::{foxglove_schema_errors, EventJson, LogJson, LogLevel, StateJson};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind};
use serde_json::{json, Value};
use tungstenite::client::IntoClientRequest;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use exo_test_support::{exod_bin, Running, GENEROUS};

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

/// The shipped config in `domain`, with this user's group as the supervisor (so the test's
/// `stop` is the supervisor's protective stop: a fault) and the engineer (its set-gains), and
/// the overrun stop out of the way (a loaded test machine misses periods).
fn exod_config(domain: &Domain, dir: &std::path::Path) -> PathBuf {
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/exod.toml")).unwrap();
    let group = nix::unistd::Group::from_gid(nix::unistd::getgid()).unwrap().unwrap().name;
    let edits = [
        ("prefix = \"exo\"", format!("prefix = \"{}\"", domain.ns().prefix())),
        ("overrun_limit = 10", "overrun_limit = 1000000".to_owned()),
        ("supervisor = [\"exo-supervisor\"]", format!("supervisor = [\"{group}\"]")),
        ("engineer = [\"exo-engineer\"]", format!("engineer = [\"{group}\"]")),
        (
            "[paths]\n",
            format!(
                "[paths]\nruntime_dir = {:?}\nstate_dir = {:?}\n",
                domain.runtime_dir().display().to_string(),
                dir.join("state").display().to_string()
            ),
        ),
    ];
    let mut text = shipped;
    for (from, to) in edits {
        assert!(text.contains(from), "the shipped config has {from:?}");
        text = text.replace(from, &to);
    }
    let path = dir.join("exod.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// exod on the simulated rig and exo-foxglove in front of it.
struct Rig {
    domain: Domain,
    exod: Running,
    foxglove: Running,
    addr: SocketAddr,
    _dir: TempDir,
}

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn start(label: &str, foxglove_args: &[&str]) -> Rig {
    let domain = Domain::isolated(label);
    let dir = std::env::temp_dir().join(format!("exo-foxglove-test-{}-{label}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = exod_config(&domain, &dir);
    let mut p = Process::new(exod_bin());
    p.arg("run").arg("--config").arg(&config);
    if !nix::unistd::geteuid().is_root() {
        p.arg("--no-rt");
    }
    let exod = Running::spawn(p);
    let mut p = Process::new(env!("CARGO_BIN_EXE_exo-foxglove"));
    p.args(["--listen", "127.0.0.1:0", "--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .args(foxglove_args);
    let foxglove = Running::spawn(p);
    let addr = listening_addr(&foxglove);
    Rig { domain, exod, foxglove, addr, _dir: TempDir(dir) }
}

/// The address in exo-foxglove's `listening on ws://ADDR` line.
fn listening_addr(foxglove: &Running) -> SocketAddr {
    let stdout = &foxglove.stdout;
    let line = stdout
        .wait_for(|l| l.contains("listening on ws://"))
        .unwrap_or_else(|| panic!("no listening line; stderr:\n{}", foxglove.stderr.text()));
    let addr = line.split("ws://").nth(1).unwrap().split_whitespace().next().unwrap();
    addr.parse().unwrap_or_else(|e| panic!("{line:?}: {e}"))
}

/// A Foxglove client: connects offering the subprotocol, checks that the server selected it.
fn connect(addr: SocketAddr) -> Ws {
    try_connect(addr).expect("the handshake")
}

fn try_connect(addr: SocketAddr) -> Result<Ws, String> {
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse().unwrap());
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(GENEROUS)).unwrap();
    let (ws, response) = tungstenite::client(request, MaybeTlsStream::Plain(stream)).map_err(|e| e.to_string())?;
    assert_eq!(response.headers()["Sec-WebSocket-Protocol"], "foxglove.websocket.v1");
    Ok(ws)
}

fn next(ws: &mut Ws) -> Message {
    ws.read().expect("a message within the generous timeout")
}

fn next_json(ws: &mut Ws) -> Value {
    let deadline = Instant::now() + GENEROUS;
    loop {
        assert!(Instant::now() < deadline, "no text message");
        match next(ws) {
            Message::Text(t) => return serde_json::from_str(t.as_str()).unwrap(),
            Message::Binary(_) => continue,
            other => panic!("unexpected {other:?}"),
        }
    }
}

/// A Message Data frame: (subscription id, receive time ns, payload).
fn message_data(m: &Message) -> Option<(u32, u64, Value)> {
    let Message::Binary(b) = m else { return None };
    assert_eq!(b[0], 0x01, "opcode Message Data");
    let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
    let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
    Some((sub, t, serde_json::from_slice(&b[13..]).expect("a JSON payload")))
}

/// serverInfo then advertise; the channel id of each topic.
fn greeting(ws: &mut Ws) -> std::collections::HashMap<String, u64> {
    let info = next_json(ws);
    assert_eq!(info["op"], "serverInfo", "{info}");
    assert_eq!(info["capabilities"], json!(["parameters"]), "{info}");
    let adv = next_json(ws);
    assert_eq!(adv["op"], "advertise", "{adv}");
    let mut ids = std::collections::HashMap::new();
    for ch in adv["channels"].as_array().unwrap() {
        assert_eq!(ch["encoding"], "json");
        let schema: Value = serde_json::from_str(ch["schema"].as_str().unwrap()).unwrap();
        assert_eq!(foxglove_schema_errors(&schema), Vec::<String>::new(), "{ch}");
        ids.insert(ch["topic"].as_str().unwrap().to_owned(), ch["id"].as_u64().unwrap());
    }
    ids
}

fn send(ws: &mut Ws, v: Value) {
    ws.send(Message::text(v.to_string())).unwrap();
}

fn now_unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
}

#[test]
fn full_rate_state_is_contiguous_for_a_second_and_a_fault_reaches_events_and_the_fault_log() {
    let mut rig = start("fg-full", &["--max-rate-hz", "0"]);
    let mut ws = connect(rig.addr);
    let ids = greeting(&mut ws);
    let subs = json!([
        {"id": 10, "channelId": ids["exo/state"]},
        {"id": 11, "channelId": ids["exo/events"]},
        {"id": 12, "channelId": ids["exo/faults"]},
    ]);
    send(&mut ws, json!({"op": "subscribe", "subscriptions": subs}));

    // A second of a 1 kHz loop, every sample: 1000 consecutive sequence numbers. Counted in
    // samples, not in exod's time: a loaded machine's missed periods are not samples.
    let mut last: Option<StateJson> = None;
    for _ in 0..1000 {
        let s = loop {
            let m = next(&mut ws);
            let Some((sub, t, payload)) = message_data(&m) else { panic!("unexpected {m:?}") };
            if sub == 10 {
                assert!(t.abs_diff(now_unix_ns()) < 3_600_000_000_000, "receive time on the wall clock: {t}");
                break serde_json::from_value::<StateJson>(payload).expect("an exo.StateSample");
            }
        };
        if let Some(prev) = &last {
            assert_eq!(s.sequence, prev.sequence + 1, "state at full rate is contiguous");
        }
        last = Some(s);
    }

    // A fault: this user's stop is the supervisor's protective stop.
    let mut sender = CommandSender::new(&rig.domain, "exo-foxglove-test");
    let reply = sender.send_and_wait(Command::new(CommandKind::Stop), GENEROUS).expect("exod answers");
    assert!(reply.is_accepted(), "{reply:?}");
    let (mut event, mut log) = (None, None);
    let deadline = Instant::now() + GENEROUS;
    while event.is_none() || log.is_none() {
        assert!(Instant::now() < deadline, "no fault_raised on exo/events ({event:?}) or exo/faults ({log:?})");
        let m = next(&mut ws);
        match message_data(&m) {
            Some((11, _, v)) => {
                let e: EventJson = serde_json::from_value(v).expect("an exo.Event");
                if e.kind == "fault_raised" {
                    event = Some(e);
                }
            }
            Some((12, _, v)) => log = Some(serde_json::from_value::<LogJson>(v).expect("a foxglove.Log")),
            _ => {}
        }
    }
    let (event, log) = (event.unwrap(), log.unwrap());
    assert_eq!(event.origin, "exo-foxglove-test");
    assert_eq!(log.level, LogLevel::Error);
    assert!(log.message.contains("fault_raised protective_stop"), "{log:?}");
    let happened = u64::from(log.timestamp.sec) * 1_000_000_000 + u64::from(log.timestamp.nsec);
    assert!(happened.abs_diff(now_unix_ns()) < 3_600_000_000_000, "the log is stamped on the wall clock: {log:?}");

    assert!(rig.exod.is_running() && rig.foxglove.is_running());
    drop(ws);
    let (code, stderr) = rig.foxglove.stop();
    assert_eq!(code, Some(0), "{stderr}");
}

#[test]
fn state_is_decimated_to_max_rate_hz_for_each_client() {
    let rig = start("fg-decimated", &[]); // the default, 100 Hz
    let line = rig.foxglove.stdout.find(|l| l.contains("listening on")).unwrap();
    assert!(line.ends_with("/state at most 100 Hz per client)"), "{line}");
    let mut clients: Vec<Ws> = (0..2).map(|_| connect(rig.addr)).collect();
    for ws in &mut clients {
        let ids = greeting(ws);
        send(ws, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids["exo/state"]}]}));
    }
    for ws in &mut clients {
        let mut times: Vec<(u64, u64)> = Vec::new();
        while times.last().zip(times.first()).is_none_or(|(l, f)| l.1 - f.1 < 1_000_000_000) {
            if let Some((_, _, v)) = message_data(&next(ws)) {
                let s: StateJson = serde_json::from_value(v).unwrap();
                times.push((s.sequence, s.monotonic_ns));
            }
        }
        let mut steps: Vec<u64> = times.windows(2).map(|w| w[1].1 - w[0].1).collect();
        assert!(steps.iter().all(|&d| d >= 10_000_000), "no two samples less than 10 ms apart: {steps:?}");
        assert!(times.windows(2).all(|w| w[1].0 > w[0].0), "in order");
        steps.sort_unstable();
        // exod's samples are 1 ms apart on its period grid: every tenth one, unless exod missed
        // periods (a loaded machine), which only lengthens a step.
        assert_eq!(steps[steps.len() / 2], 10_000_000, "the median step is 1/100 Hz: {steps:?}");
    }
    drop(rig.exod);
}

/// Waits for a status message, skipping data.
fn status(ws: &mut Ws) -> Value {
    let deadline = Instant::now() + GENEROUS;
    loop {
        assert!(Instant::now() < deadline, "no status message");
        let v = next_json(ws);
        if v["op"] == "status" {
            return v;
        }
    }
}

fn assert_error(ws: &mut Ws, contains: &str) {
    let s = status(ws);
    assert_eq!(s["level"], 2, "an error status: {s}");
    assert!(s["message"].as_str().unwrap().contains(contains), "{s} should say {contains:?}");
}

/// The answer to a getParameters for `names` with `id`: name → value.
fn get_parameters(ws: &mut Ws, names: &[&str], id: &str) -> serde_json::Map<String, Value> {
    send(ws, json!({"op": "getParameters", "parameterNames": names, "id": id}));
    let v = next_json(ws);
    assert_eq!((&v["op"], &v["id"]), (&json!("parameterValues"), &json!(id)), "{v}");
    v["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["name"].as_str().unwrap().to_owned(), p["value"].clone()))
        .collect()
}

/// exod's parameters, read-only: getParameters answers what `exoctl get-gains` shows (exod's
/// get_gains, every law's gains and the active law), an accepted set-gains included;
/// setParameters is refused with an error status and changes nothing.
#[test]
fn parameters_are_exod_s_gains_read_only() {
    let rig = start("fg-params", &[]);
    let mut ws = connect(rig.addr);
    greeting(&mut ws);
    let mut exod = CommandSender::new(&rig.domain, "exo-foxglove-test");
    let (reply, joints) = exod.get_gains(exo_ipc_types::ALL_JOINTS, GENEROUS).expect("exod answers");
    assert!(reply.is_accepted(), "{reply:?}");
    let all = get_parameters(&mut ws, &[], "all");
    assert_eq!(all["joint0.active"], "sosmcc");
    let gains = joints[0].gains();
    assert_eq!(all.len(), 1 + gains.len(), "{all:?}");
    for g in gains {
        let name = format!("joint0.{}.{}", g.controller().unwrap().name(), g.id().unwrap().name());
        assert_eq!(all[&name].as_f64(), Some(g.value), "{name}");
    }
    let kp1 = all["joint0.pd.kp1"].as_f64().unwrap();

    let mut set = Command::new(CommandKind::SetGains).with_joint(0);
    set.push_gain(exo_ipc_types::GainId::Kp1, kp1 * 1.1).unwrap();
    let reply = exod.send_and_wait(set, GENEROUS).expect("exod answers");
    assert!(reply.is_accepted(), "{reply:?}");
    let one = get_parameters(&mut ws, &["joint0.pd.kp1"], "after");
    assert_eq!(one.len(), 1, "{one:?}");
    assert_eq!(one["joint0.pd.kp1"].as_f64(), Some(kp1 * 1.1), "the accepted set-gains");

    send(&mut ws, json!({"op": "setParameters", "parameters": [{"name": "joint0.pd.kp1", "value": 1.0}], "id": "s"}));
    let s = status(&mut ws);
    assert_eq!((&s["level"], &s["id"]), (&json!(2), &json!("s")), "{s}");
    assert!(s["message"].as_str().unwrap().contains("read-only"), "{s}");
    let after = get_parameters(&mut ws, &["joint0.pd.kp1"], "unchanged");
    assert_eq!(after["joint0.pd.kp1"].as_f64(), Some(kp1 * 1.1), "setParameters changed nothing");
    drop(rig);
}

#[test]
fn bad_and_hostile_client_messages_get_an_error_status_and_never_a_crash() {
    let mut rig = start("fg-hostile", &[]);
    let mut ws = connect(rig.addr);
    let ids = greeting(&mut ws);
    let state = ids["exo/state"];

    ws.send(Message::text("{this is not json")).unwrap();
    assert_error(&mut ws, "not a JSON object");
    ws.send(Message::text("[1,2,3]")).unwrap();
    assert_error(&mut ws, "not a JSON object");
    send(&mut ws, json!({"op": "getParameters", "parameterNames": "all"}));
    assert_error(&mut ws, "malformed \"getParameters\"");
    send(&mut ws, json!({"op": "subscribeParameterUpdates", "parameterNames": []}));
    assert_error(&mut ws, "unsupported op \"subscribeParameterUpdates\"");
    send(&mut ws, json!({"op": "advertise", "channels": []}));
    assert_error(&mut ws, "unsupported op \"advertise\"");
    send(&mut ws, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999}]}));
    assert_error(&mut ws, "no channel 999");
    send(&mut ws, json!({"op": "subscribe", "subscriptions": [{"id": "one", "channelId": state}]}));
    assert_error(&mut ws, "malformed \"subscribe\"");
    send(&mut ws, json!({"op": "unsubscribe", "subscriptionIds": [42]}));
    assert_error(&mut ws, "no subscription 42");
    ws.send(Message::binary(vec![0x01, 0, 0, 0, 0, b'x'])).unwrap();
    assert_error(&mut ws, "binary messages are not supported");
    send(&mut ws, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": state}]}));
    send(&mut ws, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids["exo/events"]}]}));
    assert_error(&mut ws, "subscription id 1 is in use");
    send(&mut ws, json!({"op": "subscribe", "subscriptions": [{"id": 2, "channelId": state}]}));
    assert_error(&mut ws, "already subscribed");

    // Still served after all that.
    let data = loop {
        if let Some(d) = message_data(&next(&mut ws)) {
            break d;
        }
    };
    assert_eq!(data.0, 1);
    serde_json::from_value::<StateJson>(data.2).expect("a state message");

    // A frame over the limit: an error status, then the connection is closed (its rest cannot
    // be parsed).
    ws.send(Message::text("x".repeat(200 * 1024))).unwrap();
    assert_error(&mut ws, "message too big");
    let deadline = Instant::now() + GENEROUS;
    let close = loop {
        assert!(Instant::now() < deadline, "no close frame");
        match ws.read() {
            Ok(Message::Close(c)) => break c,
            Ok(_) => continue,
            Err(e) => panic!("expected a close frame, got {e}"),
        }
    };
    assert_eq!(close.map(|c| c.code), Some(CloseCode::Size));

    // A client without the subprotocol is refused at the handshake.
    let request = format!("ws://{}", rig.addr).into_client_request().unwrap();
    let refused = tungstenite::client(request, TcpStream::connect(rig.addr).unwrap());
    match refused {
        Err(tungstenite::handshake::HandshakeError::Failure(tungstenite::Error::Http(r))) => {
            assert_eq!(r.status(), 400)
        }
        other => panic!("expected HTTP 400, got {:?}", other.map(|_| ())),
    }
    // Not HTTP at all, and a connection that says nothing and goes.
    let mut raw = TcpStream::connect(rig.addr).unwrap();
    raw.write_all(b"\x00\x01garbage\r\n\r\n").unwrap();
    drop(raw);
    drop(TcpStream::connect(rig.addr).unwrap());

    // At most MAX_CLIENTS connections at once (16), handshaking ones included: one more is
    // closed at once, and a place that frees up is taken again.
    let held: Vec<TcpStream> = (0..16).map(|_| TcpStream::connect(rig.addr).unwrap()).collect();
    assert!(try_connect(rig.addr).is_err(), "a 17th connection is refused");
    rig.foxglove.stderr.wait_for(|l| l.contains("refused: too many clients")).expect("the refusal is logged");
    drop(held);

    // The server is alive and serves a new client once the places are free.
    let deadline = Instant::now() + GENEROUS;
    let mut again = loop {
        match try_connect(rig.addr) {
            Ok(ws) => break ws,
            Err(e) => assert!(Instant::now() < deadline, "never served again: {e}"),
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let ids = greeting(&mut again);
    send(&mut again, json!({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": ids["exo/state"]}]}));
    while message_data(&next(&mut again)).is_none() {}
    assert!(rig.foxglove.is_running(), "{}", rig.foxglove.stderr.text());
}

#[test]
fn a_client_that_stops_reading_loses_its_own_messages_and_nobody_elses() {
    let rig = start("fg-stalled", &["--max-rate-hz", "0"]);
    let mut stalled = connect(rig.addr);
    let ids = greeting(&mut stalled);
    let stalled_addr = match stalled.get_ref() {
        MaybeTlsStream::Plain(s) => {
            // A small receive window: the server's socket backs up after a few messages.
            nix::sys::socket::setsockopt(s, nix::sys::socket::sockopt::RcvBuf, &4096).unwrap();
            s.local_addr().unwrap()
        }
        _ => unreachable!(),
    };
    send(&mut stalled, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids["exo/state"]}]}));
    let mut reader = connect(rig.addr);
    greeting(&mut reader);
    send(&mut reader, json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids["exo/state"]}]}));

    // The reader's stream stays contiguous while the stalled client's queue fills and drops.
    let dropping = |l: &str| l.contains("client too slow") && l.contains(&format!("peer={stalled_addr}"));
    let deadline = Instant::now() + GENEROUS;
    let mut last: Option<u64> = None;
    let mut after_drops = 0;
    while after_drops < 1000 {
        assert!(Instant::now() < deadline, "the stalled client never dropped: {}", rig.foxglove.stderr.text());
        if let Some((_, _, v)) = message_data(&next(&mut reader)) {
            let seq = v["sequence"].as_u64().unwrap();
            if let Some(prev) = last {
                assert_eq!(seq, prev + 1, "the reader lost nothing");
            }
            last = Some(seq);
            if after_drops > 0 || rig.foxglove.stderr.find(dropping).is_some() {
                after_drops += 1;
            }
        }
    }
    drop(stalled);
    let gone = rig
        .foxglove
        .stderr
        .wait_for(|l| l.contains("client gone") && l.contains(&format!("peer={stalled_addr}")))
        .expect("the stalled client's end is logged");
    let dropped: u64 = gone.split("dropped=").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    assert!(dropped > 0, "{gone}");
}

#[test]
fn bad_arguments_exit_2() {
    for args in [
        &["--max-rate-hz", "nan"][..],
        &["--max-rate-hz", "-1"],
        &["--listen", "localhost"],
        &["--port", "8765", "--listen", "127.0.0.1:1"],
        &["--prefix", "a//b"],
    ] {
        let out = Process::new(env!("CARGO_BIN_EXE_exo-foxglove")).args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
}
