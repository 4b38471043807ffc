//! The command desk: what exod makes of a command before the control thread sees it. It runs on
//! the bus thread, owns no thread and no port, and is unit-tested here without either:
//! protocol and freshness (stale, future, replayed), the joint, the gains' bounds and the gain
//! checker, and the law built off the real-time thread so that applying it is a copy.

use crate::config::{Config, JointConfig};
use crate::control_loop::{wire_controller, ExerciseRequest, GainChange, GainChanges, RtCommand};
use crate::safety::{Envelope, Limits};
use exo_control::excitation::{self, Excitation, ExcitationParams};
use exo_control::exercise::{Plan, Profile};
use exo_control::ControllerKind;
use exo_ipc_types::{self as ipc, CommandKind, GainId, ReasonCode};
use std::collections::HashMap;

/// The law whose parameter `id` is, given the active law: the surface of the active
/// sliding-mode law (SOSMCC's when a baseline without one runs), the reaching gain of the
/// active SMC (the conventional one's otherwise), every other gain of its one law.
pub fn gain_owner(id: GainId, active: ControllerKind) -> ControllerKind {
    use ControllerKind::*;
    match id {
        GainId::K1 | GainId::K2 | GainId::K3 | GainId::ObserverBandwidth1 | GainId::ObserverBandwidth2 => Sosmcc,
        GainId::SurfaceZ | GainId::SurfaceOmegaP => match active {
            Smc | SmcBl => active,
            _ => Sosmcc,
        },
        GainId::Kp1 | GainId::Kd1 | GainId::Kp2 | GainId::Kd2 => Pd,
        GainId::Ks => match active {
            SmcBl => SmcBl,
            _ => Smc,
        },
        GainId::BoundaryLayer => SmcBl,
    }
}

/// The gains of law `kind` that a command (and the gains file) addresses, in wire order.
pub fn law_gains(kind: ControllerKind) -> &'static [GainId] {
    wire_controller(kind).gains()
}

/// Law `owner`'s value of gain `id` in a joint's configuration.
pub fn gain(j: &JointConfig, id: GainId, owner: ControllerKind) -> f64 {
    *gain_slot(&mut j.clone(), id, owner)
}

/// Apply `id = value` to law `owner`'s gains in a joint's configuration; returns the old value.
pub fn set_gain(j: &mut JointConfig, id: GainId, owner: ControllerKind, value: f64) -> f64 {
    std::mem::replace(gain_slot(j, id, owner), value)
}

/// Where law `owner`'s gain `id` lives in a joint's configuration.
fn gain_slot(j: &mut JointConfig, id: GainId, owner: ControllerKind) -> &mut f64 {
    let smc = if owner == ControllerKind::SmcBl { &mut j.smc_bl } else { &mut j.smc };
    match id {
        GainId::K1 => &mut j.sosmcc.k1,
        GainId::K2 => &mut j.sosmcc.k2,
        GainId::K3 => &mut j.sosmcc.k3,
        GainId::SurfaceZ if owner == ControllerKind::Sosmcc => &mut j.sosmcc.z,
        GainId::SurfaceOmegaP if owner == ControllerKind::Sosmcc => &mut j.sosmcc.omega_p,
        GainId::SurfaceZ => &mut smc.z,
        GainId::SurfaceOmegaP => &mut smc.omega_p,
        GainId::ObserverBandwidth1 => &mut j.sosmcc.observer_unmatched.bandwidth,
        GainId::ObserverBandwidth2 => &mut j.sosmcc.observer_matched.bandwidth,
        GainId::Kp1 => &mut j.pd.kp1,
        GainId::Kd1 => &mut j.pd.kd1,
        GainId::Kp2 => &mut j.pd.kp2,
        GainId::Kd2 => &mut j.pd.kd2,
        GainId::Ks => &mut smc.k_s,
        GainId::BoundaryLayer => &mut smc.boundary_layer,
    }
}

/// How far inside the envelope's range of motion an exercise's targets must be, degrees: the
/// knee follows the reference within a fraction of a degree on the simulated rig
/// (daemon/tests/exercise.rs bounds it), and a target on the envelope's edge would trip the
/// patient's range at every overshoot.
pub const EXERCISE_TARGET_MARGIN_DEG: f64 = 1.0;
/// The share of the envelope's speed an exercise's peak reference speed may use: the rest is
/// for the knee's overshoot of the reference and the speed measurement's noise.
pub const EXERCISE_SPEED_SHARE: f64 = 0.9;
/// Most repetitions of one exercise.
pub const EXERCISE_MAX_REPETITIONS: u32 = 1000;
/// Shortest period of an exercise, s (the speed limit is the real bound; this one refuses a
/// typo before it gets that far).
pub const EXERCISE_MIN_PERIOD_S: f64 = 0.5;
/// Longest period and hold of an exercise, s.
pub const EXERCISE_MAX_TIME_S: f64 = 600.0;
/// Smallest distance between an exercise's targets, degrees.
pub const EXERCISE_MIN_SPAN_DEG: f64 = 1.0;

/// A command (or a supervisor heartbeat) stamped this far in the future of exod's
/// CLOCK_MONOTONIC is rejected. Sender and exod read the same clock on the same host, so a
/// correct sender is never ahead at all; the margin only absorbs nothing-but-rounding, and a
/// stamp beyond it is a bug or a forgery.
pub const FUTURE_TOLERANCE_NS: u64 = 1_000_000;
/// Senders remembered at once (each for at most `command_max_age_s`): bounds the bus thread's
/// memory whatever the clients do.
const MAX_SENDERS: usize = 1024;
/// Request ids remembered per sender (within `command_max_age_s`).
const MAX_IDS_PER_SENDER: usize = 64;

/// Who sent a command: its origin and the sender instance in the high half of its request id.
type SenderKey = ([u8; ipc::ORIGIN_LEN], u32);

/// What the desk remembers of one sender, for at most `command_max_age_s`: anything older is
/// rejected as stale anyway, so forgetting it then cannot let a replay through.
#[derive(Default)]
struct SenderLog {
    /// The newest `issued_ns` that passed the check.
    last_issued_ns: u64,
    /// Request ids seen, with their `issued_ns`, oldest first.
    ids: std::collections::VecDeque<(u64, u64)>,
}

/// The freshness gate of case 6 (a stale command stream): every command but `stop` must be
/// stamped, no older than `ipc.command_max_age_s`, not from the future, and not a replay.
struct Freshness {
    max_age_ns: u64,
    senders: HashMap<SenderKey, SenderLog>,
}

impl Freshness {
    fn new(max_age_s: f64) -> Self {
        Freshness { max_age_ns: (max_age_s * 1e9) as u64, senders: HashMap::new() }
    }

    /// Check `cmd` taken at exod's monotonic `now_ns`; a command that passes is remembered.
    fn check(&mut self, cmd: &ipc::Command, now_ns: u64) -> Result<(), (ReasonCode, String)> {
        let ms = |ns: u64| ns as f64 / 1e6;
        let issued = cmd.issued_ns;
        if issued == 0 {
            return Err((ReasonCode::Stale, "not stamped (issued_ns = 0): the sender gave no time of issue".into()));
        }
        if issued > now_ns.saturating_add(FUTURE_TOLERANCE_NS) {
            return Err((
                ReasonCode::Stale,
                format!("issued {:.1} ms in the future of exod's CLOCK_MONOTONIC", ms(issued - now_ns)),
            ));
        }
        let age = now_ns.saturating_sub(issued);
        if age > self.max_age_ns {
            return Err((
                ReasonCode::Stale,
                format!(
                    "issued {:.1} ms ago, older than ipc.command_max_age_s = {:.1} ms",
                    ms(age),
                    ms(self.max_age_ns)
                ),
            ));
        }
        let horizon = now_ns.saturating_sub(self.max_age_ns.saturating_add(FUTURE_TOLERANCE_NS));
        self.senders.retain(|_, log| {
            while log.ids.front().is_some_and(|&(_, t)| t < horizon) {
                log.ids.pop_front();
            }
            !log.ids.is_empty() || log.last_issued_ns >= horizon
        });
        let key: SenderKey = (cmd.origin, (cmd.request_id >> 32) as u32);
        if !self.senders.contains_key(&key) && self.senders.len() >= MAX_SENDERS {
            return Err((ReasonCode::Busy, format!("more than {MAX_SENDERS} command senders within the age limit")));
        }
        let log = self.senders.entry(key).or_default();
        if log.ids.iter().any(|&(id, _)| id == cmd.request_id) {
            return Err((ReasonCode::Replayed, format!("request id {:#x} was already answered", cmd.request_id)));
        }
        if issued < log.last_issued_ns {
            return Err((
                ReasonCode::Replayed,
                format!(
                    "issued {:.1} ms before the last command accepted from this sender",
                    ms(log.last_issued_ns - issued)
                ),
            ));
        }
        if log.ids.len() >= MAX_IDS_PER_SENDER {
            log.ids.pop_front();
        }
        log.ids.push_back((cmd.request_id, issued));
        log.last_issued_ns = issued;
        Ok(())
    }
}

/// The bus thread's view of the joints, used to validate commands and build laws.
pub struct CommandDesk {
    joints: Vec<JointConfig>,
    active: Vec<ControllerKind>,
    period: f64,
    freshness: Freshness,
}

/// A validated command, or why not. Gains changes carry the joint config to commit once the
/// control thread accepted.
#[allow(clippy::large_enum_variant)] // lives for one request on the bus thread
pub enum Decision {
    /// Valid: hand this to the control thread (and commit this once it accepted).
    Forward(RtCommand, Option<Commit>),
    /// Refused: the reply's reason code and text.
    Reject(ReasonCode, String),
    /// Valid save-gains: write [`CommandDesk::joints`] to the gains file.
    Save,
    /// Valid get-gains: send these (one per joint asked for), then accept.
    Gains(Vec<ipc::JointGains>),
}

/// What the desk records once the control thread accepted a law change: joint, its new
/// configuration, its active law.
pub type Commit = (usize, JointConfig, ControllerKind);

impl CommandDesk {
    /// A desk for the joints of `config`, as exod starts.
    pub fn new(config: &Config) -> Self {
        CommandDesk {
            joints: config.joints.clone(),
            active: config.joints.iter().map(|j| j.controller.into()).collect(),
            period: config.control_loop.control_dt(),
            freshness: Freshness::new(config.ipc.command_max_age_s),
        }
    }

    /// Every joint's configuration as the accepted commands left it (the gains file's content).
    pub fn joints(&self) -> &[JointConfig] {
        &self.joints
    }

    /// Joint `j`'s gains of every law as the accepted commands left them, and its active law:
    /// the answer to a get-gains `request_id` among `joint_count` joints.
    fn joint_gains(&self, j: usize, joint_count: u8, request_id: u64) -> ipc::JointGains {
        let mut out = ipc::JointGains::new(request_id, j as u8, joint_count, wire_controller(self.active[j]));
        let mut laws = ControllerKind::ALL;
        laws.sort_by_key(|&k| wire_controller(k).to_raw());
        for law in laws {
            for &id in law_gains(law) {
                // 18 gains in 20 slots (`every_law_s_gains_fit_one_packet`).
                let _ = out.push(wire_controller(law), id, gain(&self.joints[j], id, law));
            }
        }
        out
    }

    /// Record a law change the control thread accepted: the joint's configuration and active
    /// law are what later commands are validated against.
    pub fn commit(&mut self, (j, cfg, kind): Commit) {
        self.joints[j] = cfg;
        self.active[j] = kind;
    }

    /// The one joint a law command (set-controller, set-gains) addresses: an index that exists.
    fn law_joint(&self, cmd: &ipc::Command) -> Result<usize, (ReasonCode, String)> {
        let j = cmd.joint as usize;
        if cmd.joint == ipc::ALL_JOINTS {
            Err((ReasonCode::BadJoint, "this command addresses one joint's law: give its index, not all".into()))
        } else if j < self.joints.len() {
            Ok(j)
        } else {
            Err((ReasonCode::BadJoint, format!("joint {} does not exist (0..{})", cmd.joint, self.joints.len())))
        }
    }

    /// The joints of a command that acts on every joint at once (enable, disable, the
    /// trajectory, reset-fault): all of them, or the one joint of a one-joint rig.
    fn every_joint(&self, cmd: &ipc::Command) -> Result<(), (ReasonCode, String)> {
        let n = self.joints.len();
        match cmd.joint {
            ipc::ALL_JOINTS => Ok(()),
            j if usize::from(j) >= n => Err((ReasonCode::BadJoint, format!("joint {j} does not exist (0..{n})"))),
            _ if n == 1 => Ok(()),
            j => Err((
                ReasonCode::BadJoint,
                format!(
                    "{} acts on all {n} joints together: give all, not joint {j}",
                    cmd.kind().map_or("this command", |k| k.name())
                ),
            )),
        }
    }

    /// A start-exercise command checked against its patient envelope and the joint's
    /// `[joint.limits]` (docs/exercise.md): the envelope within the rig's limits, the targets
    /// [`EXERCISE_TARGET_MARGIN_DEG`] inside the envelope's range, the peak speed within
    /// [`EXERCISE_SPEED_SHARE`] of its maximum; the parameters in bounds. Where the knee is now
    /// is the control thread's to check.
    fn exercise(&self, cmd: &ipc::Command) -> Result<ExerciseRequest, (ReasonCode, String)> {
        let n = self.joints.len();
        let i = match cmd.joint {
            ipc::ALL_JOINTS if n == 1 => 0,
            j if usize::from(j) < n => usize::from(j),
            j => return Err((ReasonCode::BadJoint, format!("an exercise runs on one joint: {j} is none of 0..{n}"))),
        };
        let x = &cmd.exercise;
        let w = &x.envelope;
        let values = [x.from_rad, x.to_rad, x.period_s, x.hold_s];
        if !values
            .iter()
            .chain(&[w.rom_min_rad, w.rom_max_rad, w.max_speed_rad_s, w.max_interaction_torque_nm])
            .all(|v| v.is_finite())
        {
            return Err((ReasonCode::NotFinite, "an exercise or envelope value is not a finite number".into()));
        }
        let profile = match x.profile() {
            Ok(ipc::ExerciseProfile::MinimumJerk) => Profile::MinimumJerk,
            Ok(ipc::ExerciseProfile::Cosine) => Profile::Cosine,
            Err(e) => return Err((ReasonCode::UnknownCommand, format!("profile: {e}"))),
        };
        let bound = |ok: bool, text: String| if ok { Ok(()) } else { Err((ReasonCode::OutOfBounds, text)) };
        bound(
            (1..=EXERCISE_MAX_REPETITIONS).contains(&x.repetitions),
            format!("repetitions {} outside 1..={EXERCISE_MAX_REPETITIONS}", x.repetitions),
        )?;
        bound(
            (EXERCISE_MIN_PERIOD_S..=EXERCISE_MAX_TIME_S).contains(&x.period_s),
            format!("period {} s outside {EXERCISE_MIN_PERIOD_S}..={EXERCISE_MAX_TIME_S} s", x.period_s),
        )?;
        bound(
            (0.0..=EXERCISE_MAX_TIME_S).contains(&x.hold_s),
            format!("hold {} s outside 0..={EXERCISE_MAX_TIME_S} s", x.hold_s),
        )?;
        let deg = f64::to_degrees;
        bound(
            deg((x.to_rad - x.from_rad).abs()) >= EXERCISE_MIN_SPAN_DEG,
            format!("the targets are less than {EXERCISE_MIN_SPAN_DEG}° apart"),
        )?;
        let j = &self.joints[i];
        let rig = Limits::from_config(&j.limits, j.model.stiffness);
        let envelope = Envelope {
            rom: (w.rom_min_rad, w.rom_max_rad),
            max_speed: w.max_speed_rad_s,
            max_interaction_torque: w.max_interaction_torque_nm,
        };
        if let Some(text) = rig.envelope_refusal(&envelope) {
            return Err((ReasonCode::EnvelopeOutsideLimits, text));
        }
        let margin = EXERCISE_TARGET_MARGIN_DEG.to_radians();
        let (lo, hi) = (envelope.rom.0 + margin, envelope.rom.1 - margin);
        for (name, q) in [("from", x.from_rad), ("to", x.to_rad)] {
            if !(lo..=hi).contains(&q) {
                return Err((
                    ReasonCode::OutsideEnvelope,
                    format!(
                        "{name} {:.1}° outside the envelope's {:.1}..{:.1}° less {EXERCISE_TARGET_MARGIN_DEG}° each side",
                        deg(q),
                        deg(envelope.rom.0),
                        deg(envelope.rom.1)
                    ),
                ));
            }
        }
        let plan = Plan {
            from: x.from_rad,
            to: x.to_rad,
            period: x.period_s,
            hold: x.hold_s,
            repetitions: x.repetitions,
            profile,
        };
        let allowed = EXERCISE_SPEED_SHARE * envelope.max_speed;
        if plan.peak_speed() > allowed {
            return Err((
                ReasonCode::OutsideEnvelope,
                format!(
                    "peak speed {:.1}°/s above {:.0} % of the envelope's {:.1}°/s: a longer period",
                    deg(plan.peak_speed()),
                    EXERCISE_SPEED_SHARE * 100.0,
                    deg(envelope.max_speed)
                ),
            ));
        }
        Ok(ExerciseRequest { joint: i as u8, plan, envelope, limits: rig.with_envelope(&envelope), wire: *x })
    }

    /// Validate `cmd`, taken at exod's monotonic `now_ns`.
    pub fn decide(&mut self, cmd: &ipc::Command, now_ns: u64) -> Decision {
        match self.check(cmd, now_ns) {
            Ok(d) => d,
            Err((reason, text)) => Decision::Reject(reason, text),
        }
    }

    fn check(&mut self, cmd: &ipc::Command, now_ns: u64) -> Result<Decision, (ReasonCode, String)> {
        let kind = cmd.kind();
        // Stop and disable only take torque away (stop as a ramp, never a drop): they must work
        // however late, often, or from whatever build they arrive, as long as they decode.
        let toward_safety = matches!(kind, Ok(CommandKind::Stop | CommandKind::Disable));
        if !toward_safety && !cmd.has_current_protocol() {
            return Err((
                ReasonCode::ProtocolMismatch,
                format!("protocol {} (exod speaks {})", cmd.protocol_version, ipc::PROTOCOL_VERSION),
            ));
        }
        let kind = kind.map_err(|e| (ReasonCode::UnknownCommand, e.to_string()))?;
        if !toward_safety {
            self.freshness.check(cmd, now_ns)?;
        }
        self.build(kind, cmd)
    }

    /// A command the live desk admitted, again (`exod replay`): validated and built as
    /// [`CommandDesk::decide`] does, without its protocol, age and replay checks, which were
    /// the live command's and passed.
    pub fn rebuild(&mut self, cmd: &ipc::Command) -> Decision {
        let built =
            cmd.kind().map_err(|e| (ReasonCode::UnknownCommand, e.to_string())).and_then(|k| self.build(k, cmd));
        built.unwrap_or_else(|(reason, text)| Decision::Reject(reason, text))
    }

    /// What `cmd` of `kind` becomes: validated against the joints and bounds, laws built.
    fn build(&mut self, kind: CommandKind, cmd: &ipc::Command) -> Result<Decision, (ReasonCode, String)> {
        let forward = |c| Ok(Decision::Forward(c, None));
        match kind {
            // Stop stops everything whatever its joint field says. A supervisor's stop is made a
            // protective stop by its role, never by its origin text (run/command_port.rs).
            CommandKind::Stop => forward(RtCommand::Stop),
            CommandKind::Enable => self.every_joint(cmd).and(forward(RtCommand::Enable)),
            CommandKind::Disable => self.every_joint(cmd).and(forward(RtCommand::Disable)),
            CommandKind::StartTrajectory => self.every_joint(cmd).and(forward(RtCommand::StartTrajectory)),
            CommandKind::StopTrajectory => self.every_joint(cmd).and(forward(RtCommand::StopTrajectory)),
            CommandKind::ResetFault => self.every_joint(cmd).and(forward(RtCommand::ResetFault)),
            CommandKind::Watch => Err((ReasonCode::UnknownCommand, "watch is answered by the command socket".into())),
            CommandKind::SaveGains => Ok(Decision::Save),
            CommandKind::StartIdentification => {
                let j = self.law_joint(cmd)?;
                let p = identification_params(&self.joints[j], cmd.excitation_amplitude_nm, cmd.excitation_duration_s)
                    .map_err(|text| (ReasonCode::OutOfBounds, text))?;
                let excitation = Excitation::new(p, self.period);
                forward(RtCommand::StartIdentification { joint: j as u8, excitation })
            }
            CommandKind::StartExercise => {
                self.exercise(cmd).map(|x| Decision::Forward(RtCommand::StartExercise(x), None))
            }
            CommandKind::PauseExercise => self.every_joint(cmd).and(forward(RtCommand::PauseExercise)),
            CommandKind::ResumeExercise => self.every_joint(cmd).and(forward(RtCommand::ResumeExercise)),
            CommandKind::StopExercise => self.every_joint(cmd).and(forward(RtCommand::StopExercise)),
            CommandKind::GetGains => {
                let n = self.joints.len();
                let asked =
                    if cmd.joint == ipc::ALL_JOINTS { 0..n } else { self.law_joint(cmd)?..usize::from(cmd.joint) + 1 };
                let count = asked.len() as u8;
                Ok(Decision::Gains(asked.map(|j| self.joint_gains(j, count, cmd.request_id)).collect()))
            }
            CommandKind::SetController => {
                let j = self.law_joint(cmd)?;
                let kind = match cmd.controller() {
                    Ok(ipc::Controller::Pd) => ControllerKind::Pd,
                    Ok(ipc::Controller::Smc) => ControllerKind::Smc,
                    Ok(ipc::Controller::SmcBl) => ControllerKind::SmcBl,
                    Ok(ipc::Controller::Sosmcc) => ControllerKind::Sosmcc,
                    Err(e) => return Err((ReasonCode::UnknownCommand, e.to_string())),
                };
                let law = self.joints[j].build(kind, self.period);
                Ok(Decision::Forward(
                    RtCommand::SetLaw { joint: j as u8, law, gains: GainChanges::default() },
                    Some((j, self.joints[j].clone(), kind)),
                ))
            }
            CommandKind::SetGains => {
                let j = self.law_joint(cmd)?;
                if cmd.gains().is_empty() {
                    return Err((ReasonCode::OutOfBounds, "no gains given".into()));
                }
                let mut next = self.joints[j].clone();
                let active = self.active[j];
                let mut changes = GainChanges::default();
                let mut owner = None;
                for (n, g) in cmd.gains().iter().enumerate() {
                    let id = g.id().map_err(|e| (ReasonCode::UnknownCommand, e.to_string()))?;
                    if cmd.gains()[..n].iter().any(|earlier| earlier.id == g.id) {
                        return Err((ReasonCode::Malformed, format!("{} given twice in one command", id.name())));
                    }
                    if !g.value.is_finite() {
                        return Err((
                            ReasonCode::NotFinite,
                            format!("{} = {} is not a finite number", id.name(), g.value),
                        ));
                    }
                    let law = gain_owner(id, active);
                    if owner.is_some_and(|o| o != law) {
                        return Err((
                            ReasonCode::OutOfBounds,
                            format!(
                                "{} is a gain of {}, the others of {}: one law per command",
                                id.name(),
                                law.name(),
                                owner.map_or("", |o: ControllerKind| o.name())
                            ),
                        ));
                    }
                    owner = Some(law);
                    let old = set_gain(&mut next, id, law, g.value);
                    // cmd.gains() holds at most MAX_GAINS_PER_COMMAND, as many as fit.
                    let _ = changes.push(GainChange { id: id.to_raw(), old, new: g.value });
                }
                let Some(kind) = owner else {
                    return Err((ReasonCode::OutOfBounds, "no gains given".into()));
                };
                // Every law's gains go through exo-control's checker before they apply: the
                // documented bounds, and stability on the nominal model.
                if let Err(text) = next.check(kind, self.period) {
                    let reason =
                        if text.starts_with("bounds") { ReasonCode::OutOfBounds } else { ReasonCode::GainCheckFailed };
                    return Err((reason, format!("{} gains: {text}", kind.name())));
                }
                if let Err((key, text)) = next.validate(self.period) {
                    return Err((ReasonCode::OutOfBounds, format!("{key}: {text}")));
                }
                let law = next.build(kind, self.period);
                Ok(Decision::Forward(
                    RtCommand::SetLaw { joint: j as u8, law, gains: changes },
                    Some((j, next, active)),
                ))
            }
        }
    }
}

/// The identification experiment `exoctl start-identification` asks for on joint `j`: the
/// chirp's amplitude `amplitude_nm` (0: [`excitation::DEFAULT_AMPLITUDE_NM`]), at most a
/// [`excitation::MAX_AMPLITUDE_FRACTION`] of the joint's torque limit (the rest is the hold's),
/// over `duration_s` (0: [`excitation::DEFAULT_DURATION_S`]), at most
/// [`excitation::MAX_DURATION_S`]; the band and the hold are exo-control's
/// ([`ExcitationParams::standard`]).
pub fn identification_params(j: &JointConfig, amplitude_nm: f64, duration_s: f64) -> Result<ExcitationParams, String> {
    let amplitude = if amplitude_nm == 0.0 { excitation::DEFAULT_AMPLITUDE_NM } else { amplitude_nm };
    let duration = if duration_s == 0.0 { excitation::DEFAULT_DURATION_S } else { duration_s };
    let max_amplitude = excitation::MAX_AMPLITUDE_FRACTION * j.torque_limit_nm;
    if !(amplitude > 0.0 && amplitude <= max_amplitude) {
        return Err(format!(
            "amplitude {amplitude} N·m: must be > 0 and at most {max_amplitude} N·m ({} of the joint's torque limit)",
            excitation::MAX_AMPLITUDE_FRACTION
        ));
    }
    let shortest = 2.0 * excitation::FADE_S;
    if !(duration > shortest && duration <= excitation::MAX_DURATION_S) {
        return Err(format!(
            "duration {duration} s: must be more than {shortest} s (the fades) and at most {} s",
            excitation::MAX_DURATION_S
        ));
    }
    Ok(ExcitationParams::standard(amplitude, duration))
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 1_000_000_000_000; // exod's monotonic now, ns
    const MS: u64 = 1_000_000;

    fn desk() -> CommandDesk {
        CommandDesk::new(&Config::default_config())
    }

    fn cmd(kind: CommandKind, origin: &str, id: u64, issued_ns: u64) -> ipc::Command {
        ipc::Command::new(kind).with_origin(origin).with_request_id(id).with_issued_ns(issued_ns)
    }

    fn reason(d: Decision) -> Option<(ReasonCode, String)> {
        match d {
            Decision::Forward(..) | Decision::Save | Decision::Gains(_) => None,
            Decision::Reject(r, t) => Some((r, t)),
        }
    }

    #[test]
    fn a_fresh_command_is_forwarded() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1 << 32 | 1, NOW - MS), NOW)).is_none());
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1 << 32 | 2, NOW), NOW)).is_none());
        // Exactly at the limit (0.25 s) is still in time.
        assert!(reason(d.decide(&cmd(CommandKind::Disable, "monitor", 7, NOW - 250 * MS), NOW)).is_none());
    }

    /// The audit trail: every gain of a set-gains command reaches the control thread with its
    /// old and new value, in command order (`set-gains 0 kp1=33 kd1=0.06 kp2=101`).
    #[test]
    fn set_gains_forwards_every_gain_with_its_old_and_new_value() {
        let mut d = desk();
        let mut c = cmd(CommandKind::SetGains, "exoctl", 1, NOW).with_joint(0);
        for (id, v) in [(GainId::Kp1, 33.0), (GainId::Kd1, 0.06), (GainId::Kp2, 101.0)] {
            c.push_gain(id, v).unwrap();
        }
        let Decision::Forward(RtCommand::SetLaw { joint, gains, .. }, Some(commit)) = d.decide(&c, NOW) else {
            panic!("set-gains was not forwarded as a law change");
        };
        assert_eq!(joint, 0);
        let got: Vec<(u16, f64, f64)> = gains.as_slice().iter().map(|g| (g.id, g.old, g.new)).collect();
        let pd = Config::default_config().joints[0].pd;
        assert_eq!(
            got,
            [
                (GainId::Kp1.to_raw(), pd.kp1, 33.0),
                (GainId::Kd1.to_raw(), pd.kd1, 0.06),
                (GainId::Kp2.to_raw(), pd.kp2, 101.0)
            ]
        );
        d.commit(commit);
        // The next change starts from the committed values, and the largest command one law
        // takes fits whole: SOSMCC's seven gains, set to what they are (the gain check still
        // holds). One law per command (`gains_of_two_laws_in_one_command_are_refused`): a
        // command with all MAX_GAINS_PER_COMMAND slots filled mixes laws and is refused.
        let sos = d.joints[0].sosmcc;
        let full = [
            (GainId::K1, sos.k1),
            (GainId::K2, sos.k2),
            (GainId::K3, sos.k3),
            (GainId::SurfaceZ, sos.z),
            (GainId::SurfaceOmegaP, sos.omega_p),
            (GainId::ObserverBandwidth1, sos.observer_unmatched.bandwidth),
            (GainId::ObserverBandwidth2, sos.observer_matched.bandwidth),
        ];
        assert_eq!(full.len(), ipc::MAX_GAINS_PER_COMMAND - 1);
        let mut c = cmd(CommandKind::SetGains, "exoctl", 2, NOW).with_joint(0);
        for (id, v) in full {
            c.push_gain(id, v).unwrap();
        }
        let Decision::Forward(RtCommand::SetLaw { gains, .. }, _) = d.decide(&c, NOW) else { panic!("not forwarded") };
        let got: Vec<(u16, f64)> = gains.as_slice().iter().map(|g| (g.id, g.new)).collect();
        assert_eq!(got, full.map(|(id, v)| (id.to_raw(), v)));
        assert_eq!((gains.as_slice()[0].old, gains.as_slice()[6].old), (sos.k1, sos.observer_matched.bandwidth));
        // The PD's committed value is where its next change starts.
        let mut c = cmd(CommandKind::SetGains, "exoctl", 4, NOW).with_joint(0);
        c.push_gain(GainId::Kp1, 33.5).unwrap();
        let decision = d.decide(&c, NOW);
        let Decision::Forward(RtCommand::SetLaw { gains, .. }, _) = decision else { panic!("{:?}", reason(decision)) };
        assert_eq!(gains.as_slice()[0].old, 33.0);
        // A controller switch carries no gains (its event is controller_changed).
        let sw = cmd(CommandKind::SetController, "exoctl", 3, NOW).with_joint(0).with_controller(ipc::Controller::Pd);
        let Decision::Forward(RtCommand::SetLaw { gains, .. }, _) = d.decide(&sw, NOW) else { panic!("not forwarded") };
        assert!(gains.as_slice().is_empty());
    }

    #[test]
    fn a_stale_command_is_rejected_with_its_age() {
        let mut d = desk();
        let (r, text) = reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1, NOW - 1_000 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("1000.0 ms ago") && text.contains("command_max_age_s"), "{text}");
        let (r, _) = reason(d.decide(&cmd(CommandKind::SetController, "m", 2, NOW - 251 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
    }

    #[test]
    fn an_unstamped_command_is_stale() {
        let mut d = desk();
        let (r, text) = reason(d.decide(&ipc::Command::new(CommandKind::Enable), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("not stamped"), "{text}");
    }

    #[test]
    fn a_command_from_the_future_is_rejected_beyond_the_tolerance() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "a", 1, NOW + FUTURE_TOLERANCE_NS), NOW)).is_none());
        let (r, text) = reason(d.decide(&cmd(CommandKind::Enable, "a", 2, NOW + 5 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("future"), "{text}");
    }

    #[test]
    fn a_replayed_request_id_is_rejected_even_if_fresh() {
        let mut d = desk();
        let c = cmd(CommandKind::Enable, "exoctl", 5 << 32 | 1, NOW - 10 * MS);
        assert!(reason(d.decide(&c, NOW)).is_none());
        let (r, text) = reason(d.decide(&c, NOW + MS)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        assert!(text.contains("already answered"), "{text}");
        // The same id with a newer stamp is still a replay.
        let (r, _) = reason(d.decide(&c.with_issued_ns(NOW), NOW + MS)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        // A rejected command's id is remembered too: a replay of it is refused as a replay.
        let mut bad = cmd(CommandKind::SetGains, "exoctl", 5 << 32 | 2, NOW).with_joint(0);
        bad.push_gain(ipc::GainId::K1, f64::NAN).unwrap();
        assert_eq!(reason(d.decide(&bad, NOW)).unwrap().0, ReasonCode::NotFinite);
        assert_eq!(reason(d.decide(&bad, NOW)).unwrap().0, ReasonCode::Replayed);
    }

    #[test]
    fn a_command_older_than_the_last_accepted_from_its_sender_is_a_replay() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 9 << 32 | 2, NOW - 5 * MS), NOW)).is_none());
        let (r, text) =
            reason(d.decide(&cmd(CommandKind::StartTrajectory, "exoctl", 9 << 32 | 1, NOW - 20 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        assert!(text.contains("before the last command"), "{text}");
        // Another sender instance (another pid) with the same origin is ordered on its own, and
        // so is another origin.
        let other_pid = cmd(CommandKind::StartTrajectory, "exoctl", 8 << 32 | 1, NOW - 20 * MS);
        assert!(reason(d.decide(&other_pid, NOW)).is_none());
        let other_origin = cmd(CommandKind::StartTrajectory, "monitor", 9 << 32 | 1, NOW - 20 * MS);
        assert!(reason(d.decide(&other_origin, NOW)).is_none());
    }

    /// Stop and disable only take torque away: no age, replay or protocol version refuses them
    /// (a stop with a joint field set stops everything all the same). Everything else with
    /// another protocol version is refused.
    #[test]
    fn stop_and_disable_are_never_refused_for_age_replay_or_protocol() {
        let mut d = desk();
        for kind in [CommandKind::Stop, CommandKind::Disable] {
            let old = cmd(kind, "exo-supervisor", 3, NOW - 10_000 * MS);
            for _ in 0..3 {
                assert!(reason(d.decide(&old, NOW)).is_none(), "{kind} 10 s old, repeated");
            }
            assert!(reason(d.decide(&ipc::Command::new(kind), NOW)).is_none(), "{kind} unstamped");
            let mut other = cmd(kind, "exoctl", 4, NOW);
            other.protocol_version = ipc::PROTOCOL_VERSION + 1;
            assert!(reason(d.decide(&other, NOW)).is_none(), "{kind} from protocol {}", other.protocol_version);
            let future = cmd(kind, "exoctl", 5, NOW + 10_000 * MS);
            assert!(reason(d.decide(&future, NOW)).is_none(), "{kind} from the future");
        }
        assert!(reason(d.decide(&cmd(CommandKind::Stop, "exoctl", 6, NOW).with_joint(9), NOW)).is_none());
        let mut enable = cmd(CommandKind::Enable, "exoctl", 7, NOW);
        enable.protocol_version = 1;
        assert_eq!(reason(d.decide(&enable, NOW)).unwrap().0, ReasonCode::ProtocolMismatch);
    }

    /// A joint that does not exist is refused by every command that carries one; the commands
    /// that act on every joint at once take `all` (or the only joint of a one-joint rig);
    /// set-controller and set-gains take one existing joint, not `all`.
    #[test]
    fn every_command_checks_its_joint() {
        let mut d = desk();
        let mut id = 0;
        let mut send = |d: &mut CommandDesk, kind, joint| {
            id += 1;
            let mut c = cmd(kind, "exoctl", id, NOW).with_joint(joint).with_controller(ipc::Controller::Pd);
            if kind == CommandKind::SetGains {
                c.push_gain(GainId::Kp1, 30.0).unwrap();
            }
            reason(d.decide(&c, NOW))
        };
        for kind in [
            CommandKind::Enable,
            CommandKind::Disable,
            CommandKind::StartTrajectory,
            CommandKind::StopTrajectory,
            CommandKind::ResetFault,
        ] {
            let (r, text) = send(&mut d, kind, 5).expect("joint 5 on a one-joint rig");
            assert_eq!(r, ReasonCode::BadJoint, "{kind}");
            assert!(text.contains("joint 5 does not exist"), "{kind}: {text}");
            assert!(send(&mut d, kind, ipc::ALL_JOINTS).is_none(), "{kind} all");
            assert!(send(&mut d, kind, 0).is_none(), "{kind} 0: the only joint");
        }
        for kind in [CommandKind::SetController, CommandKind::SetGains] {
            let (r, text) = send(&mut d, kind, ipc::ALL_JOINTS).expect("all");
            assert_eq!(r, ReasonCode::BadJoint, "{kind}");
            assert!(text.contains("one joint"), "{kind}: {text}");
            assert_eq!(send(&mut d, kind, 1).unwrap().0, ReasonCode::BadJoint, "{kind} 1");
            assert!(send(&mut d, kind, 0).is_none(), "{kind} 0");
        }
        // Two joints: a command that acts on both says so instead of pretending to act on one.
        let mut cfg = Config::default_config();
        cfg.joints.push(cfg.joints[0].clone());
        let mut two = CommandDesk::new(&cfg);
        let (r, text) = send(&mut two, CommandKind::Enable, 1).unwrap();
        assert_eq!(r, ReasonCode::BadJoint);
        assert!(text.contains("acts on all 2 joints together"), "{text}");
        assert!(send(&mut two, CommandKind::Enable, ipc::ALL_JOINTS).is_none());
        assert!(send(&mut two, CommandKind::SetController, 1).is_none());
    }

    #[test]
    fn a_gain_given_twice_is_malformed() {
        let mut d = desk();
        let mut c = cmd(CommandKind::SetGains, "exoctl", 1, NOW).with_joint(0);
        c.push_gain(GainId::Kp1, 30.0).unwrap();
        c.push_gain(GainId::Kd1, 0.05).unwrap();
        c.push_gain(GainId::Kp1, 31.0).unwrap();
        let (r, text) = reason(d.decide(&c, NOW)).unwrap();
        assert_eq!(r, ReasonCode::Malformed);
        assert!(text.contains("kp1 given twice"), "{text}");
    }

    #[test]
    fn the_memory_of_senders_is_bounded_and_forgotten_after_the_age_limit() {
        let mut d = desk();
        for i in 0..2000u64 {
            let c = cmd(CommandKind::Enable, &format!("s{i}"), 1, NOW);
            let r = reason(d.decide(&c, NOW));
            if i < MAX_SENDERS as u64 {
                assert!(r.is_none());
            } else {
                assert_eq!(r.unwrap().0, ReasonCode::Busy);
            }
        }
        assert_eq!(d.freshness.senders.len(), MAX_SENDERS);
        // A second later all of them are past the age limit and forgotten.
        let later = NOW + 1_000 * MS;
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "new", 1, later), later)).is_none());
        assert_eq!(d.freshness.senders.len(), 1);
        // Many ids from one sender: the log stays bounded, ordering still catches old stamps.
        for n in 0..500u64 {
            let _ = d.decide(&cmd(CommandKind::Enable, "busy", n, later + n), later + n);
        }
        assert!(d.freshness.senders.values().all(|l| l.ids.len() <= MAX_IDS_PER_SENDER));
        assert_eq!(
            reason(d.decide(&cmd(CommandKind::Enable, "busy", 3, later + 3), later + 500)).unwrap().0,
            ReasonCode::Replayed
        );
    }

    fn set_gains(d: &mut CommandDesk, id: u64, gains: &[(GainId, f64)]) -> Decision {
        let mut c = cmd(CommandKind::SetGains, "exoctl", 7 << 32 | id, NOW).with_joint(0);
        for &(g, v) in gains {
            c.push_gain(g, v).unwrap();
        }
        d.decide(&c, NOW)
    }

    /// Every law's gains go through the checker: out of their documented bounds (kp2 = 10⁴,
    /// k_s = 10¹⁰) refused as out of bounds, inside them but unstable on the nominal model
    /// (kp2 = 4900, a sampled loop pole outside the unit circle) or failing eq. 25 refused by the
    /// checker, a good set forwarded to the law it belongs to.
    #[test]
    fn every_law_s_gains_are_checked() {
        let mut d = desk();
        let (r, text) = reason(set_gains(&mut d, 1, &[(GainId::Kp2, 1e4)])).unwrap();
        assert_eq!(r, ReasonCode::OutOfBounds, "{text}");
        assert!(text.contains("pd gains") && text.contains("kp2"), "{text}");
        let (r, text) = reason(set_gains(&mut d, 2, &[(GainId::Kp2, 4900.0)])).unwrap();
        assert_eq!(r, ReasonCode::GainCheckFailed, "{text}");
        assert!(text.contains("closed loop"), "{text}");
        let (r, text) = reason(set_gains(&mut d, 3, &[(GainId::Ks, 1e10)])).unwrap();
        assert!(matches!(r, ReasonCode::OutOfBounds | ReasonCode::GainCheckFailed), "{text}");
        assert!(text.contains("smc gains"), "{text}");
        let (r, text) = reason(set_gains(&mut d, 4, &[(GainId::K1, 1.0)])).unwrap();
        assert_eq!(r, ReasonCode::GainCheckFailed, "{text}");
        assert!(text.contains("eq. 25"), "{text}");
        let kp1 = Config::default_config().joints[0].pd.kp1;
        match set_gains(&mut d, 5, &[(GainId::Kp1, kp1 * 1.1)]) {
            Decision::Forward(RtCommand::SetLaw { law, gains, .. }, Some(commit)) => {
                assert_eq!(law.kind(), ControllerKind::Pd, "a PD gain builds the PD, not the active law");
                assert_eq!(gains.as_slice(), [GainChange { id: GainId::Kp1.to_raw(), old: kp1, new: kp1 * 1.1 }]);
                assert_eq!(commit.2, ControllerKind::Sosmcc, "the active law stays");
            }
            _ => panic!("a good PD gain is forwarded"),
        }
    }

    /// One command changes one law's gains: a PD and a SOSMCC gain together are refused.
    #[test]
    fn gains_of_two_laws_in_one_command_are_refused() {
        let mut d = desk();
        let (r, text) = reason(set_gains(&mut d, 1, &[(GainId::Kp1, 4.0), (GainId::K2, 1e5)])).unwrap();
        assert_eq!(r, ReasonCode::OutOfBounds);
        assert!(text.contains("one law per command"), "{text}");
    }

    /// Every gain a law lists is one `gain_owner` gives that law when it is active: the gains
    /// file and set-gains address the same slots.
    #[test]
    fn each_law_lists_the_gains_a_command_sets_on_it() {
        for kind in ControllerKind::ALL {
            for &id in law_gains(kind) {
                assert_eq!(gain_owner(id, kind), kind, "{} of {}", id.name(), kind.name());
            }
        }
        let listed: usize = ControllerKind::ALL.iter().map(|&k| law_gains(k).len()).sum();
        assert_eq!(listed, 18, "7 SOSMCC, 4 PD, 3 SMC, 4 SMC-BL");
        let mut j = Config::default_config().joints[0].clone();
        set_gain(&mut j, GainId::SurfaceZ, ControllerKind::SmcBl, 0.5);
        assert_eq!(gain(&j, GainId::SurfaceZ, ControllerKind::SmcBl), 0.5);
        assert_ne!(gain(&j, GainId::SurfaceZ, ControllerKind::Smc), 0.5, "SMC's surface is its own");
    }

    /// get-gains answers every law's gains of a joint as accepted commands left them (not the
    /// configuration's), with the active law; `all` answers every joint, a joint that does not
    /// exist is refused.
    #[test]
    fn get_gains_answers_every_law_s_accepted_gains_and_the_active_law() {
        let mut d = desk();
        let get = |d: &mut CommandDesk, id: u64, joint: u8| {
            d.decide(&cmd(CommandKind::GetGains, "exoctl", id, NOW).with_joint(joint), NOW)
        };
        let Decision::Gains(before) = get(&mut d, 1, 0) else { panic!("get-gains 0 is answered") };
        assert_eq!(before.len(), 1);
        let g = before[0];
        assert_eq!((g.joint, g.joint_count, g.request_id, g.active()), (0, 1, 1, Ok(ipc::Controller::Sosmcc)));
        assert_eq!(g.gains().len(), 18, "every law's gains: 4 PD, 3 SMC, 7 SOSMCC, 4 SMC-BL");
        let cfg = &Config::default_config().joints[0];
        for law in ControllerKind::ALL {
            for &id in law_gains(law) {
                assert_eq!(g.value(wire_controller(law), id), Some(gain(cfg, id, law)), "{} {}", law.name(), id.name());
            }
        }
        let Decision::Forward(_, Some(commit)) = set_gains(&mut d, 2, &[(GainId::Kp1, 33.0)]) else { panic!() };
        let Decision::Gains(pending) = get(&mut d, 3, 0) else { panic!() };
        assert_eq!(pending[0].value(ipc::Controller::Pd, GainId::Kp1), Some(cfg.pd.kp1), "not accepted yet");
        d.commit(commit);
        let pd = cmd(CommandKind::SetController, "exoctl", 7 << 32 | 9, NOW)
            .with_joint(0)
            .with_controller(ipc::Controller::Pd);
        let Decision::Forward(_, Some(switch)) = d.decide(&pd, NOW) else { panic!("set-controller pd is forwarded") };
        d.commit(switch);
        let Decision::Gains(after) = get(&mut d, 4, ipc::ALL_JOINTS) else { panic!("get-gains all is answered") };
        assert_eq!(after[0].value(ipc::Controller::Pd, GainId::Kp1), Some(33.0));
        assert_eq!(after[0].active(), Ok(ipc::Controller::Pd));
        let (r, text) = reason(get(&mut d, 5, 3)).unwrap();
        assert_eq!(r, ReasonCode::BadJoint, "{text}");
        // Two joints: `all` is one packet each, each saying how many there are.
        let mut cfg = Config::default_config();
        cfg.joints.push(cfg.joints[0].clone());
        let mut two = CommandDesk::new(&cfg);
        let Decision::Gains(both) = get(&mut two, 6, ipc::ALL_JOINTS) else { panic!() };
        assert_eq!(both.iter().map(|g| (g.joint, g.joint_count)).collect::<Vec<_>>(), [(0, 2), (1, 2)]);
        let Decision::Gains(second) = get(&mut two, 7, 1) else { panic!() };
        assert_eq!((second.len(), second[0].joint, second[0].joint_count), (1, 1, 1));
    }

    /// Every gain a command sets enters at least one row of its law's bounds table (what
    /// `exoctl params` shows), and an out-of-bounds value of a gain that is a row itself is
    /// refused as such.
    #[test]
    fn every_gain_has_its_bounds_in_the_checker_s_table() {
        for law in ControllerKind::ALL {
            for &id in law_gains(law) {
                assert!(exo_control::gains::bounds_of(law, id.name()).next().is_some(), "{} {}", law.name(), id.name());
            }
        }
        let mut d = desk();
        let kp2 = exo_control::gains::bounds_of(ControllerKind::Pd, "kp2").next().unwrap();
        let (r, text) = reason(set_gains(&mut d, 1, &[(GainId::Kp2, kp2.max * 1.01)])).unwrap();
        assert_eq!(r, ReasonCode::OutOfBounds, "{text}");
    }

    /// Every law's gains of a joint fit one packet.
    #[test]
    fn every_law_s_gains_fit_one_packet() {
        let listed: usize = ControllerKind::ALL.iter().map(|&k| law_gains(k).len()).sum();
        assert!(listed <= ipc::MAX_JOINT_GAINS, "{listed}");
    }

    /// The surface and reaching gains belong to the active sliding-mode law.
    #[test]
    fn shared_gain_ids_follow_the_active_law() {
        use ControllerKind::*;
        assert_eq!(gain_owner(GainId::SurfaceZ, Smc), Smc);
        assert_eq!(gain_owner(GainId::SurfaceZ, SmcBl), SmcBl);
        assert_eq!(gain_owner(GainId::SurfaceZ, Pd), Sosmcc);
        assert_eq!(gain_owner(GainId::Ks, SmcBl), SmcBl);
        assert_eq!(gain_owner(GainId::Ks, Sosmcc), Smc);
        assert_eq!(gain_owner(GainId::BoundaryLayer, Pd), SmcBl);
        assert_eq!(gain_owner(GainId::Kd2, Sosmcc), Pd);
    }
}
