//! cyclictest's histogram output (`-h N -q`), and its percentiles expressed the way exod
//! reports its own, so that the two can be divided.
//!
//! cyclictest counts latencies in 1 µs buckets (a latency of 12.7 µs lands in bucket 12) and
//! prints one line per bucket, `"%06d\t%06lu"` (bucket, count per thread), then summary lines
//! starting with `#` (`# Total:`, `# Min Latencies:`, `# Max Latencies:`, `# Histogram
//! Overflows:`). exod's loop histogram (`exo_daemon::rt::histogram`) has log-linear buckets of
//! ≤ 12.5 % width and reports a bucket's upper bound. Dividing exod's upper bounds by
//! cyclictest's truncated microseconds would bias the ratio upwards by up to 12.5 %, so
//! [`CyclictestHistogram::exod_quantised`] replays cyclictest's counts (at each bucket's
//! centre) into exod's histogram type and reads the percentiles from there: both sides of the
//! ratio then have the same resolution.
//!
//! The harness runs cyclictest with `-v` (every cycle's latency) rather than `-h`, because
//! cyclictest and exod count a stall differently ([`skip_equivalent`]).

use crate::stats::Percentiles;
use exo_daemon::rt::histogram::Histogram;
use serde::Serialize;

/// One thread's histogram as cyclictest printed it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CyclictestHistogram {
    /// `counts[us]` = cycles with a latency in [us, us + 1) µs.
    pub counts: Vec<u64>,
    /// Cycles above the histogram range (`# Histogram Overflows`).
    pub overflows: u64,
    /// `# Max Latencies`, µs.
    pub max_us: Option<u64>,
    /// `# Min Latencies`, µs.
    pub min_us: Option<u64>,
    /// `# Avg Latencies`, µs.
    pub avg_us: Option<u64>,
    /// `# Total` (cycles counted by cyclictest), if printed.
    pub total: Option<u64>,
}

fn summary_value(line: &str, key: &str) -> Option<u64> {
    let rest = line.strip_prefix('#')?.trim_start().strip_prefix(key)?;
    rest.split_whitespace().next()?.parse().ok()
}

impl CyclictestHistogram {
    /// Parse the output of `cyclictest -h N -q` (one thread: the first count column is used).
    pub fn parse(text: &str) -> Option<Self> {
        let mut h = CyclictestHistogram::default();
        let mut any = false;
        for line in text.lines() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            if line.starts_with('#') {
                h.total = h.total.or(summary_value(line, "Total:"));
                h.min_us = h.min_us.or(summary_value(line, "Min Latencies:"));
                h.avg_us = h.avg_us.or(summary_value(line, "Avg Latencies:"));
                h.max_us = h.max_us.or(summary_value(line, "Max Latencies:"));
                if let Some(o) = summary_value(line, "Histogram Overflows:") {
                    h.overflows = o;
                }
                continue;
            }
            let mut cols = line.split_whitespace();
            let (Some(bucket), Some(count)) = (cols.next(), cols.next()) else { continue };
            let (Ok(bucket), Ok(count)) = (bucket.parse::<usize>(), count.parse::<u64>()) else { continue };
            if bucket >= h.counts.len() {
                h.counts.resize(bucket + 1, 0);
            }
            h.counts[bucket] += count;
            any = true;
        }
        any.then_some(h)
    }

    /// Cycles in the histogram, overflows included.
    pub fn cycles(&self) -> u64 {
        self.counts.iter().sum::<u64>() + self.overflows
    }

    /// The latency (µs, bucket lower edge) below which a fraction `q` of the cycles lie;
    /// overflowed cycles count as the maximum.
    pub fn quantile_us(&self, q: f64) -> u64 {
        let total = self.cycles();
        if total == 0 {
            return 0;
        }
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (us, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return us as u64;
            }
        }
        self.max_us.unwrap_or(self.counts.len() as u64)
    }

    /// Percentiles in ns as cyclictest resolves them (bucket lower edge × 1000; max exact
    /// to the µs).
    pub fn raw_ns(&self) -> Percentiles {
        Percentiles {
            p50: self.quantile_us(0.5) * 1000,
            p99: self.quantile_us(0.99) * 1000,
            p999: self.quantile_us(0.999) * 1000,
            max: self.max_us.unwrap_or_else(|| self.quantile_us(1.0)) * 1000,
        }
    }

    /// Percentiles in ns at exod's resolution: every cycle replayed at its bucket's centre
    /// (us·1000 + 500 ns) into exod's own histogram; overflows at the maximum. The maximum is
    /// cyclictest's (exact to the µs, like exod's is exact to the ns).
    pub fn exod_quantised(&self) -> Percentiles {
        let mut h = Histogram::default();
        for (us, &c) in self.counts.iter().enumerate() {
            for _ in 0..c {
                h.record(us as u64 * 1000 + 500);
            }
        }
        let max_ns = self.max_us.map(|m| m * 1000 + 500);
        for _ in 0..self.overflows {
            h.record(max_ns.unwrap_or(u64::MAX / 2));
        }
        let s = h.summary();
        Percentiles { p50: s.p50, p99: s.p99, p999: s.p999, max: self.max_us.map_or(s.max, |m| m * 1000) }
    }
}

/// Per-cycle latencies of `cyclictest -v` (thread 0), µs, in cycle order.
///
/// `-v` prints one `"%8d:%8lu:%8ld"` line (thread, cycle, latency µs) per cycle.
pub fn parse_verbose(text: &str) -> Vec<u64> {
    let mut out = Vec::new();
    for line in text.lines() {
        let mut f = line.split(':').map(str::trim);
        let (Some(t), Some(c), Some(l), None) = (f.next(), f.next(), f.next(), f.next()) else { continue };
        let (Ok(t), Ok(_), Ok(l)) = (t.parse::<u32>(), c.parse::<u64>(), l.parse::<i64>()) else { continue };
        if t == 0 {
            out.push(l.max(0) as u64);
        }
    }
    out
}

/// The cycles exod would have had: cyclictest keeps its deadlines on the original grid, so
/// after a stall of k periods its next k cycles wake at once, each "late" by a little less
/// (a burst of large samples for one event); exod instead moves its next deadline to the first
/// period boundary after the late cycle (one sample per event). Keeps cycle k only if its
/// deadline k·period lies after the wake-up of the last kept cycle.
pub fn skip_equivalent(latencies_us: &[u64], period_us: u64) -> Vec<u64> {
    let mut kept = Vec::with_capacity(latencies_us.len());
    let mut busy_until: Option<u64> = None;
    for (k, &l) in latencies_us.iter().enumerate() {
        let deadline = k as u64 * period_us;
        if busy_until.is_none_or(|b| deadline > b) {
            kept.push(l);
            busy_until = Some(deadline + l);
        }
    }
    kept
}

/// Percentiles of latencies given in whole µs (as cyclictest measures them), read at exod's
/// resolution like [`CyclictestHistogram::exod_quantised`]; max exact to the µs.
pub fn exod_quantised_us(latencies_us: &[u64]) -> Percentiles {
    let mut h = Histogram::default();
    let mut max = 0;
    for &us in latencies_us {
        h.record(us * 1000 + 500);
        max = max.max(us);
    }
    let s = h.summary();
    Percentiles { p50: s.p50, p99: s.p99, p999: s.p999, max: max * 1000 }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "# /dev/cpu_dma_latency set to 0us\n\
# Histogram\n\
000000 000000\n\
000001 000000\n\
000002 000900\n\
000003 000090\n\
000004 000009\n\
000005 000000\n\
# Total: 000001000\n\
# Min Latencies: 00002\n\
# Avg Latencies: 00002\n\
# Max Latencies: 00042\n\
# Histogram Overflows: 00001\n\
# Histogram Overflow at cycle number:\n\
# Thread 0: 00733\n";

    #[test]
    fn parses_buckets_and_summary() {
        let h = CyclictestHistogram::parse(SAMPLE).unwrap();
        assert_eq!(h.cycles(), 1000);
        assert_eq!(h.overflows, 1);
        assert_eq!(h.max_us, Some(42));
        assert_eq!(h.total, Some(1000));
        assert_eq!(h.quantile_us(0.5), 2);
        assert_eq!(h.quantile_us(0.99), 3);
        assert_eq!(h.quantile_us(0.999), 4);
        let raw = h.raw_ns();
        assert_eq!((raw.p50, raw.max), (2000, 42_000));
        let q = h.exod_quantised();
        // 2.5 µs lands in exod's [2432, 2559] ns bucket (upper bound reported).
        assert!(q.p50 >= 2500 && q.p50 < 2500 * 9 / 8, "{q:?}");
        assert_eq!(q.max, 42_000);
    }

    #[test]
    fn verbose_lines_and_skipping() {
        let text = "Thread 0 Interval: 1000\n       0:       0:      36\n       0:       1:    5000\n       0:       2:    4002\n       0:       3:    3001\n       0:       4:      20\n       0:       5:      21\nT: 0 (1) P:80 I:1000 C: 6 Min: 20 Act: 21 Avg: 30 Max: 5000\n";
        let l = parse_verbose(text);
        assert_eq!(l, vec![36, 5000, 4002, 3001, 20, 21]);
        // Cycle 1 woke at 6000 µs: cycles 2..=5 had deadlines 2000..5000 (before it) and would
        // not exist in exod; cycle 6 would be next. Here the trace ends first.
        assert_eq!(skip_equivalent(&l, 1000), vec![36, 5000]);
        let q = exod_quantised_us(&[10, 10, 10, 40]);
        assert_eq!(q.max, 40_000);
        assert!(q.p50 >= 10_500 && q.p50 < 12_000, "{q:?}");
    }

    #[test]
    fn no_histogram_is_none() {
        assert_eq!(CyclictestHistogram::parse("# nothing\n"), None);
    }
}
