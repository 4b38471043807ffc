//! Expedited SDO (CiA 301): the client's initiate requests to 0x600 + node, the server's
//! responses from 0x580 + node including aborts, the abort codes, and [`SdoClient`], a
//! non-allocating state machine for one outstanding transfer with a timeout.
//!
//! Only expedited transfers (at most 4 data bytes) are supported; a server that answers an
//! upload with a segmented transfer gets [`SdoError::SegmentedNotSupported`]. Every SDO frame
//! has 8 data bytes; shorter or longer ones are rejected.

use super::{CanFrame, DecodeError, NodeId};

/// Base COB-ID of client-to-server SDO frames (requests), plus the server's node id.
pub const SDO_REQUEST_BASE: u32 = 0x600;
/// Base COB-ID of server-to-client SDO frames (responses), plus the server's node id.
pub const SDO_RESPONSE_BASE: u32 = 0x580;

/// Abort code: SDO protocol timed out (what a client sends when it gives up).
pub const ABORT_TIMEOUT: u32 = 0x0504_0000;
/// Abort code: client/server command specifier not valid or unknown.
pub const ABORT_BAD_COMMAND: u32 = 0x0504_0001;
/// Abort code: general error.
pub const ABORT_GENERAL: u32 = 0x0800_0000;

/// The size of an expedited value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum SdoSize {
    /// 1 byte (u8, i8).
    One = 1,
    /// 2 bytes (u16, i16).
    Two = 2,
    /// 4 bytes (u32, i32).
    Four = 4,
}

impl SdoSize {
    /// Number of bytes.
    pub const fn bytes(self) -> u8 {
        self as u8
    }
}

/// One expedited write: `value`'s low `size` bytes to object `index`:`subindex`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SdoWrite {
    /// Object index.
    pub index: u16,
    /// Sub-index.
    pub subindex: u8,
    /// The value, little-endian on the wire; only the low `size` bytes are sent.
    pub value: u32,
    /// How many bytes to write.
    pub size: SdoSize,
}

impl SdoWrite {
    /// Writes a u8.
    pub const fn u8(index: u16, subindex: u8, value: u8) -> Self {
        Self { index, subindex, value: value as u32, size: SdoSize::One }
    }

    /// Writes a u16.
    pub const fn u16(index: u16, subindex: u8, value: u16) -> Self {
        Self { index, subindex, value: value as u32, size: SdoSize::Two }
    }

    /// Writes a u32.
    pub const fn u32(index: u16, subindex: u8, value: u32) -> Self {
        Self { index, subindex, value, size: SdoSize::Four }
    }

    /// Writes an i8.
    pub const fn i8(index: u16, subindex: u8, value: i8) -> Self {
        Self::u8(index, subindex, value as u8)
    }

    /// Writes an i16.
    pub const fn i16(index: u16, subindex: u8, value: i16) -> Self {
        Self::u16(index, subindex, value as u16)
    }

    /// Writes an i32.
    pub const fn i32(index: u16, subindex: u8, value: i32) -> Self {
        Self::u32(index, subindex, value as u32)
    }
}

/// Data of an expedited upload response: 1 to 4 bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SdoData {
    size: u8,
    bytes: [u8; 4],
    size_indicated: bool,
}

impl SdoData {
    /// Data of `size` (1..=4, clamped) bytes taken from `bytes`.
    pub const fn new(bytes: [u8; 4], size: u8, size_indicated: bool) -> Self {
        let size = if size == 0 {
            1
        } else if size > 4 {
            4
        } else {
            size
        };
        let mut b = [0u8; 4];
        let mut i = 0;
        while i < size as usize {
            b[i] = bytes[i];
            i += 1;
        }
        Self { size, bytes: b, size_indicated }
    }

    /// Number of bytes, 1..=4 (4 when the server did not indicate the size).
    pub const fn size(&self) -> u8 {
        self.size
    }

    /// Whether the server indicated the size (bit `s`); if not, [`SdoData::size`] is 4 and
    /// the object's own size must be known to the caller.
    pub const fn size_indicated(&self) -> bool {
        self.size_indicated
    }

    /// The bytes, little-endian.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..usize::from(self.size).min(4)]
    }

    /// The value zero-extended to u32.
    pub const fn as_u32(&self) -> u32 {
        u32::from_le_bytes(self.bytes)
    }

    /// The value sign-extended from its size to i32.
    pub const fn as_i32(&self) -> i32 {
        let shift = 32 - 8 * self.size as u32;
        ((u32::from_le_bytes(self.bytes) << shift) as i32) >> shift
    }
}

/// What an SDO response frame says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoResponse {
    /// The download (write) to `index`:`subindex` succeeded.
    DownloadAck {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
    },
    /// Expedited upload (read) data.
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// The value.
        data: SdoData,
    },
    /// The server started a segmented upload (the object is larger than 4 bytes).
    SegmentedUpload {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// Total size, if the server indicated it.
        size: Option<u32>,
    },
    /// The server aborted the transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// CiA 301 abort code; see [`describe`].
        code: u32,
    },
}

impl SdoResponse {
    /// The object this response is about.
    pub const fn multiplexer(&self) -> (u16, u8) {
        match *self {
            Self::DownloadAck { index, subindex }
            | Self::Upload { index, subindex, .. }
            | Self::SegmentedUpload { index, subindex, .. }
            | Self::Abort { index, subindex, .. } => (index, subindex),
        }
    }
}

/// What an SDO request frame asks (for server emulators and bus monitors).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoRequest {
    /// Expedited download (write).
    Download(SdoWrite),
    /// Upload (read) initiate.
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
    },
    /// The client aborts.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// Abort code.
        code: u32,
    },
}

fn frame8(id: u32, cmd: u8, index: u16, subindex: u8, data: [u8; 4]) -> CanFrame {
    let [i0, i1] = index.to_le_bytes();
    CanFrame::from_array(id, [cmd, i0, i1, subindex, data[0], data[1], data[2], data[3]])
}

fn mux(d: &[u8; 8]) -> (u16, u8) {
    (u16::from_le_bytes([d[1], d[2]]), d[3])
}

fn tail_u32(d: &[u8; 8]) -> u32 {
    u32::from_le_bytes([d[4], d[5], d[6], d[7]])
}

/// The expedited download initiate request to `node`: ccs = 1, e = 1, s = 1, n = 4 - size.
pub fn encode_download(node: NodeId, write: &SdoWrite) -> CanFrame {
    let size = write.size.bytes();
    let cmd = 0x20 | ((4 - size) << 2) | 0x02 | 0x01;
    let mut data = write.value.to_le_bytes();
    for b in data.iter_mut().skip(usize::from(size)) {
        *b = 0;
    }
    frame8(node.cob_id(SDO_REQUEST_BASE), cmd, write.index, write.subindex, data)
}

/// The upload initiate request to `node`: ccs = 2.
pub fn encode_upload(node: NodeId, index: u16, subindex: u8) -> CanFrame {
    frame8(node.cob_id(SDO_REQUEST_BASE), 0x40, index, subindex, [0; 4])
}

/// A client's abort of a transfer with `node`.
pub fn encode_abort(node: NodeId, index: u16, subindex: u8, code: u32) -> CanFrame {
    frame8(node.cob_id(SDO_REQUEST_BASE), 0x80, index, subindex, code.to_le_bytes())
}

/// A server's response frames (for emulators and tests): download acknowledge.
pub fn encode_download_ack(node: NodeId, index: u16, subindex: u8) -> CanFrame {
    frame8(node.cob_id(SDO_RESPONSE_BASE), 0x60, index, subindex, [0; 4])
}

/// A server's expedited upload response with the size indicated.
pub fn encode_upload_response(node: NodeId, index: u16, subindex: u8, data: &SdoData) -> CanFrame {
    let n = 4 - data.size();
    let cmd = 0x40 | (n << 2) | 0x02 | 0x01;
    let mut b = [0u8; 4];
    b[..data.bytes().len()].copy_from_slice(data.bytes());
    frame8(node.cob_id(SDO_RESPONSE_BASE), cmd, index, subindex, b)
}

/// A server's abort.
pub fn encode_server_abort(node: NodeId, index: u16, subindex: u8, code: u32) -> CanFrame {
    frame8(node.cob_id(SDO_RESPONSE_BASE), 0x80, index, subindex, code.to_le_bytes())
}

/// Decodes a response from any server (0x581..=0x5FF, 8 bytes).
pub fn decode_response(frame: &CanFrame) -> Result<(NodeId, SdoResponse), DecodeError> {
    let node = NodeId::from_cob_id(frame.id, SDO_RESPONSE_BASE).ok_or(DecodeError::UnexpectedId { id: frame.id })?;
    let d = frame.exact::<8>()?;
    let cmd = d[0];
    let (index, subindex) = mux(&d);
    let response = match cmd >> 5 {
        3 => SdoResponse::DownloadAck { index, subindex },
        2 => {
            let e = cmd & 0x02 != 0;
            let s = cmd & 0x01 != 0;
            let n = (cmd >> 2) & 0x03;
            let bytes = [d[4], d[5], d[6], d[7]];
            match (e, s) {
                (true, true) => SdoResponse::Upload { index, subindex, data: SdoData::new(bytes, 4 - n, true) },
                (true, false) => SdoResponse::Upload { index, subindex, data: SdoData::new(bytes, 4, false) },
                (false, true) => SdoResponse::SegmentedUpload { index, subindex, size: Some(tail_u32(&d)) },
                (false, false) => SdoResponse::SegmentedUpload { index, subindex, size: None },
            }
        }
        4 => SdoResponse::Abort { index, subindex, code: tail_u32(&d) },
        _ => return Err(DecodeError::UnsupportedSdoCommand(cmd)),
    };
    Ok((node, response))
}

/// Decodes a request to any server (0x601..=0x67F, 8 bytes): expedited download of 1, 2 or
/// 4 bytes, upload initiate, or abort.
pub fn decode_request(frame: &CanFrame) -> Result<(NodeId, SdoRequest), DecodeError> {
    let node = NodeId::from_cob_id(frame.id, SDO_REQUEST_BASE).ok_or(DecodeError::UnexpectedId { id: frame.id })?;
    let d = frame.exact::<8>()?;
    let cmd = d[0];
    let (index, subindex) = mux(&d);
    let request = match cmd >> 5 {
        1 => {
            let size = match (cmd & 0x03, (cmd >> 2) & 0x03) {
                (0x03, 0) => SdoSize::Four,
                (0x03, 2) => SdoSize::Two,
                (0x03, 3) => SdoSize::One,
                _ => return Err(DecodeError::UnsupportedSdoCommand(cmd)),
            };
            let mut b = [d[4], d[5], d[6], d[7]];
            for x in b.iter_mut().skip(usize::from(size.bytes())) {
                *x = 0;
            }
            SdoRequest::Download(SdoWrite { index, subindex, value: u32::from_le_bytes(b), size })
        }
        2 => SdoRequest::Upload { index, subindex },
        4 => SdoRequest::Abort { index, subindex, code: tail_u32(&d) },
        _ => return Err(DecodeError::UnsupportedSdoCommand(cmd)),
    };
    Ok((node, request))
}

/// What the common CiA 301 abort codes mean.
pub const fn describe(abort_code: u32) -> &'static str {
    match abort_code {
        0x0503_0000 => "toggle bit not alternated",
        0x0504_0000 => "SDO protocol timed out",
        0x0504_0001 => "client/server command specifier not valid or unknown",
        0x0504_0002 => "invalid block size",
        0x0504_0003 => "invalid sequence number",
        0x0504_0004 => "CRC error",
        0x0504_0005 => "out of memory",
        0x0601_0000 => "unsupported access to an object",
        0x0601_0001 => "attempt to read a write only object",
        0x0601_0002 => "attempt to write a read only object",
        0x0602_0000 => "object does not exist in the object dictionary",
        0x0604_0041 => "object cannot be mapped to the PDO",
        0x0604_0042 => "the number and length of the objects to be mapped would exceed PDO length",
        0x0604_0043 => "general parameter incompatibility",
        0x0604_0047 => "general internal incompatibility in the device",
        0x0606_0000 => "access failed due to a hardware error",
        0x0607_0010 => "data type does not match, length of service parameter does not match",
        0x0607_0012 => "data type does not match, length of service parameter too high",
        0x0607_0013 => "data type does not match, length of service parameter too low",
        0x0609_0011 => "sub-index does not exist",
        0x0609_0030 => "invalid value for parameter",
        0x0609_0031 => "value of parameter written too high",
        0x0609_0032 => "value of parameter written too low",
        0x0609_0036 => "maximum value is less than minimum value",
        0x060A_0023 => "resource not available: SDO connection",
        0x0800_0000 => "general error",
        0x0800_0020 => "data cannot be transferred or stored to the application",
        0x0800_0021 => "data cannot be transferred or stored to the application because of local control",
        0x0800_0022 => "data cannot be transferred or stored to the application because of the present device state",
        0x0800_0023 => "object dictionary dynamic generation failed or no object dictionary is present",
        0x0800_0024 => "no data available",
        _ => "unknown SDO abort code",
    }
}

/// The transfer a [`SdoClient`] has outstanding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoOp {
    /// A write.
    Download(SdoWrite),
    /// A read.
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
    },
}

impl SdoOp {
    /// The object the transfer is about.
    pub const fn multiplexer(&self) -> (u16, u8) {
        match *self {
            Self::Download(w) => (w.index, w.subindex),
            Self::Upload { index, subindex } => (index, subindex),
        }
    }
}

/// A transfer that completed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoDone {
    /// The write was acknowledged.
    Downloaded {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
    },
    /// The read returned data.
    Uploaded {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// The value.
        data: SdoData,
    },
}

/// Why a transfer failed (or could not start).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// A transfer is already outstanding (one at a time).
    #[error("SDO client busy")]
    Busy,
    /// No response before the deadline.
    #[error("SDO timeout on {:#06x}:{}", .op.multiplexer().0, .op.multiplexer().1)]
    Timeout {
        /// The transfer that timed out.
        op: SdoOp,
    },
    /// The server aborted.
    #[error("SDO abort {code:#010x} on {index:#06x}:{subindex}: {}", describe(*.code))]
    Aborted {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// CiA 301 abort code.
        code: u32,
    },
    /// The server answered with the wrong kind of response (e.g. upload data to a download).
    #[error("unexpected SDO response on {index:#06x}:{subindex}")]
    UnexpectedResponse {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
    },
    /// The server started a segmented upload, which this client does not do.
    #[error("SDO {index:#06x}:{subindex} needs a segmented transfer (size {size:?})")]
    SegmentedNotSupported {
        /// Object index.
        index: u16,
        /// Sub-index.
        subindex: u8,
        /// Size the server indicated.
        size: Option<u32>,
    },
    /// The server's response could not be decoded.
    #[error("malformed SDO response: {0}")]
    Malformed(DecodeError),
}

impl SdoError {
    /// The abort frame the client should send to `node` after this error, if any (CiA 301:
    /// a client that gives up on a transfer aborts it so that the server frees it).
    pub fn abort_frame(&self, node: NodeId) -> Option<CanFrame> {
        match *self {
            Self::Timeout { op } => {
                let (i, s) = op.multiplexer();
                Some(encode_abort(node, i, s, ABORT_TIMEOUT))
            }
            Self::SegmentedNotSupported { index, subindex, .. } | Self::UnexpectedResponse { index, subindex } => {
                Some(encode_abort(node, index, subindex, ABORT_BAD_COMMAND))
            }
            Self::Busy | Self::Aborted { .. } | Self::Malformed(_) => None,
        }
    }
}

/// What a transfer came to.
pub type SdoOutcome = Result<SdoDone, SdoError>;

#[derive(Clone, Copy, Debug)]
struct Pending {
    op: SdoOp,
    deadline_ns: u64,
}

/// An expedited SDO client for one server with at most one outstanding transfer.
///
/// Start a transfer with [`SdoClient::download`] or [`SdoClient::upload`] and send the frame
/// they return; feed every received frame to [`SdoClient::on_frame`] and call
/// [`SdoClient::poll`] regularly with a monotonic time. Exactly one of them reports the
/// outcome, once. Responses about another object than the pending one (late answers to a
/// transfer that timed out) are ignored and counted ([`SdoClient::ignored`]).
#[derive(Clone, Debug)]
pub struct SdoClient {
    node: NodeId,
    timeout_ns: u64,
    pending: Option<Pending>,
    ignored: u32,
}

impl SdoClient {
    /// A client for server `node` that waits `timeout_ns` for each response.
    pub const fn new(node: NodeId, timeout_ns: u64) -> Self {
        Self { node, timeout_ns, pending: None, ignored: 0 }
    }

    /// The server's node id.
    pub const fn node(&self) -> NodeId {
        self.node
    }

    /// Whether a transfer is outstanding.
    pub const fn is_busy(&self) -> bool {
        self.pending.is_some()
    }

    /// The outstanding transfer, if any.
    pub fn pending(&self) -> Option<SdoOp> {
        self.pending.map(|p| p.op)
    }

    /// Number of responses ignored because no transfer was pending or they were about another
    /// object.
    pub const fn ignored(&self) -> u32 {
        self.ignored
    }

    fn start(&mut self, op: SdoOp, now_ns: u64) -> Result<(), SdoError> {
        if self.pending.is_some() {
            return Err(SdoError::Busy);
        }
        self.pending = Some(Pending { op, deadline_ns: now_ns.saturating_add(self.timeout_ns) });
        Ok(())
    }

    /// Starts a write; returns the request frame to send.
    pub fn download(&mut self, write: SdoWrite, now_ns: u64) -> Result<CanFrame, SdoError> {
        self.start(SdoOp::Download(write), now_ns)?;
        Ok(encode_download(self.node, &write))
    }

    /// Starts a read; returns the request frame to send.
    pub fn upload(&mut self, index: u16, subindex: u8, now_ns: u64) -> Result<CanFrame, SdoError> {
        self.start(SdoOp::Upload { index, subindex }, now_ns)?;
        Ok(encode_upload(self.node, index, subindex))
    }

    /// Forgets the outstanding transfer; returns the abort frame to send, if one was pending.
    pub fn cancel(&mut self) -> Option<CanFrame> {
        let p = self.pending.take()?;
        let (i, s) = p.op.multiplexer();
        Some(encode_abort(self.node, i, s, ABORT_GENERAL))
    }

    /// Reports a timeout once the deadline of the outstanding transfer has passed.
    pub fn poll(&mut self, now_ns: u64) -> Option<SdoOutcome> {
        let p = self.pending?;
        if now_ns >= p.deadline_ns {
            self.pending = None;
            return Some(Err(SdoError::Timeout { op: p.op }));
        }
        None
    }

    /// Takes any received frame; returns the outcome if it completes the outstanding transfer.
    /// Frames of other ids are ignored without being counted.
    pub fn on_frame(&mut self, frame: &CanFrame) -> Option<SdoOutcome> {
        if frame.id != self.node.cob_id(SDO_RESPONSE_BASE) {
            return None;
        }
        let Some(p) = self.pending else {
            self.ignored = self.ignored.saturating_add(1);
            return None;
        };
        let response = match decode_response(frame) {
            Ok((_, r)) => r,
            Err(e) => {
                self.pending = None;
                return Some(Err(SdoError::Malformed(e)));
            }
        };
        let (index, subindex) = p.op.multiplexer();
        if response.multiplexer() != (index, subindex) {
            self.ignored = self.ignored.saturating_add(1);
            return None;
        }
        self.pending = None;
        Some(match (p.op, response) {
            (_, SdoResponse::Abort { code, .. }) => Err(SdoError::Aborted { index, subindex, code }),
            (SdoOp::Download(_), SdoResponse::DownloadAck { .. }) => Ok(SdoDone::Downloaded { index, subindex }),
            (SdoOp::Upload { .. }, SdoResponse::Upload { data, .. }) => Ok(SdoDone::Uploaded { index, subindex, data }),
            (SdoOp::Upload { .. }, SdoResponse::SegmentedUpload { size, .. }) => {
                Err(SdoError::SegmentedNotSupported { index, subindex, size })
            }
            _ => Err(SdoError::UnexpectedResponse { index, subindex }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::test_util::any_frame;
    use proptest::prelude::*;

    const N1: NodeId = match NodeId::new(1) {
        Some(n) => n,
        None => unreachable!(),
    };
    const MS: u64 = 1_000_000;

    #[test]
    fn download_requests_encode() {
        let f = encode_download(N1, &SdoWrite::u32(0x1800, 1, 0x8000_0181));
        assert_eq!(f.id, 0x601);
        assert_eq!(f.payload(), &[0x23, 0x00, 0x18, 0x01, 0x81, 0x01, 0x00, 0x80]);
        let f = encode_download(N1, &SdoWrite::u16(0x6040, 0, 0x000F));
        assert_eq!(f.payload(), &[0x2B, 0x40, 0x60, 0x00, 0x0F, 0x00, 0x00, 0x00]);
        let f = encode_download(N1, &SdoWrite::u8(0x1A00, 0, 2));
        assert_eq!(f.payload(), &[0x2F, 0x00, 0x1A, 0x00, 0x02, 0x00, 0x00, 0x00]);
        let f = encode_download(N1, &SdoWrite::i16(0x6071, 0, -2));
        assert_eq!(f.payload(), &[0x2B, 0x71, 0x60, 0x00, 0xFE, 0xFF, 0x00, 0x00]);
        // bytes beyond the size are never sent, whatever `value` holds
        let w = SdoWrite { index: 0x2000, subindex: 3, value: 0xAABB_CCDD, size: SdoSize::One };
        assert_eq!(encode_download(N1, &w).payload()[4..], [0xDD, 0, 0, 0]);
    }

    #[test]
    fn upload_and_abort_requests_encode() {
        let f = encode_upload(NodeId::new(2).unwrap(), 0x6041, 0);
        assert_eq!(f.id, 0x602);
        assert_eq!(f.payload(), &[0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0]);
        let f = encode_abort(N1, 0x6041, 0, ABORT_TIMEOUT);
        assert_eq!(f.payload(), &[0x80, 0x41, 0x60, 0x00, 0x00, 0x00, 0x04, 0x05]);
    }

    #[test]
    fn requests_roundtrip() {
        for w in [
            SdoWrite::u8(0x1600, 0, 0),
            SdoWrite::u16(0x6040, 0, 0x80),
            SdoWrite::u32(0x1600, 1, 0x6040_0010),
            SdoWrite::i32(0x607A, 0, -5),
        ] {
            assert_eq!(decode_request(&encode_download(N1, &w)), Ok((N1, SdoRequest::Download(w))));
        }
        assert_eq!(
            decode_request(&encode_upload(N1, 0x1000, 0)),
            Ok((N1, SdoRequest::Upload { index: 0x1000, subindex: 0 }))
        );
        assert_eq!(
            decode_request(&encode_abort(N1, 0x1000, 1, 7)),
            Ok((N1, SdoRequest::Abort { index: 0x1000, subindex: 1, code: 7 }))
        );
        // 3-byte expedited and segmented downloads are not understood
        let f = CanFrame::from_array(0x601, [0x27, 0, 0x20, 0, 1, 2, 3, 0]);
        assert_eq!(decode_request(&f), Err(DecodeError::UnsupportedSdoCommand(0x27)));
        let f = CanFrame::from_array(0x601, [0x21, 0, 0x20, 0, 9, 0, 0, 0]);
        assert_eq!(decode_request(&f), Err(DecodeError::UnsupportedSdoCommand(0x21)));
    }

    #[test]
    fn responses_decode() {
        let ack = CanFrame::from_array(0x581, [0x60, 0x40, 0x60, 0x00, 0, 0, 0, 0]);
        assert_eq!(decode_response(&ack), Ok((N1, SdoResponse::DownloadAck { index: 0x6040, subindex: 0 })));
        // upload u16 statusword 0x0637: e=1 s=1 n=2 -> 0x4B
        let up = CanFrame::from_array(0x581, [0x4B, 0x41, 0x60, 0x00, 0x37, 0x06, 0xEE, 0xEE]);
        let Ok((_, SdoResponse::Upload { index, subindex, data })) = decode_response(&up) else {
            panic!("not an upload: {:?}", decode_response(&up));
        };
        assert_eq!((index, subindex), (0x6041, 0));
        assert_eq!((data.size(), data.as_u32(), data.bytes()), (2, 0x0637, &[0x37, 0x06][..]));
        assert!(data.size_indicated());
        // i8 -1 with size 1 sign-extends; u32 without size indicated
        let up = CanFrame::from_array(0x581, [0x4F, 0x00, 0x20, 0x01, 0xFF, 0, 0, 0]);
        let Ok((_, SdoResponse::Upload { data, .. })) = decode_response(&up) else { panic!() };
        assert_eq!((data.as_i32(), data.as_u32()), (-1, 0xFF));
        let up = CanFrame::from_array(0x581, [0x42, 0x64, 0x60, 0x00, 0x00, 0x00, 0x00, 0x80]);
        let Ok((_, SdoResponse::Upload { data, .. })) = decode_response(&up) else { panic!() };
        assert_eq!((data.size(), data.size_indicated(), data.as_i32()), (4, false, i32::MIN));
        // segmented initiate with size
        let seg = CanFrame::from_array(0x581, [0x41, 0x08, 0x10, 0x00, 20, 0, 0, 0]);
        assert_eq!(
            decode_response(&seg),
            Ok((N1, SdoResponse::SegmentedUpload { index: 0x1008, subindex: 0, size: Some(20) }))
        );
        let abort = CanFrame::from_array(0x581, [0x80, 0x41, 0x60, 0x00, 0x02, 0x00, 0x01, 0x06]);
        assert_eq!(
            decode_response(&abort),
            Ok((N1, SdoResponse::Abort { index: 0x6041, subindex: 0, code: 0x0601_0002 }))
        );
        // wrong length, wrong id, block transfer
        let short = CanFrame::from_array(0x581, [0x60, 0x40, 0x60, 0x00]);
        assert_eq!(decode_response(&short), Err(DecodeError::BadLength { expected: 8, got: 4 }));
        let other = CanFrame::from_array(0x601, [0x60, 0x40, 0x60, 0x00, 0, 0, 0, 0]);
        assert_eq!(decode_response(&other), Err(DecodeError::UnexpectedId { id: 0x601 }));
        let block = CanFrame::from_array(0x581, [0xC4, 0x40, 0x60, 0x00, 0, 0, 0, 0]);
        assert_eq!(decode_response(&block), Err(DecodeError::UnsupportedSdoCommand(0xC4)));
    }

    #[test]
    fn server_frames_roundtrip() {
        let d = SdoData::new(0x1234_5678u32.to_le_bytes(), 2, true);
        let f = encode_upload_response(N1, 0x6041, 0, &d);
        assert_eq!(f.payload(), &[0x4B, 0x41, 0x60, 0x00, 0x78, 0x56, 0, 0]);
        assert_eq!(decode_response(&f), Ok((N1, SdoResponse::Upload { index: 0x6041, subindex: 0, data: d })));
        assert_eq!(
            decode_response(&encode_download_ack(N1, 1, 2)).unwrap().1,
            SdoResponse::DownloadAck { index: 1, subindex: 2 }
        );
        assert_eq!(
            decode_response(&encode_server_abort(N1, 1, 2, 3)).unwrap().1,
            SdoResponse::Abort { index: 1, subindex: 2, code: 3 }
        );
    }

    #[test]
    fn abort_codes_describe() {
        assert_eq!(describe(0x0602_0000), "object does not exist in the object dictionary");
        assert_eq!(describe(0x0609_0011), "sub-index does not exist");
        assert_eq!(describe(0x0601_0002), "attempt to write a read only object");
        assert_eq!(describe(ABORT_TIMEOUT), "SDO protocol timed out");
        assert_eq!(describe(0x1234_5678), "unknown SDO abort code");
        let e = SdoError::Aborted { index: 0x6071, subindex: 0, code: 0x0800_0022 };
        assert!(e.to_string().contains("present device state"), "{e}");
    }

    #[test]
    fn client_download_completes() {
        let mut c = SdoClient::new(N1, 100 * MS);
        let req = c.download(SdoWrite::u16(0x6040, 0, 6), 0).unwrap();
        assert_eq!(req.id, 0x601);
        assert!(c.is_busy());
        assert_eq!(c.download(SdoWrite::u16(0x6040, 0, 7), 1), Err(SdoError::Busy));
        assert_eq!(c.upload(0x6041, 0, 1), Err(SdoError::Busy));
        assert_eq!(c.poll(50 * MS), None);
        // other ids and other objects do not complete it
        assert_eq!(c.on_frame(&encode_download_ack(NodeId::new(2).unwrap(), 0x6040, 0)), None);
        assert_eq!(c.on_frame(&encode_download_ack(N1, 0x6041, 0)), None);
        assert_eq!(c.ignored(), 1);
        assert_eq!(
            c.on_frame(&encode_download_ack(N1, 0x6040, 0)),
            Some(Ok(SdoDone::Downloaded { index: 0x6040, subindex: 0 }))
        );
        assert!(!c.is_busy());
        assert_eq!(c.poll(u64::MAX), None);
        // a late duplicate is ignored
        assert_eq!(c.on_frame(&encode_download_ack(N1, 0x6040, 0)), None);
        assert_eq!(c.ignored(), 2);
    }

    #[test]
    fn client_upload_and_abort() {
        let mut c = SdoClient::new(N1, 100 * MS);
        c.upload(0x6041, 0, 10).unwrap();
        let d = SdoData::new([0x37, 0x02, 0, 0], 2, true);
        assert_eq!(
            c.on_frame(&encode_upload_response(N1, 0x6041, 0, &d)),
            Some(Ok(SdoDone::Uploaded { index: 0x6041, subindex: 0, data: d }))
        );
        c.download(SdoWrite::u8(0x1A00, 0, 0), 10).unwrap();
        assert_eq!(
            c.on_frame(&encode_server_abort(N1, 0x1A00, 0, 0x0800_0022)),
            Some(Err(SdoError::Aborted { index: 0x1A00, subindex: 0, code: 0x0800_0022 }))
        );
        // wrong kind of response
        c.download(SdoWrite::u8(0x1A00, 0, 0), 10).unwrap();
        let e = c.on_frame(&encode_upload_response(N1, 0x1A00, 0, &d)).unwrap().unwrap_err();
        assert_eq!(e, SdoError::UnexpectedResponse { index: 0x1A00, subindex: 0 });
        assert_eq!(e.abort_frame(N1).unwrap().payload()[4..], ABORT_BAD_COMMAND.to_le_bytes());
        // segmented
        c.upload(0x1008, 0, 10).unwrap();
        let seg = CanFrame::from_array(0x581, [0x41, 0x08, 0x10, 0x00, 20, 0, 0, 0]);
        assert_eq!(
            c.on_frame(&seg),
            Some(Err(SdoError::SegmentedNotSupported { index: 0x1008, subindex: 0, size: Some(20) }))
        );
        // malformed
        c.upload(0x1008, 0, 10).unwrap();
        let bad = CanFrame::from_array(0x581, [0x41]);
        assert!(matches!(c.on_frame(&bad), Some(Err(SdoError::Malformed(_)))));
        assert!(!c.is_busy());
    }

    #[test]
    fn client_times_out_once() {
        let mut c = SdoClient::new(N1, 100 * MS);
        c.upload(0x6041, 0, 1_000).unwrap();
        assert_eq!(c.poll(1_000 + 100 * MS - 1), None);
        let out = c.poll(1_000 + 100 * MS);
        let op = SdoOp::Upload { index: 0x6041, subindex: 0 };
        assert_eq!(out, Some(Err(SdoError::Timeout { op })));
        let abort = SdoError::Timeout { op }.abort_frame(N1).unwrap();
        assert_eq!(abort, encode_abort(N1, 0x6041, 0, ABORT_TIMEOUT));
        assert_eq!(c.poll(u64::MAX), None);
        // the late answer is ignored; a new transfer can start
        let d = SdoData::new([0; 4], 2, true);
        assert_eq!(c.on_frame(&encode_upload_response(N1, 0x6041, 0, &d)), None);
        assert!(c.upload(0x6041, 0, u64::MAX).is_ok()); // deadline saturates
        assert_eq!(c.poll(u64::MAX - 1), None);
        assert!(c.cancel().is_some());
        assert!(c.cancel().is_none());
    }

    proptest! {
        #[test]
        fn decoding_arbitrary_frames_never_panics(f in any_frame()) {
            let _ = decode_request(&f);
            if let Ok((node, r)) = decode_response(&f) {
                prop_assert_eq!(f.id, 0x580 + u32::from(node.get()));
                if let SdoResponse::Upload { data, .. } = r {
                    prop_assert!((1..=4).contains(&data.size()));
                }
            }
        }

        #[test]
        fn client_never_panics(frames in proptest::collection::vec(any_frame(), 0..20),
                               times in proptest::collection::vec(any::<u64>(), 0..20),
                               timeout in any::<u64>()) {
            let mut c = SdoClient::new(N1, timeout);
            let mut outcomes = 0;
            for (i, f) in frames.iter().enumerate() {
                let now = times.get(i).copied().unwrap_or(0);
                if !c.is_busy() {
                    let _ = if i % 2 == 0 { c.upload(0x6041, 0, now) } else { c.download(SdoWrite::u8(0x1A00, 0, 0), now) };
                }
                if c.on_frame(f).is_some() { outcomes += 1; }
                if c.poll(now).is_some() { outcomes += 1; }
            }
            prop_assert!(outcomes <= frames.len());
        }

        #[test]
        fn download_roundtrip(index in any::<u16>(), sub in any::<u8>(), value in any::<u32>(), k in 0usize..3) {
            let size = [SdoSize::One, SdoSize::Two, SdoSize::Four][k];
            let mask = if size == SdoSize::Four { u32::MAX } else { (1u32 << (8 * size.bytes())) - 1 };
            let w = SdoWrite { index, subindex: sub, value: value & mask, size };
            prop_assert_eq!(decode_request(&encode_download(N1, &w)), Ok((N1, SdoRequest::Download(w))));
        }

        #[test]
        fn upload_data_roundtrip(v in any::<u32>(), size in 1u8..=4) {
            let d = SdoData::new(v.to_le_bytes(), size, true);
            let f = encode_upload_response(N1, 0x2000, 1, &d);
            let Ok((_, SdoResponse::Upload { data, .. })) = decode_response(&f) else {
                return Err(TestCaseError::fail("not an upload"));
            };
            prop_assert_eq!(data, d);
            let bits = 8 * u32::from(size);
            let expect = if bits == 32 { v as i32 } else { ((v << (32 - bits)) as i32) >> (32 - bits) };
            prop_assert_eq!(data.as_i32(), expect);
        }
    }
}
