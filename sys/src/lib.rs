//! The system primitives every real-time loop of flowbound stands on, in one
//! place so that there is exactly one copy of each in the workspace:
//!
//! - [`clock`]: `CLOCK_MONOTONIC` now, the time base of every message header,
//!   and sleeping to an absolute deadline (`clock_nanosleep`, `TIMER_ABSTIME`).
//! - [`alloc`]: a counting global allocator, so a test can prove — not promise —
//!   that a loop does not allocate.
//!
//! It sits below the transport (`flowbound-ipc`), the bridges and the runtime
//! so that all of them, and the machine simulators, share the same clock.
#![deny(missing_docs)]

pub mod alloc;
pub mod clock;
