//! Deterministic simulator: N agents and the plant in one process over a seeded
//! in-memory network that can drop messages, cut links and partition.
//!
//! It drives [`Agent`] with the same sequence of calls the networked runtime makes, so it
//! is the reference a fault-free networked run must reproduce bit for bit.

use std::collections::BTreeSet;
use std::sync::Arc;

use nalgebra::DVector;
use rand::Rng;

use crate::agent::{Action, Agent, AgentError, Gossip, MixReport, Observation, Received};
use crate::centralized::Centralized;
use crate::consensus;
use crate::env::Plant;
use crate::model::Model;
use crate::rng::{self, Stream, StreamRng};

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

/// N networked agents, the plant and a simulated network.
#[derive(Clone, Debug)]
pub struct NetworkedSim {
    model: Arc<Model>,
    plant: Plant,
    agents: Vec<Agent>,
    network: SimNetwork,
    actions: Vec<Action>,
    round: u64,
    last_mix: Vec<Option<MixReport>>,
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
            model,
            plant,
            agents,
            network,
            actions,
            round: 0,
            last_mix: Vec::new(),
        }
    }

    /// One round: plant step, observe (TD + actor), gossip over the network, mix, act.
    pub fn step(&mut self) -> Result<RoundStats, AgentError> {
        let a: Vec<f64> = self.actions.iter().map(|x| x.a).collect();
        let means: Vec<f64> = self.actions.iter().map(|x| x.eta).collect();
        let out = self.plant.step(&self.model.env, &a);
        let obs = Observation {
            round: self.round,
            s: out.s,
            actions: a,
            means,
            s_next: out.s_next,
        };
        let point = Arc::new(self.model.point(obs.s, &obs.actions, &obs.means));
        let graph = self.model.topology.graph(self.round);
        let gossip: Vec<Option<Gossip>> = self
            .agents
            .iter_mut()
            .zip(&out.rewards)
            .map(|(agent, r)| agent.observe(&obs, *r, point.clone(), &graph))
            .collect::<Result<_, _>>()?;
        // Forged copies only for misbehaving senders (none in a normal run: no allocation).
        let forged: std::collections::BTreeMap<usize, DVector<f64>> = self
            .network
            .forged
            .iter()
            .filter_map(|(&j, &f)| Some((j, &gossip[j].as_ref()?.wt * f)))
            .collect();
        let (mut delivered, mut lost) = (0, 0);
        self.last_mix.clear();
        for i in 0..self.agents.len() {
            let mut received = Vec::new();
            for &j in graph.neighbours(i) {
                if let Some(g) = &gossip[j] {
                    if self.network.delivers(j, i) {
                        delivered += 1;
                        received.push(Received {
                            id: j,
                            round: g.round,
                            degree: g.degree,
                            wt: forged.get(&j).unwrap_or(&g.wt),
                        });
                    } else {
                        lost += 1;
                    }
                }
            }
            let report = self.agents[i].mix(&received);
            self.last_mix.push(report);
        }
        self.actions = self
            .agents
            .iter_mut()
            .map(|x| x.act())
            .collect::<Result<_, _>>()?;
        let ws: Vec<_> = self.agents.iter().map(|x| x.w()).collect();
        let (disagreement, disagreement_max) = consensus::disagreement(&ws);
        let n = self.agents.len() as f64;
        let stats = RoundStats {
            round: self.round,
            s: obs.s,
            mean_reward: out.rewards.iter().sum::<f64>() / n,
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
    /// The simulated network, to inject faults between rounds.
    pub fn network_mut(&mut self) -> &mut SimNetwork {
        &mut self.network
    }
    /// Next round to run.
    pub fn round(&self) -> u64 {
        self.round
    }
    /// Consensus reports of the last round, one per agent (`None` where nothing was mixed).
    pub fn last_mix(&self) -> &[Option<MixReport>] {
        &self.last_mix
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
}

impl CentralizedSim {
    /// Bootstraps round 0.
    pub fn new(model: Arc<Model>) -> Self {
        let plant = Plant::new(&model.cfg);
        let mut ctl = Centralized::new(model.clone());
        ctl.start(plant.state());
        let actions = ctl.act().expect("state known after start");
        Self {
            model,
            plant,
            ctl,
            actions,
            round: 0,
        }
    }

    /// One round; `disagreement` is 0 (one critic).
    pub fn step(&mut self) -> Result<RoundStats, AgentError> {
        let a: Vec<f64> = self.actions.iter().map(|x| x.a).collect();
        let means: Vec<f64> = self.actions.iter().map(|x| x.eta).collect();
        let out = self.plant.step(&self.model.env, &a);
        let obs = Observation {
            round: self.round,
            s: out.s,
            actions: a,
            means,
            s_next: out.s_next,
        };
        let point = Arc::new(self.model.point(obs.s, &obs.actions, &obs.means));
        self.ctl.observe(&obs, &out.rewards, point)?;
        self.actions = self.ctl.act()?;
        let stats = RoundStats {
            round: self.round,
            s: obs.s,
            mean_reward: out.rewards.iter().sum::<f64>() / out.rewards.len() as f64,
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
