//! The error type of a stage, apart from the modules that raise it, so that
//! the runner, the plant I/O and the bridges do not import each other.

use std::path::PathBuf;

use flowbound_ipc::IpcError;

/// Errors of a stage.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The configuration is invalid (exit code 2).
    #[error(transparent)]
    Config(#[from] flowbound_model::ConfigError),
    /// IPC failed.
    #[error("{0}")]
    Ipc(#[from] IpcError),
    /// The run folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Setting up the stage or the boom failed.
    #[error("{0}")]
    Setup(String),
}

impl From<flowbound_stage::BuildError> for StageError {
    fn from(e: flowbound_stage::BuildError) -> Self {
        StageError::Setup(e.0)
    }
}
