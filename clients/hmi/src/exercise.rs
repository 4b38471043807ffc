//! Exercises from a patient profile, and the session summary.
//!
//! The page asks for an exercise in degrees and seconds ([`ExerciseRequest`]); exo-hmi turns it
//! into exod's [`ExerciseSpec`] (SI) with the profile's envelope attached, and exod decides:
//! it validates the exercise against that envelope and the rig's limits and enforces the
//! envelope while the exercise runs, so a wrong page cannot widen it. The reply's reason is
//! shown as exod gave it.
//!
//! While an exercise runs or is paused the bus thread folds every state sample (1 kHz, not the
//! page's decimated stream) into a [`Summary`]: repetitions done, the RMS tracking error, the
//! peak interaction torque and the faults seen. The last one is offered as CSV and as a
//! printable HTML page.

use exo_ipc_types::{ExerciseProfile, ExerciseSpec, ExerciseState, Fault, PatientEnvelope, StateSample};
use serde::Deserialize;
use serde_json::{json, Value};

use crate::profiles::Profile;

/// An exercise as the page sends it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExerciseRequest {
    /// The patient profile whose envelope applies.
    pub profile: String,
    /// Where each repetition starts and ends, degrees.
    pub from_deg: f64,
    /// The other end, degrees.
    pub to_deg: f64,
    /// Repetitions.
    pub repetitions: u32,
    /// One a → b → a movement without the holds, s.
    pub period_s: f64,
    /// Hold at each end, s.
    #[serde(default)]
    pub hold_s: f64,
    /// `minimum_jerk` (default) or `cosine`.
    #[serde(default)]
    pub shape: Option<String>,
}

/// exod's patient envelope of `p` (SI).
pub fn envelope(p: &Profile) -> PatientEnvelope {
    PatientEnvelope {
        rom_min_rad: p.rom_deg[0].to_radians(),
        rom_max_rad: p.rom_deg[1].to_radians(),
        max_speed_rad_s: p.max_speed_deg_s.to_radians(),
        max_interaction_torque_nm: p.max_interaction_torque_nm,
    }
}

impl ExerciseRequest {
    /// exod's exercise for this request under profile `p`. Only what exod cannot read is
    /// refused here (an unknown shape); every limit is exod's to check.
    pub fn spec(&self, p: &Profile) -> Result<ExerciseSpec, String> {
        let profile = match self.shape.as_deref().unwrap_or("minimum_jerk") {
            "minimum_jerk" => ExerciseProfile::MinimumJerk,
            "cosine" => ExerciseProfile::Cosine,
            other => return Err(format!("shape {other:?}: minimum_jerk or cosine")),
        };
        let mut spec = ExerciseSpec {
            repetitions: self.repetitions,
            profile: profile.to_raw(),
            from_rad: self.from_deg.to_radians(),
            to_rad: self.to_deg.to_radians(),
            period_s: self.period_s,
            hold_s: self.hold_s,
            envelope: envelope(p),
            ..ExerciseSpec::NONE
        };
        // The profile's pseudonymous id goes with the session into exod's record (exo-logger).
        spec.set_patient(&p.id);
        Ok(spec)
    }
}

/// The progress of `s`'s exercise for the page: `{state, phase, done, total}`, or null.
pub fn progress_json(s: &StateSample) -> Value {
    let e = &s.exercise;
    match e.state() {
        Ok(ExerciseState::None) => Value::Null,
        state => json!({
            "state": state.map(|x| x.name().to_owned()).unwrap_or_else(|_| format!("unknown({})", e.state)),
            "phase": e.phase().map(|x| x.name().to_owned()).unwrap_or_else(|_| format!("unknown({})", e.phase)),
            "done": e.repetitions_done,
            "total": e.repetitions_total,
        }),
    }
}

/// One exercise session's figures.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// The profile it ran under.
    pub profile: String,
    /// exod's time of its first and last sample, ns.
    pub start_ns: u64,
    /// See `start_ns`.
    pub end_ns: u64,
    /// Repetitions done / asked for.
    pub repetitions_done: u32,
    /// See `repetitions_done`.
    pub repetitions_total: u32,
    /// How it ended (`completed`, `stopped`, `aborted`) or `running` / `paused`.
    pub outcome: String,
    /// Σ e1², rad².
    sum_sq: f64,
    samples: u64,
    /// Largest |K·(θ − q)|, N·m.
    pub peak_interaction_torque_nm: f64,
    /// Every fault bit seen during it.
    pub fault_bits: u64,
}

impl Summary {
    /// An empty summary of an exercise under `profile`.
    pub fn new(profile: String) -> Summary {
        Summary { profile, ..Default::default() }
    }

    /// Folds in one sample of a running or paused exercise (`stiffness` K, N·m/rad).
    pub fn add(&mut self, s: &StateSample, stiffness: f64) {
        let j = &s.joints[usize::from(s.exercise.joint).min(s.joints.len() - 1)];
        if self.samples == 0 {
            self.start_ns = s.monotonic_ns;
        }
        self.end_ns = s.monotonic_ns;
        if j.e1.is_finite() {
            self.sum_sq += j.e1 * j.e1;
            self.samples += 1;
        }
        let tau = (stiffness * (j.theta - j.q)).abs();
        if tau.is_finite() {
            self.peak_interaction_torque_nm = self.peak_interaction_torque_nm.max(tau);
        }
        self.fault_bits |= s.fault_bits;
        self.repetitions_done = s.exercise.repetitions_done;
        self.repetitions_total = s.exercise.repetitions_total;
        self.outcome = s.exercise.state().map(|x| x.name().to_owned()).unwrap_or_default();
    }

    /// The RMS tracking error, degrees (NaN before any sample).
    pub fn rms_error_deg(&self) -> f64 {
        (self.sum_sq / self.samples as f64).sqrt().to_degrees()
    }

    fn faults(&self) -> String {
        let names: Vec<String> = Fault::in_bits(self.fault_bits)
            .map(|f| f.map(|f| f.name().to_owned()).unwrap_or_else(|b| format!("unknown({b})")))
            .collect();
        if names.is_empty() {
            "none".into()
        } else {
            names.join(" ")
        }
    }

    /// A header line and one line of values.
    pub fn csv(&self) -> String {
        format!(
            "profile,outcome,duration_s,repetitions_done,repetitions_total,rms_error_deg,peak_interaction_torque_nm,faults\n\
             {},{},{:.3},{},{},{:.3},{:.3},{}\n",
            self.profile,
            self.outcome,
            self.end_ns.saturating_sub(self.start_ns) as f64 / 1e9,
            self.repetitions_done,
            self.repetitions_total,
            self.rms_error_deg(),
            self.peak_interaction_torque_nm,
            self.faults()
        )
    }

    /// A printable page.
    pub fn html(&self) -> String {
        let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
        format!(
            "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>exercise summary {id}</title>\
             <link rel=\"stylesheet\" href=\"/style.css\"></head><body><section><h1>Exercise summary</h1><table>\
             <tr><th>patient</th><td data-testid=\"summary-profile\">{id}</td></tr>\
             <tr><th>outcome</th><td data-testid=\"summary-outcome\">{outcome}</td></tr>\
             <tr><th>duration</th><td>{dur:.1} s</td></tr>\
             <tr><th>repetitions</th><td data-testid=\"summary-repetitions\">{done} of {total}</td></tr>\
             <tr><th>RMS tracking error</th><td data-testid=\"summary-rms-error-deg\">{rms:.2}</td><td>°</td></tr>\
             <tr><th>peak interaction torque</th><td data-testid=\"summary-peak-torque-nm\">{peak:.2}</td><td>N·m</td></tr>\
             <tr><th>faults</th><td data-testid=\"summary-faults\">{faults}</td></tr></table></section></body></html>",
            id = esc(&self.profile),
            outcome = esc(&self.outcome),
            dur = self.end_ns.saturating_sub(self.start_ns) as f64 / 1e9,
            done = self.repetitions_done,
            total = self.repetitions_total,
            rms = self.rms_error_deg(),
            peak = self.peak_interaction_torque_nm,
            faults = self.faults(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_ipc_types::ExerciseState;

    #[test]
    fn the_summary_is_the_rms_of_the_error_and_the_peak_of_the_torque() {
        let mut sum = Summary::new("P-1".into());
        for (i, e) in [0.01f64, -0.03, 0.02, 0.0].iter().enumerate() {
            let mut s = StateSample::new();
            s.monotonic_ns = i as u64 * 1_000_000;
            s.joints[0].e1 = *e;
            s.joints[0].theta = 0.01 * i as f64;
            s.exercise.state = ExerciseState::Running.to_raw();
            s.exercise.repetitions_done = 1;
            s.exercise.repetitions_total = 3;
            if i == 2 {
                s.fault_bits = Fault::InteractionTorque.mask();
            }
            sum.add(&s, 100.0);
        }
        let rms = ((0.01f64.powi(2) + 0.03f64.powi(2) + 0.02f64.powi(2)) / 4.0).sqrt().to_degrees();
        assert!((sum.rms_error_deg() - rms).abs() < 1e-12);
        assert!((sum.peak_interaction_torque_nm - 3.0).abs() < 1e-12);
        let csv = sum.csv();
        assert!(csv.lines().nth(1).unwrap().starts_with("P-1,running,0.003,1,3,"), "{csv}");
        assert!(csv.trim_end().ends_with(",3.000,interaction_torque"), "{csv}");
        assert!(sum.html().contains("1 of 3"));
    }

    #[test]
    fn the_spec_is_si_with_the_profiles_envelope() {
        let p = Profile {
            id: "P-1".into(),
            rom_deg: [10.0, 60.0],
            max_speed_deg_s: 30.0,
            max_interaction_torque_nm: 8.0,
            notes: String::new(),
        };
        let r = ExerciseRequest {
            profile: "P-1".into(),
            from_deg: 20.0,
            to_deg: 50.0,
            repetitions: 3,
            period_s: 4.0,
            hold_s: 0.5,
            shape: None,
        };
        let s = r.spec(&p).unwrap();
        assert!((s.to_rad - 50f64.to_radians()).abs() < 1e-15);
        assert_eq!(s.profile().unwrap(), ExerciseProfile::MinimumJerk);
        assert!((s.envelope.max_speed_rad_s - 30f64.to_radians()).abs() < 1e-15);
        assert_eq!(s.envelope.max_interaction_torque_nm, 8.0);
        let bad = ExerciseRequest { shape: Some("square".into()), ..r };
        assert!(bad.spec(&p).unwrap_err().contains("square"));
    }
}
