//! `exoctl`: status and control of exod from the command line (see the `exoctl` crate
//! documentation for the exit statuses, and docs/clients.md).

use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use exo_client_common::command::{CommandError, CommandSender, Watched};
use exo_client_common::connect::{domain, parse_prefix};
use exo_client_common::format::reply_text;
use exo_ipc_types::bus::Namespace;
use exo_ipc_types::domain::Domain;
use exo_ipc_types::{
    Command, CommandKind, Controller, ExerciseProfile, ExerciseSpec, GainId, PatientEnvelope, ALL_JOINTS,
};
use exoctl::args::{check_gains, parse_finite, parse_gain, parse_joint, parse_one_joint, parse_timeout};
use exoctl::{gains, status};
use std::path::PathBuf;

const EXIT_REJECTED: u8 = 1;
const EXIT_USAGE: u8 = 2;
const EXIT_NOT_RUNNING: u8 = 3;
const EXIT_IPC: u8 = 4;

#[derive(Parser)]
#[command(
    name = "exoctl",
    version,
    about = "Status and control of exod.",
    after_help = "Exit status: 0 accepted, 1 rejected (the reason names it, e.g. not_authorized and the role needed), \
2 bad arguments (nothing sent), 3 exod is not running, 4 exod cannot be reached (permission, socket error).\n\
exoctl talks to exod over its command socket only: it works as any member of the socket's group (exo) and \
as root; exod decides what the user may do from the kernel's word on who it is."
)]
struct Cli {
    /// Log filter: a level (error, warn, info, debug, trace) and/or TARGET=LEVEL pairs,
    /// comma-separated (default: $RUST_LOG, else info); to the journal under systemd.
    #[arg(long, global = true, value_name = "FILTER")]
    log_level: Option<String>,
    /// Service-name prefix of the exod to talk to.
    #[arg(long, global = true, default_value = "exo", value_parser = parse_prefix)]
    prefix: Namespace,
    /// exod's runtime directory (default: $EXO_RUNTIME_DIR, else /run/exo if it exists, else
    /// $XDG_RUNTIME_DIR/exo).
    #[arg(long, global = true, value_name = "DIR")]
    runtime_dir: Option<PathBuf>,
    /// How long to wait for exod's reply (or state): 2, 1.5s, 500ms.
    #[arg(long, global = true, default_value = "2s", value_parser = parse_timeout)]
    timeout: Duration,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Show one state sample: mode, faults, joints, loop timing.
    Status {
        /// Print a JSON object (SI units) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Enable joint(s): drive them with their current controller.
    Enable {
        /// Joint index or `all`.
        #[arg(long, default_value = "all", value_parser = parse_joint)]
        joint: u8,
    },
    /// Disable joint(s): zero torque at once.
    Disable {
        /// Joint index or `all`.
        #[arg(long, default_value = "all", value_parser = parse_joint)]
        joint: u8,
    },
    /// Controlled stop of everything: ramp torques down, then disable.
    Stop,
    /// Switch a joint's control law.
    SetController {
        /// Joint index (each joint has its own law).
        #[arg(value_parser = parse_one_joint)]
        joint: u8,
        /// pd, smc or sosmcc.
        #[arg(value_parser = parse_controller)]
        controller: Controller,
    },
    /// Set gains (all-or-nothing; exod checks them again), e.g. `set-gains 0 k1=18 k2=24`.
    SetGains {
        /// Joint index (each joint has its own gains, checked against its own model).
        #[arg(value_parser = parse_one_joint)]
        joint: u8,
        /// NAME=VALUE pairs; names: k1 k2 k3 surface_z surface_omega_p observer_bandwidth1
        /// observer_bandwidth2 kp1 kd1 kp2 kd2 ks. Values SI, finite.
        #[arg(required = true, value_parser = parse_gain, value_name = "NAME=VALUE")]
        gains: Vec<(GainId, f64)>,
    },
    /// Start the configured reference trajectory.
    StartTrajectory {
        /// Joint index or `all`.
        #[arg(long, default_value = "all", value_parser = parse_joint)]
        joint: u8,
    },
    /// Stop the trajectory and hold position.
    StopTrajectory {
        /// Joint index or `all`.
        #[arg(long, default_value = "all", value_parser = parse_joint)]
        joint: u8,
    },
    /// Clear latched faults whose cause is gone.
    ResetFault,
    /// Keep the gains accepted so far across restarts: exod writes every law's gains to the
    /// gains file in its state directory (/var/lib/exo/gains.toml on the rig), loaded over the
    /// configuration's at its next start. Role engineer.
    SaveGains,
    /// Show every law's gains of a joint as exod has them now (the configuration's or the saved
    /// file's, with every accepted set-gains), the active law marked. Role read.
    GetGains {
        /// Joint index or `all` (default).
        #[arg(default_value = "all", value_parser = parse_joint)]
        joint: u8,
        /// Print a JSON object (SI units) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Show what each gain means, its unit and the bounds exod's gain checker holds it to (from
    /// the checker's own table; needs no exod).
    Params {
        /// Print a JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Run the identification experiment on a joint (enabled, holding, no trajectory): a chirp
    /// torque on a low-gain hold at its angle, under every limit, ended by any stop or fault;
    /// record it with exo-logger and fit it with `exod identify` (docs/identify.md). Role
    /// operator.
    StartIdentification {
        /// Joint index.
        #[arg(value_parser = parse_one_joint)]
        joint: u8,
        /// The chirp's amplitude, N·m (exod's default 1 N·m; at most a quarter of the joint's
        /// torque limit).
        #[arg(long, value_parser = parse_positive)]
        amplitude_nm: Option<f64>,
        /// The experiment's length, s (exod's default 10 s; more than its two 0.5 s fades, at
        /// most 60 s).
        #[arg(long, value_parser = parse_experiment_seconds)]
        seconds: Option<f64>,
    },
    /// A passive range-of-motion exercise (docs/exercise.md). Role operator.
    #[command(subcommand)]
    Exercise(ExerciseCmd),
}

#[derive(Subcommand)]
enum ExerciseCmd {
    /// Start an exercise with the patient's envelope, e.g. `exercise start --from 10 --to 60
    /// --repetitions 3 --period 4 --rom-min 0 --rom-max 70 --max-speed 60 --max-torque 8`.
    /// exod checks it against the envelope and the rig's limits, and enforces the envelope
    /// until the drive is disabled.
    Start {
        /// Joint index, or `all` on a one-joint rig.
        #[arg(long, default_value = "all", value_parser = parse_joint)]
        joint: u8,
        /// First target a (where each repetition starts and ends), degrees.
        #[arg(long, value_parser = parse_finite, value_name = "DEG")]
        from: f64,
        /// Second target b, degrees.
        #[arg(long, value_parser = parse_finite, value_name = "DEG")]
        to: f64,
        /// Repetitions a -> b -> a.
        #[arg(long, value_name = "N")]
        repetitions: u32,
        /// Duration of one a -> b -> a movement without the holds, s.
        #[arg(long, value_parser = parse_finite, value_name = "S")]
        period: f64,
        /// Hold at each end, s.
        #[arg(long, default_value_t = 0.0, value_parser = parse_finite, value_name = "S")]
        hold: f64,
        /// minimum-jerk or cosine.
        #[arg(long, default_value = "minimum-jerk", value_parser = parse_profile)]
        profile: ExerciseProfile,
        /// The patient's smallest knee angle, degrees.
        #[arg(long, value_parser = parse_finite, value_name = "DEG")]
        rom_min: f64,
        /// The patient's largest knee angle, degrees.
        #[arg(long, value_parser = parse_finite, value_name = "DEG")]
        rom_max: f64,
        /// The patient's largest knee speed, degrees/s.
        #[arg(long, value_parser = parse_finite, value_name = "DEG_PER_S")]
        max_speed: f64,
        /// The patient's largest interaction torque, N·m.
        #[arg(long, value_parser = parse_finite, value_name = "NM")]
        max_torque: f64,
    },
    /// Pause the running exercise: the knee comes to rest and is held there.
    Pause,
    /// Resume the paused exercise from where it rests.
    Resume,
    /// End the exercise and hold (the envelope stays enforced until disable).
    Stop,
}

fn parse_profile(s: &str) -> Result<ExerciseProfile, String> {
    ExerciseProfile::from_name(s).map_err(|_| format!("profile must be minimum-jerk or cosine, got {s:?}"))
}

fn parse_positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("must be a finite number > 0, got {s:?}")),
    }
}

/// The identification experiment's length: exod's bounds (exo_control::excitation), checked
/// before sending; the amplitude's bound depends on exod's config and exod checks it.
fn parse_experiment_seconds(s: &str) -> Result<f64, String> {
    use exo_control::excitation::{FADE_S, MAX_DURATION_S};
    let shortest = 2.0 * FADE_S;
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > shortest && v <= MAX_DURATION_S => Ok(v),
        _ => Err(format!(
            "must be more than {shortest} s (the two {FADE_S} s fades) and at most {MAX_DURATION_S} s, got {s:?}"
        )),
    }
}

fn parse_controller(s: &str) -> Result<Controller, String> {
    Controller::from_name(s).map_err(|_| format!("controller must be pd, smc, smc_bl (or smc-bl) or sosmcc, got {s:?}"))
}

fn origin() -> String {
    let user = std::env::var("SUDO_USER").or_else(|_| std::env::var("USER")).unwrap_or_default();
    if user.is_empty() {
        "exoctl".to_owned()
    } else {
        format!("exoctl/{user}")
    }
}

fn build(cmd: &Cmd) -> Result<Option<Command>, String> {
    Ok(Some(match cmd {
        Cmd::Status { .. } | Cmd::GetGains { .. } | Cmd::Params { .. } => return Ok(None),
        Cmd::Enable { joint } => Command::new(CommandKind::Enable).with_joint(*joint),
        Cmd::Disable { joint } => Command::new(CommandKind::Disable).with_joint(*joint),
        Cmd::Stop => Command::new(CommandKind::Stop).with_joint(ALL_JOINTS),
        Cmd::SetController { joint, controller } => {
            Command::new(CommandKind::SetController).with_joint(*joint).with_controller(*controller)
        }
        Cmd::SetGains { joint, gains } => {
            check_gains(gains)?;
            let mut c = Command::new(CommandKind::SetGains).with_joint(*joint);
            for (id, v) in gains {
                c.push_gain(*id, *v).map_err(|e| e.to_string())?;
            }
            c
        }
        Cmd::StartTrajectory { joint } => Command::new(CommandKind::StartTrajectory).with_joint(*joint),
        Cmd::StopTrajectory { joint } => Command::new(CommandKind::StopTrajectory).with_joint(*joint),
        Cmd::ResetFault => Command::new(CommandKind::ResetFault).with_joint(ALL_JOINTS),
        Cmd::SaveGains => Command::new(CommandKind::SaveGains),
        Cmd::StartIdentification { joint, amplitude_nm, seconds } => {
            let mut c = Command::new(CommandKind::StartIdentification).with_joint(*joint);
            c.excitation_amplitude_nm = amplitude_nm.unwrap_or(0.0);
            c.excitation_duration_s = seconds.unwrap_or(0.0);
            c
        }
        Cmd::Exercise(ExerciseCmd::Start {
            joint,
            from,
            to,
            repetitions,
            period,
            hold,
            profile,
            rom_min,
            rom_max,
            max_speed,
            max_torque,
        }) => {
            let r = f64::to_radians;
            let spec = ExerciseSpec {
                repetitions: *repetitions,
                profile: profile.to_raw(),
                from_rad: r(*from),
                to_rad: r(*to),
                period_s: *period,
                hold_s: *hold,
                envelope: PatientEnvelope {
                    rom_min_rad: r(*rom_min),
                    rom_max_rad: r(*rom_max),
                    max_speed_rad_s: r(*max_speed),
                    max_interaction_torque_nm: *max_torque,
                },
                ..ExerciseSpec::NONE
            };
            Command::new(CommandKind::StartExercise).with_joint(*joint).with_exercise(spec)
        }
        Cmd::Exercise(ExerciseCmd::Pause) => Command::new(CommandKind::PauseExercise),
        Cmd::Exercise(ExerciseCmd::Resume) => Command::new(CommandKind::ResumeExercise),
        Cmd::Exercise(ExerciseCmd::Stop) => Command::new(CommandKind::StopExercise),
    }))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = exo_log::init("exoctl", cli.log_level.as_deref()) {
        exo_log::fatal("exoctl", exo_log::current_sink(), &e.to_string());
        return ExitCode::from(EXIT_USAGE);
    }
    // Everything is checked before exod is contacted.
    let command = match build(&cli.command) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    if let Cmd::Params { json } = cli.command {
        print!("{}", if json { gains::params_json() + "\n" } else { gains::params_text() });
        return ExitCode::SUCCESS;
    }
    let domain = match domain(cli.runtime_dir.clone(), cli.prefix.clone()) {
        Ok(d) => d,
        Err(e) => {
            tracing::error!("{e}");
            return ExitCode::from(EXIT_IPC);
        }
    };
    let mut sender = CommandSender::new(&domain, &origin());
    match (&cli.command, command) {
        (Cmd::Status { json }, _) => status_cmd(&mut sender, &domain, *json, cli.timeout),
        (Cmd::GetGains { joint, json }, _) => get_gains_cmd(&mut sender, *joint, *json, cli.timeout),
        (_, Some(cmd)) => command_cmd(&mut sender, cmd, cli.timeout),
        (_, None) => ExitCode::from(EXIT_USAGE),
    }
}

fn failure(e: &CommandError) -> ExitCode {
    tracing::error!("{e}");
    ExitCode::from(if e.is_not_running() { EXIT_NOT_RUNNING } else { EXIT_IPC })
}

/// One state sample and exo-logger's latest status, watched over the command socket (no
/// iceoryx2: works for every user who may read, root included). exod sends the logger's status
/// right after accepting the watch, before any state sample, if it has a recent one.
fn status_cmd(sender: &mut CommandSender, domain: &Domain, json: bool, timeout: Duration) -> ExitCode {
    let start = Instant::now();
    if let Err(e) = sender.watch() {
        return failure(&e);
    }
    let mut logger = None;
    loop {
        match sender.next_packet() {
            Ok(Some(Watched::Logger(l))) => logger = Some(l),
            Ok(Some(Watched::State(sample))) => {
                if json {
                    println!("{}", status::json(&sample, logger.as_ref()));
                } else {
                    print!("{}", status::text(&sample, logger.as_ref()));
                }
                return ExitCode::SUCCESS;
            }
            Ok(_) => {}
            Err(e) => return failure(&e),
        }
        if start.elapsed() >= timeout {
            let e = if sender.is_connected() {
                // Connected but nothing came: the watch was refused (not allowed to read) or
                // exod's loop does not publish.
                match sender.send_and_wait(Command::new(CommandKind::Watch), Duration::from_millis(500)) {
                    Ok(reply) if !reply.is_accepted() => {
                        println!("{}", reply_text(&reply));
                        return ExitCode::from(EXIT_REJECTED);
                    }
                    _ => format!("exod is not publishing (no state sample within {:.1} s)", timeout.as_secs_f64()),
                }
            } else {
                format!(
                    "exod is not running (nothing listens on {} within {:.1} s)",
                    domain.socket_path().display(),
                    timeout.as_secs_f64()
                )
            };
            tracing::error!("{e}");
            return ExitCode::from(EXIT_NOT_RUNNING);
        }
        sender.wait(Duration::from_millis(5));
    }
}

/// exod's gains, asked for over the command socket (role read).
fn get_gains_cmd(sender: &mut CommandSender, joint: u8, json: bool, timeout: Duration) -> ExitCode {
    match sender.get_gains(joint, timeout) {
        Ok((reply, _)) if !reply.is_accepted() => {
            println!("{}", reply_text(&reply));
            ExitCode::from(EXIT_REJECTED)
        }
        Ok((_, joints)) => {
            if json {
                println!("{}", gains::gains_json(&joints));
            } else {
                print!("{}", gains::gains_text(&joints));
            }
            ExitCode::SUCCESS
        }
        Err(e) => failure(&e),
    }
}

fn command_cmd(sender: &mut CommandSender, cmd: Command, timeout: Duration) -> ExitCode {
    match sender.send_and_wait(cmd, timeout) {
        Ok(reply) => {
            println!("{}", reply_text(&reply));
            if reply.is_accepted() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(EXIT_REJECTED)
            }
        }
        Err(e) => failure(&e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_maps_to_commands() {
        let parse = |args: &[&str]| Cli::try_parse_from(std::iter::once("exoctl").chain(args.iter().copied()));
        let c = parse(&["set-gains", "0", "k1=18", "K2=24.5"]).unwrap();
        let cmd = build(&c.command).unwrap().unwrap();
        assert_eq!(cmd.kind(), Ok(CommandKind::SetGains));
        assert_eq!(cmd.joint, 0);
        assert_eq!(cmd.gains().len(), 2);
        assert_eq!((cmd.gains()[1].id(), cmd.gains()[1].value), (Ok(GainId::K2), 24.5));

        let c = parse(&["set-controller", "1", "SOSMCC"]).unwrap();
        let cmd = build(&c.command).unwrap().unwrap();
        assert_eq!((cmd.joint, cmd.controller()), (1, Ok(Controller::Sosmcc)));
        // exod refuses `all` for a law command; so does exoctl, before sending.
        assert!(parse(&["set-controller", "all", "pd"]).is_err());
        assert!(parse(&["set-gains", "all", "k1=18"]).is_err());
        assert_eq!(build(&parse(&["enable"]).unwrap().command).unwrap().unwrap().joint, ALL_JOINTS);

        let c = parse(&["--timeout", "250ms", "enable", "--joint", "1"]).unwrap();
        assert_eq!(c.timeout, Duration::from_millis(250));
        assert_eq!(build(&c.command).unwrap().unwrap().joint, 1);
        assert_eq!(build(&parse(&["stop"]).unwrap().command).unwrap().unwrap().kind(), Ok(CommandKind::Stop));

        assert!(parse(&["set-gains", "0", "k1=nan"]).is_err());
        assert!(parse(&["set-gains", "0"]).is_err());
        assert!(parse(&["set-controller", "0", "lqr"]).is_err());
        let dup = parse(&["set-gains", "0", "k1=1", "k1=2"]).unwrap();
        assert!(build(&dup.command).unwrap_err().contains("twice"));

        // Degrees at this edge, SI on the wire.
        let start = "exercise start --from 10 --to 60 --repetitions 3 --period 4 --hold 0.5 --profile cosine \
                     --rom-min 0 --rom-max 70 --max-speed 60 --max-torque 8";
        let c = parse(&start.split_whitespace().collect::<Vec<_>>()).unwrap();
        let cmd = build(&c.command).unwrap().unwrap();
        assert_eq!((cmd.kind(), cmd.joint), (Ok(CommandKind::StartExercise), ALL_JOINTS));
        let x = cmd.exercise;
        assert_eq!((x.repetitions, x.profile(), x.period_s, x.hold_s), (3, Ok(ExerciseProfile::Cosine), 4.0, 0.5));
        assert_eq!((x.from_rad, x.to_rad), (10f64.to_radians(), 60f64.to_radians()));
        let e = x.envelope;
        assert_eq!((e.rom_min_rad, e.rom_max_rad), (0.0, 70f64.to_radians()));
        assert_eq!((e.max_speed_rad_s, e.max_interaction_torque_nm), (60f64.to_radians(), 8.0));
        let min_jerk = parse(&start.replace(" --profile cosine", "").split_whitespace().collect::<Vec<_>>()).unwrap();
        assert_eq!(build(&min_jerk.command).unwrap().unwrap().exercise.profile(), Ok(ExerciseProfile::MinimumJerk));
        assert!(parse(&start.replace("cosine", "square").split_whitespace().collect::<Vec<_>>()).is_err());
        assert!(parse(&start.replace("--to 60", "--to nan").split_whitespace().collect::<Vec<_>>()).is_err());
        assert!(parse(&start.replace("--max-torque 8", "").split_whitespace().collect::<Vec<_>>()).is_err());
        for (arg, kind) in [
            ("pause", CommandKind::PauseExercise),
            ("resume", CommandKind::ResumeExercise),
            ("stop", CommandKind::StopExercise),
        ] {
            assert_eq!(build(&parse(&["exercise", arg]).unwrap().command).unwrap().unwrap().kind(), Ok(kind));
        }
    }
}
