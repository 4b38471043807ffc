//! When the log is forced to the disk (`--fsync`).
//!
//! A chunk handed to the kernel survives a SIGKILL but not a power cut: until writeback (up to
//! ~30 s with Linux's defaults) it is only in the page cache. After a chunk is closed, the
//! logger fdatasyncs the file if the policy says it is due, so a power cut loses at most
//!
//! ```text
//! chunk interval (--chunk-ms) + sync interval (0 for every-chunk) + the fdatasync's own duration
//! ```
//!
//! of samples (docs/clients.md gives the default's figures).

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// When to fdatasync the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SyncPolicy {
    /// After every chunk (`--fsync chunk`).
    EveryChunk,
    /// After the first chunk at least this long after the last sync (`--fsync 1000`, ms).
    Interval(Duration),
    /// Never while recording, only when a file is finished (`--fsync off`): a power cut loses
    /// up to the kernel's writeback delay.
    Off,
}

impl SyncPolicy {
    /// The default, chosen by measuring its cost at 1 kHz (docs/clients.md, "Power loss").
    pub const DEFAULT: SyncPolicy = SyncPolicy::EveryChunk;

    /// Whether a sync is due after a chunk closed `since_last_sync` after the previous sync.
    pub fn due(self, since_last_sync: Duration) -> bool {
        match self {
            SyncPolicy::EveryChunk => true,
            SyncPolicy::Interval(every) => since_last_sync >= every,
            SyncPolicy::Off => false,
        }
    }

    /// The longest time between two syncs beyond the chunk interval (`None`: unbounded, the
    /// kernel decides).
    pub fn extra_window(self) -> Option<Duration> {
        match self {
            SyncPolicy::EveryChunk => Some(Duration::ZERO),
            SyncPolicy::Interval(every) => Some(every),
            SyncPolicy::Off => None,
        }
    }
}

impl fmt::Display for SyncPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SyncPolicy::EveryChunk => f.write_str("chunk"),
            SyncPolicy::Interval(d) => write!(f, "{}", d.as_millis()),
            SyncPolicy::Off => f.write_str("off"),
        }
    }
}

impl FromStr for SyncPolicy {
    type Err = String;

    /// `chunk`, `off`, or milliseconds between syncs (1..=60000).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "chunk" => Ok(SyncPolicy::EveryChunk),
            "off" => Ok(SyncPolicy::Off),
            ms => match ms.parse::<u64>() {
                Ok(ms @ 1..=60_000) => Ok(SyncPolicy::Interval(Duration::from_millis(ms))),
                _ => Err(format!("{ms:?}: expected `chunk`, `off` or milliseconds 1..=60000")),
            },
        }
    }
}

/// How the syncs went: count and durations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SyncStats {
    /// fdatasyncs done while recording.
    pub count: u64,
    /// Their total duration.
    pub total: Duration,
    /// The longest one.
    pub max: Duration,
}

impl SyncStats {
    /// Records one sync of duration `d`.
    pub fn add(&mut self, d: Duration) {
        self.count += 1;
        self.total += d;
        self.max = self.max.max(d);
    }

    /// The mean duration (zero if none).
    pub fn mean(&self) -> Duration {
        self.total.checked_div(self.count.max(1) as u32).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_parse_and_decide() {
        assert_eq!("chunk".parse(), Ok(SyncPolicy::EveryChunk));
        assert_eq!("off".parse(), Ok(SyncPolicy::Off));
        assert_eq!("250".parse(), Ok(SyncPolicy::Interval(Duration::from_millis(250))));
        for bad in ["0", "60001", "-1", "1s", ""] {
            assert!(bad.parse::<SyncPolicy>().is_err(), "{bad:?}");
        }
        let ms = Duration::from_millis;
        assert!(SyncPolicy::EveryChunk.due(ms(0)));
        assert!(!SyncPolicy::Interval(ms(250)).due(ms(249)));
        assert!(SyncPolicy::Interval(ms(250)).due(ms(250)));
        assert!(!SyncPolicy::Off.due(ms(1_000_000)));
        assert_eq!(SyncPolicy::Interval(ms(250)).extra_window(), Some(ms(250)));
        assert_eq!(SyncPolicy::Off.extra_window(), None);
        for p in [SyncPolicy::EveryChunk, SyncPolicy::Off, SyncPolicy::Interval(ms(40))] {
            assert_eq!(p.to_string().parse(), Ok(p));
        }
    }

    #[test]
    fn stats_keep_count_mean_and_max() {
        let mut s = SyncStats::default();
        assert_eq!(s.mean(), Duration::ZERO);
        s.add(Duration::from_millis(2));
        s.add(Duration::from_millis(6));
        assert_eq!((s.count, s.mean(), s.max), (2, Duration::from_millis(4), Duration::from_millis(6)));
    }
}
