//! exo-logger end to end: the real binary as a child process against the fake exod, each
//! test in its own `Domain::isolated` (runtime directory and prefix) and its own directory.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::time::{Duration, Instant};

use exo_client_common::fake::{FakeDaemon, FakeOptions};
use exo_client_common::json::GapKind;
use exo_ipc_types::bus;
use exo_ipc_types::domain::Domain;
use exo_logger::verify;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// Guard against a hang, not a performance assertion.
const GENEROUS: Duration = Duration::from_secs(120);

fn test_dir(label: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "exo-logger-{label}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

struct Logger {
    child: Child,
    lines: Receiver<String>,
    /// The thread reading the child's stderr: it ends at EOF, when the child has exited.
    reader: std::thread::JoinHandle<()>,
    seen: Vec<String>,
}

impl Logger {
    fn start(dir: &Path, domain: &Domain, extra: &[&str]) -> Logger {
        let mut child = Command::new(env!("CARGO_BIN_EXE_exo-logger"))
            .args(["record", "--dir"])
            .arg(dir)
            .args(["--prefix", domain.ns().prefix(), "--exod-config", "/dev/null"])
            .arg("--runtime-dir")
            .arg(domain.runtime_dir())
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn exo-logger");
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = mpsc::channel();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[exo-logger] {line}");
                let _ = tx.send(line);
            }
        });
        let mut logger = Logger { child, lines, reader, seen: Vec::new() };
        logger.wait_for_line("recording");
        logger
    }

    fn wait_for_line(&mut self, needle: &str) -> String {
        if let Some(l) = self.seen.iter().find(|l| l.contains(needle)) {
            return l.clone();
        }
        let deadline = Instant::now() + GENEROUS;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self.lines.recv_timeout(left).unwrap_or_else(|_| panic!("exo-logger never said {needle:?}"));
            self.seen.push(line.clone());
            if line.contains(needle) {
                return line;
            }
        }
    }

    fn signal(&self, sig: Signal) {
        kill(Pid::from_raw(self.child.id() as i32), sig).expect("signal exo-logger");
    }

    /// SIGTERM, then the exit status and every line the logger printed: the reader is joined
    /// (it reads to EOF, which comes when the logger has exited), so no last line is missed.
    fn stop(mut self) -> (std::process::ExitStatus, Vec<String>) {
        self.signal(Signal::SIGTERM);
        let status = self.child.wait().unwrap();
        self.reader.join().expect("the stderr reader");
        let mut seen = self.seen;
        seen.extend(self.lines.try_iter());
        (status, seen)
    }
}

fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

fn wait_published(fake: &FakeDaemon, n: u64) {
    assert!(fake.wait_until(GENEROUS, |d| d.published() >= n), "fake exod published only {}", fake.published());
}

#[test]
fn ten_seconds_at_1khz_lose_nothing_while_other_subscribers_come_and_go() {
    let domain = Domain::isolated("logger_10s");
    let dir = test_dir("10s");
    let logger = Logger::start(&dir, &domain, &[]);
    const N: u64 = 10_000;
    let fake =
        FakeDaemon::spawn(&domain, FakeOptions { joint_count: 2, max_samples: Some(N), ..FakeOptions::default() });

    // Another client attaches and detaches all the time: each connect/disconnect costs the
    // publisher shared-memory setup in its send().
    let done = Arc::new(AtomicBool::new(false));
    let churn = {
        let done = Arc::clone(&done);
        let domain = domain.clone();
        std::thread::spawn(move || {
            let node = bus::create_node("churn", &domain).unwrap();
            let ns = domain.ns();
            let mut cycles = 0u64;
            while !done.load(Ordering::SeqCst) {
                let sub =
                    bus::open_state_subscriber(&node, ns, if cycles.is_multiple_of(2) { 4096 } else { 8 }).unwrap();
                std::thread::sleep(Duration::from_millis(20));
                while let Ok(Some(_)) = sub.receive() {}
                drop(sub);
                std::thread::sleep(Duration::from_millis(5));
                cycles += 1;
            }
            cycles
        })
    };
    wait_published(&fake, N);
    done.store(true, Ordering::SeqCst);
    let churn_cycles = churn.join().unwrap();
    assert!(churn_cycles > 10, "the other subscriber came and went {churn_cycles} times");
    let (status, _) = logger.stop();
    assert!(status.success(), "exo-logger exit status {status}");

    let files = mcap_files(&dir);
    assert_eq!(files.len(), 1, "{files:?}");
    let c = verify::read(&files[0]).unwrap();
    assert!(c.complete, "closed properly: {:?}", c.damage);
    let seqs: Vec<u64> = c.states.iter().map(|s| s.state.sequence).collect();
    assert_eq!(seqs.len() as u64, N, "every sample recorded");
    assert!(seqs.iter().copied().eq(1..=N), "in order, contiguous from 1");
    assert!(c.gaps.is_empty(), "no gap records: {:?}", c.gaps);
    let r = verify::report(&c);
    assert_eq!((r.lost, r.gaps, r.sequence_lost, r.sessions), (0, 0, 0, 1));
    assert!(c.events >= 1, "the daemon_started event");
    assert_eq!(c.states[0].state.joints.len(), 2);
    assert_eq!(c.states[0].publish_time, c.states[0].state.monotonic_ns, "publish time = exod's monotonic time");
    assert!(c.states[0].log_time > 1_600_000_000_000_000_000, "log time = wall-clock receipt time");
    let meta = &c.metadata["exo-logger"];
    assert_eq!(meta["ipc_protocol_version"], exo_ipc_types::PROTOCOL_VERSION.to_string());
    assert_eq!(meta["prefix"], domain.ns().prefix());
    assert!(meta.contains_key("start_time_utc") && meta.contains_key("logger_version"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn after_sigkill_verify_reads_back_the_completed_chunks() {
    let domain = Domain::isolated("logger_kill");
    let dir = test_dir("kill");
    let mut logger = Logger::start(&dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions::default());
    wait_published(&fake, 1500);
    // Killed once it has completed two chunks (as a reader of the growing file sees them).
    let start = Instant::now();
    let two_chunks =
        |dir: &Path| mcap_files(dir).first().and_then(|f| verify::read(f).ok()).is_some_and(|c| c.chunks >= 2);
    while !two_chunks(&dir) {
        assert!(start.elapsed() < GENEROUS, "exo-logger never completed two chunks");
        std::thread::sleep(Duration::from_millis(20));
    }
    logger.signal(Signal::SIGKILL);
    logger.child.wait().unwrap();
    let published = fake.published();

    let files = mcap_files(&dir);
    assert_eq!(files.len(), 1);
    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("verify").arg(&files[0]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    eprintln!("{text}");
    assert_eq!(out.status.code(), Some(1), "a truncated file: exit status 1");
    assert!(text.contains("status: TRUNCATED"), "{text}");
    let samples: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("samples: "))
        .and_then(|n| n.trim().parse().ok())
        .expect("a samples line");
    assert!(samples >= 100 && samples <= published, "recovered {samples} of {published}");
    assert!(text.contains("lost samples: 0"), "{text}");

    let c = verify::read(&files[0]).unwrap();
    assert!(!c.complete);
    assert!(c.chunks >= 2, "several complete chunks: {}", c.chunks);
    assert!(c.metadata.contains_key("exo-logger"));
    let seqs: Vec<u64> = c.states.iter().map(|s| s.state.sequence).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "the recovered samples are contiguous");
    assert_eq!(seqs.len() as u64, samples);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn exod_restart_is_a_new_session_and_its_silence_a_discontinuity() {
    let domain = Domain::isolated("logger_restart");
    let dir = test_dir("restart");
    let mut logger = Logger::start(&dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { max_samples: Some(500), ..FakeOptions::default() });
    wait_published(&fake, 500);
    logger.wait_for_line("exod stopped or restarting");
    fake.restart();
    wait_published(&fake, 1000);
    let (status, lines) = logger.stop();
    assert!(status.success());
    assert!(
        lines.iter().any(|l| l.contains("1000 samples") && l.contains("0 lost") && l.contains("1 exod restarts")),
        "{lines:?}"
    );

    let files = mcap_files(&dir);
    let c = verify::read(&files[0]).unwrap();
    assert!(c.complete);
    assert_eq!(c.states.len(), 1000);
    let kinds: Vec<GapKind> = c.gaps.iter().map(|g| g.kind).collect();
    assert_eq!(kinds, vec![GapKind::Discontinuity, GapKind::Restart]);
    assert_eq!((c.gaps[1].after_sequence, c.gaps[1].next_sequence, c.gaps[1].lost), (500, Some(1), 0));
    assert!(c.gaps[0].silent_ms.unwrap() >= 1000);
    let r = verify::report(&c);
    assert_eq!((r.sessions, r.gaps, r.lost, r.discontinuities, r.sequence_lost), (2, 0, 0, 1, 0));
    assert!(c.events >= 2, "both daemon_started events");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Samples whose session is not the one of the exod holding the prefix lock (a forged or
/// stray publisher) are not recorded as state; the file says how many were rejected, and
/// `verify` does not pass it silently.
#[test]
fn samples_of_a_foreign_session_are_rejected_and_verify_reports_them() {
    let domain = Domain::isolated("logger_foreign");
    let dir = test_dir("foreign");
    let logger = Logger::start(&dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { max_samples: Some(1000), ..FakeOptions::default() });
    fake.set_mutator(|s| {
        if (401..=500).contains(&s.sequence) {
            s.session = 0x0bad_5e55_1017;
        }
    });
    wait_published(&fake, 1000);
    let (status, lines) = logger.stop();
    assert!(status.success());
    assert!(lines.iter().any(|l| l.contains("REJECTING samples of session 00000bad5e551017")), "{lines:?}");

    let files = mcap_files(&dir);
    let c = verify::read(&files[0]).unwrap();
    assert_eq!(c.states.len(), 900, "the 100 foreign samples are not in exo/state");
    assert!(c.states.iter().all(|s| s.state.session == format!("{:016x}", fake.session())));
    let r = verify::report(&c);
    assert_eq!(r.foreign, 100, "{:?}", c.gaps);
    assert!(r.has_foreign());
    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("verify").arg(&files[0]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains("FOREIGN: 100 samples/events not from the exod holding the prefix lock"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rotation_by_time_splits_the_stream_without_losing_a_sample() {
    let domain = Domain::isolated("logger_rotate");
    let dir = test_dir("rotate");
    let logger = Logger::start(&dir, &domain, &["--rotate-s", "1"]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { max_samples: Some(3000), ..FakeOptions::default() });
    wait_published(&fake, 3000);
    let (status, _) = logger.stop();
    assert!(status.success());
    let files = mcap_files(&dir);
    assert!(files.len() >= 3, "rotated: {files:?}");
    let mut all = Vec::new();
    for f in &files {
        let c = verify::read(f).unwrap();
        assert!(c.complete, "{} closed properly", f.display());
        assert!(c.metadata.contains_key("exo-logger"), "every file has its metadata");
        all.extend(c.states.iter().map(|s| s.state.sequence));
    }
    assert!(all.iter().copied().eq(1..=3000), "contiguous across files");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn export_writes_one_csv_row_per_sample_and_python_mcap_decodes_the_file() {
    let domain = Domain::isolated("logger_export");
    let dir = test_dir("export");
    let logger = Logger::start(&dir, &domain, &[]);
    let fake =
        FakeDaemon::spawn(&domain, FakeOptions { joint_count: 2, max_samples: Some(1000), ..FakeOptions::default() });
    wait_published(&fake, 1000);
    let (status, _) = logger.stop();
    assert!(status.success());
    let file = mcap_files(&dir).remove(0);

    let ok = Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("verify").arg(&file).output().unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{text}");
    assert!(text.contains("status: complete") && text.contains("samples: 1000") && text.contains("gaps: 0"), "{text}");

    let csv = dir.join("out.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger"))
        .arg("export")
        .arg(&file)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let body = std::fs::read_to_string(&csv).unwrap();
    let mut lines = body.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..5], &["t_s", "seq", "monotonic_ns", "mode", "fault_bits"]);
    for col in
        ["j0_q", "j0_theta", "j0_q_r", "j0_e1", "j0_torque", "j0_s", "j0_z0_hat", "j0_eta0_hat", "j0_tracking", "j1_q"]
    {
        assert!(header.contains(&col), "column {col}");
    }
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 1000);
    assert!(rows.iter().all(|r| r.len() == header.len()));
    assert_eq!(rows[0][0], "0");
    assert_eq!(rows[999][1], "1000");
    let q_col = header.iter().position(|c| *c == "j0_q").unwrap();
    let q: f64 = rows[10][q_col].parse().unwrap();
    assert!(q.is_finite() && q.abs() < 1.0, "q in rad: {q}");

    // The reference Python reader, without any of our code.
    // Never skipped: tests/run-all.sh installs the package.
    let has_mcap = Command::new("python3").args(["-c", "import mcap"]).status().is_ok_and(|s| s.success());
    assert!(
        has_mcap,
        "the Python check needs `python3 -c 'import mcap'` (pip install mcap lz4, as tests/run-all.sh does)"
    );
    let script = r#"
import json, sys
from mcap.reader import make_reader
counts = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert "start_time_utc" in meta["exo-logger"], meta
    for schema, channel, message in reader.iter_messages():
        assert schema.encoding == "jsonschema", schema.encoding
        assert json.loads(schema.data)["type"] == "object"
        assert channel.message_encoding == "json"
        obj = json.loads(message.data)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.topic == "exo/state":
            assert len(obj["joints"]) == 2
            assert message.publish_time == obj["monotonic_ns"]
print(json.dumps(counts, sort_keys=True))
"#;
    let out = Command::new("python3").arg("-c").arg(script).arg(&file).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "python mcap reader failed: {}{stdout}", String::from_utf8_lossy(&out.stderr));
    let counts: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(counts["exo/state"], 1000);
    assert!(counts["exo/events"].as_u64().unwrap() >= 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_gets_a_message_and_a_non_zero_status() {
    let dir = test_dir("bad");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"this is not an mcap file").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("verify").arg(&junk).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an MCAP file"));

    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger")).args(["verify", "/nonexistent/x.mcap"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.mcap"));

    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger"))
        .args(["record", "--dir", "/tmp", "--rotate-s", "x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));

    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger"))
        .args(["record", "--dir", "/tmp", "--exod-config", "/nonexistent/exod.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read --exod-config"));
    let _ = std::fs::remove_dir_all(&dir);
}
