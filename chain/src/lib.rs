//! The flowbound chain on the runtime: the five built-in stages wired into
//! one control loop — plant (the simulated boom or real I/O), sensing,
//! inverse kinematics, flow scaling, valve control — in each of the
//! runtime's three deployments, with the launcher that supervises them and
//! the recorder that writes what they said.
//!
//! `flowbound-runtime` knows no stage; everything here names them. A second
//! chain would be a crate like this one.
//!
//! - [`stages`]: the built-in stages' names and command line, the plant I/O
//!   kinds, each stage's `main` (`flowbound stage NAME`).
//! - [`plant_io`], [`bridge_io`]: the simulated boom, and the UDP and CAN
//!   bridges to a real one, as the clock's plant I/O.
//! - [`operator_io`]: operator mode's stick, read by the clock each period.
//! - [`chain`]: the four downstream stages called in order on one thread —
//!   the offline simulation and the lockstep deployment run it.
//! - [`deploy`]: the one-process deployments of this chain (a thread per
//!   stage, or one lockstep real-time thread): `flowbound stage stack`.
//! - [`trace`]: the per-cycle trace rows and their CSV format.
//! - [`sinks`]: the recorder's file writer, fed over a bounded crossbeam
//!   channel so file I/O never holds up the drain.
//! - [`launch`]: the launcher and supervisor of a run.
//! - [`arbiter`], [`pump_share`]: one pump shared by several stacks — the
//!   arbiter's process (`flowbound arbiter`) and each stack's link to it
//!   (`flowbound stage pump-share`).
#![deny(missing_docs)]

pub mod arbiter;
pub mod bridge_io;
mod builtin;
pub mod chain;
pub mod deploy;
pub mod launch;
pub mod operator_io;
pub mod plant_io;
pub mod pump_share;
pub mod sinks;
pub mod stages;
pub mod trace;
