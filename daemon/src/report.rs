//! What `exod simulate` writes: `summary.json` (every run's figures and the claims table), one
//! CSV and one SVG (the paper's three panels) per run, and `report.md` setting the paper's
//! claims beside what we measured.

use crate::simulate::{BandPoint, Run, RunSummary};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

const DEG: f64 = 180.0 / core::f64::consts::PI;

/// Append `x` with `decimals` fractional digits (≤ 9) to `out`. Float formatting through
/// `core::fmt` is most of the cost of 30 000-row CSVs; fixed point through integers is ~5×
/// cheaper and exact to the printed digit, and its digits go straight into `out` (no
/// allocation, no `core::fmt`: 16 fields × 30 000 rows × 20 runs).
fn push_fixed(out: &mut Vec<u8>, x: f64, decimals: u32) {
    let p = 10u64.pow(decimals);
    let scaled = (x * p as f64).round();
    if !scaled.is_finite() || scaled.abs() >= 9.0e18 {
        let _ = write!(out, "{x:e}");
        return;
    }
    let v = scaled as i64;
    if v < 0 {
        out.push(b'-');
    }
    let v = v.unsigned_abs();
    push_digits(out, v / p, 1);
    if decimals > 0 {
        out.push(b'.');
        push_digits(out, v % p, decimals as usize);
    }
}

/// Append the decimal digits of `n`, zero-padded to `width`.
fn push_digits(out: &mut Vec<u8>, mut n: u64, width: usize) {
    let mut buf = [b'0'; 20];
    let mut start = buf.len();
    while n > 0 || buf.len() - start < width {
        start -= 1;
        buf[start] = b'0' + (n % 10) as u8;
        n /= 10;
    }
    out.extend_from_slice(&buf[start..]);
}

/// Write `run`'s samples as CSV (SI units, angles also in degrees for spreadsheets).
pub fn write_csv(path: &Path, run: &Run) -> std::io::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        w,
        "t_s,q_r_deg,q_deg,theta_deg,e_deg,tau_nm,s,u_m,z_m,x2_hat,x4_hat,z0_hat,z1_hat,eta0_hat,d1_true,d2_true,sta_torque_nm"
    )?;
    let mut line = Vec::with_capacity(256);
    for s in &run.samples {
        let t = &s.terms;
        line.clear();
        let fields: [(f64, u32); 17] = [
            (s.t, 3),
            (s.q_r * DEG, 5),
            (s.q * DEG, 5),
            (s.theta * DEG, 5),
            ((s.q_r - s.q) * DEG, 5),
            (s.torque, 5),
            (t.s, 5),
            (t.u_m, 5),
            (t.z_m, 5),
            (t.x2_hat, 6),
            (t.x4_hat, 6),
            (t.z0_hat, 4),
            (t.z1_hat, 4),
            (t.eta0_hat, 4),
            (s.d1, 4),
            (s.d2, 4),
            (t.sta_torque, 6),
        ];
        for (i, (v, d)) in fields.into_iter().enumerate() {
            if i > 0 {
                line.push(b',');
            }
            push_fixed(&mut line, v, d);
        }
        line.push(b'\n');
        w.write_all(&line)?;
    }
    w.flush()
}

/// One curve: name, colour, (t, value) points.
type Series<'a> = (&'a str, &'a str, Vec<(f64, f64)>);

struct Panel<'a> {
    title: &'a str,
    unit: &'a str,
    series: Vec<Series<'a>>,
}

fn panel_svg(out: &mut String, p: &Panel, x0: f64, y0: f64, w: f64, h: f64, t_max: f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, _, pts) in &p.series {
        for &(_, v) in pts {
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        (lo, hi) = (-1.0, 1.0);
    }
    if hi - lo < 1e-9 {
        lo -= 0.5;
        hi += 0.5;
    }
    let pad = 0.05 * (hi - lo);
    let (lo, hi) = (lo - pad, hi + pad);
    let px = |t: f64| x0 + 60.0 + (t / t_max) * (w - 80.0);
    let py = |v: f64| y0 + 25.0 + (1.0 - (v - lo) / (hi - lo)) * (h - 55.0);
    let _ = writeln!(
        out,
        r#"<text x="{}" y="{}" font-size="14" font-weight="bold">{}</text>"#,
        x0 + 60.0,
        y0 + 16.0,
        p.title
    );
    let _ = writeln!(
        out,
        r##"<rect x="{}" y="{}" width="{}" height="{}" fill="none" stroke="#888"/>"##,
        px(0.0),
        py(hi),
        px(t_max) - px(0.0),
        py(lo) - py(hi)
    );
    for i in 0..=4 {
        let v = lo + (hi - lo) * i as f64 / 4.0;
        let _ = writeln!(
            out,
            r##"<text x="{}" y="{}" font-size="10" text-anchor="end">{:.3}</text><line x1="{}" x2="{}" y1="{y}" y2="{y}" stroke="#eee"/>"##,
            px(0.0) - 4.0,
            py(v) + 3.0,
            v,
            px(0.0),
            px(t_max),
            y = py(v)
        );
    }
    for i in 0..=6 {
        let t = t_max * i as f64 / 6.0;
        let _ = writeln!(
            out,
            r#"<text x="{}" y="{}" font-size="10" text-anchor="middle">{:.0}</text>"#,
            px(t),
            py(lo) + 13.0,
            t
        );
    }
    let _ = writeln!(out, r#"<text x="{}" y="{}" font-size="10">{} / t (s)</text>"#, x0 + 4.0, y0 + 16.0, p.unit);
    for (k, (name, colour, pts)) in p.series.iter().enumerate() {
        let mut d = String::with_capacity(pts.len() * 16);
        for (i, &(t, v)) in pts.iter().enumerate() {
            if v.is_finite() {
                let _ = write!(d, "{}{:.1},{:.1} ", if i == 0 { "M" } else { "L" }, px(t), py(v.clamp(lo, hi)));
            }
        }
        let _ = writeln!(out, r#"<path d="{d}" fill="none" stroke="{colour}" stroke-width="1.2"/>"#);
        let _ = writeln!(
            out,
            r#"<text x="{}" y="{}" font-size="11" fill="{colour}">{name}</text>"#,
            x0 + w - 160.0 + 70.0 * k as f64,
            y0 + 16.0
        );
    }
}

/// Write the paper-style figure of a run: (a) tracking, (b) error, (c) control input.
pub fn write_svg(path: &Path, run: &Run) -> std::io::Result<()> {
    let s = &run.summary;
    let step = (run.samples.len() / 1500).max(1);
    let pick = |f: &dyn Fn(&crate::simulate::Sample) -> f64| -> Vec<(f64, f64)> {
        run.samples.iter().step_by(step).map(|x| (x.t, f(x))).collect()
    };
    let t_max = run.samples.last().map_or(1.0, |x| x.t);
    let panels = [
        Panel {
            title: "(a) trajectory tracking",
            unit: "deg",
            series: vec![("q_r", "#d62728", pick(&|x| x.q_r * DEG)), ("q", "#1f77b4", pick(&|x| x.q * DEG))],
        },
        Panel {
            title: "(b) tracking error q_r - q",
            unit: "deg",
            series: vec![("e", "#1f77b4", pick(&|x| (x.q_r - x.q) * DEG))],
        },
        Panel { title: "(c) control input", unit: "N·m", series: vec![("tau", "#2ca02c", pick(&|x| x.torque))] },
    ];
    let (w, h) = (900.0, 260.0);
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{}" font-family="sans-serif">"#,
        3.0 * h + 30.0
    );
    let _ = writeln!(
        out,
        r#"<rect width="100%" height="100%" fill="white"/><text x="10" y="20" font-size="15">{} — {} (rms {:.3}°, max after 2 s {:.3}°)</text>"#,
        s.controller, s.scenario, s.rms_error_deg, s.max_error_after_2s_deg
    );
    for (i, p) in panels.iter().enumerate() {
        panel_svg(&mut out, p, 0.0, 30.0 + h * i as f64, w, h, t_max);
    }
    out.push_str("</svg>\n");
    std::fs::write(path, out)
}

/// One line of the claims table: what is claimed, whether the runs bear it out, and the
/// figures that decide it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Claim {
    /// The claim.
    pub claim: String,
    /// Whether it holds on the runs.
    pub holds: bool,
    /// What was measured.
    pub measured: String,
}

fn find<'a>(runs: &'a [Run], scenario: &str, controller: &str) -> Option<&'a RunSummary> {
    runs.iter().map(|r| &r.summary).find(|s| s.scenario == scenario && s.controller == controller)
}

/// The baselines a claim compares SOSMCC with.
pub const BASELINES: [&str; 3] = ["pd", "smc", "smc_bl"];

/// The claims table from the runs (issue 14's goals), never typed: each line is computed here
/// from the summaries. `band` is the theory's |s| band for the configured SOSMCC at the
/// configured step; `scaling` the band study.
pub fn claims(runs: &[Run], band: f64, scaling: &[BandPoint]) -> Vec<Claim> {
    let mut out = Vec::new();
    let sums: Vec<&RunSummary> = runs.iter().map(|r| &r.summary).collect();
    // 1. RMS ratio in every disturbance scenario, every variation.
    let disturbed =
        |sc: &str| ["load", "unmatched", "matched"].iter().any(|d| sc == *d || sc.starts_with(&format!("{d}/")));
    let mut worst: Option<(f64, String)> = None;
    let mut missing = Vec::new();
    for s in sums.iter().filter(|s| s.controller == "sosmcc" && disturbed(&s.scenario)) {
        let best = BASELINES
            .iter()
            .filter_map(|b| find(runs, &s.scenario, b))
            .filter(|b| b.safety_fault.is_none())
            .map(|b| b.rms_error_deg)
            .fold(f64::INFINITY, f64::min);
        if !best.is_finite() {
            missing.push(s.scenario.clone());
            continue;
        }
        let ratio = if s.safety_fault.is_some() { f64::INFINITY } else { s.rms_error_deg / best.max(1e-12) };
        if worst.as_ref().is_none_or(|(w, _)| ratio > *w) {
            worst = Some((ratio, s.scenario.clone()));
        }
    }
    if let Some((w, at)) = worst {
        out.push(Claim {
            claim: "SOSMCC RMS error / best baseline's <= 0.5 in every disturbance scenario (load, unmatched, matched; nominal, J,K,B +-30 %, noisy encoder)".into(),
            holds: w <= 0.5,
            measured: format!("worst ratio {w:.3} ({at}){}", if missing.is_empty() { String::new() } else { format!("; no fault-free baseline in {}", missing.join(", ")) }),
        });
    }
    // 2. Convergence from the smaller offset.
    if let Some(s) = sums
        .iter()
        .filter(|s| s.controller == "sosmcc" && s.initial_offset_deg > 0.0)
        .min_by(|a, b| a.initial_offset_deg.total_cmp(&b.initial_offset_deg))
    {
        out.push(Claim {
            claim: format!(
                "SOSMCC converges from {}° off the reference within 0.6 s (|e| < 0.5° from then on)",
                s.initial_offset_deg
            ),
            holds: s.convergence_s.is_some_and(|c| c <= 0.6) && s.safety_fault.is_none(),
            measured: match s.convergence_s {
                Some(c) => {
                    format!("{c:.3} s{}", s.safety_fault.as_ref().map_or(String::new(), |f| format!(" (fault: {f})")))
                }
                None => "never".into(),
            },
        });
    }
    // 3. Chattering: control TV SOSMCC / SMC over the paper's nominal scenarios.
    let mut tv_worst: Option<(f64, String)> = None;
    for sc in ["no-load", "load", "unmatched", "matched"] {
        if let (Some(sos), Some(smc)) = (find(runs, sc, "sosmcc"), find(runs, sc, "smc")) {
            let r = sos.control_tv_nm_s / smc.control_tv_nm_s.max(1e-12);
            if tv_worst.as_ref().is_none_or(|(w, _)| r > *w) {
                tv_worst = Some((r, sc.into()));
            }
        }
    }
    if let Some((w, at)) = tv_worst {
        out.push(Claim {
            claim: "control total variation SOSMCC / SMC <= 0.3 (paper's scenarios, nominal)".into(),
            holds: w <= 0.3,
            measured: format!("worst {w:.3} ({at})"),
        });
    }
    // 4. |s| within the predicted band.
    if let Some(s) = find(runs, "no-load", "sosmcc") {
        let p99 = s.s_abs_p99.unwrap_or(f64::NAN);
        out.push(Claim {
            claim: "SOSMCC |s| p99 after convergence (no-load, nominal) within the band the sampled super-twisting law reaches at the control step".into(),
            holds: p99 <= band,
            measured: format!("|s| p99 {p99:.4e} vs band {band:.4e} rad/s^3 ({:.1}x)", p99 / band),
        });
    }
    // 5. The band's scaling with the step.
    let (sta, smc) = (crate::simulate::band_slope(scaling, "sosmcc"), crate::simulate::band_slope(scaling, "smc"));
    if let (Some(a), Some(b)) = (sta, smc) {
        out.push(Claim {
            claim: "the sliding band scales with the step as O(dt^2) for SOSMCC's super-twisting law and O(dt) for the first-order SMC (ideal sensors and drive)".into(),
            holds: (a - 2.0).abs() <= 0.5 && (b - 1.0).abs() <= 0.5,
            measured: format!("slope of log|s|p99 against log dt: SOSMCC {a:.2}, SMC {b:.2}"),
        });
    }
    out
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".to_string(), |x| format!("{x:.digits$}"))
}

fn opt_e(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |x| format!("{x:.3e}"))
}

fn table(out: &mut String, runs: &[&Run]) {
    out.push_str("| scenario | controller | rms error (°) | max after 2 s (°) | convergence (s) | control TV (N·m/s) | \\|s\\| p50 | \\|s\\| p99 | STA torque share | safety fault |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for r in runs {
        let s = &r.summary;
        let _ = writeln!(
            out,
            "| {} | {} | {:.4} | {:.4} | {} | {:.1} | {} | {} | {} | {} |",
            s.scenario,
            s.controller,
            s.rms_error_deg,
            s.max_error_after_2s_deg,
            s.convergence_s.map_or("never".into(), |c| format!("{c:.3}")),
            s.control_tv_nm_s,
            opt_e(s.s_abs_p50),
            opt_e(s.s_abs_p99),
            opt(s.sta_torque_share, 4),
            s.safety_fault.as_deref().unwrap_or("none")
        );
    }
}

/// What the report says about SOSMCC's design besides the runs.
pub struct DesignNotes {
    /// The text of `exod check-gains` for the configured gains (the bounds used, each
    /// condition).
    pub check_gains: String,
    /// The measured φ_max and |s| bound, if measured in this invocation.
    pub measured: Option<(f64, f64)>,
    /// The theory's band at the configured step.
    pub band: f64,
}

/// Write summary.json, a CSV and an SVG per run, and report.md into `dir`. `command` is the
/// invocation that produced them (printed beside every figure).
pub fn write_outputs(
    dir: &Path,
    runs: &[Run],
    scaling: &[BandPoint],
    claims: &[Claim],
    notes: &DesignNotes,
    command: &str,
) -> std::io::Result<()> {
    let summary = serde_json::json!({
        "runs": runs.iter().map(|r| &r.summary).collect::<Vec<_>>(),
        "claims": claims,
        "band_scaling": scaling,
    });
    std::fs::write(dir.join("summary.json"), serde_json::to_string_pretty(&summary)? + "\n")?;
    // One CSV and one SVG per run, written on as many threads as there are cores.
    let all: Vec<&Run> = runs.iter().collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    std::thread::scope(|scope| {
        let handles: Vec<_> = all
            .chunks(all.len().div_ceil(threads).max(1))
            .map(|chunk| {
                scope.spawn(move || -> std::io::Result<()> {
                    for r in chunk {
                        let name = file_stem(&r.summary.scenario, &r.summary.controller);
                        write_csv(&dir.join(format!("{name}.csv")), r)?;
                        write_svg(&dir.join(format!("{name}.svg")), r)?;
                    }
                    Ok(())
                })
            })
            .collect();
        handles
            .into_iter()
            .try_for_each(|h| h.join().unwrap_or_else(|_| Err(std::io::Error::other("a writer thread panicked"))))
    })?;

    let mut md = String::new();
    let _ = writeln!(md, "# exo — the paper's claims tested on the simulated knee\n");
    let _ = writeln!(
        md,
        "Generated by `{command}`. Every figure below is computed from the runs in summary.json; the plant, \
         the sensors, the drive and their reasons are in `config/exod.toml`, the design in docs/tuning.md. \
         The controller sees only the encoders (rounded to their counts, with noise) and the drive's reported \
         torque; its torque acts one period after it is written, through the drive's current loop.\n"
    );
    md.push_str("## Claims\n\n| claim | holds | measured |\n|---|---|---|\n");
    for c in claims {
        let _ = writeln!(md, "| {} | {} | {} |", c.claim, if c.holds { "yes" } else { "**no**" }, c.measured);
    }
    let groups: [(&str, &RunFilter); 4] = [
        ("The laws as configured, the paper's scenarios (nominal plant)", &|s| {
            !s.scenario.contains('/')
                && ["no-load", "load", "unmatched", "matched"].contains(&s.scenario.as_str())
                && !s.controller.contains("-")
        }),
        ("Robustness: J, K, B ±30 % and the noisy encoder", &|s| {
            s.scenario.contains('/') && !s.controller.contains("-")
        }),
        ("Convergence from an offset, the gait, saturation", &|s| {
            !["no-load", "load", "unmatched", "matched"].iter().any(|p| s.scenario.starts_with(p))
                && !s.controller.contains("-")
        }),
        ("Ablations and the paper's verbatim gains", &|s| s.controller.contains('-')),
    ];
    for (title, pick) in groups {
        let chosen: Vec<&Run> = runs.iter().filter(|r| pick(&r.summary)).collect();
        if chosen.is_empty() {
            continue;
        }
        let _ = writeln!(md, "\n## {title}\n");
        table(&mut md, &chosen);
    }
    md.push_str("\n## The sliding band against the control step\n\nIdeal sensors and drive (the one-period latch kept), no load, no disturbance: the band left is the sampling's.\n\n| controller | dt (ms) | \\|s\\| p99 | fault |\n|---|---|---|---|\n");
    for p in scaling {
        let _ = writeln!(
            md,
            "| {} | {} | {:.4e} | {} |",
            p.controller,
            p.dt * 1e3,
            p.s_abs_p99,
            p.safety_fault.as_deref().unwrap_or("none")
        );
    }
    md.push_str("\n## SOSMCC's gains against eqs. 24, 25, 29\n\n```\n");
    md.push_str(&notes.check_gains);
    md.push_str("```\n");
    if let Some((phi, s_max)) = notes.measured {
        let _ = writeln!(md, "\nMeasured in this run: φ_max = {phi:.4e} rad/s⁵, |s| ≤ {s_max:.4e} rad/s³.");
    }
    let _ = writeln!(
        md,
        "\nThe sampled super-twisting law's own band at the control step (the theory's prediction): {:.4e} rad/s³.",
        notes.band
    );
    md.push_str(
        "\n## Figures\n\nEach figure shows (a) tracking, (b) error, (c) control input, like the paper's Figs. 3–9.\n\n",
    );
    for r in runs {
        let st = file_stem(&r.summary.scenario, &r.summary.controller);
        let _ = writeln!(md, "### {} — {}\n\n![{st}]({st}.svg)\n", r.summary.scenario, r.summary.controller);
    }
    std::fs::write(dir.join("report.md"), md)
}

/// Which runs a table of report.md shows.
type RunFilter = dyn Fn(&RunSummary) -> bool;

/// The file stem of a run: `<scenario>_<controller>`, with the variation's characters made
/// file-name safe.
pub fn file_stem(scenario: &str, controller: &str) -> String {
    let safe: String = scenario.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    format!("{safe}_{controller}")
}

#[cfg(test)]
mod tests {
    use super::push_fixed;

    /// The digits are those of the rounded fixed-point integer, as `core::fmt` prints it.
    #[test]
    fn fixed_point_prints_the_rounded_integer_digits() {
        let reference = |x: f64, d: u32| {
            let p = 10u64.pow(d);
            let v = (x * p as f64).round() as i64;
            let sign = if v < 0 { "-" } else { "" };
            let (int, frac) = (v.unsigned_abs() / p, v.unsigned_abs() % p);
            if d == 0 {
                format!("{sign}{int}")
            } else {
                format!("{sign}{int}.{frac:0w$}", w = d as usize)
            }
        };
        let mut x = -1234.56789f64;
        let mut values = vec![0.0, -0.0, 0.5, -0.5, 1e-9, -4e-6, 0.0005, 9.9999995, 123456789.0, -1.0];
        while x < 1234.0 {
            values.push(x);
            x += 0.37123;
        }
        for &x in &values {
            for d in 0..=9 {
                let mut s = Vec::new();
                push_fixed(&mut s, x, d);
                assert_eq!(String::from_utf8(s).unwrap(), reference(x, d), "{x} with {d} decimals");
            }
        }
        let mut s = Vec::new();
        push_fixed(&mut s, f64::NAN, 3);
        assert_eq!(s, b"NaN");
    }
}
