//! Exercise sessions as exod records them, kept in the log as MCAP metadata records
//! `exercise-session-NNNN` (0001, 0002, ... per recording): the patient's pseudonymous id, the
//! protocol, who started it, its start and stop (exod's CLOCK_MONOTONIC and the logger's UTC at
//! receipt) and its outcome with the repetitions done.
//!
//! Everything comes from what exod publishes: its `exercise_session` event (patient, targets,
//! period, hold, repetitions), the state samples' `exercise` (profile and envelope) and the
//! `exercise_changed` event that ends it (`completed`, `stopped` or `aborted`). A session still
//! running when the recording ends is written with the outcome `running when the recording
//! ended`. A record is written into the file open when the session ends.

use std::collections::BTreeMap;

use exo_client_common::clock::utc_rfc3339;
use exo_ipc_types::{parse_exercise_session_reason, Event, EventKind, ExerciseProfile, ExerciseState, StateSample};

/// The prefix of every session record's name.
pub const RECORD_PREFIX: &str = "exercise-session-";

/// The outcome of a session the recording ended in.
pub const UNFINISHED: &str = "running when the recording ended";

/// The sessions seen so far.
#[derive(Debug, Default)]
pub struct Sessions {
    running: Option<BTreeMap<String, String>>,
    /// Whether the running session's profile and envelope are known (from a sample).
    described: bool,
    count: u64,
}

fn deg(rad: f64) -> String {
    format!("{:.1}", rad.to_degrees())
}

impl Sessions {
    /// A state sample: the running session's profile and envelope, from its first sample.
    pub fn state(&mut self, s: &StateSample) {
        let Some(m) = self.running.as_mut().filter(|_| !self.described) else { return };
        let x = &s.exercise;
        if !matches!(x.state(), Ok(ExerciseState::Running | ExerciseState::Paused)) {
            return;
        }
        let profile = ExerciseProfile::from_raw(x.profile).map_or("?", |p| p.name());
        m.insert("profile".into(), profile.into());
        m.insert(
            "envelope_rom_deg".into(),
            format!("{}..{}", deg(x.envelope.rom_min_rad), deg(x.envelope.rom_max_rad)),
        );
        m.insert("envelope_max_speed_deg_s".into(), deg(x.envelope.max_speed_rad_s));
        m.insert("envelope_max_interaction_torque_nm".into(), format!("{:.1}", x.envelope.max_interaction_torque_nm));
        self.described = true;
    }

    /// An event received at `log_time` (UTC ns): a session starts or ends. Returns the record
    /// (name, fields) of a session that ended.
    pub fn event(&mut self, e: &Event, log_time: u64) -> Option<(String, BTreeMap<String, String>)> {
        match e.kind() {
            Ok(EventKind::ExerciseSession) => {
                // A session that never ended (exod restarted): closed as unfinished.
                let unfinished = self.finish();
                let reason = e.reason_lossy();
                let (patient, period, hold) =
                    parse_exercise_session_reason(&reason).unwrap_or(("?", f64::NAN, f64::NAN));
                let mut m = BTreeMap::new();
                m.insert("patient".into(), patient.to_owned());
                m.insert("joint".into(), e.joint.to_string());
                m.insert("repetitions".into(), e.code.to_string());
                m.insert("from_deg".into(), deg(e.old_value));
                m.insert("to_deg".into(), deg(e.new_value));
                m.insert("period_s".into(), period.to_string());
                m.insert("hold_s".into(), hold.to_string());
                m.insert("started_by".into(), format!("{} (uid {})", e.origin_lossy(), e.sender_uid));
                m.insert("start_utc".into(), utc_rfc3339(log_time));
                m.insert("start_monotonic_ns".into(), e.monotonic_ns.to_string());
                m.insert("exod_session".into(), format!("{:016x}", e.session));
                self.running = Some(m);
                self.described = false;
                unfinished
            }
            Ok(EventKind::ExerciseChanged) => {
                let to = ExerciseState::from_raw(e.new_value as u8);
                let ended =
                    matches!(to, Ok(ExerciseState::Completed | ExerciseState::Stopped | ExerciseState::Aborted));
                if !ended || self.running.is_none() {
                    return None;
                }
                let m = self.running.as_mut()?;
                m.insert("outcome".into(), to.map_or("?", |s| s.name()).to_owned());
                m.insert("outcome_reason".into(), e.reason_lossy().into_owned());
                m.insert("repetitions_done".into(), e.code.to_string());
                m.insert("stop_utc".into(), utc_rfc3339(log_time));
                m.insert("stop_monotonic_ns".into(), e.monotonic_ns.to_string());
                self.take()
            }
            _ => None,
        }
    }

    /// The recording ends: the running session's record, as unfinished.
    pub fn finish(&mut self) -> Option<(String, BTreeMap<String, String>)> {
        self.running.as_mut()?.insert("outcome".into(), UNFINISHED.into());
        self.take()
    }

    fn take(&mut self) -> Option<(String, BTreeMap<String, String>)> {
        let m = self.running.take()?;
        self.count += 1;
        Some((format!("{RECORD_PREFIX}{:04}", self.count), m))
    }
}

/// One line for `exo-logger verify` of a session record.
pub fn summary_line(name: &str, m: &BTreeMap<String, String>) -> String {
    let get = |k: &str| m.get(k).map(String::as_str).unwrap_or("?");
    format!(
        "{name}: patient {} — {} × {}..{}° ({}), T {} s, hold {} s; {} .. {} UTC; {} ({}/{} repetitions)",
        get("patient"),
        get("repetitions"),
        get("from_deg"),
        get("to_deg"),
        get("profile"),
        get("period_s"),
        get("hold_s"),
        get("start_utc"),
        get("stop_utc"),
        get("outcome"),
        get("repetitions_done"),
        get("repetitions")
    )
}
