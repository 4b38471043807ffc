//! What `exod simulate` writes: `summary.json`, one CSV and one SVG (the paper's three panels)
//! per run, and `report.md` setting the paper's claims beside what we measured.

use crate::simulate::{Run, RunSummary};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

const DEG: f64 = 180.0 / core::f64::consts::PI;

/// The file stem of a run: `<scenario>_<controller>`.
pub fn stem(s: &RunSummary) -> String {
    format!("{}_{}", s.scenario, s.controller)
}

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
        "t_s,q_r_deg,q_deg,theta_deg,e_deg,tau_nm,s,u_m,z_m,x2_hat,x4_hat,z0_hat,z1_hat,eta0_hat,d1_true,d2_true"
    )?;
    let mut line = Vec::with_capacity(256);
    for s in &run.samples {
        let t = &s.terms;
        line.clear();
        let fields: [(f64, u32); 16] = [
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
        s.controller, s.scenario, s.rms_error_deg, s.max_abs_error_after_2s_deg
    );
    for (i, p) in panels.iter().enumerate() {
        panel_svg(&mut out, p, 0.0, 30.0 + h * i as f64, w, h, t_max);
    }
    out.push_str("</svg>\n");
    std::fs::write(path, out)
}

fn table(out: &mut String, runs: &[Run]) {
    out.push_str("| scenario | controller | rms error (°) | max error (°) | max after 2 s (°) | convergence (s) | control TV (N·m/s) | rms torque (N·m) | d1 est. rms err (rad/s²) | d2 est. rms err (rad/s²) | safety fault |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
    let opt = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.3}"));
    for r in runs {
        let s = &r.summary;
        let _ = writeln!(
            out,
            "| {} | {} | {:.4} | {:.4} | {:.4} | {:.3} | {:.2} | {:.3} | {} | {} | {} |",
            s.scenario,
            s.controller,
            s.rms_error_deg,
            s.max_abs_error_deg,
            s.max_abs_error_after_2s_deg,
            s.convergence_time_s,
            s.control_tv_nm_per_s,
            s.rms_torque_nm,
            opt(s.d1_estimate_rms_error),
            opt(s.d2_estimate_rms_error),
            s.fault.as_deref().unwrap_or("none")
        );
    }
}

/// How long q stays within `band_deg` of its maximum around the first reference peak
/// (t = 2π s), s: the "flat top". The reference itself dwells 2·√(band/2.5) s there.
pub fn flat_top_s(run: &Run, band_deg: f64) -> Option<f64> {
    let window: Vec<_> = run.samples.iter().filter(|s| (s.t - 2.0 * core::f64::consts::PI).abs() < 2.0).collect();
    let peak = window.iter().map(|s| s.q).fold(f64::NEG_INFINITY, f64::max);
    if !peak.is_finite() {
        return None;
    }
    let near: Vec<_> = window.iter().filter(|s| (peak - s.q) * DEG <= band_deg).collect();
    Some(near.last()?.t - near.first()?.t)
}

fn find<'a>(runs: &'a [Run], scenario: &str, controller: &str) -> Option<&'a RunSummary> {
    runs.iter().map(|r| &r.summary).find(|s| s.scenario == scenario && s.controller == controller)
}

/// Write summary.json, variants.json, a CSV and an SVG per run, and report.md into `dir`.
pub fn write_outputs(
    dir: &Path,
    runs: &[Run],
    variants: &[Run],
    config: &crate::config::Config,
    mismatch: f64,
) -> std::io::Result<()> {
    let summaries = |rs: &[Run]| serde_json::json!({ "runs": rs.iter().map(|r| &r.summary).collect::<Vec<_>>() });
    std::fs::write(dir.join("summary.json"), serde_json::to_string_pretty(&summaries(runs))? + "\n")?;
    std::fs::write(dir.join("variants.json"), serde_json::to_string_pretty(&summaries(variants))? + "\n")?;
    // One CSV and one SVG per run, written on as many threads as there are cores: the CSVs
    // (30 000 rows each) are most of `exod simulate`'s wall time.
    let all: Vec<&Run> = runs.iter().chain(variants).collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    std::thread::scope(|scope| {
        let handles: Vec<_> = all
            .chunks(all.len().div_ceil(threads).max(1))
            .map(|chunk| {
                scope.spawn(move || -> std::io::Result<()> {
                    for r in chunk {
                        write_csv(&dir.join(format!("{}.csv", stem(&r.summary))), r)?;
                        write_svg(&dir.join(format!("{}.svg", stem(&r.summary))), r)?;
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
    let j = &config.joints[0];
    let _ = writeln!(md, "# exo — the paper's experiments on the simulated knee\n");
    let _ = writeln!(
        md,
        "Generated by `exod simulate` ({} s per run, 1 kHz, plant J, K, B off by {:+.0} % from the controller's nominal values). \
         The plant, its parameters and their reasons are in `config/exod.toml`; the controller only sees quantised encoders, \
         and its torque acts one period later (the drive latches at the next SYNC).\n",
        runs.first().and_then(|r| r.samples.last()).map_or(0.0, |s| s.t.round()),
        mismatch * 100.0
    );
    md.push_str("## The three laws as configured (the default `exod` runs)\n\n");
    table(&mut md, runs);
    let s = &j.sosmcc;
    let _ = writeln!(
        md,
        "\nGains: SOSMCC {:?} normalisation, z = {}, ω_p = {}, k1 = {}, k2 = {}, k3 = {}, observer bandwidths {} and {} (λ of the paper scaled), γ = {:.4}; \
         PD kp1 = {}, kd1 = {} s, kp2 = {} N·m/rad, kd2 = {} N·m·s/rad; SMC {:?}, z = {}, ω_p = {}, k_s = {}. \
         The PD and SMC gains come from the same 256-point grid search and criterion as SOSMCC's (`exod tune`, see docs/tuning.md).\n",
        s.normalisation, s.z, s.omega_p, s.k1, s.k2, s.k3, s.observer_unmatched.bandwidth, s.observer_matched.bandwidth, s.observer_unmatched.gamma,
        j.pd.kp1, j.pd.kd1, j.pd.kp2, j.pd.kd2, j.smc.normalisation, j.smc.z, j.smc.omega_p, j.smc.k_s
    );
    md.push_str("## The paper's own gains, verbatim\n\n`sosmcc-paper`: b1 = 1 as printed, λ unscaled, k1 = 15, k2 = 24, k3 = 1; `sosmcc-paper-k1-18`: the same with k1 = 18, which satisfies eq. 25; `pd-paper`: kp1 = 0.48, kd1 = 0.005, kp2 = 0.36, kd2 = 0.01 read as SI; `smc-paper`: z = 2, ω_p = 12, k_s = 30 on b1 = 1. These gains belong to the paper's rig units and normalisation.\n\n");
    table(&mut md, variants);

    md.push_str(
        "\n## The paper's claims beside what we measured\n\n| claim (paper, section 5) | measured here |\n|---|---|\n",
    );
    let conv: Vec<String> = runs
        .iter()
        .filter(|r| r.summary.controller == "sosmcc")
        .map(|r| format!("{} {:.3} s", r.summary.scenario, r.summary.convergence_time_s))
        .collect();
    let _ = writeln!(
        md,
        "| SOSMCC tracks the reference after about 0.6 s | convergence (|e| < 0.5° from then on): {} |",
        conv.join(", ")
    );
    if let Some(pd) = runs.iter().find(|r| r.summary.scenario == "no-load" && r.summary.controller == "pd") {
        let ft = flat_top_s(pd, 0.02).unwrap_or(f64::NAN);
        let reference = 2.0 * (0.02f64 / 2.5).sqrt();
        let _ = writeln!(
            md,
            "| PD error within about ±1.5°, flat top at the extremes (cable delay) | no-load max |e| {:.3}°; q stays within 0.02° of its first peak for {:.2} s (the reference: {:.2} s) |",
            pd.summary.max_abs_error_deg, ft, reference
        );
    }
    if let (Some(smc), Some(smcl), Some(sos)) =
        (find(runs, "no-load", "smc"), find(runs, "load", "smc"), find(runs, "no-load", "sosmcc"))
    {
        let _ = writeln!(
            md,
            "| Conventional SMC chatters badly and does poorly with load | SMC control TV {:.1} N·m/s vs SOSMCC {:.1} ({:.1}×); SMC rms error {:.3}° no-load, {:.3}° with load |",
            smc.control_tv_nm_per_s,
            sos.control_tv_nm_per_s,
            smc.control_tv_nm_per_s / sos.control_tv_nm_per_s.max(1e-12),
            smc.rms_error_deg,
            smcl.rms_error_deg
        );
    }
    for sc in ["load", "unmatched", "matched", "no-load"] {
        if let (Some(pd), Some(smc), Some(sos)) =
            (find(runs, sc, "pd"), find(runs, sc, "smc"), find(runs, sc, "sosmcc"))
        {
            let best = pd.rms_error_deg.min(smc.rms_error_deg);
            let _ = writeln!(
                md,
                "| SOSMCC keeps the error smallest ({sc}) | rms SOSMCC {:.4}°, PD {:.4}°, SMC {:.4}°: SOSMCC / best baseline = {:.2}; control TV SOSMCC / SMC = {:.3} |",
                sos.rms_error_deg,
                pd.rms_error_deg,
                smc.rms_error_deg,
                sos.rms_error_deg / best.max(1e-12),
                sos.control_tv_nm_per_s / smc.control_tv_nm_per_s.max(1e-12)
            );
        }
    }
    md.push_str(
        "\n## Figures\n\nEach figure shows (a) tracking, (b) error, (c) control input, like the paper's Figs. 3–9.\n\n",
    );
    for r in runs.iter().chain(variants) {
        let st = stem(&r.summary);
        let _ = writeln!(md, "### {} — {}\n\n![{st}]({st}.svg)\n", r.summary.scenario, r.summary.controller);
    }
    std::fs::write(dir.join("report.md"), md)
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
