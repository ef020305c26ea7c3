//! The agent's round logic as a sans-IO state machine: [`AgentCore`].
//!
//! Events in ([`Event`]: the plant's messages, this agent's reward, a neighbour's gossip,
//! a liveliness change), commands out ([`Command`]: publish, checkpoint, declare
//! readiness, refresh the view, stop, log), time a value passed in. No clock, socket,
//! lock or `await`: the runtime (`lib.rs`) turns zenoh callbacks into events and carries
//! out the commands, and tests drive the core on simulated time.
//!
//! Per round k (ARCHITECTURE.md, "The networked round protocol"): pair the plant's
//! `Step k` with the private reward of round k (they arrive in either order); `observe`;
//! send `wt` to each intended neighbour; `act` and publish the action for round k+1; wait
//! until every expected neighbour (intended ∩ alive) delivered round k or its wait passed;
//! `mix` with what arrived; publish telemetry; checkpoint every `checkpoint_every` rounds
//! since the last checkpoint. Plant events that come during the wait are handled after it,
//! so round k+1 learns from the mixed critic. The simulator calls observe → mix → act;
//! here act comes before mix, which changes no value: `act` reads the policy, the state
//! and the exploration stream, none of which `mix` touches, so a fault-free run still
//! equals the simulator bit for bit, and the gossip wait overlaps the plant's round
//! instead of adding to it.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

use marl_core::critic::{CriticPoint, RoundPoints};
use marl_core::nalgebra::DVector;
use marl_core::topology::Graph;
use marl_core::{Agent, AgentError, AgentSnapshot, Observation, Received};
use protocol::{
    ActionMsg, AgentView, Deadlines, GossipMsg, PROTOCOL_VERSION, PlantMsg, Reject, RewardMsg,
    RunSpec, TelemetryMsg,
};
use runtime::deadline::{FLOOR_CLEAN, PeerRecord};
use runtime::{Core, Input};
use tracing::Level;

/// Steps and rewards kept while waiting for their partner message.
pub const PENDING_ROUNDS: usize = 8;
/// Plant and reward events held while a gossip wait is in progress (they are handled in
/// arrival order once it ends); beyond this the oldest is dropped and counted.
pub const DEFERRED_EVENTS: usize = 64;
/// Rounds ahead of the current one whose gossip is kept (a neighbour may run ahead).
pub const GOSSIP_AHEAD: u64 = 2;
/// Rounds behind the current one whose gossip is counted as `late` on its edge (a slow
/// or lossy link). Older gossip is no late delivery but a replay or a neighbour that
/// restarted from an older checkpoint: rejected as `stale` and kept off the edge counters,
/// so an old message replayed cannot paint a healthy edge as lossy.
pub const GOSSIP_LATE_BEHIND: u64 = 64;
/// Rounds in a row an intended neighbour acting at the plant must go unheard (besides
/// [`AgentCore::unreachable_after`] of time) before it is reported unreachable: a pause or
/// one slow round is not a broken path.
pub const UNREACHABLE_MIN_ROUNDS: u32 = 3;
/// How long an unheard neighbour waits to be reported by default: zenoh's link lease as
/// the daemons set it (1 s), the time in which a cut link is noticed.
pub const UNREACHABLE_AFTER: Duration = Duration::from_secs(1);

/// Everything that can happen to an agent.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// The plant's `Prompt` or `Step` (decoded and validated).
    Plant(PlantMsg),
    /// This agent's private reward of a round.
    Reward(RewardMsg),
    /// A neighbour's critic for a round (decoded and validated, except for its round:
    /// the core judges that against its own).
    Gossip(GossipMsg),
    /// Agent `agent`'s liveliness token appeared (`up`) or went away.
    Alive {
        /// The agent.
        agent: usize,
        /// Whether it is alive now.
        up: bool,
    },
}

/// What the core asks its runtime to do, in order.
#[derive(Debug, PartialEq)]
pub enum Command {
    /// Publish this agent's action.
    Action(ActionMsg),
    /// Publish this round's gossip payload (one encoding per round) to neighbour `to`.
    Gossip {
        /// The neighbour.
        to: usize,
        /// The encoded [`GossipMsg`].
        payload: Vec<u8>,
    },
    /// Publish telemetry; its `round_seconds` is also this round's observation of the
    /// round-duration histogram.
    Telemetry(TelemetryMsg),
    /// Save a checkpoint of the agent at `round` (the next round it acts in).
    Checkpoint {
        /// The round.
        round: u64,
        /// The agent's state (boxed: it holds the exploration stream's state).
        snapshot: Box<AgentSnapshot>,
    },
    /// Declare this agent ready (the plant starts round 0 once every agent is).
    DeclareReady,
    /// Replace the published view (what `/state`, `/metrics` and the `state` queryable
    /// show) with this one.
    View(Box<AgentView>),
    /// Stop: the agent cannot go on (a diverged critic).
    Fail(AgentError),
    /// Log a line at a level.
    Log(Level, String),
}

/// What the agent resumed from, when it loaded a checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Restored {
    /// The checkpoint's round.
    pub round: u64,
    /// The newest checkpoint was torn and the previous one was loaded.
    pub from_previous: bool,
}

/// The gossip phase of one round, as explicit state: which round, whom the agent waits
/// for, until when.
#[derive(Clone, Debug, PartialEq)]
struct GossipWait {
    /// The round whose critics are awaited.
    round: u64,
    /// The intended neighbours of the round (ascending), each with the time the wait for
    /// it ends (armed from its record when the wait began).
    intended: Vec<(usize, Duration)>,
    /// When the round's observation was handled (the round's timing and every neighbour's
    /// arrival delay start here).
    started: Duration,
}

/// One agent's round logic (see the module doc).
#[derive(Debug)]
pub struct AgentCore {
    /// The algorithm's state machine.
    agent: Agent,
    /// This agent's id.
    me: usize,
    /// Agents in the run.
    n: usize,
    /// The fixed point whose `Q` the view reports.
    probe: CriticPoint,
    /// The rounds' critic points, recomputed in place.
    points: RoundPoints,
    /// The intended graph of the round, rebuilt in place.
    graph: Graph,
    /// The longest a round waits for gossip (the configured deadline; in clock mode at
    /// most half the plant's period, so the action makes the next tick).
    gossip_deadline: Duration,
    /// Whether waits adapt to each neighbour's record.
    deadlines: Deadlines,
    /// Each agent's record as this agent's neighbour (indexed by id).
    records: Vec<PeerRecord>,
    /// The last round whose gossip phase closed, and when its wait began: a neighbour's
    /// message for it that comes now is late, and goes to the neighbour's record.
    closed: Option<(u64, Duration)>,
    /// How long readiness waits for the other agents.
    start_timeout: Duration,
    /// Checkpoint every this many rounds (≥ 1).
    checkpoint_every: u64,
    /// When the core was built (the start timeout counts from here).
    created: Duration,
    /// Whether readiness was declared.
    ready: bool,
    /// Agents whose liveliness token is seen (this one included).
    alive: BTreeSet<usize>,
    /// Observations awaiting their reward, by round (at most [`PENDING_ROUNDS`]), with
    /// whether this agent's own action was missing from the round.
    steps: BTreeMap<u64, (Observation, bool)>,
    /// Rewards awaiting their observation, by round (at most [`PENDING_ROUNDS`]).
    rewards: BTreeMap<u64, f64>,
    /// Accepted gossip by (neighbour, round), with when it arrived: the round whose wait
    /// is open and the ones ahead of it (a neighbour can be a round ahead: with the action
    /// sent before the wait, its next round's gossip can come before this round's wait
    /// ends, and must not replace the message this round mixes). Rounds up to a closed
    /// round are dropped when it closes; at most `n × (GOSSIP_AHEAD + 2)` entries.
    inbox: BTreeMap<(usize, u64), (GossipMsg, Duration)>,
    /// The gossip phase in progress, if any.
    wait: Option<GossipWait>,
    /// Plant and reward events that arrived during the gossip phase (at most
    /// [`DEFERRED_EVENTS`]).
    deferred: VecDeque<Event>,
    /// The round of the last action sent: gossip is accepted for
    /// `[open round, round_now + GOSSIP_AHEAD]` (the open round: the one whose wait is open).
    round_now: u64,
    /// Round of the last checkpoint (written or restored).
    last_ckpt_round: Option<u64>,
    /// Set once a [`Command::Fail`] was emitted: the core ignores everything after.
    failed: bool,
    /// How long an intended neighbour acting at the plant may go unheard before it is
    /// reported unreachable.
    unreachable_after: Duration,
    /// Per agent: since when (and for how many of its intended rounds in a row) none of
    /// its gossip arrived while the plant saw it act. `None`: heard, or not acting.
    silent: Vec<Option<(Duration, u32)>>,
    /// The agents whose action the newest applied step says was missing at the plant.
    plant_missing: Vec<usize>,
    /// The view (the runtime adds its own decode rejections and queue drops).
    view: AgentView,
    /// Whether the view changed since it was last emitted (a call that emits any command
    /// emits the view as well; this covers the changes that emit none: gossip counted,
    /// liveliness, a deferred event dropped).
    dirty: bool,
}

impl AgentCore {
    /// The core of `agent` in the run `spec`, built at time `now`; `restored` when the
    /// agent was loaded from a checkpoint.
    pub fn new(agent: Agent, spec: &RunSpec, restored: Option<Restored>, now: Duration) -> Self {
        let me = agent.id();
        let n = agent.model().cfg.n;
        let probe = agent.model().probe_point();
        let view = AgentView {
            id: me,
            run: spec.run.clone(),
            restored: restored.map(|r| (r.round, agent.steps())),
            restored_from_previous: restored.is_some_and(|r| r.from_previous),
            checkpoint_round: restored.map(|r| r.round),
            ..AgentView::default()
        };
        let mut gossip_deadline = Duration::from_millis(spec.timing.gossip_deadline_ms);
        if spec.timing.period_ms > 0 {
            gossip_deadline = gossip_deadline.min(Duration::from_millis(spec.timing.period_ms) / 2);
        }
        let points = RoundPoints::new(agent.model().cfg.critic, n);
        let mut core = Self {
            agent,
            me,
            n,
            probe,
            points,
            graph: Graph::default(),
            gossip_deadline,
            deadlines: spec.timing.deadlines,
            records: vec![PeerRecord::default(); n],
            closed: None,
            start_timeout: Duration::from_millis(spec.timing.start_timeout_ms),
            checkpoint_every: spec.checkpoint_every.max(1),
            created: now,
            ready: false,
            alive: BTreeSet::new(),
            steps: BTreeMap::new(),
            rewards: BTreeMap::new(),
            inbox: BTreeMap::new(),
            wait: None,
            deferred: VecDeque::new(),
            round_now: 0,
            last_ckpt_round: restored.map(|r| r.round),
            failed: false,
            unreachable_after: UNREACHABLE_AFTER,
            silent: vec![None; n],
            plant_missing: Vec::new(),
            view,
            dirty: true,
        };
        core.refresh_learning_view();
        core
    }

    /// Reports an intended neighbour unreachable once it acted at the plant but none of
    /// its gossip arrived for `after` and [`UNREACHABLE_MIN_ROUNDS`] of its rounds in a
    /// row (the daemon passes its link lease; the default is [`UNREACHABLE_AFTER`]).
    pub fn with_unreachable_after(mut self, after: Duration) -> Self {
        self.unreachable_after = after;
        self
    }

    /// The agent.
    pub fn agent(&self) -> &Agent {
        &self.agent
    }

    /// The core's view (without the runtime's decode rejections and queue drops).
    pub fn view(&self) -> &AgentView {
        &self.view
    }

    /// Whether readiness was declared.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// Whether a gossip phase is in progress.
    pub fn is_waiting(&self) -> bool {
        self.wait.is_some()
    }

    /// At a clean stop: the final checkpoint (unless the newest one already holds this
    /// state) and the final view.
    pub fn stop(&mut self, out: &mut Vec<Command>) {
        // A restored agent that never acted would write its restored state under round 0.
        let acted = self.view.counters.rounds > 0;
        if acted || self.last_ckpt_round.is_none() {
            self.checkpoint(self.round_now, out);
        }
        self.emit_view(out);
    }

    fn on_event(&mut self, now: Duration, ev: Event, out: &mut Vec<Command>) -> Outcome {
        match ev {
            Event::Gossip(msg) => self.on_gossip(now, msg, out),
            Event::Alive { agent, up } => self.on_alive(now, agent, up, out),
            ev if self.wait.is_some() => {
                // The round loop is busy with this round's gossip: later rounds wait
                // their turn, in arrival order. (This agent's action for the next round
                // is already out, so the plant is not held up by the wait.)
                self.cut_short_by(&ev, now);
                if self.deferred.len() == DEFERRED_EVENTS {
                    self.deferred.pop_front();
                    self.view.counters.events_dropped += 1;
                    self.dirty = true;
                }
                self.deferred.push_back(ev);
                self.progress(now, out)
            }
            ev => {
                self.apply(ev, out)?;
                self.progress(now, out)
            }
        }
    }

    /// The plant's next Step arriving during the wait (adaptive waits only; fixed ones
    /// always run to their cap) ends the wait for every neighbour that has missed before
    /// (its message is more likely lost than slow) and leaves a clean one at most half the
    /// clean floor more. Waiting on would delay this round's mix, and with it the learning
    /// of the next round, this agent's next gossip and the action the plant waits for;
    /// bounding that stall to half the clean floor keeps it short of what a third agent
    /// waits for this one (the clean floor, from a start no earlier than this Step's), so a
    /// neighbour's first miss does not turn into a miss between two healthy agents. In a
    /// fault-free run a Step overtakes a neighbour's gossip only by a hop's jitter, far
    /// under the 25 ms a clean neighbour still gets.
    fn cut_short_by(&mut self, ev: &Event, now: Duration) {
        if self.deadlines == Deadlines::Fixed {
            return;
        }
        let Some(wait) = &mut self.wait else {
            return;
        };
        if let Event::Plant(PlantMsg::Step { round, .. }) = ev
            && *round > wait.round
        {
            for (j, until) in &mut wait.intended {
                let cut = if self.records[*j].clean() {
                    now + FLOOR_CLEAN / 2
                } else {
                    now
                };
                *until = (*until).min(cut);
            }
        }
    }

    /// A plant or reward event, outside a gossip phase.
    fn apply(&mut self, ev: Event, out: &mut Vec<Command>) -> Outcome {
        // A step or reward of a round before the one this agent acted in last is for a
        // round gone by (it came late, or twice): dropped and counted.
        let round = match &ev {
            Event::Plant(PlantMsg::Step { round, .. }) | Event::Reward(RewardMsg { round, .. }) => {
                Some(*round)
            }
            _ => None,
        };
        if round.is_some_and(|r| r < self.round_now) {
            *self
                .view
                .counters
                .rejected
                .entry(Reject::Stale.as_str().to_owned())
                .or_default() += 1;
            self.dirty = true;
            return Ok(());
        }
        match ev {
            Event::Plant(PlantMsg::Prompt { round, s, .. }) => {
                // Bootstrapping or a restarted plant: a new chain starts at s.
                self.steps.clear();
                self.rewards.clear();
                let resumed = self.agent.steps() > 0;
                self.agent.start(s);
                self.view.counters.resyncs += u64::from(resumed);
                // Worth a line when it restarts learning (a plant restart), not at the start.
                let level = if resumed { Level::INFO } else { Level::DEBUG };
                out.push(Command::Log(
                    level,
                    format!("prompted for round {round}: a new chain starts"),
                ));
                self.act(round, out)
            }
            Event::Plant(PlantMsg::Step {
                round,
                s,
                actions,
                means,
                s_next,
                missing,
                ..
            }) => {
                let obs = Observation {
                    round,
                    s,
                    actions,
                    means,
                    s_next,
                };
                self.steps.insert(round, (obs, missing.contains(&self.me)));
                // An agent the plant did not hear from is down (or cut off from the plant
                // too), not unreachable from here: its silence starts again when it acts.
                for &j in &missing {
                    if let Some(s) = self.silent.get_mut(j) {
                        *s = None;
                    }
                }
                self.plant_missing = missing;
                Ok(())
            }
            Event::Reward(r) => {
                self.rewards.insert(r.round, r.reward);
                Ok(())
            }
            Event::Gossip(_) | Event::Alive { .. } => unreachable!("handled by on_event"),
        }
    }

    /// Runs what can run now: a gossip phase that is complete ends, rounds whose step
    /// and reward are both here are processed oldest first, then deferred events are
    /// handled in order, until a gossip phase waits or nothing is left.
    fn progress(&mut self, now: Duration, out: &mut Vec<Command>) -> Outcome {
        loop {
            if let Some(wait) = &self.wait {
                if self.wait_end(wait).is_some_and(|end| now < end) {
                    return Ok(());
                }
                self.end_wait(now, out)?;
                continue;
            }
            if let Some(round) = self
                .steps
                .keys()
                .copied()
                .find(|r| self.rewards.contains_key(r))
            {
                let (obs, own_missing) = self.steps.remove(&round).expect("present");
                let reward = self.rewards.remove(&round).expect("present");
                self.steps.retain(|r, _| *r > round);
                self.rewards.retain(|r, _| *r > round);
                if own_missing {
                    self.skip_round(now, &obs, out)?;
                } else {
                    self.on_round(now, obs, reward, out)?;
                }
                continue;
            }
            while self.steps.len() > PENDING_ROUNDS {
                self.steps.pop_first();
            }
            while self.rewards.len() > PENDING_ROUNDS {
                self.rewards.pop_first();
            }
            let Some(ev) = self.deferred.pop_front() else {
                return Ok(());
            };
            self.apply(ev, out)?;
        }
    }

    /// This agent's action is missing from round `obs.round` (lost, or late at the plant):
    /// the round's transition is not one its policy drew, so it is not learned from; a new
    /// chain starts at the step's next state and the agent acts for the next round.
    fn skip_round(&mut self, now: Duration, obs: &Observation, out: &mut Vec<Command>) -> Outcome {
        self.agent.start(obs.s_next);
        self.view.counters.skipped_rounds += 1;
        self.view.counters.resyncs += 1;
        out.push(Command::Log(
            Level::DEBUG,
            format!(
                "round {}: own action missing at the plant, not learned from",
                obs.round
            ),
        ));
        self.act(obs.round + 1, out)?;
        self.finish_round(now, obs.round, now, out)
    }

    /// Round `obs.round` has its step and reward: learn, then gossip (or finish at once
    /// when the round completed no transition).
    fn on_round(
        &mut self,
        now: Duration,
        obs: Observation,
        reward: f64,
        out: &mut Vec<Command>,
    ) -> Outcome {
        let model = self.agent.model().clone();
        let point = self
            .points
            .at(&model, obs.round, obs.s, &obs.actions, &obs.means);
        model.topology.graph_into(obs.round, &mut self.graph);
        let graph = &self.graph;
        let gossip = match self.agent.observe(&obs, reward, point.clone(), graph) {
            Ok(g) => g,
            Err(AgentError::OutOfSequence(_)) => {
                // Missed rounds (or a restart): a new chain begins with this observation.
                self.agent.resync();
                self.view.counters.resyncs += 1;
                out.push(Command::Log(
                    Level::DEBUG,
                    format!(
                        "round {}: resync (the step does not continue the chain)",
                        obs.round
                    ),
                ));
                self.agent.observe(&obs, reward, point, graph)?
            }
            Err(e) => return Err(e),
        };
        let round = obs.round;
        let Some(g) = gossip else {
            self.act(round + 1, out)?;
            return self.finish_round(now, round, now, out);
        };
        let payload = protocol::encode_round(&GossipMsg {
            v: PROTOCOL_VERSION,
            round,
            from: self.me,
            degree: g.degree,
            w: g.wt.iter().copied().collect(),
        });
        let intended: Vec<(usize, Duration)> = self
            .agent
            .pending_neighbours()
            .iter()
            .map(|&j| {
                let wait = self.records[j].wait(self.deadlines, self.gossip_deadline, FLOOR_CLEAN);
                (j, now + wait)
            })
            .collect();
        for &(to, _) in &intended {
            out.push(Command::Gossip {
                to,
                payload: payload.clone(),
            });
        }
        self.view.counters.gossip_sent += intended.len() as u64;
        self.view.counters.gossip_bytes_sent += (payload.len() * intended.len()) as u64;
        self.wait = Some(GossipWait {
            round,
            intended,
            started: now,
        });
        // The action for the next round depends on this round's actor step and the state
        // it led to, not on the consensus step: it leaves now, and the gossip wait overlaps
        // the plant's round instead of adding to it.
        self.act(round + 1, out)
    }

    /// When the gossip phase ends: the latest deadline among the expected neighbours
    /// (intended ∩ alive) that have not delivered the round (or a later one); `None` once
    /// every one of them has.
    fn wait_end(&self, wait: &GossipWait) -> Option<Duration> {
        wait.intended
            .iter()
            .filter(|(j, _)| {
                self.alive.contains(j)
                    && self
                        .inbox
                        .range((*j, wait.round)..=(*j, u64::MAX))
                        .next()
                        .is_none()
            })
            .map(|&(_, until)| until)
            .max()
    }

    /// Ends the gossip phase: mix with what arrived for the round, then finish it.
    fn end_wait(&mut self, now: Duration, out: &mut Vec<Command>) -> Outcome {
        let wait = self.wait.take().expect("a gossip phase is in progress");
        self.closed = Some((wait.round, wait.started));
        let heard: Vec<&GossipMsg> = wait
            .intended
            .iter()
            .filter_map(|(j, _)| self.inbox.get(&(*j, wait.round)))
            .map(|(m, _)| m)
            .collect();
        let vectors: Vec<DVector<f64>> = heard
            .iter()
            .map(|m| DVector::from_column_slice(&m.w))
            .collect();
        let received: Vec<Received<'_>> = heard
            .iter()
            .zip(&vectors)
            .map(|(m, w)| Received {
                id: m.from,
                round: m.round,
                degree: m.degree,
                wt: w,
            })
            .collect();
        let report = self
            .agent
            .mix(&received)
            .expect("a pending update exists after learning")
            .clone();
        let timed_out = self.record_edges(&wait);
        self.report_unreachable(now, out);
        self.inbox.retain(|(_, r), _| *r > wait.round);
        let v = &mut self.view;
        v.degree = wait.intended.len();
        v.neighbours = report
            .weights
            .iter()
            .map(|(j, _)| *j)
            .filter(|j| *j != self.me)
            .collect();
        for &j in &v.neighbours {
            *v.mixed_from.entry(j).or_default() += 1;
        }
        v.counters.clipped += report.clipped as u64;
        v.weights = report.weights;
        v.missing = report.missing;
        v.disagreement = report.disagreement;
        v.counters.gossip_timeouts += u64::from(timed_out);
        v.counters.gossip_ms_sum += millis(now.saturating_sub(wait.started));
        // The view's critic (and its probe) as mixed; `act` refreshed it before the mix.
        self.refresh_learning_view();
        self.finish_round(now, wait.round, wait.started, out)
    }

    /// Counts how each intended neighbour's gossip fared in the closed round `wait` and
    /// feeds its record; whether any expected one was missing.
    fn record_edges(&mut self, wait: &GossipWait) -> bool {
        let mut timed_out = false;
        for &(j, _) in &wait.intended {
            let arrived = self
                .inbox
                .get(&(j, wait.round))
                .map(|(_, at)| at.saturating_sub(wait.started));
            let edge = self.view.edges.entry(j).or_default();
            match arrived {
                Some(delay) => {
                    edge.delivered += 1;
                    self.records[j].arrived(delay);
                    self.silent[j] = None;
                }
                None => {
                    edge.missing += 1;
                    if !self.plant_missing.contains(&j) {
                        let (since, rounds) = self.silent[j].unwrap_or((wait.started, 0));
                        self.silent[j] = Some((since, rounds + 1));
                    }
                    // A neighbour known gone is not a lossy link; its record is kept.
                    if self.alive.contains(&j) {
                        timed_out = true;
                        self.records[j].missed();
                    }
                }
            }
            let rec = &self.records[j];
            edge.wait_ms = millis(rec.wait(self.deadlines, self.gossip_deadline, FLOOR_CLEAN));
            edge.delay_p90_ms = millis(rec.p90());
        }
        timed_out
    }

    /// Reports the intended neighbours that act at the plant but whose gossip has not
    /// reached this agent for `unreachable_after` and [`UNREACHABLE_MIN_ROUNDS`] rounds:
    /// one warning when the set grows (naming them), one line when some are heard again;
    /// the set is in the view (`unreachable`) and on `/metrics`.
    fn report_unreachable(&mut self, now: Duration, out: &mut Vec<Command>) {
        let after = self.unreachable_after;
        let flagged = |j: &usize| {
            self.silent[*j].is_some_and(|(since, rounds)| {
                rounds >= UNREACHABLE_MIN_ROUNDS && now.saturating_sub(since) >= after
            })
        };
        // Compared before anything is collected: a round that changes nothing allocates
        // nothing.
        if (0..self.n)
            .filter(flagged)
            .eq(self.view.unreachable.iter().copied())
        {
            return;
        }
        let now_set: Vec<usize> = (0..self.n).filter(flagged).collect();
        let was = std::mem::replace(&mut self.view.unreachable, now_set);
        self.dirty = true;
        let now_set = &self.view.unreachable;
        let new: Vec<usize> = now_set
            .iter()
            .copied()
            .filter(|j| !was.contains(j))
            .collect();
        let back: Vec<usize> = was
            .iter()
            .copied()
            .filter(|j| !now_set.contains(j))
            .collect();
        if !new.is_empty() {
            out.push(Command::Log(
                Level::WARN,
                format!(
                    "intended neighbours {new:?} unreachable: the plant hears them act, but none of their gossip has reached this agent for {:.1} s; consensus runs without them ({} of {} unreachable now). Each pair of agents needs a zenoh path: a direct session (peers do not relay), scouting, or a router between them",
                    after.as_secs_f64(),
                    now_set.len(),
                    self.n - 1
                ),
            ));
        }
        if !back.is_empty() {
            out.push(Command::Log(
                Level::INFO,
                format!("neighbours {back:?} heard again"),
            ));
        }
    }

    /// After round `round`'s learning and mixing (its next action already sent): report,
    /// checkpoint when due.
    fn finish_round(
        &mut self,
        now: Duration,
        round: u64,
        started: Duration,
        out: &mut Vec<Command>,
    ) -> Outcome {
        let took = now.saturating_sub(started).as_secs_f64();
        let v = &self.view;
        out.push(Command::Telemetry(TelemetryMsg {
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
        }));
        self.view.counters.round_ms_sum += took * 1e3;
        self.view.counters.timed_rounds += 1;
        // Every `checkpoint_every` rounds since the last checkpoint (not `round % every`:
        // after missed rounds that would skip checkpoints).
        if self
            .last_ckpt_round
            .is_none_or(|last| round + 1 >= last + self.checkpoint_every)
        {
            self.checkpoint(round + 1, out);
        }
        Ok(())
    }

    /// Samples and publishes the action for `round`.
    fn act(&mut self, round: u64, out: &mut Vec<Command>) -> Outcome {
        let action = self.agent.act()?;
        out.push(Command::Action(ActionMsg {
            v: PROTOCOL_VERSION,
            round,
            agent: self.me,
            a: action.a,
            eta: action.eta,
            degree: self.view.degree,
            heard: self.view.neighbours.len(),
        }));
        self.round_now = round;
        self.refresh_learning_view();
        self.view.round = round;
        self.view.counters.rounds += 1;
        Ok(())
    }

    fn checkpoint(&mut self, round: u64, out: &mut Vec<Command>) {
        if self.last_ckpt_round == Some(round) {
            return;
        }
        out.push(Command::Checkpoint {
            round,
            snapshot: Box::new(self.agent.snapshot()),
        });
        self.last_ckpt_round = Some(round);
        self.view.checkpoint_round = Some(round);
        self.dirty = true;
    }

    fn on_gossip(&mut self, now: Duration, msg: GossipMsg, out: &mut Vec<Command>) -> Outcome {
        // The oldest round still taking gossip: the one whose wait is open, else the one
        // acted in last.
        let open = self.wait.as_ref().map_or(self.round_now, |w| w.round);
        let verdict = if msg.from >= self.n || msg.from == self.me {
            Some(Reject::Sender)
        } else if msg.round + GOSSIP_LATE_BEHIND < open {
            Some(Reject::Stale)
        } else if msg.round < open {
            self.silent[msg.from] = None;
            self.late(now, &msg);
            return Ok(());
        } else if msg.round > self.round_now + GOSSIP_AHEAD {
            Some(Reject::Future)
        } else {
            None
        };
        self.dirty = true;
        if let Some(r) = verdict {
            self.reject(r, &msg, out);
            return Ok(());
        }
        // One message per neighbour and round (a duplicate keeps the first arrival);
        // bounded by the window, and pruned of closed rounds if a wait never closed them.
        if self.inbox.len() >= self.n * (GOSSIP_AHEAD as usize + 2) {
            self.inbox.retain(|(_, r), _| *r >= open);
        }
        self.silent[msg.from] = None;
        self.inbox
            .entry((msg.from, msg.round))
            .or_insert((msg, now));
        self.view.counters.gossip_received += 1;
        self.progress(now, out)
    }

    /// A neighbour's gossip for a round this agent already closed: counted as late on its
    /// edge (and in its record when it is for the round just closed), never mixed.
    fn late(&mut self, now: Duration, msg: &GossipMsg) {
        self.dirty = true;
        self.view.edges.entry(msg.from).or_default().late += 1;
        if let Some((round, started)) = self.closed
            && round == msg.round
        {
            self.records[msg.from].late(now.saturating_sub(started), FLOOR_CLEAN, self.deadlines);
        }
    }

    /// Counts a gossip message outside the round window. Right after a restart (this
    /// agent's or a neighbour's) such messages are expected: debug, once per burst.
    fn reject(&mut self, r: Reject, msg: &GossipMsg, out: &mut Vec<Command>) {
        let count = self
            .view
            .counters
            .rejected
            .entry(r.as_str().to_owned())
            .or_default();
        *count += 1;
        if count.is_power_of_two() {
            out.push(Command::Log(
                Level::DEBUG,
                format!(
                    "gossip from {} for round {} at round {}: {r} ({count} so far)",
                    msg.from, msg.round, self.round_now
                ),
            ));
        }
    }

    fn on_alive(
        &mut self,
        now: Duration,
        agent: usize,
        up: bool,
        out: &mut Vec<Command>,
    ) -> Outcome {
        if agent >= self.n {
            return Ok(());
        }
        let changed = if up {
            self.alive.insert(agent)
        } else {
            self.alive.remove(&agent)
        };
        if changed {
            self.view.peers_alive = self.alive.iter().copied().collect();
            self.dirty = true;
        }
        // A neighbour that went away is no longer waited for.
        self.progress(now, out)
    }

    /// Every other agent is seen alive.
    fn all_seen(&self) -> bool {
        let seen = self.alive.iter().filter(|&&j| j != self.me).count();
        seen + 1 >= self.n
    }

    fn ready_due(&self) -> Option<Duration> {
        match (self.ready, self.all_seen()) {
            (true, _) => None,
            (false, true) => Some(self.created),
            (false, false) => Some(self.created + self.start_timeout),
        }
    }

    fn check_ready(&mut self, now: Duration, out: &mut Vec<Command>) {
        if self.ready_due().is_some_and(|at| now >= at) {
            self.ready = true;
            let seen = self.alive.iter().filter(|&&j| j != self.me).count();
            out.push(Command::DeclareReady);
            out.push(Command::Log(
                Level::INFO,
                format!("ready ({seen} of the {} other agents seen)", self.n - 1),
            ));
        }
    }

    fn refresh_learning_view(&mut self) {
        let v = &mut self.view;
        v.q_probe = self.probe.q(self.agent.w());
        v.steps = self.agent.steps();
        v.theta = self.agent.theta().to_vec();
        v.w = self.agent.w().iter().copied().collect();
        v.mu = self.agent.mu();
        v.td_error = self.agent.last_td_error();
        self.dirty = true;
    }

    fn emit_view(&mut self, out: &mut Vec<Command>) {
        self.dirty = false;
        out.push(Command::View(Box::new(self.view.clone())));
    }
}

/// What a step of the round logic returns: an error stops the agent.
type Outcome = Result<(), AgentError>;

fn millis(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Core for AgentCore {
    type Event = Event;
    type Command = Command;

    fn handle(&mut self, now: Duration, input: Input<Event>, out: &mut Vec<Command>) {
        if self.failed {
            return;
        }
        let emitted = out.len();
        // A deadline that has passed counts first, whatever the input (the runtime hands
        // an event its arrival time, so one that came in time is never behind it).
        let mut result = match &self.wait {
            Some(w) if self.wait_end(w).is_none_or(|end| now >= end) => self
                .end_wait(now, out)
                .and_then(|()| self.progress(now, out)),
            _ => Ok(()),
        };
        if let (Ok(()), Input::Event(ev)) = (&result, input) {
            result = self.on_event(now, ev, out);
        }
        if let Err(e) = result {
            self.failed = true;
            out.push(Command::Fail(e));
            return;
        }
        self.check_ready(now, out);
        // Whatever emitted a command changed the view too (counters, round, parameters).
        if self.dirty || out.len() > emitted {
            self.emit_view(out);
        }
    }

    fn wake_at(&self) -> Option<Duration> {
        if self.failed {
            return None;
        }
        let gossip = self.wait.as_ref().and_then(|w| self.wait_end(w));
        match (gossip, self.ready_due()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use marl_core::{Model, RunConfig, TopologySpec};
    use protocol::Timing;

    const DEADLINE: Duration = Duration::from_millis(400);
    const START: Duration = Duration::from_millis(30_000);

    /// The protocol's branches are tested with fixed deadlines (a wait is the configured
    /// deadline); the adaptive ones have tests of their own below.
    fn spec(n: usize, every: u64) -> RunSpec {
        spec_with(n, every, Deadlines::Fixed, 0)
    }

    fn spec_with(n: usize, every: u64, deadlines: Deadlines, period_ms: u64) -> RunSpec {
        RunSpec {
            v: PROTOCOL_VERSION,
            run: "t".into(),
            config: RunConfig {
                n,
                topology: TopologySpec::Full,
                ..RunConfig::default()
            },
            timing: Timing {
                gossip_deadline_ms: DEADLINE.as_millis() as u64,
                start_timeout_ms: START.as_millis() as u64,
                period_ms,
                deadlines,
                ..Timing::default()
            },
            checkpoint_every: every,
        }
    }

    /// The state the plant is in at `round` (any chain will do: the agent only checks
    /// that a step starts where the previous one ended).
    fn s_of(round: u64) -> f64 {
        0.1 + 0.01 * round as f64
    }

    /// Agent 0 of a full graph on simulated time.
    struct Rig {
        core: AgentCore,
        now: Duration,
        n: usize,
        k: usize,
    }

    impl Rig {
        fn new(n: usize, every: u64) -> Self {
            Self::restored(n, every, None)
        }

        fn restored(n: usize, every: u64, from: Option<(AgentSnapshot, u64)>) -> Self {
            Self::with_spec(&spec(n, every), from)
        }

        fn with_spec(spec: &RunSpec, from: Option<(AgentSnapshot, u64)>) -> Self {
            let n = spec.config.n;
            let model = Model::new(spec.config.clone()).unwrap();
            let k = model.k;
            let (agent, restored) = match from {
                None => (Agent::new(model, 0), None),
                Some((snap, round)) => (
                    Agent::restore(model, snap).unwrap(),
                    Some(Restored {
                        round,
                        from_previous: false,
                    }),
                ),
            };
            let core = AgentCore::new(agent, spec, restored, Duration::ZERO);
            Self {
                core,
                now: Duration::ZERO,
                n,
                k,
            }
        }

        fn feed(&mut self, ev: Event) -> Vec<Command> {
            let mut out = Vec::new();
            self.core.handle(self.now, Input::Event(ev), &mut out);
            out
        }

        /// Moves the clock to the armed deadline and delivers the timer.
        fn fire(&mut self) -> Vec<Command> {
            self.now = self.core.wake_at().expect("a deadline is armed");
            let mut out = Vec::new();
            self.core.handle(self.now, Input::Timer, &mut out);
            out
        }

        fn later(&mut self, ms: u64) {
            self.now += Duration::from_millis(ms);
        }

        fn all_alive(&mut self) -> Vec<Command> {
            (0..self.n).flat_map(|j| self.alive(j, true)).collect()
        }

        fn alive(&mut self, agent: usize, up: bool) -> Vec<Command> {
            self.feed(Event::Alive { agent, up })
        }

        fn prompt(&mut self, round: u64) -> Vec<Command> {
            self.feed(prompt(round))
        }

        fn step(&mut self, round: u64) -> Vec<Command> {
            let n = self.n;
            self.feed(step(n, round))
        }

        fn reward(&mut self, round: u64) -> Vec<Command> {
            self.feed(reward(round, -0.5))
        }

        fn gossip(&mut self, from: usize, round: u64) -> Vec<Command> {
            let (n, k) = (self.n, self.k);
            self.feed(Event::Gossip(GossipMsg {
                v: PROTOCOL_VERSION,
                round,
                from,
                degree: n - 1,
                w: vec![0.01 * from as f64; k],
            }))
        }

        /// Step and reward of `round`, then every neighbour's gossip.
        fn round(&mut self, round: u64) -> Vec<Command> {
            let mut out = self.step(round);
            out.extend(self.reward(round));
            for j in gossip_to(&out) {
                out.extend(self.gossip(j, round));
            }
            out
        }

        /// Everyone alive, Prompt at 0, rounds `0..rounds` complete.
        fn running(n: usize, every: u64, rounds: u64) -> Self {
            Self::running_with(&spec(n, every), rounds)
        }

        fn running_with(spec: &RunSpec, rounds: u64) -> Self {
            let mut rig = Self::with_spec(spec, None);
            rig.all_alive();
            rig.prompt(0);
            for r in 0..rounds {
                rig.round(r);
            }
            rig
        }
    }

    fn prompt(round: u64) -> Event {
        Event::Plant(PlantMsg::Prompt {
            v: PROTOCOL_VERSION,
            round,
            s: s_of(round),
        })
    }

    fn step(n: usize, round: u64) -> Event {
        Event::Plant(PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round,
            s: s_of(round),
            actions: vec![0.1; n],
            means: vec![0.0; n],
            s_next: s_of(round + 1),
            missing: vec![],
        })
    }

    fn reward(round: u64, reward: f64) -> Event {
        Event::Reward(RewardMsg {
            v: PROTOCOL_VERSION,
            round,
            agent: 0,
            reward,
        })
    }

    fn actions(out: &[Command]) -> Vec<u64> {
        out.iter()
            .filter_map(|c| match c {
                Command::Action(a) => Some(a.round),
                _ => None,
            })
            .collect()
    }

    fn gossip_to(out: &[Command]) -> Vec<usize> {
        out.iter()
            .filter_map(|c| match c {
                Command::Gossip { to, .. } => Some(*to),
                _ => None,
            })
            .collect()
    }

    fn checkpoints(out: &[Command]) -> Vec<u64> {
        out.iter()
            .filter_map(|c| match c {
                Command::Checkpoint { round, .. } => Some(*round),
                _ => None,
            })
            .collect()
    }

    fn view(out: &[Command]) -> &AgentView {
        out.iter()
            .rev()
            .find_map(|c| match c {
                Command::View(v) => Some(&**v),
                _ => None,
            })
            .expect("a view was emitted")
    }

    fn warnings(out: &[Command]) -> usize {
        out.iter()
            .filter(|c| matches!(c, Command::Log(l, _) if *l <= Level::WARN))
            .count()
    }

    #[test]
    fn a_step_pairs_with_its_reward_in_either_order() {
        let mut rig = Rig::new(3, 100);
        rig.all_alive();
        assert_eq!(actions(&rig.prompt(0)), [0]);
        // Step before its reward: nothing until the reward arrives.
        assert!(actions(&rig.step(0)).is_empty());
        let out = rig.reward(0);
        // Round 0 completes no transition: no gossip, the next action at once.
        assert!(gossip_to(&out).is_empty());
        assert_eq!(actions(&out), [1]);
        assert!(
            out.iter()
                .any(|c| matches!(c, Command::Telemetry(t) if t.round == 1))
        );
        // Reward before its step.
        assert!(rig.reward(1).iter().all(|c| matches!(c, Command::View(_))));
        let out = rig.step(1);
        assert_eq!(gossip_to(&out), [1, 2]);
        assert_eq!(
            actions(&out),
            [2],
            "the next action does not wait for the gossip"
        );
        assert!(rig.core.is_waiting(), "the mixing does");
        assert_eq!(view(&out).counters.gossip_sent, 2);
    }

    #[test]
    fn gossip_from_every_neighbour_ends_the_round_and_is_mixed() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        let out = rig.reward(1);
        let payload_len = match &out[0] {
            Command::Gossip { payload, .. } => payload.len(),
            other => panic!("gossip first, got {other:?}"),
        };
        assert_eq!(actions(&out), [2]);
        rig.later(5);
        rig.gossip(1, 1);
        assert!(rig.core.is_waiting());
        rig.later(5);
        let out = rig.gossip(2, 1);
        assert!(!rig.core.is_waiting());
        assert!(actions(&out).is_empty(), "the action left before the wait");
        let v = view(&out);
        assert_eq!(v.neighbours, [1, 2]);
        assert!(v.missing.is_empty());
        assert_eq!(v.counters.gossip_received, 2);
        assert_eq!(v.counters.gossip_timeouts, 0);
        assert_eq!(v.counters.gossip_bytes_sent, 2 * payload_len as u64);
        assert_eq!(v.mixed_from.get(&2), Some(&1));
        assert_eq!(v.steps, 1);
        // Timing from the values passed in: the round took the 10 ms of its gossip phase.
        assert!((v.counters.gossip_ms_sum - 10.0).abs() < 1e-9);
        let telemetry = out.iter().find_map(|c| match c {
            Command::Telemetry(t) => Some(t),
            _ => None,
        });
        assert!((telemetry.unwrap().round_seconds - 0.010).abs() < 1e-12);
        assert_eq!(rig.core.wake_at(), None);
    }

    #[test]
    fn a_neighbour_that_never_delivers_is_cut_at_the_armed_deadline() {
        let mut rig = Rig::running(3, 100, 1);
        rig.later(7);
        let started = rig.now;
        rig.step(1);
        assert_eq!(actions(&rig.reward(1)), [2]);
        assert_eq!(rig.core.wake_at(), Some(started + DEADLINE));
        rig.later(3);
        rig.gossip(1, 1);
        // An early timer (not how drive calls it, but harmless) changes nothing.
        let mut out = Vec::new();
        rig.core.handle(rig.now, Input::Timer, &mut out);
        assert!(rig.core.is_waiting());
        let out = rig.fire();
        assert_eq!(rig.now, started + DEADLINE);
        assert!(!rig.core.is_waiting());
        let v = view(&out);
        assert_eq!(v.neighbours, [1]);
        assert_eq!(v.missing, [2]);
        assert_eq!(v.counters.gossip_timeouts, 1);
        assert_eq!(v.degree, 2);
        // Its late message is for a round gone by: late on its edge, never mixed.
        let out = rig.gossip(2, 1);
        let v = view(&out);
        assert_eq!(v.edges[&2].late, 1);
        assert_eq!(v.edges[&2].missing, 1);
        assert_eq!(v.edges[&1].delivered, 1);
        assert_eq!(v.counters.rejected.get("stale"), None);
        assert_eq!(v.mixed_from.get(&2), None);
        assert_eq!(warnings(&out), 0);
    }

    #[test]
    fn a_deadline_passed_counts_before_the_event_that_comes_after_it() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.reward(1);
        rig.gossip(1, 1);
        // The loop was busy past the deadline; agent 2's gossip is the next input.
        rig.later(DEADLINE.as_millis() as u64 + 1);
        let out = rig.gossip(2, 1);
        assert!(!rig.core.is_waiting());
        assert_eq!(view(&out).counters.gossip_timeouts, 1);
        assert_eq!(view(&out).missing, [2]);
    }

    #[test]
    fn a_neighbour_going_down_ends_the_wait_at_once() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.reward(1);
        rig.gossip(1, 1);
        rig.later(20);
        let out = rig.alive(2, false);
        assert!(!rig.core.is_waiting());
        let v = view(&out);
        assert_eq!(v.missing, [2]);
        assert_eq!(v.peers_alive, [0, 1]);
        assert_eq!(v.counters.gossip_timeouts, 0);
        // Not alive at the start of the next round: not waited for at all.
        rig.step(2);
        let out = rig.reward(2);
        assert_eq!(
            gossip_to(&out),
            [1, 2],
            "gossip still goes to every intended one"
        );
        rig.gossip(1, 2);
        assert!(!rig.core.is_waiting());
    }

    #[test]
    fn a_neighbours_next_round_does_not_replace_the_message_this_round_mixes() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.reward(1);
        // Agent 1 delivers round 1, then (a round ahead) round 2, before agent 2's round 1.
        rig.gossip(1, 1);
        rig.gossip(1, 2);
        let out = rig.gossip(2, 1);
        assert!(!rig.core.is_waiting());
        assert_eq!(view(&out).neighbours, [1, 2], "round 1 mixed both");
        // Round 2 finds agent 1's message already here.
        rig.step(2);
        rig.reward(2);
        let out = rig.gossip(2, 2);
        assert!(!rig.core.is_waiting());
        assert_eq!(view(&out).neighbours, [1, 2]);
        assert!(rig.core.inbox.is_empty(), "closed rounds are dropped");
    }

    #[test]
    fn late_and_future_gossip_is_counted_and_never_mixed() {
        let mut rig = Rig::running(3, 100, 3);
        // Round 3 learned and acted for round 4: [3, 6] is the window.
        rig.step(3);
        rig.reward(3);
        let mut out = rig.gossip(1, 2);
        out.extend(rig.gossip(1, 7));
        out.extend(rig.gossip(2, 0));
        let v = view(&out);
        assert_eq!((v.edges[&1].late, v.edges[&2].late), (1, 1));
        assert_eq!(v.counters.rejected.get("future"), Some(&1));
        assert_eq!(v.counters.gossip_received, 2 * 2, "only rounds 1 and 2's");
        assert!(rig.core.is_waiting(), "none of them delivers round 3");
        assert_eq!(warnings(&out), 0);
        assert!(
            out.iter()
                .any(|c| matches!(c, Command::Log(Level::DEBUG, l) if l.contains("future")))
        );
        let out = rig.fire();
        assert_eq!(view(&out).missing, [1, 2]);
        assert_eq!(view(&out).neighbours, Vec::<usize>::new());
    }

    #[test]
    fn a_future_gossip_is_kept_and_mixed_when_its_round_comes() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.reward(1);
        rig.gossip(1, 1);
        // Agent 2's round-1 message was lost; its round 2 is ahead, within the window,
        // and it shows that agent 2 is past round 1: the wait ends without it.
        let out = rig.gossip(2, 2);
        assert!(!rig.core.is_waiting());
        assert_eq!(view(&out).missing, [2]);
        // In round 2, agent 2's message is already here.
        rig.step(2);
        rig.reward(2);
        let out = rig.gossip(1, 2);
        assert!(!rig.core.is_waiting());
        assert_eq!(view(&out).neighbours, [1, 2]);
        assert_eq!(view(&out).mixed_from.get(&2), Some(&1));
    }

    #[test]
    fn a_step_that_does_not_continue_the_chain_resyncs() {
        let mut rig = Rig::running(3, 100, 3);
        let steps = rig.core.agent().steps();
        // Rounds 3..6 missed (a rejoin): round 7 starts elsewhere.
        rig.step(7);
        let out = rig.reward(7);
        assert!(
            gossip_to(&out).is_empty(),
            "a new chain completes no transition"
        );
        assert_eq!(actions(&out), [8]);
        let v = view(&out);
        assert_eq!(v.counters.resyncs, 1);
        assert_eq!(v.steps, steps);
        assert_eq!(warnings(&out), 0);
        // The chain goes on from there.
        let out = rig.round(8);
        assert_eq!(actions(&out), [9]);
        assert_eq!(view(&out).steps, steps + 1);
    }

    #[test]
    fn a_plant_restart_prompt_clears_pending_and_starts_a_new_chain() {
        let mut rig = Rig::running(3, 100, 4);
        rig.step(4); // its reward never comes: the plant went down
        rig.reward(9); // a reward of a round whose step is lost
        let out = rig.prompt(2); // the plant resumes its checkpoint at round 2
        assert_eq!(actions(&out), [2]);
        assert_eq!(view(&out).counters.resyncs, 1);
        assert!(rig.core.steps.is_empty() && rig.core.rewards.is_empty());
        let steps = rig.core.agent().steps();
        // The new chain: round 2 fills the memory, round 3 learns.
        assert!(gossip_to(&rig.round(2)).is_empty());
        let out = rig.round(3);
        assert_eq!(actions(&out), [4]);
        assert_eq!(view(&out).steps, steps + 1);
    }

    #[test]
    fn plant_events_during_the_gossip_wait_are_handled_after_it_in_order() {
        let mut rig = Rig::running(3, 100, 2);
        rig.step(2);
        assert_eq!(actions(&rig.reward(2)), [3]);
        // The plant's round 3 comes while round 2 still waits for its two silent
        // neighbours: held, so round 3 learns from round 2's mixed critic ...
        let mut out = rig.step(3);
        out.extend(rig.reward(3));
        assert!(gossip_to(&out).is_empty() && rig.core.is_waiting());
        // ... and run in order once round 2's wait ends without them.
        let out = rig.fire();
        assert_eq!(gossip_to(&out), [1, 2]);
        assert_eq!(actions(&out), [4]);
        assert_eq!(rig.core.view().missing, [1, 2]);
        // The plant restarted: its Prompt waits for round 3's gossip, in order.
        let out = rig.prompt(3);
        assert!(actions(&out).is_empty(), "deferred: {out:?}");
        rig.gossip(1, 3);
        let out = rig.gossip(2, 3);
        assert_eq!(
            actions(&out),
            [3],
            "round 3's wait ends, then the Prompt asks again"
        );
        assert!(rig.core.deferred.is_empty());
    }

    #[test]
    fn checkpoints_come_every_interval_since_the_last_one_after_missed_rounds() {
        let mut rig = Rig::new(3, 3);
        rig.all_alive();
        rig.prompt(0);
        let mut written = Vec::new();
        for r in 0..5 {
            written.extend(checkpoints(&rig.round(r)));
        }
        assert_eq!(written, [1, 4]);
        // Rounds 5..9 missed; round 10 resyncs and acts for 11 (not 12 = 4 × 3).
        let mut out = rig.round(10);
        assert_eq!(checkpoints(&out), [11]);
        for r in 11..15 {
            out.extend(rig.round(r));
        }
        assert_eq!(checkpoints(&out), [11, 14]);
        assert_eq!(view(&out).checkpoint_round, Some(14));
    }

    #[test]
    fn a_paused_plant_arms_nothing_and_publishes_nothing_until_it_resumes() {
        let mut rig = Rig::running(3, 100, 3);
        assert_eq!(rig.core.wake_at(), None);
        rig.later(60_000);
        let mut out = Vec::new();
        rig.core.handle(rig.now, Input::Timer, &mut out);
        assert!(out.is_empty(), "{out:?}");
        let out = rig.round(3);
        assert_eq!(actions(&out), [4]);
        assert_eq!(view(&out).counters.gossip_timeouts, 0);
    }

    #[test]
    fn ready_once_every_other_agent_is_alive() {
        let mut rig = Rig::new(3, 100);
        assert_eq!(rig.core.wake_at(), Some(START));
        let mut out = rig.alive(0, true);
        out.extend(rig.alive(1, true));
        assert!(!out.contains(&Command::DeclareReady));
        let out = rig.alive(2, true);
        assert!(out.contains(&Command::DeclareReady));
        assert!(rig.core.is_ready());
        assert_eq!(rig.core.wake_at(), None);
        // Once: a later change declares nothing.
        rig.alive(2, false);
        assert!(!rig.alive(2, true).contains(&Command::DeclareReady));
    }

    #[test]
    fn ready_at_the_start_timeout_with_some_agents_missing() {
        let mut rig = Rig::new(4, 100);
        rig.alive(0, true);
        rig.alive(2, true);
        rig.later(1000);
        assert!(!rig.alive(3, false).contains(&Command::DeclareReady));
        let out = rig.fire();
        assert_eq!(rig.now, START);
        assert!(out.contains(&Command::DeclareReady));
        assert!(
            out.iter()
                .any(|c| matches!(c, Command::Log(Level::INFO, l) if l.contains("1 of the 3")))
        );
        assert_eq!(rig.core.wake_at(), None);
        // Readiness does not gate the rounds: a Prompt before it is answered.
        let mut rig = Rig::new(2, 100);
        assert_eq!(actions(&rig.prompt(0)), [0]);
        assert!(!rig.core.is_ready());
    }

    #[test]
    fn pending_maps_keep_the_newest_rounds_only() {
        let mut rig = Rig::running(3, 100, 1);
        for r in 20..32 {
            rig.step(r);
        }
        assert_eq!(rig.core.steps.len(), PENDING_ROUNDS);
        assert_eq!(rig.core.steps.keys().next(), Some(&24));
        for r in 40..52 {
            rig.reward(r);
        }
        assert_eq!(rig.core.rewards.len(), PENDING_ROUNDS);
        // The dropped steps' rewards find nothing to pair with.
        rig.reward(21);
        assert!(actions(&rig.reward(22)).is_empty());
        // A kept one does (and the older ones go).
        let out = rig.reward(25);
        assert_eq!(actions(&out), [26]);
        assert_eq!(rig.core.steps.keys().next(), Some(&26));
        assert!(rig.core.rewards.keys().all(|r| *r > 25));
    }

    #[test]
    fn deferred_events_are_bounded_oldest_first() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.reward(1);
        // Plant events that come during the wait.
        for r in 0..DEFERRED_EVENTS as u64 + 5 {
            rig.reward(100 + r);
        }
        assert_eq!(rig.core.deferred.len(), DEFERRED_EVENTS);
        let out = rig.gossip(1, 1);
        assert_eq!(view(&out).counters.events_dropped, 5);
    }

    #[test]
    fn a_duplicate_step_or_reward_changes_nothing() {
        let mut rig = Rig::running(3, 100, 2);
        let before = rig.core.agent().snapshot();
        let mut out = rig.step(1);
        out.extend(rig.reward(0));
        assert!(actions(&out).is_empty() && gossip_to(&out).is_empty());
        assert_eq!(rig.core.agent().snapshot(), before);
        // The next round proceeds as it would have, and sweeps the duplicates out.
        let out = rig.round(2);
        assert_eq!(actions(&out), [3]);
        assert_eq!(view(&out).counters.resyncs, 0);
        assert!(rig.core.steps.is_empty() && rig.core.rewards.is_empty());
    }

    #[test]
    fn a_restored_agent_counts_its_checkpoint_interval_from_the_restored_round() {
        let donor = Rig::running(3, 100, 5);
        let snap = donor.core.agent().snapshot();
        let mut rig = Rig::restored(3, 10, Some((snap.clone(), 100)));
        let v = rig.core.view().clone();
        assert_eq!(v.restored, Some((100, snap.steps)));
        assert_eq!(v.checkpoint_round, Some(100));
        assert_eq!(v.theta, snap.theta.to_vec());
        // Stopped before acting: the checkpoint on disk already holds this state.
        let mut out = Vec::new();
        rig.core.stop(&mut out);
        assert!(checkpoints(&out).is_empty());
        // The plant is at round 100: no Prompt, the first step starts the chain.
        rig.all_alive();
        let mut written = Vec::new();
        for r in 100..112 {
            written.extend(checkpoints(&rig.round(r)));
        }
        assert_eq!(written, [110]);
        let mut out = Vec::new();
        rig.core.stop(&mut out);
        assert_eq!(checkpoints(&out), [112]);
        assert_eq!(view(&out).counters.resyncs, 0);
    }

    #[test]
    fn a_diverged_critic_stops_the_agent() {
        let mut rig = Rig::running(3, 100, 1);
        rig.step(1);
        rig.feed(reward(1, 0.0));
        rig.gossip(1, 1);
        rig.gossip(2, 1);
        rig.step(2);
        rig.feed(reward(2, 1e13));
        rig.gossip(1, 2);
        rig.gossip(2, 2);
        let out = rig.round(3);
        assert!(
            matches!(out.last(), Some(Command::Fail(AgentError::Diverged(_)))),
            "{out:?}"
        );
        assert_eq!(rig.core.wake_at(), None);
        assert!(rig.round(4).is_empty(), "nothing after a failure");
    }

    #[test]
    fn gossip_from_outside_the_run_is_counted_as_a_bad_sender() {
        let mut rig = Rig::running(3, 100, 1);
        let mut out = rig.gossip(0, 1);
        out.extend(rig.gossip(7, 1));
        assert_eq!(view(&out).counters.rejected.get("sender"), Some(&2));
        assert!(rig.core.inbox.is_empty());
    }

    #[test]
    fn gossip_far_behind_is_stale_not_late_and_never_touches_the_edge() {
        let rounds = GOSSIP_LATE_BEHIND + 10;
        let mut rig = adaptive(3, rounds, 1);
        let before = rig.core.view.edges[&1];
        let inbox = rig.core.inbox.clone();
        // A replay of round 1 (far behind): rejected as stale, off the edge counters.
        let out = rig.gossip(1, 1);
        let v = view(&out);
        assert_eq!(v.counters.rejected.get("stale"), Some(&1));
        assert_eq!(v.edges[&1], before);
        // A message for a recent round gone by: late on its edge, not a rejection.
        let out = rig.gossip(1, rounds - 1);
        let v = view(&out);
        assert_eq!(v.edges[&1].late, before.late + 1);
        assert_eq!(v.counters.rejected.get("stale"), Some(&1));
        assert_eq!(rig.core.inbox, inbox, "neither message is kept to be mixed");
    }

    /// Agent 0 in adaptive mode, rounds 0..=`rounds` done with every neighbour delivering
    /// `delay_ms` after the wait began.
    fn adaptive(n: usize, rounds: u64, delay_ms: u64) -> Rig {
        let mut rig = Rig::running_with(&spec_with(n, 100, Deadlines::Adaptive, 0), 1);
        for r in 1..=rounds {
            rig.step(r);
            rig.reward(r);
            rig.later(delay_ms);
            for j in 1..n {
                rig.gossip(j, r);
            }
        }
        rig
    }

    #[test]
    fn adaptive_waits_cut_a_clean_neighbour_at_the_clean_floor_then_follow_its_delays() {
        use runtime::deadline::{FLOOR_CLEAN, SLACK};
        let mut rig = adaptive(3, 5, 1);
        // Agent 2's round-6 message is lost: with a clean record it gets the clean floor.
        let started = rig.now;
        rig.step(6);
        assert_eq!(actions(&rig.reward(6)), [7]);
        rig.later(1);
        rig.gossip(1, 6);
        assert_eq!(rig.core.wake_at(), Some(started + FLOOR_CLEAN));
        let out = rig.fire();
        let v = view(&out);
        assert_eq!(v.missing, [2]);
        assert_eq!(v.edges[&2].missing, 1);
        assert_eq!(v.edges[&1].delivered, 6);
        // Now it has missed: it is waited for the p90 of its 1 ms delays plus the slack.
        let tight = Duration::from_millis(1) + SLACK;
        assert!(
            (v.edges[&2].wait_ms - tight.as_secs_f64() * 1e3).abs() < 1e-9,
            "{:?}",
            v.edges[&2]
        );
        let started = rig.now;
        rig.step(7);
        rig.reward(7);
        rig.gossip(1, 7);
        assert_eq!(rig.core.wake_at(), Some(started + tight));
        let out = rig.fire();
        assert_eq!(view(&out).missing, [2]);
        // Its round-7 message comes 10 ms after the round began: late, never mixed, and
        // not a sample: the next wait is the same.
        rig.now = started + Duration::from_millis(10);
        let out = rig.gossip(2, 7);
        let v = view(&out);
        assert_eq!((v.edges[&2].late, v.edges[&2].missing), (1, 2));
        assert_eq!(v.mixed_from.get(&2), Some(&5));
        let started = rig.now;
        rig.step(8);
        rig.reward(8);
        rig.gossip(1, 8);
        assert_eq!(rig.core.wake_at(), Some(started + tight));
        // Agent 1, clean all along, never waited on: one that delivers ends the round.
        let out = rig.gossip(2, 8);
        assert!(!rig.core.is_waiting());
        assert!(view(&out).missing.is_empty());
    }

    #[test]
    fn the_next_step_ends_the_wait_for_a_neighbour_that_missed_not_for_a_clean_one() {
        let mut rig = adaptive(3, 5, 1);
        // Agent 2 misses round 6: its record is no longer clean.
        rig.step(6);
        rig.reward(6);
        rig.gossip(1, 6);
        rig.fire();
        // Round 7: neither neighbour has delivered when the plant's Step 8 comes.
        rig.step(7);
        assert_eq!(actions(&rig.reward(7)), [8]);
        let at = rig.now;
        rig.step(8);
        assert!(rig.core.is_waiting(), "agent 1, clean, is still waited for");
        assert_eq!(
            rig.core.wake_at(),
            Some(at + runtime::deadline::FLOOR_CLEAN / 2),
            "for half the clean floor at most"
        );
        let out = rig.gossip(1, 7);
        assert!(!rig.core.is_waiting());
        assert_eq!(
            view(&out).missing,
            [2],
            "agent 2's wait ended with the Step"
        );
    }

    #[test]
    fn adaptive_waits_never_exceed_the_configured_deadline() {
        // A clock of 60 ms caps the gossip wait at 30 ms: under the 50 ms a clean
        // neighbour would otherwise get, so the cap is what is armed.
        let mut rig = Rig::running_with(&spec_with(3, 100, Deadlines::Adaptive, 60), 1);
        let started = rig.now;
        rig.step(1);
        rig.reward(1);
        assert_eq!(
            rig.core.wake_at(),
            Some(started + Duration::from_millis(30))
        );
    }

    #[test]
    fn in_clock_mode_the_gossip_wait_is_at_most_half_the_period() {
        let mut rig = Rig::running_with(&spec_with(3, 100, Deadlines::Fixed, 20), 1);
        let started = rig.now;
        rig.step(1);
        rig.reward(1);
        assert_eq!(
            rig.core.wake_at(),
            Some(started + Duration::from_millis(10))
        );
    }

    #[test]
    fn a_round_missing_this_agents_action_is_not_learned_from_and_the_chain_restarts() {
        let mut rig = Rig::running(3, 100, 3);
        let steps = rig.core.agent().steps();
        // Round 3's step says the plant did not get this agent's action (it held it).
        let mut ev = step(3, 3);
        if let Event::Plant(PlantMsg::Step { missing, .. }) = &mut ev {
            missing.push(0);
        }
        rig.feed(ev);
        let out = rig.reward(3);
        assert!(gossip_to(&out).is_empty(), "nothing learned, nothing sent");
        assert_eq!(actions(&out), [4], "it acts for the next round at once");
        let v = view(&out);
        assert_eq!((v.steps, v.counters.skipped_rounds), (steps, 1));
        // Round 4 starts the new chain (no transition yet), round 5 learns again.
        assert!(gossip_to(&rig.round(4)).is_empty());
        let out = rig.round(5);
        assert_eq!(view(&out).steps, steps + 1);
        assert_eq!(view(&out).counters.resyncs, 1);
    }

    #[test]
    fn a_step_or_reward_of_a_round_gone_by_is_dropped() {
        let mut rig = Rig::running(3, 100, 3);
        // Round 3's step came late, after round 4's (the plant moved on without us).
        rig.step(4);
        assert_eq!(actions(&rig.reward(4)), [5]);
        // Round 3's step and reward come after it (held while round 4 waits for its
        // gossip): for a round gone by, dropped.
        let mut out = rig.step(3);
        out.extend(rig.reward(3));
        out.extend(rig.gossip(1, 4));
        out.extend(rig.gossip(2, 4));
        assert!(actions(&out).is_empty());
        assert_eq!(view(&out).counters.rejected.get("stale"), Some(&2));
        assert!(rig.core.steps.is_empty() && rig.core.rewards.is_empty());
    }

    fn warning_lines(out: &[Command]) -> Vec<&str> {
        out.iter()
            .filter_map(|c| match c {
                Command::Log(Level::WARN, line) => Some(line.as_str()),
                _ => None,
            })
            .collect()
    }

    /// Agent 0 sees no other agent (no session to them: the silent run of a mesh wired
    /// to the plant only), while the plant's steps say everybody acts. Rounds of 10 ms,
    /// agent 2 heard from the gossip of round `heard_from` on (if any); agent `down` is
    /// missing at the plant. Returns each round's time, commands and view.
    fn silent_run(
        rounds: u64,
        down: Option<usize>,
        heard_from: Option<u64>,
    ) -> (Rig, Vec<(Duration, Vec<Command>)>) {
        let mut rig = Rig::new(4, 1000);
        rig.alive(0, true);
        rig.prompt(0);
        let mut log = Vec::new();
        for r in 0..rounds {
            rig.later(10);
            let mut ev = step(4, r);
            if let (Some(d), Event::Plant(PlantMsg::Step { missing, .. })) = (down, &mut ev) {
                missing.push(d);
            }
            let mut out = rig.feed(ev);
            if heard_from.is_some_and(|h| r >= h) {
                rig.alive(2, true);
                out.extend(rig.reward(r));
                out.extend(rig.gossip(2, r));
            } else {
                out.extend(rig.reward(r));
            }
            log.push((rig.now, out));
        }
        (rig, log)
    }

    #[test]
    fn neighbours_acting_at_the_plant_but_never_heard_are_reported_once_after_a_lease() {
        let (rig, log) = silent_run(150, None, None);
        let warned: Vec<(Duration, &str)> = log
            .iter()
            .flat_map(|(t, out)| warning_lines(out).into_iter().map(move |w| (*t, w)))
            .collect();
        assert_eq!(
            warned.len(),
            1,
            "one warning, not one per round: {warned:?}"
        );
        let (at, line) = warned[0];
        assert!(line.contains("[1, 2, 3] unreachable"), "{line}");
        // The first round (10 ms) started the silence; reported at the first round close
        // a lease (1 s) later, so within one round of it and well inside two leases.
        assert!(
            at >= Duration::from_millis(1010) && at <= Duration::from_millis(1030),
            "reported at {at:?}"
        );
        assert_eq!(rig.core.view().unreachable, [1, 2, 3]);
        // Before the lease was up nothing was reported.
        assert!(
            log.iter()
                .filter(|(t, _)| *t < Duration::from_millis(1010))
                .all(|(_, out)| warning_lines(out).is_empty())
        );
    }

    #[test]
    fn a_neighbour_heard_again_leaves_the_set_and_one_down_at_the_plant_never_enters_it() {
        // Agent 3 is missing at the plant every round (down): not a path problem.
        let (rig, log) = silent_run(150, Some(3), Some(120));
        assert_eq!(rig.core.view().unreachable, [1]);
        let lines: Vec<&str> = log
            .iter()
            .flat_map(|(_, out)| out.iter())
            .filter_map(|c| match c {
                Command::Log(_, line) => Some(line.as_str()),
                _ => None,
            })
            .collect();
        assert!(
            lines.iter().any(|l| l.contains("[1, 2] unreachable")),
            "{lines:?}"
        );
        assert!(
            lines
                .iter()
                .any(|l| l.contains("neighbours [2] heard again")),
            "{lines:?}"
        );
        assert!(!lines.iter().any(|l| l.contains("3]")), "{lines:?}");
    }

    #[test]
    fn slow_rounds_report_a_neighbour_only_after_three_unheard_rounds() {
        // A plant on a 2 s clock: one unheard round is already longer than the lease, so
        // time alone would report agent 2 at its second miss; three rounds are needed.
        let mut rig = Rig::running(3, 1000, 10);
        for r in 10..13 {
            rig.later(2000);
            rig.step(r);
            rig.reward(r);
            rig.gossip(1, r);
            let out = rig.fire();
            assert_eq!(view(&out).missing, [2]);
            let expect: &[usize] = if r < 12 { &[] } else { &[2] };
            assert_eq!(rig.core.view().unreachable, expect, "round {r}");
            assert_eq!(warning_lines(&out).len(), usize::from(r == 12), "round {r}");
        }
        // Heard again: off the list at once.
        rig.later(2000);
        rig.round(13);
        assert!(rig.core.view().unreachable.is_empty());
    }
}
