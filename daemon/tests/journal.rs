//! exod's log under systemd (docs/deploy.md "Read the logs"): with `JOURNAL_STREAM` naming its
//! stderr, every line carries its syslog priority, and exod logs its configuration, the rig,
//! every command with its sender and verdict, every fault raised and cleared with its name and
//! every mode change; the status line is off. The same exod on a terminal writes `exod: ...`
//! lines and the status line. The journal is faked: stderr is a pipe whose device and inode the
//! test puts in `JOURNAL_STREAM`, as systemd does for the unit's journal stream.

mod common;

use common::{accepted, exod_run, now_ns, refused, send, setup, Running};
use exo_ipc_types::{Command, CommandKind, GainId, ReasonCode};
use nix::sys::signal::Signal;
use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::Stdio;

/// A pipe for a child's stderr: (read end, write end, `JOURNAL_STREAM` naming the write end).
fn journal_pipe() -> (std::fs::File, OwnedFd, String) {
    let mut fds = [0; 2];
    // SAFETY: pipe2 writes two descriptors into the array it is given; both are owned below.
    assert_eq!(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) }, 0);
    let (r, w) = unsafe { (std::fs::File::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::fstat(fds[1], &mut st) }, 0);
    (r, w, format!("{}:{}", st.st_dev, st.st_ino))
}

/// Reads `r` to its end on a thread (the child's stderr, until every copy of it is closed).
fn read_all(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut s = String::new();
        r.read_to_string(&mut s).unwrap();
        s
    })
}

/// The one line of `log` with all of `parts`, or a failure that shows the log.
fn line_with<'a>(log: &'a str, parts: &[&str]) -> &'a str {
    log.lines()
        .find(|l| parts.iter().all(|p| l.contains(p)))
        .unwrap_or_else(|| panic!("no line with all of {parts:?} in:\n{log}"))
}

/// A previous exod that ended uncleanly (its run marker left behind): the next one starts with
/// fault unclean_restart latched, a fault raised and, after reset-fault, cleared.
fn leave_a_marker(s: &common::Setup) {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new().mode(0o700).recursive(true).create(&s.state_dir).unwrap();
    let marker = s.state_dir.join(format!("exod-{}.running", s.ns.prefix().replace('/', "%")));
    std::fs::write(marker, "pid 1 started at 0.000 s of CLOCK_REALTIME, exod test\n").unwrap();
}

#[test]
fn under_systemd_every_decision_is_in_the_journal_with_its_priority_and_fields() {
    let s = setup("journal", |t| t.replace("auto_start = true", "auto_start = false"));
    leave_a_marker(&s);
    let (r, w, stream) = journal_pipe();
    let mut p = exod_run(&[], &s.config);
    p.env("JOURNAL_STREAM", &stream).env_remove("RUST_LOG").stderr(Stdio::from(w));
    let stderr = read_all(r);
    let exod = Running::spawn(p); // and with `p` the last copy of the write end outside exod
    let client = common::connect(&s.domain);

    let mut bad = Command::new(CommandKind::SetGains).with_joint(0).with_origin("exod-test").with_request_id(1);
    bad.push_gain(GainId::Kp2, 1e4).unwrap();
    let reply = send(&client, bad.with_issued_ns(now_ns()));
    assert_eq!(reply.reason_code(), Ok(ReasonCode::OutOfBounds), "{}", reply.reason_text());
    refused(&client, CommandKind::Enable, 2, ReasonCode::FaultActive);
    accepted(&client, CommandKind::ResetFault, 3);
    accepted(&client, CommandKind::Enable, 4);
    exod.signal(Signal::SIGTERM);
    let (code, _) = exod.finish();
    assert_eq!(code, Some(0));
    let log = stderr.join().unwrap();

    for line in log.lines() {
        assert!(
            ["<3>", "<4>", "<6>", "<7>"].iter().any(|p| line.starts_with(p)),
            "a line without its priority: {line:?} in\n{log}"
        );
        assert!(!line.contains("exod: "), "the journal names the program itself: {line:?}");
    }
    let uid = format!("uid={}", nix::unistd::getuid());
    line_with(&log, &["<6>configuration", &format!("path={}", s.config.display())]);
    line_with(&log, &["<6>rig up", "rig=\"sim\"", "joints=1"]);
    line_with(&log, &["<4>fault raised", "fault=\"unclean_restart\"", "origin=\"restart\""]);
    line_with(
        &log,
        &["<4>command refused", "command=\"set_gains\"", &uid, "role=\"engineer\"", "reason=\"out_of_bounds\"", "kp2"],
    );
    line_with(
        &log,
        &["<4>command refused", "command=\"enable\"", &uid, "role=\"operator\"", "reason=\"fault_active\""],
    );
    line_with(&log, &["<6>command accepted", "command=\"reset_fault\"", &uid, "role=\"operator\""]);
    line_with(&log, &["<6>fault cleared", "fault=\"unclean_restart\"", &uid, "role=\"operator\""]);
    line_with(&log, &["<6>command accepted", "command=\"enable\"", &uid, "origin=\"exod-test\""]);
    line_with(&log, &["<6>mode changed", "from=\"disabled\"", "to=\"enabled\"", &uid, "role=\"operator\""]);
    line_with(&log, &["<6>mode changed", "to=\"disabled\"", "role=\"exod\""]);
}

/// Status lines and the journal's priorities: the status line (stdout) is off under the journal
/// unless asked for, on for a terminal; a `JOURNAL_STREAM` that names another file than stderr
/// (a shell started from a unit, its stderr redirected) is a terminal.
#[test]
fn the_status_line_is_for_a_terminal_and_the_journal_stream_must_be_stderr() {
    let s = setup("statusline", |t| t);
    let run = |extra: &[&str], journal: bool| {
        let (r, w, stream) = journal_pipe();
        let mut p = exod_run(&["--duration", "1.5"], &s.config);
        p.args(extra).env("JOURNAL_STREAM", if journal { stream } else { "1:1".into() }).stderr(Stdio::from(w));
        let err = read_all(r);
        let out = p.output().unwrap();
        drop(p);
        let err = err.join().unwrap();
        assert!(out.status.success(), "{err}");
        (String::from_utf8_lossy(&out.stdout).into_owned(), err)
    };
    let status = |stdout: &str| stdout.lines().any(|l| l.contains("t=") && l.contains("mode="));
    let (out, err) = run(&[], true);
    assert!(!status(&out), "a status line under the journal: {out}");
    line_with(&err, &["<6>mode changed", "to=\"enabled\"", "origin=\"auto_start\""]);
    let (out, _) = run(&["--status-line", "always"], true);
    assert!(status(&out), "asked for: {out}");
    let (out, err) = run(&[], false);
    assert!(status(&out), "a terminal: {out}");
    line_with(&err, &["exod: mode changed", "to=\"enabled\""]);
    assert!(!err.contains("<6>"), "{err}");
    let (out, _) = run(&["--status-line", "never"], false);
    assert!(!status(&out), "{out}");
}

/// A configuration error under the journal is one error-priority line naming the key, and
/// `--log-level` filters: at `warn` the info lines are gone, the warnings stay.
#[test]
fn a_configuration_error_is_an_error_in_the_journal_and_the_level_filters() {
    let s = setup("journal78", |t| t.replace("torque_limit_nm = 15.0", "torque_limit_nm = -1.0"));
    let (r, w, stream) = journal_pipe();
    let mut p = exod_run(&[], &s.config);
    p.env("JOURNAL_STREAM", &stream).stderr(Stdio::from(w));
    let err = read_all(r);
    let status = p.status().unwrap();
    drop(p);
    let err = err.join().unwrap();
    assert_eq!(status.code(), Some(78), "{err}");
    line_with(&err, &["<3>", "joint[0].torque_limit_nm"]);

    let s = setup("loglevel", |t| t);
    let (r, w, stream) = journal_pipe();
    let mut p = exod_run(&["--duration", "1", "--log-level", "warn"], &s.config);
    p.env("JOURNAL_STREAM", &stream).stderr(Stdio::from(w));
    let err = read_all(r);
    let status = p.status().unwrap();
    drop(p);
    let err = err.join().unwrap();
    assert!(status.success(), "{err}");
    assert!(!err.contains("<6>"), "info at --log-level warn: {err}");
    if !common::is_root() {
        line_with(&err, &["<4>--no-rt"]);
    }
    let out = exod_run(&["--duration", "1", "--log-level", "loud"], &s.config).output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{text}");
    assert!(text.contains("--log-level \"loud\" is not a log filter"), "{text}");
}
