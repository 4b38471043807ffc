//! Wire codes: the small integer enums stored inside the payloads.
//!
//! Payload fields hold the raw integer; these enums are the typed view. Every enum has
//! `TryFrom<raw>` / `from_raw` (returns [`UnknownValue`], never panics), `to_raw`, a stable
//! lower-case `name()` for logs and CLIs, `from_name` (case-insensitive, `-` and `_` are
//! equivalent) and `ALL` (every variant in wire order).
//!
//! Codes that a zeroed buffer must not accidentally mean (event/command kinds, gain ids) start
//! at 1, so an all-zero payload decodes as an error rather than as a valid request.

use core::fmt;

/// A raw wire value that does not correspond to any variant of the expected enum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown {type_name} value {value}")]
pub struct UnknownValue {
    /// Name of the enum that was being decoded, e.g. `"Controller"`.
    pub type_name: &'static str,
    /// The raw value found on the wire.
    pub value: u32,
}

/// A name that does not correspond to any variant of the expected enum (see `from_name`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown {type_name} name")]
pub struct UnknownName {
    /// Name of the enum that was being parsed, e.g. `"GainId"`.
    pub type_name: &'static str,
}

/// Compares a user-supplied name with a canonical snake_case name, ignoring ASCII case and
/// treating `-` like `_`.
fn name_matches(candidate: &str, canonical: &str) -> bool {
    candidate.len() == canonical.len()
        && candidate.bytes().zip(canonical.bytes()).all(|(a, b)| {
            let a = if a == b'-' { b'_' } else { a.to_ascii_lowercase() };
            a == b
        })
}

macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident : $repr:ident {
            $(
                $(#[$vmeta:meta])*
                $variant:ident = $value:literal => $text:literal
            ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr($repr)]
        pub enum $name {
            $(
                $(#[$vmeta])*
                $variant = $value,
            )+
        }

        impl $name {
            /// Every variant, in wire-value order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The raw wire value.
            pub const fn to_raw(self) -> $repr {
                self as $repr
            }

            /// Decodes a raw wire value. Never panics.
            pub const fn from_raw(raw: $repr) -> Result<Self, UnknownValue> {
                match raw {
                    $($value => Ok($name::$variant),)+
                    _ => Err(UnknownValue { type_name: stringify!($name), value: raw as u32 }),
                }
            }

            /// Stable lower-case snake_case name, for logs and command lines.
            pub const fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }

            /// Parses a name as produced by [`Self::name`], ignoring ASCII case and treating
            /// `-` like `_`.
            pub fn from_name(name: &str) -> Result<Self, UnknownName> {
                Self::ALL
                    .iter()
                    .copied()
                    .find(|v| name_matches(name, v.name()))
                    .ok_or(UnknownName { type_name: stringify!($name) })
            }
        }

        impl TryFrom<$repr> for $name {
            type Error = UnknownValue;

            fn try_from(raw: $repr) -> Result<Self, UnknownValue> {
                Self::from_raw(raw)
            }
        }

        impl From<$name> for $repr {
            fn from(value: $name) -> $repr {
                value.to_raw()
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }

        impl core::str::FromStr for $name {
            type Err = UnknownName;

            fn from_str(s: &str) -> Result<Self, UnknownName> {
                Self::from_name(s)
            }
        }
    };
}

/// [`EventKind::CommandApplied`]'s `code` for a supervisor's stop (a protective stop).
pub const APPLIED_PROTECTIVE_STOP: u32 = 0x100;
/// [`EventKind::CommandApplied`]'s `code` for exod's stop when the supervisor's heartbeat is lost.
pub const APPLIED_SUPERVISOR_LOST: u32 = 0x101;
/// [`EventKind::CommandApplied`]'s `code` for the fault latched after an unclean restart.
pub const APPLIED_UNCLEAN_RESTART: u32 = 0x102;

wire_enum! {
    /// Operating mode of the daemon as a whole ([`crate::StateSample::mode`]).
    pub enum DaemonMode: u8 {
        /// Idle: running, publishing state, motors not driven. The mode after start-up.
        Disabled = 0 => "disabled",
        /// At least one joint is enabled and driven by its controller.
        Enabled = 1 => "enabled",
        /// A stop was requested; torques are being ramped down before returning to `Disabled`.
        Stopping = 2 => "stopping",
        /// A fault latched; motors are not driven until the fault is reset.
        Fault = 3 => "fault",
    }
}

wire_enum! {
    /// Control law driving a joint ([`crate::JointState::controller`], [`crate::Command`]).
    pub enum Controller: u8 {
        /// Cascade PD baseline (gains [`GainId::Kp1`], [`GainId::Kd1`], [`GainId::Kp2`],
        /// [`GainId::Kd2`]).
        Pd = 0 => "pd",
        /// Conventional sliding-mode control baseline (surface gains and [`GainId::Ks`]).
        Smc = 1 => "smc",
        /// Second-order sliding-mode composite control: super-twisting on the sliding surface
        /// plus the two finite-time disturbance observers.
        Sosmcc = 2 => "sosmcc",
        /// Sliding-mode control with a boundary layer (sat(s/φ) instead of sign(s)), the
        /// baseline practitioners use (gains [`GainId::Ks`], [`GainId::BoundaryLayer`]).
        SmcBl = 3 => "smc_bl",
    }
}

impl Controller {
    /// The gains of this law that a `set_gains` addresses (and exod's gains file keeps), in
    /// wire order. The surface's and k_s are the active sliding-mode law's (see [`GainId`]).
    pub const fn gains(self) -> &'static [GainId] {
        use GainId::*;
        match self {
            Controller::Sosmcc => &[K1, K2, K3, SurfaceZ, SurfaceOmegaP, ObserverBandwidth1, ObserverBandwidth2],
            Controller::Pd => &[Kp1, Kd1, Kp2, Kd2],
            Controller::Smc => &[SurfaceZ, SurfaceOmegaP, Ks],
            Controller::SmcBl => &[SurfaceZ, SurfaceOmegaP, Ks, BoundaryLayer],
        }
    }
}

wire_enum! {
    /// Mode of one joint ([`crate::JointState::mode`]).
    pub enum JointMode: u8 {
        /// Not driven; torque command is zero.
        Disabled = 0 => "disabled",
        /// Enabled and tracking its reference.
        Tracking = 1 => "tracking",
        /// Enabled and holding a fixed position (no trajectory active).
        Holding = 2 => "holding",
        /// Faulted; not driven until the fault is reset.
        Fault = 3 => "fault",
    }
}

wire_enum! {
    /// What an [`crate::Event`] reports.
    pub enum EventKind: u16 {
        /// The daemon or a joint changed mode. `old_value`/`new_value` hold the raw
        /// [`DaemonMode`] (joint = [`crate::NO_JOINT`]) or [`JointMode`] values.
        ModeChanged = 1 => "mode_changed",
        /// A fault was raised. `code` is the fault bit index / fault code.
        FaultRaised = 2 => "fault_raised",
        /// A fault was cleared. `code` as for `FaultRaised`.
        FaultCleared = 3 => "fault_cleared",
        /// A parameter changed. `code` is the raw [`GainId`]; `old_value`/`new_value` in SI.
        ParameterChanged = 4 => "parameter_changed",
        /// The controller of a joint changed; `old_value`/`new_value` hold raw [`Controller`]s.
        ControllerChanged = 5 => "controller_changed",
        /// A command was rejected. `code` is the raw [`ReasonCode`].
        CommandRejected = 6 => "command_rejected",
        /// The daemon started (first event after start-up). `code` is
        /// [`crate::PROTOCOL_VERSION`].
        DaemonStarted = 7 => "daemon_started",
        /// exo-logger stopped recording (disk full or another write error) and drops what it
        /// receives: exod turned its [`crate::LoggerStatus`] into this event. `old_value` = the
        /// samples it had dropped before, `new_value` = bytes free on its file system,
        /// `reason` = the logger's reason. exod keeps driving: the log is not a safety function.
        LoggerDegraded = 8 => "logger_degraded",
        /// exo-logger records again. `old_value` = the samples it dropped in all (since it
        /// started), `new_value` = bytes free on its file system.
        LoggerRecovered = 9 => "logger_recovered",
        /// A joint's reference trajectory started (`old_value` 0, `new_value` 1) or stopped, the
        /// joint holding where the reference was (1 → 0): one event per joint that changed.
        TrajectoryChanged = 10 => "trajectory_changed",
        /// The exercise on `joint` changed state: `old_value`/`new_value` hold the raw
        /// [`ExerciseState`] before and after (started: → running; paused; resumed: paused →
        /// running; stopped; completed; aborted by a stop, a disable or a fault), `code` the
        /// repetitions done at the change, `reason` what happened (`started`, `paused`,
        /// `resumed`, `stopped`, `completed`, `aborted`).
        ExerciseChanged = 11 => "exercise_changed",
        /// The control thread applied a command at a cycle boundary (accepted or refused there;
        /// `exod replay` applies it again at the same boundary, docs/replay.md): `code` the raw
        /// [`CommandKind`] it came as, or [`APPLIED_PROTECTIVE_STOP`],
        /// [`APPLIED_SUPERVISOR_LOST`], [`APPLIED_UNCLEAN_RESTART`] for exod's own;
        /// `old_value` the cycle after which it was applied (it acts from the next), `new_value`
        /// the raw [`ReasonCode`] of its reply; `joint` the joint a law or experiment command
        /// addresses. A law command's [`EventKind::ParameterChanged`] /
        /// [`EventKind::ControllerChanged`] events come right before it.
        CommandApplied = 12 => "command_applied",
        /// exod's control thread took a `stop` (or a supervisor's protective stop): `code` is the
        /// raw [`CommandKind`], `old_value` the cycle in progress when the command was queued
        /// for the control thread (the loop's cycles done then, + 1), `new_value` the cycle that
        /// applied it (the first [`crate::StateSample::cycle`] whose sample shows it). A stop is
        /// taken within one cycle of its arrival: `new_value − old_value` ≤ 1.
        StopTaken = 14 => "stop_taken",
        /// exod accepted the exercise on `joint` (after its `exercise_changed` to running): what
        /// a session record needs beyond the state samples' [`crate::ExerciseProgress`] (which
        /// holds the profile, the repetitions and the envelope). `code` the repetitions,
        /// `old_value`/`new_value` the targets a and b (rad), `reason` the patient's id, the
        /// period and the hold ([`crate::exercise_session_reason`]).
        ExerciseSession = 15 => "exercise_session",
    }
}

wire_enum! {
    /// What a [`crate::Command`] asks for.
    pub enum CommandKind: u16 {
        /// Enable the addressed joint(s) with their current controller.
        Enable = 1 => "enable",
        /// Disable the addressed joint(s) (zero torque immediately).
        Disable = 2 => "disable",
        /// Switch the addressed joint to `controller`.
        SetController = 3 => "set_controller",
        /// Apply the `gains` list to the addressed joint (all-or-nothing, after the gain check).
        SetGains = 4 => "set_gains",
        /// Start the configured reference trajectory on the addressed joint(s).
        StartTrajectory = 5 => "start_trajectory",
        /// Stop the trajectory and hold position.
        StopTrajectory = 6 => "stop_trajectory",
        /// Clear latched faults (only if their cause is gone).
        ResetFault = 7 => "reset_fault",
        /// Controlled stop of everything: ramp torques down, then disable. From a sender holding
        /// [`Role::Supervisor`] it is a protective stop (a latched fault).
        Stop = 8 => "stop",
        /// Stream state samples (every [`crate::control::WATCH_PERIOD_MS`]) and events to this
        /// connection of the command socket. Moves nothing.
        Watch = 9 => "watch",
        /// Write the gains accepted so far (every law's, every joint's) to exod's gains file in
        /// its state directory, loaded at the next start. Moves nothing.
        SaveGains = 10 => "save_gains",
        /// Every law's gains of the addressed joint ([`crate::ALL_JOINTS`]: of every joint) as
        /// exod has them now, and the law driving it: one [`crate::JointGains`] per joint on
        /// this connection, then the reply. Moves nothing.
        GetGains = 11 => "get_gains",
        /// Run the identification experiment on the addressed joint (enabled, holding, no
        /// trajectory): a low-gain hold at its angle plus a chirp of `excitation_amplitude_nm`
        /// over `excitation_duration_s` (0: exod's defaults), under every limit (docs/identify.md).
        StartIdentification = 12 => "start_identification",
        /// Start the exercise in [`crate::Command::exercise`] on the addressed joint (one joint,
        /// not [`crate::ALL_JOINTS`]), validated by exod against the patient envelope it carries
        /// and against the rig's `[joint.limits]`; the envelope is then enforced by exod's
        /// safety checks until the joint is disabled (docs/exercise.md).
        StartExercise = 13 => "start_exercise",
        /// Pause the running exercise: the reference stops where it is (smoothly) and the law
        /// holds that angle.
        PauseExercise = 14 => "pause_exercise",
        /// Resume the paused exercise from where it paused, with no step in the reference.
        ResumeExercise = 15 => "resume_exercise",
        /// End the exercise (running or paused) and hold where the reference is; the patient
        /// envelope stays enforced until the joint is disabled.
        StopExercise = 16 => "stop_exercise",
    }
}

impl CommandKind {
    /// The role a sender must hold for exod to accept this command (docs/ipc.md, "Roles").
    /// `stop` needs none: a stop must always work.
    pub const fn required_role(self) -> Role {
        match self {
            CommandKind::Stop => Role::Anyone,
            CommandKind::Watch | CommandKind::GetGains => Role::Read,
            CommandKind::Enable
            | CommandKind::Disable
            | CommandKind::StartTrajectory
            | CommandKind::StopTrajectory
            | CommandKind::ResetFault
            | CommandKind::StartIdentification
            | CommandKind::StartExercise
            | CommandKind::PauseExercise
            | CommandKind::ResumeExercise
            | CommandKind::StopExercise => Role::Operator,
            CommandKind::SetGains | CommandKind::SetController | CommandKind::SaveGains => Role::Engineer,
        }
    }
}

wire_enum! {
    /// Who may do what, by kernel-reported identity ([`crate::Event::role`]; exod maps roles to
    /// Unix groups in its `[roles]` config).
    pub enum Role: u8 {
        /// exod itself (faults, shutdown, start-up): no command caused it.
        Exod = 0 => "exod",
        /// Any connected peer: what `stop` needs.
        Anyone = 1 => "anyone",
        /// Read state, events and gains (`watch`, `get_gains`: `exoctl status`, `exoctl get-gains`).
        Read = 2 => "read",
        /// Run the rig: enable, disable, start/stop the trajectory, run an exercise, reset a
        /// fault.
        Operator = 3 => "operator",
        /// Change how the knee moves: gains, controller.
        Engineer = 4 => "engineer",
        /// The independent supervisor: its `stop` is a protective stop (latched).
        Supervisor = 5 => "supervisor",
    }
}

wire_enum! {
    /// Whether exo-logger records ([`crate::LoggerStatus::health`]).
    pub enum LoggerHealth: u8 {
        /// Every sample it receives is written to the log.
        Healthy = 1 => "healthy",
        /// It cannot write (disk full, I/O error): it keeps receiving, counts what it drops
        /// and retries until the file system takes data again.
        Degraded = 2 => "degraded",
    }
}

wire_enum! {
    /// Identifies one tunable gain in [`crate::GainSetting`] and in
    /// [`EventKind::ParameterChanged`] events. All values SI.
    pub enum GainId: u16 {
        /// Super-twisting gain k1 (SOSMCC).
        K1 = 1 => "k1",
        /// Super-twisting gain k2 (SOSMCC).
        K2 = 2 => "k2",
        /// Super-twisting gain k3 (SOSMCC).
        K3 = 3 => "k3",
        /// Sliding-surface pole placement: real pole `z` of the active sliding-mode law
        /// (SOSMCC, SMC or boundary-layer SMC; SOSMCC's when a baseline without a surface is
        /// active), rad/s.
        SurfaceZ = 4 => "surface_z",
        /// Sliding-surface pole placement: natural frequency ω_p, of the same law as
        /// [`GainId::SurfaceZ`], rad/s.
        SurfaceOmegaP = 5 => "surface_omega_p",
        /// Bandwidth scaling ω of the unmatched-disturbance finite-time observer, rad/s.
        ObserverBandwidth1 = 6 => "observer_bandwidth1",
        /// Bandwidth scaling ω of the matched-disturbance finite-time observer, rad/s.
        ObserverBandwidth2 = 7 => "observer_bandwidth2",
        /// Cascade PD outer proportional gain, rad/rad.
        Kp1 = 8 => "kp1",
        /// Cascade PD outer derivative gain, s.
        Kd1 = 9 => "kd1",
        /// Cascade PD inner proportional gain, N·m/rad.
        Kp2 = 10 => "kp2",
        /// Cascade PD inner derivative gain, N·m·s/rad.
        Kd2 = 11 => "kd2",
        /// Reaching-law gain k_s of the active SMC (conventional or boundary-layer; the
        /// conventional one's when neither is active), rad/s⁴.
        Ks = 12 => "ks",
        /// Width φ of the boundary-layer SMC's layer, in units of s (rad/s³).
        BoundaryLayer = 13 => "boundary_layer",
    }
}

impl GainId {
    /// What the gain is, for people (`exoctl params`): the law it belongs to and the paper's
    /// equation.
    pub const fn meaning(self) -> &'static str {
        match self {
            GainId::K1 => "super-twisting gain k1 on |s|^1/2 sign(s) (SOSMCC, eq. 10)",
            GainId::K2 => "super-twisting gain k2 on the integral of sign(s) (SOSMCC, eq. 10)",
            GainId::K3 => "super-twisting leak k3 of the integral state z_m (SOSMCC, eq. 10)",
            GainId::SurfaceZ => "real pole z of the sliding surface (eq. 11) of the active sliding-mode law",
            GainId::SurfaceOmegaP => {
                "double pole omega_p of the sliding surface (eq. 11) of the active sliding-mode law"
            }
            GainId::ObserverBandwidth1 => "bandwidth scaling of observer 1, the unmatched disturbance's (eq. 8)",
            GainId::ObserverBandwidth2 => "bandwidth scaling of observer 2, the matched disturbance's (eq. 9)",
            GainId::Kp1 => "cascade PD: outer (joint angle) proportional gain",
            GainId::Kd1 => "cascade PD: outer derivative gain",
            GainId::Kp2 => "cascade PD: inner (motor angle) proportional gain",
            GainId::Kd2 => "cascade PD: inner derivative gain",
            GainId::Ks => "reaching-law gain k_s of the active SMC (conventional or boundary-layer)",
            GainId::BoundaryLayer => "width phi of the boundary-layer SMC's layer (0: sign(s))",
        }
    }

    /// Its SI unit.
    pub const fn unit(self) -> &'static str {
        match self {
            GainId::K1 => "(rad/s^3)^1/2/s",
            GainId::K2 => "rad/s^5",
            GainId::K3 => "1/s",
            GainId::SurfaceZ | GainId::SurfaceOmegaP | GainId::ObserverBandwidth1 | GainId::ObserverBandwidth2 => {
                "rad/s"
            }
            GainId::Kp1 => "rad/rad",
            GainId::Kd1 => "s",
            GainId::Kp2 => "N·m/rad",
            GainId::Kd2 => "N·m·s/rad",
            GainId::Ks => "rad/s^4",
            GainId::BoundaryLayer => "rad/s^3",
        }
    }
}

wire_enum! {
    /// Why a [`crate::CommandReply`] was accepted or rejected.
    pub enum ReasonCode: u16 {
        /// Accepted.
        Ok = 0 => "ok",
        /// `kind` is not a known [`CommandKind`] (or a field held an unknown code).
        UnknownCommand = 1 => "unknown_command",
        /// `joint` does not exist or is not allowed for this command.
        BadJoint = 2 => "bad_joint",
        /// A value is NaN or infinite.
        NotFinite = 3 => "not_finite",
        /// A value is outside its configured bounds.
        OutOfBounds = 4 => "out_of_bounds",
        /// The gain checker rejected the resulting gain set.
        GainCheckFailed = 5 => "gain_check_failed",
        /// The command is not allowed in the current mode.
        WrongMode = 6 => "wrong_mode",
        /// The daemon cannot take the command right now (e.g. a transition is in progress).
        Busy = 7 => "busy",
        /// A latched fault prevents the command; reset the fault first.
        FaultActive = 8 => "fault_active",
        /// The command's `protocol_version` differs from the daemon's.
        ProtocolMismatch = 9 => "protocol_mismatch",
        /// The command's `issued_ns` is older than `ipc.command_max_age_s`, unset, or in the
        /// future: a stale (or forged) command stream must not move the knee.
        Stale = 10 => "stale",
        /// The command repeats one already answered (same origin and request id) or was issued
        /// before the last one accepted from the same sender.
        Replayed = 11 => "replayed",
        /// `ipc.require_supervisor` is set and no fresh, healthy supervisor heartbeat that has
        /// seen recent state is there: motion (`enable`, `start_trajectory`) is refused.
        SupervisorMissing = 12 => "supervisor_missing",
        /// The sender (as the kernel identifies it) does not hold the role the command needs;
        /// the reply text names the role and its groups.
        NotAuthorized = 13 => "not_authorized",
        /// The command contradicts itself (e.g. the same gain twice in one `set_gains`).
        Malformed = 14 => "malformed",
        /// exod could not write what the command asked it to keep (the gains file): the text
        /// says why.
        StorageFailed = 15 => "storage_failed",
        /// The exercise leaves the patient envelope it carries: a target outside the envelope's
        /// range of motion, a peak speed above its maximum, or the knee now outside its range.
        OutsideEnvelope = 20 => "outside_envelope",
        /// The patient envelope is not within the rig's `[joint.limits]` (range of motion
        /// beyond `rom_soft_deg`, speed above `max_velocity_deg_s`, torque above
        /// `max_interaction_torque_nm`) or is empty / not positive.
        EnvelopeOutsideLimits = 21 => "envelope_outside_limits",
        /// No exercise in the state the command needs: nothing running to pause, nothing paused
        /// to resume, nothing running or paused to stop.
        NoExercise = 22 => "no_exercise",
        /// An exercise is running or paused: another exercise or the configured trajectory
        /// cannot start until it is stopped.
        ExerciseActive = 23 => "exercise_active",
    }
}

wire_enum! {
    /// The shape of each movement of an exercise between its two targets ([`crate::ExerciseSpec`]).
    pub enum ExerciseProfile: u8 {
        /// Minimum jerk (Flash & Hogan 1985): s(τ) = 10τ³ − 15τ⁴ + 6τ⁵; zero speed and
        /// acceleration at both ends, peak speed 1.875·D/t.
        MinimumJerk = 1 => "minimum_jerk",
        /// Cosine (half a period of a raised cosine): s(τ) = (1 − cos πτ)/2; zero speed at both
        /// ends, peak speed π/2·D/t.
        Cosine = 2 => "cosine",
    }
}

wire_enum! {
    /// Where an exercise is ([`crate::ExerciseProgress::state`]). Zero means none.
    pub enum ExerciseState: u8 {
        /// No exercise since the joint was last enabled.
        None = 0 => "none",
        /// Moving through its repetitions.
        Running = 1 => "running",
        /// Paused: the law holds the angle where the reference came to rest.
        Paused = 2 => "paused",
        /// Every repetition done; holding at the start target.
        Completed = 3 => "completed",
        /// Ended by `stop_exercise`; holding where the reference was.
        Stopped = 4 => "stopped",
        /// Ended by a stop, a disable or a fault while running or paused.
        Aborted = 5 => "aborted",
    }
}

wire_enum! {
    /// Which part of a repetition the reference is in ([`crate::ExerciseProgress::phase`]).
    pub enum ExercisePhase: u8 {
        /// Not running (no exercise, or it ended).
        None = 0 => "none",
        /// From where the joint was at start to the first target `from`.
        Approach = 1 => "approach",
        /// Moving from `from` to `to`.
        Outbound = 2 => "outbound",
        /// Holding at `to` (`hold_s`).
        HoldTo = 3 => "hold_to",
        /// Moving from `to` back to `from`.
        Return = 4 => "return",
        /// Holding at `from` (`hold_s`) before the next repetition.
        HoldFrom = 5 => "hold_from",
    }
}

wire_enum! {
    /// What exod knows of the supervisor's heartbeat ([`crate::StateSample::supervisor`]).
    /// Zero (a zeroed sample) means [`SupervisorStatus::Absent`]. Only
    /// [`SupervisorStatus::Fresh`] lets exod enable when the supervisor is required; the rest
    /// say why not, and [`SupervisorStatus::state_name`] folds them into `fresh`, `stale` or
    /// `absent`.
    pub enum SupervisorStatus: u8 {
        /// No heartbeat since exod started.
        Absent = 0 => "absent",
        /// The newest heartbeat is healthy, of this protocol, stamped (its `monotonic_ns`, the
        /// same host's CLOCK_MONOTONIC) within `ipc.supervisor_timeout_s`, and has seen exod
        /// state of this session within that time.
        Fresh = 1 => "fresh",
        /// The newest valid heartbeat is older than `ipc.supervisor_timeout_s`.
        Old = 2 => "old",
        /// The supervisor says it is not healthy (latched, or exod's state not arriving).
        Unhealthy = 3 => "unhealthy",
        /// Its `last_seen_exod_sequence` is not recent: older than `ipc.supervisor_timeout_s`
        /// of exod's cycles, or ahead of exod (it watched another exod session).
        Lagging = 4 => "lagging",
        /// Another protocol version, or stamped in exod's future.
        Invalid = 5 => "invalid",
    }
}

impl SupervisorStatus {
    /// `fresh`, `absent`, or `stale` for every other status.
    pub const fn state_name(self) -> &'static str {
        match self {
            SupervisorStatus::Fresh => "fresh",
            SupervisorStatus::Absent => "absent",
            _ => "stale",
        }
    }

    /// Whether motion may be enabled under this status.
    pub const fn is_fresh(self) -> bool {
        matches!(self, SupervisorStatus::Fresh)
    }
}

wire_enum! {
    /// A fault exod latches: the value is the bit index in [`crate::StateSample::fault_bits`]
    /// and the `code` of [`EventKind::FaultRaised`] / [`EventKind::FaultCleared`] events. What
    /// each one means and how exod reacts to it is [`Fault::meaning`] and [`Fault::reaction`]
    /// (docs/safety.md gives the reasons).
    pub enum Fault: u8 {
        /// Too many consecutive overruns of the control period.
        Overrun = 0 => "overrun",
        /// A non-finite value in an encoder reading or a control step.
        NonFinite = 1 => "non_finite",
        /// The rig reported a sensor timeout (a PDO missing too often).
        SensorTimeout = 2 => "sensor_timeout",
        /// The rig reported a drive fault (statusword fault bit, EMCY, left Operation enabled).
        DriveFault = 3 => "drive_fault",
        /// A node's heartbeat stopped.
        HeartbeatTimeout = 4 => "heartbeat_timeout",
        /// The bus reported an error (bus-off, error passive, overflow, a foreign producer).
        BusError = 5 => "bus_error",
        /// Sending or receiving on the bus failed (ENOBUFS, ENETDOWN, ...).
        BusIo = 6 => "bus_io",
        /// exo-supervisor commanded a protective stop.
        ProtectiveStop = 7 => "protective_stop",
        /// The supervisor's heartbeat stopped while the drive was enabled.
        SupervisorLost = 8 => "supervisor_lost",
        /// The joint is outside its soft range of motion.
        RomSoft = 9 => "rom_soft",
        /// The joint is outside its hard range of motion.
        RomHard = 10 => "rom_hard",
        /// The joint moved faster than allowed.
        OverSpeed = 11 => "over_speed",
        /// The interaction torque K·(θ − q) exceeded its limit.
        InteractionTorque = 12 => "interaction_torque",
        /// The tracking error exceeded its speed-scaled limit.
        FollowingError = 13 => "following_error",
        /// Motor and joint encoders disagree by more than the spring can deflect.
        EncoderDisagreement = 14 => "encoder_disagreement",
        /// An encoder jumped (implied speed above anything physical).
        EncoderJump = 15 => "encoder_jump",
        /// The joint encoder froze while the motor moved.
        EncoderFrozen = 16 => "encoder_frozen",
        /// The previous exod did not end cleanly (a crash, the watchdog's kill, SIGKILL): latched
        /// at start, so that the first enable needs an operator's reset.
        UncleanRestart = 17 => "unclean_restart",
    }
}
