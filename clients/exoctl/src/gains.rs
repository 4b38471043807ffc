//! `exoctl get-gains` and `exoctl params`: the gains exod has now (every law's, the active one
//! marked), and what each gain means, its unit and its bounds, as text or JSON.
//!
//! The values are exod's answer to a `get_gains` ([`JointGains`]: what the accepted commands
//! left, not the configuration file); the bounds are the gain checker's own table in
//! `exo-control` ([`exo_control::gains::bounds_of`]), the meanings and units the wire code's
//! ([`GainId::meaning`], [`GainId::unit`]).

use serde::Serialize;
use std::collections::BTreeMap;

use exo_control::gains::{bounds_of, Bound};
use exo_control::ControllerKind;
use exo_ipc_types::{Controller, GainId, JointGains};

/// One law of one joint in `get-gains --json`.
#[derive(Debug, Serialize)]
pub struct LawJson {
    /// `pd`, `smc`, `smc_bl`, `sosmcc`.
    pub law: String,
    /// Whether it drives the joint.
    pub active: bool,
    /// Its gains by name, SI.
    pub gains: BTreeMap<String, f64>,
}

/// One joint in `get-gains --json`.
#[derive(Debug, Serialize)]
pub struct JointGainsJson {
    /// The joint.
    pub joint: u8,
    /// The law driving it.
    pub active: String,
    /// Every law's gains, in wire order of the laws.
    pub laws: Vec<LawJson>,
}

fn name_of<T: Copy>(v: Result<T, exo_ipc_types::UnknownValue>, name: fn(T) -> &'static str) -> String {
    v.map_or_else(|e| format!("unknown({})", e.value), |v| name(v).to_owned())
}

impl From<&JointGains> for JointGainsJson {
    fn from(g: &JointGains) -> Self {
        let mut laws: Vec<LawJson> = Vec::new();
        for lg in g.gains() {
            let law = name_of(lg.controller(), Controller::name);
            if laws.last().is_none_or(|l| l.law != law) {
                laws.push(LawJson { active: lg.controller == g.active, law: law.clone(), gains: BTreeMap::new() });
            }
            if let Some(l) = laws.last_mut() {
                l.gains.insert(name_of(lg.id(), GainId::name), lg.value);
            }
        }
        JointGainsJson { joint: g.joint, active: name_of(g.active(), Controller::name), laws }
    }
}

/// `get-gains --json`: `{"joints": [...]}`.
pub fn gains_json(joints: &[JointGains]) -> String {
    let joints: Vec<JointGainsJson> = joints.iter().map(JointGainsJson::from).collect();
    serde_json::to_string_pretty(&serde_json::json!({ "joints": joints }))
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// `get-gains` as text: per joint, every law with its gains and units, the active law marked
/// `(active)`.
pub fn gains_text(joints: &[JointGains]) -> String {
    let mut out = String::new();
    for j in joints.iter().map(JointGainsJson::from) {
        out += &format!("joint {}: {} active\n", j.joint, j.active);
        for law in &j.laws {
            out += &format!("  {}{}\n", law.law, if law.active { " (active)" } else { "" });
            for (name, value) in &law.gains {
                let unit = GainId::from_name(name).map_or("", GainId::unit);
                out += &format!("    {name:<20} {value:>14} {unit}\n");
            }
        }
    }
    out
}

/// The laws that have gain `id` (as a `set_gains` addresses it), the checker's kind of each.
fn laws_of(id: GainId) -> Vec<ControllerKind> {
    Controller::ALL
        .iter()
        .filter(|c| c.gains().contains(&id))
        .filter_map(|c| ControllerKind::ALL.into_iter().find(|k| k.name() == c.name()))
        .collect()
}

/// One row of the checker's bounds table in `params --json`.
#[derive(Debug, Serialize)]
pub struct BoundJson {
    /// The checked quantity (the gain itself, or c3, c1, observer l5 it enters).
    pub checks: String,
    /// Smallest accepted value.
    pub min: f64,
    /// Largest accepted value.
    pub max: f64,
    /// Unit and why, as the checker's table gives them.
    pub why: String,
}

impl From<&Bound> for BoundJson {
    fn from(b: &Bound) -> Self {
        BoundJson { checks: b.name.to_owned(), min: b.min, max: b.max, why: b.why.to_owned() }
    }
}

/// One gain in `params --json`.
#[derive(Debug, Serialize)]
pub struct ParamJson {
    /// Its name (`exoctl set-gains NAME=VALUE`).
    pub name: String,
    /// What it is.
    pub meaning: String,
    /// Its SI unit.
    pub unit: String,
    /// The bounds the gain checker holds it to, per law that has it.
    pub bounds: BTreeMap<String, Vec<BoundJson>>,
}

/// Every gain's meaning, unit and bounds.
pub fn params() -> Vec<ParamJson> {
    GainId::ALL
        .iter()
        .map(|&id| ParamJson {
            name: id.name().to_owned(),
            meaning: id.meaning().to_owned(),
            unit: id.unit().to_owned(),
            bounds: laws_of(id)
                .into_iter()
                .map(|law| (law.name().to_owned(), bounds_of(law, id.name()).map(BoundJson::from).collect()))
                .collect(),
        })
        .collect()
}

/// `params --json`: `{"gains": [...]}`.
pub fn params_json() -> String {
    serde_json::to_string_pretty(&serde_json::json!({ "gains": params() }))
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// `params` as text.
pub fn params_text() -> String {
    let mut out = String::new();
    for p in params() {
        out += &format!("{} [{}]: {}\n", p.name, p.unit, p.meaning);
        for (law, bounds) in &p.bounds {
            for b in bounds {
                let what = if b.checks == p.name || (p.name == "ks" && b.checks == "k_s") {
                    String::new()
                } else {
                    format!(" {} in", b.checks)
                };
                out += &format!("  {law}:{what} [{}, {}] ({})\n", b.min, b.max, b.why);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_control::gains::bounds_table;

    fn answer() -> JointGains {
        let mut g = JointGains::new(9, 0, 1, Controller::Sosmcc);
        g.push(Controller::Pd, GainId::Kp1, 30.0).unwrap();
        g.push(Controller::Pd, GainId::Kd1, 0.05).unwrap();
        g.push(Controller::Sosmcc, GainId::K1, 18.0).unwrap();
        g.push(Controller::Sosmcc, GainId::SurfaceZ, 2.0).unwrap();
        g
    }

    #[test]
    fn get_gains_shows_every_law_with_the_active_one_marked() {
        let t = gains_text(&[answer()]);
        assert!(t.starts_with("joint 0: sosmcc active\n  pd\n"), "{t}");
        assert!(t.contains("  sosmcc (active)\n"), "{t}");
        assert!(t.contains("kp1") && t.contains("30 rad/rad"), "{t}");
        assert!(t.contains("surface_z") && t.contains("2 rad/s"), "{t}");
        let v: serde_json::Value = serde_json::from_str(&gains_json(&[answer()])).unwrap();
        let j = &v["joints"][0];
        assert_eq!((&j["joint"], &j["active"]), (&0.into(), &"sosmcc".into()));
        assert_eq!(
            j["laws"][0],
            serde_json::json!({"law": "pd", "active": false, "gains": {"kp1": 30.0, "kd1": 0.05}})
        );
        assert_eq!(j["laws"][1]["active"], true);
        assert_eq!(j["laws"][1]["gains"]["k1"], 18.0);
    }

    /// Every gain with its meaning and unit, and for each law that has it every row of that
    /// law's bounds table it enters, as the checker's table has it.
    #[test]
    fn params_show_every_gain_with_the_checker_s_bounds() {
        for c in Controller::ALL {
            assert!(ControllerKind::ALL.iter().any(|k| k.name() == c.name()), "{c} is a law the checker knows");
        }
        let v: serde_json::Value = serde_json::from_str(&params_json()).unwrap();
        let gains = v["gains"].as_array().unwrap();
        assert_eq!(gains.len(), GainId::ALL.len());
        let text = params_text();
        for (g, id) in gains.iter().zip(GainId::ALL) {
            assert_eq!(
                (&g["name"], &g["unit"], &g["meaning"]),
                (&id.name().into(), &id.unit().into(), &id.meaning().into())
            );
            let laws = g["bounds"].as_object().unwrap();
            assert!(!laws.is_empty(), "{} has bounds", id.name());
            for (law, rows) in laws {
                assert!(!rows.as_array().unwrap().is_empty(), "{} of {law} has bounds", id.name());
                let kind = ControllerKind::ALL.into_iter().find(|k| k.name() == law).unwrap();
                let table = bounds_table(kind);
                for row in rows.as_array().unwrap() {
                    let b = table.iter().find(|b| b.name == row["checks"]).expect("a row of the checker's table");
                    assert_eq!((row["min"].as_f64(), row["max"].as_f64()), (Some(b.min), Some(b.max)));
                    assert!(text.contains(&format!("[{}, {}] ({})", b.min, b.max, b.why)), "{}\n{text}", b.name);
                }
            }
        }
        let by = |n: &str| gains.iter().find(|g| g["name"] == n).unwrap();
        assert_eq!(by("kp2")["bounds"]["pd"][0]["max"], 5000.0);
        assert_eq!(by("surface_z")["bounds"].as_object().unwrap().len(), 3, "sosmcc, smc, smc_bl");
        let checks: Vec<&str> = by("surface_z")["bounds"]["smc"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["checks"].as_str().unwrap())
            .collect();
        assert_eq!(checks, ["c3", "c1"]);
        assert_eq!(by("observer_bandwidth2")["bounds"]["sosmcc"][0]["checks"], "observer l5");
        assert!(text.contains("kp2 [N·m/rad]: cascade PD"), "{text}");
        assert!(text.contains("  smc: c3 in [0.1, 4000]"), "{text}");
    }
}
