//! Retention (`--max-total-mb`, `--min-free-mb`): the log directory stays within a total size
//! and its file system keeps a free-space floor, by deleting the oldest finished log files.
//!
//! Only regular files named `exo-*.mcap` directly in the directory are ever considered, never
//! the file being written, oldest first (modification time, then name). Each deletion is
//! reported to the caller, which logs it.

use std::io;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// What retention keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Retention {
    /// The log files together (the current one included) at most this many bytes.
    pub max_total_bytes: Option<u64>,
    /// At least this many bytes free on the file system.
    pub min_free_bytes: Option<u64>,
}

impl Retention {
    /// Whether anything is to be kept within bounds.
    pub fn is_on(&self) -> bool {
        self.max_total_bytes.is_some() || self.min_free_bytes.is_some()
    }
}

/// A log file in the directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    /// The file.
    pub path: PathBuf,
    /// Its size, bytes.
    pub size: u64,
    /// Its modification time.
    pub modified: SystemTime,
}

/// Why a file goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Why {
    /// The log files take `total` bytes, more than `max`.
    TotalAbove {
        /// Bytes before this deletion.
        total: u64,
        /// The bound.
        max: u64,
    },
    /// The file system has `free` bytes, less than `min`.
    FreeBelow {
        /// Bytes before this deletion.
        free: u64,
        /// The bound.
        min: u64,
    },
}

impl std::fmt::Display for Why {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mib = |b: u64| b as f64 / 1048576.0;
        match *self {
            Why::TotalAbove { total, max } => {
                write!(f, "the log files take {:.1} MiB, more than --max-total-mb {:.0}", mib(total), mib(max))
            }
            Why::FreeBelow { free, min } => {
                write!(f, "{:.1} MiB free, less than --min-free-mb {:.0}", mib(free), mib(min))
            }
        }
    }
}

/// One deletion done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Deletion {
    /// The file deleted.
    pub path: PathBuf,
    /// Its size.
    pub size: u64,
    /// Why.
    pub why: Why,
}

/// Whether `name` is a log file's name (`exo-*.mcap`).
pub fn is_log_name(name: &str) -> bool {
    name.starts_with("exo-") && name.ends_with(".mcap") && name.len() > "exo-.mcap".len()
}

/// The log files of `dir`, oldest first. Symbolic links and other non-regular files are left
/// out, and so is anything not named like a log file.
pub fn log_files(dir: &Path) -> io::Result<Vec<Entry>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let Some(name) = e.file_name().to_str().map(str::to_owned) else { continue };
        let Ok(meta) = e.path().symlink_metadata() else { continue };
        if !is_log_name(&name) || !meta.file_type().is_file() {
            continue;
        }
        v.push(Entry { path: e.path(), size: meta.len(), modified: meta.modified().unwrap_or(SystemTime::UNIX_EPOCH) });
    }
    v.sort_by(|a, b| (a.modified, &a.path).cmp(&(b.modified, &b.path)));
    Ok(v)
}

/// Bytes available to an unprivileged writer on the file system of `dir`.
pub fn free_bytes(dir: &Path) -> io::Result<u64> {
    let s = nix::sys::statvfs::statvfs(dir).map_err(io::Error::from)?;
    Ok((s.blocks_available() as u64).saturating_mul(s.fragment_size() as u64))
}

/// Which of `files` (oldest first) to delete, and why, given `free` bytes on the file system:
/// the oldest first until both bounds hold, never `current`.
pub fn plan(files: &[Entry], current: Option<&Path>, free: u64, keep: &Retention) -> Vec<(usize, Why)> {
    let mut total: u64 = files.iter().map(|e| e.size).sum();
    let mut free = free;
    let mut out = Vec::new();
    for (i, e) in files.iter().enumerate() {
        if Some(e.path.as_path()) == current {
            continue;
        }
        let why = match (keep.max_total_bytes, keep.min_free_bytes) {
            (Some(max), _) if total > max => Why::TotalAbove { total, max },
            (_, Some(min)) if free < min => Why::FreeBelow { free, min },
            _ => break,
        };
        out.push((i, why));
        total -= e.size;
        free = free.saturating_add(e.size);
    }
    out
}

/// Applies `keep` to `dir` now: deletes what [`plan`] says. Returns the deletions done and the
/// errors met (a file that cannot be deleted is reported and skipped).
pub fn enforce(dir: &Path, current: Option<&Path>, keep: &Retention) -> (Vec<Deletion>, Vec<String>) {
    let mut errors = Vec::new();
    if !keep.is_on() {
        return (Vec::new(), errors);
    }
    let files = match log_files(dir) {
        Ok(f) => f,
        Err(e) => return (Vec::new(), vec![format!("cannot list {}: {e}", dir.display())]),
    };
    let free = match free_bytes(dir) {
        Ok(f) => f,
        Err(e) => {
            errors.push(format!("cannot read the free space of {}: {e}", dir.display()));
            u64::MAX
        }
    };
    let mut done = Vec::new();
    for (i, why) in plan(&files, current, free, keep) {
        let e = &files[i];
        match std::fs::remove_file(&e.path) {
            Ok(()) => done.push(Deletion { path: e.path.clone(), size: e.size, why }),
            Err(err) => errors.push(format!("cannot delete {}: {err}", e.path.display())),
        }
    }
    (done, errors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn entry(name: &str, size: u64, age_s: u64) -> Entry {
        Entry {
            path: PathBuf::from(format!("/log/{name}")),
            size,
            modified: SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000 - age_s),
        }
    }

    #[test]
    fn names() {
        for ok in ["exo-20250101T000000Z.mcap", "exo-20250101T000000Z-2.mcap", "exo-x.recovered.mcap"] {
            assert!(is_log_name(ok), "{ok}");
        }
        for no in ["exo-.mcap", "notes.txt", "exo-1.mcap.tmp", "other-1.mcap", "exo-1.MCAP"] {
            assert!(!is_log_name(no), "{no}");
        }
    }

    #[test]
    fn the_oldest_go_first_until_the_total_fits_and_the_current_file_stays() {
        let files = [entry("a", 40, 300), entry("b", 40, 200), entry("c", 40, 100), entry("cur", 40, 0)];
        let keep = Retention { max_total_bytes: Some(100), min_free_bytes: None };
        let cur = Path::new("/log/cur");
        let p = plan(&files, Some(cur), 1 << 30, &keep);
        assert_eq!(p, [(0, Why::TotalAbove { total: 160, max: 100 }), (1, Why::TotalAbove { total: 120, max: 100 })]);
        // Everything but the current file, however small the bound.
        let keep = Retention { max_total_bytes: Some(1), min_free_bytes: None };
        let p: Vec<usize> = plan(&files, Some(cur), 1 << 30, &keep).into_iter().map(|(i, _)| i).collect();
        assert_eq!(p, [0, 1, 2]);
        assert!(plan(&files, Some(cur), 0, &Retention::default()).is_empty(), "retention off");
    }

    #[test]
    fn low_free_space_deletes_until_the_floor_holds() {
        let files = [entry("a", 40, 300), entry("b", 40, 200), entry("c", 40, 100)];
        let keep = Retention { max_total_bytes: None, min_free_bytes: Some(70) };
        assert_eq!(
            plan(&files, None, 10, &keep),
            [(0, Why::FreeBelow { free: 10, min: 70 }), (1, Why::FreeBelow { free: 50, min: 70 })]
        );
        assert!(plan(&files, None, 70, &keep).is_empty());
        assert_eq!(
            Why::FreeBelow { free: 3 << 20, min: 64 << 20 }.to_string(),
            "3.0 MiB free, less than --min-free-mb 64"
        );
    }

    #[test]
    fn only_log_files_are_listed_oldest_first_and_deleted() {
        let dir = std::env::temp_dir().join(format!("exo-retention-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let t0 = SystemTime::now() - Duration::from_secs(1000);
        for (i, name) in ["exo-2.mcap", "exo-1.mcap", "exo-3.mcap", "keep.txt"].iter().enumerate() {
            let f = std::fs::File::create(dir.join(name)).unwrap();
            f.set_len(1000).unwrap();
            // exo-2 is the oldest although its name sorts later: age decides.
            f.set_modified(t0 + Duration::from_secs(i as u64)).unwrap();
        }
        std::os::unix::fs::symlink(dir.join("exo-1.mcap"), dir.join("exo-link.mcap")).unwrap();
        let names: Vec<String> = log_files(&dir)
            .unwrap()
            .iter()
            .map(|e| e.path.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["exo-2.mcap", "exo-1.mcap", "exo-3.mcap"]);
        let keep = Retention { max_total_bytes: Some(1500), min_free_bytes: None };
        let (done, errors) = enforce(&dir, Some(&dir.join("exo-3.mcap")), &keep);
        assert!(errors.is_empty(), "{errors:?}");
        let gone: Vec<&Path> = done.iter().map(|d| d.path.as_path()).collect();
        assert_eq!(gone, [dir.join("exo-2.mcap"), dir.join("exo-1.mcap")]);
        assert!(dir.join("keep.txt").exists() && dir.join("exo-3.mcap").exists());
        assert!(free_bytes(&dir).unwrap() > 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
