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
use exo_control::ControllerKind;
use exo_daemon::config::{Config, ConfigError};
use exo_daemon::design;
use exo_daemon::run::marker::StateDirError;
use exo_daemon::simulate::{self, controller_name, Law, RunSpec, Scenario};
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
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info). Under systemd the lines go to the
    /// journal with their priority.
    #[arg(long, global = true, value_name = "FILTER")]
    log_level: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// When `exod run` prints its 1 Hz status line.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum StatusLine {
    /// On a terminal, not under systemd (stderr is the journal).
    Auto,
    /// Always.
    Always,
    /// Never.
    Never,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ScenarioArg {
    /// The paper's reference, nominal (and ±30 %, noisy encoder).
    NoLoad,
    /// A load at the end of the shank.
    Load,
    /// A patient's velocity-dependent resistance (link side).
    Unmatched,
    /// The paper's matched disturbance profile.
    Matched,
    /// Starting off the reference by each of `[experiments] initial_offsets_deg`.
    Offset,
    /// The gait-like trajectory.
    Gait,
    /// A push the torque limit cannot match.
    Saturation,
    /// Every scenario.
    All,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ControllerArg {
    Pd,
    Smc,
    SmcBl,
    Sosmcc,
    /// Every law, SOSMCC's ablations and the paper's verbatim SOSMCC gains.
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
        /// The 1 Hz status line on stdout (q, q_r, RMS error, wake latency, mode, faults).
        #[arg(long, value_enum, default_value = "auto")]
        status_line: StatusLine,
    },
    /// The paper's experiments and the ones that test its claims, offline on the simulated knee
    /// (virtual clock): summary.json (runs and claims), report.md, a CSV and an SVG per run.
    Simulate {
        /// Scenario.
        #[arg(long, value_enum, default_value = "all")]
        scenario: ScenarioArg,
        /// Controller.
        #[arg(long, value_enum, default_value = "all")]
        controller: ControllerArg,
        /// Simulated seconds per run (default: `[experiments] duration_s`).
        #[arg(long)]
        duration: Option<f64>,
        /// Start the trajectory this many seconds after the enable (default 0: both at t = 0);
        /// the disturbances count from the enable, as on a rig whose operator starts the
        /// trajectory after enabling. Within the run's duration.
        #[arg(long, default_value_t = 0.0)]
        start_after: f64,
        /// Configuration file (default: the built-in one, = config/exod.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory (summary.json, CSV and SVG per run, report.md).
        #[arg(long, default_value = "sim-out")]
        out: PathBuf,
        /// Also run PD and SMC with the paper's verbatim gains (SOSMCC's verbatim variants
        /// run with `--controller all` or `sosmcc`).
        #[arg(long, conflicts_with = "nominal")]
        paper_baselines: bool,
        /// Only the configured laws on the nominal plant: no ablations, no verbatim or proof
        /// gains, no mismatched or noisy-encoder plants (one run per scenario and law, e.g. to
        /// compare with a rig's log).
        #[arg(long)]
        nominal: bool,
    },
    /// Check every law's gains: the bounds, stability on the nominal model, and SOSMCC's
    /// eqs. 24, 25, 29 with the measured bounds they need. Exit 3 if exod would refuse them,
    /// 4 if it admits them but the paper's proof (eq. 24 against φ_max) does not cover them.
    CheckGains {
        /// Configuration file whose joints' gains are checked.
        #[arg(long, conflicts_with = "paper")]
        config: Option<PathBuf>,
        /// Check the paper's verbatim SOSMCC gains instead (k1 = 15, k2 = 24, k3 = 1, its λ).
        #[arg(long)]
        paper: bool,
        /// φ_max of eq. 24 (default: the configured, measured `design.phi_max`).
        #[arg(long)]
        phi_max: Option<f64>,
        /// Largest |s| of the operating region, for eq. 29 (default: `design.s_max`).
        #[arg(long)]
        s_max: Option<f64>,
        /// Measure φ_max and the |s| bound on the scenarios first (SOSMCC runs of the suite)
        /// and check with those; fails if the configured bounds understate them.
        #[arg(long)]
        measure: bool,
    },
    /// Fit eq. 1 to an identification experiment (`exoctl start-identification`) recorded by
    /// exo-logger: each parameter with its standard error, the fit's residual, and the
    /// `[joint.model]` section it gives, validated as exod validates its config
    /// (docs/identify.md). Exit 3 if exod would refuse that model.
    Identify {
        /// The exo-logger MCAP file holding the experiment.
        log: PathBuf,
        /// Joint index.
        #[arg(long, default_value_t = 0)]
        joint: usize,
        /// exod's configuration at the experiment (default: the one the logger recorded in the
        /// file's metadata): the period, the actuator model, the friction's smoothing speed.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write the `[joint.model]` section (and the plant's values) here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the parameters as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Run the control loop again on a session exo-logger recorded (docs/replay.md): the
    /// daemon's own loop and laws, built from the config the log holds (or `--config`), on the
    /// logged readings, with the logged commands at the cycles they took effect. Compares every
    /// cycle with the log bit for bit: exit 0 if identical, 3 naming the first divergent cycle
    /// and term. With `--out`, the what-if: the same CSV, SVG and summary as `exod simulate`
    /// for the session under `--config`'s law, the loop open (the logged knee did not answer
    /// the new torque).
    Replay {
        /// The exo-logger MCAP file.
        log: PathBuf,
        /// The config to replay on (default: the one the logger recorded in the file).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write the what-if's report here (created if missing).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The joint the what-if reports.
        #[arg(long, default_value_t = 0)]
        joint: usize,
    },
    /// Equal-effort grid search of one law's gains (~250 points, worst RMS over the paper's
    /// scenarios, nominal, ±30 % and with the noisy encoder).
    Tune {
        /// Which law.
        #[arg(long, value_enum)]
        controller: ControllerArg,
        /// Simulated seconds per run.
        #[arg(long, default_value_t = 12.0)]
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
        ControllerArg::SmcBl => vec![ControllerKind::SmcBl],
        ControllerArg::Sosmcc => vec![ControllerKind::Sosmcc],
        ControllerArg::All => ControllerKind::ALL.to_vec(),
    }
}

fn wanted(s: ScenarioArg, scenario: &Scenario) -> bool {
    match s {
        ScenarioArg::All => true,
        ScenarioArg::NoLoad => *scenario == Scenario::NoLoad,
        ScenarioArg::Load => *scenario == Scenario::Load,
        ScenarioArg::Unmatched => *scenario == Scenario::Unmatched,
        ScenarioArg::Matched => *scenario == Scenario::Matched,
        ScenarioArg::Offset => matches!(scenario, Scenario::Offset(_)),
        ScenarioArg::Gait => *scenario == Scenario::Gait,
        ScenarioArg::Saturation => *scenario == Scenario::Saturation,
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
    let cli = Cli::parse();
    let sink = match exo_log::init("exod", cli.log_level.as_deref()) {
        Ok(sink) => sink,
        Err(e) => {
            exo_log::fatal("exod", exo_log::current_sink(), &e.to_string());
            return ExitCode::from(EX_USAGE);
        }
    };
    match run(cli, sink) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let text = if std::env::var("RUST_LIB_BACKTRACE").as_deref() == Ok("1") {
                format!("{e:?}")
            } else {
                format!("{e:#}")
            };
            exo_log::fatal("exod", sink, &text);
            ExitCode::from(exit_status(&e))
        }
    }
}

fn run(cli: Cli, sink: exo_log::Sink) -> Result<()> {
    match cli.command {
        Command::Run { config, duration, stats_json, no_rt, status_line } => {
            if let Some(d) = duration {
                if !(d.is_finite() && d > 0.0) {
                    return Err(Usage(format!("--duration must be a positive number of seconds, got {d}")).into());
                }
            }
            let config_path = config;
            let config = load_config(&config_path)?;
            let status_line = match status_line {
                StatusLine::Auto => sink == exo_log::Sink::Terminal,
                StatusLine::Always => true,
                StatusLine::Never => false,
            };
            let stats = exo_daemon::run::run(exo_daemon::run::RunOptions {
                config,
                config_path,
                status_line,
                duration,
                stats_json: stats_json.clone(),
                no_rt,
            })?;
            tracing::info!(
                "{} cycles, {} overruns, wake latency p99.9 {} µs max {} µs, allocations in loop {}, minor faults in loop {}",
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
        Command::Simulate { scenario, controller, duration, start_after, config, out, paper_baselines, nominal } => {
            let cfg = load_config(&config)?;
            let duration = duration.unwrap_or(cfg.experiments.duration_s);
            if !(duration.is_finite() && duration > 0.0 && duration <= 3600.0) {
                return Err(Usage(format!("--duration must be in (0, 3600] s, got {duration}")).into());
            }
            if !(start_after.is_finite() && (0.0..duration).contains(&start_after)) {
                return Err(Usage(format!(
                    "--start-after must be in [0, {duration}) s (the run's duration), got {start_after}"
                ))
                .into());
            }
            let joint = &cfg.joints[0];
            let mut laws: Vec<Law> = kinds(controller).into_iter().map(|k| Law::of(k, joint)).collect();
            if !nominal && matches!(controller, ControllerArg::All | ControllerArg::Sosmcc) {
                laws.extend(simulate::ablations(joint));
            }
            let mut specs = Vec::new();
            let cases = simulate::suite(&cfg)
                .into_iter()
                .filter(|(s, v)| wanted(scenario, s) && (!nominal || *v == simulate::Variation::Nominal));
            for (s, v) in cases {
                for law in &laws {
                    specs.push(RunSpec { scenario: s, variation: v, law: law.clone(), duration, start_after });
                }
            }
            // The paper's verbatim gains, and the gains its proof asks for, on its own scenarios,
            // nominal.
            let variants: Vec<Law> = if nominal {
                Vec::new()
            } else {
                simulate::paper_variants(joint).into_iter().chain(simulate::proof_variants(joint)).collect()
            };
            for law in variants {
                let ours = kinds(controller).contains(&law.kind);
                if ours && (law.kind == ControllerKind::Sosmcc || paper_baselines) {
                    for s in Scenario::PAPER.into_iter().filter(|s| wanted(scenario, s)) {
                        specs.push(RunSpec {
                            scenario: s,
                            variation: simulate::Variation::Nominal,
                            law: law.clone(),
                            duration,
                            start_after,
                        });
                    }
                }
            }
            let runs = simulate::run_all(&cfg, &specs, threads());
            let scaling = if scenario == ScenarioArg::All && controller == ControllerArg::All {
                simulate::band_scaling(&cfg, threads())
            } else {
                Vec::new()
            };
            let dt = cfg.control_loop.control_dt();
            let band = design::predicted_band(joint, dt);
            let claims = exo_daemon::report::claims(&runs, band, &scaling);
            let notes = exo_daemon::report::DesignNotes {
                check_gains: design::check_text(&cfg, None).0,
                measured: (scenario == ScenarioArg::All).then(|| design::measure_bounds(&runs, joint)).flatten(),
                band,
            };
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let command = std::env::args().collect::<Vec<_>>().join(" ");
            exo_daemon::report::write_outputs(&out, &runs, &scaling, &claims, &notes, &command)?;
            for r in &runs {
                let s = &r.summary;
                println!(
                    "{:<26} {:<24} rms {:7.3}°  max>2s {:7.3}°  conv {:>6}  tv {:9.1} N·m/s  |s|p99 {:>9}  sta {:>6}  limited {:5.1} %{}",
                    s.scenario,
                    s.controller,
                    s.rms_error_deg,
                    s.max_error_after_2s_deg,
                    s.convergence_s.map_or("never".into(), |c| format!("{c:.2} s")),
                    s.control_tv_nm_s,
                    s.s_abs_p99.map_or("-".into(), |v| format!("{v:.3e}")),
                    s.sta_torque_share.map_or("-".into(), |v| format!("{v:.4}")),
                    100.0 * r.limited_periods as f64 / r.samples.len().max(1) as f64,
                    s.safety_fault.as_ref().map_or(String::new(), |f| format!("  FAULT {f}"))
                );
            }
            if !claims.is_empty() {
                println!("claims:");
                for c in &claims {
                    println!("  [{}] {}: {}", if c.holds { "holds" } else { "FAILS" }, c.claim, c.measured);
                }
            }
            println!("wrote {}", out.join("report.md").display());
            Ok(())
        }
        Command::CheckGains { config, paper, phi_max, s_max, measure } => {
            let cfg = load_config(&config)?;
            let measured = if measure {
                let m = design::measure_on_suite(&cfg, threads());
                if let Some((phi, s)) = m {
                    println!("measured on the scenarios: phi_max = {phi:.4e} rad/s^5, |s| <= {s:.4e} rad/s^3");
                }
                m
            } else {
                None
            };
            let bounds = match (phi_max, s_max, measured) {
                (Some(p), Some(s), _) => Some((p, s)),
                (None, None, m) => m,
                (p, s, m) => {
                    let (mp, ms) =
                        m.unwrap_or((cfg.joints[0].sosmcc.design.phi_max, cfg.joints[0].sosmcc.design.s_max));
                    Some((p.unwrap_or(mp), s.unwrap_or(ms)))
                }
            };
            let (text, all) =
                if paper { design::check_paper_text(&cfg, bounds) } else { design::check_text(&cfg, bounds) };
            print!("{text}");
            let understated = match (measured, paper) {
                (Some((p, s)), false) => {
                    cfg.joints.iter().any(|j| j.sosmcc.design.phi_max < p || j.sosmcc.design.s_max < s)
                }
                _ => false,
            };
            if understated {
                println!("the configured design bounds understate the measured ones: raise [joint.sosmcc] design");
            }
            if !all.admitted || understated {
                println!("some conditions fail: exod refuses these gains");
                std::process::exit(3)
            } else if !all.proven {
                println!("the gains are admitted, but the paper's stability proof does not cover them (eq. 24)");
                std::process::exit(4)
            } else {
                println!("all conditions hold");
                Ok(())
            }
        }
        Command::Identify { log, joint, config, out, json } => identify(&log, joint, config.as_deref(), out, json),
        Command::Replay { log, config, out, joint } => replay(&log, config.as_deref(), out.as_deref(), joint),
        Command::Tune { controller, duration, top, config } => {
            let cfg = load_config(&config)?;
            for k in kinds(controller) {
                let found = exo_daemon::tune::search(&cfg, k, duration, threads());
                println!(
                    "{}: {} points, criterion = worst RMS error over the paper's scenarios, nominal, J,K,B +-30 % and noisy encoder ({duration} s each)",
                    controller_name(k),
                    found.len()
                );
                for c in found.iter().take(top) {
                    println!(
                        "  worst {:8.4}° ({:<24})  TV {:9.1} N·m/s  {}{}",
                        c.score,
                        c.worst_at,
                        c.tv_max,
                        c.label,
                        c.refused.as_ref().map_or(String::new(), |f| format!("  REFUSED {f}"))
                    );
                }
            }
            Ok(())
        }
    }
}

/// `config`, or else the exod config `log` holds (exo-logger's `--exod-config`).
fn log_config(
    log: &std::path::Path,
    contents: &exo_logger::verify::Contents,
    config: Option<&std::path::Path>,
) -> Result<Config> {
    Ok(match config {
        Some(p) => Config::load(p)?,
        None => {
            let recorded = contents.metadata.get("exod-config").and_then(|m| m.get("toml")).with_context(|| {
                format!("{} holds no exod config (exo-logger --exod-config): give --config", log.display())
            })?;
            Config::parse(recorded, &format!("{} (exod-config)", log.display()))?
        }
    })
}

/// `exod replay`: replay, compare, and with `out` write the what-if's report.
fn replay(
    log: &std::path::Path,
    config: Option<&std::path::Path>,
    out: Option<&std::path::Path>,
    joint: usize,
) -> Result<()> {
    use exo_daemon::{replay, report};
    let contents = exo_logger::verify::read(log)?;
    let cfg = log_config(log, &contents, config)?;
    let started = std::time::Instant::now();
    let outcome = match out {
        None => replay::replay(&contents, &cfg, true, |_| {})?,
        Some(dir) => {
            let (outcome, run) = replay::what_if(&contents, &cfg, joint)?;
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let stem = report::file_stem("replay", &run.summary.controller);
            let csv = dir.join(format!("{stem}.csv"));
            report::write_csv(&csv, &run).with_context(|| format!("writing {}", csv.display()))?;
            let svg = dir.join(format!("{stem}.svg"));
            report::write_svg(&svg, &run).with_context(|| format!("writing {}", svg.display()))?;
            let json = dir.join("summary.json");
            std::fs::write(&json, serde_json::to_string_pretty(&run.summary)? + "\n")
                .with_context(|| format!("writing {}", json.display()))?;
            let md = dir.join("report.md");
            std::fs::write(&md, replay::what_if_report(&log.display().to_string(), joint, &outcome, &run))
                .with_context(|| format!("writing {}", md.display()))?;
            println!("what-if written to {} ({stem}.csv, {stem}.svg, summary.json, report.md)", dir.display());
            outcome
        }
    };
    println!(
        "replayed {} cycles and {} commands in {:.3} s",
        outcome.cycles,
        outcome.commands,
        started.elapsed().as_secs_f64()
    );
    match (&outcome.divergence, out) {
        (None, _) => {
            println!("bit-identical to the log in every cycle");
            Ok(())
        }
        (Some(d), Some(_)) => {
            println!("the what-if departs from the log at {d} (expected: another law or gains)");
            Ok(())
        }
        (Some(d), None) => {
            println!("DIVERGED at {d}");
            std::process::exit(3)
        }
    }
}

/// `exod identify`: read the log, fit, report, write.
fn identify(
    log: &std::path::Path,
    joint: usize,
    config: Option<&std::path::Path>,
    out: Option<PathBuf>,
    json: Option<PathBuf>,
) -> Result<()> {
    use exo_daemon::identify;
    let contents = exo_logger::verify::read(log)?;
    let cfg = log_config(log, &contents, config)?;
    let Some(jc) = cfg.joints.get(joint) else {
        anyhow::bail!("joint {joint} does not exist in the config (0..{})", cfg.joints.len());
    };
    let states: Vec<_> = contents.states.into_iter().map(|r| r.state).collect();
    let (series, first_cycle) = identify::excited_series(&states, joint, cfg.control_loop.control_dt());
    if series.q.is_empty() {
        anyhow::bail!(
            "{} holds no identification experiment on joint {joint} (exoctl start-identification)",
            log.display()
        );
    }
    let id = identify::fit(&series, &jc.actuator_model(), cfg.plant.cable.friction_smoothing)
        .with_context(|| format!("fitting the experiment from cycle {first_cycle}"))?;
    println!("identified from {} cycles from cycle {first_cycle} (joint {joint}):", id.samples);
    for (name, e) in id.parameters() {
        println!("  {name:<8} {:>12.6e} ± {:.2e}", e.value, e.std_err);
    }
    println!(
        "  rms residual {:.4} N·m (motor side {:.4}, link side {:.4})",
        id.rms_residual(),
        id.rms_motor,
        id.rms_link
    );
    if let Some(path) = &json {
        std::fs::write(path, serde_json::to_string_pretty(&identify::json(&id))? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &out {
        std::fs::write(path, identify::model_toml(&id, &log.display().to_string()))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    match identify::apply_model(&cfg, joint, &id) {
        Ok(_) => {
            println!("exod accepts this [joint.model]: every law's gains pass the checker against it");
            Ok(())
        }
        Err((key, problem)) => {
            println!("exod would refuse this [joint.model]: joint.{key}: {problem}");
            std::process::exit(3)
        }
    }
}
