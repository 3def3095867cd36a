//! The flowbound runtime: everything that runs stages, none of what a stage
//! computes, and no chain of its own. A stage is a [`flowbound_stage::Stage`]
//! in its own crate; this crate gives it a loop, ports, a clock and
//! supervision, in whichever deployment the chain asks for. The flowbound
//! chain itself (its five stages, the launcher, the recorder) is the
//! `flowbound-chain` crate; a chain of your own is built the same way.
//!
//! - [`clock`], [`alloc`]: the one monotonic clock, absolute sleep and
//!   counting allocator (from `flowbound-sys`), with the stop-aware sleep.
//! - [`signals`]: the stop token every loop is handed, set by SIGINT/SIGTERM
//!   and by the supervisor's death.
//! - [`rt`]: SCHED_FIFO, mlockall, pinning, timer slack; degrades with warnings.
//! - [`hist`]: latency histograms and `.hlog` interval logs (hdrhistogram).
//! - [`ports`]: a stage's trigger, auxiliary inputs and outputs as iceoryx2
//!   ports, for any tuple of topics; the sender stamps headers in one place.
//! - [`plant_io`]: the machine side of the clock (a simulator or a real-I/O
//!   bridge) behind one trait.
//! - [`config`]: `[stack]`, the section of the configuration file the
//!   runtime owns (deadlines, real time, deployment, extra stages).
//! - [`error`]: the stage error type.
//! - [`runner`]: the generic stage loop (input deadlines, policy, counters)
//!   and the clock loop (watchdog, overrun policy), with a stage
//!   process's `main`.
//! - The three deployments, for any chain: [`supervise`] keeps one process
//!   per stage, [`deploy`] runs a thread per stage, [`lockstep`] calls the
//!   stages in order on one real-time thread.
//! - [`keyframe`]: when a loop writes its keyframe, and sending it.
//! - [`cleanup`]: finds and removes what dead runs left in shared memory.
#![deny(missing_docs)]

pub mod cleanup;
pub mod config;
pub mod deploy;
pub mod error;
pub mod hist;
pub mod keyframe;
pub mod lockstep;
pub mod plant_io;
pub mod ports;
pub mod rt;
pub mod runner;
pub mod signals;
pub mod supervise;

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
