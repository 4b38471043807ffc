//! Wake-up latency of exod's control thread against the kernel's floor, cyclictest.
//!
//! Both run at the same time, at the same SCHED_FIFO priority, each pinned to its own CPU,
//! under the same stress-ng load, for the same number of 1 ms cycles. With two CPUs the run
//! has two phases with the CPUs swapped (exod on its configured CPU first), so that a CPU
//! that is noisier than the other (interrupts, the hypervisor) does not bias the ratio; the
//! headline ratio is the geometric mean of the two phases' ratios. cyclictest's 1 µs
//! per-cycle latencies (`-v`) are read at exod's histogram resolution
//! ([`exod_quantised_us`]) and counted the way exod counts a stall ([`skip_equivalent`]).

use super::{find_program, have_rt, stop_child, wait_timeout, Common};
use anyhow::{bail, Context, Result};
use exo_bench::cyclictest::{exod_quantised_us, parse_verbose, skip_equivalent};
use exo_bench::env::Environment;
use exo_bench::exod::{bench_domain, write_config, ConfigEdit, ExodRun, ExodStats};
use exo_bench::interrupts::Ipis;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{geomean, ratio, round3, Percentiles};
use serde::Serialize;
use serde_json::json;
use std::process::{Command, Stdio};
use std::time::Duration;

/// `exo-bench wake`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// 1 ms cycles per phase (cyclictest `-l`; exod's duration is chosen to record as many).
    #[arg(long, env = "WAKE_CYCLES", default_value_t = 15_000)]
    pub cycles: u64,
    /// Run a second phase with the CPUs swapped (default when there are two CPUs or more).
    #[arg(long, env = "WAKE_SWAP", default_value_t = true, action = clap::ArgAction::Set, value_parser = clap::builder::BoolishValueParser::new())]
    pub swap: bool,
    /// stress-ng arguments (a `--timeout` covering the phase is added).
    #[arg(long, env = "WAKE_STRESS", default_value = "--cpu 2 --io 1 --vm 1 --vm-bytes 128M")]
    pub stress: String,
    /// Run without stress-ng.
    #[arg(long, env = "WAKE_NO_STRESS", default_value_t = false, action = clap::ArgAction::Set, value_parser = clap::builder::BoolishValueParser::new())]
    pub no_stress: bool,
    /// SCHED_FIFO priority of both (default: exod's configured `[loop] priority`).
    #[arg(long, env = "WAKE_PRIORITY")]
    pub priority: Option<u8>,
    /// Calibration (A/A): run a second cyclictest where exod would run, to see how far from
    /// 1.0 the same ratio lands between two identical programs on this machine (written to
    /// `<out>/wake-calibration.json`; the exod comparison is not run).
    #[arg(long, env = "WAKE_CALIBRATE", default_value_t = false, action = clap::ArgAction::Set, value_parser = clap::builder::BoolishValueParser::new())]
    pub calibrate: bool,
    /// The cyclictest binary.
    #[arg(long, default_value = "cyclictest")]
    pub cyclictest: String,
    /// The stress-ng binary.
    #[arg(long, default_value = "stress-ng")]
    pub stress_ng: String,
}

#[derive(Serialize)]
struct Phase {
    exod_cpu: usize,
    cyclictest_cpu: usize,
    /// IPIs per CPU over the phase (from the subject's start to cyclictest's end).
    ipis: Ipis,
    exod: ExodStats,
    /// cyclictest's cycles as exod would have had them (no catch-up bursts), exod resolution.
    cyclictest_ns: Percentiles,
    /// All of cyclictest's cycles, catch-up bursts included, exod resolution.
    cyclictest_all_cycles_ns: Percentiles,
    cyclictest_cycles: usize,
    cyclictest_cycles_kept: usize,
    cyclictest_late_cycles_kept: usize,
    ratio: Ratios,
    ratio_all_cycles: Ratios,
}

#[derive(Serialize, Clone, Copy)]
struct Ratios {
    p50: Option<f64>,
    p99: Option<f64>,
    p999: Option<f64>,
    max: Option<f64>,
}

fn ratios(e: &Percentiles, c: &Percentiles) -> Ratios {
    let r = |a: u64, b: u64| ratio(Some(a as f64), Some(b as f64)).map(round3);
    Ratios { p50: r(e.p50, c.p50), p99: r(e.p99, c.p99), p999: r(e.p999, c.p999), max: r(e.max, c.max) }
}

fn stop_ramp_s(base: &std::path::Path) -> f64 {
    std::fs::read_to_string(base)
        .ok()
        .and_then(|t| toml::from_str::<toml::Table>(&t).ok())
        .and_then(|t| t.get("loop")?.get("stop_ramp_s")?.as_float())
        .unwrap_or(0.5)
}

fn configured(base: &std::path::Path, key: &str) -> Option<i64> {
    let t: toml::Table = toml::from_str(&std::fs::read_to_string(base).ok()?).ok()?;
    t.get("loop")?.get(key)?.as_integer()
}

#[allow(clippy::too_many_arguments)]
fn phase(
    c: &Common,
    a: &Args,
    n: usize,
    exod_cpu: usize,
    ct_cpu: usize,
    priority: u8,
    cyclictest: &std::path::Path,
    stress: Option<&std::path::Path>,
) -> Result<Phase> {
    let dir = c.scratch("wake")?;
    let cfg = dir.join(format!("phase{n}.toml"));
    // Lives until this phase's exod is done (the isolated runtime directory goes with it).
    let domain = bench_domain(&format!("wake{n}"));
    let edit = ConfigEdit {
        cpu: Some(exod_cpu),
        // exod's other threads where cyclictest runs, as on a rig (one CPU kept for the loop).
        housekeeping_cpus: Some(vec![ct_cpu]),
        priority: Some(priority),
        ..ConfigEdit::in_domain(&domain)
    };
    write_config(&c.base_config, &edit, &cfg)?;
    // exod records after 200 warm-up cycles and keeps cycling through its stop ramp: choose the
    // duration so that it records about as many cycles as cyclictest runs.
    let seconds = a.cycles as f64 / 1000.0;
    let duration = (seconds + 0.2 - stop_ramp_s(&c.base_config)).max(1.0);
    let exod = ExodRun {
        bin: c.exod.clone(),
        config: cfg,
        duration_s: duration,
        stats: dir.join(format!("phase{n}.exod-stats.json")),
        log: dir.join(format!("phase{n}.exod.log")),
        no_rt: !have_rt(),
    };

    let mut stress_child = match stress {
        Some(bin) => {
            let log = std::fs::File::create(dir.join(format!("phase{n}.stress-ng.log")))?;
            let mut cmd = Command::new(bin);
            cmd.args(a.stress.split_whitespace())
                .arg("--timeout")
                .arg(format!("{}s", seconds.ceil() as u64 + 6))
                .stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log);
            let child = cmd.spawn().with_context(|| format!("cannot start {}", bin.display()))?;
            std::thread::sleep(Duration::from_secs(1));
            Some(child)
        }
        None => None,
    };

    let result = (|| -> Result<Phase> {
        let ipis_start = Ipis::now();
        let subject = if a.calibrate {
            Subject::Cyclictest(spawn_cyclictest(
                a,
                &dir,
                &format!("phase{n}.subject"),
                cyclictest,
                priority,
                exod_cpu,
            )?)
        } else {
            Subject::Exod(exod.spawn()?)
        };
        let (mut ct, ct_out) =
            spawn_cyclictest(a, &dir, &format!("phase{n}.cyclictest"), cyclictest, priority, ct_cpu)?;
        let timeout = Duration::from_secs_f64(seconds * 3.0 + 30.0);
        let ct_status = wait_timeout(&mut ct, timeout)?;
        let ipis = Ipis::now().since(&ipis_start);
        let stats = match subject {
            Subject::Exod(child) => exod.finish(child)?,
            Subject::Cyclictest((mut child, out)) => {
                wait_timeout(&mut child, timeout)?;
                let all = read_cyclictest(&out)?;
                ExodStats {
                    wake_latency_ns: exod_quantised_us(&skip_equivalent(&all, 1000)),
                    cycles: all.len() as u64,
                    ..Default::default()
                }
            }
        };
        if !ct_status.success() {
            let err = std::fs::read_to_string(dir.join(format!("phase{n}.cyclictest.err"))).unwrap_or_default();
            bail!("cyclictest exited with {ct_status}: {}", err.trim());
        }
        let all = read_cyclictest(&ct_out)?;
        let kept = skip_equivalent(&all, 1000);
        let q_kept = exod_quantised_us(&kept);
        let q_all = exod_quantised_us(&all);
        Ok(Phase {
            exod_cpu,
            cyclictest_cpu: ct_cpu,
            ipis,
            ratio: ratios(&stats.wake_latency_ns, &q_kept),
            ratio_all_cycles: ratios(&stats.wake_latency_ns, &q_all),
            exod: stats,
            cyclictest_ns: q_kept,
            cyclictest_all_cycles_ns: q_all,
            cyclictest_cycles: all.len(),
            cyclictest_cycles_kept: kept.len(),
            cyclictest_late_cycles_kept: kept.iter().filter(|&&l| l >= 1000).count(),
        })
    })();
    if let Some(s) = stress_child.as_mut() {
        stop_child(s, Duration::from_secs(10));
    }
    result
}

/// What runs on "exod's" CPU: exod, or (calibration) a second cyclictest and its output file.
enum Subject {
    Exod(std::process::Child),
    Cyclictest((std::process::Child, std::path::PathBuf)),
}

/// Start `cyclictest -m -q -v -t 1 -d 0 -p PRIO -i 1000 -l N -a CPU`, stdout to `<dir>/<name>.txt`.
fn spawn_cyclictest(
    a: &Args,
    dir: &std::path::Path,
    name: &str,
    bin: &std::path::Path,
    priority: u8,
    cpu: usize,
) -> Result<(std::process::Child, std::path::PathBuf)> {
    let out = dir.join(format!("{name}.txt"));
    let child = Command::new(bin)
        .args(["-m", "-q", "-v", "-t", "1", "-d", "0"])
        .arg("-p")
        .arg(priority.to_string())
        .args(["-i", "1000"])
        .arg("-l")
        .arg(a.cycles.to_string())
        .arg("-a")
        .arg(cpu.to_string())
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out)?)
        .stderr(std::fs::File::create(dir.join(format!("{name}.err")))?)
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    Ok((child, out))
}

/// cyclictest's per-cycle latencies, µs.
fn read_cyclictest(path: &std::path::Path) -> Result<Vec<u64>> {
    let all = parse_verbose(&std::fs::read_to_string(path)?);
    if all.is_empty() {
        bail!("cyclictest printed no per-cycle latencies (see {})", path.display());
    }
    Ok(all)
}

/// Run the comparison and write `<out>/wake.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal_p999 = Some("<= 1.10");
    let goal_max = Some("<= 1.25");
    let cyclictest = find_program(&a.cyclictest);
    let stress = if a.no_stress { None } else { find_program(&a.stress_ng) };
    let stress_line = stress.as_ref().map(|_| format!("stress-ng {}", a.stress));
    let mut env = Environment::capture(stress_line.clone());
    let mut out = HarnessOutput::new(if a.calibrate { "wake-calibration" } else { "wake" }, &env);
    let missing = |out: &mut HarnessOutput, reason: &str| {
        out.metrics.insert("wake_latency_ratio_p999".into(), Metric::missing("ratio", goal_p999, reason));
        out.metrics.insert("wake_latency_ratio_max".into(), Metric::missing("ratio", goal_max, reason));
    };
    let Some(cyclictest) = cyclictest else {
        missing(&mut out, "cyclictest not found (apt-get install rt-tests)");
        out.write(&c.out("wake.json"))?;
        out.print();
        return Ok(());
    };
    if !have_rt() {
        missing(&mut out, "not root: cyclictest -p and exod's SCHED_FIFO need RT privileges");
        out.write(&c.out("wake.json"))?;
        out.print();
        return Ok(());
    }
    let cpus = env.cpus;
    let exod_cpu = (configured(&c.base_config, "cpu").unwrap_or(1) as usize).min(cpus - 1);
    let other = if cpus >= 2 {
        if exod_cpu == 0 {
            1
        } else {
            0
        }
    } else {
        0
    };
    let priority = a.priority.unwrap_or(configured(&c.base_config, "priority").unwrap_or(80) as u8);
    let mut placements = vec![(exod_cpu, other)];
    if a.swap && cpus >= 2 {
        placements.push((other, exod_cpu));
    }
    let mut phases = Vec::new();
    let mut errors = Vec::new();
    for (n, &(e, ct)) in placements.iter().enumerate() {
        println!(
            "wake: phase {} of {}: {} on CPU {e}, cyclictest on CPU {ct}, {} cycles, priority {priority}{}",
            n + 1,
            placements.len(),
            if a.calibrate { "a second cyclictest" } else { "exod" },
            a.cycles,
            stress_line.as_deref().map(|s| format!(", under {s}")).unwrap_or_default()
        );
        match phase(c, a, n + 1, e, ct, priority, &cyclictest, stress.as_deref()) {
            Ok(p) => {
                println!(
                    "wake:   {} p50/p99/p99.9/max {}/{}/{}/{} µs | cyclictest {}/{}/{}/{} µs (all cycles p99.9 {}) | ratio p99.9 {} max {} | IPIs per CPU {}",
                    if a.calibrate { "cyclictest B" } else { "exod" },
                    us(p.exod.wake_latency_ns.p50),
                    us(p.exod.wake_latency_ns.p99),
                    us(p.exod.wake_latency_ns.p999),
                    us(p.exod.wake_latency_ns.max),
                    us(p.cyclictest_ns.p50),
                    us(p.cyclictest_ns.p99),
                    us(p.cyclictest_ns.p999),
                    us(p.cyclictest_ns.max),
                    us(p.cyclictest_all_cycles_ns.p999),
                    p.ratio.p999.map_or("-".into(), |r| format!("{r:.3}")),
                    p.ratio.max.map_or("-".into(), |r| format!("{r:.3}")),
                    p.ipis.one_line(),
                );
                phases.push(p);
            }
            Err(e) => {
                println!("wake:   phase failed: {e:#}");
                errors.push(format!("phase {}: {e:#}", n + 1));
            }
        }
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let combine = |f: fn(&Ratios) -> Option<f64>| -> Option<f64> {
        let v: Option<Vec<f64>> = phases.iter().map(|p| f(&p.ratio)).collect();
        v.and_then(|v| geomean(&v)).map(round3)
    };
    let why = if errors.is_empty() { "no phase completed".to_owned() } else { errors.join("; ") };
    let note = (phases.len() > 1).then(|| "geometric mean of the two CPU placements".to_owned());
    let mut m999 = Metric::maybe(combine(|r| r.p999), "ratio", goal_p999, &why);
    let mut mmax = Metric::maybe(combine(|r| r.max), "ratio", goal_max, &why);
    if m999.value.is_some() {
        m999.reason = note.clone();
        mmax.reason = note;
    }
    let mut m99 = Metric::maybe(combine(|r| r.p99), "ratio", None, &why);
    if m99.value.is_some() {
        m99.reason = Some("no goal; shown because p99 is where exod and cyclictest differ most on these VMs".into());
    }
    if a.calibrate {
        // The same ratios between two identical cyclictests: how far from 1.0 noise alone
        // takes them on this machine.
        for (k, mut m) in [("p99", m99), ("p999", m999), ("max", mmax)] {
            m.goal = None;
            m.reason = Some("A/A: cyclictest ÷ cyclictest, the ratio's noise floor here".into());
            out.metrics.insert(format!("wake_calibration_ratio_{k}"), m);
        }
    } else {
        out.metrics.insert("wake_latency_ratio_p99".into(), m99);
        out.metrics.insert("wake_latency_ratio_p999".into(), m999);
        out.metrics.insert("wake_latency_ratio_max".into(), mmax);
    }
    out.details = json!({
        "cycles_per_phase": a.cycles,
        "priority": priority,
        "calibration_a_a": a.calibrate,
        "stress_ng": stress_line,
        "resolution": "cyclictest's per-cycle latencies (1 µs) replayed at their centres into exod's log-linear histogram (≤ 12.5 % buckets, upper bound reported); max exact (µs / ns)",
        "counting": "cyclictest keeps its deadline grid, so one stall of k periods gives k late cycles; exod skips to the next period boundary (one late cycle). The ratio uses cyclictest's cycles as exod would have had them (cyclictest_ns); ratio_all_cycles uses all of them",
        "combined_ratio": {
            "p50": combine(|r| r.p50), "p99": combine(|r| r.p99), "p999": combine(|r| r.p999), "max": combine(|r| r.max)
        },
        "phases": phases,
        "errors": errors,
    });
    let file = if a.calibrate { "wake-calibration.json" } else { "wake.json" };
    out.write(&c.out(file))?;
    out.print();
    Ok(())
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}
