//! Where one exod and its clients meet: the **runtime directory** and the service-name prefix.
//!
//! ```text
//! <runtime_dir>/                  0750 exo:exo (tmpfiles: /run/exo)
//!   iceoryx2/                     0700 exo: the iceoryx2 domain (state, events, heartbeat)
//!   exod.<prefix>.lock            the one-master lock of the prefix; says pid and session
//!   exod.<prefix>.sock            exod's command socket (SOCK_SEQPACKET, 0660)
//!   can.<interface>.lock          the one-master lock of a CAN interface
//! ```
//!
//! (`<prefix>` with `/` written as `+`, a character prefixes cannot contain.)
//!
//! The runtime directory is `[paths] runtime_dir` (exod) or `--runtime-dir` (clients), else
//! `$EXO_RUNTIME_DIR`, else `/run/exo` when it exists or the process is root, else
//! `$XDG_RUNTIME_DIR/exo` (a developer's exod and clients, `--no-rt`); see
//! [`default_runtime_dir`]. It must be on a tmpfs: iceoryx2's segments are files there.
//!
//! The locks are open file description (OFD) locks (`fcntl(F_OFD_SETLK)`): they belong to the
//! open file, so they vanish with the process however it dies (a SIGKILLed exod never blocks a
//! restart), and a reader can test them (`F_OFD_GETLK`) without taking them, so a reader never
//! makes a starting exod believe another one runs.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use iceoryx2::prelude::SemanticString;

use crate::bus::Namespace;

/// The system runtime directory (created by `systemd/exo.tmpfiles`).
pub const SYSTEM_RUNTIME_DIR: &str = "/run/exo";
/// The environment variable that names the runtime directory for exod and the clients.
pub const RUNTIME_DIR_ENV: &str = "EXO_RUNTIME_DIR";
/// The iceoryx2 root inside the runtime directory.
pub const ICEORYX2_DIR: &str = "iceoryx2";
/// Longest path a unix socket address holds (`sun_path` is 108 bytes with the NUL).
pub const MAX_SOCKET_PATH: usize = 107;

/// What went wrong with the runtime directory or a lock.
#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    /// No runtime directory could be chosen.
    #[error(
        "no runtime directory: {SYSTEM_RUNTIME_DIR} does not exist and XDG_RUNTIME_DIR is not set; \
         set [paths] runtime_dir, --runtime-dir or {RUNTIME_DIR_ENV}"
    )]
    NoRuntimeDir,
    /// The runtime directory path is unusable (relative, or too long for a socket address).
    #[error("runtime directory {dir}: {reason}")]
    BadRuntimeDir {
        /// The directory.
        dir: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The runtime directory does not exist (a client: exod has not run here).
    #[error("runtime directory {0} does not exist: exod has not started here (wrong --runtime-dir?)")]
    Missing(PathBuf),
    /// A file or directory of the domain belongs to another user.
    #[error(
        "{path} belongs to user {owner} (uid {owner_uid}), this process runs as uid {uid}: only {owner}'s \
         processes may open exod's iceoryx2 domain; run as {owner} (sudo -u {owner} ...)"
    )]
    WrongUser {
        /// The path.
        path: PathBuf,
        /// Its owner's name (or the uid as text).
        owner: String,
        /// Its owner's uid.
        owner_uid: u32,
        /// This process's effective uid.
        uid: u32,
    },
    /// The lock is held by another process.
    #[error("{what} is already driven by another exod ({holder}; lock {path})")]
    Held {
        /// What the lock protects, e.g. "prefix \"exo\"".
        what: String,
        /// The lock file.
        path: PathBuf,
        /// What the holder wrote into it (pid, session), or a note that it said nothing.
        holder: String,
    },
    /// A system call on a file of the domain failed.
    #[error("{path}: {what}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// What was attempted.
        what: &'static str,
        /// Why it failed.
        source: std::io::Error,
    },
}

fn io<'a>(path: &'a Path, what: &'static str) -> impl FnOnce(std::io::Error) -> DomainError + 'a {
    move |source| DomainError::Io { path: path.to_owned(), what, source }
}

/// The runtime directory exod and the clients use when none is given: `$EXO_RUNTIME_DIR`, else
/// [`SYSTEM_RUNTIME_DIR`] if it exists or this process is root, else `$XDG_RUNTIME_DIR/exo`.
pub fn default_runtime_dir() -> Result<PathBuf, DomainError> {
    runtime_dir_from(
        std::env::var_os(RUNTIME_DIR_ENV).map(PathBuf::from),
        Path::new(SYSTEM_RUNTIME_DIR).exists() || effective_uid() == 0,
        std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from),
    )
}

fn runtime_dir_from(env: Option<PathBuf>, system: bool, xdg: Option<PathBuf>) -> Result<PathBuf, DomainError> {
    if let Some(dir) = env.filter(|d| !d.as_os_str().is_empty()) {
        return Ok(dir);
    }
    if system {
        return Ok(PathBuf::from(SYSTEM_RUNTIME_DIR));
    }
    match xdg.filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => Ok(dir.join("exo")),
        None => Err(DomainError::NoRuntimeDir),
    }
}

/// This process's effective uid.
pub fn effective_uid() -> u32 {
    nix::unistd::geteuid().as_raw()
}

/// The name of user `uid` from the user database, or the number as text.
pub fn user_name(uid: u32) -> String {
    nix::unistd::User::from_uid(uid.into()).ok().flatten().map_or_else(|| uid.to_string(), |u| u.name)
}

/// `prefix` as one file-name component: `/` becomes `+` (prefixes never contain `+`).
fn file_component(prefix: &str) -> String {
    prefix.replace('/', "+")
}

struct Inner {
    runtime_dir: PathBuf,
    ns: Namespace,
    /// Remove the runtime directory when the last handle goes (test domains).
    remove_on_drop: bool,
}

impl Drop for Inner {
    fn drop(&mut self) {
        if self.remove_on_drop {
            let _ = std::fs::remove_dir_all(&self.runtime_dir);
        }
    }
}

/// One exod's meeting place: runtime directory and prefix. Cheap to clone.
#[derive(Clone)]
pub struct Domain {
    inner: Arc<Inner>,
}

impl core::fmt::Debug for Domain {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Domain").field("runtime_dir", &self.inner.runtime_dir).field("ns", &self.inner.ns).finish()
    }
}

impl Domain {
    /// The domain of `ns` in `runtime_dir` (an absolute path; nothing is created here).
    pub fn new(runtime_dir: impl Into<PathBuf>, ns: Namespace) -> Result<Domain, DomainError> {
        let runtime_dir = runtime_dir.into();
        let dir = runtime_dir.clone();
        let bad = |reason: String| DomainError::BadRuntimeDir { dir: dir.clone(), reason };
        if !runtime_dir.is_absolute() {
            return Err(bad("must be an absolute path".into()));
        }
        let domain = Domain { inner: Arc::new(Inner { runtime_dir, ns, remove_on_drop: false }) };
        let socket = domain.socket_path();
        if socket.as_os_str().len() > MAX_SOCKET_PATH {
            return Err(bad(format!(
                "too long: the command socket {} would exceed the {MAX_SOCKET_PATH} bytes of a unix socket address",
                socket.display()
            )));
        }
        if domain.iceoryx2_root().to_str().is_none_or(|s| iceoryx2::prelude::Path::new(s.as_bytes()).is_err()) {
            return Err(bad("not a path iceoryx2 accepts (UTF-8, at most 255 bytes)".into()));
        }
        Ok(domain)
    }

    /// The domain of `ns` in [`default_runtime_dir`].
    pub fn system(ns: Namespace) -> Result<Domain, DomainError> {
        Domain::new(default_runtime_dir()?, ns)
    }

    /// A domain of its own for one test: a fresh runtime directory (on `/dev/shm` when it
    /// exists, a tmpfs; else the temporary directory), 0700, removed with the last handle, and
    /// an isolated prefix ([`Namespace::isolated`]).
    pub fn isolated(label: &str) -> Domain {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let base = if Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = base.join(format!("exotest-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::DirBuilder::new().mode(0o700).create(&dir).expect("create a test runtime directory");
        let short: String = label.chars().take(24).collect();
        let d = Domain::new(&dir, Namespace::isolated(&short)).expect("test domain");
        Domain { inner: Arc::new(Inner { runtime_dir: dir, ns: d.ns().clone(), remove_on_drop: true }) }
    }

    /// The runtime directory.
    pub fn runtime_dir(&self) -> &Path {
        &self.inner.runtime_dir
    }

    /// The service-name prefix.
    pub fn ns(&self) -> &Namespace {
        &self.inner.ns
    }

    /// The iceoryx2 root: `<runtime_dir>/iceoryx2`.
    pub fn iceoryx2_root(&self) -> PathBuf {
        self.inner.runtime_dir.join(ICEORYX2_DIR)
    }

    /// exod's command socket: `<runtime_dir>/exod.<prefix>.sock`.
    pub fn socket_path(&self) -> PathBuf {
        self.inner.runtime_dir.join(format!("exod.{}.sock", file_component(self.inner.ns.prefix())))
    }

    /// The one-master lock of the prefix: `<runtime_dir>/exod.<prefix>.lock`.
    pub fn lock_path(&self) -> PathBuf {
        self.inner.runtime_dir.join(format!("exod.{}.lock", file_component(self.inner.ns.prefix())))
    }

    /// The one-master lock of CAN interface `interface`: `<runtime_dir>/can.<interface>.lock`.
    pub fn can_lock_path(&self, interface: &str) -> PathBuf {
        self.inner.runtime_dir.join(format!("can.{}.lock", file_component(interface)))
    }

    /// The iceoryx2 configuration of this domain: iceoryx2's defaults with the root at
    /// [`Domain::iceoryx2_root`]. No iceoryx2 config file is read (its lookup starts in the
    /// current directory).
    pub fn iceoryx2_config(&self) -> iceoryx2::config::Config {
        let mut config = iceoryx2::config::Config::default();
        let mut root = self.iceoryx2_root().to_string_lossy().into_owned();
        root.push('/');
        // Checked in Domain::new.
        let root = iceoryx2::prelude::Path::new(root.as_bytes()).expect("an iceoryx2 path");
        config.global.set_root_path(&root);
        config
    }

    /// For exod: creates the runtime directory (0750) and the iceoryx2 root (0700) if they do
    /// not exist, and checks that both belong to this process's user and are on a tmpfs.
    pub fn prepare(&self) -> Result<(), DomainError> {
        for (dir, mode) in [(self.runtime_dir().to_owned(), 0o750), (self.iceoryx2_root(), 0o700)] {
            match std::fs::DirBuilder::new().mode(mode).create(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(io(&dir, "cannot create the directory")(e)),
            }
        }
        self.check_owner(&self.iceoryx2_root())?;
        let root = self.iceoryx2_root();
        if !on_tmpfs(&root).map_err(io(&root, "cannot read its file system"))? {
            return Err(DomainError::BadRuntimeDir {
                dir: self.runtime_dir().to_owned(),
                reason: "is not on a tmpfs: iceoryx2's segments are files there and must live in memory".into(),
            });
        }
        Ok(())
    }

    /// For a client of the iceoryx2 domain (logger, supervisor): the runtime directory exists
    /// and the iceoryx2 root belongs to this process's user (created 0700 if missing, when the
    /// runtime directory is this user's). A process of another user (root included) is refused
    /// up front: the files it would create there could not be used by exod.
    pub fn check_iceoryx2_access(&self) -> Result<(), DomainError> {
        if !self.runtime_dir().is_dir() {
            return Err(DomainError::Missing(self.runtime_dir().to_owned()));
        }
        let root = self.iceoryx2_root();
        if !root.is_dir() {
            self.check_owner(self.runtime_dir())?;
            match std::fs::DirBuilder::new().mode(0o700).create(&root) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(io(&root, "cannot create the directory")(e)),
            }
        }
        self.check_owner(&root)
    }

    fn check_owner(&self, path: &Path) -> Result<(), DomainError> {
        let meta = std::fs::metadata(path).map_err(io(path, "cannot read its owner"))?;
        let uid = effective_uid();
        if meta.uid() != uid {
            return Err(DomainError::WrongUser {
                path: path.to_owned(),
                owner: user_name(meta.uid()),
                owner_uid: meta.uid(),
                uid,
            });
        }
        Ok(())
    }

    /// Takes the one-master lock of the prefix and writes `holder` into it.
    pub fn lock_prefix(&self, holder: &Holder) -> Result<Lock, DomainError> {
        Lock::acquire(&self.lock_path(), &format!("prefix {:?}", self.ns().prefix()), holder)
    }

    /// Takes the one-master lock of CAN interface `interface`.
    pub fn lock_can(&self, interface: &str, holder: &Holder) -> Result<Lock, DomainError> {
        Lock::acquire(&self.can_lock_path(interface), &format!("CAN interface {interface}"), holder)
    }

    /// The exod that holds the prefix lock now, if any (pid and session from the lock file).
    /// `Ok(None)`: no exod holds it (or it has not written its line yet).
    pub fn holder(&self) -> Result<Option<Holder>, DomainError> {
        Lock::holder(&self.lock_path())
    }
}

/// Whether `path` is on a tmpfs (or ramfs).
fn on_tmpfs(path: &Path) -> std::io::Result<bool> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(std::io::Error::other)?;
    let mut st: libc::statfs = unsafe { core::mem::zeroed() };
    // SAFETY: c is NUL-terminated, st is a valid out-pointer.
    if unsafe { libc::statfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    const TMPFS_MAGIC: i64 = 0x0102_1994;
    const RAMFS_MAGIC: i64 = 0x8584_58f6;
    Ok(matches!(st.f_type as i64, TMPFS_MAGIC | RAMFS_MAGIC))
}

/// What the holder of a lock writes into it: one line `pid=<pid> uid=<uid> session=<16 hex>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Holder {
    /// Its process id.
    pub pid: u32,
    /// Its user id.
    pub uid: u32,
    /// Its session id (random per start; in every state sample and event it publishes).
    pub session: u64,
}

impl Holder {
    /// This process with `session`.
    pub fn this_process(session: u64) -> Holder {
        Holder { pid: std::process::id(), uid: effective_uid(), session }
    }

    fn line(&self) -> String {
        format!("pid={} uid={} session={:016x}\n", self.pid, self.uid, self.session)
    }

    fn parse(text: &str) -> Option<Holder> {
        let mut pid = None;
        let mut uid = None;
        let mut session = None;
        for field in text.split_whitespace() {
            match field.split_once('=')? {
                ("pid", v) => pid = v.parse().ok(),
                ("uid", v) => uid = v.parse().ok(),
                ("session", v) => session = u64::from_str_radix(v, 16).ok(),
                _ => {}
            }
        }
        Some(Holder { pid: pid?, uid: uid?, session: session? })
    }
}

impl core::fmt::Display for Holder {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "pid {}, user {}, session {:016x}", self.pid, user_name(self.uid), self.session)
    }
}

/// A random 64-bit session id (never 0: 0 means "no session" in a payload).
pub fn new_session_id() -> u64 {
    let mut bytes = [0u8; 8];
    loop {
        // SAFETY: getrandom writes at most bytes.len() bytes into bytes.
        let n = unsafe { libc::getrandom(bytes.as_mut_ptr().cast(), bytes.len(), 0) };
        let id = u64::from_ne_bytes(bytes);
        if n == bytes.len() as isize && id != 0 {
            return id;
        }
    }
}

/// A held one-master lock. Dropping it (or the process ending, however) releases it.
#[derive(Debug)]
pub struct Lock {
    _file: File,
    path: PathBuf,
}

fn ofd_lock(file: &File, cmd: libc::c_int, kind: libc::c_short) -> std::io::Result<libc::flock> {
    let mut fl: libc::flock = unsafe { core::mem::zeroed() };
    fl.l_type = kind;
    fl.l_whence = libc::SEEK_SET as libc::c_short;
    // SAFETY: fcntl with an OFD lock command reads and (GETLK) writes the flock struct.
    if unsafe { libc::fcntl(file.as_raw_fd(), cmd, &mut fl) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(fl)
}

impl Lock {
    /// Opens (or creates, 0640) `path`, takes an exclusive OFD lock without waiting and writes
    /// `holder` into it. [`DomainError::Held`] if another process holds it.
    pub fn acquire(path: &Path, what: &str, holder: &Holder) -> Result<Lock, DomainError> {
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o640)
            .open(path)
            .map_err(io(path, "cannot open the lock file"))?;
        if let Err(e) = ofd_lock(&file, libc::F_OFD_SETLK, libc::F_WRLCK as libc::c_short) {
            if matches!(e.raw_os_error(), Some(libc::EAGAIN | libc::EACCES)) {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let holder = Holder::parse(&text).map_or_else(|| "it wrote nothing yet".to_owned(), |h| h.to_string());
                return Err(DomainError::Held { what: what.to_owned(), path: path.to_owned(), holder });
            }
            return Err(io(path, "cannot lock")(e));
        }
        let _ = std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o640));
        file.set_len(0).map_err(io(path, "cannot truncate the lock file"))?;
        file.seek(SeekFrom::Start(0)).map_err(io(path, "cannot write the lock file"))?;
        file.write_all(holder.line().as_bytes()).map_err(io(path, "cannot write the lock file"))?;
        Ok(Lock { _file: file, path: path.to_owned() })
    }

    /// Who holds the lock at `path` now, without taking it. `Ok(None)` if nobody does, the file
    /// does not exist, or the holder has not written its line yet.
    pub fn holder(path: &Path) -> Result<Option<Holder>, DomainError> {
        let mut file = match File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(path, "cannot open the lock file")(e)),
        };
        let fl = ofd_lock(&file, libc::F_OFD_GETLK, libc::F_WRLCK as libc::c_short)
            .map_err(io(path, "cannot test the lock"))?;
        if fl.l_type == libc::F_UNLCK as libc::c_short {
            return Ok(None);
        }
        let mut text = String::new();
        file.read_to_string(&mut text).map_err(io(path, "cannot read the lock file"))?;
        Ok(Holder::parse(&text))
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runtime_directory_is_chosen_in_order() {
        let p = |s: &str| Some(PathBuf::from(s));
        assert_eq!(runtime_dir_from(p("/x"), true, p("/run/user/1")).unwrap(), PathBuf::from("/x"));
        assert_eq!(runtime_dir_from(p(""), true, None).unwrap(), PathBuf::from(SYSTEM_RUNTIME_DIR));
        assert_eq!(runtime_dir_from(None, false, p("/run/user/1")).unwrap(), PathBuf::from("/run/user/1/exo"));
        assert!(matches!(runtime_dir_from(None, false, None), Err(DomainError::NoRuntimeDir)));
    }

    #[test]
    fn paths_of_a_domain() {
        let d = Domain::new("/run/exo", Namespace::new("lab/rig-1").unwrap()).unwrap();
        assert_eq!(d.socket_path(), PathBuf::from("/run/exo/exod.lab+rig-1.sock"));
        assert_eq!(d.lock_path(), PathBuf::from("/run/exo/exod.lab+rig-1.lock"));
        assert_eq!(d.can_lock_path("can0"), PathBuf::from("/run/exo/can.can0.lock"));
        assert_eq!(d.iceoryx2_root(), PathBuf::from("/run/exo/iceoryx2"));
        assert!(matches!(Domain::new("run/exo", Namespace::default()), Err(DomainError::BadRuntimeDir { .. })));
        let long = format!("/{}", "d".repeat(100));
        let e = Domain::new(long, Namespace::default()).unwrap_err().to_string();
        assert!(e.contains("unix socket address"), "{e}");
    }

    #[test]
    fn a_lock_is_exclusive_readable_without_taking_it_and_released_on_drop() {
        let d = Domain::isolated("lock");
        assert_eq!(d.holder().unwrap(), None);
        let me = Holder::this_process(0x1234_5678_9abc_def0);
        let lock = d.lock_prefix(&me).unwrap();
        assert_eq!(d.holder().unwrap(), Some(me));
        // A second open file description (another exod) cannot take it, and is told who has it.
        let e = d.lock_prefix(&Holder::this_process(1)).unwrap_err();
        assert!(matches!(e, DomainError::Held { .. }), "{e}");
        let text = e.to_string();
        assert!(text.contains(&format!("pid {}", std::process::id())) && text.contains("123456789abcdef0"), "{text}");
        // Testing it did not take it: the holder still has it, and after it goes it is free.
        drop(lock);
        assert_eq!(d.holder().unwrap(), None);
        let again = d.lock_prefix(&Holder::this_process(2)).unwrap();
        assert_eq!(d.holder().unwrap().map(|h| h.session), Some(2));
        drop(again);
    }

    #[test]
    fn holder_lines_parse() {
        let h = Holder { pid: 7, uid: 999, session: u64::MAX };
        assert_eq!(Holder::parse(&h.line()), Some(h));
        assert_eq!(Holder::parse(""), None);
        assert_eq!(Holder::parse("pid=1 uid=2"), None);
        assert_ne!(new_session_id(), new_session_id());
    }
}
