//! exod: the exo control daemon.
//!
//! `exod simulate` reproduces the paper's experiments offline; `exod check-gains` runs the
//! gain checker; `exod tune` runs the equal-effort gain search.
//!
//! Exit status: 0 done, 1 an error, 2 bad arguments, 3 `check-gains` found a condition that
//! fails, 78 (EX_CONFIG) a configuration error (the file, a key, a value, the CAN config, the
//! state directory, a drive that does not match or keep its configuration): systemd does not
//! restart exod for it (`RestartPreventExitStatus=78`). Errors are one line of text; a
//! backtrace only with `RUST_LIB_BACKTRACE=1` (exod.service's `RUST_BACKTRACE=1` is for panics).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use exo_control::gains::{check_sosmcc, CheckBounds};
use exo_control::ControllerKind;
use exo_daemon::config::{Config, ConfigError};
use exo_daemon::run::marker::StateDirError;
use exo_daemon::simulate::{self, controller_name, RunSpec, Scenario};
use exo_drivers::can::BringUpError;
use std::path::PathBuf;
use std::process::ExitCode;

/// sysexits.h EX_CONFIG.
const EX_CONFIG: u8 = 78;
/// Bad arguments (as clap uses).
const EX_USAGE: u8 = 2;

/// A command line clap cannot check: bad arguments, exit status 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Usage(String);

/// The exit status for `e`: 75 if another exod drives the prefix or CAN interface, 78 if anything
/// in its chain is a configuration error.
fn exit_status(e: &anyhow::Error) -> u8 {
    let config = e.chain().any(|c| {
        c.is::<ConfigError>()
            || c.is::<StateDirError>()
            || matches!(
                c.downcast_ref::<BringUpError>(),
                Some(
                    BringUpError::Config(_) | BringUpError::RatedTorqueMismatch { .. } | BringUpError::ReadBack { .. }
                )
            )
    });
    if e.chain().any(|c| c.is::<exo_daemon::run::AlreadyRunning>()) {
        exo_daemon::run::EXIT_ALREADY_RUNNING
    } else if config {
        EX_CONFIG
    } else if e.is::<Usage>() {
        EX_USAGE
    } else {
        1
    }
}

// Every thread counts its heap allocations: the control thread publishes that it makes none.
#[global_allocator]
static ALLOCATOR: exo_daemon::rt::alloc_count::CountingAllocator = exo_daemon::rt::alloc_count::CountingAllocator;

#[derive(Parser)]
#[command(name = "exod", version, about = "exo: real-time SOSMCC control of a series-elastic knee exoskeleton")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ScenarioArg {
    NoLoad,
    Load,
    Unmatched,
    Matched,
    All,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ControllerArg {
    Pd,
    Smc,
    Sosmcc,
    All,
}

#[derive(Subcommand)]
enum Command {
    /// Run the real-time control daemon (the simulated rig by default).
    Run {
        /// Configuration file (default: the built-in one, = config/exod.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Stop (controlled: torque ramps to zero) after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        /// Write the loop's timing and allocation statistics here at exit (JSON).
        #[arg(long)]
        stats_json: Option<PathBuf>,
        /// Development only: run without SCHED_FIFO and mlockall (no real-time guarantees).
        #[arg(long)]
        no_rt: bool,
    },
    /// Run the paper's experiments offline on the simulated knee (virtual clock).
    Simulate {
        /// Scenario.
        #[arg(long, value_enum, default_value = "all")]
        scenario: ScenarioArg,
        /// Controller.
        #[arg(long, value_enum, default_value = "all")]
        controller: ControllerArg,
        /// Simulated seconds per run.
        #[arg(long, default_value_t = 30.0)]
        duration: f64,
        /// Plant J, K, B off from the controller's nominal values by this fraction (e.g. 0.3).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        mismatch: f64,
        /// Configuration file (default: the built-in one, = config/exod.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory (summary.json, CSV and SVG per run, report.md).
        #[arg(long, default_value = "sim-out")]
        out: PathBuf,
        /// Also run PD and SMC with the paper's verbatim gains (SOSMCC's verbatim variants
        /// always run).
        #[arg(long)]
        paper_baselines: bool,
    },
    /// Check SOSMCC gains against eqs. 24, 25, 29 and Lemma 2 (exit 3 if any fails).
    CheckGains {
        /// Configuration file whose joints' SOSMCC gains are checked.
        #[arg(long, conflicts_with = "paper")]
        config: Option<PathBuf>,
        /// Check the paper's verbatim gains instead (k1 = 15, k2 = 24, k3 = 1, its λ).
        #[arg(long)]
        paper: bool,
        /// φ_max of eq. 24: bound on the perturbation's derivative.
        #[arg(long, default_value_t = 0.0)]
        phi_max: f64,
        /// Largest |s| of the operating region, for eq. 29.
        #[arg(long, default_value_t = 1.0)]
        s_max: f64,
    },
    /// Equal-effort grid search of one law's gains (256 points, worst RMS over the scenarios).
    Tune {
        /// Which law.
        #[arg(long, value_enum)]
        controller: ControllerArg,
        /// Simulated seconds per run.
        #[arg(long, default_value_t = 20.0)]
        duration: f64,
        /// How many of the best points to print.
        #[arg(long, default_value_t = 10)]
        top: usize,
        /// Configuration file (default: the built-in one).
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

fn load_config(path: &Option<PathBuf>) -> Result<Config> {
    Ok(match path {
        Some(p) => Config::load(p)?,
        None => Config::default_config(),
    })
}

fn kinds(c: ControllerArg) -> Vec<ControllerKind> {
    match c {
        ControllerArg::Pd => vec![ControllerKind::Pd],
        ControllerArg::Smc => vec![ControllerKind::Smc],
        ControllerArg::Sosmcc => vec![ControllerKind::Sosmcc],
        ControllerArg::All => vec![ControllerKind::Pd, ControllerKind::Smc, ControllerKind::Sosmcc],
    }
}

fn scenarios(s: ScenarioArg) -> Vec<Scenario> {
    match s {
        ScenarioArg::NoLoad => vec![Scenario::NoLoad],
        ScenarioArg::Load => vec![Scenario::Load],
        ScenarioArg::Unmatched => vec![Scenario::Unmatched],
        ScenarioArg::Matched => vec![Scenario::Matched],
        ScenarioArg::All => Scenario::ALL.to_vec(),
    }
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn main() -> ExitCode {
    // Die quietly on a closed pipe (`exod simulate | head`) like any Unix tool, not with a panic.
    // SAFETY: setting a signal disposition to the default before any thread exists.
    let _ =
        unsafe { nix::sys::signal::signal(nix::sys::signal::Signal::SIGPIPE, nix::sys::signal::SigHandler::SigDfl) };
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if std::env::var("RUST_LIB_BACKTRACE").as_deref() == Ok("1") {
                eprintln!("exod: {e:?}");
            } else {
                eprintln!("exod: {e:#}");
            }
            ExitCode::from(exit_status(&e))
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run { config, duration, stats_json, no_rt } => {
            if let Some(d) = duration {
                if !(d.is_finite() && d > 0.0) {
                    return Err(Usage(format!("--duration must be a positive number of seconds, got {d}")).into());
                }
            }
            let config = load_config(&config)?;
            let stats = exo_daemon::run::run(exo_daemon::run::RunOptions {
                config,
                duration,
                stats_json: stats_json.clone(),
                no_rt,
            })?;
            println!(
                "exod: {} cycles, {} overruns, wake latency p99.9 {} µs max {} µs, allocations in loop {}, minor faults in loop {}",
                stats.cycles,
                stats.overruns,
                stats.wake_latency_ns.p999 / 1000,
                stats.wake_latency_ns.max / 1000,
                stats.allocations_in_loop,
                stats.minor_faults_in_loop
            );
            if let Some(path) = stats_json {
                std::fs::write(&path, serde_json::to_string_pretty(&stats)? + "\n")
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            Ok(())
        }
        Command::Simulate { scenario, controller, duration, mismatch, config, out, paper_baselines } => {
            if !(duration.is_finite() && duration > 0.0 && duration <= 3600.0) {
                return Err(Usage(format!("--duration must be in (0, 3600] s, got {duration}")).into());
            }
            if !(mismatch.is_finite() && mismatch > -0.9 && mismatch < 10.0) {
                return Err(Usage(format!("--mismatch must be in (-0.9, 10), got {mismatch}")).into());
            }
            let cfg = load_config(&config)?;
            let joint = &cfg.joints[0];
            let mut jobs = Vec::new();
            for &s in &scenarios(scenario) {
                for &k in &kinds(controller) {
                    jobs.push((
                        controller_name(k).to_string(),
                        joint.clone(),
                        RunSpec { scenario: s, kind: k, duration, mismatch },
                    ));
                }
            }
            let main_runs = jobs.len();
            for &s in &scenarios(scenario) {
                for (label, k, j) in simulate::paper_variants(joint) {
                    if kinds(controller).contains(&k) && (k == ControllerKind::Sosmcc || paper_baselines) {
                        jobs.push((label.to_string(), j, RunSpec { scenario: s, kind: k, duration, mismatch }));
                    }
                }
            }
            let runs = simulate::run_all(&cfg, &jobs, threads());
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            exo_daemon::report::write_outputs(&out, &runs[..main_runs], &runs[main_runs..], &cfg, mismatch)?;
            for r in &runs[..main_runs] {
                let s = &r.summary;
                println!(
                    "{:<10} {:<7} rms {:7.3}°  max {:7.3}°  conv {:5.2} s  tv {:9.2} N·m/s",
                    s.scenario,
                    s.controller,
                    s.rms_error_deg,
                    s.max_abs_error_deg,
                    s.convergence_time_s,
                    s.control_tv_nm_per_s
                );
            }
            println!("wrote {}", out.join("report.md").display());
            Ok(())
        }
        Command::CheckGains { config, paper, phi_max, s_max } => {
            let gains: Vec<(String, _)> = if paper {
                vec![("paper (section 5)".into(), exo_control::sosmcc::SosmccGains::paper(2.2e-3))]
            } else {
                let cfg = load_config(&config)?;
                cfg.joints.iter().map(|j| (format!("joint {:?}", j.name), j.sosmcc_gains())).collect()
            };
            let bounds = CheckBounds { phi_max, s_max };
            let mut all = true;
            for (name, g) in &gains {
                let report = check_sosmcc(g, &bounds);
                let st = g.super_twisting;
                println!(
                    "SOSMCC gains of {name}: k1 = {}, k2 = {}, k3 = {} (phi_max = {phi_max}, |s| <= {s_max})",
                    st.k1, st.k2, st.k3
                );
                for c in &report.conditions {
                    let verdict = if c.holds { "holds" } else { "FAILS" };
                    if c.bound.is_nan() {
                        println!("  {verdict:5}  {:28} {}", c.source, c.requirement);
                    } else {
                        println!(
                            "  {verdict:5}  {:28} {}: value {} vs bound {:.4}",
                            c.source, c.requirement, c.value, c.bound
                        );
                    }
                }
                all &= report.all_hold();
            }
            if all {
                println!("all conditions hold");
                Ok(())
            } else {
                println!("some conditions fail");
                std::process::exit(3)
            }
        }
        Command::Tune { controller, duration, top, config } => {
            let cfg = load_config(&config)?;
            for k in kinds(controller) {
                let found = exo_daemon::tune::search(&cfg, k, duration, threads());
                println!("{}: {} points, criterion = worst RMS error over no-load, load, unmatched, matched ({duration} s each)", controller_name(k), found.len());
                for c in found.iter().take(top) {
                    println!(
                        "  worst {:8.4}°  [{:.4} {:.4} {:.4} {:.4}]  TV {:9.1} N·m/s  {}{}",
                        c.score,
                        c.rms_deg[0],
                        c.rms_deg[1],
                        c.rms_deg[2],
                        c.rms_deg[3],
                        c.tv_max,
                        c.label,
                        c.fault.as_ref().map_or(String::new(), |f| format!("  FAULT {f}"))
                    );
                }
            }
            Ok(())
        }
    }
}
