//! A fixed-size, allocation-free latency histogram: log-linear buckets (8 per power of two,
//! ≤ 12.5 % relative width) from 1 ns to ~69 s, exact maximum. Recording is a few integer
//! operations, so the control loop can account every cycle.

const SUB: usize = 8;
const OCTAVES: usize = 36;
const BUCKETS: usize = SUB * OCTAVES;

/// Percentiles of a distribution, ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Summary {
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Maximum (exact).
    pub max: u64,
}

/// The histogram.
#[derive(Clone, Debug)]
pub struct Histogram {
    counts: [u32; BUCKETS],
    total: u64,
    max: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self { counts: [0; BUCKETS], total: 0, max: 0 }
    }
}

fn bucket(v: u64) -> usize {
    if v < SUB as u64 {
        return v as usize;
    }
    let octave = 63 - v.leading_zeros() as usize; // v in [2^octave, 2^(octave+1))
    let sub = ((v >> (octave - 3)) & (SUB as u64 - 1)) as usize;
    ((octave - 2) * SUB + sub).min(BUCKETS - 1)
}

fn bucket_upper(b: usize) -> u64 {
    if b < SUB {
        return b as u64;
    }
    let octave = b / SUB + 2;
    let sub = (b % SUB) as u64;
    ((SUB as u64 + sub + 1) << (octave - 3)) - 1
}

impl Histogram {
    /// Count one value, ns.
    #[inline]
    pub fn record(&mut self, v: u64) {
        let b = bucket(v);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.total += 1;
        self.max = self.max.max(v);
    }

    /// Number of values recorded.
    pub fn count(&self) -> u64 {
        self.total
    }

    /// The value below which a fraction `q` of the recorded values lie (bucket upper bound,
    /// never above the exact maximum).
    pub fn quantile(&self, q: f64) -> u64 {
        if self.total == 0 {
            return 0;
        }
        let rank = ((q * self.total as f64).ceil() as u64).clamp(1, self.total);
        let mut seen = 0u64;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c as u64;
            if seen >= rank {
                return bucket_upper(b).min(self.max);
            }
        }
        self.max
    }

    /// p50, p99, p99.9 and max.
    pub fn summary(&self) -> Summary {
        Summary { p50: self.quantile(0.5), p99: self.quantile(0.99), p999: self.quantile(0.999), max: self.max }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Percentiles of a known uniform distribution come out within the bucket width (12.5 %),
    /// and the maximum is exact.
    #[test]
    fn percentiles_of_uniform() {
        let mut h = Histogram::default();
        for v in 1..=100_000u64 {
            h.record(v);
        }
        let s = h.summary();
        for (got, want) in [(s.p50, 50_000.0), (s.p99, 99_000.0), (s.p999, 99_900.0)] {
            assert!((got as f64 - want).abs() / want < 0.125, "{got} vs {want}");
        }
        assert_eq!(s.max, 100_000);
        assert_eq!(h.count(), 100_000);
    }

    /// Every value lands in a bucket whose upper bound is at or above it.
    #[test]
    fn buckets_cover_values() {
        for v in (0..5000u64).chain([1 << 20, (1 << 33) + 7, u64::MAX / 2]) {
            let b = bucket(v);
            assert!(bucket_upper(b) >= v || b == BUCKETS - 1, "{v}");
            if b > 0 && b < BUCKETS - 1 {
                assert!(bucket_upper(b - 1) < v, "{v}");
            }
        }
        assert_eq!(Histogram::default().summary(), Summary::default());
    }
}
