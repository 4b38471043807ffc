//! `exod replay`: the control loop exod ran, run again on what it read (docs/replay.md).
//!
//! The loop is the daemon's own [`ControlLoop`], built by the same constructor from the same
//! config, around a [`ReplayRig`] that hands it each cycle's logged reading (q, θ, the drive's
//! reported torque rebuilt from its grid steps, whether the reading was held); the commands are
//! rebuilt by the daemon's [`CommandDesk`] and applied at the cycle boundary the log's
//! `command_applied` events name. Everything the loop computes is then a function of what the
//! log holds, so on the config exod ran with every cycle's state is the logged one, bit for
//! bit; the first cycle where it is not is named with the first term (in the order the law
//! computes them) that differs.

use crate::config::{Config, RigKind};
use crate::control_loop::{ControlLoop, EventSink, RtCommand, RtRequest, Sender};
use crate::desk::{CommandDesk, Decision};
use crate::simulate::{summarise, Law, Run, RunSpec, Sample, Scenario, Variation};
use exo_client_common::json::{EventJson, JointJson, StateJson};
use exo_control::ControllerKind;
use exo_drivers::{JointReading, Rig, RigFault};
use exo_ipc_types::{self as ipc, CommandKind, Controller, Event, GainId, ReasonCode, Role, StateSample};
use exo_logger::verify::Contents;

/// A rig that plays back the logged readings and records what the loop writes.
#[derive(Debug, Clone)]
pub struct ReplayRig {
    readings: Vec<JointReading>,
    written: Vec<f64>,
    enabled: bool,
}

impl ReplayRig {
    /// `joints` joints, nothing read yet, disabled.
    pub fn new(joints: usize) -> Self {
        ReplayRig { readings: vec![JointReading::default(); joints], written: vec![0.0; joints], enabled: false }
    }

    /// The torques the loop wrote last, N·m.
    pub fn written(&self) -> &[f64] {
        &self.written
    }
}

impl Rig for ReplayRig {
    fn joints(&self) -> usize {
        self.readings.len()
    }
    fn begin_cycle(&mut self) -> Result<(), RigFault> {
        Ok(())
    }
    fn read(&mut self, readings: &mut [JointReading]) -> Result<(), RigFault> {
        readings.copy_from_slice(&self.readings);
        Ok(())
    }
    fn write(&mut self, torque_nm: &[f64]) -> Result<(), RigFault> {
        self.written.copy_from_slice(torque_nm);
        Ok(())
    }
    fn set_enabled(&mut self, enabled: bool) -> Result<(), RigFault> {
        self.enabled = enabled;
        Ok(())
    }
    fn is_enabled(&self) -> bool {
        self.enabled
    }
    fn reset_fault(&mut self) -> Result<(), RigFault> {
        Ok(())
    }
}

/// The events of a replayed loop: not compared (the state is), only counted.
#[derive(Default)]
struct Discard(u64);

impl EventSink for Discard {
    fn emit(&mut self, _: Event) -> bool {
        self.0 += 1;
        true
    }
}

/// Why a log cannot be replayed at all.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The log lacks what replay needs.
    #[error("{0}")]
    Unreplayable(String),
}

fn unreplayable(text: impl Into<String>) -> ReplayError {
    ReplayError::Unreplayable(text.into())
}

/// Where the replayed loop first left the log.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The control cycle (the log's numbering).
    pub cycle: u64,
    /// The joint.
    pub joint: usize,
    /// The first term that differs, in the order one cycle computes them: the reference
    /// `q_r`, observer 2 (eq. 9: `x4_hat`, `eta0_hat`), observer 1 (eq. 8: `x2_hat`, `z0_hat`,
    /// `z1_hat`), `e1` and `s` (eq. 11), `u_m`, `z_m` (eq. 10), `torque_command` (eq. 13 and the
    /// loop's limits), then `mode` and `controller`; or `command` (a reply that differs).
    pub term: String,
    /// What the log holds.
    pub logged: String,
    /// What the replay computed.
    pub replayed: String,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "cycle {}, joint {}: {} diverged first (logged {}, replayed {})",
            self.cycle, self.joint, self.term, self.logged, self.replayed
        )
    }
}

/// One replayed cycle: the log's sample and the replayed loop's.
pub struct Cycle<'a> {
    /// The logged state.
    pub logged: &'a StateJson,
    /// The replayed state.
    pub replayed: &'a StateSample,
    /// The replayed law's terms of each joint (as in `exod simulate`'s CSV).
    pub terms: Vec<exo_control::controller::Terms>,
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Cycles replayed.
    pub cycles: u64,
    /// Commands applied.
    pub commands: u64,
    /// The first divergence, if any (the replay goes on to the end).
    pub divergence: Option<Divergence>,
}

/// A command as the log recorded its application: exod's own, or a client's as it came in.
struct Applied {
    after_cycle: u64,
    command: Recorded,
    origin: [u8; ipc::ORIGIN_LEN],
    sender: Sender,
    reason: u32,
}

enum Recorded {
    /// exod's own (an [`ipc::EventKind::CommandApplied`] of an `APPLIED_*` code).
    Exod(Box<RtCommand>),
    Client(Box<ipc::Command>),
}

/// exod's own command of `code` (one of the `APPLIED_*` codes).
fn exod_command(code: u32) -> Option<RtCommand> {
    match code {
        ipc::APPLIED_PROTECTIVE_STOP => Some(RtCommand::ProtectiveStop),
        ipc::APPLIED_SUPERVISOR_LOST => Some(RtCommand::SupervisorLost),
        ipc::APPLIED_UNCLEAN_RESTART => Some(RtCommand::UncleanRestart),
        _ => None,
    }
}

impl Applied {
    fn label(&self) -> String {
        match &self.command {
            Recorded::Exod(c) => format!("{c:?}"),
            Recorded::Client(c) => c.kind().map_or("?", |k| k.name()).to_owned(),
        }
    }
}

/// The session of the first sample: its samples, which must run from cycle 1 without a gap.
fn session_states(c: &Contents) -> Result<Vec<&StateJson>, ReplayError> {
    let first = c.states.first().ok_or_else(|| unreplayable("the log holds no state sample"))?;
    let session = &first.state.session;
    let states: Vec<&StateJson> = c.states.iter().map(|r| &r.state).filter(|s| &s.session == session).collect();
    if states[0].cycle != 1 {
        return Err(unreplayable(format!(
            "the log starts at cycle {} of session {session}: replay needs the session from its first cycle \
             (start exo-logger before exod)",
            states[0].cycle
        )));
    }
    if let Some(w) = states.windows(2).find(|w| w[1].cycle != w[0].cycle + 1) {
        return Err(unreplayable(format!(
            "cycles {} to {} are missing from the log: replay needs every cycle",
            w[0].cycle + 1,
            w[1].cycle - 1
        )));
    }
    Ok(states)
}

/// The commands of `session` the log's events record, in the order they were applied.
fn commands(events: &[EventJson], session: &str) -> Result<Vec<Applied>, ReplayError> {
    let mut out = Vec::new();
    // The law events of the command being applied (they precede its command_applied).
    let mut law_events: Vec<&EventJson> = Vec::new();
    for e in events.iter().filter(|e| e.session == session) {
        match e.kind.as_str() {
            "parameter_changed" | "controller_changed" => law_events.push(e),
            "command_applied" => {
                let after_cycle = e.old_value.0 as u64;
                let joint = e.joint.unwrap_or(ipc::ALL_JOINTS);
                let law = std::mem::take(&mut law_events);
                let command = match exod_command(e.code) {
                    Some(own) => Recorded::Exod(Box::new(own)),
                    None => {
                        let code = e.code;
                        let kind =
                            u16::try_from(code).ok().and_then(|k| CommandKind::try_from(k).ok()).ok_or_else(|| {
                                unreplayable(format!(
                                    "after cycle {after_cycle}: command_applied of unknown code {code}"
                                ))
                            })?;
                        Recorded::Client(Box::new(wire_command(kind, joint, &law, after_cycle)?))
                    }
                };
                let mut origin = [0u8; ipc::ORIGIN_LEN];
                let n = e.origin.len().min(ipc::ORIGIN_LEN);
                origin[..n].copy_from_slice(&e.origin.as_bytes()[..n]);
                let sender = Sender { uid: e.sender_uid, role: Role::from_name(&e.role).unwrap_or(Role::Exod) };
                out.push(Applied { after_cycle, command, origin, sender, reason: e.new_value.0 as u32 });
            }
            _ => {}
        }
    }
    Ok(out)
}

/// The wire command whose application the log recorded: its kind, joint and, for a law
/// command, the law events that preceded its record.
fn wire_command(kind: CommandKind, joint: u8, law: &[&EventJson], cycle: u64) -> Result<ipc::Command, ReplayError> {
    let mut cmd = ipc::Command::new(kind);
    match kind {
        CommandKind::SetController => {
            let to = law.iter().find(|e| e.kind == "controller_changed").ok_or_else(|| {
                unreplayable(format!("after cycle {cycle}: a set_controller without its controller_changed event"))
            })?;
            let c = Controller::from_raw(to.new_value.0 as u8)
                .map_err(|e| unreplayable(format!("after cycle {cycle}: {e}")))?;
            cmd = cmd.with_joint(joint).with_controller(c);
        }
        CommandKind::SetGains => {
            cmd = cmd.with_joint(joint);
            for e in law.iter().filter(|e| e.kind == "parameter_changed") {
                let id = u16::try_from(e.code)
                    .ok()
                    .and_then(|g| GainId::from_raw(g).ok())
                    .ok_or_else(|| unreplayable(format!("after cycle {cycle}: unknown gain {}", e.code)))?;
                cmd.push_gain(id, e.new_value.0)
                    .map_err(|_| unreplayable(format!("after cycle {cycle}: more gains than one command holds")))?;
            }
        }
        CommandKind::StartIdentification | CommandKind::StartExercise => {
            return Err(unreplayable(format!(
                "after cycle {cycle}: a {} (its parameters are not in the log: exod replay does not rebuild it)",
                kind.name()
            )))
        }
        _ => {}
    }
    Ok(cmd)
}

/// The reading the law stepped on in `logged`'s cycle: q and θ as logged, the simulated drive's
/// reported torque rebuilt from its grid steps exactly as the rig computed it ([`check_rig`]:
/// only its logs are replayed), held or fresh.
fn reading(config: &Config, j: &JointJson) -> JointReading {
    let torque_actual = exo_drivers::sim::on_grid(j.torque_steps, config.plant.drive.torque_quantum_nm);
    JointReading {
        q: j.q.0,
        theta: j.theta.0,
        torque_actual,
        torque_steps: j.torque_steps,
        fresh: j.flags & ipc::JOINT_FLAG_HELD == 0,
    }
}

/// Whether the log can be replayed on `config`'s rig at all.
fn check_rig(config: &Config) -> Result<(), ReplayError> {
    match config.rig.kind {
        RigKind::Sim if config.plant.drive.torque_quantum_nm > 0.0 => Ok(()),
        RigKind::Sim => Err(unreplayable(
            "plant.drive.torque_quantum_nm = 0: the simulated drive reports its torque off any grid, so the log \
             does not hold it exactly (give the drive a torque grid)",
        )),
        RigKind::Can => Err(unreplayable(
            "a CAN rig's log: exod replay rebuilds the reported torque of the simulated rig only (docs/replay.md)",
        )),
    }
}

fn bits(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

/// The first term of joint `i` where `replayed` differs from `logged`.
fn first_difference(logged: &JointJson, replayed: &ipc::JointState) -> Option<(&'static str, String, String)> {
    let f = |name: &'static str, l: f64, r: f64| (!bits(l, r)).then(|| (name, format!("{l:e}"), format!("{r:e}")));
    let logged_mode = logged.mode.as_str();
    let replayed_mode = ipc::JointMode::from_raw(replayed.mode).map_or("?", |m| m.name());
    let logged_law = logged.controller.as_str();
    let replayed_law = Controller::from_raw(replayed.controller).map_or("?", |c| c.name());
    f("q_r", logged.q_r.0, replayed.q_r[0])
        .or_else(|| f("x4_hat", logged.x4_hat.0, replayed.x4_hat))
        .or_else(|| f("eta0_hat", logged.eta0_hat.0, replayed.eta0_hat))
        .or_else(|| f("x2_hat", logged.x2_hat.0, replayed.x2_hat))
        .or_else(|| f("z0_hat", logged.z0_hat.0, replayed.z0_hat))
        .or_else(|| f("z1_hat", logged.z1_hat.0, replayed.z1_hat))
        .or_else(|| f("e1", logged.e1.0, replayed.e1))
        .or_else(|| f("s", logged.s.0, replayed.s))
        .or_else(|| f("u_m", logged.u_m.0, replayed.u_m))
        .or_else(|| f("z_m", logged.z_m.0, replayed.z_m))
        .or_else(|| f("torque_command", logged.torque_command.0, replayed.torque_command))
        .or_else(|| (logged_mode != replayed_mode).then(|| ("mode", logged_mode.into(), replayed_mode.into())))
        .or_else(|| (logged_law != replayed_law).then(|| ("controller", logged_law.into(), replayed_law.into())))
}

/// Replays the first session of `log` on `config`, calling `each` after every cycle; compares
/// every cycle with the log when `compare` (the what-if does not: its law is another).
pub fn replay(
    log: &Contents,
    config: &Config,
    compare: bool,
    mut each: impl FnMut(&Cycle),
) -> Result<Outcome, ReplayError> {
    check_rig(config)?;
    let states = session_states(log)?;
    let n = config.joints.len();
    if states[0].joints.len() != n {
        return Err(unreplayable(format!(
            "the log has {} joints, the config {n}: not the config of this session",
            states[0].joints.len()
        )));
    }
    let applied = commands(&log.event_records, &states[0].session)?;
    // The daemon's desk validates and builds each command as it did live, with the law changes
    // accepted before it committed.
    let mut desk = CommandDesk::new(config);
    let mut lp = ControlLoop::new(ReplayRig::new(n), config);
    let mut sink = Discard::default();
    let mut sample = StateSample::new();
    let mut outcome = Outcome { cycles: 0, commands: 0, divergence: None };
    let mut next = applied.into_iter().peekable();
    for logged in states {
        while let Some(a) = next.next_if(|a| a.after_cycle < logged.cycle) {
            let (command, commit) = match &a.command {
                Recorded::Exod(own) => (**own, None),
                Recorded::Client(cmd) => match desk.rebuild(cmd) {
                    Decision::Forward(c, commit) => (c, commit),
                    Decision::Reject(_, text) => {
                        return Err(unreplayable(format!(
                            "after cycle {}: the desk refuses the logged {} on this config: {text}",
                            a.after_cycle,
                            a.label()
                        )))
                    }
                    _ => continue,
                },
            };
            let request = RtRequest { id: outcome.commands, command, origin: a.origin, sender: a.sender };
            let reply = lp.apply(&request, &mut sink);
            outcome.commands += 1;
            if reply.reason == ReasonCode::Ok {
                if let Some(commit) = commit {
                    desk.commit(commit);
                }
            }
            if compare && outcome.divergence.is_none() && u32::from(reply.reason.to_raw()) != a.reason {
                let recorded = u16::try_from(a.reason).ok().and_then(|r| ReasonCode::from_raw(r).ok());
                outcome.divergence = Some(Divergence {
                    cycle: a.after_cycle + 1,
                    joint: 0,
                    term: format!("command ({} after cycle {})", a.label(), a.after_cycle),
                    logged: recorded.map_or("?", |r| r.name()).into(),
                    replayed: reply.reason.name().into(),
                });
            }
        }
        for (r, j) in lp.rig_mut().readings.iter_mut().zip(&logged.joints) {
            *r = reading(config, j);
        }
        lp.cycle(logged.monotonic_ns, &mut sink, &mut sample);
        outcome.cycles += 1;
        if compare && outcome.divergence.is_none() {
            for (i, (l, r)) in logged.joints.iter().zip(sample.joints()).enumerate() {
                if let Some((term, logged_v, replayed_v)) = first_difference(l, r) {
                    outcome.divergence = Some(Divergence {
                        cycle: logged.cycle,
                        joint: i,
                        term: term.into(),
                        logged: logged_v,
                        replayed: replayed_v,
                    });
                    break;
                }
            }
        }
        let terms = (0..n).map(|i| lp.law_output(i).map(|o| o.terms).unwrap_or_default()).collect();
        each(&Cycle { logged, replayed: &sample, terms });
    }
    Ok(outcome)
}

/// The what-if: the logged session replayed on another config (other gains, another law),
/// joint `joint`'s cycles as `exod simulate` reports a run. The loop is open: the measurements
/// are the logged ones, which the knee produced under the torque exod applied then, not the
/// one this law computes (the plant did not answer it).
pub fn what_if(log: &Contents, config: &Config, joint: usize) -> Result<(Outcome, Run), ReplayError> {
    let jc = config.joints.get(joint).ok_or_else(|| {
        unreplayable(format!("joint {joint} does not exist in the config (0..{})", config.joints.len()))
    })?;
    let dt = config.control_loop.control_dt();
    let mut samples = Vec::new();
    let outcome = replay(log, config, true, |c| {
        let (Some(l), Some(r)) = (c.logged.joints.get(joint), c.replayed.joints().get(joint)) else { return };
        samples.push(Sample {
            t: c.logged.cycle as f64 * dt,
            q_r: r.q_r[0],
            q: l.q.0,
            theta: l.theta.0,
            torque: r.torque_command,
            terms: c.terms[joint],
            // No plant truth in a log.
            d1: f64::NAN,
            d2: f64::NAN,
        });
    })?;
    let kind: ControllerKind = jc.controller.into();
    let spec = RunSpec {
        scenario: Scenario::NoLoad,
        variation: Variation::Nominal,
        law: Law::of(kind, jc),
        duration: samples.len() as f64 * dt,
        start_after: 0.0,
    };
    let mut summary = summarise(&spec, 0.0, &samples, f64::INFINITY);
    summary.scenario = "replay (open loop)".into();
    Ok((outcome, Run { summary, samples, limited_periods: 0 }))
}

/// The what-if's report.md: what was replayed, on what, and that the loop was open.
pub fn what_if_report(log: &str, joint: usize, outcome: &Outcome, run: &Run) -> String {
    let s = &run.summary;
    let departs =
        outcome.divergence.as_ref().map_or("nowhere: the same torque as logged".to_owned(), |d| d.to_string());
    format!(
        "# What-if: {log}, joint {joint}, law {}\n\n\
         **The loop is open.** q and θ are the logged measurements: the knee moved under the torque exod \
         applied in the session, not under this law's. The plant did not respond to the new torque, so the \
         tracking error below is the logged knee's against this law's reference, and the torque is what this \
         law would have asked on that knee's readings.\n\n\
         - cycles replayed: {}\n- commands applied at their logged cycles: {}\n- departs from the logged \
         state at: {departs}\n- RMS tracking error (logged q): {:.4}°\n- torque total variation: {:.1} N·m/s\n",
        s.controller, outcome.cycles, outcome.commands, s.rms_error_deg, s.control_tv_nm_s
    )
}
