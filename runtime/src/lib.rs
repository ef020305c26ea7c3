//! What every netmarl daemon's runtime shares, written once.
//!
//! A daemon is a **core** and a **runtime** (ARCHITECTURE.md, "Cores and runtimes"). The
//! core is a pure state machine implementing [`Core`]: events in, commands out, time a
//! value passed in. This crate holds everything around it that the plant, the agents and
//! the dashboard have in common:
//!
//! - [`drive`]: the one event loop (bounded channel of events, the core's armed deadline,
//!   the shutdown future) and [`Executor`], the trait a daemon's command executor
//!   implements;
//! - [`events`]: the bounded queue zenoh callbacks feed, counting what a full queue drops;
//! - [`session`]: open a zenoh session, or share the embedded run's, and close it in order;
//! - [`redial`]: with discovery on, dial a gossip-found peer again once its session is lost;
//! - [`http`]: the status server (`/healthz`, `/state`, `/metrics`) with graceful shutdown;
//! - [`metrics`]: helpers over prometheus-client and the OpenMetrics content type;
//! - [`deadline`]: waits that follow each peer's record (pure, fed by the cores);
//! - [`data_dir`]: the rule by which a role claims its files in a data directory;
//! - [`RuntimeError`]: the layer's error, keeping zenoh's error as its source.
//!
//! **Invariant: nothing here computes the algorithm or a round.** Round logic lives in the
//! cores, which never see this crate's handles.

// Every function within clippy.toml's 80 lines: long ones hide logic.
#![warn(clippy::too_many_lines)]

pub mod data_dir;
pub mod deadline;
mod drive;
mod error;
pub mod events;
pub mod http;
pub mod metrics;
pub mod redial;
pub mod session;

pub use drive::{Clock, Core, Ended, Executor, Flow, Input, PRECISE_LEAD, drive};
pub use error::{RuntimeError, ZenohResult};
