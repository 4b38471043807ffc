//! exod's command socket (`exo_ipc_types::control`), both ends in one process.

use std::os::unix::fs::PermissionsExt;
use std::time::{Duration, Instant};

use exo_ipc_types::control::{FromExod, Listener, Packet, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::*;

const TIMEOUT: Duration = Duration::from_secs(5);

fn accept(listener: &Listener) -> Socket {
    let start = Instant::now();
    loop {
        if let Some(s) = listener.accept().unwrap() {
            return s;
        }
        assert!(start.elapsed() < TIMEOUT, "no connection");
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn recv(socket: &Socket) -> Vec<u8> {
    let mut buf = [0u8; MAX_PACKET + 1];
    let start = Instant::now();
    loop {
        match socket.recv(&mut buf).unwrap() {
            Received::Packet(n) => return buf[..n].to_vec(),
            Received::Nothing => assert!(socket.wait_readable(TIMEOUT).unwrap() || start.elapsed() < TIMEOUT),
            Received::Closed => panic!("closed"),
        }
        assert!(start.elapsed() < TIMEOUT, "no packet");
    }
}

#[test]
fn command_and_reply_round_trip_with_the_kernels_identity_of_the_sender() {
    let domain = Domain::isolated("control_round_trip");
    let listener = Listener::bind(&domain.socket_path(), 0o660).unwrap();
    let mode = std::fs::metadata(domain.socket_path()).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660);

    let client = Socket::connect(&domain.socket_path()).unwrap();
    let server = accept(&listener);
    let peer = server.peer().unwrap();
    assert_eq!(peer.pid, std::process::id());
    assert_eq!(peer.uid, domain::effective_uid());
    // SAFETY: getgid cannot fail.
    let gid = unsafe { libc::getgid() };
    assert!(peer.in_group(gid));
    // The server end sees the client; the client end sees the server (this same process).
    assert_eq!(client.peer().unwrap().pid, std::process::id());

    let mut cmd = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(41).with_origin("exoctl");
    cmd.push_gain(GainId::K1, 18.0).unwrap();
    assert!(client.send(&cmd).unwrap());
    let bytes = recv(&server);
    assert_eq!(Command::from_bytes(&bytes), Some(cmd));

    assert!(server.send(&CommandReply::reject(41, ReasonCode::NotAuthorized, "needs engineer")).unwrap());
    let mut state = StateSample::new();
    state.sequence = 9;
    assert!(server.send(&state).unwrap());
    assert!(server.send(&Event::new(EventKind::ModeChanged)).unwrap());
    match FromExod::decode(&recv(&client)) {
        Some(FromExod::Reply(r)) => {
            assert_eq!(r.reason_code(), Ok(ReasonCode::NotAuthorized));
            assert_eq!(r.reason_text(), "needs engineer");
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(FromExod::decode(&recv(&client)), Some(FromExod::State(s)) if s.sequence == 9));
    assert!(
        matches!(FromExod::decode(&recv(&client)), Some(FromExod::Event(e)) if e.kind() == Ok(EventKind::ModeChanged))
    );
    let mut logger = LoggerStatus::new();
    logger.set_health(LoggerHealth::Degraded, "No space left on device (os error 28)");
    logger.samples_dropped = 17;
    assert!(server.send(&logger).unwrap());
    assert_eq!(FromExod::decode(&recv(&client)), Some(FromExod::Logger(logger)));
    let mut gains = JointGains::new(41, 0, 1, Controller::Sosmcc);
    gains.push(Controller::Pd, GainId::Kp2, 120.0).unwrap();
    assert!(server.send(&gains).unwrap());
    assert_eq!(FromExod::decode(&recv(&client)), Some(FromExod::Gains(gains)));
    // Anything else is not a packet of this protocol.
    assert_eq!(FromExod::decode(&[0u8; 7]), None);
    assert_eq!(FromExod::decode(cmd.as_bytes()), None);

    drop(client);
    let mut buf = [0u8; MAX_PACKET];
    assert!(server.wait_readable(TIMEOUT).unwrap());
    assert_eq!(server.recv(&mut buf).unwrap(), Received::Closed);
}

/// A client that never reads cannot make exod wait: once its queue is full, a send reports it
/// (Ok(false)) at once and nothing blocks.
#[test]
fn sending_to_a_client_that_never_reads_never_blocks() {
    let domain = Domain::isolated("control_full");
    let listener = Listener::bind(&domain.socket_path(), 0o600).unwrap();
    let _client = Socket::connect(&domain.socket_path()).unwrap();
    let server = accept(&listener);
    let state = StateSample::new();
    let mut sent = 0;
    let mut refused = 0;
    let start = Instant::now();
    for _ in 0..100_000 {
        if server.send(&state).unwrap() {
            sent += 1;
        } else {
            refused += 1;
        }
        if refused >= 100 {
            break;
        }
    }
    assert!(sent > 0 && refused >= 100, "sent {sent}, refused {refused}");
    assert!(start.elapsed() < TIMEOUT, "sending must never wait");
}

/// Unlike an iceoryx2 request, a command a client sends and then exits is still delivered: it
/// waits in the socket's queue until exod reads it.
#[test]
fn a_command_of_a_client_that_exited_right_after_sending_is_delivered() {
    let domain = Domain::isolated("control_fire_and_forget");
    let listener = Listener::bind(&domain.socket_path(), 0o600).unwrap();
    {
        let client = Socket::connect(&domain.socket_path()).unwrap();
        assert!(client.send(&Command::new(CommandKind::Stop).with_request_id(7)).unwrap());
    }
    let server = accept(&listener);
    let cmd = Command::from_bytes(&recv(&server)).unwrap();
    assert_eq!((cmd.kind(), cmd.request_id), (Ok(CommandKind::Stop), 7));
}

#[test]
fn a_stale_socket_file_is_replaced_and_anything_else_is_refused() {
    let domain = Domain::isolated("control_stale");
    drop(Listener::bind(&domain.socket_path(), 0o600).unwrap());
    assert!(domain.socket_path().exists(), "a dead exod leaves its socket file");
    let listener = Listener::bind(&domain.socket_path(), 0o600).expect("a restart binds again");
    let _c = Socket::connect(&domain.socket_path()).unwrap();
    accept(&listener);
    let plain = domain.runtime_dir().join("plain");
    std::fs::write(&plain, "x").unwrap();
    assert!(Listener::bind(&plain, 0o600).is_err(), "a regular file is never removed");
    assert!(Socket::connect(&domain.runtime_dir().join("nothing")).is_err());
}

/// The first packet of `socket` that is a reply.
fn reply_of(socket: &Socket) -> CommandReply {
    loop {
        if let Some(FromExod::Reply(r)) = FromExod::decode(&recv(socket)) {
            return r;
        }
    }
}

/// The server's bounds, each one a promise of docs/ipc.md: one user holds at most
/// `MAX_CONNECTIONS_PER_USER` connections (the next is told `busy`, request id 0, and closed,
/// and the user's own connections still work); one poll takes at most `MAX_PACKETS_PER_POLL`
/// commands from a connection (a flood gets its share, and the rest waits for the next poll);
/// a packet that is not a command is answered `protocol_mismatch`, counted, and nothing else.
#[test]
fn the_server_bounds_connections_per_user_and_packets_per_poll() {
    use exo_ipc_types::control::{Server, MAX_CONNECTIONS_PER_USER, MAX_PACKETS_PER_POLL};
    let domain = Domain::isolated("control_bounds");
    let mut server = Server::bind(&domain.socket_path()).unwrap();
    let clients: Vec<Socket> =
        (0..MAX_CONNECTIONS_PER_USER).map(|_| Socket::connect(&domain.socket_path()).unwrap()).collect();
    let start = Instant::now();
    while server.connections() < MAX_CONNECTIONS_PER_USER {
        server.poll(|_, _, _| {});
        assert!(start.elapsed() < TIMEOUT, "{} connections accepted", server.connections());
    }
    let one_more = Socket::connect(&domain.socket_path()).unwrap();
    while server.counters().refused == 0 {
        server.poll(|_, _, _| {});
        assert!(start.elapsed() < TIMEOUT, "the connection over the limit was never refused");
    }
    let r = reply_of(&one_more);
    assert_eq!((r.request_id, r.reason_code()), (0, Ok(ReasonCode::Busy)));
    assert!(
        r.reason_text().contains(&format!("already holds {MAX_CONNECTIONS_PER_USER} connections")),
        "{}",
        r.reason_text()
    );
    assert!(one_more.wait_readable(TIMEOUT).unwrap());
    let mut buf = [0u8; MAX_PACKET];
    assert_eq!(one_more.recv(&mut buf).unwrap(), Received::Closed, "refused and closed");
    assert_eq!(server.connections(), MAX_CONNECTIONS_PER_USER);

    // A flood of 3 polls' worth on one connection, and one command on another.
    let flood = 3 * MAX_PACKETS_PER_POLL;
    for id in 1..=flood as u64 {
        assert!(clients[0].send(&Command::new(CommandKind::Stop).with_request_id(id)).unwrap());
    }
    assert!(clients[1].send(&Command::new(CommandKind::Stop).with_request_id(1000)).unwrap());
    assert!(clients[2].send(&Event::new(EventKind::ModeChanged)).unwrap(), "not a command");
    // Both queued before the first poll: the flooder gets MAX_PACKETS_PER_POLL, the other its one.
    let mut per_poll = Vec::new();
    let mut ids = Vec::new();
    while ids.len() < flood + 1 {
        let n = server.poll(|_, _, cmd| ids.push(cmd.request_id));
        if n > 0 {
            per_poll.push(n);
        }
        assert!(start.elapsed() < TIMEOUT, "taken {ids:?}");
    }
    assert!(per_poll.iter().all(|&n| n <= MAX_PACKETS_PER_POLL + 1), "{per_poll:?}");
    assert_eq!(per_poll[0], MAX_PACKETS_PER_POLL + 1, "{per_poll:?}: 8 of the flood and the other one");
    assert!(ids[..=MAX_PACKETS_PER_POLL].contains(&1000), "the other's command in the first poll: {ids:?}");
    let r = reply_of(&clients[2]);
    assert_eq!((r.request_id, r.reason_code()), (0, Ok(ReasonCode::ProtocolMismatch)));
    assert_eq!(server.counters().malformed, 1);
}

/// A held connection is not read until released (its next commands wait in its own queue, the
/// other connections are served), and a reply for a connection that has closed never reaches
/// the next connection in its slot.
#[test]
fn a_held_connection_waits_and_a_late_reply_never_reaches_a_later_connection() {
    use exo_ipc_types::control::{ConnId, Server};
    let domain = Domain::isolated("control_hold");
    let mut server = Server::bind(&domain.socket_path()).unwrap();
    let (a, b) = (Socket::connect(&domain.socket_path()).unwrap(), Socket::connect(&domain.socket_path()).unwrap());
    for id in [1, 2] {
        assert!(a.send(&Command::new(CommandKind::Stop).with_request_id(id)).unwrap());
    }
    assert!(b.send(&Command::new(CommandKind::Stop).with_request_id(10)).unwrap());
    let start = Instant::now();
    let mut taken: Vec<(ConnId, u64)> = Vec::new();
    // Every command of a is held on: a's second waits, b's is taken.
    while taken.len() < 2 {
        server.poll(|server, conn, cmd| {
            if cmd.request_id < 10 {
                server.hold(conn);
            }
            taken.push((conn, cmd.request_id));
        });
        assert!(start.elapsed() < TIMEOUT, "taken {taken:?}");
    }
    for _ in 0..5 {
        server.poll(|_, conn, cmd| taken.push((conn, cmd.request_id)));
    }
    let ids: Vec<u64> = taken.iter().map(|t| t.1).collect();
    assert_eq!(ids, [1, 10], "a's second command waits while a is held");
    let a_id = taken[0].0;
    server.reply(a_id, &CommandReply::accept(1));
    server.release(a_id);
    while taken.len() < 3 {
        server.poll(|_, conn, cmd| taken.push((conn, cmd.request_id)));
        assert!(start.elapsed() < TIMEOUT, "a's second command after the release");
    }
    assert_eq!((taken[2].0, taken[2].1), (a_id, 2));
    assert_eq!(reply_of(&a).request_id, 1);

    // a goes; c comes, into a's slot (the first free one).
    drop(a);
    while server.connections() > 1 {
        server.poll(|_, _, _| {});
        assert!(start.elapsed() < TIMEOUT, "a's end never seen");
    }
    let c = Socket::connect(&domain.socket_path()).unwrap();
    while server.connections() < 2 {
        server.poll(|_, _, _| {});
        assert!(start.elapsed() < TIMEOUT, "c never accepted");
    }
    server.reply(a_id, &CommandReply::accept(2));
    assert!(c.send(&Command::new(CommandKind::Stop).with_request_id(20)).unwrap());
    let mut c_id = None;
    while c_id.is_none() {
        server.poll(|_, conn, _| c_id = Some(conn));
        assert!(start.elapsed() < TIMEOUT, "c's command");
    }
    assert_ne!(c_id, Some(a_id), "another connection, another id");
    server.reply(c_id.unwrap(), &CommandReply::accept(20));
    assert_eq!(reply_of(&c).request_id, 20, "c gets its own reply first: a's late one went nowhere");
}
