//! The control thread's deadline schedule and overrun accounting, as a pure type (no clock, no
//! syscall, no allocation) so that every case can be tested without a real stall.
//!
//! Cycle `n` is due at the period boundary `start + n·period`. A boundary is *missed* when the
//! cycle before it ends after it: the cycle that should have started there cannot. A stall of
//! `k` periods (SIGSTOP, a VM pause, a 50 ms page-in) therefore misses `k` boundaries and counts
//! `k` overruns, all of them consecutive: `loop.overrun_limit` means "this many periods without
//! a fresh torque", whether they were lost one at a time or in one long stall. The next deadline
//! skips to the first boundary not yet passed, never back through the missed ones (no burst of
//! catch-up cycles with stale timing).

/// Deadlines and overrun counts of the control loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Deadlines {
    period_ns: u64,
    next_ns: u64,
    limit: u64,
    overruns: u64,
    consecutive: u64,
}

/// What [`Deadlines::cycle_ended`] found about one cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CycleTiming {
    /// Period boundaries this cycle's end passed (0 if it ended in time).
    pub missed: u64,
    /// True exactly once per run of consecutive misses: when that run reached the limit.
    pub limit_reached: bool,
}

impl Deadlines {
    /// A schedule whose first deadline is `start_ns + period_ns`; `limit` consecutive missed
    /// boundaries raise the overrun fault. A zero period is treated as 1 ns and a zero limit as
    /// 1 (config validation rejects both; this only keeps the arithmetic total).
    pub const fn new(start_ns: u64, period_ns: u64, limit: u32) -> Self {
        let period_ns = if period_ns == 0 { 1 } else { period_ns };
        let limit = if limit == 0 { 1 } else { limit as u64 };
        Deadlines { period_ns, next_ns: start_ns.saturating_add(period_ns), limit, overruns: 0, consecutive: 0 }
    }

    /// The absolute monotonic time to sleep until before the next cycle, ns.
    pub const fn deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// Boundaries missed since start.
    pub const fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Boundaries missed in a row, up to now.
    pub const fn consecutive(&self) -> u64 {
        self.consecutive
    }

    /// Account the cycle that was due at [`Self::deadline_ns`] and ended at `end_ns`, and
    /// advance the deadline to the first boundary at or after `end_ns`.
    ///
    /// Ending exactly on the next boundary misses nothing (that cycle can still start on time);
    /// ending `x` ns after it misses `ceil(x / period)` boundaries.
    pub fn cycle_ended(&mut self, end_ns: u64) -> CycleTiming {
        let next = self.next_ns.saturating_add(self.period_ns);
        let missed = if end_ns <= next { 0 } else { (end_ns - next).div_ceil(self.period_ns) };
        self.next_ns = next.saturating_add(missed.saturating_mul(self.period_ns));
        if missed == 0 {
            self.consecutive = 0;
            return CycleTiming { missed, limit_reached: false };
        }
        let before = self.consecutive;
        self.overruns = self.overruns.saturating_add(missed);
        self.consecutive = before.saturating_add(missed);
        CycleTiming { missed, limit_reached: before < self.limit && self.consecutive >= self.limit }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 1_000_000; // 1 ms
    const T0: u64 = 5_000_000_000;

    /// A schedule at T0 whose first cycle (due at T0 + P) has run.
    fn sched(limit: u32) -> Deadlines {
        Deadlines::new(T0, P, limit)
    }

    #[test]
    fn first_deadline_is_one_period_after_start() {
        assert_eq!(sched(10).deadline_ns(), T0 + P);
    }

    #[test]
    fn on_time_cycles_advance_by_one_period_and_count_nothing() {
        let mut d = sched(10);
        for n in 1..=1000u64 {
            let due = d.deadline_ns();
            assert_eq!(due, T0 + n * P);
            let t = d.cycle_ended(due + P / 3);
            assert_eq!(t, CycleTiming { missed: 0, limit_reached: false });
        }
        assert_eq!((d.overruns(), d.consecutive()), (0, 0));
    }

    #[test]
    fn ending_exactly_on_the_next_boundary_is_late_by_zero_and_misses_nothing() {
        let mut d = sched(10);
        let due = d.deadline_ns();
        assert_eq!(d.cycle_ended(due + P).missed, 0);
        assert_eq!(d.deadline_ns(), due + P);
        assert_eq!(d.overruns(), 0);
    }

    #[test]
    fn late_by_a_fraction_misses_one_and_skips_to_the_boundary_after() {
        let d = sched(10);
        let due = d.deadline_ns();
        for late in [1, P / 2, P - 1] {
            let mut e = d;
            assert_eq!(e.cycle_ended(due + P + late).missed, 1, "late by {late} ns");
            assert_eq!(e.deadline_ns(), due + 2 * P, "no burst: the next deadline is after the end");
            assert_eq!((e.overruns(), e.consecutive()), (1, 1));
        }
        let mut e = d;
        assert_eq!(e.cycle_ended(due + P / 2).missed, 0, "a fraction inside its own period is in time");
    }

    #[test]
    fn late_by_exactly_k_periods_misses_k() {
        for k in 1..=25u64 {
            let mut d = sched(10);
            let due = d.deadline_ns();
            let t = d.cycle_ended(due + P + k * P);
            assert_eq!(t.missed, k);
            assert_eq!(d.deadline_ns(), due + P + k * P, "the next deadline is the end itself");
            assert_eq!((d.overruns(), d.consecutive()), (k, k));
            assert_eq!(t.limit_reached, k >= 10, "k = {k}");
        }
    }

    #[test]
    fn a_stall_of_k_periods_in_the_sleep_counts_k_and_trips_the_limit_at_once() {
        // SIGSTOP while sleeping to the deadline: the cycle wakes 50 periods late and runs
        // briefly. The 50 boundaries after it passed without a cycle.
        let mut d = sched(10);
        let due = d.deadline_ns();
        let t = d.cycle_ended(due + 50 * P + 20_000);
        assert_eq!(t, CycleTiming { missed: 50, limit_reached: true });
        assert!(d.deadline_ns() > due + 50 * P && d.deadline_ns() <= due + 51 * P);
    }

    #[test]
    fn a_one_second_jump_counts_a_thousand_periods_once() {
        let mut d = sched(10);
        let due = d.deadline_ns();
        let t = d.cycle_ended(due + P + 1_000_000_000);
        assert_eq!(t, CycleTiming { missed: 1000, limit_reached: true });
        assert_eq!(d.deadline_ns(), due + P + 1_000_000_000);
        assert_eq!(d.overruns(), 1000);
        // Running on time afterwards: consecutive resets, the total stays.
        let due = d.deadline_ns();
        assert_eq!(d.cycle_ended(due + 10).missed, 0);
        assert_eq!((d.overruns(), d.consecutive()), (1000, 0));
    }

    #[test]
    fn one_late_cycle_at_a_time_trips_on_the_tenth_in_a_row_only() {
        let mut d = sched(10);
        let mut trips = 0;
        for n in 1..=15u64 {
            let due = d.deadline_ns();
            let t = d.cycle_ended(due + P + P / 2);
            assert_eq!(t.missed, 1);
            assert_eq!(d.consecutive(), n);
            trips += u32::from(t.limit_reached);
            assert_eq!(t.limit_reached, n == 10, "n = {n}");
        }
        assert_eq!(trips, 1, "raised once per run of misses");
    }

    #[test]
    fn recovery_resets_consecutive_so_nine_and_nine_do_not_trip() {
        let mut d = sched(10);
        let due = d.deadline_ns();
        assert!(!d.cycle_ended(due + P + 9 * P - 1).limit_reached);
        assert_eq!(d.consecutive(), 9);
        let due = d.deadline_ns();
        assert_eq!(d.cycle_ended(due).missed, 0);
        assert_eq!(d.consecutive(), 0);
        let due = d.deadline_ns();
        assert!(!d.cycle_ended(due + P + 9 * P - 1).limit_reached);
        assert_eq!((d.overruns(), d.consecutive()), (18, 9));
        // A second run that reaches the limit trips again (the fault is latched anyway).
        let due = d.deadline_ns();
        assert!(d.cycle_ended(due + P + 1).limit_reached);
    }

    #[test]
    fn the_limit_reached_in_one_step_from_below() {
        let mut d = sched(10);
        let due = d.deadline_ns();
        d.cycle_ended(due + P + 5 * P); // 5 in a row
        let due = d.deadline_ns();
        let t = d.cycle_ended(due + P + 7 * P); // 12 in a row
        assert_eq!(t, CycleTiming { missed: 7, limit_reached: true });
        let due = d.deadline_ns();
        assert!(!d.cycle_ended(due + P + 1).limit_reached, "already past the limit in this run");
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let mut d = Deadlines::new(u64::MAX - 10, 0, 0);
        let _ = d.cycle_ended(u64::MAX);
        let mut d = Deadlines::new(0, P, 1);
        assert!(d.cycle_ended(u64::MAX).limit_reached);
        let _ = d.cycle_ended(0); // a clock going backwards is "in time"
    }
}
