//! Inter-processor interrupts per CPU from `/proc/interrupts`: function-call (`CAL`, e.g. another
//! CPU's TLB flush or membarrier) and reschedule (`RES`, a wake-up sent to another CPU). Each is a
//! VM exit on a guest, so a CPU that takes more of them wakes up later.

use serde::Serialize;

/// Counts per CPU, by kind.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Ipis {
    /// `CAL` per CPU.
    pub cal: Vec<u64>,
    /// `RES` per CPU.
    pub res: Vec<u64>,
    /// `TLB` per CPU.
    pub tlb: Vec<u64>,
}

impl Ipis {
    /// The counts in `text` (the format of `/proc/interrupts`); a kind the kernel does not list
    /// has no entries.
    pub fn parse(text: &str) -> Ipis {
        let cpus = text.lines().next().map_or(0, |l| l.split_whitespace().filter(|w| w.starts_with("CPU")).count());
        let row = |kind: &str| -> Vec<u64> {
            text.lines()
                .find(|l| l.trim_start().starts_with(&format!("{kind}:")))
                .map(|l| l.split_whitespace().skip(1).take(cpus).filter_map(|w| w.parse().ok()).collect())
                .unwrap_or_default()
        };
        Ipis { cal: row("CAL"), res: row("RES"), tlb: row("TLB") }
    }

    /// The counts now (empty without `/proc/interrupts`).
    pub fn now() -> Ipis {
        Ipis::parse(&std::fs::read_to_string("/proc/interrupts").unwrap_or_default())
    }

    /// What happened since `earlier`.
    pub fn since(&self, earlier: &Ipis) -> Ipis {
        let d = |a: &[u64], b: &[u64]| a.iter().zip(b).map(|(x, y)| x.saturating_sub(*y)).collect();
        Ipis { cal: d(&self.cal, &earlier.cal), res: d(&self.res, &earlier.res), tlb: d(&self.tlb, &earlier.tlb) }
    }

    /// One line: `CAL 12/3 RES 40/2 TLB 0/0` (per CPU).
    pub fn one_line(&self) -> String {
        let j = |v: &[u64]| v.iter().map(u64::to_string).collect::<Vec<_>>().join("/");
        format!("CAL {} RES {} TLB {}", j(&self.cal), j(&self.res), j(&self.tlb))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "           CPU0       CPU1       \n\
                          LOC:   36978065   41226811   Local timer interrupts\n\
                          RES:    2302525    2105040   Rescheduling interrupts\n\
                          CAL:    4999519    5012351   Function call interrupts\n\
                          TLB:     452971     453520   TLB shootdowns\n";

    #[test]
    fn per_cpu_counts_and_their_difference() {
        let a = Ipis::parse(SAMPLE);
        assert_eq!(a.cal, vec![4999519, 5012351]);
        assert_eq!(a.res, vec![2302525, 2105040]);
        assert_eq!(a.tlb, vec![452971, 453520]);
        let b = Ipis::parse(&SAMPLE.replace("4999519", "4999600"));
        assert_eq!(b.since(&a).cal, vec![81, 0]);
        assert_eq!(b.since(&a).one_line(), "CAL 81/0 RES 0/0 TLB 0/0");
    }
}
