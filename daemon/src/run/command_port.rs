//! The bus thread's end of exod's command socket: every command from every client arrives
//! here with the kernel's word on its sender, is authorized by role ([`crate::auth`]), passed
//! through the [`CommandDesk`] and the supervisor gate ([`SupervisorWatch::refusal`]) and handed
//! to the control thread (a command must pass all three); the reply goes back on the
//! sender's connection. Watching connections get the state (100 Hz), every event and
//! exo-logger's status. One reply per command, in the order each connection sent them: a
//! connection whose command waits for the control thread is not read until its reply is out
//! ([`Server::hold`]), so a later command answered at once cannot overtake it.
//!
//! Every verdict is logged with the sender (uid, pid, the role it held, the origin label), the
//! command and the reason: a refusal as a warning, an acceptance as info (watch and get-gains
//! requests at debug: every `exoctl status` and `exoctl get-gains` sends one). A get-gains is
//! answered at once from the desk, which holds what the control thread accepted: one
//! `JointGains` per joint asked for, then the reply.
//!
//! Nothing here waits for a client: the socket is non-blocking, each poll takes a bounded
//! number of packets per connection, and a client whose queue is full loses packets
//! (`exo_ipc_types::control::Server`).

use crate::auth::Roles;
use crate::control_loop::GainChanges;
use crate::control_loop::{RtCommand, RtReply, RtRequest, Sender};
use crate::desk::{CommandDesk, Commit, Decision};
use crate::gains_file;
use crate::rt::os;
use crate::supervision::SupervisorWatch;
use exo_control::ControllerKind;
use exo_ipc_types::control::{ConnId, Server, LOGGER_STATUS_FRESH_MS};
use exo_ipc_types::{
    exercise_session_reason, CommandKind, CommandReply, Event, EventKind, ExerciseSpec, LoggerStatus, ReasonCode, Role,
    StateSample, NO_JOINT,
};
use rtrb::Producer;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A command forwarded to the control thread, waiting for its reply.
struct Pending {
    conn: ConnId,
    client_id: u64,
    commit: Option<Commit>,
    who: Who,
    /// A gain change: its joint, law and gains, for the audit trail once accepted.
    audit: Option<(u8, ControllerKind, GainChanges)>,
    /// A stop: the cycle in progress when it was queued for the control thread.
    stop: Option<u64>,
    /// An exercise: its joint and spec, for its session event once accepted.
    exercise: Option<(u8, ExerciseSpec)>,
    /// Who sent it, for the events recorded at its reply.
    sender: (Sender, [u8; exo_ipc_types::ORIGIN_LEN]),
}

/// A command and its sender, as the log names them.
struct Who {
    command: &'static str,
    uid: u32,
    pid: u32,
    role: &'static str,
    origin: String,
    joint: u8,
}

/// Where exod keeps the gains: the gains file and its audit trail.
pub(super) struct GainsStore {
    /// `state_dir/gains.toml`.
    pub file: PathBuf,
    /// `state_dir/gains-audit.log`.
    pub audit: PathBuf,
}

impl GainsStore {
    /// Writes the desk's gains to the gains file; the reply's text or the refusal.
    fn save(&self, desk: &CommandDesk, who: &Who) -> Result<String, String> {
        let header = format!(
            "exod's gains, saved by uid {} (role {}, {}) at {}.\nLoaded over the configuration's at every \
             start and checked like it; remove this file to return to the configuration's gains.",
            who.uid,
            who.role,
            who.origin,
            exo_log::utc::now_rfc3339()
        );
        let text = gains_file::render(desk.joints(), &header);
        match gains_file::write_atomically(&self.file, &text) {
            Ok(()) => Ok(format!("saved to {}", self.file.display())),
            Err(e) => Err(format!("cannot write {}: {e}", self.file.display())),
        }
    }

    /// Appends one line per accepted gain change to the audit trail.
    fn audit(&self, who: &Who, (joint, law, gains): &(u8, ControllerKind, GainChanges)) {
        let at = exo_log::utc::now_rfc3339();
        let mut lines = String::new();
        for g in gains.as_slice() {
            let name = exo_ipc_types::GainId::from_raw(g.id).map_or("?", |id| id.name());
            lines += &format!(
                "{at} uid={} role={} origin={:?} joint={joint} law={} {name} {:?} -> {:?}\n",
                who.uid,
                who.role,
                who.origin,
                law.name(),
                g.old,
                g.new
            );
        }
        if let Err(e) = gains_file::append_audit(&self.audit, &lines) {
            tracing::error!(path = %self.audit.display(), "cannot append to the gains audit trail: {e}");
        }
    }
}

impl Who {
    fn refused(&self, reason: ReasonCode, text: &str) {
        let Who { command, uid, pid, role, ref origin, joint } = *self;
        let reason = reason.name();
        tracing::warn!(command, uid, pid, role, origin, joint, reason, text, "command refused");
    }

    fn accepted(&self, text: &str) {
        let Who { command, uid, pid, role, ref origin, joint } = *self;
        tracing::info!(command, uid, pid, role, origin, joint, text, "command accepted");
    }
}

/// The command socket with its authorization and the commands in flight.
pub(super) struct CommandPort {
    server: Server,
    store: GainsStore,
    roles: Roles,
    pending: HashMap<u64, Pending>,
    next_id: u64,
    /// exo-logger's latest status and when it came, for a new watcher.
    logger: Option<(LoggerStatus, Instant)>,
}

impl CommandPort {
    pub(super) fn new(server: Server, roles: Roles, store: GainsStore) -> Self {
        CommandPort { server, store, roles, pending: HashMap::new(), next_id: 1, logger: None }
    }

    /// Takes what clients sent: authorizes each command, lets the desk decide and the supervisor
    /// gate refuse motion, forwards it to the control thread (or answers at once). Returns the
    /// number of commands taken.
    pub(super) fn poll(
        &mut self,
        desk: &mut CommandDesk,
        supervisor: &SupervisorWatch,
        requests: &mut Producer<RtRequest>,
        cycles_done: &AtomicU64,
    ) -> usize {
        let CommandPort { server, store, roles, pending, next_id, logger } = self;
        let fresh = Duration::from_millis(LOGGER_STATUS_FRESH_MS);
        let logger = (*logger).filter(|(_, at)| at.elapsed() < fresh).map(|(l, _)| l);
        server.poll(|server, conn, cmd| {
            let Some(peer) = server.peer(conn).cloned() else { return };
            let mut who = Who {
                command: "unknown",
                uid: peer.uid,
                pid: peer.pid,
                role: "none",
                origin: cmd.origin_lossy().into_owned(),
                joint: cmd.joint,
            };
            let reject = |server: &mut Server, who: &Who, reason, text: &str| {
                who.refused(reason, text);
                server.reply(conn, &CommandReply::reject(cmd.request_id, reason, text));
            };
            let Ok(kind) = cmd.kind() else {
                let text = format!("unknown command kind {}", cmd.kind);
                return reject(server, &who, ReasonCode::UnknownCommand, &text);
            };
            who.command = kind.name();
            let role = match roles.authorize(&peer, kind) {
                Ok(role) => role,
                Err(text) => return reject(server, &who, ReasonCode::NotAuthorized, &text),
            };
            who.role = role.name();
            if kind == CommandKind::Watch {
                tracing::debug!(uid = peer.uid, pid = peer.pid, role = who.role, "watching");
                server.watch(conn);
                server.reply(conn, &CommandReply::accept(cmd.request_id));
                if let Some(l) = &logger {
                    server.send_logger_status(conn, l);
                }
                return;
            }
            let now = os::now_ns();
            let decision = match desk.decide(&cmd, now) {
                Decision::Forward(command, commit) => match supervisor.refusal(&command, now) {
                    Some(text) => Decision::Reject(ReasonCode::SupervisorMissing, text),
                    None => Decision::Forward(command, commit),
                },
                refused => refused,
            };
            match decision {
                Decision::Reject(reason, text) => reject(server, &who, reason, &text),
                Decision::Gains(joints) => {
                    // Read access, asked for by every `exoctl get-gains`: debug, like watch.
                    tracing::debug!(uid = peer.uid, pid = peer.pid, role = who.role, joint = cmd.joint, "gains read");
                    for g in &joints {
                        server.send_gains(conn, g);
                    }
                    server.reply(conn, &CommandReply::accept(cmd.request_id));
                }
                Decision::Save => match store.save(desk, &who) {
                    Ok(text) => {
                        who.accepted(&text);
                        let mut ok = CommandReply::accept(cmd.request_id);
                        ok.set_reason_text(&text);
                        server.reply(conn, &ok);
                    }
                    Err(text) => reject(server, &who, ReasonCode::StorageFailed, &text),
                },
                Decision::Forward(command, commit) => {
                    // The supervisor's stop, recognised by its role: a latched protective stop.
                    let command = match command {
                        RtCommand::Stop if role == Role::Supervisor => RtCommand::ProtectiveStop,
                        c => c,
                    };
                    let id = *next_id;
                    *next_id += 1;
                    let sender = Sender { uid: peer.uid, role };
                    let audit = match &command {
                        RtCommand::SetLaw { joint, law, gains } if !gains.as_slice().is_empty() => {
                            Some((*joint, law.kind(), *gains))
                        }
                        _ => None,
                    };
                    let is_stop = matches!(command, RtCommand::Stop | RtCommand::ProtectiveStop);
                    if requests.push(RtRequest { id, command, origin: cmd.origin, sender }).is_err() {
                        reject(server, &who, ReasonCode::Busy, "command queue full");
                    } else {
                        // Read after the push: the cycle in progress (or next) when it was queued.
                        let arrived = cycles_done.load(Ordering::Acquire) + 1;
                        let stop = is_stop.then_some(arrived);
                        let exercise = (kind == CommandKind::StartExercise).then_some((cmd.joint, cmd.exercise));
                        // Its reply comes later: the connection's next command, which may be
                        // answered at once, must not overtake it.
                        server.hold(conn);
                        let sender = (sender, cmd.origin);
                        let p = Pending { conn, client_id: cmd.request_id, commit, who, audit, stop, exercise, sender };
                        pending.insert(id, p);
                    }
                }
            }
        })
    }

    /// The control thread answered request `r`: commit the desk's change if accepted, reply.
    /// A stop's reply, or an exercise's acceptance, gives exod's record of it: the
    /// [`EventKind::StopTaken`] or [`EventKind::ExerciseSession`] event to publish.
    pub(super) fn on_reply(&mut self, r: &RtReply, desk: &mut CommandDesk) -> Option<Event> {
        let p = self.pending.remove(&r.id)?;
        let event = |kind, joint, code, values: (f64, f64)| {
            let mut e = Event::new(kind);
            (e.joint, e.code, e.monotonic_ns) = (joint, code, os::now_ns());
            (e.old_value, e.new_value) = values;
            let (sender, origin) = p.sender;
            (e.role, e.sender_uid, e.origin) = (sender.role.to_raw(), sender.uid, origin);
            e
        };
        let stop = p.stop.map(|arrived| {
            event(
                EventKind::StopTaken,
                NO_JOINT,
                u32::from(CommandKind::Stop.to_raw()),
                (arrived as f64, r.cycle as f64),
            )
        });
        let session = p.exercise.filter(|_| r.reason == ReasonCode::Ok).map(|(joint, x)| {
            let mut e = event(EventKind::ExerciseSession, joint, x.repetitions, (x.from_rad, x.to_rad));
            e.set_reason(&exercise_session_reason(&x));
            e
        });
        let reply = if r.reason == ReasonCode::Ok {
            if let Some(commit) = p.commit {
                desk.commit(commit);
            }
            if let Some(audit) = &p.audit {
                self.store.audit(&p.who, audit);
            }
            let mut ok = CommandReply::accept(p.client_id);
            ok.set_reason_text(r.text);
            p.who.accepted(r.text);
            ok
        } else {
            p.who.refused(r.reason, r.text);
            CommandReply::reject(p.client_id, r.reason, r.text)
        };
        self.server.reply(p.conn, &reply);
        self.server.release(p.conn);
        stop.or(session)
    }

    /// Streams `s` to the watchers that are due one.
    pub(super) fn publish_state(&mut self, s: &StateSample) {
        self.server.publish_state(s);
    }

    /// Keeps exo-logger's status `l` for new watchers and streams it to every watcher.
    pub(super) fn publish_logger_status(&mut self, l: &LoggerStatus) {
        self.logger = Some((*l, Instant::now()));
        self.server.publish_logger_status(l);
    }

    /// Streams `e` to every watcher.
    pub(super) fn publish_event(&mut self, e: &Event) {
        self.server.publish_event(e);
    }

    /// exod is going: whatever is still pending will never be answered by the control thread.
    pub(super) fn shut_down(&mut self) {
        for (_, p) in self.pending.drain() {
            p.who.refused(ReasonCode::WrongMode, "exod is shutting down");
            self.server
                .reply(p.conn, &CommandReply::reject(p.client_id, ReasonCode::WrongMode, "exod is shutting down"));
        }
    }
}
