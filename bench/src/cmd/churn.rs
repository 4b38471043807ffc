//! exod's loop wake-up p99.9 while subscriber processes attach to and detach from
//! `exo/state` ten times a second, against the same with none.
//!
//! The runs alternate (off, on, off, on, ...: `rounds` pairs) so that a drift of the machine's
//! load over the minute does not land on one side; the ratio is the geometric mean of the
//! churn runs' p99.9 over the geometric mean of the quiet runs'. Each churn client
//! (`exo-bench churn-client`) keeps one iceoryx2 node and, `hz` times a second, creates a
//! state subscriber with a 4096-sample buffer (the logger's, the most expensive connection for
//! exod's publisher to set up and tear down), drains it for half the period, and drops it.

use super::{have_rt, wait_timeout, Common};
use anyhow::{Context, Result};
use exo_bench::env::Environment;
use exo_bench::exod::{bench_domain, write_config, ConfigEdit, ExodRun, ExodStats};
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{geomean, ratio, round3};
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::domain::Domain;
use serde_json::json;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `exo-bench churn`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Seconds per exod run.
    #[arg(long, env = "CHURN_SECONDS", default_value_t = 6.0)]
    pub seconds: f64,
    /// Pairs of (quiet, churn) runs.
    #[arg(long, env = "CHURN_ROUNDS", default_value_t = 2)]
    pub rounds: usize,
    /// Subscriber processes.
    #[arg(long, env = "CHURN_CLIENTS", default_value_t = 3)]
    pub clients: usize,
    /// Attach/detach cycles per second per process.
    #[arg(long, env = "CHURN_HZ", default_value_t = 10.0)]
    pub hz: f64,
    /// Buffer of each subscriber, samples.
    #[arg(long, default_value_t = 4096)]
    pub buffer: usize,
}

/// `exo-bench churn-client`.
#[derive(clap::Args, Debug, Clone)]
pub struct ClientArgs {
    /// Service prefix.
    #[arg(long)]
    pub prefix: String,
    /// exod's runtime directory.
    #[arg(long)]
    pub runtime_dir: PathBuf,
    /// Attach/detach cycles per second.
    #[arg(long, default_value_t = 10.0)]
    pub hz: f64,
    /// Stop after this many seconds (or at SIGINT/SIGTERM, which end the process).
    #[arg(long)]
    pub seconds: f64,
    /// Subscriber buffer, samples.
    #[arg(long, default_value_t = 4096)]
    pub buffer: usize,
    /// A number for the node name.
    #[arg(long, default_value_t = 0)]
    pub id: usize,
}

/// One attaching/detaching process.
pub fn client(a: &ClientArgs) -> Result<()> {
    bus::init_logging();
    let domain = Domain::new(&a.runtime_dir, Namespace::new(a.prefix.clone())?)?;
    let ns = domain.ns();
    let node = bus::create_node(&format!("exo-bench-churn-{}", a.id), &domain)?;
    let period = Duration::from_secs_f64(1.0 / a.hz.max(0.1));
    let end = Instant::now() + Duration::from_secs_f64(a.seconds);
    let (mut attached, mut received, mut failed) = (0u64, 0u64, 0u64);
    let mut next = Instant::now();
    while Instant::now() < end {
        match bus::open_state_subscriber(&node, ns, a.buffer) {
            Ok(sub) => {
                attached += 1;
                let detach_at = next + period / 2;
                while Instant::now() < detach_at {
                    while let Ok(Some(_)) = sub.receive() {
                        received += 1;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            Err(_) => failed += 1,
        }
        next += period;
        super::sleep_until(next);
    }
    println!("churn-client {}: {attached} attach/detach cycles, {received} samples, {failed} failed opens", a.id);
    Ok(())
}

fn exod_run(c: &Common, a: &Args, label: &str, churn: bool) -> Result<Served> {
    let (run, domain, dir) = alternation_run(c, "churn", label, a.seconds)?;
    let exod = run.spawn()?;
    let mut clients = Vec::new();
    if churn {
        // Let exod's warm-up (200 cycles) pass before the first attach.
        std::thread::sleep(Duration::from_millis(300));
        for i in 0..a.clients {
            let log = dir.join(format!("{label}.client{i}.log"));
            let child = Command::new(std::env::current_exe()?)
                .arg("churn-client")
                .arg("--prefix")
                .arg(domain.ns().prefix())
                .arg("--runtime-dir")
                .arg(domain.runtime_dir())
                .arg("--hz")
                .arg(a.hz.to_string())
                .arg("--seconds")
                .arg((a.seconds + 1.0).to_string())
                .arg("--buffer")
                .arg(a.buffer.to_string())
                .arg("--id")
                .arg(i.to_string())
                .stdin(Stdio::null())
                .stdout(std::fs::File::create(&log)?)
                .stderr(Stdio::null())
                .spawn()
                .context("cannot start a churn client")?;
            clients.push((child, log));
        }
    }
    let stats = run.finish(exod);
    let mut reports = Vec::new();
    for (mut child, log) in clients {
        let _ = wait_timeout(&mut child, Duration::from_secs(5));
        reports.push(std::fs::read_to_string(&log).unwrap_or_default().trim().to_owned());
    }
    Ok((stats?, reports))
}

/// What one exod run of an alternation gives: its statistics and the lines its clients printed.
pub type Served = (ExodStats, Vec<String>);

/// The runs of an alternation and their p99.9 wake-up latencies, ns.
pub struct Alternation {
    /// The quiet runs' p99.9.
    pub off: Vec<f64>,
    /// The runs with the clients.
    pub on: Vec<f64>,
    /// Every run: label, whether served, statistics, the clients' lines.
    pub runs: Vec<serde_json::Value>,
    /// The runs that failed.
    pub errors: Vec<String>,
}

impl Alternation {
    /// The geometric mean of the runs with clients' p99.9 over the quiet runs', against `goal`
    /// (null with the failures if there is no complete pair).
    pub fn ratio_metric(&self, goal: Option<&str>) -> Metric {
        let r = ratio(geomean(&self.on), geomean(&self.off)).map(round3);
        let why = if self.errors.is_empty() { "no complete pair of runs".to_owned() } else { self.errors.join("; ") };
        Metric::maybe(r, "ratio", goal, &why)
    }
}

/// One exod run of harness `harness` in a domain of its own (keep the domain while it runs),
/// its files in `<out>/<harness>/<label>.*`: the run, the domain, that directory.
pub fn alternation_run(c: &Common, harness: &str, label: &str, seconds: f64) -> Result<(ExodRun, Domain, PathBuf)> {
    let dir = c.scratch(harness)?;
    let domain = bench_domain(&format!("{harness}-{label}"));
    let cfg = dir.join(format!("{label}.toml"));
    write_config(&c.base_config, &ConfigEdit::in_domain(&domain), &cfg)?;
    let run = ExodRun {
        bin: c.exod.clone(),
        config: cfg,
        duration_s: seconds,
        stats: dir.join(format!("{label}.stats.json")),
        log: dir.join(format!("{label}.exod.log")),
        no_rt: !have_rt(),
    };
    Ok((run, domain, dir))
}

/// `rounds` pairs of exod runs, quiet then with clients (`run_one(label, with_clients)`), so
/// that a drift of the machine's load does not land on one side; each printed as `{name}: ...`.
pub fn alternate(name: &str, rounds: usize, mut run_one: impl FnMut(&str, bool) -> Result<Served>) -> Alternation {
    let mut alt = Alternation { off: Vec::new(), on: Vec::new(), runs: Vec::new(), errors: Vec::new() };
    for r in 0..rounds.max(1) {
        for on in [false, true] {
            let label = format!("{}{}", if on { "on" } else { "off" }, r + 1);
            match run_one(&label, on) {
                Ok((s, clients)) => {
                    println!(
                        "{name}: {label:<5} wake p50/p99/p99.9/max {}/{}/{}/{} ns, overruns {}, allocations {}, minor faults {}",
                        s.wake_latency_ns.p50,
                        s.wake_latency_ns.p99,
                        s.wake_latency_ns.p999,
                        s.wake_latency_ns.max,
                        s.overruns,
                        s.allocations_in_loop,
                        s.minor_faults_in_loop
                    );
                    for line in &clients {
                        println!("{name}:         {line}");
                    }
                    (if on { &mut alt.on } else { &mut alt.off }).push(s.wake_latency_ns.p999 as f64);
                    alt.runs.push(json!({ "label": label, "clients_on": on, "stats": s, "clients": clients }));
                }
                Err(e) => {
                    println!("{name}: {label}: failed: {e:#}");
                    alt.errors.push(format!("{label}: {e:#}"));
                }
            }
        }
    }
    alt
}

/// Run the comparison and write `<out>/churn.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal = Some("<= 1.05");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("churn", &env);
    let Alternation { off, on, runs, errors } =
        alternate("churn", a.rounds, |label, churn| exod_run(c, a, label, churn));
    env.finish();
    out.env = serde_json::to_value(&env)?;
    let r = ratio(geomean(&on), geomean(&off)).map(round3);
    let why = if errors.is_empty() { "no complete pair of runs".to_owned() } else { errors.join("; ") };
    out.metrics.insert("subscriber_churn_ratio_p999".into(), Metric::maybe(r, "ratio", goal, &why));
    out.details = json!({
        "seconds_per_run": a.seconds,
        "rounds": a.rounds,
        "clients": a.clients,
        "attach_detach_hz_per_client": a.hz,
        "subscriber_buffer": a.buffer,
        "p999_off_ns": off,
        "quiet_runs_spread": ratio(off.iter().copied().reduce(f64::max), off.iter().copied().reduce(f64::min)).map(round3),
        "p999_on_ns": on,
        "runs": runs,
        "errors": errors,
        "rt": have_rt(),
    });
    out.write(&c.out("churn.json"))?;
    out.print();
    Ok(())
}

/// A client binary `name` beside exod, started with `args` (its stderr to `log`), and the
/// address it prints on its first stdout line after `scheme` (e.g. `"ws://"`).
pub fn client_beside_exod(
    c: &Common,
    name: &str,
    args: &[std::ffi::OsString],
    log: PathBuf,
    scheme: &str,
) -> Result<(std::process::Child, String)> {
    use std::io::BufRead;
    let bin = c.exod.with_file_name(name);
    let mut child = Command::new(&bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log)?)
        .spawn()
        .with_context(|| format!("cannot start {} (cargo build -p {name})", bin.display()))?;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().context("stdout")?).read_line(&mut line)?;
    match line.split(scheme).nth(1).and_then(|r| r.split_whitespace().next()) {
        Some(addr) => Ok((child, addr.to_owned())),
        None => anyhow::bail!("{name} did not say where it listens: {line:?}"),
    }
}

/// SIGTERM to a client of [`client_beside_exod`], waited for (5 s at most).
pub fn stop_client(child: &mut std::process::Child) {
    let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGTERM);
    let _ = wait_timeout(child, Duration::from_secs(5));
}

/// A served-against-quiet comparison (`rounds` pairs of `seconds` each, see [`alternate`]) as
/// `<out>/<name>.json` with the metric `metric`: the served runs' p99.9 over the quiet runs'.
pub fn compare(
    c: &Common,
    name: &str,
    metric: &str,
    (seconds, rounds): (f64, usize),
    run_one: impl FnMut(&str, bool) -> Result<Served>,
) -> Result<()> {
    let goal = Some("<= 1.05");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new(name, &env);
    let alt = alternate(name, rounds, run_one);
    env.finish();
    out.env = serde_json::to_value(&env)?;
    out.metrics.insert(metric.into(), alt.ratio_metric(goal));
    out.details = json!({
        "seconds_per_run": seconds,
        "rounds": rounds,
        "p999_off_ns": alt.off,
        "p999_on_ns": alt.on,
        "runs": alt.runs,
        "errors": alt.errors,
        "rt": have_rt(),
    });
    out.write(&c.out(&format!("{name}.json")))?;
    out.print();
    Ok(())
}
