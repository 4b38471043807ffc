//! The bus thread: owns the iceoryx2 node and ports and the command socket, publishes what the
//! control thread handed over (stamped with this exod's session id), passes commands through
//! the [`CommandPort`] (the sender's role, the [`CommandDesk`], the supervisor gate) and answers
//! them, watches the supervisor's heartbeat ([`SupervisorWatch`]: the status each sample
//! carries, the gate on motion, the stop when it is lost), turns the logger's status into
//! events, logs every event the control thread posts ([`super::journal`]) and prints the status
//! line. Ordinary scheduling: it may allocate, never waits for a
//! client, and the control thread never waits for it.

use super::command_port::{CommandPort, GainsStore};
use super::journal;
use super::logger_watch::{EventNumbers, LoggerWatch};
use super::Shared;
use crate::auth::Roles;
use crate::control_loop::{fault, origin_bytes, RtCommand, RtReply, RtRequest, Sender};
use crate::desk::CommandDesk;
use crate::rt::os;
use crate::supervision::{Driven, SupervisorWatch};
use anyhow::{Context, Result};
use exo_ipc_types::bus;
use exo_ipc_types::control::Server;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{self as ipc, DaemonMode, Event, Role, StateSample};
use rtrb::{Consumer, Producer};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// Minor faults of thread `tid` of this process, from /proc (read by another thread, so the
/// control thread makes no syscall for it).
fn minor_faults_of(tid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).ok()?;
    // Field 10 (minflt), counted after the ")" that ends the command name.
    stat.rsplit_once(')')?.1.split_whitespace().nth(7)?.parse().ok()
}

/// Per-second status line on stdout, accumulated from the samples the bus thread publishes: a
/// display for a terminal (`exod run --status-line`), not a log.
pub(super) struct Status {
    /// Whether to print it at all.
    enabled: bool,
    no_rt: bool,
    squared_error: f64,
    n: u64,
    last_print: Option<Instant>,
}

impl Status {
    pub(super) fn new(enabled: bool, no_rt: bool) -> Self {
        Status { enabled, no_rt, squared_error: 0.0, n: 0, last_print: None }
    }

    fn take(&mut self, s: &StateSample, start: Instant) {
        if !self.enabled {
            return;
        }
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
            if self.no_rt { "[NO-RT] " } else { "" },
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

/// Who this exod is on the bus: its domain, the session id in its lock, its roles, and where it
/// keeps the gains it accepts.
pub(super) struct Identity {
    pub domain: Domain,
    pub session: u64,
    pub roles: Roles,
    pub gains: GainsStore,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn bus_thread(
    identity: Identity,
    mut watch: SupervisorWatch,
    mut desk: CommandDesk,
    mut status: Status,
    shared: &Shared,
    mut states: Consumer<StateSample>,
    mut events: Consumer<Event>,
    mut requests: Producer<RtRequest>,
    mut replies: Consumer<RtReply>,
) -> Result<()> {
    let Identity { domain, session, roles, gains } = identity;
    let ns = domain.ns();
    let node = bus::create_node("exod", &domain)?;
    let state_pub = bus::open_state_publisher(&node, ns)?;
    let events_pub = bus::open_events_publisher(&node, ns)?;
    let heartbeat = bus::open_heartbeat_subscriber(&node, ns)?;
    let mut logger = LoggerWatch::open(&node, ns)?;
    // Every page of exod's segments now, so that no later first touch can meet a full file
    // system (a SIGBUS would end the process, control thread included).
    bus::reserve_segments(&domain)?;
    let socket = domain.socket_path();
    let server = Server::bind(&socket).with_context(|| format!("cannot listen on {}", socket.display()))?;
    let mut port = CommandPort::new(server, roles, gains);
    let mut numbers = EventNumbers::default();
    shared.bus_ready.store(true, Ordering::Release);
    let exod_uid = ipc::domain::effective_uid();
    // What exod did by itself carries its own uid; every event and sample its session.
    let stamp = |e: &mut Event| {
        e.session = session;
        if e.role == Role::Exod.to_raw() {
            e.sender_uid = exod_uid;
        }
    };
    let mut exod_sequence = 0u64;
    let mut started = Event::new(ipc::EventKind::DaemonStarted);
    started.code = ipc::PROTOCOL_VERSION;
    stamp(&mut started);
    journal::log_event(&started);
    let _ = events_pub.send_copy(started);
    let start = Instant::now();
    let mut faults_seen = 0u64;
    let mut last_fault_read = Instant::now();
    loop {
        shared.bus_rounds.fetch_add(1, Ordering::Release);
        let mut busy = false;
        if shared.warm.load(Ordering::Acquire) && last_fault_read.elapsed() > Duration::from_millis(200) {
            last_fault_read = Instant::now();
            if let Some(f) = minor_faults_of(shared.rt_tid.load(Ordering::Acquire)) {
                faults_seen = f.saturating_sub(shared.fault_base.load(Ordering::Acquire));
            }
        }
        while let Some(hb) = heartbeat.receive()? {
            watch.on_heartbeat(&hb, os::now_ns(), exod_sequence);
        }
        // Published in place: each sample is copied once, from its ring slot straight into
        // the loaned shared-memory sample (bench: `exo-bench ipc`, loan vs send_copy); what
        // the bus thread knows (the supervisor, the loop's page faults) is stamped on the loan.
        if let Ok(chunk) = states.read_chunk(states.slots()) {
            busy = busy || !chunk.is_empty();
            let (first, second) = chunk.as_slices();
            for s in first.iter().chain(second) {
                exod_sequence = s.sequence;
                let now = os::now_ns();
                let driven = if matches!(s.mode(), Ok(DaemonMode::Enabled | DaemonMode::Stopping) | Err(_)) {
                    Driven::ByLaw
                } else if s.joints().iter().any(|j| j.torque_command != 0.0) {
                    Driven::AfterFault
                } else {
                    Driven::No
                };
                if watch.loss_due(driven, now) {
                    let (supervisor, age_ms) = (watch.status(now).name(), watch.age_ns(now) as f64 / 1e6);
                    tracing::warn!(
                        supervisor,
                        age_ms = age_ms.round(),
                        fault = fault::name(fault::SUPERVISOR_LOST),
                        "the supervisor is not fresh while the drive is driven: stopping"
                    );
                    let origin = origin_bytes("exod-bus");
                    let lost = RtRequest { id: 0, command: RtCommand::SupervisorLost, origin, sender: Sender::EXOD };
                    if requests.push(lost).is_err() {
                        watch.loss_not_delivered();
                    }
                }
                shared.supervision_holds.store(watch.holds(driven, now), Ordering::Release);
                let stamp_state = |p: &mut StateSample| {
                    p.set_supervisor(watch.status(now));
                    p.supervisor_age_ns = watch.age_ns(now);
                    p.timing.minor_faults_in_loop = faults_seen;
                    p.session = session;
                };
                if let Ok(loan) = state_pub.loan_uninit() {
                    let mut sample = loan.write_payload(*s);
                    stamp_state(sample.payload_mut());
                    port.publish_state(sample.payload());
                    let _ = sample.send();
                } else {
                    let mut copy = *s;
                    stamp_state(&mut copy);
                    port.publish_state(&copy);
                }
                status.take(s, start);
            }
            chunk.commit_all();
        }
        while let Ok(mut e) = events.pop() {
            busy = true;
            numbers.control(&mut e);
            stamp(&mut e);
            emit(&e, &events_pub, &mut port);
        }
        if let Some(mut e) = logger.poll(os::now_ns(), |l| port.publish_logger_status(l)) {
            numbers.own(&mut e);
            stamp(&mut e);
            emit(&e, &events_pub, &mut port);
        }
        busy |= port.poll(&mut desk, &watch, &mut requests, &shared.rt_cycles) > 0;
        while let Ok(r) = replies.pop() {
            busy = true;
            if let Some(mut e) = port.on_reply(&r, &mut desk) {
                numbers.own(&mut e);
                stamp(&mut e);
                emit(&e, &events_pub, &mut port);
            }
        }
        if shared.rt_done.load(Ordering::Acquire) && !busy {
            port.shut_down();
            return Ok(());
        }
        if !busy {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

/// One event out: to the journal, to `exo/events`, to the command socket's subscribers.
fn emit(e: &Event, events_pub: &bus::EventPublisher, port: &mut CommandPort) {
    journal::log_event(e);
    let _ = events_pub.send_copy(*e);
    port.publish_event(e);
}
