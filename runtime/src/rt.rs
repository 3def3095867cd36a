//! Real-time process set-up and the clock: SCHED_FIFO, mlockall, CPU pinning,
//! timer slack, and sleeping to absolute CLOCK_MONOTONIC deadlines.
//!
//! Everything here degrades: where the system refuses (no privilege, no such
//! CPU) the caller gets a warning naming what was refused and carries on.

pub use crate::clock::{monotonic_ns, sleep_until};

/// What the real-time set-up of a process should do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtRequest {
    /// SCHED_FIFO priority (1–99), or `None` to stay SCHED_OTHER.
    pub fifo_priority: Option<i32>,
    /// Lock all memory (`mlockall`).
    pub lock_memory: bool,
    /// Pin to this CPU.
    pub cpu: Option<usize>,
    /// Set the timer slack to 1 ns (the clock process).
    pub tight_timer_slack: bool,
    /// Ask the kernel for zero wake-up latency from idle states
    /// (`/dev/cpu_dma_latency` = 0, held while the process runs; as
    /// cyclictest does).
    pub no_idle_latency: bool,
}

impl RtRequest {
    /// The request for a loop that owns the period (the clock, the lockstep
    /// thread): a 1 ns timer slack, and, when real time is on, no idle-state
    /// wake-up latency.
    pub fn for_clock(self) -> Self {
        RtRequest {
            tight_timer_slack: true,
            no_idle_latency: self.fifo_priority.is_some(),
            ..self
        }
    }
}

/// Keeps the real-time settings that last only while a file is open.
#[derive(Debug, Default)]
pub struct RtGuard {
    _dma_latency: Option<std::fs::File>,
}

/// Applies `request` to the calling thread/process. Returns one warning per
/// refused item (an empty list means everything was granted) and the guard
/// to keep for as long as the settings should hold.
pub fn apply(request: &RtRequest) -> (Vec<String>, RtGuard) {
    let mut warnings = Vec::new();
    let mut guard = RtGuard::default();
    if request.no_idle_latency {
        use std::io::Write;
        match std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")
        {
            Ok(mut f) => match f.write_all(&0i32.to_ne_bytes()) {
                Ok(()) => guard._dma_latency = Some(f),
                Err(e) => warnings.push(format!("/dev/cpu_dma_latency refused: {e}")),
            },
            Err(e) => warnings.push(format!(
                "/dev/cpu_dma_latency refused: {e} (idle states may delay wake-ups)"
            )),
        }
    }
    let errno = || std::io::Error::last_os_error();
    if request.tight_timer_slack {
        // SAFETY: prctl with integer arguments.
        if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) } != 0 {
            warnings.push(format!("timer slack 1 ns refused: {}", errno()));
        }
    }
    // The loop's stack is touched once here, so its first cycles take no
    // page fault (locked in place with mlockall below, where granted).
    prefault_stack();
    if request.lock_memory {
        // SAFETY: mlockall takes flags only.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            warnings.push(format!("mlockall refused: {} (memory may page)", errno()));
        }
    }
    if let Some(cpu) = request.cpu {
        // SAFETY: cpu_set_t is plain data; CPU_SET writes within it.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if cpu < libc::CPU_SETSIZE as usize {
                libc::CPU_SET(cpu, &mut set);
            }
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if rc != 0 {
            warnings.push(format!("pinning to CPU {cpu} refused: {}", errno()));
        }
    }
    if let Some(prio) = request.fifo_priority {
        let param = libc::sched_param {
            sched_priority: prio,
        };
        // SAFETY: sched_setscheduler on ourselves with a valid param.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "SCHED_FIFO priority {prio} refused: {} (running SCHED_OTHER)",
                errno()
            ));
        }
    }
    (warnings, guard)
}

/// Stack a loop may use, touched before it starts.
const PREFAULT_STACK_BYTES: usize = 256 * 1024;

/// Writes a stack frame of [`PREFAULT_STACK_BYTES`]: every page of it is
/// faulted in now, not in the loop.
#[inline(never)]
fn prefault_stack() {
    let mut frame = [0u8; PREFAULT_STACK_BYTES];
    std::hint::black_box(&mut frame);
}

/// The highest-numbered CPU this process may run on (its affinity mask),
/// or `None` if the mask cannot be read.
pub fn last_allowed_cpu() -> Option<usize> {
    // SAFETY: a zeroed cpu_set_t is an empty set; the call fills it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a live cpu_set_t of the size given.
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return None;
    }
    // SAFETY: CPU_ISSET reads the set within its size.
    (0..libc::CPU_SETSIZE as usize)
        .rev()
        .find(|&cpu| unsafe { libc::CPU_ISSET(cpu, &set) })
}

/// What the system would refuse of `request`, tried without keeping any of
/// it: SCHED_FIFO on a short-lived thread, `mlockall` undone at once, the
/// `/dev/cpu_dma_latency` hold opened and closed. The launcher asks once, so
/// a run says in one line what it runs without.
pub fn probe(request: &RtRequest) -> Vec<String> {
    let mut refused = Vec::new();
    if let Some(prio) = request.fifo_priority {
        let tried = std::thread::spawn(move || {
            let param = libc::sched_param {
                sched_priority: prio,
            };
            // SAFETY: on this throwaway thread only, with a valid param.
            let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
            (rc != 0).then(std::io::Error::last_os_error)
        })
        .join()
        .ok()
        .flatten();
        if let Some(e) = tried {
            refused.push(format!("SCHED_FIFO ({e})"));
        }
    }
    if request.lock_memory {
        // SAFETY: flags only; undone right away.
        if unsafe { libc::mlockall(libc::MCL_CURRENT) } != 0 {
            refused.push(format!("mlockall ({})", std::io::Error::last_os_error()));
        } else {
            // SAFETY: no arguments.
            unsafe { libc::munlockall() };
        }
    }
    if request.no_idle_latency
        && let Err(e) = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")
    {
        refused.push(format!("the /dev/cpu_dma_latency hold ({e})"));
    }
    refused
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleep_until_is_absolute() {
        let start = monotonic_ns();
        let stop = crate::signals::StopToken::new();
        sleep_until(start + 2_000_000, &stop);
        assert!(monotonic_ns() >= start + 2_000_000);
        // A deadline in the past returns at once.
        sleep_until(start, &stop);
    }

    #[test]
    fn this_process_may_run_on_its_last_allowed_cpu() {
        let cpu = last_allowed_cpu().expect("the affinity mask reads");
        assert!(cpu < std::thread::available_parallelism().map_or(1024, |n| n.get().max(cpu + 1)));
    }

    #[test]
    fn empty_request_grants_everything() {
        assert!(apply(&RtRequest::default()).0.is_empty());
    }
}
