//! `exo-logger`: records exod's state and events to MCAP files (`record`), checks a file
//! (`verify`), completes a file cut short (`recover`) and converts one to CSV (`export`). See the crate documentation of
//! `exo_logger` and docs/clients.md.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use exo_client_common::connect::{domain, parse_prefix, quiet_iceoryx2_logs};
use exo_ipc_types::bus::Namespace;
use exo_logger::durability::SyncPolicy;
use exo_logger::record::{self, RecordConfig};
use exo_logger::retention::Retention;
use exo_logger::{export, recover, verify};

/// Where exod's configuration lives on a rig; recorded in the file metadata if readable.
const DEFAULT_EXOD_CONFIG: &str = "/etc/exo/exod.toml";

#[derive(Parser)]
#[command(
    name = "exo-logger",
    version,
    about = "Record exod's state and events to MCAP files; verify and export them."
)]
struct Cli {
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, global = true, value_name = "FILTER")]
    log_level: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record until SIGTERM/SIGINT (`exo-logger --out DIR` is the same as `record --dir DIR`).
    Record(RecordArgs),
    /// Check a file: samples, time span, gaps, lost samples; reads files cut short by a kill.
    /// Exit status 0: complete; 1: truncated or damaged (what could be read is reported);
    /// 2: not readable as MCAP.
    Verify {
        /// The MCAP file.
        file: PathBuf,
    },
    /// Write a complete, indexed MCAP file with every message a file cut short (SIGKILL, power
    /// cut, full disk) still holds intact. Exit status 0: written; 1: writing failed; 2: the
    /// input is not readable as MCAP or the output exists.
    Recover {
        /// The damaged or truncated MCAP file.
        file: PathBuf,
        /// The output (must not exist; default: FILE with `.recovered.mcap`).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// Write the state samples of a file as CSV (SI units).
    Export {
        /// The MCAP file.
        file: PathBuf,
        /// Output CSV file (`-` for standard output).
        #[arg(long, value_name = "OUT")]
        csv: PathBuf,
    },
}

#[derive(Args)]
struct RecordArgs {
    /// Directory for the MCAP files (created if missing).
    #[arg(long, visible_alias = "out", value_name = "DIR")]
    dir: PathBuf,
    /// Start a new file when the current one reaches N MiB.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    rotate_mb: Option<u64>,
    /// Start a new file when the current one is S seconds old.
    #[arg(long, value_name = "S", value_parser = clap::value_parser!(u64).range(1..=31_536_000))]
    rotate_s: Option<u64>,
    /// Service-name prefix of the exod to record.
    #[arg(long, default_value = "exo", value_parser = parse_prefix)]
    prefix: Namespace,
    /// exod's runtime directory (default: $EXO_RUNTIME_DIR, else /run/exo if it exists, else
    /// $XDG_RUNTIME_DIR/exo).
    #[arg(long, value_name = "DIR")]
    runtime_dir: Option<PathBuf>,
    /// exod's configuration file to embed in each file's metadata (default: /etc/exo/exod.toml
    /// if it exists).
    #[arg(long, value_name = "FILE")]
    exod_config: Option<PathBuf>,
    /// Close a chunk at least every MS milliseconds: at most that much is lost to a SIGKILL.
    #[arg(long, value_name = "MS", default_value_t = 100, value_parser = clap::value_parser!(u64).range(10..=10_000))]
    chunk_ms: u64,
    /// fdatasync after every chunk (`chunk`), at the first chunk MS milliseconds after the last
    /// sync, or only when a file is finished (`off`). A power cut loses at most the chunk
    /// interval plus this plus two fdatasyncs.
    #[arg(long, value_name = "chunk|MS|off", default_value_t = SyncPolicy::DEFAULT)]
    fsync: SyncPolicy,
    /// Retention: delete the oldest log files (exo-*.mcap in DIR, never the current one) while
    /// they take more than N MiB together.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    max_total_mb: Option<u64>,
    /// Retention: delete the oldest log files while the file system has less than N MiB free.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
    min_free_mb: Option<u64>,
}

/// `exo-logger --out DIR ...` / `exo-logger --dir DIR ...` mean `exo-logger record ...`.
fn normalise_args(mut args: Vec<String>) -> Vec<String> {
    if let Some(first) = args.get(1) {
        let is_record_flag = ["--out", "--dir"].iter().any(|f| first == f || first.starts_with(&format!("{f}=")));
        if is_record_flag {
            args.insert(1, "record".to_owned());
        }
    }
    args
}

fn main() -> ExitCode {
    let cli = Cli::parse_from(normalise_args(std::env::args().collect()));
    if let Err(e) = exo_log::init("exo-logger", cli.log_level.as_deref()) {
        exo_log::fatal("exo-logger", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(2);
    }
    match cli.command {
        Command::Record(a) => record_cmd(a),
        Command::Verify { file } => verify_cmd(&file),
        Command::Recover { file, out } => recover_cmd(&file, out),
        Command::Export { file, csv } => export_cmd(&file, &csv),
    }
}

fn record_cmd(a: RecordArgs) -> ExitCode {
    quiet_iceoryx2_logs();
    let exod_config = match &a.exod_config {
        Some(path) => match std::fs::read_to_string(path) {
            Ok(text) => Some((path.clone(), text)),
            Err(e) => {
                tracing::error!("cannot read --exod-config {}: {e}", path.display());
                return ExitCode::from(2);
            }
        },
        None => std::fs::read_to_string(DEFAULT_EXOD_CONFIG).ok().map(|t| (PathBuf::from(DEFAULT_EXOD_CONFIG), t)),
    };
    let stop = match exo_client_common::signals::termination_flag() {
        Ok(f) => f,
        Err(e) => {
            tracing::error!("cannot install signal handlers: {e}");
            return ExitCode::from(1);
        }
    };
    let domain = match domain(a.runtime_dir, a.prefix) {
        Ok(d) => d,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(2);
        }
    };
    let mut cfg = RecordConfig::new(a.dir, domain);
    cfg.rotate_bytes = a.rotate_mb.map(|mb| mb * 1024 * 1024);
    cfg.rotate_after = a.rotate_s.map(Duration::from_secs);
    cfg.chunk_interval = Duration::from_millis(a.chunk_ms);
    cfg.sync = a.fsync;
    cfg.retention =
        Retention { max_total_bytes: a.max_total_mb.map(|m| m << 20), min_free_bytes: a.min_free_mb.map(|m| m << 20) };
    cfg.exod_config = exod_config;
    let o = match record::run(&cfg, &stop) {
        Ok(o) => o,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(2);
        }
    };
    let s = o.stats;
    tracing::info!(
        "stopped: {} samples, {} events, {} gaps, {} lost, {} dropped, {} exod restarts, {} discontinuities, {} foreign rejected in {} file(s)",
        s.samples,
        o.events,
        s.gaps,
        s.lost,
        o.dropped,
        s.restarts,
        s.discontinuities,
        o.foreign,
        o.files.len()
    );
    tracing::info!(
        "fsync {}: {} fdatasyncs, mean {:.2} ms, max {:.2} ms; {} degraded period(s), {} records dropped, {} files deleted by retention",
        cfg.sync,
        o.sync.count,
        o.sync.mean().as_secs_f64() * 1e3,
        o.sync.max.as_secs_f64() * 1e3,
        o.degraded_periods,
        o.records_dropped,
        o.deleted
    );
    for f in &o.files {
        tracing::info!("wrote {}", f.display());
    }
    match &o.unfinished {
        None => ExitCode::SUCCESS,
        Some(why) => {
            tracing::error!("the recording is incomplete: {why}");
            ExitCode::from(1)
        }
    }
}

fn recover_cmd(file: &std::path::Path, out: Option<PathBuf>) -> ExitCode {
    let out = out.unwrap_or_else(|| recover::default_output(file));
    match recover::recover(file, &out) {
        Ok(r) => {
            let total: u64 = r.messages.values().sum();
            let per_topic: Vec<String> = r.messages.iter().map(|(t, n)| format!("{t} {n}")).collect();
            println!(
                "recovered: {} ({total} messages: {}; {} metadata records)",
                r.out.display(),
                per_topic.join(", "),
                r.metadata
            );
            match (&r.damage, r.input_complete) {
                (_, true) => println!("source: complete already (copied)"),
                (Some(d), false) => println!("source: cut off at the first damage: {d}"),
                (None, false) => println!("source: no footer (the writer did not finish it)"),
            }
            ExitCode::SUCCESS
        }
        Err(e @ (recover::RecoverError::Read { .. } | recover::RecoverError::NotMcap(_))) => {
            tracing::error!("{e}");
            ExitCode::from(2)
        }
        Err(ref e @ recover::RecoverError::Write { ref source, .. })
            if source.kind() == std::io::ErrorKind::AlreadyExists =>
        {
            tracing::error!("{e} (recover never overwrites)");
            ExitCode::from(2)
        }
        Err(e) => {
            tracing::error!("recovery failed: {e}");
            ExitCode::from(1)
        }
    }
}

fn verify_cmd(file: &std::path::Path) -> ExitCode {
    match verify::read(file) {
        Ok(c) => {
            let r = verify::report(&c);
            print!("{}", verify::render(file, &c, &r));
            if c.complete && !r.has_foreign() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            tracing::error!("{e}");
            ExitCode::from(2)
        }
    }
}

fn export_cmd(file: &std::path::Path, csv: &std::path::Path) -> ExitCode {
    let c = match verify::read(file) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(2);
        }
    };
    if !c.complete {
        tracing::warn!(
            "warning: {} is truncated or damaged; exporting what was recovered ({})",
            file.display(),
            c.damage.as_deref().unwrap_or("no footer")
        );
    }
    let result = if csv.as_os_str() == "-" {
        let stdout = std::io::stdout();
        let mut lock = stdout.lock();
        export::write_csv(&c, &mut lock)
    } else {
        match std::fs::File::create(csv) {
            Ok(f) => {
                let mut w = std::io::BufWriter::new(f);
                export::write_csv(&c, &mut w).and_then(|n| w.flush().map(|_| n))
            }
            Err(e) => {
                tracing::error!("cannot create {}: {e}", csv.display());
                return ExitCode::from(2);
            }
        }
    };
    match result {
        Ok(rows) => {
            if csv.as_os_str() != "-" {
                tracing::info!("wrote {rows} rows to {}", csv.display());
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("writing {}: {e}", csv.display());
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_and_dir_without_subcommand_mean_record() {
        let v = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        assert_eq!(normalise_args(v(&["exo-logger", "--out", "d"])), v(&["exo-logger", "record", "--out", "d"]));
        assert_eq!(normalise_args(v(&["exo-logger", "--dir=d"])), v(&["exo-logger", "record", "--dir=d"]));
        assert_eq!(normalise_args(v(&["exo-logger", "verify", "f"])), v(&["exo-logger", "verify", "f"]));
        let cli = Cli::try_parse_from(normalise_args(v(&["exo-logger", "--out", "d", "--rotate-mb", "5"]))).unwrap();
        assert!(matches!(cli.command, Command::Record(RecordArgs { rotate_mb: Some(5), .. })));
        assert!(Cli::try_parse_from(v(&["exo-logger", "record", "--dir", "d", "--rotate-mb", "0"])).is_err());
        assert!(Cli::try_parse_from(v(&["exo-logger", "record", "--dir", "d", "--prefix", "a//b"])).is_err());
        assert!(Cli::try_parse_from(v(&["exo-logger", "record", "--dir", "d", "--fsync", "sometimes"])).is_err());
        assert!(Cli::try_parse_from(v(&["exo-logger", "record", "--dir", "d", "--max-total-mb", "0"])).is_err());
    }

    /// The unit's command line is one this binary takes, with retention on and the default
    /// durability, and docs/clients.md quotes it as it is.
    #[test]
    fn the_units_command_line_parses_with_retention_on() {
        let unit = include_str!("../../../systemd/exo-logger.service");
        let exec = unit.lines().find_map(|l| l.strip_prefix("ExecStart=")).expect("ExecStart=");
        let args: Vec<&str> = exec.split_whitespace().collect();
        assert_eq!(args[0], "/usr/local/bin/exo-logger");
        let cli = Cli::try_parse_from(&args).unwrap_or_else(|e| panic!("{exec}: {e}"));
        let Command::Record(a) = cli.command else { panic!("{exec}: not record") };
        assert!(a.rotate_mb.is_some() && a.max_total_mb.is_some() && a.min_free_mb.is_some(), "{exec}");
        assert_eq!(a.fsync, SyncPolicy::DEFAULT);
        let docs = include_str!("../../../docs/clients.md");
        let quoted = exec.trim_start_matches("/usr/local/bin/");
        assert!(docs.contains(quoted), "docs/clients.md does not quote the unit's `{quoted}`");
    }
}
