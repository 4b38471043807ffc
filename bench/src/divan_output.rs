//! divan's text table, read back: `path/to/bench` → fastest, slowest, median, mean (ns),
//! samples, iterations. divan 0.1 prints a tree:
//!
//! ```text
//! control_step   fastest       │ slowest       │ median        │ mean          │ samples │ iters
//! ├─ cycle                     │               │               │               │         │
//! │  ╰─ sim_rig                │               │               │               │         │
//! │     ├─ 1     466.8 ns      │ 21.25 µs      │ 2.497 µs      │ 2.8 µs        │ 100     │ 100
//! ╰─ step                      │               │               │               │         │
//!    ╰─ sosmcc   867.8 ns      │ 34.83 µs      │ 1.673 µs      │ 2.019 µs      │ 100     │ 200
//! ```
//!
//! A row's depth is the column of its name / 3; group rows carry no figures.

use serde::Serialize;
use std::collections::BTreeMap;

/// One benchmark's figures, ns.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DivanRow {
    /// Fastest sample.
    pub fastest_ns: f64,
    /// Slowest sample.
    pub slowest_ns: f64,
    /// Median sample.
    pub median_ns: f64,
    /// Mean.
    pub mean_ns: f64,
    /// Samples taken.
    pub samples: u64,
    /// Iterations in total.
    pub iters: u64,
}

/// `"2.497 µs"` → 2497.0.
pub fn parse_time_ns(s: &str) -> Option<f64> {
    let mut it = s.split_whitespace();
    let v: f64 = it.next()?.parse().ok()?;
    let scale = match it.next()? {
        "ps" => 1e-3,
        "ns" => 1.0,
        "µs" | "us" | "μs" => 1e3,
        "ms" => 1e6,
        "s" => 1e9,
        _ => return None,
    };
    Some(v * scale)
}

/// Every benchmark row of divan's output, by `/`-joined path below the top level (e.g.
/// `"step/sosmcc"`, `"cycle/sim_rig/1"`).
pub fn parse(text: &str) -> BTreeMap<String, DivanRow> {
    let mut rows = BTreeMap::new();
    let mut path: Vec<String> = Vec::new();
    for line in text.lines() {
        let chars: Vec<char> = line.chars().collect();
        let Some(start) = chars.iter().position(|c| c.is_alphanumeric() || *c == '_') else { continue };
        if start == 0 {
            // The header line (the bench file's name).
            path.clear();
            continue;
        }
        let depth = start / 3;
        let rest: String = chars[start..].iter().collect();
        let cells: Vec<&str> = rest.split('│').map(str::trim).collect();
        let first = cells.first().copied().unwrap_or("");
        let mut words = first.split_whitespace();
        let Some(name) = words.next() else { continue };
        path.truncate(depth.saturating_sub(1));
        path.push(name.to_owned());
        let fastest = words.collect::<Vec<_>>().join(" ");
        if cells.len() < 6 {
            continue;
        }
        let (Some(fastest_ns), Some(slowest_ns), Some(median_ns), Some(mean_ns)) =
            (parse_time_ns(&fastest), parse_time_ns(cells[1]), parse_time_ns(cells[2]), parse_time_ns(cells[3]))
        else {
            continue;
        };
        let samples = cells[4].parse().unwrap_or(0);
        let iters = cells[5].parse().unwrap_or(0);
        rows.insert(path.join("/"), DivanRow { fastest_ns, slowest_ns, median_ns, mean_ns, samples, iters });
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    const OUT: &str = "Timer precision: 17 ns
control_step   fastest       │ slowest       │ median        │ mean          │ samples │ iters
├─ cycle                     │               │               │               │         │
│  ╰─ sim_rig                │               │               │               │         │
│     ├─ 1     466.8 ns      │ 21.25 µs      │ 2.497 µs      │ 2.8 µs        │ 100     │ 100
│     ╰─ 6     2.453 µs      │ 49.85 µs      │ 14.18 µs      │ 14.5 µs       │ 100     │ 100
╰─ step                      │               │               │               │         │
   ├─ pd       18.56 ns      │ 20.46 ns      │ 18.71 ns      │ 18.8 ns       │ 100     │ 12800
   ╰─ sosmcc   867.8 ns      │ 34.83 µs      │ 1.673 µs      │ 2.019 µs      │ 100     │ 200
";

    #[test]
    fn parses_the_tree() {
        let rows = parse(OUT);
        assert_eq!(rows.len(), 4, "{rows:?}");
        let s = rows["step/sosmcc"];
        assert!((s.median_ns - 1673.0).abs() < 1e-6 && (s.fastest_ns - 867.8).abs() < 1e-9);
        assert_eq!((s.samples, s.iters), (100, 200));
        assert!((rows["cycle/sim_rig/6"].median_ns - 14180.0).abs() < 1e-6);
        assert!((rows["step/pd"].median_ns - 18.71).abs() < 1e-9);
        assert!(rows.contains_key("cycle/sim_rig/1"));
    }
}
