//! Integration tests of the iceoryx2 transport.
//!
//! One test binary for the crate (one link instead of one per file); each
//! module is one area, sharing the helpers in `common`.

mod common;

mod config_file;
mod cross_process;
mod handoff;
mod no_alloc;
mod recorder;
mod roundtrip;
mod signals;

// The counting allocator (per-thread counts, so parallel tests do not
// disturb each other), for the tests that prove a loop allocates nothing.
#[global_allocator]
static GLOBAL: flowbound_sys::alloc::CountingAlloc = flowbound_sys::alloc::CountingAlloc;
