//! The CAN path: SYNC→answer turnaround (`can-rtt`, run where vcan exists: natively or in the
//! vcan VM by `bench/vcan.sh`), its summary beside exod's (`can`), and the bus-load table
//! (`bus-load`).
//!
//! `can-rtt --mode active` sends SYNC (0x080, one counter byte) every period and timestamps
//! the first 0x201 frame carrying the same counter (CLOCK_MONOTONIC before `write`, after
//! `read`); `exo-can-echo` is the reference that answers. `--mode passive` only listens and
//! times each SYNC (from anyone, e.g. exod's CAN rig) to the next 0x201 with the kernel's
//! receive timestamps, for exod's turnaround once its CAN rig runs against a drive emulator.

use super::{monotonic_ns, pin_to_cpu, set_fifo, Common};
use anyhow::{Context, Result};
use exo_bench::can::{RawCan, ANSWER_ID, SYNC_ID};
use exo_bench::env::Environment;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{percentiles, ratio, round3, Percentiles};
use exo_drivers::can::config::{frame_bits_worst_case, BusPlan};
use serde_json::json;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// `exo-bench can-rtt`.
#[derive(clap::Args, Debug, Clone)]
pub struct RttArgs {
    /// The CAN interface.
    #[arg(long, default_value = "vcan0")]
    pub interface: String,
    /// Turnarounds to measure (after 100 of warm-up).
    #[arg(long, default_value_t = 5000)]
    pub count: usize,
    /// SYNC period, µs (active mode).
    #[arg(long, default_value_t = 1000)]
    pub period_us: u64,
    /// How long to wait for an answer, ms.
    #[arg(long, default_value_t = 200)]
    pub timeout_ms: i32,
    /// `active` (send SYNC, time the answer) or `passive` (time others' SYNC → 0x201).
    #[arg(long, default_value = "active")]
    pub mode: String,
    /// Passive mode: the ids (hex) whose arrival the answerer reacts to; the turnaround is
    /// timed from the last of them after a SYNC (SYNC itself: `080`). For exod:
    /// `080,181,281,182` (SYNC, the drive's TPDO1 and TPDO2, the encoder's TPDO1).
    #[arg(long, value_delimiter = ',', default_value = "080")]
    pub inputs: Vec<String>,
    /// Run at this SCHED_FIFO priority.
    #[arg(long)]
    pub fifo: Option<i32>,
    /// Pin to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// A label for the result ("reference", "exod").
    #[arg(long, default_value = "reference")]
    pub label: String,
    /// Write the result here (JSON).
    #[arg(long)]
    pub out: PathBuf,
}

/// `exo-bench can`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The reference's `can-rtt` result (default `<out>/vcan/reference.json`).
    #[arg(long)]
    pub reference_result: Option<PathBuf>,
    /// exod's `can-rtt` result (default `<out>/vcan/exod.json`).
    #[arg(long)]
    pub exod_result: Option<PathBuf>,
    /// Why the reference could not be measured, if it could not (from bench/vcan.sh).
    #[arg(long, env = "VCAN_SKIP_REASON")]
    pub skip_reason: Option<String>,
}

/// `exo-bench bus-load`.
#[derive(clap::Args, Debug, Clone)]
pub struct BusLoadArgs {
    /// Control period, s.
    #[arg(long, default_value_t = 0.001)]
    pub period_s: f64,
    /// Bit rate, bit/s.
    #[arg(long, default_value_t = 1e6)]
    pub bitrate: f64,
    /// Rows up to this many joints.
    #[arg(long, default_value_t = 6)]
    pub joints: usize,
}

/// `exo-bench exod-can-config`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExodCanConfigArgs {
    /// The CAN interface.
    #[arg(long, default_value = "vcan0")]
    pub interface: String,
    /// Control period, s (10 ms under QEMU/TCG, where the emulator needs ~3–5 ms per SYNC).
    #[arg(long, default_value_t = 0.001)]
    pub period_s: f64,
    /// Timeouts for a slow (emulated) machine, as tests/vcan's CAN cases use them in the VM.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set, value_parser = clap::builder::BoolishValueParser::new())]
    pub slow: bool,
    /// Write the exod configuration here (also a valid `--can-config` for exo-rig-sim).
    #[arg(long)]
    pub out: PathBuf,
}

/// The `[rig.can]` table: one knee, drive node 1, encoder node 2 (tests/vcan's CAN cases).
fn can_rig_table(a: &ExodCanConfigArgs) -> Result<toml::Table> {
    let (deadline, missing, hb, hb_timeout, consumer, sdo, boot) =
        if a.slow { (0.9, 20, 0.1, 1.0, 1.0, 2.0, 20.0) } else { (0.8, 3, 0.05, 0.3, 0.3, 0.5, 5.0) };
    let text = format!(
        "interface = {:?}\nmaster_node_id = 127\nmaster_heartbeat_period_s = {hb}\nnode_heartbeat_period_s = {hb}\n\
         heartbeat_timeout_s = {hb_timeout}\ndrive_heartbeat_consumer_timeout_s = {consumer}\n\
         sync_deadline_fraction = {deadline}\nmissing_pdo_limit = {missing}\nsdo_timeout_s = {sdo}\nsdo_retries = 2\n\
         boot_timeout_s = {boot}\nfault_reset_timeout_s = {hb_timeout}\nnmt_reset = \"communication\"\n\
         [[joint]]\ndrive_node = 1\nencoder_node = 2\nmotor_increments_per_rev = 4096\ngear_ratio = 30.0\n\
         pulley_ratio = 1.0\nrated_torque_mnm = 250\nencoder_counts_per_rev = 131072\nencoder_zero_offset = 1000\n",
        a.interface
    );
    Ok(toml::from_str(&text)?)
}

/// Write an exod configuration that drives the CAN rig on `interface`.
pub fn exod_can_config(c: &Common, a: &ExodCanConfigArgs) -> Result<()> {
    let edit = exo_bench::exod::ConfigEdit {
        period_s: Some(a.period_s),
        // Under emulation a cycle overruns often; the protective stop after 10 in a row would
        // turn the measurement into one of the fault path.
        overrun_limit: a.slow.then_some(1_000_000),
        prefix: Some(exo_bench::exod::bench_prefix("can")),
        can_rig: Some(can_rig_table(a)?),
        ..Default::default()
    };
    exo_bench::exod::write_config(&c.base_config, &edit, &a.out)?;
    let text = std::fs::read_to_string(&a.out)?;
    exo_daemon::config::Config::parse(&text, &a.out.display().to_string())
        .map_err(|e| anyhow::anyhow!("the generated CAN config does not load: {e}"))?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// Measure turnarounds and write the result.
pub fn rtt(a: &RttArgs) -> Result<()> {
    if let Some(cpu) = a.cpu {
        pin_to_cpu(cpu)?;
    }
    if let Some(p) = a.fifo {
        set_fifo(p)?;
    }
    let env = Environment::capture(None);
    let passive = a.mode == "passive";
    let inputs: Vec<u32> =
        a.inputs.iter().filter_map(|h| u32::from_str_radix(h.trim_start_matches("0x"), 16).ok()).collect();
    let mut ids = vec![SYNC_ID, ANSWER_ID];
    ids.extend(inputs.iter().copied().filter(|i| *i != SYNC_ID && *i != ANSWER_ID));
    let ids: &[u32] = if passive { &ids } else { &[ANSWER_ID] };
    let sock =
        RawCan::open(&a.interface, ids).with_context(|| format!("cannot open a raw CAN socket on {}", a.interface))?;
    let warmup = 100;
    let mut lat = Vec::with_capacity(a.count);
    let mut cycle = Vec::with_capacity(a.count);
    let (mut timeouts, mut mismatched) = (0u64, 0u64);
    let t_start = Instant::now();
    if passive {
        // SYNC → (inputs) → 0x201: `lat` from the last input after the SYNC, `cycle` from SYNC.
        let mut sync_ts: Option<u64> = None;
        let mut input_ts: Option<u64> = None;
        let mut seen = 0usize;
        while lat.len() < a.count {
            if !sock.wait_readable(a.timeout_ms)? {
                timeouts += 1;
                if timeouts > 20 {
                    break;
                }
                continue;
            }
            let f = sock.recv()?;
            let ts = sock.last_rx_timestamp_ns().unwrap_or_else(|_| monotonic_ns());
            if f.id == SYNC_ID {
                sync_ts = Some(ts);
                input_ts = inputs.contains(&SYNC_ID).then_some(ts);
            } else if f.id == ANSWER_ID {
                if let Some(t0) = sync_ts.take() {
                    seen += 1;
                    if seen > warmup {
                        lat.push(ts.saturating_sub(input_ts.unwrap_or(t0)));
                        cycle.push(ts.saturating_sub(t0));
                    }
                } else {
                    mismatched += 1;
                }
                input_ts = None;
            } else if sync_ts.is_some() {
                input_ts = Some(ts);
            }
        }
    } else {
        let period = Duration::from_micros(a.period_us);
        let mut next = Instant::now();
        for i in 0..(warmup + a.count) {
            next += period;
            super::sleep_until(next);
            let counter = (i % 240 + 1) as u8;
            let t0 = monotonic_ns();
            sock.send(SYNC_ID, &[counter])?;
            loop {
                if !sock.wait_readable(a.timeout_ms)? {
                    timeouts += 1;
                    break;
                }
                let f = sock.recv()?;
                if f.id == ANSWER_ID && f.len >= 1 && f.data[0] == counter {
                    let t1 = monotonic_ns();
                    if i >= warmup {
                        lat.push(t1 - t0);
                        cycle.push(t1 - t0);
                    }
                    break;
                }
                mismatched += 1;
            }
        }
    }
    let n = lat.len();
    let p = percentiles(&mut lat);
    let json = json!({
        "label": a.label,
        "mode": a.mode,
        "inputs": if passive { a.inputs.clone() } else { vec!["080 (own SYNC)".to_owned()] },
        "sync_to_answer_ns": percentiles(&mut cycle),
        "interface": a.interface,
        "turnaround_ns": p,
        "samples": n,
        "timeouts": timeouts,
        "mismatched": mismatched,
        "period_us": a.period_us,
        "fifo": a.fifo,
        "cpu": a.cpu,
        "wall_s": t_start.elapsed().as_secs_f64(),
        "env": env,
    });
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(&a.out, serde_json::to_string_pretty(&json)? + "\n")?;
    println!(
        "can-rtt {} ({}): turnaround p50 {} ns p99 {} ns p99.9 {} ns max {} ns, {n} samples, {timeouts} timeouts",
        a.label, a.mode, p.p50, p.p99, p.p999, p.max
    );
    Ok(())
}

fn read_rtt(path: &std::path::Path) -> Option<(Percentiles, serde_json::Value)> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let p: Percentiles = serde_json::from_value(v.get("turnaround_ns")?.clone()).ok()?;
    (v.get("samples")?.as_u64()? > 0).then_some((p, v))
}

/// The plan exod's config validation checks (`exo_drivers::can::config::BusPlan`), with the
/// CAN rig's default heartbeat periods (50 ms).
fn bus_plan(period_s: f64, bitrate: f64) -> BusPlan {
    BusPlan { period_s, bitrate_bps: bitrate, node_heartbeat_period_s: 0.05, master_heartbeat_period_s: 0.05 }
}

/// The markdown bus-load table.
pub fn bus_load_table(a: &BusLoadArgs) -> String {
    let plan = bus_plan(a.period_s, a.bitrate);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Classic CAN at {:.0} kbit/s, {} ms cycle (`exo_drivers::can::config::BusPlan`, what exod's config validation checks against `rig.can.max_bus_load`): per cycle one SYNC for the bus; per joint RPDO1, drive TPDO1, drive TPDO2, encoder TPDO1; heartbeats of 2 nodes per joint and of exod every 50 ms, amortised. Every frame at the worst case for its data length (SYNC {} bits, RPDO1 {}, TPDO1/TPDO2 {} each, encoder TPDO1 {}, heartbeat {}; an 8-byte frame would be {}).\n",
        a.bitrate / 1e3,
        a.period_s * 1e3,
        frame_bits_worst_case(0),
        frame_bits_worst_case(4),
        frame_bits_worst_case(6),
        frame_bits_worst_case(4),
        frame_bits_worst_case(1),
        frame_bits_worst_case(8),
    );
    let _ = writeln!(s, "| joints | bits/cycle | load |");
    let _ = writeln!(s, "|---:|---:|---:|");
    for n in 1..=a.joints {
        let _ = writeln!(s, "| {n} | {:.1} | {:.1} % |", plan.bits_per_cycle(n), 100.0 * plan.load(n));
    }
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "Each joint adds {:.1} % of the bus. Joints per bus: {} at ≤ 100 %, {} at ≤ 70 %, {} at ≤ 50 % (the default `max_bus_load`).",
        100.0 * plan.load_per_joint(),
        plan.max_joints(1.0),
        plan.max_joints(0.7),
        plan.max_joints(0.5)
    );
    s
}

/// Summarise and write `<out>/can.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let env = Environment::capture(None);
    let mut out = HarnessOutput::new("can", &env);
    let ref_path = a.reference_result.clone().unwrap_or_else(|| c.out("vcan/reference.json"));
    let exod_path = a.exod_result.clone().unwrap_or_else(|| c.out("vcan/exod.json"));
    let reference = read_rtt(&ref_path);
    let passive_path = ref_path.with_file_name("reference-passive.json");
    let reference_passive = read_rtt(&passive_path);
    let exod = read_rtt(&exod_path);
    // exod is observed passively (it sends its own SYNC): compare like with like.
    let ratio_v = match (&exod, reference_passive.as_ref().or(reference.as_ref())) {
        (Some((e, _)), Some((r, _))) => ratio(Some(e.p50 as f64), Some(r.p50 as f64)).map(round3),
        _ => None,
    };
    let reason = if exod.is_none() {
        let mut r =
            format!("no exod turnaround in {} (exod's CAN part did not run: see vcan/inside.log)", exod_path.display());
        if reference.is_none() {
            let why = a.skip_reason.clone().unwrap_or_else(|| format!("no {}", ref_path.display()));
            let _ = write!(r, "; the reference was not measured either: {why}");
        }
        r
    } else {
        format!(
            "reference turnaround missing: {}",
            a.skip_reason.clone().unwrap_or_else(|| format!("no {}", ref_path.display()))
        )
    };
    let mut m = Metric::maybe(ratio_v, "ratio", None, &reason);
    if m.value.is_some() {
        m.reason = Some(
            "p50 of exod's reaction (its last input frame → its RPDO1 0x201) over the raw-socket echo's (SYNC → 0x201), both observed passively at the same SYNC period; exod's drives disabled (no auto-start on the CAN rig)"
                .into(),
        );
    }
    out.metrics.insert("vcan_turnaround_ratio".into(), m);
    let table = BusLoadArgs { period_s: 0.001, bitrate: 1e6, joints: 6 };
    let plan = bus_plan(0.001, 1e6);
    let loads: Vec<_> = (1..=6)
        .map(|n| json!({ "joints": n, "bits_per_cycle": plan.bits_per_cycle(n), "load": round3(plan.load(n)) }))
        .collect();
    out.details = json!({
        "reference": reference.as_ref().map(|(_, v)| v.clone()),
        "reference_file": ref_path,
        "reference_passive": reference_passive.as_ref().map(|(_, v)| v.clone()),
        "exod": exod.as_ref().map(|(_, v)| v.clone()),
        "exod_file": exod_path,
        "bus_load_1mbit_1ms": loads,
        "load_per_joint_1mbit_1ms": round3(plan.load_per_joint()),
        "joints_per_bus_1mbit_1ms": {
            "at_100pct": plan.max_joints(1.0),
            "at_70pct": plan.max_joints(0.7),
            "at_50pct": plan.max_joints(0.5),
        },
        "bus_load_table_md": bus_load_table(&table),
    });
    if let Some((p, v)) = &reference {
        println!(
            "can: reference echo turnaround p50 {} ns p99 {} ns max {} ns ({} samples, {})",
            p.p50,
            p.p99,
            p.max,
            v["samples"],
            v["env"]["kernel"].as_str().unwrap_or("?")
        );
    }
    if let Some((p, v)) = &exod {
        println!(
            "can: exod reaction (last TPDO → RPDO1) p50 {} ns p99 {} ns max {} ns; SYNC → RPDO1 p50 {} ns ({} samples)",
            p.p50, p.p99, p.max, v["sync_to_answer_ns"]["p50"], v["samples"]
        );
    }
    if let Some((p, _)) = &reference_passive {
        println!("can: reference echo seen passively p50 {} ns p99 {} ns", p.p50, p.p99);
    }
    out.write(&c.out("can.json"))?;
    out.print();
    Ok(())
}
