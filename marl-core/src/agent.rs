//! One networked agent as a sans-IO state machine: the runtime feeds it events, it
//! returns what to send. The simulator and the agent daemon drive exactly this type.
//!
//! ## One round, as the agent sees it
//! Observation `k` carries `(s_k, a_k, m_k, s_{k+1})` plus the agent's private `r_{k+1}`.
//! 1. [`Agent::observe`]: if the agent holds transition `k-1` it now has `a_k`, so it runs the
//!    TD step (9)(6)(7) and the actor step (10) with `w_t` and returns [`Gossip`] (its `wt`).
//! 2. [`Agent::mix`]: consensus (8) over the neighbours heard this round.
//! 3. [`Agent::act`]: samples `a_{k+1} ~ pi_theta(s_{k+1})` from its exploration stream.
//!
//! Round 0 is bootstrapping: [`Agent::start`] with `s_0`, then [`Agent::act`]. The first
//! observation only fills the memory (no transition is complete yet), so there is no
//! gossip in round 0. Learning step `t = k - 1` uses stepsizes `beta(t)`.

use std::sync::Arc;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::{ActorKind, MixRule};
use crate::consensus::{self, Heard};
use crate::critic::CriticPoint;
use crate::env::POLICY_FEATURES;
use crate::model::Model;
use crate::policy::{self, Theta};
use crate::rng::{self, Stream, StreamRng};
use crate::topology::Graph;

/// What the plant announces after applying joint action `a_k` in state `s_k`.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Round `k`.
    pub round: u64,
    /// State `s_k` the action was applied in.
    pub s: f64,
    /// Joint action `a_k`.
    pub actions: Vec<f64>,
    /// Policy means `m_k[j] = eta_j(s_k)` of the policies that drew `a_k`.
    pub means: Vec<f64>,
    /// Next state `s_{k+1}`.
    pub s_next: f64,
}

/// An agent's action for one round, published with its policy mean.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Action {
    /// Sampled action `a_i`.
    pub a: f64,
    /// Policy mean `eta_i(s)` it was drawn around.
    pub eta: f64,
}

/// The gossip an agent sends to its neighbours after learning in round `round`.
#[derive(Clone, Debug, PartialEq)]
pub struct Gossip {
    /// Round the vector belongs to.
    pub round: u64,
    /// The agent's intended degree this round (Metropolis weights need it).
    pub degree: usize,
    /// `wt_i`, the critic after the local TD step.
    pub wt: DVector<f64>,
}

/// A neighbour's gossip as received.
#[derive(Clone, Copy, Debug)]
pub struct Received<'a> {
    /// Sender id.
    pub id: usize,
    /// Round it was tagged with.
    pub round: u64,
    /// Announced degree.
    pub degree: usize,
    /// Its `wt`.
    pub wt: &'a DVector<f64>,
}

/// What one consensus step did.
#[derive(Clone, Debug, PartialEq)]
pub struct MixReport {
    /// Row `c(i, ·)` used, ascending ids, self included.
    pub weights: Vec<(usize, f64)>,
    /// Intended neighbours whose gossip was missing (so `N_i(t)` lost them).
    pub missing: Vec<usize>,
    /// Received vectors not mixed: not an intended neighbour, wrong round or wrong size.
    pub ignored: usize,
    /// `||wt_i - mean(wt_j : j in N_i(t) and i)||`: this agent's distance to its
    /// neighbourhood before mixing (0 when it heard nobody).
    pub disagreement: f64,
    /// Received vectors scaled down to the run's `clip_norm` before mixing.
    pub clipped: usize,
}

/// Why the agent refused an event.
#[derive(Debug, Error, PartialEq)]
pub enum AgentError {
    /// `act` before the agent knows a state, `observe` for another state than it acted in.
    #[error("out of sequence: {0}")]
    OutOfSequence(&'static str),
    /// The observation does not have one entry per agent.
    #[error("observation has {got} actions/means, expected {expected}")]
    BadObservation {
        /// Entries found.
        got: usize,
        /// Agents in the run.
        expected: usize,
    },
    /// A snapshot that does not fit this run (other id, other critic size, non-finite).
    #[error("snapshot does not fit this run: {0}")]
    BadSnapshot(&'static str),
    /// The critic or the TD error left the sane range (see [`DIVERGENCE_LIMIT`]).
    #[error("diverged at learning step {0}: critic beyond 1e12 or non-finite")]
    Diverged(u64),
}

#[derive(Clone, Debug)]
struct Memory {
    point: Arc<CriticPoint>,
    a_i: f64,
    reward: f64,
}

#[derive(Clone, Debug)]
struct Pending {
    round: u64,
    wt: DVector<f64>,
    intended: Vec<usize>,
    degree: usize,
}

/// Result of one TD step (shared with the centralized baseline).
pub(crate) struct TdStep {
    pub delta: f64,
    pub wt: DVector<f64>,
    pub mu: f64,
}

/// A critic beyond this magnitude has diverged: no reward scale of this plant comes near
/// it, and past it norms overflow long before the numbers turn non-finite.
pub const DIVERGENCE_LIMIT: f64 = 1e12;

/// Whether a TD step left the sane range (non-finite or beyond [`DIVERGENCE_LIMIT`]).
pub(crate) fn diverged(td: &TdStep) -> bool {
    let bad = |x: f64| !x.is_finite() || x.abs() > DIVERGENCE_LIMIT;
    bad(td.delta) || td.wt.iter().any(|&x| bad(x))
}

/// TD step (9), (6), (7) at learning step `t`.
pub(crate) fn td_step(
    model: &Model,
    t: u64,
    w: &DVector<f64>,
    mu: f64,
    r: f64,
    now: &CriticPoint,
    next: &CriticPoint,
) -> TdStep {
    let beta = model.cfg.beta_w(t);
    let delta = r - mu + next.q(w) - now.q(w);
    let mu = (1.0 - beta) * mu + beta * r;
    let mut wt = w.clone();
    wt.axpy(beta * delta, &now.phi, 1.0);
    TdStep { delta, wt, mu }
}

/// What the critic tells the actor about one transition.
pub(crate) struct Critique<'a> {
    /// The pre-consensus critic `w_t`.
    pub w: &'a DVector<f64>,
    /// The TD error of the transition.
    pub delta: f64,
}

/// Actor step (10) for agent `i` at learning step `t`, at the transition's point `now`
/// where the agent's action was `a_i`.
pub(crate) fn actor_step(
    model: &Model,
    t: u64,
    i: usize,
    theta: &mut Theta,
    now: &CriticPoint,
    a_i: f64,
    critique: Critique<'_>,
) {
    let Critique { w, delta } = critique;
    let cfg = &model.cfg;
    let beta = cfg.beta_theta(t);
    let psi = policy::psi(&model.env, i, now.s);
    let eta = policy::mean(theta, &psi);
    match cfg.actor {
        ActorKind::Epg => {
            let g = now.dq_da(i, eta, w, cfg.sigma);
            for (th, p) in theta.iter_mut().zip(&psi) {
                *th += beta * g * p;
            }
        }
        ActorKind::Spg => {
            let g = delta * (a_i - eta) / (cfg.sigma * cfg.sigma);
            for (th, p) in theta.iter_mut().zip(&psi) {
                *th += beta * g * p;
            }
        }
        ActorKind::Natural => {
            let block = w.rows(i * POLICY_FEATURES, POLICY_FEATURES);
            for (th, wb) in theta.iter_mut().zip(block.iter()) {
                *th += beta * wb;
            }
        }
    }
    policy::project(theta, cfg.theta_max);
}

/// What survives a restart: the learned parameters and the exploration stream.
/// The transition memory is not kept: a restored agent resynchronises on the next
/// observation (it completes no transition until it has seen two in a row).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentSnapshot {
    /// Agent id.
    pub id: usize,
    /// Policy parameters.
    pub theta: Theta,
    /// Critic parameters after the last consensus step.
    pub w: Vec<f64>,
    /// Average-reward estimate.
    pub mu: f64,
    /// Learning steps done.
    pub steps: u64,
    /// Exploration stream, at its current position.
    pub rng: StreamRng,
}

/// One agent of the networked actor-critic.
#[derive(Clone, Debug)]
pub struct Agent {
    id: usize,
    model: Arc<Model>,
    theta: Theta,
    w: DVector<f64>,
    mu: f64,
    /// Learning steps done (the stepsize index t).
    t: u64,
    rng: StreamRng,
    /// State the next action is drawn in (`s_{k+1}` after observation k).
    s_now: Option<f64>,
    /// Transition awaiting its next joint action.
    prev: Option<Memory>,
    /// Local update awaiting consensus.
    pending: Option<Pending>,
    last_td: f64,
    /// Received vectors clipped since this value was built (diagnostics, not state).
    clipped: u64,
}

impl Agent {
    /// Agent `id` of `model` with `theta = 0`, `w = 0`, `mu = 0`, fresh exploration stream.
    pub fn new(model: Arc<Model>, id: usize) -> Self {
        assert!(id < model.cfg.n, "agent id {id} out of range");
        let rng = rng::stream(model.cfg.seed, Stream::Exploration(id));
        let w = DVector::zeros(model.k);
        Self {
            id,
            model,
            theta: [0.0; POLICY_FEATURES],
            w,
            mu: 0.0,
            t: 0,
            rng,
            s_now: None,
            prev: None,
            pending: None,
            last_td: 0.0,
            clipped: 0,
        }
    }

    /// Rebuilds an agent from a snapshot of the same run.
    pub fn restore(model: Arc<Model>, snap: AgentSnapshot) -> Result<Self, AgentError> {
        if snap.id >= model.cfg.n {
            return Err(AgentError::BadSnapshot("agent id out of range"));
        }
        if snap.w.len() != model.k {
            return Err(AgentError::BadSnapshot("critic dimension differs"));
        }
        if !snap
            .w
            .iter()
            .chain(&snap.theta)
            .chain([&snap.mu])
            .all(|x| x.is_finite())
        {
            return Err(AgentError::BadSnapshot("non-finite parameter"));
        }
        let mut agent = Self::new(model, snap.id);
        agent.theta = snap.theta;
        agent.w = DVector::from_vec(snap.w);
        agent.mu = snap.mu;
        agent.t = snap.steps;
        agent.rng = snap.rng;
        Ok(agent)
    }

    /// The state to checkpoint.
    pub fn snapshot(&self) -> AgentSnapshot {
        AgentSnapshot {
            id: self.id,
            theta: self.theta,
            w: self.w.iter().copied().collect(),
            mu: self.mu,
            steps: self.t,
            rng: self.rng.clone(),
        }
    }

    /// Forgets the transition memory and any pending update (after missed rounds, a
    /// restart, or a plant that restarted): the next observation starts a new chain.
    pub fn resync(&mut self) {
        self.s_now = None;
        self.prev = None;
        self.pending = None;
    }

    /// Round 0: the initial state `s_0`.
    pub fn start(&mut self, s0: f64) {
        self.s_now = Some(s0);
        self.prev = None;
        self.pending = None;
    }

    /// Samples this round's action at the current state (one draw of the exploration stream).
    pub fn act(&mut self) -> Result<Action, AgentError> {
        let s = self
            .s_now
            .ok_or(AgentError::OutOfSequence("act before any state is known"))?;
        let eta = policy::mean(&self.theta, &policy::psi(&self.model.env, self.id, s));
        Ok(Action {
            a: policy::sample(eta, self.model.cfg.sigma, &mut self.rng),
            eta,
        })
    }

    /// Observation `obs` with this agent's private reward `r_{k+1}`; `point` must be
    /// `model.point(obs.s, &obs.actions, &obs.means)` and `intended` the intended graph of
    /// `obs.round`. Returns the gossip to send when a transition completed.
    pub fn observe(
        &mut self,
        obs: &Observation,
        reward: f64,
        point: Arc<CriticPoint>,
        intended: &Graph,
    ) -> Result<Option<Gossip>, AgentError> {
        let n = self.model.cfg.n;
        if obs.actions.len() != n || obs.means.len() != n {
            return Err(AgentError::BadObservation {
                got: obs.actions.len().min(obs.means.len()),
                expected: n,
            });
        }
        if self.s_now.is_some_and(|s| s.to_bits() != obs.s.to_bits()) {
            return Err(AgentError::OutOfSequence(
                "observation for another state than the one acted in",
            ));
        }
        let mut gossip = None;
        if let Some(prev) = self.prev.take() {
            let t = self.t;
            let td = td_step(
                &self.model,
                t,
                &self.w,
                self.mu,
                prev.reward,
                &prev.point,
                &point,
            );
            if diverged(&td) {
                return Err(AgentError::Diverged(t));
            }
            actor_step(
                &self.model,
                t,
                self.id,
                &mut self.theta,
                &prev.point,
                prev.a_i,
                Critique {
                    w: &self.w,
                    delta: td.delta,
                },
            );
            self.mu = td.mu;
            self.last_td = td.delta;
            self.t += 1;
            let intended = intended.neighbours(self.id).to_vec();
            let degree = intended.len();
            gossip = Some(Gossip {
                round: obs.round,
                degree,
                wt: td.wt.clone(),
            });
            self.pending = Some(Pending {
                round: obs.round,
                wt: td.wt,
                intended,
                degree,
            });
        }
        self.prev = Some(Memory {
            point,
            a_i: obs.actions[self.id],
            reward,
        });
        self.s_now = Some(obs.s_next);
        Ok(gossip)
    }

    /// Consensus (8) over what was received this round. `N_i(t)` = intended neighbours ∩
    /// senders whose gossip for this round arrived; anything else is ignored, never mixed.
    /// Without a pending local update (round 0) there is nothing to mix: `Ok(None)`.
    pub fn mix(&mut self, received: &[Received<'_>]) -> Option<MixReport> {
        let pending = self.pending.take()?;
        let (used, ignored) = self.usable(&pending, received);
        let heard: Vec<Heard> = used
            .iter()
            .map(|r| Heard {
                id: r.id,
                degree: r.degree,
            })
            .collect();
        let missing = pending
            .intended
            .iter()
            .copied()
            .filter(|j| heard.binary_search_by_key(j, |h| h.id).is_err())
            .collect();
        let row = consensus::weights(self.model.cfg.weights, self.id, pending.degree, &heard);
        let me = self.id;
        let clipped = self.clipped_copies(&used);
        fn pick<'x>(clipped: &'x [(usize, DVector<f64>)], r: &Received<'x>) -> &'x DVector<f64> {
            clipped
                .iter()
                .find(|(id, _)| *id == r.id)
                .map_or(r.wt, |(_, v)| v)
        }
        let mut mean = pending.wt.clone();
        for r in &used {
            mean += pick(&clipped, r);
        }
        mean /= (used.len() + 1) as f64;
        let disagreement = (&pending.wt - &mean).norm();
        self.w = match self.model.cfg.mixing {
            MixRule::Weighted => consensus::mix(&row, |j| {
                if j == me {
                    &pending.wt
                } else {
                    used.iter()
                        .find(|r| r.id == j)
                        .map(|r| pick(&clipped, r))
                        .expect("row built from used")
                }
            }),
            MixRule::Trimmed(f) => {
                let others: Vec<&DVector<f64>> = used.iter().map(|r| pick(&clipped, r)).collect();
                consensus::trimmed_mean(&pending.wt, &others, f)
            }
            MixRule::Median => {
                let others: Vec<&DVector<f64>> = used.iter().map(|r| pick(&clipped, r)).collect();
                consensus::median(&pending.wt, &others)
            }
        };
        Some(MixReport {
            weights: row,
            missing,
            ignored,
            disagreement,
            clipped: {
                self.clipped += clipped.len() as u64;
                clipped.len()
            },
        })
    }

    /// The received vectors `pending`'s round may mix (its round, the critic's dimension,
    /// an intended neighbour, one per sender), in id order, and how many were ignored.
    fn usable<'r>(
        &self,
        pending: &Pending,
        received: &[Received<'r>],
    ) -> (Vec<Received<'r>>, usize) {
        let mut used: Vec<Received<'r>> = Vec::with_capacity(pending.intended.len());
        let mut ignored = 0;
        for r in received {
            let ok = r.round == pending.round
                && r.wt.len() == self.model.k
                && pending.intended.binary_search(&r.id).is_ok()
                && !used.iter().any(|u| u.id == r.id);
            if ok { used.push(*r) } else { ignored += 1 }
        }
        used.sort_unstable_by_key(|r| r.id);
        (used, ignored)
    }

    /// Clipped copies of the used vectors over the norm cap, by sender (none in a normal
    /// run, and none without a cap).
    fn clipped_copies(&self, used: &[Received<'_>]) -> Vec<(usize, DVector<f64>)> {
        let Some(c) = self.model.cfg.clip_norm else {
            return Vec::new();
        };
        used.iter()
            .filter_map(|r| {
                let norm = r.wt.norm();
                (norm > c).then(|| (r.id, r.wt * (c / norm)))
            })
            .collect()
    }

    /// Whether a local update awaits consensus this round.
    pub fn has_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Intended neighbours of the pending round (empty when nothing is pending).
    pub fn pending_neighbours(&self) -> &[usize] {
        self.pending
            .as_ref()
            .map(|p| p.intended.as_slice())
            .unwrap_or(&[])
    }

    /// Agent id.
    pub fn id(&self) -> usize {
        self.id
    }
    /// Policy parameters `theta_i`.
    pub fn theta(&self) -> &Theta {
        &self.theta
    }
    /// Critic parameters `w_i` (after the last consensus step).
    pub fn w(&self) -> &DVector<f64> {
        &self.w
    }
    /// Local average-reward estimate `mu_i`.
    pub fn mu(&self) -> f64 {
        self.mu
    }
    /// Received critic vectors scaled down to the run's `clip_norm` since this agent
    /// value was built (not part of its checkpointed state).
    pub fn clipped(&self) -> u64 {
        self.clipped
    }
    /// Learning steps done.
    pub fn steps(&self) -> u64 {
        self.t
    }
    /// TD error of the last learning step.
    pub fn last_td_error(&self) -> f64 {
        self.last_td
    }
    /// The model the agent runs.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{RunConfig, TopologySpec};

    #[test]
    fn the_mix_reports_the_distance_to_the_neighbourhood_mean() {
        let n = 3;
        let model = Model::new(RunConfig {
            n,
            topology: TopologySpec::Full,
            ..RunConfig::default()
        })
        .unwrap();
        let mut agents: Vec<Agent> = (0..n).map(|i| Agent::new(model.clone(), i)).collect();
        let mut s = 0.3;
        let mut last = Vec::new();
        // Round 0 completes no transition; round 1 produces gossip.
        for round in 0..2u64 {
            if round == 0 {
                agents.iter_mut().for_each(|a| a.start(s));
            }
            let acts: Vec<Action> = agents.iter_mut().map(|a| a.act().unwrap()).collect();
            let obs = Observation {
                round,
                s,
                actions: acts.iter().map(|a| a.a).collect(),
                means: acts.iter().map(|a| a.eta).collect(),
                s_next: s * 0.9 + 0.05,
            };
            let point = Arc::new(model.point(obs.s, &obs.actions, &obs.means));
            let graph = model.topology.graph(round);
            last = agents
                .iter_mut()
                .enumerate()
                .filter_map(|(i, a)| {
                    a.observe(&obs, -0.1 * i as f64, point.clone(), &graph)
                        .unwrap()
                })
                .collect();
            s = obs.s_next;
        }
        assert_eq!(last.len(), n);
        let received: Vec<Received<'_>> = last[1..]
            .iter()
            .enumerate()
            .map(|(k, g)| Received {
                id: k + 1,
                round: g.round,
                degree: g.degree,
                wt: &g.wt,
            })
            .collect();
        let mean = (&last[0].wt + &last[1].wt + &last[2].wt) / 3.0;
        let expected = (&last[0].wt - mean).norm();
        let report = agents[0].mix(&received).unwrap();
        assert!(expected > 0.0);
        assert!(
            (report.disagreement - expected).abs() < 1e-15,
            "{} vs {expected}",
            report.disagreement
        );
        // Hearing nobody: the neighbourhood is the agent itself.
        let report = agents[1].mix(&[]).unwrap();
        assert_eq!(report.disagreement, 0.0);
        assert_eq!(report.missing, vec![0, 2]);
    }
}
