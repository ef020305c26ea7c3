//! One agent = one zenoh peer. The daemon is thin: it turns network events into calls on
//! `marl_core::Agent` (observe → gossip → mix → act) and carries out what it returns;
//! nothing here computes the algorithm.
//!
//! Per round k (ARCHITECTURE.md, "Round protocol"): wait for the plant's `Step k` and the
//! private reward of round k; `observe`; publish `wt` to each intended neighbour on
//! `gossip/<me>/<j>`; wait until every expected neighbour (intended ∩ alive) delivered
//! round k or the gossip deadline passed; `mix` with what arrived; `act`; publish the
//! action for round k+1; checkpoint every `checkpoint_every` rounds.

use std::collections::{BTreeMap, BTreeSet};
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use marl_core::critic::CriticPoint;
use marl_core::{Agent, AgentError, AgentSnapshot, Model, Observation, Received};
use protocol::checkpoint::{self, Loaded};
use protocol::wire::{self, Window};
use protocol::zenoh::{self, Wait};
use protocol::{
    ActionMsg, GossipMsg, Keys, NetOptions, PROTOCOL_VERSION, PlantMsg, Reject, RejectCounters,
    RunSpec,
};
pub use protocol::{AgentView, Counters};
use thiserror::Error;
use tokio::sync::{Notify, mpsc};
use tracing::{info, warn};

mod http;

/// Format tag of agent checkpoints.
pub const CHECKPOINT_FORMAT: &str = "netmarl-agent";

/// How to run one agent.
#[derive(Clone, Debug)]
pub struct AgentOptions {
    /// Agent id.
    pub id: usize,
    /// Run id (key prefix).
    pub run: String,
    /// Zenoh endpoints and scouting.
    pub net: NetOptions,
    /// Directory for the checkpoint.
    pub data_dir: PathBuf,
    /// Address of `/healthz`, `/metrics`, `/state` (none: no HTTP).
    pub http: Option<SocketAddr>,
    /// How long to keep asking for the run spec before giving up.
    pub spec_timeout: Duration,
    /// A session shared by every role of an embedded run (then `net` is unused and the
    /// session is left open at the end); none: open one from `net`.
    pub shared_session: Option<zenoh::Session>,
}

/// Why the daemon stopped with an error.
#[derive(Debug, Error)]
pub enum DaemonError {
    /// Zenoh refused something.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The network configuration is invalid.
    #[error(transparent)]
    Net(#[from] protocol::net::NetError),
    /// Bad run id.
    #[error(transparent)]
    RunId(#[from] protocol::keys::BadRunId),
    /// No run spec arrived in time, or it was invalid.
    #[error("run spec: {0}")]
    Spec(String),
    /// Checkpoint I/O.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The HTTP endpoint could not bind.
    #[error("http {addr}: {source}")]
    Http {
        /// The address.
        addr: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
    /// The critic diverged.
    #[error(transparent)]
    Agent(#[from] AgentError),
}

fn zerr(e: impl std::fmt::Display) -> DaemonError {
    DaemonError::Zenoh(e.to_string())
}

/// Shared between the round loop, zenoh callbacks and the HTTP handlers.
pub(crate) struct Shared {
    view: Mutex<AgentView>,
    rejects: RejectCounters,
    inbox: Mutex<BTreeMap<usize, GossipMsg>>,
    inbox_notify: Notify,
    alive: Mutex<BTreeSet<usize>>,
    alive_notify: Notify,
    round_now: AtomicU64,
    events_dropped: AtomicU64,
    round_seconds: prometheus_client::metrics::histogram::Histogram,
}

impl Shared {
    /// The view with the parts other threads keep (peers, rejections, drops) filled in.
    pub(crate) fn view(&self) -> AgentView {
        let mut v = self.view.lock().expect("view lock").clone();
        v.peers_alive = self
            .alive
            .lock()
            .expect("alive lock")
            .iter()
            .copied()
            .collect();
        v.counters.rejected = self
            .rejects
            .snapshot()
            .into_iter()
            .filter(|(_, c)| *c > 0)
            .map(|(r, c)| (r.to_owned(), c))
            .collect();
        v.counters.events_dropped = self.events_dropped.load(Ordering::Relaxed);
        v
    }

    pub(crate) fn view_json(&self) -> String {
        serde_json::to_string(&self.view()).expect("view serialises")
    }

    /// Hands a decoded event to the round loop, counting it when the queue is full.
    fn forward(&self, tx: &mpsc::Sender<Event>, ev: Event) {
        if tx.try_send(ev).is_err() {
            self.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

enum Event {
    Plant(PlantMsg),
    Reward(u64, f64),
}

/// Bound of the event queue between zenoh callbacks and the round loop.
const EVENT_QUEUE: usize = 1024;
/// Rewards and steps kept while waiting for their partner message.
const PENDING_ROUNDS: usize = 8;

/// Runs agent `opts.id` until `shutdown` resolves; checkpoints on the way out and
/// returns its final view.
pub async fn run(
    opts: AgentOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<AgentView, DaemonError> {
    let keys = Keys::new(&opts.run)?;
    let me = opts.id;
    let (session, owned) = match &opts.shared_session {
        Some(s) => (s.clone(), false),
        None => (
            zenoh::open(protocol::zenoh_config(&opts.net)?)
                .await
                .map_err(zerr)?,
            true,
        ),
    };
    let spec = tokio::select! {
        s = protocol::fetch_spec(&session, &keys, opts.spec_timeout) => s.map_err(|e| DaemonError::Spec(e.to_string()))?,
        () = tokio::time::sleep(opts.spec_timeout + Duration::from_secs(1)) => return Err(DaemonError::Spec("timed out".into())),
    };
    let model = Model::new(spec.config.clone()).map_err(|e| DaemonError::Spec(e.to_string()))?;
    if me >= model.cfg.n {
        return Err(DaemonError::Spec(format!(
            "agent id {me} but the run has {} agents",
            model.cfg.n
        )));
    }
    let ckpt_path = opts.data_dir.join(format!("agent-{me}.ckpt"));
    let (mut agent, restored, restored_from_previous) =
        match checkpoint::load::<AgentSnapshot>(&ckpt_path, CHECKPOINT_FORMAT)? {
            Loaded::Fresh => (Agent::new(model.clone(), me), None, false),
            Loaded::Found {
                round,
                body,
                from_previous,
            } => {
                let steps = body.steps;
                let agent = Agent::restore(model.clone(), body)?;
                info!(
                    agent = me,
                    round, steps, from_previous, "resumed from checkpoint"
                );
                (agent, Some((round, steps)), from_previous)
            }
        };
    let shared = Arc::new(Shared {
        view: Mutex::new(AgentView {
            id: me,
            run: opts.run.clone(),
            restored,
            restored_from_previous,
            checkpoint_round: restored.map(|r| r.0),
            ..AgentView::default()
        }),
        rejects: RejectCounters::default(),
        inbox: Mutex::new(BTreeMap::new()),
        inbox_notify: Notify::new(),
        alive: Mutex::new(BTreeSet::new()),
        alive_notify: Notify::new(),
        round_now: AtomicU64::new(0),
        events_dropped: AtomicU64::new(0),
        round_seconds: prometheus_client::metrics::histogram::Histogram::new(
            prometheus_client::metrics::histogram::exponential_buckets(0.0005, 2.0, 14),
        ),
    });
    let probe = model.probe_point();
    update_view(&shared, &agent, &probe);
    let http = match opts.http {
        Some(addr) => Some(
            http::serve(addr, shared.clone())
                .await
                .map_err(|source| DaemonError::Http { addr, source })?,
        ),
        None => None,
    };

    // Zenoh callbacks: decode, validate, hand over. They never block.
    let (tx, mut rx) = mpsc::channel::<Event>(EVENT_QUEUE);
    let n = model.cfg.n;
    let k = model.k;
    let sh = shared.clone();
    let txp = tx.clone();
    let _plant_sub = session
        .declare_subscriber(keys.plant())
        .callback(
            move |sample| match wire::decode_plant(&sample.payload().to_bytes(), n) {
                Ok(msg) => sh.forward(&txp, Event::Plant(msg)),
                Err(r) => log_reject(&sh, r, "plant"),
            },
        )
        .await
        .map_err(zerr)?;
    let sh = shared.clone();
    let kr = keys.clone();
    let _reward_sub = session
        .declare_subscriber(keys.reward(me))
        .callback(move |sample| {
            let key = kr
                .parse_agent("reward", sample.key_expr().as_str())
                .unwrap_or(usize::MAX);
            match wire::decode_reward(&sample.payload().to_bytes(), key, me) {
                Ok(msg) => sh.forward(&tx, Event::Reward(msg.round, msg.reward)),
                Err(r) => log_reject(&sh, r, "reward"),
            }
        })
        .await
        .map_err(zerr)?;
    let sh = shared.clone();
    let kg = keys.clone();
    let _gossip_sub = session
        .declare_subscriber(keys.gossip_to(me))
        .callback(move |sample| {
            let Some((from, to)) = kg.parse_gossip(sample.key_expr().as_str()) else {
                log_reject(&sh, Reject::Sender, "gossip");
                return;
            };
            let window = Window {
                now: sh.round_now.load(Ordering::Acquire),
                behind: 0,
                ahead: 2,
            };
            match wire::decode_gossip(&sample.payload().to_bytes(), from, to, me, n, k, window) {
                Ok(msg) => {
                    let mut inbox = sh.inbox.lock().expect("inbox lock");
                    // Keep the newest round per neighbour (never a FIFO that could block).
                    if inbox.get(&from).is_none_or(|old| old.round <= msg.round) {
                        inbox.insert(from, msg);
                    }
                    drop(inbox);
                    sh.view.lock().expect("view lock").counters.gossip_received += 1;
                    sh.inbox_notify.notify_one();
                }
                Err(r) => log_reject(&sh, r, "gossip"),
            }
        })
        .await
        .map_err(zerr)?;
    let sh = shared.clone();
    let kl = keys.clone();
    let _alive_sub = session
        .liveliness()
        .declare_subscriber(keys.alive_agents())
        .history(true)
        .callback(move |sample| {
            if let Some(j) = kl.parse_agent("alive/agent", sample.key_expr().as_str()) {
                let mut alive = sh.alive.lock().expect("alive lock");
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => alive.insert(j),
                    zenoh::sample::SampleKind::Delete => alive.remove(&j),
                };
                drop(alive);
                sh.alive_notify.notify_one();
            }
        })
        .await
        .map_err(zerr)?;
    let _state_q = {
        let sh = shared.clone();
        let key = keys.state(me);
        let reply_key = key.clone();
        session
            .declare_queryable(key)
            .callback(move |query| {
                if let Err(e) = query.reply(reply_key.clone(), sh.view_json()).wait() {
                    warn!(agent = me, "state reply failed: {e}");
                }
            })
            .await
            .map_err(zerr)?
    };
    // Presence last, after every subscriber and the queryable: declarations travel in
    // order on each link, so a peer that sees this token already routes gossip to us (with
    // it first, a peer could start round 0 before our gossip subscriber reached it, and
    // that round's message to us would go nowhere).
    let _alive = session
        .liveliness()
        .declare_token(keys.alive_agent(me))
        .await
        .map_err(zerr)?;
    // Ready once every other agent of the run is seen (or after the start timeout): the
    // plant starts round 0 only when all agents are ready, so round 0's neighbours are
    // known. This runs beside the round loop, so a restarted agent rejoins at once.
    let ready_task = {
        let sh = shared.clone();
        let session = session.clone();
        let key = keys.ready_agent(me);
        let start_wait = Duration::from_millis(spec.timing.start_timeout_ms);
        tokio::spawn(async move {
            let deadline = tokio::time::Instant::now() + start_wait;
            loop {
                let notified = sh.alive_notify.notified();
                let seen = sh
                    .alive
                    .lock()
                    .expect("alive lock")
                    .iter()
                    .filter(|&&j| j != me)
                    .count();
                if seen + 1 >= n || tokio::time::Instant::now() >= deadline {
                    break;
                }
                let _ = tokio::time::timeout_at(deadline, notified).await;
            }
            let token = session.liveliness().declare_token(key).await;
            if let Err(e) = &token {
                warn!(agent = me, "cannot declare readiness: {e}");
            }
            // Hold the token for the session's lifetime.
            std::future::pending::<()>().await;
            drop(token);
        })
    };
    info!(agent = me, run = %opts.run, n, k, "agent ready");

    // Publishers are declared once (zenoh caches a declared key's routes); gossip ones on
    // first use, per neighbour.
    let action_pub = session
        .declare_publisher(keys.action(me))
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .express(true)
        .await
        .map_err(zerr)?;
    let telemetry_pub = session
        .declare_publisher(keys.telemetry(me))
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .await
        .map_err(zerr)?;
    let mut driver = Driver {
        me,
        keys: keys.clone(),
        session: session.clone(),
        action_pub,
        telemetry_pub,
        gossip_pubs: BTreeMap::new(),
        shared: shared.clone(),
        spec,
        steps: BTreeMap::new(),
        rewards: BTreeMap::new(),
        ckpt_path,
        last_ckpt_round: restored.map(|r| r.0),
        probe,
    };
    tokio::pin!(shutdown);
    let result = loop {
        tokio::select! {
            () = &mut shutdown => break Ok(()),
            ev = rx.recv() => {
                let Some(ev) = ev else { break Ok(()) };
                if let Err(e) = driver.on_event(&mut agent, ev).await {
                    break Err(e);
                }
            }
        }
    };
    // Graceful stop: flush the checkpoint, then let the session go (tokens undeclare).
    driver.checkpoint(&agent, driver.shared.round_now.load(Ordering::Acquire))?;
    info!(agent = me, steps = agent.steps(), "agent stopped");
    ready_task.abort();
    if let Some(h) = http {
        h.abort();
    }
    if owned {
        session.close().await.map_err(zerr)?;
    }
    result?;
    Ok(shared.view())
}

fn log_reject(sh: &Shared, r: Reject, what: &str) {
    let count = sh.rejects.count(r);
    // Log once per burst: the first, then every power of two.
    if count.is_power_of_two() {
        warn!(reason = r.as_str(), count, "rejected {what} message: {r}");
    }
}

fn update_view(shared: &Shared, agent: &Agent, probe: &CriticPoint) {
    let mut v = shared.view.lock().expect("view lock");
    v.q_probe = probe.q(agent.w());
    v.steps = agent.steps();
    v.theta = agent.theta().to_vec();
    v.w = agent.w().iter().copied().collect();
    v.mu = agent.mu();
    v.td_error = agent.last_td_error();
}

struct Driver {
    me: usize,
    keys: Keys,
    session: zenoh::Session,
    action_pub: zenoh::pubsub::Publisher<'static>,
    telemetry_pub: zenoh::pubsub::Publisher<'static>,
    gossip_pubs: BTreeMap<usize, zenoh::pubsub::Publisher<'static>>,
    shared: Arc<Shared>,
    spec: RunSpec,
    steps: BTreeMap<u64, PlantMsg>,
    rewards: BTreeMap<u64, f64>,
    ckpt_path: PathBuf,
    last_ckpt_round: Option<u64>,
    probe: CriticPoint,
}

impl Driver {
    async fn on_event(&mut self, agent: &mut Agent, ev: Event) -> Result<(), DaemonError> {
        match ev {
            Event::Plant(PlantMsg::Prompt { round, s, .. }) => {
                // Bootstrapping or a restarted plant: start a new chain at s.
                self.steps.clear();
                self.rewards.clear();
                agent.start(s);
                self.shared.view.lock().expect("view lock").counters.resyncs +=
                    u64::from(agent.steps() > 0);
                self.act(agent, round).await?;
            }
            Event::Plant(step @ PlantMsg::Step { .. }) => {
                self.steps.insert(step.round(), step);
            }
            Event::Reward(round, r) => {
                self.rewards.insert(round, r);
            }
        }
        // Process every round whose observation and reward are both here, oldest first.
        while let Some((&round, _)) = self
            .steps
            .iter()
            .find(|(r, _)| self.rewards.contains_key(r))
        {
            let step = self.steps.remove(&round).expect("present");
            let reward = self.rewards.remove(&round).expect("present");
            self.steps.retain(|r, _| *r > round);
            self.rewards.retain(|r, _| *r > round);
            self.on_round(agent, step, reward).await?;
        }
        while self.steps.len() > PENDING_ROUNDS {
            self.steps.pop_first();
        }
        while self.rewards.len() > PENDING_ROUNDS {
            self.rewards.pop_first();
        }
        Ok(())
    }

    async fn on_round(
        &mut self,
        agent: &mut Agent,
        step: PlantMsg,
        reward: f64,
    ) -> Result<(), DaemonError> {
        let PlantMsg::Step {
            round,
            s,
            actions,
            means,
            s_next,
            ..
        } = step
        else {
            return Ok(());
        };
        let started = Instant::now();
        let model = agent.model().clone();
        let obs = Observation {
            round,
            s,
            actions,
            means,
            s_next,
        };
        let point = Arc::new(model.point(obs.s, &obs.actions, &obs.means));
        let graph = model.topology.graph(round);
        let gossip = match agent.observe(&obs, reward, point.clone(), &graph) {
            Ok(g) => g,
            Err(AgentError::OutOfSequence(_)) => {
                // Missed rounds (or a restart): a new chain begins with this observation.
                agent.resync();
                self.shared.view.lock().expect("view lock").counters.resyncs += 1;
                agent.observe(&obs, reward, point, &graph)?
            }
            Err(e) => return Err(e.into()),
        };
        if let Some(g) = gossip {
            let payload = protocol::encode_round(&GossipMsg {
                v: PROTOCOL_VERSION,
                round,
                from: self.me,
                degree: g.degree,
                w: g.wt.iter().copied().collect(),
            });
            let intended = agent.pending_neighbours().to_vec();
            for &j in &intended {
                if !self.gossip_pubs.contains_key(&j) {
                    let p = self
                        .session
                        .declare_publisher(self.keys.gossip(self.me, j))
                        .congestion_control(zenoh::qos::CongestionControl::Drop)
                        .express(true)
                        .await
                        .map_err(zerr)?;
                    self.gossip_pubs.insert(j, p);
                }
                self.gossip_pubs[&j]
                    .put(payload.clone())
                    .await
                    .map_err(zerr)?;
            }
            {
                let mut v = self.shared.view.lock().expect("view lock");
                v.counters.gossip_sent += intended.len() as u64;
                v.counters.gossip_bytes_sent += (payload.len() * intended.len()) as u64;
            }
            let gossip_started = Instant::now();
            let timed_out = self.wait_for_gossip(round, &intended).await;
            let gossip_ms = gossip_started.elapsed().as_secs_f64() * 1e3;
            let inbox: Vec<GossipMsg> = {
                let inbox = self.shared.inbox.lock().expect("inbox lock");
                intended
                    .iter()
                    .filter_map(|j| inbox.get(j))
                    .filter(|m| m.round == round)
                    .cloned()
                    .collect()
            };
            let vectors: Vec<marl_core::nalgebra::DVector<f64>> = inbox
                .iter()
                .map(|m| marl_core::nalgebra::DVector::from_vec(m.w.clone()))
                .collect();
            let received: Vec<Received<'_>> = inbox
                .iter()
                .zip(&vectors)
                .map(|(m, w)| Received {
                    id: m.from,
                    round: m.round,
                    degree: m.degree,
                    wt: w,
                })
                .collect();
            let report = agent
                .mix(&received)
                .expect("a pending update exists after learning");
            let mut v = self.shared.view.lock().expect("view lock");
            v.degree = intended.len();
            v.neighbours = report
                .weights
                .iter()
                .map(|(j, _)| *j)
                .filter(|j| *j != self.me)
                .collect();
            for j in &v.neighbours.clone() {
                *v.mixed_from.entry(*j).or_default() += 1;
            }
            v.counters.clipped += report.clipped as u64;
            v.weights = report.weights;
            v.missing = report.missing;
            v.disagreement = report.disagreement;
            v.counters.gossip_timeouts += u64::from(timed_out);
            v.counters.gossip_ms_sum += gossip_ms;
        }
        self.act(agent, round + 1).await?;
        let took = started.elapsed().as_secs_f64();
        let telemetry = {
            let v = self.shared.view.lock().expect("view lock");
            protocol::TelemetryMsg {
                v: PROTOCOL_VERSION,
                round: round + 1,
                agent: self.me,
                steps: v.steps,
                mu: v.mu,
                td_error: v.td_error,
                degree: v.degree,
                neighbours: v.neighbours.clone(),
                missing: v.missing.clone(),
                disagreement: v.disagreement,
                q_probe: v.q_probe,
                round_seconds: took,
            }
        };
        self.telemetry_pub
            .put(protocol::encode(&telemetry))
            .await
            .map_err(zerr)?;
        self.shared.round_seconds.observe(took);
        {
            let mut v = self.shared.view.lock().expect("view lock");
            v.counters.round_ms_sum += took * 1e3;
            v.counters.timed_rounds += 1;
        }
        // Every `checkpoint_every` rounds since the last checkpoint (not `round % every`:
        // after missed rounds that would skip checkpoints).
        let every = self.spec.checkpoint_every.max(1);
        if self
            .last_ckpt_round
            .is_none_or(|last| round + 1 >= last + every)
        {
            self.checkpoint(agent, round + 1)?;
        }
        Ok(())
    }

    /// Waits until every expected neighbour (intended ∩ alive) delivered round `round`, or
    /// the deadline. Returns whether the deadline cut the wait short.
    async fn wait_for_gossip(&self, round: u64, intended: &[usize]) -> bool {
        let deadline = tokio::time::Instant::now()
            + Duration::from_millis(self.spec.timing.gossip_deadline_ms);
        loop {
            let notified = self.shared.inbox_notify.notified();
            let complete = {
                let alive = self.shared.alive.lock().expect("alive lock");
                let inbox = self.shared.inbox.lock().expect("inbox lock");
                intended
                    .iter()
                    .all(|j| !alive.contains(j) || inbox.get(j).is_some_and(|m| m.round >= round))
            };
            if complete {
                return false;
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return true;
            }
        }
    }

    async fn act(&mut self, agent: &mut Agent, round: u64) -> Result<(), DaemonError> {
        let action = agent.act()?;
        let msg = ActionMsg {
            v: PROTOCOL_VERSION,
            round,
            agent: self.me,
            a: action.a,
            eta: action.eta,
        };
        self.shared.round_now.store(round, Ordering::Release);
        self.action_pub
            .put(protocol::encode_round(&msg))
            .await
            .map_err(zerr)?;
        update_view(&self.shared, agent, &self.probe);
        let mut v = self.shared.view.lock().expect("view lock");
        v.round = round;
        v.counters.rounds += 1;
        Ok(())
    }

    fn checkpoint(&mut self, agent: &Agent, round: u64) -> Result<(), DaemonError> {
        if self.last_ckpt_round == Some(round) {
            return Ok(());
        }
        checkpoint::save(&self.ckpt_path, CHECKPOINT_FORMAT, round, &agent.snapshot())?;
        self.last_ckpt_round = Some(round);
        self.shared.view.lock().expect("view lock").checkpoint_round = Some(round);
        Ok(())
    }
}
