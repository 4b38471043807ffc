//! One control cycle, independent of threads and clocks: read the rig, step every joint's law,
//! limit, write the rig, fill the state sample; and the commands applied at cycle boundaries.
//! Everything here runs on the real-time thread: no allocation after construction, no locks,
//! no formatting, no syscalls but the rig's.

use crate::config::{Config, JointConfig};
use exo_control::controller::{AnyController, JointController, Measurement, Output};
use exo_control::excitation::{Excitation, ExcitationOutput};
use exo_control::exercise::{Exercise, Phase, Plan};
use exo_control::{ControllerKind, RefSample, Reference};
use exo_drivers::{JointReading, Rig, RigFault};
use exo_ipc_types::{
    self as ipc, DaemonMode, Event, EventKind, ExercisePhase, ExerciseState, Fault, JointMode, JointState, ReasonCode,
    StateSample,
};

pub use crate::safety::fault;
use crate::safety::{cause_present, reaction, slew, Envelope, Limits, Monitor, Reaction, CUT_WHILE_STOPPING};

/// A command as the real-time thread takes it: already validated and, for gains and laws,
/// already built off the real-time thread, so applying it is a copy.
#[derive(Clone, Copy, Debug)]
// Not boxed: the control thread would free the box, and it must not touch the allocator.
#[allow(clippy::large_enum_variant)]
pub enum RtCommand {
    /// Enable the drives and hold the current position.
    Enable,
    /// Zero torque and disable now.
    Disable,
    /// Replace joint `joint`'s law (a controller switch or new gains), bumplessly.
    SetLaw {
        /// Joint index.
        joint: u8,
        /// The new law, freshly built.
        law: AnyController,
        /// The gains set, each with its old and new value, for the audit trail (one event
        /// each); empty for a controller switch.
        gains: GainChanges,
    },
    /// Start the reference trajectory from where each joint is.
    StartTrajectory,
    /// Stop the trajectory and hold where the reference is.
    StopTrajectory,
    /// Clear latched faults.
    ResetFault,
    /// Controlled stop: ramp torque to zero, then disable (also out of a hold or transparency).
    Stop,
    /// Protective stop (the supervisor asked): latch a fault, reaction per docs/safety.md.
    ProtectiveStop,
    /// The supervisor's heartbeat stopped being fresh while the drive was driven.
    SupervisorLost,
    /// The previous exod ended uncleanly: latch [`fault::UNCLEAN_RESTART`].
    UncleanRestart,
    /// Run the identification experiment (docs/identify.md) on joint `joint`, enabled and
    /// holding: its low-gain hold at the current angle plus the excitation, built and bounded
    /// off the real-time thread. It ends when done, or at once when anything but the laws
    /// takes over the torque (a fault's reaction, a stop, disable).
    StartIdentification {
        /// Joint index.
        joint: u8,
        /// The experiment, not started.
        excitation: Excitation,
    },
    /// Start an exercise on `joint` (validated against the envelope and the rig's limits off
    /// the real-time thread; the position and torque now are checked here).
    StartExercise(ExerciseRequest),
    /// Pause the running exercise (its speed ramps to rest; the law holds there).
    PauseExercise,
    /// Resume the paused exercise from where it rests.
    ResumeExercise,
    /// End the exercise: its speed ramps to rest, the law holds there, the envelope stays.
    StopExercise,
}

/// What a start-exercise command carries to the real-time thread, built by the desk.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExerciseRequest {
    /// Joint index.
    pub joint: u8,
    /// The trajectory's parameters (SI).
    pub plan: Plan,
    /// The patient envelope in SI.
    pub envelope: Envelope,
    /// The joint's limits with the envelope on top (the stricter of each).
    pub limits: Limits,
    /// The command's exercise as sent (the state sample reports it).
    pub wire: ipc::ExerciseSpec,
}

/// One gain a command set: the raw [`ipc::GainId`], the value before and the value after (SI).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GainChange {
    /// Raw [`ipc::GainId`].
    pub id: u16,
    /// The value before.
    pub old: f64,
    /// The value after.
    pub new: f64,
}

/// The gains of one set-gains command, in command order: a fixed array, so that a request stays
/// `Copy` and the control thread never touches the allocator for it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GainChanges {
    len: u8,
    changes: [GainChange; ipc::MAX_GAINS_PER_COMMAND],
}

impl GainChanges {
    /// Adds one change; `Err` (and nothing stored) if [`ipc::MAX_GAINS_PER_COMMAND`] are there.
    pub fn push(&mut self, change: GainChange) -> Result<(), GainChange> {
        let slot = self.changes.get_mut(self.len as usize).ok_or(change)?;
        *slot = change;
        self.len += 1;
        Ok(())
    }

    /// The changes, in command order.
    pub fn as_slice(&self) -> &[GainChange] {
        &self.changes[..self.len as usize]
    }
}

/// A request on its way to the real-time thread.
#[derive(Clone, Copy, Debug)]
pub struct RtRequest {
    /// The client's request id, echoed in the reply.
    pub id: u64,
    /// What to do.
    pub command: RtCommand,
    /// Who asked (for events): the sender's own label.
    pub origin: [u8; ipc::ORIGIN_LEN],
    /// Who asked, as the kernel identified the sender, and the role it was accepted under.
    pub sender: Sender,
}

/// The kernel-identified sender of a command, recorded in the events it causes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sender {
    /// Its uid (`SO_PEERCRED`).
    pub uid: u32,
    /// The role the command was accepted under.
    pub role: ipc::Role,
}

impl Sender {
    /// exod itself (start-up, faults, shutdown): the bus thread writes exod's own uid into the
    /// events.
    pub const EXOD: Sender = Sender { uid: 0, role: ipc::Role::Exod };
}

/// The real-time thread's answer.
#[derive(Clone, Copy, Debug)]
pub struct RtReply {
    /// The request id.
    pub id: u64,
    /// Ok or why not.
    pub reason: ReasonCode,
    /// A short reason for people.
    pub text: &'static str,
    /// The cycle that applied it: the first [`StateSample::cycle`] whose sample shows it.
    pub cycle: u64,
}

/// Time constant of the torque average a ramp starts from, s. A chattering law (SMC, at the
/// torque limit) or a limit-cycling one (PD) has no meaningful instantaneous torque: a ramp from
/// one of its peaks holds that peak for seconds, winds the spring and swings the shank past its
/// range. Over 20 ms SMC's chatter still averages ±1.5 N·m off the holding torque (the shank
/// swung to -15°); over 100 ms it is within the gravity torque's own change at the reference's
/// speed, and every law's stop from anywhere on the trajectory lowers the knee
/// (daemon/tests/control_loop.rs::a_controlled_stop_lowers_the_knee_under_every_law).
pub const RAMP_START_SMOOTHING_S: f64 = 0.1;

/// One joint's runtime state.
#[derive(Clone, Copy, Debug)]
struct Joint {
    controller: JointController,
    /// The trajectory `StartTrajectory` starts, and whether it is shifted to start where the
    /// joint is (the daemon's default: no step in the reference).
    template: Reference,
    anchored: bool,
    trajectory: Reference,
    trajectory_start: f64,
    trajectory_active: bool,
    hold: f64,
    last: Output,
    torque: f64,
    /// The written torque low-passed over [`RAMP_START_SMOOTHING_S`]: where a ramp starts.
    smoothed_torque: f64,
    /// The stop-category-2 hold law (the cascade PD of the joint's configuration file, built
    /// at start and never retuned over IPC), ready to be switched to without allocating.
    hold_law: AnyController,
    /// While the hold law is in charge: the law it replaced, back in charge at reset-fault.
    resume: Option<AnyController>,
    /// Enabled, not yet taken over: the next cycle's reading sets the hold angle, anchors a
    /// trajectory started meanwhile and starts the law from it.
    take_over: bool,
    /// The identification experiment driving the joint instead of its law (the law steps on
    /// in the background and takes over bumplessly when the experiment ends).
    experiment: Option<Excitation>,
    /// The experiment's output this cycle.
    excited: ExcitationOutput,
}

/// The exercise of this session (one at a time), and whether its reference drives its joint.
#[derive(Clone, Copy, Debug)]
struct ExerciseRun {
    joint: usize,
    exercise: Exercise,
    state: ExerciseState,
    /// Its reference is the joint's (from the start until another reference takes over).
    drives: bool,
    repetitions_done: u32,
    phase: ExercisePhase,
    wire: ipc::ExerciseSpec,
}

/// What produces the torque this cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Drive {
    /// Zero torque, the drive disabled.
    Off,
    /// Each joint's law (mode enabled).
    Law,
    /// Stop category 1: the torque ramps from `ramp_from` to zero; `done` of the ramp's cycles
    /// have been written.
    Ramp { done: u32 },
    /// Stop category 2: the hold law at the angle of the detecting cycle, drive enabled.
    Hold,
    /// Friction compensation only, drive enabled.
    Transparent,
}

impl Drive {
    /// The reaction in progress, as strong as a new one must be to override it (`None`: the
    /// law runs, any reaction overrides; `Off`: nothing is driven, nothing is stronger).
    fn reaction(self) -> Option<Reaction> {
        match self {
            Drive::Law => None,
            Drive::Hold => Some(Reaction::Hold),
            Drive::Transparent => Some(Reaction::Transparent),
            Drive::Ramp { .. } => Some(Reaction::Ramp),
            Drive::Off => Some(Reaction::Cut),
        }
    }
}

/// The control loop's state: the rig, the joints, the mode and the latched faults.
pub struct ControlLoop<R: Rig> {
    rig: R,
    period: f64,
    /// Cycles of a torque ramp (`loop.stop_ramp_s` / period, at least 1).
    ramp_cycles: u32,
    /// Per-cycle factor of the torque's low-pass (time constant [`RAMP_START_SMOOTHING_S`]).
    smoothing: f64,
    torque_limits: Vec<f64>,
    joints: Vec<Joint>,
    readings: Vec<JointReading>,
    torques: Vec<f64>,
    mode: DaemonMode,
    drive: Drive,
    /// The torques a ramp starts from.
    ramp_from: Vec<f64>,
    /// The rig's limits of each joint (`[joint.limits]`).
    limits: Vec<Limits>,
    /// The limits checked: the rig's, with the patient's envelope on top while one is enforced.
    active_limits: Vec<Limits>,
    /// The envelope enforced (from an exercise's start until the drive is off): its joint and
    /// the envelope as sent.
    envelope: Option<(usize, ipc::PatientEnvelope)>,
    exercise: Option<ExerciseRun>,
    monitors: Vec<Monitor>,
    fault_bits: u64,
    cycle: u64,
    event_sequence: u64,
    /// Whose command is being applied (events record it), [`Sender::EXOD`] otherwise.
    sender: Sender,
    now_ns: u64,
    squared_error_sum: f64,
    error_samples: u64,
}

/// Where events go (the real-time thread pushes them into a ring; tests collect them).
pub trait EventSink {
    /// Take one event; returns false if it had to be dropped.
    fn emit(&mut self, e: Event) -> bool;
}

impl<R: Rig> ControlLoop<R> {
    /// A loop for `rig` with the joints of `config`. Allocates everything it will need.
    pub fn new(rig: R, config: &Config) -> Self {
        let dt = config.control_loop.control_dt();
        let n = config.joints.len();
        let joints = config.joints.iter().map(|j| Joint::new(j, dt)).collect();
        Self {
            rig,
            period: dt,
            ramp_cycles: ((config.control_loop.stop_ramp_s / dt).round() as u32).max(1),
            smoothing: (-dt / RAMP_START_SMOOTHING_S).exp(),
            torque_limits: config.joints.iter().map(|j| j.torque_limit_nm).collect(),
            joints,
            readings: vec![JointReading::default(); n],
            torques: vec![0.0; n],
            mode: DaemonMode::Disabled,
            drive: Drive::Off,
            ramp_from: vec![0.0; n],
            limits: config.joints.iter().map(|j| Limits::from_config(&j.limits, j.model.stiffness)).collect(),
            active_limits: config.joints.iter().map(|j| Limits::from_config(&j.limits, j.model.stiffness)).collect(),
            envelope: None,
            exercise: None,
            monitors: vec![Monitor::default(); n],
            fault_bits: 0,
            cycle: 0,
            event_sequence: 0,
            sender: Sender::EXOD,
            now_ns: 0,
            squared_error_sum: 0.0,
            error_samples: 0,
        }
    }

    /// The rig.
    pub fn rig(&self) -> &R {
        &self.rig
    }

    /// The rig, mutable (tests inject faults through it).
    pub fn rig_mut(&mut self) -> &mut R {
        &mut self.rig
    }

    /// The daemon's mode.
    pub fn mode(&self) -> DaemonMode {
        self.mode
    }

    /// The cycles run so far (the last one's number).
    pub fn cycles(&self) -> u64 {
        self.cycle
    }

    /// Latched faults.
    pub fn fault_bits(&self) -> u64 {
        self.fault_bits
    }

    /// The reaction driving the torque now: `None` while the laws run or nothing is driven,
    /// else the hold, transparency or ramp in progress.
    pub fn reaction_in_progress(&self) -> Option<Reaction> {
        match self.drive {
            Drive::Off | Drive::Law => None,
            d => d.reaction(),
        }
    }

    /// RMS tracking error over every enabled cycle so far, degrees.
    pub fn rms_error_deg(&self) -> f64 {
        if self.error_samples == 0 {
            0.0
        } else {
            (self.squared_error_sum / self.error_samples as f64).sqrt().to_degrees()
        }
    }

    /// The torques last written, N·m.
    pub fn torques(&self) -> &[f64] {
        &self.torques
    }

    /// Joint `i`'s law output of the last cycle (before the loop's slew limit and stop ramps).
    pub fn law_output(&self, i: usize) -> Option<&Output> {
        self.joints.get(i).map(|j| &j.last)
    }

    /// Joint `i`'s controller (the active law and the background observers).
    pub fn controller(&self, i: usize) -> Option<&JointController> {
        self.joints.get(i).map(|j| &j.controller)
    }

    /// The trajectory the next `StartTrajectory` starts on joint `i`: `anchored`, it is shifted
    /// to start where the joint is (no step in the reference); not, it starts as given (an
    /// experiment that starts off the reference). Setup only, before the trajectory runs.
    pub fn set_trajectory(&mut self, i: usize, reference: Reference, anchored: bool) {
        if let Some(j) = self.joints.get_mut(i) {
            j.template = reference;
            j.anchored = anchored;
        }
    }

    fn time(&self) -> f64 {
        self.cycle as f64 * self.period
    }

    #[allow(clippy::too_many_arguments)]
    fn event(
        &mut self,
        sink: &mut impl EventSink,
        kind: EventKind,
        joint: u8,
        code: u32,
        (old, new): (f64, f64),
        origin: &[u8; ipc::ORIGIN_LEN],
        reason: &str,
    ) {
        self.event_sequence += 1;
        let mut e = Event::new(kind);
        e.sequence = self.event_sequence;
        e.monotonic_ns = self.now_ns;
        e.joint = joint;
        e.code = code;
        e.old_value = old;
        e.new_value = new;
        e.origin = *origin;
        e.role = self.sender.role.to_raw();
        e.sender_uid = self.sender.uid;
        e.set_reason(reason);
        let _ = sink.emit(e);
    }

    fn set_mode(&mut self, sink: &mut impl EventSink, mode: DaemonMode, origin: &[u8; ipc::ORIGIN_LEN]) {
        if mode != self.mode {
            let old = self.mode;
            self.mode = mode;
            self.event(
                sink,
                EventKind::ModeChanged,
                ipc::NO_JOINT,
                0,
                (old.to_raw() as f64, mode.to_raw() as f64),
                origin,
                "",
            );
        }
    }

    /// Latch fault `bit` and react as the fault table says (exo_ipc_types::Fault::reaction):
    /// cut (zero torque and disable now), ramp, hold or transparent. A stronger reaction
    /// overrides a weaker one in progress, never the reverse.
    pub fn raise_fault(&mut self, sink: &mut impl EventSink, bit: u32, origin: &[u8; ipc::ORIGIN_LEN]) {
        self.react(sink, bit, reaction(bit), origin);
    }

    /// Latch `bit` with the reaction `wanted` (the table's, or a cut where a breach escalates).
    fn react(&mut self, sink: &mut impl EventSink, bit: u32, wanted: Reaction, origin: &[u8; ipc::ORIGIN_LEN]) {
        let mask = 1u64 << bit;
        if self.fault_bits & mask == 0 {
            self.fault_bits |= mask;
            let meaning = Fault::from_bit(bit).map_or("unknown fault", Fault::meaning);
            self.event(sink, EventKind::FaultRaised, ipc::NO_JOINT, bit, (0.0, 1.0), origin, meaning);
        }
        self.abort_exercise(sink, origin);
        if self.drive.reaction().is_none_or(|current| wanted > current) {
            let enabled = self.rig.is_enabled();
            match wanted {
                Reaction::Cut => self.cut(),
                // Nothing to ramp, hold or make transparent (a CAN drive still on its way to
                // Operation enabled): make sure it does not get there.
                _ if !enabled => {
                    self.drive = Drive::Off;
                    let _ = self.rig.set_enabled(false);
                }
                Reaction::Ramp => self.start_ramp(),
                Reaction::Hold => self.start_hold(),
                Reaction::Transparent => self.drive = Drive::Transparent,
            }
        }
        self.set_mode(sink, DaemonMode::Fault, origin);
    }

    /// Stop category 0: zero torque to the rig now and disable.
    fn cut(&mut self) {
        self.drive = Drive::Off;
        self.torques.fill(0.0);
        self.joints.iter_mut().for_each(|j| (j.torque, j.smoothed_torque) = (0.0, 0.0));
        let _ = self.rig.write(&self.torques);
        let _ = self.rig.set_enabled(false);
    }

    /// Stop category 1: ramp from the torque the drive has been applying (its average over
    /// [`RAMP_START_SMOOTHING_S`]).
    fn start_ramp(&mut self) {
        for (from, j) in self.ramp_from.iter_mut().zip(&self.joints) {
            *from = j.smoothed_torque;
        }
        self.drive = Drive::Ramp { done: 0 };
    }

    /// Stop category 2: every joint holds the angle it is at with its hold law, taking over
    /// bumplessly from the torque its law was giving.
    fn start_hold(&mut self) {
        if let Some(x) = &mut self.exercise {
            x.drives = false;
        }
        for i in 0..self.joints.len() {
            let m = self.measurement(i);
            let j = &mut self.joints[i];
            j.trajectory_active = false;
            j.hold = m.q;
            let r = RefSample { d: [m.q, 0.0, 0.0, 0.0, 0.0] };
            let m = Measurement { torque_applied: j.torque, ..m };
            if j.resume.is_none() {
                j.resume = Some(*j.controller.law());
            }
            j.controller.hold_with(j.hold_law, &m, &r);
        }
        self.drive = Drive::Hold;
    }

    /// The hold laws hand back to the laws they replaced (the drive is not driven by them until
    /// the next enable resets them).
    fn end_holds(&mut self) {
        for i in 0..self.joints.len() {
            let m = self.measurement(i);
            let r = self.reference(i);
            let j = &mut self.joints[i];
            if let Some(law) = j.resume.take() {
                j.controller.switch_to(law, &m, &r);
            }
        }
    }

    /// Joint `i`'s experiment ends where it is (if one runs): its law restarts from this
    /// cycle's reading and the torque the drive applies, holding the angle the experiment
    /// began at. `resume`: the law takes over bumplessly (the experiment is done); otherwise
    /// whatever took over the torque (a reaction, a stop) has already switched what it needs.
    fn end_experiment(&mut self, i: usize, resume: bool) {
        if self.joints[i].experiment.is_none() {
            return;
        }
        let m = Measurement { torque_applied: self.joints[i].torque, ..self.measurement(i) };
        let r = self.reference(i);
        let j = &mut self.joints[i];
        j.experiment = None;
        j.excited = ExcitationOutput::default();
        let law = *j.controller.law();
        j.controller.reset(&m, &r);
        if resume {
            j.controller.switch_to(law, &m, &r);
        }
    }

    /// Every experiment ends unless the laws still drive the torque (an experiment only runs
    /// on top of them: a reaction, a stop or disable ends it in the cycle it takes over).
    fn end_experiments_unless_driven(&mut self) {
        if self.drive != Drive::Law {
            for i in 0..self.joints.len() {
                self.end_experiment(i, false);
            }
        }
    }

    /// Whether an identification experiment runs on any joint.
    pub fn identifying(&self) -> bool {
        self.joints.iter().any(|j| j.experiment.is_some())
    }

    fn rig_fault(&mut self, sink: &mut impl EventSink, f: RigFault) {
        let bit = match f {
            RigFault::SensorTimeout { .. } => fault::SENSOR_TIMEOUT,
            RigFault::DriveFault { .. } => fault::DRIVE,
            RigFault::HeartbeatTimeout { .. } => fault::HEARTBEAT,
            RigFault::BusError { .. } | RigFault::BusConflict { .. } => fault::BUS,
            RigFault::SendFailed { .. } | RigFault::ReceiveFailed { .. } => fault::IO,
        };
        self.raise_fault(sink, bit, &origin_bytes("rig"));
    }

    fn measurement(&self, i: usize) -> Measurement {
        let r = &self.readings[i];
        Measurement { q: r.q, theta: r.theta, torque_applied: r.torque_actual }
    }

    fn reference(&self, i: usize) -> RefSample {
        let j = &self.joints[i];
        if let Some(x) = self.exercise.filter(|x| x.drives && x.joint == i) {
            x.exercise.sample(self.time())
        } else if j.trajectory_active {
            j.trajectory.sample(self.time() - j.trajectory_start)
        } else {
            RefSample { d: [j.hold, 0.0, 0.0, 0.0, 0.0] }
        }
    }

    /// Apply one request at the cycle boundary; the events it causes record its sender.
    /// Every request is recorded as applied after the cycle it follows (docs/replay.md).
    pub fn apply(&mut self, req: &RtRequest, sink: &mut impl EventSink) -> RtReply {
        self.sender = req.sender;
        let reply = self.apply_request(req, sink);
        self.end_experiments_unless_driven();
        let (code, joint) = applied_code(&req.command);
        let values = (self.cycle as f64, f64::from(reply.reason.to_raw()));
        self.event(sink, EventKind::CommandApplied, joint, code, values, &req.origin, "");
        self.sender = Sender::EXOD;
        reply
    }

    fn apply_request(&mut self, req: &RtRequest, sink: &mut impl EventSink) -> RtReply {
        // Requests are applied at the cycle boundary, before the next cycle counts itself.
        let cycle = self.cycle + 1;
        let ok = |text| RtReply { id: req.id, reason: ReasonCode::Ok, text, cycle };
        let no = |reason, text| RtReply { id: req.id, reason, text, cycle };
        let faulted = self.mode == DaemonMode::Fault;
        match req.command {
            RtCommand::Enable => {
                if faulted {
                    return no(ReasonCode::FaultActive, "a fault is latched: reset-fault first");
                }
                if self.mode == DaemonMode::Enabled {
                    return ok("already enabled");
                }
                if self.mode == DaemonMode::Stopping {
                    return no(ReasonCode::WrongMode, "a controlled stop is ramping down: wait for it");
                }
                if self.rig.set_enabled(true).is_err() {
                    return no(ReasonCode::Busy, "the rig refused to enable");
                }
                // The laws start from the next cycle's reading (take_over in `cycle`), not from
                // this one: before the first cycle there is none (auto_start enables then), and
                // a law started from zeros while the knee hangs at an angle sees a step of that
                // angle in its first period (its observers peak, its derivative filters spike).
                for j in &mut self.joints {
                    j.trajectory_active = false;
                    j.take_over = true;
                }
                // A new session: no exercise yet (the last one's outcome was in the samples
                // until now), no envelope (it ended with the drive).
                self.exercise = None;
                self.drive = Drive::Law;
                self.set_mode(sink, DaemonMode::Enabled, &req.origin);
                ok("enabled")
            }
            RtCommand::Disable => {
                self.abort_exercise(sink, &req.origin);
                self.cut();
                if !faulted {
                    self.set_mode(sink, DaemonMode::Disabled, &req.origin);
                }
                ok("disabled")
            }
            RtCommand::SetLaw { joint, law, gains } => {
                let i = joint as usize;
                if i >= self.joints.len() {
                    return no(ReasonCode::BadJoint, "no such joint");
                }
                let old = self.joints[i].resume.unwrap_or(*self.joints[i].controller.law()).kind();
                let text = if !gains.as_slice().is_empty() && law.kind() != old {
                    // New gains for a law that is not running: kept for the switch to it (the
                    // background observers take SOSMCC's at once).
                    self.joints[i].controller.store_inactive(&law);
                    not_active_text(law.kind())
                } else if self.joints[i].resume.is_some() {
                    // The hold law stays in charge; the new law takes over when the hold ends.
                    self.joints[i].resume = Some(law);
                    "applied when the stop-category-2 hold ends (reset-fault)"
                } else {
                    let m = self.measurement(i);
                    let r = self.reference(i);
                    let m = Measurement { torque_applied: self.joints[i].torque, ..m };
                    self.joints[i].controller.switch_to(law, &m, &r);
                    "applied"
                };
                if gains.as_slice().is_empty() {
                    let kinds = (wire(old) as f64, wire(law.kind()) as f64);
                    self.event(sink, EventKind::ControllerChanged, joint, 0, kinds, &req.origin, "");
                }
                for g in gains.as_slice() {
                    self.event(sink, EventKind::ParameterChanged, joint, g.id as u32, (g.old, g.new), &req.origin, "");
                }
                ok(text)
            }
            RtCommand::StartTrajectory => {
                if self.mode != DaemonMode::Enabled {
                    return no(ReasonCode::WrongMode, "enable first");
                }
                if self.identifying() {
                    return no(ReasonCode::WrongMode, "an identification experiment is running: wait for it or stop");
                }
                if self.exercise_in_progress() {
                    return no(ReasonCode::ExerciseActive, "an exercise is running or paused: stop-exercise first");
                }
                if self.exercise_moving() {
                    return no(ReasonCode::Busy, "the exercise is still coming to rest: try again");
                }
                self.release_exercise_reference();
                let t = self.time();
                for i in 0..self.joints.len() {
                    let q = self.readings[i].q;
                    let j = &mut self.joints[i];
                    if !j.trajectory_active {
                        // Enabled in the same breath (take_over pending): anchored again at
                        // the first reading of the enabled joint.
                        j.trajectory = if j.anchored { j.template.starting_at(q) } else { j.template };
                        j.trajectory_start = t;
                        j.trajectory_active = true;
                        self.event(sink, EventKind::TrajectoryChanged, i as u8, 0, (0.0, 1.0), &req.origin, "");
                    }
                }
                ok("trajectory started")
            }
            RtCommand::StopTrajectory => {
                // Whatever moves the reference stops: an exercise ends here as stopped.
                self.end_exercise(sink, ExerciseState::Stopped, "stopped", &req.origin);
                self.release_exercise_reference();
                for i in 0..self.joints.len() {
                    let r = self.reference(i);
                    let j = &mut self.joints[i];
                    j.hold = r.d[0];
                    if std::mem::replace(&mut j.trajectory_active, false) {
                        self.event(sink, EventKind::TrajectoryChanged, i as u8, 0, (1.0, 0.0), &req.origin, "holding");
                    }
                }
                ok("holding")
            }
            RtCommand::ResetFault => {
                if !faulted {
                    return ok("no fault latched");
                }
                let cause = (0..self.joints.len())
                    .find_map(|i| cause_present(&self.limits[i], self.readings[i].q, self.readings[i].theta));
                if cause.is_some() {
                    return no(ReasonCode::FaultActive, "the cause is still present (encoders or range of motion)");
                }
                if self.rig.reset_fault().is_err() {
                    return no(ReasonCode::Busy, "the rig could not reset its fault");
                }
                let bits = self.fault_bits;
                self.fault_bits = 0;
                self.end_holds();
                for bit in 0..64 {
                    if bits & (1 << bit) != 0 {
                        let meaning = Fault::from_bit(bit).map_or("unknown fault", Fault::meaning);
                        self.event(sink, EventKind::FaultCleared, ipc::NO_JOINT, bit, (1.0, 0.0), &req.origin, meaning);
                    }
                }
                if matches!(self.drive, Drive::Off) {
                    let _ = self.rig.set_enabled(false);
                    self.set_mode(sink, DaemonMode::Disabled, &req.origin);
                    return ok("faults cleared; the drives stay disabled until enable");
                }
                // A hold, transparency or ramp still drives the knee: dropping it now would drop
                // the leg the hold kept up. It ramps down, then the drives stay disabled.
                if !matches!(self.drive, Drive::Ramp { .. }) {
                    self.start_ramp();
                }
                self.set_mode(sink, DaemonMode::Stopping, &req.origin);
                ok("faults cleared; the torque ramps down, then the drives stay disabled until enable")
            }
            RtCommand::Stop => {
                self.begin_stop(sink, &req.origin);
                ok("stopping")
            }
            RtCommand::ProtectiveStop => {
                self.raise_fault(sink, fault::PROTECTIVE_STOP, &req.origin);
                ok("protective stop: fault latched, the knee held where it is (stop category 2)")
            }
            RtCommand::SupervisorLost => {
                if self.rig.is_enabled() || matches!(self.mode, DaemonMode::Enabled | DaemonMode::Stopping) {
                    self.raise_fault(sink, fault::SUPERVISOR_LOST, &req.origin);
                }
                ok("supervisor lost")
            }
            RtCommand::UncleanRestart => {
                self.raise_fault(sink, fault::UNCLEAN_RESTART, &req.origin);
                ok("latched: the previous run ended uncleanly")
            }
            RtCommand::StartIdentification { joint, mut excitation } => {
                let i = joint as usize;
                if i >= self.joints.len() {
                    return no(ReasonCode::BadJoint, "no such joint");
                }
                if self.mode != DaemonMode::Enabled || self.drive != Drive::Law || self.joints[i].take_over {
                    return no(ReasonCode::WrongMode, "enable first: the experiment starts from a hold");
                }
                if self.joints[i].trajectory_active {
                    return no(
                        ReasonCode::WrongMode,
                        "stop the trajectory first: the experiment holds where the knee is",
                    );
                }
                if self.identifying() {
                    return no(ReasonCode::WrongMode, "an identification experiment is already running");
                }
                if self.exercise_in_progress() || self.exercise_moving() {
                    return no(ReasonCode::ExerciseActive, "an exercise is running or paused: stop-exercise first");
                }
                let m = self.measurement(i);
                let j = &mut self.joints[i];
                // The law's reference (and the following-error limit's) is where the knee is now.
                j.hold = m.q;
                excitation.start(&m, j.smoothed_torque);
                j.experiment = Some(excitation);
                ok("identification started")
            }
            RtCommand::StartExercise(x) => self.start_exercise(&x, sink, &req.origin).map_or_else(
                |(reason, text)| no(reason, text),
                |()| ok("exercise started; the patient envelope is enforced until the drive is disabled"),
            ),
            RtCommand::PauseExercise | RtCommand::ResumeExercise | RtCommand::StopExercise => {
                let t = self.time();
                let (from, to, rate, text): (&[ExerciseState], _, _, _) = match req.command {
                    RtCommand::PauseExercise => (&[ExerciseState::Running], ExerciseState::Paused, 0.0, "paused"),
                    RtCommand::ResumeExercise => (&[ExerciseState::Paused], ExerciseState::Running, 1.0, "resumed"),
                    _ => (&[ExerciseState::Running, ExerciseState::Paused], ExerciseState::Stopped, 0.0, "stopped"),
                };
                let Some(x) = self.exercise.as_mut().filter(|x| from.contains(&x.state)) else {
                    return no(
                        ReasonCode::NoExercise,
                        match to {
                            ExerciseState::Paused => "no exercise running to pause",
                            ExerciseState::Running => "no exercise paused to resume",
                            _ => "no exercise running or paused to stop",
                        },
                    );
                };
                if to == ExerciseState::Running && (self.mode != DaemonMode::Enabled || !x.drives) {
                    return no(ReasonCode::WrongMode, "the exercise no longer drives the knee");
                }
                x.exercise.set_rate(t, rate);
                self.set_exercise_state(sink, to, text, &req.origin);
                ok(text)
            }
        }
    }

    /// Start exercise `x` at the current reference of its joint, after the checks only the
    /// real-time thread can make (mode, what drives the reference, where the knee is now).
    fn start_exercise(
        &mut self,
        x: &ExerciseRequest,
        sink: &mut impl EventSink,
        origin: &[u8; ipc::ORIGIN_LEN],
    ) -> Result<(), (ReasonCode, &'static str)> {
        let i = x.joint as usize;
        if i >= self.joints.len() {
            return Err((ReasonCode::BadJoint, "no such joint"));
        }
        match self.mode {
            DaemonMode::Enabled if self.drive == Drive::Law => {}
            DaemonMode::Fault => return Err((ReasonCode::FaultActive, "a fault is latched: reset-fault, enable")),
            _ => return Err((ReasonCode::WrongMode, "enable first")),
        }
        if self.joints[i].take_over {
            return Err((ReasonCode::Busy, "enabling: the law takes over at the next cycle, try again"));
        }
        if self.exercise_in_progress() {
            return Err((ReasonCode::ExerciseActive, "an exercise is running or paused: stop-exercise first"));
        }
        if self.exercise_moving() {
            return Err((ReasonCode::Busy, "the last exercise is still coming to rest: try again"));
        }
        if self.joints.iter().any(|j| j.trajectory_active) {
            return Err((ReasonCode::WrongMode, "the configured trajectory is running: stop-trajectory first"));
        }
        if self.identifying() {
            return Err((ReasonCode::WrongMode, "an identification experiment is running: wait for it or stop"));
        }
        let r = &self.readings[i];
        let e = &x.envelope;
        if !(r.q >= e.rom.0 && r.q <= e.rom.1) {
            return Err((ReasonCode::OutsideEnvelope, "the knee is outside the envelope's range of motion now"));
        }
        if (self.limits[i].stiffness * (r.theta - r.q)).abs() > e.max_interaction_torque {
            return Err((ReasonCode::OutsideEnvelope, "the interaction torque now is above the envelope's"));
        }
        let start = self.reference(i).d[0];
        self.release_exercise_reference();
        self.exercise = Some(ExerciseRun {
            joint: i,
            exercise: Exercise::start(x.plan, start, self.time()),
            state: ExerciseState::None,
            drives: true,
            repetitions_done: 0,
            phase: ExercisePhase::Approach,
            wire: x.wire,
        });
        self.active_limits[i] = x.limits;
        self.envelope = Some((i, x.wire.envelope));
        self.set_exercise_state(sink, ExerciseState::Running, "started", origin);
        Ok(())
    }

    /// Whether an exercise is running or paused.
    fn exercise_in_progress(&self) -> bool {
        self.exercise.is_some_and(|x| matches!(x.state, ExerciseState::Running | ExerciseState::Paused))
    }

    /// Whether an exercise's reference still drives its joint and is not at rest (a stop's
    /// deceleration).
    fn exercise_moving(&self) -> bool {
        self.exercise.is_some_and(|x| x.drives && !x.exercise.is_still(self.time()))
    }

    /// Another reference takes over from the exercise's: its joint holds where it is.
    fn release_exercise_reference(&mut self) {
        if let Some(x) = self.exercise.filter(|x| x.drives) {
            let q = x.exercise.sample(self.time()).d[0];
            self.joints[x.joint].hold = q;
            if let Some(x) = &mut self.exercise {
                x.drives = false;
            }
        }
    }

    /// The exercise goes to `state`, with its event (`old`/`new`: the raw states, `code`: the
    /// repetitions done).
    fn set_exercise_state(
        &mut self,
        sink: &mut impl EventSink,
        state: ExerciseState,
        reason: &str,
        origin: &[u8; ipc::ORIGIN_LEN],
    ) {
        let Some(x) = &mut self.exercise else { return };
        let (old, joint, done) = (x.state, x.joint as u8, x.repetitions_done);
        x.state = state;
        if !matches!(state, ExerciseState::Running | ExerciseState::Paused) {
            x.phase = ExercisePhase::None;
        }
        let values = (f64::from(old.to_raw()), f64::from(state.to_raw()));
        self.event(sink, EventKind::ExerciseChanged, joint, done, values, origin, reason);
    }

    /// A running or paused exercise ends with `state` (a stop, a fault, a disable: aborted;
    /// stop-trajectory: stopped).
    fn end_exercise(
        &mut self,
        sink: &mut impl EventSink,
        state: ExerciseState,
        reason: &str,
        origin: &[u8; ipc::ORIGIN_LEN],
    ) {
        if self.exercise_in_progress() {
            self.set_exercise_state(sink, state, reason, origin);
        }
    }

    /// A running or paused exercise is aborted (a stop, a fault, a disable) and its joint holds
    /// where its reference was: what drives the knee now is not the exercise.
    fn abort_exercise(&mut self, sink: &mut impl EventSink, origin: &[u8; ipc::ORIGIN_LEN]) {
        if self.exercise_in_progress() {
            self.end_exercise(sink, ExerciseState::Aborted, "aborted", origin);
            self.release_exercise_reference();
        }
    }

    /// Once a cycle: the exercise's repetitions and phase, its completion; the envelope
    /// dropped with the drive (the session ends when nothing drives the knee).
    fn advance_exercise(&mut self, sink: &mut impl EventSink) {
        let t = self.time();
        if let Some(x) = &mut self.exercise {
            if matches!(x.state, ExerciseState::Running | ExerciseState::Paused) {
                let p = x.exercise.progress(t);
                x.repetitions_done = p.repetitions_done;
                x.phase = wire_phase(p.phase);
                if p.phase == Phase::Done && x.state == ExerciseState::Running {
                    self.set_exercise_state(sink, ExerciseState::Completed, "completed", &origin_bytes("exercise"));
                }
            }
        }
        if self.drive == Drive::Off {
            if let Some((i, _)) = self.envelope.take() {
                self.abort_exercise(sink, &origin_bytes("exercise"));
                self.release_exercise_reference();
                self.active_limits[i] = self.limits[i];
            }
        }
    }

    /// Begin a controlled stop (stop category 1): the torque ramps to zero over the configured
    /// time, then the rig is disabled. Out of the laws the mode is `stopping`; out of a hold or
    /// transparency (a fault) it stays `fault`. A ramp or a disabled drive is left as it is.
    pub fn begin_stop(&mut self, sink: &mut impl EventSink, origin: &[u8; ipc::ORIGIN_LEN]) {
        self.abort_exercise(sink, origin);
        match self.drive {
            Drive::Law => {
                self.start_ramp();
                self.set_mode(sink, DaemonMode::Stopping, origin);
            }
            Drive::Hold | Drive::Transparent => self.start_ramp(),
            Drive::Ramp { .. } | Drive::Off => {}
        }
    }

    /// Whether the loop is idle: nothing is driven (the drive is off).
    pub fn is_idle(&self) -> bool {
        self.drive == Drive::Off && matches!(self.mode, DaemonMode::Disabled | DaemonMode::Fault)
    }

    /// One control cycle at `now_ns` (the cycle's scheduled start on CLOCK_MONOTONIC): begin,
    /// read, check every limit that applies to what drives the torque, react, control, limit,
    /// write, and the joints' part of `sample`.
    pub fn cycle(&mut self, now_ns: u64, sink: &mut impl EventSink, sample: &mut StateSample) {
        self.now_ns = now_ns;
        self.cycle += 1;
        if let Err(f) = self.rig.begin_cycle() {
            self.rig_fault(sink, f);
        }
        if let Err(f) = self.rig.read(&mut self.readings) {
            self.rig_fault(sink, f);
        }
        self.take_over();
        // Limits first, on what the encoders show, so that the reaction shapes this cycle's
        // torque. The sensor checks run in every mode; the motion checks wherever the drive can
        // produce torque (following error only where the law tracks a reference), on readings
        // the sensor checks passed (a reading that lies cuts anyway; the speed or deflection it
        // implies is no second fault).
        let dt = self.period;
        let mut breached = 0u64;
        for (i, m) in self.monitors.iter_mut().enumerate() {
            let r = &self.readings[i];
            if let Some(bit) = m.check_sensors(&self.limits[i], r.q, r.theta, r.fresh, dt) {
                breached |= 1 << bit;
            }
            m.track(r.q, dt);
        }
        if self.drive != Drive::Off && breached == 0 {
            for i in 0..self.joints.len() {
                let r = &self.readings[i];
                let reference = (self.drive == Drive::Law).then(|| self.reference(i)).map(|s| (s.d[0], s.d[1]));
                breached |= self.monitors[i].check_motion(&self.active_limits[i], r.q, r.theta, reference);
            }
        }
        self.react_to(sink, breached);
        self.end_experiments_unless_driven();
        let mut non_finite = false;
        for i in 0..self.joints.len() {
            let m = self.measurement(i);
            let r = self.reference(i);
            let out = self.joints[i].controller.step(&m, &r);
            non_finite |= out.non_finite;
            let j = &mut self.joints[i];
            j.last = out;
            if let Some(x) = j.experiment.as_mut() {
                j.excited = x.step(&m);
            }
        }
        if non_finite && matches!(self.drive, Drive::Law | Drive::Hold) {
            self.raise_fault(sink, fault::NON_FINITE, &origin_bytes("safety"));
        }
        let ramp = match &mut self.drive {
            Drive::Ramp { done } => {
                *done = (*done + 1).min(self.ramp_cycles);
                Some(1.0 - f64::from(*done) / f64::from(self.ramp_cycles))
            }
            _ => None,
        };
        for i in 0..self.joints.len() {
            let (l, limit, previous) = (&self.limits[i], self.torque_limits[i], self.joints[i].torque);
            let torque = match self.drive {
                Drive::Off => 0.0,
                Drive::Law | Drive::Hold => {
                    let j = &self.joints[i];
                    let wanted = if j.experiment.is_some() { j.excited.torque } else { j.last.torque };
                    slew(previous, wanted.clamp(-limit, limit), l.max_torque_rate, dt)
                }
                Drive::Ramp { .. } => self.ramp_from[i] * ramp.unwrap_or(0.0),
                Drive::Transparent => {
                    slew(previous, self.monitors[i].transparent_torque(l).clamp(-limit, limit), l.max_torque_rate, dt)
                }
            };
            let j = &mut self.joints[i];
            j.torque = torque;
            j.smoothed_torque = self.smoothing * j.smoothed_torque + (1.0 - self.smoothing) * torque;
            self.torques[i] = torque;
            if self.mode == DaemonMode::Enabled && j.trajectory_active {
                self.squared_error_sum += j.last.terms.e1 * j.last.terms.e1;
                self.error_samples += 1;
            }
        }
        if let Err(f) = self.rig.write(&self.torques) {
            self.rig_fault(sink, f);
        }
        for i in 0..self.joints.len() {
            if self.joints[i].experiment.is_some_and(|x| x.done()) {
                self.end_experiment(i, true);
            }
        }
        if ramp == Some(0.0) && matches!(self.drive, Drive::Ramp { .. }) {
            // The ramp has reached zero torque (just written): now disable.
            self.drive = Drive::Off;
            let _ = self.rig.set_enabled(false);
            if self.mode == DaemonMode::Stopping {
                self.set_mode(sink, DaemonMode::Disabled, &origin_bytes("stop"));
            }
        }
        self.advance_exercise(sink);
        self.fill(now_ns, sample);
    }

    /// The first cycle after enable: each joint holds the angle it reads now, a trajectory
    /// started since anchors there, and the law starts from this reading and the torque the
    /// drive reports (what the law must continue from: zero at enable).
    fn take_over(&mut self) {
        for i in 0..self.joints.len() {
            if !std::mem::replace(&mut self.joints[i].take_over, false) {
                continue;
            }
            let m = self.measurement(i);
            let j = &mut self.joints[i];
            j.hold = m.q;
            // Enable stops any trajectory: one running now was started since, on no reading of
            // the enabled joint.
            if j.trajectory_active && j.anchored {
                j.trajectory = j.template.starting_at(m.q);
            }
            let r = self.reference(i);
            self.joints[i].controller.reset(&m, &r);
        }
    }

    /// React to this cycle's breaches: each limit newly breached is latched with its reaction,
    /// except that during a ramp or in transparent mode a breach of the hard range of motion,
    /// the speed or the interaction torque escalates to a cut (docs/safety.md).
    fn react_to(&mut self, sink: &mut impl EventSink, breached: u64) {
        let new = breached & !self.fault_bits;
        if new == 0 {
            return;
        }
        let stopping = matches!(self.drive, Drive::Ramp { .. } | Drive::Transparent);
        let origin = origin_bytes("safety");
        for bit in 0..64 {
            if new & (1 << bit) != 0 {
                let escalate = stopping && CUT_WHILE_STOPPING & (1 << bit) != 0;
                self.react(sink, bit, if escalate { Reaction::Cut } else { reaction(bit) }, &origin);
            }
        }
    }

    fn fill(&self, now_ns: u64, s: &mut StateSample) {
        s.protocol_version = ipc::PROTOCOL_VERSION;
        s.monotonic_ns = now_ns;
        s.cycle = self.cycle;
        s.mode = self.mode.to_raw();
        s.fault_bits = self.fault_bits;
        s.joint_count = self.joints.len() as u8;
        s.exercise = self.progress();
        for (i, (j, slot)) in self.joints.iter().zip(s.joints.iter_mut()).enumerate() {
            let r = &self.readings[i];
            let t = &j.last.terms;
            let exercising =
                self.exercise.is_some_and(|x| x.joint == i && x.drives && x.state == ExerciseState::Running);
            let mode = match self.mode {
                DaemonMode::Fault => JointMode::Fault,
                DaemonMode::Enabled | DaemonMode::Stopping if j.trajectory_active || exercising => JointMode::Tracking,
                DaemonMode::Enabled | DaemonMode::Stopping => JointMode::Holding,
                DaemonMode::Disabled => JointMode::Disabled,
            };
            *slot = JointState {
                q: r.q,
                theta: r.theta,
                x2_hat: t.x2_hat,
                x4_hat: t.x4_hat,
                z0_hat: t.z0_hat,
                z1_hat: t.z1_hat,
                eta0_hat: t.eta0_hat,
                q_r: self.reference(i).d,
                e1: t.e1,
                s: t.s,
                u_m: t.u_m,
                z_m: t.z_m,
                torque_command: j.torque,
                controller: wire(j.controller.law().kind()),
                mode: mode.to_raw(),
                trajectory_active: u8::from(j.trajectory_active),
                flags: (u8::from(j.last.saturated) * ipc::JOINT_FLAG_SATURATED)
                    | (u8::from(j.last.non_finite) * ipc::JOINT_FLAG_NON_FINITE)
                    | (u8::from(!r.fresh) * ipc::JOINT_FLAG_HELD)
                    | (u8::from(j.experiment.is_some()) * ipc::JOINT_FLAG_EXCITED),
                torque_steps: r.torque_steps,
            };
        }
    }
}

impl<R: Rig> ControlLoop<R> {
    /// The exercise's progress and the envelope in force, as the state sample carries them.
    pub fn progress(&self) -> ipc::ExerciseProgress {
        let mut p = ipc::ExerciseProgress::NONE;
        if let Some(x) = &self.exercise {
            p.state = x.state.to_raw();
            p.phase = x.phase.to_raw();
            p.joint = x.joint as u8;
            p.repetitions_done = x.repetitions_done;
            p.repetitions_total = x.wire.repetitions;
            p.profile = x.wire.profile;
        }
        if let Some((i, e)) = self.envelope {
            p.joint = i as u8;
            p.envelope_active = 1;
            p.envelope = e;
        }
        p
    }
}

/// The wire code of an exercise phase.
fn wire_phase(p: Phase) -> ExercisePhase {
    match p {
        Phase::Approach => ExercisePhase::Approach,
        Phase::Outbound => ExercisePhase::Outbound,
        Phase::HoldTo => ExercisePhase::HoldTo,
        Phase::Return => ExercisePhase::Return,
        Phase::HoldFrom => ExercisePhase::HoldFrom,
        Phase::Done => ExercisePhase::None,
    }
}

/// The reply to new gains for a law that is not active (static: built off the real-time path).
fn not_active_text(k: ControllerKind) -> &'static str {
    match k {
        ControllerKind::Pd => "stored: pd is not the active law; its gains apply when you switch to it",
        ControllerKind::Smc => "stored: smc is not the active law; its gains apply when you switch to it",
        ControllerKind::SmcBl => "stored: smc_bl is not the active law; its gains apply when you switch to it",
        ControllerKind::Sosmcc => {
            "stored: sosmcc is not the active law; its observers run with them now, the law when you switch to it"
        }
    }
}

impl Joint {
    fn new(j: &JointConfig, dt: f64) -> Self {
        let law = j.build(j.controller.into(), dt);
        Self {
            controller: JointController::new(law, j.torque_limit_nm, dt, j.transfer_s).with_observers(j.observers(dt)),
            template: Reference::paper_knee(),
            anchored: true,
            trajectory: Reference::paper_knee(),
            trajectory_start: 0.0,
            trajectory_active: false,
            hold: 0.0,
            last: Output::default(),
            torque: 0.0,
            smoothed_torque: 0.0,
            hold_law: j.build(ControllerKind::Pd, dt),
            resume: None,
            take_over: false,
            experiment: None,
            excited: ExcitationOutput::default(),
        }
    }
}

/// The code and joint of [`EventKind::CommandApplied`] for `c`.
pub fn applied_code(c: &RtCommand) -> (u32, u8) {
    use ipc::CommandKind as K;
    let kind = |k: K| (u32::from(k.to_raw()), ipc::NO_JOINT);
    match c {
        RtCommand::Enable => kind(K::Enable),
        RtCommand::Disable => kind(K::Disable),
        RtCommand::SetLaw { joint, gains, .. } => {
            let k = if gains.as_slice().is_empty() { K::SetController } else { K::SetGains };
            (u32::from(k.to_raw()), *joint)
        }
        RtCommand::StartTrajectory => kind(K::StartTrajectory),
        RtCommand::StopTrajectory => kind(K::StopTrajectory),
        RtCommand::ResetFault => kind(K::ResetFault),
        RtCommand::Stop => kind(K::Stop),
        RtCommand::ProtectiveStop => (ipc::APPLIED_PROTECTIVE_STOP, ipc::NO_JOINT),
        RtCommand::SupervisorLost => (ipc::APPLIED_SUPERVISOR_LOST, ipc::NO_JOINT),
        RtCommand::UncleanRestart => (ipc::APPLIED_UNCLEAN_RESTART, ipc::NO_JOINT),
        RtCommand::StartIdentification { joint, .. } => (u32::from(K::StartIdentification.to_raw()), *joint),
        RtCommand::StartExercise(x) => (u32::from(K::StartExercise.to_raw()), x.joint),
        RtCommand::PauseExercise => kind(K::PauseExercise),
        RtCommand::ResumeExercise => kind(K::ResumeExercise),
        RtCommand::StopExercise => kind(K::StopExercise),
    }
}

/// The wire code of a law.
pub fn wire(k: ControllerKind) -> u8 {
    wire_controller(k).to_raw()
}

/// A law as the wire names it.
pub fn wire_controller(k: ControllerKind) -> ipc::Controller {
    match k {
        ControllerKind::Pd => ipc::Controller::Pd,
        ControllerKind::Smc => ipc::Controller::Smc,
        ControllerKind::SmcBl => ipc::Controller::SmcBl,
        ControllerKind::Sosmcc => ipc::Controller::Sosmcc,
    }
}

/// A fixed origin name (no allocation).
pub fn origin_bytes(name: &str) -> [u8; ipc::ORIGIN_LEN] {
    let mut o = [0u8; ipc::ORIGIN_LEN];
    let n = name.len().min(ipc::ORIGIN_LEN);
    o[..n].copy_from_slice(&name.as_bytes()[..n]);
    o
}
