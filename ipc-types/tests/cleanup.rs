//! A SIGKILLed exod leaves its iceoryx2 resources behind; `bus::cleanup_dead_nodes` removes
//! them. The "daemon" is this test binary re-executed as a child process. Parent and child use
//! their own iceoryx2 file prefix, so no other process (another test, a live daemon) sees — or
//! cleans up — these nodes.

use std::io::{BufRead, BufReader};
use std::process::{Command as Process, Stdio};
use std::time::Duration;

use exo_ipc_types::bus::{self, Config, Namespace};
use exo_ipc_types::*;
use iceoryx2::prelude::{FileName, PortFactory, SemanticString};

const CHILD_ENV: &str = "EXO_IPC_CLEANUP_CHILD_PREFIX";
const READY: &str = "EXO_CLEANUP_CHILD_READY";

/// An isolated iceoryx2 config: every file (shared memory under /dev/shm, node and service
/// files under /tmp/iceoryx2) gets `prefix` instead of `iox2_`.
fn isolated_config(prefix: &str) -> Config {
    let mut config = Config::global_config().clone();
    config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
    config
}

/// Files whose name starts with `prefix` in `dir` and its subdirectories.
fn files_with_prefix(dir: &std::path::Path, prefix: &str, out: &mut Vec<String>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            files_with_prefix(&path, prefix, out);
        } else if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path.display().to_string());
        }
    }
}

/// The per-domain (per-prefix) global management segment. iceoryx2 keeps it on purpose (it is
/// "persistent" storage shared by all nodes of the domain), so it is not a leak.
const GLOBAL_MGMT_SUFFIX: &str = ".global_mgmt";

/// Shared memory (/dev/shm) and node/service files (/tmp/iceoryx2) of this test's prefix,
/// except the persistent global management segment.
fn iceoryx2_files(prefix: &str) -> Vec<String> {
    let mut files = Vec::new();
    files_with_prefix("/dev/shm".as_ref(), prefix, &mut files);
    files_with_prefix("/tmp/iceoryx2".as_ref(), prefix, &mut files);
    files.retain(|f| !f.ends_with(GLOBAL_MGMT_SUFFIX));
    files.sort();
    files
}

/// Removes this test's own global management segment at the end (no node of the prefix is
/// alive any more by then), so repeated test runs do not accumulate files in /dev/shm.
struct RemoveGlobalMgmt<'a>(&'a str);

impl Drop for RemoveGlobalMgmt<'_> {
    fn drop(&mut self) {
        let mut files = Vec::new();
        files_with_prefix("/dev/shm".as_ref(), self.0, &mut files);
        for f in files.iter().filter(|f| f.ends_with(GLOBAL_MGMT_SUFFIX)) {
            let _ = std::fs::remove_file(f);
        }
    }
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
/// cleanup_child_entry`, [`CHILD_ENV`] set). It behaves like exod (node, publishers, server),
/// then waits to be killed.
#[test]
#[ignore = "the SIGKILLed child of sigkilled_daemon_is_cleaned_up, started by it"]
fn cleanup_child_entry() {
    let prefix = std::env::var(CHILD_ENV)
        .expect("run by sigkilled_daemon_is_cleaned_up, which sets EXO_IPC_CLEANUP_CHILD_PREFIX");
    let config = isolated_config(&prefix);
    let ns = Namespace::new("exo").unwrap();
    let node = bus::create_node_with_config("exod", &config).unwrap();
    let state = bus::open_state_publisher(&node, &ns).unwrap();
    let events = bus::open_events_publisher(&node, &ns).unwrap();
    let server = bus::open_command_server(&node, &ns).unwrap();
    let heartbeat = bus::open_heartbeat_subscriber(&node, &ns).unwrap();
    state.send_copy(StateSample::new()).unwrap();
    events.send_copy(Event::new(EventKind::DaemonStarted)).unwrap();
    let _ = server.receive().unwrap();
    let _ = heartbeat.receive().unwrap();
    println!("{READY}");
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

#[test]
fn sigkilled_daemon_is_cleaned_up() {
    let prefix = format!("exot{}_", std::process::id());
    let _housekeeping = RemoveGlobalMgmt(&prefix);
    let config = isolated_config(&prefix);
    assert!(iceoryx2_files(&prefix).is_empty());

    let mut child = KillOnDrop(
        Process::new(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "cleanup_child_entry", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &prefix)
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

    let while_alive = iceoryx2_files(&prefix);
    assert!(!while_alive.is_empty(), "the child created iceoryx2 resources");
    let report = bus::cleanup_dead_nodes(&config).unwrap();
    assert_eq!(report.alive, 1, "{report:?}");
    assert_eq!(report.cleaned, 0, "a live node is never cleaned up: {report:?}");

    child.0.kill().unwrap(); // SIGKILL: no destructor runs in the child
    child.0.wait().unwrap();
    let stale = iceoryx2_files(&prefix);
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
    }

    let report = bus::cleanup_dead_nodes(&config).unwrap();
    println!("cleanup report: {report:?}");
    assert_eq!(report.cleaned, 1, "{report:?}");
    assert_eq!(report.failed, 0, "{report:?}");
    assert_eq!(report.alive, 0, "{report:?}");
    let left = iceoryx2_files(&prefix);
    assert!(left.is_empty(), "stale resources left behind: {left:?}");

    // A second run finds nothing to do.
    assert_eq!(bus::cleanup_dead_nodes(&config).unwrap(), bus::CleanupReport::default());

    // A restarted daemon can open everything again, with no stale port in the way.
    let node = bus::create_node_with_config("exod", &config).unwrap();
    let ns = Namespace::new("exo").unwrap();
    let state = bus::open_state_publisher(&node, &ns).unwrap();
    let _server = bus::open_command_server(&node, &ns).unwrap();
    let sub = bus::open_state_subscriber(&node, &ns, 8).unwrap();
    assert_eq!(state.send_copy(StateSample::new()).unwrap(), 1);
    assert!(sub.receive().unwrap().is_some());
}
