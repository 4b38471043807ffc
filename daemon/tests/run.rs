//! `exod run` as a process: state stream continuity to a separate subscriber, the command round
//! trip, SIGTERM, the privilege check, the control thread's allocation/page-fault record, and
//! the fault-injection cases that need a whole process: a stalled process (SIGSTOP, case 21's
//! monotonic jump), CPU stress (case 17), a stale command stream (case 6).

mod common;

use common::{connect, is_root, now_ns, open_state, send, LOAD_TOLERANT_OVERRUN_LIMIT};
use exo_daemon::safety::fault;
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::control::{FromExod, Received, Socket, MAX_PACKET};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind, Controller, DaemonMode, GainId, ReasonCode, StateSample};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::PathBuf;
use std::process::{Child, Command as Process, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn exod() -> Process {
    Process::new(env!("CARGO_BIN_EXE_exod"))
}

/// A config like the shipped one in a domain (runtime directory and prefix) and state directory
/// of its own, so tests never meet each other, with the load-tolerant overrun limit and the
/// operator and engineer roles granted to this process's group (`common::setup`).
fn config(label: &str, edit: impl Fn(String) -> String) -> (PathBuf, Domain) {
    let s = common::setup(label, edit);
    (s.config, s.domain)
}

fn spawn(args: &[&str], cfg: &PathBuf) -> Child {
    exod()
        .arg("run")
        .args(args)
        .arg("--config")
        .arg(cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("exod starts")
}

/// A separate subscriber sees every state sample (no sequence gap) over 3 s; commands are
/// answered (set-controller accepted; set-gains with NaN or out-of-bounds values rejected with
/// their reasons); SIGTERM ends exod with exit 0 and zero torque in the last sample.
#[test]
fn state_stream_commands_and_sigterm() {
    let (cfg, domain) = config("stream", |t| t);
    let ns = domain.ns().clone();
    let mut child = spawn(&["--no-rt"], &cfg);
    let node = bus::create_node("exod-test", &domain).unwrap();
    let start = Instant::now();
    let sub = loop {
        match bus::open_state_subscriber(&node, &ns, 4096) {
            Ok(s) => break s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("exod's state service never appeared: {e}"),
        }
    };
    let client = connect(&domain);
    let (mut first, mut last, mut gaps, mut count) = (None, 0u64, 0u64, 0u64);
    let mut commands_done = false;
    let mut last_sample = None;
    let mut times = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(4) {
        while let Some(s) = sub.receive().unwrap() {
            if first.is_none() {
                first = Some(s.sequence);
            } else if s.sequence != last + 1 {
                gaps += 1;
            }
            last = s.sequence;
            count += 1;
            last_sample = Some(*s);
            times.push((s.sequence, s.monotonic_ns, s.timing.overruns));
        }
        if !commands_done && count > 500 {
            commands_done = true;
            let r = send(
                &client,
                Command::new(CommandKind::SetController)
                    .with_joint(0)
                    .with_controller(Controller::Pd)
                    .with_request_id(1),
            );
            assert!(r.is_accepted(), "set-controller: {}", r.reason_text());
            let mut nan = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(2);
            nan.push_gain(GainId::K1, f64::NAN).unwrap();
            let r = send(&client, nan);
            assert!(!r.is_accepted());
            assert_eq!(r.reason_code(), Ok(ReasonCode::NotFinite));
            assert!(r.reason_text().contains("k1"), "{}", r.reason_text());
            let mut big = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(3);
            big.push_gain(GainId::K3, 1e9).unwrap();
            let r = send(&client, big);
            assert_eq!(r.reason_code(), Ok(ReasonCode::OutOfBounds), "{}", r.reason_text());
            let mut unsafe_k1 = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(4);
            unsafe_k1.push_gain(GainId::K1, 1.0).unwrap();
            let r = send(&client, unsafe_k1);
            assert_eq!(r.reason_code(), Ok(ReasonCode::GainCheckFailed), "{}", r.reason_text());
            assert!(r.reason_text().contains("eq. 25"), "{}", r.reason_text());
            let r = send(
                &client,
                Command::new(CommandKind::SetController)
                    .with_joint(5)
                    .with_controller(Controller::Smc)
                    .with_request_id(5),
            );
            assert_eq!(r.reason_code(), Ok(ReasonCode::BadJoint));
            // Every command checks its joint; a law command wants one joint; no gain twice.
            let r = send(&client, Command::new(CommandKind::Enable).with_joint(5).with_request_id(6));
            assert_eq!(r.reason_code(), Ok(ReasonCode::BadJoint), "enable --joint 5: {}", r.reason_text());
            let mut all = Command::new(CommandKind::SetGains).with_joint(exo_ipc_types::ALL_JOINTS).with_request_id(7);
            all.push_gain(GainId::Kp1, 30.0).unwrap();
            let r = send(&client, all);
            assert_eq!(r.reason_code(), Ok(ReasonCode::BadJoint), "set-gains all: {}", r.reason_text());
            let mut twice = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(8);
            twice.push_gain(GainId::Kp1, 30.0).unwrap();
            twice.push_gain(GainId::Kp1, 31.0).unwrap();
            let r = send(&client, twice);
            assert_eq!(r.reason_code(), Ok(ReasonCode::Malformed), "{}", r.reason_text());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(commands_done, "exod published fewer than 500 samples in 4 s");
    // Every sample exod published reached this subscriber; that they cover the 4 s (each
    // period a cycle or a counted miss) is the sample time's check, not a count against the
    // wall clock (a loaded machine runs fewer cycles and counts the rest as missed).
    assert!(count > 500 && gaps == 0, "received {count} samples with {gaps} gaps");
    assert_sample_time_is_the_scheduled_start(&times);
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM).unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "exit after SIGTERM");
    while let Some(s) = sub.receive().unwrap() {
        last_sample = Some(*s);
    }
    let s = last_sample.unwrap();
    assert_eq!(s.mode(), Ok(DaemonMode::Disabled), "fault bits {:#x}", s.fault_bits);
    assert_eq!(s.joints()[0].torque_command, 0.0, "torque in the last sample");
    assert!(s.no_rt != 0, "--no-rt is marked in the state");
}

/// `StateSample::monotonic_ns` is the cycle's scheduled start: a whole number of periods after
/// the first sample's, and from one sample to the next exactly one period plus the periods the
/// loop counted as missed at the end of the earlier cycle (its `overruns` minus the one before).
/// A wake-up time (main before protocol 3) is late by a varying latency and fails both.
fn assert_sample_time_is_the_scheduled_start(times: &[(u64, u64, u64)]) {
    let period = (exo_daemon::config::Config::default_config().control_loop.period_s * 1e9).round() as u64;
    let (_, t0, _) = times[0];
    for w in times.windows(3) {
        let [(_, _, o_a), (seq_b, t_b, o_b), (seq_c, t_c, _)] = [w[0], w[1], w[2]];
        assert_eq!((t_b - t0) % period, 0, "sample {seq_b}: {} ns after the first is not whole periods", t_b - t0);
        assert!(seq_c == seq_b + 1, "contiguous samples");
        assert_eq!(t_c - t_b, period * (1 + o_b - o_a), "samples {seq_b} -> {seq_c}: {} ns apart", t_c - t_b);
    }
}

/// Without real-time privileges and without --no-rt, exod refuses to start and names the limit.
#[test]
fn refuses_without_privileges() {
    let (cfg, _) = config("noprivs", |t| t);
    let mut cmd = if is_root() {
        // Drop to nobody: no capabilities, default RLIMIT_RTPRIO of 0.
        let mut c = Process::new("setpriv");
        c.args([
            "--reuid=65534",
            "--regid=65534",
            "--clear-groups",
            "--inh-caps=-all",
            "prlimit",
            "--rtprio=0",
            "--memlock=65536",
        ]);
        c.arg(env!("CARGO_BIN_EXE_exod"));
        c
    } else {
        exod()
    };
    let out = cmd.args(["run", "--duration", "1", "--config"]).arg(&cfg).output().expect("exod runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exod started without privileges: {err}");
    assert!(err.contains("RLIMIT_RTPRIO") && err.contains("--no-rt"), "{err}");
}

/// The control thread allocates nothing after warm-up and, its memory locked, takes no page
/// fault. Reported by `--stats-json`. The page faults are only meaningful with mlockall, so
/// this needs real-time privileges (root, as tests/run-all.sh runs): without them it fails
/// rather than pass half-checked.
#[test]
fn control_thread_allocates_nothing() {
    assert!(is_root(), "needs root (SCHED_FIFO, mlockall) to check the page faults: run as root, as CI does");
    let (cfg, _) = config("alloc", |t| t);
    let stats = std::env::temp_dir().join(format!("exod-stats-{}.json", std::process::id()));
    let args = ["--duration", "2", "--stats-json", stats.to_str().unwrap()];
    let out = exod().arg("run").args(args).arg("--config").arg(&cfg).output().expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    assert!(s["cycles"].as_u64().unwrap() > 1000, "{s}");
    assert_eq!(s["allocations_in_loop"].as_u64(), Some(0), "{s}");
    assert_eq!(s["minor_faults_in_loop"].as_u64(), Some(0), "{s}");
    for k in ["wake_latency_ns", "compute_ns"] {
        for p in ["p50", "p99", "p999", "max"] {
            assert!(s[k][p].as_u64().is_some(), "{k}.{p} in {s}");
        }
    }
    let _ = std::fs::remove_file(&stats);
}

/// The control thread runs alone on `loop.cpu`; every other thread (main, bus, whatever a library
/// starts) on `loop.housekeeping_cpus`, as the shipped config sets them (1 and 0). Read from each
/// thread's `Cpus_allowed_list` once the loop publishes, i.e. after the control thread pinned
/// itself. Placement is applied with real-time scheduling only, so this needs root, as CI has.
#[test]
fn every_thread_runs_on_its_configured_cpus() {
    assert!(is_root(), "needs root (exod places its threads only with real-time scheduling): run as root, as CI does");
    let online = nix::unistd::sysconf(nix::unistd::SysconfVar::_NPROCESSORS_ONLN).unwrap().unwrap();
    assert!(online >= 2, "needs 2 CPUs to keep one for the control thread ({online} online)");
    let (cfg, domain) = config("affinity", |t| t);
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains("\ncpu = 1\n") && text.contains("\nhousekeeping_cpus = [0]\n"), "the shipped placement");
    let mut child = Running(spawn(&[], &cfg));
    let node = bus::create_node("exod-test", &domain).unwrap();
    let sub = open_state(&node, domain.ns());
    assert!(common::sample_where(&sub, Duration::from_secs(20), |_| true).is_some(), "exod published no state");
    let task = format!("/proc/{}/task", child.id());
    let mut threads: Vec<(String, String)> = std::fs::read_dir(&task)
        .unwrap()
        .map(|e| {
            let dir = e.unwrap().path();
            let comm = std::fs::read_to_string(dir.join("comm")).unwrap().trim().to_owned();
            let status = std::fs::read_to_string(dir.join("status")).unwrap();
            let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap().trim().to_owned();
            (comm, cpus)
        })
        .collect();
    threads.sort();
    signal(&child, Signal::SIGTERM);
    let _ = child.wait();
    for name in ["exod", "exod-bus", "exod-rt"] {
        assert!(threads.iter().any(|(c, _)| c == name), "no thread {name} in {threads:?}");
    }
    for (comm, cpus) in &threads {
        let want = if comm == "exod-rt" { "1" } else { "0" };
        assert_eq!(cpus, want, "thread {comm}: Cpus_allowed_list {cpus}, configured {want}; all: {threads:?}");
    }
}

/// A SIGKILLed exod leaves iceoryx2 resources behind; the next one still opens its services
/// (dead nodes are removed), starts with the torque off (auto_start off, as on hardware) and the
/// unclean end latched, and publishes again.
#[test]
fn restart_after_sigkill_cleans_up_and_starts_torque_off() {
    let (cfg, domain) = config("sigkill", |t| t.replace("auto_start = true", "auto_start = false"));
    let ns = domain.ns().clone();
    let node = bus::create_node("exod-test-kill", &domain).unwrap();
    let wait_for_state = |ns: &Namespace| {
        let start = Instant::now();
        loop {
            if let Ok(sub) = bus::open_state_subscriber(&node, ns, 64) {
                let t = Instant::now();
                while t.elapsed() < Duration::from_secs(5) {
                    if let Some(s) = sub.receive().unwrap() {
                        return *s;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            assert!(start.elapsed() < Duration::from_secs(10), "no state from exod");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let mut first = exod()
        .args(["run", "--no-rt", "--config"])
        .arg(&cfg)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _ = wait_for_state(&ns);
    first.kill().unwrap(); // SIGKILL
    first.wait().unwrap();
    let second = exod()
        .args(["run", "--no-rt", "--duration", "3", "--config"])
        .arg(&cfg)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let s = wait_for_state(&ns);
    assert_eq!(s.mode(), Ok(DaemonMode::Fault), "a restarted exod starts torque-off, latched");
    assert_eq!(s.fault_bits, 1 << fault::UNCLEAN_RESTART, "the SIGKILL is latched");
    assert_eq!(s.joints()[0].torque_command, 0.0);
    let out = second.wait_with_output().unwrap();
    assert!(out.status.success());
    // Who removed the dead node's files (this exod, or iceoryx2 inside the test's own service
    // calls) depends on timing; that the restarted exod could open its services at all is the
    // point.
    let text = String::from_utf8_lossy(&out.stderr);
    eprintln!("cleanup reported by exod: {}", text.contains("dead iceoryx2 node"));
}

/// The cycles of the stop-category-1 ramp in the shipped config (`loop.stop_ramp_s` / period).
fn ramp_cycles() -> usize {
    let c = exo_daemon::config::Config::default_config();
    (c.control_loop.stop_ramp_s / c.control_loop.period_s).round() as usize
}

/// Case 19: exod stops on its own when the supervisor's heartbeat stops while the drive is
/// enabled, with no supervisor process involved. The reaction: the supervisor-lost fault alone,
/// latched no earlier than `ipc.supervisor_timeout_s` after the last beat, and the cycle that
/// latches it already ramps (the heartbeat timeout, then the next cycle); a real ramp over
/// `loop.stop_ramp_s` (non-zero, strictly falling), then zero torque, mode fault. Restart:
/// enable is refused while it is latched, reset-fault clears it (drives still disabled), and
/// with the supervisor beating again enable runs the knee again.
#[test]
fn supervisor_heartbeat_loss_ramps_the_drive_down_and_restart_needs_reset_and_enable() {
    // A timeout a loaded test machine cannot reach by stalling this test's beats (the shipped
    // 0.2 s is 20 beats; here 1 s is 100).
    let timeout_s = 1.0;
    let (cfg, domain) = config("hb", |t| {
        let shipped =
            format!("supervisor_timeout_s = {}", exo_daemon::config::Config::default_config().ipc.supervisor_timeout_s);
        assert!(t.contains(&shipped), "the shipped config sets {shipped}");
        t.replace(&shipped, &format!("supervisor_timeout_s = {timeout_s}"))
    });
    let timeout_ns = (timeout_s * 1e9) as u64;
    let mut child = Running(spawn(&["--no-rt"], &cfg));
    let ns = domain.ns().clone();
    let node = bus::create_node("exod-test-hb", &domain).unwrap();
    let sub = open_state(&node, &ns);
    let client = connect(&domain);
    let hb = bus::open_heartbeat_publisher(&node, &ns).unwrap();
    let mut seen = Vec::new();
    let mut beat = exo_ipc_types::SupervisorHeartbeat::new();
    beat.healthy = 1;
    // Beats at 100 Hz as exo-supervisor sends them, stamped and echoing exod's latest sample.
    let mut send_beat = |seen: &[StateSample]| {
        beat.sequence += 1;
        beat.monotonic_ns = now_ns();
        beat.last_seen_exod_sequence = seen.last().map_or(0, |s| s.sequence);
        hb.send_copy(beat).unwrap();
        beat.monotonic_ns
    };
    let mut last_beat = 0;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) || seen.len() < 300 {
        collect_until(&sub, &mut seen, Duration::ZERO, |_| true);
        last_beat = send_beat(&seen);
        std::thread::sleep(Duration::from_millis(10));
        assert!(t0.elapsed() < Duration::from_secs(20), "exod publishes nothing");
    }
    collect_until(&sub, &mut seen, Duration::ZERO, |_| true);
    let before = *seen.last().unwrap();
    let early: Vec<_> = seen.iter().filter(|s| s.fault_bits != 0).map(|s| (s.cycle, s.fault_bits)).take(3).collect();
    assert!(early.is_empty(), "no fault while the supervisor beats: {early:?}");
    assert_eq!(before.mode(), Ok(DaemonMode::Enabled));
    assert!(before.joints()[0].torque_command != 0.0, "the knee is driven");

    // The supervisor dies: no beat after `last_beat`.
    let from = seen.len();
    let n = ramp_cycles();
    let lost = 1 << fault::SUPERVISOR_LOST;
    // When this test first sees the fault (on its own CLOCK_MONOTONIC): it cannot be before the
    // timeout has passed since the last beat was sent.
    let seen_faulted = |s: &[StateSample]| s[from..].iter().any(|x| x.fault_bits != 0);
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(30), seen_faulted), "no supervisor-lost fault");
    let observed_ns = now_ns();
    let done = |s: &[StateSample]| {
        s[from..].iter().position(|x| x.fault_bits != 0).is_some_and(|at| s.len() > from + at + n + 20)
    };
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(30), done), "no supervisor-lost ramp");
    let at = from + seen[from..].iter().position(|s| s.fault_bits != 0).unwrap();
    let (prev, hit) = (seen[at - 1], seen[at]);
    assert_eq!(hit.fault_bits, lost, "the supervisor-lost fault alone");
    assert_eq!(hit.mode(), Ok(DaemonMode::Fault));
    assert!(
        observed_ns - last_beat >= timeout_ns,
        "seen {} ns after the last beat, before the timeout",
        observed_ns - last_beat
    );
    // The sample's time is its cycle's scheduled start, which a late wake-up puts before the
    // moment the request was applied: the latch is stamped at most one cycle and its lateness
    // early.
    let reaction_ns = hit.monotonic_ns.saturating_sub(last_beat);
    assert_eq!(gaps(&seen[at - 1..at + n + 1]), 0, "every cycle of the ramp seen");
    // The ramp starts from the torque the drive was applying (its 100 ms average) and falls
    // linearly to zero over the ramp's cycles.
    let from_torque = hit.joints()[0].torque_command;
    assert!(from_torque != 0.0 && (from_torque - prev.joints()[0].torque_command).abs() < 1.0);
    for (k, s) in seen[at..at + n - 1].iter().enumerate() {
        let t = s.joints()[0].torque_command;
        let expected = from_torque * (n - 1 - k) as f64 / (n - 1) as f64;
        assert!((t - expected).abs() < 1e-9, "ramp cycle {k}: {t} N·m, not {expected}");
        assert!(t != 0.0 && s.fault_bits == lost, "ramp cycle {k}");
    }
    for s in &seen[at + n - 1..] {
        assert_eq!((s.joints()[0].torque_command, s.fault_bits), (0.0, lost), "after the ramp, cycle {}", s.cycle);
    }
    eprintln!(
        "supervisor lost: latched {:.1} ms after the last beat (timeout {:.0} ms), ramp {n} cycles from {from_torque:.3} N·m",
        reaction_ns as f64 / 1e6,
        timeout_ns as f64 / 1e6
    );

    // Restart: enable refused while latched; reset, then (the supervisor back) enable.
    let mut id = 0;
    let mut command = |kind| {
        id += 1;
        send(&client, Command::new(kind).with_origin("exod-test").with_request_id(id))
    };
    let r = command(CommandKind::Enable);
    assert_eq!(r.reason_code(), Ok(ReasonCode::FaultActive), "{}", r.reason_text());
    let r = command(CommandKind::ResetFault);
    assert!(r.is_accepted(), "reset-fault: {}", r.reason_text());
    let n0 = seen.len();
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(10), |s| s.len() > n0 + 50));
    let s = *seen.last().unwrap();
    assert_eq!((s.mode(), s.fault_bits, s.joints()[0].torque_command), (Ok(DaemonMode::Disabled), 0, 0.0));
    for _ in 0..5 {
        send_beat(&seen);
        std::thread::sleep(Duration::from_millis(10));
    }
    let r = command(CommandKind::Enable);
    assert!(r.is_accepted(), "enable with the supervisor back: {}", r.reason_text());
    let n0 = seen.len();
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(10), |s| s.len() > n0 + 20));
    assert_eq!(seen.last().unwrap().mode(), Ok(DaemonMode::Enabled));
    signal(&child, Signal::SIGTERM);
    assert_eq!(child.wait().unwrap().code(), Some(0));
}

/// Real-time scheduling when the test can have it (root), so that the machine's other load does
/// not trip the loop's own overrun stop in the middle of a test about something else.
fn rt_args() -> Vec<&'static str> {
    if is_root() {
        vec![]
    } else {
        vec!["--no-rt"]
    }
}

/// The consecutive-overrun stop at `limit` (the shipped config says 10).
fn overrun_stop_at(limit: u32) -> impl Fn(String) -> String {
    move |t| t.replace(LOAD_TOLERANT_OVERRUN_LIMIT, &format!("overrun_limit = {limit}"))
}

/// An exod child that is killed if the test fails before it ends it.
struct Running(Child);

impl std::ops::Deref for Running {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for Running {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The uid `child` runs as (from /proc).
fn child_uid(child: &Child) -> u32 {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(format!("/proc/{}", child.id())).unwrap().uid()
}

/// The next exo-logger status on a watching connection (other packets skipped).
fn next_logger_status(watcher: &Socket) -> exo_ipc_types::LoggerStatus {
    let mut buf = [0u8; MAX_PACKET];
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        match watcher.recv(&mut buf).expect("receive") {
            Received::Packet(n) => {
                if let Some(FromExod::Logger(l)) = FromExod::decode(&buf[..n]) {
                    return l;
                }
            }
            Received::Nothing => {
                let _ = watcher.wait_readable(Duration::from_millis(10));
            }
            Received::Closed => panic!("exod closed the connection"),
        }
    }
    panic!("no logger status within 30 s");
}

fn signal(child: &Child, sig: Signal) {
    kill(Pid::from_raw(child.id() as i32), sig).expect("signal exod");
}

/// Drains `sub` into `seen` until `done(seen)` holds or `timeout` passes; returns whether it held.
fn collect_until(
    sub: &bus::StateSubscriber,
    seen: &mut Vec<StateSample>,
    timeout: Duration,
    done: impl Fn(&[StateSample]) -> bool,
) -> bool {
    let t0 = Instant::now();
    loop {
        while let Some(s) = sub.receive().unwrap() {
            seen.push(*s);
        }
        if done(seen) {
            return true;
        }
        if t0.elapsed() > timeout {
            return false;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Sequence gaps in what a subscriber received.
fn gaps(seen: &[StateSample]) -> usize {
    seen.windows(2).filter(|w| w[1].sequence != w[0].sequence + 1).count()
}

const OVERRUN: u64 = 1 << fault::OVERRUN;

/// Waits until exod has run enabled and fault-free for 300 cycles. A fault the machine's load
/// caused before the injection (the overrun stop is live in these tests) is reset and the drive
/// enabled again, at most a few times: the injection must start from a clean state.
fn clean_and_enabled(
    client: &Socket,
    sub: &bus::StateSubscriber,
    seen: &mut Vec<StateSample>,
    next_id: &mut u64,
) -> StateSample {
    for _ in 0..5 {
        let from = seen.len();
        let ok = collect_until(sub, seen, Duration::from_secs(10), |s| {
            let run = &s[from..];
            run.iter().any(|l| l.fault_bits != 0)
                || run.iter().rev().take_while(|l| l.mode() == Ok(DaemonMode::Enabled)).count() > 300
        });
        let last = *seen.last().expect("exod publishes");
        if ok && last.fault_bits == 0 && last.mode() == Ok(DaemonMode::Enabled) {
            return last;
        }
        eprintln!("exod not clean before the injection (fault bits {:#x}): reset and enable", last.fault_bits);
        for kind in [CommandKind::ResetFault, CommandKind::Enable] {
            *next_id += 1;
            let r = send(client, Command::new(kind).with_origin("exod-test").with_request_id(*next_id));
            eprintln!("{kind}: {} {}", r.is_accepted(), r.reason_text());
        }
    }
    panic!("exod never ran enabled and fault-free for 300 cycles");
}

/// Case 17/21 (a stall; for the process, the monotonic clock jumping ahead): exod SIGSTOPped
/// for 50 ms (50 periods) counts 50 missed periods in a row, not one, so the consecutive-overrun
/// stop (10) trips: the overrun fault alone is latched, mode fault, and the torque is zero in
/// the very cycle whose accounting reached the limit (the first cycle after the stall) and in
/// every cycle after; the loop keeps cycling. After reset-fault and enable, a 2 ms stall is
/// counted (at least one missed period) and trips the stop exactly if its run reached the limit.
#[test]
fn a_stalled_process_counts_every_missed_period_and_cuts_the_torque() {
    let (cfg, domain) = config("stall", overrun_stop_at(10));
    let mut child = Running(spawn(&rt_args(), &cfg));
    let node = bus::create_node("exod-test-stall", &domain).unwrap();
    let sub = open_state(&node, domain.ns());
    let client = connect(&domain);
    let mut seen = Vec::new();
    let mut id = 0;
    let before = clean_and_enabled(&client, &sub, &mut seen, &mut id);
    assert!(before.joints()[0].torque_command != 0.0, "the knee is driven before the stall");
    let from = seen.len();

    signal(&child, Signal::SIGSTOP);
    std::thread::sleep(Duration::from_millis(50));
    signal(&child, Signal::SIGCONT);
    let faulted = |s: &[StateSample]| s[from..].iter().any(|l| l.fault_bits != 0);
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(5), faulted), "no fault after a 50 ms stall");
    // Everything up to the fault and 300 cycles beyond it.
    let at = from + seen[from..].iter().position(|s| s.fault_bits != 0).unwrap();
    let cycle = seen[at].cycle;
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(5), |s| s.last().unwrap().cycle > cycle + 300));
    let detect = seen[at];
    let k = detect.timing.consecutive_overruns;
    assert_eq!(detect.fault_bits, OVERRUN, "the overrun fault (code 0) alone");
    assert_eq!(detect.mode(), Ok(DaemonMode::Fault));
    assert!(k >= 45, "a 50 ms stall at 1 ms is ~50 missed periods in a row, counted {k}");
    assert!(detect.timing.overruns >= before.timing.overruns + 45);
    let prev = seen[at - 1];
    assert_eq!(prev.sequence + 1, detect.sequence);
    assert!(
        prev.fault_bits == 0 && prev.timing.consecutive_overruns < 10,
        "the limit was reached in the cutting cycle"
    );
    for s in &seen[at..] {
        assert_eq!(s.joints()[0].torque_command, 0.0, "torque after the cut, cycle {}", s.cycle);
        assert_eq!((s.fault_bits, s.mode()), (OVERRUN, Ok(DaemonMode::Fault)));
    }
    eprintln!(
        "50 ms stall: {k} missed periods in a row; fault and zero torque in cycle {} (the first after the stall; \
         the cycle before it: torque {:.3} N·m)",
        detect.cycle,
        prev.joints()[0].torque_command
    );

    // Recovery, then a stall below the limit.
    let before = clean_and_enabled(&client, &sub, &mut seen, &mut id);
    let from = seen.len();
    signal(&child, Signal::SIGSTOP);
    std::thread::sleep(Duration::from_millis(2));
    signal(&child, Signal::SIGCONT);
    let cycle = before.cycle;
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(5), |s| s.last().unwrap().cycle > cycle + 300));
    let after = &seen[from..];
    let k = after.iter().map(|s| s.timing.consecutive_overruns).max().unwrap();
    let last = after.last().unwrap();
    assert!(last.timing.overruns > before.timing.overruns, "a 2 ms stall misses at least one period");
    assert_eq!(last.fault_bits & OVERRUN != 0, k >= 10, "the stop trips exactly when {k} in a row reach the limit 10");
    eprintln!("2 ms stall: {k} missed periods in a row, fault: {}", last.fault_bits & OVERRUN != 0);
    assert_eq!(gaps(&seen), 0, "the state stream lost nothing across the stalls");
    signal(&child, Signal::SIGTERM);
    assert_eq!(child.wait().unwrap().code(), Some(0));
}

/// Loads every CPU of the machine from this process (one spinning thread per CPU, as
/// `stress-ng --cpu N` would) until dropped.
struct CpuHogs(Arc<AtomicBool>, Vec<std::thread::JoinHandle<()>>);

impl CpuHogs {
    fn start() -> CpuHogs {
        let stop = Arc::new(AtomicBool::new(false));
        let n = std::thread::available_parallelism().map_or(2, |n| n.get());
        let hogs = (0..n)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                    }
                })
            })
            .collect();
        CpuHogs(stop, hogs)
    }
}

impl Drop for CpuHogs {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        for h in self.1.drain(..) {
            let _ = h.join();
        }
    }
}

/// Case 17: exod (ordinary scheduling) with every CPU loaded by spinning threads for 4 s, and
/// in the middle of it a 40 ms stall (SIGSTOP) that always makes a run of missed periods past
/// the limit, so the cut is exercised in every run (the load alone may or may not reach it).
/// No timing is asserted, only consistency: the overrun and cycle counts in the last published
/// sample equal the ones in `--stats-json`; every boundary either ran a cycle or was counted as
/// missed; the overrun fault latched, and every sample showing 10 or more consecutive overruns
/// also shows the latched overrun fault and zero torque.
#[test]
fn cpu_stress_overrun_counts_are_consistent_and_the_limit_cuts() {
    let (cfg, domain) = config("stress", overrun_stop_at(10));
    let stats = std::env::temp_dir().join(format!("exod-stress-{}.json", std::process::id()));
    let duration_s = 5u64;
    let d = duration_s.to_string();
    let mut child = Running(spawn(&["--no-rt", "--duration", &d, "--stats-json", stats.to_str().unwrap()], &cfg));
    let node = bus::create_node("exod-test-stress", &domain).unwrap();
    let sub = open_state(&node, domain.ns());
    let mut seen = Vec::new();
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(10), |s| !s.is_empty()));
    let mut hogs = Some(CpuHogs::start());
    let t0 = Instant::now();
    let mut stalled = false;
    let status = loop {
        while let Some(s) = sub.receive().unwrap() {
            seen.push(*s);
        }
        if !stalled && t0.elapsed() > Duration::from_secs(2) {
            signal(&child, Signal::SIGSTOP);
            std::thread::sleep(Duration::from_millis(40));
            signal(&child, Signal::SIGCONT);
            stalled = true;
        }
        if t0.elapsed() > Duration::from_secs(4) {
            hogs = None;
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    drop(hogs);
    assert!(stalled, "exod ended before the stall");
    // Whatever exod published before it exited is in the subscriber's queue.
    while let Some(s) = sub.receive().unwrap() {
        seen.push(*s);
    }
    assert!(status.success(), "exod exit status {status}");
    let st: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    let _ = std::fs::remove_file(&stats);
    let last = seen.last().unwrap();
    let (cycles, overruns) = (st["cycles"].as_u64().unwrap(), st["overruns"].as_u64().unwrap());
    let fault_bits = st["fault_bits"].as_u64().unwrap();
    assert_eq!(last.timing.cycles, cycles, "cycles: last sample vs --stats-json");
    assert_eq!(last.timing.overruns, overruns, "overruns: last sample vs --stats-json");
    assert_eq!(last.fault_bits, fault_bits);
    assert!(
        cycles + overruns + 1 >= duration_s * 1000,
        "{cycles} cycles + {overruns} missed < {duration_s} s of periods"
    );
    let limit = 10;
    let max_run = seen.iter().map(|s| s.timing.consecutive_overruns).max().unwrap();
    assert!(max_run >= 35, "a 40 ms stall is ~40 missed periods in a row, the longest run was {max_run}");
    let over: Vec<_> = seen.iter().filter(|s| s.timing.consecutive_overruns >= limit).collect();
    assert!(!over.is_empty(), "a sample shows the run past the limit");
    for s in over {
        assert!(s.fault_bits & OVERRUN != 0, "cycle {}: {limit}+ in a row without the fault", s.cycle);
        assert_eq!(s.joints()[0].torque_command, 0.0, "cycle {}: torque after the cut", s.cycle);
    }
    assert!(fault_bits & OVERRUN != 0, "the overrun stop latched");
    eprintln!(
        "every CPU loaded + a 40 ms stall: {cycles} cycles, {overruns} missed periods, longest run {max_run}, \
         stream gaps {}, exod lost_samples {}",
        gaps(&seen),
        st["lost_samples"]
    );
}

/// Docs/ipc.md: the command socket gives one reply per command, in the order the connection
/// sent them. A burst sent without waiting alternates commands exod answers later (a `stop`, which
/// goes to the control thread) and commands it answers at once (an `enable` of joint 5, refused
/// on the bus thread): a reply answered at once must not overtake the one before it, and none is
/// answered twice or left out (the marker command at the end is answered last, and only once
/// every other one was).
#[test]
fn one_reply_per_command_in_the_order_sent() {
    let (cfg, domain) = config("order", |t| t.replace("auto_start = true", "auto_start = false"));
    let _child = Running(spawn(&["--no-rt"], &cfg));
    let client = connect(&domain);
    // exod is serving once a first command is answered.
    assert!(send(&client, Command::new(CommandKind::Stop).with_request_id(1000)).is_accepted());
    const BURST: u64 = 24;
    for id in 1..=BURST + 1 {
        let cmd =
            if id % 2 == 1 { Command::new(CommandKind::Stop) } else { Command::new(CommandKind::Enable).with_joint(5) };
        let cmd = cmd.with_origin("exod-test").with_request_id(id).with_issued_ns(now_ns());
        assert!(client.send(&cmd).expect("send"), "exod's queue is full");
    }
    let mut replies = Vec::new();
    let mut buf = [0u8; MAX_PACKET];
    let start = Instant::now();
    while replies.last().is_none_or(|r: &exo_ipc_types::CommandReply| r.request_id != BURST + 1) {
        assert!(start.elapsed() < Duration::from_secs(20), "no reply to the marker; got {:?}", ids(&replies));
        match client.recv(&mut buf).expect("receive") {
            Received::Packet(n) => {
                if let Some(FromExod::Reply(r)) = FromExod::decode(&buf[..n]) {
                    replies.push(r);
                }
            }
            Received::Nothing => {
                let _ = client.wait_readable(Duration::from_millis(10));
            }
            Received::Closed => panic!("exod closed the connection"),
        }
    }
    fn ids(r: &[exo_ipc_types::CommandReply]) -> Vec<u64> {
        r.iter().map(|r| r.request_id).collect()
    }
    assert_eq!(ids(&replies), (1..=BURST + 1).collect::<Vec<_>>(), "one reply per command, in the order sent");
    for r in &replies {
        if r.request_id % 2 == 1 {
            assert!(r.is_accepted(), "stop {}: {}", r.request_id, r.reason_text());
        } else {
            assert_eq!(r.reason_code(), Ok(ReasonCode::BadJoint), "enable --joint 5 ({})", r.request_id);
        }
    }
}

/// Case 6: a stale command stream. Commands stamped 1 s in the past or 1 s in the future are
/// rejected as stale (a stale enable does not enable), a replay of an answered request and a
/// command issued before the last accepted one from the same sender as replayed; a fresh one is
/// accepted, and an old `stop` still works, as does a 10 s old `disable` of protocol 2. The
/// loop runs on: no fault, no sequence gap.
#[test]
fn stale_future_and_replayed_commands_are_rejected_and_the_loop_runs_on() {
    let (cfg, domain) = config("stale", |t| t.replace("auto_start = true", "auto_start = false"));
    let mut child = Running(spawn(&rt_args(), &cfg));
    let node = bus::create_node("exod-test-stale", &domain).unwrap();
    let sub = open_state(&node, domain.ns());
    let client = connect(&domain);
    let mut seen = Vec::new();
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(10), |s| s.len() > 200));
    let sender = 77u64 << 32;
    let cmd = |kind, n: u64, issued: u64| {
        Command::new(kind).with_origin("exod-test").with_request_id(sender | n).with_issued_ns(issued)
    };

    let r = send(&client, cmd(CommandKind::Enable, 1, now_ns() - 1_000_000_000));
    assert!(!r.is_accepted());
    assert_eq!(r.reason_code(), Ok(ReasonCode::Stale), "{}", r.reason_text());
    assert!(r.reason_text().contains("ms ago") && r.reason_text().contains("command_max_age_s"), "{}", r.reason_text());
    let r = send(&client, cmd(CommandKind::Enable, 2, now_ns() + 1_000_000_000));
    assert_eq!(r.reason_code(), Ok(ReasonCode::Stale), "{}", r.reason_text());
    assert!(r.reason_text().contains("future"), "{}", r.reason_text());

    let fresh = cmd(CommandKind::SetController, 3, now_ns()).with_joint(0).with_controller(Controller::Pd);
    let r = send(&client, fresh);
    assert!(r.is_accepted(), "fresh: {}", r.reason_text());
    let r = send(&client, fresh);
    assert_eq!(r.reason_code(), Ok(ReasonCode::Replayed), "{}", r.reason_text());
    let older = cmd(CommandKind::Enable, 4, fresh.issued_ns - 1_000_000);
    let r = send(&client, older);
    assert_eq!(r.reason_code(), Ok(ReasonCode::Replayed), "{}", r.reason_text());
    let r = send(&client, cmd(CommandKind::Stop, 5, now_ns() - 10_000_000_000));
    assert!(r.is_accepted(), "an old stop still stops: {}", r.reason_text());
    let mut old_disable = cmd(CommandKind::Disable, 6, now_ns() - 10_000_000_000);
    old_disable.protocol_version = 2;
    let r = send(&client, old_disable);
    assert!(r.is_accepted(), "an old disable of protocol 2 still disables: {}", r.reason_text());

    let n = seen.len();
    assert!(collect_until(&sub, &mut seen, Duration::from_secs(5), |s| s.len() > n + 300));
    for s in &seen {
        assert_eq!(s.mode(), Ok(DaemonMode::Disabled), "nothing enabled the drive (cycle {})", s.cycle);
        assert_eq!(s.fault_bits, 0);
        assert_eq!(s.joints()[0].torque_command, 0.0);
    }
    assert_eq!(gaps(&seen), 0, "the loop ran on without a gap");
    signal(&child, Signal::SIGTERM);
    assert_eq!(child.wait().unwrap().code(), Some(0));
}

/// The audit trail and the black box's notice through a whole exod: `set-gains 0 kp1=33
/// kd1=0.06 kp2=101` gives one `parameter_changed` event per gain, each with its old and new
/// value, the sender's origin, its uid (the kernel's) and the role it was accepted under; a
/// degraded status on `exo/logger-status` becomes one `logger_degraded` event (with the
/// logger's reason, role exod and exod's uid), a healthy one `logger_recovered`, and a watcher
/// of the command socket gets each status (a new watcher the latest at once); the events stay
/// numbered +1 each; the control thread allocated nothing for any of it.
#[test]
fn every_gain_and_the_loggers_health_are_events() {
    use exo_ipc_types::{Event, EventKind, LoggerHealth, LoggerStatus, Role};
    let (cfg, domain) = config("audit", |t| t);
    let ns = domain.ns();
    let stats = std::env::temp_dir().join(format!("exod-audit-stats-{}.json", std::process::id()));
    let mut child = spawn(&["--no-rt", "--stats-json", stats.to_str().unwrap()], &cfg);
    let node = bus::create_node("exod-test-audit", &domain).unwrap();
    let state = open_state(&node, ns);
    assert!(collect_until(&state, &mut Vec::new(), Duration::from_secs(30), |s| !s.is_empty()), "exod never published");
    let events = bus::open_events_subscriber(&node, ns, 256).unwrap();
    let client = connect(&domain);
    let me = nix::unistd::getuid().as_raw();
    let mut seen: Vec<Event> = Vec::new();
    let mut wait_for = |what: &str, cond: &dyn Fn(&[Event]) -> bool| {
        let t = Instant::now();
        while !cond(&seen) {
            while let Some(e) = events.receive().unwrap() {
                seen.push(*e);
            }
            assert!(t.elapsed() < Duration::from_secs(30), "no {what} in {seen:#?}");
            std::thread::sleep(Duration::from_millis(2));
        }
        seen.clone()
    };
    let kind = |k: EventKind| move |e: &Event| e.kind() == Ok(k);

    let mut gains = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(1).with_origin("exoctl/tester");
    for (id, v) in [(GainId::Kp1, 33.0), (GainId::Kd1, 0.06), (GainId::Kp2, 101.0)] {
        gains.push_gain(id, v).unwrap();
    }
    let r = send(&client, gains);
    assert!(r.is_accepted(), "{}", r.reason_text());
    let got =
        wait_for("3 parameter_changed", &|s| s.iter().filter(|e| kind(EventKind::ParameterChanged)(e)).count() >= 3);
    let changes: Vec<(u32, f64, f64, String)> = got
        .iter()
        .filter(|e| kind(EventKind::ParameterChanged)(e))
        .map(|e| (e.code, e.old_value, e.new_value, e.origin().to_owned()))
        .collect();
    for e in got.iter().filter(|e| kind(EventKind::ParameterChanged)(e)) {
        assert_eq!((e.sender_uid, e.role()), (me, Ok(Role::Engineer)), "who changed the gain: {e:?}");
    }
    let g = |id: GainId| u32::from(id.to_raw());
    let pd = exo_daemon::config::Config::default_config().joints[0].pd;
    let who = || "exoctl/tester".to_owned();
    assert_eq!(
        changes,
        [
            (g(GainId::Kp1), pd.kp1, 33.0, who()),
            (g(GainId::Kd1), pd.kd1, 0.06, who()),
            (g(GainId::Kp2), pd.kp2, 101.0, who())
        ]
    );

    let watcher = connect(&domain);
    assert!(send(&watcher, Command::new(CommandKind::Watch).with_request_id(10)).is_accepted());
    let logger = bus::open_logger_status_publisher(&node, ns).unwrap();
    let mut status = LoggerStatus::new();
    status.set_health(LoggerHealth::Degraded, "No space left on device (os error 28)");
    (status.samples_dropped, status.bytes_free) = (17, 4096);
    logger.send_copy(status).unwrap();
    let got = wait_for("logger_degraded", &|s| s.iter().any(kind(EventKind::LoggerDegraded)));
    let d = got.iter().find(|e| kind(EventKind::LoggerDegraded)(e)).unwrap();
    assert_eq!(
        (d.reason(), d.origin(), d.old_value, d.new_value),
        ("No space left on device (os error 28)", "exo-logger", 17.0, 4096.0)
    );
    assert_eq!((d.role(), d.sender_uid), (Ok(Role::Exod), child_uid(&child)), "exod's own event");
    assert_eq!(next_logger_status(&watcher).samples_dropped, 17, "the watcher got the status");
    let late = connect(&domain);
    assert!(send(&late, Command::new(CommandKind::Watch).with_request_id(11)).is_accepted());
    assert_eq!(next_logger_status(&late).samples_dropped, 17, "a new watcher gets the latest at once");
    logger.send_copy(status).unwrap();
    status.set_health(LoggerHealth::Healthy, "");
    status.samples_dropped = 40;
    logger.send_copy(status).unwrap();
    let got = wait_for("logger_recovered", &|s| s.iter().any(kind(EventKind::LoggerRecovered)));
    assert_eq!(got.iter().filter(|e| kind(EventKind::LoggerDegraded)(e)).count(), 1, "one event per change");
    assert_eq!(got.iter().find(|e| kind(EventKind::LoggerRecovered)(e)).unwrap().old_value, 40.0);
    // A stop after the logger's events: the control thread's numbering went on after them.
    let r = send(&client, Command::new(CommandKind::Stop).with_request_id(2));
    assert!(r.is_accepted());
    let got = wait_for("an event after the logger's", &|s| {
        s.iter().position(kind(EventKind::LoggerRecovered)).is_some_and(|i| i + 1 < s.len())
    });
    let seqs: Vec<u64> = got.iter().map(|e| e.sequence).filter(|&q| q > 0).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "events numbered +1 each: {seqs:?}");

    signal(&child, Signal::SIGTERM);
    assert_eq!(child.wait().unwrap().code(), Some(0));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    assert_eq!(s["allocations_in_loop"].as_u64(), Some(0), "applying the gains allocated: {s}");
    let _ = std::fs::remove_file(&stats);
}
