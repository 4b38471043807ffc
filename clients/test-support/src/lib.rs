//! What the clients' end-to-end tests share (a dev-dependency only): a child process whose
//! output lines are read to EOF by a thread joined at the end (no line lost to a race), waits
//! for a line with a timeout that only turns a hang into a failure, and the workspace's exod
//! beside the test binary.

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Only turns a hang into a failure; never a bound on how fast anything is.
pub const GENEROUS: Duration = Duration::from_secs(60);

/// A child's output lines, read to EOF by a thread joined at the end.
pub struct Lines {
    lines: Arc<(Mutex<Vec<String>>, Condvar)>,
    reader: Option<JoinHandle<()>>,
}

impl Lines {
    /// Reads `from` line by line on a thread of its own.
    pub fn read(from: impl Read + Send + 'static) -> Lines {
        let lines = Arc::new((Mutex::new(Vec::new()), Condvar::new()));
        let sink = lines.clone();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(from).lines().map_while(Result::ok) {
                sink.0.lock().unwrap().push(line);
                sink.1.notify_all();
            }
        });
        Lines { lines, reader: Some(reader) }
    }

    /// The first line for which `f` holds, waiting for it (at most [`GENEROUS`]).
    pub fn wait_for(&self, f: impl Fn(&str) -> bool) -> Option<String> {
        let deadline = Instant::now() + GENEROUS;
        let mut lines = self.lines.0.lock().unwrap();
        loop {
            if let Some(l) = lines.iter().find(|l| f(l)) {
                return Some(l.clone());
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            lines = self.lines.1.wait_timeout(lines, left).unwrap().0;
        }
    }

    /// The first line so far for which `f` holds.
    pub fn find(&self, f: impl Fn(&str) -> bool) -> Option<String> {
        self.lines.0.lock().unwrap().iter().find(|l| f(l)).cloned()
    }

    /// Everything so far.
    pub fn text(&self) -> String {
        self.lines.0.lock().unwrap().join("\n")
    }

    /// All lines, once the child has closed its end.
    fn finish(&mut self) -> String {
        if let Some(r) = self.reader.take() {
            r.join().unwrap();
        }
        self.text()
    }
}

/// A child process, killed if the test ends before it does.
pub struct Running {
    child: Child,
    /// Its stderr.
    pub stderr: Lines,
    /// Its stdout.
    pub stdout: Lines,
}

impl Running {
    /// Starts `p` with both outputs piped and read.
    pub fn spawn(mut p: Command) -> Running {
        let mut child = p.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("the child starts");
        let stderr = Lines::read(child.stderr.take().unwrap());
        let stdout = Lines::read(child.stdout.take().unwrap());
        Running { child, stderr, stdout }
    }

    /// Whether it has not exited yet.
    pub fn is_running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// SIGTERM, then its exit status and all of its stderr.
    pub fn stop(mut self) -> (Option<i32>, String) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let status = self.child.wait().unwrap();
        (status.code(), self.stderr.finish())
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The workspace's exod, built beside the test binary (`cargo test --workspace` builds it; a
/// test run alone needs `cargo build --profile ci -p exo-daemon --bin exod` first). Missing, it
/// fails the test, never skips it.
pub fn exod_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().and_then(|deps| deps.parent()).unwrap().join("exod");
    assert!(
        bin.is_file(),
        "{} is not built: `cargo test --workspace` builds it, or `cargo build --profile ci -p exo-daemon --bin exod`",
        bin.display()
    );
    bin
}
