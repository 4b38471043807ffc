//! The logger's status.

use std::borrow::Cow;

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{LoggerHealth, UnknownValue};
use crate::text::{read_text, read_text_lossy, write_text};
use crate::{LOGGER_REASON_LEN, PROTOCOL_VERSION};

/// Published by exo-logger on `exo/logger-status` every second and whenever its health changes.
/// The logger cannot publish on `exo/events` (exod is its one writer): exod's bus thread turns a
/// change of `health` into a [`crate::EventKind::LoggerDegraded`] /
/// [`crate::EventKind::LoggerRecovered`] event; the supervisor, `exoctl status` and exo-monitor
/// read it directly.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("exo::LoggerStatus::v7")]
pub struct LoggerStatus {
    /// [`PROTOCOL_VERSION`] of the logger.
    pub protocol_version: u32,
    /// Raw [`LoggerHealth`]; read with [`LoggerStatus::health`].
    pub health: u8,
    /// Always zero.
    pub reserved0: [u8; 3],
    /// Status counter, +1 per status published.
    pub sequence: u64,
    /// CLOCK_MONOTONIC time of the status, ns.
    pub monotonic_ns: u64,
    /// State samples written to the log since the logger started.
    pub samples_written: u64,
    /// State samples received but not written (the log could not take them) since it started.
    pub samples_dropped: u64,
    /// Events received but not written (more than the logger keeps while degraded).
    pub events_dropped: u64,
    /// Bytes free (for an unprivileged writer) on the log directory's file system.
    pub bytes_free: u64,
    /// Log files deleted by retention since the logger started.
    pub files_deleted: u64,
    /// The last state sequence a completed fdatasync covers: what a power cut can no longer
    /// take (0: none yet).
    pub durable_sequence: u64,
    /// Why it is degraded (empty when healthy): NUL-padded UTF-8; use [`LoggerStatus::reason`].
    pub reason: [u8; LOGGER_REASON_LEN],
}

impl LoggerStatus {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::LoggerStatus::v7";

    /// A healthy status with the current [`PROTOCOL_VERSION`] and zero counters.
    pub const fn new() -> Self {
        LoggerStatus {
            protocol_version: PROTOCOL_VERSION,
            health: LoggerHealth::Healthy.to_raw(),
            reserved0: [0; 3],
            sequence: 0,
            monotonic_ns: 0,
            samples_written: 0,
            samples_dropped: 0,
            events_dropped: 0,
            bytes_free: 0,
            files_deleted: 0,
            durable_sequence: 0,
            reason: [0; LOGGER_REASON_LEN],
        }
    }

    /// Whether the status was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// The logger's health.
    pub const fn health(&self) -> Result<LoggerHealth, UnknownValue> {
        LoggerHealth::from_raw(self.health)
    }

    /// Whether the logger records everything: anything but a valid `healthy` counts as not.
    pub const fn is_healthy(&self) -> bool {
        matches!(self.health(), Ok(LoggerHealth::Healthy))
    }

    /// Stores the health and the reason (empty for healthy).
    pub fn set_health(&mut self, health: LoggerHealth, reason: &str) {
        self.health = health.to_raw();
        write_text(&mut self.reason, reason);
    }

    /// The reason text (valid UTF-8 prefix up to the first NUL; never allocates).
    pub fn reason(&self) -> &str {
        read_text(&self.reason)
    }

    /// The reason text with invalid UTF-8 replaced.
    pub fn reason_lossy(&self) -> Cow<'_, str> {
        read_text_lossy(&self.reason)
    }
}

impl Default for LoggerStatus {
    fn default() -> Self {
        Self::new()
    }
}
