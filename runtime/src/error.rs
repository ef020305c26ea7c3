//! The runtime layer's error: what went wrong talking to the outside world.

use std::net::SocketAddr;

use thiserror::Error;

/// An error of a daemon's runtime (not of its core, which has none: it counts and drops).
#[derive(Debug, Error)]
pub enum RuntimeError {
    /// Zenoh refused an operation; `what` says which (`declare subscriber plant`, ...).
    #[error("zenoh: cannot {what}")]
    Zenoh {
        /// The operation.
        what: String,
        /// Zenoh's own error.
        #[source]
        source: protocol::zenoh::Error,
    },
    /// A listen endpoint is taken by another process (checked before zenoh tries, so the
    /// user reads one line instead of zenoh's per-endpoint errors).
    #[error("{endpoint} is already in use (is another netmarl process running?)")]
    PortInUse {
        /// The endpoint as configured (or its lossy-lane companion, named as such).
        endpoint: String,
    },
    /// The network configuration is invalid.
    #[error(transparent)]
    Net(#[from] protocol::net::NetError),
    /// The run id cannot be a key prefix.
    #[error(transparent)]
    RunId(#[from] protocol::keys::BadRunId),
    /// Checkpoint I/O.
    #[error(transparent)]
    Checkpoint(#[from] protocol::checkpoint::CheckpointError),
    /// The data directory belongs to another run, or cannot be used.
    #[error(transparent)]
    DataDir(#[from] crate::data_dir::DataDirError),
    /// The status HTTP server could not bind.
    #[error("http {addr}: {source}")]
    Http {
        /// The address.
        addr: SocketAddr,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// `.zenoh("declare subscriber plant")?` on a zenoh result: keeps zenoh's error as the
/// source and says which operation failed.
pub trait ZenohResult<T> {
    /// Maps zenoh's error into [`RuntimeError::Zenoh`].
    fn zenoh(self, what: impl Into<String>) -> Result<T, RuntimeError>;
}

impl<T> ZenohResult<T> for Result<T, protocol::zenoh::Error> {
    fn zenoh(self, what: impl Into<String>) -> Result<T, RuntimeError> {
        self.map_err(|source| RuntimeError::Zenoh {
            what: what.into(),
            source,
        })
    }
}
