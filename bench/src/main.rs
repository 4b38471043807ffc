//! `exo-bench`: exo's measurements, one subcommand each, each printing its figures and the
//! ratio against its same-run reference, each writing `<out>/<name>.json`; `report` merges
//! them into `<out>/results.json`. None of them fails on a number: a figure that cannot be
//! measured is `null` with the reason. See bench/README.md.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod cmd;

#[derive(Parser)]
#[command(name = "exo-bench", about = "exo's benchmarks: figures and same-run ratios, never a failure on a time")]
struct Cli {
    #[command(flatten)]
    common: cmd::Common,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the environment (kernel, RT, CPU, load) as JSON.
    Env,
    /// Wake-up latency of exod's control thread against cyclictest, same time, same
    /// priority, own CPUs, under stress-ng.
    Wake(cmd::wake::Args),
    /// The control step: parse divan's output of `cargo bench --bench control_step` and set the
    /// loop's in-loop compute time beside it.
    Step(cmd::step::Args),
    /// exo/state publish→receive latency over iceoryx2 against a Unix datagram socket.
    Ipc(cmd::ipc::Args),
    /// (internal) the receiving process of `ipc`.
    #[command(hide = true)]
    IpcSub(cmd::ipc::SubArgs),
    /// exod's wake-up p99.9 with subscriber processes attaching/detaching against none.
    Churn(cmd::churn::Args),
    /// (internal) one attaching/detaching subscriber process of `churn`.
    #[command(hide = true)]
    ChurnClient(cmd::churn::ClientArgs),
    /// exod's wake-up p99.9 with exo-foxglove serving a reading and a stalled client against none.
    Foxglove(cmd::foxglove::Args),
    /// exod's wake-up p99.9 with exo-hmi serving a reading and a stalled browser against none.
    Hmi(cmd::hmi::Args),
    /// SYNC→answer turnaround on a CAN interface (run where vcan exists, e.g. in the vcan VM).
    CanRtt(cmd::can::RttArgs),
    /// Summarise the CAN figures (reference turnaround from `can-rtt`, exod's when it exists)
    /// and the bus-load table.
    Can(cmd::can::Args),
    /// Write an exod configuration that drives the CAN rig (for exo-rig-sim on vcan).
    ExodCanConfig(cmd::can::ExodCanConfigArgs),
    /// Print the bus-load table (classic CAN, 1 ms cycle).
    BusLoad(cmd::can::BusLoadArgs),
    /// Loop compute time for 1, 2, 4 and 6 joints.
    Scale(cmd::scale::Args),
    /// `exod simulate` speed: simulated seconds per wall second.
    Simulate(cmd::simulate::Args),
    /// The logger's ingest ceiling: a replay publisher at rising rates until the first loss.
    Logger(cmd::logger::Args),
    /// The cost of the logger's durability policy at 1 kHz: --fsync off, 1000 and chunk.
    LoggerFsync(cmd::logger::FsyncArgs),
    /// Merge `<out>/*.json` into `<out>/results.json` and print the summary table.
    Report(cmd::report::Args),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let c = &cli.common;
    std::fs::create_dir_all(&c.out_dir)?;
    match cli.command {
        Command::Env => {
            println!("{}", serde_json::to_string_pretty(&exo_bench::env::Environment::capture(None))?);
            Ok(())
        }
        Command::Wake(a) => cmd::wake::run(c, &a),
        Command::Step(a) => cmd::step::run(c, &a),
        Command::Ipc(a) => cmd::ipc::run(c, &a),
        Command::IpcSub(a) => cmd::ipc::sub(&a),
        Command::Churn(a) => cmd::churn::run(c, &a),
        Command::ChurnClient(a) => cmd::churn::client(&a),
        Command::Foxglove(a) => cmd::foxglove::run(c, &a),
        Command::Hmi(a) => cmd::hmi::run(c, &a),
        Command::CanRtt(a) => cmd::can::rtt(&a),
        Command::Can(a) => cmd::can::run(c, &a),
        Command::ExodCanConfig(a) => cmd::can::exod_can_config(c, &a),
        Command::BusLoad(a) => {
            print!("{}", cmd::can::bus_load_table(&a));
            Ok(())
        }
        Command::Scale(a) => cmd::scale::run(c, &a),
        Command::Simulate(a) => cmd::simulate::run(c, &a),
        Command::Logger(a) => cmd::logger::run(c, &a),
        Command::LoggerFsync(a) => cmd::logger::run_fsync(c, &a),
        Command::Report(a) => cmd::report::run(c, &a),
    }
}

/// The workspace root this binary was built from (for default paths).
fn workspace_root() -> PathBuf {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    std::fs::canonicalize(&p).unwrap_or(p)
}
