//! The paper's experiments reproduced on the simulated knee, and exod's offline commands.

use exo_control::ControllerKind;
use exo_daemon::config::Config;
use exo_daemon::simulate::{run, RunSpec, Scenario};
use std::process::Command;

fn rms(cfg: &Config, scenario: Scenario, kind: ControllerKind, mismatch: f64) -> f64 {
    run(cfg, &cfg.joints[0], &RunSpec { scenario, kind, duration: 20.0, mismatch }).summary.rms_error_deg
}

/// With the configured (searched) gains, SOSMCC tracks better than both baselines in every
/// scenario, the paper's central claim, and stays within 2× of itself when the plant's J, K, B
/// are 30 % off.
#[test]
fn sosmcc_beats_both_baselines_in_every_scenario() {
    let cfg = Config::default_config();
    for s in Scenario::ALL {
        let sos = rms(&cfg, s, ControllerKind::Sosmcc, 0.0);
        let pd = rms(&cfg, s, ControllerKind::Pd, 0.0);
        let smc = rms(&cfg, s, ControllerKind::Smc, 0.0);
        assert!(sos < pd && sos < smc, "{s:?}: sosmcc {sos} pd {pd} smc {smc}");
        let off = rms(&cfg, s, ControllerKind::Sosmcc, 0.3);
        assert!(off < 2.0 * sos, "{s:?}: mismatch 0.3 gives {off} vs nominal {sos}");
    }
}

/// The paper's verbatim gains (b1 = 1, unscaled λ, k1 = 15) do not track the SI plant: the
/// knee runs away until the daemon's safety monitor stops it.
#[test]
fn paper_verbatim_gains_do_not_track_the_si_plant() {
    let cfg = Config::default_config();
    let (_, kind, joint) = exo_daemon::simulate::paper_variants(&cfg.joints[0]).remove(0);
    let r = run(&cfg, &joint, &RunSpec { scenario: Scenario::NoLoad, kind, duration: 10.0, mismatch: 0.0 });
    assert!(r.summary.fault.is_some() && r.summary.max_abs_error_deg > 1.0, "{:?}", r.summary);
}

/// Conventional SMC chatters: its control total variation is many times SOSMCC's.
#[test]
fn smc_chatters_sosmcc_does_not() {
    let cfg = Config::default_config();
    let tv = |k| {
        run(&cfg, &cfg.joints[0], &RunSpec { scenario: Scenario::NoLoad, kind: k, duration: 10.0, mismatch: 0.0 })
            .summary
            .control_tv_nm_per_s
    };
    let (smc, sos) = (tv(ControllerKind::Smc), tv(ControllerKind::Sosmcc));
    assert!(sos < 0.3 * smc, "sosmcc {sos} smc {smc}");
}

fn exod() -> Command {
    Command::new(env!("CARGO_BIN_EXE_exod"))
}

/// `exod check-gains --paper` exits 3 and names eq. 25; the shipped gains pass (exit 0).
#[test]
fn check_gains_reports_eq25() {
    let out = exod().args(["check-gains", "--paper"]).output().expect("exod runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{text}");
    assert!(text.lines().any(|l| l.contains("FAILS") && l.contains("eq. 25")), "{text}");
    let ok = exod().args(["check-gains"]).output().expect("exod runs");
    assert_eq!(ok.status.code(), Some(0), "{}", String::from_utf8_lossy(&ok.stdout));
}

/// `exod simulate` writes summary.json with one run per scenario × controller, a CSV and an
/// SVG per run, and report.md with the claims table.
#[test]
fn simulate_writes_its_outputs() {
    let dir = std::env::temp_dir().join(format!("exo-sim-{}", std::process::id()));
    let out = exod().args(["simulate", "--duration", "3", "--out"]).arg(&dir).output().expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let runs = summary["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 12);
    for r in runs {
        for key in [
            "rms_error_deg",
            "max_abs_error_deg",
            "max_abs_error_after_2s_deg",
            "convergence_time_s",
            "control_tv_nm_per_s",
            "rms_torque_nm",
        ] {
            assert!(r[key].as_f64().is_some_and(f64::is_finite), "{key} in {r}");
        }
        let stem = format!("{}_{}", r["scenario"].as_str().unwrap(), r["controller"].as_str().unwrap());
        let csv = std::fs::read_to_string(dir.join(format!("{stem}.csv"))).unwrap();
        assert_eq!(csv.lines().count(), 3001, "{stem}: header + 3000 samples");
        assert!(std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap().starts_with("<svg"));
    }
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(report.contains("about 0.6 s") && report.contains("sosmcc-paper-k1-18"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad command-line values are rejected with a message, not a panic.
#[test]
fn bad_arguments_are_rejected() {
    for args in [
        vec!["simulate", "--duration", "-1"],
        vec!["simulate", "--scenario", "moon"],
        vec!["simulate", "--mismatch", "nan"],
    ] {
        let out = exod().args(&args).output().expect("exod runs");
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(!err.is_empty());
    }
    let dir = std::env::temp_dir().join(format!("exo-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.toml");
    std::fs::write(&f, exo_daemon::config::DEFAULT_CONFIG.replace("period_s = 0.001", "period_s = 0.5")).unwrap();
    let out = exod().args(["check-gains", "--config"]).arg(&f).output().expect("exod runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("loop.period_s") && err.contains("bad.toml"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `exod simulate`'s figures are pinned to the last printed digit (daemon/tests/simulate-pinned.txt:
/// the summary lines of `exod simulate --duration 10`), so that making it faster cannot change
/// what it computes. A change to the plant, the law or the scenarios changes them on purpose:
/// then replace the file with the lines this test prints.
#[test]
fn simulate_results_are_pinned() {
    let dir = std::env::temp_dir().join(format!("exo-sim-pinned-{}", std::process::id()));
    let out = exod().args(["simulate", "--duration", "10", "--out"]).arg(&dir).output().expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let _ = std::fs::remove_dir_all(&dir);
    let lines: String = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter(|l| l.contains(" rms "))
        .map(|l| format!("{l}\n"))
        .collect();
    let pinned = include_str!("simulate-pinned.txt");
    assert!(
        lines == pinned,
        "exod simulate --duration 10 now prints\n{lines}\nwhere simulate-pinned.txt has\n{pinned}"
    );
}

/// Spreading the runs over threads changes nothing: the same runs on 1 and on 2 threads give
/// the same summaries and the same samples, bit for bit (the order of the results whatever
/// thread ran them: `simulate::tests::results_keep_the_jobs_order`).
#[test]
fn runs_do_not_depend_on_the_threads_they_ran_on() {
    use exo_daemon::simulate::run_all;
    let cfg = Config::default_config();
    let jobs: Vec<_> = Scenario::ALL
        .iter()
        .flat_map(|&scenario| [ControllerKind::Pd, ControllerKind::Smc, ControllerKind::Sosmcc].map(|k| (scenario, k)))
        .enumerate()
        .map(|(i, (scenario, kind))| {
            (format!("{i}"), cfg.joints[0].clone(), RunSpec { scenario, kind, duration: 0.5, mismatch: 0.0 })
        })
        .collect();
    let key = |runs: &[exo_daemon::simulate::Run]| -> Vec<String> {
        runs.iter().map(|r| format!("{}|{:?}", serde_json::to_string(&r.summary).unwrap(), r.samples)).collect()
    };
    let one = key(&run_all(&cfg, &jobs, 1));
    assert_eq!(one.len(), jobs.len());
    assert!(one == key(&run_all(&cfg, &jobs, 2)), "the runs differ on 2 threads");
}
