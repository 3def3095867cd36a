//! flowbound: flow-bounded trajectory scaling for hydraulic manipulators.
//!
//! This crate is the `flowbound` command and the glue that is not a stage:
//!
//! - [`plots`]: PNG figures of a run, like the paper's Figs. 6–7.
//! - [`report`]: writing a run's files and the side-by-side table.
//! - [`simulate`]: the five stage steps in lockstep, one process, no IPC.
//! - [`stack`]: the five stage processes, real-time set-up, histograms, launcher.
//! - [`trace`]: the per-cycle trace rows and their CSV format.
#![deny(missing_docs)]

pub mod plots;
pub mod report;
pub mod simulate;
pub mod stack;
pub mod trace;
