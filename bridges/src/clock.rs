//! The monotonic clock and absolute-deadline sleeping that paces a 1 kHz
//! loop.
//!
//! Why: a loop that sleeps for "one period" drifts by its own execution
//! time every cycle; sleeping until an absolute deadline on
//! `CLOCK_MONOTONIC` (`clock_nanosleep` with `TIMER_ABSTIME`) does not. Both
//! functions are thin, allocation-free wrappers over libc.

use std::io;

const NS_PER_S: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` now, ns (the same clock the stack stamps messages with).
pub fn monotonic_ns() -> u64 {
    // SAFETY: zeroed is a valid timespec; clock_gettime writes into it.
    let mut ts: libc::timespec = unsafe { std::mem::zeroed() };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(NS_PER_S)
        .saturating_add(ts.tv_nsec as u64)
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (returns at once if
/// it already has), resuming after signals.
pub fn sleep_until_ns(deadline_ns: u64) -> io::Result<()> {
    // SAFETY: zeroed is a valid timespec.
    let mut ts: libc::timespec = unsafe { std::mem::zeroed() };
    ts.tv_sec = (deadline_ns / NS_PER_S).min(i64::MAX as u64) as libc::time_t;
    ts.tv_nsec = (deadline_ns % NS_PER_S) as libc::c_long;
    loop {
        // SAFETY: valid timespec; no remainder is needed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        match rc {
            0 => return Ok(()),
            libc::EINTR => continue,
            e => return Err(io::Error::from_raw_os_error(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleeps_until_the_deadline() {
        let start = monotonic_ns();
        assert!(start > 0);
        let deadline = start + 2_000_000;
        sleep_until_ns(deadline).unwrap();
        assert!(monotonic_ns() >= deadline);
        // A deadline in the past returns at once.
        sleep_until_ns(start).unwrap();
    }
}
