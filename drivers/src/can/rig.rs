//! [`CanRig`]: the rehab rig's CiA 402 drive and CiA 406 joint encoder behind [`Rig`], over any
//! [`CanBus`]. Bring-up is in [`super::bringup`]; this file is the real-time part.
//!
//! # One cycle
//!
//! 1. [`Rig::begin_cycle`]: drain what arrived since the last cycle (heartbeats, EMCY, error
//!    frames, late TPDOs), check every node's heartbeat age, send SYNC, and exod's heartbeat
//!    when it is due.
//! 2. [`Rig::read`]: take frames until every joint's three TPDOs of this cycle are in or the
//!    deadline (`sync_deadline_fraction` × period after SYNC) has passed; count the missing
//!    ones; convert to SI.
//! 3. [`Rig::write`]: one RPDO1 per drive, with the controlword from the CiA 402
//!    [`Sequencer`] and the torque (zero unless the drive is in Operation enabled and asked to
//!    be).
//!
//! # Faults
//!
//! Any fault latches (the first one is kept, [`CanRig::latched_fault`]); the target becomes
//! Disabled, and if this cycle's RPDO1 has not gone out yet it goes out at once as Disable
//! voltage with zero torque, so the first RPDO1 after a detection is always the safe one. There
//! is no transmit queue in the rig: nothing computed before the fault is ever sent after it.
//! Every method reports the latched fault as `Err` (after doing its work: SYNC is still sent,
//! readings still filled, the safe RPDO1 still written) until [`Rig::reset_fault`] clears it,
//! and enabling needs a fresh [`Rig::set_enabled`]`(true)` after that: nothing re-enables by
//! itself, whatever recovered.
//!
//! | detection | fault |
//! | --- | --- |
//! | a TPDO missing `missing_pdo_limit` cycles in a row, or undecodable | [`RigFault::SensorTimeout`] |
//! | EMCY (error code ≠ 0) from a joint's drive or encoder | [`RigFault::DriveFault`] with the code |
//! | statusword fault bit; the drive leaving Operation enabled unasked | [`RigFault::DriveFault`] |
//! | a node's heartbeat older than `heartbeat_timeout_s`, or not Operational | [`RigFault::HeartbeatTimeout`] |
//! | error frame: bus-off, error-passive (the passive bit, or an error counter ≥ 128 in data 6/7), RX/TX overflow | [`RigFault::BusError`] |
//! | error frame: error-warning (a counter ≥ 96) | none: counted ([`CanRigStats::error_warnings`]), the counters' maxima kept |
//! | a frame with a COB-ID only exod produces (NMT, SYNC, a drive's RPDO1, exod's heartbeat) | [`RigFault::BusConflict`] |
//! | a send fails (ENOBUFS, ENETDOWN, ...) | [`RigFault::SendFailed`] |
//! | a receive fails | [`RigFault::ReceiveFailed`] |
//!
//! A missing TPDO is counted per kind ([`CanJointStatus::missing_in_row`], `missing_total`,
//! [`CanRigStats::missing_pdos`]); the reading then holds the last good value of what that TPDO
//! carries (θ and the statusword, velocity and torque, or q), and is not `fresh` when the
//! drive's TPDO1 or the encoder's is missing; only `missing_pdo_limit` misses in a row are a
//! fault. An isolated loss costs the law one cycle on a measurement one period old, which it
//! tolerates; a run of them means the sensor is gone.
//!
//! exod's socket does not receive its own frames, so a frame with one of exod's COB-IDs comes
//! from a second producer (a misconfigured node, a tool, a spoofer). The drives may already
//! have obeyed it; exod cannot undo that, but it stops commanding anything but Disable voltage
//! with zero torque until an operator resets.
//!
//! Nothing on the per-cycle path allocates; it blocks only in [`CanBus::wait`] up to the
//! deadline.

use std::time::Duration;

use super::bus::{BusIoError, CanBus, RxFrame};
use super::config::{ns, CanRigConfig};
use crate::canopen::cia402::{DriveState, Sequencer, Statusword, Target, CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION};
use crate::canopen::emcy::decode_emcy;
use crate::canopen::error_frame::{decode_error_frame, ErrorClass};
use crate::canopen::nmt::{
    decode_heartbeat, encode_command, encode_heartbeat, encode_sync, NmtCommand, NmtState, NmtTarget,
};
use crate::canopen::pdo::{DriveRpdo1, DriveTpdo1, DriveTpdo2, EncoderTpdo1};
use crate::canopen::units::Scaling;
use crate::canopen::{classify, CobKind, NodeId};
use crate::rig::{JointReading, Rig, RigFault, ShutdownReport};

pub(crate) const DRIVE_T1: u8 = 1;
pub(crate) const DRIVE_T2: u8 = 2;
pub(crate) const ENC_T1: u8 = 4;
const ALL_PDOS: u8 = DRIVE_T1 | DRIVE_T2 | ENC_T1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Role {
    None,
    Drive(u8),
    Encoder(u8),
}

/// Per-joint state of the rig.
#[derive(Clone, Debug)]
pub(crate) struct JointRt {
    pub(crate) drive: NodeId,
    pub(crate) encoder: NodeId,
    pub(crate) scaling: Scaling,
    /// 0x6064 at θ = 0.
    pub(crate) motor_zero: i32,
    pub(crate) seq: Sequencer,
    pub(crate) statusword: u16,
    pub(crate) have_status: bool,
    pub(crate) velocity: f64,
    pub(crate) q: f64,
    pub(crate) theta: f64,
    pub(crate) torque: f64,
    /// `torque` as the drive sent it, ‰ of the rated torque.
    pub(crate) torque_steps: i16,
    pub(crate) got: u8,
    pub(crate) miss_row: [u32; 3],
    pub(crate) miss_total: [u64; 3],
    pub(crate) emcy_code: u16,
    pub(crate) reset_until: Option<u64>,
    /// The drive reported Operation enabled since the last enable request.
    pub(crate) was_enabled: bool,
    pub(crate) last_rpdo: DriveRpdo1,
}

/// A node whose heartbeat the rig watches.
#[derive(Clone, Copy, Debug)]
pub(crate) struct NodeWatch {
    pub(crate) node: NodeId,
    pub(crate) last_hb_ns: u64,
    pub(crate) state: Option<NmtState>,
    pub(crate) seen: bool,
    pub(crate) booted: bool,
}

/// Counters of the CAN rig since bring-up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CanRigStats {
    /// Cycles begun.
    pub cycles: u64,
    /// SYNC frames sent.
    pub syncs_sent: u64,
    /// RPDO1 frames sent (all drives).
    pub rpdos_sent: u64,
    /// Heartbeats exod sent.
    pub heartbeats_sent: u64,
    /// Frames received.
    pub rx_frames: u64,
    /// Expected TPDOs that had not arrived by their cycle's deadline.
    pub missing_pdos: u64,
    /// TPDOs that arrived after their cycle's deadline (seen at the next cycle's drain).
    pub late_pdos: u64,
    /// A second TPDO of the same kind within one cycle (the newest is kept).
    pub duplicate_pdos: u64,
    /// TPDOs that could not be decoded (wrong length, encoder value out of range).
    pub bad_pdos: u64,
    /// Error frames received.
    pub error_frames: u64,
    /// Error frames reporting error-warning (a TX or RX error counter at 96 or more) without
    /// error-passive: the bus is degrading but frames still get through, so no fault.
    pub error_warnings: u64,
    /// Error frames reporting error-passive (each one latches [`RigFault::BusError`]).
    pub error_passives: u64,
    /// Largest transmit error counter an error frame reported (data\[6\]), 0 if none did.
    pub max_tx_error_counter: u8,
    /// Largest receive error counter an error frame reported (data\[7\]), 0 if none did.
    pub max_rx_error_counter: u8,
    /// Frames with a COB-ID only exod produces (each one latches [`RigFault::BusConflict`]).
    pub foreign_frames: u64,
    /// EMCY frames received (including error resets).
    pub emcys: u64,
    /// Sends that failed.
    pub send_failures: u64,
    /// Fault detections (the first one is latched; later ones while latched count too).
    pub fault_events: u64,
    /// Cycles in which every expected TPDO arrived before the deadline.
    pub complete_cycles: u64,
    /// Largest SYNC-to-last-TPDO time of a complete cycle, ns.
    pub max_pdo_latency_ns: u64,
    /// Sum of the SYNC-to-last-TPDO times of complete cycles, ns (mean = sum / complete).
    pub sum_pdo_latency_ns: u64,
    /// Shortest time between two SYNCs, ns (0 before the second).
    pub min_sync_interval_ns: u64,
    /// Longest time between two SYNCs, ns.
    pub max_sync_interval_ns: u64,
}

/// What the rig knows about one joint's drive, for logging and the HMI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CanJointStatus {
    /// Latest statusword 0x6041 (0 before the first TPDO1).
    pub statusword: u16,
    /// Its CiA 402 state.
    pub state: DriveState,
    /// Motor velocity referred to the joint, rad/s (TPDO2).
    pub velocity: f64,
    /// Torque the drive reports, referred to the joint, N·m (TPDO2).
    pub torque_actual: f64,
    /// Cycles in a row without drive TPDO1, drive TPDO2, encoder TPDO1.
    pub missing_in_row: [u32; 3],
    /// Cycles without drive TPDO1, drive TPDO2, encoder TPDO1 since bring-up.
    pub missing_total: [u64; 3],
    /// The last RPDO1 sent to the drive.
    pub last_rpdo: DriveRpdo1,
    /// The last EMCY error code of the drive or encoder (0: none since the last reset).
    pub emcy_code: u16,
}

/// Protocol times, ns.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Timing {
    pub(crate) period_ns: u64,
    pub(crate) deadline_ns: u64,
    pub(crate) master_hb_ns: u64,
    pub(crate) hb_timeout_ns: u64,
    pub(crate) reset_timeout_ns: u64,
    pub(crate) shutdown_timeout_ns: u64,
    pub(crate) missing_limit: u32,
}

/// The CANopen rig: [`Rig`] over a CAN bus, built by [`CanRig::bring_up`] (SocketCAN) or
/// [`CanRig::bring_up_on`] (any [`CanBus`]).
#[derive(Debug)]
pub struct CanRig<B: CanBus = super::socket::SocketCanBus> {
    pub(crate) bus: B,
    pub(crate) t: Timing,
    pub(crate) master: NodeId,
    pub(crate) joints: Vec<JointRt>,
    pub(crate) nodes: Vec<NodeWatch>,
    pub(crate) roles: [Role; 128],
    pub(crate) running: bool,
    pub(crate) t_sync: u64,
    pub(crate) deadline: u64,
    pub(crate) rpdo_sent: bool,
    /// A fault was newly latched and no RPDO1 has gone out since.
    pub(crate) safe_due: bool,
    pub(crate) next_master_hb: u64,
    pub(crate) target_enabled: bool,
    pub(crate) latched: Option<RigFault>,
    pub(crate) fault_at_ns: u64,
    pub(crate) bus_off: bool,
    pub(crate) stats: CanRigStats,
}

impl<B: CanBus> CanRig<B> {
    /// The rig before bring-up: joints, scaling and node table from `config` (validated by
    /// the caller).
    pub(crate) fn unconfigured(bus: B, config: &CanRigConfig, period: Duration) -> Result<Self, super::BringUpError> {
        let period_ns = period.as_nanos().min(u128::from(u64::MAX)) as u64;
        let mut roles = [Role::None; 128];
        let mut joints = Vec::with_capacity(config.joints.len());
        let mut nodes = Vec::with_capacity(2 * config.joints.len());
        for (i, j) in config.joints.iter().enumerate() {
            let bad = |key: &str| super::config::CanConfigError {
                key: format!("joint[{i}].{key}"),
                reason: "invalid".into(),
            };
            let drive = NodeId::new(j.drive_node).ok_or_else(|| bad("drive_node"))?;
            let encoder = NodeId::new(j.encoder_node).ok_or_else(|| bad("encoder_node"))?;
            let scaling = j
                .scaling()
                .map_err(|e| super::config::CanConfigError { key: format!("joint[{i}]"), reason: e.to_string() })?;
            roles[usize::from(drive.get())] = Role::Drive(i as u8);
            roles[usize::from(encoder.get())] = Role::Encoder(i as u8);
            for node in [drive, encoder] {
                nodes.push(NodeWatch { node, last_hb_ns: 0, state: None, seen: false, booted: false });
            }
            joints.push(JointRt {
                drive,
                encoder,
                scaling,
                motor_zero: j.motor_offset_increments.unwrap_or(0),
                seq: Sequencer::new(),
                statusword: 0,
                have_status: false,
                velocity: 0.0,
                q: 0.0,
                theta: 0.0,
                torque: 0.0,
                torque_steps: 0,
                got: 0,
                miss_row: [0; 3],
                miss_total: [0; 3],
                emcy_code: 0,
                reset_until: None,
                was_enabled: false,
                last_rpdo: DriveRpdo1 { controlword: CW_DISABLE_VOLTAGE, target_torque: 0 },
            });
        }
        let master = NodeId::new(config.master_node_id)
            .ok_or_else(|| super::config::CanConfigError { key: "master_node_id".into(), reason: "invalid".into() })?;
        let now = bus.now_ns();
        Ok(Self {
            bus,
            t: Timing {
                period_ns,
                deadline_ns: (config.sync_deadline_fraction * period_ns as f64) as u64,
                master_hb_ns: ns(config.master_heartbeat_period_s),
                hb_timeout_ns: ns(config.heartbeat_timeout_s),
                reset_timeout_ns: ns(config.fault_reset_timeout_s),
                shutdown_timeout_ns: ns(config.shutdown_timeout_s),
                missing_limit: config.missing_pdo_limit,
            },
            master,
            joints,
            nodes,
            roles,
            running: false,
            t_sync: now,
            deadline: now,
            rpdo_sent: false,
            safe_due: false,
            next_master_hb: now,
            target_enabled: false,
            latched: None,
            fault_at_ns: 0,
            bus_off: false,
            stats: CanRigStats::default(),
        })
    }

    /// The loop period this rig was brought up for.
    pub fn period(&self) -> Duration {
        Duration::from_nanos(self.t.period_ns)
    }

    /// The bus.
    pub fn bus(&self) -> &B {
        &self.bus
    }

    /// The bus, mutably (tests inject frames and move the virtual clock through it).
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// The latched fault, if any (the first one detected since bring-up or the last reset).
    pub fn latched_fault(&self) -> Option<RigFault> {
        self.latched
    }

    /// When the latched fault was detected, on the bus's monotonic clock, ns.
    pub fn fault_detected_at_ns(&self) -> Option<u64> {
        self.latched.map(|_| self.fault_at_ns)
    }

    /// Counters since bring-up.
    pub fn stats(&self) -> &CanRigStats {
        &self.stats
    }

    /// When this cycle's SYNC was sent, on the bus's monotonic clock, ns.
    pub fn last_sync_ns(&self) -> u64 {
        self.t_sync
    }

    /// What the rig knows about joint `i`'s drive.
    pub fn joint_status(&self, i: usize) -> Option<CanJointStatus> {
        self.joints.get(i).map(|j| CanJointStatus {
            statusword: j.statusword,
            state: if j.have_status { DriveState::from_statusword(j.statusword) } else { DriveState::Unknown },
            velocity: j.velocity,
            torque_actual: j.torque,
            missing_in_row: j.miss_row,
            missing_total: j.miss_total,
            last_rpdo: j.last_rpdo,
            emcy_code: j.emcy_code,
        })
    }

    /// Whether the bus was last reported bus-off (cleared by a restart / error-active frame).
    pub fn bus_off(&self) -> bool {
        self.bus_off
    }

    /// Disable voltage with zero torque to every drive, now, whatever was already sent this
    /// cycle.
    fn send_disable_voltage_now(&mut self) {
        self.target_enabled = false;
        for j in &mut self.joints {
            let frame = DriveRpdo1 { controlword: CW_DISABLE_VOLTAGE, target_torque: 0 };
            j.last_rpdo = frame;
            if self.bus.send(&frame.encode(j.drive)).is_ok() {
                self.stats.rpdos_sent += 1;
            }
        }
    }

    /// NMT Enter pre-operational to every node: no more PDOs, SDO still answered.
    fn send_pre_operational(&mut self) {
        for k in 0..self.nodes.len() {
            let f = encode_command(NmtCommand::EnterPreOperational, NmtTarget::Node(self.nodes[k].node));
            let _ = self.bus.send(&f);
        }
    }

    /// Whether every drive's statusword of this cycle shows its power stage off (Switch on
    /// disabled, or Fault).
    fn drives_confirm_disabled(&self) -> usize {
        self.joints
            .iter()
            .filter(|j| {
                j.got & DRIVE_T1 != 0
                    && matches!(
                        DriveState::from_statusword(j.statusword),
                        DriveState::SwitchOnDisabled | DriveState::Fault
                    )
            })
            .count()
    }

    fn status(&self) -> Result<(), RigFault> {
        self.latched.map_or(Ok(()), Err)
    }

    pub(crate) fn raise(&mut self, fault: RigFault) {
        self.stats.fault_events += 1;
        if self.latched.is_none() {
            self.latched = Some(fault);
            self.fault_at_ns = self.bus.now_ns();
            self.safe_due = true;
        }
        self.target_enabled = false;
    }

    /// The safe RPDO1 now, after a new detection, if this cycle's has not gone out yet (a
    /// fault that stays latched needs nothing extra: every RPDO1 is the safe one).
    fn send_safe_if_due(&mut self) {
        if self.safe_due && !self.rpdo_sent {
            self.send_rpdos(None);
        }
    }

    /// One RPDO1 per drive: the Sequencer's controlword; the torque only when the drive is in
    /// Operation enabled, asked to be, and nothing is latched.
    fn send_rpdos(&mut self, torque_nm: Option<&[f64]>) {
        let mut enable = self.target_enabled && self.latched.is_none();
        let mut failed = None;
        for (i, j) in self.joints.iter_mut().enumerate() {
            let state = if j.have_status { DriveState::from_statusword(j.statusword) } else { DriveState::Unknown };
            let target = if enable { Target::Enabled } else { Target::Disabled };
            let cw = j.seq.next(state, target);
            let torque = match torque_nm {
                Some(t) if enable && state == DriveState::OperationEnabled && cw == CW_ENABLE_OPERATION => {
                    let v = t.get(i).copied().unwrap_or(0.0);
                    if v.is_finite() {
                        j.scaling.per_mille_from_joint_torque(v)
                    } else {
                        0
                    }
                }
                _ => 0,
            };
            let frame = DriveRpdo1 { controlword: cw, target_torque: torque };
            j.last_rpdo = frame;
            match self.bus.send(&frame.encode(j.drive)) {
                Ok(()) => self.stats.rpdos_sent += 1,
                Err(BusIoError::Send(e) | BusIoError::Receive(e)) => {
                    self.stats.send_failures += 1;
                    failed.get_or_insert(e);
                    // The remaining drives of this cycle get the safe frame.
                    enable = false;
                }
            }
        }
        self.rpdo_sent = true;
        self.safe_due = false;
        if let Some(errno) = failed {
            self.raise(RigFault::SendFailed { errno });
        }
    }

    fn send(&mut self, frame: &crate::canopen::CanFrame) -> bool {
        match self.bus.send(frame) {
            Ok(()) => true,
            Err(BusIoError::Send(e) | BusIoError::Receive(e)) => {
                self.stats.send_failures += 1;
                self.raise(RigFault::SendFailed { errno: e });
                false
            }
        }
    }

    pub(crate) fn send_master_heartbeat_if_due(&mut self, now: u64) -> Result<(), BusIoError> {
        if now < self.next_master_hb {
            return Ok(());
        }
        self.next_master_hb = if now - self.next_master_hb < self.t.master_hb_ns {
            self.next_master_hb + self.t.master_hb_ns
        } else {
            now + self.t.master_hb_ns
        };
        self.bus.send(&encode_heartbeat(self.master, NmtState::Operational))?;
        self.stats.heartbeats_sent += 1;
        Ok(())
    }

    fn watch_mut(&mut self, node: NodeId) -> Option<&mut NodeWatch> {
        self.nodes.iter_mut().find(|w| w.node == node)
    }

    /// Handles one received frame. `collecting`: inside this cycle's TPDO window.
    pub(crate) fn on_rx(&mut self, rx: RxFrame, collecting: bool) {
        self.stats.rx_frames += 1;
        let f = rx.frame;
        match classify(f.id) {
            CobKind::Error => {
                self.stats.error_frames += 1;
                let Ok(e) = decode_error_frame(&f) else { return };
                if e.is_recovery() {
                    self.bus_off = false;
                }
                if e.is_bus_off() {
                    self.bus_off = true;
                }
                // Error-passive by the counters too (ISO 11898-1: > 127), in case a driver
                // reports the counters without the status bit.
                let mut passive_count = false;
                if let Some(c) = e.counters {
                    self.stats.max_tx_error_counter = self.stats.max_tx_error_counter.max(c.tx);
                    self.stats.max_rx_error_counter = self.stats.max_rx_error_counter.max(c.rx);
                    passive_count = c.tx >= 128 || c.rx >= 128;
                }
                let passive = e.is_error_passive() || passive_count;
                let overflow = e.class.contains(ErrorClass::CONTROLLER) && e.controller.overflow();
                if passive {
                    self.stats.error_passives += 1;
                } else if e.class.contains(ErrorClass::CONTROLLER) && e.controller.warning() {
                    // A warning loses no frame yet: counted for the operator, no fault.
                    self.stats.error_warnings += 1;
                }
                // Error-passive: this controller's error flags no longer destroy frames and it
                // must wait before sending, so frames may be late or lost unnoticed; overflow:
                // frames were lost. Either way the next measurement cannot be trusted.
                if e.is_bus_off() || passive || overflow {
                    self.raise(RigFault::BusError { class: e.class.0 });
                }
            }
            CobKind::Nmt | CobKind::Sync => self.foreign(f.id),
            CobKind::Heartbeat(node) if node == self.master => self.foreign(f.id),
            CobKind::Rpdo { number: 1, node } if matches!(self.roles[usize::from(node.get())], Role::Drive(_)) => {
                self.foreign(f.id)
            }
            CobKind::Heartbeat(node) => {
                let running = self.running;
                let Ok(hb) = decode_heartbeat(&f) else { return };
                let Some(w) = self.watch_mut(node) else { return };
                w.last_hb_ns = rx.t_ns;
                w.state = Some(hb.state);
                w.seen = true;
                if hb.state == NmtState::BootUp {
                    w.booted = true;
                }
                if running && hb.state != NmtState::Operational {
                    // The node rebooted or was stopped: its PDOs are gone.
                    self.raise(RigFault::HeartbeatTimeout { node: node.get() });
                }
            }
            CobKind::Emcy(node) => {
                let joint = match self.roles[usize::from(node.get())] {
                    Role::Drive(j) | Role::Encoder(j) => j,
                    Role::None => return,
                };
                let Ok(e) = decode_emcy(&f) else { return };
                self.stats.emcys += 1;
                if !e.is_reset() {
                    if let Some(j) = self.joints.get_mut(usize::from(joint)) {
                        j.emcy_code = e.error_code;
                    }
                    self.raise(RigFault::DriveFault { joint, code: e.error_code });
                }
            }
            CobKind::Tpdo { number, node } => {
                let (joint, bit) = match (self.roles[usize::from(node.get())], number) {
                    (Role::Drive(j), 1) => (j, DRIVE_T1),
                    (Role::Drive(j), 2) => (j, DRIVE_T2),
                    (Role::Encoder(j), 1) => (j, ENC_T1),
                    _ => return,
                };
                if !collecting || rx.t_ns < self.t_sync {
                    self.stats.late_pdos += 1;
                    return;
                }
                self.accept_tpdo(usize::from(joint), bit, rx);
            }
            _ => {}
        }
    }

    fn accept_tpdo(&mut self, i: usize, bit: u8, rx: RxFrame) {
        let Some(j) = self.joints.get_mut(i) else { return };
        let ok = match bit {
            DRIVE_T1 => DriveTpdo1::decode(&rx.frame, j.drive).map(|p| {
                j.statusword = p.statusword;
                j.have_status = true;
                j.theta = j.scaling.theta_from_increments(p.position.wrapping_sub(j.motor_zero));
            }),
            DRIVE_T2 => DriveTpdo2::decode(&rx.frame, j.drive).map(|p| {
                j.velocity = j.scaling.joint_velocity_from_wire(p.velocity);
                j.torque = j.scaling.joint_torque_from_per_mille(p.torque);
                j.torque_steps = p.torque;
            }),
            _ => match EncoderTpdo1::decode(&rx.frame, j.encoder) {
                Ok(p) => match j.scaling.q_from_encoder(p.position) {
                    Ok(q) => {
                        j.q = q;
                        Ok(())
                    }
                    Err(_) => Err(crate::canopen::DecodeError::BadLength { expected: 4, got: 4 }),
                },
                Err(e) => Err(e),
            },
        };
        if ok.is_err() {
            self.stats.bad_pdos += 1;
            return;
        }
        if j.got & bit != 0 {
            self.stats.duplicate_pdos += 1;
            return;
        }
        j.got |= bit;
        if self.joints.iter().all(|j| j.got == ALL_PDOS) {
            let lat = rx.t_ns.saturating_sub(self.t_sync);
            self.stats.complete_cycles += 1;
            self.stats.sum_pdo_latency_ns += lat;
            self.stats.max_pdo_latency_ns = self.stats.max_pdo_latency_ns.max(lat);
        }
    }

    /// A frame only exod may produce came from somebody else.
    fn foreign(&mut self, cob_id: u32) {
        self.stats.foreign_frames += 1;
        self.raise(RigFault::BusConflict { cob_id });
    }

    fn drain(&mut self, collecting: bool) {
        let mut n = 0usize;
        loop {
            match self.bus.try_recv() {
                Ok(Some(rx)) => self.on_rx(rx, collecting),
                Ok(None) => break,
                Err(BusIoError::Receive(e) | BusIoError::Send(e)) => {
                    self.raise(RigFault::ReceiveFailed { errno: e });
                    break;
                }
            }
            n += 1;
            // A flooded bus must not hold the loop past its deadline.
            if collecting && n.is_multiple_of(16) && self.bus.now_ns() >= self.deadline {
                break;
            }
        }
    }

    fn check_heartbeats(&mut self, now: u64) {
        for k in 0..self.nodes.len() {
            let w = self.nodes[k];
            if now.saturating_sub(w.last_hb_ns) > self.t.hb_timeout_ns {
                self.raise(RigFault::HeartbeatTimeout { node: w.node.get() });
            }
        }
    }
}

impl<B: CanBus> Rig for CanRig<B> {
    fn joints(&self) -> usize {
        self.joints.len()
    }

    fn begin_cycle(&mut self) -> Result<(), RigFault> {
        self.stats.cycles += 1;
        self.rpdo_sent = false;
        for j in &mut self.joints {
            j.got = 0;
        }
        // Whatever came in since the last read belongs to no cycle any more.
        self.drain(false);
        let now = self.bus.now_ns();
        self.check_heartbeats(now);
        self.send_safe_if_due();
        let t_sync = self.bus.now_ns();
        if self.stats.syncs_sent > 0 {
            let dt = t_sync.saturating_sub(self.t_sync);
            let s = &mut self.stats;
            s.min_sync_interval_ns = if s.min_sync_interval_ns == 0 { dt } else { s.min_sync_interval_ns.min(dt) };
            s.max_sync_interval_ns = s.max_sync_interval_ns.max(dt);
        }
        self.t_sync = t_sync;
        self.deadline = t_sync + self.t.deadline_ns;
        if self.send(&encode_sync()) {
            self.stats.syncs_sent += 1;
        }
        if let Err(BusIoError::Send(e) | BusIoError::Receive(e)) = self.send_master_heartbeat_if_due(t_sync) {
            self.stats.send_failures += 1;
            self.raise(RigFault::SendFailed { errno: e });
        }
        self.send_safe_if_due();
        self.status()
    }

    fn read(&mut self, readings: &mut [JointReading]) -> Result<(), RigFault> {
        loop {
            self.drain(true);
            if self.joints.iter().all(|j| j.got == ALL_PDOS) {
                break;
            }
            if self.bus.now_ns() >= self.deadline {
                break;
            }
            if let Err(BusIoError::Receive(e) | BusIoError::Send(e)) = self.bus.wait(self.deadline) {
                self.raise(RigFault::ReceiveFailed { errno: e });
                break;
            }
        }
        let now = self.bus.now_ns();
        let limit = self.t.missing_limit;
        for i in 0..self.joints.len() {
            let mut sensor_fault = false;
            let mut drive_fault = None;
            {
                let j = &mut self.joints[i];
                for (k, bit) in [DRIVE_T1, DRIVE_T2, ENC_T1].into_iter().enumerate() {
                    if j.got & bit != 0 {
                        j.miss_row[k] = 0;
                    } else {
                        j.miss_row[k] = j.miss_row[k].saturating_add(1);
                        j.miss_total[k] += 1;
                        self.stats.missing_pdos += 1;
                        if j.miss_row[k] >= limit {
                            sensor_fault = true;
                        }
                    }
                }
                if j.got & DRIVE_T1 != 0 {
                    let sw = Statusword(j.statusword);
                    let state = sw.state();
                    if !state.is_fault() {
                        j.reset_until = None;
                    }
                    if sw.fault() || state.is_fault() {
                        if j.reset_until.is_none_or(|t| now >= t) {
                            drive_fault = Some(j.emcy_code);
                        }
                    } else if state == DriveState::OperationEnabled {
                        j.was_enabled = self.target_enabled;
                    } else if j.was_enabled && self.target_enabled {
                        // The drive left Operation enabled by itself: never re-enable it
                        // behind the operator's back.
                        drive_fault = Some(j.emcy_code);
                        j.was_enabled = false;
                    }
                }
                if let Some(r) = readings.get_mut(i) {
                    *r = JointReading {
                        q: j.q,
                        theta: j.theta,
                        torque_actual: j.torque,
                        torque_steps: i32::from(j.torque_steps),
                        fresh: j.got & (DRIVE_T1 | ENC_T1) == DRIVE_T1 | ENC_T1,
                    };
                }
            }
            if sensor_fault {
                self.raise(RigFault::SensorTimeout { joint: i as u8 });
            }
            if let Some(code) = drive_fault {
                self.raise(RigFault::DriveFault { joint: i as u8, code });
            }
        }
        self.send_safe_if_due();
        self.status()
    }

    fn write(&mut self, torque_nm: &[f64]) -> Result<(), RigFault> {
        if !self.rpdo_sent {
            self.send_rpdos(Some(torque_nm));
        }
        self.status()
    }

    fn set_enabled(&mut self, enabled: bool) -> Result<(), RigFault> {
        if enabled {
            self.status()?;
            if !self.target_enabled {
                for j in &mut self.joints {
                    j.was_enabled = false;
                }
            }
            self.target_enabled = true;
            return Ok(());
        }
        self.target_enabled = false;
        for j in &mut self.joints {
            j.was_enabled = false;
        }
        if !self.rpdo_sent {
            self.send_rpdos(None);
        }
        self.status()
    }

    fn is_enabled(&self) -> bool {
        self.target_enabled
            && self.latched.is_none()
            && self
                .joints
                .iter()
                .all(|j| j.have_status && DriveState::from_statusword(j.statusword) == DriveState::OperationEnabled)
    }

    /// Whole cycles as the loop runs them (SYNC, TPDOs, one RPDO1 with Disable voltage and
    /// zero torque, exod's heartbeat) until every drive's statusword shows Switch on disabled or
    /// Fault, or `shutdown_timeout_s` has passed; then NMT Enter pre-operational to every node.
    /// The socket closes when the rig is dropped. Nothing here can enable: the target is
    /// Disabled.
    fn shutdown(&mut self) -> ShutdownReport {
        let drives = self.joints.len();
        if !self.running {
            return ShutdownReport { drives, ..ShutdownReport::default() };
        }
        self.target_enabled = false;
        let start = self.bus.now_ns();
        let deadline = start.saturating_add(self.t.shutdown_timeout_ns);
        let mut readings = vec![JointReading::default(); drives];
        let mut confirmed;
        let mut cycles = 0;
        loop {
            let cycle_start = self.bus.now_ns();
            let _ = self.begin_cycle();
            let _ = self.read(&mut readings);
            if !self.rpdo_sent {
                self.send_rpdos(None);
            }
            cycles += 1;
            // A statusword of the first cycle shows the state before its Disable voltage.
            confirmed = if cycles > 1 { self.drives_confirm_disabled() } else { 0 };
            let now = self.bus.now_ns();
            if confirmed == drives || now >= deadline {
                break;
            }
            let _ = self.bus.wait(cycle_start.saturating_add(self.t.period_ns).min(deadline));
        }
        let wait_ns = self.bus.now_ns().saturating_sub(start);
        self.send_pre_operational();
        self.running = false;
        ShutdownReport { drives, confirmed, cycles, wait_ns }
    }

    fn reset_fault(&mut self) -> Result<(), RigFault> {
        let now = self.bus.now_ns();
        self.latched = None;
        self.target_enabled = false;
        for j in &mut self.joints {
            j.seq.request_fault_reset();
            j.reset_until = Some(now + self.t.reset_timeout_ns);
            j.miss_row = [0; 3];
            j.emcy_code = 0;
            j.was_enabled = false;
        }
        // What still holds is latched again at once.
        if self.bus_off {
            self.raise(RigFault::BusError { class: ErrorClass::BUS_OFF });
        }
        for k in 0..self.nodes.len() {
            let w = self.nodes[k];
            let stale = now.saturating_sub(w.last_hb_ns) > self.t.hb_timeout_ns;
            if self.running && (stale || w.state != Some(NmtState::Operational)) {
                self.raise(RigFault::HeartbeatTimeout { node: w.node.get() });
            }
        }
        self.status()
    }
}

/// A rig dropped while running (its owner panicked, or never called [`Rig::shutdown`]): the
/// last frames it can still send leave the drives disabled and the nodes pre-operational. No
/// wait for a confirmation here.
impl<B: CanBus> Drop for CanRig<B> {
    fn drop(&mut self) {
        if self.running {
            self.send_disable_voltage_now();
            self.send_pre_operational();
            self.running = false;
        }
    }
}
