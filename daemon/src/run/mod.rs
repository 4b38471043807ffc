//! `exod run`: the real-time daemon. Three threads, each with one job:
//!
//! - the **control thread** (SCHED_FIFO, pinned, memory locked): sleep to the absolute
//!   deadline, apply queued commands, run one [`ControlLoop::cycle`], account timing, hand the
//!   state sample to the bus thread. It never calls iceoryx2 (its `send` allocates per loan and
//!   maps shared memory when a subscriber connects, see docs/ipc.md), never formats, never locks;
//! - the **bus thread** (ordinary scheduling): owns the iceoryx2 node and ports, publishes what
//!   the control thread handed over, validates commands and builds new laws, answers requests,
//!   prints the status line;
//! - the **main thread**: signals, sd_notify (READY, WATCHDOG, STOPPING), the other threads'
//!   liveness, joins, writes the stats file.
//!
//! They talk only through wait-free single-producer single-consumer rings (`rtrb`: cache-padded
//! head and tail, no allocation after creation, push and pop never block) and a few atomics.
//!
//! `WATCHDOG=1` goes to systemd only while the control thread advances within its overrun budget
//! (`consecutive_overruns < loop.overrun_limit`), the bus thread advances (it serves commands and
//! watches the supervisor), and the supervision the config asks for holds (torque off, or a fresh
//! supervisor). A bus thread that ends (an error, a panic) stops the drives: the control thread
//! ramps down and disables them, and exod exits with an error.

mod bus_thread;
mod command_port;
mod control_thread;
mod journal;
mod logger_watch;
pub mod marker;
mod rig;

use crate::auth::{group_id, Roles};
use crate::config::Config;
use crate::control_loop::{origin_bytes, ControlLoop, RtCommand, RtReply, RtRequest, Sender};
use crate::desk::CommandDesk;
use crate::gains_file::{self, AUDIT_FILE, GAINS_FILE};
use crate::rt::histogram::Summary;
use crate::rt::os;
use crate::safety::fault;
use crate::supervision::SupervisorWatch;
use anyhow::{bail, Context, Result};
use command_port::GainsStore;
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::domain::{self, Domain, DomainError, Holder, Lock};
use exo_ipc_types::{Event, StateSample};
use rtrb::RingBuffer;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How `exod run` was asked to run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The configuration.
    pub config: Config,
    /// Where it was read from (`None`: the built-in one), for the log.
    pub config_path: Option<PathBuf>,
    /// Print the 1 Hz status line on stdout (a display for a terminal).
    pub status_line: bool,
    /// Stop (controlled) after this many seconds.
    pub duration: Option<f64>,
    /// Write the loop's statistics here at exit.
    pub stats_json: Option<PathBuf>,
    /// Run without real-time privileges (development only).
    pub no_rt: bool,
}

/// Cycles before the allocation and page-fault baselines are taken: start-up work (first
/// iceoryx2 hand-over, lazy statics) is allowed there, not after.
const WARMUP_CYCLES: u64 = 200;
/// Memory that mlockall will pin (RLIMIT_MEMLOCK must allow it): the binary, the iceoryx2
/// segments (~10 MB for the state service) and the rings.
const LOCK_BYTES: u64 = 256 << 20;

/// State shared between the threads: progress counters and flags only.
#[derive(Default)]
struct Shared {
    stop: AtomicBool,
    rt_done: AtomicBool,
    rt_cycles: AtomicU64,
    rt_tid: AtomicI32,
    warm: AtomicBool,
    lost_samples: AtomicU64,
    bus_ready: AtomicBool,
    fault_base: AtomicU64,
    /// Rounds of the bus thread's loop.
    bus_rounds: AtomicU64,
    /// The current run of missed periods (the control thread's accounting).
    consecutive_overruns: AtomicU64,
    /// The supervision the config asks for holds (the bus thread's verdict).
    supervision_holds: AtomicBool,
}

/// The other threads' progress, as the main thread samples it before a watchdog ping.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Progress {
    rt_cycles: u64,
    bus_rounds: u64,
}

impl Progress {
    fn of(shared: &Shared) -> Self {
        Progress {
            rt_cycles: shared.rt_cycles.load(Ordering::Acquire),
            bus_rounds: shared.bus_rounds.load(Ordering::Acquire),
        }
    }
}

/// Whether exod may tell systemd it is alive: since the last check both threads advanced, the
/// loop keeps within its overrun budget and the supervision holds.
fn alive(before: Progress, now: Progress, consecutive_overruns: u64, overrun_limit: u32, supervision: bool) -> bool {
    now.rt_cycles > before.rt_cycles
        && now.bus_rounds > before.bus_rounds
        && consecutive_overruns < u64::from(overrun_limit)
        && supervision
}

/// What the control thread reports at exit.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunStats {
    /// Cycles run.
    pub cycles: u64,
    /// Period boundaries missed (a stall of k periods counts k).
    pub overruns: u64,
    /// Wake-up latency: actual wake − deadline, ns (after warm-up).
    pub wake_latency_ns: Summary,
    /// Time from wake to the state hand-over, ns (after warm-up).
    pub compute_ns: Summary,
    /// Heap allocations on the control thread after warm-up.
    pub allocations_in_loop: u64,
    /// Minor page faults of the control thread after warm-up.
    pub minor_faults_in_loop: u64,
    /// RMS tracking error over the cycles with an active trajectory, degrees.
    pub rms_error_deg: f64,
    /// Samples the bus thread could not take in time (ring full).
    pub lost_samples: u64,
    /// Whether it ran without real-time privileges.
    pub no_rt: bool,
    /// Latched fault bits at exit.
    pub fault_bits: u64,
    /// How the rig's shutdown went (the drives disabled and confirmed).
    pub shutdown: exo_drivers::ShutdownReport,
}

static SIGNALLED: AtomicBool = AtomicBool::new(false);
extern "C" fn on_signal(_: nix::libc::c_int) {
    SIGNALLED.store(true, Ordering::Relaxed);
}

fn install_signal_handlers() -> Result<()> {
    use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet, Signal};
    let action = SigAction::new(SigHandler::Handler(on_signal), SaFlags::SA_RESTART, SigSet::empty());
    for sig in [Signal::SIGINT, Signal::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe { sigaction(sig, &action) }.with_context(|| format!("cannot install a handler for {sig}"))?;
    }
    Ok(())
}

/// Another exod holds the lock of this prefix or CAN interface: exod refuses to start (exit
/// status [`EXIT_ALREADY_RUNNING`]).
#[derive(Debug, thiserror::Error)]
#[error("{0}; refusing to start a second master")]
pub struct AlreadyRunning(pub DomainError);

/// exod's exit status when another exod already drives the prefix or the CAN interface:
/// EX_TEMPFAIL (75), distinct from 78 (configuration error); systemd may retry it.
pub const EXIT_ALREADY_RUNNING: u8 = 75;

/// The domain of the configuration: `[paths] runtime_dir`, else the default runtime directory.
pub fn domain_of(cfg: &Config) -> Result<Domain> {
    let ns = Namespace::new(cfg.ipc.prefix.clone())?;
    Ok(match &cfg.paths.runtime_dir {
        Some(dir) => Domain::new(dir, ns)?,
        None => Domain::system(ns)?,
    })
}

/// The one-master locks: the prefix, and the CAN interface if the rig is on CAN. Held for as
/// long as the returned locks live (the process, however it ends).
fn take_locks(cfg: &Config, domain: &Domain, holder: &Holder) -> Result<Vec<Lock>> {
    let held = |e: DomainError| match e {
        e @ DomainError::Held { .. } => anyhow::Error::new(AlreadyRunning(e)),
        e => anyhow::Error::new(e),
    };
    let mut locks = vec![domain.lock_prefix(holder).map_err(held)?];
    if let Some(can) = cfg.rig.can.as_ref().filter(|_| cfg.rig.kind == crate::config::RigKind::Can) {
        locks.push(domain.lock_can(&can.interface, holder).map_err(held)?);
    }
    Ok(locks)
}

/// Run the daemon until a signal, `--duration`, or a fatal error.
pub fn run(opts: RunOptions) -> Result<RunStats> {
    let cfg = &opts.config;
    match &opts.config_path {
        Some(path) => tracing::info!(path = %path.display(), "configuration"),
        None => tracing::info!(path = "built-in (= config/exod.toml)", "configuration"),
    }
    let lc = cfg.control_loop;
    let placement = os::Placement::new(lc.cpu, lc.housekeeping_cpus.as_ref().map(|h| h.as_slice()), os::online_cpus())
        .map_err(anyhow::Error::msg)?;
    if !opts.no_rt {
        // First, before any thread exists: every thread this one creates inherits the
        // housekeeping CPUs, and only the control thread moves to its own.
        os::pin_to_cpus(&placement.housekeeping).map_err(anyhow::Error::msg)?;
        if let Err(missing) = os::check_rt_privileges(lc.priority, LOCK_BYTES) {
            bail!("{missing}");
        }
        os::lock_memory().map_err(anyhow::Error::msg)?;
    } else {
        tracing::warn!("--no-rt: ordinary scheduling, no memory locking; timing figures are not real-time");
    }
    install_signal_handlers()?;
    bus::init_logging();
    let domain = domain_of(cfg)?;
    domain.prepare()?;
    let session = domain::new_session_id();
    let _locks = take_locks(cfg, &domain, &Holder::this_process(session))?;
    // The run marker only once this exod is the one master of the prefix: a second exod, refused
    // by the lock, must not touch the first one's marker.
    let state_dir = marker::state_dir(&cfg.paths, |k| std::env::var(k).ok())?;
    // The gains saved by save-gains, over the configuration's, checked like it (exit 78), before
    // the marker: a bad file is a configuration error, not an unclean end.
    let gains = GainsStore { file: state_dir.join(GAINS_FILE), audit: state_dir.join(AUDIT_FILE) };
    let (saved, found) = gains_file::apply(cfg, &gains.file)?;
    if found {
        tracing::info!(path = %gains.file.display(), "saved gains loaded over the configuration's");
    }
    let cfg = &saved;
    let (run_marker, previous) = marker::RunMarker::start(&state_dir, &cfg.ipc.prefix)?;
    if let Some(previous) = &previous {
        tracing::warn!(
            "the previous exod on prefix {:?} did not end cleanly ({previous}; a crash, the watchdog or \
             SIGKILL): starting with fault \"{}\" latched, reset-fault before enable",
            cfg.ipc.prefix,
            fault::name(fault::UNCLEAN_RESTART)
        );
    }
    let (roles, warnings) = Roles::resolve(&cfg.roles, domain::effective_uid(), group_id);
    for w in warnings {
        tracing::warn!("{w}");
    }
    let cleaned = bus::cleanup_dead_nodes(&domain)?;
    if cleaned.cleaned > 0 {
        tracing::info!(
            "removed the resources of {} dead iceoryx2 node(s) (a previous exod was killed?)",
            cleaned.cleaned
        );
    }

    bus::check_space(&domain, bus::REQUIRED_FREE_BYTES)?;
    tracing::info!(
        "prefix {:?} in {} (session {session:016x}; commands on {})",
        domain.ns().prefix(),
        domain.runtime_dir().display(),
        domain.socket_path().display()
    );

    let shared = Arc::new(Shared::default());
    let (state_tx, state_rx) = RingBuffer::<StateSample>::new(4096);
    let (event_tx, event_rx) = RingBuffer::<Event>::new(256);
    let (mut req_tx, req_rx) = RingBuffer::<RtRequest>::new(64);
    let (reply_tx, reply_rx) = RingBuffer::<RtReply>::new(64);
    if previous.is_some() {
        let restart = RtRequest {
            id: 0,
            command: RtCommand::UncleanRestart,
            origin: origin_bytes("restart"),
            sender: Sender::EXOD,
        };
        let _ = req_tx.push(restart);
    }
    if cfg.rig.auto_start {
        for command in [RtCommand::Enable, RtCommand::StartTrajectory] {
            let _ = req_tx.push(RtRequest { id: 0, command, origin: origin_bytes("auto_start"), sender: Sender::EXOD });
        }
    }
    let desk = CommandDesk::new(cfg);

    let watch = SupervisorWatch::new(cfg.ipc.require_supervisor, cfg.ipc.supervisor_timeout_s, lc.period_s);
    shared.supervision_holds.store(true, Ordering::Release);
    let bus = {
        let shared = shared.clone();
        let status = bus_thread::Status::new(opts.status_line, opts.no_rt);
        std::thread::Builder::new().name("exod-bus".into()).spawn(move || {
            let identity = bus_thread::Identity { domain, session, roles, gains };
            bus_thread::bus_thread(identity, watch, desk, status, &shared, state_rx, event_rx, req_tx, reply_rx)
        })?
    };
    while !shared.bus_ready.load(Ordering::Acquire) {
        if bus.is_finished() {
            return match bus.join() {
                Ok(Err(e)) => Err(e.context("the IPC thread could not start")),
                _ => bail!("the IPC thread stopped at start-up"),
            };
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    // The rig last, right before the loop: once the CAN bring-up is done the drives watch
    // exod's heartbeat, which only the loop sends; everything slow (memory, iceoryx2 services)
    // is ready by now, so the first cycle follows within the drives' consumer time.
    let rig = match rig::build_rig(cfg) {
        Ok(rig) => rig,
        Err(e) => {
            // Let the IPC thread take its services down before the error ends the process.
            shared.rt_done.store(true, Ordering::Release);
            let _ = bus.join();
            return Err(e);
        }
    };
    let lp = ControlLoop::new(rig, cfg);
    let period_ns = (lc.period_s * 1e9).round() as u64;
    let stop_after_ns = opts.duration.map(|d| (d * 1e9) as u64);
    let (priority, cpu, no_rt) = (lc.priority, placement.control, opts.no_rt);
    let overrun_limit = lc.overrun_limit;
    let rt = {
        let shared = shared.clone();
        std::thread::Builder::new().name("exod-rt".into()).spawn(move || -> Result<RunStats, String> {
            if !no_rt {
                os::set_fifo(priority)?;
                os::pin_to_cpus(&[cpu])?;
            }
            let stats = control_thread::control_thread(
                lp,
                period_ns,
                overrun_limit,
                stop_after_ns,
                no_rt,
                &shared,
                req_rx,
                reply_tx,
                state_tx,
                event_tx,
            );
            shared.rt_done.store(true, Ordering::Release);
            Ok(stats)
        })?
    };

    let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
    let stats = watch_threads(rt, bus, &shared, sd_notify::watchdog_enabled(), overrun_limit)?;
    let sd = stats.shutdown;
    if sd.all_confirmed() {
        tracing::info!(
            "{} of {} drive(s) confirmed disabled after {:.1} ms",
            sd.confirmed,
            sd.drives,
            sd.wait_ns as f64 / 1e6
        );
    } else {
        tracing::error!(
            "only {} of {} drive(s) confirmed Disable voltage within {:.1} ms",
            sd.confirmed,
            sd.drives,
            sd.wait_ns as f64 / 1e6
        );
    }
    run_marker.clean().with_context(|| "cannot remove the run marker (the next start will be latched)")?;
    Ok(stats)
}

/// The main thread while the loop runs: forwards a signal as a stop, stops the drives when the
/// bus thread ends (an error, a panic: nobody serves commands or watches the supervisor any
/// more), feeds the systemd watchdog while [`alive`] holds, and once the control thread has
/// finished (its shutdown done) joins both threads. Either thread's error or panic is exod's
/// error: a bus thread that ended makes exod exit with an error after the drives' stop.
fn watch_threads<T>(
    rt: std::thread::JoinHandle<Result<T, String>>,
    bus: std::thread::JoinHandle<Result<()>>,
    shared: &Shared,
    watchdog: Option<Duration>,
    overrun_limit: u32,
) -> Result<T> {
    let mut before = Progress::of(shared);
    let mut last_check = Instant::now();
    let mut bus_ended = false;
    while !rt.is_finished() {
        if SIGNALLED.load(Ordering::Relaxed) && !shared.stop.swap(true, Ordering::Relaxed) {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
        }
        if !bus_ended && bus.is_finished() {
            bus_ended = true;
            tracing::error!("the IPC thread ended: stopping the drives");
            shared.stop.store(true, Ordering::Relaxed);
        }
        if let Some(interval) = watchdog {
            if last_check.elapsed() >= interval / 4 {
                let now = Progress::of(shared);
                let ok = alive(
                    before,
                    now,
                    shared.consecutive_overruns.load(Ordering::Acquire),
                    overrun_limit,
                    shared.supervision_holds.load(Ordering::Acquire),
                );
                if ok {
                    let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                }
                (before, last_check) = (now, Instant::now());
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let stats = rt.join().map_err(|_| anyhow::anyhow!("the control thread panicked"))?.map_err(anyhow::Error::msg)?;
    shared.rt_done.store(true, Ordering::Release);
    bus.join().map_err(|_| anyhow::anyhow!("the IPC thread panicked"))??;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watchdog_is_fed_only_when_every_thread_advances_within_budget_and_supervised() {
        let before = Progress { rt_cycles: 100, bus_rounds: 50 };
        let now = Progress { rt_cycles: 350, bus_rounds: 900 };
        assert!(alive(before, now, 0, 10, true));
        assert!(alive(before, now, 9, 10, true));
        assert!(!alive(before, now, 10, 10, true), "the overrun budget is spent");
        assert!(!alive(before, Progress { rt_cycles: 100, ..now }, 0, 10, true), "the control thread stands");
        assert!(!alive(before, Progress { bus_rounds: 50, ..now }, 0, 10, true), "the bus thread stands");
        assert!(!alive(before, now, 0, 10, false), "driven without the supervisor required");
    }

    /// A stand-in for the control thread: runs until the main thread asks it to stop (as the
    /// real one then ramps down and disables the drives, the SIGTERM tests' path), or gives
    /// up after a minute, which turns a missing stop into a failure instead of a hang.
    fn control_thread_until_stopped(shared: &Arc<Shared>) -> std::thread::JoinHandle<Result<(), String>> {
        let shared = shared.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            while !shared.stop.load(Ordering::Relaxed) {
                if start.elapsed() > Duration::from_secs(60) {
                    return Err("the control thread was never asked to stop".into());
                }
                shared.rt_cycles.fetch_add(1, Ordering::Release);
                std::thread::sleep(Duration::from_millis(1));
            }
            Ok(())
        })
    }

    #[test]
    fn a_bus_thread_that_ends_stops_the_drives_and_exod_exits_with_its_error() {
        let shared = Arc::new(Shared::default());
        let rt = control_thread_until_stopped(&shared);
        let bus = std::thread::spawn(|| -> Result<()> { bail!("the heartbeat subscriber failed") });
        let err = watch_threads(rt, bus, &shared, None, 10).expect_err("exod must exit with an error");
        assert_eq!(err.to_string(), "the heartbeat subscriber failed");
        assert!(shared.rt_done.load(Ordering::Acquire));
    }

    #[test]
    fn a_bus_thread_that_panics_stops_the_drives_and_exod_exits_with_an_error() {
        let shared = Arc::new(Shared::default());
        let rt = control_thread_until_stopped(&shared);
        let bus = std::thread::spawn(|| -> Result<()> { panic!("a bug on the bus thread") });
        let err = watch_threads(rt, bus, &shared, None, 10).expect_err("exod must exit with an error");
        assert_eq!(err.to_string(), "the IPC thread panicked");
    }
}
