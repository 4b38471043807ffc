//! What the per-cycle iceoryx2 calls cost in heap allocations, measured with a counting global
//! allocator (this test binary only). The numbers are printed (`--nocapture`) and recorded in
//! docs/ipc.md; the assertions pin the current iceoryx2 0.10 behaviour so that an upgrade that
//! changes it is noticed.
//!
//! The `syscall_probe` test (ignored by default) brackets steady-state calls with marker
//! syscalls so that `strace` can count what happens in between:
//!
//! ```text
//! strace -f -o /tmp/probe.txt target/debug/deps/rt_cost-<hash> --ignored --exact syscall_probe
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use exo_ipc_types::bus::{self, UpdateConnections};
use exo_ipc_types::control::{Listener, Packet, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::*;

struct CountingAllocator;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn counting() -> bool {
    COUNTING.try_with(Cell::get).unwrap_or(false)
}

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Heap allocations made by this thread while running `f`.
fn allocations_in<R>(f: impl FnOnce() -> R) -> (u64, R) {
    // Tests run on several threads; only this thread's allocations count.
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (ALLOCATIONS.load(Ordering::Relaxed) - before, r)
}

/// Other test threads may be counting at the same time; run the measurements serially.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

const N: u64 = 1000;

#[test]
fn publish_subscribe_allocations() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = Domain::isolated("alloc_pubsub");
    let ns = domain.ns().clone();
    let node = bus::create_node("alloc", &domain).unwrap();
    let subscriber = bus::open_state_subscriber(&node, &ns, 64).unwrap();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let sample = StateSample::new();

    // Warm-up: connections established, lazily initialised statics touched.
    for _ in 0..10 {
        publisher.send_copy(sample).unwrap();
        while subscriber.receive().unwrap().is_some() {}
    }

    let (send_copy, ()) = allocations_in(|| {
        for _ in 0..N {
            publisher.send_copy(sample).unwrap();
        }
    });
    while subscriber.receive().unwrap().is_some() {}
    let mut recv = 0;
    for _ in 0..N {
        publisher.send_copy(sample).unwrap();
        let (n, ()) = allocations_in(|| {
            let s = subscriber.receive().unwrap();
            assert!(s.is_some());
            drop(s);
        });
        recv += n;
    }
    let (loan_write_send, ()) = allocations_in(|| {
        for i in 0..N {
            let mut s = publisher.loan_uninit().unwrap();
            let p = s.payload_mut().write(sample);
            p.sequence = i;
            // SAFETY: fully initialised by `write` above.
            let s = unsafe { s.assume_init() };
            s.send().unwrap();
            let _ = subscriber.receive().unwrap();
        }
    });
    let (empty_receive, ()) = allocations_in(|| {
        while subscriber.receive().unwrap().is_some() {}
        for _ in 0..N {
            assert!(subscriber.receive().unwrap().is_none());
        }
    });
    let (update_noop, ()) = allocations_in(|| {
        for _ in 0..N {
            publisher.update_connections().unwrap();
        }
    });
    // A new subscriber appears while the publisher is running: the next send() sets up the
    // connection (shared-memory file, mmap) inside the call.
    let late = bus::open_state_subscriber(&node, &ns, 64).unwrap();
    let (send_with_new_subscriber, delivered) = allocations_in(|| publisher.send_copy(sample).unwrap());
    assert_eq!(delivered, 2);
    drop(late);
    let (send_after_subscriber_left, _) = allocations_in(|| publisher.send_copy(sample).unwrap());

    println!("allocations per call (N = {N}):");
    println!("  publisher.send_copy                      {:.3}", send_copy as f64 / N as f64);
    println!("  loan_uninit + write + send (+ receive)   {:.3}", loan_write_send as f64 / N as f64);
    println!("  subscriber.receive (sample) + drop       {:.3}", recv as f64 / N as f64);
    println!("  subscriber.receive (empty)               {:.3}", empty_receive as f64 / N as f64);
    println!("  publisher.update_connections (no change) {:.3}", update_noop as f64 / N as f64);
    println!("  send_copy that connects a new subscriber {send_with_new_subscriber} (one call)");
    println!("  send_copy after a subscriber left        {send_after_subscriber_left} (one call)");

    // iceoryx2 0.10: every loan (send_copy loans too) allocates one Rc for the sample's shared
    // state (ChunkMutSharedState::new -> SingleThreaded::new -> Rc::new), freed on send.
    assert_eq!(send_copy, N, "send_copy: exactly one heap allocation per call");
    assert_eq!(loan_write_send, N, "loan_uninit: exactly one heap allocation per loan");
    // Receiving and releasing samples, polling an empty queue and a no-op connection update
    // are allocation-free.
    assert_eq!(recv, 0);
    assert_eq!(empty_receive, 0);
    assert_eq!(update_noop, 0);
    // Connecting to a new subscriber allocates (formatted names, connection objects).
    assert!(send_with_new_subscriber > 1);
}

/// exod's side of the command socket: polling, receiving a command and replying are system
/// calls on a preallocated buffer, no heap allocation.
#[test]
fn command_socket_allocations() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let domain = Domain::isolated("alloc_socket");
    let listener = Listener::bind(&domain.socket_path(), 0o600).unwrap();
    let client = Socket::connect(&domain.socket_path()).unwrap();
    let server = loop {
        if let Some(s) = listener.accept().unwrap() {
            break s;
        }
    };
    let mut buf = [0u8; MAX_PACKET];
    let (idle, ()) = allocations_in(|| {
        for _ in 0..N {
            assert_eq!(server.recv(&mut buf).unwrap(), Received::Nothing);
            assert!(listener.accept().unwrap().is_none());
        }
    });
    const M: u64 = 100;
    let mut served = 0;
    for i in 0..M {
        assert!(client.send(&Command::new(CommandKind::Enable).with_request_id(i)).unwrap());
        let (a, ()) = allocations_in(|| {
            assert!(matches!(server.recv(&mut buf).unwrap(), Received::Packet(_)));
            let cmd = Command::from_bytes(&buf[..core::mem::size_of::<Command>()]).unwrap();
            assert!(server.send(&CommandReply::accept(cmd.request_id)).unwrap());
        });
        served += a;
        assert!(client.wait_readable(std::time::Duration::from_secs(5)).unwrap());
        assert!(matches!(client.recv(&mut buf).unwrap(), Received::Packet(112)));
    }
    println!(
        "command socket allocations (per call): idle poll {:.3}, command + reply {:.3}",
        idle as f64 / N as f64,
        served as f64 / M as f64
    );
    assert_eq!(idle, 0);
    assert_eq!(served, 0);
}

fn marker(name: &str) {
    // A syscall with a recognisable argument, visible in strace output.
    let _ = std::fs::metadata(format!("/exo-strace-marker-{name}"));
}

/// Run under strace (see the module docs) to see which syscalls the steady-state calls make.
#[test]
#[ignore = "a probe for a person, not a check: prints the calls to read under strace, asserts nothing"]
fn syscall_probe() {
    let domain = Domain::isolated("syscall_probe");
    let ns = domain.ns().clone();
    let node = bus::create_node("probe", &domain).unwrap();
    let subscriber = bus::open_state_subscriber(&node, &ns, 64).unwrap();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let sample = StateSample::new();
    for _ in 0..10 {
        publisher.send_copy(sample).unwrap();
        while subscriber.receive().unwrap().is_some() {}
    }

    marker("steady-begin");
    for _ in 0..N {
        publisher.send_copy(sample).unwrap();
        let _ = subscriber.receive().unwrap();
    }
    marker("steady-end");

    let late = bus::open_state_subscriber(&node, &ns, 64).unwrap();
    marker("connect-begin");
    publisher.send_copy(sample).unwrap();
    marker("connect-end");
    drop(late);
    marker("disconnect-begin");
    publisher.send_copy(sample).unwrap();
    marker("disconnect-end");
}

/// Minor page faults of the calling thread so far (from /proc/thread-self/stat).
fn thread_minor_faults() -> u64 {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
    // Fields after the parenthesised comm: state is field 3, minflt is field 10.
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    after.split(' ').nth(7).unwrap().parse().unwrap()
}

/// Shared memory is mapped lazily: the first time the publisher hands out a slot that lives on
/// an untouched page, that page faults in. Without mlockall this happens inside send() during
/// the first seconds (until every slot in use has been touched once).
#[test]
#[ignore = "a probe for a person, not a check: prints when pages fault in without mlockall, asserts nothing (exod's own page-fault count is asserted in daemon/tests/run.rs)"]
fn page_fault_probe() {
    let domain = Domain::isolated("pagefault_probe");
    let ns = domain.ns().clone();
    let node = bus::create_node("probe", &domain).unwrap();
    let logger = bus::open_state_subscriber(&node, &ns, bus::qos::STATE_SUBSCRIBER_MAX_BUFFER).unwrap();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let sample = StateSample::new();
    for _ in 0..10 {
        publisher.send_copy(sample).unwrap();
    }
    for round in 0..4 {
        let before = thread_minor_faults();
        for _ in 0..5000 {
            publisher.send_copy(sample).unwrap();
        }
        let after = thread_minor_faults();
        println!("round {round}: 5000 sends, {} minor faults in this thread", after - before);
    }
    drop(logger);
}

fn caught_signals() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("SigCgt:")).unwrap();
    u64::from_str_radix(line.split_whitespace().nth(1).unwrap(), 16).unwrap()
}

/// exo processes own SIGINT/SIGTERM. iceoryx2 installs its own handlers for them (and other
/// signals) the first time its SignalHandler is used — e.g. by `Node::wait` or a `WaitSet` in
/// `SignalHandlingMode::HandleTerminationRequests`, the NodeBuilder default. `bus::create_node`
/// uses `SignalHandlingMode::Disabled`; check that nothing we do installs handlers.
#[test]
fn iceoryx2_leaves_sigint_and_sigterm_alone() {
    const SIGINT_BIT: u64 = 1 << (2 - 1);
    const SIGTERM_BIT: u64 = 1 << (15 - 1);
    let before = caught_signals();
    let domain = Domain::isolated("signal_probe");
    let ns = domain.ns().clone();
    let node = bus::create_node("probe", &domain).unwrap();
    let subscriber = bus::open_state_subscriber(&node, &ns, 8).unwrap();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let events = bus::open_events_publisher(&node, &ns).unwrap();
    let heartbeat = bus::open_heartbeat_subscriber(&node, &ns).unwrap();
    publisher.send_copy(StateSample::new()).unwrap();
    events.send_copy(Event::new(EventKind::DaemonStarted)).unwrap();
    let _ = subscriber.receive().unwrap();
    let _ = heartbeat.receive().unwrap();
    node.wait(std::time::Duration::ZERO).unwrap();
    let after = caught_signals();
    assert_eq!(before & (SIGINT_BIT | SIGTERM_BIT), 0);
    assert_eq!(after & (SIGINT_BIT | SIGTERM_BIT), 0, "SigCgt {after:016x}");
}

/// Rough wall-clock cost of the calls (run with `--release --ignored --nocapture`). Not an RT
/// measurement (no SCHED_FIFO, no isolation): only orders of magnitude.
#[test]
#[ignore = "a probe for a person, not a check: rough wall-clock costs, asserts nothing (timings belong in bench/: exo-bench ipc)"]
fn latency_probe() {
    use std::time::Instant;
    let domain = Domain::isolated("latency_probe");
    let ns = domain.ns().clone();
    let node = bus::create_node("probe", &domain).unwrap();
    let subscriber = bus::open_state_subscriber(&node, &ns, 64).unwrap();
    let publisher = bus::open_state_publisher(&node, &ns).unwrap();
    let sample = StateSample::new();
    for _ in 0..1000 {
        publisher.send_copy(sample).unwrap();
        while subscriber.receive().unwrap().is_some() {}
    }
    let mut worst = 0u128;
    let start = Instant::now();
    for _ in 0..10_000 {
        let t = Instant::now();
        publisher.send_copy(sample).unwrap();
        worst = worst.max(t.elapsed().as_nanos());
        let _ = subscriber.receive().unwrap();
    }
    let total = start.elapsed().as_nanos() / 10_000;
    println!("send_copy + receive: mean {total} ns/iteration, worst send_copy {worst} ns");
    for round in 0..3 {
        let late = bus::open_state_subscriber(&node, &ns, 4096).unwrap();
        let t = Instant::now();
        publisher.send_copy(sample).unwrap();
        let connect = t.elapsed().as_nanos();
        drop(late);
        let t = Instant::now();
        publisher.send_copy(sample).unwrap();
        let disconnect = t.elapsed().as_nanos();
        println!("round {round}: send_copy connecting a subscriber {connect} ns, after it left {disconnect} ns");
    }
}
