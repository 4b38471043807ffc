//! The marker of a running exod: written (and synced) in `paths.state_dir` before the rig is
//! brought up, removed only when `exod run` ends cleanly (exit status 0: a signal, `--duration`).
//! Found at start, it says that the previous exod on this prefix ended some other way (a crash,
//! a panic, the watchdog's SIGABRT, SIGKILL, a power cut, an error after start), and exod comes
//! up with [`fault::UNCLEAN_RESTART`](crate::safety::fault::UNCLEAN_RESTART) latched.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::config::PathsConfig;

/// The state directory cannot be used: a configuration problem (exit status 78).
#[derive(Debug, thiserror::Error)]
#[error("paths.state_dir: {0}")]
pub struct StateDirError(pub String);

/// The state directory `paths` names, or where it defaults to: `$STATE_DIRECTORY` (systemd's
/// `StateDirectory=`, its first entry), `$XDG_STATE_HOME/exo`, `$HOME/.local/state/exo`.
pub fn state_dir(paths: &PathsConfig, env: impl Fn(&str) -> Option<String>) -> Result<PathBuf, StateDirError> {
    if let Some(dir) = &paths.state_dir {
        return Ok(dir.clone());
    }
    let set = |k: &str| env(k).filter(|v| !v.is_empty());
    if let Some(dirs) = set("STATE_DIRECTORY") {
        return Ok(PathBuf::from(dirs.split(':').next().unwrap_or_default()));
    }
    if let Some(xdg) = set("XDG_STATE_HOME") {
        return Ok(Path::new(&xdg).join("exo"));
    }
    if let Some(home) = set("HOME") {
        return Ok(Path::new(&home).join(".local/state/exo"));
    }
    Err(StateDirError("not set, and none of $STATE_DIRECTORY, $XDG_STATE_HOME, $HOME is: set [paths] state_dir".into()))
}

/// A running exod's marker; dropping it leaves the file (an unclean end).
#[derive(Debug)]
pub struct RunMarker {
    path: PathBuf,
}

impl RunMarker {
    /// Creates `dir` if needed (0700) and writes the marker of this process for `prefix`.
    /// Returns it with the previous marker's content, if a previous exod left one.
    pub fn start(dir: &Path, prefix: &str) -> Result<(RunMarker, Option<String>), StateDirError> {
        let fail = |what: &str, e: std::io::Error| StateDirError(format!("{}: cannot {what}: {e}", dir.display()));
        create_private_dir(dir).map_err(|e| fail("create it", e))?;
        // One marker per iceoryx2 prefix: exods on other prefixes are other instances.
        let path = dir.join(format!("exod-{}.running", prefix.replace('/', "%")));
        let previous = match std::fs::read_to_string(&path) {
            Ok(text) => Some(text.trim().to_string()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(fail("read the marker", e)),
        };
        let text = format!(
            "pid {} started at {:.3} s of CLOCK_REALTIME, exod {}\n",
            std::process::id(),
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64()),
            env!("CARGO_PKG_VERSION")
        );
        let tmp = path.with_extension("tmp");
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, &path)?;
            // The rename itself must survive a power cut.
            std::fs::File::open(dir)?.sync_all()
        };
        write().map_err(|e| fail("write the marker", e))?;
        Ok((RunMarker { path }, previous))
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A clean end: the marker goes, the next start is not latched.
    pub fn clean(self) -> std::io::Result<()> {
        std::fs::remove_file(&self.path)
    }
}

fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new().recursive(true).mode(0o700).create(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_state_dir_defaults_to_systemd_then_xdg_then_home() {
        let paths = PathsConfig::default();
        fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
            move |k: &str| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
        }
        let all = [("STATE_DIRECTORY", "/var/lib/exo:/var/lib/other"), ("XDG_STATE_HOME", "/x"), ("HOME", "/h")];
        assert_eq!(state_dir(&paths, env(&all)).unwrap(), Path::new("/var/lib/exo"));
        assert_eq!(state_dir(&paths, env(&all[1..])).unwrap(), Path::new("/x/exo"));
        assert_eq!(state_dir(&paths, env(&all[2..])).unwrap(), Path::new("/h/.local/state/exo"));
        let e = state_dir(&paths, env(&[("HOME", "")])).unwrap_err().to_string();
        assert!(e.contains("paths.state_dir") && e.contains("[paths] state_dir"), "{e}");
        let given = PathsConfig { state_dir: Some("/etc/given".into()), ..PathsConfig::default() };
        assert_eq!(state_dir(&given, env(&all)).unwrap(), Path::new("/etc/given"));
    }

    #[test]
    fn a_marker_left_behind_is_reported_and_a_clean_end_removes_it() {
        let dir = std::env::temp_dir().join(format!("exod-marker-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (m, previous) = RunMarker::start(&dir.join("sub"), "exo/a").unwrap();
        assert_eq!(previous, None);
        assert!(m.path().ends_with("exod-exo%a.running"), "{}", m.path().display());
        drop(m); // a crash
        let (m, previous) = RunMarker::start(&dir.join("sub"), "exo/a").unwrap();
        assert!(previous.unwrap().contains(&format!("pid {}", std::process::id())));
        let (other, previous) = RunMarker::start(&dir.join("sub"), "exo/b").unwrap();
        assert_eq!(previous, None, "another prefix is another exod");
        m.clean().unwrap();
        other.clean().unwrap();
        let (m, previous) = RunMarker::start(&dir.join("sub"), "exo/a").unwrap();
        assert_eq!(previous, None, "after a clean end");
        m.clean().unwrap();
        std::fs::write(dir.join("file"), "").unwrap();
        let e = RunMarker::start(&dir.join("file"), "exo").unwrap_err().to_string();
        assert!(e.contains("paths.state_dir") && e.contains("cannot create"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
