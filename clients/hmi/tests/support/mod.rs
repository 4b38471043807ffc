//! exod on the simulated rig in a domain of its own and exo-hmi in front of it, for the
//! end-to-end tests (`live.rs`, `browser.rs`). exod is the workspace's binary beside the test's
//! (`cargo build --profile ci -p exo-daemon --bin exod` when the test runs alone); a missing
//! exod fails, never skips.
#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command as Process, Stdio};

use exo_ipc_types::domain::Domain;

pub use exo_test_support::{exod_bin, Running, GENEROUS};

struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// exod, exo-hmi, their files.
pub struct Rig {
    pub domain: Domain,
    pub exod: Running,
    pub hmi: Running,
    pub addr: SocketAddr,
    pub dir: PathBuf,
    pub users: PathBuf,
    pub audit: PathBuf,
    _tmp: TempDir,
}

/// The therapist's password in every rig's users file.
pub const PASSWORD: &str = "knee-rehab-2026";

/// `exo-hmi add-user` with the password on stdin; its output and exit code.
pub fn add_user(users: &Path, role: &str, name: &str, password: &str) -> (Option<i32>, String) {
    let mut child = Process::new(env!("CARGO_BIN_EXE_exo-hmi"))
        .args(["add-user", "--role", role, "--users"])
        .arg(users)
        .arg(name)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A refused argument exits before it reads stdin: a broken pipe here is that, not an error.
    let _ = child.stdin.take().unwrap().write_all(format!("{password}\n").as_bytes());
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.code(), text)
}

/// Starts exod on the shipped config (its prefix, runtime and state directories in a domain of
/// the test's own; the overrun stop out of the way: a loaded test machine misses periods) and
/// exo-hmi in front of it, with a therapist `ann` and an engineer `eve`.
pub fn start(label: &str) -> Rig {
    start_with(label, &[])
}

/// [`start`] with more arguments for exo-hmi.
pub fn start_with(label: &str, hmi_args: &[&str]) -> Rig {
    start_full(label, hmi_args, &[])
}

/// [`start_with`] with more (from, to) edits of exod's config.
pub fn start_full(label: &str, hmi_args: &[&str], exod_edits: &[(&str, String)]) -> Rig {
    let domain = Domain::isolated(label);
    let dir = std::env::temp_dir().join(format!("exo-hmi-test-{}-{label}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/exod.toml")).unwrap();
    let edits = [
        ("prefix = \"exo\"", format!("prefix = \"{}\"", domain.ns().prefix())),
        ("overrun_limit = 10", "overrun_limit = 1000000".to_owned()),
        (
            "[paths]\n",
            format!(
                "[paths]\nruntime_dir = {:?}\nstate_dir = {:?}\n",
                domain.runtime_dir().display().to_string(),
                dir.join("state").display().to_string()
            ),
        ),
    ];
    let mut text = shipped;
    for (from, to) in edits.iter().map(|(f, t)| (*f, t.clone())).chain(exod_edits.iter().cloned()) {
        assert!(text.contains(from), "the shipped config has {from:?}");
        text = text.replace(from, &to);
    }
    let config = dir.join("exod.toml");
    std::fs::write(&config, text).unwrap();
    let users = dir.join("users");
    assert_eq!(add_user(&users, "therapist", "ann", PASSWORD).0, Some(0));
    assert_eq!(add_user(&users, "engineer", "eve", PASSWORD).0, Some(0));
    let mut p = Process::new(exod_bin());
    p.arg("run").arg("--config").arg(&config);
    if !nix::unistd::geteuid().is_root() {
        p.arg("--no-rt");
    }
    let exod = Running::spawn(p);
    let audit = dir.join("audit.log");
    let mut p = Process::new(env!("CARGO_BIN_EXE_exo-hmi"));
    p.args(["--listen", "127.0.0.1:0", "--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .arg("--exod-config")
        .arg(&config)
        .arg("--data-dir")
        .arg(dir.join("patients"))
        .arg("--users")
        .arg(&users)
        .arg("--audit")
        .arg(&audit)
        .args(hmi_args);
    let hmi = Running::spawn(p);
    let line = hmi
        .stdout
        .wait_for(|l| l.contains("listening on http://"))
        .unwrap_or_else(|| panic!("no listening line; stderr:\n{}", hmi.stderr.text()));
    let addr = line.split("http://").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    Rig { domain, exod, hmi, addr, dir: dir.clone(), users, audit, _tmp: TempDir(dir) }
}

/// An HTTP response: status, headers (names in lower case), body.
#[derive(Debug)]
pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: String,
}

impl Reply {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("{e}: {}", self.body))
    }
}

/// One request; `extra` headers as `Name: value` lines.
pub fn http(addr: SocketAddr, method: &str, path: &str, extra: &[String], body: Option<&str>) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(GENEROUS)).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\n");
    for h in extra {
        req.push_str(h);
        req.push_str("\r\n");
    }
    if let Some(b) = body {
        req.push_str(&format!("Content-Type: application/json\r\nContent-Length: {}\r\n", b.len()));
    }
    req.push_str("\r\n");
    req.push_str(body.unwrap_or(""));
    s.write_all(req.as_bytes()).unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").unwrap_or_else(|| panic!("no head: {raw:?}"));
    let mut lines = head.split("\r\n");
    let status = lines.next().unwrap().split(' ').nth(1).unwrap().parse().unwrap();
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(n, v)| (n.trim().to_ascii_lowercase(), v.trim().to_owned()))
        .collect();
    Reply { status, headers, body: body.to_owned() }
}

/// The page's own Origin header for `addr`.
pub fn origin(addr: SocketAddr) -> String {
    format!("Origin: http://{addr}")
}

/// POSTs JSON from the page's origin, with `cookie` if given.
pub fn post(addr: SocketAddr, path: &str, body: &str, cookie: Option<&str>) -> Reply {
    let mut h = vec![origin(addr)];
    if let Some(c) = cookie {
        h.push(format!("Cookie: {c}"));
    }
    http(addr, "POST", path, &h, Some(body))
}

/// Logs `user` in; the `name=token` of the session cookie.
pub fn login(addr: SocketAddr, user: &str, password: &str) -> Result<String, Reply> {
    let r = post(addr, "/api/login", &serde_json::json!({"user": user, "password": password}).to_string(), None);
    if r.status != 200 {
        return Err(r);
    }
    let c = r.header("set-cookie").expect("a session cookie");
    Ok(c.split(';').next().unwrap().to_owned())
}
