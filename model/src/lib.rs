//! The boom model shared by every stage: configuration, kinematics,
//! hydraulics, the path, and the sensor conversions.
//!
//! Nothing here knows about processes or IPC; every function is pure and
//! allocation-free after construction, so the stages can call it from a 1 kHz
//! loop and the offline simulation can call the very same code.
//!
//! Module map:
//! - [`config`]: the machine and the algorithms' parameters, typed and
//!   validated (`config/x88.toml`).
//! - [`document`]: the configuration file as sections, each parsed by the
//!   crate that owns it; [`ConfigError`].
//! - [`units`]: the one place where l/min, degrees and bar become SI.
//! - [`chain`]: a serial chain of revolute and prismatic joints, as URDF
//!   describes one: forward kinematics and the geometric Jacobian.
//! - [`kinematics`]: forward kinematics and the analytic Jacobian of the
//!   slew-and-planar boom, the chain's oracle.
//! - [`hydraulics`]: closed-chain cylinder geometry, eqs. (2)–(3), and
//!   pump-side actuator flows, eqs. (4)–(5).
//! - [`trajectory`]: quintic rest-to-rest segments, eqs. (8)–(9), chained into
//!   a closed polygon with rests, parameterised by path time `s`.
//! - [`sensors`]: encoder and pressure-transducer quantization.
//! - [`schedule`]: the (optionally time-varying) pump flow limit.
//! - [`slots`]: per-joint arrays of the messages' fixed capacity.
//! - [`supply`]: the supply's flow, power and pressure bounds, and the engine.
#![deny(missing_docs)]

pub mod chain;
pub mod config;
pub mod document;
pub mod hydraulics;
pub mod kinematics;
pub mod schedule;
pub mod sensors;
pub mod slots;
pub mod supply;
pub mod trajectory;
pub mod units;

pub use config::Config;
pub use document::{ConfigError, Document, Section};
pub use slots::{MAX_JOINTS, per_joint};
