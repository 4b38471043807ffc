//! `exo-supervisor`: the independent safety-envelope watch over exod (see the `exo_supervisor`
//! crate documentation and docs/clients.md).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use exo_client_common::connect::{domain, parse_prefix, quiet_iceoryx2_logs};
use exo_ipc_types::bus::Namespace;
use exo_supervisor::config;

#[derive(Parser)]
#[command(
    name = "exo-supervisor",
    version,
    about = "Watch exod against a safety envelope; stop it on a breach; publish the supervisor heartbeat."
)]
struct Cli {
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, global = true, value_name = "FILTER")]
    log_level: Option<String>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run until SIGTERM/SIGINT.
    Run {
        /// TOML config: a [supervisor] table (its own file or exod's). Default: built in.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Service-name prefix of the exod to watch.
        #[arg(long, default_value = "exo", value_parser = parse_prefix)]
        prefix: Namespace,
        /// exod's runtime directory (default: the config's [paths] runtime_dir, else
        /// $EXO_RUNTIME_DIR, else /run/exo if it exists, else $XDG_RUNTIME_DIR/exo).
        #[arg(long, value_name = "DIR")]
        runtime_dir: Option<PathBuf>,
        /// Persist the latch here (overrides supervisor.latch_file).
        #[arg(long, value_name = "FILE")]
        latch_file: Option<PathBuf>,
    },
    /// Print the effective configuration and exit (status 2 if it is invalid).
    CheckConfig {
        /// TOML config (default: built in).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
    /// Remove the persisted latch (operator action; restart the supervisor afterwards).
    ClearLatch {
        /// TOML config naming supervisor.latch_file.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// The latch file (overrides the config).
        #[arg(long, value_name = "FILE")]
        latch_file: Option<PathBuf>,
    },
}

/// The configuration, its latch file defaulting into systemd's state directory.
fn load(path: Option<&std::path::Path>) -> Result<config::SupervisorConfig, ExitCode> {
    let mut c = config::load(path).map_err(|e| {
        tracing::error!("invalid configuration: {e}");
        ExitCode::from(2)
    })?;
    if c.latch_file.is_none() {
        c.latch_file = config::default_latch_file(std::env::var_os("STATE_DIRECTORY").as_deref());
    }
    Ok(c)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = exo_log::init("exo-supervisor", cli.log_level.as_deref()) {
        exo_log::fatal("exo-supervisor", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(2);
    }
    match cli.command {
        Cmd::Run { config, prefix, runtime_dir, latch_file } => {
            let mut cfg = match load(config.as_deref()) {
                Ok(c) => c,
                Err(code) => return code,
            };
            if latch_file.is_some() {
                cfg.latch_file = latch_file;
            }
            quiet_iceoryx2_logs();
            let domain = match domain(runtime_dir.or_else(|| cfg.runtime_dir.clone()), prefix) {
                Ok(d) => d,
                Err(e) => {
                    tracing::error!("{e}");
                    return ExitCode::from(2);
                }
            };
            let stop = match exo_client_common::signals::termination_flag() {
                Ok(f) => f,
                Err(e) => {
                    tracing::error!("cannot install signal handlers: {e}");
                    return ExitCode::from(1);
                }
            };
            match exo_supervisor::run::run(&cfg, &domain, &stop) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    tracing::error!("{e}");
                    ExitCode::from(1)
                }
            }
        }
        Cmd::CheckConfig { config } => match load(config.as_deref()) {
            Ok(c) => {
                println!("source: {}", c.source);
                println!("deadline: {} ms", c.deadline.as_millis());
                println!("heartbeat period: {} ms", c.heartbeat_period.as_millis());
                println!("stop retry: {} ms", c.stop_retry.as_millis());
                match &c.latch_file {
                    Some(p) => println!("latch file: {}", p.display()),
                    None => println!("latch file: none (the latch lives in the process)"),
                }
                for (i, e) in c.envelopes.iter().enumerate() {
                    println!(
                        "joint {i}: q in [{:.4}, {:.4}] rad ([{:.1}°, {:.1}°]), |dq/dt| <= {} rad/s, |tau| <= {} N·m, K = {} N·m/rad, |K(θ−q)| <= {} N·m, |θ−q| <= {} rad",
                        e.q_min,
                        e.q_max,
                        e.q_min.to_degrees(),
                        e.q_max.to_degrees(),
                        e.max_velocity,
                        e.max_motor_torque,
                        e.stiffness,
                        e.max_interaction_torque,
                        e.max_deflection
                    );
                }
                ExitCode::SUCCESS
            }
            Err(code) => code,
        },
        Cmd::ClearLatch { config, latch_file } => {
            let path = match latch_file {
                Some(p) => p,
                None => match load(config.as_deref()) {
                    Ok(c) => match c.latch_file {
                        Some(p) => p,
                        None => {
                            tracing::warn!(
                                "no latch_file configured: the latch lives in the running process; \
                                 restarting exo-supervisor clears it"
                            );
                            return ExitCode::from(2);
                        }
                    },
                    Err(code) => return code,
                },
            };
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    println!("latch cleared ({}); restart exo-supervisor to report healthy again", path.display());
                    ExitCode::SUCCESS
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    println!("no latch set ({} does not exist)", path.display());
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    tracing::error!("cannot remove {}: {e}", path.display());
                    ExitCode::from(1)
                }
            }
        }
    }
}
