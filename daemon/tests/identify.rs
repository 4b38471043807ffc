//! System identification end to end (docs/identify.md), as the issue has it: `exod run` on the
//! simulated rig, the knee tracked to an angle and held (stop-trajectory on exod's command
//! socket, at once: exoctl's start-up would let the trajectory carry the knee on), the
//! experiment started by the real `exoctl start-identification`, a real exo-logger process
//! recording, `exod identify` on its file, and its JSON compared with the plant exod simulated.
//! Every wait is for a condition (exod's state, the logger's durable sequence, a process's exit).

use exo_ipc_types::{Command, CommandKind, ReasonCode, StateSample, JOINT_FLAG_EXCITED};
use exo_test_support::GENEROUS;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::Instant;

mod common;
use common::{connect, exoctl, exod_run, open_state, sample_where, send, setup, workspace_bin, Running};

/// The experiment's length, s: the shortest that gives every parameter within 5 % on the
/// default plant (docs/identify.md), to keep the suite short.
const SECONDS: f64 = 6.0;

/// What the plant was and what `exod identify` said, per parameter: (name, true, identified).
type Comparison = Vec<(&'static str, f64, f64)>;

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// exoctl's invocation, asserted accepted.
fn exoctl_accepted(domain: &exo_ipc_types::domain::Domain, args: &[&str]) {
    let out = exoctl(domain, args);
    assert_eq!(out.status.code(), Some(0), "exoctl {args:?}: {}{}", text(&out.stdout), text(&out.stderr));
    assert_eq!(text(&out.stdout).trim(), "accepted", "exoctl {args:?}");
}

fn excited(x: &StateSample) -> bool {
    x.joints[0].flags & JOINT_FLAG_EXCITED != 0
}

/// Run the experiment on the knee `plant_edit` makes of the shipped one, held at `hold_deg`;
/// returns exod identify's JSON, the path of the TOML it wrote and its stdout.
fn identify_run(
    label: &str,
    hold_deg: f64,
    plant_edit: impl Fn(String) -> String,
) -> (serde_json::Value, PathBuf, String) {
    let s = setup(label, plant_edit);
    let dir = s.config.parent().unwrap().to_path_buf();
    let logs = dir.join("logs");
    let exod = Running::spawn(exod_run(&[], &s.config));
    let node = exo_ipc_types::bus::create_node("exod-test", &s.domain).unwrap();
    let state = open_state(&node, &s.ns);
    let mut logger_cmd = std::process::Command::new(workspace_bin("exo-logger"));
    logger_cmd.arg("--dir").arg(&logs).args(["--prefix", s.ns.prefix()]).arg("--runtime-dir");
    logger_cmd.arg(s.domain.runtime_dir()).arg("--exod-config").arg(&s.config);
    let logger = exo_test_support::Running::spawn(logger_cmd);
    logger.stderr.wait_for(|l| l.contains("recording exod session")).expect("exo-logger records exod");
    let (logger_status, _) = exo_ipc_types::bus::open_logger_status_subscriber(&node, &s.ns).unwrap();
    // The shipped config starts the paper's trajectory at start-up (0° → 40°): hold at the angle.
    sample_where(&state, GENEROUS, |x| x.joints[0].q_r[0] >= hold_deg.to_radians())
        .expect("the knee reaches the angle");
    let client = connect(&s.domain);
    assert!(send(&client, Command::new(CommandKind::StopTrajectory).with_request_id(1)).is_accepted());
    let held = sample_where(&state, GENEROUS, |x| x.joints[0].trajectory_active == 0).unwrap();
    println!("held at q = {:.2}°", held.joints[0].q.to_degrees());
    let held = held.cycle;
    sample_where(&state, GENEROUS, |x| x.cycle > held + 1000).expect("the knee settles");
    exoctl_accepted(
        &s.domain,
        &["start-identification", "0", "--amplitude-nm", "0.7", "--seconds", &SECONDS.to_string()],
    );
    let first = sample_where(&state, GENEROUS, excited).expect("the experiment runs").cycle;
    let done = sample_where(&state, GENEROUS, |x| !excited(x)).expect("the experiment ends by itself");
    assert_eq!(done.mode().unwrap(), exo_ipc_types::DaemonMode::Enabled, "no limit tripped: {:#x}", done.fault_bits);
    // The experiment runs on the control thread as any motion does: nothing allocated there
    // (exod counts only as root, where it runs real-time).
    if common::is_root() {
        assert_eq!(done.timing.allocations_in_loop, 0, "the control thread allocated during the experiment");
    }
    // The logger has the whole experiment on the disk once a completed fdatasync covers the
    // first sample after it (its status says so); then its SIGTERM finishes the file.
    let t0 = Instant::now();
    'durable: loop {
        while let Some(st) = logger_status.receive().unwrap() {
            if st.durable_sequence > done.sequence {
                break 'durable;
            }
        }
        assert!(t0.elapsed() < GENEROUS, "exo-logger never reported sample {} durable", done.sequence);
        std::thread::sleep(std::time::Duration::from_millis(5)); // polling a subscriber
    }
    let (code, stderr) = logger.stop();
    assert_eq!(code, Some(0), "exo-logger: {stderr}");
    exoctl_accepted(&s.domain, &["stop"]);
    exod.signal(nix::sys::signal::Signal::SIGTERM);
    let _ = exod.finish();
    let log = mcap_in(&logs);
    let (json, toml) = (dir.join("id.json"), dir.join("model.toml"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exod"))
        .arg("identify")
        .arg(&log)
        .args(["--joint", "0", "--json"])
        .arg(&json)
        .arg("--out")
        .arg(&toml)
        .output()
        .unwrap();
    let stdout = text(&out.stdout);
    println!("{stdout}{}", text(&out.stderr));
    // Exit 3: identified, but exod would refuse the model with the configured gains.
    assert!(matches!(out.status.code(), Some(0 | 3)), "exod identify: {:?}", out.status);
    // The logger's file holds the whole experiment: every cycle exod flagged, the filters'
    // edges dropped.
    let rows = done.cycle - first - 2 * exo_daemon::identify::EDGE_SAMPLES as u64;
    assert!(stdout.contains(&format!("identified from {rows} cycles from cycle {first} ")), "{stdout}");
    (serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap(), toml, stdout)
}

fn mcap_in(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

/// Each identified parameter against the truth; the ones off by more than their tolerance.
fn compare(json: &serde_json::Value, truth: &[(&'static str, f64, f64)]) -> (Comparison, Vec<String>) {
    let mut rows = Vec::new();
    let mut bad = Vec::new();
    for &(name, t, tolerance) in truth {
        let p = &json["parameters"][name];
        let v = p["value"].as_f64().unwrap_or_else(|| panic!("{name} in {json}"));
        assert!(p["std_err"].as_f64().is_some_and(|e| e > 0.0 && e.is_finite()), "{name}'s std_err in {json}");
        let e = (v - t) / t;
        println!("{name:<8} true {t:>10.5e}  identified {v:>10.5e}  {:+6.2} %", 100.0 * e);
        if e.abs() > tolerance {
            bad.push(format!("{name}: {v} vs {t} ({:+.2} %, tolerance {} %)", 100.0 * e, 100.0 * tolerance));
        }
        rows.push((name, t, v));
    }
    assert!(json["samples"].as_u64().is_some_and(|n| n as f64 > 0.9 * (SECONDS * 1000.0 - 400.0)), "{json}");
    assert!(json["rms_residual"].as_f64().is_some_and(|r| r > 0.0 && r < 0.1), "{json}");
    (rows, bad)
}

/// The bound for every parameter and every plant.
const TOLERANCE: f64 = 0.05;

#[test]
fn the_default_plant_is_recovered_end_to_end() {
    let g = exo_drivers::plant::GRAVITY;
    let (json, toml, stdout) = identify_run("identify-default", 20.0, |t| t);
    assert!(stdout.contains("exod accepts this [joint.model]"), "{stdout}");
    let truth = [
        ("J", 2.2e-3, TOLERANCE),
        ("B", 0.2, TOLERANCE),
        ("K", 114.59, TOLERANCE),
        ("M", 2.0 * 0.22 * 0.22 + 0.012, TOLERANCE),
        ("m_g_lc", 2.0 * 0.22 * g, TOLERANCE),
        ("coulomb", exo_daemon::config::Config::default_config().plant.cable.coulomb(), TOLERANCE),
    ];
    let (_, bad) = compare(&json, &truth);
    assert!(bad.is_empty(), "{bad:#?}");
    // The section written is one exod takes: the shipped config with it in place of its own.
    let section = std::fs::read_to_string(&toml).unwrap();
    let model = section.split("\n[joint.model]\n").nth(1).unwrap().split("\n\n").next().unwrap();
    let shipped = exo_daemon::config::DEFAULT_CONFIG;
    let start = shipped.find("\n[joint.model]\n").unwrap() + 1;
    let end = start + shipped[start..].find("\n\n").unwrap();
    let text = format!("{}[joint.model]\n{model}{}", &shipped[..start], &shipped[end..]);
    let cfg = exo_daemon::config::Config::parse(&text, "identified").expect("exod accepts the identified model");
    let m = &cfg.joints[0].model;
    let j = json["parameters"]["J"]["value"].as_f64().unwrap();
    assert!((m.motor_inertia - j).abs() < 1e-6 * j, "{} vs {j}", m.motor_inertia);
    // The gain checker on the config with it (docs/identify.md): as on the shipped config,
    // every law's gains are admitted and only the paper's proof (eq. 24, k2 > φ_max) fails
    // (exit 4, daemon/tests/simulate.rs).
    let with_model = toml.with_file_name("exod-identified.toml");
    std::fs::write(&with_model, &text).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exod"))
        .args(["check-gains", "--config"])
        .arg(&with_model)
        .output()
        .unwrap();
    let checked = String::from_utf8_lossy(&out.stdout).into_owned();
    println!("exod check-gains --config {}:\n{checked}", with_model.display());
    assert_eq!(out.status.code(), Some(4), "{checked}");
    let fails: Vec<&str> = checked.lines().filter(|l| l.trim_start().starts_with("FAILS")).collect();
    assert!(fails.len() == 1 && fails[0].contains("eq. 24") && fails[0].contains("(the paper's proof)"), "{checked}");
    assert!(
        checked.contains("the gains are admitted, but the paper's stability proof does not cover them"),
        "{checked}"
    );
}

/// The knee perturbed as issue 14's robustness runs perturb it (J and B 30 % up, K 30 % down)
/// and carrying the load case's ankle weight (1 kg at 0.40 m, here folded into the shank: M
/// 0.1088 → 0.2688 kg·m², m g l_c 4.3 → 8.2 N·m), held at 10° so that the cable stays below its
/// pre-load (the friction is the Coulomb level there).
#[test]
fn a_perturbed_loaded_plant_is_recovered_end_to_end() {
    let g = exo_drivers::plant::GRAVITY;
    let (j, b, k) = (2.2e-3 * 1.3, 0.2 * 1.3, 114.59 * 0.7);
    // m = 3 kg at l_c = 0.28 m: (2·0.22 + 1·0.40) = 3·0.28; I_c = 0.2688 − 3·0.28².
    let (mass, lc, ic) = (3.0, 0.28, 0.2688 - 3.0 * 0.28 * 0.28);
    let edit = move |t: String| {
        let replace = |t: String, from: &str, to: String| {
            assert!(t.contains(from), "the shipped config has {from:?}");
            t.replacen(from, &to, 1)
        };
        let t = replace(t, "inertia = 2.2e-3\ndamping = 0.2", format!("inertia = {j}\ndamping = {b}"));
        let t = replace(t, "stiffness = 114.59\n\n[plant.cable]", format!("stiffness = {k}\n\n[plant.cable]"));
        replace(
            t,
            "mass = 2.0\ncom_distance = 0.22\ninertia_com = 0.012",
            format!("mass = {mass}\ncom_distance = {lc}\ninertia_com = {ic}"),
        )
    };
    let (json, _, stdout) = identify_run("identify-perturbed", 10.0, edit);
    // The loaded knee's inertia with the softer spring: the SMC's switching torque no longer fits
    // the torque limit (docs/identify.md: retune before moving the model into the config).
    let refusal = "exod would refuse this [joint.model]: joint.smc: torque fails: switching torque J k_s / b1 within the torque limit";
    assert!(stdout.contains(refusal), "{stdout}");
    let truth = [
        ("J", j, TOLERANCE),
        ("B", b, TOLERANCE),
        ("K", k, TOLERANCE),
        ("M", 0.2688, TOLERANCE),
        ("m_g_lc", mass * lc * g, TOLERANCE),
        ("coulomb", exo_daemon::config::Config::default_config().plant.cable.coulomb(), TOLERANCE),
    ];
    let (_, bad) = compare(&json, &truth);
    assert!(bad.is_empty(), "{bad:#?}");
}

/// The experiment is refused unless the knee is enabled and held, and with an amplitude or a
/// length out of bounds; any stop ends it at once.
#[test]
fn the_experiment_is_bounded_and_any_stop_ends_it() {
    let s = setup("identify-refused", |t| t.replace("auto_start = true", "auto_start = false"));
    let exod = Running::spawn(exod_run(&[], &s.config));
    let node = exo_ipc_types::bus::create_node("exod-test", &s.domain).unwrap();
    let state = open_state(&node, &s.ns);
    let client = connect(&s.domain);
    let start = |id: u64, amplitude: f64, seconds: f64| {
        let mut c = Command::new(CommandKind::StartIdentification).with_joint(0).with_request_id(id);
        c.excitation_amplitude_nm = amplitude;
        c.excitation_duration_s = seconds;
        send(&client, c)
    };
    assert_eq!(start(1, 0.0, 0.0).reason_code(), Ok(ReasonCode::WrongMode), "disabled");
    assert!(send(&client, Command::new(CommandKind::Enable).with_request_id(2)).is_accepted());
    for (id, a, t) in [(3, 4.0, 5.0), (4, -1.0, 5.0), (5, f64::NAN, 5.0), (6, 1.0, 61.0), (7, 1.0, 0.5)] {
        let r = start(id, a, t);
        assert_eq!(r.reason_code(), Ok(ReasonCode::OutOfBounds), "{a} N·m over {t} s: {}", r.reason_text());
    }
    let mut bad_joint = Command::new(CommandKind::StartIdentification).with_joint(3).with_request_id(8);
    bad_joint.excitation_duration_s = 5.0;
    assert_eq!(send(&client, bad_joint).reason_code(), Ok(ReasonCode::BadJoint));
    // The same through `exoctl start-identification`: what it can check alone it refuses before
    // sending (exit 2, the argument named); the rest exod refuses and exoctl prints why (exit 1).
    let start_id = |args: &[&str]| -> Output { exoctl(&s.domain, &[&["start-identification"][..], args].concat()) };
    for (args, needle) in [
        (&["0", "--amplitude-nm", "0"][..], "--amplitude-nm"),
        (&["0", "--amplitude-nm=-1"], "must be a finite number > 0"),
        (&["0", "--amplitude-nm", "nan"], "must be a finite number > 0"),
        (&["0", "--seconds", "61"], "at most 60 s"),
        (&["0", "--seconds", "1"], "more than 1 s (the two 0.5 s fades)"),
        (&["all"], "one joint's law"),
        (&["6"], "joint must be 0..5"),
    ] {
        let out = start_id(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", text(&out.stderr));
        assert!(text(&out.stderr).contains(needle), "{args:?}: {}", text(&out.stderr));
    }
    let most = exo_control::excitation::MAX_AMPLITUDE_FRACTION
        * exo_daemon::config::Config::default_config().joints[0].torque_limit_nm;
    let too_much = format!("amplitude 4 N·m: must be > 0 and at most {most} N·m (0.25 of the joint's torque limit)");
    for (args, needle) in [
        (&["0", "--amplitude-nm", "4"][..], format!("rejected: {too_much} (out_of_bounds)")),
        (&["3", "--seconds", "5"], "(bad_joint)".to_owned()),
    ] {
        let out = start_id(args);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {}{}", text(&out.stdout), text(&out.stderr));
        assert!(text(&out.stdout).contains(&needle), "{args:?}: {}", text(&out.stdout));
    }
    sample_where(&state, GENEROUS, |x| x.joints[0].mode().is_ok_and(|m| m == exo_ipc_types::JointMode::Holding))
        .unwrap();
    assert!(start(9, 1.0, 30.0).is_accepted());
    let excited = |x: &exo_ipc_types::StateSample| x.joints[0].flags & JOINT_FLAG_EXCITED != 0;
    sample_where(&state, GENEROUS, excited).expect("the experiment runs");
    let trajectory = send(&client, Command::new(CommandKind::StartTrajectory).with_request_id(10));
    assert_eq!(trajectory.reason_code(), Ok(ReasonCode::WrongMode), "no trajectory during the experiment");
    assert!(send(&client, Command::new(CommandKind::Stop).with_request_id(11)).is_accepted());
    let stopped = sample_where(&state, GENEROUS, |x| !excited(x)).unwrap();
    assert_eq!(stopped.mode().unwrap(), exo_ipc_types::DaemonMode::Stopping, "the stop's ramp took over");
    exod.signal(nix::sys::signal::Signal::SIGTERM);
    let _ = exod.finish();
}
