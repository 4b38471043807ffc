//! exod's loop wake-up p99.9 with exo-hmi beside it serving two browsers (one reading the live
//! WebSocket, one that connected and never reads), against the same with none.
//!
//! The same alternation as `foxglove` (quiet, served, quiet, served, ...): the ratio is the
//! geometric mean of the served runs' p99.9 over the quiet runs'. exo-hmi is the binary beside
//! exod (`exo-hmi`, clients/hmi), started once exod's warm-up is over, on the run's own exod
//! config; the reader counts the state messages it got (the page's stream, decimated to 50 Hz).

use super::churn::{alternate, alternation_run, Served};
use super::{have_rt, wait_timeout, Common};
use anyhow::{bail, Context, Result};
use exo_bench::env::Environment;
use exo_bench::metric::HarnessOutput;
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::Duration;
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

/// `exo-bench hmi`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Seconds per exod run.
    #[arg(long, env = "HMI_SECONDS", default_value_t = 6.0)]
    pub seconds: f64,
    /// Pairs of (quiet, served) runs.
    #[arg(long, env = "HMI_ROUNDS", default_value_t = 2)]
    pub rounds: usize,
}

/// A browser's WebSocket to exo-hmi at `addr` (the page's own Origin, as a browser sends it).
fn browser(addr: &str) -> Result<WebSocket<TcpStream>> {
    let mut request = format!("ws://{addr}/ws").into_client_request()?;
    request.headers_mut().insert("Origin", format!("http://{addr}").parse()?);
    let stream = TcpStream::connect(addr)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    let (ws, _) = tungstenite::client(request, stream).map_err(|e| anyhow::anyhow!("handshake: {e}"))?;
    Ok(ws)
}

/// Reads until the connection ends: the state messages.
fn read_state(mut ws: WebSocket<TcpStream>) -> u64 {
    let mut n = 0;
    while let Ok(m) = ws.read() {
        if let Message::Text(t) = m {
            n += u64::from(t.as_str().contains("\"type\":\"state\""));
        }
    }
    n
}

fn exod_run(c: &Common, a: &Args, label: &str, served: bool) -> Result<Served> {
    let (run, domain, dir) = alternation_run(c, "hmi", label, a.seconds)?;
    let exod = run.spawn()?;
    if !served {
        return Ok((run.finish(exod)?, Vec::new()));
    }
    // Let exod's warm-up (200 cycles) pass first.
    std::thread::sleep(Duration::from_millis(300));
    let bin = c.exod.with_file_name("exo-hmi");
    let mut hmi = Command::new(&bin)
        .args(["--listen", "127.0.0.1:0", "--prefix", domain.ns().prefix(), "--runtime-dir"])
        .arg(domain.runtime_dir())
        .arg("--exod-config")
        .arg(&run.config)
        .arg("--data-dir")
        .arg(dir.join(format!("{label}.patients")))
        .arg("--users")
        .arg(dir.join(format!("{label}.users")))
        .arg("--audit")
        .arg(dir.join(format!("{label}.audit.log")))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join(format!("{label}.hmi.log")))?)
        .spawn()
        .with_context(|| format!("cannot start {} (cargo build -p exo-hmi)", bin.display()))?;
    let mut line = String::new();
    BufReader::new(hmi.stdout.take().context("stdout")?).read_line(&mut line)?;
    let Some(addr) = line.split("http://").nth(1).and_then(|r| r.split_whitespace().next()) else {
        bail!("exo-hmi did not say where it listens: {line:?}");
    };
    let stalled = browser(addr)?;
    let reader = browser(addr).map(|ws| std::thread::spawn(move || read_state(ws)))?;
    let stats = run.finish(exod);
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(hmi.id() as i32), nix::sys::signal::Signal::SIGTERM);
    let _ = wait_timeout(&mut hmi, Duration::from_secs(5));
    drop(stalled);
    let n = reader.join().unwrap_or_default();
    Ok((stats?, vec![format!("reader: {n} state messages; one browser never read")]))
}

/// Run the comparison and write `<out>/hmi.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal = Some("<= 1.05");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("hmi", &env);
    let alt = alternate("hmi", a.rounds, |label, served| exod_run(c, a, label, served));
    env.finish();
    out.env = serde_json::to_value(&env)?;
    out.metrics.insert("hmi_ratio_p999".into(), alt.ratio_metric(goal));
    out.details = json!({
        "seconds_per_run": a.seconds,
        "rounds": a.rounds,
        "p999_off_ns": alt.off,
        "p999_on_ns": alt.on,
        "runs": alt.runs,
        "errors": alt.errors,
        "rt": have_rt(),
    });
    out.write(&c.out("hmi.json"))?;
    out.print();
    Ok(())
}
