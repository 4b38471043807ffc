//! A bounded single-producer single-consumer ring of `Copy` values: the control thread's only
//! way to talk to the other threads. Push and pop are wait-free (two atomics, one copy), never
//! allocate and never block; the storage is allocated once, at creation.

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

struct Ring<T> {
    slots: Box<[UnsafeCell<MaybeUninit<T>>]>,
    mask: usize,
    head: AtomicUsize, // next to pop (consumer-owned)
    tail: AtomicUsize, // next to push (producer-owned)
}

// SAFETY: slots are accessed only by the single producer (between tail and head+cap) or the
// single consumer (between head and tail), ordered by the acquire/release pairs on head/tail.
unsafe impl<T: Send> Sync for Ring<T> {}

/// The producing end.
pub struct Producer<T> {
    ring: Arc<Ring<T>>,
}

/// The consuming end.
pub struct Consumer<T> {
    ring: Arc<Ring<T>>,
}

/// A ring holding up to `capacity` (rounded up to a power of two) values.
pub fn channel<T: Copy + Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let cap = capacity.max(2).next_power_of_two();
    let slots = (0..cap).map(|_| UnsafeCell::new(MaybeUninit::uninit())).collect();
    let ring = Arc::new(Ring { slots, mask: cap - 1, head: AtomicUsize::new(0), tail: AtomicUsize::new(0) });
    (Producer { ring: ring.clone() }, Consumer { ring })
}

impl<T: Copy + Send> Producer<T> {
    /// Append `v`; gives it back if the ring is full (the caller counts the loss).
    #[inline]
    pub fn push(&mut self, v: T) -> Result<(), T> {
        let r = &*self.ring;
        let tail = r.tail.load(Ordering::Relaxed);
        if tail.wrapping_sub(r.head.load(Ordering::Acquire)) > r.mask {
            return Err(v);
        }
        // SAFETY: the slot at `tail` is outside the consumer's window until we publish it.
        unsafe { (*r.slots[tail & r.mask].get()).write(v) };
        r.tail.store(tail.wrapping_add(1), Ordering::Release);
        Ok(())
    }
}

impl<T: Copy + Send> Consumer<T> {
    /// The oldest value, if any.
    #[inline]
    pub fn pop(&mut self) -> Option<T> {
        let r = &*self.ring;
        let head = r.head.load(Ordering::Relaxed);
        if head == r.tail.load(Ordering::Acquire) {
            return None;
        }
        // SAFETY: the producer published this slot (release on tail) and will not touch it
        // until we advance head.
        let v = unsafe { (*r.slots[head & r.mask].get()).assume_init() };
        r.head.store(head.wrapping_add(1), Ordering::Release);
        Some(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// FIFO order, capacity, and full/empty behaviour.
    #[test]
    fn fifo_and_bounds() {
        let (mut p, mut c) = channel::<u32>(3);
        assert_eq!(c.pop(), None);
        for i in 0..4 {
            p.push(i).unwrap();
        }
        assert_eq!(p.push(99), Err(99));
        assert_eq!(c.pop(), Some(0));
        p.push(4).unwrap();
        assert_eq!((1..5).map(|_| c.pop().unwrap()).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
        assert_eq!(c.pop(), None);
    }

    /// Across threads every value arrives once and in order.
    #[test]
    fn across_threads() {
        let (mut p, mut c) = channel::<u64>(64);
        let n = 200_000u64;
        let t = std::thread::spawn(move || {
            for i in 0..n {
                while p.push(i).is_err() {
                    std::hint::spin_loop();
                }
            }
        });
        let mut next = 0;
        while next < n {
            if let Some(v) = c.pop() {
                assert_eq!(v, next);
                next += 1;
            }
        }
        t.join().unwrap();
    }
}
