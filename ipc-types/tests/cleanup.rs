//! A SIGKILLed exod leaves its iceoryx2 resources behind; `bus::cleanup_dead_nodes` removes
//! them, and with one publisher slot per stream the next exod gets the slot. The "daemon" is
//! this test binary re-executed as a child process, in a domain (runtime directory) of this
//! test's own, so no other process (another test, a live daemon) sees — or cleans up — these
//! nodes.

use std::io::{BufRead, BufReader};
use std::process::{Command as Process, Stdio};
use std::time::Duration;

use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::*;
use iceoryx2::prelude::PortFactory;

const CHILD_ENV: &str = "EXO_IPC_CLEANUP_CHILD_DIR";
const READY: &str = "EXO_CLEANUP_CHILD_READY";

/// The per-domain global management segment. iceoryx2 keeps it on purpose (it is "persistent"
/// storage shared by all nodes of the domain), so it is not a leak.
const GLOBAL_MGMT_SUFFIX: &str = ".global_mgmt";

/// Every file under the domain's iceoryx2 root, except the global management segment.
fn iceoryx2_files(domain: &Domain) -> Vec<String> {
    let mut files = Vec::new();
    let mut dirs = vec![domain.iceoryx2_root()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                dirs.push(e.path());
            } else {
                files.push(e.path().display().to_string());
            }
        }
    }
    files.retain(|f| !f.ends_with(GLOBAL_MGMT_SUFFIX));
    files.sort();
    files
}

/// Kills (SIGKILL) and reaps the child if the test fails before doing so itself.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Not a test of its own (ignored: libtest lists it as skipped, never as passed): the child
/// that [`sigkilled_daemon_is_cleaned_up`] starts (this test binary again, `--ignored --exact
/// cleanup_child_entry`, [`CHILD_ENV`] set). It behaves like exod (node, publishers, heartbeat
/// subscriber), then waits to be killed.
#[test]
#[ignore = "the SIGKILLed child of sigkilled_daemon_is_cleaned_up, started by it"]
fn cleanup_child_entry() {
    let dir =
        std::env::var(CHILD_ENV).expect("run by sigkilled_daemon_is_cleaned_up, which sets EXO_IPC_CLEANUP_CHILD_DIR");
    let domain = Domain::new(dir, Namespace::new("exo").unwrap()).unwrap();
    let ns = domain.ns();
    let node = bus::create_node("exod", &domain).unwrap();
    let state = bus::open_state_publisher(&node, ns).unwrap();
    let events = bus::open_events_publisher(&node, ns).unwrap();
    let heartbeat = bus::open_heartbeat_subscriber(&node, ns).unwrap();
    state.send_copy(StateSample::new()).unwrap();
    events.send_copy(Event::new(EventKind::DaemonStarted)).unwrap();
    let _ = heartbeat.receive().unwrap();
    println!("{READY}");
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

#[test]
fn sigkilled_daemon_is_cleaned_up() {
    let test_domain = Domain::isolated("cleanup");
    let domain = Domain::new(test_domain.runtime_dir(), Namespace::new("exo").unwrap()).unwrap();
    let config = domain.iceoryx2_config();
    assert!(iceoryx2_files(&domain).is_empty());

    let mut child = KillOnDrop(
        Process::new(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "cleanup_child_entry", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, domain.runtime_dir())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let stdout = child.0.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        // libtest prints "test cleanup_child_entry ... " on the same line before our output.
        let ready = BufReader::new(stdout).lines().map_while(Result::ok).any(|line| line.contains(READY));
        let _ = tx.send(ready);
    });
    let ready = rx.recv_timeout(Duration::from_secs(60)).unwrap_or(false);
    assert!(ready, "child did not start");

    let while_alive = iceoryx2_files(&domain);
    assert!(!while_alive.is_empty(), "the child created iceoryx2 resources");
    let report = bus::cleanup_dead_nodes(&domain).unwrap();
    assert_eq!(report.alive, 1, "{report:?}");
    assert_eq!(report.cleaned, 0, "a live node is never cleaned up: {report:?}");

    child.0.kill().unwrap(); // SIGKILL: no destructor runs in the child
    child.0.wait().unwrap();
    let stale = iceoryx2_files(&domain);
    assert_eq!(stale, while_alive, "SIGKILL leaves every resource behind");

    // An observer that does not clean up on its own sees the stale publisher registration.
    let mut passive = config.clone();
    passive.global.node.cleanup_dead_nodes_on_creation = false;
    passive.global.node.cleanup_dead_nodes_on_destruction = false;
    passive.global.service.cleanup_dead_nodes_on_open = false;
    {
        let observer = bus::create_node_with_config("observer", &passive).unwrap();
        let service = observer
            .service_builder(&Namespace::new("exo").unwrap().service_name(STATE_SUFFIX).unwrap())
            .publish_subscribe::<StateSample>()
            .open()
            .unwrap();
        assert_eq!(service.dynamic_config().number_of_publishers(), 1, "stale publisher");
        // ... which holds the one publisher slot: without the cleanup no exod could publish.
        let err = bus::open_state_publisher(&observer, domain.ns()).unwrap_err();
        assert!(matches!(err, bus::BusError::Port { .. }), "{err}");
    }

    let report = bus::cleanup_dead_nodes(&domain).unwrap();
    println!("cleanup report: {report:?}");
    assert_eq!(report.cleaned, 1, "{report:?}");
    assert_eq!(report.failed, 0, "{report:?}");
    assert_eq!(report.alive, 0, "{report:?}");
    let left = iceoryx2_files(&domain);
    assert!(left.is_empty(), "stale resources left behind: {left:?}");

    // A second run finds nothing to do.
    assert_eq!(bus::cleanup_dead_nodes(&domain).unwrap(), bus::CleanupReport::default());

    // A restarted daemon gets the one publisher slot of each stream again.
    let node = bus::create_node("exod", &domain).unwrap();
    let ns = domain.ns();
    let state = bus::open_state_publisher(&node, ns).unwrap();
    let _events = bus::open_events_publisher(&node, ns).unwrap();
    let sub = bus::open_state_subscriber(&node, ns, 8).unwrap();
    assert_eq!(state.send_copy(StateSample::new()).unwrap(), 1);
    assert!(sub.receive().unwrap().is_some());
}
