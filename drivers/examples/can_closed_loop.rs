//! A stand-in for exod's loop on the CAN rig, for the vcan suite: brings the rig up over
//! SocketCAN, runs a fixed-period loop (SYNC, TPDOs, the cascade PD of exo-control, RPDO1),
//! enables when told, and records what the rig reported and when: bring-up time, SYNC period
//! jitter, every fault latched (cycle, kind, detection time on the wall clock for comparison
//! with a capture), whether it stayed latched, tracking error. Writes it all as JSON.
//!
//! ```sh
//! can_closed_loop --config rig.toml --period 0.005 --control-dt 0.001 --cycles 3000 \
//!     --enable-at 50 --json out.json
//! ```
//!
//! Test policy, not exod's: with `--recover-after N`, N cycles after a fault latched it calls
//! `reset_fault` (each cycle until the cause is gone) and then `set_enabled(true)`. exod
//! never does either by itself.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use exo_control::pd::{CascadePd, PdGains};
use exo_control::{Controller, Measurement, Reference};
use exo_drivers::can::socket::{monotonic_ns, realtime_ns};
use exo_drivers::can::{CanRig, CanRigConfig};
use exo_drivers::{JointReading, Rig, RigFault};
use nix::sys::time::TimeSpec;
use nix::time::{clock_nanosleep, ClockId, ClockNanosleepFlags};
use serde_json::json;

/// Runs the CAN rig in a closed loop and reports what happened.
#[derive(Debug, Parser)]
struct Cli {
    /// TOML file with a `[rig.can]` section.
    #[arg(long)]
    config: PathBuf,
    /// Override the config's interface.
    #[arg(long)]
    interface: Option<String>,
    /// Loop period (one SYNC per period), s.
    #[arg(long, default_value_t = 0.001)]
    period: f64,
    /// The controller's time step, s (in lockstep: the simulator's plant period). Default: the
    /// loop period.
    #[arg(long)]
    control_dt: Option<f64>,
    /// Cycles to run.
    #[arg(long, default_value_t = 1000)]
    cycles: u64,
    /// Cycle at which to call set_enabled(true) (0: never).
    #[arg(long, default_value_t = 50)]
    enable_at: u64,
    /// Reference: "sine" (10° + 10° sin(2 t − π/2), from the angle at enable) or "hold".
    #[arg(long, default_value = "sine")]
    reference: String,
    /// Test policy: reset and re-enable this many cycles after a fault latched (0: never).
    #[arg(long, default_value_t = 0)]
    recover_after: u64,
    /// Stop calling the rig at this cycle (exod's heartbeat stops) ...
    #[arg(long)]
    hang_at: Option<u64>,
    /// ... for this many seconds.
    #[arg(long, default_value_t = 1.0)]
    hang_s: f64,
    /// Torque limit at the joint, N·m.
    #[arg(long, default_value_t = 15.0)]
    torque_limit: f64,
    /// Write the report here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn sleep_until(t_ns: u64) {
    let ts = TimeSpec::new((t_ns / 1_000_000_000) as _, (t_ns % 1_000_000_000) as _);
    while let Err(nix::errno::Errno::EINTR) =
        clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts)
    {}
}

fn mono_to_wall(t_mono: u64) -> u64 {
    let (m, w) = (monotonic_ns(), realtime_ns());
    w.saturating_sub(m.saturating_sub(t_mono))
}

fn fault_kind(f: &RigFault) -> &'static str {
    match f {
        RigFault::SensorTimeout { .. } => "sensor_timeout",
        RigFault::DriveFault { .. } => "drive_fault",
        RigFault::HeartbeatTimeout { .. } => "heartbeat_timeout",
        RigFault::BusError { .. } => "bus_error",
        RigFault::BusConflict { .. } => "bus_conflict",
        RigFault::SendFailed { .. } => "send_failed",
        RigFault::ReceiveFailed { .. } => "receive_failed",
    }
}

fn stats(v: &mut [u64]) -> serde_json::Value {
    if v.is_empty() {
        return json!(null);
    }
    v.sort_unstable();
    let n = v.len();
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let p = |q: f64| v[((n as f64 - 1.0) * q).round() as usize] as f64 / 1000.0;
    json!({ "n": n, "min_us": v[0] as f64 / 1000.0, "mean_us": mean / 1000.0, "p50_us": p(0.5), "p99_us": p(0.99), "max_us": v[n - 1] as f64 / 1000.0 })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let text = std::fs::read_to_string(&cli.config).with_context(|| format!("reading {}", cli.config.display()))?;
    let mut cfg = CanRigConfig::from_toml_document(&text)?.context("no [rig.can] section")?;
    if let Some(i) = &cli.interface {
        cfg.interface = i.clone();
    }
    let period_ns = (cli.period * 1e9).round() as u64;
    let dt = cli.control_dt.unwrap_or(cli.period);
    let mut report = json!({ "period_s": cli.period, "control_dt_s": dt, "interface": cfg.interface });

    let t_bring = Instant::now();
    let bring_up_wall_start = realtime_ns();
    let mut rig = match CanRig::bring_up(&cfg, Duration::from_nanos(period_ns)) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("can_closed_loop: bring-up failed: {e}");
            report["bring_up_error"] = json!(e.to_string());
            if let Some(p) = &cli.json {
                std::fs::write(p, serde_json::to_string_pretty(&report)?)?;
            }
            std::process::exit(2);
        }
    };
    let bring_up_s = t_bring.elapsed().as_secs_f64();
    report["bring_up_s"] = json!(bring_up_s);
    report["bring_up_wall_start_ns"] = json!(bring_up_wall_start);
    report["bring_up_wall_end_ns"] = json!(realtime_ns());
    eprintln!("can_closed_loop: bring-up took {bring_up_s:.3} s");

    let gains = PdGains { kp1: 32.0, kd1: 0.05, kp2: 200.0, kd2: 1.0, derivative_cutoff: 200.0 };
    let mut pd = CascadePd::new(gains, dt);
    let shape = match cli.reference.as_str() {
        "sine" => Reference::from_degrees(10.0, &[(10.0, 2.0, -core::f64::consts::FRAC_PI_2)])
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
        "hold" => Reference::constant(0.0),
        other => bail!("unknown --reference {other}"),
    };
    let mut reference = shape;
    let m = |r: &JointReading| Measurement { q: r.q, theta: r.theta, torque_applied: r.torque_actual };

    let n = cli.cycles as usize;
    let mut sync_intervals = Vec::with_capacity(n);
    let mut wake_late = Vec::with_capacity(n);
    let mut read_wait = Vec::with_capacity(n);
    let mut faults = Vec::new();
    let mut readings = [JointReading::default()];
    let mut enabled_at: Option<u64> = None;
    let mut control_k: u64 = 0;
    let mut latched: Option<(RigFault, u64)> = None;
    let mut persisted = true;
    let mut not_one_rpdo = 0u64;
    let mut sq_err = 0.0;
    let mut max_err = 0.0f64;
    let mut n_err = 0u64;
    let mut recovered = 0u64;
    let mut last_sync = None;
    let mut max_abs_torque = 0.0f64;
    let t0 = monotonic_ns() + period_ns;
    let mut k: u64 = 0;
    let mut shift: u64 = 0;
    let mut overruns = 0u64;
    let mut first_enabled_at: Option<u64> = None;
    while k < cli.cycles {
        if cli.hang_at == Some(k) {
            eprintln!("can_closed_loop: hanging for {} s at cycle {k}", cli.hang_s);
            std::thread::sleep(Duration::from_secs_f64(cli.hang_s));
            shift += (cli.hang_s * 1e9) as u64;
        }
        let mut due = t0 + k * period_ns + shift;
        let now = monotonic_ns();
        if now > due + period_ns {
            // Overrun: skip the lost periods instead of running cycles back to back.
            let lost = (now - due) / period_ns;
            shift += lost * period_ns;
            due += lost * period_ns;
            overruns += 1;
        }
        sleep_until(due);
        wake_late.push(monotonic_ns().saturating_sub(due));
        let rpdos_before = rig.stats().rpdos_sent;
        let begin = rig.begin_cycle();
        let sync = rig.last_sync_ns();
        if let Some(prev) = last_sync {
            sync_intervals.push(sync - prev);
        }
        last_sync = Some(sync);
        let read = rig.read(&mut readings);
        read_wait.push(monotonic_ns().saturating_sub(sync));
        let r = readings[0];
        let enabled = rig.is_enabled();
        // As exod's loop does: once running, a cycle without a fresh sample runs the law on the
        // held one (the rig counts the miss; missing_pdo_limit in a row is a fault); only the
        // start waits for a fresh sample.
        let torque = if enabled && (r.fresh || enabled_at.is_some()) {
            if enabled_at.is_none() {
                enabled_at = Some(k);
                first_enabled_at.get_or_insert(k);
                reference = shape.starting_at(r.q);
                pd.reset(&m(&r), &reference.sample(0.0));
                control_k = 0;
            }
            let rs = reference.sample(control_k as f64 * dt);
            control_k += 1;
            let e = (r.q - rs.d[0]).abs();
            if control_k as f64 * dt > 0.5 {
                sq_err += e * e;
                n_err += 1;
                max_err = max_err.max(e);
            }
            pd.step(&m(&r), &rs).0.clamp(-cli.torque_limit, cli.torque_limit)
        } else {
            0.0
        };
        max_abs_torque = max_abs_torque.max(torque.abs());
        let write = rig.write(&[torque]);
        if rig.stats().rpdos_sent - rpdos_before != 1 {
            not_one_rpdo += 1;
        }
        let status = begin.and(read).and(write);
        match (status, latched) {
            (Err(f), None) => {
                let t_mono = rig.fault_detected_at_ns().unwrap_or(sync);
                let rpdo = rig.joint_status(0).map(|s| s.last_rpdo).unwrap_or_default();
                eprintln!("can_closed_loop: cycle {k}: {f}");
                faults.push(json!({
                    "cycle": k,
                    "kind": fault_kind(&f),
                    "fault": format!("{f:?}"),
                    "text": f.to_string(),
                    "detected_wall_ns": mono_to_wall(t_mono),
                    "sync_wall_ns": mono_to_wall(sync),
                    "rpdo_controlword": rpdo.controlword,
                    "rpdo_torque": rpdo.target_torque,
                }));
                latched = Some((f, k));
                enabled_at = None;
            }
            (Err(f), Some((g, _))) if f != g => persisted = false,
            (Ok(()), Some(_)) => persisted = false,
            _ => {}
        }
        if let Some((_, since)) = latched {
            if cli.recover_after > 0 && k >= since + cli.recover_after {
                let reset = rig.reset_fault();
                if let Err(still) = reset {
                    // the cause persists (possibly seen as another fault now): keep waiting
                    latched = Some((still, since));
                }
                if reset.is_ok() {
                    latched = None;
                    recovered += 1;
                    if let Some(f) = faults.last_mut() {
                        f["reset_cycle"] = json!(k);
                        f["reset_wall_ns"] = json!(realtime_ns());
                    }
                    rig.set_enabled(true).ok();
                }
            }
        }
        if k == cli.enable_at && cli.enable_at > 0 {
            if let Err(e) = rig.set_enabled(true) {
                eprintln!("can_closed_loop: set_enabled(true) at cycle {k}: {e}");
            }
        }
        k += 1;
    }
    let shutdown = rig.shutdown();
    let st = *rig.stats();
    let js = rig.joint_status(0);
    let period_us = cli.period * 1e6;
    let jitter: Vec<f64> = sync_intervals.iter().map(|&d| (d as f64 / 1000.0 - period_us).abs()).collect();
    let max_jitter = jitter.iter().cloned().fold(0.0, f64::max);
    report["cycles"] = json!(cli.cycles);
    report["shutdown"] = json!(shutdown);
    report["enabled_at_cycle"] = json!(first_enabled_at);
    report["overruns"] = json!(overruns);
    report["faults"] = json!(faults);
    report["faults_persisted_until_reset"] = json!(persisted);
    report["recoveries"] = json!(recovered);
    report["cycles_without_exactly_one_rpdo"] = json!(not_one_rpdo);
    report["final_q_deg"] = json!(readings[0].q.to_degrees());
    report["rms_error_deg"] = if n_err > 0 { json!((sq_err / n_err as f64).sqrt().to_degrees()) } else { json!(null) };
    report["max_error_deg"] = json!(max_err.to_degrees());
    report["max_abs_torque_nm"] = json!(max_abs_torque);
    report["sync_interval"] = stats(&mut sync_intervals);
    report["sync_jitter_max_us"] = json!(max_jitter);
    report["wake_late"] = stats(&mut wake_late);
    report["read_done_after_sync"] = stats(&mut read_wait);
    report["final_drive_state"] = json!(js.map(|s| format!("{:?}", s.state)));
    report["stats"] = json!({
        "cycles": st.cycles, "syncs_sent": st.syncs_sent, "rpdos_sent": st.rpdos_sent,
        "heartbeats_sent": st.heartbeats_sent, "rx_frames": st.rx_frames,
        "missing_pdos": st.missing_pdos, "late_pdos": st.late_pdos, "duplicate_pdos": st.duplicate_pdos,
        "bad_pdos": st.bad_pdos, "error_frames": st.error_frames, "emcys": st.emcys,
        "error_warnings": st.error_warnings, "error_passives": st.error_passives,
        "max_tx_error_counter": st.max_tx_error_counter, "max_rx_error_counter": st.max_rx_error_counter,
        "foreign_frames": st.foreign_frames,
        "missing_total": js.map(|s| s.missing_total),
        "send_failures": st.send_failures, "fault_events": st.fault_events,
        "complete_cycles": st.complete_cycles,
        "max_pdo_latency_us": st.max_pdo_latency_ns as f64 / 1000.0,
        "mean_pdo_latency_us": if st.complete_cycles > 0 { st.sum_pdo_latency_ns as f64 / st.complete_cycles as f64 / 1000.0 } else { 0.0 },
        "min_sync_interval_us": st.min_sync_interval_ns as f64 / 1000.0,
        "max_sync_interval_us": st.max_sync_interval_ns as f64 / 1000.0,
    });
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(p) = &cli.json {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    eprintln!(
        "can_closed_loop: {} cycles, {} faults, rms error {:.3}°, SYNC jitter max {:.0} µs, {} missing PDOs",
        cli.cycles,
        report["faults"].as_array().map_or(0, |a| a.len()),
        report["rms_error_deg"].as_f64().unwrap_or(f64::NAN),
        max_jitter,
        st.missing_pdos
    );
    Ok(())
}
