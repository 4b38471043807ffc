//! Fixed-size text fields.
//!
//! Text travels as a fixed `[u8; N]`: UTF-8 bytes, then NUL padding. Writers truncate on a
//! character boundary so that what they store is always valid UTF-8; readers accept *any* bytes
//! (a peer may be buggy or hostile): they stop at the first NUL and never panic.
//!
//! ```
//! use exo_ipc_types::text::{read_text, write_text};
//!
//! let mut field = [0u8; 8];
//! assert_eq!(write_text(&mut field, "exoctl-über"), 7); // "exoctl-" + no room for 'ü' (2 bytes)
//! assert_eq!(read_text(&field), "exoctl-");
//! assert_eq!(read_text(&[b'o', b'k', 0xFF, b'x']), "ok"); // stops before invalid UTF-8
//! ```

use std::borrow::Cow;

/// Stores `s` in `dst`: at most `dst.len()` bytes, cut on a UTF-8 character boundary and before
/// any NUL in `s`, the rest of `dst` zero-filled. Returns the number of text bytes stored.
///
/// Never allocates and never panics.
pub fn write_text(dst: &mut [u8], s: &str) -> usize {
    let mut n = s.len().min(dst.len());
    while n > 0 && !s.is_char_boundary(n) {
        n -= 1;
    }
    let bytes = &s.as_bytes()[..n];
    // A NUL would end the text for every reader; store only what they would see.
    let n = bytes.iter().position(|&b| b == 0).unwrap_or(n);
    dst[..n].copy_from_slice(&bytes[..n]);
    dst[n..].fill(0);
    n
}

/// The raw bytes of a text field up to (not including) its first NUL, or all of it.
pub fn text_bytes(src: &[u8]) -> &[u8] {
    match src.iter().position(|&b| b == 0) {
        Some(end) => &src[..end],
        None => src,
    }
}

/// The text of a field as `&str`: the bytes up to the first NUL, cut at the first invalid UTF-8
/// sequence. Never allocates and never panics.
pub fn read_text(src: &[u8]) -> &str {
    let bytes = text_bytes(src);
    match core::str::from_utf8(bytes) {
        Ok(s) => s,
        // `valid_up_to` is by definition the length of a valid prefix, so this cannot fail; the
        // fallback keeps the function panic-free even so.
        Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or(""),
    }
}

/// The text of a field up to the first NUL with invalid UTF-8 replaced by U+FFFD. Allocates only
/// when the bytes are not valid UTF-8. Never panics.
pub fn read_text_lossy(src: &[u8]) -> Cow<'_, str> {
    String::from_utf8_lossy(text_bytes(src))
}
