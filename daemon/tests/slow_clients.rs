//! Fault-injection case 18: the logger or a monitor killed or made slow. exod's control thread
//! never calls iceoryx2 (the bus thread publishes), and the state service overflows safely (a
//! full subscriber queue loses its own oldest sample, the publisher never waits), so neither a
//! subscriber that never takes its samples nor one SIGKILLed while holding samples may slow the
//! loop, cost another subscriber a sample, or make exod lose one.
//!
//! Needs the exo-logger binary next to exod (`target/release/exo-logger`, built by `cargo test
//! --workspace --release`; or `cargo build --release -p exo-logger` before `-p exo-daemon`), or
//! its path in `EXO_LOGGER`.

use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::domain::Domain;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The environment variable that makes [`subscriber_process`] the victim subscriber.
const VICTIM_PREFIX_ENV: &str = "EXO_TEST_VICTIM_PREFIX";
/// ... and the runtime directory it subscribes in.
const VICTIM_DIR_ENV: &str = "EXO_TEST_VICTIM_DIR";

fn logger_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("EXO_LOGGER") {
        return PathBuf::from(p);
    }
    // target/release/deps/slow_clients-HASH -> target/release/exo-logger
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(Path::parent).map(|d| d.join("exo-logger")).unwrap();
    assert!(
        path.exists(),
        "case 18 needs {}: build it with `cargo build --release -p exo-logger` (or set EXO_LOGGER)",
        path.display()
    );
    path
}

/// Killed or ended when the test ends, however it ends.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn kill(child: &Child, sig: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), sig).unwrap();
}

/// Lines of a child's pipe, forwarded to the test's stderr and a channel.
fn lines(pipe: impl std::io::Read + Send + 'static, who: &'static str) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(pipe).lines().map_while(Result::ok) {
            eprintln!("[{who}] {line}");
            let _ = tx.send(line);
        }
    });
    rx
}

fn wait_line(rx: &mpsc::Receiver<String>, needle: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) if l.contains(needle) => return,
            Ok(_) => {}
            Err(_) => panic!("never saw {needle:?}"),
        }
    }
}

/// Not a test of its own (ignored: libtest lists it as skipped, never as passed): the subscriber
/// process that [`slow_and_killed_subscribers_cost_exod_and_the_logger_nothing`] starts (this
/// test binary again, `--ignored --exact subscriber_process`, [`VICTIM_PREFIX_ENV`] set) and
/// SIGKILLs. It keeps taking samples and always holds as many as it may borrow, so it dies
/// holding shared-memory slots.
#[test]
#[ignore = "the SIGKILLed subscriber of case 18, started by slow_and_killed_subscribers_cost_exod_and_the_logger_nothing"]
fn subscriber_process() {
    let prefix = std::env::var(VICTIM_PREFIX_ENV).expect(
        "run by slow_and_killed_subscribers_cost_exod_and_the_logger_nothing, which sets EXO_TEST_VICTIM_PREFIX",
    );
    let dir = std::env::var(VICTIM_DIR_ENV).expect("and EXO_TEST_VICTIM_DIR");
    let domain = Domain::new(dir, Namespace::new(prefix).unwrap()).unwrap();
    let node = bus::create_node("exod-test-victim", &domain).unwrap();
    let sub = bus::open_state_subscriber(&node, domain.ns(), 64).unwrap();
    let mut held = Vec::new();
    let mut announced = false;
    loop {
        if held.len() == bus::qos::STATE_SUBSCRIBER_MAX_BORROWED {
            held.remove(0);
        }
        match sub.receive().unwrap() {
            Some(s) => held.push(s),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
        if !announced && held.len() == bus::qos::STATE_SUBSCRIBER_MAX_BORROWED {
            println!("victim: holding {} samples", held.len());
            announced = true;
        }
    }
}

/// Case 18. exo-logger records; exod runs 6 s on the simulated rig (auto_start); a subscriber in
/// this process never takes a sample (its 4096-sample queue stays full), another takes the
/// four it may borrow and holds them for good, and a subscriber process is SIGKILLed a second
/// into the run while holding four. Then: the logger's file has every sequence from 1 to exod's
/// last cycle, contiguous (0 lost, no gap record); exod's lost_samples is 0, no fault latched,
/// and every period boundary of the run either ran a cycle or was counted as missed.
#[test]
fn slow_and_killed_subscribers_cost_exod_and_the_logger_nothing() {
    let logger = logger_binary();
    let label = "slowclients";
    let domain = Domain::isolated(label);
    let prefix = domain.ns().prefix().to_owned();
    let dir = std::env::temp_dir().join(format!("exod-test-{}-{label}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("log")).unwrap();
    // The overrun stop at a load-tolerant limit: this test is about the clients, and the loop's
    // own timing on a loaded test machine is tested elsewhere (daemon/tests/run.rs).
    let text = exo_daemon::config::DEFAULT_CONFIG
        .replace("prefix = \"exo\"", &format!("prefix = \"{prefix}\""))
        .replace("overrun_limit = 10", "overrun_limit = 1000000")
        .replace(
            "[paths]\n",
            &format!(
                "[paths]\nruntime_dir = {:?}\nstate_dir = {:?}\n",
                domain.runtime_dir().display().to_string(),
                dir.join("state").display().to_string()
            ),
        );
    let cfg = dir.join("exod.toml");
    std::fs::write(&cfg, text).unwrap();
    let ns = domain.ns().clone();
    let stats = dir.join("stats.json");

    let mut rec = Process::new(&logger)
        .args(["record", "--dir"])
        .arg(dir.join("log"))
        .args(["--prefix", &prefix, "--exod-config"])
        .arg(&cfg)
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("exo-logger starts");
    let rec_lines = lines(rec.stderr.take().unwrap(), "exo-logger");
    let mut rec = Running(rec);
    wait_line(&rec_lines, "recording");

    let duration_s = 6u64;
    let mut args = vec!["run".to_string(), "--duration".into(), duration_s.to_string(), "--stats-json".into()];
    args.push(stats.to_str().unwrap().into());
    if !nix::unistd::geteuid().is_root() {
        args.push("--no-rt".into());
    }
    let mut exod = Running(
        Process::new(env!("CARGO_BIN_EXE_exod"))
            .args(&args)
            .arg("--config")
            .arg(&cfg)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("exod starts"),
    );

    let node = bus::create_node("exod-test-slow", &domain).unwrap();
    let t0 = Instant::now();
    let (never, hoarder) = loop {
        match (bus::open_state_subscriber(&node, &ns, 4096), bus::open_state_subscriber(&node, &ns, 16)) {
            (Ok(a), Ok(b)) => break (a, b),
            _ if t0.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(20)),
            _ => panic!("exod's state service never appeared"),
        }
    };
    let mut hoard = Vec::new();
    while hoard.len() < bus::qos::STATE_SUBSCRIBER_MAX_BORROWED {
        match hoarder.receive().unwrap() {
            Some(s) => hoard.push(s),
            None => std::thread::sleep(Duration::from_millis(1)),
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "exod publishes nothing");
    }

    let mut victim = Process::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "subscriber_process", "--nocapture", "--test-threads", "1"])
        .env(VICTIM_PREFIX_ENV, &prefix)
        .env(VICTIM_DIR_ENV, domain.runtime_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("the victim subscriber starts");
    let victim_lines = lines(victim.stdout.take().unwrap(), "victim");
    let mut victim = Running(victim);
    wait_line(&victim_lines, "victim: holding");
    std::thread::sleep(Duration::from_secs(1));
    kill(&victim.0, nix::sys::signal::Signal::SIGKILL);
    let _ = victim.0.wait();
    // Looked at, not taken: the slow subscriber's queue is filling.
    assert!(never.has_samples().unwrap(), "the slow subscriber is connected");

    let status = exod.0.wait().unwrap();
    assert!(status.success(), "exod exit status {status}");
    // The logger drains its subscriber once more when it stops: every sample exod published
    // before it exited is in that queue.
    kill(&rec.0, nix::sys::signal::Signal::SIGTERM);
    let rec_status = rec.0.wait().unwrap();
    assert!(rec_status.success(), "exo-logger exit status {rec_status}");
    drop(hoard);

    let st: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    let (cycles, overruns) = (st["cycles"].as_u64().unwrap(), st["overruns"].as_u64().unwrap());
    assert_eq!(st["lost_samples"].as_u64(), Some(0), "exod lost no sample: {st}");
    assert_eq!(st["fault_bits"].as_u64(), Some(0), "no fault: {st}");
    assert_eq!(st["allocations_in_loop"].as_u64(), Some(0), "{st}");
    assert!(cycles + overruns + 1 >= duration_s * 1000, "{cycles} cycles + {overruns} missed < {duration_s} s: {st}");

    let files: Vec<PathBuf> = std::fs::read_dir(dir.join("log"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let verify = Process::new(&logger).arg("verify").arg(&files[0]).output().unwrap();
    let report = String::from_utf8_lossy(&verify.stdout);
    eprintln!("{report}");
    assert!(verify.status.success(), "the file is complete: {report}");
    assert!(report.contains("lost samples: 0"), "{report}");
    let csv = dir.join("state.csv");
    let export = Process::new(&logger).arg("export").arg(&files[0]).arg("--csv").arg(&csv).output().unwrap();
    assert!(export.status.success(), "{}", String::from_utf8_lossy(&export.stderr));
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut rows = text.lines();
    let seq_col = rows.next().unwrap().split(',').position(|c| c == "seq").expect("a seq column");
    let seqs: Vec<u64> = rows.map(|l| l.split(',').nth(seq_col).unwrap().parse().unwrap()).collect();
    assert_eq!(seqs.len() as u64, cycles, "one logged sample per cycle");
    assert!(seqs.iter().copied().eq(1..=cycles), "contiguous from 1 to {cycles}");
    eprintln!("case 18: {cycles} cycles, {overruns} missed periods, all {} samples logged in order", seqs.len());
    let _ = std::fs::remove_dir_all(&dir);
}
