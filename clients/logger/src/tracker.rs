//! Sequence bookkeeping of the state stream: gaps, exod restarts, silences.
//!
//! exod numbers its samples +1 per sample from 1. For each received sample the tracker
//! decides:
//!
//! * `next == last + 1` — contiguous;
//! * `next > last + 1` — a [`GapKind::Gap`] of `next − last − 1` lost samples;
//! * `next <= last` — the sequence went back: exod restarted, a new session
//!   ([`GapKind::Restart`], never counted as a gap; the new session's samples before `next`,
//!   `next − 1`, are counted as lost);
//! * the first sample ever — no record (the logger may simply have started later).
//!
//! [`SequenceTracker::check_silence`] reports one [`GapKind::Discontinuity`] when no sample
//! arrived for longer than a timeout (exod stopped, hung or restarting); the next sample
//! re-attaches and is judged by the rules above.

use std::time::{Duration, Instant};

use exo_client_common::json::{GapJson, GapKind};

/// Counters over a whole recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Samples received.
    pub samples: u64,
    /// Gap records (sequence jumps forward).
    pub gaps: u64,
    /// Samples known lost (gaps plus missed starts of restarted sessions).
    pub lost: u64,
    /// exod restarts seen (sequence went back).
    pub restarts: u64,
    /// Silences longer than the discontinuity timeout.
    pub discontinuities: u64,
}

/// See the module documentation.
#[derive(Debug, Clone, Default)]
pub struct SequenceTracker {
    last: Option<u64>,
    last_rx: Option<Instant>,
    silent: bool,
    stats: Stats,
}

impl SequenceTracker {
    /// A tracker that has seen nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// The counters so far.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// The last sequence received.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last
    }

    /// Records a sample with `sequence` received at `now`; returns the gap or restart record
    /// to write *before* the sample, if any.
    pub fn observe(&mut self, sequence: u64, now: Instant) -> Option<GapJson> {
        self.stats.samples += 1;
        self.last_rx = Some(now);
        self.silent = false;
        let record = match self.last {
            None => None,
            Some(last) if sequence == last.wrapping_add(1) => None,
            Some(last) if sequence > last => {
                let lost = sequence - last - 1;
                self.stats.gaps += 1;
                self.stats.lost += lost;
                Some(GapJson {
                    kind: GapKind::Gap,
                    after_sequence: last,
                    lost,
                    next_sequence: Some(sequence),
                    silent_ms: None,
                })
            }
            Some(last) => {
                let lost = sequence.saturating_sub(1);
                self.stats.restarts += 1;
                self.stats.lost += lost;
                Some(GapJson {
                    kind: GapKind::Restart,
                    after_sequence: last,
                    lost,
                    next_sequence: Some(sequence),
                    silent_ms: None,
                })
            }
        };
        self.last = Some(sequence);
        record
    }

    /// If samples have been flowing and none arrived for more than `timeout` before `now`,
    /// returns one discontinuity record (once per silence).
    pub fn check_silence(&mut self, now: Instant, timeout: Duration) -> Option<GapJson> {
        let last_rx = self.last_rx?;
        let silent_for = now.saturating_duration_since(last_rx);
        if self.silent || silent_for <= timeout {
            return None;
        }
        self.silent = true;
        self.stats.discontinuities += 1;
        Some(GapJson {
            kind: GapKind::Discontinuity,
            after_sequence: self.last.unwrap_or(0),
            lost: 0,
            next_sequence: None,
            silent_ms: Some(u64::try_from(silent_for.as_millis()).unwrap_or(u64::MAX)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contiguous_samples_produce_no_records() {
        let mut t = SequenceTracker::new();
        let now = Instant::now();
        for seq in 500..600 {
            assert_eq!(t.observe(seq, now), None);
        }
        assert_eq!(t.stats(), Stats { samples: 100, ..Stats::default() });
    }

    #[test]
    fn a_forward_jump_is_a_gap_with_the_lost_count() {
        let mut t = SequenceTracker::new();
        let now = Instant::now();
        t.observe(10, now);
        let g = t.observe(14, now).expect("gap");
        assert_eq!(g.kind, GapKind::Gap);
        assert_eq!((g.after_sequence, g.lost, g.next_sequence), (10, 3, Some(14)));
        assert_eq!(t.stats().lost, 3);
        assert_eq!(t.stats().gaps, 1);
    }

    #[test]
    fn a_backward_sequence_is_a_restart_not_a_gap() {
        let mut t = SequenceTracker::new();
        let now = Instant::now();
        t.observe(100_000, now);
        let r = t.observe(1, now).expect("restart");
        assert_eq!(r.kind, GapKind::Restart);
        assert_eq!((r.after_sequence, r.lost), (100_000, 0));
        // A restarted session first seen at 5: samples 1..=4 of it were missed.
        let r = t.observe(5, now).map(|g| g.kind);
        assert_eq!(r, Some(GapKind::Gap));
        let r = t.observe(3, now).expect("restart");
        assert_eq!(r.lost, 2);
        let s = t.stats();
        assert_eq!((s.restarts, s.gaps, s.lost), (2, 1, 3 + 2));
    }

    #[test]
    fn silence_is_reported_once_and_cleared_by_the_next_sample() {
        let mut t = SequenceTracker::new();
        let t0 = Instant::now();
        assert_eq!(t.check_silence(t0 + Duration::from_secs(5), Duration::from_secs(1)), None, "nothing seen yet");
        t.observe(7, t0);
        assert_eq!(t.check_silence(t0 + Duration::from_millis(900), Duration::from_secs(1)), None);
        let d = t.check_silence(t0 + Duration::from_millis(1500), Duration::from_secs(1)).expect("discontinuity");
        assert_eq!(d.kind, GapKind::Discontinuity);
        assert_eq!((d.after_sequence, d.lost, d.silent_ms), (7, 0, Some(1500)));
        assert_eq!(t.check_silence(t0 + Duration::from_secs(3), Duration::from_secs(1)), None, "once");
        assert_eq!(t.observe(8, t0 + Duration::from_secs(4)), None, "contiguous after a pause");
        assert!(t.check_silence(t0 + Duration::from_secs(6), Duration::from_secs(1)).is_some(), "next silence");
        assert_eq!(t.stats().discontinuities, 2);
    }
}
