//! `exo-foxglove`: serves exod's state, events and faults to Foxglove over the Foxglove
//! WebSocket protocol. See the crate documentation of `exo_foxglove` and docs/foxglove.md.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use exo_client_common::connect::{domain, parse_prefix, quiet_iceoryx2_logs};
use exo_client_common::signals::termination_flag;
use exo_foxglove::bridge::{self, Config};
use exo_ipc_types::bus::Namespace;

#[derive(Parser)]
#[command(
    name = "exo-foxglove",
    version,
    about = "Serve exod's state, events, faults and gains (read-only parameters) to Foxglove (Foxglove WebSocket protocol)."
)]
struct Cli {
    /// Address and port to listen on (default 127.0.0.1:8765; port 0 picks a free one).
    #[arg(long, value_name = "ADDR:PORT", conflicts_with = "port")]
    listen: Option<SocketAddr>,
    /// Port to listen on at 127.0.0.1.
    #[arg(long, value_name = "PORT")]
    port: Option<u16>,
    /// Most exo/state messages per second to each client (0: every sample, 1 kHz on the shipped config).
    #[arg(long, value_name = "HZ", default_value_t = 100.0, value_parser = parse_rate)]
    max_rate_hz: f64,
    /// Service-name prefix of the exod to show.
    #[arg(long, default_value = "exo", value_parser = parse_prefix)]
    prefix: Namespace,
    /// exod's runtime directory (default: $EXO_RUNTIME_DIR, else /run/exo if it exists, else
    /// $XDG_RUNTIME_DIR/exo).
    #[arg(long, value_name = "DIR")]
    runtime_dir: Option<PathBuf>,
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, value_name = "FILTER")]
    log_level: Option<String>,
}

fn parse_rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=1e6).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a rate in 0..=1000000 Hz")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = exo_log::init("exo-foxglove", cli.log_level.as_deref()) {
        exo_log::fatal("exo-foxglove", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(2);
    }
    quiet_iceoryx2_logs();
    let listen = bridge::listen_addr(cli.listen, cli.port);
    let domain = match domain(cli.runtime_dir, cli.prefix) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("exo-foxglove: {e}");
            return ExitCode::from(2);
        }
    };
    let stop = match termination_flag() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("exo-foxglove: cannot install the signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    };
    let (listener, bound) = match bridge::bind(listen) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("exo-foxglove: {listen}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let rate = if cli.max_rate_hz > 0.0 {
        format!("at most {} Hz per client", cli.max_rate_hz)
    } else {
        "every sample".to_owned()
    };
    // The one line on stdout: where to point Foxglove (tests read the port chosen for port 0).
    println!("exo-foxglove: listening on ws://{bound} ({}/state {rate})", domain.ns().prefix());
    let cfg = Config { domain, max_rate_hz: cli.max_rate_hz };
    match bridge::run(&cfg, listener, &stop) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("exo-foxglove: {e}");
            ExitCode::FAILURE
        }
    }
}
