//! `exod run` as a process: state stream continuity to a separate subscriber, the command round
//! trip, SIGTERM, the privilege check, and the control thread's allocation/page-fault record.

use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::{Command, CommandKind, CommandReply, Controller, DaemonMode, GainId, ReasonCode};
use std::path::PathBuf;
use std::process::{Child, Command as Process, Stdio};
use std::time::{Duration, Instant};

fn exod() -> Process {
    Process::new(env!("CARGO_BIN_EXE_exod"))
}

/// A config like the shipped one but on its own iceoryx2 prefix, so tests never meet each other.
fn config(label: &str, edit: impl Fn(String) -> String) -> (PathBuf, Namespace) {
    let prefix = format!("exotest_{}_{label}", std::process::id());
    let text = exo_daemon::config::DEFAULT_CONFIG.replace("prefix = \"exo\"", &format!("prefix = \"{prefix}\""));
    let dir = std::env::temp_dir().join(format!("exod-test-{}-{label}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("exod.toml");
    std::fs::write(&path, edit(text)).unwrap();
    (path, Namespace::new(prefix).unwrap())
}

fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

fn wait_reply(client: &bus::CommandClient, cmd: Command) -> CommandReply {
    let pending = client.send_copy(cmd).expect("send command");
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if let Some(r) = pending.receive().expect("receive reply") {
            return *r;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("no reply within 5 s");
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
    let (cfg, ns) = config("stream", |t| t);
    let mut child = spawn(&["--no-rt"], &cfg);
    let node = bus::create_node("exod-test").unwrap();
    let start = Instant::now();
    let sub = loop {
        match bus::open_state_subscriber(&node, &ns, 4096) {
            Ok(s) => break s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("exod's state service never appeared: {e}"),
        }
    };
    let client = bus::open_command_client(&node, &ns).unwrap();
    let (mut first, mut last, mut gaps, mut count) = (None, 0u64, 0u64, 0u64);
    let mut commands_done = false;
    let mut last_sample = None;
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
        }
        if !commands_done && count > 500 {
            commands_done = true;
            let r = wait_reply(
                &client,
                Command::new(CommandKind::SetController)
                    .with_joint(0)
                    .with_controller(Controller::Pd)
                    .with_request_id(1),
            );
            assert!(r.is_accepted(), "set-controller: {}", r.reason_text());
            let mut nan = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(2);
            nan.push_gain(GainId::K1, f64::NAN).unwrap();
            let r = wait_reply(&client, nan);
            assert!(!r.is_accepted());
            assert_eq!(r.reason_code(), Ok(ReasonCode::NotFinite));
            assert!(r.reason_text().contains("k1"), "{}", r.reason_text());
            let mut big = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(3);
            big.push_gain(GainId::K3, 1e9).unwrap();
            let r = wait_reply(&client, big);
            assert_eq!(r.reason_code(), Ok(ReasonCode::OutOfBounds), "{}", r.reason_text());
            let mut unsafe_k1 = Command::new(CommandKind::SetGains).with_joint(0).with_request_id(4);
            unsafe_k1.push_gain(GainId::K1, 1.0).unwrap();
            let r = wait_reply(&client, unsafe_k1);
            assert_eq!(r.reason_code(), Ok(ReasonCode::GainCheckFailed), "{}", r.reason_text());
            assert!(r.reason_text().contains("eq. 25"), "{}", r.reason_text());
            let r = wait_reply(
                &client,
                Command::new(CommandKind::SetController)
                    .with_joint(5)
                    .with_controller(Controller::Smc)
                    .with_request_id(5),
            );
            assert_eq!(r.reason_code(), Ok(ReasonCode::BadJoint));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(commands_done, "exod published fewer than 500 samples in 4 s");
    assert!(count >= 2900 && gaps == 0, "received {count} samples with {gaps} gaps");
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

/// The control thread allocates nothing after warm-up; with real-time privileges (memory
/// locked) it also takes no page faults. Reported by `--stats-json`.
#[test]
fn control_thread_allocates_nothing() {
    let (cfg, _) = config("alloc", |t| t.replace("overrun_limit = 10", "overrun_limit = 100000"));
    let stats = std::env::temp_dir().join(format!("exod-stats-{}.json", std::process::id()));
    let rt = is_root();
    let mut args = vec!["--duration", "2", "--stats-json", stats.to_str().unwrap()];
    if !rt {
        args.push("--no-rt");
    }
    let out = exod().arg("run").args(&args).arg("--config").arg(&cfg).output().expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    assert!(s["cycles"].as_u64().unwrap() > 1000, "{s}");
    assert_eq!(s["allocations_in_loop"].as_u64(), Some(0), "{s}");
    if rt {
        assert_eq!(s["minor_faults_in_loop"].as_u64(), Some(0), "{s}");
    } else {
        eprintln!("not root: page faults are not checked without mlockall");
    }
    for k in ["wake_latency_ns", "compute_ns"] {
        for p in ["p50", "p99", "p999", "max"] {
            assert!(s[k][p].as_u64().is_some(), "{k}.{p} in {s}");
        }
    }
    let _ = std::fs::remove_file(&stats);
}

/// A SIGKILLed exod leaves iceoryx2 resources behind; the next one still opens its services
/// (dead nodes are removed), starts with the torque off (auto_start off, as on hardware) and
/// publishes again.
#[test]
fn restart_after_sigkill_cleans_up_and_starts_torque_off() {
    let (cfg, ns) = config("sigkill", |t| t.replace("auto_start = true", "auto_start = false"));
    let node = bus::create_node("exod-test-kill").unwrap();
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
    assert_eq!(s.mode(), Ok(DaemonMode::Disabled), "a restarted exod starts torque-off");
    assert_eq!(s.joints()[0].torque_command, 0.0);
    let out = second.wait_with_output().unwrap();
    assert!(out.status.success());
    // Who removed the dead node's files (this exod, or iceoryx2 inside the test's own service
    // calls) depends on timing; that the restarted exod could open its services at all is the
    // point.
    let text = String::from_utf8_lossy(&out.stdout);
    eprintln!("cleanup reported by exod: {}", text.contains("dead iceoryx2 node"));
}

/// exod stops on its own when the supervisor's heartbeat stops while the drive is enabled: a
/// latched supervisor-lost fault (controlled stop), with no supervisor process involved.
#[test]
fn supervisor_heartbeat_loss_stops_the_drive() {
    let (cfg, ns) = config("hb", |t| t);
    let mut child = spawn(&["--no-rt"], &cfg);
    let node = bus::create_node("exod-test-hb").unwrap();
    let start = Instant::now();
    let sub = loop {
        match bus::open_state_subscriber(&node, &ns, 4096) {
            Ok(s) => break s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("{e}"),
        }
    };
    let hb = bus::open_heartbeat_publisher(&node, &ns).unwrap();
    let mut beat = exo_ipc_types::SupervisorHeartbeat::new();
    beat.healthy = 1;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) {
        beat.sequence += 1;
        hb.send_copy(beat).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut last = None;
    while let Some(s) = sub.receive().unwrap() {
        last = Some(*s);
    }
    assert_eq!(last.map(|s| s.fault_bits), Some(0), "no fault while the supervisor beats");
    // The supervisor dies.
    let t1 = Instant::now();
    let mut faulted = None;
    while t1.elapsed() < Duration::from_secs(3) && faulted.is_none() {
        while let Some(s) = sub.receive().unwrap() {
            if s.fault_bits != 0 {
                faulted = Some(*s);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = faulted.expect("exod latched a fault after the heartbeat stopped");
    assert_eq!(s.fault_bits, 1 << exo_daemon::safety::fault::SUPERVISOR_LOST);
    assert_eq!(s.mode(), Ok(DaemonMode::Fault));
    child.kill().unwrap();
    child.wait().unwrap();
}
