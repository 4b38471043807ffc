//! A passive range-of-motion exercise as it crosses the boundary: what a client asks for
//! ([`ExerciseSpec`] inside a [`crate::Command`] of kind [`crate::CommandKind::StartExercise`],
//! with the patient's [`PatientEnvelope`]) and where it is ([`ExerciseProgress`] in every
//! [`crate::StateSample`]). SI throughout, like every other field on the wire (rad, rad/s, s,
//! N·m): clients convert degrees at their edge.

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{ExercisePhase, ExerciseProfile, ExerciseState, UnknownValue};

/// What a patient may be put through, sent with the exercise and enforced by exod's safety
/// checks until the joint is disabled: on each limit the stricter of this and the rig's
/// `[joint.limits]` applies. All zero: no envelope.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("exo::PatientEnvelope::v7")]
pub struct PatientEnvelope {
    /// Smallest knee angle the patient may reach, rad.
    pub rom_min_rad: f64,
    /// Largest knee angle the patient may reach, rad.
    pub rom_max_rad: f64,
    /// Largest knee speed, rad/s.
    pub max_speed_rad_s: f64,
    /// Largest interaction torque K·|θ − q| on the patient, N·m.
    pub max_interaction_torque_nm: f64,
}

impl PatientEnvelope {
    /// No envelope.
    pub const NONE: PatientEnvelope =
        PatientEnvelope { rom_min_rad: 0.0, rom_max_rad: 0.0, max_speed_rad_s: 0.0, max_interaction_torque_nm: 0.0 };
}

/// A passive range-of-motion exercise: `repetitions` times from `from_rad` to `to_rad` and back,
/// each movement taking half of `period_s` with the `profile`, holding `hold_s` at each end (one
/// repetition lasts `period_s + 2·hold_s`). It starts with an approach from where the joint is
/// to `from_rad`, at no more than the exercise's own peak speed.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::ExerciseSpec::v7")]
pub struct ExerciseSpec {
    /// Number of repetitions, ≥ 1.
    pub repetitions: u32,
    /// Raw [`ExerciseProfile`]; read with [`ExerciseSpec::profile`].
    pub profile: u8,
    /// Always zero.
    pub reserved: [u8; 3],
    /// First target a (where each repetition starts and ends), rad.
    pub from_rad: f64,
    /// Second target b, rad.
    pub to_rad: f64,
    /// Duration of one a → b → a movement without the holds, s.
    pub period_s: f64,
    /// Hold at each end, s (0: none).
    pub hold_s: f64,
    /// The patient's envelope.
    pub envelope: PatientEnvelope,
}

impl ExerciseSpec {
    /// No exercise (what every other command kind carries).
    pub const NONE: ExerciseSpec = ExerciseSpec {
        repetitions: 0,
        profile: 0,
        reserved: [0; 3],
        from_rad: 0.0,
        to_rad: 0.0,
        period_s: 0.0,
        hold_s: 0.0,
        envelope: PatientEnvelope::NONE,
    };

    /// The movement profile.
    pub const fn profile(&self) -> Result<ExerciseProfile, UnknownValue> {
        ExerciseProfile::from_raw(self.profile)
    }
}

/// Where the exercise is, in every [`crate::StateSample`]. All zero: no exercise since the joint
/// was last enabled, no envelope.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("exo::ExerciseProgress::v7")]
pub struct ExerciseProgress {
    /// Raw [`ExerciseState`]; read with [`ExerciseProgress::state`].
    pub state: u8,
    /// Raw [`ExercisePhase`]; read with [`ExerciseProgress::phase`].
    pub phase: u8,
    /// The joint the exercise runs on.
    pub joint: u8,
    /// 1 while `envelope` is enforced (from the start of an exercise until the joint is
    /// disabled), else 0.
    pub envelope_active: u8,
    /// Repetitions completed (counted when the reference is back at `from`).
    pub repetitions_done: u32,
    /// Repetitions asked for.
    pub repetitions_total: u32,
    /// Raw [`ExerciseProfile`] of the exercise (0 without one).
    pub profile: u8,
    /// Always zero.
    pub reserved: [u8; 3],
    /// The envelope in force (as sent; the rig's limits apply where stricter).
    pub envelope: PatientEnvelope,
}

impl ExerciseProgress {
    /// No exercise.
    pub const NONE: ExerciseProgress = ExerciseProgress {
        state: 0,
        phase: 0,
        joint: 0,
        envelope_active: 0,
        repetitions_done: 0,
        repetitions_total: 0,
        profile: 0,
        reserved: [0; 3],
        envelope: PatientEnvelope::NONE,
    };

    /// The exercise's state.
    pub const fn state(&self) -> Result<ExerciseState, UnknownValue> {
        ExerciseState::from_raw(self.state)
    }

    /// The phase of the current repetition.
    pub const fn phase(&self) -> Result<ExercisePhase, UnknownValue> {
        ExercisePhase::from_raw(self.phase)
    }

    /// Whether the envelope is enforced.
    pub const fn is_envelope_active(&self) -> bool {
        self.envelope_active != 0
    }
}
