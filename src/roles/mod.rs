//! The single-role subcommands: `netmarl plant`, `agent`, `dashboard`, `router`, `sim`
//! and `healthcheck`. Each module turns its flags into the role's options and runs it; the
//! roles themselves live in `env-sim`, `agent-daemon` and `dashboard`.

use anyhow::{Context, Result};

pub mod agent;
pub mod dashboard;
pub mod healthcheck;
pub mod plant;
pub mod router;
mod signal;
pub mod sim;

pub use signal::shutdown_signal;

/// The multi-threaded tokio runtime every networked subcommand runs on.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}
