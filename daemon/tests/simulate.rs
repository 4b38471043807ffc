//! The experiments of `exod simulate` on the simulated knee, and exod's offline commands.

use exo_control::ControllerKind;
use exo_daemon::config::Config;
use exo_daemon::simulate::{band_scaling, band_slope, run, Law, RunSpec, Scenario, Variation, BAND_STEPS};
use std::process::Command;

fn exod() -> Command {
    Command::new(env!("CARGO_BIN_EXE_exod"))
}

fn spec(cfg: &Config, scenario: Scenario, kind: ControllerKind, duration: f64) -> RunSpec {
    RunSpec { scenario, variation: Variation::Nominal, law: Law::of(kind, &cfg.joints[0]), duration, start_after: 0.0 }
}

/// The paper's verbatim gains (b1 = 1, unscaled λ, k1 = 15) do not track the SI plant: the
/// knee runs away until the daemon's safety monitor stops it.
#[test]
fn paper_verbatim_gains_do_not_track_the_si_plant() {
    let cfg = Config::default_config();
    let law = exo_daemon::simulate::paper_variants(&cfg.joints[0]).remove(0);
    let r = run(
        &cfg,
        &RunSpec { scenario: Scenario::NoLoad, variation: Variation::Nominal, law, duration: 10.0, start_after: 0.0 },
    );
    assert!(r.summary.safety_fault.is_some() && r.summary.rms_error_deg > 1.0, "{:?}", r.summary);
}

/// Every law as configured tracks the paper's nominal scenarios without a fault: the tuned
/// gains are usable on the rig (starting off the reference is another matter: report.md).
#[test]
fn every_law_runs_the_paper_scenarios_without_a_fault() {
    let cfg = Config::default_config();
    for kind in ControllerKind::ALL {
        for s in Scenario::PAPER {
            let r = run(&cfg, &spec(&cfg, s, kind, 10.0));
            assert_eq!(r.summary.safety_fault, None, "{kind:?} in {s:?}: {:?}", r.summary);
            assert!(r.summary.rms_error_deg.is_finite() && r.summary.rms_error_deg > 0.0, "{:?}", r.summary);
        }
    }
}

/// The laws start from what is measured at enable: SOSMCC's first torques started 5° and 10°
/// off the reference and at the start of the gait are within 1 N·m of the zero torque in use
/// (no slam at the slew limit from observers started at zero); it converges from 5° within
/// 0.6 s, and from 5° and 10° it runs without a fault, as the conventional SMC does. The gait,
/// started from rest, runs without a fault under every law. PD and the boundary-layer SMC do
/// fault from an offset (their gains' answer to a 5° error, docs/tuning.md: interaction torque
/// and over-speed).
#[test]
fn offsets_and_the_gait_start_from_what_is_measured() {
    let cfg = Config::default_config();
    for scenario in [Scenario::Offset(5.0), Scenario::Offset(10.0), Scenario::Gait] {
        let r = run(&cfg, &spec(&cfg, scenario, ControllerKind::Sosmcc, 3.0));
        assert_eq!(r.summary.safety_fault, None, "{scenario:?}: {:?}", r.summary);
        let first = r.samples[..10].iter().map(|s| s.torque.abs()).fold(0.0, f64::max);
        assert!(first < 1.0, "{scenario:?}: the first 10 ms reach {first} N·m");
    }
    for offset in [5.0, 10.0] {
        let r = run(&cfg, &spec(&cfg, Scenario::Offset(offset), ControllerKind::Smc, 3.0));
        assert_eq!(r.summary.safety_fault, None, "SMC from {offset}°: {:?}", r.summary);
    }
    let from_5 = run(&cfg, &spec(&cfg, Scenario::Offset(5.0), ControllerKind::Sosmcc, 3.0)).summary;
    assert!(from_5.convergence_s.is_some_and(|t| t <= 0.6), "{from_5:?}");
    for kind in ControllerKind::ALL {
        let r = run(&cfg, &spec(&cfg, Scenario::Gait, kind, 3.0));
        assert_eq!(r.summary.safety_fault, None, "{kind:?} on the gait: {:?}", r.summary);
    }
    // What docs/tuning.md says of the two that cannot, at their tuning.
    for (kind, fault) in [(ControllerKind::Pd, "interaction_torque"), (ControllerKind::SmcBl, "over_speed")] {
        let r = run(&cfg, &spec(&cfg, Scenario::Offset(5.0), kind, 1.0));
        assert_eq!(r.summary.safety_fault.as_deref(), Some(fault), "{kind:?} from 5°: {:?}", r.summary);
    }
}

/// The sliding band on the nominal plant (ideal sensors and drive, the one-period latch
/// kept): SOSMCC's |s| settles within a few times the band the sampled super-twisting law
/// reaches on its own at that step (a law whose super-twisting term were inert or broken sits
/// orders of magnitude above), and the band shrinks as dt² for the super-twisting law, about as
/// dt for the first-order SMC.
#[test]
fn sliding_band_and_its_scaling_with_the_step() {
    let cfg = Config::default_config();
    let points = band_scaling(&cfg, 2);
    assert_eq!(points.len(), 2 * BAND_STEPS.len());
    let at_1ms = points.iter().find(|p| p.controller == "sosmcc" && (p.dt - 1e-3).abs() < 1e-12).unwrap();
    let band = exo_daemon::design::predicted_band(&cfg.joints[0], 1e-3);
    assert!(at_1ms.safety_fault.is_none(), "{at_1ms:?}");
    assert!(at_1ms.s_abs_p99 < 3.0 * band && at_1ms.s_abs_p99 > band / 30.0, "{at_1ms:?} vs band {band}");
    let sta = band_slope(&points, "sosmcc").unwrap();
    assert!((sta - 2.0).abs() < 0.5, "super-twisting band slope {sta}: {points:?}");
    let smc = band_slope(&points, "smc").unwrap();
    assert!((smc - 1.0).abs() < 0.5, "first-order SMC band slope {smc}: {points:?}");
}

/// `exod check-gains` prints the bounds it used; the shipped gains are admitted, and it says
/// (exit 4) that the paper's proof does not cover them: eq. 24 against the measured φ_max. The
/// paper's verbatim gains fail eq. 25 as printed. Defaulted bounds are refused.
#[test]
fn check_gains_reports_the_bounds_and_what_fails() {
    let out = exod().args(["check-gains"]).output().expect("exod runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(4), "{text}");
    assert!(text.contains("phi_max = 2.8000e9"), "{text}");
    assert!(text.lines().any(|l| l.contains("FAILS") && l.contains("eq. 24") && l.contains("proof")), "{text}");
    for law in ["pd gains", "smc gains", "smc_bl gains", "sosmcc gains"] {
        assert!(text.contains(law), "{law}: {text}");
    }
    let paper = exod().args(["check-gains", "--paper"]).output().expect("exod runs");
    let text = String::from_utf8_lossy(&paper.stdout);
    assert!(matches!(paper.status.code(), Some(3 | 4)), "{text}");
    assert!(text.lines().any(|l| l.contains("eq. 25 as printed") && l.contains("fails")), "{text}");
    let zero = exod().args(["check-gains", "--phi-max", "0", "--s-max", "1"]).output().expect("exod runs");
    let text = String::from_utf8_lossy(&zero.stdout);
    assert_eq!(zero.status.code(), Some(3), "{text}");
    assert!(text.contains("must be measured"), "{text}");
}

fn keys(v: &serde_json::Value) -> Vec<String> {
    let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
    k.sort();
    k
}

/// `exod simulate --scenario all --controller all` writes summary.json with every run of the
/// suite (exactly issue 14's fields) and the claims table, a CSV and an SVG per run, and
/// report.md whose claims are summary.json's, line for line.
#[test]
fn simulate_writes_runs_and_claims() {
    let dir = std::env::temp_dir().join(format!("exo-sim-{}", std::process::id()));
    let out = exod().args(["simulate", "--duration", "4", "--out"]).arg(&dir).output().expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let runs = summary["runs"].as_array().unwrap();
    let cfg = Config::default_config();
    let suite = exo_daemon::simulate::suite(&cfg).len();
    // Four laws and two ablations on every case; the paper's two verbatim SOSMCC sets and the
    // two its proof asks for on its four scenarios.
    assert_eq!(runs.len(), suite * 6 + 4 * 4);
    let mut want = vec![
        "scenario",
        "controller",
        "mismatch",
        "initial_offset_deg",
        "rms_error_deg",
        "max_error_after_2s_deg",
        "convergence_s",
        "control_tv_nm_s",
        "s_abs_p50",
        "s_abs_p99",
        "sta_torque_share",
        "safety_fault",
    ];
    want.sort();
    for r in runs {
        assert_eq!(keys(r), want, "{r}");
        assert!(r["rms_error_deg"].as_f64().is_some_and(f64::is_finite), "{r}");
        let stem = exo_daemon::report::file_stem(r["scenario"].as_str().unwrap(), r["controller"].as_str().unwrap());
        let csv = std::fs::read_to_string(dir.join(format!("{stem}.csv"))).unwrap();
        assert_eq!(csv.lines().count(), 4001, "{stem}: header + 4000 samples");
        assert!(std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap().starts_with("<svg"));
    }
    let mism = runs.iter().find(|r| r["scenario"] == "load/J,K,B-30%").unwrap();
    assert_eq!(mism["mismatch"], serde_json::json!({"J": -0.3, "K": -0.3, "B": -0.3}));
    let off = runs.iter().find(|r| r["scenario"] == "offset-10" && r["controller"] == "pd").unwrap();
    assert_eq!(off["initial_offset_deg"], 10.0);
    assert!(off["sta_torque_share"].is_null() && off["s_abs_p99"].is_null());
    let sos = runs.iter().find(|r| r["scenario"] == "no-load" && r["controller"] == "sosmcc").unwrap();
    assert!(sos["sta_torque_share"].as_f64().is_some_and(|v| v > 0.0), "{sos}");
    let claims = summary["claims"].as_array().unwrap();
    assert_eq!(claims.len(), 5, "{claims:?}");
    let report = std::fs::read_to_string(dir.join("report.md")).unwrap();
    for c in claims {
        assert_eq!(keys(c), ["claim", "holds", "measured"]);
        let line = format!(
            "| {} | {} | {} |",
            c["claim"].as_str().unwrap(),
            if c["holds"].as_bool().unwrap() { "yes" } else { "**no**" },
            c["measured"].as_str().unwrap()
        );
        assert!(report.contains(&line), "report.md lacks {line}");
    }
    assert!(report.contains("simulate --duration 4"), "the command beside the figures");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad command-line values are rejected with a message, not a panic.
#[test]
fn bad_arguments_are_rejected() {
    for args in [
        vec!["simulate", "--duration", "-1"],
        vec!["simulate", "--scenario", "moon"],
        vec!["simulate", "--controller", "lqr"],
        vec!["simulate", "--duration", "2", "--start-after", "2"],
        vec!["simulate", "--start-after", "-0.1"],
        vec!["simulate", "--start-after", "NaN"],
        vec!["simulate", "--nominal", "--paper-baselines"],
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

/// `--start-after D`: the trajectory starts D after the enable, the disturbances count from the
/// enable. The reference holds until D, then runs D late (anchored, as always, where the knee is
/// when it starts: a constant shift); the matched disturbance's step still comes at 5 s, so its
/// error peak is where the undelayed run's is.
#[test]
fn a_delayed_start_delays_the_trajectory_not_the_disturbance() {
    let cfg = Config::default_config();
    let delay = 0.3;
    let at =
        |start_after| run(&cfg, &RunSpec { start_after, ..spec(&cfg, Scenario::Matched, ControllerKind::Sosmcc, 8.0) });
    let (now, late) = (at(0.0), at(delay));
    let steps = (delay / cfg.control_loop.control_dt()).round() as usize;
    assert!(late.samples[..steps].iter().all(|s| s.q_r == late.samples[0].q_r), "the reference moved before the start");
    let shift = late.samples[steps].q_r - now.samples[0].q_r;
    for k in [steps + 10, 2000, 4000, 7000] {
        let (a, b) = (now.samples[k - steps].q_r, late.samples[k].q_r);
        assert!((b - a - shift).abs() < 1e-12, "q_r at step {k}: {b} against the undelayed {a} + {shift}");
    }
    let peak = |r: &exo_daemon::simulate::Run| {
        let after = r.samples.iter().filter(|s| (4.5..5.5).contains(&s.t));
        after.max_by(|a, b| (a.q_r - a.q).abs().total_cmp(&(b.q_r - b.q).abs())).map(|s| s.t).unwrap()
    };
    let (p0, p1) = (peak(&now), peak(&late));
    assert!(p0 > 5.0 && (p1 - p0).abs() < 0.01, "the disturbance's error peak at {p0} s, delayed run {p1} s");
}

/// `--nominal` runs each law once per scenario, on the nominal plant: no ablation, no verbatim
/// gains, no mismatched or noisy plant.
#[test]
fn nominal_runs_one_per_scenario_and_law() {
    let dir = std::env::temp_dir().join(format!("exo-sim-nominal-{}", std::process::id()));
    let out = exod()
        .args(["simulate", "--nominal", "--scenario", "matched", "--controller", "sosmcc", "--duration", "1", "--out"])
        .arg(&dir)
        .output()
        .expect("exod runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let runs = summary["runs"].as_array().expect("runs");
    let names: Vec<String> = runs.iter().map(|r| format!("{}/{}", r["scenario"], r["controller"])).collect();
    assert_eq!(names, ["\"matched\"/\"sosmcc\""], "{names:?}");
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
    let jobs: Vec<_> = Scenario::PAPER
        .iter()
        .flat_map(|&scenario| [ControllerKind::Pd, ControllerKind::Smc, ControllerKind::Sosmcc].map(|k| (scenario, k)))
        .map(|(scenario, kind)| RunSpec {
            scenario,
            variation: Variation::Nominal,
            law: Law::of(kind, &cfg.joints[0]),
            duration: 0.5,
            start_after: 0.0,
        })
        .collect();
    let key = |runs: &[exo_daemon::simulate::Run]| -> Vec<String> {
        runs.iter().map(|r| format!("{}|{:?}", serde_json::to_string(&r.summary).unwrap(), r.samples)).collect()
    };
    let one = key(&run_all(&cfg, &jobs, 1));
    assert_eq!(one.len(), jobs.len());
    assert!(one == key(&run_all(&cfg, &jobs, 2)), "the runs differ on 2 threads");
}

/// A run that faults is measured while its law drove the knee: the super-twisting ablation on
/// the loaded plant at +30 % trips the following-error hold early, and the hold's convergence
/// and its zero |s| are not reported as the law's (they read 1.817 s, the fault's own cycle, and
/// exactly 0 before).
#[test]
fn a_faulted_run_is_measured_before_its_fault() {
    let cfg = Config::default_config();
    let law =
        exo_daemon::simulate::ablations(&cfg.joints[0]).into_iter().find(|l| l.label == "sosmcc-sta-only").unwrap();
    let r = run(
        &cfg,
        &RunSpec {
            scenario: Scenario::Load,
            variation: Variation::Mismatch(0.3),
            law,
            duration: 10.0,
            start_after: 0.0,
        },
    );
    let s = &r.summary;
    assert!(s.safety_fault.is_some(), "{s:?}");
    assert!(s.s_abs_p50.is_none_or(|v| v > 0.0) && s.s_abs_p99.is_none_or(|v| v > 0.0), "{s:?}");
    assert!(s.sta_torque_share.is_none_or(|v| v > 0.0), "{s:?}");
    assert_eq!(s.convergence_s, None, "the hold's convergence: {s:?}");
}

/// Why SOSMCC tracks the gait worst (docs/tuning.md, "The gait"): eq. 13 computes the torque
/// that makes ṡ = u_m now, and the drive applies it one period later through its current
/// loop. At the gait's torque rates (~165 N·m/s RMS) that difference is the largest
/// perturbation of ṡ, and the super-twisting term the search chose on the paper's slow
/// trajectory (k2 = 10⁵) answers it only at |s| ≈ (w/k1)²: the knee then follows s through
/// the surface's poles. With an ideal drive (no latch, no current loop) the same gains track
/// it several times better; with k2 = 10⁷ (k1 by the same rule, a point of the search's grid)
/// SOSMCC tracks the gait better than PD, and every run with the load faults.
#[test]
fn sosmcc_s_gait_error_is_the_drive_s_delay_against_its_gains() {
    let cfg = Config::default_config();
    let on = |c: &Config, s, kind| run(c, &spec(c, s, kind, 10.0)).summary;
    let configured = on(&cfg, Scenario::Gait, ControllerKind::Sosmcc);
    let mut ideal = cfg.clone();
    ideal.plant.actuation_delay_periods = 0;
    ideal.plant.drive.torque_lag_s = 0.0;
    (ideal.joints[0].actuator.delay_periods, ideal.joints[0].actuator.torque_lag_s) = (0, 0.0);
    let ideal = on(&ideal, Scenario::Gait, ControllerKind::Sosmcc);
    assert!(
        configured.rms_error_deg > 2.0 && ideal.rms_error_deg < 0.3 * configured.rms_error_deg,
        "configured drive {configured:?}, ideal drive {ideal:?}"
    );
    let mut fast = cfg.clone();
    fast.joints[0].sosmcc.k2 = 1e7;
    fast.joints[0].sosmcc.k1 = exo_daemon::tune::k1_for(1e7);
    let pd = on(&cfg, Scenario::Gait, ControllerKind::Pd);
    let gait = on(&fast, Scenario::Gait, ControllerKind::Sosmcc);
    assert!(gait.safety_fault.is_none() && gait.rms_error_deg < pd.rms_error_deg, "k2 = 1e7 {gait:?}, PD {pd:?}");
    let load = on(&fast, Scenario::Load, ControllerKind::Sosmcc);
    assert!(load.safety_fault.is_some(), "k2 = 1e7 with the load: {load:?}");
}
