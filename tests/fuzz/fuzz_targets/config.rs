//! exod's configuration parser, `Config::parse`, and the CAN rig's own
//! `CanRigConfig::from_toml_document` + `validate`, on arbitrary text and on structured
//! mutations of the shipped config/exod.toml (one to four leaves replaced by an arbitrary
//! number, integer, bool or string, or removed), both as shipped (simulated rig) and with a
//! `[rig.can]` section (CAN rig).
//!
//! Checks: no panic; whenever parsing succeeds, every value is within the bounds that
//! `Config::validate` / `CanRigConfig::validate` promise (checked here independently, from
//! their docs and messages).
#![no_main]

use arbitrary::{Arbitrary, Unstructured};
use exo_daemon::config::{Config, RigKind, DEFAULT_CONFIG};
use exo_drivers::can::config::EXAMPLE_TOML;
use exo_drivers::can::CanRigConfig;
use exo_drivers::canopen::NodeId;
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;
use toml::{Table, Value};

#[derive(Clone, Debug)]
enum Seg {
    Key(String),
    Index(usize),
}

struct Base {
    table: Table,
    leaves: Vec<Vec<Seg>>,
}

fn collect(v: &Value, path: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    match v {
        Value::Table(t) => {
            for (k, v) in t {
                path.push(Seg::Key(k.clone()));
                collect(v, path, out);
                path.pop();
            }
        }
        Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                path.push(Seg::Index(i));
                collect(v, path, out);
                path.pop();
            }
        }
        _ => out.push(path.clone()),
    }
}

fn base(table: Table) -> Base {
    let mut leaves = Vec::new();
    collect(&Value::Table(table.clone()), &mut Vec::new(), &mut leaves);
    Base { table, leaves }
}

/// The shipped config, and the same on the CAN rig (auto_start off, [rig.can] from the
/// drivers' example, the supervisor required as a CAN rig must).
fn bases() -> &'static [Base; 2] {
    static BASES: OnceLock<[Base; 2]> = OnceLock::new();
    BASES.get_or_init(|| {
        let sim: Table = toml::from_str(DEFAULT_CONFIG).expect("shipped config is TOML");
        let mut can = sim.clone();
        let example: Table = toml::from_str(EXAMPLE_TOML).expect("example is TOML");
        let rig = can["rig"].as_table_mut().expect("[rig]");
        rig.insert("kind".into(), Value::String("can".into()));
        rig.insert("auto_start".into(), Value::Boolean(false));
        rig.insert("can".into(), example["rig"]["can"].clone());
        if let Some(ipc) = can.get_mut("ipc").and_then(Value::as_table_mut) {
            ipc.insert("require_supervisor".into(), Value::Boolean(true));
        }
        let text = toml::to_string(&can).expect("serialises");
        Config::parse(&text, "can-base.toml").expect("the CAN base config is valid");
        [base(sim), base(can)]
    })
}

fn leaf_mut<'a>(t: &'a mut Table, path: &[Seg]) -> Option<&'a mut Value> {
    let (first, rest) = path.split_first()?;
    let Seg::Key(k) = first else { return None };
    let mut v = t.get_mut(k)?;
    for s in rest {
        v = match s {
            Seg::Key(k) => v.as_table_mut()?.get_mut(k)?,
            Seg::Index(i) => v.as_array_mut()?.get_mut(*i)?,
        };
    }
    Some(v)
}

fn remove(t: &mut Table, path: &[Seg]) {
    let Some((Seg::Key(last), parent)) = path.split_last() else { return };
    if parent.is_empty() {
        t.remove(last);
    } else if let Some(Value::Table(p)) = leaf_mut(t, parent) {
        p.remove(last);
    }
}

/// A float near the edges that validation has to get right.
fn float(u: &mut Unstructured<'_>, old: f64) -> arbitrary::Result<f64> {
    const EDGES: [f64; 24] = [
        0.0,
        -0.0,
        1e-310,
        -1e-310,
        1e-300,
        1e300,
        f64::MAX,
        f64::MIN,
        f64::MIN_POSITIVE,
        f64::EPSILON,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NAN,
        -1.0,
        1e-4,
        0.1,
        1.0,
        10.0,
        65.535,
        65.536,
        3600.0,
        -0.2,
        0.0005,
        0.9999999999999999,
    ];
    Ok(match u8::arbitrary(u)? % 4 {
        0 => f64::arbitrary(u)?,
        1 => EDGES[usize::from(u8::arbitrary(u)?) % EDGES.len()],
        2 => old * f64::from(i8::arbitrary(u)?) / 16.0,
        _ => old + f64::from(i16::arbitrary(u)?) * old.abs().max(1e-3) * 1e-3,
    })
}

fn mutate(u: &mut Unstructured<'_>) -> arbitrary::Result<String> {
    let b = &bases()[usize::from(bool::arbitrary(u)?)];
    let mut t = b.table.clone();
    for _ in 0..u.int_in_range(1..=4)? {
        let path = &b.leaves[u.choose_index(b.leaves.len())?];
        let choice = u8::arbitrary(u)? % 8;
        if choice == 7 {
            remove(&mut t, path);
            continue;
        }
        let Some(v) = leaf_mut(&mut t, path) else { continue };
        let old = match v {
            Value::Float(f) => *f,
            Value::Integer(i) => *i as f64,
            _ => 1.0,
        };
        *v = match choice {
            0..=2 => Value::Float(float(u, old)?),
            3 => Value::Integer(i64::arbitrary(u)?),
            4 => Value::Integer((old as i64).saturating_add(i64::from(i8::arbitrary(u)?))),
            5 => Value::Boolean(bool::arbitrary(u)?),
            _ => Value::String(String::arbitrary(u)?),
        };
    }
    Ok(toml::to_string(&t).unwrap_or_default())
}

fn finite_pos(key: &str, v: f64) {
    assert!(v.is_finite() && v > 0.0, "accepted {key} = {v} (must be finite and > 0)");
}

fn finite_non_neg(key: &str, v: f64) {
    assert!(v.is_finite() && v >= 0.0, "accepted {key} = {v} (must be finite and >= 0)");
}

/// What `Config::validate` promises about an accepted configuration.
fn check_config(c: &Config) {
    let l = &c.control_loop;
    assert!(l.period_s.is_finite() && (1e-4..=0.1).contains(&l.period_s), "period_s = {}", l.period_s);
    assert!((1..=99).contains(&l.priority), "priority = {}", l.priority);
    assert!(l.overrun_limit >= 1);
    assert!(l.stop_ramp_s.is_finite() && (0.0..=10.0).contains(&l.stop_ramp_s), "stop_ramp_s = {}", l.stop_ramp_s);
    let dt = l.control_dt();
    assert!(dt.is_finite() && dt >= 1e-4 && dt <= l.period_s, "control dt {dt}");
    if dt != l.period_s {
        assert_eq!(c.rig.kind, RigKind::Can);
    }
    match c.rig.kind {
        RigKind::Can => {
            assert!(!c.rig.auto_start, "auto_start on the CAN rig");
            let can = c.rig.can.as_ref().expect("kind = can without [rig.can]");
            assert!(can.validate_for_period(l.period_s).is_ok());
            check_can(can);
            assert_eq!(can.joints.len(), c.joints.len());
            assert!(can.master_heartbeat_period_s >= l.period_s);
            assert!(can.heartbeat_timeout_s >= 2.0 * l.period_s);
            // The anti-windup's torque grid is the drive's: 1 ‰ of the rated torque at the knee.
            for (cj, j) in can.joints.iter().zip(&c.joints) {
                let step = cj.scaling().expect("accepted scaling").joint_torque_from_per_mille(1);
                let q = j.actuator.torque_quantum_nm;
                assert!((q - step).abs() <= 1e-9 * step, "torque_quantum_nm {q} on a drive of {step} N·m per ‰");
            }
        }
        RigKind::Sim => {}
    }
    let to = c.ipc.supervisor_timeout_s;
    assert!(to.is_finite() && (0.01..=10.0).contains(&to), "supervisor_timeout_s = {to}");
    let age = c.ipc.command_max_age_s;
    assert!(age.is_finite() && (0.01..=2.0).contains(&age), "command_max_age_s = {age}");
    assert!(!c.ipc.prefix.is_empty());
    assert!(c.ipc.prefix.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_/".contains(ch)), "{:?}", c.ipc.prefix);
    assert!(c.plant.validate().is_ok());
    let e = &c.experiments;
    for (k, v) in [
        ("load.mass", e.load.mass),
        ("load.distance", e.load.distance),
        ("spasticity.peak_nm", e.spasticity.peak_nm),
        ("matched", e.matched_amplitude_nm),
        ("noisy_encoder_counts", e.noisy_encoder_counts),
    ] {
        finite_non_neg(k, v);
    }
    assert!((1..=6).contains(&c.joints.len()));
    for j in &c.joints {
        finite_pos("torque_limit_nm", j.torque_limit_nm);
        let (lo, hi) = exo_control::controller::TRANSFER_S_RANGE;
        assert!((lo..=hi).contains(&j.transfer_s), "transfer_s {}", j.transfer_s);
        let l = &j.limits;
        for (k, v) in [
            ("max_velocity_deg_s", l.max_velocity_deg_s),
            ("max_torque_rate_nm_s", l.max_torque_rate_nm_s),
            ("max_interaction_torque_nm", l.max_interaction_torque_nm),
            ("following_error_floor_deg", l.following_error_floor_deg),
            ("max_deflection_deg", l.max_deflection_deg),
            ("max_encoder_step_deg", l.max_encoder_step_deg),
            ("encoder_freeze_motion_deg", l.encoder_freeze_motion_deg),
        ] {
            finite_pos(k, v);
        }
        finite_non_neg("following_error_per_speed_s", l.following_error_per_speed_s);
        finite_non_neg("friction_compensation_nm", l.friction_compensation_nm);
        assert!(l.encoder_freeze_cycles >= 1);
        let ([hl, hh], [sl, sh]) = (l.rom_hard_deg, l.rom_soft_deg);
        assert!([hl, hh, sl, sh].iter().all(|v| v.is_finite()));
        assert!(hl < sl && sl < sh && sh < hh, "rom soft {:?} hard {:?}", l.rom_soft_deg, l.rom_hard_deg);
        for (k, v) in [
            ("model.motor_inertia", j.model.motor_inertia),
            ("model.stiffness", j.model.stiffness),
            ("model.link_inertia", j.model.link_inertia),
            ("pd.derivative_cutoff", j.pd.derivative_cutoff),
            ("smc.z", j.smc.z),
            ("smc.omega_p", j.smc.omega_p),
            ("smc.velocity_cutoff", j.smc.velocity_cutoff),
            ("sosmcc.z", j.sosmcc.z),
            ("sosmcc.omega_p", j.sosmcc.omega_p),
            ("sosmcc.k1", j.sosmcc.k1),
            ("sosmcc.k2", j.sosmcc.k2),
            ("sosmcc.k3", j.sosmcc.k3),
        ] {
            finite_pos(k, v);
        }
        for (k, v) in [("pd.kp1", j.pd.kp1), ("pd.kd1", j.pd.kd1), ("pd.kp2", j.pd.kp2), ("pd.kd2", j.pd.kd2)] {
            finite_non_neg(k, v);
        }
        finite_non_neg("smc.k_s", j.smc.k_s);
        for o in [&j.sosmcc.observer_unmatched, &j.sosmcc.observer_matched] {
            o.lambda.iter().for_each(|&l| finite_pos("observer lambda", l));
            finite_pos("observer bandwidth", o.bandwidth);
            assert!(o.gamma.is_finite() && o.gamma > -0.2 && o.gamma < 0.0, "gamma {}", o.gamma);
            assert!((1..=100).contains(&o.substeps));
        }
        // What the accepted values turn into: the observer's scaled coefficients
        // (λj·ω^(6−j)) must stay finite, or the law runs on infinities.
        let g = j.sosmcc_gains();
        for l in g.observer_unmatched.lambda.iter().chain(g.observer_matched.lambda.iter()) {
            assert!(l.is_finite() && *l > 0.0, "accepted observer gains scale to {l} ({:?})", j.sosmcc);
        }
    }
}

/// What `CanRigConfig::validate` promises.
fn check_can(c: &CanRigConfig) {
    assert!(!c.interface.is_empty() && c.interface.len() <= 15, "interface {:?}", c.interface);
    assert!(!c.interface.bytes().any(|b| b == b'/' || b.is_ascii_whitespace() || b == 0));
    assert!(NodeId::new(c.master_node_id).is_some());
    for (k, v) in [
        ("master_heartbeat_period_s", c.master_heartbeat_period_s),
        ("node_heartbeat_period_s", c.node_heartbeat_period_s),
        ("heartbeat_timeout_s", c.heartbeat_timeout_s),
        ("drive_heartbeat_consumer_timeout_s", c.drive_heartbeat_consumer_timeout_s),
        ("sdo_timeout_s", c.sdo_timeout_s),
        ("boot_timeout_s", c.boot_timeout_s),
        ("fault_reset_timeout_s", c.fault_reset_timeout_s),
    ] {
        assert!(v.is_finite() && v > 0.0 && v <= 3600.0, "accepted {k} = {v}");
    }
    for (k, v) in [
        ("node_heartbeat_period_s", c.node_heartbeat_period_s),
        ("drive_heartbeat_consumer_timeout_s", c.drive_heartbeat_consumer_timeout_s),
    ] {
        let ms = (v * 1000.0).round();
        assert!((1.0..=65535.0).contains(&ms), "accepted {k} = {v}: not a u16 of ms");
    }
    assert!(c.heartbeat_timeout_s > c.node_heartbeat_period_s);
    assert!(c.drive_heartbeat_consumer_timeout_s > c.master_heartbeat_period_s);
    let f = c.sync_deadline_fraction;
    assert!(f.is_finite() && f > 0.0 && f < 1.0, "sync_deadline_fraction {f}");
    assert!((1..=1000).contains(&c.missing_pdo_limit));
    assert!(c.sdo_retries <= 10);
    assert!((1..=CanRigConfig::MAX_JOINTS).contains(&c.joints.len()));
    let mut ids = vec![c.master_node_id];
    for j in &c.joints {
        for id in [j.drive_node, j.encoder_node] {
            assert!(NodeId::new(id).is_some(), "node id {id}");
            assert!(!ids.contains(&id), "node id {id} used twice");
            ids.push(id);
        }
        let s = j.scaling().expect("validate accepted the joint's scaling");
        assert!(s.reduction().is_finite() && s.reduction() > 0.0);
        // The conversion factors of an accepted scaling must be finite.
        let theta = s.theta_from_increments(i32::MAX);
        let omega = s.joint_velocity_from_wire(i32::MAX);
        let tau = s.joint_torque_from_per_mille(i16::MAX);
        assert!(theta.is_finite() && omega.is_finite() && tau.is_finite(), "{j:?}: {theta} {omega} {tau}");
    }
}

fn check_text(text: &str) {
    if let Ok(c) = Config::parse(text, "fuzz.toml") {
        check_config(&c);
    }
    if let Ok(Some(can)) = CanRigConfig::from_toml_document(text) {
        if can.validate().is_ok() {
            check_can(&can);
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    if mode & 1 == 0 {
        if let Ok(text) = std::str::from_utf8(rest) {
            check_text(text);
        }
    } else if let Ok(text) = mutate(&mut Unstructured::new(rest)) {
        check_text(&text);
    }
});
