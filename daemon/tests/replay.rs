//! Deterministic replay end to end (docs/replay.md): `exod run` on the simulated rig, exo-logger's
//! recorder subscribed before exod's first cycle, commands on exod's command socket (enable,
//! start-trajectory, a gains change, two controller switches, stop-trajectory, stop), then
//! `exod replay` on the MCAP file: bit-identical in every cycle; a log with one θ changed, or a
//! config with other gains, diverges at the cycle and term where it must; the what-if writes
//! `exod simulate`'s report with the loop open.

use exo_ipc_types::{Command, CommandKind, Controller, DaemonMode, GainId, ReasonCode};
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

mod common;
use common::{connect, exod_run, open_state, sample_where, send, setup, Running};

/// How long every wait may take before it is a failure (a loaded machine runs exod slowly).
const GENEROUS: Duration = Duration::from_secs(60);

/// The recorded session: its MCAP file, the config exod ran with, the test's directory and the
/// first enabled cycle.
struct Session {
    log: PathBuf,
    config: PathBuf,
    dir: PathBuf,
    /// The first cycle the law drove the enabled knee.
    enabled_at: u64,
}

fn session() -> &'static Session {
    static S: OnceLock<Session> = OnceLock::new();
    S.get_or_init(record)
}

fn wait_for_file(dir: &Path) -> PathBuf {
    let start = Instant::now();
    loop {
        if let Some(f) = mcap_in(dir) {
            return f;
        }
        assert!(start.elapsed() < GENEROUS, "exo-logger never opened its file in {}", dir.display());
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn mcap_in(dir: &Path) -> Option<PathBuf> {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert!(files.len() <= 1, "{files:?}");
    files.into_iter().next()
}

fn record() -> Session {
    let s = setup("replay", |t| t.replace("auto_start = true", "auto_start = false"));
    let dir = s.config.parent().unwrap().to_path_buf();
    let logs = dir.join("logs");
    // The recorder first, its subscribers open (it opens its file after them), then exod: the
    // log holds the session from its first cycle.
    s.domain.prepare().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let logger = {
        let mut cfg = exo_logger::record::RecordConfig::new(logs.clone(), s.domain.clone());
        cfg.exod_config = Some((s.config.clone(), std::fs::read_to_string(&s.config).unwrap()));
        cfg.verbose = false;
        let stop = stop.clone();
        std::thread::spawn(move || exo_logger::record::run(&cfg, &stop).map(|_| ()).map_err(|e| e.to_string()))
    };
    let log = wait_for_file(&logs);
    let exod = Running::spawn(exod_run(&[], &s.config));
    let node = exo_ipc_types::bus::create_node("exod-test", &s.domain).unwrap();
    let state = open_state(&node, &s.ns);
    let client = connect(&s.domain);
    let mut id = 0;
    let mut ok = |cmd: Command| {
        id += 1;
        let r = send(&client, cmd.with_origin("replay-test").with_request_id(id));
        assert!(r.is_accepted(), "{}: {} ({:?})", id, r.reason_text(), r.reason_code());
    };
    ok(Command::new(CommandKind::Enable));
    let enabled = sample_where(&state, GENEROUS, |x| x.mode() == Ok(DaemonMode::Enabled)).unwrap().cycle;
    ok(Command::new(CommandKind::StartTrajectory));
    sample_where(&state, GENEROUS, |x| x.joints[0].trajectory_active == 1 && x.cycle > enabled + 800).unwrap();
    let mut gains = Command::new(CommandKind::SetGains).with_joint(0);
    gains.push_gain(GainId::K1, 520.0).unwrap();
    ok(gains);
    let at = sample_where(&state, GENEROUS, |_| true).unwrap().cycle;
    sample_where(&state, GENEROUS, |x| x.cycle > at + 500).unwrap();
    ok(Command::new(CommandKind::SetController).with_joint(0).with_controller(Controller::Pd));
    sample_where(&state, GENEROUS, |x| x.joints[0].controller() == Ok(Controller::Pd)).unwrap();
    let at = sample_where(&state, GENEROUS, |_| true).unwrap().cycle;
    sample_where(&state, GENEROUS, |x| x.cycle > at + 700).unwrap();
    ok(Command::new(CommandKind::SetController).with_joint(0).with_controller(Controller::Sosmcc));
    let back = sample_where(&state, GENEROUS, |x| x.joints[0].controller() == Ok(Controller::Sosmcc)).unwrap();
    sample_where(&state, GENEROUS, |x| x.cycle > back.cycle + 700).unwrap();
    ok(Command::new(CommandKind::StopTrajectory));
    let held = sample_where(&state, GENEROUS, |x| x.joints[0].trajectory_active == 0).unwrap().cycle;
    sample_where(&state, GENEROUS, |x| x.cycle > held + 300).unwrap();
    ok(Command::new(CommandKind::Stop));
    let last = sample_where(&state, GENEROUS, |x| x.mode() == Ok(DaemonMode::Disabled)).unwrap();
    assert_eq!(last.fault_bits, 0, "no fault in the session");
    // Recording each command as applied allocates nothing on the control thread (exod counts
    // only as root, where it runs real-time).
    if common::is_root() {
        assert_eq!(last.timing.allocations_in_loop, 0, "the control thread allocated");
    }
    // What the logger has by now is a prefix of the session from cycle 1: replay replays it.
    sample_where(&state, GENEROUS, |x| x.cycle > last.cycle + 200).unwrap();
    stop.store(true, Ordering::SeqCst);
    logger.join().unwrap().expect("exo-logger recorded");
    exod.signal(nix::sys::signal::Signal::SIGTERM);
    let _ = exod.finish();
    Session { log, config: s.config, dir, enabled_at: enabled }
}

fn exod(args: &[&std::ffi::OsStr]) -> Output {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exod")).args(args).output().unwrap();
    println!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// The session's config with `from` replaced by `to`, as `name` beside it.
fn edited(s: &Session, name: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(&s.config).unwrap();
    assert!(text.contains(from), "the session's config has {from:?}");
    let path = s.dir.join(name);
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    path
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_session_on_the_simulated_rig_replays_bit_identical_in_every_cycle() {
    let s = session();
    let out = exod(&["replay".as_ref(), s.log.as_os_str()]);
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(0), "{text}");
    assert!(text.contains("bit-identical to the log in every cycle"), "{text}");
    // Every command was applied again: enable, start, gains, two switches, stop-trajectory, stop.
    let c = exo_logger::verify::read(&s.log).unwrap();
    let cycles = c.states.len();
    assert!(cycles > 3500, "{cycles} cycles");
    assert!(text.contains(&format!("replayed {cycles} cycles and 7 commands")), "{text}");
    assert_eq!(c.metadata["exo-logger"]["log_format"], exo_logger::file::LOG_FORMAT.to_string());
}

/// The log with joint 0's θ of one cycle moved by 1 µrad: the replay departs there, first in
/// observer 2's estimate x̂4 (x3 = θ − q is its input, eq. 9).
#[test]
fn a_tampered_theta_diverges_at_its_cycle_in_observer_2() {
    let s = session();
    let c = exo_logger::verify::read(&s.log).unwrap();
    // A cycle where SOSMCC drives the knee along the trajectory (its terms are the sample's).
    let k = c
        .states
        .iter()
        .map(|r| &r.state)
        .find(|x| x.cycle > s.enabled_at + 300 && x.joints[0].controller == "sosmcc" && x.joints[0].trajectory_active)
        .unwrap()
        .cycle;
    let tampered = s.dir.join("tampered.mcap");
    rewrite(&s.log, &tampered, k);
    let out = exod(&["replay".as_ref(), tampered.as_os_str()]);
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(3), "{text}");
    assert!(text.contains(&format!("DIVERGED at cycle {k}, joint 0: x4_hat diverged first")), "{text}");
}

/// Another SOSMCC k2: the replay departs in the super-twisting integral z_m (eq. 10) the gain
/// enters, at the first cycle it acts, the observers, the surface and u_m still the logged ones.
#[test]
fn another_config_diverges_at_the_first_cycle_its_law_runs() {
    let s = session();
    let other = edited(s, "other.toml", "k2 = 1.0e5", "k2 = 1.2e5");
    let out = exod(&["replay".as_ref(), s.log.as_os_str(), "--config".as_ref(), other.as_os_str()]);
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(3), "{text}");
    // k2 enters z_m's update (eq. 10) as k2·sign(s): the first cycle with s ≠ 0 (the law steps
    // in every cycle, its background observers too, disabled or not).
    let c = exo_logger::verify::read(&s.log).unwrap();
    let first = c.states.iter().find(|r| r.state.joints[0].s.0 != 0.0).unwrap().state.cycle;
    assert!(text.contains(&format!("DIVERGED at cycle {first}, joint 0: z_m diverged first")), "{text}");
}

/// The what-if: PD instead of SOSMCC over the logged session, `exod simulate`'s CSV, SVG and
/// summary, and a report that says the loop was open.
#[test]
fn the_what_if_writes_the_simulate_report_with_the_loop_open() {
    let s = session();
    let other = edited(s, "pd.toml", "controller = \"sosmcc\"", "controller = \"pd\"");
    let dir = s.dir.join("what-if");
    let out = exod(&[
        "replay".as_ref(),
        s.log.as_os_str(),
        "--config".as_ref(),
        other.as_os_str(),
        "--out".as_ref(),
        dir.as_os_str(),
    ]);
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(0), "{text}");
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(report.contains("**The loop is open.**"), "{report}");
    let cycles = exo_logger::verify::read(&s.log).unwrap().states.len();
    let csv = std::fs::read_to_string(dir.join("replay_pd.csv")).unwrap();
    assert!(csv.starts_with("t_s,q_r_deg,q_deg,theta_deg"), "the simulate CSV's columns");
    assert_eq!(csv.lines().count(), cycles + 1, "one row per cycle");
    assert!(std::fs::read_to_string(dir.join("replay_pd.svg")).unwrap().starts_with("<svg"));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["controller"], "pd");
    assert!(summary["rms_error_deg"].as_f64().is_some_and(|e| e > 0.0));
    assert!(text.contains("the what-if departs from the log at"), "{text}");
    // No plant truth in a log: the true disturbances are NaN.
    let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!((row[14], row[15]), ("NaN", "NaN"), "d1_true, d2_true");
}

/// `input` with joint 0's θ at `cycle` moved by 1e-6 rad (the rest as it was).
fn rewrite(input: &Path, output: &Path, cycle: u64) {
    use mcap::records::Record;
    let buf = std::fs::read(input).unwrap();
    let file = std::io::BufWriter::new(std::fs::File::create(output).unwrap());
    let mut w = mcap::WriteOptions::new().profile("").create(file).unwrap();
    let mut changed = 0;
    for record in exo_logger::intact::IntactRecords::new(&buf) {
        match record {
            Record::Schema { header, data } => {
                w.add_schema_with_id(header.id, &header.name, &header.encoding, &data).unwrap();
            }
            Record::Channel(c) => {
                w.add_channel_with_id(c.id, c.schema_id, &c.topic, &c.message_encoding, &c.metadata).unwrap();
            }
            Record::Message { header, data } => {
                let mut v: serde_json::Value = serde_json::from_slice(&data).unwrap();
                let data = if v["cycle"].as_u64() == Some(cycle) && v.get("joints").is_some() {
                    let theta = v["joints"][0]["theta"].as_f64().unwrap();
                    v["joints"][0]["theta"] = (theta + 1e-6).into();
                    changed += 1;
                    serde_json::to_vec(&v).unwrap()
                } else {
                    data.into_owned()
                };
                w.write_to_known_channel(&header, &data).unwrap();
            }
            Record::Metadata(m) => w.write_metadata(&m).unwrap(),
            Record::DataEnd(_) => break,
            _ => {}
        }
    }
    w.finish().unwrap();
    assert_eq!(changed, 1, "cycle {cycle} is in the log once");
}

#[test]
fn a_log_without_the_session_s_first_cycle_is_refused() {
    let s = session();
    let mut c = exo_logger::verify::read(&s.log).unwrap();
    c.states.remove(0);
    let cfg = exo_daemon::config::Config::load(&s.config).unwrap();
    let e = exo_daemon::replay::replay(&c, &cfg, true, |_| {}).unwrap_err().to_string();
    assert!(e.contains("the log starts at cycle 2"), "{e}");
    let mut c = exo_logger::verify::read(&s.log).unwrap();
    c.states.remove(100);
    let e = exo_daemon::replay::replay(&c, &cfg, true, |_| {}).unwrap_err().to_string();
    assert!(e.contains("cycles 101 to 101 are missing"), "{e}");
    let c = exo_logger::verify::read(&s.log).unwrap();
    let mut ideal = cfg.clone();
    ideal.plant.drive.torque_quantum_nm = 0.0;
    let e = exo_daemon::replay::replay(&c, &ideal, true, |_| {}).unwrap_err().to_string();
    assert!(e.contains("torque_quantum_nm = 0"), "{e}");
    let mut can = cfg.clone();
    can.rig.kind = exo_daemon::config::RigKind::Can;
    let e = exo_daemon::replay::replay(&c, &can, true, |_| {}).unwrap_err().to_string();
    assert!(e.contains("a CAN rig's log"), "{e}");
}

/// A command's logged reply that the replayed loop does not give is a divergence at the cycle
/// the command took effect; an experiment or exercise in the log stops the replay with a message.
#[test]
fn a_command_s_reply_is_compared_and_an_experiment_is_not_replayed() {
    let s = session();
    let cfg = exo_daemon::config::Config::load(&s.config).unwrap();
    let mut c = exo_logger::verify::read(&s.log).unwrap();
    let applied = |e: &exo_client_common::json::EventJson| e.kind == "command_applied";
    let start = c
        .event_records
        .iter_mut()
        .find(|e| applied(e) && e.code == u32::from(CommandKind::StartTrajectory.to_raw()))
        .unwrap();
    start.new_value.0 = f64::from(ReasonCode::WrongMode.to_raw());
    let after = start.old_value.0 as u64;
    let o = exo_daemon::replay::replay(&c, &cfg, true, |_| {}).unwrap();
    let d = o.divergence.expect("the reply differs");
    assert_eq!(
        (d.cycle, d.term.as_str()),
        (after + 1, format!("command (start_trajectory after cycle {after})").as_str())
    );
    assert_eq!((d.logged.as_str(), d.replayed.as_str()), ("wrong_mode", "ok"));
    let mut c = exo_logger::verify::read(&s.log).unwrap();
    let e =
        c.event_records.iter_mut().find(|e| applied(e) && e.code == u32::from(CommandKind::StopTrajectory.to_raw()));
    e.unwrap().code = u32::from(CommandKind::StartIdentification.to_raw());
    let e = exo_daemon::replay::replay(&c, &cfg, true, |_| {}).unwrap_err().to_string();
    assert!(e.contains("a start_identification (its parameters are not in the log"), "{e}");
}
