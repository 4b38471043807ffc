//! exo-hmi in a real browser: Debian's headless Chromium driven over W3C WebDriver (its
//! `chromedriver`, spoken to here as plain HTTP + JSON, no client crate) against exod on the
//! simulated rig. Every step writes a screenshot to `$EXO_HMI_SCREENSHOTS` (default
//! `target/hmi-screenshots`).
//!
//! Ignored in a plain `cargo test`: it needs `chromium` and `chromium-driver`, which
//! tests/run-all.sh installs (as root) before it runs `cargo test -p exo-hmi --test browser --
//! --ignored`, or prints SKIP with the reason. Run alone, a missing chromedriver fails the test.

mod support;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use base64ct::{Base64, Encoding};
use exo_client_common::connect::{drain, Bus};
use exo_ipc_types::bus::qos;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{DaemonMode, Event, EventKind, StateSample};
use serde_json::{json, Value};
use support::{GENEROUS, PASSWORD};

/// One WebDriver call: method, path, body; the `value` of the answer (or its error).
fn wd(driver: SocketAddr, method: &str, path: &str, body: Option<Value>) -> Result<Value, String> {
    let mut s = TcpStream::connect(driver).map_err(|e| e.to_string())?;
    s.set_read_timeout(Some(GENEROUS)).unwrap();
    // Every POST carries a JSON object, an empty one when the command takes no parameters.
    let body =
        body.map(|b| b.to_string()).unwrap_or_else(|| if method == "POST" { "{}".into() } else { String::new() });
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {driver}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).map_err(|e| e.to_string())?;
    let mut r = BufReader::new(s);
    let mut len = None;
    let mut line = String::new();
    let mut status = 0;
    loop {
        line.clear();
        r.read_line(&mut line).map_err(|e| e.to_string())?;
        if status == 0 {
            status = line.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
        }
        if line == "\r\n" || line.is_empty() {
            break;
        }
        if let Some((n, v)) = line.split_once(':') {
            if n.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse::<usize>().ok();
            }
        }
    }
    let mut buf = Vec::new();
    match len {
        Some(n) => {
            buf.resize(n, 0);
            r.read_exact(&mut buf).map_err(|e| e.to_string())?;
        }
        None => {
            r.read_to_end(&mut buf).map_err(|e| e.to_string())?;
        }
    }
    let v: Value = serde_json::from_slice(&buf).map_err(|e| format!("{e}: {}", String::from_utf8_lossy(&buf)))?;
    if status == 200 {
        Ok(v["value"].clone())
    } else {
        Err(v["value"].to_string())
    }
}

/// A browser session.
struct Browser {
    driver: SocketAddr,
    session: String,
    shots: PathBuf,
    step: u32,
    _chromedriver: support::Running,
    _profile: PathBuf,
}

impl Browser {
    fn open() -> Browser {
        let bin = ["/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver"]
            .into_iter()
            .find(|p| std::path::Path::new(p).is_file())
            .expect("chromedriver (Debian: apt-get install chromium chromium-driver; tests/run-all.sh does)");
        let mut p = Process::new(bin);
        p.arg("--port=0").stdin(Stdio::null());
        let cd = support::Running::spawn(p);
        let line = cd
            .stdout
            .wait_for(|l| l.contains("started successfully on port"))
            .unwrap_or_else(|| panic!("chromedriver did not start: {}", cd.stderr.text()));
        let port: u16 = line.rsplit("port ").next().unwrap().trim_end_matches('.').trim().parse().unwrap();
        let driver = SocketAddr::from(([127, 0, 0, 1], port));
        let profile = std::env::temp_dir().join(format!("exo-hmi-chromium-{}", std::process::id()));
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": "/usr/bin/chromium",
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                         "--window-size=1280,1000", format!("--user-data-dir={}", profile.display())]
            }
        }}});
        let v = wd(driver, "POST", "/session", Some(caps)).expect("a Chromium session");
        let session = v["sessionId"].as_str().unwrap().to_owned();
        let shots = std::env::var_os("EXO_HMI_SCREENSHOTS")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../target/hmi-screenshots")));
        // Only this run's screenshots.
        let _ = std::fs::remove_dir_all(&shots);
        std::fs::create_dir_all(&shots).unwrap();
        Browser { driver, session, shots, step: 0, _chromedriver: cd, _profile: profile }
    }

    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Result<Value, String> {
        wd(self.driver, method, &format!("/session/{}{path}", self.session), body)
    }

    fn go(&self, url: &str) {
        self.call("POST", "/url", Some(json!({"url": url}))).unwrap();
    }

    fn find(&self, testid: &str) -> String {
        let v = self
            .call(
                "POST",
                "/element",
                Some(json!({"using": "css selector", "value": format!("[data-testid=\"{testid}\"]")})),
            )
            .unwrap_or_else(|e| panic!("{testid}: {e}"));
        v.as_object().unwrap().values().next().unwrap().as_str().unwrap().to_owned()
    }

    fn text(&self, testid: &str) -> String {
        let id = self.find(testid);
        self.call("GET", &format!("/element/{id}/text"), None).unwrap().as_str().unwrap_or("").to_owned()
    }

    fn click(&self, testid: &str) {
        let id = self.find(testid);
        self.call("POST", &format!("/element/{id}/click"), None).unwrap();
    }

    fn fill(&self, testid: &str, text: &str) {
        let id = self.find(testid);
        self.call("POST", &format!("/element/{id}/clear"), None).unwrap();
        self.call("POST", &format!("/element/{id}/value"), Some(json!({"text": text}))).unwrap();
    }

    /// Waits until `testid`'s text satisfies `f`; the text.
    fn wait_text(&self, testid: &str, f: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + GENEROUS;
        loop {
            let t = self.text(testid);
            if f(&t) {
                return t;
            }
            assert!(Instant::now() < deadline, "{testid} stayed {t:?}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Runs async JavaScript (the last argument is the callback); its result.
    fn script(&self, js: &str) -> Value {
        self.call("POST", "/execute/async", Some(json!({"script": js, "args": []}))).unwrap()
    }

    fn screenshot(&mut self, name: &str) {
        self.step += 1;
        let b64 = self.call("GET", "/screenshot", None).unwrap();
        let png = Base64::decode_vec(b64.as_str().unwrap()).unwrap();
        assert!(png.starts_with(b"\x89PNG"), "a PNG");
        std::fs::write(self.shots.join(format!("{:02}-{name}.png", self.step)), png).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = wd(self.driver, "DELETE", &format!("/session/{}", self.session), None);
        let _ = std::fs::remove_dir_all(&self._profile);
    }
}

/// exod's own record of a stop: every state sample's cycle and mode from before the stop until
/// the cycle that applied it, and its `stop_taken` event.
struct StopRecord {
    modes: Vec<(u64, Result<DaemonMode, exo_ipc_types::UnknownValue>)>,
    taken: Event,
}

/// Subscribes to exod's state and events (returns once the first sample came) and records
/// until a `stop_taken` event and the sample of the cycle it names have been seen.
fn record_stop(domain: &Domain) -> std::thread::JoinHandle<StopRecord> {
    let domain = domain.clone();
    let (ready_tx, ready) = std::sync::mpsc::channel();
    let recorder = std::thread::spawn(move || {
        let bus = Bus::new("hmi-browser-test", &domain).unwrap();
        let states = bus.state_subscriber(qos::STATE_SUBSCRIBER_MAX_BUFFER).unwrap();
        let events = bus.events_subscriber(qos::EVENTS_SUBSCRIBER_MAX_BUFFER).unwrap();
        let (mut modes, mut taken, mut ready_tx) = (Vec::new(), None::<Event>, Some(ready_tx));
        let deadline = Instant::now() + GENEROUS;
        loop {
            drain(&states, "state", |s: &StateSample| modes.push((s.cycle, s.mode())));
            drain(&events, "events", |e: &Event| {
                if e.kind() == Ok(EventKind::StopTaken) {
                    taken = Some(*e);
                }
            });
            if !modes.is_empty() {
                if let Some(tx) = ready_tx.take() {
                    tx.send(()).unwrap();
                }
            }
            if let Some(t) = taken {
                if modes.last().is_some_and(|(c, _)| *c as f64 >= t.new_value) {
                    return StopRecord { modes, taken: t };
                }
            }
            assert!(Instant::now() < deadline, "no stop_taken event and its cycle's sample");
            std::thread::sleep(Duration::from_millis(1));
        }
    });
    ready.recv_timeout(GENEROUS).expect("exod's state stream");
    recorder
}

fn number(s: &str) -> Option<f64> {
    s.trim().parse().ok()
}

#[test]
#[ignore = "needs chromium + chromium-driver: tests/run-all.sh installs them and runs it with --ignored"]
fn a_therapist_runs_a_session_in_chromium() {
    // exod starts disabled (no configured trajectory): the therapist enables it from the page.
    // exo-hmi runs as the test's user, whose group is made the operator's, as exo-hmi's unit
    // does with exo-operator (docs/hmi.md).
    let group = nix::unistd::Group::from_gid(nix::unistd::getgid()).unwrap().unwrap().name;
    let rig = support::start_full(
        "hmi-browser",
        &[],
        &[
            ("auto_start = true", "auto_start = false".to_owned()),
            ("operator = [\"exo-operator\"]", format!("operator = [\"{group}\"]")),
        ],
    );
    let mut b = Browser::open();
    b.go(&format!("http://{}/", rig.addr));

    // 1. The page is live: the numbers hold just a number.
    for id in ["knee-angle-deg", "reference-angle-deg", "interaction-torque-nm"] {
        b.wait_text(id, |t| number(t).is_some());
    }
    assert_eq!(b.wait_text("mode", |t| t != "—"), "disabled");
    assert!(b.text("supervisor").starts_with("absent"));
    assert_eq!(b.text("faults"), "none");
    // The plot redraws every animation frame; frames/s counts them over each second.
    let fps = number(&b.wait_text("plot-fps", |t| number(t).is_some_and(|v| v > 0.0))).unwrap();
    eprintln!("plot: {fps} frames/s in headless Chromium");
    b.screenshot("live");

    // 2. A wrong password is refused, on screen.
    b.fill("login-user", "ann");
    b.fill("login-password", "not her password");
    b.click("login-submit");
    b.wait_text("login-status", |t| t.contains("wrong user name or password"));
    b.screenshot("wrong-password");

    // 3. The therapist logs in and creates a profile; one outside the rig is refused.
    b.fill("login-password", PASSWORD);
    b.click("login-submit");
    assert_eq!(b.wait_text("user", |t| !t.is_empty()), "ann");
    for (id, v) in [
        ("profile-id", "P-0042"),
        ("profile-rom-min", "-3"),
        ("profile-rom-max", "120"),
        ("profile-max-speed", "90"),
        ("profile-max-torque", "12"),
    ] {
        b.fill(id, v);
    }
    b.click("profile-save");
    b.wait_text("profile-status", |t| t.contains("outside the rig's -5..95°"));
    b.screenshot("profile-outside-rig");
    b.fill("profile-rom-max", "60");
    b.fill("profile-notes", "week 3 after ACL repair");
    b.click("profile-save");
    b.wait_text("profile-status", |t| t == "saved P-0042");
    b.screenshot("profile-saved");

    // 4. An exercise outside the profile's range of motion is refused by exod, with its
    // reason on screen; then a 3-repetition one runs to the end, its progress on the page.
    b.click("cmd-enable");
    assert_eq!(b.wait_text("exercise-status", |t| !t.is_empty()), "accepted");
    b.wait_text("mode", |t| t == "enabled");
    let rest = number(&b.text("knee-angle-deg")).unwrap();
    for (id, v) in
        [("exercise-from", "10"), ("exercise-to", "70"), ("exercise-repetitions", "3"), ("exercise-period", "2")]
    {
        b.fill(id, v);
    }
    b.click("exercise-start");
    b.wait_text("exercise-status", |t| t.starts_with("rejected") && t.contains("outside_envelope"));
    b.screenshot("exercise-outside-rom");
    b.fill("exercise-to", "40");
    b.click("exercise-start");
    b.wait_text("exercise-status", |t| t == "accepted");
    b.wait_text("exercise-progress", |t| t == "1/3");
    b.wait_text("knee-angle-deg", |t| number(t).is_some_and(|v| (v - rest).abs() > 5.0));
    b.screenshot("exercise-running");
    b.wait_text("exercise-progress", |t| t == "3/3");
    b.wait_text("exercise-state", |t| t.starts_with("completed"));
    b.screenshot("exercise-completed");
    // The profile's pseudonymous id went with the exercise into exod's record of the session.
    let session = rig.exod.stderr.wait_for(|l| l.contains("exercise session") && l.contains("P-0042 T=2 hold="));
    assert!(session.is_some(), "exod's exercise_session event: {}", rig.exod.stderr.text());
    b.go(&format!("http://{}/api/summary", rig.addr));
    assert_eq!(b.wait_text("summary-repetitions", |t| !t.is_empty()), "3 of 3");
    assert_eq!(b.text("summary-outcome"), "completed");
    let rms = number(&b.text("summary-rms-error-deg")).unwrap();
    assert!(rms > 0.0 && rms < 5.0, "RMS error {rms}°");
    assert!(number(&b.text("summary-peak-torque-nm")).unwrap() > 0.0);
    b.screenshot("summary");
    b.go(&format!("http://{}/", rig.addr));
    b.wait_text("mode", |t| t == "enabled");

    // 5. Malformed WebSocket messages get an error; nothing moves.
    let replies = b.script(
        "const done = arguments[arguments.length - 1];
         const ws = new WebSocket(`ws://${location.host}/ws`);
         const got = [];
         ws.onmessage = (m) => { const v = JSON.parse(m.data);
           if (v.type === 'error') { got.push(v.message); if (got.length === 3) { ws.close(); done(got); } } };
         ws.onopen = () => { ws.send('{{{'); ws.send('{\"type\": \"start_exercise\"}'); ws.send('42'); };",
    );
    let replies: Vec<String> = serde_json::from_value(replies).unwrap();
    assert!(replies[0].contains("not JSON"), "{replies:?}");
    assert!(replies[1].contains("unknown message type"), "{replies:?}");
    assert_eq!(b.text("mode"), "enabled", "nothing moved");
    b.wait_text("exercise-state", |t| t.starts_with("completed"));
    assert_eq!(b.text("exercise-progress"), "3/3", "no exercise started from the WebSocket");
    b.screenshot("malformed-websocket");

    // 6. STOP (on every view, no login needed) puts exod in stopping within one cycle of the
    // command's arrival, by exod's own record: its stop_taken event names the cycle in
    // progress when the stop was queued and the cycle that applied it; that cycle's sample
    // is the first to show stopping. The page says exod confirmed it.
    let recorder = record_stop(&rig.domain);
    b.click("stop-button");
    b.wait_text("stop-status", |t| t.contains("exod confirmed the stop") || t.contains("exod is stopping"));
    b.wait_text("mode", |t| t == "stopping" || t == "disabled");
    b.screenshot("stopped");
    let StopRecord { modes, taken } = recorder.join().unwrap();
    let (arrived, applied) = (taken.old_value as u64, taken.new_value as u64);
    eprintln!("stop: queued in cycle {arrived}, applied in cycle {applied}");
    assert!(applied <= arrived + 1, "the stop queued in cycle {arrived} was applied in cycle {applied}");
    assert_eq!(taken.origin_lossy(), "exo-hmi");
    let mode = |cycle| modes.iter().find(|(c, _)| *c == cycle).map(|(_, m)| *m);
    assert_eq!(mode(applied), Some(Ok(DaemonMode::Stopping)), "the sample of cycle {applied}");
    assert_eq!(mode(applied - 1), Some(Ok(DaemonMode::Enabled)), "the sample of cycle {}", applied - 1);
    let audit = std::fs::read_to_string(&rig.audit).unwrap();
    for action in ["enable", "start_exercise", "stop"] {
        let tag = format!("\"action\":\"{action}\"");
        assert!(audit.lines().any(|l| l.contains(&tag) && l.contains("\"user\":\"ann\"")), "{action}: {audit}");
    }
}
