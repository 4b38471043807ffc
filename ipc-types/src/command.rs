//! A command and its reply as they cross exod's command socket ([`crate::control`]): [`Command`] in,
//! [`CommandReply`] out.

use std::borrow::Cow;

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{CommandKind, Controller, GainId, ReasonCode, UnknownValue};
use crate::exercise::ExerciseSpec;
use crate::text::{read_text, read_text_lossy, write_text};
use crate::{ALL_JOINTS, MAX_GAINS_PER_COMMAND, ORIGIN_LEN, PROTOCOL_VERSION, REPLY_REASON_LEN};

/// One `(gain, value)` pair of a [`CommandKind::SetGains`] command.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::GainSetting::v7")]
pub struct GainSetting {
    /// Raw [`GainId`]; read with [`GainSetting::id`]. 0 marks an unused slot.
    pub id: u16,
    /// Always zero.
    pub reserved: [u8; 6],
    /// New value, SI.
    pub value: f64,
}

impl GainSetting {
    /// An unused slot.
    pub const EMPTY: GainSetting = GainSetting { id: 0, reserved: [0; 6], value: 0.0 };

    /// A setting of `id` to `value`.
    pub const fn new(id: GainId, value: f64) -> Self {
        GainSetting { id: id.to_raw(), reserved: [0; 6], value }
    }

    /// The gain being set.
    pub const fn id(&self) -> Result<GainId, UnknownValue> {
        GainId::from_raw(self.id)
    }
}

/// Returned by [`Command::push_gain`] when all [`MAX_GAINS_PER_COMMAND`] slots are used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a command holds at most {MAX_GAINS_PER_COMMAND} gain settings")]
pub struct GainsFull;

/// A request to exod on its command socket ([`crate::control`]). A tagged, fixed-layout struct:
/// `kind` says which of the other fields are meaningful. Who sent it is the kernel's word on the
/// socket's peer; `origin` is only a label.
///
/// | kind              | uses                                   |
/// |-------------------|----------------------------------------|
/// | `Enable`, `Disable`, `StartTrajectory`, `StopTrajectory`, `ResetFault`, `Stop` | `joint` |
/// | `SetController`   | `joint`, `controller`                  |
/// | `SetGains`        | `joint`, `gain_count`, `gains`         |
/// | `StartIdentification` | `joint`, `excitation_amplitude_nm`, `excitation_duration_s` |
/// | `StartExercise`   | `joint`, `exercise`                    |
/// | `PauseExercise`, `ResumeExercise`, `StopExercise` | `joint` |
///
/// Every command carries the sender's `CLOCK_MONOTONIC` time of issue (`issued_ns`; same host,
/// so comparable across processes). exod rejects a command older than `ipc.command_max_age_s`
/// or from the future ([`ReasonCode::Stale`]), and a replay ([`ReasonCode::Replayed`]): a
/// request id it has already seen, or a command issued before the last one it accepted from the
/// same sender (origin and the high half of the request id). A command that cannot move the
/// knee, [`CommandKind::Stop`], is exempt: a stop must always work.
///
/// ```
/// use exo_ipc_types::{Command, CommandKind, GainId};
///
/// let mut cmd = Command::new(CommandKind::SetGains).with_joint(0).with_origin("exoctl");
/// cmd.push_gain(GainId::K1, 18.0).unwrap();
/// assert_eq!(cmd.gains().len(), 1);
/// assert_eq!(cmd.origin(), "exoctl");
/// ```
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::Command::v7")]
pub struct Command {
    /// [`PROTOCOL_VERSION`] of the sender; exod rejects other versions with
    /// [`ReasonCode::ProtocolMismatch`].
    pub protocol_version: u32,
    /// Raw [`CommandKind`]; read with [`Command::kind`].
    pub kind: u16,
    /// Addressed joint index, or [`ALL_JOINTS`].
    pub joint: u8,
    /// Raw [`Controller`] for [`CommandKind::SetController`]; read with [`Command::controller`].
    pub controller: u8,
    /// Request id chosen by the client; echoed in [`CommandReply::request_id`]. Its high 32 bits
    /// name the sender instance (exo-client-common puts the pid there), its low 32 bits count;
    /// exod orders commands per origin and sender instance.
    pub request_id: u64,
    /// The sender's `CLOCK_MONOTONIC` when it issued the command, ns (`clock_gettime`; the
    /// clients' `CommandSender` stamps it on every send); 0 means "not stamped" and is rejected
    /// as stale.
    pub issued_ns: u64,
    /// Who asks (program / user name): NUL-padded UTF-8 (ASCII recommended).
    pub origin: [u8; ORIGIN_LEN],
    /// Number of meaningful entries in `gains` (≤ [`MAX_GAINS_PER_COMMAND`]).
    pub gain_count: u8,
    /// Always zero.
    pub reserved: [u8; 7],
    /// Gain settings for [`CommandKind::SetGains`]; entries at and after `gain_count` are empty.
    pub gains: [GainSetting; MAX_GAINS_PER_COMMAND],
    /// [`CommandKind::StartIdentification`]: the chirp's amplitude, N·m (0: exod's default).
    pub excitation_amplitude_nm: f64,
    /// [`CommandKind::StartIdentification`]: the experiment's length, s (0: exod's default).
    pub excitation_duration_s: f64,
    /// The exercise and patient envelope of [`CommandKind::StartExercise`] (SI); zero for every
    /// other kind.
    pub exercise: ExerciseSpec,
}

impl Command {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::Command::v7";

    /// A command of `kind` with the current [`PROTOCOL_VERSION`], addressed to [`ALL_JOINTS`],
    /// request id 0, controller PD, no gains, empty origin, not stamped (`issued_ns` 0: stamp
    /// it with [`Command::with_issued_ns`] before sending).
    pub const fn new(kind: CommandKind) -> Self {
        Command {
            protocol_version: PROTOCOL_VERSION,
            kind: kind.to_raw(),
            joint: ALL_JOINTS,
            controller: 0,
            request_id: 0,
            issued_ns: 0,
            origin: [0; ORIGIN_LEN],
            gain_count: 0,
            reserved: [0; 7],
            gains: [GainSetting::EMPTY; MAX_GAINS_PER_COMMAND],
            excitation_amplitude_nm: 0.0,
            excitation_duration_s: 0.0,
            exercise: ExerciseSpec::NONE,
        }
    }

    /// Returns the command with `exercise` set (for [`CommandKind::StartExercise`]).
    pub const fn with_exercise(mut self, exercise: ExerciseSpec) -> Self {
        self.exercise = exercise;
        self
    }

    /// Returns the command addressed to `joint`.
    pub const fn with_joint(mut self, joint: u8) -> Self {
        self.joint = joint;
        self
    }

    /// Returns the command with `controller` set.
    pub const fn with_controller(mut self, controller: Controller) -> Self {
        self.controller = controller.to_raw();
        self
    }

    /// Returns the command with `request_id` set.
    pub const fn with_request_id(mut self, request_id: u64) -> Self {
        self.request_id = request_id;
        self
    }

    /// Returns the command with `issued_ns` set (the sender's `CLOCK_MONOTONIC`, ns).
    pub const fn with_issued_ns(mut self, issued_ns: u64) -> Self {
        self.issued_ns = issued_ns;
        self
    }

    /// Returns the command with `origin` set (see [`Command::set_origin`]).
    pub fn with_origin(mut self, origin: &str) -> Self {
        self.set_origin(origin);
        self
    }

    /// Whether the command was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// The command kind.
    pub const fn kind(&self) -> Result<CommandKind, UnknownValue> {
        CommandKind::from_raw(self.kind)
    }

    /// The requested controller (meaningful for [`CommandKind::SetController`]).
    pub const fn controller(&self) -> Result<Controller, UnknownValue> {
        Controller::from_raw(self.controller)
    }

    /// Whether the command addresses every joint.
    pub const fn targets_all_joints(&self) -> bool {
        self.joint == ALL_JOINTS
    }

    /// The meaningful gain settings: the first `gain_count` entries, clamped to
    /// [`MAX_GAINS_PER_COMMAND`] so that a corrupt count cannot cause a panic.
    pub fn gains(&self) -> &[GainSetting] {
        let n = usize::from(self.gain_count).min(MAX_GAINS_PER_COMMAND);
        &self.gains[..n]
    }

    /// Appends a gain setting.
    pub fn push_gain(&mut self, id: GainId, value: f64) -> Result<(), GainsFull> {
        let n = usize::from(self.gain_count);
        if n >= MAX_GAINS_PER_COMMAND {
            return Err(GainsFull);
        }
        self.gains[n] = GainSetting::new(id, value);
        self.gain_count += 1;
        Ok(())
    }

    /// The origin text (valid UTF-8 prefix up to the first NUL; never allocates).
    pub fn origin(&self) -> &str {
        read_text(&self.origin)
    }

    /// The origin text with invalid UTF-8 replaced.
    pub fn origin_lossy(&self) -> Cow<'_, str> {
        read_text_lossy(&self.origin)
    }

    /// Stores `origin`, truncated to [`ORIGIN_LEN`] bytes on a character boundary. Returns the
    /// number of bytes stored.
    pub fn set_origin(&mut self, origin: &str) -> usize {
        write_text(&mut self.origin, origin)
    }
}

/// exod's answer to one [`Command`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("exo::CommandReply::v7")]
pub struct CommandReply {
    /// [`PROTOCOL_VERSION`] of the daemon.
    pub protocol_version: u32,
    /// Raw [`ReasonCode`]; read with [`CommandReply::reason_code`].
    pub reason_code: u16,
    /// 1 if the command was accepted, else 0.
    pub accepted: u8,
    /// Always zero.
    pub reserved: u8,
    /// The [`Command::request_id`] this replies to.
    pub request_id: u64,
    /// Human-readable detail: NUL-padded UTF-8; use [`CommandReply::reason_text`].
    pub reason_text: [u8; REPLY_REASON_LEN],
}

impl CommandReply {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::CommandReply::v7";

    /// An acceptance of request `request_id` ([`ReasonCode::Ok`], empty text).
    pub const fn accept(request_id: u64) -> Self {
        CommandReply {
            protocol_version: PROTOCOL_VERSION,
            reason_code: ReasonCode::Ok.to_raw(),
            accepted: 1,
            reserved: 0,
            request_id,
            reason_text: [0; REPLY_REASON_LEN],
        }
    }

    /// A rejection of request `request_id` with `reason` and a detail text (truncated to
    /// [`REPLY_REASON_LEN`] bytes).
    pub fn reject(request_id: u64, reason: ReasonCode, text: &str) -> Self {
        let mut reply = CommandReply {
            protocol_version: PROTOCOL_VERSION,
            reason_code: reason.to_raw(),
            accepted: 0,
            reserved: 0,
            request_id,
            reason_text: [0; REPLY_REASON_LEN],
        };
        reply.set_reason_text(text);
        reply
    }

    /// Whether the reply was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// Whether the command was accepted.
    pub const fn is_accepted(&self) -> bool {
        self.accepted != 0
    }

    /// The reason code.
    pub const fn reason_code(&self) -> Result<ReasonCode, UnknownValue> {
        ReasonCode::from_raw(self.reason_code)
    }

    /// The reason text (valid UTF-8 prefix up to the first NUL; never allocates).
    pub fn reason_text(&self) -> &str {
        read_text(&self.reason_text)
    }

    /// The reason text with invalid UTF-8 replaced.
    pub fn reason_text_lossy(&self) -> Cow<'_, str> {
        read_text_lossy(&self.reason_text)
    }

    /// Stores the reason text, truncated to [`REPLY_REASON_LEN`] bytes on a character boundary.
    /// Returns the number of bytes stored.
    pub fn set_reason_text(&mut self, text: &str) -> usize {
        write_text(&mut self.reason_text, text)
    }
}
