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
