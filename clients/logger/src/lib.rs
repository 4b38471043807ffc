//! exo-logger: records exod's `state` and `events` streams into MCAP files, and reads them
//! back.
//!
//! * [`record`]: the recording loop — drains a 4096-sample subscriber, tracks sequence
//!   numbers ([`tracker`]) and writes gap, restart and discontinuity records, closes an lz4
//!   chunk at least every 100 ms (so a SIGKILL loses at most that), rotates files by size and
//!   age, and finishes the file (summary, footer, fsync) on SIGTERM/SIGINT.
//! * [`file`]: one MCAP file: JSON messages with embedded JSON schemas (any MCAP reader can
//!   decode them), metadata with versions, start time and exod's config.
//! * [`verify`]: reads a file — also one whose writer was killed — up to the first damage and
//!   reports samples, time span, gaps and lost samples.
//! * [`export`]: state samples to CSV.

pub mod durability;
pub mod export;
pub mod file;
pub mod intact;
pub mod record;
pub mod recover;
pub mod retention;
pub mod session;
pub mod tracker;
pub mod verify;
