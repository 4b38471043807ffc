//! The subcommands of `exo-bench` and what they share.

pub mod can;
pub mod churn;
pub mod foxglove;
pub mod hmi;
pub mod ipc;
pub mod logger;
pub mod report;
pub mod scale;
pub mod simulate;
pub mod step;
pub mod wake;

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// Options every subcommand takes.
#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// Where the JSON results and logs go.
    #[arg(long, global = true, env = "BENCH_OUT", default_value_os_t = crate::workspace_root().join("bench/out"))]
    pub out_dir: PathBuf,
    /// The exod binary.
    #[arg(long, global = true, env = "EXOD_BIN", default_value_os_t = sibling_binary("exod"))]
    pub exod: PathBuf,
    /// The configuration the temporary exod configs are derived from.
    #[arg(long, global = true, env = "EXOD_BASE_CONFIG", default_value_os_t = crate::workspace_root().join("config/exod.toml"))]
    pub base_config: PathBuf,
}

/// A binary next to this one (`target/release/NAME` when this is `target/release/exo-bench`).
pub fn sibling_binary(name: &str) -> PathBuf {
    std::env::current_exe().ok().and_then(|p| p.parent().map(|d| d.join(name))).unwrap_or_else(|| PathBuf::from(name))
}

impl Common {
    /// `<out>/<name>`.
    pub fn out(&self, name: &str) -> PathBuf {
        self.out_dir.join(name)
    }

    /// A scratch directory `<out>/<name>/` (created).
    pub fn scratch(&self, name: &str) -> Result<PathBuf> {
        let d = self.out_dir.join(name);
        std::fs::create_dir_all(&d).with_context(|| format!("cannot create {}", d.display()))?;
        Ok(d)
    }
}

/// Whether this process may use SCHED_FIFO and mlockall (exod without `--no-rt`).
pub fn have_rt() -> bool {
    nix::unistd::geteuid().is_root()
}

/// Pin the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<()> {
    use nix::sched::{sched_setaffinity, CpuSet};
    let mut set = CpuSet::new();
    set.set(cpu)?;
    sched_setaffinity(nix::unistd::Pid::from_raw(0), &set)?;
    Ok(())
}

/// Set SCHED_FIFO `priority` for the calling thread.
pub fn set_fifo(priority: i32) -> Result<()> {
    use nix::libc;
    let p = libc::sched_param { sched_priority: priority };
    // SAFETY: sched_setscheduler with a valid sched_param for this thread.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) };
    if r != 0 {
        return Err(std::io::Error::last_os_error()).context("sched_setscheduler(SCHED_FIFO)");
    }
    Ok(())
}

/// CLOCK_MONOTONIC now, ns (comparable across processes).
#[inline]
pub fn monotonic_ns() -> u64 {
    let t =
        nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).unwrap_or(nix::sys::time::TimeSpec::new(0, 0));
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

/// Ask a child we started to stop (SIGINT, then SIGKILL after `grace`), and reap it.
pub fn stop_child(child: &mut Child, grace: Duration) {
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    if matches!(child.try_wait(), Ok(Some(_))) {
        return;
    }
    let pid = Pid::from_raw(child.id() as i32);
    let _ = kill(pid, Signal::SIGINT);
    let t = Instant::now();
    while t.elapsed() < grace {
        if matches!(child.try_wait(), Ok(Some(_))) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Wait for `child` at most `timeout`; kill it if it is still running then.
pub fn wait_timeout(child: &mut Child, timeout: Duration) -> Result<std::process::ExitStatus> {
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait()? {
            return Ok(s);
        }
        if t.elapsed() > timeout {
            let _ = child.kill();
            return Ok(child.wait()?);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// An executable on PATH (or the given path if it exists).
pub fn find_program(name: &str) -> Option<PathBuf> {
    let p = Path::new(name);
    if p.components().count() > 1 {
        return p.exists().then(|| p.to_path_buf());
    }
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .chain(["/usr/sbin", "/usr/bin", "/sbin", "/bin"])
        .map(|d| Path::new(d).join(name))
        .find(|c| c.is_file())
}

/// Milliseconds-precision sleep until `deadline`.
pub fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}
