//! A fake exod for the clients' tests (feature `fake-daemon`; never in a shipped binary).
//!
//! [`FakeDaemon::spawn`] starts a thread that owns an iceoryx2 node in the given (isolated)
//! domain and, like exod, holds the prefix lock (with a session id stamped into every sample
//! and event), publishes a [`StateSample`] every period (default 1 ms, absolute deadlines),
//! publishes [`Event`]s, serves the command socket (commands, and the watched stream) and drains
//! the supervisor heartbeat. The
//! test drives it: pause/resume publishing, simulate an exod restart (new node, sequence back
//! to 1, a `daemon_started` event), alter samples with a mutator, and inspect the commands and
//! heartbeats it received.
//!
//! Command semantics (a small model of exod's): protocol mismatch (except for `stop` and
//! `disable`), unknown kind or controller, a joint that does not exist, and `all` for
//! `set_controller`/`set_gains` are rejected; `set_gains` with a non-finite
//! value is rejected with `not_finite`, with no gains with `out_of_bounds`; `enable` while the
//! mode is `fault` is rejected with `fault_active`; everything else is accepted. `enable` →
//! mode enabled, joints tracking; `disable`/`stop` → disabled; `reset_fault` clears
//! `fault_bits`; `set_controller` switches the joint; `start_exercise` sets the sample's
//! exercise running (no motion, no validation), `pause`/`resume`/`stop_exercise` move its state
//! (refused with `no_exercise` from the wrong one). Every command, accepted or not, is recorded.
//!
//! [`FakeLogger`] plays exo-logger's status publisher on `exo/logger-status`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use exo_ipc_types::bus::{self, UpdateConnections};
use exo_ipc_types::control::Server;
use exo_ipc_types::domain::{new_session_id, Domain, Holder};
use exo_ipc_types::{
    Command, CommandKind, CommandReply, Controller, DaemonMode, Event, EventKind, ExerciseState, JointMode,
    LoggerStatus, ReasonCode, StateSample, SupervisorHeartbeat, ALL_JOINTS, MAX_JOINTS, NO_JOINT, PROTOCOL_VERSION,
};

use crate::clock::monotonic_ns;

/// Changes each sample just before it is published.
pub type Mutator = Box<dyn FnMut(&mut StateSample) + Send>;

/// How the fake daemon starts.
#[derive(Debug, Clone)]
pub struct FakeOptions {
    /// Joints in each sample (1..=6).
    pub joint_count: u8,
    /// Publication period.
    pub period: Duration,
    /// Mode at start (and after a restart).
    pub initial_mode: DaemonMode,
    /// Whether samples are published from the start.
    pub publishing: bool,
    /// Stop publishing after this many samples (per session).
    pub max_samples: Option<u64>,
    /// Whether commands are answered (false: the server takes them and never replies).
    pub answer_commands: bool,
}

impl Default for FakeOptions {
    fn default() -> Self {
        FakeOptions {
            joint_count: 1,
            period: Duration::from_millis(1),
            initial_mode: DaemonMode::Disabled,
            publishing: true,
            max_samples: None,
            answer_commands: true,
        }
    }
}

#[derive(Default)]
struct Shared {
    stop: AtomicBool,
    publishing: AtomicBool,
    restart: AtomicBool,
    ready: AtomicBool,
    published: AtomicU64,
    last_sequence: AtomicU64,
    sessions: AtomicU64,
    commands: Mutex<Vec<Command>>,
    senders: Mutex<Vec<u32>>,
    session: AtomicU64,
    heartbeats: Mutex<Vec<SupervisorHeartbeat>>,
    logger_statuses: AtomicU64,
    mutator: Mutex<Option<Mutator>>,
    error: Mutex<Option<String>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Handle of a running fake daemon; dropping it stops the thread.
pub struct FakeDaemon {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    domain: Domain,
}

impl FakeDaemon {
    /// Starts the fake daemon in `domain` and waits until its ports exist. Panics (this is test
    /// code) if they cannot be created within 10 s.
    pub fn spawn(domain: &Domain, options: FakeOptions) -> FakeDaemon {
        let shared = Arc::new(Shared::default());
        shared.publishing.store(options.publishing, Ordering::SeqCst);
        let thread = {
            let shared = Arc::clone(&shared);
            let domain = domain.clone();
            std::thread::Builder::new()
                .name("fake-exod".into())
                .spawn(move || {
                    if let Err(e) = run(&domain, &options, &shared) {
                        *lock(&shared.error) = Some(e);
                        shared.ready.store(true, Ordering::SeqCst);
                    }
                })
                .expect("spawn fake exod")
        };
        let daemon = FakeDaemon { shared, thread: Some(thread), domain: domain.clone() };
        let start = Instant::now();
        while !daemon.shared.ready.load(Ordering::SeqCst) {
            assert!(start.elapsed() < Duration::from_secs(10), "fake exod did not come up");
            std::thread::sleep(Duration::from_millis(1));
        }
        if let Some(e) = lock(&daemon.shared.error).clone() {
            panic!("fake exod failed: {e}");
        }
        daemon
    }

    /// The domain it runs in.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// The session id of the current session (in its lock and every sample and event).
    pub fn session(&self) -> u64 {
        self.shared.session.load(Ordering::SeqCst)
    }

    /// Stops publishing state (the command socket keeps answering): a hung control loop.
    pub fn pause(&self) {
        self.shared.publishing.store(false, Ordering::SeqCst);
    }

    /// Resumes publishing.
    pub fn resume(&self) {
        self.shared.publishing.store(true, Ordering::SeqCst);
    }

    /// Simulates an exod restart: all ports and the node are dropped and created again, the
    /// sequence starts at 1 again, the mode is the initial one, a `daemon_started` event is
    /// published. Returns once the new session is up.
    pub fn restart(&self) {
        let sessions = self.sessions();
        self.shared.restart.store(true, Ordering::SeqCst);
        assert!(self.wait_until(Duration::from_secs(10), |d| d.sessions() > sessions), "fake exod did not restart");
    }

    /// Installs `f` to change every sample before it is published.
    pub fn set_mutator(&self, f: impl FnMut(&mut StateSample) + Send + 'static) {
        *lock(&self.shared.mutator) = Some(Box::new(f));
    }

    /// Removes the mutator.
    pub fn clear_mutator(&self) {
        *lock(&self.shared.mutator) = None;
    }

    /// Samples published so far (all sessions).
    pub fn published(&self) -> u64 {
        self.shared.published.load(Ordering::SeqCst)
    }

    /// Sequence number of the last published sample.
    pub fn last_sequence(&self) -> u64 {
        self.shared.last_sequence.load(Ordering::SeqCst)
    }

    /// Sessions started (1 after spawn, +1 per restart).
    pub fn sessions(&self) -> u64 {
        self.shared.sessions.load(Ordering::SeqCst)
    }

    /// Every command received so far, in order (`watch` included).
    pub fn commands(&self) -> Vec<Command> {
        lock(&self.shared.commands).clone()
    }

    /// The uid of the sender of each command in [`FakeDaemon::commands`], as the kernel
    /// reported it.
    pub fn command_senders(&self) -> Vec<u32> {
        lock(&self.shared.senders).clone()
    }

    /// Every heartbeat received so far, in order.
    pub fn heartbeats(&self) -> Vec<SupervisorHeartbeat> {
        lock(&self.shared.heartbeats).clone()
    }

    /// exo-logger statuses received so far (each handed on to the watchers, like exod does).
    pub fn logger_statuses(&self) -> u64 {
        self.shared.logger_statuses.load(Ordering::SeqCst)
    }

    /// Polls `cond` every 2 ms until it holds (true) or `timeout` passes (false).
    pub fn wait_until(&self, timeout: Duration, cond: impl Fn(&FakeDaemon) -> bool) -> bool {
        let start = Instant::now();
        loop {
            if cond(self) {
                return true;
            }
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Stops the thread and drops its node.
    pub fn shutdown(mut self) {
        self.stop_thread();
    }

    fn stop_thread(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for FakeDaemon {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

/// A fake exo-logger status publisher: a thread that publishes the status set with
/// [`FakeLogger::set`] every 10 ms and updates its connections every millisecond (so a late
/// subscriber gets the latest at once), like exo-logger. Dropping it stops the thread.
pub struct FakeLogger {
    status: Arc<Mutex<LoggerStatus>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl FakeLogger {
    /// Starts publishing `status` in `domain`; returns once the publisher exists.
    pub fn spawn(domain: &Domain, status: LoggerStatus) -> FakeLogger {
        let shared = Arc::new(Mutex::new(status));
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready) = std::sync::mpsc::channel();
        let thread = {
            let (domain, shared, stop) = (domain.clone(), Arc::clone(&shared), Arc::clone(&stop));
            std::thread::spawn(move || {
                let node = bus::create_node("fake-exo-logger", &domain).expect("fake logger node");
                let publisher = bus::open_logger_status_publisher(&node, domain.ns()).expect("fake logger publisher");
                let _ = ready_tx.send(());
                let mut n = 0u64;
                while !stop.load(Ordering::SeqCst) {
                    if n.is_multiple_of(10) {
                        let mut s = *lock(&shared);
                        s.sequence = n / 10 + 1;
                        s.monotonic_ns = monotonic_ns();
                        let _ = publisher.send_copy(s);
                    }
                    let _ = publisher.update_connections();
                    n += 1;
                    std::thread::sleep(Duration::from_millis(1));
                }
            })
        };
        let _ = ready.recv();
        FakeLogger { status: shared, stop, thread: Some(thread) }
    }

    /// Publishes `status` from now on.
    pub fn set(&self, status: LoggerStatus) {
        *lock(&self.status) = status;
    }
}

impl Drop for FakeLogger {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The state of one fake exod session.
struct Model {
    sample: StateSample,
    event_sequence: u64,
    session: u64,
}

impl Model {
    fn new(options: &FakeOptions, session: u64) -> Model {
        let mut sample = StateSample::new();
        sample.session = session;
        sample.joint_count = options.joint_count.clamp(1, MAX_JOINTS as u8);
        sample.set_mode(options.initial_mode);
        sample.set_no_rt(true);
        for j in sample.joints_mut() {
            j.set_controller(Controller::Sosmcc);
            j.set_mode(if options.initial_mode == DaemonMode::Enabled {
                JointMode::Tracking
            } else {
                JointMode::Disabled
            });
        }
        Model { sample, event_sequence: 0, session }
    }

    /// The sample of control cycle `cycle`: a slow sine around 20° like the paper's knee
    /// reference. Like exod, the timestamp is the cycle's scheduled start.
    fn next_sample(&mut self, cycle: u64, period: Duration, start_ns: u64) -> StateSample {
        let s = &mut self.sample;
        s.sequence += 1;
        s.cycle = cycle;
        s.monotonic_ns = start_ns + cycle * period.as_nanos() as u64;
        s.timing.cycles = cycle;
        s.timing.wake_latency_ns.p50 = 8_000;
        s.timing.wake_latency_ns.p99 = 15_000;
        s.timing.wake_latency_ns.p999 = 21_000;
        s.timing.wake_latency_ns.max = 42_000;
        s.timing.compute_ns.p50 = 4_000;
        s.timing.compute_ns.max = 9_000;
        let t = cycle as f64 * period.as_secs_f64();
        let d = 1f64.to_radians();
        for (i, j) in s.joints_mut().iter_mut().enumerate() {
            let phase = i as f64 * 0.3;
            let w = 0.5;
            j.q_r = [
                20.0 * d * (w * t - 0.5 * std::f64::consts::PI + phase).sin() + 20.0 * d,
                20.0 * d * w * (w * t - 0.5 * std::f64::consts::PI + phase).cos(),
                0.0,
                0.0,
                0.0,
            ];
            j.q = j.q_r[0] - 0.05 * d;
            j.e1 = j.q_r[0] - j.q;
            j.theta = j.q + 0.02;
            j.x2_hat = j.q_r[1];
            j.torque_command = 114.59 * 0.02;
            j.z0_hat = 0.1 * (t).sin();
            j.eta0_hat = 0.05 * (t).cos();
            j.s = 0.001;
        }
        *s
    }

    fn event(
        &mut self,
        kind: EventKind,
        joint: u8,
        code: u32,
        (old, new): (f64, f64),
        origin: &str,
        reason: &str,
    ) -> Event {
        self.event_sequence += 1;
        let mut e = Event::new(kind);
        e.sequence = self.event_sequence;
        e.session = self.session;
        e.monotonic_ns = monotonic_ns();
        e.joint = joint;
        e.code = code;
        e.old_value = old;
        e.new_value = new;
        e.set_origin(origin);
        e.set_reason(reason);
        e
    }

    fn joints_addressed(&self, joint: u8) -> Option<std::ops::Range<usize>> {
        let n = usize::from(self.sample.joint_count);
        if joint == ALL_JOINTS {
            Some(0..n)
        } else if usize::from(joint) < n {
            Some(usize::from(joint)..usize::from(joint) + 1)
        } else {
            None
        }
    }

    fn set_mode(&mut self, mode: DaemonMode, origin: &str, events: &mut Vec<Event>) {
        let old = self.sample.mode;
        if old != mode.to_raw() {
            self.sample.set_mode(mode);
            events.push(self.event(
                EventKind::ModeChanged,
                NO_JOINT,
                0,
                (f64::from(old), f64::from(mode.to_raw())),
                origin,
                mode.name(),
            ));
        }
    }

    /// exod's command handling, in miniature.
    fn handle(&mut self, cmd: &Command, events: &mut Vec<Event>) -> CommandReply {
        let id = cmd.request_id;
        let origin = cmd.origin_lossy().into_owned();
        let reject = |code: ReasonCode, text: &str| CommandReply::reject(id, code, text);
        let toward_safety = matches!(cmd.kind(), Ok(CommandKind::Stop | CommandKind::Disable));
        if !toward_safety && !cmd.has_current_protocol() {
            return reject(ReasonCode::ProtocolMismatch, "protocol version differs");
        }
        let kind = match cmd.kind() {
            Ok(k) => k,
            Err(e) => return reject(ReasonCode::UnknownCommand, &e.to_string()),
        };
        let one_law = matches!(kind, CommandKind::SetController | CommandKind::SetGains);
        if one_law && cmd.joint == ALL_JOINTS {
            return reject(ReasonCode::BadJoint, "one joint's law: give its index, not all");
        }
        let Some(joints) = self.joints_addressed(cmd.joint) else {
            return reject(ReasonCode::BadJoint, &format!("no joint {}", cmd.joint));
        };
        let reply = match kind {
            CommandKind::Enable => {
                if self.sample.mode == DaemonMode::Fault.to_raw() {
                    return reject(ReasonCode::FaultActive, "reset the fault first");
                }
                for j in &mut self.sample.joints[joints] {
                    j.set_mode(JointMode::Tracking);
                }
                self.set_mode(DaemonMode::Enabled, &origin, events);
                CommandReply::accept(id)
            }
            CommandKind::Disable | CommandKind::Stop => {
                for j in &mut self.sample.joints[joints] {
                    j.set_mode(JointMode::Disabled);
                    j.set_trajectory_active(false);
                }
                if self.sample.joints().iter().all(|j| j.mode == JointMode::Disabled.to_raw())
                    && self.sample.mode != DaemonMode::Fault.to_raw()
                {
                    self.set_mode(DaemonMode::Disabled, &origin, events);
                }
                CommandReply::accept(id)
            }
            CommandKind::SetController => match cmd.controller() {
                Err(e) => return reject(ReasonCode::UnknownCommand, &e.to_string()),
                Ok(c) => {
                    for i in joints {
                        let old = self.sample.joints[i].controller;
                        self.sample.joints[i].set_controller(c);
                        let e = self.event(
                            EventKind::ControllerChanged,
                            i as u8,
                            0,
                            (f64::from(old), f64::from(c.to_raw())),
                            &origin,
                            c.name(),
                        );
                        events.push(e);
                    }
                    CommandReply::accept(id)
                }
            },
            CommandKind::SetGains => {
                if cmd.gains().is_empty() {
                    return reject(ReasonCode::OutOfBounds, "no gains given");
                }
                for g in cmd.gains() {
                    if g.id().is_err() {
                        return reject(ReasonCode::UnknownCommand, &format!("unknown gain id {}", g.id));
                    }
                    if !g.value.is_finite() {
                        return reject(ReasonCode::NotFinite, "gain value is not finite");
                    }
                }
                for g in cmd.gains() {
                    let e = self.event(
                        EventKind::ParameterChanged,
                        cmd.joint,
                        u32::from(g.id),
                        (0.0, g.value),
                        &origin,
                        "set_gains",
                    );
                    events.push(e);
                }
                CommandReply::accept(id)
            }
            CommandKind::StartTrajectory | CommandKind::StopTrajectory => {
                for j in &mut self.sample.joints[joints] {
                    j.set_trajectory_active(kind == CommandKind::StartTrajectory);
                }
                CommandReply::accept(id)
            }
            CommandKind::Watch | CommandKind::SaveGains | CommandKind::StartIdentification => CommandReply::accept(id),
            CommandKind::StartExercise => {
                let x = &mut self.sample.exercise;
                x.state = ExerciseState::Running.to_raw();
                x.joint = cmd.joint;
                x.envelope_active = 1;
                x.repetitions_done = 0;
                x.repetitions_total = cmd.exercise.repetitions;
                x.profile = cmd.exercise.profile;
                x.envelope = cmd.exercise.envelope;
                // exod's record of it: the state change, then the session (patient, protocol).
                let running = f64::from(ExerciseState::Running.to_raw());
                let started = self.event(EventKind::ExerciseChanged, cmd.joint, 0, (0.0, running), &origin, "started");
                events.push(started);
                let x = &cmd.exercise;
                let reason = exo_ipc_types::exercise_session_reason(x);
                let session = self.event(
                    EventKind::ExerciseSession,
                    cmd.joint,
                    x.repetitions,
                    (x.from_rad, x.to_rad),
                    &origin,
                    &reason,
                );
                events.push(session);
                CommandReply::accept(id)
            }
            CommandKind::PauseExercise | CommandKind::ResumeExercise | CommandKind::StopExercise => {
                let (from, to) = match kind {
                    CommandKind::PauseExercise => (ExerciseState::Running, ExerciseState::Paused),
                    CommandKind::ResumeExercise => (ExerciseState::Paused, ExerciseState::Running),
                    _ if self.sample.exercise.state == ExerciseState::Paused.to_raw() => {
                        (ExerciseState::Paused, ExerciseState::Stopped)
                    }
                    _ => (ExerciseState::Running, ExerciseState::Stopped),
                };
                if self.sample.exercise.state != from.to_raw() {
                    return reject(ReasonCode::NoExercise, &format!("no exercise {}", from.name()));
                }
                self.sample.exercise.state = to.to_raw();
                let (x, values) = (self.sample.exercise, (f64::from(from.to_raw()), f64::from(to.to_raw())));
                let reason = match to {
                    ExerciseState::Paused => "paused",
                    ExerciseState::Running => "resumed",
                    _ => "stopped",
                };
                let e = self.event(EventKind::ExerciseChanged, x.joint, x.repetitions_done, values, &origin, reason);
                events.push(e);
                CommandReply::accept(id)
            }
            // Gains are exod's (the desk's); a fake has none to tell.
            CommandKind::GetGains => reject(ReasonCode::UnknownCommand, "the fake exod keeps no gains"),
            CommandKind::ResetFault => {
                self.sample.fault_bits = 0;
                if self.sample.mode == DaemonMode::Fault.to_raw() {
                    self.set_mode(DaemonMode::Disabled, &origin, events);
                }
                CommandReply::accept(id)
            }
        };
        reply
    }
}

/// One session: the prefix lock, node, ports and command socket, until stop or restart is
/// requested.
fn session(domain: &Domain, options: &FakeOptions, shared: &Shared) -> Result<bool, String> {
    let session_id = new_session_id();
    let _lock = domain.lock_prefix(&Holder::this_process(session_id)).map_err(|e| e.to_string())?;
    shared.session.store(session_id, Ordering::SeqCst);
    let ns = domain.ns();
    let node = bus::create_node("fake-exod", domain).map_err(|e| e.to_string())?;
    let state = bus::open_state_publisher(&node, ns).map_err(|e| e.to_string())?;
    let events = bus::open_events_publisher(&node, ns).map_err(|e| e.to_string())?;
    let mut server = Server::bind(&domain.socket_path()).map_err(|e| e.to_string())?;
    let heartbeat = bus::open_heartbeat_subscriber(&node, ns).map_err(|e| e.to_string())?;
    let (logger, _) = bus::open_logger_status_subscriber(&node, ns).map_err(|e| e.to_string())?;
    let mut latest_logger: Option<LoggerStatus> = None;
    let mut model = Model::new(options, session_id);
    let started = model.event(EventKind::DaemonStarted, NO_JOINT, PROTOCOL_VERSION, (0.0, 0.0), "exod", "fake exod");
    let _ = events.send_copy(started);
    shared.sessions.fetch_add(1, Ordering::SeqCst);
    shared.ready.store(true, Ordering::SeqCst);

    let mut next = Instant::now();
    let start_ns = monotonic_ns();
    let mut cycle = 0u64;
    let mut session_published = 0u64;
    let mut pending_events = Vec::new();
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Ok(false);
        }
        if shared.restart.swap(false, Ordering::SeqCst) {
            return Ok(true);
        }
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        }
        next += options.period;
        cycle += 1;
        // Far behind (the test machine stalled): skip the missed cycles instead of bursting.
        let now = Instant::now();
        if now > next + Duration::from_millis(200) {
            let behind = (now - next).as_nanos() / options.period.as_nanos().max(1);
            cycle += behind as u64;
            next = now;
        }

        let under_limit = options.max_samples.is_none_or(|m| session_published < m);
        if shared.publishing.load(Ordering::SeqCst) && under_limit {
            let mut sample = model.next_sample(cycle, options.period, start_ns);
            if let Some(f) = lock(&shared.mutator).as_mut() {
                f(&mut sample);
            }
            if state.send_copy(sample).is_ok() {
                session_published += 1;
                shared.published.fetch_add(1, Ordering::SeqCst);
                shared.last_sequence.store(sample.sequence, Ordering::SeqCst);
            }
            server.publish_state(&sample);
        }

        while let Ok(Some(l)) = logger.receive() {
            latest_logger = Some(*l);
            server.publish_logger_status(&l);
            shared.logger_statuses.fetch_add(1, Ordering::SeqCst);
        }
        server.poll(|server, conn, cmd| {
            lock(&shared.commands).push(cmd);
            lock(&shared.senders).push(server.peer(conn).map_or(u32::MAX, |p| p.uid));
            let reply = model.handle(&cmd, &mut pending_events);
            if !reply.is_accepted() {
                let code = u32::from(reply.reason_code);
                let e = model.event(
                    EventKind::CommandRejected,
                    cmd.joint,
                    code,
                    (0.0, 0.0),
                    &cmd.origin_lossy(),
                    &reply.reason_text_lossy(),
                );
                pending_events.push(e);
            }
            if cmd.kind() == Ok(CommandKind::Watch) {
                server.watch(conn);
            }
            if options.answer_commands {
                server.reply(conn, &reply);
                if let (Ok(CommandKind::Watch), Some(l)) = (cmd.kind(), &latest_logger) {
                    server.send_logger_status(conn, l);
                }
            }
        });
        for e in pending_events.drain(..) {
            let _ = events.send_copy(e);
            server.publish_event(&e);
        }

        while let Ok(Some(hb)) = heartbeat.receive() {
            let mut all = lock(&shared.heartbeats);
            if all.len() < 100_000 {
                all.push(*hb);
            }
        }
    }
}

fn run(domain: &Domain, options: &FakeOptions, shared: &Shared) -> Result<(), String> {
    domain.prepare().map_err(|e| e.to_string())?;
    while session(domain, options, shared)? {}
    Ok(())
}
