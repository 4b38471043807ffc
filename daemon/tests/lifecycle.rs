//! exod as systemd runs it: exit status 78 for every configuration error (no backtrace unless
//! asked for), the start after an unclean end latched, and `WATCHDOG=1` on a `NOTIFY_SOCKET`
//! only while the control thread, the bus thread and the supervision hold.

mod common;

use common::{accepted, now_ns, open_state, refused, sample_where, setup, supervised, Beat, Beater, Running};
use exo_daemon::safety::fault;
use exo_ipc_types::bus;
use exo_ipc_types::{CommandKind, DaemonMode, ReasonCode};
use nix::sys::signal::Signal;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::Command as Process;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const WAIT: Duration = Duration::from_secs(10);

/// `exod run --config FILE` with `RUST_BACKTRACE=1` (as exod.service sets it): the exit status
/// and stderr.
fn run_with(config: &Path, env: &[(&str, &str)]) -> (Option<i32>, String) {
    let out = Process::new(env!("CARGO_BIN_EXE_exod"))
        .args(["run", "--no-rt", "--duration", "1", "--config"])
        .arg(config)
        .env("RUST_BACKTRACE", "1")
        .envs(env.iter().copied())
        .output()
        .expect("exod runs");
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// Every kind of configuration error ends exod with 78 (EX_CONFIG, which exod.service does not
/// restart) and a message naming the file and the key; the backtrace RUST_BACKTRACE=1 would
/// capture is printed only when RUST_LIB_BACKTRACE=1 asks for it.
#[test]
fn every_configuration_error_exits_78_with_its_key_and_no_backtrace() {
    let s = setup("exit78", |t| t);
    let dir = s.config.parent().unwrap().to_path_buf();
    let text = std::fs::read_to_string(&s.config).unwrap();
    let write = |name: &str, text: String| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let state_file = dir.join("not-a-dir");
    std::fs::write(&state_file, "").unwrap();
    let cases = [
        (write("key.toml", text.replace("[loop]\n", "[loop]\nperiod_ms = 1\n")), "period_ms"),
        (
            write("value.toml", text.replace("torque_limit_nm = 15.0", "torque_limit_nm = -1.0")),
            "joint[0].torque_limit_nm",
        ),
        (dir.join("missing.toml"), "cannot read"),
        (write("can.toml", exo_daemon::config::CAN_TEMPLATE.to_string()), "rig.can.joint[0].drive_node"),
        (
            write(
                "rig.toml",
                text.replace("kind = \"sim\"", "kind = \"can\"").replace("auto_start = true", "auto_start = false"),
            ),
            "rig.can",
        ),
        (
            write(
                "state.toml",
                text.replace(
                    &format!("state_dir = {:?}", s.state_dir.display().to_string()),
                    &format!("state_dir = {:?}", state_file.display().to_string()),
                ),
            ),
            "paths.state_dir",
        ),
    ];
    for (file, says) in &cases {
        let (code, err) = run_with(file, &[]);
        assert_eq!(code, Some(78), "{}: {err}", file.display());
        let named = *says == "paths.state_dir" || err.contains(&*file.file_name().unwrap().to_string_lossy());
        assert!(err.contains(says) && named, "{says}: {err}");
        assert!(!err.to_lowercase().contains("backtrace") && !err.contains("panicked"), "{err}");
    }
    let (code, err) = run_with(&cases[0].0, &[("RUST_LIB_BACKTRACE", "1")]);
    assert_eq!(code, Some(78));
    assert!(err.contains("Stack backtrace"), "asked for: {err}");
}

/// Starts exod and returns it with its first state sample.
fn start(s: &common::Setup, node: &bus::BusNode) -> (Running, bus::StateSubscriber, exo_ipc_types::StateSample) {
    let exod = Running::spawn(common::exod_run(&[], &s.config));
    let states = open_state(node, &s.ns);
    let first = sample_where(&states, WAIT, |_| true).expect("exod publishes");
    (exod, states, first)
}

/// After SIGKILL or SIGABRT (the watchdog's kill) the next exod starts with `unclean_restart`
/// latched: enable is refused until reset-fault, even with auto_start; after SIGTERM or
/// `--duration` it starts clean, and its marker is gone.
#[test]
fn after_an_unclean_end_the_next_start_is_latched_after_a_clean_one_it_is_not() {
    let s = setup("latch", |t| t);
    // One marker per prefix, its '/' written as '%' (daemon/src/run/marker.rs).
    let marker = s.state_dir.join(format!("exod-{}.running", s.ns.prefix().replace('/', "%")));
    let node = bus::create_node("exod-test-latch", &s.domain).unwrap();
    let unclean = 1u64 << fault::UNCLEAN_RESTART;

    // A first start, and SIGTERM: clean.
    let (exod, _, first) = start(&s, &node);
    assert_eq!(first.fault_bits, 0);
    assert!(marker.exists(), "the marker of a running exod");
    exod.signal(Signal::SIGTERM);
    assert_eq!(exod.finish().0, Some(0));
    assert!(!marker.exists(), "a clean end removes it");

    for kill in [Signal::SIGKILL, Signal::SIGABRT] {
        let (exod, states, first) = start(&s, &node);
        assert_eq!(first.fault_bits, 0, "after a clean end");
        // auto_start (the shipped sim config) enables the knee.
        sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Enabled)).expect("auto_start enables");
        exod.signal(kill);
        assert_eq!(exod.finish().0, None, "{kill}");
        assert!(marker.exists(), "{kill} leaves the marker");

        let (exod, states, first) = start(&s, &node);
        assert_eq!((first.fault_bits, first.mode()), (unclean, Ok(DaemonMode::Fault)), "after {kill}");
        let never_driven = sample_where(&states, Duration::from_millis(500), |x| {
            x.mode() != Ok(DaemonMode::Fault) || x.joints()[0].torque_command != 0.0
        });
        assert!(never_driven.is_none(), "auto_start did not enable after {kill}: {never_driven:?}");
        let client = common::connect(&s.domain);
        refused(&client, CommandKind::Enable, 1, ReasonCode::FaultActive);
        accepted(&client, CommandKind::ResetFault, 2);
        accepted(&client, CommandKind::Enable, 3);
        sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Enabled)).expect("enabled after the reset");
        exod.signal(Signal::SIGTERM);
        let (code, err) = exod.finish();
        assert_eq!(code, Some(0));
        assert!(err.contains("did not end cleanly") && err.contains("reset-fault before enable"), "{err}");
    }
    let out = common::exod_run(&["--duration", "1"], &s.config).output().unwrap();
    assert!(out.status.success());
    assert!(!marker.exists(), "--duration is a clean end");
}

/// What exod sends to systemd's notify socket, with the CLOCK_MONOTONIC time it arrived (exod's
/// clock: the state samples' times compare with it).
struct Notifications {
    seen: Arc<Mutex<Vec<(u64, String)>>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Notifications {
    fn bind(path: &Path) -> Notifications {
        let _ = std::fs::remove_file(path);
        let socket = UnixDatagram::bind(path).unwrap();
        socket.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        let (seen, stop) = (Arc::new(Mutex::new(Vec::new())), Arc::new(AtomicBool::new(false)));
        let reader = {
            let (seen, stop) = (seen.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok(n) = socket.recv(&mut buf) {
                        let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                        seen.lock().unwrap().extend(text.lines().map(|l| (now_ns(), l.to_string())));
                    }
                }
            })
        };
        Notifications { seen, stop, reader: Some(reader) }
    }

    /// Times of `what` between `from` and `to` (ns).
    fn times(&self, what: &str, from: u64, to: u64) -> Vec<u64> {
        self.seen.lock().unwrap().iter().filter(|(t, l)| l == what && *t >= from && *t <= to).map(|(t, _)| *t).collect()
    }

    /// Waits until `what` arrives after `after`; returns when.
    fn wait_for(&self, what: &str, after: u64) -> Option<u64> {
        let t0 = Instant::now();
        while t0.elapsed() < WAIT {
            if let Some(t) = self.times(what, after, now_ns()).first() {
                return Some(*t);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    /// Joins the reader: everything sent until now is in.
    fn close(mut self) -> Vec<(u64, String)> {
        self.stop.store(true, Ordering::Relaxed);
        self.reader.take().unwrap().join().unwrap();
        std::mem::take(&mut *self.seen.lock().unwrap())
    }
}

/// A thread of `pid` by its name (`exod-rt`, `exod-bus`).
fn thread_named(pid: i32, name: &str) -> i32 {
    for t in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let t = t.unwrap();
        if std::fs::read_to_string(t.path().join("comm")).unwrap().trim() == name {
            return t.file_name().to_string_lossy().parse().unwrap();
        }
    }
    panic!("no thread {name} in {pid}");
}

/// Stops one thread of a child process (ptrace: the others run on), for `how_long`; returns
/// when it was stopped and when it ran again (ns).
fn freeze_thread(tid: i32, how_long: Duration) -> (u64, u64) {
    use nix::libc;
    // SAFETY: plain ptrace requests on a thread of our own child; the arguments are ints.
    unsafe {
        assert_eq!(
            libc::ptrace(libc::PTRACE_SEIZE, tid, 0, 0),
            0,
            "PTRACE_SEIZE {tid}: {}",
            std::io::Error::last_os_error()
        );
        assert_eq!(libc::ptrace(libc::PTRACE_INTERRUPT, tid, 0, 0), 0, "PTRACE_INTERRUPT");
        let mut status = 0;
        assert_eq!(libc::waitpid(tid, &mut status, libc::__WALL), tid, "waitpid {tid}");
        let stopped = now_ns();
        std::thread::sleep(how_long);
        let resumed = now_ns();
        assert_eq!(libc::ptrace(libc::PTRACE_DETACH, tid, 0, 0), 0, "PTRACE_DETACH");
        (stopped, resumed)
    }
}

/// WATCHDOG=1 (every WATCHDOG_USEC/4) stops while the bus thread stands (it serves the commands
/// and watches the supervisor), while the control thread stands, and while the knee is driven
/// with the required supervisor gone (here: the 3 s ramp of the supervisor-lost stop); it comes
/// back when they run again and when the torque is off. READY=1 first, STOPPING=1 at SIGTERM.
/// The ramp's window is taken from exod's own samples (their times are its CLOCK_MONOTONIC), not
/// from when this test got to see them.
#[test]
fn the_watchdog_is_fed_only_while_both_threads_run_and_the_supervision_holds() {
    let s = setup("watchdog", |t| {
        assert!(t.contains("stop_ramp_s = 2.0"), "the shipped ramp");
        supervised(t).replace("stop_ramp_s = 2.0", "stop_ramp_s = 3.0")
    });
    let socket = s.config.parent().unwrap().join("notify.sock");
    let notes = Notifications::bind(&socket);
    let mut p = common::exod_run(&[], &s.config);
    p.env("NOTIFY_SOCKET", &socket).env("WATCHDOG_USEC", "200000");
    let t_start = now_ns();
    let exod = Running::spawn(p);
    let node = bus::create_node("exod-test-watchdog", &s.domain).unwrap();
    let states = open_state(&node, &s.ns);
    let ready = notes.wait_for("READY=1", t_start).expect("READY=1");
    notes.wait_for("WATCHDOG=1", ready).expect("WATCHDOG=1 after READY=1");
    // A ping the main thread decided before a freeze may still arrive; two checks later
    // (2 × 50 ms) none may.
    let settle = 300_000_000;
    let ms = |ns: u64| ns as f64 / 1e6;
    let mut gaps = Vec::new();
    for name in ["exod-bus", "exod-rt"] {
        let tid = thread_named(exod.pid(), name);
        let (t0, t1) = freeze_thread(tid, Duration::from_millis(1500));
        let during = notes.times("WATCHDOG=1", t0 + settle, t1);
        assert!(during.is_empty(), "{name} frozen, yet {} WATCHDOG=1", during.len());
        let back = notes.wait_for("WATCHDOG=1", t1).unwrap_or_else(|| panic!("no WATCHDOG=1 after {name} ran again"));
        gaps.push((name, ms(back - t0)));
    }

    let client = common::connect(&s.domain);
    let beater = Beater::start(&s.domain);
    beater.set(Beat::Fresh);
    sample_where(&states, WAIT, |x| x.supervisor() == Ok(exo_ipc_types::SupervisorStatus::Fresh)).expect("fresh");
    accepted(&client, CommandKind::Enable, 1);
    accepted(&client, CommandKind::StartTrajectory, 2);
    sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Enabled) && x.joints()[0].torque_command.abs() > 0.5)
        .expect("the knee driven along the trajectory");
    notes.wait_for("WATCHDOG=1", now_ns()).expect("fed while driven under a fresh supervisor");
    beater.set(Beat::Silent);
    let lost = sample_where(&states, WAIT, |x| x.has_fault(fault::SUPERVISOR_LOST)).expect("supervisor lost");
    let ramped =
        sample_where(&states, WAIT, |x| x.mode() == Ok(DaemonMode::Fault) && x.joints()[0].torque_command == 0.0)
            .expect("the ramp ends");
    // 3 s of exod's schedule, however late this test saw it.
    let ramp_ns = ramped.monotonic_ns - lost.monotonic_ns;
    assert!(ramp_ns >= 2_900_000_000, "a 3 s ramp, over after {:.0} ms (cycle {})", ms(ramp_ns), ramped.cycle);
    let during = notes.times("WATCHDOG=1", lost.monotonic_ns + settle, ramped.monotonic_ns - settle);
    assert!(during.is_empty(), "driven without the required supervisor, yet {} WATCHDOG=1", during.len());
    let back = notes.wait_for("WATCHDOG=1", ramped.monotonic_ns).expect("fed again once the torque is off");
    drop(beater);

    exod.signal(Signal::SIGTERM);
    let (code, err) = exod.finish();
    assert_eq!(code, Some(0), "{err}");
    let all = notes.close();
    assert!(all.iter().any(|(_, l)| l == "STOPPING=1"), "{all:?}");
    eprintln!(
        "WATCHDOG=1 back {gaps:?} ms after the threads were frozen for 1.5 s; silent while ramping without the \
         supervisor; back {:.0} ms after the torque was off",
        ms(back.saturating_sub(ramped.monotonic_ns))
    );
}

/// A `Key=Ns` line of systemd/exod.service, in seconds.
fn unit_seconds(key: &str) -> f64 {
    let unit = include_str!("../../systemd/exod.service");
    let line = unit.lines().find(|l| l.starts_with(&format!("{key}="))).unwrap_or_else(|| panic!("no {key}="));
    line[key.len() + 1..].strip_suffix('s').and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{line}: not Ns"))
}

/// exod.service's timers fit what the shipped configuration makes exod do. The watchdog: exod
/// stops pinging while it drives without the required supervisor, i.e. for the supervisor
/// timeout and then the stop ramp of the supervisor-lost fault, and checks every
/// `WatchdogSec / 4`, so one more check on each side: that must end inside `WatchdogSec`, or
/// systemd kills the controlled stop half-way. The stop: SIGTERM's ramp and the CAN rig's
/// shutdown (Disable voltage until confirmed) inside `TimeoutStopSec`, with a second to spare.
#[test]
fn the_unit_lets_a_supervisor_lost_stop_and_a_shutdown_finish() {
    let c = exo_daemon::config::Config::default_config();
    let (ramp, timeout) = (c.control_loop.stop_ramp_s, c.ipc.supervisor_timeout_s);
    let watchdog = unit_seconds("WatchdogSec");
    let silent = timeout + ramp + 2.0 * watchdog / 4.0;
    assert!(
        silent < watchdog,
        "{timeout} s + {ramp} s + two checks = {silent} s without a ping, WatchdogSec={watchdog}s"
    );
    let shutdown: f64 = exo_daemon::config::CAN_TEMPLATE
        .lines()
        .find_map(|l| l.strip_prefix("shutdown_timeout_s = "))
        .and_then(|v| v.trim().parse().ok())
        .expect("shutdown_timeout_s in config/exod-can.toml");
    let stop = unit_seconds("TimeoutStopSec");
    assert!(ramp + shutdown + 1.0 <= stop, "{ramp} s ramp + {shutdown} s shutdown, TimeoutStopSec={stop}s");
}

/// exod.service's `CPUAffinity=` holds every CPU the shipped configurations place exod's threads
/// on (exod narrows its threads to them, it never widens beyond the unit), and the control CPU is
/// none of the others'.
#[test]
fn the_units_cpus_hold_the_configured_placement() {
    let unit = include_str!("../../systemd/exod.service");
    let affinity: Vec<usize> = unit
        .lines()
        .find_map(|l| l.strip_prefix("CPUAffinity="))
        .expect("CPUAffinity= in exod.service")
        .split_whitespace()
        .map(|c| c.parse().expect("CPUAffinity= lists CPU numbers"))
        .collect();
    for (name, text) in
        [("exod.toml", exo_daemon::config::DEFAULT_CONFIG), ("exod-can.toml", exo_daemon::config::CAN_TEMPLATE)]
    {
        let t: toml::Table = toml::from_str(text).unwrap();
        let lp = &t["loop"];
        let control = lp["cpu"].as_integer().unwrap() as usize;
        let housekeeping: Vec<usize> = lp["housekeeping_cpus"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: loop.housekeeping_cpus"))
            .iter()
            .map(|c| c.as_integer().unwrap() as usize)
            .collect();
        assert!(affinity.contains(&control), "{name}: loop.cpu {control} outside CPUAffinity={affinity:?}");
        for c in &housekeeping {
            assert!(affinity.contains(c), "{name}: housekeeping CPU {c} outside CPUAffinity={affinity:?}");
        }
        assert!(!housekeeping.contains(&control), "{name}: the control CPU is shared");
    }
}
