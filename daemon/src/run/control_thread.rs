//! The control thread: sleep to the absolute deadline, apply queued commands, one
//! [`ControlLoop::cycle`], account timing, hand the state sample to the bus thread. It never
//! calls iceoryx2, never formats, never locks (see the module doc of [`crate::run`]).

use super::{RunStats, Shared, WARMUP_CYCLES};
use crate::control_loop::{fault, origin_bytes, ControlLoop, EventSink, RtReply, RtRequest};
use crate::rt::alloc_count::thread_allocations;
use crate::rt::deadline::Deadlines;
use crate::rt::histogram::{Histogram, Summary};
use crate::rt::os;
use exo_drivers::Rig;
use exo_ipc_types::{Event, Percentiles, StateSample};
use rtrb::{Consumer, Producer};
use std::sync::atomic::Ordering;

struct RingSink<'a>(&'a mut Producer<Event>);
impl EventSink for RingSink<'_> {
    fn emit(&mut self, e: Event) -> bool {
        self.0.push(e).is_ok()
    }
}

fn percentiles(s: Summary) -> Percentiles {
    Percentiles { p50: s.p50, p99: s.p99, p999: s.p999, max: s.max }
}

/// The control thread's body.
#[allow(clippy::too_many_arguments)]
pub(super) fn control_thread<R: Rig>(
    mut lp: ControlLoop<R>,
    period_ns: u64,
    overrun_limit: u32,
    stop_after_ns: Option<u64>,
    no_rt: bool,
    shared: &Shared,
    mut requests: Consumer<RtRequest>,
    mut replies: Producer<RtReply>,
    mut states: Producer<StateSample>,
    mut events: Producer<Event>,
) -> RunStats {
    shared.rt_tid.store(nix::unistd::gettid().as_raw(), Ordering::Release);
    // Stack pages are mapped (and, under mlockall, locked) now, not on the first deep call.
    os::prefault_stack(256 << 10);
    let mut wake_hist = Histogram::default();
    let mut compute_hist = Histogram::default();
    let mut sample = StateSample::new();
    sample.no_rt = u8::from(no_rt);
    let mut sequence = 0u64;
    let mut alloc_base = 0u64;
    let start = os::now_ns();
    let mut deadlines = Deadlines::new(start, period_ns, overrun_limit);
    let mut stopping = false;
    loop {
        let deadline = deadlines.deadline_ns();
        os::sleep_until(deadline);
        let wake = os::now_ns();
        let late = wake.saturating_sub(deadline);
        let mut sink = RingSink(&mut events);
        while let Ok(req) = requests.pop() {
            let reply = lp.apply(&req, &mut sink);
            let _ = replies.push(reply);
        }
        let stop_now = shared.stop.load(Ordering::Relaxed) || stop_after_ns.is_some_and(|d| wake - start >= d);
        if stop_now && !stopping {
            stopping = true;
            lp.begin_stop(&mut sink, &origin_bytes("shutdown"));
        }
        // The sample's time is the cycle's scheduled start, not the wake-up: consumers (the
        // supervisor, the logger) divide by it, and a late wake is already in the timing stats.
        lp.cycle(deadline, &mut sink, &mut sample);
        let cycles = shared.rt_cycles.fetch_add(1, Ordering::Relaxed) + 1;
        if cycles == WARMUP_CYCLES {
            // The one getrusage of the loop's life, at the end of warm-up: the baseline.
            alloc_base = thread_allocations();
            shared.fault_base.store(os::thread_minor_faults(), Ordering::Release);
            shared.warm.store(true, Ordering::Release);
        }
        // Overrun accounting: every period boundary this cycle's end passed is a cycle without a
        // fresh torque (a stall of k periods counts k, all in a row); the next deadline is the
        // next boundary, no burst through the missed ones.
        let end = os::now_ns();
        if deadlines.cycle_ended(end).limit_reached {
            // Cut: raise_fault writes zero torque to the rig now, so the torque acting from the
            // next period on is zero. The sample already filled by this cycle is brought up to
            // date, so the state stream shows the fault with the torque that is really applied.
            lp.raise_fault(&mut sink, fault::OVERRUN, &origin_bytes("loop"));
            sample.fault_bits = lp.fault_bits();
            sample.mode = lp.mode().to_raw();
            for (slot, t) in sample.joints.iter_mut().zip(lp.torques()) {
                slot.torque_command = *t;
            }
        }
        if cycles > WARMUP_CYCLES {
            wake_hist.record(late);
            compute_hist.record(end - wake);
        }
        shared.consecutive_overruns.store(deadlines.consecutive(), Ordering::Release);
        let t = &mut sample.timing;
        t.cycles = cycles;
        t.overruns = deadlines.overruns();
        t.consecutive_overruns = deadlines.consecutive();
        if cycles.is_multiple_of(64) {
            t.wake_latency_ns = percentiles(wake_hist.summary());
            t.compute_ns = percentiles(compute_hist.summary());
        }
        t.allocations_in_loop = if cycles > WARMUP_CYCLES { thread_allocations() - alloc_base } else { 0 };
        sequence += 1;
        sample.sequence = sequence;
        if states.push(sample).is_err() {
            shared.lost_samples.fetch_add(1, Ordering::Relaxed);
        }
        if stopping && lp.is_idle() {
            break;
        }
    }
    let allocations = thread_allocations() - alloc_base;
    let minor_faults = os::thread_minor_faults().saturating_sub(shared.fault_base.load(Ordering::Acquire));
    // The loop is over (its figures are taken): every exit that gets here leaves the drives
    // disabled, confirmed by their statusword, and the nodes stopped.
    let shutdown = lp.rig_mut().shutdown();
    RunStats {
        cycles: shared.rt_cycles.load(Ordering::Relaxed),
        overruns: deadlines.overruns(),
        wake_latency_ns: wake_hist.summary(),
        compute_ns: compute_hist.summary(),
        allocations_in_loop: allocations,
        minor_faults_in_loop: minor_faults,
        rms_error_deg: lp.rms_error_deg(),
        lost_samples: shared.lost_samples.load(Ordering::Relaxed),
        no_rt,
        fault_bits: lp.fault_bits(),
        shutdown,
    }
}
