//! One agent = one zenoh peer, as a core and a runtime (ARCHITECTURE.md, "Cores and
//! runtimes").
//!
//! - [`AgentCore`] (`core.rs`) holds the round logic: a sans-IO state machine around
//!   `marl_core::Agent`, fed [`Event`]s with the time, returning [`Command`]s. Nothing else
//!   here computes the algorithm or a round.
//! - [`run`] is the runtime: fetch the run spec, claim the data directory, load the
//!   checkpoint, declare (subscribers whose callbacks only decode and queue an event, the
//!   state queryable, presence), drive the core with `runtime::drive`, carry out its
//!   commands (`exec.rs`), and tear down in order: final checkpoint, publishers,
//!   subscribers and queryable, tokens, the HTTP server, the session.

// Long functions hide round logic (clippy.toml sets the threshold at 80 lines).
#![warn(clippy::too_many_lines)]

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use marl_core::{Agent, AgentError, AgentSnapshot, Model};
use protocol::checkpoint::{self, Loaded};
use protocol::wire::{self, Window};
use protocol::zenoh::liveliness::LivelinessToken;
use protocol::zenoh::pubsub::Subscriber;
use protocol::zenoh::query::Queryable;
use protocol::zenoh::sample::SampleKind;
use protocol::zenoh::{self, Wait};
use protocol::{Keys, Reject, RunSpec, SpecError};
use runtime::data_dir::DataDir;
use runtime::events::EventSender;
use runtime::http::Status;
use runtime::session::{Network, SessionHandle};
use runtime::{Clock, RuntimeError, ZenohResult};
use thiserror::Error;
use tracing::{info, warn};

pub mod core;
mod exec;
mod status;

pub use crate::core::{AgentCore, Command, Event, Restored};
use crate::exec::{AgentExec, keep_first};
use crate::status::{AgentStatus, reject};
pub use protocol::{AgentView, Counters};

/// Format tag of agent checkpoints.
pub const CHECKPOINT_FORMAT: &str = "netmarl-agent";

/// Bound of the event queue between zenoh callbacks and the round loop.
const EVENT_QUEUE: usize = 1024;

/// The callbacks accept gossip of any round: the round window is the core's to judge
/// (it knows the current round; a callback would have to share it).
const ANY_ROUND: Window = Window {
    now: 0,
    behind: 0,
    ahead: u64::MAX,
};

/// How to run one agent.
#[derive(Clone, Debug)]
pub struct AgentOptions {
    /// Agent id.
    pub id: usize,
    /// Run id (key prefix).
    pub run: String,
    /// Its zenoh session: its own (endpoints, scouting) or an embedded run's.
    pub network: Network,
    /// Where its checkpoint lives (`fresh`: discard another run's).
    pub data: DataDir,
    /// Address of `/healthz`, `/metrics`, `/state` (none: no HTTP).
    pub http: Option<SocketAddr>,
    /// Who may read `/state` and `/metrics` (a secure run's reader token; none: anyone).
    pub http_auth: Option<runtime::http::ReaderAuth>,
    /// How long to keep asking for the run spec before giving up.
    pub spec_timeout: Duration,
}

/// Why the agent stopped with an error.
#[derive(Debug, Error)]
pub enum DaemonError {
    /// Zenoh, the network configuration, the data directory, checkpoint I/O or HTTP.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// No valid run spec arrived in time.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The run spec's configuration is invalid.
    #[error("invalid run configuration: {0}")]
    Config(#[from] marl_core::ConfigError),
    /// This agent's id is not one of the run's.
    #[error("agent id {id} but the run has {n} agents")]
    IdOutOfRange {
        /// The id asked for.
        id: usize,
        /// Agents in the run.
        n: usize,
    },
    /// The checkpoint does not fit the run.
    #[error("{} does not fit this run; pass --fresh to discard it", path.display())]
    Restore {
        /// The checkpoint.
        path: PathBuf,
        /// Why.
        #[source]
        source: AgentError,
    },
    /// The critic diverged.
    #[error(transparent)]
    Agent(#[from] AgentError),
}

/// Runs agent `opts.id` until `shutdown` resolves; checkpoints on the way out and
/// returns its final view.
pub async fn run(
    opts: AgentOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<AgentView, DaemonError> {
    let keys = Keys::new(&opts.run).map_err(RuntimeError::from)?;
    let session = SessionHandle::connect(&opts.network).await?;
    let result = serve(&opts, &keys, session.session(), shutdown).await;
    let closed = session.close().await;
    let view = result?;
    closed?;
    Ok(view)
}

/// Everything between opening the session and closing it.
async fn serve(
    opts: &AgentOptions,
    keys: &Keys,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<AgentView, DaemonError> {
    let me = opts.id;
    let spec = fetch_spec(session, keys, opts.spec_timeout).await?;
    let model = Model::new(spec.config.clone())?;
    if me >= model.cfg.n {
        return Err(DaemonError::IdOutOfRange {
            id: me,
            n: model.cfg.n,
        });
    }
    opts.data
        .claim(&format!("agent-{me}"), &spec)
        .map_err(RuntimeError::from)?;
    let ckpt_path = opts.data.file(&format!("agent-{me}.ckpt"));
    let (agent, restored) = load(&model, me, &ckpt_path)?;
    let clock = Clock::new();
    // A neighbour unheard for a lease (the time in which zenoh notices a dead link) is
    // reported; on a shared session (an embedded run) every agent reaches every other.
    let unreachable_after = match &opts.network {
        Network::Own(net) => Duration::from_millis(net.lease_ms),
        Network::Shared(_) => crate::core::UNREACHABLE_AFTER,
    };
    let mut core = AgentCore::new(agent, &spec, restored, clock.now())
        .with_unreachable_after(unreachable_after);
    let (tx, mut rx) = runtime::events::channel(EVENT_QUEUE);
    let status = Arc::new(AgentStatus::new(core.view().clone(), tx.dropped_counter()));
    let http =
        runtime::http::serve_status(opts.http, status.clone(), opts.http_auth.clone()).await?;
    let declared = match Declared::new(session, keys, &model, me, &status, tx).await {
        Ok(d) => d,
        Err(e) => {
            runtime::http::stop(http).await;
            return Err(e.into());
        }
    };
    let mut exec = AgentExec::new(session, keys, me, ckpt_path, status.clone())?;
    info!(agent = me, run = %opts.run, n = model.cfg.n, k = model.k, "agent started");
    let ended = runtime::drive(&mut core, &mut exec, &mut rx, clock, shutdown).await;
    // Teardown, in order; every step runs, the first error is returned.
    let mut result = ended.map(|_| ());
    let mut last = Vec::new();
    core.stop(&mut last);
    for command in last {
        keep_first(
            &mut result,
            runtime::Executor::execute(&mut exec, command).map(|_| ()),
        );
    }
    info!(agent = me, steps = core.agent().steps(), "agent stopped");
    let (published, ready) = exec.close().await;
    keep_first(&mut result, published.map_err(DaemonError::from));
    keep_first(
        &mut result,
        declared.close(ready).await.map_err(DaemonError::from),
    );
    runtime::http::stop(http).await;
    result?;
    Ok(status.view())
}

async fn fetch_spec(
    session: &zenoh::Session,
    keys: &Keys,
    timeout: Duration,
) -> Result<RunSpec, DaemonError> {
    tokio::select! {
        s = protocol::fetch_spec(session, keys, timeout) => Ok(s?),
        () = tokio::time::sleep(timeout + Duration::from_secs(1)) => Err(SpecError::Timeout {
            key: keys.spec(),
            timeout,
        }
        .into()),
    }
}

/// The agent from its checkpoint, or a fresh one.
fn load(
    model: &Arc<Model>,
    me: usize,
    path: &Path,
) -> Result<(Agent, Option<Restored>), DaemonError> {
    match checkpoint::load::<AgentSnapshot>(path, CHECKPOINT_FORMAT).map_err(RuntimeError::from)? {
        Loaded::Fresh => Ok((Agent::new(model.clone(), me), None)),
        Loaded::Found {
            round,
            body,
            from_previous,
        } => {
            let steps = body.steps;
            let agent =
                Agent::restore(model.clone(), body).map_err(|source| DaemonError::Restore {
                    path: path.to_owned(),
                    source,
                })?;
            info!(
                agent = me,
                round, steps, from_previous, "resumed from checkpoint"
            );
            Ok((
                agent,
                Some(Restored {
                    round,
                    from_previous,
                }),
            ))
        }
    }
}

/// What the agent declared to receive and to be seen, undeclared in this order at the
/// end (the publishers went first, see [`AgentExec::close`]).
struct Declared {
    subscribers: Vec<Subscriber<()>>,
    state: Queryable<()>,
    presence: LivelinessToken,
}

impl Declared {
    async fn new(
        session: &zenoh::Session,
        keys: &Keys,
        model: &Model,
        me: usize,
        status: &Arc<AgentStatus>,
        tx: EventSender<Event>,
    ) -> Result<Self, RuntimeError> {
        let mut subscribers = message_subscribers(session, keys, model, me, status, &tx).await?;
        subscribers.push(alive_subscriber(session, keys, tx).await?);
        let state = state_queryable(session, keys, me, status).await?;
        // Presence last, after every subscriber and the queryable: declarations travel in
        // order on each link, so a peer that sees this token already routes gossip to us
        // (with it first, a peer could start round 0 before our gossip subscriber reached
        // it, and that round's message to us would go nowhere).
        let presence = session
            .liveliness()
            .declare_token(keys.alive_agent(me))
            .await
            .zenoh("declare presence")?;
        Ok(Self {
            subscribers,
            state,
            presence,
        })
    }

    /// Subscribers and queryable, then the tokens (presence, and readiness if declared).
    async fn close(self, ready: Option<LivelinessToken>) -> Result<(), RuntimeError> {
        let mut first = Ok(());
        for s in self.subscribers {
            keep_first(
                &mut first,
                s.undeclare().await.zenoh("undeclare a subscriber"),
            );
        }
        keep_first(
            &mut first,
            self.state
                .undeclare()
                .await
                .zenoh("undeclare the state queryable"),
        );
        keep_first(
            &mut first,
            self.presence.undeclare().await.zenoh("undeclare presence"),
        );
        if let Some(token) = ready {
            keep_first(
                &mut first,
                token.undeclare().await.zenoh("undeclare readiness"),
            );
        }
        first
    }
}

// The callbacks below decode, validate and queue; they never block and never decide.

/// A subscriber on `key` whose callback turns a sample into an event with `decode`, or
/// counts why it could not.
async fn subscribe(
    session: &zenoh::Session,
    key: String,
    what: &'static str,
    status: &Arc<AgentStatus>,
    tx: EventSender<Event>,
    decode: impl Fn(&str, &[u8]) -> Result<Event, Reject> + Send + Sync + 'static,
) -> Result<Subscriber<()>, RuntimeError> {
    let st = status.clone();
    session
        .declare_subscriber(key)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            match decode(sample.key_expr().as_str(), &bytes) {
                Ok(ev) => tx.send(ev),
                Err(r) => reject(&st, r, what),
            }
        })
        .await
        .zenoh(format!("declare the {what} subscriber"))
}

/// The plant's messages, this agent's reward and its neighbours' gossip.
async fn message_subscribers(
    session: &zenoh::Session,
    keys: &Keys,
    model: &Model,
    me: usize,
    status: &Arc<AgentStatus>,
    tx: &EventSender<Event>,
) -> Result<Vec<Subscriber<()>>, RuntimeError> {
    let (n, k) = (model.cfg.n, model.k);
    let plant = subscribe(
        session,
        keys.plant(),
        "plant",
        status,
        tx.clone(),
        move |_, b| wire::decode_plant(b, n).map(Event::Plant),
    );
    let kr = keys.clone();
    let reward = subscribe(
        session,
        keys.reward(me),
        "reward",
        status,
        tx.clone(),
        move |key, b| {
            let from = kr.parse_agent("reward", key).unwrap_or(usize::MAX);
            wire::decode_reward(b, from, me).map(Event::Reward)
        },
    );
    let kg = keys.clone();
    let gossip = subscribe(
        session,
        keys.gossip_to(me),
        "gossip",
        status,
        tx.clone(),
        move |key, b| {
            let (from, to) = kg.parse_gossip(key).ok_or(Reject::Sender)?;
            wire::decode_gossip(b, from, to, me, n, k, ANY_ROUND).map(Event::Gossip)
        },
    );
    Ok(vec![plant.await?, reward.await?, gossip.await?])
}

async fn alive_subscriber(
    session: &zenoh::Session,
    keys: &Keys,
    tx: EventSender<Event>,
) -> Result<Subscriber<()>, RuntimeError> {
    let kl = keys.clone();
    session
        .liveliness()
        .declare_subscriber(keys.alive_agents())
        .history(true)
        .callback(move |sample| {
            if let Some(agent) = kl.parse_agent("alive/agent", sample.key_expr().as_str()) {
                let up = sample.kind() == SampleKind::Put;
                tx.send(Event::Alive { agent, up });
            }
        })
        .await
        .zenoh("declare the liveliness subscriber")
}

async fn state_queryable(
    session: &zenoh::Session,
    keys: &Keys,
    me: usize,
    status: &Arc<AgentStatus>,
) -> Result<Queryable<()>, RuntimeError> {
    let st = status.clone();
    let key = keys.state(me);
    let reply_key = key.clone();
    session
        .declare_queryable(key)
        .callback(move |query| {
            if let Err(e) = query.reply(reply_key.clone(), st.state_json()).wait() {
                warn!(agent = me, "state reply failed: {e}");
            }
        })
        .await
        .zenoh("declare the state queryable")
}
