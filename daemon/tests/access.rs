//! Who may move the knee (issue 13, items 1-4), with exod as a process:
//!
//! 1. one master: a second exod on the same prefix or CAN interface refuses with status 75; a
//!    SIGKILLed exod blocks neither the lock nor the one publisher slot of a restart;
//! 2. roles from the kernel: what a user may do follows its groups as `SO_PEERCRED` /
//!    `SO_PEERGROUPS` report them, and every event records the sender's uid and role;
//! 3. no other user can stall exo through shared memory: the truncation of the iceoryx2
//!    management segment and a full `/dev/shm` change nothing; a runtime file system too small
//!    is a clear error at start;
//! 4. clients of the wrong user work (root's exoctl) or refuse up front (root's exo-logger), and
//!    misbehaving clients cost the state stream nothing (gap probe).
//!
//! Items 2-4 switch users with `setpriv` and need root (tests/run-all.sh runs as root, as CI
//! does): without root, or without what they need (the groups, a build tree other users may
//! execute, `unshare -m`), they fail with the reason, never pass unchecked. The other users
//! are uids no account uses (the kernel needs no passwd entry for them), so the test leaves
//! nothing behind in /etc/passwd; the roles' groups are standard Debian groups (`users`,
//! `audio`, `video`, `games`), named in the test's `[roles]`.
//!
//! Needs exoctl and exo-logger next to exod (`cargo test --workspace` builds them).

use exo_ipc_types::bus;
use exo_ipc_types::control::{FromExod, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::{Domain, Holder};
use exo_ipc_types::{Command, CommandKind, CommandReply, DaemonMode, Event, EventKind, Role, StateSample};
use std::io::{BufRead, BufReader};
use std::os::fd::AsRawFd;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Output, Stdio};
use std::time::{Duration, Instant};

/// Guard against a hang, not a performance assertion.
const GENEROUS: Duration = Duration::from_secs(60);
/// exod's exit status when another exod holds a lock.
const EXIT_ALREADY_RUNNING: i32 = 75;

fn sibling(name: &str) -> PathBuf {
    let exod = Path::new(env!("CARGO_BIN_EXE_exod"));
    let path = exod.with_file_name(name);
    assert!(path.exists(), "{} is not built: cargo test --workspace builds it", path.display());
    path
}

fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

fn gid_of(name: &str) -> Option<u32> {
    nix::unistd::Group::from_name(name).ok().flatten().map(|g| g.gid.as_raw())
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The users and groups of the root tests.
#[derive(Clone, Copy)]
struct Ids {
    /// exod's own user (the `exo` of a rig); its primary group is `users`, the read group.
    service: u32,
    reader: u32,
    operator: u32,
    engineer: u32,
    supervisor: u32,
    /// In no group of exod's.
    stranger: u32,
    /// The local attacker of item 3 (in no group of exod's).
    intruder: u32,
    users: u32,
    audio: u32,
    video: u32,
    games: u32,
}

/// The users and groups of a root test, after checking that it can run here: it fails (with
/// the reason) rather than pass without having checked anything.
fn root_test_ids(what: &str) -> Ids {
    assert!(
        is_root(),
        "{what} needs root (it switches users with setpriv): run as root, as tests/run-all.sh and CI do"
    );
    let ids = ids().unwrap_or_else(|| panic!("{what} needs the groups users, audio, video and games (Debian's)"));
    assert!(tree_usable_by(&ids), "{what}: the build tree is not executable by other users (chmod o+rx up to target/)");
    ids
}

fn ids() -> Option<Ids> {
    let base = 61_000 + (std::process::id() % 400) * 10;
    let (users, audio, video, games) = (gid_of("users")?, gid_of("audio")?, gid_of("video")?, gid_of("games")?);
    Some(Ids {
        service: base,
        reader: base + 1,
        operator: base + 2,
        engineer: base + 3,
        supervisor: base + 4,
        stranger: base + 5,
        intruder: base + 6,
        users,
        audio,
        video,
        games,
    })
}

/// `program` run as `uid` with primary group `gid` and supplementary `groups`.
fn as_user(uid: u32, gid: u32, groups: &[u32], program: &Path) -> Process {
    let mut p = Process::new("setpriv");
    p.arg(format!("--reuid={uid}")).arg(format!("--regid={gid}"));
    if groups.is_empty() {
        p.arg("--clear-groups");
    } else {
        let list: Vec<String> = groups.iter().map(u32::to_string).collect();
        p.arg(format!("--groups={}", list.join(",")));
    }
    p.arg(program);
    p
}

/// The shipped config in `domain`, with the load-tolerant overrun limit and `roles` as the
/// `[roles]` table (default: the shipped one).
fn write_config(domain: &Domain, label: &str, roles: Option<&str>, edit: impl Fn(String) -> String) -> PathBuf {
    let mut text = exo_daemon::config::DEFAULT_CONFIG
        .replace("prefix = \"exo\"", &format!("prefix = \"{}\"", domain.ns().prefix()))
        .replace("overrun_limit = 10", "overrun_limit = 1000000");
    if let Some(r) = roles {
        let start = text.find("[roles]").unwrap();
        let end = start + text[start..].find("\n[").map_or(text.len() - start, |i| i + 1);
        text.replace_range(start..end, &format!("[roles]\n{r}\n"));
    }
    // The run marker in the runtime directory: whichever user runs exod there owns it.
    let paths = format!(
        "[paths]\nruntime_dir = {:?}\nstate_dir = {:?}\n",
        domain.runtime_dir().display().to_string(),
        domain.runtime_dir().join("state").display().to_string()
    );
    assert!(text.contains("[paths]\n"), "the shipped config has [paths]");
    text = text.replace("[paths]\n", &paths);
    let dir = std::env::temp_dir().join(format!("exod-access-{}-{label}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = dir.join("exod.toml");
    std::fs::write(&path, edit(text)).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
    path
}

/// A CAN rig on vcan7 (the interface need not exist: the lock is taken before the bus is).
const CAN_RIG: &str = "\n[rig.can]\ninterface = \"vcan7\"\nmaster_node_id = 127\nmaster_heartbeat_period_s = 0.05\n\
node_heartbeat_period_s = 0.05\nheartbeat_timeout_s = 0.3\ndrive_heartbeat_consumer_timeout_s = 0.3\n\
sync_deadline_fraction = 0.8\nmissing_pdo_limit = 3\nsdo_timeout_s = 0.5\nsdo_retries = 2\nboot_timeout_s = 5.0\n\
fault_reset_timeout_s = 0.3\nnmt_reset = \"communication\"\n[[rig.can.joint]]\ndrive_node = 1\nencoder_node = 2\n\
motor_increments_per_rev = 4096\ngear_ratio = 30.0\npulley_ratio = 1.0\nrated_torque_mnm = 250\n\
encoder_counts_per_rev = 131072\nencoder_zero_offset = 1000\n";

/// The roles of the root tests: read users, operator audio, engineer video, supervisor games.
const TEST_ROLES: &str = "read = [\"users\"]\noperator = [\"audio\"]\nengineer = [\"video\"]\nsupervisor = [\"games\"]";

/// A child killed and reaped when the test ends, however it ends.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Running {
    fn term(mut self) -> std::process::ExitStatus {
        let pid = nix::unistd::Pid::from_raw(self.0.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        self.0.wait().unwrap()
    }
}

fn exod_process(cfg: &Path) -> Process {
    let mut p = Process::new(env!("CARGO_BIN_EXE_exod"));
    p.args(["run", "--no-rt", "--config"]).arg(cfg);
    p
}

fn spawn(mut p: Process) -> Running {
    Running(p.stdout(Stdio::null()).stderr(Stdio::inherit()).spawn().expect("start"))
}

/// A connection to exod's command socket once exod listens (as this process's user).
fn connect(domain: &Domain) -> Socket {
    let start = Instant::now();
    loop {
        match Socket::connect(&domain.socket_path()) {
            Ok(s) => return s,
            Err(_) if start.elapsed() < GENEROUS => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("exod's command socket never appeared: {e}"),
        }
    }
}

/// What a watching connection received.
struct Watcher {
    socket: Socket,
    states: Vec<StateSample>,
    events: Vec<Event>,
}

impl Watcher {
    fn new(domain: &Domain) -> Watcher {
        let socket = connect(domain);
        let watch = Command::new(CommandKind::Watch).with_request_id(1).with_issued_ns(exo_daemon::rt::os::now_ns());
        assert!(socket.send(&watch).unwrap());
        let mut w = Watcher { socket, states: Vec::new(), events: Vec::new() };
        assert!(w.until(|w| !w.states.is_empty()), "no state watched");
        w
    }

    fn drain(&mut self) {
        let mut buf = [0u8; MAX_PACKET];
        while let Ok(Received::Packet(n)) = self.socket.recv(&mut buf) {
            match FromExod::decode(&buf[..n]) {
                Some(FromExod::State(s)) => self.states.push(s),
                Some(FromExod::Event(e)) => self.events.push(e),
                _ => {}
            }
        }
    }

    fn until(&mut self, cond: impl Fn(&Watcher) -> bool) -> bool {
        let start = Instant::now();
        loop {
            self.drain();
            if cond(self) {
                return true;
            }
            if start.elapsed() > GENEROUS {
                return false;
            }
            let _ = self.socket.wait_readable(Duration::from_millis(20));
        }
    }

    fn last(&self) -> StateSample {
        *self.states.last().unwrap()
    }
}

/// The reply to request `id` on `socket` (a plain connection, not watching).
fn reply_to(socket: &Socket, id: u64) -> CommandReply {
    let mut buf = [0u8; MAX_PACKET];
    let start = Instant::now();
    loop {
        match socket.recv(&mut buf).unwrap() {
            Received::Packet(n) => {
                if let Some(FromExod::Reply(r)) = FromExod::decode(&buf[..n]) {
                    if r.request_id == id {
                        return r;
                    }
                }
            }
            Received::Nothing => {
                assert!(start.elapsed() < GENEROUS, "no reply to request {id}");
                let _ = socket.wait_readable(Duration::from_millis(20));
            }
            Received::Closed => panic!("exod closed the connection"),
        }
    }
}

fn exoctl(domain: &Domain, user: Option<(u32, u32, &[u32])>, args: &[&str]) -> Output {
    let bin = sibling("exoctl");
    let mut p = match user {
        Some((uid, gid, groups)) => as_user(uid, gid, groups, &bin),
        None => Process::new(&bin),
    };
    p.args(["--prefix", domain.ns().prefix(), "--timeout", "20s"]).arg("--runtime-dir").arg(domain.runtime_dir());
    p.args(args).output().expect("run exoctl")
}

// ------------------------------------------------------------------------------------------
// 1. One master

/// A second exod on the same prefix refuses to start (exit 75, naming the holder) and the first
/// one runs on untouched; so does one whose CAN interface's lock is held, before it touches the
/// bus; with exod up, a second state or events publisher (a forger) is refused.
#[test]
fn a_second_exod_on_the_same_prefix_or_can_interface_refuses_with_status_75() {
    let domain = Domain::isolated("second");
    let cfg = write_config(&domain, "second", None, |t| t);
    let first = spawn(exod_process(&cfg));
    let mut w = Watcher::new(&domain);
    let holder = domain.holder().unwrap().expect("exod holds the prefix lock");
    assert_eq!(holder.pid, first.0.id());

    let out = exod_process(&cfg).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(EXIT_ALREADY_RUNNING), "{err}");
    assert!(err.contains("already driven by another exod") && err.contains(&format!("pid {}", holder.pid)), "{err}");
    assert!(err.contains(&format!("{:016x}", holder.session)), "{err}");
    let seen = w.last().sequence;
    assert!(w.until(|w| w.last().sequence > seen + 100), "the first exod runs on");
    assert_eq!(w.last().session, holder.session);
    assert_eq!(w.last().fault_bits, 0);

    // A forger in the domain gets no publisher slot beside exod.
    let node = bus::create_node("forger", &domain).unwrap();
    assert!(bus::open_state_publisher(&node, domain.ns()).is_err(), "a second state publisher");
    assert!(bus::open_events_publisher(&node, domain.ns()).is_err(), "a second events publisher");
    drop(node);

    // The CAN interface: its lock is held (as another exod on another prefix would hold it).
    let other =
        Domain::new(domain.runtime_dir(), bus::Namespace::new(format!("{}-can", domain.ns().prefix())).unwrap())
            .unwrap();
    let _can = other.lock_can("vcan7", &Holder::this_process(42)).unwrap();
    let can_cfg = write_config(&other, "second-can", None, |t| {
        assert!(t.contains("require_supervisor = false\n"), "the shipped sim config");
        // A CAN rig always requires the supervisor (a configuration error otherwise, exit 78).
        t.replace("kind = \"sim\"", "kind = \"can\"")
            .replace("auto_start = true", "auto_start = false")
            .replace("require_supervisor = false\n", "")
            + CAN_RIG
    });
    let out = exod_process(&can_cfg).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(EXIT_ALREADY_RUNNING), "{err}");
    assert!(err.contains("CAN interface vcan7") && err.contains("session 000000000000002a"), "{err}");
    assert!(first.term().success());
}

/// SIGKILL leaves neither a lock nor a publisher slot behind: the next exod takes both (a new
/// session), publishes, and answers.
#[test]
fn a_sigkilled_exod_leaves_no_lock_or_slot_behind() {
    let domain = Domain::isolated("sigkill");
    let cfg = write_config(&domain, "sigkill", None, |t| t);
    let mut first = spawn(exod_process(&cfg));
    let w = Watcher::new(&domain);
    let old = w.last().session;
    first.0.kill().unwrap();
    first.0.wait().unwrap();
    drop(w);
    let second = spawn(exod_process(&cfg));
    let mut w = Watcher::new(&domain);
    assert!(w.until(|w| w.last().session != old && w.last().sequence > 100), "the new exod publishes");
    let holder = domain.holder().unwrap().expect("the lock is the new exod's");
    assert_eq!((holder.pid, holder.session), (second.0.id(), w.last().session));
    let node = bus::create_node("probe", &domain).unwrap();
    let sub = bus::open_state_subscriber(&node, domain.ns(), 16).unwrap();
    let start = Instant::now();
    let s = loop {
        if let Some(s) = sub.receive().unwrap() {
            break *s;
        }
        assert!(start.elapsed() < GENEROUS, "no sample on iceoryx2 from the new exod");
        std::thread::sleep(Duration::from_millis(2));
    };
    assert_eq!(s.session, holder.session, "the one publisher slot is the new exod's");
    assert!(second.term().success());
}

// ------------------------------------------------------------------------------------------
// Helpers of the root tests: exod as its own user, in a runtime directory it owns.

/// Gives `dir` to exod's user: owner `service`, group `users` (the read group), 0750.
fn give_to_service(dir: &Path, ids: &Ids) {
    std::os::unix::fs::chown(dir, Some(ids.service), Some(ids.users)).unwrap();
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o750)).unwrap();
}

/// Whether this machine lets root raise RLIMIT_RTPRIO (a container may not).
fn rt_limits_available() -> bool {
    Process::new("prlimit").args(["--rtprio=90", "true"]).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

/// exod run as its own user, with the real-time resource limits exod.service grants
/// (LimitRTPRIO=90, LimitMEMLOCK=infinity) where the machine allows them, else `--no-rt`.
fn exod_as_service(cfg: &Path, ids: &Ids) -> Running {
    let exod = Path::new(env!("CARGO_BIN_EXE_exod"));
    let mut p = if rt_limits_available() {
        let mut p = Process::new("prlimit");
        p.args(["--rtprio=90", "--memlock=unlimited", "setpriv"])
            .arg(format!("--reuid={}", ids.service))
            .arg(format!("--regid={}", ids.users))
            .arg("--clear-groups")
            .arg(exod)
            .args(["run", "--config"]);
        p
    } else {
        let mut p = as_user(ids.service, ids.users, &[], exod);
        p.args(["run", "--no-rt", "--config"]);
        p
    };
    p.arg(cfg);
    spawn(p)
}

/// Whether this build tree can be run by another user (it must be, for these tests).
fn tree_usable_by(ids: &Ids) -> bool {
    as_user(ids.reader, ids.users, &[], Path::new("/bin/sh"))
        .arg("-c")
        .arg(format!("test -x '{}' && test -x '{}'", env!("CARGO_BIN_EXE_exod"), sibling("exoctl").display()))
        .status()
        .is_ok_and(|s| s.success())
}

const PROBE_DIR_ENV: &str = "EXO_ACCESS_PROBE_DIR";
const PROBE_PREFIX_ENV: &str = "EXO_ACCESS_PROBE_PREFIX";
const PROBE_STOP_ENV: &str = "EXO_ACCESS_PROBE_STOP";
/// The probe's buffer: 0.5 s of samples. A bus thread stalled longer than that (a blocking
/// client, main's 1 s iceoryx2 open timeout) shows as a sequence gap; a healthy one never does.
const PROBE_BUFFER: usize = 512;

/// Not a test of its own (ignored: libtest lists it as skipped, never as passed): the
/// state-stream gap probe (this test binary again, `--ignored --exact gap_probe_entry`, run as
/// exod's user with [`PROBE_DIR_ENV`] set): a subscriber with a [`PROBE_BUFFER`] queue counting
/// sequence gaps until the stop file appears.
#[test]
#[ignore = "the gap probe, started by the wrong-user and shared-memory tests"]
fn gap_probe_entry() {
    let dir = std::env::var(PROBE_DIR_ENV).expect("run by Probe::start, which sets EXO_ACCESS_PROBE_DIR");
    let ns = bus::Namespace::new(std::env::var(PROBE_PREFIX_ENV).unwrap()).unwrap();
    let stop = PathBuf::from(std::env::var(PROBE_STOP_ENV).unwrap());
    let domain = Domain::new(dir, ns).unwrap();
    let node = bus::create_node("gap-probe", &domain).unwrap();
    let sub = bus::open_state_subscriber(&node, domain.ns(), PROBE_BUFFER).unwrap();
    let (mut samples, mut gaps, mut lost, mut restarts, mut last) = (0u64, 0u64, 0u64, 0u64, None::<u64>);
    let mut announced = false;
    while !stop.exists() {
        while let Some(s) = sub.receive().unwrap() {
            match last {
                Some(l) if s.sequence == l + 1 => {}
                Some(l) if s.sequence > l => {
                    gaps += 1;
                    lost += s.sequence - l - 1;
                }
                Some(_) => restarts += 1,
                None => {}
            }
            last = Some(s.sequence);
            samples += 1;
        }
        if !announced && samples > 0 {
            println!("probe: ready");
            announced = true;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    println!("probe: samples={samples} gaps={gaps} lost={lost} restarts={restarts}");
}

/// The running gap probe.
struct Probe {
    child: Running,
    lines: std::sync::mpsc::Receiver<String>,
    stop: PathBuf,
}

impl Probe {
    fn start(domain: &Domain, ids: &Ids) -> Probe {
        let stop = std::env::temp_dir().join(format!("exo-access-probe-stop-{}-{}", std::process::id(), ids.service));
        let _ = std::fs::remove_file(&stop);
        // SCHED_FIFO 5, set by root and kept across setpriv: above the test machine's ordinary
        // load, so that a gap is the bus thread's, never the probe's own.
        let mut p = Process::new("chrt");
        p.args(["-f", "5", "setpriv"])
            .arg(format!("--reuid={}", ids.service))
            .arg(format!("--regid={}", ids.users))
            .arg("--clear-groups")
            .arg(std::env::current_exe().unwrap());
        p.args(["--ignored", "--exact", "gap_probe_entry", "--nocapture", "--test-threads=1"])
            .env(PROBE_DIR_ENV, domain.runtime_dir())
            .env(PROBE_PREFIX_ENV, domain.ns().prefix())
            .env(PROBE_STOP_ENV, &stop)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = p.spawn().expect("the gap probe starts");
        let out = child.stdout.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let probe = Probe { child: Running(child), lines, stop };
        probe.wait_for("probe: ready");
        probe
    }

    fn wait_for(&self, needle: &str) -> String {
        let deadline = Instant::now() + GENEROUS;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.contains(needle) => return l,
                Ok(_) => {}
                Err(_) => panic!("the gap probe never said {needle:?}"),
            }
        }
    }

    /// Stops the probe; returns (samples, gaps, lost, restarts).
    fn finish(mut self) -> (u64, u64, u64, u64) {
        std::fs::write(&self.stop, "").unwrap();
        let line = self.wait_for("probe: samples=");
        let _ = self.child.0.wait();
        let _ = std::fs::remove_file(&self.stop);
        let field = |k: &str| -> u64 {
            line.split_whitespace().find_map(|f| f.strip_prefix(&format!("{k}="))).unwrap().parse().unwrap()
        };
        (field("samples"), field("gaps"), field("lost"), field("restarts"))
    }
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut dirs = vec![dir.to_owned()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                dirs.push(e.path());
            }
            out.push(e.path());
        }
    }
    out
}

// ------------------------------------------------------------------------------------------
// 2. Roles from the kernel

/// exod runs as its own user; clients of other users do what their groups allow and nothing
/// more: a reader reads but may not enable (not_authorized, naming the role and its group), an
/// operator enables but may not set gains, an engineer sets gains, a supervisor's stop is a
/// protective stop (latched) while root's stop saying "exo-supervisor" is a plain stop, a
/// stranger cannot connect (one line, exit 4), root reads but holds no other role. Every
/// accepted command's event carries the sender's uid and role.
#[test]
fn roles_come_from_the_kernel_and_every_accepted_command_records_uid_and_role() {
    let ids = root_test_ids("the roles test");
    let domain = Domain::isolated("roles");
    give_to_service(domain.runtime_dir(), &ids);
    let cfg =
        write_config(&domain, "roles", Some(TEST_ROLES), |t| t.replace("auto_start = true", "auto_start = false"));
    let exod = exod_as_service(&cfg, &ids);
    let mut w = Watcher::new(&domain);
    let users = ids.users;
    let reader = (ids.reader, users, &[users][..]);
    let operator_groups = [users, ids.audio];
    let operator = (ids.operator, users, &operator_groups[..]);
    let engineer_groups = [users, ids.video];
    let engineer = (ids.engineer, users, &engineer_groups[..]);
    let supervisor_groups = [users, ids.games];
    let supervisor = (ids.supervisor, users, &supervisor_groups[..]);
    let rejected = |out: &Output, needle: &str| {
        assert_eq!(out.status.code(), Some(1), "{} {}", text(&out.stdout), text(&out.stderr));
        let t = text(&out.stdout);
        assert!(t.contains("not_authorized") && t.contains(needle), "{t}");
    };
    let accepted = |out: &Output| assert_eq!(out.status.code(), Some(0), "{} {}", text(&out.stdout), text(&out.stderr));
    let event = |w: &Watcher, kind: EventKind, uid: u32| -> Option<Event> {
        w.events.iter().rev().find(|e| e.kind() == Ok(kind) && e.sender_uid == uid).copied()
    };

    // A reader.
    let out = exoctl(&domain, Some(reader), &["status", "--json"]);
    accepted(&out);
    assert!(text(&out.stdout).contains("\"mode\""));
    rejected(&exoctl(&domain, Some(reader), &["enable"]), "enable needs role operator (group audio)");
    // stop needs no role: a reader's is accepted (a no-op while disabled).
    accepted(&exoctl(&domain, Some(reader), &["stop"]));

    // An operator.
    accepted(&exoctl(&domain, Some(operator), &["enable"]));
    assert!(w.until(|w| event(w, EventKind::ModeChanged, ids.operator).is_some()), "no mode change by the operator");
    let e = event(&w, EventKind::ModeChanged, ids.operator).unwrap();
    assert_eq!((e.role(), e.new_value), (Ok(Role::Operator), f64::from(DaemonMode::Enabled.to_raw())));
    rejected(&exoctl(&domain, Some(operator), &["set-gains", "0", "kp1=33"]), "needs role engineer (group video)");

    // An engineer.
    accepted(&exoctl(&domain, Some(engineer), &["set-gains", "0", "kp1=33"]));
    assert!(w.until(|w| event(w, EventKind::ParameterChanged, ids.engineer).is_some()));
    let e = event(&w, EventKind::ParameterChanged, ids.engineer).unwrap();
    assert_eq!((e.role(), e.new_value), (Ok(Role::Engineer), 33.0));

    // Root's stop calls itself the supervisor: a plain stop all the same (role anyone).
    let forged = Command::new(CommandKind::Stop)
        .with_origin("exo-supervisor")
        .with_request_id(7)
        .with_issued_ns(exo_daemon::rt::os::now_ns());
    let root = connect(&domain);
    assert!(root.send(&forged).unwrap());
    let reply = reply_to(&root, 7);
    assert!(reply.is_accepted(), "root's stop: {}", reply.reason_text());
    assert!(w.until(|w| w.last().mode() == Ok(DaemonMode::Disabled)), "the stop stopped");
    let e = event(&w, EventKind::ModeChanged, 0).expect("root's stop changed the mode");
    assert_eq!(e.role(), Ok(Role::Anyone));
    assert_eq!(e.origin(), "exo-supervisor", "the text is kept, as a label");
    assert_eq!(w.last().fault_bits, 0, "no protective stop for words");
    // The ramp's end is exod's own doing: role exod, exod's uid.
    let last_mode = w.events.iter().rev().find(|e| e.kind() == Ok(EventKind::ModeChanged)).unwrap();
    assert_eq!(
        (last_mode.role(), last_mode.sender_uid, last_mode.new_value),
        (Ok(Role::Exod), ids.service, f64::from(DaemonMode::Disabled.to_raw()))
    );

    // The supervisor's stop, by its group: a protective stop (latched), and nothing else.
    accepted(&exoctl(&domain, Some(operator), &["enable"]));
    assert!(w.until(|w| w.last().mode() == Ok(DaemonMode::Enabled)));
    rejected(&exoctl(&domain, Some(supervisor), &["enable"]), "needs role operator");
    accepted(&exoctl(&domain, Some(supervisor), &["stop"]));
    let protective = 1u64 << exo_daemon::safety::fault::PROTECTIVE_STOP;
    assert!(w.until(|w| w.last().fault_bits & protective != 0), "no protective stop");
    let e = event(&w, EventKind::FaultRaised, ids.supervisor).expect("the fault records the supervisor");
    assert_eq!((e.role(), e.code), (Ok(Role::Supervisor), exo_daemon::safety::fault::PROTECTIVE_STOP));

    // A stranger cannot even connect: one line, exit 4.
    let out = exoctl(&domain, Some((ids.stranger, ids.stranger, &[])), &["status"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{err}");
    assert!(err.contains("permission denied") && err.contains("group users"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");

    // Root reads, and holds no other role.
    accepted(&exoctl(&domain, None, &["status"]));
    rejected(&exoctl(&domain, None, &["reset-fault"]), "needs role operator");
    assert!(exod.term().success());
}

// ------------------------------------------------------------------------------------------
// 4. Clients of the wrong user

/// exod runs as its own user. root's exoctl works (status, stop); root's exo-logger and
/// exo-supervisor refuse up front with one line naming the user to run as and create nothing in
/// exod's domain; and none of these, nor a client that watches and never reads, one that floods
/// garbage, one stopped with SIGSTOP with a command queued, or one crowding the socket with
/// connections, makes the state stream miss a sample (the gap probe's 0.5 s queue).
#[test]
fn clients_of_the_wrong_user_work_or_refuse_and_never_stall_the_bus_thread() {
    let ids = root_test_ids("the wrong-user test");
    let domain = Domain::isolated("wronguser");
    give_to_service(domain.runtime_dir(), &ids);
    let cfg = write_config(&domain, "wronguser", Some(TEST_ROLES), |t| t);
    let exod = exod_as_service(&cfg, &ids);
    let mut w = Watcher::new(&domain);
    assert!(w.until(|w| w.last().mode() == Ok(DaemonMode::Enabled)), "auto_start enables the simulated knee");
    let probe = Probe::start(&domain, &ids);

    // root's exoctl: status works (over the socket, nothing of iceoryx2).
    for _ in 0..10 {
        let out = exoctl(&domain, None, &["status"]);
        assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    }
    // root's iceoryx2 clients refuse up front, with the user to run as.
    let logdir = std::env::temp_dir().join(format!("exo-access-log-{}", std::process::id()));
    let out = Process::new(sibling("exo-logger"))
        .args(["record", "--prefix", domain.ns().prefix(), "--dir"])
        .arg(&logdir)
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("belongs to user {}", ids.service)) && err.contains("run as"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let out = Process::new(sibling("exo-supervisor"))
        .args(["run", "--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(!out.status.success() && err.contains("run as"), "{err}");

    // A watcher that never reads; a garbage flood; a crowd of connections.
    let never_reads = connect(&domain);
    let watch = Command::new(CommandKind::Watch).with_request_id(1).with_issued_ns(exo_daemon::rt::os::now_ns());
    assert!(never_reads.send(&watch).unwrap());
    let garbage = connect(&domain);
    let junk = [0xA5u8; 7];
    let mut flooded = 0;
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(500) {
        // SAFETY: a plain send of 7 bytes on a connected socket.
        let n = unsafe { libc::send(garbage.as_raw_fd(), junk.as_ptr().cast(), 7, libc::MSG_DONTWAIT) };
        if n == 7 {
            flooded += 1;
        }
    }
    let crowd: Vec<Socket> = (0..20).filter_map(|_| Socket::connect(&domain.socket_path()).ok()).collect();
    // A client stopped with a command queued.
    let operator_groups = [ids.users, ids.audio];
    let mut stopped = as_user(ids.operator, ids.users, &operator_groups, &sibling("exoctl"));
    stopped
        .args(["--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .args(["start-trajectory"])
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    let stopped = Running(stopped.spawn().unwrap());
    let _ =
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(stopped.0.id() as i32), nix::sys::signal::Signal::SIGSTOP);
    let seen = w.last().sequence;
    assert!(w.until(|w| w.last().sequence > seen + 1000), "exod's stream goes on");
    drop((crowd, garbage, stopped));
    // Still connected, its queue long full: exod dropped what did not fit, nothing else.
    let mut buf = [0u8; MAX_PACKET];
    assert!(matches!(never_reads.recv(&mut buf), Ok(Received::Packet(_))));

    // root's stop works ("sudo exoctl stop").
    let out = exoctl(&domain, None, &["stop"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(w.until(|w| w.last().mode() == Ok(DaemonMode::Disabled)), "the stop stopped the knee");

    let (samples, gaps, lost, restarts) = probe.finish();
    eprintln!(
        "gap probe: {samples} samples, {gaps} gaps ({lost} lost), {restarts} restarts; {flooded} garbage packets sent"
    );
    assert!(samples > 1000, "the probe saw {samples} samples");
    assert_eq!((gaps, lost, restarts), (0, 0, 0), "the state stream missed samples");
    assert_eq!(w.last().fault_bits, 0);
    for f in files_under(&domain.iceoryx2_root()) {
        let uid = std::os::unix::fs::MetadataExt::uid(&std::fs::metadata(&f).unwrap());
        assert_eq!(uid, ids.service, "{} belongs to uid {uid}", f.display());
    }
    drop(never_reads);
    assert!(exod.term().success());
}

// ------------------------------------------------------------------------------------------
// 3. No local user can stall exo through shared memory

const SHM_CHILD_ENV: &str = "EXO_ACCESS_SHM_CHILD";

fn mount_tmpfs(dir: &Path, options: &str) {
    std::fs::create_dir_all(dir).unwrap();
    let out = Process::new("mount").args(["-t", "tmpfs", "-o", options, "tmpfs"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "mount {}: {}", dir.display(), text(&out.stderr));
}

/// Free bytes of the file system holding `path`.
fn free_bytes(path: &Path) -> u64 {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).unwrap();
    // SAFETY: a zeroed statvfs is a valid out-buffer; c is NUL-terminated.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::statvfs(c.as_ptr(), &mut st) }, 0);
    st.f_bavail * st.f_frsize
}

/// Item 3, run by [`no_other_user_can_stall_exo_through_shared_memory`] in a private mount
/// namespace, as root: a 16 MiB tmpfs on /dev/shm (so the machine's is never filled) and exod's
/// runtime directory on a tmpfs of its own. exod runs as its own user; another user (the
/// intruder) truncates the iceoryx2 management segments it can name, in /dev/shm (where
/// iceoryx2's default domain keeps them, 0666) and in exod's domain, and fills /dev/shm to the
/// last byte. exod's loop keeps every sample (gap probe), a restart comes up cleanly, exoctl and
/// exo-logger work; a runtime file system too small for exod's segments is a clear error at
/// start, not a SIGBUS.
#[test]
#[ignore = "run by no_other_user_can_stall_exo_through_shared_memory in a private mount namespace"]
fn shm_attack_entry() {
    assert!(std::env::var(SHM_CHILD_ENV).is_ok(), "run by no_other_user_can_stall_exo_through_shared_memory");
    let ids = ids().expect("the groups exist (checked by the parent)");
    mount_tmpfs(Path::new("/dev/shm"), "size=16m,mode=1777");
    let rt = std::env::temp_dir().join(format!("exo-access-rt-{}", std::process::id()));
    mount_tmpfs(&rt, &format!("size=64m,mode=0750,uid={},gid={}", ids.service, ids.users));
    let domain = Domain::new(&rt, bus::Namespace::isolated("shm")).unwrap();
    let cfg = write_config(&domain, "shm", Some(TEST_ROLES), |t| t);
    let exod = exod_as_service(&cfg, &ids);
    let mut w = Watcher::new(&domain);
    let probe = Probe::start(&domain, &ids);
    let session = w.last().session;

    // The truncation: every management segment the intruder could name.
    let targets: Vec<PathBuf> = files_under(&domain.iceoryx2_root())
        .into_iter()
        .chain(files_under(Path::new("/dev/shm")))
        .filter(|f| f.to_string_lossy().contains("global_mgmt"))
        .collect();
    assert!(!targets.is_empty(), "no management segment anywhere");
    let sizes: Vec<u64> = targets.iter().map(|f| std::fs::metadata(f).unwrap().len()).collect();
    let intruder = |script: &str| -> Output {
        as_user(ids.intruder, ids.intruder, &[], Path::new("/bin/sh")).arg("-c").arg(script).output().unwrap()
    };
    for t in &targets {
        let out = intruder(&format!("truncate -s 0 '{}'", t.display()));
        eprintln!("intruder: truncate -s 0 {}: {} {}", t.display(), out.status, text(&out.stderr).trim());
    }
    for (f, size) in targets.iter().zip(&sizes) {
        assert_eq!(std::fs::metadata(f).unwrap().len(), *size, "{} was truncated", f.display());
    }
    // The fill: /dev/shm to the last byte.
    let out = intruder("dd if=/dev/zero of=/dev/shm/exo-intruder-fill bs=64k 2>&1; sync");
    eprintln!("intruder: filled /dev/shm: {}", text(&out.stdout).lines().last().unwrap_or(""));
    assert!(free_bytes(Path::new("/dev/shm")) < 64 << 10, "/dev/shm is full");

    // exod's loop runs on, and clients work.
    let seen = w.last().sequence;
    assert!(w.until(|w| w.last().sequence > seen + 1000), "exod's stream goes on");
    assert_eq!(w.last().fault_bits, 0);
    let out = exoctl(&domain, None, &["status"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let logdir = rt.join("log");
    let mut logger = as_user(ids.service, ids.users, &[], &sibling("exo-logger"));
    logger
        .args(["record", "--prefix", domain.ns().prefix(), "--exod-config", "/dev/null", "--dir"])
        .arg(&logdir)
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let mut logger = logger.spawn().unwrap();
    let (tx, logger_lines) = std::sync::mpsc::channel();
    let logger_err = logger.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        for l in BufReader::new(logger_err).lines().map_while(Result::ok) {
            eprintln!("[exo-logger] {l}");
            let _ = tx.send(l);
        }
    });
    let deadline = Instant::now() + GENEROUS;
    loop {
        let line = logger_lines.recv_timeout(deadline.saturating_duration_since(Instant::now())).expect("logger");
        if line.contains("recording exod session") {
            break;
        }
    }
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(logger.id() as i32), nix::sys::signal::Signal::SIGTERM);
    assert!(logger.wait().unwrap().success(), "the logger records and finishes");
    reader.join().unwrap();
    let (samples, gaps, lost, _) = probe.finish();
    eprintln!("gap probe through the attacks: {samples} samples, {gaps} gaps, {lost} lost");
    assert!(samples > 1000);
    assert_eq!((gaps, lost), (0, 0), "exod's state stream missed samples");

    // A restart comes up cleanly (a new session), with /dev/shm still full.
    assert!(exod.term().success());
    drop(w);
    let again = exod_as_service(&cfg, &ids);
    let w = Watcher::new(&domain);
    assert_ne!(w.last().session, session);
    assert!(again.term().success());

    // exod's own file system too small: a clear error at start, no signal.
    let small = std::env::temp_dir().join(format!("exo-access-rt-small-{}", std::process::id()));
    mount_tmpfs(&small, &format!("size=8m,mode=0750,uid={},gid={}", ids.service, ids.users));
    let tiny = Domain::new(&small, bus::Namespace::isolated("shm-small")).unwrap();
    let cfg = write_config(&tiny, "shm-small", Some(TEST_ROLES), |t| t);
    let mut p = as_user(ids.service, ids.users, &[], Path::new(env!("CARGO_BIN_EXE_exod")));
    let out = p.args(["run", "--no-rt", "--config"]).arg(&cfg).output().unwrap();
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "an error exit, not a signal: {err}");
    assert!(err.contains("KiB free on its file system") && err.contains("need"), "{err}");
    let line = err.lines().find(|l| l.contains("KiB free")).unwrap_or_default();
    eprintln!("item 3: all attacks failed; exod on an 8 MiB runtime tmpfs: {line}");
}

/// Item 3: [`shm_attack_entry`] in a private mount namespace (`unshare -m`), so that nothing of
/// the machine's /dev/shm is touched.
#[test]
fn no_other_user_can_stall_exo_through_shared_memory() {
    root_test_ids("the shared-memory attack test");
    let out = Process::new("unshare")
        .args(["-m", "--propagation", "private"])
        .arg(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "shm_attack_entry", "--nocapture", "--test-threads=1"])
        .env(SHM_CHILD_ENV, "1")
        .output()
        .unwrap();
    let all = format!("{}{}", text(&out.stdout), text(&out.stderr));
    eprintln!("{all}");
    assert!(out.status.success() && all.contains("test shm_attack_entry ... ok"), "item 3 failed (output above)");
}

// ------------------------------------------------------------------------------------------
// A developer's exod (README: `exod run --no-rt` without privileges)

/// `exod run --no-rt --duration 1 --config cfg` as user `reader`, in a private mount namespace
/// whose /run is an empty tmpfs: there is no /run/exo there even on a machine where exo is
/// installed, so the developer's fallback is what runs.
fn developers_exod(ids: &Ids, cfg: &Path) -> Process {
    let mut p = Process::new("unshare");
    p.args(["-m", "--propagation", "private", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /run && exec \"$@\"", "sh"])
        .arg("setpriv")
        .arg(format!("--reuid={}", ids.reader))
        .arg(format!("--regid={}", ids.users))
        .arg("--clear-groups")
        .arg(env!("CARGO_BIN_EXE_exod"))
        .args(["run", "--no-rt", "--duration", "1", "--config"])
        .arg(cfg)
        .env_remove(exo_ipc_types::domain::RUNTIME_DIR_ENV);
    p
}

/// Not root and no `[paths] runtime_dir`: exod runs in `$XDG_RUNTIME_DIR/exo` (the desktop
/// session's own tmpfs), or, without it, says in one line how to give it a runtime directory.
#[test]
fn a_developers_exod_runs_in_its_xdg_runtime_dir_or_says_why_not() {
    let ids = root_test_ids("the developer-run test");
    // The built-in config on its own prefix, no [paths]: what README command 1 runs.
    let domain = Domain::isolated("devrun");
    let config_text = exo_daemon::config::DEFAULT_CONFIG
        .replace("prefix = \"exo\"", &format!("prefix = \"{}\"", domain.ns().prefix()));
    let dir = std::env::temp_dir().join(format!("exod-access-{}-devrun", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let cfg = dir.join("exod.toml");
    std::fs::write(&cfg, config_text).unwrap();
    std::fs::set_permissions(&cfg, std::fs::Permissions::from_mode(0o644)).unwrap();
    let xdg = domain.runtime_dir().join("xdg");
    std::fs::create_dir(&xdg).unwrap();
    std::os::unix::fs::chown(&xdg, Some(ids.reader), Some(ids.users)).unwrap();
    std::os::unix::fs::chown(domain.runtime_dir(), Some(ids.reader), Some(ids.users)).unwrap();

    // The developer's own home: the run marker goes to ~/.local/state/exo.
    let home = domain.runtime_dir().join("home");
    std::fs::create_dir(&home).unwrap();
    std::os::unix::fs::chown(&home, Some(ids.reader), Some(ids.users)).unwrap();
    let out = developers_exod(&ids, &cfg).env("XDG_RUNTIME_DIR", &xdg).env("HOME", &home).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains(&format!("in {}", xdg.join("exo").display())), "{}", text(&out.stderr));

    let out = developers_exod(&ids, &cfg).env_remove("XDG_RUNTIME_DIR").env("HOME", &home).output().unwrap();
    let err = text(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("no runtime directory") && err.contains("[paths] runtime_dir"), "{err}");
}

/// Root with no `[paths] runtime_dir` and no `$EXO_RUNTIME_DIR` (config/exod.toml: "/run/exo
/// (created by systemd/exo.tmpfiles, or by exod when it runs as root)"): exod runs in /run/exo
/// and creates it, 0750, with its iceoryx2 root 0700, both root's. In a private mount namespace
/// whose /run is an empty tmpfs, so this machine's own /run/exo is neither used nor touched.
#[test]
fn a_root_exod_creates_the_system_runtime_dir() {
    assert!(is_root(), "the root-run test needs root: run as root, as tests/run-all.sh and CI do");
    let domain = Domain::isolated("rootrun");
    let state_dir = domain.runtime_dir().join("state");
    let config_text = exo_daemon::config::DEFAULT_CONFIG
        .replace("prefix = \"exo\"", &format!("prefix = \"{}\"", domain.ns().prefix()))
        .replace("[paths]\n", &format!("[paths]\nstate_dir = {:?}\n", state_dir.display().to_string()));
    assert!(!config_text.contains("\nruntime_dir"), "no runtime_dir in the shipped config");
    let cfg = domain.runtime_dir().join("exod.toml");
    std::fs::write(&cfg, config_text).unwrap();
    let script = "mount -t tmpfs -o size=256m tmpfs /run && test ! -e /run/exo && \"$@\" && \
                  stat -c '%n %a %u %F' /run/exo /run/exo/iceoryx2";
    let out = Process::new("unshare")
        .args(["-m", "--propagation", "private", "sh", "-c", script, "sh"])
        .arg(env!("CARGO_BIN_EXE_exod"))
        .args(["run", "--no-rt", "--duration", "1", "--config"])
        .arg(&cfg)
        .env_remove(exo_ipc_types::domain::RUNTIME_DIR_ENV)
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("in /run/exo"), "{stderr}");
    assert!(
        stdout.contains("/run/exo 750 0 directory") && stdout.contains("/run/exo/iceoryx2 700 0 directory"),
        "{stdout}"
    );
}
