//! Deterministic simulator: N agents and the plant in one process over a seeded
//! in-memory network that can drop messages, cut links and partition.
//!
//! It drives [`Agent`] with the same sequence of calls the networked runtime makes, so it
//! is the reference a fault-free networked run must reproduce bit for bit.

use std::collections::BTreeSet;
use std::sync::Arc;

use nalgebra::DVector;
use rand::Rng;

use crate::agent::{Action, Agent, AgentError, MixReport, Observation, Received};
use crate::centralized::Centralized;
use crate::consensus;
use crate::critic::{CriticPoint, RoundPoints};
use crate::env::Plant;
use crate::linalg;
use crate::model::Model;
use crate::rng::{self, Stream, StreamRng};
use crate::topology::Graph;

/// The simulated network between agents: which gossip messages arrive.
#[derive(Clone, Debug)]
pub struct SimNetwork {
    cuts: BTreeSet<(usize, usize)>,
    /// Misbehaving senders: agent -> factor its gossip is multiplied by before delivery.
    forged: std::collections::BTreeMap<usize, f64>,
    groups: Option<Vec<usize>>,
    drop_probability: f64,
    rng: StreamRng,
}

impl SimNetwork {
    fn new(seed: u64) -> Self {
        Self {
            cuts: BTreeSet::new(),
            forged: std::collections::BTreeMap::new(),
            groups: None,
            drop_probability: 0.0,
            rng: rng::stream(seed, Stream::Network),
        }
    }

    /// Cuts the link `a -- b` in both directions.
    pub fn cut(&mut self, a: usize, b: usize) {
        self.cuts.insert((a.min(b), a.max(b)));
    }

    /// Heals the link `a -- b`.
    pub fn heal(&mut self, a: usize, b: usize) {
        self.cuts.remove(&(a.min(b), a.max(b)));
    }

    /// Splits the agents into groups; messages cross no group boundary until [`Self::heal_all`].
    pub fn partition(&mut self, groups: &[&[usize]], n: usize) {
        let mut of = vec![usize::MAX; n];
        for (g, members) in groups.iter().enumerate() {
            for &m in *members {
                of[m] = g;
            }
        }
        self.groups = Some(of);
    }

    /// Drops every message independently with probability `p` (draws from [`Stream::Network`]).
    pub fn set_drop_probability(&mut self, p: f64) {
        assert!((0.0..=1.0).contains(&p), "a probability");
        self.drop_probability = p;
    }

    /// Makes agent `i` misbehave: every neighbour receives `factor × wt_i` instead of its
    /// `wt_i` (e.g. `-10.0`: large and sign-flipped); `None` makes it honest again. Its
    /// own learning is untouched. Not cleared by [`Self::heal_all`].
    pub fn set_forged(&mut self, i: usize, factor: Option<f64>) {
        match factor {
            Some(f) => self.forged.insert(i, f),
            None => self.forged.remove(&i),
        };
    }

    /// Removes every cut, partition and loss.
    pub fn heal_all(&mut self) {
        self.cuts.clear();
        self.groups = None;
        self.drop_probability = 0.0;
    }

    /// Whether a message from `from` reaches `to` now.
    pub fn delivers(&mut self, from: usize, to: usize) -> bool {
        if self.cuts.contains(&(from.min(to), from.max(to))) {
            return false;
        }
        if let Some(g) = &self.groups
            && g[from] != g[to]
        {
            return false;
        }
        // Draw only when loss is on, so fault-free runs consume nothing from the stream.
        !(self.drop_probability > 0.0 && self.rng.random::<f64>() < self.drop_probability)
    }
}

/// What one simulated round produced.
#[derive(Clone, Debug, PartialEq)]
pub struct RoundStats {
    /// Round k.
    pub round: u64,
    /// State `s_k` the joint action was applied in.
    pub s: f64,
    /// Globally averaged observed reward `r̄_{k+1}`.
    pub mean_reward: f64,
    /// `sqrt(1/N sum ||w_i - mean w||^2)` after consensus.
    pub disagreement: f64,
    /// `max_i ||w_i - mean w||` after consensus.
    pub disagreement_max: f64,
    /// Gossip messages that arrived (over intended edges, both directions).
    pub delivered: usize,
    /// Gossip messages lost to faults.
    pub lost: usize,
}

/// Buffers of a simulated round, reused every round (a round allocates nothing).
#[derive(Clone, Debug)]
struct RoundBuffers {
    /// The observation, rewritten in place.
    obs: Observation,
    rewards: Vec<f64>,
    points: RoundPoints,
    graph: Graph,
    /// Senders whose gossip reaches the agent being mixed.
    delivered: Vec<usize>,
    /// The mean critic, for the disagreement.
    mean: Vec<f64>,
}

impl RoundBuffers {
    fn new(model: &Model) -> Self {
        let n = model.cfg.n;
        Self {
            obs: Observation {
                round: 0,
                s: 0.0,
                actions: Vec::with_capacity(n),
                means: Vec::with_capacity(n),
                s_next: 0.0,
            },
            rewards: Vec::with_capacity(n),
            points: RoundPoints::new(model.cfg.critic, n),
            graph: Graph::default(),
            delivered: Vec::with_capacity(n),
            mean: vec![0.0; model.k],
        }
    }

    /// Round `round`'s observation of `actions` from `plant`, and its critic point.
    fn observe(
        &mut self,
        model: &Model,
        plant: &mut Plant,
        actions: &[Action],
        round: u64,
    ) -> Arc<CriticPoint> {
        let obs = &mut self.obs;
        obs.round = round;
        obs.actions.clear();
        obs.actions.extend(actions.iter().map(|x| x.a));
        obs.means.clear();
        obs.means.extend(actions.iter().map(|x| x.eta));
        (obs.s, obs.s_next) = plant.step_into(&model.env, &obs.actions, &mut self.rewards);
        self.points
            .at(model, round, obs.s, &obs.actions, &obs.means)
    }
}

/// N networked agents, the plant and a simulated network.
#[derive(Clone, Debug)]
pub struct NetworkedSim {
    model: Arc<Model>,
    plant: Plant,
    agents: Vec<Agent>,
    network: SimNetwork,
    actions: Vec<Action>,
    round: u64,
    /// Which agents mixed in the last round.
    mixed: Vec<bool>,
    buffers: RoundBuffers,
}

impl NetworkedSim {
    /// Bootstraps round 0: `s_0` from the plant, every agent starts and acts.
    pub fn new(model: Arc<Model>) -> Self {
        let plant = Plant::new(&model.cfg);
        let mut agents: Vec<Agent> = (0..model.cfg.n)
            .map(|i| Agent::new(model.clone(), i))
            .collect();
        let s0 = plant.state();
        let actions = agents
            .iter_mut()
            .map(|a| {
                a.start(s0);
                a.act().expect("state known after start")
            })
            .collect();
        let network = SimNetwork::new(model.cfg.seed);
        Self {
            buffers: RoundBuffers::new(&model),
            mixed: vec![false; model.cfg.n],
            model,
            plant,
            agents,
            network,
            actions,
            round: 0,
        }
    }

    /// One round: plant step, observe (TD + actor), gossip over the network, mix, act.
    pub fn step(&mut self) -> Result<RoundStats, AgentError> {
        let model = &*self.model;
        let point = self
            .buffers
            .observe(model, &mut self.plant, &self.actions, self.round);
        let RoundBuffers {
            obs,
            rewards,
            graph,
            delivered: senders,
            mean,
            ..
        } = &mut self.buffers;
        model.topology.graph_into(self.round, graph);
        for (agent, r) in self.agents.iter_mut().zip(rewards.iter()) {
            agent.observe(obs, *r, point.clone(), graph)?;
        }
        drop(point);
        // Forged copies only for misbehaving senders (none in a normal run: no allocation).
        let forged: std::collections::BTreeMap<usize, DVector<f64>> = self
            .network
            .forged
            .iter()
            .filter_map(|(&j, &f)| Some((j, self.agents[j].gossip()?.wt * f)))
            .collect();
        let (mut delivered, mut lost) = (0, 0);
        // The critics' sum for the disagreement, added while each is in cache.
        mean.fill(0.0);
        for i in 0..self.agents.len() {
            senders.clear();
            for &j in graph.neighbours(i) {
                if self.agents[j].gossip().is_some() {
                    if self.network.delivers(j, i) {
                        delivered += 1;
                        senders.push(j);
                    } else {
                        lost += 1;
                    }
                }
            }
            let (before, rest) = self.agents.split_at_mut(i);
            let (me, after) = rest.split_first_mut().expect("agent i exists");
            let (before, after, senders, forged) = (&*before, &*after, &*senders, &forged);
            let get = |k: usize| {
                let j = senders[k];
                let from = if j < i { &before[j] } else { &after[j - i - 1] };
                let g = from.gossip().expect("only senders with gossip are listed");
                Received {
                    id: j,
                    round: g.round,
                    degree: g.degree,
                    wt: forged.get(&j).unwrap_or(g.wt),
                }
            };
            self.mixed[i] = me.mix_with(senders.len(), get).is_some();
            linalg::add(mean, me.w().as_slice());
        }
        for (slot, agent) in self.actions.iter_mut().zip(self.agents.iter_mut()) {
            *slot = agent.act()?;
        }
        let agents = &self.agents;
        let (disagreement, disagreement_max) =
            consensus::disagreement_from_sum(agents.len(), |i| agents[i].w().as_slice(), mean);
        let n = self.agents.len() as f64;
        let stats = RoundStats {
            round: self.round,
            s: obs.s,
            mean_reward: rewards.iter().sum::<f64>() / n,
            disagreement,
            disagreement_max,
            delivered,
            lost,
        };
        self.round += 1;
        Ok(stats)
    }

    /// The agents.
    pub fn agents(&self) -> &[Agent] {
        &self.agents
    }

    /// What the last [`Self::step`] observed: the round's transition as the plant sent it
    /// (state, joint action, means, next state) and every agent's private reward. Before
    /// the first step: round 0 with no actions.
    pub fn last_observation(&self) -> (&Observation, &[f64]) {
        (&self.buffers.obs, &self.buffers.rewards)
    }

    /// The state the agents act in next (before the first step: the plant's `s_0`).
    pub fn state(&self) -> f64 {
        self.plant.state()
    }
    /// The simulated network, to inject faults between rounds.
    pub fn network_mut(&mut self) -> &mut SimNetwork {
        &mut self.network
    }
    /// Next round to run.
    pub fn round(&self) -> u64 {
        self.round
    }
    /// Consensus reports of the last round, one per agent (`None` where nothing was mixed).
    pub fn last_mix(&self) -> impl Iterator<Item = Option<&MixReport>> {
        self.agents
            .iter()
            .zip(&self.mixed)
            .map(|(a, &mixed)| mixed.then(|| a.last_mix()))
    }
    /// The model.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
}

/// The centralized baseline against the same plant (same seed, same noise).
#[derive(Clone, Debug)]
pub struct CentralizedSim {
    model: Arc<Model>,
    plant: Plant,
    ctl: Centralized,
    actions: Vec<Action>,
    round: u64,
    buffers: RoundBuffers,
}

impl CentralizedSim {
    /// Bootstraps round 0.
    pub fn new(model: Arc<Model>) -> Self {
        let plant = Plant::new(&model.cfg);
        let mut ctl = Centralized::new(model.clone());
        ctl.start(plant.state());
        let actions = ctl.act().expect("state known after start");
        Self {
            buffers: RoundBuffers::new(&model),
            model,
            plant,
            ctl,
            actions,
            round: 0,
        }
    }

    /// One round; `disagreement` is 0 (one critic).
    pub fn step(&mut self) -> Result<RoundStats, AgentError> {
        let point = self
            .buffers
            .observe(&self.model, &mut self.plant, &self.actions, self.round);
        let (obs, rewards) = (&self.buffers.obs, &self.buffers.rewards);
        self.ctl.observe(obs, rewards, point)?;
        self.ctl.act_into(&mut self.actions)?;
        let stats = RoundStats {
            round: self.round,
            s: obs.s,
            mean_reward: rewards.iter().sum::<f64>() / rewards.len() as f64,
            disagreement: 0.0,
            disagreement_max: 0.0,
            delivered: 0,
            lost: 0,
        };
        self.round += 1;
        Ok(stats)
    }

    /// The controller.
    pub fn controller(&self) -> &Centralized {
        &self.ctl
    }
}
