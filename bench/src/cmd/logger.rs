//! The logger's ingest ceiling: a replay publisher (exod's state publisher QoS, numbered
//! `StateSample`s on an absolute schedule) at rising rates, one fresh `exo-logger record` per
//! rate, until the first rate at which a sample is lost (recorded < sent, or a gap the logger
//! itself reports). `logger_max_rate_hz` is the highest rate without a loss.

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

fn one_rate(logger: &Path, dir: &Path, rate: u64, seconds: f64) -> Result<Step> {
    let rdir = dir.join(format!("rate-{rate}"));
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
        ..Step::default()
    };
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

/// Run and write `<out>/logger.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal = Some(">= 20000");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("logger", &env);
    let logger = a.logger.clone().or_else(|| {
        let s = sibling_binary("exo-logger");
        s.exists().then_some(s).or_else(|| find_program("exo-logger"))
    });
    let Some(logger) = logger.filter(|p| p.exists()) else {
        out.metrics.insert(
            "logger_max_rate_hz".into(),
            Metric::missing("Hz", goal, "exo-logger is not built (clients/logger, binary exo-logger)"),
        );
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
        match one_rate(&logger, &dir, rate, a.step_seconds) {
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

#[cfg(test)]
mod tests {
    use super::number_before;

    #[test]
    fn reads_the_stopped_line() {
        let l = "exo-logger: stopped: 40000 samples, 1 events, 2 gaps, 17 lost, 0 exod restarts, 0 discontinuities in 1 file(s)";
        assert_eq!(number_before(l, "samples"), Some(40000));
        assert_eq!(number_before(l, "gaps"), Some(2));
        assert_eq!(number_before(l, "lost"), Some(17));
    }
}
