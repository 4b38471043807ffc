//! Round trips through real iceoryx2 shared memory, in one process. Every test uses its own
//! `Namespace::isolated` prefix, so tests run in parallel and never touch a live daemon's
//! `exo/...` services.

use std::time::{Duration, Instant};

use exo_ipc_types::bus::{self, qos, BusError, Namespace, UpdateConnections};
use exo_ipc_types::*;

const TIMEOUT: Duration = Duration::from_secs(5);

fn node(label: &str) -> bus::BusNode {
    bus::create_node(label).expect("create node")
}

fn state(seq: u64) -> StateSample {
    let mut s = StateSample::new();
    s.sequence = seq;
    s.cycle = seq * 10;
    s.monotonic_ns = 1_000_000 * seq;
    s.joint_count = 2;
    s.set_mode(DaemonMode::Enabled);
    s.set_no_rt(true);
    s.timing.cycles = seq;
    s.timing.wake_latency_ns.p999 = 42;
    for (i, j) in s.joints_mut().iter_mut().enumerate() {
        j.q = seq as f64 + i as f64 * 0.5;
        j.q_r = [1.0, 2.0, 3.0, 4.0, 5.0];
        j.torque_command = -(seq as f64);
        j.set_controller(Controller::Sosmcc);
        j.set_mode(JointMode::Tracking);
    }
    s
}

#[test]
fn state_round_trip_2000_samples_in_order() {
    let ns = Namespace::isolated("state_round_trip");
    let node = node("roundtrip");
    let subscriber = bus::open_state_subscriber(&node, &ns, qos::STATE_SUBSCRIBER_MAX_BUFFER).expect("subscriber");
    let publisher = bus::open_state_publisher(&node, &ns).expect("publisher");

    const N: u64 = 2000;
    let mut next = 1u64;
    for seq in 1..=N {
        // Both paths the daemon may use: copy, and write in place into the loaned slot.
        if seq % 2 == 0 {
            assert_eq!(publisher.send_copy(state(seq)).expect("send_copy"), 1);
        } else {
            let sample = publisher.loan_uninit().expect("loan");
            let sample = sample.write_payload(state(seq));
            assert_eq!(sample.send().expect("send"), 1, "one subscriber connected");
        }
        // Drain in bursts, like a logger that wakes up now and then.
        if seq % 97 == 0 || seq == N {
            while let Some(sample) = subscriber.receive().expect("receive") {
                assert_eq!(sample.sequence, next, "sequence gap");
                assert_eq!(*sample, state(next), "payload corrupted in transit");
                assert!(sample.has_current_protocol());
                assert_eq!(sample.mode(), Ok(DaemonMode::Enabled));
                assert_eq!(sample.joints()[1].controller(), Ok(Controller::Sosmcc));
                next += 1;
            }
        }
    }
    assert_eq!(next, N + 1, "all {N} samples received");
}

/// A subscriber that does not keep up loses the *oldest* samples, and the publisher never
/// blocks or fails.
#[test]
fn slow_state_subscriber_overflows_safely() {
    let ns = Namespace::isolated("state_overflow");
    let node = node("overflow");
    let slow = bus::open_state_subscriber(&node, &ns, 16).expect("subscriber");
    assert_eq!(slow.buffer_size(), 16);
    let publisher = bus::open_state_publisher(&node, &ns).expect("publisher");

    let start = Instant::now();
    for seq in 1..=10_000 {
        publisher.send_copy(state(seq)).expect("send never fails on overflow");
    }
    assert!(start.elapsed() < TIMEOUT, "publishing must not block");

    let received: Vec<u64> = std::iter::from_fn(|| slow.receive().unwrap().map(|s| s.sequence)).collect();
    assert_eq!(received, (9_985..=10_000).collect::<Vec<_>>(), "newest 16 kept");
}

/// Many subscribers that never read, each with the maximum buffer: the reduced preallocation
/// (qos::STATE_PREALLOCATED_SAMPLES) must still never run out of slots.
#[test]
fn reduced_preallocation_survives_full_buffers() {
    let ns = Namespace::isolated("state_prealloc");
    let node = node("prealloc");
    let publisher = bus::open_state_publisher(&node, &ns).expect("publisher");
    let subscribers: Vec<_> =
        (0..4).map(|_| bus::open_state_subscriber(&node, &ns, qos::STATE_SUBSCRIBER_MAX_BUFFER).unwrap()).collect();
    // Each subscriber ends up holding its maximum of borrowed samples, taken at different
    // times, while its queue stays full.
    let mut held: Vec<Vec<bus::StateSampleRef>> = subscribers.iter().map(|_| Vec::new()).collect();
    for seq in 1..=(3 * qos::STATE_SUBSCRIBER_MAX_BUFFER as u64) {
        publisher.send_copy(state(seq)).expect("loan must not run out of memory");
        let k = (seq as usize) % 997;
        if k < subscribers.len() && held[k].len() < qos::STATE_SUBSCRIBER_MAX_BORROWED {
            if let Some(s) = subscribers[k].receive().unwrap() {
                held[k].push(s);
            }
        }
    }
    assert!(held.iter().all(|h| h.len() == qos::STATE_SUBSCRIBER_MAX_BORROWED));
    drop(held);
    for s in &subscribers {
        let mut count = 0;
        while s.receive().unwrap().is_some() {
            count += 1;
        }
        assert!(count >= qos::STATE_SUBSCRIBER_MAX_BUFFER - qos::STATE_SUBSCRIBER_MAX_BORROWED);
    }
}

#[test]
fn subscriber_limits_are_enforced() {
    let ns = Namespace::isolated("limits");
    let node = node("limits");
    let err = bus::open_state_subscriber(&node, &ns, qos::STATE_SUBSCRIBER_MAX_BUFFER + 1).unwrap_err();
    assert!(matches!(err, BusError::BufferTooLarge { requested: 4097, max: 4096, .. }), "{err}");

    let subs: Vec<_> = (0..qos::STATE_MAX_SUBSCRIBERS)
        .map(|_| bus::open_state_subscriber(&node, &ns, 1).expect("within limit"))
        .collect();
    let err = bus::open_state_subscriber(&node, &ns, 1).unwrap_err();
    assert!(matches!(err, BusError::Port { port: "subscriber", .. }), "{err}");
    drop(subs);
    bus::open_state_subscriber(&node, &ns, 1).expect("slots are released on drop");

    let _p1 = bus::open_state_publisher(&node, &ns).unwrap();
    let _p2 = bus::open_state_publisher(&node, &ns).unwrap();
    assert!(bus::open_state_publisher(&node, &ns).is_err(), "max 2 publishers");
}

/// A service of the same name with another payload type (e.g. an older protocol version) is
/// refused at open time instead of being misread.
#[test]
fn incompatible_payload_type_is_refused() {
    let ns = Namespace::isolated("incompatible");
    let node = node("incompatible");
    let _foreign = node
        .service_builder(&ns.service_name(STATE_SUFFIX).unwrap())
        .publish_subscribe::<u64>()
        .open_or_create()
        .unwrap();
    let err = bus::open_state_subscriber(&node, &ns, 8).unwrap_err();
    assert!(matches!(err, BusError::Service { .. }), "{err}");
}

#[test]
fn events_round_trip_with_history_for_late_subscribers() {
    let ns = Namespace::isolated("events");
    let node = node("events");
    let publisher = bus::open_events_publisher(&node, &ns).expect("publisher");
    for seq in 1..=40u64 {
        let mut e = Event::new(EventKind::ParameterChanged);
        e.sequence = seq;
        e.joint = 1;
        e.code = u32::from(GainId::K2.to_raw());
        e.old_value = 24.0;
        e.new_value = seq as f64;
        e.set_origin("exoctl");
        e.set_reason("operator tuning");
        publisher.send_copy(e).unwrap();
    }
    // Late subscriber: gets the last EVENTS_HISTORY events once the publisher updates its
    // connections (on its next send, or explicitly as here).
    let late = bus::open_events_subscriber(&node, &ns, 64).expect("subscriber");
    publisher.update_connections().unwrap();
    let got: Vec<Event> = std::iter::from_fn(|| late.receive().unwrap().map(|e| *e)).collect();
    let seqs: Vec<u64> = got.iter().map(|e| e.sequence).collect();
    let first = 40 - qos::EVENTS_HISTORY as u64 + 1;
    assert_eq!(seqs, (first..=40).collect::<Vec<_>>());
    let last = got.last().unwrap();
    assert_eq!(last.kind(), Ok(EventKind::ParameterChanged));
    assert_eq!(last.joint(), Some(1));
    assert_eq!(GainId::try_from(last.code as u16), Ok(GainId::K2));
    assert_eq!(last.origin(), "exoctl");
    assert_eq!(last.reason(), "operator tuning");
}

#[test]
fn heartbeat_round_trip() {
    let ns = Namespace::isolated("heartbeat");
    let node = node("heartbeat");
    let sub = bus::open_heartbeat_subscriber(&node, &ns).unwrap();
    let publisher = bus::open_heartbeat_publisher(&node, &ns).unwrap();
    for seq in 1..=10u64 {
        let mut hb = SupervisorHeartbeat::new();
        hb.sequence = seq;
        hb.set_healthy(seq != 7);
        hb.last_seen_exod_sequence = seq * 100;
        publisher.send_copy(hb).unwrap();
    }
    let got: Vec<SupervisorHeartbeat> = std::iter::from_fn(|| sub.receive().unwrap().map(|h| *h)).collect();
    assert_eq!(got.len(), qos::HEARTBEAT_SUBSCRIBER_BUFFER, "keeps only the newest");
    let newest = got.last().unwrap();
    assert_eq!(newest.sequence, 10);
    assert!(newest.is_healthy());
    assert_eq!(newest.last_seen_exod_sequence, 1000);
}

#[test]
fn logger_status_reaches_a_late_subscriber_who_knows_a_logger_is_there() {
    let ns = Namespace::isolated("logger_status");
    let node = node("logger_status");
    let (_, loggers) = bus::open_logger_status_subscriber(&node, &ns).unwrap();
    assert_eq!(loggers, 0, "no logger yet: nothing worth waiting for");
    let publisher = bus::open_logger_status_publisher(&node, &ns).unwrap();
    for seq in 1..=3u64 {
        let mut st = LoggerStatus::new();
        st.sequence = seq;
        st.samples_dropped = 10 * seq;
        st.bytes_free = 4096;
        st.set_health(LoggerHealth::Degraded, "No space left on device (os error 28)");
        publisher.send_copy(st).unwrap();
    }
    let (late, loggers) = bus::open_logger_status_subscriber(&node, &ns).unwrap();
    assert_eq!(loggers, 1);
    publisher.update_connections().unwrap();
    let got: Vec<LoggerStatus> = std::iter::from_fn(|| late.receive().unwrap().map(|s| *s)).collect();
    assert_eq!(got.len(), qos::LOGGER_STATUS_HISTORY, "the latest status, at once");
    let last = got.last().unwrap();
    assert_eq!((last.sequence, last.samples_dropped, last.is_healthy()), (3, 30, false));
    assert_eq!(last.reason(), "No space left on device (os error 28)");
}

/// What exod's loop does with the command server: poll non-blockingly, answer, move on.
fn serve_once(server: &bus::CommandServer) -> usize {
    let mut served = 0;
    while let Some(request) = server.receive().expect("server receive") {
        let cmd: &Command = &request;
        let reply = if !cmd.has_current_protocol() {
            CommandReply::reject(cmd.request_id, ReasonCode::ProtocolMismatch, "protocol")
        } else {
            match cmd.kind() {
                Err(e) => CommandReply::reject(cmd.request_id, ReasonCode::UnknownCommand, &e.to_string()),
                Ok(CommandKind::SetGains) if cmd.gains().iter().any(|g| !g.value.is_finite()) => {
                    CommandReply::reject(cmd.request_id, ReasonCode::NotFinite, "gain is NaN")
                }
                Ok(CommandKind::SetController) if cmd.controller().is_err() => {
                    CommandReply::reject(cmd.request_id, ReasonCode::UnknownCommand, "controller")
                }
                Ok(_) => CommandReply::accept(cmd.request_id),
            }
        };
        request.send_copy(reply).expect("reply");
        served += 1;
    }
    served
}

fn wait_reply(server: &bus::CommandServer, pending: &bus::PendingReply) -> CommandReply {
    let start = Instant::now();
    loop {
        serve_once(server);
        if let Some(reply) = pending.receive().expect("client receive") {
            return *reply;
        }
        assert!(start.elapsed() < TIMEOUT, "no reply");
        std::thread::sleep(Duration::from_micros(200));
    }
}

#[test]
fn command_request_response_round_trip() {
    let ns = Namespace::isolated("command");
    let node = node("command");
    let server = bus::open_command_server(&node, &ns).expect("server");
    let client = bus::open_command_client(&node, &ns).expect("client");

    // Idle polling returns immediately with nothing.
    assert!(server.receive().unwrap().is_none());

    let mut gains = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(41).with_origin("exoctl");
    gains.push_gain(GainId::K1, 18.0).unwrap();
    gains.push_gain(GainId::SurfaceOmegaP, 30.0).unwrap();
    let pending = client.send_copy(gains).expect("send");
    let reply = wait_reply(&server, &pending);
    assert_eq!(reply.request_id, 41);
    assert!(reply.is_accepted());
    assert_eq!(reply.reason_code(), Ok(ReasonCode::Ok));

    let mut bad = Command::new(CommandKind::SetGains).with_request_id(42);
    bad.push_gain(GainId::Kp1, f64::NAN).unwrap();
    let reply = wait_reply(&server, &client.send_copy(bad).unwrap());
    assert_eq!(reply.request_id, 42);
    assert!(!reply.is_accepted());
    assert_eq!(reply.reason_code(), Ok(ReasonCode::NotFinite));
    assert_eq!(reply.reason_text(), "gain is NaN");

    let mut garbage = Command::new(CommandKind::Stop).with_request_id(43);
    garbage.kind = 999;
    let reply = wait_reply(&server, &client.send_copy(garbage).unwrap());
    assert_eq!(reply.reason_code(), Ok(ReasonCode::UnknownCommand));
    assert_eq!(reply.reason_text(), "unknown CommandKind value 999");

    let mut old = Command::new(CommandKind::Enable).with_request_id(44);
    old.protocol_version = 0;
    let reply = wait_reply(&server, &client.send_copy(old).unwrap());
    assert_eq!(reply.reason_code(), Ok(ReasonCode::ProtocolMismatch));

    // Several requests in flight at once, answered in one poll. A live PendingReply occupies
    // one of the client's COMMAND_MAX_ACTIVE_REQUESTS_PER_CLIENT slots.
    drop(pending);
    let pendings: Vec<_> = (100..100 + qos::COMMAND_MAX_ACTIVE_REQUESTS_PER_CLIENT as u64)
        .map(|id| client.send_copy(Command::new(CommandKind::Enable).with_joint(1).with_request_id(id)).unwrap())
        .collect();
    assert_eq!(serve_once(&server), pendings.len());
    for (i, p) in pendings.iter().enumerate() {
        let reply = p.receive().unwrap().expect("reply already sent");
        assert_eq!(reply.request_id, 100 + i as u64);
    }
}

/// A client may send Stop and go away without waiting; the daemon still receives it — provided
/// the server had connected to that client (any `receive()` poll after the client's creation)
/// before the client port was dropped.
#[test]
fn fire_and_forget_command_still_reaches_the_server() {
    let ns = Namespace::isolated("fire_and_forget");
    let node = node("fire_and_forget");
    let server = bus::open_command_server(&node, &ns).unwrap();
    {
        let client = bus::open_command_client(&node, &ns).unwrap();
        assert!(server.receive().unwrap().is_none()); // exod's next poll connects to the client
        drop(client.send_copy(Command::new(CommandKind::Stop).with_request_id(7)).unwrap());
    }
    let request = server.receive().unwrap().expect("request delivered");
    assert_eq!(request.kind(), Ok(CommandKind::Stop));
    assert_eq!(request.request_id, 7);
    // Answering a gone client is harmless.
    let _ = request.send_copy(CommandReply::accept(7));
}

/// Documents an iceoryx2 0.10 limitation (see docs/ipc.md): if the client port disappears
/// before the server ever polled after the client's creation, its request is lost. Clients must
/// therefore wait for the reply (with a timeout) instead of exiting right after sending.
#[test]
fn request_of_a_client_that_vanished_before_the_server_polled_is_lost() {
    let ns = Namespace::isolated("vanished_client");
    let node = node("vanished_client");
    let server = bus::open_command_server(&node, &ns).unwrap();
    {
        let client = bus::open_command_client(&node, &ns).unwrap();
        drop(client.send_copy(Command::new(CommandKind::Stop).with_request_id(8)).unwrap());
    }
    assert!(server.receive().unwrap().is_none());
}
