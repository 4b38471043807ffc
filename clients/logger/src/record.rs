//! The recording loop of `exo-logger record`.
//!
//! One thread: every millisecond it drains the state subscriber (buffer 4096 ≈ 4 s at
//! 1 kHz, so nothing is lost unless the logger stalls for seconds) and the event subscriber,
//! writes everything with gap/restart records before the samples they concern, writes a
//! discontinuity record after 1 s of silence, closes the current chunk every 100 ms and
//! rotates files by size and age. The subscribers stay open across exod restarts: iceoryx2
//! connects a restarted exod's publisher to them, and the sequence going back marks the new
//! session. Only samples and events of the exod holding the prefix lock are recorded
//! ([`SessionGate`]); others are counted in a `foreign` gap record. When `stop` is set
//! (SIGTERM/SIGINT) it drains once more, then finishes the file.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exo_client_common::clock::{realtime_ns, utc_compact};
use exo_client_common::connect::{retry, Bus};
use exo_client_common::json::{GapJson, GapKind};
use exo_client_common::session::{Admission, SessionGate};
use exo_ipc_types::bus::qos;
use exo_ipc_types::domain::{Domain, DomainError};

use crate::file::{FileError, FileMeta, LogFile};
use crate::tracker::{SequenceTracker, Stats};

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
    /// Silence after which a discontinuity is recorded.
    pub discontinuity_after: Duration,
    /// exod's config (path, text) for the file metadata.
    pub exod_config: Option<(PathBuf, String)>,
    /// Print progress to stderr.
    pub verbose: bool,
}

impl RecordConfig {
    /// Defaults: no rotation, 100 ms chunks, 1 s discontinuity timeout.
    pub fn new(dir: PathBuf, domain: Domain) -> Self {
        RecordConfig {
            dir,
            rotate_bytes: None,
            rotate_after: None,
            domain,
            chunk_interval: Duration::from_millis(100),
            discontinuity_after: Duration::from_secs(1),
            exod_config: None,
            verbose: true,
        }
    }
}

/// Why recording stopped with an error.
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
    /// Writing a file failed.
    #[error(transparent)]
    File(#[from] FileError),
    /// This user may not open exod's iceoryx2 domain.
    #[error(transparent)]
    Access(DomainError),
}

/// What a recording produced.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// The files written, in order.
    pub files: Vec<PathBuf>,
    /// Sequence statistics.
    pub stats: Stats,
    /// Events written.
    pub events: u64,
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

/// Records until `stop` is set. Setup failures of the bus are retried (and logged) until
/// `stop`; file errors end the recording.
pub fn run(cfg: &RecordConfig, stop: &AtomicBool) -> Result<Outcome, RecordError> {
    let who = "exo-logger";
    std::fs::create_dir_all(&cfg.dir).map_err(|source| RecordError::Dir { path: cfg.dir.clone(), source })?;
    let give_up = || stop.load(Ordering::SeqCst);
    let retry_every = Duration::from_millis(500);
    let mut outcome = Outcome::default();

    let ns = cfg.domain.ns();
    // The wrong user is refused at once, not retried: it would never work.
    if let Err(e @ DomainError::WrongUser { .. }) = cfg.domain.check_iceoryx2_access() {
        return Err(RecordError::Access(e));
    }
    let Some(bus) = retry(who, "create iceoryx2 node", retry_every, &give_up, || Bus::new(who, &cfg.domain)) else {
        return Ok(outcome);
    };
    let Some(states) = retry(who, "open state subscriber", retry_every, &give_up, || {
        bus.state_subscriber(qos::STATE_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(outcome);
    };
    let Some(events) = retry(who, "open events subscriber", retry_every, &give_up, || {
        bus.events_subscriber(qos::EVENTS_SUBSCRIBER_MAX_BUFFER)
    }) else {
        return Ok(outcome);
    };

    let mut meta = FileMeta { prefix: ns.prefix().to_owned(), file_index: 1, exod_config: cfg.exod_config.clone() };
    let mut file = LogFile::create(&new_file_path(&cfg.dir), &meta)?;
    if cfg.verbose {
        eprintln!("{who}: recording {}/state and {}/events to {}", ns.prefix(), ns.prefix(), file.path().display());
    }
    let mut tracker = SequenceTracker::new();
    let mut gate = SessionGate::new(&cfg.domain);
    // Foreign samples since the last foreign record.
    let mut foreign = 0u64;
    let mut last_publish_ns = 0u64;
    let mut last_error_log: Option<Instant> = None;
    let mut log_error = |what: &str, e: String| {
        if last_error_log.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            eprintln!("{who}: {what}: {e}");
            last_error_log = Some(Instant::now());
        }
    };

    loop {
        let stopping = stop.load(Ordering::SeqCst);

        loop {
            match states.receive() {
                Ok(Some(sample)) => {
                    let rx = realtime_ns();
                    match gate.admit(sample.session) {
                        Admission::Foreign => {
                            if foreign == 0 && cfg.verbose {
                                eprintln!(
                                    "{who}: REJECTING samples of session {:016x}: not the exod holding {}",
                                    sample.session,
                                    cfg.domain.lock_path().display()
                                );
                            }
                            foreign += 1;
                            continue;
                        }
                        Admission::NewSession if cfg.verbose => {
                            eprintln!("{who}: recording exod session {:016x}", sample.session);
                        }
                        _ => {}
                    }
                    if foreign > 0 {
                        write_foreign(&mut file, &mut foreign, &tracker, rx, last_publish_ns)?;
                    }
                    if let Some(gap) = tracker.observe(sample.sequence, Instant::now()) {
                        if cfg.verbose {
                            eprintln!("{who}: {:?} after sequence {}: {} lost", gap.kind, gap.after_sequence, gap.lost);
                        }
                        file.write_gap(&gap, rx, sample.monotonic_ns)?;
                    }
                    last_publish_ns = sample.monotonic_ns;
                    file.write_state(&sample, rx)?;
                }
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
                    if gate.admit(event.session) == Admission::Foreign {
                        foreign += 1;
                        continue;
                    }
                    file.write_event(&event, realtime_ns())?;
                    outcome.events += 1;
                }
                Ok(None) => break,
                Err(e) => {
                    log_error("receiving events", format!("{e:?}"));
                    break;
                }
            }
        }
        if let Some(gap) = tracker.check_silence(Instant::now(), cfg.discontinuity_after) {
            if cfg.verbose {
                eprintln!("{who}: no state for {} ms: exod stopped or restarting; waiting", gap.silent_ms.unwrap_or(0));
            }
            file.write_gap(&gap, realtime_ns(), last_publish_ns)?;
        }

        if stopping {
            break;
        }
        if file.since_last_chunk() >= cfg.chunk_interval {
            if foreign > 0 {
                write_foreign(&mut file, &mut foreign, &tracker, realtime_ns(), last_publish_ns)?;
            }
            file.flush_chunk()?;
            let too_big = cfg.rotate_bytes.is_some_and(|b| file.size() >= b);
            let too_old = cfg.rotate_after.is_some_and(|d| file.age() >= d);
            if too_big || too_old {
                meta.file_index += 1;
                let next = LogFile::create(&new_file_path(&cfg.dir), &meta)?;
                let done = std::mem::replace(&mut file, next).finish()?;
                if cfg.verbose {
                    eprintln!("{who}: closed {}, now writing {}", done.display(), file.path().display());
                }
                outcome.files.push(done);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    if foreign > 0 {
        write_foreign(&mut file, &mut foreign, &tracker, realtime_ns(), last_publish_ns)?;
    }
    let done = file.finish()?;
    outcome.files.push(done);
    outcome.stats = tracker.stats();
    outcome.foreign = gate.foreign();
    Ok(outcome)
}

/// Records that `foreign` samples or events were rejected since the last such record.
fn write_foreign(
    file: &mut LogFile,
    foreign: &mut u64,
    tracker: &SequenceTracker,
    log_time: u64,
    publish_time: u64,
) -> Result<(), FileError> {
    let after_sequence = tracker.last_sequence().unwrap_or(0);
    let gap = GapJson { kind: GapKind::Foreign, after_sequence, lost: *foreign, next_sequence: None, silent_ms: None };
    *foreign = 0;
    file.write_gap(&gap, log_time, publish_time)
}
