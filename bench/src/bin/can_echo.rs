//! `exo-can-echo [IFACE] [--fifo PRIO] [--cpu N]`: the turnaround reference. It receives
//! SYNC (0x080) on a raw CAN socket and answers each with one 4-byte frame on 0x201 (the size
//! of exod's RPDO1), echoing SYNC's counter byte in byte 0 so the measurement can pair them,
//! and does nothing else: blocking read, one write, no allocation, no timing, no output.

use exo_bench::can::{RawCan, ANSWER_ID, SYNC_ID};
use nix::libc;

fn main() {
    let mut iface = "vcan0".to_owned();
    let mut fifo: Option<i32> = None;
    let mut cpu: Option<usize> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--fifo" => fifo = args.next().and_then(|v| v.parse().ok()),
            "--cpu" => cpu = args.next().and_then(|v| v.parse().ok()),
            "-h" | "--help" => {
                eprintln!("usage: exo-can-echo [IFACE] [--fifo PRIO] [--cpu N]");
                return;
            }
            other => iface = other.to_owned(),
        }
    }
    if let Some(c) = cpu {
        let mut set = nix::sched::CpuSet::new();
        if set.set(c).is_err() || nix::sched::sched_setaffinity(nix::unistd::Pid::from_raw(0), &set).is_err() {
            eprintln!("exo-can-echo: cannot pin to CPU {c}");
        }
    }
    if let Some(p) = fifo {
        let param = libc::sched_param { sched_priority: p };
        // SAFETY: sched_setscheduler for this thread with a valid sched_param.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            eprintln!("exo-can-echo: cannot set SCHED_FIFO {p}: {}", std::io::Error::last_os_error());
        }
    }
    let sock = match RawCan::open(&iface, &[SYNC_ID]) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("exo-can-echo: cannot open {iface}: {e}");
            std::process::exit(2);
        }
    };
    loop {
        match sock.recv() {
            Ok(f) => {
                let _ = sock.send(ANSWER_ID, &[f.data[0], 0, 0, 0]);
            }
            Err(e) => {
                eprintln!("exo-can-echo: read failed: {e}");
                std::process::exit(1);
            }
        }
    }
}
