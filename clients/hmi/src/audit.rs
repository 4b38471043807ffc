//! The audit trail: every mutating action (login, logout, stop, a profile saved, an exercise
//! started, paused, resumed or stopped) is appended as one JSON line to the audit file, with
//! who did it, from where, and its outcome, and logged (tracing target `audit`).

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;
use std::sync::Mutex;

use exo_client_common::clock::realtime_ns;
use serde::Serialize;

/// The append-only audit file.
pub struct Audit {
    file: Mutex<File>,
}

/// One audited action.
#[derive(Debug, Serialize)]
pub struct Entry<'a> {
    /// Wall-clock time, ns since the epoch.
    pub time_ns: u64,
    /// The logged-in user, or `-` (the STOP needs no login).
    pub user: &'a str,
    /// Their role (`viewer` without a login).
    pub role: &'a str,
    /// The browser's address.
    pub peer: &'a str,
    /// What was done (`login`, `stop`, `save_profile`, ...).
    pub action: &'a str,
    /// Its object (a profile id, a user name), or empty.
    pub detail: &'a str,
    /// `ok`, or why not.
    pub outcome: &'a str,
}

impl Audit {
    /// Opens (creating, mode 0640) `path` for appending.
    pub fn open(path: &Path) -> std::io::Result<Audit> {
        use std::os::unix::fs::OpenOptionsExt;
        let file = OpenOptions::new().create(true).append(true).mode(0o640).open(path)?;
        Ok(Audit { file: Mutex::new(file) })
    }

    /// Appends one entry (and logs it). A failed write is logged as an error: the action
    /// itself already happened.
    pub fn record(&self, user: &str, role: &str, peer: &str, action: &str, detail: &str, outcome: &str) {
        let e = Entry { time_ns: realtime_ns(), user, role, peer, action, detail, outcome };
        tracing::info!(target: "audit", user, role, peer, action, detail, outcome, "audit");
        let mut line = serde_json::to_string(&e).unwrap_or_default();
        line.push('\n');
        let mut f = self.file.lock().unwrap_or_else(|p| p.into_inner());
        if let Err(err) = f.write_all(line.as_bytes()) {
            tracing::error!(error = %err, action, "cannot write the audit file");
        }
    }
}
