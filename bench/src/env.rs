//! The environment a figure was measured in: recorded next to every figure, because on a
//! shared VM the same code gives different absolute times from one hour to the next.

use serde::Serialize;
use std::path::Path;

/// What the machine looked like when a harness ran.
#[derive(Clone, Debug, Serialize)]
pub struct Environment {
    /// When (UTC, RFC 3339).
    pub timestamp_utc: String,
    /// `uname -r`.
    pub kernel: String,
    /// `uname -v` (shows PREEMPT_DYNAMIC / PREEMPT_RT).
    pub kernel_version: String,
    /// A PREEMPT_RT kernel (`/sys/kernel/realtime` = 1 or `PREEMPT_RT` in the version).
    pub preempt_rt: bool,
    /// Running under a hypervisor (the `hypervisor` CPU flag).
    pub virtualized: bool,
    /// CPU model name.
    pub cpu_model: String,
    /// Online CPUs.
    pub cpus: usize,
    /// 1, 5 and 15 minute load averages at the start of the harness.
    pub loadavg_start: [f64; 3],
    /// The same at the end (filled by [`Environment::finish`]).
    pub loadavg_end: Option<[f64; 3]>,
    /// Running as root (SCHED_FIFO and mlockall possible).
    pub root: bool,
    /// The stress-ng command line that ran during the measurement, if any.
    pub stress_ng: Option<String>,
    /// The cpufreq governor of CPU 0, if the kernel exposes one.
    pub cpufreq_governor: Option<String>,
    /// Share of CPU time the hypervisor stole while the harness ran (`steal` of
    /// `/proc/stat`), %; filled by [`Environment::finish`].
    pub steal_percent: Option<f64>,
    /// Share of CPU time that was busy (not idle/iowait/steal) while the harness ran, %.
    pub busy_percent: Option<f64>,
    #[serde(skip)]
    cpu_times_start: Option<CpuTimes>,
}

/// The aggregate `cpu` line of `/proc/stat`, in ticks.
#[derive(Clone, Copy, Debug, Default)]
struct CpuTimes {
    total: u64,
    idle: u64,
    steal: u64,
}

fn cpu_times() -> Option<CpuTimes> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<u64> = line.split_whitespace().skip(1).filter_map(|x| x.parse().ok()).collect();
    // user nice system idle iowait irq softirq steal guest guest_nice (guest is in user).
    let get = |i: usize| v.get(i).copied().unwrap_or(0);
    let total = (0..8).map(get).sum();
    Some(CpuTimes { total, idle: get(3) + get(4), steal: get(7) })
}

fn read_trim(path: &str) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|s| s.trim().to_owned())
}

/// The load averages from `/proc/loadavg`.
pub fn loadavg() -> [f64; 3] {
    let text = read_trim("/proc/loadavg").unwrap_or_default();
    let mut it = text.split_whitespace().map(|v| v.parse().unwrap_or(f64::NAN));
    [it.next().unwrap_or(f64::NAN), it.next().unwrap_or(f64::NAN), it.next().unwrap_or(f64::NAN)]
}

/// Online CPUs (at least 1).
pub fn cpus() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// `YYYY-MM-DDTHH:MM:SSZ` for a Unix time in seconds (proleptic Gregorian, UTC).
pub fn rfc3339(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let rem = unix_s % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// Now, RFC 3339 UTC.
pub fn now_utc() -> String {
    let s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    rfc3339(s)
}

impl Environment {
    /// Capture the environment now; `stress_ng` is the command line of the load that will run
    /// during the measurement, if any.
    pub fn capture(stress_ng: Option<String>) -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |name: &str| {
            cpuinfo
                .lines()
                .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        };
        let kernel_version = read_trim("/proc/sys/kernel/version").unwrap_or_default();
        let realtime_flag = read_trim("/sys/kernel/realtime").is_some_and(|v| v == "1");
        Environment {
            timestamp_utc: now_utc(),
            kernel: read_trim("/proc/sys/kernel/osrelease").unwrap_or_default(),
            preempt_rt: realtime_flag || kernel_version.contains("PREEMPT_RT"),
            kernel_version,
            virtualized: field("flags").is_some_and(|f| f.split_whitespace().any(|x| x == "hypervisor")),
            cpu_model: field("model name").unwrap_or_else(|| "unknown".into()),
            cpus: cpus(),
            loadavg_start: loadavg(),
            loadavg_end: None,
            root: nix::unistd::geteuid().is_root(),
            stress_ng,
            cpufreq_governor: Path::new("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor")
                .exists()
                .then(|| read_trim("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor"))
                .flatten(),
            steal_percent: None,
            busy_percent: None,
            cpu_times_start: cpu_times(),
        }
    }

    /// Record the load average at the end of the measurement.
    pub fn finish(&mut self) {
        self.loadavg_end = Some(loadavg());
        if let (Some(a), Some(b)) = (self.cpu_times_start, cpu_times()) {
            let dt = b.total.saturating_sub(a.total);
            if dt > 0 {
                let pct = |x: u64| (1000.0 * x as f64 / dt as f64).round() / 10.0;
                let steal = b.steal.saturating_sub(a.steal);
                let idle = b.idle.saturating_sub(a.idle);
                self.steal_percent = Some(pct(steal));
                self.busy_percent = Some(pct(dt.saturating_sub(idle + steal)));
            }
        }
    }

    /// One line for people: kernel, RT or not, CPU, load.
    pub fn one_line(&self) -> String {
        format!(
            "kernel {} ({}{}), {} x {}, load {:.2} {:.2} {:.2}{}",
            self.kernel,
            if self.preempt_rt { "PREEMPT_RT" } else { "not RT" },
            if self.virtualized { ", VM" } else { "" },
            self.cpus,
            self.cpu_model,
            self.loadavg_start[0],
            self.loadavg_start[1],
            self.loadavg_start[2],
            match &self.stress_ng {
                Some(s) => format!(", under `{s}`"),
                None => ", no stress-ng".into(),
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_known_dates() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(1_765_552_204), "2025-12-12T15:10:04Z");
    }
}
