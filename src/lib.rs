//! The `netmarl` binary's code as a library, so integration tests (`tests/*.rs`) can call
//! what the subcommands call. `src/main.rs` only parses arguments, initialises tracing and
//! hands over to one of these modules.
//!
//! - [`args`]: the flags shared by the roles (zenoh networking, the run spec) and the
//!   flag ↔ [`protocol::RunSpec`] round trip;
//! - [`roles`]: one module per single-role subcommand (`plant`, `agent`, `dashboard`,
//!   `sim`, `healthcheck`) and the shutdown signal they share;
//! - [`up`]: `netmarl up`, every role on loopback: the layout of ports and endpoints, the
//!   checks made before anything starts, the embedded run and the process supervisor;
//! - [`plant_check`]: `netmarl plant-check`, probe agents checking any plant against the
//!   plant protocol (a sans-IO checker and its zenoh loop);
//! - [`replicate`], [`bench`], [`bench_core`], [`keys`]: the other subcommands.
//!
//! The roles themselves live in `env-sim`, `agent-daemon` and `dashboard`; nothing here
//! computes a round.

// Every function within clippy.toml's 80 lines (tests aside): long ones hide logic.
#![warn(clippy::too_many_lines)]

pub mod args;
pub mod bench;
pub mod bench_core;
pub mod keys;
pub mod plant_check;
pub mod replicate;
pub mod roles;
pub mod up;
