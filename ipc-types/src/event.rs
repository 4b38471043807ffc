//! The event stream.

use std::borrow::Cow;

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{EventKind, Role, UnknownValue};
use crate::text::{read_text, read_text_lossy, write_text};
use crate::{EVENT_REASON_LEN, NO_JOINT, ORIGIN_LEN, PROTOCOL_VERSION};

/// Something that happened in exod, published on `exo/events` (rare, human-rate).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("exo::Event::v7")]
pub struct Event {
    /// [`PROTOCOL_VERSION`] of the publisher.
    pub protocol_version: u32,
    /// Raw [`EventKind`]; read with [`Event::kind`].
    pub kind: u16,
    /// Joint index the event concerns, or [`NO_JOINT`].
    pub joint: u8,
    /// Raw [`Role`] under which the command that caused the event was accepted
    /// ([`Role::Exod`] for what exod does by itself); read with [`Event::role`].
    pub role: u8,
    /// Event counter, +1 per published event; a gap means the subscriber lost events.
    pub sequence: u64,
    /// The publishing exod's session id (see [`crate::StateSample::session`]).
    pub session: u64,
    /// CLOCK_MONOTONIC time of the event, ns.
    pub monotonic_ns: u64,
    /// Kind-specific code: fault code, raw [`crate::GainId`], raw [`crate::ReasonCode`], ...
    pub code: u32,
    /// The uid of the command's sender as the kernel reported it (`SO_PEERCRED`), or exod's
    /// own uid for what exod does by itself.
    pub sender_uid: u32,
    /// Value before the change (kind-specific, SI or a raw code), 0 if not applicable.
    pub old_value: f64,
    /// Value after the change (kind-specific, SI or a raw code), 0 if not applicable.
    pub new_value: f64,
    /// Who caused it (the `origin` of the command, or `"exod"`): NUL-padded UTF-8 (ASCII
    /// recommended); use [`Event::origin`] / [`Event::set_origin`].
    pub origin: [u8; ORIGIN_LEN],
    /// Short human-readable explanation: NUL-padded UTF-8; use [`Event::reason`] /
    /// [`Event::set_reason`].
    pub reason: [u8; EVENT_REASON_LEN],
}

impl Event {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::Event::v7";

    /// An event of `kind` with the current [`PROTOCOL_VERSION`], no joint, zero values, empty
    /// texts.
    pub const fn new(kind: EventKind) -> Self {
        Event {
            protocol_version: PROTOCOL_VERSION,
            kind: kind.to_raw(),
            joint: NO_JOINT,
            role: Role::Exod.to_raw(),
            sequence: 0,
            session: 0,
            monotonic_ns: 0,
            code: 0,
            sender_uid: 0,
            old_value: 0.0,
            new_value: 0.0,
            origin: [0; ORIGIN_LEN],
            reason: [0; EVENT_REASON_LEN],
        }
    }

    /// Whether the event was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// The event kind.
    pub const fn kind(&self) -> Result<EventKind, UnknownValue> {
        EventKind::from_raw(self.kind)
    }

    /// The joint the event concerns, `None` for [`NO_JOINT`].
    pub const fn joint(&self) -> Option<u8> {
        if self.joint == NO_JOINT {
            None
        } else {
            Some(self.joint)
        }
    }

    /// The role under which the causing command was accepted.
    pub const fn role(&self) -> Result<Role, UnknownValue> {
        Role::from_raw(self.role)
    }

    /// The origin text (valid UTF-8 prefix up to the first NUL; never allocates).
    pub fn origin(&self) -> &str {
        read_text(&self.origin)
    }

    /// The origin text with invalid UTF-8 replaced.
    pub fn origin_lossy(&self) -> Cow<'_, str> {
        read_text_lossy(&self.origin)
    }

    /// Stores `origin`, truncated to [`ORIGIN_LEN`] bytes on a character boundary. Returns the
    /// number of bytes stored.
    pub fn set_origin(&mut self, origin: &str) -> usize {
        write_text(&mut self.origin, origin)
    }

    /// The reason text (valid UTF-8 prefix up to the first NUL; never allocates).
    pub fn reason(&self) -> &str {
        read_text(&self.reason)
    }

    /// The reason text with invalid UTF-8 replaced.
    pub fn reason_lossy(&self) -> Cow<'_, str> {
        read_text_lossy(&self.reason)
    }

    /// Stores `reason`, truncated to [`EVENT_REASON_LEN`] bytes on a character boundary.
    /// Returns the number of bytes stored.
    pub fn set_reason(&mut self, reason: &str) -> usize {
        write_text(&mut self.reason, reason)
    }
}
