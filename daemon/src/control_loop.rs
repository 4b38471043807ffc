//! One control cycle, independent of threads and clocks: read the rig, step every joint's law,
//! limit, write the rig, fill the state sample; and the commands applied at cycle boundaries.
//! Everything here runs on the real-time thread: no allocation after construction, no locks,
//! no formatting, no syscalls but the rig's.

use crate::config::{Config, JointConfig};
use exo_control::controller::{AnyController, JointController, Measurement, Output};
use exo_control::{ControllerKind, RefSample, Reference};
use exo_drivers::{JointReading, Rig, RigFault};
use exo_ipc_types::{self as ipc, DaemonMode, Event, EventKind, JointMode, JointState, ReasonCode, StateSample};

pub use crate::safety::fault;
use crate::safety::{cause_present, reaction, slew, Limits, Monitor, Reaction};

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
        /// Which gain changed (for the event), if this is a gain change.
        gain: Option<(u16, f64, f64)>,
    },
    /// Start the reference trajectory from where each joint is.
    StartTrajectory,
    /// Stop the trajectory and hold where the reference is.
    StopTrajectory,
    /// Clear latched faults.
    ResetFault,
    /// Controlled stop: ramp torque to zero, then disable.
    Stop,
    /// Protective stop (the supervisor asked): latch a fault, reaction per docs/safety.md.
    ProtectiveStop,
    /// The supervisor's heartbeat stopped while the drive was enabled.
    SupervisorLost,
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
}

/// One joint's runtime state.
#[derive(Clone, Copy, Debug)]
struct Joint {
    controller: JointController,
    trajectory: Reference,
    trajectory_start: f64,
    trajectory_active: bool,
    hold: f64,
    last: Output,
    torque: f64,
}

/// The control loop's state: the rig, the joints, the mode and the latched faults.
pub struct ControlLoop<R: Rig> {
    rig: R,
    period: f64,
    stop_ramp: f64,
    torque_limits: Vec<f64>,
    joints: Vec<Joint>,
    readings: Vec<JointReading>,
    torques: Vec<f64>,
    mode: DaemonMode,
    /// Time into the torque ramp of a controlled stop (commanded, or a category-1 fault).
    ramp: Option<f64>,
    ramp_from: Vec<f64>,
    /// Latched in a soft-limit fault: friction compensation only, drive enabled.
    transparent: bool,
    limits: Vec<Limits>,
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
            stop_ramp: config.control_loop.stop_ramp_s,
            torque_limits: config.joints.iter().map(|j| j.torque_limit_nm).collect(),
            joints,
            readings: vec![JointReading::default(); n],
            torques: vec![0.0; n],
            mode: DaemonMode::Disabled,
            ramp: None,
            ramp_from: vec![0.0; n],
            transparent: false,
            limits: config.joints.iter().map(|j| Limits::from_config(&j.limits, j.model.stiffness)).collect(),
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

    /// Latched faults.
    pub fn fault_bits(&self) -> u64 {
        self.fault_bits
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

    fn time(&self) -> f64 {
        self.cycle as f64 * self.period
    }

    fn event(
        &mut self,
        sink: &mut impl EventSink,
        kind: EventKind,
        joint: u8,
        code: u32,
        (old, new): (f64, f64),
        origin: &[u8; ipc::ORIGIN_LEN],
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
            );
        }
    }

    /// Latch fault `bit` and react as [`reaction`] says: cut (zero torque and disable now, the
    /// next write is zero), ramp (controlled stop, then disable) or transparent. A stronger
    /// reaction overrides a weaker one in progress, never the reverse.
    pub fn raise_fault(&mut self, sink: &mut impl EventSink, bit: u32, origin: &[u8; ipc::ORIGIN_LEN]) {
        let mask = 1u64 << bit;
        let first = self.fault_bits & mask == 0;
        self.fault_bits |= mask;
        if first {
            self.event(sink, EventKind::FaultRaised, ipc::NO_JOINT, bit, (0.0, 1.0), origin);
        }
        let was_faulted = self.mode == DaemonMode::Fault;
        let current = if !was_faulted {
            None
        } else if self.transparent {
            Some(Reaction::Transparent)
        } else if self.ramp.is_some() {
            Some(Reaction::Ramp)
        } else {
            Some(Reaction::Cut)
        };
        let wanted = reaction(bit);
        if current.is_some_and(|c| c >= wanted) {
            return;
        }
        match wanted {
            Reaction::Cut => {
                self.ramp = None;
                self.transparent = false;
                self.torques.fill(0.0);
                let _ = self.rig.write(&self.torques);
                let _ = self.rig.set_enabled(false);
            }
            Reaction::Ramp => {
                self.transparent = false;
                if self.ramp.is_none() {
                    self.ramp = Some(0.0);
                    self.ramp_from.copy_from_slice(&self.torques);
                }
                if !self.rig.is_enabled() {
                    self.ramp = None;
                }
            }
            Reaction::Transparent => self.transparent = self.rig.is_enabled(),
        }
        self.set_mode(sink, DaemonMode::Fault, origin);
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
        if j.trajectory_active {
            j.trajectory.sample(self.time() - j.trajectory_start)
        } else {
            RefSample { d: [j.hold, 0.0, 0.0, 0.0, 0.0] }
        }
    }

    /// Apply one request at the cycle boundary; the events it causes record its sender.
    pub fn apply(&mut self, req: &RtRequest, sink: &mut impl EventSink) -> RtReply {
        self.sender = req.sender;
        let reply = self.apply_request(req, sink);
        self.sender = Sender::EXOD;
        reply
    }

    fn apply_request(&mut self, req: &RtRequest, sink: &mut impl EventSink) -> RtReply {
        let ok = |text| RtReply { id: req.id, reason: ReasonCode::Ok, text };
        let no = |reason, text| RtReply { id: req.id, reason, text };
        let faulted = self.mode == DaemonMode::Fault;
        match req.command {
            RtCommand::Enable => {
                if faulted {
                    return no(ReasonCode::FaultActive, "a fault is latched: reset-fault first");
                }
                if self.mode == DaemonMode::Enabled {
                    return ok("already enabled");
                }
                if self.rig.set_enabled(true).is_err() {
                    return no(ReasonCode::Busy, "the rig refused to enable");
                }
                for i in 0..self.joints.len() {
                    let m = self.measurement(i);
                    let j = &mut self.joints[i];
                    j.hold = m.q;
                    j.trajectory_active = false;
                    let r = RefSample { d: [m.q, 0.0, 0.0, 0.0, 0.0] };
                    j.controller.reset(&Measurement { torque_applied: 0.0, ..m }, &r);
                }
                self.set_mode(sink, DaemonMode::Enabled, &req.origin);
                ok("enabled")
            }
            RtCommand::Disable => {
                self.torques.fill(0.0);
                let _ = self.rig.write(&self.torques);
                let _ = self.rig.set_enabled(false);
                if !faulted {
                    self.set_mode(sink, DaemonMode::Disabled, &req.origin);
                }
                ok("disabled")
            }
            RtCommand::SetLaw { joint, law, gain } => {
                let i = joint as usize;
                if i >= self.joints.len() {
                    return no(ReasonCode::BadJoint, "no such joint");
                }
                let m = self.measurement(i);
                let r = self.reference(i);
                let old = self.joints[i].controller.law().kind();
                let m = Measurement { torque_applied: self.joints[i].torque, ..m };
                self.joints[i].controller.switch_to(law, &m, &r);
                match gain {
                    Some((id, was, now)) => {
                        self.event(sink, EventKind::ParameterChanged, joint, id as u32, (was, now), &req.origin)
                    }
                    None => self.event(
                        sink,
                        EventKind::ControllerChanged,
                        joint,
                        0,
                        (wire(old) as f64, wire(law.kind()) as f64),
                        &req.origin,
                    ),
                }
                ok("applied")
            }
            RtCommand::StartTrajectory => {
                if self.mode != DaemonMode::Enabled {
                    return no(ReasonCode::WrongMode, "enable first");
                }
                let t = self.time();
                for i in 0..self.joints.len() {
                    let q = self.readings[i].q;
                    let j = &mut self.joints[i];
                    if !j.trajectory_active {
                        j.trajectory = Reference::paper_knee().starting_at(q);
                        j.trajectory_start = t;
                        j.trajectory_active = true;
                    }
                }
                ok("trajectory started")
            }
            RtCommand::StopTrajectory => {
                for i in 0..self.joints.len() {
                    let r = self.reference(i);
                    let j = &mut self.joints[i];
                    j.hold = r.d[0];
                    j.trajectory_active = false;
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
                self.ramp = None;
                self.transparent = false;
                let _ = self.rig.set_enabled(false);
                for bit in 0..64 {
                    if bits & (1 << bit) != 0 {
                        self.event(sink, EventKind::FaultCleared, ipc::NO_JOINT, bit, (1.0, 0.0), &req.origin);
                    }
                }
                self.set_mode(sink, DaemonMode::Disabled, &req.origin);
                ok("faults cleared; the drives stay disabled until enable")
            }
            RtCommand::Stop => {
                if self.mode == DaemonMode::Enabled {
                    self.begin_stop(sink, &req.origin);
                }
                ok("stopping")
            }
            RtCommand::ProtectiveStop => {
                self.raise_fault(sink, fault::PROTECTIVE_STOP, &req.origin);
                ok("protective stop: torque ramped off, fault latched")
            }
            RtCommand::SupervisorLost => {
                if self.rig.is_enabled() {
                    self.raise_fault(sink, fault::SUPERVISOR_LOST, &req.origin);
                }
                ok("supervisor lost")
            }
        }
    }

    /// Begin the controlled stop: torque ramps to zero over the configured time, then the rig is
    /// disabled (stop category 1).
    pub fn begin_stop(&mut self, sink: &mut impl EventSink, origin: &[u8; ipc::ORIGIN_LEN]) {
        if self.mode == DaemonMode::Enabled {
            self.ramp = Some(0.0);
            self.ramp_from.copy_from_slice(&self.torques);
            self.set_mode(sink, DaemonMode::Stopping, origin);
        }
    }

    /// Whether the loop is idle: nothing is driven (no stop ramp in progress).
    pub fn is_idle(&self) -> bool {
        self.ramp.is_none() && !self.transparent && matches!(self.mode, DaemonMode::Disabled | DaemonMode::Fault)
    }

    /// One control cycle at monotonic time `now_ns`: begin, read, check the sensors, control,
    /// check the motion, limit, write, and the joints' part of `sample`.
    pub fn cycle(&mut self, now_ns: u64, sink: &mut impl EventSink, sample: &mut StateSample) {
        self.now_ns = now_ns;
        self.cycle += 1;
        if let Err(f) = self.rig.begin_cycle() {
            self.rig_fault(sink, f);
        }
        if let Err(f) = self.rig.read(&mut self.readings) {
            self.rig_fault(sink, f);
        }
        let dt = self.period;
        let mut breach = None;
        for (i, m) in self.monitors.iter_mut().enumerate() {
            let r = &self.readings[i];
            breach = breach.or(m.check_sensors(&self.limits[i], r.q, r.theta, dt));
        }
        if let Some(elapsed) = self.ramp.as_mut() {
            *elapsed += dt;
        }
        let ramp = self.ramp.map(|e| (1.0 - e / self.stop_ramp.max(dt)).max(0.0));
        let mut non_finite = false;
        for i in 0..self.joints.len() {
            let m = self.measurement(i);
            let r = self.reference(i);
            let out = self.joints[i].controller.step(&m, &r);
            non_finite |= out.non_finite;
            if self.mode == DaemonMode::Enabled {
                breach = breach.or(self.monitors[i].check_motion(&self.limits[i], m.q, m.theta, r.d[0], r.d[1]));
            }
            let (l, previous) = (&self.limits[i], self.joints[i].torque);
            let limit = self.torque_limits[i];
            let torque = match (ramp, self.mode) {
                (Some(k), _) => self.ramp_from[i] * k,
                (None, DaemonMode::Enabled) => slew(previous, out.torque.clamp(-limit, limit), l.max_torque_rate, dt),
                (None, DaemonMode::Fault) if self.transparent => {
                    slew(previous, self.monitors[i].transparent_torque(l).clamp(-limit, limit), l.max_torque_rate, dt)
                }
                _ => 0.0,
            };
            let j = &mut self.joints[i];
            j.last = out;
            j.torque = torque;
            self.torques[i] = torque;
            if self.mode == DaemonMode::Enabled && j.trajectory_active {
                self.squared_error_sum += out.terms.e1 * out.terms.e1;
                self.error_samples += 1;
            }
        }
        if non_finite && matches!(self.mode, DaemonMode::Enabled | DaemonMode::Stopping) {
            breach = breach.or(Some(fault::NON_FINITE));
        }
        if let Some(bit) = breach {
            // The breach reacts before the torque leaves: a cut writes zero here.
            self.raise_fault(sink, bit, &origin_bytes("safety"));
            if self.ramp.is_none() && !self.transparent {
                self.torques.fill(0.0);
                self.joints.iter_mut().for_each(|j| j.torque = 0.0);
            }
        }
        if let Err(f) = self.rig.write(&self.torques) {
            self.rig_fault(sink, f);
        }
        if ramp == Some(0.0) {
            // The ramp has reached zero torque (just written): now disable.
            self.ramp = None;
            let _ = self.rig.set_enabled(false);
            if self.mode == DaemonMode::Stopping {
                self.set_mode(sink, DaemonMode::Disabled, &origin_bytes("stop"));
            }
        }
        self.fill(now_ns, sample);
    }

    fn fill(&self, now_ns: u64, s: &mut StateSample) {
        s.protocol_version = ipc::PROTOCOL_VERSION;
        s.monotonic_ns = now_ns;
        s.cycle = self.cycle;
        s.mode = self.mode.to_raw();
        s.fault_bits = self.fault_bits;
        s.joint_count = self.joints.len() as u8;
        for (i, (j, slot)) in self.joints.iter().zip(s.joints.iter_mut()).enumerate() {
            let r = &self.readings[i];
            let t = &j.last.terms;
            let mode = match self.mode {
                DaemonMode::Fault => JointMode::Fault,
                DaemonMode::Enabled | DaemonMode::Stopping if j.trajectory_active => JointMode::Tracking,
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
                    | (u8::from(j.last.non_finite) * ipc::JOINT_FLAG_NON_FINITE),
                reserved: [0; 4],
            };
        }
    }
}

impl Joint {
    fn new(j: &JointConfig, dt: f64) -> Self {
        let law = j.build(j.controller.into(), dt);
        Self {
            controller: JointController::new(law, j.torque_limit_nm, dt, j.transfer_tau_s),
            trajectory: Reference::paper_knee(),
            trajectory_start: 0.0,
            trajectory_active: false,
            hold: 0.0,
            last: Output::default(),
            torque: 0.0,
        }
    }
}

/// The wire code of a law.
pub fn wire(k: ControllerKind) -> u8 {
    match k {
        ControllerKind::Pd => ipc::Controller::Pd.to_raw(),
        ControllerKind::Smc => ipc::Controller::Smc.to_raw(),
        ControllerKind::Sosmcc => ipc::Controller::Sosmcc.to_raw(),
    }
}

/// A fixed origin name (no allocation).
pub fn origin_bytes(name: &str) -> [u8; ipc::ORIGIN_LEN] {
    let mut o = [0u8; ipc::ORIGIN_LEN];
    let n = name.len().min(ipc::ORIGIN_LEN);
    o[..n].copy_from_slice(&name.as_bytes()[..n]);
    o
}
