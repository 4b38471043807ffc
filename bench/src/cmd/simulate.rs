//! `exod simulate` speed: simulated seconds per wall second of
//! `exod simulate --scenario all --controller all --out DIR`: every run it writes (one CSV each)
//! × the configured run length / wall time (median of `repeats` invocations, process start,
//! the sliding-band study and all the CSV/SVG/report output included).

use super::Common;
use anyhow::{bail, Context, Result};
use exo_bench::env::Environment;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{median, round3};
use serde_json::json;
use std::process::{Command, Stdio};
use std::time::Instant;

/// `exo-bench simulate`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Invocations (the median wall time is used).
    #[arg(long, env = "SIM_REPEATS", default_value_t = 3)]
    pub repeats: usize,
}

/// CPU time (user + sys) of this process's waited-for children so far, s.
fn children_cpu_s() -> f64 {
    use nix::sys::resource::{getrusage, UsageWho};
    getrusage(UsageWho::RUSAGE_CHILDREN).map_or(0.0, |u| {
        let s = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
        s(u.user_time()) + s(u.system_time())
    })
}

/// Run and write `<out>/simulate.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("simulate", &env);
    let dir = c.scratch("simulate")?;
    let mut walls = Vec::new();
    let mut cpus = Vec::new();
    let mut csvs = Vec::new();
    let mut errors = Vec::new();
    for i in 0..a.repeats.max(1) {
        let sim_out = dir.join(format!("run{}", i + 1));
        let _ = std::fs::remove_dir_all(&sim_out);
        let res = (|| -> Result<(f64, f64, usize)> {
            let cpu0 = children_cpu_s();
            let t = Instant::now();
            let status = Command::new(&c.exod)
                .args(["simulate", "--scenario", "all", "--controller", "all", "--out"])
                .arg(&sim_out)
                .stdin(Stdio::null())
                .stdout(std::fs::File::create(dir.join(format!("run{}.log", i + 1)))?)
                .stderr(Stdio::inherit())
                .status()
                .with_context(|| format!("cannot start {}", c.exod.display()))?;
            let wall = t.elapsed().as_secs_f64();
            let cpu = children_cpu_s() - cpu0;
            if !status.success() {
                bail!("exod simulate exited with {status}");
            }
            let n = std::fs::read_dir(&sim_out)?
                .filter_map(|e| e.ok())
                .filter(|e| e.path().extension().is_some_and(|x| x == "csv"))
                .count();
            Ok((wall, cpu, n))
        })();
        match res {
            Ok((w, cpu, n)) => {
                println!("simulate: run {}: {w:.3} s wall, {cpu:.3} s CPU (user + sys), {n} runs written", i + 1);
                walls.push(w);
                cpus.push(cpu);
                csvs.push(n);
            }
            Err(e) => {
                println!("simulate: run {}: failed: {e:#}", i + 1);
                errors.push(format!("{e:#}"));
            }
        }
        // Keep only the last invocation's outputs.
        if i + 1 < a.repeats {
            let _ = std::fs::remove_dir_all(&sim_out);
        }
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let wall = median(&walls);
    let run_seconds = exo_daemon::config::Config::default_config().experiments.duration_s;
    let all_runs = csvs.last().copied().unwrap_or(0) as f64;
    let speedup = wall.map(|w| round3(all_runs * run_seconds / w));
    let why = if errors.is_empty() { "exod simulate did not run".to_owned() } else { errors.join("; ") };
    out.metrics.insert(
        "simulate_speedup".into(),
        Metric::maybe(speedup, "x", exo_bench::summary::goal("simulate_speedup"), &why),
    );
    out.details = json!({
        "command": format!("{} simulate --scenario all --controller all --out DIR", c.exod.display()),
        "wall_s": walls,
        "median_wall_s": wall,
        "cpu_s": cpus,
        "median_cpu_s": median(&cpus),
        "cpu_note": "user + sys of exod over all its threads: what the run costs whatever else loads the machine (the wall time on a shared 2-core VM is mostly the others' load)",
        "formula": "runs written x experiments.duration_s / median wall time",
        "runs_written": all_runs,
        "run_seconds": run_seconds,
        "threads": env.cpus,
        "errors": errors,
    });
    out.write(&c.out("simulate.json"))?;
    out.print();
    Ok(())
}
