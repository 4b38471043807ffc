//! The logger's ingest ceiling: a replay publisher (exod's state publisher QoS, numbered
//! `StateSample`s on an absolute schedule) at rising rates, one fresh `exo-logger record` per
//! rate, until the first rate at which a sample is lost (recorded < sent, or a gap the logger
//! itself reports). `logger_max_rate_hz` is the highest rate without a loss.
//!
//! `logger-fsync`: the cost of the durability policy at 1 kHz, the same replay with `--fsync
//! off`, `1000` and `chunk`, one after the other in the same run: the logger's CPU time (as a
//! ratio to `off`), the fdatasyncs its sync thread did (count, mean, max) and the share of the
//! time that thread spent in them; `logger_power_loss_window_ms` is the chunk interval plus two
//! of the longest fdatasync of `chunk` (docs/clients.md, "Power loss").

use super::{find_program, sibling_binary, stop_child, Common};
use anyhow::{bail, Context, Result};
use exo_bench::env::Environment;
use exo_bench::exod::bench_domain;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_ipc_types::bus::{self, UpdateConnections};
use exo_ipc_types::domain::{new_session_id, Holder};
use exo_ipc_types::StateSample;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `exo-bench logger`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The logger binary (default: exo-logger next to this binary).
    #[arg(long, env = "EXO_LOGGER_BIN")]
    pub logger: Option<PathBuf>,
    /// Rates to try, Hz, in order.
    #[arg(
        long,
        env = "LOGGER_RATES",
        value_delimiter = ',',
        default_value = "1000,2000,5000,10000,20000,30000,50000,75000,100000,150000,200000,300000,500000"
    )]
    pub rates: Vec<u64>,
    /// Seconds of publishing per rate.
    #[arg(long, env = "LOGGER_STEP_SECONDS", default_value_t = 2.0)]
    pub step_seconds: f64,
}

#[derive(Debug, Default, Clone, serde::Serialize)]
struct Step {
    rate_hz: u64,
    sent: u64,
    achieved_hz: f64,
    recorded: Option<u64>,
    logger_gaps: Option<u64>,
    logger_lost: Option<u64>,
    verify_lost: Option<u64>,
    verify_sequence_missing: Option<u64>,
    lost: Option<u64>,
    file: Option<PathBuf>,
    /// The logger's CPU time (user + system) while the replay ran, s.
    cpu_s: Option<f64>,
    /// Its `fsync …` line: fdatasyncs, mean and max duration, ms.
    fsyncs: Option<u64>,
    fsync_mean_ms: Option<f64>,
    fsync_max_ms: Option<f64>,
    wall_s: f64,
}

/// CPU time (user + system) of process `pid` so far, s (from /proc, in clock ticks).
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { nix::libc::sysconf(nix::libc::_SC_CLK_TCK) };
    (hz > 0).then(|| ticks as f64 / hz as f64)
}

/// `"exo-logger: fsync chunk: 46 fdatasyncs, mean 2.99 ms, max 12.42 ms; …"` → (46, 2.99, 12.42).
fn fsync_figures(line: &str) -> Option<(u64, f64, f64)> {
    let (_, rest) = line.split_once(": fsync ")?;
    let (_, rest) = rest.split_once(": ")?;
    let mut parts = rest.split(',').map(str::trim);
    let count = parts.next()?.strip_suffix(" fdatasyncs")?.parse().ok()?;
    let mean = parts.next()?.strip_prefix("mean ")?.split(' ').next()?.parse().ok()?;
    let max = parts.next()?.strip_prefix("max ")?.split(' ').next()?.parse().ok()?;
    Some((count, mean, max))
}

/// `"…: 123 samples, 0 events, 0 gaps, 0 lost, …"` → the number before `what`.
fn number_before(line: &str, what: &str) -> Option<u64> {
    line.split(',').find_map(|part| {
        let part = part.trim();
        let (n, rest) = part.rsplit_once(' ').map(|(a, b)| (a.rsplit(' ').next().unwrap_or(a), b))?;
        (rest == what).then(|| n.parse().ok()).flatten()
    })
}

fn wait_for_text(path: &Path, needle: &str, timeout: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < timeout {
        if std::fs::read_to_string(path).is_ok_and(|s| s.contains(needle)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

fn one_rate(logger: &Path, dir: &Path, rate: u64, seconds: f64, extra: &[&str]) -> Result<Step> {
    let rdir = dir.join(format!("rate-{rate}{}", extra.join("")));
    let _ = std::fs::remove_dir_all(&rdir);
    std::fs::create_dir_all(&rdir)?;
    // This process plays exod: it holds the prefix lock and stamps its session, which is what
    // the logger admits.
    let domain = bench_domain(&format!("logger{rate}"));
    domain.prepare()?;
    let session = new_session_id();
    let _lock = domain.lock_prefix(&Holder::this_process(session))?;
    let node = bus::create_node("exo-bench-replay", &domain)?;
    let publisher = bus::open_state_publisher(&node, domain.ns())?;
    let log = rdir.join("exo-logger.log");
    let mut child = Command::new(logger)
        .arg("record")
        .arg("--dir")
        .arg(rdir.join("files"))
        .arg("--prefix")
        .arg(domain.ns().prefix())
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .args(extra)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(rdir.join("exo-logger.stdout"))?)
        .stderr(std::fs::File::create(&log)?)
        .spawn()
        .with_context(|| format!("cannot start {}", logger.display()))?;
    if !wait_for_text(&log, "recording", Duration::from_secs(15)) {
        stop_child(&mut child, Duration::from_secs(3));
        bail!("exo-logger did not report `recording` within 15 s (see {})", log.display());
    }
    let _ = publisher.update_connections();
    let cpu0 = cpu_seconds(child.id());
    let mut sample = StateSample::new();
    sample.joint_count = 1;
    sample.session = session;
    let n = (rate as f64 * seconds).round() as u64;
    let period_ns = 1e9 / rate as f64;
    let t0 = Instant::now();
    let mut sent = 0u64;
    for i in 0..n {
        let due = Duration::from_nanos((i as f64 * period_ns) as u64);
        loop {
            let el = t0.elapsed();
            if el >= due {
                break;
            }
            if due - el > Duration::from_micros(300) {
                std::thread::sleep(due - el - Duration::from_micros(200));
            } else {
                std::hint::spin_loop();
            }
        }
        sample.sequence = i + 1;
        sample.cycle = i;
        sample.monotonic_ns = super::monotonic_ns();
        if publisher.send_copy(sample).is_ok() {
            sent += 1;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    let cpu = cpu_seconds(child.id()).zip(cpu0).map(|(b, a)| b - a);
    stop_child_term(&mut child, Duration::from_secs(20));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let stopped = text.lines().find(|l| l.contains("stopped:"));
    let file = text
        .lines()
        .filter_map(|l| l.split_once("wrote ").map(|(_, f)| PathBuf::from(f.trim())))
        .rfind(|p| p.extension().is_some_and(|e| e == "mcap"));
    let mut step = Step {
        rate_hz: rate,
        sent,
        achieved_hz: sent as f64 / wall.max(1e-9),
        recorded: stopped.and_then(|l| number_before(l, "samples")),
        logger_gaps: stopped.and_then(|l| number_before(l, "gaps")),
        logger_lost: stopped.and_then(|l| number_before(l, "lost")),
        file: file.clone(),
        cpu_s: cpu,
        wall_s: wall,
        ..Step::default()
    };
    if let Some((n, mean, max)) = text.lines().find_map(fsync_figures) {
        (step.fsyncs, step.fsync_mean_ms, step.fsync_max_ms) = (Some(n), Some(mean), Some(max));
    }
    if let Some(f) = &file {
        if let Ok(o) = Command::new(logger).arg("verify").arg(f).stdin(Stdio::null()).output() {
            let v = String::from_utf8_lossy(&o.stdout);
            std::fs::write(rdir.join("verify.txt"), v.as_bytes())?;
            step.verify_lost =
                v.lines().find_map(|l| l.strip_prefix("lost samples:")).and_then(|x| x.trim().parse().ok());
            step.verify_sequence_missing = v
                .lines()
                .find_map(|l| l.strip_prefix("sequence check:"))
                .and_then(|x| x.split(',').nth(1)?.split_whitespace().next()?.parse().ok());
        }
    }
    // Lost = the worst of what the publisher and the logger's own accounting say.
    // The recordings are only needed for `verify`: do not keep gigabytes of zeros.
    let _ = std::fs::remove_dir_all(rdir.join("files"));
    step.lost = step.recorded.map(|r| {
        [Some(sent.saturating_sub(r)), step.logger_lost, step.verify_lost, step.verify_sequence_missing]
            .into_iter()
            .flatten()
            .max()
            .unwrap_or(0)
    });
    Ok(step)
}

/// SIGTERM (the logger finishes its file on it), then SIGKILL after `grace`.
fn stop_child_term(child: &mut std::process::Child, grace: Duration) {
    use nix::sys::signal::{kill, Signal};
    let _ = kill(nix::unistd::Pid::from_raw(child.id() as i32), Signal::SIGTERM);
    let _ = super::wait_timeout(child, grace);
}

fn find_logger(given: &Option<PathBuf>) -> Option<PathBuf> {
    given
        .clone()
        .or_else(|| {
            let s = sibling_binary("exo-logger");
            s.exists().then_some(s).or_else(|| find_program("exo-logger"))
        })
        .filter(|p| p.exists())
}

const NOT_BUILT: &str = "exo-logger is not built (clients/logger, binary exo-logger)";

/// Run and write `<out>/logger.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal = Some(">= 20000");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("logger", &env);
    let Some(logger) = find_logger(&a.logger) else {
        out.metrics.insert("logger_max_rate_hz".into(), Metric::missing("Hz", goal, NOT_BUILT));
        out.write(&c.out("logger.json"))?;
        out.print();
        return Ok(());
    };
    let dir = c.scratch("logger")?;
    bus::init_logging();
    let mut steps = Vec::new();
    let mut best: Option<u64> = None;
    let mut first_loss: Option<u64> = None;
    let mut error = None;
    let mut publisher_limit: Option<u64> = None;
    for &rate in &a.rates {
        match one_rate(&logger, &dir, rate, a.step_seconds, &[]) {
            Ok(s) => {
                println!(
                    "logger: {rate:>7} Hz: sent {} (achieved {:.0} Hz), recorded {}, lost {}",
                    s.sent,
                    s.achieved_hz,
                    s.recorded.map_or("?".into(), |v| v.to_string()),
                    s.lost.map_or("?".into(), |v| v.to_string())
                );
                let lost = s.lost;
                let achieved = s.achieved_hz;
                let too_slow = achieved < 0.95 * rate as f64;
                steps.push(s);
                if too_slow && lost == Some(0) {
                    // The logger took everything the publisher managed to send.
                    best = Some(best.unwrap_or(0).max(achieved as u64));
                    publisher_limit = Some(rate);
                    break;
                }
                match lost {
                    Some(0) => best = Some(rate),
                    Some(_) => {
                        first_loss = Some(rate);
                        break;
                    }
                    None => {
                        error = Some(format!("could not read the logger's sample count at {rate} Hz"));
                        break;
                    }
                }
            }
            Err(e) => {
                println!("logger: {rate} Hz: failed: {e:#}");
                error = Some(format!("{rate} Hz: {e:#}"));
                break;
            }
        }
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let mut m = match (best, first_loss) {
        (Some(b), _) => Metric::value(b as f64, "Hz", goal),
        (None, Some(r)) => Metric {
            reason: Some(format!("lost samples already at the first rate, {r} Hz")),
            ..Metric::value(0.0, "Hz", goal)
        },
        (None, None) => Metric::missing("Hz", goal, error.as_deref().unwrap_or("no rate completed")),
    };
    if m.value.is_some() && m.reason.is_none() {
        m.reason = Some(match first_loss {
            Some(r) => format!("first loss at {r} Hz"),
            None => format!(
                "no loss up to the highest rate tried ({} Hz): a lower bound",
                a.rates.last().copied().unwrap_or(0)
            ),
        });
        if let Some(e) = &error {
            m.reason = Some(format!("{}; then: {e}", m.reason.clone().unwrap_or_default()));
        }
    }
    out.metrics.insert("logger_max_rate_hz".into(), m);
    out.details = json!({
        "logger": logger,
        "step_seconds": a.step_seconds,
        "steps": steps,
        "first_loss_hz": first_loss,
        "publisher_could_not_reach_hz": publisher_limit,
        "error": error,
    });
    out.write(&c.out("logger.json"))?;
    out.print();
    Ok(())
}

/// `exo-bench logger-fsync`.
#[derive(clap::Args, Debug, Clone)]
pub struct FsyncArgs {
    /// The logger binary (default: exo-logger next to this binary).
    #[arg(long, env = "EXO_LOGGER_BIN")]
    pub logger: Option<PathBuf>,
    /// The replay rate, Hz (exod's).
    #[arg(long, env = "FSYNC_RATE", default_value_t = 1000)]
    pub rate: u64,
    /// Seconds of replay per policy.
    #[arg(long, env = "FSYNC_SECONDS", default_value_t = 20.0)]
    pub seconds: f64,
}

/// The chunk interval the logger runs with (its default, `--chunk-ms`).
const CHUNK_MS: f64 = 100.0;

/// Run and write `<out>/logger-fsync.json`.
pub fn run_fsync(c: &Common, a: &FsyncArgs) -> Result<()> {
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("logger-fsync", &env);
    let keys =
        [("logger_fsync_cpu_ratio", "ratio"), ("logger_fsync_max_ms", "ms"), ("logger_power_loss_window_ms", "ms")];
    let Some(logger) = find_logger(&a.logger) else {
        for (k, unit) in keys {
            out.metrics.insert(k.into(), Metric::missing(unit, None, NOT_BUILT));
        }
        out.write(&c.out("logger-fsync.json"))?;
        out.print();
        return Ok(());
    };
    let dir = c.scratch("logger-fsync")?;
    bus::init_logging();
    let mut steps = Vec::new();
    for policy in ["off", "1000", "chunk"] {
        let s = one_rate(&logger, &dir, a.rate, a.seconds, &["--fsync", policy])?;
        println!(
            "logger-fsync: --fsync {policy:>5}: cpu {} s, {} fdatasyncs, mean {} ms, max {} ms, lost {}",
            s.cpu_s.map_or("?".into(), |v| format!("{v:.2}")),
            s.fsyncs.map_or("?".into(), |v| v.to_string()),
            s.fsync_mean_ms.map_or("?".into(), |v| format!("{v:.2}")),
            s.fsync_max_ms.map_or("?".into(), |v| format!("{v:.2}")),
            s.lost.map_or("?".into(), |v| v.to_string())
        );
        steps.push((policy, s));
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let cpu = |p: &str| steps.iter().find(|(q, _)| *q == p).and_then(|(_, s)| s.cpu_s);
    let chunk = &steps[2].1;
    let ratio = match (cpu("chunk"), cpu("off")) {
        (Some(c), Some(o)) if o > 0.0 => Metric::value(c / o, "ratio", None),
        _ => Metric::missing("ratio", None, "the logger's CPU time could not be read from /proc"),
    };
    out.metrics.insert("logger_fsync_cpu_ratio".into(), ratio);
    let max = chunk.fsync_max_ms.filter(|_| chunk.fsyncs.unwrap_or(0) > 0);
    out.metrics.insert(
        "logger_fsync_max_ms".into(),
        max.map_or_else(
            || Metric::missing("ms", None, "no fdatasync reported with --fsync chunk"),
            |m| Metric::value(m, "ms", None),
        ),
    );
    out.metrics.insert(
        "logger_power_loss_window_ms".into(),
        max.map_or_else(
            || Metric::missing("ms", None, "no fdatasync reported with --fsync chunk"),
            |m| Metric::value(CHUNK_MS + 2.0 * m, "ms", None),
        ),
    );
    let syncing: Vec<_> = steps
        .iter()
        .map(|(p, s)| {
            let share = s.fsyncs.zip(s.fsync_mean_ms).map(|(n, m)| n as f64 * m / 1e3 / s.wall_s.max(1e-9));
            json!({ "policy": p, "share_of_time_the_sync_thread_is_in_fdatasync": share })
        })
        .collect();
    out.details = json!({
        "logger": logger,
        "rate_hz": a.rate,
        "seconds": a.seconds,
        "chunk_ms": CHUNK_MS,
        "steps": steps.iter().map(|(p, s)| json!({ "policy": p, "step": s })).collect::<Vec<_>>(),
        "syncing": syncing,
    });
    out.write(&c.out("logger-fsync.json"))?;
    out.print();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{fsync_figures, number_before};

    #[test]
    fn reads_the_fsync_line() {
        let l = "exo-logger: fsync chunk: 46 fdatasyncs, mean 2.99 ms, max 12.42 ms; 0 degraded period(s), 0 records dropped";
        assert_eq!(fsync_figures(l), Some((46, 2.99, 12.42)));
        assert_eq!(fsync_figures("exo-logger: stopped: 1 samples"), None);
    }

    #[test]
    fn reads_the_stopped_line() {
        let l = "exo-logger: stopped: 40000 samples, 1 events, 2 gaps, 17 lost, 0 exod restarts, 0 discontinuities in 1 file(s)";
        assert_eq!(number_before(l, "samples"), Some(40000));
        assert_eq!(number_before(l, "gaps"), Some(2));
        assert_eq!(number_before(l, "lost"), Some(17));
    }
}
