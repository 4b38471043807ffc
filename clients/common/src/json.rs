//! The JSON form of what exod publishes, and JSON schemas for it.
//!
//! The MCAP log stores every message as one JSON object (message encoding `json`) with a
//! JSON schema (schema encoding `jsonschema`) embedded in the file, so any MCAP reader —
//! Foxglove, the `mcap` CLI, the Python `mcap` package plus `json.loads` — can decode it
//! without exo's code. Values are SI (rad, rad/s, N·m, ns). Non-finite numbers, which plain
//! JSON cannot hold, are written as the strings `"NaN"`, `"inf"` and `"-inf"` ([`Num`]).
//! Enumerated codes are written as their names (`"enabled"`, `"sosmcc"`), unknown raw values
//! as `"unknown(N)"`.

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::{json, Value};

use exo_ipc_types::{Event, JointState, LoopTiming, Percentiles, StateSample};

use crate::format::{controller_name, event_kind_name, joint_mode_name, mode_name};

/// MCAP topic of state samples.
pub const STATE_TOPIC: &str = "exo/state";
/// MCAP topic of events.
pub const EVENTS_TOPIC: &str = "exo/events";
/// MCAP topic of the logger's gap / restart / discontinuity records.
pub const GAPS_TOPIC: &str = "exo/gaps";

/// Schema name of [`StateJson`].
pub const STATE_SCHEMA_NAME: &str = "exo.StateSample";
/// Schema name of [`EventJson`].
pub const EVENT_SCHEMA_NAME: &str = "exo.Event";
/// Schema name of [`GapJson`].
pub const GAP_SCHEMA_NAME: &str = "exo.Gap";

/// An `f64` that survives JSON: finite values as numbers, NaN/±∞ as `"NaN"`, `"inf"`,
/// `"-inf"` (`null` is read as NaN).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Num(pub f64);

impl From<f64> for Num {
    fn from(v: f64) -> Self {
        Num(v)
    }
}

impl Serialize for Num {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let v = self.0;
        if v.is_finite() {
            s.serialize_f64(v)
        } else if v.is_nan() {
            s.serialize_str("NaN")
        } else if v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }
}

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Num;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number or one of \"NaN\", \"inf\", \"-inf\"")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Num, E> {
                Ok(Num(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_unit<E: de::Error>(self) -> Result<Num, E> {
                Ok(Num(f64::NAN))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Num, E> {
                match v {
                    "NaN" => Ok(Num(f64::NAN)),
                    "inf" => Ok(Num(f64::INFINITY)),
                    "-inf" => Ok(Num(f64::NEG_INFINITY)),
                    _ => Err(E::invalid_value(de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(V)
    }
}

/// [`Percentiles`] in JSON (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct PercentilesJson {
    pub p50: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

impl From<&Percentiles> for PercentilesJson {
    fn from(p: &Percentiles) -> Self {
        PercentilesJson { p50: p.p50, p99: p.p99, p999: p.p999, max: p.max }
    }
}

/// [`LoopTiming`] in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct TimingJson {
    pub cycles: u64,
    pub overruns: u64,
    pub consecutive_overruns: u64,
    pub wake_latency_ns: PercentilesJson,
    pub compute_ns: PercentilesJson,
    pub allocations_in_loop: u64,
    pub minor_faults_in_loop: u64,
}

impl From<&LoopTiming> for TimingJson {
    fn from(t: &LoopTiming) -> Self {
        TimingJson {
            cycles: t.cycles,
            overruns: t.overruns,
            consecutive_overruns: t.consecutive_overruns,
            wake_latency_ns: (&t.wake_latency_ns).into(),
            compute_ns: (&t.compute_ns).into(),
            allocations_in_loop: t.allocations_in_loop,
            minor_faults_in_loop: t.minor_faults_in_loop,
        }
    }
}

/// [`JointState`] in JSON (SI; field meanings as in exo-ipc-types).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct JointJson {
    pub q: Num,
    pub theta: Num,
    pub x2_hat: Num,
    pub x4_hat: Num,
    pub z0_hat: Num,
    pub z1_hat: Num,
    pub eta0_hat: Num,
    /// `[q_r, q̇_r, q̈_r, q_r⁽³⁾, q_r⁽⁴⁾]`.
    pub q_r: [Num; 5],
    pub e1: Num,
    pub s: Num,
    pub u_m: Num,
    pub z_m: Num,
    pub torque_command: Num,
    pub controller: String,
    pub mode: String,
    pub trajectory_active: bool,
    /// `JOINT_FLAG_*` bits.
    pub flags: u8,
}

impl From<&JointState> for JointJson {
    fn from(j: &JointState) -> Self {
        JointJson {
            q: j.q.into(),
            theta: j.theta.into(),
            x2_hat: j.x2_hat.into(),
            x4_hat: j.x4_hat.into(),
            z0_hat: j.z0_hat.into(),
            z1_hat: j.z1_hat.into(),
            eta0_hat: j.eta0_hat.into(),
            q_r: j.q_r.map(Num),
            e1: j.e1.into(),
            s: j.s.into(),
            u_m: j.u_m.into(),
            z_m: j.z_m.into(),
            torque_command: j.torque_command.into(),
            controller: controller_name(j.controller),
            mode: joint_mode_name(j.mode),
            trajectory_active: j.is_trajectory_active(),
            flags: j.flags,
        }
    }
}

/// [`StateSample`] in JSON; `joints` holds only the meaningful joints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct StateJson {
    pub protocol_version: u32,
    pub sequence: u64,
    /// The publishing exod's session id, 16 hex digits.
    pub session: String,
    /// exod's CLOCK_MONOTONIC time of the cycle, ns.
    pub monotonic_ns: u64,
    pub cycle: u64,
    pub mode: String,
    pub no_rt: bool,
    pub fault_bits: u64,
    pub timing: TimingJson,
    pub joints: Vec<JointJson>,
}

impl From<&StateSample> for StateJson {
    fn from(s: &StateSample) -> Self {
        StateJson {
            protocol_version: s.protocol_version,
            sequence: s.sequence,
            session: session_hex(s.session),
            monotonic_ns: s.monotonic_ns,
            cycle: s.cycle,
            mode: mode_name(s.mode),
            no_rt: s.is_no_rt(),
            fault_bits: s.fault_bits,
            timing: (&s.timing).into(),
            joints: s.joints().iter().map(JointJson::from).collect(),
        }
    }
}

/// [`Event`] in JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct EventJson {
    pub protocol_version: u32,
    pub sequence: u64,
    /// The publishing exod's session id, 16 hex digits.
    pub session: String,
    pub monotonic_ns: u64,
    pub kind: String,
    /// `null` for events that concern no joint.
    pub joint: Option<u8>,
    pub code: u32,
    pub old_value: Num,
    pub new_value: Num,
    pub origin: String,
    /// The role the causing command was accepted under (`exod` for what exod did itself).
    pub role: String,
    /// The uid of the causing command's sender, from the kernel (exod's own for `exod`).
    pub sender_uid: u32,
    pub reason: String,
}

/// A session id as written in JSON: 16 hex digits (JSON numbers lose bits above 2^53).
pub fn session_hex(session: u64) -> String {
    format!("{session:016x}")
}

impl From<&Event> for EventJson {
    fn from(e: &Event) -> Self {
        EventJson {
            protocol_version: e.protocol_version,
            sequence: e.sequence,
            session: session_hex(e.session),
            monotonic_ns: e.monotonic_ns,
            kind: event_kind_name(e.kind),
            joint: e.joint(),
            code: e.code,
            old_value: e.old_value.into(),
            new_value: e.new_value.into(),
            origin: e.origin_lossy().into_owned(),
            role: e.role().map_or_else(|_| format!("unknown({})", e.role), |r| r.name().to_owned()),
            sender_uid: e.sender_uid,
            reason: e.reason_lossy().into_owned(),
        }
    }
}

/// What a [`GapJson`] record marks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GapKind {
    /// `lost` samples between `after_sequence` and `next_sequence` never reached the logger.
    Gap,
    /// The sequence went backwards: exod restarted. `lost` counts the new session's samples
    /// before `next_sequence` that were missed (`next_sequence - 1`).
    Restart,
    /// No sample for more than the discontinuity timeout (exod stopped, hung or restarting);
    /// `lost` is 0, `silent_ms` says how long.
    Discontinuity,
    /// `lost` samples arrived whose session is not the one of the exod holding the prefix lock
    /// (a forged or stray publisher): rejected, not in `exo/state`.
    Foreign,
    /// `lost` samples after `after_sequence` reached the logger but could not be written (disk
    /// full, I/O error); `next_sequence` is the first written again (`null` if it stopped first).
    Dropped,
}

/// A record on [`GAPS_TOPIC`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GapJson {
    /// What happened.
    pub kind: GapKind,
    /// The last sequence received before it (0 if none yet).
    pub after_sequence: u64,
    /// Samples known to be lost.
    pub lost: u64,
    /// The first sequence received after it (`null` for a discontinuity, which is written
    /// before samples resume).
    pub next_sequence: Option<u64>,
    /// For a discontinuity: ms since the last sample when it was detected.
    pub silent_ms: Option<u64>,
}

fn num_schema() -> Value {
    json!({"oneOf": [{"type": "number"}, {"enum": ["NaN", "inf", "-inf"]}]})
}

fn percentiles_schema() -> Value {
    json!({
        "type": "object",
        "description": "order statistics of a latency distribution, ns",
        "properties": {
            "p50": {"type": "integer"}, "p99": {"type": "integer"},
            "p999": {"type": "integer"}, "max": {"type": "integer"}
        },
        "required": ["p50", "p99", "p999", "max"]
    })
}

/// The JSON schema of [`StateJson`] (draft 2020-12).
pub fn state_schema() -> Value {
    let num = json!({"$ref": "#/$defs/num"});
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": STATE_SCHEMA_NAME,
        "description": "One exod control cycle (exo_ipc_types::StateSample v3). SI units: rad, rad/s, N·m, ns. Non-finite numbers are the strings NaN, inf, -inf.",
        "type": "object",
        "$defs": {"num": num_schema(), "percentiles": percentiles_schema()},
        "properties": {
            "protocol_version": {"type": "integer"},
            "sequence": {"type": "integer", "description": "+1 per published sample; restarts at 1 with exod"},
            "session": {"type": "string", "description": "the publishing exod's session id (16 hex digits, new at every start)"},
            "monotonic_ns": {"type": "integer", "description": "exod CLOCK_MONOTONIC at the cycle's scheduled start"},
            "cycle": {"type": "integer"},
            "mode": {"type": "string", "description": "disabled | enabled | stopping | fault | unknown(N)"},
            "no_rt": {"type": "boolean", "description": "exod runs without real-time privileges"},
            "fault_bits": {"type": "integer", "description": "active faults, bit assignments owned by exod"},
            "timing": {
                "type": "object",
                "properties": {
                    "cycles": {"type": "integer"},
                    "overruns": {"type": "integer"},
                    "consecutive_overruns": {"type": "integer"},
                    "wake_latency_ns": {"$ref": "#/$defs/percentiles"},
                    "compute_ns": {"$ref": "#/$defs/percentiles"},
                    "allocations_in_loop": {"type": "integer"},
                    "minor_faults_in_loop": {"type": "integer"}
                },
                "required": ["cycles", "overruns", "consecutive_overruns", "wake_latency_ns", "compute_ns",
                             "allocations_in_loop", "minor_faults_in_loop"]
            },
            "joints": {
                "type": "array",
                "maxItems": exo_ipc_types::MAX_JOINTS,
                "items": {
                    "type": "object",
                    "properties": {
                        "q": {"$ref": "#/$defs/num", "description": "joint angle, rad"},
                        "theta": {"$ref": "#/$defs/num", "description": "motor angle referred to the joint, rad"},
                        "x2_hat": {"$ref": "#/$defs/num", "description": "estimate of dq/dt, rad/s"},
                        "x4_hat": {"$ref": "#/$defs/num", "description": "estimate of d(theta-q)/dt, rad/s"},
                        "z0_hat": {"$ref": "#/$defs/num", "description": "unmatched disturbance estimate, rad/s^2"},
                        "z1_hat": {"$ref": "#/$defs/num", "description": "its derivative estimate, rad/s^3"},
                        "eta0_hat": {"$ref": "#/$defs/num", "description": "matched disturbance estimate, rad/s^2"},
                        "q_r": {"type": "array", "items": num, "minItems": 5, "maxItems": 5,
                                "description": "reference and its first four derivatives"},
                        "e1": {"$ref": "#/$defs/num", "description": "tracking error q_r - q, rad"},
                        "s": {"$ref": "#/$defs/num", "description": "sliding variable"},
                        "u_m": {"$ref": "#/$defs/num", "description": "super-twisting output"},
                        "z_m": {"$ref": "#/$defs/num", "description": "super-twisting integral state"},
                        "torque_command": {"$ref": "#/$defs/num", "description": "motor torque command, N·m"},
                        "controller": {"type": "string", "description": "pd | smc | sosmcc | unknown(N)"},
                        "mode": {"type": "string", "description": "disabled | tracking | holding | fault | unknown(N)"},
                        "trajectory_active": {"type": "boolean"},
                        "flags": {"type": "integer", "description": "bit 0 saturated, bit 1 non-finite"}
                    },
                    "required": ["q", "theta", "x2_hat", "x4_hat", "z0_hat", "z1_hat", "eta0_hat", "q_r", "e1", "s",
                                 "u_m", "z_m", "torque_command", "controller", "mode", "trajectory_active", "flags"]
                }
            }
        },
        "required": ["protocol_version", "sequence", "session", "monotonic_ns", "cycle", "mode", "no_rt",
                     "fault_bits", "timing", "joints"]
    })
}

/// The JSON schema of [`EventJson`].
pub fn event_schema() -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT_SCHEMA_NAME,
        "description": "Something that happened in exod (exo_ipc_types::Event v3).",
        "type": "object",
        "$defs": {"num": num_schema()},
        "properties": {
            "protocol_version": {"type": "integer"},
            "sequence": {"type": "integer"},
            "session": {"type": "string", "description": "the publishing exod's session id (16 hex digits)"},
            "monotonic_ns": {"type": "integer"},
            "kind": {"type": "string", "description": "mode_changed | fault_raised | fault_cleared | parameter_changed | controller_changed | command_rejected | daemon_started | logger_degraded | logger_recovered | trajectory_changed | unknown(N)"},
            "joint": {"type": ["integer", "null"]},
            "code": {"type": "integer", "description": "fault code, GainId, ReasonCode, ... by kind"},
            "old_value": {"$ref": "#/$defs/num"},
            "new_value": {"$ref": "#/$defs/num"},
            "origin": {"type": "string", "description": "the sender's own label"},
            "role": {"type": "string", "description": "exod | anyone | read | operator | engineer | supervisor: the role the causing command was accepted under"},
            "sender_uid": {"type": "integer", "description": "uid of the causing command's sender (kernel-reported; exod's own for role exod)"},
            "reason": {"type": "string"}
        },
        "required": ["protocol_version", "sequence", "session", "monotonic_ns", "kind", "joint", "code", "old_value",
                     "new_value", "origin", "role", "sender_uid", "reason"]
    })
}

/// The JSON schema of [`GapJson`].
pub fn gap_schema() -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": GAP_SCHEMA_NAME,
        "description": "Written by exo-logger where the state stream is not contiguous.",
        "type": "object",
        "properties": {
            "kind": {"enum": ["gap", "restart", "discontinuity", "foreign", "dropped"]},
            "after_sequence": {"type": "integer", "description": "last sequence before it, 0 if none"},
            "lost": {"type": "integer", "description": "samples known to be lost"},
            "next_sequence": {"type": ["integer", "null"]},
            "silent_ms": {"type": ["integer", "null"]}
        },
        "required": ["kind", "after_sequence", "lost", "next_sequence", "silent_ms"]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_ipc_types::{Controller, DaemonMode, EventKind};

    #[test]
    fn non_finite_numbers_round_trip_through_json() {
        let v = vec![Num(1.5), Num(f64::NAN), Num(f64::INFINITY), Num(f64::NEG_INFINITY), Num(-0.25)];
        let text = serde_json::to_string(&v).unwrap();
        assert_eq!(text, r#"[1.5,"NaN","inf","-inf",-0.25]"#);
        let back: Vec<Num> = serde_json::from_str(&text).unwrap();
        assert_eq!(back[0], Num(1.5));
        assert!(back[1].0.is_nan());
        assert_eq!(back[2].0, f64::INFINITY);
        assert_eq!(back[3].0, f64::NEG_INFINITY);
        let null: Num = serde_json::from_str("null").unwrap();
        assert!(null.0.is_nan());
        assert!(serde_json::from_str::<Num>(r#""banana""#).is_err());
    }

    #[test]
    fn state_json_has_only_the_meaningful_joints_and_names() {
        let mut s = StateSample::new();
        s.sequence = 42;
        s.joint_count = 2;
        s.set_mode(DaemonMode::Enabled);
        s.joints[0].q = 0.5;
        s.joints[0].set_controller(Controller::Sosmcc);
        s.joints[1].torque_command = f64::NAN;
        let j = StateJson::from(&s);
        assert_eq!(j.joints.len(), 2);
        assert_eq!(j.mode, "enabled");
        assert_eq!(j.joints[0].controller, "sosmcc");
        let text = serde_json::to_string(&j).unwrap();
        assert!(text.contains(r#""torque_command":"NaN""#), "{text}");
        let back: StateJson = serde_json::from_str(&text).unwrap();
        assert_eq!(back.sequence, 42);
        assert_eq!(back.joints[0].q, Num(0.5));
    }

    #[test]
    fn event_json_maps_no_joint_to_null() {
        let mut e = Event::new(EventKind::DaemonStarted);
        e.set_origin("exod");
        let text = serde_json::to_string(&EventJson::from(&e)).unwrap();
        assert!(text.contains(r#""joint":null"#) && text.contains(r#""kind":"daemon_started""#), "{text}");
    }

    #[test]
    fn schemas_are_objects_listing_every_serialized_field() {
        let s = StateSample::new();
        let value = serde_json::to_value(StateJson::from(&s)).unwrap();
        let schema = state_schema();
        for key in value.as_object().unwrap().keys() {
            assert!(schema["properties"].get(key).is_some(), "schema lacks {key}");
        }
        let gap = serde_json::to_value(GapJson {
            kind: GapKind::Gap,
            after_sequence: 1,
            lost: 2,
            next_sequence: Some(4),
            silent_ms: None,
        })
        .unwrap();
        assert_eq!(gap["kind"], "gap");
        for key in gap.as_object().unwrap().keys() {
            assert!(gap_schema()["properties"].get(key).is_some(), "gap schema lacks {key}");
        }
        let ev = serde_json::to_value(EventJson::from(&Event::new(EventKind::FaultRaised))).unwrap();
        for key in ev.as_object().unwrap().keys() {
            assert!(event_schema()["properties"].get(key).is_some(), "event schema lacks {key}");
        }
    }
}
