//! `exod run`: the real-time daemon. Three threads, each with one job:
//!
//! - the **control thread** (SCHED_FIFO, pinned, memory locked): sleep to the absolute
//!   deadline, apply queued commands, run one [`ControlLoop::cycle`], account timing, hand the
//!   state sample to the bus thread. It never calls iceoryx2 (its `send` allocates per loan and
//!   maps shared memory when a subscriber connects, see docs/ipc.md), never formats, never locks;
//! - the **bus thread** (ordinary scheduling): owns the iceoryx2 node and ports, publishes what
//!   the control thread handed over, validates commands and builds new laws, answers requests,
//!   prints the status line;
//! - the **main thread**: signals, sd_notify (READY, WATCHDOG, STOPPING), joins, writes the
//!   stats file.
//!
//! They talk only through the wait-free rings of [`crate::rt::spsc`] and a few atomics.

use crate::config::{Config, JointConfig, RigKind};
use crate::control_loop::{fault, origin_bytes, ControlLoop, EventSink, RtCommand, RtReply, RtRequest};
use crate::rt::alloc_count::thread_allocations;
use crate::rt::deadline::Deadlines;
use crate::rt::histogram::{Histogram, Summary};
use crate::rt::os;
use crate::rt::spsc::{self, Consumer, Producer};
use anyhow::{bail, Context, Result};
use exo_control::gains::{check_sosmcc, CheckBounds};
use exo_control::ControllerKind;
use exo_drivers::can::CanRig;
use exo_drivers::plant::{LoadParams, Plant};
use exo_drivers::sim::SimRig;
use exo_drivers::Rig;
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::{
    self as ipc, CommandKind, CommandReply, DaemonMode, Event, GainId, Percentiles, ReasonCode, StateSample,
};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How `exod run` was asked to run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The configuration.
    pub config: Config,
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
}

struct RingSink<'a>(&'a mut Producer<Event>);
impl EventSink for RingSink<'_> {
    fn emit(&mut self, e: Event) -> bool {
        self.0.push(e).is_ok()
    }
}

/// The rig the config names: one type for the loop, statically dispatched.
enum AnyRig {
    Sim(SimRig),
    Can(Box<CanRig>),
}

macro_rules! delegate {
    ($self:ident, $r:ident => $e:expr) => {
        match $self {
            AnyRig::Sim($r) => $e,
            AnyRig::Can($r) => $e,
        }
    };
}

impl Rig for AnyRig {
    fn joints(&self) -> usize {
        delegate!(self, r => r.joints())
    }
    fn begin_cycle(&mut self) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.begin_cycle())
    }
    fn read(&mut self, readings: &mut [exo_drivers::JointReading]) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.read(readings))
    }
    fn write(&mut self, torque_nm: &[f64]) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.write(torque_nm))
    }
    fn set_enabled(&mut self, enabled: bool) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.set_enabled(enabled))
    }
    fn is_enabled(&self) -> bool {
        delegate!(self, r => r.is_enabled())
    }
    fn reset_fault(&mut self) -> Result<(), exo_drivers::RigFault> {
        delegate!(self, r => r.reset_fault())
    }
}

/// Build the rig the config names. The CAN rig is brought up here, off the control thread
/// (it blocks on SDO answers), and left disabled with zero torque.
fn build_rig(config: &Config) -> Result<AnyRig> {
    let period = config.control_loop.period_s;
    match (config.rig.kind, &config.rig.can) {
        (RigKind::Sim, _) => {
            let plants = config.joints.iter().map(|_| Plant::new(config.plant, LoadParams::default(), 0.0)).collect();
            Ok(AnyRig::Sim(SimRig::new(plants, period, config.plant.actuation_delay_periods as usize)))
        }
        (RigKind::Can, Some(can)) => {
            let rig = CanRig::bring_up(can, Duration::from_secs_f64(period))
                .with_context(|| format!("bringing up the CAN rig on {}", can.interface))?;
            println!("exod: CAN rig on {} brought up: drives disabled, torque zero", can.interface);
            Ok(AnyRig::Can(Box::new(rig)))
        }
        (RigKind::Can, None) => bail!("rig.kind = \"can\" without [rig.can]"),
    }
}

fn percentiles(s: Summary) -> Percentiles {
    Percentiles { p50: s.p50, p99: s.p99, p999: s.p999, max: s.max }
}

/// The control thread's body.
#[allow(clippy::too_many_arguments)]
fn control_thread<R: Rig>(
    mut lp: ControlLoop<R>,
    period_ns: u64,
    overrun_limit: u32,
    stop_after_ns: Option<u64>,
    no_rt: bool,
    shared: &Shared,
    mut requests: Consumer<RtRequest>,
    mut replies: Producer<RtReply>,
    mut states: Producer<StateSample>,
    mut events: Producer<Event>,
) -> RunStats {
    shared.rt_tid.store(nix::unistd::gettid().as_raw(), Ordering::Release);
    // Stack pages are mapped (and, under mlockall, locked) now, not on the first deep call.
    os::prefault_stack(256 << 10);
    let mut wake_hist = Histogram::default();
    let mut compute_hist = Histogram::default();
    let mut sample = StateSample::new();
    sample.no_rt = u8::from(no_rt);
    let mut sequence = 0u64;
    let mut alloc_base = 0u64;
    let start = os::now_ns();
    let mut deadlines = Deadlines::new(start, period_ns, overrun_limit);
    let mut stopping = false;
    loop {
        let deadline = deadlines.deadline_ns();
        os::sleep_until(deadline);
        let wake = os::now_ns();
        let late = wake.saturating_sub(deadline);
        let mut sink = RingSink(&mut events);
        while let Some(req) = requests.pop() {
            let reply = lp.apply(&req, &mut sink);
            let _ = replies.push(reply);
        }
        let stop_now = shared.stop.load(Ordering::Relaxed) || stop_after_ns.is_some_and(|d| wake - start >= d);
        if stop_now && !stopping {
            stopping = true;
            lp.begin_stop(&mut sink, &origin_bytes("shutdown"));
        }
        lp.cycle(wake, &mut sink, &mut sample);
        let cycles = shared.rt_cycles.fetch_add(1, Ordering::Relaxed) + 1;
        if cycles == WARMUP_CYCLES {
            // The one getrusage of the loop's life, at the end of warm-up: the baseline.
            alloc_base = thread_allocations();
            shared.fault_base.store(os::thread_minor_faults(), Ordering::Release);
            shared.warm.store(true, Ordering::Release);
        }
        // Overrun accounting: every period boundary this cycle's end passed is a cycle without a
        // fresh torque (a stall of k periods counts k, all in a row); the next deadline is the
        // next boundary, no burst through the missed ones.
        let end = os::now_ns();
        if deadlines.cycle_ended(end).limit_reached {
            // Cut: raise_fault writes zero torque to the rig now, so the torque acting from the
            // next period on is zero. The sample already filled by this cycle is brought up to
            // date, so the state stream shows the fault with the torque that is really applied.
            lp.raise_fault(&mut sink, fault::OVERRUN, &origin_bytes("loop"));
            sample.fault_bits = lp.fault_bits();
            sample.mode = lp.mode().to_raw();
            for (slot, t) in sample.joints.iter_mut().zip(lp.torques()) {
                slot.torque_command = *t;
            }
        }
        if cycles > WARMUP_CYCLES {
            wake_hist.record(late);
            compute_hist.record(end - wake);
        }
        let t = &mut sample.timing;
        t.cycles = cycles;
        t.overruns = deadlines.overruns();
        t.consecutive_overruns = deadlines.consecutive();
        if cycles.is_multiple_of(64) {
            t.wake_latency_ns = percentiles(wake_hist.summary());
            t.compute_ns = percentiles(compute_hist.summary());
        }
        t.allocations_in_loop = if cycles > WARMUP_CYCLES { thread_allocations() - alloc_base } else { 0 };
        sequence += 1;
        sample.sequence = sequence;
        if states.push(sample).is_err() {
            shared.lost_samples.fetch_add(1, Ordering::Relaxed);
        }
        if stopping && lp.is_idle() {
            break;
        }
    }
    let allocations = thread_allocations() - alloc_base;
    let minor_faults = os::thread_minor_faults().saturating_sub(shared.fault_base.load(Ordering::Acquire));
    RunStats {
        cycles: shared.rt_cycles.load(Ordering::Relaxed),
        overruns: deadlines.overruns(),
        wake_latency_ns: wake_hist.summary(),
        compute_ns: compute_hist.summary(),
        allocations_in_loop: allocations,
        minor_faults_in_loop: minor_faults,
        rms_error_deg: lp.rms_error_deg(),
        lost_samples: shared.lost_samples.load(Ordering::Relaxed),
        no_rt,
        fault_bits: lp.fault_bits(),
    }
}

/// Minor faults of thread `tid` of this process, from /proc (read by another thread, so the
/// control thread makes no syscall for it).
fn minor_faults_of(tid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).ok()?;
    // Field 10 (minflt), counted after the ")" that ends the command name.
    stat.rsplit_once(')')?.1.split_whitespace().nth(7)?.parse().ok()
}

/// Bounds a gain must lie in to be accepted over IPC (beyond being finite).
fn gain_bounds(id: GainId) -> (f64, f64) {
    match id {
        GainId::K1 | GainId::K2 => (1e-6, 1e7),
        GainId::K3 => (1e-6, 1e3),
        GainId::SurfaceZ | GainId::SurfaceOmegaP => (1e-3, 5e3),
        GainId::ObserverBandwidth1 | GainId::ObserverBandwidth2 => (1e-3, 1e3),
        GainId::Kp1 => (0.0, 1e3),
        GainId::Kd1 => (0.0, 10.0),
        GainId::Kp2 => (0.0, 1e4),
        GainId::Kd2 => (0.0, 1e3),
        GainId::Ks => (0.0, 1e10),
    }
}

/// Apply `id = value` to a joint's configuration; returns the old value.
fn set_gain(j: &mut JointConfig, id: GainId, value: f64) -> f64 {
    let slot = match id {
        GainId::K1 => &mut j.sosmcc.k1,
        GainId::K2 => &mut j.sosmcc.k2,
        GainId::K3 => &mut j.sosmcc.k3,
        GainId::SurfaceZ => &mut j.sosmcc.z,
        GainId::SurfaceOmegaP => &mut j.sosmcc.omega_p,
        GainId::ObserverBandwidth1 => &mut j.sosmcc.observer_unmatched.bandwidth,
        GainId::ObserverBandwidth2 => &mut j.sosmcc.observer_matched.bandwidth,
        GainId::Kp1 => &mut j.pd.kp1,
        GainId::Kd1 => &mut j.pd.kd1,
        GainId::Kp2 => &mut j.pd.kp2,
        GainId::Kd2 => &mut j.pd.kd2,
        GainId::Ks => &mut j.smc.k_s,
    };
    std::mem::replace(slot, value)
}

/// A command stamped this far in the future of exod's CLOCK_MONOTONIC is rejected. Sender and
/// exod read the same clock on the same host, so a correct sender is never ahead at all; the
/// margin only absorbs nothing-but-rounding, and a stamp beyond it is a bug or a forgery.
const FUTURE_TOLERANCE_NS: u64 = 1_000_000;
/// Senders remembered at once (each for at most `command_max_age_s`): bounds the bus thread's
/// memory whatever the clients do.
const MAX_SENDERS: usize = 1024;
/// Request ids remembered per sender (within `command_max_age_s`).
const MAX_IDS_PER_SENDER: usize = 64;

/// Who sent a command: its origin and the sender instance in the high half of its request id.
type SenderKey = ([u8; ipc::ORIGIN_LEN], u32);

/// What the desk remembers of one sender, for at most `command_max_age_s`: anything older is
/// rejected as stale anyway, so forgetting it then cannot let a replay through.
#[derive(Default)]
struct SenderLog {
    /// The newest `issued_ns` that passed the check.
    last_issued_ns: u64,
    /// Request ids seen, with their `issued_ns`, oldest first.
    ids: std::collections::VecDeque<(u64, u64)>,
}

/// The freshness gate of case 6 (a stale command stream): every command but `stop` must be
/// stamped, no older than `ipc.command_max_age_s`, not from the future, and not a replay.
struct Freshness {
    max_age_ns: u64,
    senders: HashMap<SenderKey, SenderLog>,
}

impl Freshness {
    fn new(max_age_s: f64) -> Self {
        Freshness { max_age_ns: (max_age_s * 1e9) as u64, senders: HashMap::new() }
    }

    /// Check `cmd` taken at exod's monotonic `now_ns`; a command that passes is remembered.
    fn check(&mut self, cmd: &ipc::Command, now_ns: u64) -> Result<(), (ReasonCode, String)> {
        let ms = |ns: u64| ns as f64 / 1e6;
        let issued = cmd.issued_ns;
        if issued == 0 {
            return Err((ReasonCode::Stale, "not stamped (issued_ns = 0): the sender gave no time of issue".into()));
        }
        if issued > now_ns.saturating_add(FUTURE_TOLERANCE_NS) {
            return Err((
                ReasonCode::Stale,
                format!("issued {:.1} ms in the future of exod's CLOCK_MONOTONIC", ms(issued - now_ns)),
            ));
        }
        let age = now_ns.saturating_sub(issued);
        if age > self.max_age_ns {
            return Err((
                ReasonCode::Stale,
                format!(
                    "issued {:.1} ms ago, older than ipc.command_max_age_s = {:.1} ms",
                    ms(age),
                    ms(self.max_age_ns)
                ),
            ));
        }
        let horizon = now_ns.saturating_sub(self.max_age_ns.saturating_add(FUTURE_TOLERANCE_NS));
        self.senders.retain(|_, log| {
            while log.ids.front().is_some_and(|&(_, t)| t < horizon) {
                log.ids.pop_front();
            }
            !log.ids.is_empty() || log.last_issued_ns >= horizon
        });
        let key: SenderKey = (cmd.origin, (cmd.request_id >> 32) as u32);
        if !self.senders.contains_key(&key) && self.senders.len() >= MAX_SENDERS {
            return Err((ReasonCode::Busy, format!("more than {MAX_SENDERS} command senders within the age limit")));
        }
        let log = self.senders.entry(key).or_default();
        if log.ids.iter().any(|&(id, _)| id == cmd.request_id) {
            return Err((ReasonCode::Replayed, format!("request id {:#x} was already answered", cmd.request_id)));
        }
        if issued < log.last_issued_ns {
            return Err((
                ReasonCode::Replayed,
                format!(
                    "issued {:.1} ms before the last command accepted from this sender",
                    ms(log.last_issued_ns - issued)
                ),
            ));
        }
        if log.ids.len() >= MAX_IDS_PER_SENDER {
            log.ids.pop_front();
        }
        log.ids.push_back((cmd.request_id, issued));
        log.last_issued_ns = issued;
        Ok(())
    }
}

/// The bus thread's view of the joints, used to validate commands and build laws.
struct CommandDesk {
    joints: Vec<JointConfig>,
    active: Vec<ControllerKind>,
    period: f64,
    freshness: Freshness,
}

/// A validated command, or why not. Gains changes carry the joint config to commit once the
/// control thread accepted.
#[allow(clippy::large_enum_variant)] // lives for one request on the bus thread
enum Decision {
    Forward(RtCommand, Option<Commit>),
    Reject(ReasonCode, String),
}

/// What the desk records once the control thread accepted a law change: joint, its new
/// configuration, its active law.
type Commit = (usize, JointConfig, ControllerKind);

impl CommandDesk {
    fn joint(&self, cmd: &ipc::Command) -> Result<usize, (ReasonCode, String)> {
        let j = cmd.joint as usize;
        if j < self.joints.len() {
            Ok(j)
        } else {
            Err((ReasonCode::BadJoint, format!("joint {} does not exist (0..{})", cmd.joint, self.joints.len())))
        }
    }

    /// Validate `cmd`, taken at exod's monotonic `now_ns`.
    fn decide(&mut self, cmd: &ipc::Command, now_ns: u64) -> Decision {
        if !cmd.has_current_protocol() {
            return Decision::Reject(
                ReasonCode::ProtocolMismatch,
                format!("protocol {} (exod speaks {})", cmd.protocol_version, ipc::PROTOCOL_VERSION),
            );
        }
        let kind = match cmd.kind() {
            Ok(k) => k,
            Err(e) => return Decision::Reject(ReasonCode::UnknownCommand, e.to_string()),
        };
        // A stop only takes torque away (a ramp, never a drop): it must work however late or
        // often it arrives. Everything else that is stale, early or replayed is refused.
        if kind != CommandKind::Stop {
            if let Err((reason, text)) = self.freshness.check(cmd, now_ns) {
                return Decision::Reject(reason, text);
            }
        }
        match kind {
            CommandKind::Enable => Decision::Forward(RtCommand::Enable, None),
            CommandKind::Disable => Decision::Forward(RtCommand::Disable, None),
            CommandKind::StartTrajectory => Decision::Forward(RtCommand::StartTrajectory, None),
            CommandKind::StopTrajectory => Decision::Forward(RtCommand::StopTrajectory, None),
            CommandKind::ResetFault => Decision::Forward(RtCommand::ResetFault, None),
            CommandKind::Stop if cmd.origin() == "exo-supervisor" => Decision::Forward(RtCommand::ProtectiveStop, None),
            CommandKind::Stop => Decision::Forward(RtCommand::Stop, None),
            CommandKind::SetController => {
                let j = match self.joint(cmd) {
                    Ok(j) => j,
                    Err((reason, text)) => return Decision::Reject(reason, text),
                };
                let kind = match cmd.controller() {
                    Ok(ipc::Controller::Pd) => ControllerKind::Pd,
                    Ok(ipc::Controller::Smc) => ControllerKind::Smc,
                    Ok(ipc::Controller::Sosmcc) => ControllerKind::Sosmcc,
                    Err(e) => return Decision::Reject(ReasonCode::UnknownCommand, e.to_string()),
                };
                let law = self.joints[j].build(kind, self.period);
                Decision::Forward(
                    RtCommand::SetLaw { joint: j as u8, law, gain: None },
                    Some((j, self.joints[j].clone(), kind)),
                )
            }
            CommandKind::SetGains => {
                let j = match self.joint(cmd) {
                    Ok(j) => j,
                    Err((reason, text)) => return Decision::Reject(reason, text),
                };
                if cmd.gains().is_empty() {
                    return Decision::Reject(ReasonCode::OutOfBounds, "no gains given".into());
                }
                let mut next = self.joints[j].clone();
                let mut changed = None;
                for g in cmd.gains() {
                    let id = match g.id() {
                        Ok(id) => id,
                        Err(e) => return Decision::Reject(ReasonCode::UnknownCommand, e.to_string()),
                    };
                    if !g.value.is_finite() {
                        return Decision::Reject(
                            ReasonCode::NotFinite,
                            format!("{} = {} is not a finite number", id.name(), g.value),
                        );
                    }
                    let (lo, hi) = gain_bounds(id);
                    if g.value < lo || g.value > hi {
                        return Decision::Reject(
                            ReasonCode::OutOfBounds,
                            format!("{} = {} is outside [{lo}, {hi}]", id.name(), g.value),
                        );
                    }
                    let old = set_gain(&mut next, id, g.value);
                    changed = Some((id.to_raw(), old, g.value));
                }
                let report = check_sosmcc(&next.sosmcc_gains(), &CheckBounds::default());
                if let Some(c) = report.conditions.iter().find(|c| !c.holds) {
                    return Decision::Reject(
                        ReasonCode::GainCheckFailed,
                        format!("{} fails: {}", c.source, c.requirement),
                    );
                }
                let kind = self.active[j];
                let law = next.build(kind, self.period);
                Decision::Forward(RtCommand::SetLaw { joint: j as u8, law, gain: changed }, Some((j, next, kind)))
            }
        }
    }
}

/// Per-second status line, accumulated from the samples the bus thread publishes.
#[derive(Default)]
struct Status {
    squared_error: f64,
    n: u64,
    last_print: Option<Instant>,
}

impl Status {
    fn take(&mut self, s: &StateSample, no_rt: bool, start: Instant) {
        if let Some(j) = s.joints().first() {
            if j.is_trajectory_active() {
                self.squared_error += j.e1 * j.e1;
                self.n += 1;
            }
        }
        let now = Instant::now();
        if self.last_print.is_some_and(|t| now - t < Duration::from_secs(1)) {
            return;
        }
        self.last_print = Some(now);
        let j = s.joints().first().copied().unwrap_or_default();
        let rms = if self.n > 0 { (self.squared_error / self.n as f64).sqrt().to_degrees() } else { 0.0 };
        (self.squared_error, self.n) = (0.0, 0);
        let faults: Vec<&str> = (0..64).filter(|b| s.fault_bits & (1 << b) != 0).map(fault::name).collect();
        println!(
            "{}t={:7.1}s  q={:7.3}°  q_r={:7.3}°  rms(1s)={:.4}°  wake max={:.0}µs p99.9={:.0}µs  overruns={}  mode={}  faults={}",
            if no_rt { "[NO-RT] " } else { "" },
            start.elapsed().as_secs_f64(),
            j.q.to_degrees(),
            j.q_r[0].to_degrees(),
            rms,
            s.timing.wake_latency_ns.max as f64 / 1e3,
            s.timing.wake_latency_ns.p999 as f64 / 1e3,
            s.timing.overruns,
            s.mode().map_or("?", |m| m.name()),
            if faults.is_empty() { "none".to_string() } else { faults.join(",") }
        );
    }
}

#[allow(clippy::too_many_arguments)]
fn bus_thread(
    ns: Namespace,
    supervisor_timeout: Duration,
    mut desk: CommandDesk,
    no_rt: bool,
    shared: &Shared,
    mut states: Consumer<StateSample>,
    mut events: Consumer<Event>,
    mut requests: Producer<RtRequest>,
    mut replies: Consumer<RtReply>,
) -> Result<()> {
    let node = bus::create_node("exod")?;
    let state_pub = bus::open_state_publisher(&node, &ns)?;
    let events_pub = bus::open_events_publisher(&node, &ns)?;
    let server = bus::open_command_server(&node, &ns)?;
    let heartbeat = bus::open_heartbeat_subscriber(&node, &ns)?;
    shared.bus_ready.store(true, Ordering::Release);
    let mut last_heartbeat: Option<Instant> = None;
    let mut supervisor_lost_sent = false;
    let mut latest_mode = DaemonMode::Disabled;
    let mut started = Event::new(ipc::EventKind::DaemonStarted);
    started.code = ipc::PROTOCOL_VERSION;
    let _ = events_pub.send_copy(started);
    let mut pending: HashMap<u64, (bus::ActiveCommand, Option<Commit>)> = HashMap::new();
    let mut next_id = 1u64;
    let mut status = Status::default();
    let start = Instant::now();
    let mut faults_seen = 0u64;
    let mut last_fault_read = Instant::now();
    loop {
        let mut busy = false;
        if shared.warm.load(Ordering::Acquire) && last_fault_read.elapsed() > Duration::from_millis(200) {
            last_fault_read = Instant::now();
            if let Some(f) = minor_faults_of(shared.rt_tid.load(Ordering::Acquire)) {
                faults_seen = f.saturating_sub(shared.fault_base.load(Ordering::Acquire));
            }
        }
        while let Some(hb) = heartbeat.receive()? {
            if hb.healthy != 0 {
                last_heartbeat = Some(Instant::now());
                supervisor_lost_sent = false;
            }
        }
        if let Some(t) = last_heartbeat {
            let driving = matches!(latest_mode, DaemonMode::Enabled | DaemonMode::Stopping);
            if driving && !supervisor_lost_sent && t.elapsed() > supervisor_timeout {
                let origin = origin_bytes("exod-bus");
                supervisor_lost_sent =
                    requests.push(RtRequest { id: 0, command: RtCommand::SupervisorLost, origin }).is_ok();
            }
        }
        while let Some(mut s) = states.pop() {
            busy = true;
            latest_mode = s.mode().unwrap_or(DaemonMode::Fault);
            s.timing.minor_faults_in_loop = faults_seen;
            let _ = state_pub.send_copy(s);
            status.take(&s, no_rt, start);
        }
        while let Some(e) = events.pop() {
            busy = true;
            let _ = events_pub.send_copy(e);
        }
        while let Some(request) = server.receive()? {
            busy = true;
            let cmd: ipc::Command = *request;
            match desk.decide(&cmd, os::now_ns()) {
                Decision::Reject(reason, text) => {
                    let _ = request.send_copy(CommandReply::reject(cmd.request_id, reason, &text));
                }
                Decision::Forward(command, commit) => {
                    let id = next_id;
                    next_id += 1;
                    let mut origin = [0u8; ipc::ORIGIN_LEN];
                    origin.copy_from_slice(&cmd.origin);
                    if requests.push(RtRequest { id, command, origin }).is_err() {
                        let _ = request.send_copy(CommandReply::reject(
                            cmd.request_id,
                            ReasonCode::Busy,
                            "command queue full",
                        ));
                    } else {
                        pending.insert(id, (request, commit));
                    }
                }
            }
        }
        while let Some(r) = replies.pop() {
            busy = true;
            if let Some((request, commit)) = pending.remove(&r.id) {
                let client_id = request.request_id;
                let reply = if r.reason == ReasonCode::Ok {
                    if let Some((j, cfg, kind)) = commit {
                        desk.joints[j] = cfg;
                        desk.active[j] = kind;
                    }
                    let mut ok = CommandReply::accept(client_id);
                    ok.set_reason_text(r.text);
                    ok
                } else {
                    CommandReply::reject(client_id, r.reason, r.text)
                };
                let _ = request.send_copy(reply);
            }
        }
        if shared.rt_done.load(Ordering::Acquire) && !busy {
            // Anything still pending will never be answered by the control thread.
            for (_, (request, _)) in pending.drain() {
                let id = request.request_id;
                let _ = request.send_copy(CommandReply::reject(id, ReasonCode::WrongMode, "exod is shutting down"));
            }
            return Ok(());
        }
        if !busy {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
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

/// Run the daemon until a signal, `--duration`, or a fatal error.
pub fn run(opts: RunOptions) -> Result<RunStats> {
    let cfg = &opts.config;
    let lc = cfg.control_loop;
    if !opts.no_rt {
        if let Err(missing) = os::check_rt_privileges(lc.priority, LOCK_BYTES) {
            bail!("{missing}");
        }
        os::lock_memory().map_err(anyhow::Error::msg)?;
    } else {
        eprintln!("exod: --no-rt: ordinary scheduling, no memory locking; timing figures are not real-time");
    }
    install_signal_handlers()?;
    bus::init_logging();
    let ns = Namespace::new(cfg.ipc.prefix.clone())?;
    let cleaned = bus::cleanup_dead_nodes(bus::Config::global_config())?;
    if cleaned.cleaned > 0 {
        println!(
            "exod: removed the resources of {} dead iceoryx2 node(s) (a previous exod was killed?)",
            cleaned.cleaned
        );
    }

    let shared = Arc::new(Shared::default());
    let (state_tx, state_rx) = spsc::channel::<StateSample>(4096);
    let (event_tx, event_rx) = spsc::channel::<Event>(256);
    let (mut req_tx, req_rx) = spsc::channel::<RtRequest>(64);
    let (reply_tx, reply_rx) = spsc::channel::<RtReply>(64);
    if cfg.rig.auto_start {
        for command in [RtCommand::Enable, RtCommand::StartTrajectory] {
            let _ = req_tx.push(RtRequest { id: 0, command, origin: origin_bytes("auto_start") });
        }
    }
    let desk = CommandDesk {
        joints: cfg.joints.clone(),
        active: cfg.joints.iter().map(|j| j.controller.into()).collect(),
        period: lc.control_dt(),
        freshness: Freshness::new(cfg.ipc.command_max_age_s),
    };

    let supervisor_timeout = Duration::from_secs_f64(cfg.ipc.supervisor_timeout_s);
    let bus = {
        let shared = shared.clone();
        let no_rt = opts.no_rt;
        std::thread::Builder::new().name("exod-bus".into()).spawn(move || {
            bus_thread(ns, supervisor_timeout, desk, no_rt, &shared, state_rx, event_rx, req_tx, reply_rx)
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
    let rig = match build_rig(cfg) {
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
    let (priority, cpu, no_rt) = (lc.priority, lc.cpu.min(os::number_of_cpus() - 1), opts.no_rt);
    let overrun_limit = lc.overrun_limit;
    let rt = {
        let shared = shared.clone();
        std::thread::Builder::new().name("exod-rt".into()).spawn(move || -> Result<RunStats, String> {
            if !no_rt {
                os::set_fifo(priority)?;
                os::pin_to_cpu(cpu)?;
            }
            let stats = control_thread(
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
    let watchdog = sd_notify::watchdog_enabled();
    let mut last_cycles = 0;
    let mut last_ping = Instant::now();
    while !rt.is_finished() {
        if SIGNALLED.load(Ordering::Relaxed) && !shared.stop.swap(true, Ordering::Relaxed) {
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
        }
        if let Some(interval) = watchdog {
            // Fed only while the control thread makes progress.
            let cycles = shared.rt_cycles.load(Ordering::Relaxed);
            if cycles > last_cycles && last_ping.elapsed() >= interval / 4 {
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                last_ping = Instant::now();
                last_cycles = cycles;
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

    const NOW: u64 = 1_000_000_000_000; // exod's monotonic now, ns
    const MS: u64 = 1_000_000;

    fn desk() -> CommandDesk {
        let cfg = Config::default_config();
        CommandDesk {
            joints: cfg.joints.clone(),
            active: cfg.joints.iter().map(|j| j.controller.into()).collect(),
            period: cfg.control_loop.control_dt(),
            freshness: Freshness::new(cfg.ipc.command_max_age_s),
        }
    }

    fn cmd(kind: CommandKind, origin: &str, id: u64, issued_ns: u64) -> ipc::Command {
        ipc::Command::new(kind).with_origin(origin).with_request_id(id).with_issued_ns(issued_ns)
    }

    fn reason(d: Decision) -> Option<(ReasonCode, String)> {
        match d {
            Decision::Forward(..) => None,
            Decision::Reject(r, t) => Some((r, t)),
        }
    }

    #[test]
    fn a_fresh_command_is_forwarded() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1 << 32 | 1, NOW - MS), NOW)).is_none());
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1 << 32 | 2, NOW), NOW)).is_none());
        // Exactly at the limit (0.25 s) is still in time.
        assert!(reason(d.decide(&cmd(CommandKind::Disable, "monitor", 7, NOW - 250 * MS), NOW)).is_none());
    }

    #[test]
    fn a_stale_command_is_rejected_with_its_age() {
        let mut d = desk();
        let (r, text) = reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 1, NOW - 1_000 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("1000.0 ms ago") && text.contains("command_max_age_s"), "{text}");
        let (r, _) = reason(d.decide(&cmd(CommandKind::SetController, "m", 2, NOW - 251 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
    }

    #[test]
    fn an_unstamped_command_is_stale() {
        let mut d = desk();
        let (r, text) = reason(d.decide(&ipc::Command::new(CommandKind::Enable), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("not stamped"), "{text}");
    }

    #[test]
    fn a_command_from_the_future_is_rejected_beyond_the_tolerance() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "a", 1, NOW + FUTURE_TOLERANCE_NS), NOW)).is_none());
        let (r, text) = reason(d.decide(&cmd(CommandKind::Enable, "a", 2, NOW + 5 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Stale);
        assert!(text.contains("future"), "{text}");
    }

    #[test]
    fn a_replayed_request_id_is_rejected_even_if_fresh() {
        let mut d = desk();
        let c = cmd(CommandKind::Enable, "exoctl", 5 << 32 | 1, NOW - 10 * MS);
        assert!(reason(d.decide(&c, NOW)).is_none());
        let (r, text) = reason(d.decide(&c, NOW + MS)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        assert!(text.contains("already answered"), "{text}");
        // The same id with a newer stamp is still a replay.
        let (r, _) = reason(d.decide(&c.with_issued_ns(NOW), NOW + MS)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        // A rejected command's id is remembered too: a replay of it is refused as a replay.
        let mut bad = cmd(CommandKind::SetGains, "exoctl", 5 << 32 | 2, NOW).with_joint(0);
        bad.push_gain(ipc::GainId::K1, f64::NAN).unwrap();
        assert_eq!(reason(d.decide(&bad, NOW)).unwrap().0, ReasonCode::NotFinite);
        assert_eq!(reason(d.decide(&bad, NOW)).unwrap().0, ReasonCode::Replayed);
    }

    #[test]
    fn a_command_older_than_the_last_accepted_from_its_sender_is_a_replay() {
        let mut d = desk();
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "exoctl", 9 << 32 | 2, NOW - 5 * MS), NOW)).is_none());
        let (r, text) =
            reason(d.decide(&cmd(CommandKind::Disable, "exoctl", 9 << 32 | 1, NOW - 20 * MS), NOW)).unwrap();
        assert_eq!(r, ReasonCode::Replayed);
        assert!(text.contains("before the last command"), "{text}");
        // Another sender instance (another pid) with the same origin is ordered on its own, and
        // so is another origin.
        assert!(reason(d.decide(&cmd(CommandKind::Disable, "exoctl", 8 << 32 | 1, NOW - 20 * MS), NOW)).is_none());
        assert!(reason(d.decide(&cmd(CommandKind::Disable, "monitor", 9 << 32 | 1, NOW - 20 * MS), NOW)).is_none());
    }

    #[test]
    fn stop_is_never_refused_for_its_age_or_as_a_replay() {
        let mut d = desk();
        let stop = cmd(CommandKind::Stop, "exo-supervisor", 3, NOW - 10_000 * MS);
        for _ in 0..3 {
            assert!(reason(d.decide(&stop, NOW)).is_none());
        }
        assert!(reason(d.decide(&ipc::Command::new(CommandKind::Stop), NOW)).is_none());
    }

    #[test]
    fn the_memory_of_senders_is_bounded_and_forgotten_after_the_age_limit() {
        let mut d = desk();
        for i in 0..2000u64 {
            let c = cmd(CommandKind::Enable, &format!("s{i}"), 1, NOW);
            let r = reason(d.decide(&c, NOW));
            if i < MAX_SENDERS as u64 {
                assert!(r.is_none());
            } else {
                assert_eq!(r.unwrap().0, ReasonCode::Busy);
            }
        }
        assert_eq!(d.freshness.senders.len(), MAX_SENDERS);
        // A second later all of them are past the age limit and forgotten.
        let later = NOW + 1_000 * MS;
        assert!(reason(d.decide(&cmd(CommandKind::Enable, "new", 1, later), later)).is_none());
        assert_eq!(d.freshness.senders.len(), 1);
        // Many ids from one sender: the log stays bounded, ordering still catches old stamps.
        for n in 0..500u64 {
            let _ = d.decide(&cmd(CommandKind::Enable, "busy", n, later + n), later + n);
        }
        assert!(d.freshness.senders.values().all(|l| l.ids.len() <= MAX_IDS_PER_SENDER));
        assert_eq!(
            reason(d.decide(&cmd(CommandKind::Enable, "busy", 3, later + 3), later + 500)).unwrap().0,
            ReasonCode::Replayed
        );
    }
}
