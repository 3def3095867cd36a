//! flowbound: flow-bounded trajectory scaling for hydraulic manipulators.
//!
//! This crate is the `flowbound` command: what a user runs, over the
//! framework below it (`flowbound-runtime` runs stages; the stages live in
//! `services/*`).
//!
//! - [`config`]: the whole configuration file, each section parsed by the
//!   crate that owns it.
//! - [`plan`]: the offline time-optimal reference and the comparison of
//!   pointwise and look-ahead scaling.
//! - [`plots`]: PNG figures of a run, like the paper's Figs. 6–7.
//! - [`recording`]: `report` and `replay` from a run's `run.mcap` alone.
//! - [`report`]: writing a run's files and the side-by-side table.
//! - [`resim`]: `flowbound resim`, a recorded run replayed through the same
//!   stage code and compared bit for bit.
//! - [`simulate`]: the offline front end — the plant and the stage chain called
//!   in order, in virtual time, no IPC.
//!
//! The trace format and the launcher are the runtime's
//! ([`flowbound_chain::trace`], [`flowbound_chain::launch`]); they are
//! re-exported here for the command and the tests.
#![deny(missing_docs)]

pub mod config;
pub mod plan;
pub mod plots;
pub mod recording;
pub mod report;
pub mod resim;
pub mod simulate;

pub use flowbound_chain::{launch, trace};
