//! [`CanRigConfig`]: what the CAN rig needs to know, as exod's config holds it under
//! `[rig.can]` with one `[[rig.can.joint]]` per joint. Unknown keys are rejected; every value is
//! checked by [`CanRigConfig::validate`], whose errors name the key (relative to `rig.can`).
//!
//! # Bus load
//!
//! [`BusPlan`] is the bus budget a config implies: per cycle one SYNC (0 data bytes) for the
//! bus and, per joint, the drive's RPDO1 (4 bytes), TPDO1 (6) and TPDO2 (6) and the encoder's
//! TPDO1 (4); the heartbeats (1 byte) of both nodes of every joint and exod's own, averaged
//! over their periods. Every frame is charged its classic-CAN worst case for its data length
//! ([`frame_bits_worst_case`]: 11-bit id, maximal bit stuffing, interframe space; 135 bits for
//! 8 bytes). [`CanRigConfig::validate_for_period`] rejects a plan above `max_bus_load`: on a
//! fuller bus the lowest-priority TPDOs (the encoder's) miss their deadline first, and the
//! retransmissions after an error have no room.

use serde::Deserialize;

use crate::canopen::units::{Scaling, ScalingParams, UnitsError, VelocityUnit};
use crate::canopen::NodeId;

/// How bring-up puts each node into a known state before configuring it.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum NmtReset {
    /// NMT Reset communication to each node, then wait for its boot-up (the default: PDO and
    /// heartbeat objects return to their power-on values; the drive's CiA 402 state is kept).
    #[default]
    Communication,
    /// NMT Reset node to each node, then wait for its boot-up (application reset too).
    Node,
    /// No reset: wait for a boot-up or any heartbeat of each node.
    None,
}

/// The unit of the drive's velocity actual value 0x606C.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VelocityUnitConfig {
    /// Position increments per second (CiA 402 default factor group).
    #[default]
    IncrementsPerSecond,
    /// Motor revolutions per minute.
    Rpm,
}

/// One joint: a CiA 402 drive (motor, reducer, cable) and a CiA 406 joint encoder.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CanJointConfig {
    /// Node id of the drive, 1..=127 (`drive_node`).
    pub drive_node: u8,
    /// Node id of the joint encoder, 1..=127 (`encoder_node`).
    pub encoder_node: u8,
    /// Drive position increments per motor revolution (`motor_increments_per_rev`).
    pub motor_increments_per_rev: u32,
    /// Motor revolutions per gearbox output revolution (`gear_ratio`).
    pub gear_ratio: f64,
    /// Gearbox output revolutions per joint revolution: the cable/pulley stage
    /// (`pulley_ratio`).
    pub pulley_ratio: f64,
    /// Positive motor increments turn the joint negative (`motor_inverted`, default false).
    #[serde(default)]
    pub motor_inverted: bool,
    /// The drive's rated torque 0x6076, mN·m, motor side (`rated_torque_mnm`); bring-up reads
    /// 0x6076 and refuses a drive that reports another value, since the torque scaling
    /// depends on it.
    pub rated_torque_mnm: u32,
    /// Joint encoder counts per joint revolution, 1..=2^32 (`encoder_counts_per_rev`).
    pub encoder_counts_per_rev: u64,
    /// Joint encoder count at q = 0 (`encoder_zero_offset`).
    pub encoder_zero_offset: u32,
    /// The joint encoder counts down for positive q (`encoder_inverted`, default false).
    #[serde(default)]
    pub encoder_inverted: bool,
    /// Unit of 0x606C (`velocity_unit`: "increments_per_second" (default) or "rpm").
    #[serde(default)]
    pub velocity_unit: VelocityUnitConfig,
    /// The position actual value 0x6064 at θ = 0 (`motor_offset_increments`), for a drive
    /// with an absolute motor encoder. Absent (the default): bring-up sets it so that θ = q
    /// at bring-up, i.e. it assumes the spring is relaxed then (the shank hanging at rest).
    #[serde(default)]
    pub motor_offset_increments: Option<i32>,
    /// The drive's own torque limit, joint side, N·m (`max_torque_nm`): written to 0x6072 (‰
    /// of rated torque, rounded down) and read back at bring-up, so the drive limits the torque
    /// whatever it is commanded. exod fills in the joint's `torque_limit_nm` when absent (and
    /// refuses a larger value); the CAN rig alone writes 1000 ‰ (the rated torque).
    #[serde(default)]
    pub max_torque_nm: Option<f64>,
    /// What the drive does when it loses exod (its heartbeat consumer 0x1016 trips): 0x6007
    /// (`abort_connection_option`: "quick_stop" (default), "disable_voltage" or "fault").
    #[serde(default)]
    pub abort_connection_option: AbortConnectionOption,
    /// How the drive's quick stop ends: 0x605A (`quick_stop_option`: "quick_stop_ramp"
    /// (default: torque ramped off on the quick-stop ramp, then Switch on disabled),
    /// "slow_down_ramp", "disable" (at once), or "quick_stop_ramp_stay" / "slow_down_ramp_stay"
    /// (stay in Quick stop active)).
    #[serde(default)]
    pub quick_stop_option: QuickStopOption,
    /// How the drive reacts to its own faults: 0x605E (`fault_reaction_option`: "disable"
    /// (default: the power stage off at once, stop category 0), "slow_down_ramp" or
    /// "quick_stop_ramp").
    #[serde(default)]
    pub fault_reaction_option: FaultReactionOption,
}

/// 0x6007 abort connection option code (CiA 402): the drive's reaction to a lost master. "No
/// action" (0) is not offered: the drive would go on following its last target.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum AbortConnectionOption {
    /// 1: fault signal (the drive goes to Fault, and needs a fault reset).
    Fault,
    /// 2: Disable voltage command (the power stage off at once).
    DisableVoltage,
    /// 3: Quick stop command (the drive stops as 0x605A says).
    #[default]
    QuickStop,
}

impl AbortConnectionOption {
    /// The value of 0x6007.
    pub const fn code(self) -> i16 {
        match self {
            Self::Fault => 1,
            Self::DisableVoltage => 2,
            Self::QuickStop => 3,
        }
    }
}

/// 0x605A quick stop option code (CiA 402), the options that make sense in torque mode.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum QuickStopOption {
    /// 0: disable the drive function at once (the power stage off).
    Disable,
    /// 1: slow down on the slow-down ramp, then Switch on disabled.
    SlowDownRamp,
    /// 2: slow down on the quick-stop ramp, then Switch on disabled.
    #[default]
    QuickStopRamp,
    /// 5: slow down on the slow-down ramp and stay in Quick stop active.
    SlowDownRampStay,
    /// 6: slow down on the quick-stop ramp and stay in Quick stop active.
    QuickStopRampStay,
}

impl QuickStopOption {
    /// The value of 0x605A.
    pub const fn code(self) -> i16 {
        match self {
            Self::Disable => 0,
            Self::SlowDownRamp => 1,
            Self::QuickStopRamp => 2,
            Self::SlowDownRampStay => 5,
            Self::QuickStopRampStay => 6,
        }
    }
}

/// 0x605E fault reaction option code (CiA 402).
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FaultReactionOption {
    /// 0: disable the drive function (the power stage off at once).
    #[default]
    Disable,
    /// 1: slow down on the slow-down ramp.
    SlowDownRamp,
    /// 2: slow down on the quick-stop ramp.
    QuickStopRamp,
}

impl FaultReactionOption {
    /// The value of 0x605E.
    pub const fn code(self) -> i16 {
        match self {
            Self::Disable => 0,
            Self::SlowDownRamp => 1,
            Self::QuickStopRamp => 2,
        }
    }
}

/// 0x6072 when no `max_torque_nm` is given to the CAN rig alone: the rated torque.
pub const DEFAULT_MAX_TORQUE_PER_MILLE: u16 = 1000;

impl CanJointConfig {
    /// The codec's scaling parameters for this joint.
    pub fn scaling_params(&self) -> ScalingParams {
        ScalingParams {
            motor_increments_per_rev: self.motor_increments_per_rev,
            gear_ratio: self.gear_ratio,
            pulley_ratio: self.pulley_ratio,
            motor_inverted: self.motor_inverted,
            velocity_unit: match self.velocity_unit {
                VelocityUnitConfig::IncrementsPerSecond => VelocityUnit::IncrementsPerSecond,
                VelocityUnitConfig::Rpm => VelocityUnit::RevolutionsPerMinute,
            },
            rated_torque_mnm: self.rated_torque_mnm,
            encoder_counts_per_rev: self.encoder_counts_per_rev,
            encoder_offset: self.encoder_zero_offset,
            encoder_inverted: self.encoder_inverted,
        }
    }

    /// The validated scaling.
    pub fn scaling(&self) -> Result<Scaling, UnitsError> {
        Scaling::new(self.scaling_params())
    }

    /// The value bring-up writes to the drive's max torque 0x6072, ‰ of rated torque (`None`
    /// if `max_torque_nm` does not convert to 1..=65535 ‰, which validation rejects).
    pub fn max_torque_per_mille(&self) -> Option<u16> {
        match self.max_torque_nm {
            None => Some(DEFAULT_MAX_TORQUE_PER_MILLE),
            Some(nm) => self.scaling().ok()?.max_torque_per_mille(nm),
        }
    }
}

fn d_master_node_id() -> u8 {
    127
}
fn d_master_hb() -> f64 {
    0.05
}
fn d_node_hb() -> f64 {
    0.05
}
fn d_hb_timeout() -> f64 {
    0.25
}
fn d_consumer() -> f64 {
    0.25
}
fn d_deadline() -> f64 {
    0.6
}
fn d_missing() -> u32 {
    3
}
fn d_sdo_timeout() -> f64 {
    0.5
}
fn d_sdo_retries() -> u32 {
    2
}
fn d_boot() -> f64 {
    5.0
}
fn d_reset() -> f64 {
    0.5
}
fn d_shutdown() -> f64 {
    0.5
}
fn d_bitrate() -> u32 {
    1_000_000
}
fn d_max_load() -> f64 {
    0.5
}

/// Worst-case length on the wire of a classic CAN data frame with an 11-bit identifier and
/// `data_bytes` (0..=8, more counts as 8) data bytes, in bits: 47 fixed bits (frame, CRC, ACK,
/// EOF and the 3-bit interframe space) + 8 per data byte + the stuff bits, at most one per 4
/// bits of the 34 + 8n stuffed ones (Davis et al. 2007). 0 bytes: 55, 8 bytes: 135.
pub const fn frame_bits_worst_case(data_bytes: u32) -> u32 {
    let n = if data_bytes > 8 { 8 } else { data_bytes };
    47 + 8 * n + (34 + 8 * n - 1) / 4
}

/// Data lengths of the frames of the wire contract ([`crate::canopen::pdo`]).
const SYNC_BYTES: u32 = 0;
const RPDO1_BYTES: u32 = 4;
const DRIVE_TPDO1_BYTES: u32 = 6;
const DRIVE_TPDO2_BYTES: u32 = 6;
const ENCODER_TPDO1_BYTES: u32 = 4;
const HEARTBEAT_BYTES: u32 = 1;

/// The bus budget of a CAN rig: what one bus carries per cycle, charged at the worst case.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusPlan {
    /// Loop period: one SYNC and one set of PDOs per period, s.
    pub period_s: f64,
    /// Bit rate of the bus, bit/s.
    pub bitrate_bps: f64,
    /// Heartbeat period of every node, s (0: none).
    pub node_heartbeat_period_s: f64,
    /// Period of exod's own heartbeat, s (0: none).
    pub master_heartbeat_period_s: f64,
}

impl BusPlan {
    /// The SYNC's bits per cycle, shared by all joints.
    pub const SYNC_BITS: u32 = frame_bits_worst_case(SYNC_BYTES);
    /// The cyclic PDOs of one joint per cycle, bits: RPDO1, drive TPDO1 and TPDO2, encoder
    /// TPDO1.
    pub const PDO_BITS_PER_JOINT: u32 = frame_bits_worst_case(RPDO1_BYTES)
        + frame_bits_worst_case(DRIVE_TPDO1_BYTES)
        + frame_bits_worst_case(DRIVE_TPDO2_BYTES)
        + frame_bits_worst_case(ENCODER_TPDO1_BYTES);
    /// One heartbeat frame, bits.
    pub const HEARTBEAT_BITS: u32 = frame_bits_worst_case(HEARTBEAT_BYTES);
    /// CANopen nodes per joint, each with its heartbeat: the drive and the joint encoder.
    pub const NODES_PER_JOINT: u32 = 2;

    fn heartbeat_bits_per_cycle(&self, period: f64) -> f64 {
        if period > 0.0 {
            f64::from(Self::HEARTBEAT_BITS) * self.period_s / period
        } else {
            0.0
        }
    }

    /// Bits one joint adds per cycle: its PDOs and its nodes' heartbeats.
    pub fn bits_per_joint(&self) -> f64 {
        f64::from(Self::PDO_BITS_PER_JOINT)
            + f64::from(Self::NODES_PER_JOINT) * self.heartbeat_bits_per_cycle(self.node_heartbeat_period_s)
    }

    /// Bits on the bus per cycle with `joints` joints.
    pub fn bits_per_cycle(&self, joints: usize) -> f64 {
        f64::from(Self::SYNC_BITS)
            + self.heartbeat_bits_per_cycle(self.master_heartbeat_period_s)
            + joints as f64 * self.bits_per_joint()
    }

    /// The fraction of the bus's capacity (1.0 = 100 %) that `joints` joints use; infinite
    /// for a period or bit rate that is not positive.
    pub fn load(&self, joints: usize) -> f64 {
        let capacity = self.period_s * self.bitrate_bps;
        if !(capacity.is_finite() && capacity > 0.0) {
            return f64::INFINITY;
        }
        self.bits_per_cycle(joints) / capacity
    }

    /// The fraction one joint adds ([`BusPlan::load`] of n + 1 joints minus that of n).
    pub fn load_per_joint(&self) -> f64 {
        self.load(1) - self.load(0)
    }

    /// The most joints whose load stays at or below `max_load` (0 if not even one fits), up to
    /// [`CanRigConfig::MAX_JOINTS`].
    pub fn max_joints(&self, max_load: f64) -> usize {
        (1..=CanRigConfig::MAX_JOINTS).take_while(|&n| self.load(n) <= max_load).last().unwrap_or(0)
    }
}

/// The CAN rig (`[rig.can]`). Times are in seconds; the defaults suit a real 1 Mbit/s bus
/// at 1 kHz, and every one of them can be raised for a slow bus or a virtual machine.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CanRigConfig {
    /// SocketCAN interface (`interface`, e.g. "can0", "vcan0").
    pub interface: String,
    /// exod's own node id: it produces its heartbeat on 0x700 + this (`master_node_id`,
    /// default 127, i.e. 0x77F), which the drives' heartbeat consumers (0x1016) watch.
    #[serde(default = "d_master_node_id")]
    pub master_node_id: u8,
    /// Period of exod's heartbeat, s (`master_heartbeat_period_s`, default 0.05). Sent from
    /// the cycle, so in steps of the loop period.
    #[serde(default = "d_master_hb")]
    pub master_heartbeat_period_s: f64,
    /// Heartbeat producer time written to every node's 0x1017, s (`node_heartbeat_period_s`,
    /// default 0.05; whole ms).
    #[serde(default = "d_node_hb")]
    pub node_heartbeat_period_s: f64,
    /// A node whose last heartbeat is older than this is lost (`heartbeat_timeout_s`,
    /// default 0.25; more than `node_heartbeat_period_s`).
    #[serde(default = "d_hb_timeout")]
    pub heartbeat_timeout_s: f64,
    /// Heartbeat consumer time written to each drive's 0x1016:1 for exod's heartbeat, s
    /// (`drive_heartbeat_consumer_timeout_s`, default 0.25): the drive stops itself if exod's
    /// heartbeat stops for this long.
    #[serde(default = "d_consumer")]
    pub drive_heartbeat_consumer_timeout_s: f64,
    /// When [`Rig::read`](crate::Rig::read) stops waiting for this cycle's TPDOs, as a fraction
    /// of the period after SYNC (`sync_deadline_fraction`, default 0.6, in (0, 1)).
    #[serde(default = "d_deadline")]
    pub sync_deadline_fraction: f64,
    /// This many cycles in a row without one of a joint's TPDOs is a sensor fault
    /// (`missing_pdo_limit`, default 3).
    #[serde(default = "d_missing")]
    pub missing_pdo_limit: u32,
    /// How long bring-up waits for each SDO answer, s (`sdo_timeout_s`, default 0.5).
    #[serde(default = "d_sdo_timeout")]
    pub sdo_timeout_s: f64,
    /// How often a timed-out SDO transfer is repeated (`sdo_retries`, default 2; aborts are
    /// not retried).
    #[serde(default = "d_sdo_retries")]
    pub sdo_retries: u32,
    /// How long bring-up waits for each node's boot-up, and for its heartbeat to show
    /// Operational after NMT start, s (`boot_timeout_s`, default 5).
    #[serde(default = "d_boot")]
    pub boot_timeout_s: f64,
    /// After [`Rig::reset_fault`](crate::Rig::reset_fault), how long a drive may still show
    /// Fault before that is a fault again, s (`fault_reset_timeout_s`, default 0.5).
    #[serde(default = "d_reset")]
    pub fault_reset_timeout_s: f64,
    /// How bring-up resets the nodes (`nmt_reset`: "communication" (default), "node", "none").
    #[serde(default)]
    pub nmt_reset: NmtReset,
    /// At the end ([`CanRig::shutdown`](super::CanRig::shutdown)), how long the rig keeps
    /// cycling Disable voltage until every drive's statusword confirms it, before it sends NMT
    /// Enter pre-operational anyway, s (`shutdown_timeout_s`, default 0.5).
    #[serde(default = "d_shutdown")]
    pub shutdown_timeout_s: f64,
    /// Bit rate of the bus, bit/s (`bitrate_bps`, default 1 000 000; classic CAN, 10 000 to
    /// 1 000 000). Only for the bus-load check: the interface's bit rate is set by the system
    /// (systemd-networkd), not by exod.
    #[serde(default = "d_bitrate")]
    pub bitrate_bps: u32,
    /// The most of the bus's capacity the plan may use, a fraction (`max_bus_load`, default
    /// 0.5, in (0, 1]): [`CanRigConfig::validate_for_period`] rejects more (see [`BusPlan`]).
    #[serde(default = "d_max_load")]
    pub max_bus_load: f64,
    /// The joints, in the rig's joint order (`[[rig.can.joint]]`).
    #[serde(rename = "joint")]
    pub joints: Vec<CanJointConfig>,
}

/// A config value that cannot be used: the key (relative to `rig.can`) and why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct CanConfigError {
    /// The key, e.g. `joint[0].gear_ratio`.
    pub key: String,
    /// What is wrong with it.
    pub reason: String,
}

fn err(key: impl Into<String>, reason: impl Into<String>) -> CanConfigError {
    CanConfigError { key: key.into(), reason: reason.into() }
}

/// Seconds to ns (saturating; the value has been validated as finite and positive).
pub(crate) fn ns(s: f64) -> u64 {
    (s * 1e9).round().clamp(0.0, u64::MAX as f64) as u64
}

/// Seconds as whole ms for a u16 object (0x1016 / 0x1017), if it fits in 1..=65535.
pub(crate) fn ms_u16(s: f64) -> Option<u16> {
    let ms = (s * 1000.0).round();
    (1.0..=65535.0).contains(&ms).then_some(ms as u16)
}

impl CanRigConfig {
    /// The most joints a CAN rig drives.
    pub const MAX_JOINTS: usize = 8;

    /// The `[rig.can]` section of a whole TOML document (exod.toml), if it has one. Other
    /// sections and keys of the document are ignored here; the section itself is strict.
    pub fn from_toml_document(text: &str) -> Result<Option<Self>, toml::de::Error> {
        #[derive(Deserialize)]
        struct Doc {
            #[serde(default)]
            rig: Option<RigSection>,
        }
        #[derive(Deserialize)]
        struct RigSection {
            #[serde(default)]
            can: Option<CanRigConfig>,
        }
        let doc: Doc = toml::from_str(text)?;
        Ok(doc.rig.and_then(|r| r.can))
    }

    /// Checks every value; the first problem found, with its key.
    pub fn validate(&self) -> Result<(), CanConfigError> {
        let name = &self.interface;
        if name.is_empty() || name.len() > 15 || name.bytes().any(|b| b == b'/' || b.is_ascii_whitespace() || b == 0) {
            return Err(err("interface", format!("{name:?} is not a network interface name (1..=15 bytes, no '/')")));
        }
        if NodeId::new(self.master_node_id).is_none() {
            return Err(err("master_node_id", format!("{} is not a node id in 1..=127", self.master_node_id)));
        }
        let positive = [
            ("master_heartbeat_period_s", self.master_heartbeat_period_s),
            ("node_heartbeat_period_s", self.node_heartbeat_period_s),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s),
            ("drive_heartbeat_consumer_timeout_s", self.drive_heartbeat_consumer_timeout_s),
            ("sdo_timeout_s", self.sdo_timeout_s),
            ("boot_timeout_s", self.boot_timeout_s),
            ("fault_reset_timeout_s", self.fault_reset_timeout_s),
            ("shutdown_timeout_s", self.shutdown_timeout_s),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
                return Err(err(key, format!("{v} s must be > 0 and at most 3600")));
            }
        }
        for (key, v) in [
            ("node_heartbeat_period_s", self.node_heartbeat_period_s),
            ("drive_heartbeat_consumer_timeout_s", self.drive_heartbeat_consumer_timeout_s),
        ] {
            if ms_u16(v).is_none() {
                return Err(err(key, format!("{v} s must be 0.001..=65.535 (whole ms in a u16 object)")));
            }
        }
        if self.heartbeat_timeout_s <= self.node_heartbeat_period_s {
            return Err(err(
                "heartbeat_timeout_s",
                format!(
                    "{} s must exceed node_heartbeat_period_s = {} s (twice it or more is usual)",
                    self.heartbeat_timeout_s, self.node_heartbeat_period_s
                ),
            ));
        }
        if self.drive_heartbeat_consumer_timeout_s <= self.master_heartbeat_period_s {
            return Err(err(
                "drive_heartbeat_consumer_timeout_s",
                format!(
                    "{} s must exceed master_heartbeat_period_s = {} s",
                    self.drive_heartbeat_consumer_timeout_s, self.master_heartbeat_period_s
                ),
            ));
        }
        let f = self.sync_deadline_fraction;
        if !(f.is_finite() && f > 0.0 && f < 1.0) {
            return Err(err("sync_deadline_fraction", format!("{f} must be in (0, 1): a fraction of the period")));
        }
        if !(1..=1000).contains(&self.missing_pdo_limit) {
            return Err(err("missing_pdo_limit", format!("{} must be in 1..=1000", self.missing_pdo_limit)));
        }
        if !(10_000..=1_000_000).contains(&self.bitrate_bps) {
            return Err(err(
                "bitrate_bps",
                format!("{} bit/s must be in 10000..=1000000 (classic CAN)", self.bitrate_bps),
            ));
        }
        let l = self.max_bus_load;
        if !(l.is_finite() && l > 0.0 && l <= 1.0) {
            return Err(err("max_bus_load", format!("{l} must be in (0, 1]: a fraction of the bus's capacity")));
        }
        if self.sdo_retries > 10 {
            return Err(err("sdo_retries", format!("{} must be at most 10", self.sdo_retries)));
        }
        if self.joints.is_empty() || self.joints.len() > Self::MAX_JOINTS {
            return Err(err(
                "joint",
                format!("{} joints given, need 1..={} ([[rig.can.joint]])", self.joints.len(), Self::MAX_JOINTS),
            ));
        }
        let mut seen: Vec<(u8, String)> = vec![(self.master_node_id, "master_node_id".into())];
        for (i, j) in self.joints.iter().enumerate() {
            for (key, id) in [("drive_node", j.drive_node), ("encoder_node", j.encoder_node)] {
                let key = format!("joint[{i}].{key}");
                if NodeId::new(id).is_none() {
                    return Err(err(key, format!("{id} is not a node id in 1..=127")));
                }
                if let Some((_, other)) = seen.iter().find(|(n, _)| *n == id) {
                    return Err(err(key, format!("node id {id} is already used by {other}")));
                }
                seen.push((id, key));
            }
            let k = |s: &str| format!("joint[{i}].{s}");
            j.scaling().map_err(|e| match e {
                UnitsError::ZeroIncrements => err(k("motor_increments_per_rev"), "must be > 0"),
                UnitsError::BadRatio(r) => err(
                    if j.gear_ratio.is_finite() && j.gear_ratio > 0.0 { k("pulley_ratio") } else { k("gear_ratio") },
                    format!("ratio {r} must be finite and > 0"),
                ),
                UnitsError::ZeroRatedTorque => err(k("rated_torque_mnm"), "must be > 0"),
                UnitsError::BadEncoderResolution(c) => {
                    err(k("encoder_counts_per_rev"), format!("{c} outside 1..=2^32"))
                }
                UnitsError::OffsetOutOfRange { offset, counts_per_rev } => err(
                    k("encoder_zero_offset"),
                    format!("{offset} must be below encoder_counts_per_rev = {counts_per_rev}"),
                ),
                UnitsError::EncoderOutOfRange { .. } => err(k("encoder_counts_per_rev"), e.to_string()),
            })?;
            if let Some(nm) = j.max_torque_nm {
                if !(nm.is_finite() && nm > 0.0 && j.max_torque_per_mille().is_some()) {
                    return Err(err(
                        k("max_torque_nm"),
                        format!("{nm} N·m must be positive and convert to 1..=65535 ‰ of the rated torque"),
                    ));
                }
            }
        }
        Ok(())
    }

    /// [`CanRigConfig::validate`] plus the checks that need the loop period (s).
    pub fn validate_for_period(&self, period_s: f64) -> Result<(), CanConfigError> {
        self.validate()?;
        if !(period_s.is_finite() && period_s > 0.0 && period_s <= 1.0) {
            return Err(err("(loop period)", format!("{period_s} s must be in (0, 1]")));
        }
        if self.master_heartbeat_period_s < period_s {
            return Err(err(
                "master_heartbeat_period_s",
                format!(
                    "{} s is shorter than the loop period {period_s} s (it is sent from the cycle)",
                    self.master_heartbeat_period_s
                ),
            ));
        }
        if self.heartbeat_timeout_s < 2.0 * period_s {
            return Err(err(
                "heartbeat_timeout_s",
                format!("{} s must be at least two loop periods ({} s)", self.heartbeat_timeout_s, 2.0 * period_s),
            ));
        }
        let plan = self.bus_plan(period_s);
        let load = plan.load(self.joints.len());
        if load > self.max_bus_load {
            return Err(err(
                "max_bus_load",
                format!(
                    "{} joint(s) at a {} s period on {} bit/s load the bus to {:.1} % (worst case, {:.1} bits per \
                     cycle), above max_bus_load = {:.1} %; {} joint(s) fit",
                    self.joints.len(),
                    period_s,
                    self.bitrate_bps,
                    100.0 * load,
                    plan.bits_per_cycle(self.joints.len()),
                    100.0 * self.max_bus_load,
                    plan.max_joints(self.max_bus_load)
                ),
            ));
        }
        Ok(())
    }

    /// The bus budget of this config at a loop period of `period_s`.
    pub fn bus_plan(&self, period_s: f64) -> BusPlan {
        BusPlan {
            period_s,
            bitrate_bps: f64::from(self.bitrate_bps),
            node_heartbeat_period_s: self.node_heartbeat_period_s,
            master_heartbeat_period_s: self.master_heartbeat_period_s,
        }
    }
}

/// A complete `[rig.can]` section for one knee (drive node 1, encoder node 2, the
/// defaults spelled out) — the documentation's example and the tests' fixture.
pub const EXAMPLE_TOML: &str = r#"
[rig.can]
interface = "vcan0"
master_node_id = 127
master_heartbeat_period_s = 0.05
node_heartbeat_period_s = 0.05
heartbeat_timeout_s = 0.25
drive_heartbeat_consumer_timeout_s = 0.25
sync_deadline_fraction = 0.6
missing_pdo_limit = 3
sdo_timeout_s = 0.5
sdo_retries = 2
boot_timeout_s = 5.0
fault_reset_timeout_s = 0.5
nmt_reset = "communication"
shutdown_timeout_s = 0.5
bitrate_bps = 1000000
max_bus_load = 0.5

[[rig.can.joint]]
drive_node = 1
encoder_node = 2
motor_increments_per_rev = 4096
gear_ratio = 30.0
pulley_ratio = 1.0
motor_inverted = false
rated_torque_mnm = 250
encoder_counts_per_rev = 131072
encoder_zero_offset = 0
encoder_inverted = false
velocity_unit = "increments_per_second"
abort_connection_option = "quick_stop"
quick_stop_option = "quick_stop_ramp"
fault_reaction_option = "disable"
"#;

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> CanRigConfig {
        CanRigConfig::from_toml_document(EXAMPLE_TOML).unwrap().unwrap()
    }

    #[test]
    fn example_parses_and_validates() {
        let c = example();
        c.validate().unwrap();
        c.validate_for_period(0.001).unwrap();
        assert_eq!(c.joints.len(), 1);
        assert_eq!(c.joints[0].motor_offset_increments, None);
        assert_eq!(c.nmt_reset, NmtReset::Communication);
    }

    #[test]
    fn defaults_fill_in_and_unknown_keys_are_rejected() {
        let minimal = r#"
            [rig]
            kind = "can"
            [rig.can]
            interface = "can0"
            [[rig.can.joint]]
            drive_node = 3
            encoder_node = 4
            motor_increments_per_rev = 4096
            gear_ratio = 30.0
            pulley_ratio = 1.5
            rated_torque_mnm = 250
            encoder_counts_per_rev = 16384
            encoder_zero_offset = 100
            [loop]
            period_s = 0.001
        "#;
        let c = CanRigConfig::from_toml_document(minimal).unwrap().unwrap();
        c.validate_for_period(0.001).unwrap();
        assert_eq!((c.master_node_id, c.missing_pdo_limit, c.sdo_retries), (127, 3, 2));
        assert!(CanRigConfig::from_toml_document("[loop]\nperiod_s = 0.001\n").unwrap().is_none());
        let typo = EXAMPLE_TOML.replace("sdo_retries", "sdo_retry");
        let e = CanRigConfig::from_toml_document(&typo).unwrap_err().to_string();
        assert!(e.contains("sdo_retry"), "{e}");
        let typo = EXAMPLE_TOML.replace("gear_ratio", "gearratio");
        assert!(CanRigConfig::from_toml_document(&typo).is_err());
    }

    #[test]
    fn bad_values_name_their_key() {
        type Case = (fn(&mut CanRigConfig), &'static str);
        let cases: Vec<Case> = vec![
            (|c| c.interface = String::new(), "interface"),
            (|c| c.interface = "a/b".into(), "interface"),
            (|c| c.master_node_id = 0, "master_node_id"),
            (|c| c.master_node_id = 1, "joint[0].drive_node"),
            (|c| c.joints[0].encoder_node = 1, "joint[0].encoder_node"),
            (|c| c.joints[0].drive_node = 200, "joint[0].drive_node"),
            (|c| c.sync_deadline_fraction = 1.0, "sync_deadline_fraction"),
            (|c| c.sync_deadline_fraction = f64::NAN, "sync_deadline_fraction"),
            (|c| c.missing_pdo_limit = 0, "missing_pdo_limit"),
            (|c| c.heartbeat_timeout_s = 0.05, "heartbeat_timeout_s"),
            (|c| c.drive_heartbeat_consumer_timeout_s = 0.01, "drive_heartbeat_consumer_timeout_s"),
            (|c| c.node_heartbeat_period_s = 70.0, "node_heartbeat_period_s"),
            (|c| c.sdo_timeout_s = -1.0, "sdo_timeout_s"),
            (|c| c.sdo_retries = 11, "sdo_retries"),
            (|c| c.bitrate_bps = 2_000_000, "bitrate_bps"),
            (|c| c.bitrate_bps = 0, "bitrate_bps"),
            (|c| c.max_bus_load = 0.0, "max_bus_load"),
            (|c| c.max_bus_load = 1.5, "max_bus_load"),
            (|c| c.max_bus_load = f64::NAN, "max_bus_load"),
            (|c| c.joints.clear(), "joint"),
            (|c| c.joints[0].gear_ratio = 0.0, "joint[0].gear_ratio"),
            (|c| c.joints[0].pulley_ratio = f64::INFINITY, "joint[0].pulley_ratio"),
            (|c| c.joints[0].rated_torque_mnm = 0, "joint[0].rated_torque_mnm"),
            (|c| c.joints[0].motor_increments_per_rev = 0, "joint[0].motor_increments_per_rev"),
            (|c| c.joints[0].encoder_counts_per_rev = 0, "joint[0].encoder_counts_per_rev"),
            (|c| c.joints[0].encoder_zero_offset = 131072, "joint[0].encoder_zero_offset"),
            (|c| c.joints[0].max_torque_nm = Some(0.0), "joint[0].max_torque_nm"),
            (|c| c.joints[0].max_torque_nm = Some(f64::NAN), "joint[0].max_torque_nm"),
            (|c| c.joints[0].max_torque_nm = Some(1e-4), "joint[0].max_torque_nm"),
            (|c| c.joints[0].max_torque_nm = Some(1e6), "joint[0].max_torque_nm"),
            (|c| c.shutdown_timeout_s = 0.0, "shutdown_timeout_s"),
        ];
        for (f, key) in cases {
            let mut c = example();
            f(&mut c);
            let e = c.validate().unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(!e.reason.is_empty());
        }
        let c = example();
        assert_eq!(c.validate_for_period(0.1).unwrap_err().key, "master_heartbeat_period_s");
        assert_eq!(c.validate_for_period(0.0).unwrap_err().key, "(loop period)");
    }

    #[test]
    fn worst_case_frame_lengths() {
        assert_eq!(frame_bits_worst_case(8), 135);
        assert_eq!(frame_bits_worst_case(9), 135);
        assert_eq!(frame_bits_worst_case(0), 55);
        assert_eq!(frame_bits_worst_case(1), 65);
        assert_eq!(frame_bits_worst_case(4), 95);
        assert_eq!(frame_bits_worst_case(6), 115);
        assert_eq!(BusPlan::PDO_BITS_PER_JOINT, 95 + 115 + 115 + 95);
    }

    #[test]
    fn one_joint_at_1khz_on_1mbit_and_the_joints_that_fit() {
        let plan = example().bus_plan(0.001);
        // SYNC 55 + exod's heartbeat 65/50 + 420 PDO bits + 2 heartbeats 65/50 = 478.9 bits.
        assert!((plan.bits_per_cycle(1) - 478.9).abs() < 1e-9, "{}", plan.bits_per_cycle(1));
        assert!((plan.load(1) - 0.4789).abs() < 1e-9);
        assert!((plan.load_per_joint() - 0.4226).abs() < 1e-9);
        // 2 joints: 90.1 %: one joint per bus at the default 50 %, two up to 100 %.
        assert!((plan.load(2) - 0.9015).abs() < 1e-9);
        assert_eq!(plan.max_joints(0.5), 1);
        assert_eq!(plan.max_joints(1.0), 2);
        assert_eq!(plan.max_joints(0.4), 0);
        // at 500 Hz twice as many
        assert_eq!(example().bus_plan(0.002).max_joints(0.5), 2);
        assert!(example().bus_plan(0.0).load(1).is_infinite());
    }

    #[test]
    fn a_plan_over_max_bus_load_is_rejected_with_the_load_and_what_fits() {
        let mut c = example();
        c.validate_for_period(0.001).unwrap();
        let mut j = c.joints[0].clone();
        j.drive_node = 3;
        j.encoder_node = 4;
        c.joints.push(j);
        let e = c.validate_for_period(0.001).unwrap_err();
        assert_eq!(e.key, "max_bus_load");
        assert!(
            e.reason.contains("90.1 %") && e.reason.contains("901.5 bits") && e.reason.contains("1 joint(s) fit"),
            "{e}"
        );
        // the same two joints at 2 ms, or with a higher ceiling, are fine
        c.validate_for_period(0.002).unwrap();
        c.max_bus_load = 0.95;
        c.validate_for_period(0.001).unwrap();
        // a slow bus takes fewer
        c.max_bus_load = 0.5;
        c.bitrate_bps = 500_000;
        let e = c.validate_for_period(0.002).unwrap_err();
        assert!(e.reason.contains("on 500000 bit/s") && e.reason.contains("1 joint(s) fit"), "{e}");
    }

    #[test]
    fn time_helpers() {
        assert_eq!(ns(0.001), 1_000_000);
        assert_eq!(ms_u16(0.05), Some(50));
        assert_eq!(ms_u16(0.0001), None);
        assert_eq!(ms_u16(65.535), Some(65535));
        assert_eq!(ms_u16(66.0), None);
    }
}
