//! One MCAP log file.
//!
//! Layout: header; a metadata record `exo-logger` (versions, start time, namespace) and, if
//! known, `exod-config` (exod's TOML text); three JSON channels `exo/state`, `exo/events`,
//! `exo/gaps`, each with its JSON schema; lz4-compressed chunks; and, when the file is closed
//! properly, the summary (statistics, chunk and metadata indexes) and footer.
//!
//! Chunks are assembled in memory and written whole (`disable_seeking`), so the file on disk
//! only ever grows by complete chunks: after a SIGKILL everything up to the last completed
//! chunk is readable. Per message: `publish_time` = exod's CLOCK_MONOTONIC stamp of the
//! sample (`monotonic_ns`), `log_time` = CLOCK_REALTIME when the logger received it (ns since
//! the Unix epoch), `sequence` = the low 32 bits of the sample's sequence.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use exo_client_common::json::{
    self, EventJson, GapJson, StateJson, EVENTS_TOPIC, EVENT_SCHEMA_NAME, GAPS_TOPIC, GAP_SCHEMA_NAME,
    STATE_SCHEMA_NAME, STATE_TOPIC,
};
use exo_ipc_types::{Event, StateSample};

use crate::durability::SyncRequest;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};

/// The version of what a file records (`log_format` in its `exo-logger` metadata; files
/// without it are version 1). 2: every state sample's joints carry the drive's reported torque
/// on its grid (`torque_steps`) and the events include `command_applied`, the cycle at which
/// each command took effect: what `exod replay` needs (docs/replay.md). 3: exercise sessions as
/// metadata records `exercise-session-NNNN` (crate::session).
pub const LOG_FORMAT: u32 = 3;

/// Target uncompressed chunk size; chunks are also closed by time (see [`LogFile::flush_chunk`]).
pub const CHUNK_SIZE: u64 = 1024 * 1024;

/// Why a log file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// A file system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: io::Error,
    },
    /// The MCAP writer failed (usually an I/O error underneath).
    #[error("{path}: MCAP write failed: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: mcap::McapError,
    },
}

impl FileError {
    /// The operating system's (or the MCAP writer's) reason without the path, short enough for
    /// a status line, e.g. `No space left on device (os error 28)`.
    pub fn cause(&self) -> String {
        match self {
            FileError::Io { source, .. } | FileError::Mcap { source: mcap::McapError::Io(source), .. } => {
                source.to_string()
            }
            FileError::Mcap { source, .. } => source.to_string(),
        }
    }
}

/// A buffered file that knows its position without asking the kernel, and how much of it the
/// kernel has: everything up to the last successful flush, which always ends on a record.
struct Sink {
    inner: BufWriter<File>,
    pos: u64,
    flushed: Rc<Cell<u64>>,
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()?;
        self.flushed.set(self.pos);
        Ok(())
    }
}

impl Seek for Sink {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        if pos == SeekFrom::Current(0) {
            return Ok(self.pos);
        }
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }

    fn stream_position(&mut self) -> io::Result<u64> {
        Ok(self.pos)
    }
}

/// A record other than a state sample, kept until its chunk is complete: a chunk that fails
/// to reach the file must not lose an event (the audit trail) or a gap record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    /// An event received at `log_time`.
    Event {
        /// The event.
        event: Event,
        /// CLOCK_REALTIME at receipt, ns.
        log_time: u64,
    },
    /// A gap, restart, discontinuity or dropped record.
    Gap {
        /// The record.
        gap: GapJson,
        /// CLOCK_REALTIME when it was made, ns.
        log_time: u64,
        /// The exod time it refers to.
        publish_time: u64,
    },
}

/// What is left of a file that could not be written any more: it was cut back to its last
/// complete chunk (readable, recoverable with `exo-logger recover`), and what was in the chunk
/// that failed.
#[derive(Debug)]
pub struct Abandoned {
    /// The file.
    pub path: PathBuf,
    /// State samples of the failed chunk: lost.
    pub lost_states: u64,
    /// Events and gap records of the failed chunk, in order: the caller writes them again.
    pub records: Vec<Record>,
    /// The last state sequence in a complete chunk of this file.
    pub last_flushed_sequence: Option<u64>,
}

/// A file that could not be finished: why, and what is left of it.
#[derive(Debug)]
pub struct Unfinished {
    /// Why.
    pub error: FileError,
    /// The file, cut back to its last complete chunk.
    pub abandoned: Abandoned,
}

/// What goes into a file's `exo-logger` metadata record besides versions and times.
#[derive(Debug, Clone, Default)]
pub struct FileMeta {
    /// The iceoryx2 namespace prefix recorded from.
    pub prefix: String,
    /// Index of this file in the recording (1, 2, ... after rotations).
    pub file_index: u64,
    /// exod's configuration: (path, TOML text), if known.
    pub exod_config: Option<(PathBuf, String)>,
}

/// An open MCAP log file.
pub struct LogFile {
    writer: Writer<Sink>,
    path: PathBuf,
    state_channel: u16,
    events_channel: u16,
    gaps_channel: u16,
    opened: Instant,
    last_chunk: Instant,
    buf: Vec<u8>,
    state_messages: u64,
    /// The file's length up to its last complete chunk (shared with the [`Sink`]).
    flushed: Rc<Cell<u64>>,
    /// The same file, for fdatasync (the writer owns the other handle).
    sync_handle: Arc<File>,
    /// The chunk being built: state samples in it, its other records (copies), the last state
    /// sequence in it and in the last complete chunk.
    open_states: u64,
    open_records: Vec<Record>,
    last_sequence: Option<u64>,
    flushed_sequence: Option<u64>,
}

fn schema_bytes(v: serde_json::Value) -> Vec<u8> {
    serde_json::to_vec_pretty(&v).unwrap_or_default()
}

impl LogFile {
    /// Creates `path` (which must not exist), writes header, metadata, schemas and channels as
    /// a first chunk and makes the file and its directory entry durable (fsync). If any of it
    /// fails, the file is removed again.
    pub fn create(path: &Path, meta: &FileMeta) -> Result<LogFile, FileError> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|source| FileError::Io { path: path.to_owned(), source })?;
        Self::start(file, path, meta).inspect_err(|_| {
            let _ = std::fs::remove_file(path);
        })
    }

    fn start(file: File, path: &Path, meta: &FileMeta) -> Result<LogFile, FileError> {
        let io_err = |source| FileError::Io { path: path.to_owned(), source };
        let mcap_err = |source| FileError::Mcap { path: path.to_owned(), source };
        let sync_handle = Arc::new(file.try_clone().map_err(io_err)?);
        let flushed = Rc::new(Cell::new(0));
        let sink = Sink { inner: BufWriter::with_capacity(256 * 1024, file), pos: 0, flushed: Rc::clone(&flushed) };
        let options = WriteOptions::new()
            .compression(Some(Compression::Lz4))
            .chunk_size(Some(CHUNK_SIZE))
            .disable_seeking(true)
            .library(format!("exo-logger/{} {}", env!("CARGO_PKG_VERSION"), mcap::LIBRARY_IDENTIFIER))
            .profile("");
        let mut writer = options.create(sink).map_err(mcap_err)?;
        let now_rt = exo_client_common::clock::realtime_ns();
        let mut info = BTreeMap::new();
        info.insert("logger_version".to_owned(), env!("CARGO_PKG_VERSION").to_owned());
        info.insert("log_format".to_owned(), LOG_FORMAT.to_string());
        info.insert("mcap_library".to_owned(), mcap::LIBRARY_IDENTIFIER.to_owned());
        info.insert("ipc_protocol_version".to_owned(), exo_ipc_types::PROTOCOL_VERSION.to_string());
        info.insert("state_type".to_owned(), StateSample::TYPE_NAME.to_owned());
        info.insert("event_type".to_owned(), Event::TYPE_NAME.to_owned());
        info.insert("start_time_utc".to_owned(), exo_client_common::clock::utc_rfc3339(now_rt));
        info.insert("start_unix_ns".to_owned(), now_rt.to_string());
        info.insert("start_monotonic_ns".to_owned(), exo_client_common::clock::monotonic_ns().to_string());
        info.insert("prefix".to_owned(), meta.prefix.clone());
        info.insert("file_index".to_owned(), meta.file_index.to_string());
        if let Ok(host) = std::fs::read_to_string("/proc/sys/kernel/hostname") {
            info.insert("hostname".to_owned(), host.trim().to_owned());
        }
        info.insert(
            "time_bases".to_owned(),
            "publish_time = exod CLOCK_MONOTONIC (sample monotonic_ns); log_time = logger CLOCK_REALTIME at receipt"
                .to_owned(),
        );
        writer.write_metadata(&Metadata { name: "exo-logger".to_owned(), metadata: info }).map_err(mcap_err)?;
        if let Some((cfg_path, text)) = &meta.exod_config {
            let mut m = BTreeMap::new();
            m.insert("path".to_owned(), cfg_path.display().to_string());
            m.insert("toml".to_owned(), text.clone());
            writer.write_metadata(&Metadata { name: "exod-config".to_owned(), metadata: m }).map_err(mcap_err)?;
        }

        let mut channel = |topic: &str, schema_name: &str, schema: serde_json::Value, service: String, ty: &str| {
            let schema_id = writer.add_schema(schema_name, "jsonschema", &schema_bytes(schema))?;
            let mut m = BTreeMap::new();
            m.insert("service".to_owned(), service);
            m.insert("ipc_type".to_owned(), ty.to_owned());
            writer.add_channel(schema_id, topic, "json", &m)
        };
        let ns = &meta.prefix;
        let state_channel = channel(
            STATE_TOPIC,
            STATE_SCHEMA_NAME,
            json::state_schema(),
            format!("{ns}/state"),
            StateSample::TYPE_NAME,
        )
        .map_err(mcap_err)?;
        let events_channel =
            channel(EVENTS_TOPIC, EVENT_SCHEMA_NAME, json::event_schema(), format!("{ns}/events"), Event::TYPE_NAME)
                .map_err(mcap_err)?;
        let gaps_channel = channel(GAPS_TOPIC, GAP_SCHEMA_NAME, json::gap_schema(), "exo-logger".to_owned(), "exo.Gap")
            .map_err(mcap_err)?;
        let mut f = LogFile {
            writer,
            path: path.to_owned(),
            state_channel,
            events_channel,
            gaps_channel,
            opened: Instant::now(),
            last_chunk: Instant::now(),
            buf: Vec::with_capacity(4096),
            state_messages: 0,
            flushed,
            sync_handle,
            open_states: 0,
            open_records: Vec::new(),
            last_sequence: None,
            flushed_sequence: None,
        };
        // Schemas and channels are in the first chunk: make them, and the file's name in its
        // directory, durable at once (a power cut must not leave a file nobody can decode).
        f.flush_chunk()?;
        f.sync()?;
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        File::open(dir).and_then(|d| d.sync_all()).map_err(io_err)?;
        Ok(f)
    }

    fn mcap_err(&self, source: mcap::McapError) -> FileError {
        FileError::Mcap { path: self.path.clone(), source }
    }

    fn write(&mut self, channel_id: u16, sequence: u32, log_time: u64, publish_time: u64) -> Result<(), FileError> {
        let header = MessageHeader { channel_id, sequence, log_time, publish_time };
        let r = self.writer.write_to_known_channel(&header, &self.buf);
        r.map_err(|e| self.mcap_err(e))
    }

    /// Writes a state sample received at `log_time` (CLOCK_REALTIME ns).
    pub fn write_state(&mut self, s: &StateSample, log_time: u64) -> Result<(), FileError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, &StateJson::from(s)).map_err(|e| self.json_err(e))?;
        self.state_messages += 1;
        self.open_states += 1;
        self.last_sequence = Some(s.sequence);
        self.write(self.state_channel, s.sequence as u32, log_time, s.monotonic_ns)
    }

    /// Writes a metadata record `name` (an exercise session's) between chunks, and hands it to
    /// the kernel like a chunk.
    pub fn write_metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) -> Result<(), FileError> {
        self.flush_chunk()?;
        let m = Metadata { name: name.to_owned(), metadata: fields.clone() };
        let r = self.writer.write_metadata(&m);
        r.map_err(|e| self.mcap_err(e))?;
        self.flush_chunk()
    }

    /// Writes an event or a gap record.
    pub fn write_record(&mut self, r: &Record) -> Result<(), FileError> {
        self.buf.clear();
        self.open_records.push(*r);
        match r {
            Record::Event { event, log_time } => {
                serde_json::to_writer(&mut self.buf, &EventJson::from(event)).map_err(|e| self.json_err(e))?;
                self.write(self.events_channel, event.sequence as u32, *log_time, event.monotonic_ns)
            }
            Record::Gap { gap, log_time, publish_time } => {
                serde_json::to_writer(&mut self.buf, gap).map_err(|e| self.json_err(e))?;
                self.write(self.gaps_channel, gap.after_sequence as u32, *log_time, *publish_time)
            }
        }
    }

    fn json_err(&self, e: serde_json::Error) -> FileError {
        FileError::Io { path: self.path.clone(), source: io::Error::other(e) }
    }

    /// Closes the current chunk and hands everything to the kernel (no fsync): from now on a
    /// SIGKILL cannot lose what was written so far.
    pub fn flush_chunk(&mut self) -> Result<(), FileError> {
        self.last_chunk = Instant::now();
        let r = self.writer.flush();
        r.map_err(|e| self.mcap_err(e))?;
        self.open_states = 0;
        self.open_records.clear();
        self.flushed_sequence = self.last_sequence;
        Ok(())
    }

    /// fdatasync now: from then on a power cut cannot lose the complete chunks written so far.
    fn sync(&mut self) -> Result<(), FileError> {
        self.sync_handle.sync_data().map_err(|source| FileError::Io { path: self.path.clone(), source })
    }

    /// What an fdatasync of the complete chunks so far needs, for a [`Syncer`](crate::durability::Syncer).
    pub fn sync_request(&self) -> SyncRequest {
        SyncRequest {
            file: Arc::clone(&self.sync_handle),
            path: self.path.clone(),
            through_sequence: self.flushed_sequence,
        }
    }

    /// Time since the last [`LogFile::flush_chunk`].
    pub fn since_last_chunk(&self) -> Duration {
        self.last_chunk.elapsed()
    }

    /// Time since the file was created.
    pub fn age(&self) -> Duration {
        self.opened.elapsed()
    }

    /// Bytes of the file as the kernel has them: up to the last complete chunk.
    pub fn size(&self) -> u64 {
        self.flushed.get()
    }

    /// The last state sequence in a complete chunk of this file.
    pub fn flushed_sequence(&self) -> Option<u64> {
        self.flushed_sequence
    }

    /// The last state sequence written to this file.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last_sequence
    }

    /// State samples written to this file.
    pub fn state_messages(&self) -> u64 {
        self.state_messages
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the summary and footer, flushes and fsyncs. Returns the path; if that fails, the
    /// file is abandoned (see [`LogFile::abandon`]) and returned with the error.
    pub fn finish(mut self) -> Result<PathBuf, Box<Unfinished>> {
        let last_chunk_end = self.flushed.get();
        if let Err(e) = self.writer.finish() {
            let error = self.mcap_err(e);
            return Err(Box::new(Unfinished { error, abandoned: self.abandon() }));
        }
        let abandoned = self.leftovers();
        let mut sink = self.writer.into_inner();
        match sink.inner.flush().and_then(|()| sink.inner.get_ref().sync_all()) {
            Ok(()) => Ok(abandoned.path),
            Err(source) => {
                let (file, _) = sink.inner.into_parts();
                cut_back(&file, last_chunk_end);
                Err(Box::new(Unfinished { error: FileError::Io { path: abandoned.path.clone(), source }, abandoned }))
            }
        }
    }

    /// Gives up on the file after a write error: whatever of the failed chunk reached the
    /// file is cut off, so that it ends on its last complete chunk (like a file whose writer
    /// was killed: `verify` reads it, `recover` completes it). Returns what that chunk held.
    pub fn abandon(mut self) -> Abandoned {
        let abandoned = self.leftovers();
        let last_chunk_end = self.flushed.get();
        let sink = self.writer.into_inner();
        // The buffer holds the rest of the failed chunk: drop it unwritten.
        let (file, _) = sink.inner.into_parts();
        cut_back(&file, last_chunk_end);
        abandoned
    }

    fn leftovers(&mut self) -> Abandoned {
        Abandoned {
            path: self.path.clone(),
            lost_states: self.open_states,
            records: std::mem::take(&mut self.open_records),
            last_flushed_sequence: self.flushed_sequence,
        }
    }
}

/// Truncates `file` to `len` and syncs it (best effort: the disk may be failing).
fn cut_back(file: &File, len: u64) {
    let _ = file.set_len(len);
    let _ = file.sync_data();
}
