//! No NaN or Inf leaves a controller for any finite, bounded input (proptest), and a
//! controller step allocates nothing (counting allocator).

use exo_control::controller::{AnyController, JointController, Measurement};
use exo_control::model::NominalModel;
use exo_control::pd::{CascadePd, PdGains};
use exo_control::smc::{ConventionalSmc, SmcGains};
use exo_control::sosmcc::{Sosmcc, SosmccGains};
use exo_control::surface::SurfaceGains;
use exo_control::Reference;
use proptest::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Counts allocations of the threads that opted in (tests run in parallel threads).
struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static COUNTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTED.with(|c| c.get()) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

const DT: f64 = 1e-3;

fn laws() -> [AnyController; 4] {
    let model = NominalModel::physical(2.2e-3, 114.59, 0.1088);
    let mut sos = SosmccGains::paper(2.2e-3);
    sos.model = model;
    sos.observer_unmatched = sos.observer_unmatched.scaled(20.0);
    sos.observer_matched = sos.observer_matched.scaled(40.0);
    [
        AnyController::Pd(CascadePd::new(
            PdGains { kp1: 30.0, kd1: 0.05, kp2: 200.0, kd2: 1.0, derivative_cutoff: 200.0 },
            DT,
        )),
        AnyController::Smc(ConventionalSmc::new(
            SmcGains {
                surface: SurfaceGains::from_poles(2.0, 12.0),
                k_s: 3e4,
                boundary_layer: 0.0,
                velocity_cutoff: 100.0,
                model,
            },
            DT,
        )),
        AnyController::SmcBl(ConventionalSmc::new(
            SmcGains {
                surface: SurfaceGains::from_poles(2.0, 12.0),
                k_s: 3e4,
                boundary_layer: 1e3,
                velocity_cutoff: 100.0,
                model,
            },
            DT,
        )),
        AnyController::Sosmcc(Sosmcc::new(sos, DT)),
    ]
}

proptest! {
    /// Whatever finite measurements arrive (bounded to ±1e6, wild jumps included), every
    /// law's output is finite and within the torque limit.
    #[test]
    fn output_is_always_finite_and_bounded(
        seq in proptest::collection::vec((-1e6f64..1e6, -1e6f64..1e6, -1e3f64..1e3), 1..200),
        t0 in 0.0f64..1e4,
    ) {
        let r = Reference::paper_knee();
        for law in laws() {
            let mut c = JointController::new(law, 15.0, DT, 0.2);
            c.reset(&Measurement::default(), &r.sample(t0));
            for (k, &(q, theta, tau)) in seq.iter().enumerate() {
                let out = c.step(&Measurement { q, theta, torque_applied: tau }, &r.sample(t0 + k as f64 * DT));
                prop_assert!(out.torque.is_finite() && out.torque.abs() <= 15.0, "{:?} gave {}", law.kind(), out.torque);
            }
        }
    }
}

/// Non-finite measurements are survived too: zero torque, flagged, then normal operation.
#[test]
fn non_finite_measurement_gives_zero_torque() {
    let r = Reference::paper_knee();
    for law in laws() {
        let mut c = JointController::new(law, 15.0, DT, 0.2);
        c.reset(&Measurement::default(), &r.sample(0.0));
        for (k, m) in [
            Measurement { q: f64::NAN, theta: 0.0, torque_applied: 0.0 },
            Measurement { q: 0.0, theta: f64::INFINITY, torque_applied: 0.0 },
            Measurement { q: 0.0, theta: 0.0, torque_applied: f64::NEG_INFINITY },
        ]
        .into_iter()
        .enumerate()
        {
            let out = c.step(&m, &r.sample(0.001 * (k + 1) as f64));
            assert_eq!(out.torque, 0.0, "{:?}, {m:?}: zero torque", law.kind());
            assert!(out.non_finite, "{:?}, {m:?}: flagged", law.kind());
        }
        let out = c.step(&Measurement::default(), &r.sample(0.004));
        assert!(out.torque.is_finite() && !out.non_finite, "{:?}: normal operation again", law.kind());
    }
}

/// A controller step (every law, plus the reference) allocates nothing on the heap, nor does a
/// switch and the transfer it starts (every 500 steps each joint switches to the next law).
#[test]
fn step_allocates_nothing() {
    let r = Reference::paper_knee();
    let all = laws();
    let mut cs: Vec<JointController> = all.iter().map(|&l| JointController::new(l, 15.0, DT, 0.2)).collect();
    for c in &mut cs {
        c.reset(&Measurement::default(), &r.sample(0.0));
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTED.with(|c| c.set(true));
    let mut sink = 0.0;
    for k in 0..5000 {
        let t = k as f64 * DT;
        let m = Measurement { q: 0.01 * t.sin(), theta: 0.012 * t.sin(), torque_applied: 0.1 };
        for (i, c) in cs.iter_mut().enumerate() {
            if k % 500 == 250 {
                c.switch_to(all[(i + k / 500 + 1) % all.len()], &m, &r.sample(t));
            }
            sink += c.step(&m, &r.sample(t)).torque;
        }
    }
    COUNTED.with(|c| c.set(false));
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(sink.is_finite());
    // The counter itself works: a Box on this thread counts.
    COUNTED.with(|c| c.set(true));
    let b = std::hint::black_box(Box::new(1u64));
    COUNTED.with(|c| c.set(false));
    drop(b);
    assert!(ALLOCATIONS.load(Ordering::Relaxed) > after, "the counting allocator counts");
    assert_eq!(after - before, 0, "allocations during 15000 controller steps");
}

/// Switching laws live is bumpless: the torque right after the switch equals the torque the
/// old law was giving (steady and applied, so the 20 ms average of the applied torque the
/// transfer holds equals its last value), and the transfer's output stays finite.
#[test]
fn live_switch_is_bumpless() {
    let r = Reference::paper_knee();
    let [pd, _, _, sos] = laws();
    let mut c = JointController::new(pd, 15.0, DT, 0.2);
    let m = Measurement { q: 0.1, theta: 0.13, torque_applied: 0.0 };
    c.reset(&m, &r.sample(0.0));
    let mut before = 0.0;
    for _ in 0..500 {
        before = c.step(&Measurement { torque_applied: before, ..m }, &r.sample(0.0)).torque;
    }
    let m = Measurement { torque_applied: before, ..m };
    c.switch_to(sos, &m, &r.sample(0.002));
    let first = c.step(&m, &r.sample(0.002)).torque;
    assert!((first - before).abs() < 1e-6 * (1.0 + before.abs()), "before {before}, after {first}");
    let mut last = first;
    for k in 3..2000 {
        last = c.step(&Measurement { torque_applied: last, ..m }, &r.sample(k as f64 * DT)).torque;
    }
    assert!(last.is_finite());
}
