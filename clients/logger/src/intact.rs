//! The records of an MCAP file that are intact: read front to back (no index needed), chunks
//! unpacked, each chunk's CRC checked *before* any of its records is given out, up to the first
//! record that is incomplete or damaged. A file cut short by a SIGKILL, a power cut or a full
//! disk thus yields exactly the records of its complete chunks. `verify` and `recover` read
//! files through this one reader, so they always agree on what a file holds.

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Iterator over the intact records of a file in memory; see the module documentation.
pub struct IntactRecords<'a> {
    buf: &'a [u8],
    reader: LinearReader,
    done: bool,
    /// Why reading stopped early, if it did: the reader's error.
    pub damage: Option<String>,
}

impl<'a> IntactRecords<'a> {
    /// Reads `buf` (an MCAP file, its end magic not required).
    pub fn new(buf: &'a [u8]) -> Self {
        let options = LinearReaderOptions::default().with_skip_end_magic(true).with_prevalidate_chunk_crcs(true);
        IntactRecords { buf, reader: LinearReader::new_with_options(options), done: false, damage: None }
    }
}

impl Iterator for IntactRecords<'_> {
    type Item = Record<'static>;

    fn next(&mut self) -> Option<Record<'static>> {
        if self.done {
            return None;
        }
        while let Some(event) = self.reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let n = need.min(self.buf.len());
                    self.reader.insert(n).copy_from_slice(&self.buf[..n]);
                    self.reader.notify_read(n);
                    self.buf = &self.buf[n..];
                }
                Ok(LinearReadEvent::Record { data, opcode }) => match mcap::read::parse_record(opcode, data) {
                    Ok(record) => return Some(record.into_owned()),
                    Err(e) => {
                        self.damage = Some(e.to_string());
                        break;
                    }
                },
                Err(e) => {
                    self.damage = Some(e.to_string());
                    break;
                }
            }
        }
        self.done = true;
        None
    }
}
