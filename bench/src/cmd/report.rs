//! Merge every harness's `<out>/<name>.json` into `<out>/results.json` and print the summary
//! table. A harness that did not run gives `null` figures with the reason.

use super::Common;
use anyhow::Result;
use exo_bench::env::Environment;
use exo_bench::metric::{format_value, HarnessOutput, Metric};
use exo_bench::summary::{self, KEYS};
use serde_json::{json, Map, Value};

/// `exo-bench report`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The command line to record as having produced the results.
    #[arg(long, env = "BENCH_COMMAND", default_value = "bench/run.sh")]
    pub command: String,
    /// Also publish this run: copy `results.json` to `bench/results.json` and regenerate the
    /// generated part of `bench/RESULTS.md` from it.
    #[arg(long, env = "BENCH_PUBLISH", default_value_t = false, action = clap::ArgAction::Set, value_parser = clap::builder::BoolishValueParser::new())]
    pub publish: bool,
}

const HARNESSES: &[&str] = &[
    "wake",
    "wake-calibration",
    "step",
    "ipc",
    "churn",
    "foxglove",
    "can",
    "scale",
    "simulate",
    "logger",
    "logger-fsync",
];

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
        let mut m = outputs.get(h).and_then(|o| o.metrics.get(key).cloned()).unwrap_or_else(|| {
            Metric::missing(
                unit,
                goal,
                &format!("the `{h}` harness did not run or wrote no figure (see bench/out/{h}.log)"),
            )
        });
        // One list of goals, whatever a harness wrote.
        m.goal = goal.map(str::to_owned);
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
    let results = Value::Object(results);
    let json = serde_json::to_string_pretty(&results)? + "\n";
    std::fs::write(&path, &json)?;
    std::fs::write(c.out("summary.md"), summary::generated(&results))?;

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
    println!("\nwritten: {} and {}", path.display(), c.out("summary.md").display());
    if a.publish {
        let bench = crate::workspace_root().join("bench");
        let md_path = bench.join("RESULTS.md");
        let md = std::fs::read_to_string(&md_path)?;
        let Some(md) = summary::replace_generated(&md, &results) else {
            anyhow::bail!("{} has no generated part ({} … {})", md_path.display(), summary::BEGIN, summary::END);
        };
        std::fs::write(bench.join("results.json"), &json)?;
        std::fs::write(&md_path, md)?;
        println!("published: {} and the generated part of {}", bench.join("results.json").display(), md_path.display());
    }
    Ok(())
}

fn short_unit(u: &str) -> &str {
    match u {
        "ratio" => "",
        other => other,
    }
}
