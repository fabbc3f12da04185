//! `CLOCK_MONOTONIC` in nanoseconds, and absolute sleeps on it.

/// A monotonic clock the scheduler can sleep on. Tests substitute a fake one.
/// # Example
/// ```
/// use piezolin_rt::Clock;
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
/// let mut c = Fake(0);
/// c.sleep_until_ns(5_000);
/// assert_eq!(c.now_ns(), 6_000);
/// ```
pub trait Clock {
    /// Now [ns] on this clock.
    fn now_ns(&mut self) -> u64;
    /// Sleeps until the absolute time `t_ns` (returns at once if it has passed).
    fn sleep_until_ns(&mut self, t_ns: u64);
}

/// The system's `CLOCK_MONOTONIC`, slept on with `clock_nanosleep(TIMER_ABSTIME)`.
/// # Example
/// ```
/// use piezolin_rt::{Clock, Monotonic};
///
/// let mut clock = Monotonic;
/// let t0 = clock.now_ns();
/// clock.sleep_until_ns(t0); // already passed: returns at once
/// assert!(clock.now_ns() >= t0);
/// ```
#[derive(Debug, Default, Clone, Copy)]
pub struct Monotonic;

/// `CLOCK_MONOTONIC` now [ns].
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &raw mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl Clock for Monotonic {
    fn now_ns(&mut self) -> u64 {
        monotonic_ns()
    }

    fn sleep_until_ns(&mut self, t_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (t_ns / 1_000_000_000).cast_signed(),
            tv_nsec: (t_ns % 1_000_000_000).cast_signed(),
        };
        // EINTR (a signal) returns early; the scheduler's spin covers the rest.
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
        unsafe {
            libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &raw const ts, core::ptr::null_mut());
        }
    }
}

/// Asks for 1 ns timer slack for this thread, so sleeps end as close to their deadline as the
/// kernel allows (the default slack is 50 µs). Returns whether the kernel accepted.
pub fn set_timer_slack_1ns() -> bool {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) == 0 }
}

/// A fake clock for tests: each reading advances `read_ns`, sleeping jumps to the target, and
/// the `stall.0`-th sleep overruns by `stall.1` ns once (a preemption).
#[cfg(test)]
pub(crate) struct FakeClock {
    pub now: u64,
    pub read_ns: u64,
    pub stall: Option<(u64, u64)>,
    pub sleeps: u64,
}

#[cfg(test)]
impl Clock for FakeClock {
    fn now_ns(&mut self) -> u64 {
        self.now += self.read_ns;
        self.now
    }
    fn sleep_until_ns(&mut self, t: u64) {
        self.sleeps += 1;
        self.now = self.now.max(t);
        if let Some((at, d)) = self.stall {
            if self.sleeps == at {
                self.now += d;
            }
        }
    }
}
