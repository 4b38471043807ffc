//! What the tests of a whole `exod run` process share: a config in its own domain (runtime
//! directory and prefix) and state directory, the child, the state stream, the command round
//! trip over exod's command socket (the one place that knows the command transport), and a
//! supervisor heartbeat under the test's control.
#![allow(dead_code)] // each test file uses its part

use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::control::{FromExod, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind, CommandReply, ReasonCode, StateSample, SupervisorHeartbeat};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::PathBuf;
use std::process::{Child, Command as Process, Stdio};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A test's own exod: its config file, domain and state directory.
pub struct Setup {
    /// The config file.
    pub config: PathBuf,
    /// Its runtime directory and prefix.
    pub domain: Domain,
    /// Its prefix.
    pub ns: Namespace,
    /// Its `paths.state_dir`.
    pub state_dir: PathBuf,
}

/// The overrun limit of tests about something else. A stall counts every period it lasts, so on
/// a loaded test machine (parallel tests, builds, a VM's stolen time) ten missed periods in a
/// row happen without real-time guarantees, and the consecutive-overrun stop would latch a fault
/// in the middle of a test of commands or heartbeats. The stop itself is tested on its own, with
/// the limit put back (`overrun_stop_at` in run.rs).
pub const LOAD_TOLERANT_OVERRUN_LIMIT: &str = "overrun_limit = 1000000";

/// The name of this process's primary group: the tests' commands hold the operator and
/// engineer roles through it.
pub fn my_group() -> String {
    nix::unistd::Group::from_gid(nix::unistd::getgid()).unwrap().expect("the test user's group").name
}

/// The shipped config in its own domain (runtime directory and prefix) and state directory,
/// the operator and engineer roles granted to this process's group, the overrun stop out of the
/// way (a loaded test machine misses periods; the stop has its own tests), then `edit`.
pub fn setup(label: &str, edit: impl Fn(String) -> String) -> Setup {
    let domain = Domain::isolated(label);
    let dir = std::env::temp_dir().join(format!("exod-test-{}-{label}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let state_dir = dir.join("state");
    let g = my_group();
    let paths = format!(
        "[paths]\nruntime_dir = {:?}\nstate_dir = {:?}\n",
        domain.runtime_dir().display().to_string(),
        state_dir.display().to_string()
    );
    let text = exo_daemon::config::DEFAULT_CONFIG;
    for shipped in ["prefix = \"exo\"", "overrun_limit = 10", "[paths]\n", "operator = [", "engineer = ["] {
        assert!(text.contains(shipped), "the shipped config has {shipped:?}");
    }
    let text = text
        .replace("prefix = \"exo\"", &format!("prefix = \"{}\"", domain.ns().prefix()))
        .replace("overrun_limit = 10", LOAD_TOLERANT_OVERRUN_LIMIT)
        .replace("operator = [\"exo-operator\"]", &format!("operator = [\"{g}\"]"))
        .replace("engineer = [\"exo-engineer\"]", &format!("engineer = [\"{g}\"]"))
        .replace("[paths]\n", &paths);
    let config = dir.join("exod.toml");
    std::fs::write(&config, edit(text)).unwrap();
    Setup { config, ns: domain.ns().clone(), domain, state_dir }
}

/// The supervisor's timeout in the tests: a loaded 2-core machine stalls the test's 10 ms beat
/// past the shipped 0.2 s now and then, which must not look like a dead supervisor.
pub const SUPERVISOR_TIMEOUT_S: f64 = 1.0;

/// The supervisor required (with [`SUPERVISOR_TIMEOUT_S`]), nothing started at start-up: the
/// simulated knee as a CAN rig would be driven.
pub fn supervised(text: String) -> String {
    let shipped = "supervisor_timeout_s = 0.2";
    assert!(text.contains(shipped), "the shipped config sets {shipped}");
    text.replace("require_supervisor = false", "require_supervisor = true")
        .replace("auto_start = true", "auto_start = false")
        .replace(shipped, &format!("supervisor_timeout_s = {SUPERVISOR_TIMEOUT_S}"))
}

/// CLOCK_MONOTONIC now, ns: exod's clock.
pub fn now_ns() -> u64 {
    exo_daemon::rt::os::now_ns()
}

/// Whether the test runs as root (real-time scheduling available).
pub fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

/// `exod run ARGS --config CFG`, stdout and stderr piped, no core dump (tests kill it with
/// SIGABRT as the watchdog would).
pub fn exod_run(args: &[&str], cfg: &PathBuf) -> Process {
    use std::os::unix::process::CommandExt;
    let mut p = Process::new(env!("CARGO_BIN_EXE_exod"));
    p.arg("run").args(args).arg("--config").arg(cfg).stdout(Stdio::piped()).stderr(Stdio::piped());
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        p.pre_exec(|| {
            nix::sys::resource::setrlimit(nix::sys::resource::Resource::RLIMIT_CORE, 0, 0).map_err(std::io::Error::from)
        });
    }
    if !is_root() {
        p.arg("--no-rt");
    }
    p
}

/// An exod child, killed if the test fails before it ends it.
pub struct Running(Option<Child>);

impl Running {
    /// Spawns `p`.
    pub fn spawn(mut p: Process) -> Running {
        Running(Some(p.spawn().expect("exod starts")))
    }

    /// The process id.
    pub fn pid(&self) -> i32 {
        self.0.as_ref().map_or(0, |c| c.id() as i32)
    }

    /// Sends `sig`.
    pub fn signal(&self, sig: Signal) {
        kill(Pid::from_raw(self.pid()), sig).expect("signal exod");
    }

    /// Waits for the exit; returns the status code (None if killed by a signal) and stderr,
    /// read to the end.
    pub fn finish(mut self) -> (Option<i32>, String) {
        let out = self.0.take().unwrap().wait_with_output().unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Opens exod's state stream, waiting for the service to appear.
pub fn open_state(node: &bus::BusNode, ns: &Namespace) -> bus::StateSubscriber {
    let start = Instant::now();
    loop {
        match bus::open_state_subscriber(node, ns, 4096) {
            Ok(s) => return s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("exod's state service never appeared: {e}"),
        }
    }
}

/// Receives until `done` holds for a sample (returned) or `timeout` passes (None).
pub fn sample_where(
    sub: &bus::StateSubscriber,
    timeout: Duration,
    done: impl Fn(&StateSample) -> bool,
) -> Option<StateSample> {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        while let Some(s) = sub.receive().unwrap() {
            if done(&s) {
                return Some(*s);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

/// The workspace's binary `name` (exoctl, exo-logger) beside this test's: `cargo test
/// --workspace` builds it; alone, `cargo build --profile ci -p PACKAGE` first. A missing binary
/// fails the test, it never skips it.
pub fn workspace_bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().and_then(|deps| deps.parent()).unwrap().join(name);
    assert!(
        bin.is_file(),
        "{} is not built: `cargo test --workspace` builds it, or `cargo build --profile ci -p {name}`",
        bin.display()
    );
    bin
}

/// `exoctl` talking to the exod of `domain` with `args`: the workspace's binary
/// ([`workspace_bin`]).
pub fn exoctl(domain: &Domain, args: &[&str]) -> std::process::Output {
    Process::new(workspace_bin("exoctl"))
        .args(["--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .args(args)
        .output()
        .expect("exoctl runs")
}

/// A connection to exod's command socket, once exod listens.
pub fn connect(domain: &Domain) -> Socket {
    let start = Instant::now();
    loop {
        match Socket::connect(&domain.socket_path()) {
            Ok(s) => return s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("exod's command socket never appeared: {e}"),
        }
    }
}

/// Sends `cmd` (stamped now unless the caller stamped it) on exod's command socket and waits
/// for its reply (other packets skipped): the one place a test sends commands.
pub fn send(client: &Socket, cmd: Command) -> CommandReply {
    let cmd = if cmd.issued_ns == 0 { cmd.with_issued_ns(now_ns()) } else { cmd };
    assert!(client.send(&cmd).expect("send command"), "exod's queue is full");
    let mut buf = [0u8; MAX_PACKET];
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        match client.recv(&mut buf).expect("receive reply") {
            Received::Packet(n) => match FromExod::decode(&buf[..n]) {
                Some(FromExod::Reply(r)) if r.request_id == cmd.request_id => return r,
                _ => {}
            },
            Received::Nothing => {
                let _ = client.wait_readable(Duration::from_millis(10));
            }
            Received::Closed => panic!("exod closed the connection"),
        }
    }
    panic!("no reply to {:?} within 5 s", cmd.kind());
}

/// Sends `kind` from "exod-test" with request id `id` and waits for the reply.
pub fn wait_reply(client: &Socket, kind: CommandKind, id: u64) -> CommandReply {
    send(client, Command::new(kind).with_origin("exod-test").with_request_id(id))
}

/// `kind` is accepted.
pub fn accepted(client: &Socket, kind: CommandKind, id: u64) {
    let r = wait_reply(client, kind, id);
    assert!(r.is_accepted(), "{kind}: {} ({:?})", r.reason_text(), r.reason_code());
}

/// `kind` is refused with `reason`; returns exod's text.
pub fn refused(client: &Socket, kind: CommandKind, id: u64, reason: ReasonCode) -> String {
    let r = wait_reply(client, kind, id);
    assert!(!r.is_accepted(), "{kind} accepted, expected {reason}");
    assert_eq!(r.reason_code(), Ok(reason), "{kind}: {}", r.reason_text());
    r.reason_text().to_string()
}

/// What the test's supervisor heartbeat says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Beat {
    /// Nothing is published.
    Silent = 0,
    /// Healthy, stamped now, with exod's latest sequence.
    Fresh,
    /// Healthy, but stamped five timeouts ago.
    OldStamp,
    /// Healthy, stamped five timeouts in exod's future.
    FutureStamp,
    /// Healthy, stamped now, but having seen no exod state since its first sample.
    OldSequence,
    /// Healthy, stamped now, with a sequence exod has not reached.
    AheadSequence,
    /// Stamped now, up to date, but unhealthy.
    Unhealthy,
}

/// A supervisor heartbeat at 100 Hz, as exo-supervisor sends it, whose content the test sets.
pub struct Beater {
    mode: Arc<AtomicU8>,
    stop: Arc<AtomicU8>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Beater {
    /// Starts silent.
    pub fn start(domain: &Domain) -> Beater {
        let (mode, stop) = (Arc::new(AtomicU8::new(Beat::Silent as u8)), Arc::new(AtomicU8::new(0)));
        let thread = {
            let (mode, stop, domain) = (mode.clone(), stop.clone(), domain.clone());
            std::thread::spawn(move || {
                // iceoryx2 ports live in the thread that uses them.
                let node = bus::create_node("exod-test-beater", &domain).unwrap();
                let states = open_state(&node, domain.ns());
                let publisher = bus::open_heartbeat_publisher(&node, domain.ns()).unwrap();
                let mut hb = SupervisorHeartbeat::new();
                let (mut first, mut latest) = (None, 0u64);
                while stop.load(Ordering::Relaxed) == 0 {
                    while let Some(s) = states.receive().unwrap() {
                        first.get_or_insert(s.sequence);
                        latest = s.sequence;
                    }
                    let now = now_ns();
                    let second = (5.0 * SUPERVISOR_TIMEOUT_S * 1e9) as u64;
                    let (stamp, seen, healthy) = match mode.load(Ordering::Relaxed) {
                        x if x == Beat::Fresh as u8 => (now, latest, true),
                        x if x == Beat::OldStamp as u8 => (now - second, latest, true),
                        x if x == Beat::FutureStamp as u8 => (now + second, latest, true),
                        x if x == Beat::OldSequence as u8 => (now, first.unwrap_or(0), true),
                        x if x == Beat::AheadSequence as u8 => (now, latest + 1_000_000, true),
                        x if x == Beat::Unhealthy as u8 => (now, latest, false),
                        _ => {
                            std::thread::sleep(Duration::from_millis(10));
                            continue;
                        }
                    };
                    hb.sequence += 1;
                    hb.monotonic_ns = stamp;
                    hb.last_seen_exod_sequence = seen;
                    hb.set_healthy(healthy);
                    let _ = publisher.send_copy(hb);
                    std::thread::sleep(Duration::from_millis(10));
                }
            })
        };
        Beater { mode, stop, thread: Some(thread) }
    }

    /// From now on the heartbeat says this.
    pub fn set(&self, beat: Beat) {
        self.mode.store(beat as u8, Ordering::Relaxed);
    }
}

impl Drop for Beater {
    fn drop(&mut self) {
        self.stop.store(1, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
