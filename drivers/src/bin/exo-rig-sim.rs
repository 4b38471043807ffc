//! exo-rig-sim: the rehab rig's CAN side on a SocketCAN interface (vcan0 in the tests): per
//! joint a CiA 402 drive and a CiA 406 joint encoder with the flexible-joint knee behind them
//! (`exo_drivers::can::emu`). It answers NMT and SDO, runs the CiA 402 state machine, sends
//! heartbeats and the TPDOs on SYNC, applies the torque of RPDO1 in Operation enabled (within
//! its max torque 0x6072), and stops itself as its abort connection option 0x6007 says when
//! exod's heartbeat stops (heartbeat consumer 0x1016).
//!
//! ```sh
//! exo-rig-sim --interface vcan0 --mode lockstep --inject emcy:at=4 --record bus.log
//! ```

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use exo_drivers::can::bus::CanBus;
use exo_drivers::can::candump;
use exo_drivers::can::config::EXAMPLE_TOML;
use exo_drivers::can::emu::inject::Injection;
use exo_drivers::can::emu::{plant_from_toml, EmuJointSpec, EmuOptions, RigEmulator};
use exo_drivers::can::socket::{monotonic_ns, wait_readable, SocketCanBus, SocketOpts, ALL_ERROR_CLASSES};
use exo_drivers::can::CanRigConfig;
use exo_drivers::canopen::CanFrame;
use exo_drivers::plant::{Disturbance, LoadParams};

/// The workspace's config: its `[plant]` is the default knee.
const DEFAULT_EXOD_TOML: &str = include_str!("../../../config/exod.toml");

/// One of the paper's experiments (section 5), as `exod simulate --scenario` runs them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Scenario {
    /// No load, no external disturbance.
    NoLoad,
    /// The `[experiments]` load at the end of the shank.
    Load,
    /// The link-side (unmatched) disturbance profile of `[experiments]`.
    Unmatched,
    /// The matched disturbance profile of `[experiments]` at the motor.
    Matched,
}

/// The part of exod.toml's `[experiments]` the scenarios use.
#[derive(Debug, Default, serde::Deserialize)]
struct Experiments {
    load: LoadParams,
    unmatched_amplitude_nm: f64,
    matched_amplitude_nm: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// The plant advances exactly one period per SYNC (deterministic).
    Lockstep,
    /// The plant follows the wall clock.
    Realtime,
}

/// Emulates the rehab rig's CiA 402 drive and CiA 406 joint encoder, with the simulated knee,
/// on a CAN interface.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// CAN interface (default: the --can-config's, else vcan0).
    #[arg(short, long)]
    interface: Option<String>,
    /// A TOML file with a `[rig.can]` section (exod.toml's format): node ids and wire units of
    /// the joints to emulate. Default: one knee, drive node 1, encoder node 2 (the
    /// documentation's example).
    #[arg(long, value_name = "FILE")]
    can_config: Option<PathBuf>,
    /// An exod.toml whose `[plant]` is the knee. Default: the workspace's config/exod.toml as
    /// built in.
    #[arg(long, value_name = "FILE")]
    plant_config: Option<PathBuf>,
    /// lockstep: one plant period per SYNC; realtime: the plant follows the clock.
    #[arg(long, value_enum, default_value_t = Mode::Lockstep)]
    mode: Mode,
    /// Plant period, s (per SYNC in lockstep; integration step in real time).
    #[arg(long, default_value_t = 0.001)]
    period: f64,
    /// Initial knee angle, rad (at rest, the spring holding gravity).
    #[arg(long, default_value_t = 0.0)]
    q0: f64,
    /// One of the paper's experiments with the `[experiments]` of --plant-config: its load or
    /// disturbance profile (counted from the drive's first enable). Overrides --load-mass and
    /// --load-distance.
    #[arg(long, value_enum)]
    scenario: Option<Scenario>,
    /// End load mass, kg.
    #[arg(long, default_value_t = 0.0)]
    load_mass: f64,
    /// End load distance from the knee, m.
    #[arg(long, default_value_t = 0.0)]
    load_distance: f64,
    /// Position actual value 0x6064 at θ = 0 (where the incremental motor encoder started),
    /// unless the config gives motor_offset_increments.
    #[arg(long, default_value_t = 123_456, allow_hyphen_values = true)]
    motor_offset: i32,
    /// Report this rated torque 0x6076 instead of the config's (to test bring-up's check).
    #[arg(long, value_name = "MNM")]
    rated_torque_mnm: Option<u32>,
    /// Power-on heartbeat producer time 0x1017 of every node, ms (0: none until configured).
    #[arg(long, default_value_t = 0)]
    heartbeat_ms: u16,
    /// From power-on or NMT reset to boot-up, s.
    #[arg(long, default_value_t = 0.005)]
    boot_delay: f64,
    /// How long the drive's quick-stop and fault-reaction ramps last (0x605A, 0x605E), s.
    #[arg(long, default_value_t = 0.05)]
    stop_ramp: f64,
    /// SYNCs from a target torque to its taking effect (default: the `[plant]`'s
    /// actuation_delay_periods).
    #[arg(long)]
    actuation_delay: Option<u32>,
    /// A timed fault, KIND[:key=value]... (repeatable): drop-pdo:node=2:at=2.0:for=0.05,
    /// freeze-encoder:at=3, `emcy:at=4[:code=0x2310]`, `drive-fault:at=4[:emcy=1]`,
    /// stop-heartbeat:node=1:at=5, `silent:at=6[:node=N][:for=D]`, `bus-off:at=7[:for=D]`,
    /// `error-warning:at=1[:tx=96][:rx=0][:for=D]`, `error-passive:at=2[:tx=128][:rx=0][:for=D]`,
    /// `lossy:at=1[:node=N][:pdo=P][:for=D]:drop=0.05[:seed=1]` (each TPDO dropped with that
    /// probability, deterministic per seed), `delay-pdo:at=1[:node=N][:pdo=P][:for=D]:by=0.0008`
    /// (TPDOs sent that many wall seconds after their SYNC), `slip-encoder:at=8[:deg=15][:for=D]`
    /// (the joint encoder reads off by that many degrees: it slipped on its shaft).
    /// Times are simulated seconds (SYNCs × period in lockstep).
    #[arg(long = "inject", value_name = "SPEC")]
    injections: Vec<String>,
    /// Write every frame seen on the interface (error frames included) here, candump -L format.
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    /// Write a JSON summary (counters, state changes, final state) here at exit.
    #[arg(long, value_name = "FILE")]
    summary: Option<PathBuf>,
    /// Exit after this many wall-clock seconds (default: at SIGINT / SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Create this file once the sockets are open (tests wait for it).
    #[arg(long, value_name = "FILE")]
    ready_file: Option<PathBuf>,
    /// Print events (state changes, injections, NMT) to stderr as they happen.
    #[arg(short, long)]
    verbose: bool,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: nix::libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() -> Result<()> {
    use nix::sys::signal::{signal, SigHandler, Signal};
    for s in [Signal::SIGINT, Signal::SIGTERM] {
        // SAFETY: the handler only stores to an atomic.
        unsafe { signal(s, SigHandler::Handler(on_signal)) }.context("installing a signal handler")?;
    }
    Ok(())
}

fn build(cli: &Cli) -> Result<(String, RigEmulator)> {
    let cfg = match &cli.can_config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            CanRigConfig::from_toml_document(&text)
                .with_context(|| format!("{}", p.display()))?
                .with_context(|| format!("{}: no [rig.can] section", p.display()))?
        }
        None => CanRigConfig::from_toml_document(EXAMPLE_TOML)?.context("built-in example")?,
    };
    cfg.validate().map_err(|e| anyhow::anyhow!("[rig.can] {e}"))?;
    let plant_text = match &cli.plant_config {
        Some(p) => std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        None => DEFAULT_EXOD_TOML.to_string(),
    };
    let plant = plant_from_toml(&plant_text).map_err(|e| anyhow::anyhow!("[plant]: {e}"))?;
    let mut load = LoadParams { mass: cli.load_mass, distance: cli.load_distance };
    let exp = match cli.scenario {
        Some(_) => experiments(&plant_text)?,
        None => Experiments::default(),
    };
    if cli.scenario == Some(Scenario::Load) {
        load = exp.load;
    }
    let mut joints =
        EmuJointSpec::from_config(&cfg, plant, load, cli.q0, cli.motor_offset).map_err(anyhow::Error::msg)?;
    for j in &mut joints {
        match cli.scenario {
            Some(Scenario::Unmatched) => {
                j.plant.w1 = Disturbance::PaperProfile { amplitude: exp.unmatched_amplitude_nm }
            }
            Some(Scenario::Matched) => j.plant.w2 = Disturbance::PaperProfile { amplitude: exp.matched_amplitude_nm },
            _ => {}
        }
    }
    if let Some(r) = cli.rated_torque_mnm {
        for j in &mut joints {
            j.scaling.rated_torque_mnm = r;
        }
    }
    let injections = cli
        .injections
        .iter()
        .map(|s| Injection::parse(s))
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)?;
    let opts = EmuOptions {
        period_s: cli.period,
        lockstep: cli.mode == Mode::Lockstep,
        actuation_delay_periods: cli.actuation_delay.unwrap_or(plant.actuation_delay_periods).max(1),
        boot_delay_s: cli.boot_delay,
        default_heartbeat_ms: cli.heartbeat_ms,
        stop_ramp_s: cli.stop_ramp,
        injections,
    };
    let emu = RigEmulator::new(joints, opts).map_err(anyhow::Error::msg)?;
    Ok((cli.interface.clone().unwrap_or(cfg.interface), emu))
}

/// `[experiments]` of an exod.toml.
fn experiments(text: &str) -> Result<Experiments> {
    #[derive(serde::Deserialize)]
    struct Doc {
        experiments: Experiments,
    }
    let exp = toml::from_str::<Doc>(text).context("[experiments] (needed by --scenario)")?.experiments;
    for (k, v) in [
        ("load.mass", exp.load.mass),
        ("load.distance", exp.load.distance),
        ("unmatched_amplitude_nm", exp.unmatched_amplitude_nm),
        ("matched_amplitude_nm", exp.matched_amplitude_nm),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("[experiments] {k} = {v}: must be a finite number >= 0");
        }
    }
    Ok(exp)
}

struct Counters {
    send_errors: u64,
    last_send_errno: i32,
}

fn send_all(bus: &mut SocketCanBus, out: &mut Vec<CanFrame>, c: &mut Counters) {
    for f in out.drain(..) {
        if let Err(e) = bus.send(&f) {
            c.send_errors += 1;
            let (exo_drivers::can::bus::BusIoError::Send(errno) | exo_drivers::can::bus::BusIoError::Receive(errno)) =
                e;
            if c.last_send_errno != errno {
                eprintln!("exo-rig-sim: sending {} failed: errno {errno}", candump::format_frame(&f));
            }
            c.last_send_errno = errno;
        }
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if !(cli.period.is_finite() && cli.period > 0.0) {
        bail!("--period must be > 0");
    }
    let (ifname, mut emu) = build(&cli)?;
    install_signal_handlers()?;
    let mut bus = SocketCanBus::open_with(&ifname, SocketOpts { error_mask: 0, recv_own: false })
        .with_context(|| format!("opening CAN interface {ifname}"))?;
    let mut rec = match &cli.record {
        Some(path) => {
            let sock = SocketCanBus::open_with(&ifname, SocketOpts { error_mask: ALL_ERROR_CLASSES, recv_own: false })
                .with_context(|| format!("opening a recording socket on {ifname}"))?;
            let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
            Some((sock, BufWriter::new(file)))
        }
        None => None,
    };
    if let Some(p) = &cli.ready_file {
        File::create(p).with_context(|| format!("creating {}", p.display()))?;
    }
    eprintln!("exo-rig-sim: {ifname}, {:?}, period {} s, {} injection(s)", cli.mode, cli.period, cli.injections.len());
    let start = monotonic_ns();
    let end = cli.duration.map(|d| start + (d * 1e9) as u64);
    let mut out = Vec::with_capacity(32);
    let mut c = Counters { send_errors: 0, last_send_errno: 0 };
    let mut printed = 0usize;
    let mut recorded = 0u64;
    while !STOP.load(Ordering::SeqCst) {
        let now = monotonic_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        let wake = emu.next_wake_ns().clamp(now, now + 2_000_000);
        {
            let mut socks = vec![&bus];
            if let Some((r, _)) = &rec {
                socks.push(r);
            }
            wait_readable(&socks, wake.saturating_sub(now).max(1))?;
        }
        while let Some(rx) = bus.try_recv().map_err(|e| anyhow::anyhow!("receiving: {e}"))? {
            emu.on_frame(monotonic_ns(), &rx.frame, &mut out);
            send_all(&mut bus, &mut out, &mut c);
        }
        emu.tick(monotonic_ns(), &mut out);
        send_all(&mut bus, &mut out, &mut c);
        if let Some((sock, file)) = &mut rec {
            while let Some((frame, wall)) = sock.try_recv_wall().map_err(|e| anyhow::anyhow!("recording: {e}"))? {
                writeln!(file, "{}", candump::format_line(wall, &ifname, &frame))?;
                recorded += 1;
            }
        }
        if cli.verbose {
            for e in &emu.events()[printed..] {
                eprintln!("exo-rig-sim: {e}");
            }
            printed = emu.events().len();
        }
    }
    if let Some((_, file)) = &mut rec {
        file.flush()?;
    }
    let s = emu.summary();
    eprintln!(
        "exo-rig-sim: {} SYNCs, {:.3} s simulated, {} TPDOs, {} SDO requests ({} aborted), {} send errors, {} frames recorded",
        s.syncs, s.sim_time_s, s.tpdos, s.sdo_requests, s.sdo_aborts, c.send_errors, recorded
    );
    if let Some(p) = &cli.summary {
        let mut v = serde_json::to_value(&s)?;
        v["send_errors"] = c.send_errors.into();
        v["recorded_frames"] = recorded.into();
        std::fs::write(p, serde_json::to_string_pretty(&v)?).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
