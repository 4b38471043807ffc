//! exod's gains as it has them now, one joint per packet: the answer to
//! [`CommandKind::GetGains`](crate::CommandKind::GetGains) on the command socket
//! ([`crate::control`]).

use crate::codes::{Controller, GainId, UnknownValue};
use crate::PROTOCOL_VERSION;

/// Most gains a [`JointGains`] holds: every law's gains of one joint (18 today: SOSMCC 7, PD 4,
/// SMC 3, boundary-layer SMC 4), with room to spare.
pub const MAX_JOINT_GAINS: usize = 20;

/// One law's value of one gain.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LawGain {
    /// Raw [`Controller`] of the law the value belongs to; read with [`LawGain::controller`].
    pub controller: u8,
    /// Always zero.
    pub reserved: u8,
    /// Raw [`GainId`]; read with [`LawGain::id`].
    pub id: u16,
    /// Always zero.
    pub reserved2: [u8; 4],
    /// The value, SI.
    pub value: f64,
}

impl LawGain {
    /// An unused slot.
    pub const EMPTY: LawGain = LawGain { controller: 0, reserved: 0, id: 0, reserved2: [0; 4], value: 0.0 };

    /// Law `controller`'s gain `id` at `value`.
    pub const fn new(controller: Controller, id: GainId, value: f64) -> Self {
        LawGain { controller: controller.to_raw(), reserved: 0, id: id.to_raw(), reserved2: [0; 4], value }
    }

    /// The law.
    pub const fn controller(&self) -> Result<Controller, UnknownValue> {
        Controller::from_raw(self.controller)
    }

    /// The gain.
    pub const fn id(&self) -> Result<GainId, UnknownValue> {
        GainId::from_raw(self.id)
    }
}

/// Every law's gains of one joint as exod has them (the configuration's or the saved gains
/// file's, with every accepted `set_gains` since), and the law that drives the joint. exod sends
/// one per joint asked for, on the asking connection, before the
/// [`CommandReply`](crate::CommandReply) that accepts the `get_gains`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointGains {
    /// [`PROTOCOL_VERSION`] of the daemon.
    pub protocol_version: u32,
    /// The joint.
    pub joint: u8,
    /// How many joints the answer holds (one packet each).
    pub joint_count: u8,
    /// Raw [`Controller`] of the law driving the joint; read with [`JointGains::active`].
    pub active: u8,
    /// Meaningful entries of `gains` (≤ [`MAX_JOINT_GAINS`]).
    pub gain_count: u8,
    /// The [`Command::request_id`](crate::Command::request_id) of the `get_gains` answered.
    pub request_id: u64,
    /// The gains, law by law in [`Controller`] order of the laws, each law's in wire order.
    pub gains: [LawGain; MAX_JOINT_GAINS],
}

/// Returned by [`JointGains::push`] when all [`MAX_JOINT_GAINS`] slots are used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a joint's gains hold at most {MAX_JOINT_GAINS} values")]
pub struct JointGainsFull;

impl JointGains {
    /// Type name of this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::JointGains::v7";

    /// Joint `joint` of `joint_count`, driven by `active`, answering `request_id`; no gains yet.
    pub const fn new(request_id: u64, joint: u8, joint_count: u8, active: Controller) -> Self {
        JointGains {
            protocol_version: PROTOCOL_VERSION,
            joint,
            joint_count,
            active: active.to_raw(),
            gain_count: 0,
            request_id,
            gains: [LawGain::EMPTY; MAX_JOINT_GAINS],
        }
    }

    /// Whether the packet was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// The law driving the joint.
    pub const fn active(&self) -> Result<Controller, UnknownValue> {
        Controller::from_raw(self.active)
    }

    /// The meaningful gains: the first `gain_count`, clamped to [`MAX_JOINT_GAINS`] so that a
    /// corrupt count cannot cause a panic.
    pub fn gains(&self) -> &[LawGain] {
        &self.gains[..usize::from(self.gain_count).min(MAX_JOINT_GAINS)]
    }

    /// Appends law `controller`'s gain `id` at `value`.
    pub fn push(&mut self, controller: Controller, id: GainId, value: f64) -> Result<(), JointGainsFull> {
        let n = usize::from(self.gain_count);
        if n >= MAX_JOINT_GAINS {
            return Err(JointGainsFull);
        }
        self.gains[n] = LawGain::new(controller, id, value);
        self.gain_count += 1;
        Ok(())
    }

    /// Law `controller`'s value of gain `id`, if the packet holds it.
    pub fn value(&self, controller: Controller, id: GainId) -> Option<f64> {
        self.gains().iter().find(|g| g.controller == controller.to_raw() && g.id == id.to_raw()).map(|g| g.value)
    }
}
