//! Text helpers accept anything a peer might put on the wire and never panic.

use exo_ipc_types::text::{read_text, read_text_lossy, text_bytes, write_text};
use exo_ipc_types::{
    Command, CommandKind, CommandReply, Event, EventKind, ReasonCode, EVENT_REASON_LEN, ORIGIN_LEN, REPLY_REASON_LEN,
};
use proptest::prelude::*;

#[test]
fn examples() {
    let mut f = [0xAAu8; 8];
    assert_eq!(write_text(&mut f, "abc"), 3);
    assert_eq!(f, *b"abc\0\0\0\0\0");
    assert_eq!(read_text(&f), "abc");

    // Exactly full: no NUL terminator needed.
    assert_eq!(write_text(&mut f, "12345678"), 8);
    assert_eq!(read_text(&f), "12345678");

    // Truncation on a character boundary: "ü" is 2 bytes and does not fit at offset 7.
    assert_eq!(write_text(&mut f, "abcdefgü"), 7);
    assert_eq!(read_text(&f), "abcdefg");
    assert_eq!(f[7], 0);

    // An interior NUL ends the text for every reader, so it is not stored past that point.
    assert_eq!(write_text(&mut f, "ab\0cd"), 2);
    assert_eq!(f, [b'a', b'b', 0, 0, 0, 0, 0, 0]);

    // Empty destination.
    assert_eq!(write_text(&mut [], "abc"), 0);

    // Invalid UTF-8: strict reader stops before it, lossy reader replaces it.
    let raw = [b'o', b'k', 0xFF, b'!', 0, b'z'];
    assert_eq!(text_bytes(&raw), &raw[..4]);
    assert_eq!(read_text(&raw), "ok");
    assert_eq!(read_text_lossy(&raw), "ok\u{FFFD}!");
    // A truncated multi-byte sequence at the end.
    assert_eq!(read_text(&[b'a', 0xC3]), "a");
    assert_eq!(read_text(&[]), "");
    assert_eq!(read_text(&[0; 4]), "");
}

#[test]
fn payload_text_accessors() {
    let mut e = Event::new(EventKind::FaultRaised);
    let long = "x".repeat(200);
    assert_eq!(e.set_origin(&long), ORIGIN_LEN);
    assert_eq!(e.set_reason(&long), EVENT_REASON_LEN);
    assert_eq!(e.origin().len(), ORIGIN_LEN);
    assert_eq!(e.reason().len(), EVENT_REASON_LEN);
    e.set_origin("exoctl@rig");
    assert_eq!(e.origin(), "exoctl@rig");
    assert_eq!(e.origin_lossy(), "exoctl@rig");

    let c = Command::new(CommandKind::Enable).with_origin("supervisor");
    assert_eq!(c.origin(), "supervisor");

    let r = CommandReply::reject(3, ReasonCode::OutOfBounds, &"é".repeat(100));
    // 96 bytes hold 48 two-byte characters exactly.
    assert_eq!(r.reason_text(), "é".repeat(REPLY_REASON_LEN / 2));
    assert!(!r.is_accepted());
    assert_eq!(r.reason_code(), Ok(ReasonCode::OutOfBounds));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// Any bytes at all: readers never panic, the strict reader returns a prefix of the bytes
    /// before the first NUL, and the lossy reader agrees with it wherever the bytes are valid.
    #[test]
    fn readers_accept_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let strict = read_text(&bytes);
        let lossy = read_text_lossy(&bytes);
        let before_nul = text_bytes(&bytes);
        prop_assert!(!before_nul.contains(&0));
        prop_assert!(before_nul.starts_with(strict.as_bytes()));
        prop_assert!(lossy.starts_with(strict));
        if core::str::from_utf8(before_nul).is_ok() {
            prop_assert_eq!(strict.as_bytes(), before_nul);
        }
    }

    /// Arbitrary bytes in the payload text fields (as a hostile peer could send).
    #[test]
    fn payload_fields_accept_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 96)) {
        let mut e = Event::new(EventKind::ModeChanged);
        e.origin.copy_from_slice(&bytes[..ORIGIN_LEN]);
        e.reason.copy_from_slice(&bytes[..EVENT_REASON_LEN]);
        let _ = (e.origin(), e.origin_lossy(), e.reason(), e.reason_lossy());
        let mut r = CommandReply::accept(0);
        r.reason_text.copy_from_slice(&bytes[..REPLY_REASON_LEN]);
        let _ = (r.reason_text(), r.reason_text_lossy());
        let mut c = Command::new(CommandKind::Stop);
        c.origin.copy_from_slice(&bytes[..ORIGIN_LEN]);
        let _ = (c.origin(), c.origin_lossy());
    }

    /// Writing any string into any field size stores valid UTF-8 that reads back as the longest
    /// prefix of the input that fits (cut on a char boundary and before any NUL), and zero-fills
    /// the rest.
    #[test]
    fn write_then_read_is_the_fitting_prefix(s in any::<String>(), len in 0usize..80, fill in any::<u8>()) {
        let mut field = vec![fill; len];
        let n = write_text(&mut field, &s);
        prop_assert!(n <= len);
        prop_assert!(field[n..].iter().all(|&b| b == 0));
        let back = read_text(&field);
        prop_assert_eq!(back.len(), n);
        prop_assert!(s.starts_with(back));
        prop_assert!(!back.contains('\0'));
        // Maximal: the next character (if any) would not have fitted, or is a NUL.
        if let Some(next) = s[n..].chars().next() {
            prop_assert!(next == '\0' || n + next.len_utf8() > len);
        }
    }
}
