//! The netmarl dashboard: an axum service that is itself a zenoh peer of the run. It
//! subscribes to the agents' telemetry and the plant's status, tracks liveliness, polls
//! the agents' state queryables once a second (for counters and the network
//! disagreement), records learning curves in SQLite, and serves REST JSON under
//! `/api/v1`, Prometheus text at `/metrics`, an OpenAPI document and a live page at `/`.
//!
//! [`router`] builds the HTTP surface from a [`Hub`] without any server or network, so
//! tests call it directly.

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use protocol::{AgentView, Keys, NetOptions, wire};
use thiserror::Error;
use tracing::{info, warn};

pub mod api;
pub mod db;
pub mod hub;
mod metrics;

pub use api::router;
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
    /// Rows kept per history series.
    pub retention: u64,
    /// Bearer token of the mutating endpoints (none: they answer 401).
    pub token: Option<String>,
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
            retention: 100_000,
            token: None,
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
    /// Zenoh refused something.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// Bad network configuration.
    #[error(transparent)]
    Net(#[from] protocol::net::NetError),
    /// Bad run id.
    #[error(transparent)]
    RunId(#[from] protocol::keys::BadRunId),
    /// No run spec.
    #[error(transparent)]
    Spec(#[from] protocol::SpecError),
    /// The spec is not a valid run.
    #[error("run spec: {0}")]
    BadSpec(String),
    /// The history database.
    #[error(transparent)]
    Db(#[from] db::DbError),
    /// The history database's directory could not be created.
    #[error("cannot create {}: {source}", dir.display())]
    DataDir {
        /// The directory.
        dir: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// HTTP bind failed.
    #[error("http {addr}: {source}")]
    Http {
        /// The address.
        addr: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
}

fn zerr(e: impl std::fmt::Display) -> DashboardError {
    DashboardError::Zenoh(e.to_string())
}

/// Runs the dashboard until `shutdown` resolves.
pub async fn run(
    opts: DashboardOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), DashboardError> {
    let keys = Keys::new(&opts.run)?;
    // Bind first: a port in use is reported before anything else happens.
    let listener = tokio::net::TcpListener::bind(opts.http)
        .await
        .map_err(|source| DashboardError::Http {
            addr: opts.http,
            source,
        })?;
    let (session, owned) = match &opts.shared_session {
        Some(s) => (s.clone(), false),
        None => (
            protocol::zenoh::open(protocol::zenoh_config(&opts.net)?)
                .await
                .map_err(zerr)?,
            true,
        ),
    };
    info!(run = %opts.run, "dashboard waiting for the plant's run spec");
    let mut shutdown = Box::pin(shutdown);
    let spec = tokio::select! {
        s = protocol::fetch_spec(&session, &keys, opts.spec_timeout) => s?,
        () = &mut shutdown => {
            if owned {
                session.close().await.map_err(zerr)?;
            }
            return Ok(());
        }
    };
    let history = match &opts.db {
        Some(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|source| DashboardError::DataDir {
                    dir: dir.to_owned(),
                    source,
                })?;
            }
            Some(db::History::open(path, &opts.run, opts.retention)?)
        }
        None => None,
    };
    let hub = Hub::build(
        spec,
        history,
        opts.token.clone(),
        Some(session.clone()),
        opts.state_timeout,
    )
    .map_err(DashboardError::BadSpec)?;
    let n = hub.n();
    let _subs = subscribe(&session, &keys, &hub, n).await?;
    let poller = tokio::spawn(poll_states(hub.clone(), opts.poll_every));
    let sampler = tokio::spawn(sample_history(hub.clone(), opts.sample_every));
    let app = router(hub.clone());
    info!(
        "dashboard on http://{} (run `{}`, N = {n})",
        opts.http, opts.run
    );
    let served = axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await;
    poller.abort();
    sampler.abort();
    // One last sample so the newest curve point is on disk.
    write_samples(&hub).await;
    if owned {
        session.close().await.map_err(zerr)?;
    }
    served.map_err(|source| DashboardError::Http {
        addr: opts.http,
        source,
    })?;
    info!("dashboard stopped");
    Ok(())
}

/// The dashboard's subscriptions; dropping them undeclares.
struct Subscriptions {
    _handles: Vec<protocol::zenoh::pubsub::Subscriber<()>>,
}

async fn subscribe(
    session: &protocol::zenoh::Session,
    keys: &Keys,
    hub: &Arc<Hub>,
    n: usize,
) -> Result<Subscriptions, DashboardError> {
    let mut handles = Vec::new();
    let (h, k) = (hub.clone(), keys.clone());
    handles.push(
        session
            .declare_subscriber(keys.telemetries())
            .callback(move |sample| {
                let Some(i) = k.parse_agent("telemetry", sample.key_expr().as_str()) else {
                    h.rejects.count(protocol::Reject::Sender);
                    return;
                };
                match wire::decode_telemetry(&sample.payload().to_bytes(), i, n) {
                    Ok(m) => h.on_telemetry(m),
                    Err(r) => {
                        h.rejects.count(r);
                    }
                }
            })
            .await
            .map_err(zerr)?,
    );
    let h = hub.clone();
    handles.push(
        session
            .declare_subscriber(keys.plant_status())
            .callback(move |sample| {
                match wire::decode_plant_status(&sample.payload().to_bytes(), n) {
                    Ok(m) => h.on_plant_status(m),
                    Err(r) => {
                        h.rejects.count(r);
                    }
                }
            })
            .await
            .map_err(zerr)?,
    );
    let (h, k) = (hub.clone(), keys.clone());
    handles.push(
        session
            .liveliness()
            .declare_subscriber(keys.alive_agents())
            .history(true)
            .callback(move |sample| {
                if let Some(i) = k
                    .parse_agent("alive/agent", sample.key_expr().as_str())
                    .filter(|i| *i < n)
                {
                    h.on_agent_alive(i, sample.kind() == protocol::zenoh::sample::SampleKind::Put);
                }
            })
            .await
            .map_err(zerr)?,
    );
    let h = hub.clone();
    handles.push(
        session
            .liveliness()
            .declare_subscriber(keys.alive_plant())
            .history(true)
            .callback(move |sample| {
                h.on_plant_alive(sample.kind() == protocol::zenoh::sample::SampleKind::Put);
            })
            .await
            .map_err(zerr)?,
    );
    Ok(Subscriptions { _handles: handles })
}

/// Every `every`, asks every agent's state queryable at once and hands the answers over.
async fn poll_states(hub: Arc<Hub>, every: Duration) {
    let Some(session) = hub.session.clone() else {
        return;
    };
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let replies = match session
            .get(hub.keys.states())
            .timeout(hub.state_timeout)
            .await
        {
            Ok(r) => r,
            Err(e) => {
                warn!("state poll failed: {e}");
                continue;
            }
        };
        let mut views = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                match serde_json::from_slice::<AgentView>(&sample.payload().to_bytes()) {
                    Ok(v) => views.push(v),
                    Err(_) => {
                        hub.rejects.count(protocol::Reject::Malformed);
                    }
                }
            }
        }
        hub.on_poll(views);
    }
}

async fn write_samples(hub: &Arc<Hub>) {
    let samples = hub.take_samples();
    if samples.is_empty() || hub.history.is_none() {
        return;
    }
    let h = hub.clone();
    let written =
        tokio::task::spawn_blocking(move || h.history.as_ref().map(|db| db.insert(&samples))).await;
    if let Ok(Some(Err(e))) = written {
        warn!("history write failed: {e}");
    }
}

/// Every `every`, writes the due history samples; enforces the retention every minute.
async fn sample_history(hub: Arc<Hub>, every: Duration) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_retention = tokio::time::Instant::now();
    loop {
        tick.tick().await;
        write_samples(&hub).await;
        if last_retention.elapsed() >= Duration::from_secs(60) {
            last_retention = tokio::time::Instant::now();
            let h = hub.clone();
            let _ = tokio::task::spawn_blocking(move || {
                if let Some(db) = &h.history
                    && let Err(e) = db.enforce_retention()
                {
                    warn!("history retention failed: {e}");
                }
            })
            .await;
        }
    }
}
