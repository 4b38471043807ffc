//! When the log is forced to the disk (`--fsync`).
//!
//! A chunk handed to the kernel survives a SIGKILL but not a power cut: until writeback (up to
//! ~30 s with Linux's defaults) it is only in the page cache. After a chunk is closed, the
//! logger asks for an fdatasync of the file if the policy says it is due. The fdatasync runs on
//! a thread of its own ([`Syncer`]): a slow disk (hundreds of ms per fdatasync under load) must
//! not stall the loop that drains exod's samples. One runs at a time; a chunk closed while one
//! is under way is covered by the next. So a power cut loses at most
//!
//! ```text
//! chunk interval (--chunk-ms) + sync interval (0 for every-chunk) + two fdatasyncs
//! ```
//!
//! of samples (docs/clients.md gives the default's figures).

use std::fmt;
use std::fs::File;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// When to fdatasync the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SyncPolicy {
    /// After every chunk (`--fsync chunk`).
    EveryChunk,
    /// After the first chunk at least this long after the last sync (`--fsync 1000`, ms).
    Interval(Duration),
    /// Never while recording, only when a file is finished (`--fsync off`): a power cut loses
    /// up to the kernel's writeback delay.
    Off,
}

impl SyncPolicy {
    /// The default, chosen by measuring its cost at 1 kHz (docs/clients.md, "Power loss").
    pub const DEFAULT: SyncPolicy = SyncPolicy::EveryChunk;

    /// Whether a sync is due after a chunk closed `since_last_sync` after the previous sync.
    pub fn due(self, since_last_sync: Duration) -> bool {
        match self {
            SyncPolicy::EveryChunk => true,
            SyncPolicy::Interval(every) => since_last_sync >= every,
            SyncPolicy::Off => false,
        }
    }

    /// The longest time between two syncs beyond the chunk interval (`None`: unbounded, the
    /// kernel decides).
    pub fn extra_window(self) -> Option<Duration> {
        match self {
            SyncPolicy::EveryChunk => Some(Duration::ZERO),
            SyncPolicy::Interval(every) => Some(every),
            SyncPolicy::Off => None,
        }
    }
}

impl fmt::Display for SyncPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SyncPolicy::EveryChunk => f.write_str("chunk"),
            SyncPolicy::Interval(d) => write!(f, "{}", d.as_millis()),
            SyncPolicy::Off => f.write_str("off"),
        }
    }
}

impl FromStr for SyncPolicy {
    type Err = String;

    /// `chunk`, `off`, or milliseconds between syncs (1..=60000).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "chunk" => Ok(SyncPolicy::EveryChunk),
            "off" => Ok(SyncPolicy::Off),
            ms => match ms.parse::<u64>() {
                Ok(ms @ 1..=60_000) => Ok(SyncPolicy::Interval(Duration::from_millis(ms))),
                _ => Err(format!("{ms:?}: expected `chunk`, `off` or milliseconds 1..=60000")),
            },
        }
    }
}

/// How the syncs went: count and durations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SyncStats {
    /// fdatasyncs done while recording.
    pub count: u64,
    /// Their total duration.
    pub total: Duration,
    /// The longest one.
    pub max: Duration,
}

impl SyncStats {
    /// Records one sync of duration `d`.
    pub fn add(&mut self, d: Duration) {
        self.count += 1;
        self.total += d;
        self.max = self.max.max(d);
    }

    /// The mean duration (zero if none).
    pub fn mean(&self) -> Duration {
        self.total.checked_div(self.count.max(1) as u32).unwrap_or_default()
    }
}

/// One fdatasync asked for: the file, and what it covers.
#[derive(Debug, Clone)]
pub struct SyncRequest {
    /// A handle of the file.
    pub file: Arc<File>,
    /// The file's path (to tell which file an error concerns).
    pub path: PathBuf,
    /// The last state sequence in the file's complete chunks when it was asked for.
    pub through_sequence: Option<u64>,
}

/// One fdatasync done.
#[derive(Debug)]
pub struct SyncDone {
    /// The file's path.
    pub path: PathBuf,
    /// What it covers (see [`SyncRequest::through_sequence`]).
    pub through_sequence: Option<u64>,
    /// How long it took.
    pub took: Duration,
    /// Whether it worked.
    pub result: std::io::Result<()>,
}

/// fdatasync on a thread of its own, one at a time: [`Syncer::request`] never blocks, and a
/// request made while one is under way waits (the newest replacing an older one: it covers
/// more). [`Syncer::poll`] hands back what is done.
pub struct Syncer {
    requests: Option<Sender<SyncRequest>>,
    done: Receiver<SyncDone>,
    busy: bool,
    waiting: Option<SyncRequest>,
    thread: Option<JoinHandle<()>>,
}

impl Syncer {
    /// Starts the thread.
    pub fn start() -> std::io::Result<Syncer> {
        Self::start_with(File::sync_data)
    }

    /// Starts the thread with `sync` as the fdatasync (a test's slow disk).
    fn start_with(sync: fn(&File) -> std::io::Result<()>) -> std::io::Result<Syncer> {
        let (requests, work) = mpsc::channel::<SyncRequest>();
        let (report, done) = mpsc::channel();
        let thread = std::thread::Builder::new().name("exo-logger-sync".into()).spawn(move || {
            for r in work {
                let t = Instant::now();
                let result = sync(&r.file);
                let done = SyncDone { path: r.path, through_sequence: r.through_sequence, took: t.elapsed(), result };
                if report.send(done).is_err() {
                    break;
                }
            }
        })?;
        Ok(Syncer { requests: Some(requests), done, busy: false, waiting: None, thread: Some(thread) })
    }

    /// Asks for an fdatasync.
    pub fn request(&mut self, r: SyncRequest) {
        if self.busy {
            self.waiting = Some(r);
        } else if let Some(tx) = &self.requests {
            self.busy = tx.send(r).is_ok();
        }
    }

    /// The fdatasyncs finished since the last call (and the next waiting one started).
    pub fn poll(&mut self) -> Vec<SyncDone> {
        let done: Vec<SyncDone> = self.done.try_iter().collect();
        if !done.is_empty() {
            self.busy = false;
            if let Some(r) = self.waiting.take() {
                self.request(r);
            }
        }
        done
    }
}

impl Drop for Syncer {
    fn drop(&mut self) {
        // Closing the channel ends the thread after the fdatasync under way, if any.
        self.requests = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file to sync, and a request for it covering `seq`.
    fn scratch(label: &str) -> (PathBuf, impl Fn(u64) -> SyncRequest) {
        let path = std::env::temp_dir().join(format!("exo-syncer-{label}-{}", std::process::id()));
        let file = Arc::new(File::create(&path).unwrap());
        let p = path.clone();
        (path, move |seq| SyncRequest { file: Arc::clone(&file), path: p.clone(), through_sequence: Some(seq) })
    }

    /// Polls until the sync covering `last` is done; what the syncs covered, in order.
    fn covered_through(s: &mut Syncer, last: u64) -> Vec<Option<u64>> {
        let mut covered = Vec::new();
        let t = Instant::now();
        while covered.last() != Some(&Some(last)) {
            for d in s.poll() {
                assert!(d.result.is_ok());
                covered.push(d.through_sequence);
            }
            assert!(t.elapsed() < Duration::from_secs(60), "{covered:?}");
            std::thread::sleep(Duration::from_millis(1));
        }
        covered
    }

    #[test]
    fn one_sync_at_a_time_the_newest_waiting_request_next() {
        let (path, req) = scratch("order");
        let mut s = Syncer::start().unwrap();
        s.request(req(1));
        s.request(req(2));
        s.request(req(3)); // replaces 2: it covers more
        assert_eq!(covered_through(&mut s, 3), [Some(1), Some(3)]);
        drop(s);
        let _ = std::fs::remove_file(&path);
    }

    /// The disk of [`asking_never_waits_for_the_disk`]: an fdatasync waits while it is held.
    static HUNG_DISK: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn hung_disk_sync(f: &File) -> std::io::Result<()> {
        let _waited = HUNG_DISK.lock().unwrap_or_else(|e| e.into_inner());
        f.sync_data()
    }

    /// The recording loop asks for syncs and polls for them; neither waits while an fdatasync
    /// hangs on the disk (the loop must keep draining exod's samples).
    #[test]
    fn asking_never_waits_for_the_disk() {
        let (path, req) = scratch("hung");
        let disk = HUNG_DISK.lock().unwrap();
        let (answered, answer) = mpsc::channel();
        let recorder = std::thread::spawn(move || {
            let mut s = Syncer::start_with(hung_disk_sync).unwrap();
            for seq in 1..=3 {
                s.request(req(seq));
            }
            answered.send(s.poll().len()).unwrap();
            s
        });
        // Generous: only turns a loop stuck behind the disk into a failure.
        let done = answer.recv_timeout(Duration::from_secs(60)).expect("the loop waited for a hung fdatasync");
        assert_eq!(done, 0, "nothing can be done while the disk hangs");
        drop(disk);
        let mut s = recorder.join().unwrap();
        assert_eq!(covered_through(&mut s, 3), [Some(1), Some(3)]);
        drop(s);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn policies_parse_and_decide() {
        assert_eq!("chunk".parse(), Ok(SyncPolicy::EveryChunk));
        assert_eq!("off".parse(), Ok(SyncPolicy::Off));
        assert_eq!("250".parse(), Ok(SyncPolicy::Interval(Duration::from_millis(250))));
        for bad in ["0", "60001", "-1", "1s", ""] {
            assert!(bad.parse::<SyncPolicy>().is_err(), "{bad:?}");
        }
        let ms = Duration::from_millis;
        assert!(SyncPolicy::EveryChunk.due(ms(0)));
        assert!(!SyncPolicy::Interval(ms(250)).due(ms(249)));
        assert!(SyncPolicy::Interval(ms(250)).due(ms(250)));
        assert!(!SyncPolicy::Off.due(ms(1_000_000)));
        assert_eq!(SyncPolicy::Interval(ms(250)).extra_window(), Some(ms(250)));
        assert_eq!(SyncPolicy::Off.extra_window(), None);
        for p in [SyncPolicy::EveryChunk, SyncPolicy::Off, SyncPolicy::Interval(ms(40))] {
            assert_eq!(p.to_string().parse(), Ok(p));
        }
    }

    #[test]
    fn stats_keep_count_mean_and_max() {
        let mut s = SyncStats::default();
        assert_eq!(s.mean(), Duration::ZERO);
        s.add(Duration::from_millis(2));
        s.add(Duration::from_millis(6));
        assert_eq!((s.count, s.mean(), s.max), (2, Duration::from_millis(4), Duration::from_millis(6)));
    }
}
