//! Reading a log back: `exo-logger verify`.
//!
//! The file is read through [`crate::intact`]: front to back (no index needed), each chunk's
//! CRC checked before its messages count, up to the first record that is incomplete or damaged
//! — so a file whose writer was SIGKILLed yields every chunk completed before the kill. Whether
//! the file was closed properly is decided by its footer and summary.

use std::collections::BTreeMap;
use std::path::Path;

use exo_client_common::json::{EventJson, GapJson, GapKind, StateJson, EVENTS_TOPIC, GAPS_TOPIC, STATE_TOPIC};
use mcap::read::Options;
use mcap::records::Record;

use crate::intact::IntactRecords;

/// Why a file cannot be read at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// It cannot be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// It does not start like an MCAP file.
    #[error("{path}: not an MCAP file ({reason})")]
    NotMcap {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// A state sample as read back.
#[derive(Debug, Clone)]
pub struct StateRecord {
    /// MCAP log time (logger CLOCK_REALTIME at receipt), ns.
    pub log_time: u64,
    /// MCAP publish time (exod CLOCK_MONOTONIC), ns.
    pub publish_time: u64,
    /// The decoded sample.
    pub state: StateJson,
}

/// Everything readable in a file, in file order.
#[derive(Debug, Clone, Default)]
pub struct Contents {
    /// State samples.
    pub states: Vec<StateRecord>,
    /// Gap / restart / discontinuity records.
    pub gaps: Vec<GapJson>,
    /// Events on the events topic (`verify` counts them, does not interpret them).
    pub events: u64,
    /// The events that decoded, in file order (`exod replay` applies their commands).
    pub event_records: Vec<EventJson>,
    /// Messages on other topics.
    pub other_messages: u64,
    /// State and event messages whose JSON did not decode.
    pub undecodable: u64,
    /// The schemas embedded in the file, by name (JSON; `null` if one is not JSON).
    pub schemas: BTreeMap<String, serde_json::Value>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Complete chunks read.
    pub chunks: u64,
    /// Whether the footer and summary are present (the writer finished the file).
    pub complete: bool,
    /// Where reading stopped early, if it did: the reader's error.
    pub damage: Option<String>,
}

/// Reads `path` (see the module documentation).
pub fn read(path: &Path) -> Result<Contents, ReadError> {
    let shown = path.display().to_string();
    let buf = std::fs::read(path).map_err(|source| ReadError::Io { path: shown.clone(), source })?;
    read_bytes(&buf).map_err(|reason| ReadError::NotMcap { path: shown, reason })
}

/// Reads an in-memory file. `Err` only if it is not an MCAP file at all.
pub fn read_bytes(buf: &[u8]) -> Result<Contents, String> {
    if buf.is_empty() {
        return Err("the file is empty".into());
    }
    if buf.len() < mcap::MAGIC.len() || &buf[..mcap::MAGIC.len()] != mcap::MAGIC {
        return Err("wrong magic bytes".into());
    }
    let mut c = Contents {
        complete: mcap::read::footer(buf).is_ok() && matches!(mcap::Summary::read(buf), Ok(Some(_))),
        ..Contents::default()
    };

    // Complete chunk records, for the report (their CRCs are checked below).
    let mut saw_data_end = false;
    match mcap::read::LinearReader::new_with_options(buf, Options::IgnoreEndMagic.into()) {
        Ok(reader) => {
            for record in reader {
                match record {
                    Ok(Record::Chunk { .. }) => c.chunks += 1,
                    Ok(Record::DataEnd(_)) => break,
                    Ok(_) => {}
                    Err(_) => break,
                }
            }
        }
        Err(e) => return Err(e.to_string()),
    }

    // Metadata and messages: only what is intact.
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut records = IntactRecords::new(buf);
    for record in records.by_ref() {
        match record {
            Record::Metadata(m) => {
                c.metadata.insert(m.name, m.metadata);
            }
            Record::Schema { header, data } => {
                c.schemas.insert(header.name, serde_json::from_slice(&data).unwrap_or_default());
            }
            Record::Channel(ch) => {
                topics.insert(ch.id, ch.topic);
            }
            Record::Message { header, data } => {
                let topic = topics.get(&header.channel_id).map(String::as_str);
                match topic {
                    Some(STATE_TOPIC) => match serde_json::from_slice::<StateJson>(&data) {
                        Ok(state) => c.states.push(StateRecord {
                            log_time: header.log_time,
                            publish_time: header.publish_time,
                            state,
                        }),
                        Err(_) => c.undecodable += 1,
                    },
                    Some(GAPS_TOPIC) => match serde_json::from_slice::<GapJson>(&data) {
                        Ok(g) => c.gaps.push(g),
                        Err(_) => c.undecodable += 1,
                    },
                    Some(EVENTS_TOPIC) => {
                        c.events += 1;
                        match serde_json::from_slice::<EventJson>(&data) {
                            Ok(e) => c.event_records.push(e),
                            Err(_) => c.undecodable += 1,
                        }
                    }
                    _ => c.other_messages += 1,
                }
            }
            Record::DataEnd(_) => {
                saw_data_end = true;
                break;
            }
            _ => {}
        }
    }
    c.damage = records.damage.take();
    if !saw_data_end && c.damage.is_none() && !c.complete {
        c.damage = Some("the file ends without a data-end record (the writer did not finish it)".into());
    }
    if c.damage.is_some() {
        c.complete = false;
    }
    Ok(c)
}

/// The numbers `verify` prints.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Report {
    /// State samples read.
    pub samples: u64,
    /// Events read.
    pub events: u64,
    /// exod sessions in the file (restarts + 1, if any sample).
    pub sessions: u64,
    /// Gap records.
    pub gaps: u64,
    /// Samples missing from the log according to the gap, restart and dropped records.
    pub lost: u64,
    /// Of those, samples the logger received but could not write (dropped records).
    pub dropped: u64,
    /// Discontinuity records.
    pub discontinuities: u64,
    /// Samples and events the recorder rejected as foreign (not from the exod holding the
    /// prefix lock), per its `foreign` records.
    pub foreign: u64,
    /// State samples whose session differs from the one before without a restart: samples of
    /// two publishers interleaved in the file.
    pub session_switches: u64,
    /// Gaps found by checking the sequences themselves (within each session).
    pub sequence_gaps: u64,
    /// Samples missing according to the sequences themselves.
    pub sequence_lost: u64,
    /// First and last publish time (exod monotonic), ns.
    pub publish_span: Option<(u64, u64)>,
    /// First and last log time (realtime), ns.
    pub log_span: Option<(u64, u64)>,
}

impl Report {
    /// Whether anything not from the one exod was seen: `verify` then fails.
    pub fn has_foreign(&self) -> bool {
        self.foreign > 0 || self.session_switches > 0
    }
}

/// Computes the [`Report`] of `c`.
pub fn report(c: &Contents) -> Report {
    let mut r = Report { samples: c.states.len() as u64, events: c.events, ..Report::default() };
    for g in &c.gaps {
        match g.kind {
            GapKind::Gap => r.gaps += 1,
            GapKind::Restart => {}
            GapKind::Discontinuity => r.discontinuities += 1,
            GapKind::Foreign => {
                r.foreign += g.lost;
                continue;
            }
            GapKind::Dropped => r.dropped += g.lost,
        }
        r.lost += g.lost;
    }
    let mut last: Option<(u64, &str)> = None;
    for s in &c.states {
        let seq = s.state.sequence;
        match last {
            None => r.sessions = 1,
            Some((l, _)) if seq <= l => r.sessions += 1,
            Some((_, session)) if session != s.state.session => r.session_switches += 1,
            Some((l, _)) if seq == l + 1 => {}
            Some((l, _)) => {
                r.sequence_gaps += 1;
                r.sequence_lost += seq - l - 1;
            }
        }
        last = Some((seq, &s.state.session));
    }
    if let (Some(first), Some(last)) = (c.states.first(), c.states.last()) {
        r.publish_span = Some((first.publish_time, last.publish_time));
        r.log_span = Some((first.log_time, last.log_time));
    }
    r
}

/// The text `exo-logger verify` prints.
pub fn render(path: &Path, c: &Contents, r: &Report) -> String {
    use exo_client_common::clock::utc_rfc3339;
    let mut out = String::new();
    let mut line = |s: String| {
        out.push_str(&s);
        out.push('\n');
    };
    line(format!("file: {}", path.display()));
    if c.complete {
        line("status: complete (closed properly: summary and footer present)".into());
    } else {
        line(format!(
            "status: TRUNCATED or damaged: recovered everything before the damage ({} complete chunks); {}",
            c.chunks,
            c.damage.as_deref().unwrap_or("no footer")
        ));
    }
    if let Some(info) = c.metadata.get("exo-logger") {
        let get = |k: &str| info.get(k).map(String::as_str).unwrap_or("?");
        line(format!(
            "recorded: {} by exo-logger {} (protocol v{}, prefix {}, file {})",
            get("start_time_utc"),
            get("logger_version"),
            get("ipc_protocol_version"),
            get("prefix"),
            get("file_index")
        ));
    }
    if c.metadata.contains_key("exod-config") {
        line("exod config: embedded (metadata exod-config)".into());
    }
    let sessions: Vec<_> =
        c.metadata.iter().filter(|(name, _)| name.starts_with(crate::session::RECORD_PREFIX)).collect();
    line(format!("exercise sessions: {}", sessions.len()));
    for (name, m) in sessions {
        line(format!("  {}", crate::session::summary_line(name, m)));
    }
    line(format!("samples: {}", r.samples));
    line(format!("events: {}", r.events));
    match (r.publish_span, r.log_span) {
        (Some((p0, p1)), Some((l0, l1))) => line(format!(
            "time span: {:.3} s (exod monotonic {:.3} s .. {:.3} s; logged {} .. {})",
            p1.saturating_sub(p0) as f64 / 1e9,
            p0 as f64 / 1e9,
            p1 as f64 / 1e9,
            utc_rfc3339(l0),
            utc_rfc3339(l1)
        )),
        _ => line("time span: none (no samples)".into()),
    }
    line(format!("sessions: {} (exod restarts: {})", r.sessions, r.sessions.saturating_sub(1)));
    line(format!("discontinuities: {}", r.discontinuities));
    line(format!("gaps: {}", r.gaps));
    line(format!("lost samples: {}", r.lost));
    if r.dropped > 0 {
        line(format!("  of which dropped by the logger (could not write): {}", r.dropped));
    }
    line(format!("sequence check: {} gaps, {} samples missing", r.sequence_gaps, r.sequence_lost));
    if r.foreign > 0 {
        line(format!(
            "FOREIGN: {} samples/events not from the exod holding the prefix lock were offered and rejected",
            r.foreign
        ));
    }
    if r.session_switches > 0 {
        line(format!(
            "FOREIGN: {} samples switch session without a restart: two publishers are interleaved",
            r.session_switches
        ));
    }
    if c.undecodable > 0 {
        line(format!("undecodable messages: {}", c.undecodable));
    }
    out
}
