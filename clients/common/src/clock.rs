//! Clocks in nanoseconds, and UTC timestamps (exo-log's, which exod's log texts use too).
//!
//! exod stamps its samples with CLOCK_MONOTONIC (`StateSample::monotonic_ns`); clients use
//! [`monotonic_ns`] for the same clock (heartbeats, the fake daemon) and [`realtime_ns`] where
//! a wall-clock time is wanted (MCAP log times, file names).

use std::time::{SystemTime, UNIX_EPOCH};

use nix::time::{clock_gettime, ClockId};

pub use exo_log::utc::{utc_compact, utc_rfc3339};

/// CLOCK_MONOTONIC now, ns (0 if the clock cannot be read, which Linux never does).
pub fn monotonic_ns() -> u64 {
    match clock_gettime(ClockId::CLOCK_MONOTONIC) {
        Ok(ts) => (ts.tv_sec() as u64).saturating_mul(1_000_000_000).saturating_add(ts.tv_nsec() as u64),
        Err(_) => 0,
    }
}

/// CLOCK_REALTIME now, ns since the Unix epoch (0 for a clock set before 1970).
pub fn realtime_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clocks_advance() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(a > 0 && b >= a);
        assert!(realtime_ns() > 1_600_000_000_000_000_000, "after 2020");
    }
}
