//! The recording loop of `exo-logger record`.
//!
//! One thread: every millisecond it drains the state subscriber (buffer 4096 ≈ 4 s at
//! 1 kHz, so nothing is lost unless the logger stalls for seconds) and the event subscriber,
//! writes everything with gap/restart records before the samples they concern, writes a
//! discontinuity record after 1 s of silence, closes the current chunk every 100 ms, fdatasyncs
//! as the [`SyncPolicy`] says, rotates files by size and age and applies the [`Retention`]. The
//! subscribers stay open across exod restarts: iceoryx2 connects a restarted exod's publisher
//! to them, and the sequence going back marks the new session. Only samples and events of the
//! exod holding the prefix lock are recorded ([`SessionGate`]); others are counted in a
//! `foreign` gap record. When `stop` is set (SIGTERM/SIGINT) it drains once more, then finishes
//! the file.
//!
//! **Degraded mode.** A write error (disk full, I/O error) does not end the recording: the file
//! is cut back to its last complete chunk, and the logger keeps receiving. It counts every state
//! sample it cannot write, keeps events and gap records in memory (up to
//! [`RecordConfig::max_pending`]), and every [`RecordConfig::check_interval`] tries a new file
//! once the file system has [`RESUME_FREE_BYTES`] free. The new file starts with the kept
//! records and a `dropped` record saying how many samples are missing. Its health goes out on
//! `exo/logger-status` at once and every second, for exod, the supervisor, `exoctl status` and
//! exo-monitor.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exo_client_common::clock::{monotonic_ns, realtime_ns, utc_compact};
use exo_client_common::connect::{retry, Bus};
use exo_client_common::json::{GapJson, GapKind};
use exo_client_common::session::{Admission, SessionGate};
use exo_ipc_types::bus::{qos, LoggerStatusPublisher, UpdateConnections};
use exo_ipc_types::domain::{Domain, DomainError};
use exo_ipc_types::{Event, LoggerHealth, LoggerStatus, StateSample};

use crate::durability::{SyncPolicy, SyncStats, Syncer};
use crate::file::{Abandoned, FileError, FileMeta, LogFile, Record, Unfinished, CHUNK_SIZE};
use crate::retention::{self, Retention};
use crate::session::Sessions;
use crate::tracker::{SequenceTracker, Stats};

/// Free space a degraded logger waits for before it tries a new file: room for a few full
/// chunks, so that a few freed blocks do not make it flap between writing and dropping.
pub const RESUME_FREE_BYTES: u64 = 4 * CHUNK_SIZE;

/// How often the status goes out when nothing changes.
const STATUS_EVERY: Duration = Duration::from_secs(1);

/// How `record` runs.
#[derive(Debug, Clone)]
pub struct RecordConfig {
    /// Directory of the MCAP files (created if missing).
    pub dir: PathBuf,
    /// Start a new file once the current one has this many bytes.
    pub rotate_bytes: Option<u64>,
    /// Start a new file once the current one is this old.
    pub rotate_after: Option<Duration>,
    /// The domain (runtime directory and prefix) to record.
    pub domain: Domain,
    /// Close a chunk at least this often (bounds what a SIGKILL loses).
    pub chunk_interval: Duration,
    /// When to fdatasync (bounds, with the chunk interval, what a power cut loses).
    pub sync: SyncPolicy,
    /// What retention keeps.
    pub retention: Retention,
    /// How often retention and the free space are checked, and a degraded logger retries.
    pub check_interval: Duration,
    /// Events and gap records kept in memory while the log cannot be written.
    pub max_pending: usize,
    /// Silence after which a discontinuity is recorded.
    pub discontinuity_after: Duration,
    /// exod's config (path, text) for the file metadata.
    pub exod_config: Option<(PathBuf, String)>,
    /// Print progress to stderr.
    pub verbose: bool,
}

impl RecordConfig {
    /// Defaults: no rotation, no retention, 100 ms chunks, [`SyncPolicy::DEFAULT`], checks every
    /// second, 10 000 records kept while degraded, 1 s discontinuity timeout.
    pub fn new(dir: PathBuf, domain: Domain) -> Self {
        RecordConfig {
            dir,
            rotate_bytes: None,
            rotate_after: None,
            domain,
            chunk_interval: Duration::from_millis(100),
            sync: SyncPolicy::DEFAULT,
            retention: Retention::default(),
            check_interval: Duration::from_secs(1),
            max_pending: 10_000,
            discontinuity_after: Duration::from_secs(1),
            exod_config: None,
            verbose: true,
        }
    }
}

/// Why recording could not start.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The output directory cannot be created.
    #[error("cannot create the output directory {path}: {source}")]
    Dir {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The fdatasync thread cannot be started.
    #[error("cannot start the fdatasync thread")]
    Thread,
    /// This user may not open exod's iceoryx2 domain.
    #[error(transparent)]
    Access(DomainError),
}

/// What a recording produced.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// The files written, in order (an abandoned one is cut back to its last complete chunk).
    pub files: Vec<PathBuf>,
    /// Sequence statistics.
    pub stats: Stats,
    /// Events received from the exod holding the prefix lock.
    pub events: u64,
    /// State samples written.
    pub written: u64,
    /// State samples received but not written.
    pub dropped: u64,
    /// Events and gap records not written (more than [`RecordConfig::max_pending`] while
    /// degraded, or still kept at the stop).
    pub records_dropped: u64,
    /// Periods in the degraded mode.
    pub degraded_periods: u64,
    /// Files deleted by retention.
    pub deleted: u64,
    /// The fdatasyncs while recording.
    pub sync: SyncStats,
    /// Set if the recording did not end with a finished file: why.
    pub unfinished: Option<String>,
    /// Samples and events rejected as foreign (not from the exod holding the lock).
    pub foreign: u64,
}

fn new_file_path(dir: &Path) -> PathBuf {
    let stamp = utc_compact(realtime_ns());
    let mut n = 0u32;
    loop {
        let name = if n == 0 { format!("exo-{stamp}.mcap") } else { format!("exo-{stamp}-{n}.mcap") };
        let path = dir.join(name);
        if !path.exists() {
            return path;
        }
        n += 1;
    }
}

/// The degraded mode: why, since when, the samples dropped in it.
struct Degraded {
    reason: String,
    since: Instant,
    dropped: u64,
    last_log: Instant,
}

/// The recording's state between two loop turns.
struct Recorder<'a> {
    cfg: &'a RecordConfig,
    meta: FileMeta,
    file: Option<LogFile>,
    degraded: Option<Degraded>,
    /// The last state sequence in a complete chunk of the log (0: none yet).
    logged_through: u64,
    /// After a degraded period: (after_sequence, samples dropped), written before the next sample.
    dropped_record: Option<(u64, u64)>,
    pending: VecDeque<Record>,
    tracker: SequenceTracker,
    /// Admits the samples and events of the exod holding the prefix lock.
    gate: SessionGate,
    /// Samples and events rejected since the last `foreign` record.
    foreign: u64,
    last_publish_ns: u64,
    last_sync: Instant,
    syncer: Syncer,
    next_check: Instant,
    status_pub: LoggerStatusPublisher,
    status: LoggerStatus,
    next_status: Instant,
    out: Outcome,
    /// Exercise sessions, and the records of those that ended not yet written.
    sessions: Sessions,
    ended_sessions: Vec<(String, BTreeMap<String, String>)>,
}

const WHO: &str = "exo-logger";

impl Recorder<'_> {
    fn say(&self, line: impl AsRef<str>) {
        if self.cfg.verbose {
            tracing::info!("{}", line.as_ref());
        }
    }

    /// A new file (with the next file index after the first).
    fn open_file(&mut self) -> Result<(), FileError> {
        let path = new_file_path(&self.cfg.dir);
        let mut meta = self.meta.clone();
        meta.file_index += u64::from(self.out.files.len() as u64 > 0 || self.degraded.is_some());
        let f = LogFile::create(&path, &meta)?;
        self.meta = meta;
        self.last_sync = Instant::now();
        self.file = Some(f);
        Ok(())
    }

    /// Whether a sample or event of `session` is from the exod holding the prefix lock; one that
    /// is not is counted for the next `foreign` record.
    fn admit(&mut self, session: u64) -> bool {
        match self.gate.admit(session) {
            Admission::Foreign => {
                if self.foreign == 0 {
                    self.say(format!(
                        "REJECTING samples of session {session:016x}: not the exod holding {}",
                        self.cfg.domain.lock_path().display()
                    ));
                }
                self.foreign += 1;
                false
            }
            Admission::NewSession => {
                self.say(format!("recording exod session {session:016x}"));
                true
            }
            Admission::Admitted => true,
        }
    }

    /// The `foreign` record of what was rejected since the last one, if anything was.
    fn foreign_record(&mut self, log_time: u64) {
        if self.foreign == 0 {
            return;
        }
        let after_sequence = self.tracker.last_sequence().unwrap_or(0);
        let gap = GapJson {
            kind: GapKind::Foreign,
            after_sequence,
            lost: self.foreign,
            next_sequence: None,
            silent_ms: None,
        };
        self.foreign = 0;
        self.record(Record::Gap { gap, log_time, publish_time: self.last_publish_ns });
    }

    fn state(&mut self, sample: &StateSample) {
        if !self.admit(sample.session) {
            return;
        }
        let rx = realtime_ns();
        self.foreign_record(rx);
        if self.file.is_some() {
            if let Some((after, lost)) = self.dropped_record.take() {
                let gap = GapJson {
                    kind: GapKind::Dropped,
                    after_sequence: after,
                    lost,
                    next_sequence: Some(sample.sequence),
                    silent_ms: None,
                };
                self.record(Record::Gap { gap, log_time: rx, publish_time: sample.monotonic_ns });
            }
        }
        if let Some(gap) = self.tracker.observe(sample.sequence, Instant::now()) {
            self.say(format!("{:?} after sequence {}: {} lost", gap.kind, gap.after_sequence, gap.lost));
            self.record(Record::Gap { gap, log_time: rx, publish_time: sample.monotonic_ns });
        }
        self.last_publish_ns = sample.monotonic_ns;
        self.sessions.state(sample);
        match &mut self.file {
            Some(f) => match f.write_state(sample, rx) {
                Ok(()) => self.out.written += 1,
                Err(e) => self.fail(e),
            },
            None => {
                self.out.dropped += 1;
                if let Some(d) = &mut self.degraded {
                    d.dropped += 1;
                }
            }
        }
    }

    /// Writes an event or gap record, or keeps it while degraded.
    fn record(&mut self, r: Record) {
        match &mut self.file {
            Some(f) => {
                if let Err(e) = f.write_record(&r) {
                    self.fail(e);
                }
            }
            None if self.pending.len() < self.cfg.max_pending => self.pending.push_back(r),
            None => self.out.records_dropped += 1,
        }
    }

    fn silence(&mut self) {
        if let Some(gap) = self.tracker.check_silence(Instant::now(), self.cfg.discontinuity_after) {
            self.say(format!("no state for {} ms: exod stopped or restarting; waiting", gap.silent_ms.unwrap_or(0)));
            self.record(Record::Gap { gap, log_time: realtime_ns(), publish_time: self.last_publish_ns });
        }
    }

    /// A write to the current file failed: give it up and go degraded.
    fn fail(&mut self, e: FileError) {
        if let Some(f) = self.file.take() {
            let abandoned = f.abandon();
            self.enter_degraded(&e, Some(abandoned));
        }
    }

    fn enter_degraded(&mut self, e: &FileError, abandoned: Option<Abandoned>) {
        let mut lost = 0;
        if let Some(a) = abandoned {
            self.say(format!(
                "cannot write {}: {}; the file is cut back to its last complete chunk (`exo-logger recover` \
                 completes it)",
                a.path.display(),
                e.cause()
            ));
            lost = a.lost_states;
            self.out.dropped += lost;
            self.out.written -= lost.min(self.out.written);
            self.logged_through = a.last_flushed_sequence.unwrap_or(self.logged_through);
            for r in a.records.into_iter().rev() {
                self.pending.push_front(r);
            }
            self.out.files.push(a.path);
        } else {
            self.say(format!("{e}"));
        }
        let reason = e.cause();
        self.say(format!(
            "DEGRADED: cannot write the log ({reason}); dropping state samples (counted), keeping events, \
             retrying every {} ms once {} MiB are free",
            self.cfg.check_interval.as_millis(),
            RESUME_FREE_BYTES >> 20
        ));
        if self.degraded.is_none() {
            self.out.degraded_periods += 1;
        }
        let now = Instant::now();
        let d = self.degraded.get_or_insert(Degraded { reason: reason.clone(), since: now, dropped: 0, last_log: now });
        d.reason = reason;
        d.dropped += lost;
        self.publish_status();
    }

    /// While degraded: a new file once there is room again.
    fn try_resume(&mut self) {
        let free = retention::free_bytes(&self.cfg.dir).unwrap_or(0);
        if free < RESUME_FREE_BYTES {
            return;
        }
        if let Err(e) = self.open_file() {
            if let Some(d) = &mut self.degraded {
                d.reason = e.cause();
                if d.last_log.elapsed() >= Duration::from_secs(30) {
                    d.last_log = Instant::now();
                    tracing::warn!("still DEGRADED: {e}: {} samples dropped so far", d.dropped);
                }
            }
            return;
        }
        let path = self.file.as_ref().map(|f| f.path().display().to_string()).unwrap_or_default();
        let Some(d) = self.degraded.take() else { return };
        self.say(format!(
            "writing again to {path} after {:.1} s DEGRADED: {} samples dropped, {} records kept",
            d.since.elapsed().as_secs_f64(),
            d.dropped,
            self.pending.len()
        ));
        if d.dropped > 0 {
            self.dropped_record = Some((self.logged_through, d.dropped));
        }
        while let Some(r) = self.pending.pop_front() {
            self.record(r);
        }
        self.write_sessions();
        self.publish_status();
    }

    /// Chunk, sync and rotation, when due.
    fn chunk_if_due(&mut self) {
        if self.file.as_ref().is_none_or(|f| f.since_last_chunk() < self.cfg.chunk_interval) {
            return;
        }
        self.foreign_record(realtime_ns());
        let Some(f) = &mut self.file else { return };
        if let Err(e) = f.flush_chunk() {
            return self.fail(e);
        }
        self.logged_through = f.flushed_sequence().unwrap_or(self.logged_through);
        if self.cfg.sync.due(self.last_sync.elapsed()) {
            self.syncer.request(f.sync_request());
            self.last_sync = Instant::now();
        }
        let too_big = self.cfg.rotate_bytes.is_some_and(|b| f.size() >= b);
        let too_old = self.cfg.rotate_after.is_some_and(|d| f.age() >= d);
        if too_big || too_old {
            self.rotate();
        }
    }

    fn rotate(&mut self) {
        let Some(f) = self.file.take() else { return };
        let last = f.last_sequence();
        match f.finish() {
            Ok(done) => {
                self.say(format!("closed {}", done.display()));
                self.out.files.push(done);
                self.durable(last);
            }
            Err(u) => {
                let Unfinished { error, abandoned } = *u;
                return self.enter_degraded(&error, Some(abandoned));
            }
        }
        match self.open_file() {
            Ok(()) => self.say(format!(
                "now writing {}",
                self.file.as_ref().map(|f| f.path().display().to_string()).unwrap_or_default()
            )),
            Err(e) => self.enter_degraded(&e, None),
        }
        self.apply_retention();
    }

    fn apply_retention(&mut self) {
        let current = self.file.as_ref().map(|f| f.path().to_owned());
        let (deleted, errors) = retention::enforce(&self.cfg.dir, current.as_deref(), &self.cfg.retention);
        for d in &deleted {
            tracing::info!("retention: deleted {} ({:.1} MiB): {}", d.path.display(), d.size as f64 / 1048576.0, d.why);
        }
        for e in &errors {
            tracing::warn!("retention: {e}");
        }
        self.out.deleted += deleted.len() as u64;
    }

    /// The fdatasyncs done: their durations, what is durable now, and an error on the current
    /// file (one on a file given up already changes nothing).
    fn syncs_done(&mut self) {
        for d in self.syncer.poll() {
            let current = self.file.as_ref().is_some_and(|f| f.path() == d.path);
            match d.result {
                Ok(()) => {
                    self.out.sync.add(d.took);
                    if current {
                        self.durable(d.through_sequence);
                    }
                }
                Err(source) if current => self.fail(FileError::Io { path: d.path, source }),
                Err(_) => {}
            }
        }
    }

    /// Everything up to state sequence `seq` is on the disk.
    fn durable(&mut self, seq: Option<u64>) {
        if let Some(seq) = seq {
            self.status.durable_sequence = seq;
        }
    }

    /// Every `check_interval`: retention, the free space, and a retry while degraded.
    fn check_if_due(&mut self) {
        if Instant::now() < self.next_check {
            return;
        }
        self.next_check = Instant::now() + self.cfg.check_interval;
        self.apply_retention();
        if self.degraded.is_some() {
            self.try_resume();
        }
    }

    fn publish_status(&mut self) {
        let s = &mut self.status;
        s.sequence += 1;
        s.monotonic_ns = monotonic_ns();
        s.samples_written = self.out.written;
        s.samples_dropped = self.out.dropped;
        s.events_dropped = self.out.records_dropped;
        s.files_deleted = self.out.deleted;
        s.bytes_free = retention::free_bytes(&self.cfg.dir).unwrap_or(0);
        match &self.degraded {
            Some(d) => s.set_health(LoggerHealth::Degraded, &d.reason),
            None => s.set_health(LoggerHealth::Healthy, ""),
        }
        let _ = self.status_pub.send_copy(*s);
        self.next_status = Instant::now() + STATUS_EVERY;
    }

    fn status_if_due(&mut self) {
        // Delivers the latest status to a subscriber that just connected (history 1).
        let _ = self.status_pub.update_connections();
        if Instant::now() >= self.next_status {
            self.publish_status();
        }
    }

    /// An event for the exercise sessions: the record of one that ended is written.
    fn session_event(&mut self, e: &Event, log_time: u64) {
        if let Some(ended) = self.sessions.event(e, log_time) {
            self.ended_sessions.push(ended);
            self.write_sessions();
        }
    }

    /// Writes the ended sessions' records to the open file (kept while there is none).
    fn write_sessions(&mut self) {
        while let (Some(f), Some((name, fields))) = (&mut self.file, self.ended_sessions.first()) {
            match f.write_metadata(name, fields) {
                Ok(()) => drop(self.ended_sessions.remove(0)),
                Err(e) => return self.fail(e),
            }
        }
    }

    /// After the last drain: the `dropped` record if samples never resumed, and the file finished.
    fn finish(mut self) -> Outcome {
        self.foreign_record(realtime_ns());
        if let Some(unfinished) = self.sessions.finish() {
            self.ended_sessions.push(unfinished);
        }
        self.write_sessions();
        if let Some((after, lost)) = self.dropped_record.take() {
            let gap =
                GapJson { kind: GapKind::Dropped, after_sequence: after, lost, next_sequence: None, silent_ms: None };
            self.record(Record::Gap { gap, log_time: realtime_ns(), publish_time: self.last_publish_ns });
        }
        if let Some(f) = self.file.take() {
            let last = f.last_sequence();
            match f.finish() {
                Ok(done) => {
                    self.out.files.push(done);
                    self.durable(last);
                }
                Err(u) => {
                    self.out.unfinished = Some(format!("{}", u.error));
                    self.out.records_dropped += u.abandoned.records.len() as u64;
                    self.out.files.push(u.abandoned.path);
                }
            }
        }
        if let Some(d) = &self.degraded {
            self.out.records_dropped += self.pending.len() as u64;
            self.out.unfinished = Some(format!(
                "stopped while DEGRADED ({}): {} samples dropped in the last {:.1} s, {} records never written",
                d.reason,
                d.dropped,
                d.since.elapsed().as_secs_f64(),
                self.pending.len()
            ));
        }
        self.out.stats = self.tracker.stats();
        self.out.foreign = self.gate.foreign();
        self.publish_status();
        self.out
    }
}

/// Records until `stop` is set. Setup failures of the bus are retried (and logged) until
/// `stop`; write errors put the recorder into the degraded mode (see the module documentation).
pub fn run(cfg: &RecordConfig, stop: &AtomicBool) -> Result<Outcome, RecordError> {
    std::fs::create_dir_all(&cfg.dir).map_err(|source| RecordError::Dir { path: cfg.dir.clone(), source })?;
    let give_up = || stop.load(Ordering::SeqCst);
    let retry_every = Duration::from_millis(500);

    // The wrong user is refused at once, not retried: it would never work.
    if let Err(e @ DomainError::WrongUser { .. }) = cfg.domain.check_iceoryx2_access() {
        return Err(RecordError::Access(e));
    }
    let Some(bus) = retry("create iceoryx2 node", retry_every, &give_up, || Bus::new(WHO, &cfg.domain)) else {
        return Ok(Outcome::default());
    };
    let Some(states) = retry("open state subscriber", retry_every, &give_up, || {
        bus.state_subscriber(qos::STATE_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(Outcome::default());
    };
    let Some(events) = retry("open events subscriber", retry_every, &give_up, || {
        bus.events_subscriber(qos::EVENTS_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(Outcome::default());
    };
    let Some(status_pub) =
        retry("open logger-status publisher", retry_every, &give_up, || bus.logger_status_publisher())
    else {
        return Ok(Outcome::default());
    };

    let ns = cfg.domain.ns();
    let Ok(syncer) = Syncer::start() else {
        return Err(RecordError::Thread);
    };
    let now = Instant::now();
    let mut r = Recorder {
        cfg,
        meta: FileMeta { prefix: ns.prefix().to_owned(), file_index: 1, exod_config: cfg.exod_config.clone() },
        file: None,
        degraded: None,
        logged_through: 0,
        dropped_record: None,
        pending: VecDeque::new(),
        tracker: SequenceTracker::new(),
        gate: SessionGate::new(&cfg.domain),
        foreign: 0,
        last_publish_ns: 0,
        last_sync: now,
        syncer,
        next_check: now + cfg.check_interval,
        status_pub,
        status: LoggerStatus::new(),
        next_status: now,
        out: Outcome::default(),
        sessions: Sessions::default(),
        ended_sessions: Vec::new(),
    };
    // A restart into a full directory makes room before its first file.
    r.apply_retention();
    if let Err(e) = r.open_file() {
        r.enter_degraded(&e, None);
    }
    let target = match &r.file {
        Some(f) => f.path().display().to_string(),
        None => format!("{} (DEGRADED, retrying)", cfg.dir.display()),
    };
    r.say(format!(
        "recording {}/state and {}/events to {target} (fsync {}, retention {})",
        ns.prefix(),
        ns.prefix(),
        cfg.sync,
        retention_text(&cfg.retention)
    ));
    let mut last_error_log: Option<Instant> = None;
    let mut log_error = |what: &str, e: String| {
        if last_error_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            tracing::warn!("{what}: {e}");
            last_error_log = Some(Instant::now());
        }
    };

    loop {
        let stopping = stop.load(Ordering::SeqCst);
        loop {
            match states.receive() {
                Ok(Some(sample)) => r.state(&sample),
                Ok(None) => break,
                Err(e) => {
                    log_error("receiving state", format!("{e:?}"));
                    break;
                }
            }
        }
        loop {
            match events.receive() {
                Ok(Some(event)) => {
                    if r.admit(event.session) {
                        r.out.events += 1;
                        let log_time = realtime_ns();
                        r.record(Record::Event { event: *event, log_time });
                        r.session_event(&event, log_time);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    log_error("receiving events", format!("{e:?}"));
                    break;
                }
            }
        }
        r.silence();
        if stopping {
            break;
        }
        r.chunk_if_due();
        r.syncs_done();
        r.check_if_due();
        r.status_if_due();
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(r.finish())
}

fn retention_text(r: &Retention) -> String {
    match (r.max_total_bytes, r.min_free_bytes) {
        (None, None) => "off".to_owned(),
        (total, free) => {
            let mb = |b: Option<u64>| b.map_or("-".to_owned(), |b| (b >> 20).to_string());
            format!("max total {} MiB, min free {} MiB", mb(total), mb(free))
        }
    }
}
