//! flowbound's bridge to Zenoh: what crosses machines.
//!
//! The real-time loop stays on the boom's computer; the people around it —
//! an operator station, a site supervisor sharing the power pack, a fleet
//! dashboard — see the run over Zenoh and may send three things back in: a
//! lower supply limit, a stop request, and (an operator station, `[operator]
//! source = "zenoh"`) a stream of stick samples. Each is validated, counted
//! and rate-limited here before anything reaches the stack.
//!
//! - [`config`]: `[zenoh]`, the configuration section the bridge owns.
//! - [`keys`]: the key expressions (`flowbound/<run name>/<topic>`) and the
//!   payload encodings, in one place for the bridge and its clients.
//! - [`guard`]: the remote-input guard: parse, validate, rate-limit, count.
//!   Pure and allocation-free per message, testable without a network.
//! - [`status`]: the once-a-second `status` message and what it is built
//!   from (deadline and latency tracking from the message headers).
//! - [`session`]: a `zenoh::Config` from `[zenoh]` — peer or client,
//!   explicit endpoints, loopback by default, multicast scouting off.
//! - [`bridge`]: the bridge process (`flowbound-zenoh-bridge`), started and
//!   supervised by the launcher, off the control path.
//! - [`monitor`]: `flowbound monitor`, a terminal view of a run over Zenoh.
//! - [`remote`]: `flowbound remote`, sending a supply limit or a stop, or
//!   streaming a stick file as a remote operator station.
//! - [`pump`]: one pump across computers, the pump arbiter's messages over
//!   Zenoh (its end in `flowbound arbiter`, a stack's `flowbound stage
//!   pump-bridge`).
#![deny(missing_docs)]

pub mod bridge;
pub mod cli;
pub mod config;
pub mod guard;
pub mod keys;
pub mod monitor;
pub mod pump;
pub mod remote;
pub mod session;
pub mod status;

/// Errors of the bridge and its clients.
#[derive(Debug, thiserror::Error)]
pub enum ZenohError {
    /// Zenoh itself failed (opening the session, declaring a key).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// IPC with the stack failed.
    #[error("{0}")]
    Ipc(#[from] flowbound_ipc::IpcError),
    /// A file of the run folder could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Bad arguments (an endpoint, a run name), with what is wrong.
    #[error("{0}")]
    Usage(String),
}

impl ZenohError {
    /// Wraps a Zenoh error with what was being done.
    pub fn zenoh(what: &str, e: impl std::fmt::Display) -> Self {
        ZenohError::Zenoh(format!("{what}: {e}"))
    }
}
