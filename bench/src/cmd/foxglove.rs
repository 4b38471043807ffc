//! exod's loop wake-up p99.9 with exo-foxglove serving two Foxglove clients (one reading every
//! state sample, one that subscribed and never reads), against the same with none.
//!
//! The runs alternate as in `churn` (quiet, served, quiet, served, ...) and the ratio is the
//! geometric mean of the served runs' p99.9 over the quiet runs'. exo-foxglove is the binary
//! beside exod (`exo-foxglove`, clients/foxglove), started at `--max-rate-hz 0` once exod's
//! warm-up is over; the reader counts what it got and the sequence gaps.

use super::churn::{alternation_run, client_beside_exod, compare, stop_client, Served};
use super::Common;
use anyhow::Result;
use std::net::TcpStream;
use std::time::Duration;
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

/// `exo-bench foxglove`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Seconds per exod run.
    #[arg(long, env = "FOXGLOVE_SECONDS", default_value_t = 6.0)]
    pub seconds: f64,
    /// Pairs of (quiet, served) runs.
    #[arg(long, env = "FOXGLOVE_ROUNDS", default_value_t = 2)]
    pub rounds: usize,
}

/// A Foxglove client of `addr` subscribed to `exo/state` (channel 1).
fn subscribed(addr: &str) -> Result<WebSocket<TcpStream>> {
    let mut request = format!("ws://{addr}").into_client_request()?;
    request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.websocket.v1".parse()?);
    let stream = TcpStream::connect(addr)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    let (mut ws, _) = tungstenite::client(request, stream).map_err(|e| anyhow::anyhow!("handshake: {e}"))?;
    ws.send(Message::text(r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":1}]}"#))?;
    Ok(ws)
}

/// Reads state until the connection ends: (messages, sequence gaps).
fn read_state(mut ws: WebSocket<TcpStream>) -> (u64, u64) {
    let (mut n, mut gaps, mut last) = (0u64, 0u64, None::<u64>);
    while let Ok(m) = ws.read() {
        let Message::Binary(b) = m else { continue };
        let Some(seq) = serde_json::from_slice::<serde_json::Value>(&b[13..]).ok().and_then(|v| v["sequence"].as_u64())
        else {
            continue;
        };
        if last.is_some_and(|l| seq != l + 1) {
            gaps += 1;
        }
        last = Some(seq);
        n += 1;
    }
    (n, gaps)
}

fn exod_run(c: &Common, a: &Args, label: &str, served: bool) -> Result<Served> {
    let (run, domain, dir) = alternation_run(c, "foxglove", label, a.seconds)?;
    let exod = run.spawn()?;
    if !served {
        return Ok((run.finish(exod)?, Vec::new()));
    }
    // Let exod's warm-up (200 cycles) pass first.
    std::thread::sleep(Duration::from_millis(300));
    let args: Vec<std::ffi::OsString> =
        ["--listen", "127.0.0.1:0", "--max-rate-hz", "0", "--prefix", domain.ns().prefix(), "--runtime-dir"]
            .map(Into::into)
            .into_iter()
            .chain([domain.runtime_dir().into()])
            .collect();
    let log = dir.join(format!("{label}.foxglove.log"));
    let (mut foxglove, addr) = client_beside_exod(c, "exo-foxglove", &args, log, "ws://")?;
    let addr = addr.as_str();
    let stalled = subscribed(addr)?;
    let reader = subscribed(addr).map(|ws| std::thread::spawn(move || read_state(ws)))?;
    let stats = run.finish(exod);
    stop_client(&mut foxglove);
    drop(stalled);
    let (n, gaps) = reader.join().unwrap_or_default();
    Ok((stats?, vec![format!("reader: {n} state messages, {gaps} sequence gaps; one client never read")]))
}

/// Run the comparison and write `<out>/foxglove.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    compare(c, "foxglove", "foxglove_ratio_p999", (a.seconds, a.rounds), |label, served| exod_run(c, a, label, served))
}
