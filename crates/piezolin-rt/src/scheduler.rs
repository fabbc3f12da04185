//! The periodic deadline scheduler: absolute deadlines on `CLOCK_MONOTONIC`, sleep then spin,
//! lateness measured every tick, missed ticks skipped and counted.

use crate::clock::Clock;

/// One served tick.
/// See [`Scheduler`] for an example.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Tick number since start; continuous with the skipped ones (deadlines a period apart,
    /// except where [`Scheduler::regrid`] started a new grid).
    pub index: u64,
    /// This tick's deadline [ns, `CLOCK_MONOTONIC`].
    pub deadline_ns: u64,
    /// When the loop resumed [ns]; `woke_ns − deadline_ns` is the lateness.
    pub woke_ns: u64,
    /// Deadlines missed just before this one (skipped, never served late in a burst).
    pub skipped: u64,
}

impl Tick {
    /// `woke − deadline` [ns].
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.deadline_ns)
    }
}

/// Absolute-deadline periodic scheduler.
///
/// Missed-tick policy: when the loop resumes after one or more whole periods past a deadline
/// (a preemption, a stall), the deadlines it slept through are *skipped*: the loop serves the
/// latest deadline that has passed, reports how many it skipped, and the next deadline stays
/// on the original grid. It never bursts stale ticks to catch up.
/// # Example
/// ```
/// use piezolin_rt::{Clock, Scheduler};
///
/// /// A clock that reads 1 µs later each time and wakes exactly on time.
/// struct Fake(u64);
/// impl Clock for Fake {
///     fn now_ns(&mut self) -> u64 {
///         self.0 += 1_000;
///         self.0
///     }
///     fn sleep_until_ns(&mut self, t_ns: u64) {
///         self.0 = self.0.max(t_ns);
///     }
/// }
///
/// let mut clock = Fake(0);
/// let mut s = Scheduler::new(1_000_000, 0, 1_000_000); // 1 kHz, tick 0 at 1 ms
/// assert_eq!(s.wait(&mut clock).index, 0);
/// clock.0 += 4_500_000; // preempted for 4.5 ms: now 5.5 ms
/// let t = s.wait(&mut clock);
/// assert_eq!((t.index, t.skipped), (4, 3)); // ticks 1..=3 skipped, not served late
/// assert_eq!(t.deadline_ns, 5_000_000); // still on the grid
/// assert!(t.lateness_ns() < 1_000_000);
/// assert_eq!(s.missed(), 3);
/// ```
#[derive(Debug, Clone)]
pub struct Scheduler {
    period_ns: u64,
    spin_ns: u64,
    /// The grid: tick `grid_index` falls at `grid_ns`, the others a whole number of periods
    /// from it.
    grid_ns: u64,
    grid_index: u64,
    next_index: u64,
    missed: u64,
}

impl Scheduler {
    /// A scheduler with tick 0 at `start_ns`. `spin_ns` is how long before each deadline the
    /// sleep ends and a busy-wait takes over (0: sleep only).
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn new(period_ns: u64, spin_ns: u64, start_ns: u64) -> Self {
        assert!(period_ns > 0, "period must be > 0 ns");
        Self { period_ns, spin_ns: spin_ns.min(period_ns), grid_ns: start_ns, grid_index: 0, next_index: 0, missed: 0 }
    }

    /// The period [ns].
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The index of the next tick to serve.
    pub fn next_index(&self) -> u64 {
        self.next_index
    }

    /// Deadlines skipped so far.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// The deadline of tick `index` [ns].
    pub fn deadline_of(&self, index: u64) -> u64 {
        if index >= self.grid_index {
            self.grid_ns + (index - self.grid_index) * self.period_ns
        } else {
            self.grid_ns.saturating_sub((self.grid_index - index) * self.period_ns)
        }
    }

    /// When the wait for the next deadline stops sleeping [ns]: the deadline less the spin.
    pub fn next_wake_ns(&self) -> u64 {
        self.deadline_of(self.next_index).saturating_sub(self.spin_ns)
    }

    /// A new grid from the next tick on: its deadline at `next_ns`, the ones after it
    /// `period_ns` apart (`> 0`). Indices stay continuous; [`Scheduler::deadline_of`] then
    /// answers for the new grid's ticks only (the served ones' deadlines are in their ticks).
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn regrid(&mut self, next_ns: u64, period_ns: u64) {
        assert!(period_ns > 0, "period must be > 0 ns");
        self.grid_ns = next_ns;
        self.grid_index = self.next_index;
        self.spin_ns = self.spin_ns.min(period_ns);
        self.period_ns = period_ns;
    }

    /// Waits for the next deadline and returns the tick to serve.
    pub fn wait(&mut self, clock: &mut impl Clock) -> Tick {
        let deadline = self.deadline_of(self.next_index);
        let wake = deadline.saturating_sub(self.spin_ns);
        if clock.now_ns() < wake {
            clock.sleep_until_ns(wake);
        }
        let mut now = clock.now_ns();
        while now < deadline {
            core::hint::spin_loop();
            now = clock.now_ns();
        }
        let skipped = (now - deadline) / self.period_ns;
        let index = self.next_index + skipped;
        self.missed += skipped;
        self.next_index = index + 1;
        Tick { index, deadline_ns: self.deadline_of(index), woke_ns: now, skipped }
    }

    /// [`wait`](Self::wait) for a run of `n` deadlines (indices `0..n`): `None` once they are
    /// all accounted for, served or missed. A stall past the last one counts the deadlines it
    /// slept through up to `n − 1` as missed and serves nothing after them, so
    /// `served + missed() == n` at the end.
    pub fn wait_within(&mut self, clock: &mut impl Clock, n: u64) -> Option<Tick> {
        if self.next_index >= n {
            return None;
        }
        let tick = self.wait(clock);
        if tick.index < n {
            return Some(tick);
        }
        // Deadlines n..=tick.index are not the run's: the ones skipped among them are not missed.
        self.missed -= tick.index - n;
        self.next_index = n;
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::clock::FakeClock;

    fn fake(stall: Option<(u64, u64)>) -> FakeClock {
        FakeClock { now: 0, read_ns: 10, stall, sleeps: 0 }
    }

    #[test]
    fn ticks_on_the_grid_without_drift() {
        let mut clock = fake(None);
        let mut s = Scheduler::new(1_000_000, 0, 5_000_000);
        for i in 0..1000 {
            let t = s.wait(&mut clock);
            assert_eq!(t.index, i);
            assert_eq!(t.deadline_ns, 5_000_000 + i * 1_000_000);
            assert!(t.lateness_ns() < 100);
            assert_eq!(t.skipped, 0);
        }
        assert_eq!(s.missed(), 0);
    }

    #[test]
    fn a_stall_skips_missed_ticks_instead_of_bursting() {
        // A 3.5 ms stall at the 10th sleep of a 1 kHz loop.
        let mut clock = fake(Some((10, 3_500_000)));
        let mut s = Scheduler::new(1_000_000, 0, 0);
        let ticks: Vec<Tick> = (0..20).map(|_| s.wait(&mut clock)).collect();
        let k = ticks.iter().position(|t| t.skipped > 0).unwrap();
        let stalled = ticks[k];
        assert_eq!(stalled.skipped, 3);
        assert_eq!(stalled.index, ticks[k - 1].index + 4);
        assert!(stalled.lateness_ns() < 1_000_000);
        // Indices stay continuous with the skipped ones, deadlines on the original grid.
        assert_eq!(ticks[k + 1].index, stalled.index + 1);
        assert_eq!(ticks[k + 1].deadline_ns, (stalled.index + 1) * 1_000_000);
        assert_eq!(s.missed(), 3);
        // Never two ticks served for one deadline, never a tick before its deadline.
        for w in ticks.windows(2) {
            assert!(w[1].index > w[0].index);
            assert!(w[1].woke_ns >= w[1].deadline_ns);
        }
    }

    #[test]
    fn regrid_moves_the_next_deadline_and_the_period() {
        let mut clock = fake(None);
        let mut s = Scheduler::new(10_000_000_000, 0, 1_000); // 0.1 Hz
        assert_eq!(s.wait(&mut clock).index, 0);
        clock.now += 2_000_000; // 2 ms after tick 0
        let now = clock.now;
        s.regrid(now, 10_000_000);
        assert_eq!(s.next_wake_ns(), now);
        let t = s.wait(&mut clock);
        assert_eq!((t.index, t.deadline_ns, t.skipped), (1, now, 0));
        let t = s.wait(&mut clock);
        assert_eq!((t.index, t.deadline_ns), (2, now + 10_000_000));
        assert_eq!(s.period_ns(), 10_000_000);
    }

    #[test]
    fn a_run_of_n_deadlines_serves_or_misses_each_once_even_if_the_last_is_slept_through() {
        // 10 deadlines at 1 kHz from 1 ms (tick k is the (k+1)-th sleep); the sleep for tick 8
        // overruns by 3.5 ms: ticks 8 and 9 are slept through, and the wake-up lands past
        // deadline 11, outside the run.
        let mut clock = fake(Some((9, 3_500_000)));
        let mut s = Scheduler::new(1_000_000, 0, 1_000_000);
        let mut served = Vec::new();
        while let Some(t) = s.wait_within(&mut clock, 10) {
            served.push(t.index);
        }
        assert_eq!(served, (0..8).collect::<Vec<_>>());
        assert_eq!(s.missed(), 2, "ticks 8 and 9, not 10");
        assert_eq!(served.len() as u64 + s.missed(), 10);
        assert!(s.wait_within(&mut clock, 10).is_none(), "stays ended");
        // Without a stall every deadline is served.
        let mut s = Scheduler::new(1_000_000, 0, 1_000_000);
        let mut clock = fake(None);
        let n = std::iter::from_fn(|| s.wait_within(&mut clock, 10)).count();
        assert_eq!((n, s.missed()), (10, 0));
    }

    #[test]
    fn spins_the_last_stretch() {
        struct Counting(u64, u64);
        impl Clock for Counting {
            fn now_ns(&mut self) -> u64 {
                self.0 += 1000;
                self.1 += 1;
                self.0
            }
            fn sleep_until_ns(&mut self, t: u64) {
                self.0 = t;
            }
        }
        let mut c = Counting(0, 0);
        let mut s = Scheduler::new(1_000_000, 50_000, 0);
        s.wait(&mut c);
        let reads = c.1;
        s.wait(&mut c);
        // 50 µs of spinning at 1 µs per read: about 50 clock reads.
        assert!((40..70).contains(&(c.1 - reads)), "{}", c.1 - reads);
    }
}
