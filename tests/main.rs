//! Integration tests of the `flowbound` command and the stack, with the real binaries.
//!
//! One test binary for the crate (one link instead of one per file); each
//! module is one area, sharing the helpers in `common`.

mod common;

mod bare_chain;
mod can;
mod cli;
mod docs;
mod framework;
mod launch;
mod lookahead;
mod machines;
mod operator;
mod path;
mod pump_share;
mod recording;
mod resim;
mod sensors;
mod simulate;
mod stall;
mod supply;
mod toy_chain;
mod udp;
mod unprivileged;
mod zenoh;

// The counting allocator (per-thread counts, so parallel tests do not
// disturb each other), for the tests that prove a loop allocates nothing.
#[global_allocator]
static GLOBAL: flowbound_sys::alloc::CountingAlloc = flowbound_sys::alloc::CountingAlloc;
