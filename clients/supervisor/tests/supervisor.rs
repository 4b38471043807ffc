//! exo-supervisor end to end: the real binary against the fake exod, each test in its own
//! `Domain::isolated` (runtime directory and prefix).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};

use exo_client_common::fake::{FakeDaemon, FakeLogger, FakeOptions};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind, DaemonMode};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// Guard against a hang, not a performance assertion.
const GENEROUS: Duration = Duration::from_secs(60);

fn test_dir(label: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "exo-supervisor-{label}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn write_config(dir: &Path, deadline_ms: u64) -> PathBuf {
    let path = dir.join("supervisor.toml");
    std::fs::write(
        &path,
        format!(
            "[supervisor]\ndeadline_ms = {deadline_ms}\nstop_retry_ms = 100\n\
             [supervisor.envelope]\nstiffness = 114.59\nq_min = -0.2\nq_max = 2.0\n"
        ),
    )
    .unwrap();
    path
}

struct Supervisor {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Supervisor {
    fn start(domain: &Domain, config: &Path, extra: &[&str]) -> Supervisor {
        Self::start_with_env(domain, config, extra, &[])
    }

    fn start_with_env(domain: &Domain, config: &Path, extra: &[&str], env: &[(&str, &Path)]) -> Supervisor {
        let mut child = Process::new(env!("CARGO_BIN_EXE_exo-supervisor"))
            .args(["run", "--config"])
            .arg(config)
            .args(["--prefix", domain.ns().prefix()])
            .arg("--runtime-dir")
            .arg(domain.runtime_dir())
            .args(extra)
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn exo-supervisor");
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[exo-supervisor] {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut s = Supervisor { child, lines, seen: Vec::new() };
        s.wait_for_line("watching");
        s
    }

    fn wait_for_line(&mut self, needle: &str) -> String {
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        let deadline = Instant::now() + GENEROUS;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self.lines.recv_timeout(left).unwrap_or_else(|_| panic!("exo-supervisor never said {needle:?}"));
            self.seen.push(line.clone());
            if line.contains(needle) {
                return line;
            }
        }
    }

    fn stop(mut self) -> std::process::ExitStatus {
        kill(Pid::from_raw(self.child.id() as i32), Signal::SIGTERM).unwrap();
        self.child.wait().unwrap()
    }
}

/// Commands other than the watch a client may send.
fn commands(fake: &FakeDaemon) -> Vec<Command> {
    fake.commands().into_iter().filter(|c| c.kind() != Ok(CommandKind::Watch)).collect()
}

fn stops_from_supervisor(cmds: &[Command]) -> usize {
    cmds.iter().filter(|c| c.kind() == Ok(CommandKind::Stop) && c.origin() == "exo-supervisor").count()
}

fn no_reset_fault(fake: &FakeDaemon) {
    let resets: Vec<_> = fake.commands().into_iter().filter(|c| c.kind() == Ok(CommandKind::ResetFault)).collect();
    assert!(resets.is_empty(), "nobody may send reset_fault: {resets:?}");
}

fn enabled() -> FakeOptions {
    FakeOptions { initial_mode: DaemonMode::Enabled, ..FakeOptions::default() }
}

fn wait_healthy(fake: &FakeDaemon) {
    assert!(
        fake.wait_until(GENEROUS, |d| d.heartbeats().last().is_some_and(|h| h.is_healthy())),
        "no healthy heartbeat"
    );
}

#[test]
fn a_healthy_run_sends_no_command_and_a_healthy_100hz_heartbeat() {
    let domain = Domain::isolated("sup_healthy");
    let dir = test_dir("healthy");
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut sup = Supervisor::start(&domain, &write_config(&dir, 2000), &[]);
    sup.wait_for_line("exod connected");
    wait_healthy(&fake);
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().len() >= 10), "{} heartbeats", fake.heartbeats().len());
    let hbs = fake.heartbeats();
    assert!(hbs.windows(2).all(|w| w[1].sequence > w[0].sequence), "heartbeat sequence increases");
    assert!(hbs.windows(2).all(|w| w[1].monotonic_ns > w[0].monotonic_ns));
    let last = hbs.last().unwrap();
    assert!(last.is_healthy() && last.has_current_protocol());
    assert!(last.last_seen_exod_sequence > 0 && last.last_seen_exod_sequence <= fake.last_sequence());
    assert!(commands(&fake).is_empty(), "a healthy supervisor sends nothing: {:?}", fake.commands());
    assert!(sup.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A degraded logger is a notice in the supervisor's log (and its systemd status), never a
/// reason to stop: the black box is not part of the safety function.
#[test]
fn a_degraded_logger_is_a_notice_not_a_stop() {
    let domain = Domain::isolated("sup_logger");
    let dir = test_dir("logger");
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut sup = Supervisor::start(&domain, &write_config(&dir, 2000), &[]);
    sup.wait_for_line("exod connected");
    let mut l = exo_ipc_types::LoggerStatus::new();
    l.set_health(exo_ipc_types::LoggerHealth::Degraded, "No space left on device (os error 28)");
    l.samples_dropped = 321;
    let logger = FakeLogger::spawn(&domain, l);
    let notice = sup.wait_for_line("NOTICE");
    assert!(notice.contains("logger: DEGRADED: No space left on device (os error 28): 321 samples"), "{notice}");
    l.set_health(exo_ipc_types::LoggerHealth::Healthy, "");
    l.samples_dropped = 400;
    logger.set(l);
    let back = sup.wait_for_line("exo-logger records again");
    assert!(back.contains("400 samples dropped in all"), "{back}");
    wait_healthy(&fake);
    assert!(fake.commands().is_empty(), "no Stop for a degraded logger: {:?}", fake.commands());
    assert!(sup.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_envelope_breach_sends_stop_and_latches_unhealthy() {
    let domain = Domain::isolated("sup_breach");
    let dir = test_dir("breach");
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut sup = Supervisor::start(&domain, &write_config(&dir, 2000), &[]);
    wait_healthy(&fake);
    fake.set_mutator(|s| s.joints[0].q = 2.5); // beyond q_max = 2.0 rad
    assert!(fake.wait_until(GENEROUS, |d| stops_from_supervisor(&d.commands()) >= 1), "no Stop from the supervisor");
    sup.wait_for_line("BREACH");
    sup.wait_for_line("range of motion");
    sup.wait_for_line("accepted");
    fake.clear_mutator();
    let n = fake.heartbeats().len();
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().len() >= n + 20));
    assert!(fake.heartbeats()[n..].iter().all(|h| !h.is_healthy()), "latched: unhealthy after the breach is gone");
    no_reset_fault(&fake);
    assert!(sup.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_state_with_torque_on_sends_stop_and_latches() {
    let domain = Domain::isolated("sup_deadline");
    let dir = test_dir("deadline");
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut sup = Supervisor::start(&domain, &write_config(&dir, 100), &[]);
    wait_healthy(&fake);
    assert!(commands(&fake).is_empty());
    fake.pause(); // exod's loop hangs; its command socket still answers
    assert!(fake.wait_until(GENEROUS, |d| stops_from_supervisor(&d.commands()) >= 1), "no Stop after the deadline");
    sup.wait_for_line("DEADLINE MISSED");
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().last().is_some_and(|h| !h.is_healthy())));
    fake.resume();
    let n = fake.heartbeats().len();
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().len() >= n + 20));
    assert!(fake.heartbeats()[n..].iter().all(|h| !h.is_healthy()), "still latched after the samples returned");
    no_reset_fault(&fake);
    assert!(sup.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_restarted_supervisor_keeps_its_latch_and_never_resets_anything() {
    let domain = Domain::isolated("sup_restart");
    let dir = test_dir("restart");
    let config = write_config(&dir, 2000);
    let latch = dir.join("latch");
    let latch_arg = latch.to_str().unwrap();
    let fake = FakeDaemon::spawn(&domain, enabled());

    let mut first = Supervisor::start(&domain, &config, &["--latch-file", latch_arg]);
    wait_healthy(&fake);
    fake.set_mutator(|s| s.joints[0].torque_command = 40.0);
    assert!(fake.wait_until(GENEROUS, |d| stops_from_supervisor(&d.commands()) >= 1));
    first.wait_for_line("motor torque");
    assert!(latch.exists(), "the latch is persisted");
    assert!(first.stop().success());
    fake.clear_mutator();

    // The fault is gone and exod healthy; a new supervisor must still not clear anything.
    let n = fake.heartbeats().len();
    let mut second = Supervisor::start(&domain, &config, &["--latch-file", latch_arg]);
    second.wait_for_line("starting LATCHED");
    second.wait_for_line("exod connected");
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().len() >= n + 30));
    let after: Vec<_> = fake.heartbeats()[n..].to_vec();
    assert!(after.iter().all(|h| !h.is_healthy()), "the restarted supervisor reports the latched fault");
    no_reset_fault(&fake);
    assert!(second.stop().success());

    // Only an operator clears it.
    let out = Process::new(env!("CARGO_BIN_EXE_exo-supervisor"))
        .args(["clear-latch", "--latch-file", latch_arg])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!latch.exists());
    let third = Supervisor::start(&domain, &config, &["--latch-file", latch_arg]);
    wait_healthy(&fake);
    no_reset_fault(&fake);
    assert!(third.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Samples whose session is not the lock holder's (a forged or stray publisher) are not judged
/// and do not count as exod being alive: the supervisor says so, and with torque possibly on
/// the silence of the real exod is a missed deadline and a Stop.
#[test]
fn samples_of_a_foreign_session_are_ignored_and_count_as_silence() {
    let domain = Domain::isolated("sup_foreign");
    let dir = test_dir("foreign");
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut sup = Supervisor::start(&domain, &write_config(&dir, 100), &[]);
    wait_healthy(&fake);
    // From now on every sample claims another session, and one far outside the envelope.
    fake.set_mutator(|s| {
        s.session ^= 0x5a5a;
        s.joints[0].q = 99.0;
    });
    sup.wait_for_line("IGNORING samples of session");
    assert!(fake.wait_until(GENEROUS, |d| stops_from_supervisor(&d.commands()) >= 1), "no Stop");
    sup.wait_for_line("DEADLINE MISSED");
    assert!(!sup.seen.iter().any(|l| l.contains("BREACH")), "a foreign sample was judged: {:?}", sup.seen);
    assert!(sup.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under systemd (`StateDirectory=exo-supervisor` sets `$STATE_DIRECTORY`) the latch is kept
/// there without any `latch_file`: a supervisor that crashed (SIGKILL) after latching comes back
/// latched.
#[test]
fn under_systemd_a_crashed_supervisor_comes_back_latched() {
    let domain = Domain::isolated("sup_statedir");
    let dir = test_dir("statedir");
    let config = write_config(&dir, 2000);
    let state = dir.join("state");
    std::fs::create_dir_all(&state).unwrap();
    let env = [("STATE_DIRECTORY", state.as_path())];
    let fake = FakeDaemon::spawn(&domain, enabled());
    let mut first = Supervisor::start_with_env(&domain, &config, &[], &env);
    wait_healthy(&fake);
    fake.set_mutator(|s| s.joints[0].torque_command = 40.0);
    first.wait_for_line("LATCHED");
    let t0 = Instant::now();
    while !state.join("latch").exists() {
        assert!(t0.elapsed() < GENEROUS, "the latch is written to $STATE_DIRECTORY");
        std::thread::sleep(Duration::from_millis(5));
    }
    first.child.kill().unwrap(); // SIGKILL: no orderly end
    first.child.wait().unwrap();
    fake.clear_mutator();

    let n = fake.heartbeats().len();
    let mut second = Supervisor::start_with_env(&domain, &config, &[], &env);
    second.wait_for_line("starting LATCHED");
    assert!(fake.wait_until(GENEROUS, |d| d.heartbeats().len() >= n + 30));
    assert!(fake.heartbeats()[n..].iter().all(|h| !h.is_healthy()), "the restarted supervisor is still latched");
    no_reset_fault(&fake);
    assert!(second.stop().success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_config_is_rejected_naming_file_and_key() {
    let dir = test_dir("badcfg");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[supervisor.envelope]\nstiffness = 100.0\nmax_deflection = -1\n").unwrap();
    let out = Process::new(env!("CARGO_BIN_EXE_exo-supervisor")).arg("run").arg("--config").arg(&cfg).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("supervisor.envelope.max_deflection"), "{err}");

    std::fs::write(&cfg, "[supervisor]\ntypo_key = 1\n").unwrap();
    let out = Process::new(env!("CARGO_BIN_EXE_exo-supervisor"))
        .arg("check-config")
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("typo_key"));

    let out = Process::new(env!("CARGO_BIN_EXE_exo-supervisor")).arg("check-config").output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("K = 114.59"));
    let _ = std::fs::remove_dir_all(&dir);
}
