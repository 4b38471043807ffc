//! The 1 kHz state stream.

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{Controller, DaemonMode, JointMode, SupervisorStatus, UnknownValue};
use crate::exercise::ExerciseProgress;
use crate::{MAX_JOINTS, PROTOCOL_VERSION};

/// Four order statistics of a latency distribution, in nanoseconds.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("exo::Percentiles::v7")]
pub struct Percentiles {
    /// Median, ns.
    pub p50: u64,
    /// 99th percentile, ns.
    pub p99: u64,
    /// 99.9th percentile, ns.
    pub p999: u64,
    /// Maximum seen, ns.
    pub max: u64,
}

/// Timing health of the control loop, cumulative since the daemon started.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("exo::LoopTiming::v7")]
pub struct LoopTiming {
    /// Control cycles executed.
    pub cycles: u64,
    /// Cycles whose work did not finish before the next deadline.
    pub overruns: u64,
    /// Length of the current run of consecutive overruns (0 when the last cycle was on time).
    pub consecutive_overruns: u64,
    /// Wake-up latency: actual wake time minus the scheduled deadline, ns.
    pub wake_latency_ns: Percentiles,
    /// Compute time of one cycle (wake to work done), ns.
    pub compute_ns: Percentiles,
    /// Heap allocations observed inside the loop (should stay 0).
    pub allocations_in_loop: u64,
    /// Minor page faults observed inside the loop (should stay 0 after warm-up).
    pub minor_faults_in_loop: u64,
}

impl LoopTiming {
    /// All counters zero.
    pub const ZERO: LoopTiming = LoopTiming {
        cycles: 0,
        overruns: 0,
        consecutive_overruns: 0,
        wake_latency_ns: Percentiles { p50: 0, p99: 0, p999: 0, max: 0 },
        compute_ns: Percentiles { p50: 0, p99: 0, p999: 0, max: 0 },
        allocations_in_loop: 0,
        minor_faults_in_loop: 0,
    };
}

/// Bit in [`JointState::flags`]: the torque command was limited this cycle.
pub const JOINT_FLAG_SATURATED: u8 = 1 << 0;
/// Bit in [`JointState::flags`]: the raw control law produced a non-finite value this cycle
/// (the torque was replaced by zero and the controller restarted).
pub const JOINT_FLAG_NON_FINITE: u8 = 1 << 1;
/// Bit in [`JointState::flags`]: the reading this cycle's law stepped on was held, not measured
/// in this cycle (on CAN: the drive's or the encoder's TPDO missed the cycle's receive deadline).
pub const JOINT_FLAG_HELD: u8 = 1 << 2;
/// Bit in [`JointState::flags`]: the identification experiment's excitation drove the joint's
/// torque this cycle ([`crate::CommandKind::StartIdentification`]; `exod identify` fits these
/// cycles).
pub const JOINT_FLAG_EXCITED: u8 = 1 << 3;

/// State of one joint in one cycle. All `f64` are SI (rad, rad/s, N·m, ...); terms a controller
/// does not have are 0.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::JointState::v7")]
pub struct JointState {
    /// Measured joint angle q (= x1), rad.
    pub q: f64,
    /// Measured motor angle θ referred to the joint, rad.
    pub theta: f64,
    /// Estimate x̂2 of q̇, rad/s.
    pub x2_hat: f64,
    /// Estimate x̂4 of θ̇ − q̇, rad/s.
    pub x4_hat: f64,
    /// Estimate ẑ0 of the unmatched disturbance d1, rad/s².
    pub z0_hat: f64,
    /// Estimate ẑ1 of ḋ1, rad/s³.
    pub z1_hat: f64,
    /// Estimate η̂0 of the matched disturbance d2, rad/s².
    pub eta0_hat: f64,
    /// Reference q_r and its first four derivatives: `[q_r, q̇_r, q̈_r, q_r⁽³⁾, q_r⁽⁴⁾]`
    /// (rad, rad/s, rad/s², rad/s³, rad/s⁴).
    pub q_r: [f64; 5],
    /// Tracking error e1 = q_r − q, rad.
    pub e1: f64,
    /// Sliding variable s.
    pub s: f64,
    /// Super-twisting output u_m.
    pub u_m: f64,
    /// Super-twisting integral state z_m.
    pub z_m: f64,
    /// Torque command sent to the motor (after limits), N·m referred to the joint.
    pub torque_command: f64,
    /// Raw [`Controller`]; read with [`JointState::controller`].
    pub controller: u8,
    /// Raw [`JointMode`]; read with [`JointState::mode`].
    pub mode: u8,
    /// 1 while a reference trajectory is running, else 0.
    pub trajectory_active: u8,
    /// Bit set of `JOINT_FLAG_*` values.
    pub flags: u8,
    /// The torque the drive reported for the law's input this cycle, as the drive gave it: an
    /// integer on its torque grid (‰ of the rated torque on CAN; steps of the simulated
    /// drive's `torque_quantum_nm`). With the config it rebuilds the reported torque bit for
    /// bit, which `exod replay` feeds the law (docs/replay.md). Zero in logs of protocol 6
    /// writers before replay (these bytes were reserved).
    pub torque_steps: i32,
}

impl JointState {
    /// All fields zero: disabled, PD, no trajectory.
    pub const ZERO: JointState = JointState {
        q: 0.0,
        theta: 0.0,
        x2_hat: 0.0,
        x4_hat: 0.0,
        z0_hat: 0.0,
        z1_hat: 0.0,
        eta0_hat: 0.0,
        q_r: [0.0; 5],
        e1: 0.0,
        s: 0.0,
        u_m: 0.0,
        z_m: 0.0,
        torque_command: 0.0,
        controller: 0,
        mode: 0,
        trajectory_active: 0,
        flags: 0,
        torque_steps: 0,
    };

    /// The joint's controller.
    pub const fn controller(&self) -> Result<Controller, UnknownValue> {
        Controller::from_raw(self.controller)
    }

    /// Stores the joint's controller.
    pub fn set_controller(&mut self, controller: Controller) {
        self.controller = controller.to_raw();
    }

    /// The joint's mode.
    pub const fn mode(&self) -> Result<JointMode, UnknownValue> {
        JointMode::from_raw(self.mode)
    }

    /// Stores the joint's mode.
    pub fn set_mode(&mut self, mode: JointMode) {
        self.mode = mode.to_raw();
    }

    /// Whether a reference trajectory is running (any non-zero byte counts as true).
    pub const fn is_trajectory_active(&self) -> bool {
        self.trajectory_active != 0
    }

    /// Stores whether a reference trajectory is running.
    pub fn set_trajectory_active(&mut self, active: bool) {
        self.trajectory_active = u8::from(active);
    }

    /// Whether the torque was limited this cycle.
    pub const fn is_saturated(&self) -> bool {
        self.flags & JOINT_FLAG_SATURATED != 0
    }

    /// Whether the control law produced a non-finite value this cycle.
    pub const fn is_non_finite(&self) -> bool {
        self.flags & JOINT_FLAG_NON_FINITE != 0
    }

    /// Whether the identification experiment drove the torque this cycle.
    pub const fn is_excited(&self) -> bool {
        self.flags & JOINT_FLAG_EXCITED != 0
    }

    /// Whether the reading this cycle's law stepped on was held from an earlier cycle.
    pub const fn is_held(&self) -> bool {
        self.flags & JOINT_FLAG_HELD != 0
    }
}

impl Default for JointState {
    fn default() -> Self {
        Self::ZERO
    }
}

/// What exod publishes on `exo/state` once per 1 ms control cycle.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::StateSample::v7")]
pub struct StateSample {
    /// [`PROTOCOL_VERSION`] of the publisher.
    pub protocol_version: u32,
    /// Number of meaningful entries in `joints` (≤ [`MAX_JOINTS`]).
    pub joint_count: u8,
    /// Raw [`DaemonMode`]; read with [`StateSample::mode`].
    pub mode: u8,
    /// 1 if the daemon runs WITHOUT real-time privileges (no SCHED_FIFO / mlockall), so its
    /// timing is best effort; 0 on a properly configured real-time host.
    pub no_rt: u8,
    /// Raw [`SupervisorStatus`]: what exod knows of the supervisor's heartbeat when it
    /// published this sample; read with [`StateSample::supervisor`].
    pub supervisor: u8,
    /// Publication counter, +1 per published sample; a gap means the subscriber lost samples.
    pub sequence: u64,
    /// The publishing exod's session id: random per start, written into its prefix lock
    /// (`Domain::holder`). A sample whose session is not the lock holder's is not from the one
    /// exod of this prefix (readers reject or flag it). 0: not stamped.
    pub session: u64,
    /// CLOCK_MONOTONIC time of the cycle's scheduled start (its deadline, a whole number of
    /// periods after the loop's start), ns: not when the thread happened to wake, so the
    /// difference of two samples is the number of periods between them times the period.
    pub monotonic_ns: u64,
    /// Control cycle index this sample belongs to.
    pub cycle: u64,
    /// Bit set of latched faults (0 = healthy): bit i is [`crate::Fault`] i.
    pub fault_bits: u64,
    /// Loop timing statistics.
    pub timing: LoopTiming,
    /// Per-joint state; entries at and after `joint_count` are zero.
    pub joints: [JointState; MAX_JOINTS],
    /// Age of the newest supervisor heartbeat when this sample was published: exod's
    /// CLOCK_MONOTONIC minus the heartbeat's `monotonic_ns`, ns (0 while
    /// [`SupervisorStatus::Absent`]).
    pub supervisor_age_ns: u64,
    /// The exercise's progress and the patient envelope in force (zero: none).
    pub exercise: ExerciseProgress,
}

impl StateSample {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::StateSample::v7";

    /// A zeroed sample with the current [`PROTOCOL_VERSION`], mode `Disabled`, no joints.
    pub const fn new() -> Self {
        StateSample {
            protocol_version: PROTOCOL_VERSION,
            joint_count: 0,
            mode: 0,
            no_rt: 0,
            supervisor: 0,
            sequence: 0,
            session: 0,
            monotonic_ns: 0,
            cycle: 0,
            fault_bits: 0,
            timing: LoopTiming::ZERO,
            joints: [JointState::ZERO; MAX_JOINTS],
            supervisor_age_ns: 0,
            exercise: ExerciseProgress::NONE,
        }
    }

    /// Whether the sample was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// The daemon mode.
    pub const fn mode(&self) -> Result<DaemonMode, UnknownValue> {
        DaemonMode::from_raw(self.mode)
    }

    /// Stores the daemon mode.
    pub fn set_mode(&mut self, mode: DaemonMode) {
        self.mode = mode.to_raw();
    }

    /// What exod knew of the supervisor.
    pub const fn supervisor(&self) -> Result<SupervisorStatus, UnknownValue> {
        SupervisorStatus::from_raw(self.supervisor)
    }

    /// Stores what exod knows of the supervisor.
    pub fn set_supervisor(&mut self, status: SupervisorStatus) {
        self.supervisor = status.to_raw();
    }

    /// Whether the daemon runs without real-time privileges.
    pub const fn is_no_rt(&self) -> bool {
        self.no_rt != 0
    }

    /// Stores whether the daemon runs without real-time privileges.
    pub fn set_no_rt(&mut self, no_rt: bool) {
        self.no_rt = u8::from(no_rt);
    }

    /// The meaningful joints: the first `joint_count` entries, clamped to [`MAX_JOINTS`] so that
    /// a corrupt count cannot cause a panic.
    pub fn joints(&self) -> &[JointState] {
        let n = usize::from(self.joint_count).min(MAX_JOINTS);
        &self.joints[..n]
    }

    /// Mutable view of the meaningful joints (see [`StateSample::joints`]).
    pub fn joints_mut(&mut self) -> &mut [JointState] {
        let n = usize::from(self.joint_count).min(MAX_JOINTS);
        &mut self.joints[..n]
    }

    /// Whether fault bit `bit` (0..64) is set; out-of-range bits read as not set.
    pub const fn has_fault(&self, bit: u32) -> bool {
        bit < 64 && self.fault_bits & (1u64 << bit) != 0
    }
}

impl Default for StateSample {
    fn default() -> Self {
        Self::new()
    }
}
