//! Round trips through real iceoryx2 shared memory, in one process. Every test uses its own
//! `Domain::isolated` (a runtime directory of its own and an isolated prefix), so tests run in
//! parallel and never touch a live daemon's services.

use std::time::{Duration, Instant};

use exo_ipc_types::bus::{self, qos, BusError, UpdateConnections};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::*;

const TIMEOUT: Duration = Duration::from_secs(5);

fn node(label: &str, domain: &Domain) -> bus::BusNode {
    bus::create_node(label, domain).expect("create node")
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
    let domain = Domain::isolated("state_round_trip");
    let ns = domain.ns().clone();
    let node = node("roundtrip", &domain);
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
    let domain = Domain::isolated("state_overflow");
    let ns = domain.ns().clone();
    let node = node("overflow", &domain);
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
    let domain = Domain::isolated("state_prealloc");
    let ns = domain.ns().clone();
    let node = node("prealloc", &domain);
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
    let domain = Domain::isolated("limits");
    let ns = domain.ns().clone();
    let node = node("limits", &domain);
    let err = bus::open_state_subscriber(&node, &ns, qos::STATE_SUBSCRIBER_MAX_BUFFER + 1).unwrap_err();
    assert!(matches!(err, BusError::BufferTooLarge { requested: 4097, max: 4096, .. }), "{err}");

    let subs: Vec<_> = (0..qos::STATE_MAX_SUBSCRIBERS)
        .map(|_| bus::open_state_subscriber(&node, &ns, 1).expect("within limit"))
        .collect();
    let err = bus::open_state_subscriber(&node, &ns, 1).unwrap_err();
    assert!(matches!(err, BusError::Port { port: "subscriber", .. }), "{err}");
    drop(subs);
    bus::open_state_subscriber(&node, &ns, 1).expect("slots are released on drop");

    // Exactly one writer per stream: a second exod (or a forger) cannot publish beside it.
    let _p1 = bus::open_state_publisher(&node, &ns).unwrap();
    let err = bus::open_state_publisher(&node, &ns).unwrap_err();
    assert!(matches!(err, BusError::Port { port: "publisher", .. }), "{err}");
    let _e1 = bus::open_events_publisher(&node, &ns).unwrap();
    assert!(bus::open_events_publisher(&node, &ns).is_err(), "max 1 events publisher");
    let _h1 = bus::open_heartbeat_publisher(&node, &ns).unwrap();
    assert!(bus::open_heartbeat_publisher(&node, &ns).is_err(), "max 1 heartbeat publisher");
    let _l1 = bus::open_logger_status_publisher(&node, &ns).unwrap();
    assert!(bus::open_logger_status_publisher(&node, &ns).is_err(), "max 1 logger-status publisher");
}

/// The domain is one directory only its owner can enter: every segment a file there, none
/// writable by group or others (the global management segment that iceoryx2 makes 0666 is
/// taken back to 0600), and nothing of it in /dev/shm.
#[test]
fn the_domain_is_owner_only_and_outside_dev_shm() {
    use std::os::unix::fs::PermissionsExt;
    let domain = Domain::isolated("owner_only");
    domain.prepare().unwrap();
    let node = node("owner_only", &domain);
    let ns = domain.ns().clone();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let sub = bus::open_state_subscriber(&node, &ns, 4).unwrap();
    let _events = bus::open_events_publisher(&node, &ns).unwrap();
    let _logger_status = bus::open_logger_status_publisher(&node, &ns).unwrap();
    publisher.send_copy(state(1)).unwrap();
    assert_eq!(sub.receive().unwrap().map(|s| s.sequence), Some(1));

    let root = domain.iceoryx2_root();
    let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode(&root), 0o700, "the iceoryx2 root");
    let mut files = Vec::new();
    let mut dirs = vec![root.clone()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.file_type().unwrap().is_dir() {
                dirs.push(e.path());
            } else {
                files.push(e.path());
            }
        }
    }
    assert!(files.iter().any(|f| f.to_string_lossy().ends_with(".global_mgmt")), "{files:?}");
    assert!(files.iter().any(|f| f.to_string_lossy().ends_with(".data")), "{files:?}");
    for f in &files {
        assert_eq!(mode(f) & 0o077, 0, "{} is accessible to group or others ({:o})", f.display(), mode(f));
    }
    // The segments' names carry the node's and ports' unique ids; none of them is in /dev/shm
    // (the global management segment's name is the same in every domain, hence left out).
    let names: Vec<String> = files
        .iter()
        .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".global_mgmt"))
        .collect();
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        assert!(!names.contains(&n), "{n} is in /dev/shm");
    }
}

/// exod's start-up checks: too little space is a clear error before anything is created, and
/// the segments' pages are allocated at start, so a later first touch cannot SIGBUS.
#[test]
fn space_is_checked_and_segments_are_reserved() {
    let domain = Domain::isolated("space");
    domain.prepare().unwrap();
    bus::check_space(&domain, bus::REQUIRED_FREE_BYTES).expect("/dev/shm has room");
    let e = bus::check_space(&domain, u64::MAX).unwrap_err().to_string();
    assert!(e.contains("KiB free on its file system, this process needs"), "{e}");
    let node = node("space", &domain);
    let _publisher = bus::open_state_publisher(&node, domain.ns()).unwrap();
    let reserved = bus::reserve_segments(&domain).unwrap();
    let data = (qos::STATE_PREALLOCATED_SAMPLES * core::mem::size_of::<StateSample>()) as u64;
    assert!(reserved >= data, "reserved {reserved} B, the state data segment alone is {data} B");
}

/// A service of the same name with another payload type (e.g. an older protocol version) is
/// refused at open time instead of being misread.
#[test]
fn incompatible_payload_type_is_refused() {
    let domain = Domain::isolated("incompatible");
    let ns = domain.ns().clone();
    let node = node("incompatible", &domain);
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
    let domain = Domain::isolated("events");
    let ns = domain.ns().clone();
    let node = node("events", &domain);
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
    let domain = Domain::isolated("heartbeat");
    let ns = domain.ns().clone();
    let node = node("heartbeat", &domain);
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
    let domain = Domain::isolated("logger_status");
    let ns = domain.ns().clone();
    let node = node("logger_status", &domain);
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
