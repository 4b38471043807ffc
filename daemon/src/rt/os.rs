//! The operating-system calls of the real-time path and its set-up, each with the reason it is
//! needed. Set-up calls may fail with a message; the per-cycle calls (`sleep_until`, `now`,
//! `thread_minor_faults`) are single syscalls with no allocation.

use nix::sys::resource::{getrlimit, getrusage, Resource, UsageWho};
use nix::sys::time::TimeSpec;
use nix::time::{clock_gettime, clock_nanosleep, ClockId, ClockNanosleepFlags};

/// Monotonic time, ns.
#[inline]
pub fn now_ns() -> u64 {
    match clock_gettime(ClockId::CLOCK_MONOTONIC) {
        Ok(t) => t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64,
        Err(_) => 0,
    }
}

/// Sleep until the absolute monotonic time `deadline_ns` (immune to drift: the period is set by
/// the deadlines, not by how long each cycle took). Retries on EINTR.
#[inline]
pub fn sleep_until(deadline_ns: u64) {
    let ts = TimeSpec::new((deadline_ns / 1_000_000_000) as _, (deadline_ns % 1_000_000_000) as _);
    while let Err(nix::errno::Errno::EINTR) =
        clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts)
    {}
}

/// Minor page faults taken by the calling thread so far (getrusage RUSAGE_THREAD): after
/// mlockall and pre-faulting, the control thread must take none.
#[inline]
pub fn thread_minor_faults() -> u64 {
    getrusage(UsageWho::RUSAGE_THREAD).map_or(0, |u| u.minor_page_faults() as u64)
}

/// What real-time operation needs and the process lacks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissingPrivileges {
    /// One line per missing privilege.
    pub missing: Vec<String>,
}

impl std::fmt::Display for MissingPrivileges {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "exod needs real-time privileges it does not have:")?;
        for m in &self.missing {
            writeln!(f, "  - {m}")?;
        }
        write!(
            f,
            "Run it as root, under systemd/exod.service (LimitRTPRIO=, LimitMEMLOCK=infinity), with \
             `prlimit --rtprio=N --memlock=unlimited`, or pass --no-rt for development (no real-time guarantees)."
        )
    }
}

/// Whether capability `bit` is in the effective set (/proc/self/status, CapEff).
fn has_capability(bit: u32) -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("CapEff:")).and_then(|h| u64::from_str_radix(h.trim(), 16).ok())
        })
        .is_some_and(|caps| caps & (1 << bit) != 0)
}

const CAP_IPC_LOCK: u32 = 14;
const CAP_SYS_NICE: u32 = 23;

/// Check that SCHED_FIFO at `priority` and mlockall of `lock_bytes` are allowed: either
/// RLIMIT_RTPRIO ≥ priority or CAP_SYS_NICE, and RLIMIT_MEMLOCK ≥ lock_bytes (or unlimited)
/// or CAP_IPC_LOCK.
pub fn check_rt_privileges(priority: u8, lock_bytes: u64) -> Result<(), MissingPrivileges> {
    let mut missing = Vec::new();
    let rtprio = getrlimit(Resource::RLIMIT_RTPRIO).map(|(soft, _)| soft).unwrap_or(0);
    if rtprio < priority as u64 && !has_capability(CAP_SYS_NICE) {
        missing.push(format!(
            "SCHED_FIFO priority {priority}: RLIMIT_RTPRIO is {rtprio} (need >= {priority}) and CAP_SYS_NICE is not held"
        ));
    }
    let memlock = getrlimit(Resource::RLIMIT_MEMLOCK).map(|(soft, _)| soft).unwrap_or(0);
    if memlock != nix::libc::RLIM_INFINITY && memlock < lock_bytes && !has_capability(CAP_IPC_LOCK) {
        missing.push(format!(
            "mlockall: RLIMIT_MEMLOCK is {} KiB (need unlimited or >= {} KiB) and CAP_IPC_LOCK is not held",
            memlock / 1024,
            lock_bytes / 1024
        ));
    }
    if missing.is_empty() {
        Ok(())
    } else {
        Err(MissingPrivileges { missing })
    }
}

/// Lock all current and future pages in RAM: a page fault on the control thread would cost
/// milliseconds.
pub fn lock_memory() -> Result<(), String> {
    use nix::sys::mman::{mlockall, MlockAllFlags};
    mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE).map_err(|e| format!("mlockall failed: {e}"))
}

/// Make the calling thread SCHED_FIFO at `priority`.
pub fn set_fifo(priority: u8) -> Result<(), String> {
    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ScheduleParams, ThreadPriority,
        ThreadSchedulePolicy,
    };
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::from_posix(ScheduleParams { sched_priority: priority as i32 }),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| format!("cannot set SCHED_FIFO priority {priority}: {e:?}"))
}

/// Pin the calling thread to `cpus` (threads it creates afterwards inherit them).
pub fn pin_to_cpus(cpus: &[usize]) -> Result<(), String> {
    let mut set = nix::sched::CpuSet::new();
    for &cpu in cpus {
        set.set(cpu).map_err(|e| format!("cpu {cpu}: {e}"))?;
    }
    nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)
        .map_err(|e| format!("cannot pin to cpu(s) {cpus:?}: {e}"))
}

/// Where exod's threads run: the control thread alone on its CPU, every other thread on the
/// housekeeping CPUs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Placement {
    /// The control thread's CPU.
    pub control: usize,
    /// Every other thread's CPUs.
    pub housekeeping: Vec<usize>,
}

impl Placement {
    /// From `loop.cpu` (clamped to the `online` CPUs) and `loop.housekeeping_cpus` (absent: every
    /// online CPU but the control CPU). With one CPU, everything shares it. Err if none of the
    /// listed housekeeping CPUs is online, or the clamped control CPU is one of them.
    pub fn new(cpu: usize, housekeeping: Option<&[u16]>, online: usize) -> Result<Placement, String> {
        let control = cpu.min(online.max(1) - 1);
        let housekeeping: Vec<usize> = match housekeeping {
            _ if online <= 1 => vec![control],
            Some(list) => {
                let existing: Vec<usize> = list.iter().map(|&c| usize::from(c)).filter(|&c| c < online).collect();
                if existing.is_empty() {
                    return Err(format!(
                        "none of loop.housekeeping_cpus {list:?} exists on this machine ({online} online CPU(s))"
                    ));
                }
                if existing.contains(&control) {
                    return Err(format!(
                        "loop.housekeeping_cpus {list:?} contains CPU {control}, the control thread's (loop.cpu = \
                         {cpu} on {online} online CPU(s))"
                    ));
                }
                existing
            }
            None => (0..online).filter(|&c| c != control).collect(),
        };
        Ok(Placement { control, housekeeping })
    }
}

/// Touch `bytes` of stack so that its pages are mapped (and, after mlockall, locked) before the
/// first cycle.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 4096;
    fn touch(depth: usize) -> u8 {
        let mut buf = [0u8; CHUNK];
        std::hint::black_box(&mut buf);
        if depth == 0 {
            buf[0]
        } else {
            buf[CHUNK - 1].wrapping_add(touch(depth - 1))
        }
    }
    std::hint::black_box(touch(bytes / CHUNK));
}

/// Online CPUs (not this process's affinity: a unit's `CPUAffinity=` must not renumber the CPUs
/// of exod.toml).
pub fn online_cpus() -> usize {
    nix::unistd::sysconf(nix::unistd::SysconfVar::_NPROCESSORS_ONLN).ok().flatten().map_or(1, |n| n.max(1) as usize)
}

#[cfg(test)]
mod tests {
    use super::Placement;

    #[test]
    fn the_control_cpu_is_kept_for_the_control_thread_alone() {
        let p = |cpu, h: Option<&[u16]>, online| Placement::new(cpu, h, online);
        let ok = |control, housekeeping: &[usize]| Ok(Placement { control, housekeeping: housekeeping.to_vec() });
        assert_eq!(p(1, None, 2), ok(1, &[0]));
        assert_eq!(p(1, None, 4), ok(1, &[0, 2, 3]));
        assert_eq!(p(3, None, 2), ok(1, &[0]), "the control CPU is clamped to the online ones");
        assert_eq!(p(1, None, 1), ok(0, &[0]), "one CPU: shared");
        assert_eq!(p(1, Some(&[0]), 1), ok(0, &[0]), "one CPU: shared");
        assert_eq!(p(1, Some(&[0]), 4), ok(1, &[0]));
        assert_eq!(p(2, Some(&[0, 1, 7]), 4), ok(2, &[0, 1]), "CPUs that are not online are left out");
        let e = p(1, Some(&[5, 6]), 2).unwrap_err();
        assert!(e.contains("none of loop.housekeeping_cpus"), "{e}");
        let e = p(3, Some(&[1]), 2).unwrap_err();
        assert!(e.contains("contains CPU 1"), "{e}");
    }
}
