//! Loop compute time against the number of joints: `exod run` with 1, 2, 4 and 6 identical
//! joints (copies of the shipped joint), `compute_ns` from `--stats-json`, each as a ratio to
//! the 1-joint figure of the same harness run. No stress-ng (the loop's own cost is measured).

use super::{have_rt, Common};
use anyhow::Result;
use exo_bench::env::Environment;
use exo_bench::exod::{bench_domain, write_config, ConfigEdit, ExodRun};
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{ratio, round3};
use serde_json::json;

/// `exo-bench scale`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Joint counts to run.
    #[arg(long, env = "SCALE_JOINTS", value_delimiter = ',', default_value = "1,2,4,6")]
    pub joints: Vec<usize>,
    /// Seconds per run.
    #[arg(long, env = "SCALE_SECONDS", default_value_t = 5.0)]
    pub seconds: f64,
}

/// Run and write `<out>/scale.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("scale", &env);
    let dir = c.scratch("scale")?;
    let mut rows = Vec::new();
    let mut base: Option<(f64, f64)> = None;
    let mut errors = Vec::new();
    for &n in &a.joints {
        let cfg = dir.join(format!("joints-{n}.toml"));
        let domain = bench_domain(&format!("scale{n}"));
        let edit = ConfigEdit { joints: Some(n), ..ConfigEdit::in_domain(&domain) };
        let run = ExodRun {
            bin: c.exod.clone(),
            config: cfg.clone(),
            duration_s: a.seconds,
            stats: dir.join(format!("joints-{n}.stats.json")),
            log: dir.join(format!("joints-{n}.exod.log")),
            no_rt: !have_rt(),
        };
        match write_config(&c.base_config, &edit, &cfg).and_then(|_| run.run()) {
            Ok(s) => {
                let (p50, p999) = (s.compute_ns.p50 as f64, s.compute_ns.p999 as f64);
                if n == 1 {
                    base = Some((p50, p999));
                }
                let r50 = ratio(Some(p50), base.map(|b| b.0)).map(round3);
                let r999 = ratio(Some(p999), base.map(|b| b.1)).map(round3);
                println!(
                    "scale: {n} joint(s): compute p50 {} ns p99.9 {} ns max {} ns | ratio to 1 joint: p50 {} p99.9 {} | overruns {}",
                    s.compute_ns.p50,
                    s.compute_ns.p999,
                    s.compute_ns.max,
                    r50.map_or("-".into(), |r| format!("{r:.3}")),
                    r999.map_or("-".into(), |r| format!("{r:.3}")),
                    s.overruns
                );
                rows.push(json!({
                    "joints": n,
                    "compute_ns": s.compute_ns,
                    "wake_latency_ns": s.wake_latency_ns,
                    "overruns": s.overruns,
                    "allocations_in_loop": s.allocations_in_loop,
                    "minor_faults_in_loop": s.minor_faults_in_loop,
                    "ratio_p50_to_1_joint": r50,
                    "ratio_p999_to_1_joint": r999,
                    "p50_per_joint_ns": p50 / n as f64,
                }));
            }
            Err(e) => {
                println!("scale: {n} joint(s): failed: {e:#}");
                errors.push(format!("{n} joints: {e:#}"));
            }
        }
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let r6 = rows.iter().find(|r| r["joints"] == 6).and_then(|r| r["ratio_p50_to_1_joint"].as_f64());
    let why = if errors.is_empty() { "the 1- or 6-joint run is missing".to_owned() } else { errors.join("; ") };
    out.metrics.insert("scale_ratio_6_joints_p50".into(), Metric::maybe(r6, "ratio", None, &why));
    out.details = json!({ "seconds_per_run": a.seconds, "rows": rows, "errors": errors, "rt": have_rt() });
    out.write(&c.out("scale.json"))?;
    out.print();
    Ok(())
}
