//! The JSON form of what exod publishes, and JSON schemas for it.
//!
//! The MCAP log stores every message as one JSON object (message encoding `json`) with a
//! JSON schema (schema encoding `jsonschema`) embedded in the file, so any MCAP reader —
//! Foxglove, the `mcap` CLI, the Python `mcap` package plus `json.loads` — can decode it
//! without exo's code. The schemas are generated from these types (schemars), in the subset
//! of JSON Schema that Foxglove's loader takes ([`foxglove_schema_errors`]): every property
//! has one `type`, nothing is `null`, no `$ref`, no `oneOf`. So a value that can be missing is
//! left out of the message instead: an event's `joint` when it concerns none, a gap's
//! `next_sequence` and `silent_ms` when they do not apply, and a non-finite number (NaN, ±∞:
//! plain JSON cannot hold it, a plot shows a hole there), which reads back as NaN ([`Num`]).
//! Values are SI (rad, rad/s, N·m, ns). Enumerated codes are written as their names
//! (`"enabled"`, `"sosmcc"`), unknown raw values as `"unknown(N)"`.

use schemars::gen::SchemaSettings;
use schemars::schema::{InstanceType, Schema, SchemaObject};
use schemars::JsonSchema;
use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use exo_ipc_types::{Event, EventKind, JointState, LoopTiming, Percentiles, StateSample};

use crate::format::{controller_name, event_kind_name, event_line, joint_mode_name, mode_name};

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
/// Schema name of [`LogJson`]: Foxglove's own log message, which its Log panel shows.
pub const LOG_SCHEMA_NAME: &str = "foxglove.Log";

/// An `f64` that survives JSON: finite values as numbers, NaN/±∞ as `"NaN"`, `"inf"`,
/// `"-inf"` (`null` is read as NaN). In the log's messages a non-finite `Num` is left out
/// (`#[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]`): its
/// schema is a plain `number`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Num(pub f64);

impl Num {
    /// What a missing value reads back as: NaN.
    pub fn missing() -> Num {
        Num(f64::NAN)
    }

    /// NaN or ±∞: left out of a log message.
    pub fn is_non_finite(&self) -> bool {
        !self.0.is_finite()
    }
}

impl JsonSchema for Num {
    fn schema_name() -> String {
        "Num".to_owned()
    }

    fn is_referenceable() -> bool {
        false
    }

    fn json_schema(_: &mut schemars::gen::SchemaGenerator) -> Schema {
        SchemaObject { instance_type: Some(InstanceType::Number.into()), ..Default::default() }.into()
    }
}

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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[allow(missing_docs)]
pub struct TimingJson {
    pub cycles: u64,
    pub overruns: u64,
    pub consecutive_overruns: u64,
    /// Wake-up latency of the control thread, ns.
    pub wake_latency_ns: PercentilesJson,
    /// Compute time of a cycle, ns.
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

/// [`JointState`] in JSON (SI; field meanings as in exo-ipc-types). A non-finite number is
/// left out (see [`Num`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct JointJson {
    /// Joint angle q, rad.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q: Num,
    /// Motor angle θ referred to the joint, rad.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub theta: Num,
    /// Spring deflection θ − q, rad: the interaction torque is K·(θ − q).
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub deflection: Num,
    /// Observer estimate x̂2 of q̇, rad/s.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub x2_hat: Num,
    /// Observer estimate x̂4 of θ̇ − q̇, rad/s.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub x4_hat: Num,
    /// Estimate ẑ0 of the unmatched disturbance d1, rad/s².
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub z0_hat: Num,
    /// Estimate ẑ1 of ḋ1, rad/s³.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub z1_hat: Num,
    /// Estimate η̂0 of the matched disturbance d2, rad/s².
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub eta0_hat: Num,
    /// Reference q_r, rad.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q_r: Num,
    /// Its first derivative, rad/s.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q_r_d1: Num,
    /// Its second derivative, rad/s².
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q_r_d2: Num,
    /// Its third derivative, rad/s³.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q_r_d3: Num,
    /// Its fourth derivative, rad/s⁴.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub q_r_d4: Num,
    /// Tracking error e1 = q_r − q, rad.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub e1: Num,
    /// Sliding variable s.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub s: Num,
    /// Super-twisting output u_m.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub u_m: Num,
    /// Super-twisting integral state z_m.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub z_m: Num,
    /// Motor torque command (after limits), N·m referred to the joint.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub torque_command: Num,
    /// `pd`, `smc`, `sosmcc` or `unknown(N)`.
    pub controller: String,
    /// `disabled`, `tracking`, `holding`, `fault` or `unknown(N)`.
    pub mode: String,
    /// A reference trajectory is running.
    pub trajectory_active: bool,
    /// `JOINT_FLAG_*` bits: bit 0 saturated, bit 1 non-finite, bit 2 held (the law stepped on a
    /// reading not measured in this cycle).
    pub flags: u8,
    /// The drive's reported torque on its grid (exo_ipc_types::JointState::torque_steps): what
    /// `exod replay` rebuilds the law's torque input from; 0 in files of log format 1.
    #[serde(default)]
    pub torque_steps: i32,
}

impl From<&JointState> for JointJson {
    fn from(j: &JointState) -> Self {
        let [q_r, q_r_d1, q_r_d2, q_r_d3, q_r_d4] = j.q_r.map(Num);
        JointJson {
            q: j.q.into(),
            theta: j.theta.into(),
            deflection: (j.theta - j.q).into(),
            x2_hat: j.x2_hat.into(),
            x4_hat: j.x4_hat.into(),
            z0_hat: j.z0_hat.into(),
            z1_hat: j.z1_hat.into(),
            eta0_hat: j.eta0_hat.into(),
            q_r,
            q_r_d1,
            q_r_d2,
            q_r_d3,
            q_r_d4,
            e1: j.e1.into(),
            s: j.s.into(),
            u_m: j.u_m.into(),
            z_m: j.z_m.into(),
            torque_command: j.torque_command.into(),
            controller: controller_name(j.controller),
            mode: joint_mode_name(j.mode),
            trajectory_active: j.is_trajectory_active(),
            flags: j.flags,
            torque_steps: j.torque_steps,
        }
    }
}

/// One exod control cycle ([`StateSample`]); `joints` holds only the meaningful joints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StateJson {
    /// exo_ipc_types::PROTOCOL_VERSION of the sample.
    pub protocol_version: u32,
    /// +1 per published sample; restarts at 1 with exod.
    pub sequence: u64,
    /// The publishing exod's session id, 16 hex digits.
    pub session: String,
    /// exod's CLOCK_MONOTONIC time of the cycle's scheduled start, ns.
    pub monotonic_ns: u64,
    /// Control cycle count.
    pub cycle: u64,
    /// `disabled`, `enabled`, `stopping`, `fault` or `unknown(N)`.
    pub mode: String,
    /// exod runs without real-time privileges.
    pub no_rt: bool,
    /// The latched faults, one bit per exo_ipc_types::Fault code.
    pub fault_bits: u64,
    /// Loop timing.
    pub timing: TimingJson,
    /// The joints.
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

/// Something that happened in exod ([`Event`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EventJson {
    /// exo_ipc_types::PROTOCOL_VERSION of the event.
    pub protocol_version: u32,
    /// +1 per event.
    pub sequence: u64,
    /// The publishing exod's session id, 16 hex digits.
    pub session: String,
    /// exod's CLOCK_MONOTONIC time, ns.
    pub monotonic_ns: u64,
    /// `mode_changed`, `fault_raised`, `fault_cleared`, `parameter_changed`, ... (exo_ipc_types::EventKind), `unknown(N)`.
    pub kind: String,
    /// The joint it concerns; absent for events that concern no joint.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub joint: Option<u8>,
    /// Fault code, GainId, ReasonCode, ... by kind.
    pub code: u32,
    /// The value before (by kind); absent if not finite.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub old_value: Num,
    /// The value after (by kind); absent if not finite.
    #[serde(default = "Num::missing", skip_serializing_if = "Num::is_non_finite")]
    pub new_value: Num,
    /// Who caused it.
    pub origin: String,
    /// The role the causing command was accepted under (`exod` for what exod did itself).
    pub role: String,
    /// The uid of the causing command's sender, from the kernel (exod's own for `exod`).
    pub sender_uid: u32,
    /// Why.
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

/// What a [`GapJson`] record marks: `gap`, `restart`, `discontinuity` or `dropped`.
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
    /// full, I/O error); `next_sequence` is the first written again (absent if it stopped first).
    Dropped,
}

impl GapKind {
    /// Every kind.
    pub const ALL: [GapKind; 5] =
        [GapKind::Gap, GapKind::Restart, GapKind::Discontinuity, GapKind::Foreign, GapKind::Dropped];
}

/// A string with the kinds' names as its `enum` (a derived schema would be a `oneOf` of
/// strings, which Foxglove rejects).
impl JsonSchema for GapKind {
    fn schema_name() -> String {
        "GapKind".to_owned()
    }

    fn is_referenceable() -> bool {
        false
    }

    fn json_schema(_: &mut schemars::gen::SchemaGenerator) -> Schema {
        let names = GapKind::ALL.iter().filter_map(|k| serde_json::to_value(k).ok()).collect();
        SchemaObject {
            instance_type: Some(InstanceType::String.into()),
            enum_values: Some(names),
            ..Default::default()
        }
        .into()
    }
}

/// Written by exo-logger on `exo/gaps` where the state stream is not contiguous.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct GapJson {
    /// What happened.
    pub kind: GapKind,
    /// The last sequence received before it (0 if none yet).
    pub after_sequence: u64,
    /// Samples known to be lost.
    pub lost: u64,
    /// The first sequence received after it (absent for a discontinuity, which is written
    /// before samples resume).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_sequence: Option<u64>,
    /// For a discontinuity: ms since the last sample when it was detected.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub silent_ms: Option<u64>,
}

/// The severity of a [`LogJson`], as `foxglove.LogLevel` numbers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[allow(missing_docs)]
pub enum LogLevel {
    Unknown = 0,
    Debug = 1,
    Info = 2,
    Warning = 3,
    Error = 4,
    Fatal = 5,
}

impl LogLevel {
    /// Every level, in `foxglove.LogLevel`'s order.
    pub const ALL: [LogLevel; 6] =
        [LogLevel::Unknown, LogLevel::Debug, LogLevel::Info, LogLevel::Warning, LogLevel::Error, LogLevel::Fatal];
}

impl Serialize for LogLevel {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u8(*self as u8)
    }
}

impl<'de> Deserialize<'de> for LogLevel {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let raw = u8::deserialize(d)?;
        LogLevel::ALL
            .into_iter()
            .find(|l| *l as u8 == raw)
            .ok_or_else(|| de::Error::invalid_value(de::Unexpected::Unsigned(raw.into()), &"a log level 0..=5"))
    }
}

/// `foxglove.LogLevel`'s schema: a `oneOf` of numeric constants (which Foxglove's loader takes).
impl JsonSchema for LogLevel {
    fn schema_name() -> String {
        "LogLevel".to_owned()
    }

    fn is_referenceable() -> bool {
        false
    }

    fn json_schema(_: &mut schemars::gen::SchemaGenerator) -> Schema {
        let names = ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"];
        let alternatives = LogLevel::ALL
            .iter()
            .zip(names)
            .map(|(l, name)| {
                let mut alt = SchemaObject { const_value: Some((*l as u8).into()), ..Default::default() };
                alt.metadata().title = Some(name.to_owned());
                alt.into()
            })
            .collect();
        let mut level = SchemaObject::default();
        level.metadata().title = Some("foxglove.LogLevel".to_owned());
        level.subschemas().one_of = Some(alternatives);
        level.into()
    }
}

/// A `foxglove.Log` timestamp: seconds and nanoseconds since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[allow(missing_docs)]
pub struct LogTime {
    pub sec: u32,
    pub nsec: u32,
}

impl LogTime {
    /// The time `unix_ns` ns after the Unix epoch.
    pub fn from_unix_ns(unix_ns: u64) -> LogTime {
        LogTime { sec: (unix_ns / 1_000_000_000) as u32, nsec: (unix_ns % 1_000_000_000) as u32 }
    }
}

/// Foxglove's `foxglove.Log` message (its Log panel lists them, filtered by level).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct LogJson {
    /// When it happened.
    pub timestamp: LogTime,
    /// How severe.
    pub level: LogLevel,
    /// The text.
    pub message: String,
    /// Who said it.
    pub name: String,
    /// Source file (empty: not from source).
    pub file: String,
    /// Source line (0: not from source).
    pub line: u32,
}

impl LogJson {
    /// The log line of a fault event (`fault_raised`: error, `fault_cleared`: info), stamped
    /// `unix_ns`; `None` for any other event.
    pub fn of_fault(e: &Event, unix_ns: u64) -> Option<LogJson> {
        let level = match e.kind() {
            Ok(EventKind::FaultRaised) => LogLevel::Error,
            Ok(EventKind::FaultCleared) => LogLevel::Info,
            _ => return None,
        };
        Some(LogJson {
            timestamp: LogTime::from_unix_ns(unix_ns),
            level,
            message: event_line(e),
            name: "exod".to_owned(),
            file: String::new(),
            line: 0,
        })
    }
}

/// The JSON schema of `T`, titled `title`: generated from the type, every subschema inline, no
/// `null` for an `Option` (it is left out instead), so that Foxglove's loader takes it.
fn schema_of<T: JsonSchema>(title: &str) -> Value {
    let settings = SchemaSettings::draft07().with(|s| {
        s.inline_subschemas = true;
        s.option_nullable = false;
        s.option_add_null_type = false;
    });
    let mut root = settings.into_generator().into_root_schema_for::<T>();
    root.schema.metadata().title = Some(title.to_owned());
    serde_json::to_value(root).unwrap_or_default()
}

/// The JSON schema of [`StateJson`].
pub fn state_schema() -> Value {
    schema_of::<StateJson>(STATE_SCHEMA_NAME)
}

/// The JSON schema of [`EventJson`].
pub fn event_schema() -> Value {
    schema_of::<EventJson>(EVENT_SCHEMA_NAME)
}

/// The JSON schema of [`GapJson`].
pub fn gap_schema() -> Value {
    schema_of::<GapJson>(GAP_SCHEMA_NAME)
}

/// The JSON schema of [`LogJson`] (`foxglove.Log`).
pub fn log_schema() -> Value {
    schema_of::<LogJson>(LOG_SCHEMA_NAME)
}

/// What Foxglove's JSON-Schema loader (`parseJsonSchema` of its open-source `mcap-support`)
/// would reject in `schema`, one line per problem (empty: it loads). Its rules: the root and
/// every nested object is `"type": "object"` with `properties`; each property has a `type` of
/// `boolean`, `string` (no `contentEncoding` but `base64`), `number`, `integer`, `object` or
/// `array`, or is a `oneOf` whose alternatives are all numeric `const`s; an array's `items` is
/// one schema of those types but `array`. So `$ref`, a `type` array, `null`, `enum` without
/// `type` and `oneOf` of strings are all rejected.
pub fn foxglove_schema_errors(schema: &Value) -> Vec<String> {
    let mut errors = Vec::new();
    foxglove_object(schema, "", &mut errors);
    errors
}

fn foxglove_object(schema: &Value, path: &str, errors: &mut Vec<String>) {
    let at = if path.is_empty() { "the root" } else { path };
    if schema.get("type").and_then(Value::as_str) != Some("object") {
        return errors.push(format!("{at}: expected \"type\": \"object\", got {}", type_text(schema)));
    }
    let Some(properties) = schema.get("properties").and_then(Value::as_object) else {
        return errors.push(format!("{at}: an object without \"properties\""));
    };
    for (name, field) in properties {
        let field_path = if path.is_empty() { name.clone() } else { format!("{path}.{name}") };
        if let Some(alternatives) = field.get("oneOf").and_then(Value::as_array) {
            if !alternatives.iter().all(|a| a.get("const").is_some_and(Value::is_number)) {
                errors.push(format!("{field_path}: oneOf alternatives must have number values"));
            }
            continue;
        }
        match field.get("type").and_then(Value::as_str) {
            Some("boolean" | "number" | "integer") => {}
            Some("string") => {
                if field.get("contentEncoding").is_some_and(|e| e != "base64") {
                    errors.push(format!("{field_path}: unsupported contentEncoding"));
                }
            }
            Some("object") => foxglove_object(field, &field_path, errors),
            Some("array") => {
                let items = field.get("items").unwrap_or(&Value::Null);
                match items.get("type").and_then(Value::as_str) {
                    Some("boolean" | "number" | "integer") => {}
                    Some("string") if items.get("contentEncoding").is_none() => {}
                    Some("object") => foxglove_object(items, &field_path, errors),
                    _ => errors.push(format!("{field_path}: unsupported type {} for array item", type_text(items))),
                }
            }
            _ => errors.push(format!("{field_path}: unsupported type {}", type_text(field))),
        }
    }
}

fn type_text(schema: &Value) -> String {
    schema.get("type").map_or_else(|| "undefined".to_owned(), Value::to_string)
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
    fn state_json_has_only_the_meaningful_joints_and_names_and_leaves_non_finite_numbers_out() {
        let mut s = StateSample::new();
        s.sequence = 42;
        s.joint_count = 2;
        s.set_mode(DaemonMode::Enabled);
        s.joints[0].q = 0.5;
        s.joints[0].theta = 0.75;
        s.joints[0].q_r = [1.0, 2.0, 3.0, 4.0, 5.0];
        s.joints[0].set_controller(Controller::Sosmcc);
        s.joints[1].torque_command = f64::NAN;
        s.joints[1].s = f64::NEG_INFINITY;
        let j = StateJson::from(&s);
        assert_eq!(j.joints.len(), 2);
        assert_eq!(j.mode, "enabled");
        assert_eq!(j.joints[0].controller, "sosmcc");
        assert_eq!(j.joints[0].deflection, Num(0.25));
        let v = serde_json::to_value(&j).unwrap();
        let j0 = &v["joints"][0];
        let q_r: Vec<f64> = ["q_r", "q_r_d1", "q_r_d2", "q_r_d3", "q_r_d4"].map(|k| j0[k].as_f64().unwrap()).into();
        assert_eq!(q_r, [1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!(j0.get("torque_command").is_some());
        let j1 = v["joints"][1].as_object().unwrap();
        assert!(!j1.contains_key("torque_command") && !j1.contains_key("s"), "{j1:?}");
        let back: StateJson = serde_json::from_value(v).unwrap();
        assert_eq!(back.sequence, 42);
        assert_eq!(back.joints[0].q, Num(0.5));
        assert!(back.joints[1].torque_command.0.is_nan() && back.joints[1].s.0.is_nan());
    }

    #[test]
    fn event_json_leaves_out_the_joint_of_an_event_that_concerns_none() {
        let mut e = Event::new(EventKind::DaemonStarted);
        e.set_origin("exod");
        e.old_value = f64::NAN;
        let text = serde_json::to_string(&EventJson::from(&e)).unwrap();
        assert!(
            !text.contains(r#""joint""#) && !text.contains("old_value") && text.contains(r#""kind":"daemon_started""#),
            "{text}"
        );
        let back: EventJson = serde_json::from_str(&text).unwrap();
        assert_eq!(back.joint, None);
        // The older form of a missing value reads too.
        let old = text.replace('}', r#","joint":null,"old_value":"NaN"}"#);
        let back: EventJson = serde_json::from_str(&old).unwrap();
        assert!(back.joint.is_none() && back.old_value.0.is_nan());
    }

    #[test]
    fn every_schema_loads_in_foxglove_and_lists_every_field() {
        let mut s = StateSample::new();
        s.joint_count = 1;
        let gap =
            GapJson { kind: GapKind::Gap, after_sequence: 1, lost: 2, next_sequence: Some(4), silent_ms: Some(5) };
        let mut e = Event::new(EventKind::FaultRaised);
        e.joint = 0;
        let cases = [
            (state_schema(), STATE_SCHEMA_NAME, serde_json::to_value(StateJson::from(&s)).unwrap()),
            (event_schema(), EVENT_SCHEMA_NAME, serde_json::to_value(EventJson::from(&e)).unwrap()),
            (gap_schema(), GAP_SCHEMA_NAME, serde_json::to_value(gap).unwrap()),
            (log_schema(), LOG_SCHEMA_NAME, serde_json::to_value(LogJson::of_fault(&e, 1).unwrap()).unwrap()),
        ];
        for (schema, name, value) in cases {
            assert_eq!(foxglove_schema_errors(&schema), Vec::<String>::new(), "{name}");
            assert_eq!(schema["title"], name);
            for key in value.as_object().unwrap().keys() {
                assert!(schema["properties"].get(key).is_some(), "{name} lacks {key}");
            }
        }
        // A state of log format 1 (no torque_steps) reads back with 0 there.
        let mut old = serde_json::to_value(StateJson::from(&s)).unwrap();
        old["joints"][0].as_object_mut().unwrap().remove("torque_steps").unwrap();
        assert_eq!(serde_json::from_value::<StateJson>(old).unwrap().joints[0].torque_steps, 0);
        let joint = &state_schema()["properties"]["joints"]["items"]["properties"];
        assert_eq!(joint.as_object().unwrap().len(), 23, "every JointJson field: {joint}");
    }

    #[test]
    fn a_fault_event_is_a_foxglove_log_line_and_other_events_are_not() {
        let mut e = Event::new(EventKind::FaultRaised);
        e.joint = 0;
        e.code = exo_ipc_types::Fault::InteractionTorque.bit_index();
        let log = LogJson::of_fault(&e, 1_700_000_000_250_000_000).unwrap();
        assert_eq!(log.level, LogLevel::Error);
        assert_eq!(log.timestamp, LogTime { sec: 1_700_000_000, nsec: 250_000_000 });
        assert!(log.message.contains("fault_raised") && log.message.contains("interaction_torque"), "{log:?}");
        let v = serde_json::to_value(&log).unwrap();
        assert_eq!(v["level"], 4, "foxglove.LogLevel ERROR");
        assert_eq!(serde_json::from_value::<LogJson>(v).unwrap(), log);
        e.kind = EventKind::FaultCleared.to_raw();
        assert_eq!(LogJson::of_fault(&e, 0).unwrap().level, LogLevel::Info);
        e.kind = EventKind::ModeChanged.to_raw();
        assert!(LogJson::of_fault(&e, 0).is_none());
        let level = &log_schema()["properties"]["level"]["oneOf"];
        let consts: Vec<_> = level.as_array().unwrap().iter().map(|a| a["const"].as_u64().unwrap()).collect();
        assert_eq!(consts, [0, 1, 2, 3, 4, 5]);
        assert_eq!(level[4]["title"], "ERROR");
    }

    #[test]
    fn the_gap_kinds_are_the_enum_of_a_string() {
        let kind = &gap_schema()["properties"]["kind"];
        assert_eq!(kind["type"], "string");
        // Exhaustive: a new kind must be added to ALL (and so to the schema).
        for k in GapKind::ALL {
            let i = match k {
                GapKind::Gap => 0,
                GapKind::Restart => 1,
                GapKind::Discontinuity => 2,
                GapKind::Foreign => 3,
                GapKind::Dropped => 4,
            };
            assert_eq!(kind["enum"][i], serde_json::to_value(k).unwrap());
        }
    }

    /// The rules reject what Foxglove's loader rejects: each construct of the hand-written
    /// schemas that it refused, put into a schema that loads.
    #[test]
    fn the_foxglove_rules_reject_what_the_loader_rejects() {
        let fine = serde_json::json!({"type": "object", "properties": {"a": {"type": "number"}}});
        assert!(foxglove_schema_errors(&fine).is_empty());
        let bad = [
            serde_json::json!({"type": ["integer", "null"]}),
            serde_json::json!({"type": "null"}),
            serde_json::json!({"$ref": "#/$defs/num"}),
            serde_json::json!({"enum": ["gap", "restart"]}),
            serde_json::json!({"oneOf": [{"type": "number"}, {"enum": ["NaN"]}]}),
            serde_json::json!({"type": "array", "items": {"$ref": "#/$defs/num"}}),
            serde_json::json!({"type": "array", "items": {"type": "array", "items": {"type": "number"}}}),
            serde_json::json!({"type": "object"}),
            serde_json::json!({"type": "string", "contentEncoding": "base16"}),
        ];
        for b in bad {
            let mut schema = fine.clone();
            schema["properties"]["nested"] = serde_json::json!({"type": "object", "properties": {"x": b.clone()}});
            let errors = foxglove_schema_errors(&schema);
            assert!(errors.len() == 1 && errors[0].starts_with("nested.x"), "{b}: {errors:?}");
        }
        assert!(!foxglove_schema_errors(&serde_json::json!({"type": "array"})).is_empty(), "a root that is no object");
        let numeric = serde_json::json!({"oneOf": [{"title": "A", "const": 1}, {"title": "B", "const": 2}]});
        let mut schema = fine.clone();
        schema["properties"]["e"] = numeric;
        assert!(foxglove_schema_errors(&schema).is_empty(), "numeric oneOf constants load");
    }
}
