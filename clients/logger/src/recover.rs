//! `exo-logger recover FILE [--out FILE]`: a complete, indexed MCAP file from one cut short by a
//! SIGKILL, a power cut or a full disk.
//!
//! Every intact record of the input ([`crate::intact`]: its complete, CRC-checked chunks) is
//! written again, schemas and channels with their original ids, messages with their times and
//! sequence numbers, metadata as it was, and the file is finished properly: chunk and message
//! indexes, statistics, summary and footer, so that any MCAP reader (also one that reads only
//! through the index, like Python `mcap`'s `make_reader`) opens it. A metadata record
//! `exo-logger-recover` says where it came from and what was cut off.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use mcap::records::{Metadata, Record};
use mcap::{Compression, WriteOptions};

use crate::file::CHUNK_SIZE;
use crate::intact::IntactRecords;

/// Why a file could not be recovered.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    /// The input cannot be read.
    #[error("{path}: {source}")]
    Read {
        /// The input.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// The input is not an MCAP file.
    #[error("{0}: not an MCAP file (wrong magic bytes)")]
    NotMcap(PathBuf),
    /// The output cannot be created (it must not exist) or written.
    #[error("{path}: {source}")]
    Write {
        /// The output.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// The MCAP writer refused a record (for instance a channel whose schema is missing).
    #[error("{path}: {source}")]
    Mcap {
        /// The output.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
}

/// What `recover` wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recovered {
    /// The output file.
    pub out: PathBuf,
    /// Messages written, per topic.
    pub messages: BTreeMap<String, u64>,
    /// Metadata records carried over.
    pub metadata: u64,
    /// Whether the input was already complete (then the output is a plain copy of its data).
    pub input_complete: bool,
    /// Where reading the input stopped, if it stopped early.
    pub damage: Option<String>,
}

/// The default output for `input`: `exo-X.mcap` → `exo-X.recovered.mcap`.
pub fn default_output(input: &Path) -> PathBuf {
    let stem = input.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    input.with_file_name(format!("{stem}.recovered.mcap"))
}

/// Recovers `input` into `output` (which must not exist).
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, RecoverError> {
    let buf = std::fs::read(input).map_err(|source| RecoverError::Read { path: input.to_owned(), source })?;
    if buf.len() < mcap::MAGIC.len() || &buf[..mcap::MAGIC.len()] != mcap::MAGIC {
        return Err(RecoverError::NotMcap(input.to_owned()));
    }
    let write_err = |source| RecoverError::Write { path: output.to_owned(), source };
    let mcap_err = |source| RecoverError::Mcap { path: output.to_owned(), source };
    let file = OpenOptions::new().write(true).create_new(true).open(output).map_err(write_err)?;
    let result = write_all(&buf, input, output, file);
    if result.is_err() {
        let _ = std::fs::remove_file(output);
    }
    result.map_err(|e| match e {
        Failure::Io(source) => write_err(source),
        Failure::Mcap(mcap::McapError::Io(source)) => write_err(source),
        Failure::Mcap(source) => mcap_err(source),
    })
}

enum Failure {
    Io(io::Error),
    Mcap(mcap::McapError),
}

impl From<mcap::McapError> for Failure {
    fn from(e: mcap::McapError) -> Self {
        Failure::Mcap(e)
    }
}

fn write_all(buf: &[u8], input: &Path, output: &Path, file: File) -> Result<Recovered, Failure> {
    let options = WriteOptions::new()
        .compression(Some(Compression::Lz4))
        .chunk_size(Some(CHUNK_SIZE))
        .library(format!("exo-logger/{} recover {}", env!("CARGO_PKG_VERSION"), mcap::LIBRARY_IDENTIFIER))
        .profile("");
    let mut writer = options.create(BufWriter::new(file))?;
    let mut out = Recovered {
        out: output.to_owned(),
        input_complete: mcap::read::footer(buf).is_ok() && matches!(mcap::Summary::read(buf), Ok(Some(_))),
        ..Recovered::default()
    };
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut records = IntactRecords::new(buf);
    for record in records.by_ref() {
        match record {
            Record::Schema { header, data } => {
                writer.add_schema_with_id(header.id, &header.name, &header.encoding, &data)?;
            }
            Record::Channel(c) => {
                writer.add_channel_with_id(c.id, c.schema_id, &c.topic, &c.message_encoding, &c.metadata)?;
                topics.insert(c.id, c.topic);
            }
            Record::Message { header, data } => {
                writer.write_to_known_channel(&header, &data)?;
                let topic = topics.get(&header.channel_id).cloned().unwrap_or_else(|| header.channel_id.to_string());
                *out.messages.entry(topic).or_default() += 1;
            }
            Record::Metadata(m) => {
                writer.write_metadata(&m)?;
                out.metadata += 1;
            }
            Record::DataEnd(_) => break,
            // Indexes, statistics and the summary are made anew; exo's files hold nothing else.
            _ => {}
        }
    }
    out.damage = records.damage.take();
    let mut info = BTreeMap::new();
    info.insert("source".to_owned(), input.display().to_string());
    info.insert("source_bytes".to_owned(), buf.len().to_string());
    info.insert("source_complete".to_owned(), out.input_complete.to_string());
    info.insert("source_damage".to_owned(), out.damage.clone().unwrap_or_default());
    info.insert("messages".to_owned(), out.messages.values().sum::<u64>().to_string());
    info.insert(
        "recovered_at_utc".to_owned(),
        exo_client_common::clock::utc_rfc3339(exo_client_common::clock::realtime_ns()),
    );
    writer.write_metadata(&Metadata { name: "exo-logger-recover".to_owned(), metadata: info })?;
    writer.finish()?;
    let mut w = writer.into_inner();
    w.flush().map_err(Failure::Io)?;
    w.get_ref().sync_all().map_err(Failure::Io)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_output_sits_beside_the_input() {
        assert_eq!(
            default_output(Path::new("/var/log/exo/exo-20250101T000000Z.mcap")),
            Path::new("/var/log/exo/exo-20250101T000000Z.recovered.mcap")
        );
        assert_eq!(default_output(Path::new("x")), Path::new("x.recovered.mcap"));
    }
}
