//! NMT (network management): commands on 0x000, SYNC on 0x080, heartbeat / boot-up on
//! 0x700 + node (CiA 301).

use super::{CanFrame, DecodeError, NodeId};

/// COB-ID of NMT commands.
pub const NMT_COB_ID: u32 = 0x000;
/// COB-ID of SYNC.
pub const SYNC_COB_ID: u32 = 0x080;
/// Base COB-ID of heartbeat / boot-up frames (plus the node id).
pub const HEARTBEAT_BASE: u32 = 0x700;

/// An NMT command (byte 0 of a 0x000 frame).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtCommand {
    /// Start remote node: to Operational.
    Start = 0x01,
    /// Stop remote node: to Stopped.
    Stop = 0x02,
    /// Enter Pre-operational.
    EnterPreOperational = 0x80,
    /// Reset node (application and communication).
    ResetNode = 0x81,
    /// Reset communication.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// The command for a command-specifier byte, if it is one.
    pub const fn from_byte(b: u8) -> Option<Self> {
        match b {
            0x01 => Some(Self::Start),
            0x02 => Some(Self::Stop),
            0x80 => Some(Self::EnterPreOperational),
            0x81 => Some(Self::ResetNode),
            0x82 => Some(Self::ResetCommunication),
            _ => None,
        }
    }
}

/// Whom an NMT command addresses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtTarget {
    /// Every node (node id 0 on the wire).
    All,
    /// One node.
    Node(NodeId),
}

impl NmtTarget {
    const fn byte(self) -> u8 {
        match self {
            Self::All => 0,
            Self::Node(n) => n.get(),
        }
    }
}

/// The NMT command frame: 0x000, `[command, node]`.
pub const fn encode_command(command: NmtCommand, target: NmtTarget) -> CanFrame {
    CanFrame::from_array(NMT_COB_ID, [command as u8, target.byte()])
}

/// Decodes an NMT command frame (for emulators and bus monitors).
pub fn decode_command(frame: &CanFrame) -> Result<(NmtCommand, NmtTarget), DecodeError> {
    if frame.id != NMT_COB_ID {
        return Err(DecodeError::UnexpectedId { id: frame.id });
    }
    let [cs, node] = frame.exact::<2>()?;
    let command = NmtCommand::from_byte(cs).ok_or(DecodeError::UnknownNmtCommand(cs))?;
    let target = match node {
        0 => NmtTarget::All,
        n => NmtTarget::Node(NodeId::new(n).ok_or(DecodeError::InvalidNodeId(n))?),
    };
    Ok((command, target))
}

/// The SYNC frame: 0x080 without data.
pub const fn encode_sync() -> CanFrame {
    CanFrame::from_array(SYNC_COB_ID, [])
}

/// A SYNC frame with the optional CiA 301 counter byte (1..=240 on a conforming producer;
/// the value is sent as given).
pub const fn encode_sync_with_counter(counter: u8) -> CanFrame {
    CanFrame::from_array(SYNC_COB_ID, [counter])
}

/// A node's NMT state as its heartbeat reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtState {
    /// Boot-up message (0x00): the node has just (re)started and is now pre-operational.
    BootUp = 0x00,
    /// Stopped (0x04).
    Stopped = 0x04,
    /// Operational (0x05): PDOs flow.
    Operational = 0x05,
    /// Pre-operational (0x7F): SDO and NMT only.
    PreOperational = 0x7F,
}

impl NmtState {
    /// The state for a heartbeat state byte; bit 7 (the node-guarding toggle bit) is ignored.
    pub const fn from_byte(b: u8) -> Option<Self> {
        match b & 0x7F {
            0x00 => Some(Self::BootUp),
            0x04 => Some(Self::Stopped),
            0x05 => Some(Self::Operational),
            0x7F => Some(Self::PreOperational),
            _ => None,
        }
    }
}

/// A decoded heartbeat or boot-up frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// The node that sent it.
    pub node: NodeId,
    /// Its NMT state.
    pub state: NmtState,
}

/// Decodes a heartbeat / boot-up frame: 0x700 + node, exactly 1 byte.
pub fn decode_heartbeat(frame: &CanFrame) -> Result<Heartbeat, DecodeError> {
    let node = NodeId::from_cob_id(frame.id, HEARTBEAT_BASE).ok_or(DecodeError::UnexpectedId { id: frame.id })?;
    let [b] = frame.exact::<1>()?;
    let state = NmtState::from_byte(b).ok_or(DecodeError::UnknownNmtState(b))?;
    Ok(Heartbeat { node, state })
}

/// The heartbeat frame a node in `state` sends (for emulators and tests).
pub const fn encode_heartbeat(node: NodeId, state: NmtState) -> CanFrame {
    CanFrame::from_array(node.cob_id(HEARTBEAT_BASE), [state as u8])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::test_util::any_frame;
    use crate::canopen::CAN_RTR_FLAG;
    use proptest::prelude::*;

    fn n(id: u8) -> NodeId {
        NodeId::new(id).unwrap()
    }

    #[test]
    fn commands_encode() {
        let f = encode_command(NmtCommand::Start, NmtTarget::Node(n(1)));
        assert_eq!((f.id, f.payload()), (0x000, &[0x01, 0x01][..]));
        let f = encode_command(NmtCommand::Stop, NmtTarget::Node(n(2)));
        assert_eq!(f.payload(), &[0x02, 0x02]);
        let f = encode_command(NmtCommand::EnterPreOperational, NmtTarget::All);
        assert_eq!(f.payload(), &[0x80, 0x00]);
        let f = encode_command(NmtCommand::ResetNode, NmtTarget::Node(n(127)));
        assert_eq!(f.payload(), &[0x81, 0x7F]);
        let f = encode_command(NmtCommand::ResetCommunication, NmtTarget::All);
        assert_eq!(f.payload(), &[0x82, 0x00]);
        for cmd in [
            NmtCommand::Start,
            NmtCommand::Stop,
            NmtCommand::EnterPreOperational,
            NmtCommand::ResetNode,
            NmtCommand::ResetCommunication,
        ] {
            for t in [NmtTarget::All, NmtTarget::Node(n(1)), NmtTarget::Node(n(127))] {
                assert_eq!(decode_command(&encode_command(cmd, t)), Ok((cmd, t)));
            }
        }
        assert_eq!(decode_command(&CanFrame::from_array(0, [0x03, 0])), Err(DecodeError::UnknownNmtCommand(0x03)));
        assert_eq!(decode_command(&CanFrame::from_array(0, [0x01, 0x80])), Err(DecodeError::InvalidNodeId(0x80)));
        assert!(decode_command(&CanFrame::from_array(0, [0x01])).is_err());
    }

    #[test]
    fn sync_encodes() {
        let s = encode_sync();
        assert_eq!((s.id, s.len), (0x080, 0));
        let s = encode_sync_with_counter(7);
        assert_eq!((s.id, s.payload()), (0x080, &[7][..]));
    }

    #[test]
    fn heartbeats_decode() {
        let cases = [
            (0x00, NmtState::BootUp),
            (0x04, NmtState::Stopped),
            (0x05, NmtState::Operational),
            (0x7F, NmtState::PreOperational),
            (0x85, NmtState::Operational), // node-guarding toggle bit
        ];
        for (b, state) in cases {
            let f = CanFrame::from_array(0x702, [b]);
            assert_eq!(decode_heartbeat(&f), Ok(Heartbeat { node: n(2), state }));
        }
        assert_eq!(decode_heartbeat(&CanFrame::from_array(0x701, [0x01])), Err(DecodeError::UnknownNmtState(0x01)));
        assert_eq!(
            decode_heartbeat(&CanFrame::from_array(0x701, [0x05, 0])),
            Err(DecodeError::BadLength { expected: 1, got: 2 })
        );
        assert_eq!(
            decode_heartbeat(&CanFrame::from_array(0x701, [])),
            Err(DecodeError::BadLength { expected: 1, got: 0 })
        );
        for id in [0x700, 0x780, 0x181, 0x701 | CAN_RTR_FLAG] {
            assert_eq!(decode_heartbeat(&CanFrame::from_array(id, [0x05])), Err(DecodeError::UnexpectedId { id }));
        }
        let hb = encode_heartbeat(n(1), NmtState::PreOperational);
        assert_eq!((hb.id, hb.payload()), (0x701, &[0x7F][..]));
        assert_eq!(decode_heartbeat(&hb).unwrap().state, NmtState::PreOperational);
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_frames_never_panics(f in any_frame()) {
            let _ = decode_command(&f);
            if let Ok(hb) = decode_heartbeat(&f) {
                prop_assert_eq!(f.id, 0x700 + u32::from(hb.node.get()));
                prop_assert_eq!(f.len, 1);
            }
        }
    }
}
