//! flowbound: flow-bounded trajectory scaling for hydraulic manipulators.
//!
//! This crate is the `flowbound` command and the glue that is not a stage:
//!
//! - [`trace`]: the per-cycle trace rows and their CSV format.
#![deny(missing_docs)]

pub mod trace;
