//! exod's loop wake-up p99.9 with exo-hmi beside it serving two browsers (one reading the live
//! WebSocket, one that connected and never reads), against the same with none.
//!
//! The same alternation as `foxglove` (quiet, served, quiet, served, ...): the ratio is the
//! geometric mean of the served runs' p99.9 over the quiet runs'. exo-hmi is the binary beside
//! exod (`exo-hmi`, clients/hmi), started once exod's warm-up is over, on the run's own exod
//! config; the reader counts the state messages it got (the page's stream).

use super::churn::{alternation_run, client_beside_exod, compare, stop_client, Served};
use super::Common;
use anyhow::Result;
use std::net::TcpStream;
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
    let file = |what: &str| dir.join(format!("{label}.{what}")).into_os_string();
    let args: Vec<std::ffi::OsString> = vec![
        "--listen".into(),
        "127.0.0.1:0".into(),
        "--prefix".into(),
        domain.ns().prefix().into(),
        "--runtime-dir".into(),
        domain.runtime_dir().into(),
        "--exod-config".into(),
        run.config.clone().into_os_string(),
        "--data-dir".into(),
        file("patients"),
        "--users".into(),
        file("users"),
        "--audit".into(),
        file("audit.log"),
    ];
    let (mut hmi, addr) = client_beside_exod(c, "exo-hmi", &args, dir.join(format!("{label}.hmi.log")), "http://")?;
    let addr = addr.as_str();
    let stalled = browser(addr)?;
    let reader = browser(addr).map(|ws| std::thread::spawn(move || read_state(ws)))?;
    let stats = run.finish(exod);
    stop_client(&mut hmi);
    drop(stalled);
    let n = reader.join().unwrap_or_default();
    Ok((stats?, vec![format!("reader: {n} state messages; one browser never read")]))
}

/// Run the comparison and write `<out>/hmi.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    compare(c, "hmi", "hmi_ratio_p999", (a.seconds, a.rounds), |label, served| exod_run(c, a, label, served))
}
