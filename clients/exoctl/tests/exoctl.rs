//! exoctl end to end: the real binary against the fake exod (or against nothing), each test in
//! its own `Domain::isolated` (runtime directory and prefix).

use std::process::{Command as Process, Output};

use exo_client_common::fake::{FakeDaemon, FakeLogger, FakeOptions};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{Command, CommandKind, Controller, DaemonMode, GainId};

fn exoctl(domain: &Domain, args: &[&str]) -> Output {
    Process::new(env!("CARGO_BIN_EXE_exoctl"))
        .args(["--prefix", domain.ns().prefix()])
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .args(args)
        .output()
        .expect("run exoctl")
}

/// What the fake received, without the watches of `status`.
fn commands(fake: &FakeDaemon) -> Vec<Command> {
    fake.commands().into_iter().filter(|c| c.kind() != Ok(CommandKind::Watch)).collect()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn non_finite_or_garbage_gains_are_rejected_locally_with_status_2_before_sending() {
    let ns = Domain::isolated("ctl_nan");
    let fake = FakeDaemon::spawn(&ns, FakeOptions::default());
    for (arg, needle) in [
        ("k1=nan", "not a finite number"),
        ("k1=inf", "not a finite number"),
        ("k2=-1e400", "not a finite number"),
        ("k1=abc", "not a number"),
        ("bogus=1", "unknown gain"),
        ("k1", "NAME=VALUE"),
    ] {
        let out = exoctl(&ns, &["set-gains", "0", "k2=24", arg]);
        assert_eq!(out.status.code(), Some(2), "{arg}");
        assert!(text(&out.stderr).contains(needle), "{arg}: {}", text(&out.stderr));
    }
    let out = exoctl(&ns, &["set-gains", "0", "k1=1", "k1=2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("twice"));
    let out = exoctl(&ns, &["set-controller", "9", "pd"]);
    assert_eq!(out.status.code(), Some(2));
    // exod refuses `all` for one joint's law (daemon/src/desk.rs): exoctl agrees, locally.
    for args in [&["set-gains", "all", "k1=18"][..], &["set-controller", "all", "pd"]] {
        let out = exoctl(&ns, args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(text(&out.stderr).contains("one joint's law"), "{args:?}: {}", text(&out.stderr));
    }
    // A stray request of one of the refused invocations would have reached the server before
    // this one (each exoctl sent, if at all, before it exited): the fake must have this alone.
    let out = exoctl(&ns, &["stop"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let kinds: Vec<_> = commands(&fake).iter().map(|c| c.kind()).collect();
    assert_eq!(kinds, [Ok(CommandKind::Stop)], "nothing but the stop was sent");
}

#[test]
fn accepted_commands_print_accepted_and_exit_0() {
    let ns = Domain::isolated("ctl_ok");
    let fake = FakeDaemon::spawn(&ns, FakeOptions::default());

    let out = exoctl(&ns, &["enable"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout).trim(), "accepted");

    let out = exoctl(&ns, &["set-gains", "0", "k1=18.5", "surface-omega-p=96"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let out = exoctl(&ns, &["set-controller", "0", "pd"]);
    assert_eq!(out.status.code(), Some(0));
    for args in
        [&["start-trajectory"][..], &["stop-trajectory"], &["disable", "--joint", "0"], &["stop"], &["reset-fault"]]
    {
        let out = exoctl(&ns, args);
        assert_eq!(out.status.code(), Some(0), "{args:?}: {}", text(&out.stderr));
    }

    let cmds = commands(&fake);
    let kinds: Vec<_> = cmds.iter().map(|c| c.kind().unwrap()).collect();
    assert_eq!(
        kinds,
        vec![
            CommandKind::Enable,
            CommandKind::SetGains,
            CommandKind::SetController,
            CommandKind::StartTrajectory,
            CommandKind::StopTrajectory,
            CommandKind::Disable,
            CommandKind::Stop,
            CommandKind::ResetFault,
        ],
        "each command exactly once"
    );
    assert!(cmds.iter().all(|c| c.origin().starts_with("exoctl")));
    // exod learns who sent each one from the kernel, whatever the origin text says.
    let me = exo_ipc_types::domain::effective_uid();
    assert!(fake.command_senders().iter().all(|&uid| uid == me), "{:?}", fake.command_senders());
    let gains = cmds[1].gains();
    assert_eq!((gains[0].id(), gains[0].value), (Ok(GainId::K1), 18.5));
    assert_eq!((gains[1].id(), gains[1].value), (Ok(GainId::SurfaceOmegaP), 96.0));
    assert_eq!(cmds[2].controller(), Ok(Controller::Pd));
    assert_eq!(cmds[5].joint, 0);
}

#[test]
fn rejected_commands_print_the_reason_and_exit_1() {
    let ns = Domain::isolated("ctl_rejected");
    let fake = FakeDaemon::spawn(&ns, FakeOptions { joint_count: 1, ..FakeOptions::default() });
    // Joint 3 is a valid index for exoctl but not on this one-joint rig: exod says no.
    let out = exoctl(&ns, &["set-controller", "3", "smc"]);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(text(&out.stdout).trim(), "rejected: no joint 3 (bad_joint)");

    let fault = FakeDaemon::spawn(
        &Domain::isolated("ctl_fault"),
        FakeOptions { initial_mode: DaemonMode::Fault, ..FakeOptions::default() },
    );
    let out = exoctl(fault.domain(), &["enable"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stdout).starts_with("rejected: reset the fault first (fault_active)"), "{}", text(&out.stdout));
    assert_eq!(commands(&fake).len(), 1);
}

#[test]
fn exit_3_when_exod_is_not_running_or_not_answering() {
    let ns = Domain::isolated("ctl_nothing");
    let out = exoctl(&ns, &["--timeout", "300ms", "stop"]);
    assert_eq!(out.status.code(), Some(3));
    assert!(text(&out.stderr).contains("exod is not running"), "{}", text(&out.stderr));

    let out = exoctl(&ns, &["--timeout", "300ms", "status"]);
    assert_eq!(out.status.code(), Some(3));
    assert!(text(&out.stderr).contains("exod is not running"), "{}", text(&out.stderr));

    let mute = Domain::isolated("ctl_mute");
    let fake = FakeDaemon::spawn(&mute, FakeOptions { answer_commands: false, ..FakeOptions::default() });
    let out = exoctl(&mute, &["--timeout", "300ms", "enable"]);
    assert_eq!(out.status.code(), Some(3));
    assert!(text(&out.stderr).contains("exod is not answering"), "{}", text(&out.stderr));
    assert_eq!(commands(&fake).len(), 1, "the request reached the server exactly once");
}

#[test]
fn status_prints_text_or_a_json_object() {
    let ns = Domain::isolated("ctl_status");
    let fake = FakeDaemon::spawn(&ns, FakeOptions { joint_count: 2, ..FakeOptions::default() });
    fake.set_mutator(|s| {
        s.joints[0].q = 30f64.to_radians();
        s.joints[0].q_r[0] = 31f64.to_radians();
        s.joints[0].e1 = 1f64.to_radians();
        s.fault_bits = 1 << 4 | 1 << 12;
    });
    let out = exoctl(&ns, &["status"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let t = text(&out.stdout);
    assert!(t.contains("mode disabled") && t.contains("NO REAL-TIME"), "{t}");
    assert!(t.contains("faults 0x1010 (heartbeat_timeout, interaction_torque)"), "{t}");
    assert!(t.contains("joint 0: sosmcc disabled, q 30.000°, q_r 31.000°, error 1.000°"), "{t}");
    assert!(t.contains("joint 1: sosmcc"), "{t}");
    assert!(t.contains("wake latency p50 8.0 µs"), "{t}");

    let out = exoctl(&ns, &["status", "--json"]);
    assert_eq!(out.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("a JSON object");
    assert_eq!(v["mode"], "disabled");
    assert_eq!(
        v["faults"],
        serde_json::json!([{"bit": 4, "name": "heartbeat_timeout"}, {"bit": 12, "name": "interaction_torque"}])
    );
    assert_eq!(v["no_rt"], true);
    assert_eq!(v["joints"].as_array().unwrap().len(), 2);
    assert!((v["joints"][0]["q"].as_f64().unwrap() - 30f64.to_radians()).abs() < 1e-12);
    assert_eq!(v["joints"][0]["controller"], "sosmcc");
    assert!(v["joints"][0]["torque_command"].is_number() && v["joints"][0]["e1"].is_number());
    assert_eq!(v["timing"]["wake_latency_ns"]["p999"], 21_000);
}

/// `status` shows a degraded logger (text and JSON), and says when no logger publishes.
#[test]
fn status_shows_the_loggers_health() {
    let ns = Domain::isolated("ctl_logger");
    let fake = FakeDaemon::spawn(&ns, FakeOptions::default());
    let out = exoctl(&ns, &["status"]);
    assert!(
        text(&out.stdout).contains("logger: no status from exo-logger (not running, or not answering)"),
        "{}",
        text(&out.stdout)
    );
    let mut l = exo_ipc_types::LoggerStatus::new();
    l.set_health(exo_ipc_types::LoggerHealth::Degraded, "No space left on device (os error 28)");
    (l.samples_written, l.samples_dropped, l.bytes_free) = (9000, 1234, 4096);
    let _logger = FakeLogger::spawn(&ns, l);
    // exod hands the logger's latest status to a new watcher once it has one.
    assert!(fake.wait_until(std::time::Duration::from_secs(30), |f| f.logger_statuses() > 0));
    let out = exoctl(&ns, &["--timeout", "30s", "status"]);
    let shown = text(&out.stdout);
    assert!(
        shown.contains("logger: DEGRADED: No space left on device (os error 28): 1234 samples and 0 events dropped"),
        "{shown}"
    );
    let out = exoctl(&ns, &["--timeout", "30s", "status", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("a JSON object");
    assert_eq!(
        (v["logger"]["health"].as_str(), v["logger"]["samples_dropped"].as_u64()),
        (Some("degraded"), Some(1234))
    );
}
