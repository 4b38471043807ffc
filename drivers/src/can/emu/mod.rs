//! An emulated rig on the CAN side: per joint a CiA 402 drive (cyclic synchronous torque) and
//! a CiA 406 joint encoder, with the flexible-joint [`Plant`] between them. Pure: frames in,
//! frames out, time given by the caller — `exo-rig-sim` runs it on a SocketCAN interface, the
//! host tests run it behind a [`MemBus`](super::bus::MemBus).
//!
//! What it emulates, and how strictly:
//!
//! - NMT: boot-up after power-on, Reset node and Reset communication (the communication objects
//!   return to their power-on values: a master must reconfigure); Start, Stop, Pre-operational.
//!   SDO answers in Pre-operational and Operational only, PDOs in Operational only.
//! - SDO: expedited upload/download with access, size and CiA 301 PDO-configuration rules
//!   ([`od`]): mapping a valid PDO, or changing a valid PDO's COB-ID, is aborted.
//! - PDOs by the mapping the master configured: TPDOs of transmission type 1..=240 go out on
//!   SYNC (types 254/255, event-driven, are not emulated: such a TPDO stays quiet); RPDOs are
//!   taken at reception, their length checked (EMCY 0x8210 otherwise).
//! - CiA 402: the power state machine from the controlword (fault reset on the rising edge of
//!   bit 7 only), the statusword, 0x6060/0x6061 (0, 8, 9, 10 accepted; torque only in 10),
//!   target torque latched at SYNC and applied `actuation_delay_periods` SYNCs later, only in
//!   Operation enabled (leaving it drops every queued target).
//! - Heartbeat producer 0x1017 (power-on value configurable, 0 by default), and the drive's
//!   heartbeat consumer 0x1016:1: armed by the first heartbeat of the watched node; when it
//!   stops for the consumer time, the drive sends EMCY 0x8130 and reacts as its abort
//!   connection option 0x6007 says (power-on 1: fault; 2: Disable voltage; 3: quick stop).
//! - The drive's own limits: the applied torque is clamped to ±max torque 0x6072 (‰ of rated
//!   torque; power-on 32767, no limit); a quick stop (controlword, or 0x6007 = 3) ends as the
//!   quick stop option 0x605A says (0: Switch on disabled at once; 1..=4: after
//!   [`EmuOptions::stop_ramp_s`]; 5..=8: stays in Quick stop active), and a fault reaction lasts
//!   0 (0x605E = 0, power-on) or `stop_ramp_s` (a ramp). The torque itself drops to zero at
//!   once in either: the emulator models the states and their timing, not the deceleration.
//! - The plant: in lockstep it advances exactly one period per SYNC (deterministic); in real
//!   time it follows the clock given to [`RigEmulator::tick`].
//! - Fault injection ([`inject`]).

pub mod inject;
pub mod od;

use std::collections::VecDeque;

use serde::Serialize;

use self::inject::{InjectKind, Injection};
use self::od::{Access, Dir, Od};
use super::bus::MemPeer;
use super::config::CanRigConfig;
use crate::canopen::cia402::DriveState;
use crate::canopen::emcy::Emcy;
use crate::canopen::error_frame::ErrorClass;
use crate::canopen::nmt::{decode_command, encode_heartbeat, NmtCommand, NmtState, NmtTarget};
use crate::canopen::sdo::{
    decode_request, encode_download_ack, encode_server_abort, encode_upload_response, SdoData, SdoRequest, SdoSize,
    ABORT_BAD_COMMAND,
};
use crate::canopen::units::{Scaling, ScalingParams};
use crate::canopen::{classify, CanFrame, CobKind, NodeId, CAN_ERR_FLAG};
use crate::plant::{LoadParams, Plant, PlantParams, PlantTruth};

/// The `[plant]` section of a TOML document (an exod.toml); everything else in it is ignored.
pub fn plant_from_toml(text: &str) -> Result<PlantParams, String> {
    #[derive(serde::Deserialize)]
    struct Doc {
        plant: PlantParams,
    }
    let p = toml::from_str::<Doc>(text).map(|d| d.plant).map_err(|e| e.to_string())?;
    p.validate().map_err(|e| format!("[plant]: {e}"))?;
    Ok(p)
}

/// How the emulated rig runs.
#[derive(Clone, Debug, PartialEq)]
pub struct EmuOptions {
    /// Plant period per SYNC (lockstep) or integration step (real time), s.
    pub period_s: f64,
    /// Lockstep: the plant advances exactly one period per SYNC. Otherwise it follows the
    /// clock.
    pub lockstep: bool,
    /// SYNCs between a target torque's reception and its taking effect (>= 1).
    pub actuation_delay_periods: u32,
    /// Time from power-on or NMT reset to the boot-up message, s.
    pub boot_delay_s: f64,
    /// Power-on value of every node's heartbeat producer time 0x1017, ms (0: none).
    pub default_heartbeat_ms: u16,
    /// How long the drive's quick-stop and fault-reaction ramps last (0x605A 1..=4, 0x605E
    /// 1..=2), s.
    pub stop_ramp_s: f64,
    /// Timed faults.
    pub injections: Vec<Injection>,
}

impl Default for EmuOptions {
    fn default() -> Self {
        Self {
            period_s: 0.001,
            lockstep: true,
            actuation_delay_periods: 1,
            boot_delay_s: 0.005,
            default_heartbeat_ms: 0,
            stop_ramp_s: 0.05,
            injections: Vec::new(),
        }
    }
}

/// One emulated joint.
#[derive(Clone, Debug)]
pub struct EmuJointSpec {
    /// The drive's node id.
    pub drive: NodeId,
    /// The joint encoder's node id.
    pub encoder: NodeId,
    /// Wire units (the same as the master's, or deliberately not).
    pub scaling: ScalingParams,
    /// 0x6064 at θ = 0 (where the incremental motor encoder happened to start).
    pub motor_offset_increments: i32,
    /// The knee.
    pub plant: Plant,
}

impl EmuJointSpec {
    /// The joints of a `[rig.can]` config, each with a knee made of `plant` and `load`, at
    /// rest at `q0`.
    pub fn from_config(
        cfg: &CanRigConfig,
        plant: PlantParams,
        load: LoadParams,
        q0: f64,
        motor_offset_increments: i32,
    ) -> Result<Vec<Self>, String> {
        cfg.validate().map_err(|e| e.to_string())?;
        plant.validate().map_err(|e| format!("[plant]: {e}"))?;
        Ok(cfg
            .joints
            .iter()
            .filter_map(|j| {
                Some(Self {
                    drive: NodeId::new(j.drive_node)?,
                    encoder: NodeId::new(j.encoder_node)?,
                    scaling: j.scaling_params(),
                    motor_offset_increments: j.motor_offset_increments.unwrap_or(motor_offset_increments),
                    plant: Plant::new(plant, load, q0),
                })
            })
            .collect())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Drive(usize),
    Encoder(usize),
}

#[derive(Clone, Debug)]
struct Node {
    id: NodeId,
    kind: Kind,
    od: Od,
    /// `None` while initialising (between power-on/reset and boot-up).
    nmt: Option<NmtState>,
    boot_at: Option<u64>,
    hb_next: u64,
    sync_count: u64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Consumer {
    node: u8,
    time_ms: u16,
    armed: bool,
    last_ns: u64,
    tripped: bool,
}

#[derive(Clone, Debug)]
struct JointEmu {
    scaling: Scaling,
    motor_offset: i32,
    plant: Plant,
    state: DriveState,
    prev_cw: u16,
    queue: VecDeque<i16>,
    applied_pm: i16,
    consumer: Consumer,
    frozen: Option<u32>,
    /// `slip-encoder`: added to q in the joint encoder's reading, rad.
    slip: f64,
    /// Quick stop active ends in Switch on disabled at this time (0x605A 0..=4).
    quick_stop_until: Option<u64>,
    /// Fault reaction active ends in Fault at this time.
    fault_reaction_until: Option<u64>,
    summary: JointSummary,
}

/// Per joint, for the summary.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct JointSummary {
    /// Final q, rad.
    pub q: f64,
    /// Final θ, rad.
    pub theta: f64,
    /// Final CiA 402 state.
    pub state: String,
    /// Times the drive entered Operation enabled.
    pub enable_entries: u32,
    /// Times the drive faulted.
    pub faults: u32,
    /// Times the drive entered Quick stop active.
    pub quick_stops: u32,
    /// Fault resets the drive performed.
    pub fault_resets: u32,
    /// Largest |applied torque|, ‰.
    pub max_abs_torque_per_mille: u16,
    /// SYNCs at which a non-zero torque was applied outside Operation enabled (must be 0).
    pub torque_while_disabled: u32,
    /// RPDOs received.
    pub rpdos: u64,
}

/// Counters and the event log of a run.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct EmuSummary {
    /// SYNCs seen.
    pub syncs: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// SDO requests answered.
    pub sdo_requests: u64,
    /// SDO aborts sent.
    pub sdo_aborts: u64,
    /// TPDOs sent.
    pub tpdos: u64,
    /// Heartbeats sent.
    pub heartbeats: u64,
    /// EMCYs sent.
    pub emcys: u64,
    /// Error frames sent (bus-off, error-warning, error-passive emulation).
    pub error_frames: u64,
    /// TPDOs dropped by `drop-pdo` or `lossy` (not sent at all).
    pub tpdos_dropped: u64,
    /// TPDOs dropped by `lossy` alone.
    pub tpdos_lost: u64,
    /// TPDOs sent late by `delay-pdo`.
    pub tpdos_delayed: u64,
    /// Per joint.
    pub joints: Vec<JointSummary>,
    /// What happened, in order ("t=1.234 node 1: Switch on disabled -> Ready to switch on").
    pub events: Vec<String>,
}

/// The emulated rig. Feed it every frame on the bus ([`RigEmulator::on_frame`]) and call
/// [`RigEmulator::tick`] often (every millisecond or so); send what they push.
#[derive(Clone, Debug)]
pub struct RigEmulator {
    opts: EmuOptions,
    nodes: Vec<Node>,
    joints: Vec<JointEmu>,
    t0: Option<u64>,
    now: u64,
    syncs: u64,
    fired: Vec<bool>,
    ended: Vec<bool>,
    /// Per injection: the state of its loss generator (`lossy`).
    rng: Vec<u64>,
    /// TPDOs held back by `delay-pdo`: (due, producing node, frame), in order of sending.
    delayed: Vec<(u64, u8, CanFrame)>,
    summary: EmuSummary,
}

/// SplitMix64: a small, fast, well-mixed generator; deterministic per seed.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform draw in [0, 1).
fn uniform(state: &mut u64) -> f64 {
    (splitmix64(state) >> 11) as f64 / (1u64 << 53) as f64
}

fn state_name(s: DriveState) -> &'static str {
    match s {
        DriveState::NotReadyToSwitchOn => "Not ready to switch on",
        DriveState::SwitchOnDisabled => "Switch on disabled",
        DriveState::ReadyToSwitchOn => "Ready to switch on",
        DriveState::SwitchedOn => "Switched on",
        DriveState::OperationEnabled => "Operation enabled",
        DriveState::QuickStopActive => "Quick stop active",
        DriveState::FaultReactionActive => "Fault reaction active",
        DriveState::Fault => "Fault",
        DriveState::Unknown => "Unknown",
    }
}

/// The statusword a drive in `s` shows (remote bit set; voltage enabled when powered).
pub fn statusword_of(s: DriveState) -> u16 {
    match s {
        DriveState::NotReadyToSwitchOn => 0x0200,
        DriveState::SwitchOnDisabled => 0x0250,
        DriveState::ReadyToSwitchOn => 0x0231,
        DriveState::SwitchedOn => 0x0233,
        DriveState::OperationEnabled => 0x0237,
        DriveState::QuickStopActive => 0x0217,
        DriveState::FaultReactionActive => 0x021F,
        DriveState::Fault | DriveState::Unknown => 0x0218,
    }
}

fn drive_od(node: NodeId, rated_mnm: u32, default_hb: u16) -> Od {
    let n = u32::from(node.get());
    let mut od = Od::new();
    od.add(0x1000, 0, SdoSize::Four, Access::Const, false, 0x0002_0192);
    od.add(0x1001, 0, SdoSize::One, Access::Ro, false, 0);
    od.add(0x1016, 0, SdoSize::One, Access::Const, false, 1);
    od.add(0x1016, 1, SdoSize::Four, Access::Rw, false, 0);
    od.add(0x1017, 0, SdoSize::Two, Access::Rw, false, u32::from(default_hb));
    od.add_pdo(Dir::Rx, 1, 0x200 + n, 255, &[0x6040_0010]);
    od.add_pdo(Dir::Rx, 2, 0x8000_0300 + n, 255, &[]);
    od.add_pdo(Dir::Tx, 1, 0x4000_0180 + n, 255, &[0x6041_0010]);
    od.add_pdo(Dir::Tx, 2, 0xC000_0280 + n, 255, &[]);
    od.add(0x603F, 0, SdoSize::Two, Access::Ro, false, 0);
    od.add(0x6040, 0, SdoSize::Two, Access::Rw, true, 0);
    od.add(0x6041, 0, SdoSize::Two, Access::Ro, true, u32::from(statusword_of(DriveState::SwitchOnDisabled)));
    od.add(0x6060, 0, SdoSize::One, Access::Rw, true, 0);
    od.add(0x6061, 0, SdoSize::One, Access::Ro, true, 0);
    od.add(0x6064, 0, SdoSize::Four, Access::Ro, true, 0);
    od.add(0x606C, 0, SdoSize::Four, Access::Ro, true, 0);
    od.add(0x6071, 0, SdoSize::Two, Access::Rw, true, 0);
    od.add(0x6072, 0, SdoSize::Two, Access::Rw, false, 32767);
    od.add(0x6007, 0, SdoSize::Two, Access::Rw, false, 1);
    od.add(0x605A, 0, SdoSize::Two, Access::Rw, false, 2);
    od.add(0x605E, 0, SdoSize::Two, Access::Rw, false, 0);
    od.add(0x6076, 0, SdoSize::Four, Access::Ro, false, rated_mnm);
    od.add(0x6077, 0, SdoSize::Two, Access::Ro, true, 0);
    od
}

fn encoder_od(node: NodeId, default_hb: u16) -> Od {
    let n = u32::from(node.get());
    let mut od = Od::new();
    od.add(0x1000, 0, SdoSize::Four, Access::Const, false, 0x0001_0196);
    od.add(0x1001, 0, SdoSize::One, Access::Ro, false, 0);
    od.add(0x1017, 0, SdoSize::Two, Access::Rw, false, u32::from(default_hb));
    od.add_pdo(Dir::Tx, 1, 0x4000_0180 + n, 255, &[0x6004_0020]);
    od.add_pdo(Dir::Tx, 2, 0xC000_0280 + n, 255, &[]);
    od.add(0x6004, 0, SdoSize::Four, Access::Ro, true, 0);
    od
}

impl RigEmulator {
    /// An emulated rig of `joints`; every node powers on at the first call (boot-up after
    /// `boot_delay_s`).
    pub fn new(joints: Vec<EmuJointSpec>, opts: EmuOptions) -> Result<Self, String> {
        if !(opts.period_s.is_finite() && opts.period_s > 0.0 && opts.period_s <= 1.0) {
            return Err(format!("period {} s must be in (0, 1]", opts.period_s));
        }
        if !(opts.stop_ramp_s.is_finite() && (0.0..=10.0).contains(&opts.stop_ramp_s)) {
            return Err(format!("stop ramp {} s must be in [0, 10]", opts.stop_ramp_s));
        }
        let mut nodes = Vec::new();
        let mut js = Vec::new();
        for (i, j) in joints.into_iter().enumerate() {
            let scaling = Scaling::new(j.scaling).map_err(|e| format!("joint {i}: {e}"))?;
            for id in [j.drive, j.encoder] {
                if nodes.iter().any(|n: &Node| n.id == id) {
                    return Err(format!("node id {} used twice", id.get()));
                }
            }
            nodes.push(Node {
                id: j.drive,
                kind: Kind::Drive(i),
                od: drive_od(j.drive, j.scaling.rated_torque_mnm, opts.default_heartbeat_ms),
                nmt: None,
                boot_at: Some(0),
                hb_next: 0,
                sync_count: 0,
            });
            nodes.push(Node {
                id: j.encoder,
                kind: Kind::Encoder(i),
                od: encoder_od(j.encoder, opts.default_heartbeat_ms),
                nmt: None,
                boot_at: Some(0),
                hb_next: 0,
                sync_count: 0,
            });
            js.push(JointEmu {
                scaling,
                motor_offset: j.motor_offset_increments,
                plant: j.plant,
                state: DriveState::SwitchOnDisabled,
                prev_cw: 0,
                queue: VecDeque::new(),
                applied_pm: 0,
                consumer: Consumer::default(),
                frozen: None,
                slip: 0.0,
                quick_stop_until: None,
                fault_reaction_until: None,
                summary: JointSummary::default(),
            });
        }
        for inj in &opts.injections {
            if let Some(n) = inj.node {
                if !nodes.iter().any(|x| x.id.get() == n) {
                    return Err(format!("injection {:?}: node {n} is not emulated", inj.kind));
                }
            }
        }
        let k = opts.injections.len();
        let mut emu = Self {
            opts,
            nodes,
            joints: js,
            t0: None,
            now: 0,
            syncs: 0,
            fired: vec![false; k],
            ended: vec![false; k],
            rng: Vec::new(),
            delayed: Vec::new(),
            summary: EmuSummary::default(),
        };
        emu.rng = emu.opts.injections.iter().map(|i| i.seed).collect();
        for i in 0..emu.joints.len() {
            emu.update_joint_objects(i);
        }
        Ok(emu)
    }

    /// Simulated time, s (lockstep: SYNCs × period).
    pub fn sim_time(&self) -> f64 {
        if self.opts.lockstep {
            self.syncs as f64 * self.opts.period_s
        } else {
            self.now.saturating_sub(self.t0.unwrap_or(self.now)) as f64 * 1e-9
        }
    }

    /// SYNCs seen.
    pub fn syncs(&self) -> u64 {
        self.syncs
    }

    /// Joint `i`'s true state.
    pub fn truth(&self, i: usize) -> Option<PlantTruth> {
        self.joints.get(i).map(|j| {
            let tau = j.scaling.joint_torque_from_per_mille(j.applied_pm);
            j.plant.truth(tau)
        })
    }

    /// Joint `i`'s drive state.
    pub fn drive_state(&self, i: usize) -> Option<DriveState> {
        self.joints.get(i).map(|j| j.state)
    }

    /// The torque joint `i`'s drive applies now, ‰.
    pub fn applied_per_mille(&self, i: usize) -> Option<i16> {
        self.joints.get(i).map(|j| j.applied_pm)
    }

    /// The event log so far.
    pub fn events(&self) -> &[String] {
        &self.summary.events
    }

    /// The counters and event log so far.
    pub fn summary(&self) -> EmuSummary {
        let mut s = self.summary.clone();
        s.syncs = self.syncs;
        s.sim_time_s = self.sim_time();
        s.joints = self
            .joints
            .iter()
            .map(|j| {
                let t = j.plant.truth(0.0);
                JointSummary { q: t.q, theta: t.theta, state: state_name(j.state).into(), ..j.summary.clone() }
            })
            .collect();
        s
    }

    /// When [`RigEmulator::tick`] next has something to do, ns (at most one period ahead).
    pub fn next_wake_ns(&self) -> u64 {
        let mut t = self.now + (self.opts.period_s * 1e9) as u64;
        for n in &self.nodes {
            if let Some(b) = n.boot_at {
                t = t.min(b);
            }
            if n.nmt.is_some() && n.od.get(0x1017, 0) > 0 {
                t = t.min(n.hb_next);
            }
        }
        for d in &self.delayed {
            t = t.min(d.0);
        }
        t.max(self.now)
    }

    fn log(&mut self, text: String) {
        let line = format!("t={:.4} wall={:.4} {text}", self.sim_time(), self.now as f64 * 1e-9);
        self.summary.events.push(line);
    }

    fn set_now(&mut self, now: u64) {
        if self.t0.is_none() {
            self.t0 = Some(now);
            for n in &mut self.nodes {
                n.boot_at = Some(now + (self.opts.boot_delay_s * 1e9) as u64);
            }
        }
        self.now = self.now.max(now);
    }

    fn active(&self, kind: InjectKind, node: u8) -> Option<&Injection> {
        let t = self.sim_time();
        self.opts.injections.iter().find(|i| i.kind == kind && i.concerns(node) && i.active(t))
    }

    fn silent(&self, node: u8) -> bool {
        self.active(InjectKind::Silent, node).is_some()
    }

    fn emit(&mut self, from: u8, frame: CanFrame, out: &mut Vec<CanFrame>) {
        if !self.silent(from) {
            out.push(frame);
        }
    }

    fn first_drive(&self) -> u8 {
        self.nodes.iter().find(|n| matches!(n.kind, Kind::Drive(_))).map_or(1, |n| n.id.get())
    }

    fn process_injections(&mut self, out: &mut Vec<CanFrame>) {
        let t = self.sim_time();
        for k in 0..self.opts.injections.len() {
            let inj = self.opts.injections[k];
            if !self.fired[k] && t >= inj.at {
                self.fired[k] = true;
                self.log(format!("inject {:?} node {:?} at {}", inj.kind, inj.node, inj.at));
                match inj.kind {
                    InjectKind::Emcy => {
                        let node = inj.node.unwrap_or_else(|| self.first_drive());
                        self.send_emcy(node, inj.code, 0x03, out);
                    }
                    InjectKind::DriveFault => {
                        let node = inj.node.unwrap_or_else(|| self.first_drive());
                        if let Some(Kind::Drive(j)) = self.nodes.iter().find(|n| n.id.get() == node).map(|n| n.kind) {
                            self.fault(j, inj.code, inj.emcy, out);
                        }
                    }
                    InjectKind::BusOff => {
                        self.summary.error_frames += 1;
                        out.push(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::BUS_OFF, [0; 8]));
                    }
                    InjectKind::ErrorWarning | InjectKind::ErrorPassive => {
                        use crate::canopen::error_frame::ControllerStatus as C;
                        let (tx, rx) = (inj.tx_errors, inj.rx_errors);
                        let (level, tx_bit, rx_bit) = if inj.kind == InjectKind::ErrorWarning {
                            (96, C::TX_WARNING, C::RX_WARNING)
                        } else {
                            (128, C::TX_PASSIVE, C::RX_PASSIVE)
                        };
                        let mut status =
                            (if tx >= level { tx_bit } else { 0 }) | (if rx >= level { rx_bit } else { 0 });
                        if status == 0 {
                            status = tx_bit;
                        }
                        self.summary.error_frames += 1;
                        out.push(CanFrame::from_array(
                            CAN_ERR_FLAG | ErrorClass::CONTROLLER | ErrorClass::COUNTERS,
                            [0, status, 0, 0, 0, 0, tx, rx],
                        ));
                    }
                    InjectKind::FreezeEncoder => {
                        for j in 0..self.joints.len() {
                            let enc = self.encoder_node(j);
                            if inj.concerns(enc) {
                                let counts = self.node_od(enc).map_or(0, |od| od.get(0x6004, 0));
                                self.joints[j].frozen = Some(counts);
                            }
                        }
                    }
                    InjectKind::SlipEncoder => {
                        for j in 0..self.joints.len() {
                            if inj.concerns(self.encoder_node(j)) {
                                self.joints[j].slip = inj.slip_deg.to_radians();
                            }
                        }
                    }
                    _ => {}
                }
            }
            if self.fired[k] && !self.ended[k] && !inj.active(t) && inj.duration.is_some() {
                self.ended[k] = true;
                self.log(format!("end of {:?} node {:?}", inj.kind, inj.node));
                match inj.kind {
                    InjectKind::BusOff => {
                        self.summary.error_frames += 1;
                        out.push(CanFrame::from_array(CAN_ERR_FLAG | ErrorClass::RESTARTED, [0; 8]));
                    }
                    InjectKind::ErrorWarning | InjectKind::ErrorPassive => {
                        self.summary.error_frames += 1;
                        let active = crate::canopen::error_frame::ControllerStatus::ACTIVE;
                        out.push(CanFrame::from_array(
                            CAN_ERR_FLAG | ErrorClass::CONTROLLER | ErrorClass::COUNTERS,
                            [0, active, 0, 0, 0, 0, 0, 0],
                        ));
                    }
                    InjectKind::FreezeEncoder => {
                        for j in &mut self.joints {
                            j.frozen = None;
                        }
                    }
                    InjectKind::SlipEncoder => {
                        for j in &mut self.joints {
                            j.slip = 0.0;
                        }
                    }
                    _ => {}
                }
            }
        }
    }

    fn encoder_node(&self, j: usize) -> u8 {
        self.nodes.iter().find(|n| n.kind == Kind::Encoder(j)).map_or(0, |n| n.id.get())
    }

    fn drive_node(&self, j: usize) -> u8 {
        self.nodes.iter().find(|n| n.kind == Kind::Drive(j)).map_or(0, |n| n.id.get())
    }

    fn node_od(&self, id: u8) -> Option<&Od> {
        self.nodes.iter().find(|n| n.id.get() == id).map(|n| &n.od)
    }

    fn node_od_mut(&mut self, id: u8) -> Option<&mut Od> {
        self.nodes.iter_mut().find(|n| n.id.get() == id).map(|n| &mut n.od)
    }

    fn send_emcy(&mut self, node: u8, code: u16, register: u8, out: &mut Vec<CanFrame>) {
        let Some(id) = NodeId::new(node) else { return };
        if let Some(od) = self.node_od_mut(node) {
            od.set(0x1001, 0, u32::from(register));
        }
        self.summary.emcys += 1;
        let f = Emcy { node: id, error_code: code, error_register: register, manufacturer: [0; 5] }.encode();
        self.emit(node, f, out);
    }

    fn set_state(&mut self, j: usize, s: DriveState) {
        let old = self.joints[j].state;
        if old == s {
            return;
        }
        let node = self.drive_node(j);
        self.joints[j].state = s;
        if s == DriveState::OperationEnabled {
            self.joints[j].summary.enable_entries += 1;
            if self.joints[j].summary.enable_entries == 1 {
                // The experiment's disturbance profile counts from the first enable, as in
                // `exod simulate` where enable and t = 0 coincide.
                self.joints[j].plant.start_disturbances_now();
            }
        }
        if s != DriveState::OperationEnabled {
            let jt = &mut self.joints[j];
            jt.queue.clear();
            jt.applied_pm = 0;
        }
        // When the stop this state begins ends (0x605A, 0x605E): at once, after the ramp, never.
        let ramp = self.now + (self.opts.stop_ramp_s * 1e9) as u64;
        let option = |index| self.node_od(node).map_or(0, |od| od.get(index, 0) as u16 as i16);
        let (quick_stop_option, fault_reaction_option) = (option(0x605A), option(0x605E));
        let (quick_stop_until, fault_reaction_until) = match s {
            DriveState::QuickStopActive => {
                self.joints[j].summary.quick_stops += 1;
                let until = match quick_stop_option {
                    0 => Some(self.now),
                    1..=4 => Some(ramp),
                    _ => None,
                };
                (until, None)
            }
            DriveState::FaultReactionActive => (None, Some(if fault_reaction_option == 0 { self.now } else { ramp })),
            _ => (None, None),
        };
        self.joints[j].quick_stop_until = quick_stop_until;
        self.joints[j].fault_reaction_until = fault_reaction_until;
        if let Some(od) = self.node_od_mut(node) {
            od.set(0x6041, 0, u32::from(statusword_of(s)));
        }
        self.log(format!("node {node}: {} -> {}", state_name(old), state_name(s)));
    }

    /// The end of a quick stop or a fault reaction whose time has come.
    fn end_stops(&mut self, j: usize) {
        let now = self.now;
        let jt = &self.joints[j];
        if jt.state == DriveState::QuickStopActive && jt.quick_stop_until.is_some_and(|t| now >= t) {
            self.set_state(j, DriveState::SwitchOnDisabled);
        } else if jt.state == DriveState::FaultReactionActive && jt.fault_reaction_until.is_some_and(|t| now >= t) {
            self.set_state(j, DriveState::Fault);
        }
    }

    /// The heartbeat consumer tripped: EMCY 0x8130, then what 0x6007 asks for.
    fn connection_lost(&mut self, j: usize, out: &mut Vec<CanFrame>) {
        use DriveState::*;
        let node = self.drive_node(j);
        let option = self.node_od(node).map_or(1, |od| od.get(0x6007, 0) as u16 as i16);
        let st = self.joints[j].state;
        if option == 1 && !st.is_fault() {
            self.fault(j, 0x8130, true, out);
            return;
        }
        self.send_emcy(node, 0x8130, 0x11, out);
        self.log(format!("node {node}: abort connection option 0x6007 = {option}"));
        match (option, st) {
            (_, Fault | FaultReactionActive) => {}
            (2, _) => self.set_state(j, SwitchOnDisabled),
            (3, OperationEnabled) => self.set_state(j, QuickStopActive),
            (3, ReadyToSwitchOn | SwitchedOn) => self.set_state(j, SwitchOnDisabled),
            _ => {}
        }
    }

    fn fault(&mut self, j: usize, code: u16, emcy: bool, out: &mut Vec<CanFrame>) {
        if self.joints[j].state.is_fault() {
            return;
        }
        let node = self.drive_node(j);
        self.joints[j].summary.faults += 1;
        if let Some(od) = self.node_od_mut(node) {
            od.set(0x603F, 0, u32::from(code));
        }
        self.set_state(j, DriveState::FaultReactionActive);
        if emcy {
            self.send_emcy(node, code, 0x01 | 0x02, out);
        }
    }

    /// CiA 402 device side: the controlword in `j`'s 0x6040 was (re)written.
    fn process_controlword(&mut self, j: usize, out: &mut Vec<CanFrame>) {
        use DriveState::*;
        let node = self.drive_node(j);
        let cw = self.node_od(node).map_or(0, |od| od.get(0x6040, 0)) as u16;
        let prev = self.joints[j].prev_cw;
        self.joints[j].prev_cw = cw;
        let edge = cw & 0x80 != 0 && prev & 0x80 == 0;
        let st = self.joints[j].state;
        let next = match st {
            Fault if edge => {
                self.joints[j].summary.fault_resets += 1;
                if let Some(od) = self.node_od_mut(node) {
                    od.set(0x603F, 0, 0);
                }
                self.send_emcy(node, 0, 0, out);
                SwitchOnDisabled
            }
            Fault | FaultReactionActive | NotReadyToSwitchOn | Unknown => st,
            _ if cw & 0x80 != 0 => st,
            _ if cw & 0x02 == 0 => SwitchOnDisabled,
            QuickStopActive if cw & 0x0F == 0x0F => OperationEnabled,
            QuickStopActive => QuickStopActive,
            _ if cw & 0x06 == 0x02 => {
                if st == OperationEnabled {
                    QuickStopActive
                } else {
                    SwitchOnDisabled
                }
            }
            _ if cw & 0x07 == 0x06 => match st {
                SwitchOnDisabled | ReadyToSwitchOn | SwitchedOn | OperationEnabled => ReadyToSwitchOn,
                _ => st,
            },
            _ if cw & 0x0F == 0x07 => match st {
                ReadyToSwitchOn | SwitchedOn | OperationEnabled => SwitchedOn,
                _ => st,
            },
            _ if cw & 0x0F == 0x0F => match st {
                ReadyToSwitchOn | SwitchedOn | OperationEnabled => OperationEnabled,
                _ => st,
            },
            _ => st,
        };
        self.set_state(j, next);
    }

    fn update_joint_objects(&mut self, j: usize) {
        let (drive, enc) = (self.drive_node(j), self.encoder_node(j));
        let jt = &self.joints[j];
        let t = jt.plant.truth(0.0);
        let pos = jt.scaling.increments_from_theta(t.theta).wrapping_add(jt.motor_offset);
        let vel = jt.scaling.wire_velocity_from_joint(t.dtheta);
        let counts = jt.frozen.unwrap_or_else(|| jt.scaling.encoder_from_q(t.q + jt.slip));
        let pm = jt.applied_pm;
        if let Some(od) = self.node_od_mut(drive) {
            od.set(0x6064, 0, pos as u32);
            od.set(0x606C, 0, vel as u32);
            od.set(0x6077, 0, u32::from(pm as u16));
        }
        if let Some(od) = self.node_od_mut(enc) {
            od.set(0x6004, 0, counts);
        }
    }

    fn advance_plant(&mut self, j: usize, dt: f64) {
        let jt = &mut self.joints[j];
        let pm = if jt.state == DriveState::OperationEnabled { jt.applied_pm } else { 0 };
        if pm != jt.applied_pm {
            jt.summary.torque_while_disabled += 1;
        }
        let tau = jt.scaling.joint_torque_from_per_mille(pm);
        jt.plant.advance(tau, dt);
    }

    fn catch_up_real_time(&mut self) {
        if self.opts.lockstep {
            return;
        }
        let wall = self.sim_time();
        let p = self.opts.period_s;
        for j in 0..self.joints.len() {
            while self.joints[j].plant.time() + p <= wall + 1e-12 {
                self.advance_plant(j, p);
            }
        }
    }

    fn on_sync(&mut self, out: &mut Vec<CanFrame>) {
        self.syncs += 1;
        self.process_injections(out);
        for j in 0..self.joints.len() {
            self.end_stops(j);
            if self.opts.lockstep {
                self.advance_plant(j, self.opts.period_s);
            }
        }
        self.catch_up_real_time();
        for j in 0..self.joints.len() {
            self.update_joint_objects(j);
        }
        for k in 0..self.nodes.len() {
            if self.nodes[k].nmt != Some(NmtState::Operational) {
                continue;
            }
            self.nodes[k].sync_count += 1;
            let id = self.nodes[k].id.get();
            for number in 1..=2u16 {
                let dropped = self.opts.injections.iter().any(|i| {
                    i.kind == InjectKind::DropPdo
                        && i.concerns(id)
                        && i.pdo.is_none_or(|p| u16::from(p) == number)
                        && i.active(self.sim_time())
                });
                let Some(f) = self.nodes[k].od.tpdo_on_sync(number, self.nodes[k].sync_count) else { continue };
                if dropped || self.lost(id, number) {
                    if !self.silent(id) {
                        self.summary.tpdos_dropped += 1;
                    }
                    continue;
                }
                if !self.silent(id) {
                    self.summary.tpdos += 1;
                }
                if let Some(by) = self.delay_of(id, number) {
                    self.summary.tpdos_delayed += 1;
                    self.delayed.push((self.now + (by * 1e9).round() as u64, id, f));
                    continue;
                }
                self.emit(id, f, out);
            }
        }
        // Latch the targets received since the last SYNC.
        let delay = self.opts.actuation_delay_periods.max(1) as usize;
        for j in 0..self.joints.len() {
            let node = self.drive_node(j);
            let (target, mode, max) = self.node_od(node).map_or((0, 0, 0), |od| {
                (od.get(0x6071, 0) as u16 as i16, od.get(0x6061, 0), od.get(0x6072, 0).min(32767) as i16)
            });
            let jt = &mut self.joints[j];
            let pm = if jt.state == DriveState::OperationEnabled && mode == 10 { target.clamp(-max, max) } else { 0 };
            jt.queue.push_back(pm);
            while jt.queue.len() >= delay {
                jt.applied_pm = jt.queue.pop_front().unwrap_or(0);
            }
            jt.summary.max_abs_torque_per_mille = jt.summary.max_abs_torque_per_mille.max(jt.applied_pm.unsigned_abs());
        }
    }

    /// Whether an active `lossy` injection drops node `id`'s TPDO `number` this time (one draw
    /// per injection and TPDO, so the losses depend only on the seed and the TPDO sequence).
    fn lost(&mut self, id: u8, number: u16) -> bool {
        let t = self.sim_time();
        let mut lost = false;
        for k in 0..self.opts.injections.len() {
            let i = self.opts.injections[k];
            if i.kind == InjectKind::Lossy
                && i.concerns(id)
                && i.pdo.is_none_or(|p| u16::from(p) == number)
                && i.active(t)
                && uniform(&mut self.rng[k]) < i.drop
            {
                lost = true;
            }
        }
        if lost {
            self.summary.tpdos_lost += 1;
        }
        lost
    }

    /// The delay of node `id`'s TPDO `number` by an active `delay-pdo` injection, s.
    fn delay_of(&self, id: u8, number: u16) -> Option<f64> {
        let t = self.sim_time();
        self.opts
            .injections
            .iter()
            .filter(|i| {
                i.kind == InjectKind::DelayPdo
                    && i.concerns(id)
                    && i.pdo.is_none_or(|p| u16::from(p) == number)
                    && i.active(t)
            })
            .map(|i| i.delay_s)
            .reduce(f64::max)
    }

    /// Sends the delayed TPDOs that are due, in the order they were held back.
    fn release_delayed(&mut self, out: &mut Vec<CanFrame>) {
        if self.delayed.is_empty() {
            return;
        }
        let now = self.now;
        let due: Vec<(u64, u8, CanFrame)> = self.delayed.iter().copied().filter(|d| d.0 <= now).collect();
        self.delayed.retain(|d| d.0 > now);
        for (_, id, f) in due {
            self.emit(id, f, out);
        }
    }

    fn reset_node(&mut self, k: usize, application: bool) {
        let n = &mut self.nodes[k];
        n.od.reset_range(0x1000, 0x1FFF);
        if application {
            n.od.reset_range(0x2000, 0xFFFF);
        }
        n.nmt = None;
        n.sync_count = 0;
        n.boot_at = Some(self.now + (self.opts.boot_delay_s * 1e9) as u64);
        let kind = n.kind;
        if let Kind::Drive(j) = kind {
            self.joints[j].consumer = Consumer::default();
            if application {
                self.joints[j].prev_cw = 0;
                self.set_state(j, DriveState::SwitchOnDisabled);
            }
        }
        for j in 0..self.joints.len() {
            self.update_joint_objects(j);
        }
    }

    fn on_nmt(&mut self, cmd: NmtCommand, target: NmtTarget) {
        for k in 0..self.nodes.len() {
            let id = self.nodes[k].id;
            if !matches!(target, NmtTarget::All) && target != NmtTarget::Node(id) {
                continue;
            }
            let before = self.nodes[k].nmt;
            match cmd {
                NmtCommand::ResetNode => self.reset_node(k, true),
                NmtCommand::ResetCommunication => self.reset_node(k, false),
                _ if before.is_none() => {}
                NmtCommand::Start => self.nodes[k].nmt = Some(NmtState::Operational),
                NmtCommand::Stop => self.nodes[k].nmt = Some(NmtState::Stopped),
                NmtCommand::EnterPreOperational => self.nodes[k].nmt = Some(NmtState::PreOperational),
            }
            self.log(format!("node {}: NMT {cmd:?} ({before:?} -> {:?})", id.get(), self.nodes[k].nmt));
        }
    }

    fn on_sdo(&mut self, k: usize, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        let node = self.nodes[k].id;
        if !matches!(self.nodes[k].nmt, Some(NmtState::PreOperational | NmtState::Operational)) {
            return;
        }
        self.summary.sdo_requests += 1;
        let reply = match decode_request(frame) {
            Ok((_, SdoRequest::Upload { index, subindex })) => match self.nodes[k].od.sdo_read(index, subindex) {
                Ok((v, size)) => {
                    encode_upload_response(node, index, subindex, &SdoData::new(v.to_le_bytes(), size.bytes(), true))
                }
                Err(code) => encode_server_abort(node, index, subindex, code),
            },
            Ok((_, SdoRequest::Download(w))) => {
                let mode_ok = !(w.index == 0x6060 && matches!(self.nodes[k].kind, Kind::Drive(_)))
                    || matches!(w.value as u8 as i8, 0 | 8 | 9 | 10);
                let r = if mode_ok {
                    self.nodes[k].od.sdo_write(w.index, w.subindex, w.value, w.size)
                } else {
                    Err(od::ABORT_VALUE)
                };
                match r {
                    Ok(()) => {
                        self.after_write(k, w.index, w.subindex, out);
                        encode_download_ack(node, w.index, w.subindex)
                    }
                    Err(code) => encode_server_abort(node, w.index, w.subindex, code),
                }
            }
            Ok((_, SdoRequest::Abort { .. })) => return,
            Err(_) => {
                let (i, s) = (u16::from_le_bytes([frame.data[1], frame.data[2]]), frame.data[3]);
                encode_server_abort(node, i, s, ABORT_BAD_COMMAND)
            }
        };
        if reply.data[0] == 0x80 {
            self.summary.sdo_aborts += 1;
            let code = u32::from_le_bytes([reply.data[4], reply.data[5], reply.data[6], reply.data[7]]);
            self.log(format!(
                "node {}: SDO abort {code:#010x} on {:#06x}:{}",
                node.get(),
                u16::from_le_bytes([reply.data[1], reply.data[2]]),
                reply.data[3]
            ));
        }
        self.emit(node.get(), reply, out);
    }

    fn after_write(&mut self, k: usize, index: u16, sub: u8, out: &mut Vec<CanFrame>) {
        let kind = self.nodes[k].kind;
        match (index, sub) {
            (0x1017, 0) => {
                let ms = u64::from(self.nodes[k].od.get(0x1017, 0));
                self.nodes[k].hb_next = self.now + ms * 1_000_000;
            }
            (0x1016, 1) => {
                if let Kind::Drive(j) = kind {
                    let v = self.nodes[k].od.get(0x1016, 1);
                    self.joints[j].consumer =
                        Consumer { node: (v >> 16) as u8 & 0x7F, time_ms: v as u16, ..Consumer::default() };
                }
            }
            (0x6060, 0) => {
                let v = self.nodes[k].od.get(0x6060, 0);
                self.nodes[k].od.set(0x6061, 0, v);
            }
            (0x6040, 0) => {
                if let Kind::Drive(j) = kind {
                    self.process_controlword(j, out);
                }
            }
            _ => {}
        }
    }

    fn on_rpdo(&mut self, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        let mut written = Vec::new();
        for k in 0..self.nodes.len() {
            if self.nodes[k].nmt != Some(NmtState::Operational) {
                continue;
            }
            written.clear();
            match self.nodes[k].od.rpdo_receive(frame, &mut written) {
                None => continue,
                Some(Err(())) => {
                    let id = self.nodes[k].id.get();
                    self.log(format!("node {id}: RPDO {:#x} of length {} not processed", frame.id, frame.len));
                    self.send_emcy(id, 0x8210, 0x11, out);
                }
                Some(Ok(())) => {
                    if let Kind::Drive(j) = self.nodes[k].kind {
                        self.joints[j].summary.rpdos += 1;
                        if written.contains(&(0x6040, 0)) {
                            self.process_controlword(j, out);
                        }
                    }
                }
            }
        }
    }

    fn on_heartbeat_seen(&mut self, node: u8) {
        let now = self.now;
        for j in &mut self.joints {
            let c = &mut j.consumer;
            if c.time_ms > 0 && c.node == node {
                c.armed = true;
                c.last_ns = now;
                c.tripped = false;
            }
        }
    }

    /// A frame on the bus at `now_ns` (from anyone but this emulator).
    pub fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        self.set_now(now_ns);
        if frame.has_flags() {
            return;
        }
        match classify(frame.id) {
            CobKind::Nmt => {
                if let Ok((cmd, target)) = decode_command(frame) {
                    self.on_nmt(cmd, target);
                }
            }
            CobKind::Sync => self.on_sync(out),
            CobKind::SdoRequest(node) => {
                if let Some(k) = self.nodes.iter().position(|n| n.id == node) {
                    self.on_sdo(k, frame, out);
                }
            }
            CobKind::Heartbeat(node) => self.on_heartbeat_seen(node.get()),
            _ => self.on_rpdo(frame, out),
        }
    }

    /// Time passes: boot-ups, heartbeats, heartbeat-consumer timeouts, timed injections and,
    /// in real time, the plant.
    pub fn tick(&mut self, now_ns: u64, out: &mut Vec<CanFrame>) {
        self.set_now(now_ns);
        let now = self.now;
        for k in 0..self.nodes.len() {
            if self.nodes[k].boot_at.is_some_and(|b| now >= b) {
                let n = &mut self.nodes[k];
                n.boot_at = None;
                n.nmt = Some(NmtState::PreOperational);
                n.hb_next = now + u64::from(n.od.get(0x1017, 0)) * 1_000_000;
                let id = n.id;
                self.log(format!("node {}: boot-up", id.get()));
                self.emit(id.get(), encode_heartbeat(id, NmtState::BootUp), out);
            }
            let n = &self.nodes[k];
            let ms = u64::from(n.od.get(0x1017, 0));
            if let (Some(state), true) = (n.nmt, ms > 0) {
                if now >= n.hb_next {
                    let behind = now - n.hb_next >= ms * 1_000_000;
                    let next = if behind { now + ms * 1_000_000 } else { n.hb_next + ms * 1_000_000 };
                    let id = n.id;
                    self.nodes[k].hb_next = next;
                    let stopped = self.active(InjectKind::StopHeartbeat, id.get()).is_some();
                    if !stopped {
                        if !self.silent(id.get()) {
                            self.summary.heartbeats += 1;
                        }
                        self.emit(id.get(), encode_heartbeat(id, state), out);
                    }
                }
            }
        }
        for j in 0..self.joints.len() {
            let c = self.joints[j].consumer;
            if c.armed && !c.tripped && now.saturating_sub(c.last_ns) > u64::from(c.time_ms) * 1_000_000 {
                self.joints[j].consumer.tripped = true;
                let node = self.drive_node(j);
                self.log(format!("node {node}: heartbeat of node {} lost (consumer {} ms)", c.node, c.time_ms));
                self.connection_lost(j, out);
            }
            self.end_stops(j);
        }
        self.catch_up_real_time();
        self.process_injections(out);
        self.release_delayed(out);
    }
}

impl MemPeer for RigEmulator {
    fn on_frame(&mut self, now_ns: u64, frame: &CanFrame, out: &mut Vec<CanFrame>) {
        RigEmulator::on_frame(self, now_ns, frame, out);
    }

    fn tick(&mut self, now_ns: u64, out: &mut Vec<CanFrame>) {
        RigEmulator::tick(self, now_ns, out);
    }
}
