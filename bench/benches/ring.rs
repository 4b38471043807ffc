//! The rings between exod's control thread and its bus thread (divan).
//!
//! - `ring::push_pop`: one `StateSample` (the control thread's per-cycle record) pushed into an
//!   `rtrb` ring and popped again on the same thread: the copy in and the copy out plus the
//!   ring's bookkeeping.
//! - `ring::across_threads`: the same sample pushed on one thread and popped on another that
//!   spins on the ring, as the control and bus threads do; per sample, including the cache
//!   lines the two threads hand to each other.
//! - `reference::copy_state_sample`: one plain copy of a `StateSample`, the yardstick measured
//!   in the same run (the ring's cost in copies hardly depends on the machine's speed or load).
//!
//! `cargo bench -p exo-bench --bench ring`.

use divan::{black_box, Bencher};
use exo_ipc_types::StateSample;

fn main() {
    divan::main();
}

/// The control thread's state ring capacity (daemon/src/run/mod.rs).
const CAPACITY: usize = 4096;

mod ring {
    use super::*;

    #[divan::bench]
    fn push_pop(bencher: Bencher) {
        let (mut tx, mut rx) = rtrb::RingBuffer::<StateSample>::new(CAPACITY);
        let sample = StateSample::default();
        bencher.bench_local(|| {
            let _ = tx.push(black_box(sample));
            black_box(rx.pop().ok())
        });
    }

    /// Samples per measured iteration of the two-thread run.
    const BATCH: usize = 1024;

    #[divan::bench(sample_count = 100)]
    fn across_threads(bencher: Bencher) {
        let (mut tx, mut rx) = rtrb::RingBuffer::<StateSample>::new(CAPACITY);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let consumer = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut n = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    if let Ok(s) = rx.pop() {
                        n = n.wrapping_add(black_box(s).sequence);
                    }
                }
                n
            })
        };
        let sample = StateSample::default();
        bencher.counter(divan::counter::ItemsCount::new(BATCH)).bench_local(|| {
            for _ in 0..BATCH {
                while tx.push(black_box(sample)).is_err() {
                    std::hint::spin_loop();
                }
            }
        });
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        black_box(consumer.join().unwrap());
    }
}

mod reference {
    use super::*;

    #[divan::bench]
    fn copy_state_sample(bencher: Bencher) {
        let sample = StateSample::default();
        bencher.bench_local(|| black_box(black_box(sample)));
    }
}
