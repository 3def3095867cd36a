//! The boom model shared by every stage: configuration, kinematics,
//! hydraulics, the path, and the sensor conversions.
//!
//! Nothing here knows about processes or IPC; every function is pure and
//! allocation-free after construction, so the stages can call it from a 1 kHz
//! loop and the offline simulation can call the very same code.
//!
//! Module map:
//! - [`config`]: the typed, validated configuration (`config/x88.toml`).
//! - [`units`]: the one place where l/min, degrees and bar become SI.
//! - [`kinematics`]: forward kinematics and the analytic Jacobian.
//! - [`hydraulics`]: closed-chain cylinder geometry, eqs. (2)–(3), and
//!   pump-side actuator flows, eqs. (4)–(5).
//! - [`trajectory`]: quintic rest-to-rest segments, eqs. (8)–(9), chained into
//!   a closed polygon with rests, parameterised by path time `s`.
//! - [`sensors`]: encoder and pressure-transducer quantization.
//! - [`schedule`]: the (optionally time-varying) pump flow limit.
#![deny(missing_docs)]

pub mod config;
pub mod hydraulics;
pub mod kinematics;
pub mod schedule;
pub mod sensors;
pub mod trajectory;
pub mod units;

pub use config::{Config, ConfigError};
pub use flowbound_messages::JOINTS;
