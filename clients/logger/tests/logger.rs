//! exo-logger end to end: the real binary as a child process against the fake exod, each
//! test in its own `Domain::isolated` (runtime directory and prefix) and its own directory.

use std::io::{BufRead, BufReader};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::time::{Duration, Instant};

use exo_client_common::fake::{FakeDaemon, FakeOptions};
use exo_client_common::json::{self, GapKind};
use exo_ipc_types::bus;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::LoggerStatus;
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
    reader: Option<std::thread::JoinHandle<()>>,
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
                // The receiver may be gone (a test that ended early): keep reading to EOF.
                let _ = tx.send(line);
            }
        });
        let mut logger = Logger { child, lines, reader: Some(reader), seen: Vec::new() };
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

    /// SIGTERM, then the exit status and every line it wrote (read to EOF).
    fn stop(self) -> (std::process::ExitStatus, Vec<String>) {
        self.signal(Signal::SIGTERM);
        self.wait()
    }

    /// Waits for the exit; the exit status and every line it wrote (read to EOF).
    fn wait(mut self) -> (std::process::ExitStatus, Vec<String>) {
        let status = self.child.wait().unwrap();
        if let Some(reader) = self.reader.take() {
            reader.join().expect("the stderr reader");
        }
        let mut seen = std::mem::take(&mut self.seen);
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

/// `exo-logger verify FILE`: exit status and stdout.
fn verify_cmd(file: &Path) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("verify").arg(file).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!("{text}");
    (out.status.code(), text)
}

/// The number after `prefix` on a line of `text`.
fn number_after(text: &str, prefix: &str) -> u64 {
    text.lines()
        .find_map(|l| l.strip_prefix(prefix))
        .and_then(|n| n.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no {prefix:?} line in {text}"))
}

/// Waits until `file` holds `n` state samples (what a SIGKILL cannot take away any more).
fn wait_in_file(file: &Path, n: usize) {
    let t = Instant::now();
    loop {
        let held = verify::read(file).map(|c| c.states.len()).unwrap_or(0);
        if held >= n {
            return;
        }
        assert!(t.elapsed() < GENEROUS, "{} holds {held} of {n} samples", file.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `exo-logger recover INPUT --out OUT`.
fn recover_cmd(input: &Path, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_exo-logger")).arg("recover").arg(input).arg("--out").arg(out).output().unwrap()
}

/// The Python checks are never skipped: tests/run-all.sh installs the package.
fn assert_python_mcap() {
    let has_mcap = Command::new("python3").args(["-c", "import mcap, jsonschema"]).status().is_ok_and(|s| s.success());
    assert!(
        has_mcap,
        "the Python check needs `python3 -c 'import mcap, jsonschema'` (pip install mcap jsonschema, as tests/run-all.sh does)"
    );
}

/// How the reference Python reader reads a file.
#[derive(Clone, Copy, PartialEq, Eq)]
enum PyRead {
    /// `make_reader`, through the summary and its index (a finished or recovered file).
    Indexed,
    /// `NonSeekingReader`, record by record, to the end of the file (any file, also one whose
    /// logger was killed: it ends after its last complete chunk).
    Linear,
}

/// The reference Python reader on `file`, without any of our code: per topic, the messages
/// decoded (each one's JSON parsed and validated against the JSON schema embedded in the file
/// by the reference validator, `jsonschema`; a state's publish_time its `monotonic_ns`), under
/// `state_joints` the joint counts the state messages hold, under `schemas` the schemas used.
/// Indexed, it also checks the summary's statistics and the recording's metadata; linear, it
/// says under `ended` whether the file ended with its footer or at a cut (EOF).
fn python_counts(file: &Path, how: PyRead) -> serde_json::Value {
    assert_python_mcap();
    let script = r#"
import json, sys
import jsonschema
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
counts, joints, validators = {}, set(), {}

def check(schema, channel, message):
    assert schema.encoding == "jsonschema", schema.encoding
    assert channel.message_encoding == "json"
    if schema.id not in validators:
        s = json.loads(schema.data)
        assert s["type"] == "object" and s["title"] == schema.name, s
        jsonschema.Draft7Validator.check_schema(s)
        validators[schema.id] = jsonschema.Draft7Validator(s)
    obj = json.loads(message.data)
    validators[schema.id].validate(obj)
    counts[channel.topic] = counts.get(channel.topic, 0) + 1
    if channel.topic == "exo/state":
        joints.add(len(obj["joints"]))
        assert message.publish_time == obj["monotonic_ns"]

with open(sys.argv[1], "rb") as f:
    if sys.argv[2] == "indexed":
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "no summary"
        assert summary.chunk_indexes, "no chunk index"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "start_time_utc" in meta["exo-logger"], meta
        for schema, channel, message in reader.iter_messages():
            check(schema, channel, message)
        by_id = {c.id: c.topic for c in summary.channels.values()}
        stats = {by_id[i]: n for i, n in summary.statistics.channel_message_counts.items()}
        assert stats == counts, (stats, counts)
        assert summary.statistics.message_count == sum(counts.values())
    else:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                check(schema, channel, message)
            counts["ended"] = "footer"
        except EndOfFile:
            counts["ended"] = "eof"
counts["state_joints"] = sorted(joints)
counts["schemas"] = sorted(v.schema["title"] for v in validators.values())
print(json.dumps(counts, sort_keys=True))
"#;
    let mode = if how == PyRead::Indexed { "indexed" } else { "linear" };
    let out = Command::new("python3").arg("-c").arg(script).arg(file).arg(mode).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python mcap reader on {}: {}{stdout}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim()).unwrap()
}

/// The Python snippet of docs/clients.md, as written there, run where `file` has the name it
/// opens: its output lines, `sequence q` per state message.
fn doc_snippet(file: &Path) -> Vec<(u64, f64)> {
    assert_python_mcap();
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/clients.md")).unwrap();
    let (_, rest) = doc.split_once("python3 - <<'EOF'\n").expect("the Python snippet in docs/clients.md");
    let (code, _) = rest.split_once("\nEOF\n").expect("the end of the Python snippet");
    let opens = code.split('"').find(|s| s.ends_with(".mcap")).expect("the file the snippet opens");
    let dir = test_dir("snippet");
    std::os::unix::fs::symlink(file, dir.join(opens)).unwrap();
    let out = Command::new("python3").arg("-c").arg(code).current_dir(&dir).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "the snippet of docs/clients.md: {}", String::from_utf8_lossy(&out.stderr));
    let _ = std::fs::remove_dir_all(&dir);
    stdout
        .lines()
        .map(|l| {
            let (seq, q) = l.split_once(' ').unwrap_or_else(|| panic!("not `sequence q`: {l:?}"));
            (seq.parse().unwrap(), q.parse().unwrap())
        })
        .collect()
}

/// Every schema embedded in `c` loads in Foxglove: the three, by name, none rejected by the
/// rules of its JSON-Schema loader.
fn assert_foxglove_loads(c: &verify::Contents) {
    let names: Vec<&str> = c.schemas.keys().map(String::as_str).collect();
    assert_eq!(names, ["exo.Event", "exo.Gap", "exo.StateSample"]);
    for (name, schema) in &c.schemas {
        assert_eq!(json::foxglove_schema_errors(schema), Vec::<String>::new(), "{name}");
    }
}

/// A SIGKILL loses only the chunk being built: once the stream pauses, every sample received
/// is in a closed chunk (the time-based close, `--chunk-ms`) and survives the kill. `verify`
/// reads the truncated file; `recover` makes it a complete, indexed file with the same
/// messages, which the reference Python reader decodes whole, every channel.
#[test]
fn after_sigkill_every_closed_chunk_survives_and_recover_completes_the_file() {
    let domain = Domain::isolated("logger_kill");
    let dir = test_dir("kill");
    let mut logger = Logger::start(&dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { joint_count: 2, ..FakeOptions::default() });
    wait_published(&fake, 1500);
    // A pause longer than the discontinuity timeout: a record on exo/gaps too.
    fake.pause();
    logger.wait_for_line("exod stopped or restarting");
    fake.resume();
    wait_published(&fake, 2500);
    fake.pause();
    let published = fake.published();
    let files = mcap_files(&dir);
    assert_eq!(files.len(), 1);
    wait_in_file(&files[0], published as usize);
    logger.signal(Signal::SIGKILL);
    let (status, _) = logger.wait();
    assert_eq!(status.signal(), Some(9));

    let (code, text) = verify_cmd(&files[0]);
    assert_eq!(code, Some(1), "a truncated file: exit status 1");
    assert!(text.contains("status: TRUNCATED"), "{text}");
    assert_eq!(number_after(&text, "samples: "), published, "every sample of a closed chunk");
    assert!(text.contains("lost samples: 0") && text.contains("discontinuities: 1"), "{text}");
    let c = verify::read(&files[0]).unwrap();
    assert!(!c.complete && c.chunks >= 2, "{} chunks", c.chunks);
    assert!(c.metadata.contains_key("exo-logger"));
    let seqs: Vec<u64> = c.states.iter().map(|s| s.state.sequence).collect();
    assert!(seqs.iter().copied().eq(1..=published), "contiguous from 1");
    assert!(c.events >= 1 && c.gaps.len() == 1, "{} events, {:?}", c.events, c.gaps);
    assert_foxglove_loads(&c);
    // The reference reader, linearly: every message of every channel of the killed file.
    let counts = python_counts(&files[0], PyRead::Linear);
    assert_eq!((counts["exo/state"].as_u64(), counts["exo/gaps"].as_u64()), (Some(published), Some(1)));
    assert_eq!(counts["exo/events"], c.events);
    assert_eq!(counts["ended"], "eof");
    assert_eq!(counts["schemas"], serde_json::json!(["exo.Event", "exo.Gap", "exo.StateSample"]));
    // ... while make_reader, which needs the summary, cannot read it (docs/clients.md).
    let probe = "import sys\nfrom mcap.reader import make_reader\ntry:\n    \
                 sum(1 for _ in make_reader(open(sys.argv[1], 'rb')).iter_messages())\nexcept Exception as e:\n    \
                 print(type(e).__name__)";
    let out = Command::new("python3").args(["-c", probe]).arg(&files[0]).output().unwrap();
    assert!(!String::from_utf8_lossy(&out.stdout).trim().is_empty(), "make_reader read a file without summary");
    let printed = doc_snippet(&files[0]);
    assert!(printed.iter().map(|p| p.0).eq(1..=published), "the snippet prints every sample of the killed file");
    // serde_json parses floats to within an ulp (no float_roundtrip feature).
    let same = |a: f64, b: f64| (a - b).abs() <= 1e-15 * a.abs().max(b.abs());
    assert!(printed.iter().zip(&c.states).all(|(p, s)| same(p.1, s.state.joints[0].q.0)), "and its q");

    let recovered = dir.join("recovered.mcap");
    let out = recover_cmd(&files[0], &recovered);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    assert!(said.contains("source: no footer") || said.contains("cut off"), "{said}");
    let (code, text) = verify_cmd(&recovered);
    assert_eq!(code, Some(0), "the recovered file is complete: {text}");
    let r = verify::read(&recovered).unwrap();
    assert_eq!(r.states.len(), c.states.len());
    assert!(r.states.iter().zip(&c.states).all(|(a, b)| a.state == b.state && a.log_time == b.log_time));
    assert_eq!((r.events, r.gaps.clone()), (c.events, c.gaps.clone()));
    assert_eq!(r.metadata["exo-logger"], c.metadata["exo-logger"], "the recording's metadata carried over");
    assert_eq!(r.metadata["exo-logger-recover"]["source_complete"], "false");
    assert_foxglove_loads(&r);
    // Never overwrites.
    let again = recover_cmd(&files[0], &recovered);
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("never overwrites"));

    let counts = python_counts(&recovered, PyRead::Indexed);
    assert_eq!(counts["exo/state"], published);
    assert_eq!(counts["exo/events"], c.events);
    assert_eq!(counts["exo/gaps"], 1);
    assert_eq!(counts["state_joints"], serde_json::json!([2]));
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

    let counts = python_counts(&file, PyRead::Indexed);
    assert_eq!(counts["exo/state"], 1000);
    assert!(counts["exo/events"].as_u64().unwrap() >= 1);
    assert_eq!(counts["state_joints"], serde_json::json!([2]), "only the meaningful joints");
    assert_eq!(counts["schemas"].as_array().map(Vec::len), Some(2), "state and events (no gap)");
    let linear = python_counts(&file, PyRead::Linear);
    assert_eq!((&linear["exo/state"], &linear["ended"]), (&counts["exo/state"], &serde_json::json!("footer")));
    assert_foxglove_loads(&verify::read(&file).unwrap());
    let printed = doc_snippet(&file);
    assert!(printed.iter().map(|p| p.0).eq(1..=1000), "the snippet prints every sample of a finished file");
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

fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

/// Runs a system command; its stdout, or why it failed.
fn sh(program: &str, args: &[&std::ffi::OsStr]) -> Result<String, String> {
    let out = Command::new(program).args(args).output().map_err(|e| format!("{program}: {e}"))?;
    if !out.status.success() {
        return Err(format!("{program} {args:?}: {}{}", out.status, String::from_utf8_lossy(&out.stderr)));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// A file system mounted for one test, unmounted (and its loop device freed) on drop.
struct Mounted(PathBuf);

impl Mounted {
    /// `mount -t tmpfs -o size=SIZE` on `dir`.
    fn tmpfs(dir: &Path, size: &str) -> Result<Mounted, String> {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
        let opts = format!("size={size},mode=0755");
        sh(
            "mount",
            &["-t".as_ref(), "tmpfs".as_ref(), "-o".as_ref(), opts.as_ref(), "tmpfs".as_ref(), dir.as_os_str()],
        )?;
        Ok(Mounted(dir.to_owned()))
    }

    /// The ext4 image `image` on a loop device, mounted on `dir` (its journal replayed, as at a
    /// boot after a power cut).
    fn image(image: &Path, dir: &Path) -> Result<Mounted, String> {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
        sh("mount", &["-o".as_ref(), "loop".as_ref(), image.as_os_str(), dir.as_os_str()])?;
        Ok(Mounted(dir.to_owned()))
    }
}

impl Drop for Mounted {
    fn drop(&mut self) {
        if let Err(e) = sh("umount", &[self.0.as_os_str()]) {
            eprintln!("cleanup: {e}");
        }
    }
}

// The tests that mount a file system need root. They are `#[ignore]`d, so that a plain `cargo
// test` lists them as ignored (skipped, with the reason), never as passed; tests/run-all.sh runs
// them as root with `cargo test -p exo-logger --test logger -- --ignored`.

/// A root-only test run without root fails, saying why.
fn need_root() {
    assert!(is_root(), "needs root (it mounts a file system): run as root, as tests/run-all.sh does in CI");
}

/// For a root-only test: its directory and a tmpfs of `size` mounted on `<dir>/fs`.
fn small_tmpfs(label: &str, size: &str) -> (PathBuf, PathBuf, Mounted) {
    need_root();
    let dir = test_dir(label);
    let fs = dir.join("fs");
    let mounted = Mounted::tmpfs(&fs, size).expect("mount a tmpfs");
    (dir, fs, mounted)
}

/// For a power-cut test: its directory, and an empty ext4 image in it mounted on `<dir>/disk`
/// through a loop device.
fn ext4_disk(label: &str) -> (PathBuf, PathBuf, Mounted) {
    need_root();
    let dir = test_dir(label);
    let image = dir.join("disk.img");
    let prepared = std::fs::File::create(&image)
        .and_then(|f| f.set_len(64 << 20))
        .map_err(|e| e.to_string())
        .and_then(|()| sh("mkfs.ext4", &["-q".as_ref(), "-F".as_ref(), image.as_os_str()]));
    if let Err(e) = prepared {
        panic!("cannot make the ext4 image: {e}");
    }
    let disk = Mounted::image(&image, &dir.join("disk")).expect("mount the image on a loop device");
    (dir, image, disk)
}

/// The power cut: a copy of `image` as the disk holds it now (what the page cache has not
/// written back is not in it), `<dir>/cut.img`.
fn power_cut(image: &Path, dir: &Path) -> PathBuf {
    let cut = dir.join("cut.img");
    std::fs::copy(image, &cut).expect("copy the disk at the cut");
    cut
}

/// Case 23, a power cut while recording, simulated: the log is on an ext4 file system in an
/// image on a loop device; the logger is SIGKILLed and the image copied at once: the copy is
/// what the disk held at the cut (the page cache, which a SIGKILL keeps but a power cut does
/// not, has not reached it). Mounted again (journal replay, as at the next boot), the copy
/// holds every sample the logger had reported durable on `exo/logger-status` before the cut
/// (a completed fdatasync covers it). With `--fsync off` nothing would be: the kernel writes
/// dirty pages back after ~30 s.
#[test]
#[ignore = "needs root: mounts a file system (tests/run-all.sh runs it as root with --ignored)"]
fn a_power_cut_keeps_every_sample_reported_durable() {
    let (dir, image, disk) = ext4_disk("powercut");
    let log_dir = dir.join("disk/log");
    let domain = Domain::isolated("logger_powercut");
    let status = StatusWatch::new(&domain);
    let logger = Logger::start(&log_dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { joint_count: 2, ..FakeOptions::default() });
    wait_published(&fake, 3000);
    let durable = status.wait("with samples on the disk", |s| s.durable_sequence > 2000).durable_sequence;
    logger.signal(Signal::SIGKILL);
    let _ = logger.wait();
    let cut_image = power_cut(&image, &dir);
    fake.pause();

    let files = mcap_files(&log_dir);
    assert_eq!(files.len(), 1);
    let live = verify::read(&files[0]).unwrap();
    drop(disk);
    let cut_disk = Mounted::image(&cut_image, &dir.join("cut")).expect("mount the copy");
    let cut_file = dir.join("cut/log").join(files[0].file_name().unwrap());
    let cut = verify::read(&cut_file).unwrap_or_else(|e| panic!("the file after the cut: {e}"));
    println!(
        "power cut: the page cache held {} chunks ({} samples), the disk {} chunks ({} samples); reported durable: {durable}",
        live.chunks,
        live.states.len(),
        cut.chunks,
        cut.states.len()
    );
    let seqs: Vec<u64> = cut.states.iter().map(|s| s.state.sequence).collect();
    assert!(seqs.iter().copied().eq(1..=seqs.len() as u64), "contiguous from 1");
    assert!(seqs.len() as u64 >= durable, "the disk lost samples reported durable: {} < {durable}", seqs.len());
    let recovered = dir.join("recovered.mcap");
    let out = recover_cmd(&cut_file, &recovered);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(verify::read(&recovered).unwrap().states.len(), cut.states.len());
    drop(cut_disk);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Even with `--fsync off`, a new file is on the disk as soon as the logger says it records:
/// its name in the directory, the header, the metadata, the schemas and channels (a power cut
/// must not leave a file nobody can decode, or none at all). The cut comes right after the
/// `recording` line, long before ext4's 5 s journal commit or the kernel's writeback.
#[test]
#[ignore = "needs root: mounts a file system (tests/run-all.sh runs it as root with --ignored)"]
fn a_new_file_is_on_the_disk_at_once() {
    let (dir, image, disk) = ext4_disk("newfile");
    let log_dir = dir.join("disk/log");
    let domain = Domain::isolated("logger_newfile");
    let logger = Logger::start(&log_dir, &domain, &["--fsync", "off"]);
    let cut_image = power_cut(&image, &dir);
    let (_, lines) = logger.stop();
    let files = written_files(&lines);
    assert_eq!(files.len(), 1, "{lines:?}");
    drop(disk);
    let cut_disk = Mounted::image(&cut_image, &dir.join("cut")).expect("mount the copy");
    let cut_file = dir.join("cut/log").join(files[0].file_name().unwrap());
    assert!(cut_file.exists(), "the file's directory entry was not on the disk at the cut");
    let cut = verify::read(&cut_file).unwrap_or_else(|e| panic!("the new file after the cut: {e}"));
    assert!(cut.chunks >= 1 && cut.metadata.contains_key("exo-logger"), "{} chunks, {:?}", cut.chunks, cut.metadata);
    let recovered = dir.join("recovered.mcap");
    let out = recover_cmd(&cut_file, &recovered);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (code, text) = verify_cmd(&recovered);
    assert_eq!(code, Some(0), "the recovered file is complete: {text}");
    drop(cut_disk);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The logger's status as a test sees it on `exo/logger-status`.
struct StatusWatch {
    _node: bus::BusNode,
    sub: bus::LoggerStatusSubscriber,
}

impl StatusWatch {
    fn new(domain: &Domain) -> StatusWatch {
        let node = bus::create_node("status-watch", domain).unwrap();
        let (sub, _) = bus::open_logger_status_subscriber(&node, domain.ns()).unwrap();
        StatusWatch { _node: node, sub }
    }

    /// Waits for a status that meets `cond`.
    fn wait(&self, what: &str, cond: impl Fn(&LoggerStatus) -> bool) -> LoggerStatus {
        let t = Instant::now();
        let mut last = None;
        loop {
            while let Some(s) = self.sub.receive().unwrap() {
                if cond(&s) {
                    return *s;
                }
                last = Some(*s);
            }
            assert!(t.elapsed() < GENEROUS, "no logger status {what}; the last: {last:?}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Fills the file system of `dir` with a file `dir/filler` until `leave` bytes are free.
fn fill(dir: &Path, leave: u64) -> PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    for size in [64 << 10, 4 << 10] {
        let block = vec![0xA5u8; size];
        while exo_logger::retention::free_bytes(dir).unwrap() >= leave + size as u64 {
            if f.write_all(&block).is_err() {
                break; // full
            }
        }
    }
    let _ = f.sync_all();
    path
}

/// The files the logger says it wrote, in order (its `wrote …` lines).
fn written_files(lines: &[String]) -> Vec<PathBuf> {
    lines.iter().filter_map(|l| l.strip_prefix("exo-logger: wrote ")).map(PathBuf::from).collect()
}

/// The full-disk case: the log's file system fills up. The logger keeps running in the degraded
/// mode (it does not exit), says so on exo/logger-status with the samples it drops, and writes
/// again into a new file once there is room; the log then accounts for every sample: written,
/// or in the `dropped` record between the files.
#[test]
#[ignore = "needs root: mounts a file system (tests/run-all.sh runs it as root with --ignored)"]
fn a_full_disk_degrades_the_logger_and_it_recovers_when_space_returns() {
    let (dir, fs, mounted) = small_tmpfs("full", "8m");
    let filler = fill(&fs, 600 << 10);
    let domain = Domain::isolated("logger_full");
    let status = StatusWatch::new(&domain);
    let mut logger = Logger::start(&fs.join("log"), &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions { joint_count: 2, ..FakeOptions::default() });
    logger.wait_for_line("DEGRADED");
    let degraded = status.wait("degraded, dropping", |s| !s.is_healthy() && s.samples_dropped > 500);
    assert!(degraded.reason().contains("No space left on device"), "{:?}", degraded.reason());
    assert!(degraded.samples_written > 0 && degraded.bytes_free < 4 << 20, "{degraded:?}");
    assert!(logger.child.try_wait().unwrap().is_none(), "the logger keeps running on a full disk");
    // An event while the log cannot be written: kept, and written once there is room.
    let mut sender = exo_client_common::command::CommandSender::new(&domain, "full-test");
    let mut gains = exo_ipc_types::Command::new(exo_ipc_types::CommandKind::SetGains).with_joint(0);
    gains.push_gain(exo_ipc_types::GainId::K1, 18.0).unwrap();
    assert!(sender.send_and_wait(gains, GENEROUS).unwrap().is_accepted());
    status.wait("still degraded after the event", |s| !s.is_healthy() && s.samples_dropped > degraded.samples_dropped);

    std::fs::remove_file(&filler).unwrap();
    logger.wait_for_line("writing again");
    let back = status.wait("healthy again", |s| s.is_healthy() && s.samples_written > degraded.samples_written);
    let resumed_at = fake.published();
    wait_published(&fake, resumed_at + 1000);
    fake.pause();
    let published = fake.published();
    let files = logger.seen.iter().filter(|l| l.contains("exo-logger: writing again")).count();
    assert_eq!(files, 1, "one degraded period");
    let (exit, lines) = logger.stop();
    assert!(exit.success(), "exit status {exit}");
    let stopped = lines.iter().find(|l| l.contains("stopped:")).expect("the stop line");

    let files = written_files(&lines);
    assert_eq!(files.len(), 2, "the file cut short and the one after: {files:?}");
    let (code, text) = verify_cmd(&files[0]);
    assert_eq!(code, Some(1), "the first file ends on its last complete chunk: {text}");
    let first = verify::read(&files[0]).unwrap();
    let second = verify::read(&files[1]).unwrap();
    assert!(second.complete, "{:?}", second.damage);
    let dropped: Vec<_> = second.gaps.iter().filter(|g| g.kind == GapKind::Dropped).collect();
    assert_eq!(dropped.len(), 1, "{:?}", second.gaps);
    let d = dropped[0];
    let last_first = first.states.last().unwrap().state.sequence;
    let first_second = second.states.first().unwrap().state.sequence;
    assert_eq!((d.after_sequence, d.next_sequence), (last_first, Some(first_second)));
    assert_eq!(d.lost, first_second - last_first - 1, "the record accounts for the gap between the files");
    assert!(d.lost >= degraded.samples_dropped && d.lost >= back.samples_dropped, "{d:?} vs {back:?}");
    assert!(stopped.contains(&format!(" {} dropped", d.lost)), "{stopped}");
    let all: Vec<u64> = first.states.iter().chain(&second.states).map(|s| s.state.sequence).collect();
    let written = all.len() as u64;
    assert_eq!(written + d.lost, published, "written + dropped = published");
    assert!(all.windows(2).all(|w| w[1] == w[0] + 1 || w[1] == w[0] + d.lost + 1), "contiguous but for the drop");
    assert_eq!((first.events, second.events), (1, 1), "daemon_started before, the kept parameter_changed after");
    assert_eq!(back.events_dropped, 0);
    assert_eq!(verify::report(&second).dropped, d.lost);
    drop(mounted);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A logger that cannot write from the start (a full file system) still runs, reports it,
/// and exits 1 when stopped: the recording is incomplete.
#[test]
#[ignore = "needs root: mounts a file system (tests/run-all.sh runs it as root with --ignored)"]
fn a_logger_stopped_while_it_cannot_write_exits_1() {
    let (dir, fs, mounted) = small_tmpfs("nospace", "1m");
    std::fs::create_dir_all(fs.join("log")).unwrap();
    let _filler = fill(&fs, 0);
    let domain = Domain::isolated("logger_nospace");
    let status = StatusWatch::new(&domain);
    let logger = Logger::start(&fs.join("log"), &domain, &[]);
    assert!(logger.seen.iter().any(|l| l.contains("DEGRADED")), "{:?}", logger.seen);
    let s = status.wait("degraded", |s| !s.is_healthy());
    assert!(s.reason().contains("No space left on device"), "{:?}", s.reason());
    let (exit, lines) = logger.stop();
    assert_eq!(exit.code(), Some(1), "{lines:?}");
    assert!(lines.iter().any(|l| l.contains("the recording is incomplete: stopped while DEGRADED")), "{lines:?}");
    assert!(mcap_files(&fs.join("log")).is_empty(), "no half-made file is left behind");
    drop(mounted);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The retention lines: (deleted file, why).
fn deletions(lines: &[String]) -> Vec<(PathBuf, String)> {
    lines
        .iter()
        .filter_map(|l| l.strip_prefix("exo-logger: retention: deleted "))
        .map(|rest| {
            let (path, why) = rest.split_once(" (").expect("deleted PATH (SIZE): WHY");
            (PathBuf::from(path), why.split_once("): ").map(|(_, w)| w.to_owned()).unwrap_or_default())
        })
        .collect()
}

/// An old log file of `size` bytes (sparse) with its modification time `age` ago.
fn old_log(dir: &Path, name: &str, size: u64, age: Duration) -> PathBuf {
    let path = dir.join(name);
    let f = std::fs::File::create(&path).unwrap();
    f.set_len(size).unwrap();
    f.set_modified(std::time::SystemTime::now() - age).unwrap();
    path
}

/// `--max-total-mb`: at the start and after every rotation the oldest log files go first,
/// each deletion is logged and counted in the status, the file being written and files not
/// named like logs stay, and the finished files never exceed the bound.
#[test]
fn retention_deletes_the_oldest_logs_first_and_keeps_the_total() {
    let dir = test_dir("retain");
    let oldest = old_log(&dir, "exo-20200101T000000Z.mcap", 700 << 10, Duration::from_secs(3000));
    let older = old_log(&dir, "exo-20200101T010000Z.mcap", 700 << 10, Duration::from_secs(2000));
    let notes = old_log(&dir, "notes.txt", 4 << 20, Duration::from_secs(4000));
    let domain = Domain::isolated("logger_retain");
    let status = StatusWatch::new(&domain);
    let mut logger = Logger::start(&dir, &domain, &["--max-total-mb", "1", "--rotate-s", "1"]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions::default());
    // Four rotations, and the status agreeing with the deletions logged so far (it counts them
    // after logging them, so it catches up).
    let t = Instant::now();
    loop {
        logger.seen.extend(logger.lines.try_iter());
        let closed = logger.seen.iter().filter(|l| l.contains("exo-logger: closed ")).count();
        let logged = deletions(&logger.seen).len() as u64;
        let counted = std::iter::from_fn(|| status.sub.receive().unwrap().map(|s| *s)).last();
        if closed >= 4 && logged >= 2 && counted.is_some_and(|s| s.files_deleted == logged && s.is_healthy()) {
            break;
        }
        assert!(t.elapsed() < GENEROUS, "{closed} rotations, {logged} deletions, status {counted:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    fake.pause();
    let (exit, lines) = logger.stop();
    assert!(exit.success());
    let deleted = deletions(&lines);
    assert!(deleted.len() >= 2, "{deleted:?}");
    assert_eq!(deleted[0].0, oldest, "the oldest first");
    assert!(deleted[0].1.contains("more than --max-total-mb 1"), "{:?}", deleted[0].1);
    // Age order throughout: the two old files, then the logger's own in the order it closed them.
    let closed: Vec<PathBuf> =
        lines.iter().filter_map(|l| l.strip_prefix("exo-logger: closed ")).map(PathBuf::from).collect();
    let by_age: Vec<&PathBuf> = [&oldest, &older].into_iter().chain(closed.iter()).collect();
    let positions: Vec<usize> =
        deleted.iter().map(|(p, _)| by_age.iter().position(|q| *q == p).expect("a log file")).collect();
    assert!(positions.windows(2).all(|w| w[0] < w[1]), "oldest first: {deleted:?}");
    assert!(notes.exists(), "not a log file: kept");
    let files = written_files(&lines);
    let current = files.last().unwrap();
    assert!(current.exists() && deleted.iter().all(|(p, _)| p != current));
    let kept: u64 =
        exo_logger::retention::log_files(&dir).unwrap().iter().filter(|e| &e.path != current).map(|e| e.size).sum();
    assert!(kept <= 1 << 20, "the finished files take {kept} bytes");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--min-free-mb`: on a file system with less free space than the floor, the oldest log files
/// go until the floor holds, and no more.
#[test]
#[ignore = "needs root: mounts a file system (tests/run-all.sh runs it as root with --ignored)"]
fn retention_keeps_the_free_space_floor() {
    let (dir, fs, mounted) = small_tmpfs("floor", "8m");
    let mut made = Vec::new();
    for (i, name) in
        ["exo-20200101T000000Z.mcap", "exo-20200101T010000Z.mcap", "exo-20200101T020000Z.mcap"].iter().enumerate()
    {
        let path = fs.join(name);
        std::fs::write(&path, vec![0x5Au8; 2 << 20]).unwrap();
        std::fs::File::options()
            .write(true)
            .open(&path)
            .unwrap()
            .set_modified(std::time::SystemTime::now() - Duration::from_secs(3000 - 100 * i as u64))
            .unwrap();
        made.push(path);
    }
    let free = exo_logger::retention::free_bytes(&fs).unwrap();
    assert!(free < 3 << 20, "{free} bytes free");
    let domain = Domain::isolated("logger_floor");
    let logger = Logger::start(&fs, &domain, &["--min-free-mb", "3"]);
    let (exit, lines) = logger.stop();
    assert!(exit.success());
    let deleted = deletions(&lines);
    assert_eq!(deleted.len(), 1, "one file brings the free space above 3 MiB: {deleted:?}");
    assert_eq!(deleted[0].0, made[0]);
    assert!(deleted[0].1.contains("less than --min-free-mb 3"), "{}", deleted[0].1);
    assert!(made[1].exists() && made[2].exists());
    drop(mounted);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Each exercise session exod reports is a metadata record of the file: the patient's id, the
/// protocol, who started it, its start, stop and outcome; one still running when the recording
/// ends is recorded as unfinished. `verify` lists them; the reference reader still decodes the file.
#[test]
fn exercise_sessions_are_metadata_records_with_patient_protocol_and_outcome() {
    use exo_client_common::command::{CommandSender, DEFAULT_TIMEOUT};
    use exo_ipc_types::{CommandKind, ExerciseProfile, ExerciseSpec, PatientEnvelope};
    let domain = Domain::isolated("logger_sessions");
    let dir = test_dir("sessions");
    let logger = Logger::start(&dir, &domain, &[]);
    let fake = FakeDaemon::spawn(&domain, FakeOptions::default());
    wait_published(&fake, 100);
    let mut exoctl = CommandSender::new(&domain, "exo-hmi");
    let mut send = |cmd: exo_ipc_types::Command| {
        let r = exoctl.send_and_wait(cmd.with_joint(0), DEFAULT_TIMEOUT).unwrap();
        assert!(r.is_accepted(), "{r:?}");
    };
    let start = |patient: &str| {
        let mut x = ExerciseSpec {
            repetitions: 3,
            profile: ExerciseProfile::Cosine.to_raw(),
            from_rad: 10f64.to_radians(),
            to_rad: 40f64.to_radians(),
            period_s: 2.0,
            hold_s: 0.5,
            envelope: PatientEnvelope {
                rom_min_rad: (-3f64).to_radians(),
                rom_max_rad: 60f64.to_radians(),
                max_speed_rad_s: 90f64.to_radians(),
                max_interaction_torque_nm: 12.0,
            },
            ..ExerciseSpec::NONE
        };
        x.set_patient(patient);
        exo_ipc_types::Command::new(CommandKind::StartExercise).with_exercise(x)
    };
    send(start("P-0042"));
    wait_published(&fake, fake.published() + 100);
    send(exo_ipc_types::Command::new(CommandKind::StopExercise));
    send(start("P-0043"));
    wait_published(&fake, fake.published() + 100);
    let (status, _) = logger.stop();
    assert!(status.success());

    let files = mcap_files(&dir);
    let c = verify::read(&files[0]).unwrap();
    assert_eq!(c.metadata["exo-logger"]["log_format"], "3", "the format that has session records");
    let first = &c.metadata["exercise-session-0001"];
    let get = |m: &std::collections::BTreeMap<String, String>, k: &str| m.get(k).cloned().unwrap_or_default();
    for (k, v) in [
        ("patient", "P-0042"),
        ("repetitions", "3"),
        ("from_deg", "10.0"),
        ("to_deg", "40.0"),
        ("period_s", "2"),
        ("hold_s", "0.5"),
        ("profile", "cosine"),
        ("envelope_rom_deg", "-3.0..60.0"),
        ("outcome", "stopped"),
        ("repetitions_done", "0"),
    ] {
        assert_eq!(get(first, k), v, "{k} in {first:?}");
    }
    assert!(get(first, "started_by").starts_with("exo-hmi"), "{first:?}");
    let (t0, t1): (u64, u64) =
        (get(first, "start_monotonic_ns").parse().unwrap(), get(first, "stop_monotonic_ns").parse().unwrap());
    assert!(t1 > t0, "{first:?}");
    let second = &c.metadata["exercise-session-0002"];
    assert_eq!(
        (get(second, "patient").as_str(), get(second, "outcome").as_str()),
        ("P-0043", exo_logger::session::UNFINISHED)
    );
    let (code, text) = verify_cmd(&files[0]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("exercise sessions: 2"), "{text}");
    assert!(text.lines().any(|l| l.contains("patient P-0042") && l.contains("stopped (0/3 repetitions)")), "{text}");
    let py = python_counts(&files[0], PyRead::Indexed);
    assert_eq!(py["exo/state"].as_u64(), Some(c.states.len() as u64), "{py}");
    let _ = std::fs::remove_dir_all(&dir);
}
