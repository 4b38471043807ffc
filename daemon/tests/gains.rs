//! Gains that survive a restart, with their audit trail (docs/tuning.md "Keep gains"), and
//! `exoctl get-gains` showing the gains exod has (the accepted ones, not the configuration's):
//! `save-gains` writes the gains accepted so far to `state_dir/gains.toml`, the next exod starts
//! from them, every accepted change is a line of `state_dir/gains-audit.log` that only grows,
//! and a gains file exod would refuse ends it with status 78, naming the file and the key.

mod common;

use common::{connect, exoctl, exod_run, send, setup, Running};
use exo_daemon::config::Config;
use exo_daemon::gains_file::{AUDIT_FILE, GAINS_FILE};
use exo_ipc_types::{Command, CommandKind, CommandReply, GainId};
use nix::sys::signal::Signal;

fn set_kp1(client: &exo_ipc_types::control::Socket, id: u64, kp1: f64) -> CommandReply {
    let mut c = Command::new(CommandKind::SetGains).with_joint(0).with_origin("gains-test").with_request_id(id);
    c.push_gain(GainId::Kp1, kp1).unwrap();
    send(client, c)
}

fn save(client: &exo_ipc_types::control::Socket, id: u64) -> CommandReply {
    send(client, Command::new(CommandKind::SaveGains).with_origin("gains-test").with_request_id(id))
}

#[test]
fn saved_gains_survive_a_restart_and_every_change_is_audited() {
    let s = setup("gains", |t| t);
    let kp1 = Config::default_config().joints[0].pd.kp1;
    let (a, b, c) = (kp1 * 1.1, kp1 * 1.2, kp1 * 0.9);
    let uid = nix::unistd::getuid();
    let audit = s.state_dir.join(AUDIT_FILE);

    let exod = Running::spawn(exod_run(&[], &s.config));
    let client = connect(&s.domain);
    for (id, v) in [(1, a), (2, b)] {
        let r = set_kp1(&client, id, v);
        assert!(r.is_accepted(), "{}", r.reason_text());
    }
    // exoctl get-gains: what exod has now, the accepted change included, the active law marked.
    let out = exoctl(&s.domain, &["get-gains", "0", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let laws = v["joints"][0]["laws"].as_array().unwrap();
    let law = |name: &str| laws.iter().find(|l| l["law"] == name).unwrap_or_else(|| panic!("{name} in {v}"));
    assert_eq!(law("pd")["gains"]["kp1"].as_f64(), Some(b), "{v}");
    let cfg = Config::default_config().joints[0].clone();
    assert_eq!(law("sosmcc")["gains"]["k1"].as_f64(), Some(cfg.sosmcc.k1), "{v}");
    assert_eq!(laws.len(), 4, "every law: {v}");
    assert_eq!((&law("sosmcc")["active"], &law("pd")["active"]), (&true.into(), &false.into()));
    let text = exoctl(&s.domain, &["get-gains"]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("joint 0: sosmcc active") && text.contains("sosmcc (active)"), "{text}");
    let missing = exoctl(&s.domain, &["get-gains", "3"]);
    assert_eq!(missing.status.code(), Some(1), "{}", String::from_utf8_lossy(&missing.stdout));
    assert!(String::from_utf8_lossy(&missing.stdout).contains("bad_joint"));
    let r = save(&client, 3);
    assert!(r.is_accepted(), "{}", r.reason_text());
    assert!(r.reason_text().contains(GAINS_FILE), "{}", r.reason_text());
    // A change after the save is audited, and not in the file.
    assert!(set_kp1(&client, 4, c).is_accepted());
    exod.signal(Signal::SIGTERM);
    let (code, err) = exod.finish();
    assert_eq!(code, Some(0), "{err}");
    let saved = std::fs::read_to_string(s.state_dir.join(GAINS_FILE)).unwrap();
    assert!(saved.contains(&format!("kp1 = {b:?}")), "{saved}");
    assert!(saved.contains(&format!("saved by uid {uid} (role engineer")), "{saved}");
    let first = std::fs::read_to_string(&audit).unwrap();
    let lines: Vec<&str> = first.lines().collect();
    assert_eq!(lines.len(), 3, "{first}");
    for (line, (old, new)) in lines.iter().zip([(kp1, a), (a, b), (b, c)]) {
        let what = format!("uid={uid} role=engineer origin=\"gains-test\" joint=0 law=pd kp1 {old:?} -> {new:?}");
        assert!(line.ends_with(&what) && line.contains('T') && line.contains('Z'), "{line}\nwanted …{what}");
    }

    // The next exod starts from the saved gains: its first change starts from b.
    let exod = Running::spawn(exod_run(&[], &s.config));
    let client = connect(&s.domain);
    let out = exoctl(&s.domain, &["get-gains", "0", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pd = v["joints"][0]["laws"].as_array().unwrap().iter().find(|l| l["law"] == "pd").unwrap().clone();
    assert_eq!(pd["gains"]["kp1"].as_f64(), Some(b), "the saved gain, not the configuration's: {v}");
    assert!(set_kp1(&client, 1, kp1).is_accepted());
    exod.signal(Signal::SIGTERM);
    let (code, err) = exod.finish();
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("saved gains loaded"), "{err}");
    let second = std::fs::read_to_string(&audit).unwrap();
    assert!(second.starts_with(&first), "the audit trail only grows:\n{first}\n---\n{second}");
    let last = second.lines().last().unwrap();
    assert!(last.ends_with(&format!("kp1 {b:?} -> {kp1:?}")), "{last}");

    // A gains file exod would refuse: exit 78, the file and the key named, nothing started.
    std::fs::write(s.state_dir.join(GAINS_FILE), saved.replace("kp2 = ", "kp2 = 1e4 # ")).unwrap();
    let out = exod_run(&["--duration", "1"], &s.config).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(78), "{err}");
    assert!(err.contains(GAINS_FILE) && err.contains("`joint[0].pd`") && err.contains("kp2"), "{err}");
}
