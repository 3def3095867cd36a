//! The monotonic clock and absolute-deadline sleeping that pace every loop.
//!
//! Why absolute deadlines: a loop that sleeps for "one period" drifts by its
//! own execution time every cycle; sleeping until an absolute deadline on
//! `CLOCK_MONOTONIC` does not. Both functions are allocation-free wrappers
//! over libc.

const NS_PER_S: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` now, ns: the time base of every message header.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64)
        .saturating_mul(NS_PER_S)
        .saturating_add(ts.tv_nsec as u64)
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (returns at once if it
/// already has). A signal interrupts the sleep only if `stop()` then says so;
/// otherwise the sleep resumes. Returns `false` when it returned early
/// because of `stop`.
pub fn sleep_until(deadline_ns: u64, stop: impl Fn() -> bool) -> bool {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / NS_PER_S).min(i64::MAX as u64) as libc::time_t,
        tv_nsec: (deadline_ns % NS_PER_S) as libc::c_long,
    };
    loop {
        // SAFETY: plain syscall on a timespec we own; no remainder with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return true;
        }
        if stop() {
            return false;
        }
    }
}

/// User + system CPU time of `who` (`libc::RUSAGE_SELF` or
/// `libc::RUSAGE_CHILDREN`), s: what a process or its children cost.
pub fn cpu_seconds(who: libc::c_int) -> f64 {
    // SAFETY: getrusage fills the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(who, &mut u) };
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleeps_until_the_absolute_deadline() {
        let start = monotonic_ns();
        assert!(start > 0);
        let deadline = start + 2_000_000;
        assert!(sleep_until(deadline, || false));
        assert!(monotonic_ns() >= deadline);
        // A deadline in the past returns at once.
        let before = monotonic_ns();
        assert!(sleep_until(start, || false));
        assert!(monotonic_ns() - before < 1_000_000_000);
    }
}
