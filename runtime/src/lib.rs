//! The flowbound runtime: everything that runs stages, none of what a stage
//! computes. A stage is a [`flowbound_stage::Stage`] in its own crate; this
//! crate gives it a loop, ports, a clock and supervision, in whichever
//! deployment the configuration asks for.
//!
//! - [`clock`], [`alloc`]: the one monotonic clock, absolute sleep and
//!   counting allocator (from `flowbound-sys`), with the stop-aware sleep.
//! - [`signals`]: the stop token every loop is handed, set by SIGINT/SIGTERM
//!   and by the supervisor's death.
//! - [`rt`]: SCHED_FIFO, mlockall, pinning, timer slack; degrades with warnings.
//! - [`hist`]: latency histograms and `.hlog` interval logs (hdrhistogram).
//! - [`ports`]: a stage's trigger, auxiliary inputs and outputs as iceoryx2
//!   ports, for any tuple of topics; the sender stamps headers in one place.
//! - [`plant_io`], [`bridge_io`]: the boom side of the clock — the simulator,
//!   the UDP and CAN bridges — behind one trait.
//! - [`error`]: the stage error type.
//! - [`runner`]: the generic stage loop (input deadlines, policy, counters)
//!   and the clock loop (watchdog, overrun policy), with the stage binaries'
//!   `main`s.
//! - [`chain`]: the five stages called in order on one thread — the offline
//!   simulation and the lockstep deployment run it.
//! - [`deploy`]: the one-process deployments (a thread per stage, or one
//!   lockstep real-time thread).
//! - [`trace`]: the per-cycle trace rows and their CSV format.
//! - [`sinks`]: the recorder's file writer, fed over a bounded crossbeam
//!   channel so file I/O never holds up the drain.
//! - [`cleanup`]: finds and removes what dead runs left in shared memory.
//! - [`launch`]: the launcher and supervisor.
//!
//! Nothing here imports the `flowbound` command crate (plots, CLI).
#![deny(missing_docs)]

pub mod bridge_io;
pub mod chain;
pub mod cleanup;
pub mod deploy;
pub mod error;
pub mod hist;
pub mod launch;
pub mod plant_io;
pub mod ports;
pub mod rt;
pub mod runner;
pub mod signals;
pub mod sinks;
pub mod trace;

/// The monotonic clock of every message header, and absolute sleeps.
pub mod clock {
    pub use flowbound_sys::clock::monotonic_ns;

    /// Sleeps until the absolute CLOCK_MONOTONIC time `deadline_ns`, resuming
    /// after signals unless `stop` was requested. Allocation-free.
    pub fn sleep_until(deadline_ns: u64, stop: &crate::signals::StopToken) {
        flowbound_sys::clock::sleep_until(deadline_ns, || stop.is_requested());
    }
}

/// The counting allocator every stage binary installs.
pub mod alloc {
    pub use flowbound_sys::alloc::{CountingAlloc, allocations, thread_allocations};
}
