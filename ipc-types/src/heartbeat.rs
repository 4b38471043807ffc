//! The supervisor heartbeat.

use iceoryx2::prelude::ZeroCopySend;

use crate::PROTOCOL_VERSION;

/// Published by the external supervisor on `exo/supervisor-heartbeat`; exod treats a missing or
/// unhealthy heartbeat as a fault.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("exo::SupervisorHeartbeat::v7")]
pub struct SupervisorHeartbeat {
    /// [`PROTOCOL_VERSION`] of the supervisor.
    pub protocol_version: u32,
    /// 1 if the supervisor considers the system healthy, else 0.
    pub healthy: u8,
    /// Always zero.
    pub reserved: [u8; 3],
    /// Heartbeat counter, +1 per heartbeat.
    pub sequence: u64,
    /// CLOCK_MONOTONIC time of the heartbeat, ns.
    pub monotonic_ns: u64,
    /// The latest [`crate::StateSample::sequence`] the supervisor has seen from exod.
    pub last_seen_exod_sequence: u64,
}

impl SupervisorHeartbeat {
    /// Type name under which iceoryx2 registers this payload; changes with every layout change.
    pub const TYPE_NAME: &'static str = "exo::SupervisorHeartbeat::v7";

    /// A zeroed, unhealthy heartbeat with the current [`PROTOCOL_VERSION`].
    pub const fn new() -> Self {
        SupervisorHeartbeat {
            protocol_version: PROTOCOL_VERSION,
            healthy: 0,
            reserved: [0; 3],
            sequence: 0,
            monotonic_ns: 0,
            last_seen_exod_sequence: 0,
        }
    }

    /// Whether the heartbeat was produced with this crate's [`PROTOCOL_VERSION`].
    pub const fn has_current_protocol(&self) -> bool {
        self.protocol_version == PROTOCOL_VERSION
    }

    /// Whether the supervisor reports healthy.
    pub const fn is_healthy(&self) -> bool {
        self.healthy != 0
    }

    /// Stores the health flag.
    pub fn set_healthy(&mut self, healthy: bool) {
        self.healthy = u8::from(healthy);
    }
}

impl Default for SupervisorHeartbeat {
    fn default() -> Self {
        Self::new()
    }
}
