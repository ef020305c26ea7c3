//! The plant service standing in for the hardware. It serves the run spec, drives the
//! rounds (DESIGN.md §3) with `marl_core::env::Plant`, sends each agent its private
//! reward on its own key, and treats a missing action as actuator 0 (counted).
//!
//! Round k: publish rewards `r_{k+1}` and `Step k` (`s_k, a_k, m_k, s_{k+1}`); collect
//! the actions of round k+1 until every live agent answered or the action deadline
//! passed; step the dynamics; repeat. Round 0 starts with a `Prompt` once every agent
//! is ready (or the start timeout passed); a restarted plant resumes from its checkpoint
//! with a `Prompt` at the checkpointed state.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use marl_core::Model;
use marl_core::env::Plant;
use protocol::checkpoint::{self, Loaded};
use protocol::wire::{self, Window};
use protocol::zenoh::{self, Wait};
use protocol::{
    ActionMsg, Command, ControlReply, Keys, NetOptions, PROTOCOL_VERSION, PlantMsg, PlantStatusMsg,
    RejectCounters, RewardMsg, RunSpec,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tokio::sync::Notify;
use tracing::{info, warn};

mod http;

/// Format tag of plant checkpoints.
pub const CHECKPOINT_FORMAT: &str = "netmarl-plant";

/// How to run the plant.
#[derive(Clone, Debug)]
pub struct PlantOptions {
    /// The run it serves.
    pub spec: RunSpec,
    /// Zenoh endpoints (the plant listens; agents dial it).
    pub net: NetOptions,
    /// Directory for the checkpoint.
    pub data_dir: PathBuf,
    /// Address of `/healthz`, `/metrics`, `/state`.
    pub http: Option<SocketAddr>,
    /// Stop after this many rounds (none: run until shutdown).
    pub rounds: Option<u64>,
    /// A session shared by every role of an embedded run (then `net` is unused and the
    /// session is left open at the end); none: open one from `net`.
    pub shared_session: Option<zenoh::Session>,
}

/// Why the plant stopped with an error.
#[derive(Debug, Error)]
pub enum PlantError {
    /// Zenoh refused something.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// Bad network configuration.
    #[error(transparent)]
    Net(#[from] protocol::net::NetError),
    /// Bad run id.
    #[error(transparent)]
    RunId(#[from] protocol::keys::BadRunId),
    /// Invalid run configuration.
    #[error("invalid run configuration: {0}")]
    Config(#[from] marl_core::ConfigError),
    /// Checkpoint I/O.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// HTTP bind failed.
    #[error("http {addr}: {source}")]
    Http {
        /// The address.
        addr: SocketAddr,
        /// The error.
        source: std::io::Error,
    },
}

fn zerr(e: impl std::fmt::Display) -> PlantError {
    PlantError::Zenoh(e.to_string())
}

/// What the plant checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct PlantCheckpoint {
    /// The next round to collect actions for.
    round: u64,
    /// State and noise stream.
    plant: Plant,
    /// Sum of the averaged rewards of every round so far (the running average's numerator).
    #[serde(default)]
    reward_sum: f64,
    /// Rounds in `reward_sum`.
    #[serde(default)]
    reward_rounds: u64,
}

/// What the plant exposes on `/state`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct PlantView {
    /// Run id.
    pub run: String,
    /// Agents in the run.
    pub n: usize,
    /// Round being collected.
    pub round: u64,
    /// Current state s.
    pub s: f64,
    /// Rounds applied since this process started.
    pub rounds_run: u64,
    /// Rounds per second over the last 100 rounds.
    pub rounds_per_second: f64,
    /// Averaged reward of the last round.
    pub mean_reward: f64,
    /// Averaged reward over the last 100 rounds.
    pub mean_reward_window: f64,
    /// Averaged reward over every round of the run (kept across plant restarts).
    pub mean_reward_running: f64,
    /// Whether the run is paused (`control` queryable).
    pub paused: bool,
    /// Missing actions (actuator read 0), total.
    pub missing_actions: u64,
    /// Missing actions in the last round.
    pub last_missing: usize,
    /// Missing actions per agent.
    pub missing_by_agent: BTreeMap<usize, u64>,
    /// Agents whose liveliness the plant sees.
    pub alive: Vec<usize>,
    /// Sum of the waits for actions, milliseconds (mean = sum / rounds_run).
    pub wait_ms_sum: f64,
    /// Wall time since round 0 of this process started, seconds.
    pub elapsed_s: f64,
    /// Longest wait for actions in a round, milliseconds.
    pub max_wait_ms: f64,
    /// Rounds where the wait went past the deadline (should stay 0).
    pub rounds_over_deadline: u64,
    /// Round restored from a checkpoint at start.
    pub restored_round: Option<u64>,
    /// Whether `rounds` were all run.
    pub finished: bool,
}

pub(crate) struct Shared {
    view: Mutex<PlantView>,
    rejects: RejectCounters,
    actions: Mutex<BTreeMap<usize, ActionMsg>>,
    actions_notify: Notify,
    alive: Mutex<BTreeSet<usize>>,
    ready: Mutex<BTreeSet<usize>>,
    ready_notify: Notify,
    round_now: AtomicU64,
    paused: AtomicBool,
    resume_notify: Notify,
    wait_seconds: prometheus_client::metrics::histogram::Histogram,
}

impl Shared {
    /// The view with the live agents (kept by the liveliness callback) filled in.
    pub(crate) fn view(&self) -> PlantView {
        let mut v = self.view.lock().expect("view lock").clone();
        v.alive = self
            .alive
            .lock()
            .expect("alive lock")
            .iter()
            .copied()
            .collect();
        v.paused = self.paused.load(Ordering::Acquire);
        v
    }

    /// The per-round status message for dashboards.
    fn status(&self) -> PlantStatusMsg {
        let v = self.view();
        PlantStatusMsg {
            v: PROTOCOL_VERSION,
            round: v.round,
            s: v.s,
            reward: v.mean_reward,
            reward_window: v.mean_reward_window,
            reward_running: v.mean_reward_running,
            rounds_per_second: v.rounds_per_second,
            missing: v.last_missing,
            alive: v.alive,
            paused: v.paused,
        }
    }

    pub(crate) fn view_json(&self) -> String {
        serde_json::to_string(&self.view()).expect("view serialises")
    }
}

/// Runs the plant until `shutdown` or the round limit; checkpoints on the way out.
pub async fn run(
    opts: PlantOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<PlantView, PlantError> {
    let spec = opts.spec.clone();
    let keys = Keys::new(&spec.run)?;
    let model = Model::new(spec.config.clone())?;
    let n = model.cfg.n;
    let ckpt_path = opts.data_dir.join("plant.ckpt");
    let (mut plant, mut round, restored, mut reward_sum, mut reward_rounds) =
        match checkpoint::load::<PlantCheckpoint>(&ckpt_path, CHECKPOINT_FORMAT)? {
            Loaded::Fresh => (Plant::new(&model.cfg), 0, None, 0.0, 0),
            Loaded::Found {
                body,
                from_previous,
                ..
            } => {
                info!(
                    round = body.round,
                    from_previous, "plant resumed from checkpoint"
                );
                (
                    body.plant,
                    body.round,
                    Some(body.round),
                    body.reward_sum,
                    body.reward_rounds,
                )
            }
        };
    let shared = Arc::new(Shared {
        view: Mutex::new(PlantView {
            run: spec.run.clone(),
            n,
            round,
            s: plant.state(),
            restored_round: restored,
            mean_reward_running: if reward_rounds > 0 {
                reward_sum / reward_rounds as f64
            } else {
                0.0
            },
            ..PlantView::default()
        }),
        rejects: RejectCounters::default(),
        actions: Mutex::new(BTreeMap::new()),
        actions_notify: Notify::new(),
        alive: Mutex::new(BTreeSet::new()),
        ready: Mutex::new(BTreeSet::new()),
        ready_notify: Notify::new(),
        round_now: AtomicU64::new(round),
        paused: AtomicBool::new(false),
        resume_notify: Notify::new(),
        wait_seconds: prometheus_client::metrics::histogram::Histogram::new(
            prometheus_client::metrics::histogram::exponential_buckets(0.0005, 2.0, 14),
        ),
    });
    let http = match opts.http {
        Some(addr) => Some(
            http::serve(addr, shared.clone())
                .await
                .map_err(|source| PlantError::Http { addr, source })?,
        ),
        None => None,
    };
    let (session, owned) = match &opts.shared_session {
        Some(s) => (s.clone(), false),
        None => (
            zenoh::open(protocol::zenoh_config(&opts.net)?)
                .await
                .map_err(zerr)?,
            true,
        ),
    };
    let spec_json = serde_json::to_vec(&spec).expect("spec serialises");
    let spec_key = keys.spec();
    let reply_key = spec_key.clone();
    let _spec_q = session
        .declare_queryable(spec_key)
        .callback(move |q| {
            if let Err(e) = q.reply(reply_key.clone(), spec_json.clone()).wait() {
                warn!("spec reply failed: {e}");
            }
        })
        .await
        .map_err(zerr)?;
    let _alive = session
        .liveliness()
        .declare_token(keys.alive_plant())
        .await
        .map_err(zerr)?;
    let _alive_sub = track(
        &session,
        &shared,
        &keys,
        keys.alive_agents(),
        "alive/agent",
        |s| &s.alive,
    )
    .await?;
    let _ready_sub = track(
        &session,
        &shared,
        &keys,
        keys.ready_agents(),
        "ready/agent",
        |s| &s.ready,
    )
    .await?;
    let sh = shared.clone();
    let ka = keys.clone();
    let _action_sub = session
        .declare_subscriber(keys.actions())
        .callback(move |sample| {
            let Some(agent) = ka.parse_agent("action", sample.key_expr().as_str()) else {
                return;
            };
            let window = Window {
                now: sh.round_now.load(Ordering::Acquire),
                behind: 0,
                ahead: 0,
            };
            match wire::decode_action(&sample.payload().to_bytes(), agent, n, window) {
                Ok(msg) => {
                    sh.actions.lock().expect("actions lock").insert(agent, msg);
                    sh.actions_notify.notify_one();
                }
                Err(r) => {
                    let c = sh.rejects.count(r);
                    if c.is_power_of_two() {
                        warn!(reason = r.as_str(), count = c, "rejected action: {r}");
                    }
                }
            }
        })
        .await
        .map_err(zerr)?;

    let sh = shared.clone();
    let control_key = keys.control();
    let reply_key = control_key.clone();
    let _control_q = session
        .declare_queryable(control_key)
        .callback(move |q| {
            let bytes = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let answer = match wire::decode_control(&bytes) {
                Ok(req) => {
                    match req.command {
                        Command::Pause => sh.paused.store(true, Ordering::Release),
                        Command::Resume => {
                            sh.paused.store(false, Ordering::Release);
                            sh.resume_notify.notify_one();
                        }
                        Command::Status => {}
                    }
                    let paused = sh.paused.load(Ordering::Acquire);
                    info!(command = ?req.command, paused, "control request");
                    Ok(protocol::encode(&ControlReply {
                        v: PROTOCOL_VERSION,
                        paused,
                        round: sh.round_now.load(Ordering::Acquire),
                    }))
                }
                Err(r) => {
                    sh.rejects.count(r);
                    Err(r.to_string())
                }
            };
            let sent = match answer {
                Ok(body) => q.reply(reply_key.clone(), body).wait(),
                Err(e) => q.reply_err(e).wait(),
            };
            if let Err(e) = sent {
                warn!("control reply failed: {e}");
            }
        })
        .await
        .map_err(zerr)?;

    tokio::pin!(shutdown);
    let timing = spec.timing.clone();
    // Start: every agent ready, or the start timeout.
    let start_deadline =
        tokio::time::Instant::now() + Duration::from_millis(timing.start_timeout_ms);
    loop {
        let ready = shared.ready.lock().expect("ready lock").len();
        if ready >= n || tokio::time::Instant::now() >= start_deadline {
            info!(ready, n, round, "plant starting");
            break;
        }
        tokio::select! {
            () = &mut shutdown => return finish(&shared, owned.then_some(&session), http, &ckpt_path, round, &plant, (reward_sum, reward_rounds)).await,
            _ = tokio::time::timeout_at(start_deadline, shared.ready_notify.notified()) => {}
        }
    }
    let mut rewards_window: VecDeque<f64> = VecDeque::with_capacity(100);
    let mut times: VecDeque<Instant> = VecDeque::with_capacity(100);
    let action_deadline = Duration::from_millis(timing.action_deadline_ms);
    let period = Duration::from_millis(timing.period_ms);
    let mut rounds_run = 0u64;
    let mut last_log = Instant::now();
    let run_started = Instant::now();
    // Publishers are declared once: zenoh then resolves each key and caches its routes
    // once, instead of on every put (route lookup was the top entry of the round's profile).
    let declare = |key: String| {
        session
            .declare_publisher(key)
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .express(true)
    };
    let plant_pub = declare(keys.plant()).await.map_err(zerr)?;
    let status_pub = declare(keys.plant_status()).await.map_err(zerr)?;
    let mut reward_pubs = Vec::with_capacity(n);
    for i in 0..n {
        reward_pubs.push(declare(keys.reward(i)).await.map_err(zerr)?);
    }
    // Ask for the first actions of this incarnation.
    shared.round_now.store(round, Ordering::Release);
    shared.actions.lock().expect("actions lock").clear();
    plant_pub
        .put(protocol::encode_round(&PlantMsg::Prompt {
            v: PROTOCOL_VERSION,
            round,
            s: plant.state(),
        }))
        .await
        .map_err(zerr)?;
    loop {
        // Paused: hold before collecting the next round; say so every second.
        if shared.paused.load(Ordering::Acquire) {
            shared.view.lock().expect("view lock").paused = true;
            info!(round, "paused");
            loop {
                let resumed = shared.resume_notify.notified();
                if !shared.paused.load(Ordering::Acquire) {
                    break;
                }
                status_pub
                    .put(protocol::encode(&shared.status()))
                    .await
                    .map_err(zerr)?;
                tokio::select! {
                    () = &mut shutdown => return finish(&shared, owned.then_some(&session), http, &ckpt_path, round, &plant, (reward_sum, reward_rounds)).await,
                    _ = tokio::time::timeout(Duration::from_secs(1), resumed) => {}
                }
            }
            info!(round, "resumed");
        }
        let round_started = Instant::now();
        // Collect the actions of `round`.
        let deadline = tokio::time::Instant::now() + action_deadline;
        loop {
            let notified = shared.actions_notify.notified();
            let complete = {
                let alive = shared.alive.lock().expect("alive lock");
                let got = shared.actions.lock().expect("actions lock");
                alive
                    .iter()
                    .all(|j| got.get(j).is_some_and(|m| m.round == round))
                    && !alive.is_empty()
            };
            if complete {
                break;
            }
            tokio::select! {
                () = &mut shutdown => return finish(&shared, owned.then_some(&session), http, &ckpt_path, round, &plant, (reward_sum, reward_rounds)).await,
                r = tokio::time::timeout_at(deadline, notified) => if r.is_err() { break },
            }
        }
        let waited = round_started.elapsed();
        shared.wait_seconds.observe(waited.as_secs_f64());
        let got = std::mem::take(&mut *shared.actions.lock().expect("actions lock"));
        let mut actions = vec![0.0; n];
        let mut means = vec![0.0; n];
        let mut missing = Vec::new();
        for i in 0..n {
            match got.get(&i).filter(|m| m.round == round) {
                Some(m) => {
                    actions[i] = m.a;
                    means[i] = m.eta;
                }
                None => missing.push(i),
            }
        }
        let out = plant.step(&model.env, &actions);
        let rbar = out.rewards.iter().sum::<f64>() / n as f64;
        reward_sum += rbar;
        reward_rounds += 1;
        // The next round's actions may arrive as soon as Step is out: open the window first.
        shared.round_now.store(round + 1, Ordering::Release);
        for (i, r) in out.rewards.iter().enumerate() {
            reward_pubs[i]
                .put(protocol::encode_round(&RewardMsg {
                    v: PROTOCOL_VERSION,
                    round,
                    agent: i,
                    reward: *r,
                }))
                .await
                .map_err(zerr)?;
        }
        let step = PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round,
            s: out.s,
            actions,
            means,
            s_next: out.s_next,
            missing: missing.clone(),
        };
        plant_pub
            .put(protocol::encode_round(&step))
            .await
            .map_err(zerr)?;
        rounds_run += 1;
        {
            if rewards_window.len() == 100 {
                rewards_window.pop_front();
            }
            rewards_window.push_back(rbar);
            if times.len() == 100 {
                times.pop_front();
            }
            times.push_back(Instant::now());
            let mut v = shared.view.lock().expect("view lock");
            v.round = round + 1;
            v.s = out.s_next;
            v.rounds_run = rounds_run;
            v.mean_reward = rbar;
            v.mean_reward_window = rewards_window.iter().sum::<f64>() / rewards_window.len() as f64;
            v.mean_reward_running = reward_sum / reward_rounds as f64;
            v.last_missing = missing.len();
            v.paused = false;
            if times.len() > 1 {
                let span = times
                    .back()
                    .expect("len > 1")
                    .duration_since(*times.front().expect("len > 1"));
                v.rounds_per_second = (times.len() - 1) as f64 / span.as_secs_f64().max(1e-9);
            }
            v.missing_actions += missing.len() as u64;
            for &i in &missing {
                *v.missing_by_agent.entry(i).or_default() += 1;
            }
            let waited_ms = waited.as_secs_f64() * 1e3;
            v.max_wait_ms = v.max_wait_ms.max(waited_ms);
            v.wait_ms_sum += waited_ms;
            v.elapsed_s = run_started.elapsed().as_secs_f64();
            // A small slack covers scheduling; anything beyond it is a bug worth seeing.
            if waited > action_deadline + Duration::from_millis(50) {
                v.rounds_over_deadline += 1;
            }
        }
        round += 1;
        status_pub
            .put(protocol::encode(&shared.status()))
            .await
            .map_err(zerr)?;
        if last_log.elapsed() >= Duration::from_secs(1) {
            last_log = Instant::now();
            let v = shared.view.lock().expect("view lock");
            let alive = shared.alive.lock().expect("alive lock").len();
            info!(
                "round {round}: {:.0} rounds/s, averaged reward {:.4} (last 100 rounds), missing actions {}, agents alive {alive}/{n}",
                v.rounds_per_second, v.mean_reward_window, v.missing_actions
            );
        }
        if round % spec.checkpoint_every.max(1) == 0 {
            checkpoint::save(
                &ckpt_path,
                CHECKPOINT_FORMAT,
                round,
                &PlantCheckpoint {
                    round,
                    plant: plant.clone(),
                    reward_sum,
                    reward_rounds,
                },
            )?;
        }
        if opts.rounds.is_some_and(|limit| rounds_run >= limit) {
            shared.view.lock().expect("view lock").finished = true;
            info!(round, rounds_run, "plant finished its rounds");
            return finish(
                &shared,
                owned.then_some(&session),
                http,
                &ckpt_path,
                round,
                &plant,
                (reward_sum, reward_rounds),
            )
            .await;
        }
        if !period.is_zero() {
            let next = round_started + period;
            tokio::select! {
                () = &mut shutdown => return finish(&shared, owned.then_some(&session), http, &ckpt_path, round, &plant, (reward_sum, reward_rounds)).await,
                () = tokio::time::sleep_until(next.into()) => {}
            }
        }
    }
}

/// Keeps `set(shared)` equal to the agents whose liveliness tokens under `key` are seen.
async fn track(
    session: &zenoh::Session,
    shared: &Arc<Shared>,
    keys: &Keys,
    key: String,
    kind: &'static str,
    set: fn(&Shared) -> &Mutex<BTreeSet<usize>>,
) -> Result<zenoh::pubsub::Subscriber<()>, PlantError> {
    let sh = shared.clone();
    let k = keys.clone();
    session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .callback(move |sample| {
            if let Some(j) = k.parse_agent(kind, sample.key_expr().as_str()) {
                let mut s = set(&sh).lock().expect("liveliness lock");
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => s.insert(j),
                    zenoh::sample::SampleKind::Delete => s.remove(&j),
                };
                drop(s);
                sh.ready_notify.notify_one();
                sh.actions_notify.notify_one();
            }
        })
        .await
        .map_err(zerr)
}

async fn finish(
    shared: &Shared,
    session: Option<&zenoh::Session>,
    http: Option<tokio::task::JoinHandle<()>>,
    ckpt_path: &std::path::Path,
    round: u64,
    plant: &Plant,
    (reward_sum, reward_rounds): (f64, u64),
) -> Result<PlantView, PlantError> {
    checkpoint::save(
        ckpt_path,
        CHECKPOINT_FORMAT,
        round,
        &PlantCheckpoint {
            round,
            plant: plant.clone(),
            reward_sum,
            reward_rounds,
        },
    )?;
    if let Some(h) = http {
        h.abort();
    }
    let view = shared.view();
    // A shared session belongs to the embedded run, which closes it.
    if let Some(session) = session {
        session.close().await.map_err(zerr)?;
    }
    Ok(view)
}
