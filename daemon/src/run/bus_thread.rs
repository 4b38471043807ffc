//! The bus thread: owns the iceoryx2 node and ports, publishes what the control thread handed
//! over, passes commands through the [`CommandDesk`], answers requests, watches the supervisor's
//! heartbeat ([`SupervisorWatch`]: the status each sample carries, the gate on motion, the stop
//! when it is lost), turns the logger's status into events and prints the status line. Ordinary
//! scheduling: it may allocate and block briefly, the control thread never waits for it.

use super::logger_watch::{EventNumbers, LoggerWatch};
use super::Shared;
use crate::control_loop::{fault, origin_bytes, RtCommand, RtReply, RtRequest};
use crate::desk::{CommandDesk, Commit, Decision};
use crate::rt::os;
use crate::supervision::SupervisorWatch;
use anyhow::Result;
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::{self as ipc, CommandReply, DaemonMode, Event, ReasonCode, StateSample};
use rtrb::{Consumer, Producer};
use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// Minor faults of thread `tid` of this process, from /proc (read by another thread, so the
/// control thread makes no syscall for it).
fn minor_faults_of(tid: i32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).ok()?;
    // Field 10 (minflt), counted after the ")" that ends the command name.
    stat.rsplit_once(')')?.1.split_whitespace().nth(7)?.parse().ok()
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
pub(super) fn bus_thread(
    ns: Namespace,
    mut watch: SupervisorWatch,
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
    let mut logger = LoggerWatch::open(&node, &ns)?;
    let mut numbers = EventNumbers::default();
    shared.bus_ready.store(true, Ordering::Release);
    let mut exod_sequence = 0u64;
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
                let driving = matches!(s.mode(), Ok(DaemonMode::Enabled | DaemonMode::Stopping) | Err(_))
                    || s.joints().iter().any(|j| j.torque_command != 0.0);
                if watch.loss_due(driving, now) {
                    eprintln!(
                        "exod: the supervisor is not fresh while the drive is driven ({}, newest heartbeat {:.0} ms old): \
                         stopping (fault {})",
                        watch.status(now).name(),
                        watch.age_ns(now) as f64 / 1e6,
                        fault::name(fault::SUPERVISOR_LOST)
                    );
                    let origin = origin_bytes("exod-bus");
                    if requests.push(RtRequest { id: 0, command: RtCommand::SupervisorLost, origin }).is_err() {
                        watch.loss_not_delivered();
                    }
                }
                shared.supervision_holds.store(watch.holds(driving, now), Ordering::Release);
                if let Ok(loan) = state_pub.loan_uninit() {
                    let mut sample = loan.write_payload(*s);
                    let published = sample.payload_mut();
                    published.set_supervisor(watch.status(now));
                    published.supervisor_age_ns = watch.age_ns(now);
                    published.timing.minor_faults_in_loop = faults_seen;
                    let _ = sample.send();
                }
                status.take(s, no_rt, start);
            }
            chunk.commit_all();
        }
        while let Ok(mut e) = events.pop() {
            busy = true;
            numbers.control(&mut e);
            let _ = events_pub.send_copy(e);
        }
        if let Some(mut e) = logger.poll(os::now_ns()) {
            numbers.own(&mut e);
            let _ = events_pub.send_copy(e);
        }
        while let Some(request) = server.receive()? {
            busy = true;
            let cmd: ipc::Command = *request;
            let now = os::now_ns();
            let decision = match desk.decide(&cmd, now) {
                Decision::Forward(command, commit) => match watch.refusal(&command, now) {
                    Some(text) => Decision::Reject(ReasonCode::SupervisorMissing, text),
                    None => Decision::Forward(command, commit),
                },
                refused => refused,
            };
            match decision {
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
        while let Ok(r) = replies.pop() {
            busy = true;
            if let Some((request, commit)) = pending.remove(&r.id) {
                let client_id = request.request_id;
                let reply = if r.reason == ReasonCode::Ok {
                    if let Some(commit) = commit {
                        desk.commit(commit);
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
