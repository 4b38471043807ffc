//! The control step: divan's isolated medians (run by `bench/run.sh` as `cargo bench -p
//! exo-bench --bench control_step`, output saved to a file) beside the in-loop compute time of
//! `exod run --stats-json`.
//!
//! Two in-loop comparisons: the issue's, in-loop compute p99.9 against the isolated SOSMCC
//! step median (goal ≤ 2), and the like-for-like one, in-loop compute against the isolated
//! whole `ControlLoop::cycle` (the simulated plant's RK4 is part of exod's compute time on the
//! simulated rig, and it costs more than the law).

use super::Common;
use anyhow::Result;
use exo_bench::divan_output::{self, DivanRow};
use exo_bench::env::Environment;
use exo_bench::exod::read_stats;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{ratio, round3};
use serde_json::json;
use std::path::PathBuf;

/// `exo-bench step`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// divan's output (default `<out>/divan.txt`).
    #[arg(long)]
    pub divan: Option<PathBuf>,
    /// `--stats-json` of a quiet 1-joint exod run (default `<out>/scale/joints-1.stats.json`).
    #[arg(long)]
    pub loop_stats: Option<PathBuf>,
    /// `--stats-json` of exod under load (default `<out>/wake/phase1.exod-stats.json`).
    #[arg(long)]
    pub loaded_stats: Option<PathBuf>,
}

/// Parse, compare and write `<out>/step.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let env = Environment::capture(None);
    let mut out = HarnessOutput::new("step", &env);
    let divan_path = a.divan.clone().unwrap_or_else(|| c.out("divan.txt"));
    let rows = std::fs::read_to_string(&divan_path).map(|t| divan_output::parse(&t)).unwrap_or_default();
    let median = |k: &str| rows.get(k).map(|r: &DivanRow| r.median_ns);
    let sosmcc = median("step/sosmcc");
    let why = format!(
        "no step/sosmcc row in {} (did `cargo bench -p exo-bench --bench control_step` run?)",
        divan_path.display()
    );
    out.metrics.insert("control_step_median_ns".into(), Metric::maybe(sosmcc, "ns", Some("<= 1000"), &why));

    let quiet_path = a.loop_stats.clone().unwrap_or_else(|| c.out("scale/joints-1.stats.json"));
    let loaded_path = a.loaded_stats.clone().unwrap_or_else(|| c.out("wake/phase1.exod-stats.json"));
    let quiet = read_stats(&quiet_path).ok();
    let loaded = read_stats(&loaded_path).ok();
    let cycle1 = median("cycle/sim_rig/1");
    let p999 = quiet.as_ref().map(|s| s.compute_ns.p999 as f64);
    let r_step = ratio(p999, sosmcc).map(round3);
    let mut m = Metric::maybe(
        r_step,
        "ratio",
        Some("<= 2"),
        &format!("needs both the divan median and {}", quiet_path.display()),
    );
    if m.value.is_some() {
        m.reason = Some("in-loop compute includes the simulated plant (RK4) and the loop's bookkeeping; see details.in_loop_over_isolated_cycle for like-for-like".into());
    }
    out.metrics.insert("inloop_compute_p999_over_step_median".into(), m);

    let per = |k: &str| median(k).map(round3);
    let in_loop = |s: &Option<exo_bench::exod::ExodStats>| {
        s.as_ref().map(|s| {
            json!({
                "compute_ns": s.compute_ns,
                "cycles": s.cycles,
                "overruns": s.overruns,
                "no_rt": s.no_rt,
            })
        })
    };
    out.details = json!({
        "divan_output": divan_path,
        "isolated_median_ns": {
            "sosmcc_step": per("step/sosmcc"),
            "pd_step": per("step/pd"),
            "smc_step": per("step/smc"),
            "libm_pow": per("reference/libm_pow"),
            "cycle_sim_rig_1": per("cycle/sim_rig/1"),
            "cycle_sim_rig_2": per("cycle/sim_rig/2"),
            "cycle_sim_rig_4": per("cycle/sim_rig/4"),
            "cycle_sim_rig_6": per("cycle/sim_rig/6"),
        },
        "ratios": {
            "sosmcc_over_pd": ratio(sosmcc, median("step/pd")).map(round3),
            "sosmcc_over_smc": ratio(sosmcc, median("step/smc")).map(round3),
            "sosmcc_in_libm_pow_calls": ratio(sosmcc, median("reference/libm_pow")).map(round3),
            "in_loop_p999_over_step_median": r_step,
            "in_loop_over_isolated_cycle": {
                "p50": ratio(quiet.as_ref().map(|s| s.compute_ns.p50 as f64), cycle1).map(round3),
                "p999": ratio(p999, cycle1).map(round3),
            },
            "loaded_in_loop_p999_over_step_median": ratio(loaded.as_ref().map(|s| s.compute_ns.p999 as f64), sosmcc).map(round3),
        },
        "in_loop_quiet": in_loop(&quiet),
        "in_loop_quiet_file": quiet_path,
        "in_loop_under_stress": in_loop(&loaded),
        "in_loop_under_stress_file": loaded_path,
        "rows": rows,
    });
    out.write(&c.out("step.json"))?;
    out.print();
    for (k, r) in &rows {
        println!(
            "step:   {k:<20} median {:>10.1} ns  (fastest {:.1} ns, {} samples)",
            r.median_ns, r.fastest_ns, r.samples
        );
    }
    Ok(())
}
