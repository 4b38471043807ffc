//! Arbitrary bytes → CAN frames → every CANopen decoder, the SDO client, the unit conversions,
//! the PDO configuration writer and the candump text parser.
//!
//! Checks: nothing panics; a frame with `len > 8` or SocketCAN flag bits is rejected by every
//! CANopen decoder; an accepted frame has the id its decoder is for and agrees with
//! `classify`; where an encoder exists, re-encoding the decoded value gives the frame back (or,
//! where the wire format has don't-care bits, decodes to the same value); decoded values stay
//! in their documented ranges.
#![no_main]

use arbitrary::{Arbitrary, Unstructured};
use exo_drivers::can::candump;
use exo_drivers::canopen::emcy::{self, EMCY_BASE};
use exo_drivers::canopen::error_frame::{self, ErrorClass, ErrorSeverity, CAN_ERR_MASK};
use exo_drivers::canopen::nmt::{self, NmtTarget};
use exo_drivers::canopen::pdo::{
    self, DriveRpdo1, DriveTpdo1, DriveTpdo2, EncoderTpdo1, PdoConfig, PdoKind, PdoMapping,
};
use exo_drivers::canopen::sdo::{
    self, SdoClient, SdoData, SdoDone, SdoError, SdoRequest, SdoResponse, SdoSize, SdoWrite,
};
use exo_drivers::canopen::units::{Scaling, ScalingParams, VelocityUnit};
use exo_drivers::canopen::{classify, CanFrame, CobKind, NodeId, CAN_ERR_FLAG, CAN_SFF_MASK};
use libfuzzer_sys::fuzz_target;

use std::f64::consts::PI;

/// An id biased towards what the decoders look at: plain 11-bit ids, ids with one flag bit,
/// and anything at all.
fn frame_id(u: &mut Unstructured<'_>) -> arbitrary::Result<u32> {
    let raw = u32::arbitrary(u)?;
    Ok(match u8::arbitrary(u)? % 4 {
        0 => raw,
        1 => raw & CAN_SFF_MASK,
        2 => (raw & CAN_SFF_MASK) | [CAN_ERR_FLAG, 0x4000_0000, 0x8000_0000][usize::from(raw as u8 % 3)],
        _ => raw | CAN_ERR_FLAG,
    })
}

/// A frame as a peer or a corrupt buffer could deliver it: `len` mostly 0..=8, sometimes not.
fn any_frame(u: &mut Unstructured<'_>) -> arbitrary::Result<CanFrame> {
    let id = frame_id(u)?;
    let len_raw = u8::arbitrary(u)?;
    let len = if len_raw & 0x80 != 0 { len_raw } else { len_raw % 9 };
    let data = <[u8; 8]>::arbitrary(u)?;
    Ok(CanFrame { id, len, data })
}

fn node(u: &mut Unstructured<'_>) -> arbitrary::Result<NodeId> {
    Ok(NodeId::new(u.int_in_range(1..=127)?).expect("1..=127 is a node id"))
}

/// What every CANopen decoder promises about a frame it accepted.
fn accepted_canopen(f: &CanFrame) {
    assert!(f.len <= 8, "accepted a frame with dlc {}", f.len);
    assert!(!f.has_flags(), "accepted a CANopen frame with flag bits: {:#x}", f.id);
}

fn check_constructors(u: &mut Unstructured<'_>) -> arbitrary::Result<()> {
    let id = u32::arbitrary(u)?;
    let n = u.int_in_range(0..=12)?;
    let payload = u.bytes(n)?;
    match CanFrame::new(id, payload) {
        Some(f) => {
            assert!(payload.len() <= 8);
            assert_eq!(f.payload(), payload);
            assert_eq!(usize::from(f.len), payload.len());
            assert!(f.data[payload.len()..].iter().all(|&b| b == 0), "bytes beyond len must be zero");
        }
        None => assert!(payload.len() > 8, "CanFrame::new refused {} bytes", payload.len()),
    }
    let raw = u32::arbitrary(u)?;
    if let Some(n) = NodeId::new(raw as u8) {
        assert!((1..=127).contains(&n.get()));
    } else {
        assert!(raw as u8 == 0 || raw as u8 > 127);
    }
    let base = [0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700][usize::from(raw as u8 % 7)];
    if let Some(n) = NodeId::from_cob_id(raw, base) {
        assert_eq!(n.cob_id(base), raw, "from_cob_id/cob_id disagree");
    }
    Ok(())
}

fn check_pdos(f: &CanFrame, n: NodeId) {
    if let Ok(v) = DriveRpdo1::decode(f, n) {
        accepted_canopen(f);
        assert_eq!(v.encode(n), *f);
        assert_eq!(classify(f.id), CobKind::Rpdo { number: 1, node: n });
    }
    if let Ok(v) = DriveTpdo1::decode(f, n) {
        accepted_canopen(f);
        assert_eq!(v.encode(n), *f);
        assert_eq!(classify(f.id), CobKind::Tpdo { number: 1, node: n });
    }
    if let Ok(v) = DriveTpdo2::decode(f, n) {
        accepted_canopen(f);
        assert_eq!(v.encode(n), *f);
        assert_eq!(classify(f.id), CobKind::Tpdo { number: 2, node: n });
    }
    if let Ok(v) = EncoderTpdo1::decode(f, n) {
        accepted_canopen(f);
        assert_eq!(v.encode(n), *f);
        assert_eq!(classify(f.id), CobKind::Tpdo { number: 1, node: n });
    }
}

fn check_sdo_data(d: &SdoData) {
    let size = d.size();
    assert!((1..=4).contains(&size), "SDO data size {size}");
    assert_eq!(d.bytes().len(), usize::from(size));
    assert!(d.size_indicated() || size == 4, "without the size bit the size is 4");
    let mask = if size == 4 { u32::MAX } else { (1u32 << (8 * u32::from(size))) - 1 };
    assert_eq!(d.as_u32() & !mask, 0, "bytes beyond the size must not show in the value");
    assert_eq!(d.as_i32() as u32 & mask, d.as_u32(), "sign extension changed the low bytes");
}

fn check_sdo(f: &CanFrame) {
    if let Ok((n, r)) = sdo::decode_response(f) {
        accepted_canopen(f);
        assert_eq!(f.len, 8);
        assert_eq!(f.id, n.cob_id(sdo::SDO_RESPONSE_BASE));
        assert_eq!(classify(f.id), CobKind::SdoResponse(n));
        let (index, subindex) = r.multiplexer();
        let again = match r {
            SdoResponse::DownloadAck { .. } => Some(sdo::encode_download_ack(n, index, subindex)),
            SdoResponse::Upload { data, .. } => {
                check_sdo_data(&data);
                // The encoder always indicates the size; compare values only in that case.
                data.size_indicated().then(|| sdo::encode_upload_response(n, index, subindex, &data))
            }
            SdoResponse::Abort { code, .. } => {
                let _ = sdo::describe(code);
                Some(sdo::encode_server_abort(n, index, subindex, code))
            }
            SdoResponse::SegmentedUpload { .. } => None,
        };
        if let Some(g) = again {
            assert_eq!(sdo::decode_response(&g), Ok((n, r)), "encode/decode of {r:?}");
        }
    }
    if let Ok((n, r)) = sdo::decode_request(f) {
        accepted_canopen(f);
        assert_eq!(f.len, 8);
        assert_eq!(f.id, n.cob_id(sdo::SDO_REQUEST_BASE));
        assert_eq!(classify(f.id), CobKind::SdoRequest(n));
        let g = match r {
            SdoRequest::Download(w) => {
                let bits = 8 * u32::from(w.size.bytes());
                assert!(bits == 32 || w.value >> bits == 0, "value {:#x} wider than {:?}", w.value, w.size);
                sdo::encode_download(n, &w)
            }
            SdoRequest::Upload { index, subindex } => sdo::encode_upload(n, index, subindex),
            SdoRequest::Abort { index, subindex, code } => sdo::encode_abort(n, index, subindex, code),
        };
        assert_eq!(sdo::decode_request(&g), Ok((n, r)), "encode/decode of {r:?}");
    }
}

fn check_emcy_nmt_error(f: &CanFrame) {
    if let Ok(e) = emcy::decode_emcy(f) {
        accepted_canopen(f);
        assert_eq!(f.id, e.node.cob_id(EMCY_BASE));
        assert_eq!(classify(f.id), CobKind::Emcy(e.node));
        assert_eq!(e.encode(), *f);
        assert_eq!(e.is_reset(), e.error_code == 0);
        assert!(!emcy::describe_error_code(e.error_code).is_empty());
    }
    if let Ok((c, t)) = nmt::decode_command(f) {
        accepted_canopen(f);
        assert_eq!(classify(f.id), CobKind::Nmt);
        if let NmtTarget::Node(n) = t {
            assert!((1..=127).contains(&n.get()));
        }
        assert_eq!(nmt::encode_command(c, t), *f);
    }
    if let Ok(h) = nmt::decode_heartbeat(f) {
        accepted_canopen(f);
        assert_eq!(classify(f.id), CobKind::Heartbeat(h.node));
        let g = nmt::encode_heartbeat(h.node, h.state);
        assert_eq!(nmt::decode_heartbeat(&g), Ok(h));
        // Bit 7 is the node-guarding toggle, which the decoder ignores.
        if f.data[0] & 0x80 == 0 {
            assert_eq!(g, *f);
        }
    }
    match error_frame::decode_error_frame(f) {
        Ok(e) => {
            assert!(f.is_error_frame() && f.len == 8, "accepted {f:?} as an error frame");
            assert_eq!(classify(f.id), CobKind::Error);
            assert_eq!(e.class, ErrorClass(f.id & CAN_ERR_MASK));
            let has = |c| e.class.contains(c);
            assert_eq!(e.lost_arbitration_bit.is_some(), has(ErrorClass::LOST_ARBITRATION));
            assert_eq!(e.protocol.is_some(), has(ErrorClass::PROTOCOL));
            assert_eq!(e.transceiver.is_some(), has(ErrorClass::TRANSCEIVER));
            assert_eq!(e.counters.is_some(), has(ErrorClass::COUNTERS));
            assert!(has(ErrorClass::CONTROLLER) || e.controller.0 == 0);
            let s = e.severity();
            assert_eq!(s == ErrorSeverity::BusOff, e.is_bus_off());
            if e.is_error_passive() {
                assert!(s >= ErrorSeverity::ErrorPassive);
            }
        }
        Err(_) => assert!(!f.is_error_frame() || f.len != 8, "rejected a valid error frame {f:?}"),
    }
}

/// One SDO client fed arbitrary operations: exactly one outcome per started transfer, and it
/// is about the transfer that was pending.
fn check_sdo_client(u: &mut Unstructured<'_>) -> arbitrary::Result<()> {
    let n = node(u)?;
    let timeout = u64::arbitrary(u)? % 1_000_000;
    let mut c = SdoClient::new(n, timeout);
    let mut now = 0u64;
    for _ in 0..u.int_in_range(0..=24)? {
        let before = c.pending();
        let outcome = match u8::arbitrary(u)? % 6 {
            0 => {
                let size = [SdoSize::One, SdoSize::Two, SdoSize::Four][usize::from(u8::arbitrary(u)? % 3)];
                let bits = 8 * u32::from(size.bytes());
                let value = u32::arbitrary(u)? & (u32::MAX >> (32 - bits));
                let w = SdoWrite { index: u16::arbitrary(u)?, subindex: u8::arbitrary(u)?, value, size };
                let r = c.download(w, now);
                assert_eq!(r.is_err(), before.is_some(), "download while busy must be refused, else accepted");
                if let Ok(g) = r {
                    assert_eq!(sdo::decode_request(&g), Ok((n, SdoRequest::Download(w))));
                }
                None
            }
            1 => {
                let (i, s) = (u16::arbitrary(u)?, u8::arbitrary(u)?);
                let r = c.upload(i, s, now);
                assert_eq!(r.is_err(), before.is_some());
                None
            }
            2 => {
                now = now.saturating_add(u64::arbitrary(u)? % 2_000_000);
                c.poll(now)
            }
            3 => {
                let aborted = c.cancel();
                assert_eq!(aborted.is_some(), before.is_some());
                assert!(!c.is_busy());
                None
            }
            4 => {
                // A response frame for the pending object, so that completions are reached.
                let (i, s) = before.map(|p| p.multiplexer()).unwrap_or((0, 0));
                let mut data = <[u8; 8]>::arbitrary(u)?;
                data[1..3].copy_from_slice(&i.to_le_bytes());
                data[3] = s;
                c.on_frame(&CanFrame { id: n.cob_id(sdo::SDO_RESPONSE_BASE), len: 8, data })
            }
            _ => c.on_frame(&any_frame(u)?),
        };
        if let Some(o) = outcome {
            let p = before.expect("an outcome without a pending transfer");
            assert!(!c.is_busy(), "still busy after reporting an outcome");
            let mux = p.multiplexer();
            match o {
                Ok(SdoDone::Downloaded { index, subindex }) | Ok(SdoDone::Uploaded { index, subindex, .. }) => {
                    assert_eq!((index, subindex), mux)
                }
                Err(SdoError::Timeout { op }) => assert_eq!(op, p),
                Err(SdoError::Aborted { index, subindex, .. })
                | Err(SdoError::UnexpectedResponse { index, subindex })
                | Err(SdoError::SegmentedNotSupported { index, subindex, .. }) => assert_eq!((index, subindex), mux),
                Err(SdoError::Malformed(_)) => {}
                Err(SdoError::Busy) => panic!("Busy is not an outcome"),
            }
            if let Err(e) = o {
                if let Some(g) = e.abort_frame(n) {
                    assert!(matches!(sdo::decode_request(&g), Ok((m, SdoRequest::Abort { .. })) if m == n));
                }
            }
        }
    }
    Ok(())
}

fn check_units(u: &mut Unstructured<'_>, f: &CanFrame) -> arbitrary::Result<()> {
    let p = ScalingParams {
        motor_increments_per_rev: u32::arbitrary(u)?,
        gear_ratio: f64::arbitrary(u)?,
        pulley_ratio: f64::arbitrary(u)?,
        motor_inverted: bool::arbitrary(u)?,
        velocity_unit: if bool::arbitrary(u)? {
            VelocityUnit::IncrementsPerSecond
        } else {
            VelocityUnit::RevolutionsPerMinute
        },
        rated_torque_mnm: u32::arbitrary(u)?,
        encoder_counts_per_rev: u64::arbitrary(u)? % ((1 << 32) + 2),
        encoder_offset: u32::arbitrary(u)?,
        encoder_inverted: bool::arbitrary(u)?,
    };
    let Ok(s) = Scaling::new(p) else { return Ok(()) };
    let w = f.data;
    let i32v = i32::from_le_bytes([w[0], w[1], w[2], w[3]]);
    let i16v = i16::from_le_bytes([w[4], w[5]]);
    let theta = s.theta_from_increments(i32v);
    assert!(theta.is_finite(), "theta {theta} from {i32v} increments with {p:?}");
    let omega = s.joint_velocity_from_wire(i32v);
    assert!(omega.is_finite(), "velocity {omega} from {i32v} with {p:?}");
    let tau = s.joint_torque_from_per_mille(i16v);
    assert!(tau.is_finite(), "torque {tau} from {i16v} per mille with {p:?}");
    let _ = s.increments_from_theta(f64::arbitrary(u)?);
    let _ = s.wire_velocity_from_joint(f64::arbitrary(u)?);
    assert_eq!(s.per_mille_from_joint_torque(f64::NAN), 0);
    let _ = s.per_mille_from_joint_torque(f64::arbitrary(u)?);
    let cpr = p.encoder_counts_per_rev;
    let counts = u32::from_le_bytes([w[4], w[5], w[6], w[7]]);
    match s.q_from_encoder(counts) {
        Ok(q) => {
            assert!(u64::from(counts) < cpr);
            assert!(q > -PI && q <= PI, "q = {q} outside (-pi, pi] for {counts} counts with {p:?}");
            assert_eq!(s.encoder_from_q(q), counts, "encoder -> q -> encoder with {p:?}");
        }
        Err(_) => assert!(u64::from(counts) >= cpr),
    }
    let e = s.encoder_from_q(f64::arbitrary(u)?);
    assert!(u64::from(e) < cpr, "encoder value {e} not below {cpr}");
    Ok(())
}

fn check_pdo_config(u: &mut Unstructured<'_>) -> arbitrary::Result<()> {
    let mut mapping = [PdoMapping::new(0, 0, 0); 10];
    let count = u.int_in_range(0..=10)?;
    for m in mapping.iter_mut().take(count) {
        *m = PdoMapping::from_entry(u32::arbitrary(u)?);
        assert_eq!(PdoMapping::from_entry(m.entry()), *m);
    }
    let cfg = PdoConfig {
        kind: if bool::arbitrary(u)? { PdoKind::Rpdo } else { PdoKind::Tpdo },
        number: u16::arbitrary(u)? % 600,
        cob_id: u32::arbitrary(u)? % 0x900,
        transmission_type: u8::arbitrary(u)?,
        no_rtr: bool::arbitrary(u)?,
        mapping: &mapping[..count],
    };
    if let Ok(w) = pdo::configure(&cfg) {
        let w = w.as_slice();
        assert!(count <= 8);
        assert_eq!(w.len(), 5 + count);
        let bits: u32 = cfg.mapping.iter().map(|m| u32::from(m.bits)).sum();
        assert!(bits <= 64 && cfg.mapping.iter().all(|m| m.bits > 0));
        assert!((1..=512).contains(&cfg.number));
        assert!(w[0].value & pdo::COB_ID_INVALID != 0, "the PDO must be disabled first");
        let last = w[w.len() - 1];
        assert_eq!(last.value & pdo::COB_ID_INVALID, 0, "the PDO must be enabled last");
        assert_eq!(last.value & CAN_SFF_MASK, cfg.cob_id);
    }
    Ok(())
}

/// candump text: whatever parses is a frame of at most 8 bytes that formats and parses back to
/// itself.
fn check_candump(text: &str) {
    if let Some(f) = candump::parse_frame(text) {
        check_candump_frame(&f, text);
    }
    if let Some((wall, ifname, f)) = candump::parse_line(text) {
        check_candump_frame(&f, text);
        let line = candump::format_line(wall, &ifname, &f);
        assert_eq!(candump::parse_line(&line), Some((wall, ifname, f)), "{text:?} re-formatted as {line:?}");
    }
}

fn check_candump_frame(f: &CanFrame, text: &str) {
    assert!(f.len <= 8, "{text:?} parsed with dlc {}", f.len);
    if !f.has_flags() {
        assert_eq!(f.id & !CAN_SFF_MASK, 0, "{text:?} parsed as standard id {:#x} (more than 11 bits)", f.id);
    }
    let s = candump::format_frame(f);
    assert_eq!(candump::parse_frame(&s), Some(*f), "{text:?} parsed as {f:?}, formatted as {s:?}");
}

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        check_candump(text);
    }
    let mut u = Unstructured::new(data);
    let _ = (|| -> arbitrary::Result<()> {
        check_constructors(&mut u)?;
        for _ in 0..4 {
            let f = any_frame(&mut u)?;
            let n = node(&mut u)?;
            let _ = classify(f.id);
            check_pdos(&f, n);
            // Also the frame's own node, so the PDO decoders see their own ids often.
            if let Some(own) = NodeId::new((f.id & 0x7F) as u8) {
                check_pdos(&f, own);
            }
            check_sdo(&f);
            check_emcy_nmt_error(&f);
            if f.len > 8 || f.has_flags() {
                assert!(DriveTpdo1::decode(&f, n).is_err() && sdo::decode_response(&f).is_err());
            }
            check_units(&mut u, &f)?;
        }
        check_pdo_config(&mut u)?;
        check_sdo_client(&mut u)?;
        Ok(())
    })();
});
