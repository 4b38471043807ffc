//! Merge every harness's `<out>/<name>.json` into `<out>/results.json` and print the summary
//! table. A harness that did not run gives `null` figures with the reason.

use super::Common;
use anyhow::Result;
use exo_bench::env::Environment;
use exo_bench::metric::{format_value, HarnessOutput, Metric};
use serde_json::{json, Map, Value};

/// `exo-bench report`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The command line to record as having produced the results.
    #[arg(long, env = "BENCH_COMMAND", default_value = "bench/run.sh")]
    pub command: String,
}

/// (key, harness file, unit, goal): the figures `results.json` always has.
const KEYS: &[(&str, &str, &str, Option<&str>)] = &[
    ("wake_latency_ratio_p999", "wake", "ratio", Some("<= 1.10")),
    ("wake_latency_ratio_max", "wake", "ratio", Some("<= 1.25")),
    ("wake_latency_ratio_p99", "wake", "ratio", None),
    ("wake_calibration_ratio_p999", "wake-calibration", "ratio", None),
    ("wake_calibration_ratio_max", "wake-calibration", "ratio", None),
    ("control_step_median_ns", "step", "ns", Some("<= 1000")),
    ("inloop_compute_p999_over_step_median", "step", "ratio", Some("<= 2")),
    ("ipc_ratio_vs_uds", "ipc", "ratio", Some("<= 0.2")),
    ("subscriber_churn_ratio_p999", "churn", "ratio", Some("<= 1.05")),
    ("vcan_turnaround_ratio", "can", "ratio", None),
    ("scale_ratio_6_joints_p50", "scale", "ratio", None),
    ("simulate_speedup", "simulate", "x", None),
    ("logger_max_rate_hz", "logger", "Hz", Some(">= 20000")),
    ("logger_fsync_cpu_ratio", "logger-fsync", "ratio", None),
    ("logger_fsync_max_ms", "logger-fsync", "ms", None),
    ("logger_power_loss_window_ms", "logger-fsync", "ms", None),
];

const HARNESSES: &[&str] =
    &["wake", "wake-calibration", "step", "ipc", "churn", "can", "scale", "simulate", "logger", "logger-fsync"];

/// Merge, write and print.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let env = Environment::capture(None);
    let mut harness_files = Map::new();
    let mut outputs = std::collections::BTreeMap::new();
    for h in HARNESSES {
        let path = c.out(&format!("{h}.json"));
        match std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str::<HarnessOutput>(&t).ok()) {
            Some(o) => {
                harness_files.insert(
                    (*h).into(),
                    json!({ "command": o.command, "env": o.env, "metrics": o.metrics, "details": o.details }),
                );
                outputs.insert(*h, o);
            }
            None => {
                harness_files.insert((*h).into(), json!({ "missing": path }));
            }
        }
    }
    let mut results = Map::new();
    results.insert("generated_utc".into(), json!(env.timestamp_utc));
    results.insert("command".into(), json!(a.command));
    results.insert("machine".into(), serde_json::to_value(&env)?);
    let mut metrics = Map::new();
    let mut rows = Vec::new();
    for &(key, h, unit, goal) in KEYS {
        let m = outputs.get(h).and_then(|o| o.metrics.get(key).cloned()).unwrap_or_else(|| {
            Metric::missing(
                unit,
                goal,
                &format!("the `{h}` harness did not run or wrote no figure (see bench/out/{h}.log)"),
            )
        });
        results.insert(key.into(), m.value.map_or(Value::Null, |v| json!(v)));
        if m.value.is_none() {
            results.insert(format!("{key}_reason"), json!(m.reason));
        }
        rows.push((key, m.clone()));
        metrics.insert(key.into(), serde_json::to_value(&m)?);
    }
    results.insert("metrics".into(), Value::Object(metrics));
    results.insert("harnesses".into(), Value::Object(harness_files));
    let path = c.out("results.json");
    std::fs::write(&path, serde_json::to_string_pretty(&Value::Object(results))? + "\n")?;

    println!();
    println!("exo bench summary ({}; {})", env.timestamp_utc, env.one_line());
    println!("{:<38} {:>12} {:>10}  note", "figure", "measured", "goal");
    println!("{}", "-".repeat(100));
    for (key, m) in rows {
        let measured = m.value.map_or("null".to_owned(), |v| format!("{} {}", format_value(v), short_unit(&m.unit)));
        let verdict = match m.meets_goal() {
            Some(true) => "meets goal".to_owned(),
            Some(false) => "misses goal".to_owned(),
            None => String::new(),
        };
        let note = match (&m.reason, m.value) {
            (Some(r), None) => r.clone(),
            (Some(r), Some(_)) if verdict.is_empty() => r.clone(),
            (Some(r), Some(_)) => format!("{verdict}; {r}"),
            (None, _) => verdict,
        };
        println!("{key:<38} {measured:>12} {:>10}  {note}", m.goal.as_deref().unwrap_or("-"));
    }
    println!("\nwritten: {}", path.display());
    Ok(())
}

fn short_unit(u: &str) -> &str {
    match u {
        "ratio" => "",
        other => other,
    }
}
