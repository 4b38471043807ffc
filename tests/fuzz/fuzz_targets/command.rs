//! `exo_ipc_types::Command` (and `CommandReply`) built field by field from arbitrary bytes, as a
//! buggy or hostile client could send it on exod's command socket; and any packet decoded as
//! a client decodes exod's (`control::FromExod::decode`, by length: never a panic, and only the
//! payload lengths decode).
//!
//! Checks: no accessor panics; the typed accessors accept exactly the raw values of their enum
//! and round-trip (raw, name, `FromStr`); `gains()` never exposes more than
//! `MAX_GAINS_PER_COMMAND` entries nor more than `gain_count`; text fields read back as valid
//! UTF-8 without NUL, a prefix of the stored bytes, and writers store a char-boundary prefix of
//! their input; `push_gain` fills exactly the free slots.
//!
//! exod's own validation (`CommandDesk::decide` in daemon/src/run.rs: joint, controller, gain
//! bounds, gain checker) is private to the daemon and therefore not reached here.
#![no_main]

use arbitrary::{Arbitrary, Unstructured};
use exo_ipc_types::control::FromExod;
use exo_ipc_types::text::{read_text, read_text_lossy, text_bytes, write_text};
use exo_ipc_types::{
    Command, CommandKind, CommandReply, Controller, ExerciseSpec, GainId, GainSetting, GainsFull, PatientEnvelope,
    ReasonCode, ALL_JOINTS, MAX_GAINS_PER_COMMAND, ORIGIN_LEN, PROTOCOL_VERSION, REPLY_REASON_LEN,
};
use libfuzzer_sys::fuzz_target;

fn command(u: &mut Unstructured<'_>) -> arbitrary::Result<Command> {
    let mut gains = [GainSetting::EMPTY; MAX_GAINS_PER_COMMAND];
    for g in &mut gains {
        *g = GainSetting { id: u16::arbitrary(u)? % 16, reserved: <[u8; 6]>::arbitrary(u)?, value: f64::arbitrary(u)? };
    }
    Ok(Command {
        protocol_version: if bool::arbitrary(u)? { PROTOCOL_VERSION } else { u32::arbitrary(u)? },
        kind: u16::arbitrary(u)? % 18,
        joint: u8::arbitrary(u)?,
        controller: u8::arbitrary(u)? % 6,
        request_id: u64::arbitrary(u)?,
        issued_ns: u64::arbitrary(u)?,
        origin: <[u8; ORIGIN_LEN]>::arbitrary(u)?,
        gain_count: u8::arbitrary(u)?,
        reserved: <[u8; 7]>::arbitrary(u)?,
        gains,
        excitation_amplitude_nm: f64::arbitrary(u)?,
        excitation_duration_s: f64::arbitrary(u)?,
        exercise: ExerciseSpec {
            repetitions: u32::arbitrary(u)?,
            profile: u8::arbitrary(u)? % 4,
            reserved: <[u8; 3]>::arbitrary(u)?,
            from_rad: f64::arbitrary(u)?,
            to_rad: f64::arbitrary(u)?,
            period_s: f64::arbitrary(u)?,
            hold_s: f64::arbitrary(u)?,
            envelope: PatientEnvelope {
                rom_min_rad: f64::arbitrary(u)?,
                rom_max_rad: f64::arbitrary(u)?,
                max_speed_rad_s: f64::arbitrary(u)?,
                max_interaction_torque_nm: f64::arbitrary(u)?,
            },
            patient: <[u8; 32]>::arbitrary(u)?,
        },
    })
}

/// The text readers' promises for a field `raw`.
fn check_text(raw: &[u8]) {
    let t = read_text(raw);
    assert!(t.len() <= raw.len());
    assert!(!t.as_bytes().contains(&0), "read_text returned a NUL");
    assert_eq!(&raw[..t.len()], t.as_bytes(), "read_text is not a prefix of the field");
    let b = text_bytes(raw);
    assert!(!b.contains(&0) && b.len() <= raw.len());
    let lossy = read_text_lossy(raw);
    assert!(lossy.starts_with(t), "lossy text {lossy:?} does not start with {t:?}");
    if std::str::from_utf8(b).is_ok() {
        assert_eq!(lossy, t);
    }
}

/// Writing `s` into a field of `N` bytes stores a char-boundary prefix of `s` without NUL.
fn check_write<const N: usize>(s: &str) {
    let mut field = [0xAAu8; N];
    let n = write_text(&mut field, s);
    assert!(n <= N && s.is_char_boundary(n));
    assert_eq!(&field[..n], &s.as_bytes()[..n]);
    assert!(field[n..].iter().all(|&b| b == 0), "padding not zeroed");
    assert_eq!(read_text(&field), &s[..n]);
    assert!(!s[..n].contains('\0'));
}

fn check_codes() {
    for &k in CommandKind::ALL {
        assert_eq!(CommandKind::from_raw(k.to_raw()), Ok(k));
        assert_eq!(CommandKind::from_name(k.name()), Ok(k));
        assert_eq!(k.to_string().parse::<CommandKind>(), Ok(k));
    }
}

fuzz_target!(|data: &[u8]| {
    if let Some(p) = FromExod::decode(data) {
        let len = match p {
            FromExod::Reply(_) => core::mem::size_of::<CommandReply>(),
            FromExod::State(_) => core::mem::size_of::<exo_ipc_types::StateSample>(),
            FromExod::Event(_) => core::mem::size_of::<exo_ipc_types::Event>(),
            FromExod::Logger(_) => core::mem::size_of::<exo_ipc_types::LoggerStatus>(),
            FromExod::Gains(_) => core::mem::size_of::<exo_ipc_types::JointGains>(),
        };
        assert_eq!(data.len(), len, "decoded a packet of another length");
        let _ = format!("{p:?}");
    }
    let mut u = Unstructured::new(data);
    let _ = (|| -> arbitrary::Result<()> {
        let mut cmd = command(&mut u)?;
        let _ = format!("{cmd:?}");
        assert_eq!(cmd.has_current_protocol(), cmd.protocol_version == PROTOCOL_VERSION);
        match cmd.kind() {
            Ok(k) => {
                assert_eq!(k.to_raw(), cmd.kind);
                assert!(CommandKind::ALL.contains(&k));
                assert_eq!(CommandKind::from_name(k.name()), Ok(k));
                // A zeroed payload must never mean a request.
                assert_ne!(cmd.kind, 0);
            }
            Err(e) => {
                assert_eq!(e.value, u32::from(cmd.kind));
                assert!(CommandKind::ALL.iter().all(|k| k.to_raw() != cmd.kind));
            }
        }
        match cmd.controller() {
            Ok(c) => {
                assert_eq!(c.to_raw(), cmd.controller);
                assert_eq!(Controller::from_name(c.name()), Ok(c));
            }
            Err(e) => {
                assert_eq!(e.value, u32::from(cmd.controller));
                assert!(Controller::ALL.iter().all(|c| c.to_raw() != cmd.controller));
            }
        }
        assert_eq!(cmd.targets_all_joints(), cmd.joint == ALL_JOINTS);
        let gains = cmd.gains();
        assert_eq!(gains.len(), usize::from(cmd.gain_count).min(MAX_GAINS_PER_COMMAND));
        for g in gains {
            match g.id() {
                Ok(id) => {
                    assert_eq!(id.to_raw(), g.id);
                    assert_ne!(g.id, 0, "id 0 marks an unused slot");
                    assert_eq!(GainId::from_name(id.name()), Ok(id));
                }
                Err(e) => assert_eq!(e.value, u32::from(g.id)),
            }
        }
        check_text(&cmd.origin);
        let origin = cmd.origin();
        assert!(origin.len() <= ORIGIN_LEN);
        let _ = cmd.origin_lossy();

        // push_gain fills the free slots and refuses once they are used (or the count is corrupt).
        let before = cmd.gain_count;
        let id = GainId::ALL[usize::from(u8::arbitrary(&mut u)?) % GainId::ALL.len()];
        let value = f64::arbitrary(&mut u)?;
        match cmd.push_gain(id, value) {
            Ok(()) => {
                assert!(usize::from(before) < MAX_GAINS_PER_COMMAND);
                assert_eq!(cmd.gain_count, before + 1);
                let last = cmd.gains().last().expect("a gain was pushed");
                assert_eq!(last.id(), Ok(id));
                assert_eq!(last.value.to_bits(), value.to_bits());
            }
            Err(GainsFull) => {
                assert!(usize::from(before) >= MAX_GAINS_PER_COMMAND);
                assert_eq!(cmd.gain_count, before);
            }
        }

        let s = String::arbitrary(&mut u)?;
        let n = cmd.set_origin(&s);
        assert!(n <= ORIGIN_LEN && s.is_char_boundary(n));
        assert_eq!(cmd.origin(), &s[..n]);
        check_write::<ORIGIN_LEN>(&s);
        check_write::<REPLY_REASON_LEN>(&s);
        check_write::<1>(&s);

        let reason = ReasonCode::ALL[usize::from(u8::arbitrary(&mut u)?) % ReasonCode::ALL.len()];
        let r = CommandReply::reject(cmd.request_id, reason, &s);
        assert!(!r.is_accepted());
        assert!(r.has_current_protocol());
        assert_eq!(r.reason_code(), Ok(reason));
        assert_eq!(r.request_id, cmd.request_id);
        assert!(s.starts_with(r.reason_text()) && r.reason_text().len() <= REPLY_REASON_LEN);
        let mut raw = r;
        raw.reason_text = <[u8; REPLY_REASON_LEN]>::arbitrary(&mut u)?;
        raw.reason_code = u16::arbitrary(&mut u)?;
        check_text(&raw.reason_text);
        let _ = raw.reason_text_lossy();
        if let Ok(c) = raw.reason_code() {
            assert_eq!(c.to_raw(), raw.reason_code);
        }
        let a = CommandReply::accept(cmd.request_id);
        assert!(a.is_accepted() && a.reason_code() == Ok(ReasonCode::Ok) && a.reason_text().is_empty());
        Ok(())
    })();
    if data.first() == Some(&0) {
        check_codes();
    }
});
