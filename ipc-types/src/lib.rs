//! The one place that defines what crosses a process boundary in exo.
//!
//! Everything `exod` publishes over iceoryx2 or exchanges over its command socket is declared
//! here: the fixed-layout payloads ([`StateSample`], [`Event`], [`Command`], [`CommandReply`],
//! [`JointGains`], [`SupervisorHeartbeat`], [`LoggerStatus`]; an exercise and its progress inside a
//! command and a sample: [`ExerciseSpec`], [`ExerciseProgress`]), the wire codes inside them (small
//! `#[repr(u8/u16)]` enums with never-panicking decoders, [`Role`]), the service names, in
//! [`bus`] the one set of QoS settings with which every process opens the iceoryx2 services, in
//! [`control`] the command socket, and in [`domain`] where they all live (the runtime
//! directory, the one-master locks, the session id).
//!
//! # Layout rules
//!
//! * Every payload is `#[repr(C)]`, `Copy`, fixed-size and contains no pointers, so it can live
//!   in shared memory and be read by any process built from the same [`PROTOCOL_VERSION`].
//! * Padding is explicit (`reserved*` fields, always written as zero), so the byte image of a
//!   payload is fully defined.
//! * Each top-level payload carries `protocol_version` as its first field and has an explicit,
//!   versioned iceoryx2 type name (e.g. `"exo::StateSample::v7"`). iceoryx2 refuses to connect
//!   ports whose type name, size or alignment differ, so a daemon and a client built from
//!   different layouts fail loudly at `open` time instead of misreading bytes.
//! * Sizes are pinned by compile-time assertions below and by `tests/layout.rs`: changing a
//!   layout without bumping [`PROTOCOL_VERSION`] (and the `::vN` type names) fails the build.
//!
//! Enum-valued fields are stored as raw integers; read them with the typed accessors (e.g.
//! [`StateSample::mode`]), which return [`UnknownValue`] instead of panicking on garbage.
//! Text fields are fixed byte arrays, NUL padded; see [`text`].

pub mod bus;
mod codes;
mod command;
pub mod control;
pub mod domain;
mod event;
mod exercise;
mod fault;
mod flavour;
mod heartbeat;
mod logger;
mod params;
mod state;
pub mod text;

pub use codes::{
    CommandKind, Controller, DaemonMode, EventKind, ExercisePhase, ExerciseProfile, ExerciseState, Fault, GainId,
    JointMode, LoggerHealth, ReasonCode, Role, SupervisorStatus, UnknownName, UnknownValue, APPLIED_PROTECTIVE_STOP,
    APPLIED_SUPERVISOR_LOST, APPLIED_UNCLEAN_RESTART,
};
pub use command::{Command, CommandReply, GainSetting, GainsFull};
pub use event::Event;
pub use exercise::{
    exercise_session_reason, parse_exercise_session_reason, ExerciseProgress, ExerciseSpec, PatientEnvelope,
};
pub use fault::Reaction;
pub use heartbeat::SupervisorHeartbeat;
pub use logger::LoggerStatus;
pub use params::{JointGains, JointGainsFull, LawGain, MAX_JOINT_GAINS};
pub use state::{
    JointState, LoopTiming, Percentiles, StateSample, JOINT_FLAG_EXCITED, JOINT_FLAG_HELD, JOINT_FLAG_NON_FINITE,
    JOINT_FLAG_SATURATED,
};

/// Version of the wire protocol defined by this crate. Carried as the first field of every
/// top-level payload and encoded in every iceoryx2 type name (`...::v7`).
///
/// Bump it (and the `::vN` suffix of every `#[type_name]`) whenever any payload layout or the
/// meaning of any field or code changes.
pub const PROTOCOL_VERSION: u32 = 7;

/// Number of joint slots in a [`StateSample`]. Only the first `joint_count` are meaningful.
pub const MAX_JOINTS: usize = 6;

/// Length in bytes of the `origin` text of [`Event`] and [`Command`].
pub const ORIGIN_LEN: usize = 32;
/// Bytes of [`ExerciseSpec::patient`], the patient's pseudonymous id.
pub const PATIENT_ID_LEN: usize = 32;

/// Length in bytes of the `reason` text of [`Event`].
pub const EVENT_REASON_LEN: usize = 64;

/// Length in bytes of the `reason` text of [`LoggerStatus`]: the same as an event's, so exod
/// can pass it on whole.
pub const LOGGER_REASON_LEN: usize = EVENT_REASON_LEN;

/// Length in bytes of the `reason_text` of [`CommandReply`].
pub const REPLY_REASON_LEN: usize = 96;

/// Maximum number of gain settings in one [`CommandKind::SetGains`] command.
pub const MAX_GAINS_PER_COMMAND: usize = 8;

/// `joint` value of an [`Event`] that concerns no particular joint.
pub const NO_JOINT: u8 = 0xFF;

/// `joint` value of a [`Command`] that addresses every joint (e.g. [`CommandKind::Stop`]).
pub const ALL_JOINTS: u8 = 0xFF;

/// Default service-name prefix. Tests use another prefix (see [`bus::Namespace`]) so that they
/// never collide with a running daemon or with each other.
pub const DEFAULT_PREFIX: &str = "exo";

/// Service suffix of the state stream (published by exod every 1 ms cycle).
pub const STATE_SUFFIX: &str = "state";
/// Service suffix of the event stream.
pub const EVENTS_SUFFIX: &str = "events";
/// Service suffix of the supervisor heartbeat stream.
pub const HEARTBEAT_SUFFIX: &str = "supervisor-heartbeat";
/// Service suffix of the logger's status stream.
pub const LOGGER_STATUS_SUFFIX: &str = "logger-status";

/// Full name of the state service under the default prefix: publish-subscribe of [`StateSample`].
pub const STATE_SERVICE: &str = "exo/state";
/// Full name of the event service under the default prefix: publish-subscribe of [`Event`].
pub const EVENTS_SERVICE: &str = "exo/events";
/// Full name of the heartbeat service under the default prefix: publish-subscribe of
/// [`SupervisorHeartbeat`].
pub const HEARTBEAT_SERVICE: &str = "exo/supervisor-heartbeat";
/// Full name of the logger status service under the default prefix: publish-subscribe of
/// [`LoggerStatus`] (published by exo-logger).
pub const LOGGER_STATUS_SERVICE: &str = "exo/logger-status";

// Layout pins. If one of these fails you changed a wire layout: bump PROTOCOL_VERSION and the
// `::vN` type names, then update the numbers here, in tests/layout.rs and in docs/ipc.md.
const _: () = {
    use core::mem::{align_of, size_of};
    assert!(size_of::<Percentiles>() == 32);
    assert!(size_of::<LoopTiming>() == 104);
    assert!(size_of::<JointState>() == 144);
    assert!(size_of::<StateSample>() == 1072);
    assert!(size_of::<PatientEnvelope>() == 32);
    assert!(size_of::<ExerciseSpec>() == 104);
    assert!(size_of::<ExerciseProgress>() == 48);
    assert!(size_of::<Event>() == 152);
    assert!(size_of::<GainSetting>() == 16);
    assert!(size_of::<Command>() == 312);
    assert!(size_of::<CommandReply>() == 112);
    assert!(size_of::<LawGain>() == 16);
    assert!(size_of::<JointGains>() == 336);
    assert!(size_of::<SupervisorHeartbeat>() == 32);
    assert!(size_of::<LoggerStatus>() == 136);
    assert!(align_of::<StateSample>() == 8);
    assert!(align_of::<Event>() == 8);
    assert!(align_of::<Command>() == 8);
    assert!(align_of::<CommandReply>() == 8);
    assert!(align_of::<JointGains>() == 8);
    assert!(align_of::<SupervisorHeartbeat>() == 8);
    assert!(align_of::<LoggerStatus>() == 8);
};
