//! `exoctl status`: one state sample, and exo-logger's latest status, as text or as a JSON
//! object.

use serde::Serialize;

use exo_client_common::format::{
    fault_bit_list, fault_name, joint_line, logger_status_line, sample_header, supervisor_text, timing_text,
};
use exo_client_common::json::StateJson;
use exo_ipc_types::{ExercisePhase, ExerciseProfile, ExerciseState, LoggerStatus, StateSample, SupervisorStatus};

/// What exod knew of the supervisor, in `status --json`.
#[derive(Debug, Serialize)]
pub struct SupervisorJson {
    /// `fresh`, `stale` or `absent`.
    pub state: String,
    /// Why: `fresh`, `absent`, `old`, `unhealthy`, `lagging`, `invalid`.
    pub status: String,
    /// Age of the newest heartbeat (exod's clock minus its stamp), ms; null while absent.
    pub age_ms: Option<f64>,
}

impl From<&StateSample> for SupervisorJson {
    fn from(s: &StateSample) -> Self {
        match s.supervisor() {
            Ok(st) => SupervisorJson {
                state: st.state_name().into(),
                status: st.name().into(),
                age_ms: (st != SupervisorStatus::Absent).then(|| s.supervisor_age_ns as f64 / 1e6),
            },
            Err(_) => {
                SupervisorJson { state: "stale".into(), status: format!("unknown({})", s.supervisor), age_ms: None }
            }
        }
    }
}

/// One latched fault in `status --json`: its bit and the fault table's name.
#[derive(Debug, Serialize)]
pub struct FaultStatus {
    /// Bit index in `fault_bits` (the fault code).
    pub bit: u32,
    /// `interaction_torque`, ... (exo_ipc_types::Fault), `unknown(N)` for a bit it lacks.
    pub name: String,
}

/// The `status --json` object: the sample as the log has it ([`StateJson`]: the same field
/// names, SI, a non-finite number left out), the latched faults by name, the supervisor as exod
/// saw it, and the logger.
#[derive(Debug, Serialize)]
pub struct Status {
    /// The sample.
    #[serde(flatten)]
    pub sample: StateJson,
    /// The latched faults, by bit.
    pub faults: Vec<FaultStatus>,
    /// The supervisor as exod saw it.
    pub supervisor: SupervisorJson,
    /// exo-logger's latest status; `null` if no logger publishes one.
    pub logger: Option<LoggerJson>,
    /// The exercise's progress and the patient envelope in force; `null` if there has been no
    /// exercise since the joint was last enabled.
    pub exercise: Option<ExerciseJson>,
}

/// The exercise in `status --json` (SI, like the sample).
#[derive(Debug, Serialize)]
pub struct ExerciseJson {
    /// The joint it runs on.
    pub joint: u8,
    /// `running`, `paused`, `completed`, `stopped`, `aborted`.
    pub state: String,
    /// `approach`, `outbound`, `hold_to`, `return`, `hold_from`; `none` when not moving.
    pub phase: String,
    /// Repetitions completed.
    pub repetitions_done: u32,
    /// Repetitions asked for.
    pub repetitions_total: u32,
    /// `minimum_jerk` or `cosine`.
    pub profile: String,
    /// Whether exod enforces the envelope.
    pub envelope_active: bool,
    /// The patient envelope in force.
    pub envelope: EnvelopeJson,
}

/// The patient envelope in `status --json` (SI).
#[derive(Debug, Serialize)]
pub struct EnvelopeJson {
    /// Smallest knee angle, rad.
    pub rom_min_rad: f64,
    /// Largest knee angle, rad.
    pub rom_max_rad: f64,
    /// Largest knee speed, rad/s.
    pub max_speed_rad_s: f64,
    /// Largest interaction torque, N·m.
    pub max_interaction_torque_nm: f64,
}

/// A code's name, or `unknown(N)`.
fn code_name<T>(r: Result<T, exo_ipc_types::UnknownValue>, name: fn(T) -> &'static str) -> String {
    r.map(name).map_or_else(|e| e.to_string(), str::to_owned)
}

impl ExerciseJson {
    fn of(s: &StateSample) -> Option<ExerciseJson> {
        let x = &s.exercise;
        let e = &x.envelope;
        (x.state().ok() != Some(ExerciseState::None) || x.is_envelope_active()).then(|| ExerciseJson {
            joint: x.joint,
            state: code_name(x.state(), ExerciseState::name),
            phase: code_name(x.phase(), ExercisePhase::name),
            repetitions_done: x.repetitions_done,
            repetitions_total: x.repetitions_total,
            profile: code_name(ExerciseProfile::from_raw(x.profile), ExerciseProfile::name),
            envelope_active: x.is_envelope_active(),
            envelope: EnvelopeJson {
                rom_min_rad: e.rom_min_rad,
                rom_max_rad: e.rom_max_rad,
                max_speed_rad_s: e.max_speed_rad_s,
                max_interaction_torque_nm: e.max_interaction_torque_nm,
            },
        })
    }
}

/// exo-logger's status in `status --json`.
#[derive(Debug, Serialize)]
pub struct LoggerJson {
    /// `healthy` or `degraded` (it cannot write and drops what it receives).
    pub health: String,
    /// Why it is degraded (empty when healthy).
    pub reason: String,
    /// State samples written since it started.
    pub samples_written: u64,
    /// State samples it could not write.
    pub samples_dropped: u64,
    /// Events (and gap records) it could not write.
    pub events_dropped: u64,
    /// Bytes free on its file system.
    pub bytes_free: u64,
    /// Old log files its retention deleted.
    pub files_deleted: u64,
    /// The last state sequence on the disk (a completed fdatasync covers it).
    pub durable_sequence: u64,
}

impl From<&LoggerStatus> for LoggerJson {
    fn from(l: &LoggerStatus) -> LoggerJson {
        LoggerJson {
            health: l.health().map(|h| h.name().to_owned()).unwrap_or_else(|e| e.to_string()),
            reason: l.reason_lossy().into_owned(),
            samples_written: l.samples_written,
            samples_dropped: l.samples_dropped,
            events_dropped: l.events_dropped,
            bytes_free: l.bytes_free,
            files_deleted: l.files_deleted,
            durable_sequence: l.durable_sequence,
        }
    }
}

impl Status {
    /// The status of sample `s`, with the logger's status if there is one.
    pub fn new(s: &StateSample, logger: Option<&LoggerStatus>) -> Status {
        Status {
            sample: StateJson::from(s),
            faults: fault_bit_list(s.fault_bits)
                .into_iter()
                .map(|bit| FaultStatus { bit, name: fault_name(bit) })
                .collect(),
            supervisor: s.into(),
            logger: logger.map(LoggerJson::from),
            exercise: ExerciseJson::of(s),
        }
    }
}

/// The JSON text of [`Status`].
pub fn json(s: &StateSample, logger: Option<&LoggerStatus>) -> String {
    serde_json::to_string_pretty(&Status::new(s, logger)).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
}

/// The human-readable text (degrees for angles).
pub fn text(s: &StateSample, logger: Option<&LoggerStatus>) -> String {
    let mut out = sample_header(s);
    out.push('\n');
    out.push_str(&format!("supervisor: {}\n", supervisor_text(s)));
    out.push_str(&format!("timing: {}\n", timing_text(s)));
    if s.joints().is_empty() {
        out.push_str("no joints\n");
    }
    for (i, j) in s.joints().iter().enumerate() {
        out.push_str(&joint_line(i, j));
        out.push('\n');
    }
    match logger {
        Some(l) => out.push_str(&logger_status_line(l)),
        None => out.push_str("logger: no status from exo-logger (not running, or not answering)"),
    }
    out.push('\n');
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_ipc_types::{Controller, DaemonMode};

    fn sample() -> StateSample {
        let mut s = StateSample::new();
        s.sequence = 77;
        s.joint_count = 1;
        s.set_mode(DaemonMode::Enabled);
        s.fault_bits = 0b100;
        s.timing.overruns = 3;
        s.joints[0].q = 0.25;
        s.joints[0].q_r[0] = 0.26;
        s.joints[0].e1 = 0.01;
        s.joints[0].torque_command = 2.5;
        s.joints[0].set_controller(Controller::Smc);
        s.set_supervisor(SupervisorStatus::Fresh);
        s.supervisor_age_ns = 8_500_000;
        s
    }

    #[test]
    fn json_has_mode_faults_joints_and_timing() {
        let v: serde_json::Value = serde_json::from_str(&json(&sample(), None)).unwrap();
        assert_eq!(v["mode"], "enabled");
        assert_eq!(v["faults"], serde_json::json!([{"bit": 2, "name": "sensor_timeout"}]));
        assert_eq!(v["timing"]["overruns"], 3);
        let j = &v["joints"][0];
        assert_eq!((j["q"].as_f64(), j["q_r"].as_f64(), j["e1"].as_f64()), (Some(0.25), Some(0.26), Some(0.01)));
        assert_eq!(j["torque_command"], 2.5);
        // One JSON view of a sample: the log's.
        let mut logged = serde_json::to_value(StateJson::from(&sample())).unwrap();
        let logged = logged.as_object_mut().unwrap();
        for (k, value) in logged.iter() {
            assert_eq!(&v[k], value, "{k} as in the log");
        }
        let extra: Vec<&String> = v.as_object().unwrap().keys().filter(|k| !logged.contains_key(*k)).collect();
        assert_eq!(extra, ["exercise", "faults", "logger", "supervisor"]);
        assert!(v["exercise"].is_null(), "no exercise since the enable");
        let mut s = sample();
        let x = &mut s.exercise;
        (x.state, x.phase, x.envelope_active) = (ExerciseState::Running.to_raw(), ExercisePhase::Outbound.to_raw(), 1);
        (x.repetitions_done, x.repetitions_total, x.profile) = (1, 3, ExerciseProfile::Cosine.to_raw());
        x.envelope.rom_max_rad = 1.0;
        let v: serde_json::Value = serde_json::from_str(&json(&s, None)).unwrap();
        let x = &v["exercise"];
        assert_eq!(
            (&x["state"], &x["phase"], &x["profile"]),
            (&"running".into(), &"outbound".into(), &"cosine".into())
        );
        assert_eq!((x["repetitions_done"].as_u64(), x["repetitions_total"].as_u64()), (Some(1), Some(3)));
        assert_eq!((&x["envelope_active"], x["envelope"]["rom_max_rad"].as_f64()), (&true.into(), Some(1.0)));
        assert_eq!(j["controller"], "smc");
        assert!(v["logger"].is_null());
        let mut l = LoggerStatus::new();
        l.set_health(exo_ipc_types::LoggerHealth::Degraded, "No space left on device (os error 28)");
        (l.samples_dropped, l.durable_sequence) = (42, 9000);
        let v: serde_json::Value = serde_json::from_str(&json(&sample(), Some(&l))).unwrap();
        assert_eq!(v["logger"]["durable_sequence"], 9000);
        assert_eq!(v["logger"]["health"], "degraded");
        assert_eq!(v["logger"]["samples_dropped"], 42);
        assert_eq!(v["logger"]["reason"], "No space left on device (os error 28)");
        assert_eq!(v["supervisor"], serde_json::json!({"state": "fresh", "status": "fresh", "age_ms": 8.5}));
        let mut s = sample();
        s.set_supervisor(SupervisorStatus::Lagging);
        let v: serde_json::Value = serde_json::from_str(&json(&s, None)).unwrap();
        assert_eq!((&v["supervisor"]["state"], &v["supervisor"]["status"]), (&"stale".into(), &"lagging".into()));
        s.set_supervisor(SupervisorStatus::Absent);
        let v: serde_json::Value = serde_json::from_str(&json(&s, None)).unwrap();
        assert_eq!(v["supervisor"], serde_json::json!({"state": "absent", "status": "absent", "age_ms": null}));
    }

    #[test]
    fn text_shows_degrees_and_the_controller() {
        let t = text(&sample(), None);
        assert!(t.contains("mode enabled") && t.contains("faults 0x4 (sensor_timeout)"), "{t}");
        assert!(t.contains("joint 0: smc"), "{t}");
        assert!(t.contains(&format!("q {:.3}°", 0.25f64.to_degrees())), "{t}");
        assert!(t.contains("overruns 3"), "{t}");
        assert!(t.contains("logger: no status from exo-logger"), "{t}");
        assert!(t.contains("supervisor: fresh (heartbeat 8.50 ms old)"), "{t}");
    }
}
