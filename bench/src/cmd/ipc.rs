//! `exo/state` publish→receive latency: iceoryx2 (through `exo_ipc_types::bus`, exod's own
//! QoS) against a Unix datagram socket carrying the same payload (a whole `StateSample`).
//! iceoryx2 twice: loaned in place (`loan_uninit`, the payload written once into shared
//! memory, `send`: what exod's bus thread does) and `send_copy` (iceoryx2's copying call), so
//! that the cost of the copy itself is measured against the rest of iceoryx2's publish path.
//!
//! Same placement for both: the publisher is this process's main thread (pinned to one CPU,
//! SCHED_FIFO 10 as root), the receiver is a child process (`exo-bench ipc-sub`, pinned to the
//! other CPU, ordinary scheduling) that busy-polls the transport under test (`receive()` / non-blocking `recv`). Same run, same
//! number of samples: the transports alternate in blocks (the first pair is warm-up), the
//! publisher sends one sample every `gap_us` and waits for the receiver to acknowledge each
//! block on its stdout before switching, so that one transport's backlog can never be read as
//! the other's latency. Latency = CLOCK_MONOTONIC at receipt − CLOCK_MONOTONIC just before
//! `send_copy` / `send`, carried in the sample's `monotonic_ns`.

use super::{have_rt, monotonic_ns, pin_to_cpu, set_fifo, Common};
use anyhow::{bail, Context, Result};
use exo_bench::env::Environment;
use exo_bench::metric::{HarnessOutput, Metric};
use exo_bench::stats::{percentiles, ratio, round3};
use exo_ipc_types::bus::{self, Namespace};
use exo_ipc_types::domain::Domain;
use exo_ipc_types::StateSample;
use serde_json::json;
use std::io::{BufRead, BufReader, Write};
use std::mem::{offset_of, size_of};
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `exo-bench ipc`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Samples measured per transport (after warm-up).
    #[arg(long, env = "IPC_SAMPLES", default_value_t = 10_000)]
    pub samples: usize,
    /// Samples per block (the transports alternate block by block).
    #[arg(long, env = "IPC_BLOCK", default_value_t = 500)]
    pub block: usize,
    /// Pause between two samples, µs.
    #[arg(long, env = "IPC_GAP_US", default_value_t = 100)]
    pub gap_us: u64,
    /// Do not pin the publisher and the receiver to CPUs 0 and 1.
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO priority of the publisher (0: ordinary scheduling), so that it is not
    /// preempted between its timestamp and its send. The busy-polling receiver stays
    /// SCHED_OTHER: at SCHED_FIFO the kernel's RT throttling (950 ms per second) would stall
    /// it for 50 ms every second.
    #[arg(long, env = "IPC_FIFO", default_value_t = 10)]
    pub fifo: i32,
}

/// `exo-bench ipc-sub` (started by `ipc`).
#[derive(clap::Args, Debug, Clone)]
pub struct SubArgs {
    /// Service prefix.
    #[arg(long)]
    pub prefix: String,
    /// The publisher's runtime directory.
    #[arg(long)]
    pub runtime_dir: PathBuf,
    /// Path of the Unix datagram socket to bind.
    #[arg(long)]
    pub uds: PathBuf,
    /// Blocks to expect (block k: transport k % 3, iceoryx2 send_copy, the socket, iceoryx2 loan).
    #[arg(long)]
    pub blocks: usize,
    /// Samples per block.
    #[arg(long)]
    pub block: usize,
    /// Pin to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (0: none).
    #[arg(long, default_value_t = 0)]
    pub fifo: i32,
    /// Subscriber buffer, samples (large enough that a descheduled receiver loses nothing).
    #[arg(long, default_value_t = 1024)]
    pub buffer: usize,
    /// Write the latencies here (JSON).
    #[arg(long)]
    pub out: PathBuf,
}

const IOX: usize = 0;
const UDS: usize = 1;
const IOX_LOAN: usize = 2;
/// Transports, alternating block by block; the first block of each is warm-up.
const TRANSPORTS: usize = 3;
const PAYLOAD: usize = size_of::<StateSample>();

fn bytes_of(s: &StateSample) -> &[u8] {
    // SAFETY: StateSample is #[repr(C)], Copy, made of integers and floats with every padding
    // byte an explicit `reserved*` field (pinned by ipc-types' layout tests), so all
    // PAYLOAD bytes are initialised; the slice borrows `s`.
    unsafe { std::slice::from_raw_parts((s as *const StateSample).cast::<u8>(), PAYLOAD) }
}

fn u64_at(buf: &[u8], offset: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[offset..offset + 8]);
    u64::from_ne_bytes(b)
}

/// The receiving process.
pub fn sub(a: &SubArgs) -> Result<()> {
    if let Some(cpu) = a.cpu {
        pin_to_cpu(cpu)?;
    }
    if a.fifo > 0 {
        set_fifo(a.fifo)?;
    }
    bus::init_logging();
    let domain = Domain::new(&a.runtime_dir, Namespace::new(a.prefix.clone())?)?;
    let node = bus::create_node("exo-bench-ipc-sub", &domain)?;
    let subscriber = bus::open_state_subscriber(&node, domain.ns(), a.buffer)?;
    let _ = std::fs::remove_file(&a.uds);
    let sock = UnixDatagram::bind(&a.uds).with_context(|| format!("cannot bind {}", a.uds.display()))?;
    sock.set_nonblocking(true)?;
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "ready")?;
    stdout.flush()?;
    let mut lat: [Vec<u64>; TRANSPORTS] = Default::default();
    let mut lost = [0usize; TRANSPORTS];
    let mut stale = [0usize; TRANSPORTS];
    let mut buf = [0u8; PAYLOAD + 64];
    for k in 0..a.blocks {
        let t = k % TRANSPORTS;
        let warm = k < TRANSPORTS;
        let mut got = 0usize;
        let mut last = Instant::now();
        while got < a.block {
            let seen = if t != UDS {
                match subscriber.receive() {
                    Ok(Some(s)) => {
                        let now = monotonic_ns();
                        Some((s.cycle, now.saturating_sub(s.monotonic_ns)))
                    }
                    _ => None,
                }
            } else {
                match sock.recv(&mut buf) {
                    Ok(n) if n == PAYLOAD => {
                        let now = monotonic_ns();
                        let cycle = u64_at(&buf, offset_of!(StateSample, cycle));
                        Some((cycle, now.saturating_sub(u64_at(&buf, offset_of!(StateSample, monotonic_ns)))))
                    }
                    _ => None,
                }
            };
            match seen {
                Some((block, l)) if block == k as u64 => {
                    got += 1;
                    last = Instant::now();
                    if !warm {
                        lat[t].push(l);
                    }
                }
                Some(_) => stale[t] += 1,
                None => {
                    if last.elapsed() > Duration::from_millis(500) {
                        break;
                    }
                }
            }
        }
        if !warm {
            lost[t] += a.block - got;
        }
        writeln!(stdout, "done {k} {got}")?;
        stdout.flush()?;
    }
    let json = json!({
        "iceoryx2_ns": lat[IOX],
        "iceoryx2_loan_ns": lat[IOX_LOAN],
        "uds_ns": lat[UDS],
        "lost": lost,
        "stale": stale,
    });
    std::fs::write(&a.out, serde_json::to_string(&json)?)?;
    Ok(())
}

/// Run the comparison and write `<out>/ipc.json`.
pub fn run(c: &Common, a: &Args) -> Result<()> {
    let goal = Some("<= 0.2");
    let mut env = Environment::capture(None);
    let mut out = HarnessOutput::new("ipc", &env);
    match measure(c, a, env.cpus) {
        Ok((details, iox_p50, uds_p50)) => {
            let r = ratio(iox_p50, uds_p50).map(round3);
            out.metrics.insert("ipc_ratio_vs_uds".into(), Metric::maybe(r, "ratio", goal, "no samples"));
            out.details = details;
        }
        Err(e) => {
            println!("ipc: failed: {e:#}");
            out.metrics.insert("ipc_ratio_vs_uds".into(), Metric::missing("ratio", goal, &format!("{e:#}")));
        }
    }
    env.finish();
    out.env = serde_json::to_value(&env)?;
    out.write(&c.out("ipc.json"))?;
    out.print();
    Ok(())
}

type Measured = (serde_json::Value, Option<f64>, Option<f64>);

fn measure(c: &Common, a: &Args, cpus: usize) -> Result<Measured> {
    let dir = c.scratch("ipc")?;
    let block = a.block.max(1);
    let per_transport = a.samples.div_ceil(block).max(1);
    let blocks = TRANSPORTS * (1 + per_transport);
    let domain = exo_bench::exod::bench_domain("ipc");
    let uds_path = std::env::temp_dir().join(format!("exo-bench-ipc-{}.sock", std::process::id()));
    let lat_path = dir.join("latencies.json");
    let pin = !a.no_pin && cpus >= 2;
    if pin {
        pin_to_cpu(0)?;
    }
    let fifo = if have_rt() { a.fifo } else { 0 };
    if fifo > 0 {
        set_fifo(fifo)?;
    }
    bus::init_logging();
    let node = bus::create_node("exo-bench-ipc-pub", &domain)?;
    let publisher = bus::open_state_publisher(&node, domain.ns())?;

    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.arg("ipc-sub")
        .arg("--prefix")
        .arg(domain.ns().prefix())
        .arg("--runtime-dir")
        .arg(domain.runtime_dir())
        .arg("--uds")
        .arg(&uds_path)
        .arg("--blocks")
        .arg(blocks.to_string())
        .arg("--block")
        .arg(block.to_string())
        .arg("--out")
        .arg(&lat_path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("ipc-sub.log"))?);
    if pin {
        cmd.arg("--cpu").arg("1");
    }
    let mut child = cmd.spawn()?;
    let mut lines = BufReader::new(child.stdout.take().context("no stdout")?).lines();
    match lines.next() {
        Some(Ok(l)) if l == "ready" => {}
        other => {
            let _ = child.kill();
            let _ = child.wait();
            bail!("the receiver did not start ({other:?}); see {}", dir.join("ipc-sub.log").display());
        }
    }
    let sock = UnixDatagram::unbound()?;
    sock.connect(&uds_path)?;
    let gap = Duration::from_micros(a.gap_us);
    let mut sample = StateSample::new();
    sample.joint_count = 1;
    let mut send_errors = [0u64; TRANSPORTS];
    let mut send_ns: [Vec<u64>; TRANSPORTS] = Default::default();
    for k in 0..blocks {
        let t = k % TRANSPORTS;
        for i in 0..block {
            sample.sequence = (k * block + i) as u64 + 1;
            sample.cycle = k as u64;
            let t0 = monotonic_ns();
            sample.monotonic_ns = t0;
            let ok = match t {
                IOX => publisher.send_copy(sample).is_ok(),
                IOX_LOAN => publisher.loan_uninit().is_ok_and(|s| s.write_payload(sample).send().is_ok()),
                _ => sock.send(bytes_of(&sample)).is_ok(),
            };
            if k >= TRANSPORTS {
                send_ns[t].push(monotonic_ns() - t0);
            }
            if !ok {
                send_errors[t] += 1;
            }
            std::thread::sleep(gap);
        }
        match lines.next() {
            Some(Ok(l)) if l.starts_with("done") => {}
            other => {
                let _ = child.kill();
                let _ = child.wait();
                bail!("the receiver stopped acknowledging at block {k} ({other:?})");
            }
        }
    }
    let status = child.wait()?;
    let _ = std::fs::remove_file(&uds_path);
    if !status.success() {
        bail!("the receiver exited with {status}");
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&lat_path)?)?;
    let take = |k: &str| -> Vec<u64> {
        v[k].as_array().map(|a| a.iter().filter_map(|x| x.as_u64()).collect()).unwrap_or_default()
    };
    let (mut iox, mut loan, mut uds) = (take("iceoryx2_ns"), take("iceoryx2_loan_ns"), take("uds_ns"));
    let (n_iox, n_loan, n_uds) = (iox.len(), loan.len(), uds.len());
    let p_iox = percentiles(&mut iox);
    let p_loan = percentiles(&mut loan);
    let p_uds = percentiles(&mut uds);
    println!(
        "ipc: iceoryx2 loan p50 {} ns p99 {} ns ({n_loan} samples) | iceoryx2 send_copy p50 {} ns p99 {} ns ({n_iox}) | unix datagram p50 {} ns p99 {} ns ({n_uds})",
        p_loan.p50, p_loan.p99, p_iox.p50, p_iox.p99, p_uds.p50, p_uds.p99
    );
    let some = |n: usize, x: u64| (n > 0).then_some(x as f64);
    let details = json!({
        "payload_bytes": PAYLOAD,
        "samples_per_transport": per_transport * block,
        "block": block,
        "gap_us": a.gap_us,
        "pinned": pin.then_some("publisher CPU 0, receiver CPU 1"),
        "publisher_sched_fifo_priority": (fifo > 0).then_some(fifo),
        "receiver_scheduling": "SCHED_OTHER (busy-polling)",
        "subscriber_buffer": 1024,
        "placement": "publisher: main thread of exo-bench ipc; receiver: child process exo-bench ipc-sub, busy-polling",
        "iceoryx2_loan_ns": p_loan,
        "iceoryx2_ns": p_iox,
        "uds_ns": p_uds,
        "received": { "iceoryx2_loan": n_loan, "iceoryx2": n_iox, "uds": n_uds },
        "lost": v["lost"],
        "stale": v["stale"],
        "send_errors": { "iceoryx2_loan": send_errors[IOX_LOAN], "iceoryx2": send_errors[IOX], "uds": send_errors[UDS] },
        "publisher_send_call_ns": {
            "iceoryx2_loan_write_send": percentiles(&mut send_ns[IOX_LOAN]),
            "iceoryx2_send_copy": percentiles(&mut send_ns[IOX]),
            "uds_send": percentiles(&mut send_ns[UDS]),
        },
        "ratio_p50": ratio(some(n_loan, p_loan.p50), some(n_uds, p_uds.p50)).map(round3),
        "ratio_p99": ratio(some(n_loan, p_loan.p99), some(n_uds, p_uds.p99)).map(round3),
        "send_copy_ratio_p50": ratio(some(n_iox, p_iox.p50), some(n_uds, p_uds.p50)).map(round3),
        "loan_over_send_copy_p50": ratio(some(n_loan, p_loan.p50), some(n_iox, p_iox.p50)).map(round3),
    });
    Ok((details, some(n_loan, p_loan.p50), some(n_uds, p_uds.p50)))
}
