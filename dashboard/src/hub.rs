//! The dashboard's live picture of a run, fed by the zenoh callbacks (telemetry, plant
//! status, liveliness, state polls and queries) and read by the HTTP handlers.
//!
//! **Invariant: the hub holds the picture only.** No session, no database, no token, no
//! query machinery: those are the runtime's ([`crate::app::Io`]). Tests feed it decoded
//! messages directly.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use marl_core::Model;
use marl_core::nalgebra::DVector;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use protocol::{AgentView, PlantStatusMsg, RejectCounters, RunSpec, TelemetryMsg};
use serde::Serialize;
use utoipa::ToSchema;

use crate::db::Sample;
use crate::edges::{EdgeWindow, EdgesView};

/// Agents whose Q estimates are tracked (the paper's Fig. 1b shows 5).
pub const TRACKED_AGENTS: usize = 5;
/// Telemetry messages kept per agent for the graph.
const RECENT: usize = 8;
/// A polled state older than this is not used for the network disagreement.
const FRESH_STATE: Duration = Duration::from_secs(3);

type RoundHistogram = Family<Vec<(String, String)>, Histogram, fn() -> Histogram>;

fn round_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.0002, 2.0, 14))
}

/// Everything the dashboard knows, behind one lock.
#[derive(Default)]
struct Live {
    plant: Option<(PlantStatusMsg, Instant)>,
    plant_alive: bool,
    alive: BTreeSet<usize>,
    telemetry: BTreeMap<usize, (TelemetryMsg, Instant)>,
    /// The last few telemetry messages per agent, so the graph is drawn from one round.
    recent: BTreeMap<usize, VecDeque<TelemetryMsg>>,
    /// Each agent's newest state (poll or query) and when it arrived.
    views: BTreeMap<usize, (Arc<AgentState>, Instant)>,
    /// `(rms, max, round)` of the last state poll.
    network_disagreement: Option<(f64, f64, u64)>,
    telemetry_received: u64,
    /// Round of the plant status last written to the history.
    last_sampled_round: Option<u64>,
    /// Poll counter at the last sample (a new poll adds a disagreement point).
    last_sampled_poll: u64,
    polls: u64,
    /// The per-edge gossip counters of the recent polls.
    edges: EdgeWindow,
}

/// An agent's state as it arrived, and as `GET /api/v1/agents/{id}` serves it: serialised
/// once on arrival and shared, so a request copies no vector and writes no JSON.
#[derive(Debug)]
pub struct AgentState {
    /// The decoded state.
    pub view: AgentView,
    /// `view` as JSON.
    pub json: Bytes,
}

impl AgentState {
    fn new(view: AgentView) -> Arc<Self> {
        let json = Bytes::from(protocol::encode(&view));
        Arc::new(Self { view, json })
    }
}

/// The live picture of one run.
pub struct Hub {
    /// The run's spec, from the plant.
    pub spec: RunSpec,
    /// The model of the spec: N, the critic dimension, the topology schedule.
    pub(crate) model: Arc<Model>,
    /// Everything the callbacks write, behind one lock held only to copy in or out.
    live: Mutex<Live>,
    /// Peer payloads the dashboard refused, by reason.
    pub(crate) rejects: RejectCounters,
    /// Per-agent round durations from telemetry (a histogram keeps its own atomics).
    pub(crate) round_seconds: RoundHistogram,
    /// For the uptime.
    started: Instant,
}

/// `GET /api/v1/run`.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct RunStatus {
    /// Run id.
    pub run: String,
    /// The run spec served by the plant (N, presets, topology, seed, timing).
    #[schema(value_type = Object)]
    pub spec: serde_json::Value,
    /// Agents in the run.
    pub n: usize,
    /// The next round the plant collects (rounds applied so far); none before round 0.
    pub round: Option<u64>,
    /// Rounds per second over the last 100 rounds.
    pub rounds_per_second: f64,
    /// State s.
    pub s: Option<f64>,
    /// Globally averaged reward `1/N sum_i r^i`: last round, last 100 rounds, whole run.
    pub reward: RewardSummary,
    /// Agents whose liveliness token the dashboard sees.
    pub agents_alive: usize,
    /// Agents the run expects.
    pub agents_expected: usize,
    /// Whether the plant's liveliness token is seen.
    pub plant_alive: bool,
    /// Whether the run is paused.
    pub paused: bool,
    /// The plant's clock when it ticks on a period (none: barrier rounds, or no status).
    pub clock: Option<PlantClock>,
    /// Network disagreement `sqrt(1/N sum_i ||w_i - mean w||^2)` at the last state poll.
    pub disagreement: Option<f64>,
    /// Seconds since the last plant status.
    pub plant_status_age_s: Option<f64>,
    /// Roles of the run this dashboard has no zenoh path to: `plant` when neither its
    /// liveliness nor a fresh status arrives; `agent-<i>` when the plant hears agent i but
    /// this dashboard does not (peers do not relay: it needs a session to each agent, or
    /// scouting).
    pub unreachable: Vec<String>,
    /// Gossip edges the agents heard and intended in their last closed rounds, as the
    /// plant's last status summed them (none before a status).
    pub edges_heard: Option<u64>,
    /// See `edges_heard`.
    pub edges_intended: Option<u64>,
    /// Seconds since this dashboard started.
    pub uptime_s: f64,
}

/// The plant's clock in clock mode (`period_ms > 0`): it ticks every period whatever
/// arrives.
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct PlantClock {
    /// The period, ms.
    pub period_ms: u64,
    /// Ticks per second over the last 100 ticks (the plant's rounds/s).
    pub ticks_per_second: f64,
    /// Median tick-to-tick interval over the last ticks, ms.
    pub tick_p50_ms: f64,
    /// 99th percentile tick-to-tick interval over the last ticks, ms.
    pub tick_p99_ms: f64,
}

/// The globally averaged reward.
#[derive(Clone, Debug, Default, Serialize, ToSchema)]
pub struct RewardSummary {
    /// Last round.
    pub last: Option<f64>,
    /// Mean over the last 100 rounds.
    pub window: Option<f64>,
    /// Mean over every round of the run.
    pub running: Option<f64>,
}

/// One row of `GET /api/v1/agents`.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct AgentRow {
    /// Agent id.
    pub id: usize,
    /// Whether its liveliness token is seen.
    pub alive: bool,
    /// Seconds since its last telemetry (none: never heard).
    pub last_seen_s: Option<f64>,
    /// Last round whose action it sent.
    pub round: Option<u64>,
    /// Learning steps done.
    pub steps: Option<u64>,
    /// Intended degree last round.
    pub degree: Option<usize>,
    /// `N_i(t)`: neighbours heard and mixed last round.
    pub neighbours: Vec<usize>,
    /// Intended neighbours not heard last round.
    pub missing: Vec<usize>,
    /// Average-reward estimate.
    pub mu: Option<f64>,
    /// Last TD error.
    pub td_error: Option<f64>,
    /// Distance of its critic to its neighbourhood mean before the last mix.
    pub disagreement: Option<f64>,
    /// `Q(s*, a*)` of its critic (Fig. 1b probe point).
    pub q_probe: Option<f64>,
    /// Gossip messages sent (last state poll).
    pub gossip_sent: Option<u64>,
    /// Gossip messages accepted (last state poll).
    pub gossip_received: Option<u64>,
    /// Messages rejected, by reason (last state poll).
    pub rejected: BTreeMap<String, u64>,
    /// Round of its last checkpoint (last state poll).
    pub checkpoint_round: Option<u64>,
    /// Seconds since the last state poll answered.
    pub state_age_s: Option<f64>,
    /// The plant hears this agent act, but this dashboard has no path to it (neither its
    /// liveliness nor its telemetry reach here).
    pub unreachable: bool,
    /// Intended neighbours this agent cannot hear although the plant hears them (its own
    /// report, from the last state poll).
    pub unreachable_neighbours: Vec<usize>,
}

/// An edge of `GET /api/v1/topology`.
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct Edge {
    /// Lower id.
    pub a: usize,
    /// Higher id.
    pub b: usize,
    /// `a` mixed `b`'s critic last round.
    pub a_heard_b: bool,
    /// `b` mixed `a`'s critic last round.
    pub b_heard_a: bool,
    /// `live` (both heard), `partial` (one way) or `cut` (intended, neither heard).
    pub state: String,
}

/// `GET /api/v1/topology`.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct TopologyView {
    /// Agent ids.
    pub nodes: Vec<usize>,
    /// Agents alive.
    pub alive: Vec<usize>,
    /// The round the agents mixed in, that `edges` shows: the newest round every live
    /// agent reported (each agent's telemetry of that round, or its latest before it).
    pub round: Option<u64>,
    /// The communication graph of that round as the agents used it (from their
    /// telemetry): every intended edge, with what was heard on it.
    pub edges: Vec<Edge>,
    /// The intended graph of that round (from the run's topology schedule).
    pub intended: Vec<[usize; 2]>,
}

impl Hub {
    /// The picture of the run `spec` (refused if its configuration is not a valid run).
    pub fn new(spec: RunSpec) -> Result<Arc<Self>, marl_core::ConfigError> {
        let model = Model::new(spec.config.clone())?;
        Ok(Arc::new(Self {
            spec,
            model,
            live: Mutex::new(Live::default()),
            rejects: RejectCounters::default(),
            round_seconds: Family::new_with_constructor(round_histogram as fn() -> Histogram),
            started: Instant::now(),
        }))
    }

    /// Peer payloads refused so far, by reason.
    pub fn rejects(&self) -> &RejectCounters {
        &self.rejects
    }

    /// Critic dimension K of the run.
    pub fn k(&self) -> usize {
        self.model.k
    }

    /// Agents in the run.
    pub fn n(&self) -> usize {
        self.model.cfg.n
    }

    /// Agents whose Q estimate is tracked.
    pub fn tracked(&self) -> Vec<usize> {
        (0..self.n().min(TRACKED_AGENTS)).collect()
    }

    fn live(&self) -> std::sync::MutexGuard<'_, Live> {
        self.live.lock().expect("hub lock")
    }

    /// A decoded telemetry message.
    pub fn on_telemetry(&self, msg: TelemetryMsg) {
        self.round_seconds
            .get_or_create(&vec![("agent".to_owned(), msg.agent.to_string())])
            .observe(msg.round_seconds);
        let mut l = self.live();
        l.telemetry_received += 1;
        // Zenoh keeps one publisher's order: the last message is the newest (after a
        // plant restart rounds may go back, and that is the truth too).
        let recent = l.recent.entry(msg.agent).or_default();
        if recent.len() == RECENT {
            recent.pop_front();
        }
        recent.push_back(msg.clone());
        l.telemetry.insert(msg.agent, (msg, Instant::now()));
    }

    /// A decoded plant status.
    pub fn on_plant_status(&self, msg: PlantStatusMsg) {
        self.live().plant = Some((msg, Instant::now()));
    }

    /// Liveliness of agent `i` changed (an id outside the run is ignored).
    pub fn on_agent_alive(&self, i: usize, alive: bool) {
        if i >= self.n() {
            return;
        }
        let mut l = self.live();
        if alive {
            l.alive.insert(i);
        } else {
            l.alive.remove(&i);
        }
    }

    /// Liveliness of the plant changed.
    pub fn on_plant_alive(&self, alive: bool) {
        self.live().plant_alive = alive;
    }

    /// The answers of one state poll (decoded: ids, dimensions and numbers checked);
    /// computes the network disagreement over the fresh states of live agents.
    pub fn on_poll(&self, views: Vec<AgentView>) {
        for v in &views {
            debug_assert!(v.id < self.n() && v.w.len() == self.model.k, "decoded");
        }
        let states: Vec<Arc<AgentState>> = views.into_iter().map(AgentState::new).collect();
        let now = Instant::now();
        let mut l = self.live();
        let poll = l.polls + 1;
        l.edges.record(poll, states.iter().map(|s| &s.view));
        for s in states {
            l.views.insert(s.view.id, (s, now));
        }
        let fresh: Vec<(DVector<f64>, u64)> = l
            .views
            .values()
            .filter(|(s, at)| now.duration_since(*at) < FRESH_STATE && l.alive.contains(&s.view.id))
            .map(|(s, _)| (DVector::from_column_slice(&s.view.w), s.view.round))
            .collect();
        if !fresh.is_empty() {
            let ws: Vec<&DVector<f64>> = fresh.iter().map(|(w, _)| w).collect();
            let (rms, max) = marl_core::consensus::disagreement(&ws);
            let round = fresh.iter().map(|(_, r)| *r).max().unwrap_or(0);
            l.network_disagreement = Some((rms, max, round));
        }
        l.polls += 1;
    }

    /// One agent's state answered a query (decoded); it is the newest state of that agent
    /// (a poll's network disagreement is not recomputed from one answer).
    pub fn on_state(&self, view: AgentView) -> Arc<AgentState> {
        debug_assert!(
            view.id < self.n() && view.w.len() == self.model.k,
            "decoded"
        );
        let state = AgentState::new(view);
        self.live()
            .views
            .insert(state.view.id, (state.clone(), Instant::now()));
        state
    }

    /// Agent `i`'s newest state and how long ago it arrived.
    pub fn state(&self, i: usize) -> Option<(Arc<AgentState>, Duration)> {
        self.live()
            .views
            .get(&i)
            .map(|(v, at)| (v.clone(), at.elapsed()))
    }

    /// Agents a fresh plant status says are alive but whose liveliness is not seen here.
    fn unreachable_agents(l: &Live) -> BTreeSet<usize> {
        l.plant
            .as_ref()
            .filter(|(_, at)| at.elapsed() < FRESH_STATE)
            .map(|(p, _)| {
                p.alive
                    .iter()
                    .copied()
                    .filter(|i| !l.alive.contains(i))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// `GET /run`.
    pub fn run_status(&self) -> RunStatus {
        let l = self.live();
        let plant = l.plant.as_ref();
        let plant_fresh = plant.is_some_and(|(_, at)| at.elapsed() < FRESH_STATE);
        let mut unreachable: Vec<String> = Vec::new();
        if !l.plant_alive && !plant_fresh {
            unreachable.push("plant".into());
        }
        unreachable.extend(
            Self::unreachable_agents(&l)
                .into_iter()
                .map(|i| format!("agent-{i}")),
        );
        RunStatus {
            run: self.spec.run.clone(),
            spec: serde_json::to_value(&self.spec).expect("spec serialises"),
            n: self.n(),
            round: plant.map(|(p, _)| p.round),
            rounds_per_second: plant.map_or(0.0, |(p, _)| p.rounds_per_second),
            s: plant.map(|(p, _)| p.s),
            reward: RewardSummary {
                last: plant.map(|(p, _)| p.reward),
                window: plant.map(|(p, _)| p.reward_window),
                running: plant.map(|(p, _)| p.reward_running),
            },
            agents_alive: l.alive.len(),
            agents_expected: self.n(),
            plant_alive: l.plant_alive,
            paused: plant.is_some_and(|(p, _)| p.paused),
            clock: plant
                .filter(|(p, _)| p.period_ms > 0)
                .map(|(p, _)| PlantClock {
                    period_ms: p.period_ms,
                    ticks_per_second: p.rounds_per_second,
                    tick_p50_ms: p.tick_p50_ms,
                    tick_p99_ms: p.tick_p99_ms,
                }),
            disagreement: l.network_disagreement.map(|d| d.0),
            plant_status_age_s: plant.map(|(_, at)| at.elapsed().as_secs_f64()),
            uptime_s: self.started.elapsed().as_secs_f64(),
            unreachable,
            edges_heard: plant.map(|(p, _)| p.edges_heard),
            edges_intended: plant.map(|(p, _)| p.edges_intended),
        }
    }

    /// `GET /agents`.
    pub fn agents(&self) -> Vec<AgentRow> {
        let l = self.live();
        let unreachable = Self::unreachable_agents(&l);
        (0..self.n())
            .map(|i| {
                let t = l.telemetry.get(&i);
                let v = l.views.get(&i);
                AgentRow {
                    id: i,
                    alive: l.alive.contains(&i),
                    last_seen_s: t.map(|(_, at)| at.elapsed().as_secs_f64()),
                    round: t.map(|(m, _)| m.round),
                    steps: t.map(|(m, _)| m.steps),
                    degree: t.map(|(m, _)| m.degree),
                    neighbours: t.map(|(m, _)| m.neighbours.clone()).unwrap_or_default(),
                    missing: t.map(|(m, _)| m.missing.clone()).unwrap_or_default(),
                    mu: t.map(|(m, _)| m.mu),
                    td_error: t.map(|(m, _)| m.td_error),
                    disagreement: t.map(|(m, _)| m.disagreement),
                    q_probe: t.map(|(m, _)| m.q_probe),
                    gossip_sent: v.map(|(s, _)| s.view.counters.gossip_sent),
                    gossip_received: v.map(|(s, _)| s.view.counters.gossip_received),
                    rejected: v
                        .map(|(s, _)| s.view.counters.rejected.clone())
                        .unwrap_or_default(),
                    checkpoint_round: v.and_then(|(s, _)| s.view.checkpoint_round),
                    state_age_s: v.map(|(_, at)| at.elapsed().as_secs_f64()),
                    unreachable: unreachable.contains(&i),
                    unreachable_neighbours: v
                        .filter(|(_, at)| at.elapsed() < FRESH_STATE)
                        .map(|(s, _)| s.view.unreachable.clone())
                        .unwrap_or_default(),
                }
            })
            .collect()
    }

    /// `GET /topology`.
    pub fn topology(&self) -> TopologyView {
        let l = self.live();
        // Telemetry round t reports the mix of round t - 1. Pick the newest round every
        // live agent reached, and each agent's message of that round (or its latest
        // before it), so a changing graph is not drawn from two different rounds.
        let reporting: Vec<&VecDeque<TelemetryMsg>> = l
            .recent
            .iter()
            .filter(|(i, _)| l.alive.contains(i))
            .map(|(_, r)| r)
            .collect();
        let common = reporting
            .iter()
            .filter_map(|r| r.back().map(|m| m.round))
            .min();
        let picked: Vec<&TelemetryMsg> = l
            .recent
            .values()
            .filter_map(|r| {
                r.iter()
                    .rev()
                    .find(|m| common.is_none_or(|c| m.round <= c))
                    .or_else(|| r.back())
            })
            .collect();
        let edges = heard_edges(&picked);
        let mixed_round = common.map(|c| c.saturating_sub(1));
        let intended = mixed_round
            .map(|r| {
                self.model
                    .topology
                    .graph(r)
                    .edges()
                    .into_iter()
                    .map(|(a, b)| [a, b])
                    .collect()
            })
            .unwrap_or_default();
        TopologyView {
            nodes: (0..self.n()).collect(),
            alive: l.alive.iter().copied().collect(),
            round: mixed_round,
            edges,
            intended,
        }
    }

    /// `GET /edges`: every directed edge the recent polls saw, with its gossip counts
    /// over the window and in total, and whether it is chronically lossy.
    pub fn edges(&self) -> EdgesView {
        let l = self.live();
        l.edges
            .view(l.polls, |i| l.views.get(&i).map(|(s, _)| &s.view))
    }

    /// The history samples due now: one per series when the plant advanced since the
    /// last call (nothing while paused or before round 0).
    pub fn take_samples(&self) -> Vec<Sample> {
        let mut l = self.live();
        let Some((p, _)) = l.plant.clone() else {
            return Vec::new();
        };
        if l.last_sampled_round.is_some_and(|r| r >= p.round) {
            return Vec::new();
        }
        l.last_sampled_round = Some(p.round);
        let at = |series: &str, value: f64| Sample {
            series: series.to_owned(),
            round: p.round,
            value,
        };
        let mut out = vec![
            at("reward_window", p.reward_window),
            at("reward_running", p.reward_running),
            at("rounds_per_second", p.rounds_per_second),
        ];
        for i in self.tracked() {
            if let Some((m, _)) = l.telemetry.get(&i) {
                out.push(at(&format!("q/{i}"), m.q_probe));
            }
        }
        let local: Vec<f64> = l.telemetry.values().map(|(m, _)| m.disagreement).collect();
        if !local.is_empty() {
            out.push(at(
                "disagreement_local",
                local.iter().sum::<f64>() / local.len() as f64,
            ));
        }
        if l.polls > l.last_sampled_poll
            && let Some((rms, _, _)) = l.network_disagreement
        {
            out.push(at("disagreement", rms));
        }
        l.last_sampled_poll = l.polls;
        out
    }

    /// Snapshot for the metrics: telemetry, polled views, alive set.
    pub(crate) fn metrics_snapshot(&self) -> MetricsSnapshot {
        let l = self.live();
        MetricsSnapshot {
            telemetry: l.telemetry.values().map(|(m, _)| m.clone()).collect(),
            views: l.views.values().map(|(v, _)| v.clone()).collect(),
            alive: l.alive.clone(),
            telemetry_received: l.telemetry_received,
            network_disagreement: l.network_disagreement,
            plant: l.plant.as_ref().map(|(p, _)| p.clone()),
        }
    }
}

/// The edges the agents of `picked` report (each edge once, lower id first), with what
/// was heard on each.
fn heard_edges(picked: &[&TelemetryMsg]) -> Vec<Edge> {
    let mut edges: BTreeMap<(usize, usize), (bool, bool)> = BTreeMap::new();
    for m in picked {
        let i = &m.agent;
        for &j in m.neighbours.iter().chain(&m.missing) {
            if j == *i {
                continue;
            }
            let heard = m.neighbours.contains(&j);
            let key = ((*i).min(j), (*i).max(j));
            let e = edges.entry(key).or_default();
            if *i < j {
                e.0 |= heard;
            } else {
                e.1 |= heard;
            }
        }
    }
    edges
        .into_iter()
        .map(|((a, b), (ab, ba))| Edge {
            a,
            b,
            a_heard_b: ab,
            b_heard_a: ba,
            state: match (ab, ba) {
                (true, true) => "live",
                (false, false) => "cut",
                _ => "partial",
            }
            .to_owned(),
        })
        .collect()
}

/// What `/metrics` renders, copied out of the lock.
pub(crate) struct MetricsSnapshot {
    pub telemetry: Vec<TelemetryMsg>,
    pub views: Vec<Arc<AgentState>>,
    pub alive: BTreeSet<usize>,
    pub telemetry_received: u64,
    pub network_disagreement: Option<(f64, f64, u64)>,
    pub plant: Option<PlantStatusMsg>,
}

/// The history series the dashboard records, with their units.
pub fn series_catalogue(tracked: &[usize]) -> Vec<(String, &'static str)> {
    let mut out = vec![
        (
            "reward_window".to_owned(),
            "globally averaged reward, mean of the last 100 rounds",
        ),
        (
            "reward_running".to_owned(),
            "globally averaged reward, mean since round 0",
        ),
        (
            "disagreement".to_owned(),
            "network disagreement sqrt(1/N sum ||w_i - mean w||^2)",
        ),
        (
            "disagreement_local".to_owned(),
            "mean over agents of ||w_i - neighbourhood mean||",
        ),
        ("rounds_per_second".to_owned(), "rounds per second"),
    ];
    for i in tracked {
        out.push((format!("q/{i}"), "Q(s*, a*) of the agent's critic"));
    }
    out
}
