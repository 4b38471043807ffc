//! Who may do what on the page, and the logins that say who someone is.
//!
//! Three roles, as in exod's access control (docs/ipc.md, "Roles"): a **viewer** needs no login
//! and sees the live view and may press STOP (a stop must always work); a **therapist** also
//! edits patient profiles and runs exercises; an **engineer** may do what a therapist may. The
//! users file holds one `name role hash` line per user, the hash an Argon2id PHC string
//! (`exo-hmi add-user` writes it). A login that succeeds gets a random 256-bit session token in
//! an `HttpOnly; SameSite=Strict` cookie; failed logins are rate-limited per address and per
//! user name ([`LoginLimiter`]).

use std::collections::{HashMap, VecDeque};
use std::io::Read;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;

/// A role on the page.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// No login: the live view and STOP.
    Viewer,
    /// Patient profiles and exercises.
    Therapist,
    /// What a therapist may.
    Engineer,
}

impl Role {
    /// `viewer`, `therapist`, `engineer`.
    pub fn name(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Therapist => "therapist",
            Role::Engineer => "engineer",
        }
    }

    /// The role of a users-file line (a viewer needs no account).
    pub fn parse(s: &str) -> Result<Role, String> {
        match s {
            "therapist" => Ok(Role::Therapist),
            "engineer" => Ok(Role::Engineer),
            _ => Err(format!("{s:?} is not a role with a login (therapist, engineer)")),
        }
    }
}

/// Why the users file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum UsersError {
    /// Reading or writing it.
    #[error("users file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A line that is not `name role hash`.
    #[error("users file {path} line {line}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// 1-based.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A user name or password that cannot be stored.
    #[error("{0}")]
    Refused(String),
}

/// One account.
#[derive(Debug, Clone)]
pub struct User {
    /// Login name.
    pub name: String,
    /// Role.
    pub role: Role,
    /// Argon2id PHC string.
    pub hash: String,
}

/// The accounts of the users file.
#[derive(Debug, Clone, Default)]
pub struct Users {
    users: Vec<User>,
}

/// A user name: 1..=32 of `[A-Za-z0-9._-]`.
pub fn valid_name(name: &str) -> bool {
    (1..=32).contains(&name.len()) && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

/// The shortest password `add-user` takes.
pub const MIN_PASSWORD_LEN: usize = 10;

impl Users {
    /// Reads the users file; a missing file is no users (only the viewer's page works).
    pub fn load(path: &Path) -> Result<Users, UsersError> {
        let shown = path.display().to_string();
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Users::default()),
            Err(source) => return Err(UsersError::Io { path: shown, source }),
        };
        let mut users = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let invalid = |message: String| UsersError::Invalid { path: shown.clone(), line: i + 1, message };
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [name, role, hash] = fields[..] else {
                return Err(invalid("expected `name role hash`".into()));
            };
            if !valid_name(name) {
                return Err(invalid(format!("{name:?} is not a user name ([A-Za-z0-9._-], 1..=32)")));
            }
            let role = Role::parse(role).map_err(invalid)?;
            PasswordHash::new(hash).map_err(|e| invalid(format!("not a PHC hash: {e}")))?;
            users.push(User { name: name.to_owned(), role, hash: hash.to_owned() });
        }
        Ok(Users { users })
    }

    /// Adds or replaces `name` and writes the file (atomically, mode 0600).
    pub fn add(path: &Path, name: &str, role: Role, password: &str) -> Result<(), UsersError> {
        if !valid_name(name) {
            return Err(UsersError::Refused(format!("{name:?} is not a user name ([A-Za-z0-9._-], 1..=32)")));
        }
        if password.chars().count() < MIN_PASSWORD_LEN {
            return Err(UsersError::Refused(format!("the password must have at least {MIN_PASSWORD_LEN} characters")));
        }
        let mut users = Users::load(path)?;
        let hash = hash_password(password).map_err(UsersError::Refused)?;
        users.users.retain(|u| u.name != name);
        users.users.push(User { name: name.to_owned(), role, hash });
        let shown = path.display().to_string();
        let io = |source| UsersError::Io { path: shown.clone(), source };
        let mut text = String::from("# exo-hmi users: name role argon2id-hash (written by `exo-hmi add-user`)\n");
        for u in &users.users {
            text.push_str(&format!("{} {} {}\n", u.name, u.role.name(), u.hash));
        }
        let tmp = path.with_extension("tmp");
        {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&tmp)
                .map_err(io)?;
            f.write_all(text.as_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// The user `name` if `password` is theirs. Takes an Argon2 verification's time whether
    /// or not the user exists (no telling names apart by the answer's delay).
    pub fn verify(&self, name: &str, password: &str) -> Option<&User> {
        let user = self.users.iter().find(|u| u.name == name);
        let hash = user.map_or(DECOY_HASH, |u| u.hash.as_str());
        let ok = PasswordHash::new(hash)
            .map(|h| Argon2::default().verify_password(password.as_bytes(), &h).is_ok())
            .unwrap_or(false);
        if ok {
            user
        } else {
            None
        }
    }

    /// How many accounts there are.
    pub fn len(&self) -> usize {
        self.users.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.users.is_empty()
    }
}

/// The hash an unknown user's password is checked against (of a random password nobody has).
const DECOY_HASH: &str =
    "$argon2id$v=19$m=19456,t=2,p=1$c2FsdHNhbHRzYWx0c2FsdA$3Ty2AzT2R7nDvxdbaZIxqRHrBQb2Q2Y0W9hRG8m4U0s";

/// `n` bytes from the kernel's random source.
pub fn random_bytes<const N: usize>() -> std::io::Result<[u8; N]> {
    let mut b = [0u8; N];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
    Ok(b)
}

/// The Argon2id (default parameters: 19 MiB, 2 passes) PHC string of `password`.
pub fn hash_password(password: &str) -> Result<String, String> {
    let salt = random_bytes::<16>().map_err(|e| format!("no random salt: {e}"))?;
    let salt = SaltString::encode_b64(&salt).map_err(|e| e.to_string())?;
    Argon2::default().hash_password(password.as_bytes(), &salt).map(|h| h.to_string()).map_err(|e| e.to_string())
}

/// A logged-in user's session.
#[derive(Debug, Clone)]
pub struct Session {
    /// Login name.
    pub user: String,
    /// Role.
    pub role: Role,
    expires: Instant,
}

/// How long a login lasts.
pub const SESSION_LIFETIME: Duration = Duration::from_secs(8 * 3600);

/// The sessions by token.
#[derive(Default)]
pub struct Sessions {
    by_token: Mutex<HashMap<String, Session>>,
}

impl Sessions {
    /// A new session for `user`; its token (64 hex digits).
    pub fn open(&self, user: &User) -> std::io::Result<String> {
        let token: String = random_bytes::<32>()?.iter().map(|b| format!("{b:02x}")).collect();
        let s = Session { user: user.name.clone(), role: user.role, expires: Instant::now() + SESSION_LIFETIME };
        let mut m = self.by_token.lock().unwrap_or_else(|p| p.into_inner());
        m.retain(|_, s| s.expires > Instant::now());
        m.insert(token.clone(), s);
        Ok(token)
    }

    /// The live session of `token`.
    pub fn get(&self, token: &str) -> Option<Session> {
        let m = self.by_token.lock().unwrap_or_else(|p| p.into_inner());
        m.get(token).filter(|s| s.expires > Instant::now()).cloned()
    }

    /// Ends the session of `token`.
    pub fn close(&self, token: &str) {
        self.by_token.lock().unwrap_or_else(|p| p.into_inner()).remove(token);
    }
}

/// Failed logins allowed per address and per user name within [`LOGIN_WINDOW`]; the next
/// attempt is refused unchecked until the oldest failure leaves the window.
pub const MAX_FAILED_LOGINS: usize = 5;
/// The rate limiter's window.
pub const LOGIN_WINDOW: Duration = Duration::from_secs(60);

/// Counts failed logins by key (`ip:…`, `user:…`).
#[derive(Default)]
pub struct LoginLimiter {
    failures: Mutex<HashMap<String, VecDeque<Instant>>>,
}

impl LoginLimiter {
    /// `Err(seconds to wait)` if any of `keys` has used up its failures.
    pub fn check(&self, keys: &[String], now: Instant) -> Result<(), u64> {
        let mut m = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        let mut wait = 0;
        for k in keys {
            if let Some(q) = m.get_mut(k) {
                while q.front().is_some_and(|t| now.duration_since(*t) >= LOGIN_WINDOW) {
                    q.pop_front();
                }
                if q.len() >= MAX_FAILED_LOGINS {
                    let left = LOGIN_WINDOW.saturating_sub(now.duration_since(q[0]));
                    wait = wait.max(left.as_secs().max(1));
                }
            }
        }
        if wait > 0 {
            Err(wait)
        } else {
            Ok(())
        }
    }

    /// Records a failed login for each of `keys`.
    pub fn failed(&self, keys: &[String], now: Instant) {
        let mut m = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        if m.len() > 10_000 {
            m.retain(|_, q| q.back().is_some_and(|t| now.duration_since(*t) < LOGIN_WINDOW));
        }
        for k in keys {
            m.entry(k.clone()).or_default().push_back(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stored_password_verifies_and_a_wrong_one_does_not() {
        let dir = std::env::temp_dir().join(format!("exo-hmi-users-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("users");
        Users::add(&path, "ann", Role::Therapist, "correct horse battery").unwrap();
        Users::add(&path, "eng", Role::Engineer, "another long one").unwrap();
        Users::add(&path, "ann", Role::Therapist, "changed password").unwrap();
        let users = Users::load(&path).unwrap();
        assert_eq!(users.len(), 2);
        assert_eq!(users.verify("ann", "changed password").map(|u| u.role), Some(Role::Therapist));
        assert!(users.verify("ann", "correct horse battery").is_none());
        assert!(users.verify("nobody", "changed password").is_none());
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("$argon2id$") && !text.contains("changed password"), "{text}");
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        assert!(matches!(Users::add(&path, "x", Role::Engineer, "short"), Err(UsersError::Refused(_))));
        assert!(matches!(Users::add(&path, "a b", Role::Engineer, "long enough pw"), Err(UsersError::Refused(_))));
        std::fs::write(&path, "ann therapist plaintext\n").unwrap();
        assert!(matches!(Users::load(&path), Err(UsersError::Invalid { line: 1, .. })));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_decoy_hash_parses_so_unknown_users_cost_a_verification() {
        assert!(PasswordHash::new(DECOY_HASH).is_ok());
    }

    #[test]
    fn the_sixth_failure_within_a_minute_is_refused_until_the_first_ages_out() {
        let l = LoginLimiter::default();
        let keys = vec!["ip:1".to_owned()];
        let t0 = Instant::now();
        for i in 0..MAX_FAILED_LOGINS {
            assert_eq!(l.check(&keys, t0), Ok(()), "attempt {i}");
            l.failed(&keys, t0);
        }
        assert!(l.check(&keys, t0 + Duration::from_secs(1)).is_err());
        assert_eq!(l.check(&["ip:2".to_owned()], t0), Ok(()));
        assert_eq!(l.check(&keys, t0 + LOGIN_WINDOW), Ok(()));
    }
}
