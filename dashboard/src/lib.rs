//! The netmarl dashboard: an axum service that is itself a zenoh peer of the run. It
//! subscribes to the agents' telemetry and the plant's status, tracks liveliness, polls
//! the agents' state queryables once a second (for counters and the network
//! disagreement), records learning curves in SQLite, and serves REST JSON under
//! `/api/v1`, Prometheus text at `/metrics`, an OpenAPI document and a live page at `/`.
//!
//! [`router`] builds the HTTP surface from an [`AppState`]: the picture ([`Hub`], no I/O)
//! and the I/O handles ([`Io`]: history, token, the run's [`peers::Peers`] and the
//! single-flight state queries of [`states`]), so tests serve it on a hand-fed hub and a
//! fake peer, without any server or network.
//!
//! [`run`] is setup, serve until shutdown, then ordered teardown: the HTTP server drains,
//! the poll and sampler stop, a last history sample is written, the subscribers are
//! undeclared, and the session closes.

// Long functions hide logic (clippy.toml sets the threshold at 80 lines).
#![warn(clippy::too_many_lines)]

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use protocol::{Keys, NetOptions, RunSpec};
use runtime::RuntimeError;
use runtime::session::SessionHandle;
use thiserror::Error;
use tracing::info;

pub mod api;
pub mod app;
pub mod db;
pub mod edges;
pub mod hub;
mod metrics;
pub mod peers;
pub mod states;
mod tasks;

pub use api::router;
pub use app::{AppState, Io};
pub use hub::Hub;

/// How to run the dashboard.
#[derive(Clone, Debug)]
pub struct DashboardOptions {
    /// Run id.
    pub run: String,
    /// Zenoh endpoints: dial the plant and every agent (peers only see direct sessions).
    pub net: NetOptions,
    /// HTTP address (default 127.0.0.1: the API can pause the run).
    pub http: SocketAddr,
    /// History database file (none: no history).
    pub db: Option<PathBuf>,
    /// Discard the dashboard's history of another run instead of refusing it.
    pub fresh: bool,
    /// Rows kept per history series.
    pub retention: u64,
    /// Bearer token of the mutating endpoints (none: they answer 401).
    pub token: Option<String>,
    /// Who may read the page, the API and `/metrics` (a secure run's reader token; none:
    /// anyone who reaches the port). `/healthz` stays open.
    pub reader: Option<runtime::http::ReaderAuth>,
    /// How long to wait for the plant's run spec.
    pub spec_timeout: Duration,
    /// How long an agent's state query or a control request may take.
    pub state_timeout: Duration,
    /// Period of the state poll.
    pub poll_every: Duration,
    /// Period of the history sampler.
    pub sample_every: Duration,
    /// A session shared by every role of an embedded run (then `net` is unused and the
    /// session is left open at the end); none: open one from `net`.
    pub shared_session: Option<protocol::zenoh::Session>,
}

impl DashboardOptions {
    /// Defaults for run `run` on `http`.
    pub fn new(run: &str, http: SocketAddr) -> Self {
        Self {
            run: run.to_owned(),
            net: NetOptions::default(),
            http,
            db: None,
            fresh: false,
            retention: 100_000,
            token: None,
            reader: None,
            spec_timeout: Duration::from_secs(60),
            state_timeout: Duration::from_secs(1),
            poll_every: Duration::from_secs(1),
            sample_every: Duration::from_millis(250),
            shared_session: None,
        }
    }
}

/// Why the dashboard stopped with an error.
#[derive(Debug, Error)]
pub enum DashboardError {
    /// The runtime: zenoh, a port in use, the data directory, the HTTP server.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// Bad run id.
    #[error(transparent)]
    RunId(#[from] protocol::keys::BadRunId),
    /// No run spec, or a refused one.
    #[error(transparent)]
    Spec(#[from] protocol::SpecError),
    /// The spec is not a valid run (protocol's decode path checks this first).
    #[error("run spec: {0}")]
    BadSpec(#[from] marl_core::ConfigError),
    /// The history database.
    #[error(transparent)]
    Db(#[from] db::DbError),
}

/// The role name of the dashboard's files in a data directory.
pub const ROLE: &str = "dashboard";

/// Runs the dashboard until `shutdown` resolves.
pub async fn run(
    opts: DashboardOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), DashboardError> {
    let keys = Keys::new(&opts.run)?;
    // Bind first: a port in use is reported before anything else happens.
    let listener = tokio::net::TcpListener::bind(opts.http)
        .await
        .map_err(|source| RuntimeError::Http {
            addr: opts.http,
            source,
        })?;
    let session = SessionHandle::open(&opts.net, opts.shared_session.as_ref()).await?;
    let served = serve(&opts, &keys, session.session(), listener, shutdown).await;
    // Closed on every path, after serve undeclared what it declared.
    let closed = session.close().await;
    served?;
    closed?;
    info!("dashboard stopped");
    Ok(())
}

/// Waits for the spec, serves until `shutdown`, then tears down in order.
async fn serve(
    opts: &DashboardOptions,
    keys: &Keys,
    session: &protocol::zenoh::Session,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), DashboardError> {
    let mut shutdown = std::pin::pin!(shutdown);
    info!(run = %opts.run, "dashboard waiting for the plant's run spec");
    let spec = tokio::select! {
        s = protocol::fetch_spec(session, keys, opts.spec_timeout) => s?,
        () = &mut shutdown => return Ok(()),
    };
    let history = open_history(opts, &spec)?;
    let hub = Hub::new(spec)?;
    let peers = Arc::new(peers::ZenohPeers::new(
        session.clone(),
        keys.clone(),
        opts.state_timeout,
        hub.clone(),
    ));
    let subs = peers::Subscriptions::declare(session, keys, &hub).await?;
    let io = Arc::new(Io::new(hub.n(), peers.clone(), history, opts.token.clone()));
    let tasks = tasks::Tasks::start(&hub, &io, peers, opts.poll_every, opts.sample_every);
    let state = AppState {
        hub: hub.clone(),
        io: io.clone(),
    };
    let server = runtime::http::Server::serve(
        listener,
        runtime::http::guard_reads(router(state), opts.reader.clone()),
    )?;
    info!(
        "dashboard on http://{} (run `{}`, N = {})",
        server.local_addr(),
        opts.run,
        hub.n()
    );
    shutdown.await;
    // No request and no task asks zenoh anything once the subscribers go.
    server.shutdown().await;
    tasks.stop().await;
    // One last sample so the newest curve point is on disk.
    tasks::write_samples(&hub, &io).await;
    subs.undeclare().await?;
    Ok(())
}

/// Claims the history file for this run (see [`runtime::data_dir::claim_file`]: another
/// run's history is refused in one line naming the directory and `--fresh`), then opens it.
fn open_history(
    opts: &DashboardOptions,
    spec: &RunSpec,
) -> Result<Option<db::History>, DashboardError> {
    let Some(path) = &opts.db else {
        return Ok(None);
    };
    runtime::data_dir::claim_file(path, ROLE, spec, opts.fresh).map_err(RuntimeError::from)?;
    Ok(Some(db::History::open(path, &opts.run, opts.retention)?))
}
