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
use crate::linalg;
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

/// The gossip an agent sends to its neighbours after learning in round `round`
/// (borrowed from the agent: copy it out to keep it past the next call).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gossip<'a> {
    /// Round the vector belongs to.
    pub round: u64,
    /// The agent's intended degree this round (Metropolis weights need it).
    pub degree: usize,
    /// `wt_i`, the critic after the local TD step.
    pub wt: &'a DVector<f64>,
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
    /// `psi_i(s)` at the point's state.
    psi: Theta,
}

/// The local update awaiting consensus (its vector is the agent's `wt` buffer).
#[derive(Clone, Copy, Debug)]
struct Pending {
    round: u64,
    degree: usize,
}

/// A critic beyond this magnitude has diverged: no reward scale of this plant comes near
/// it, and past it norms overflow long before the numbers turn non-finite.
pub const DIVERGENCE_LIMIT: f64 = 1e12;

/// TD step (9), (6), (7) at learning step `t`: writes `wt = w + beta * delta * phi(now)`
/// and returns `delta`, `mu'` and whether it diverged.
pub(crate) fn td_step(
    model: &Model,
    t: u64,
    w: &DVector<f64>,
    mu: f64,
    r: f64,
    (now, next): (&CriticPoint, &CriticPoint),
    wt: &mut DVector<f64>,
) -> TdStep {
    let beta = model.stepsizes(t).0;
    let (q_next, q_now) = linalg::dot2(next.phi.as_slice(), now.phi.as_slice(), w.as_slice());
    let delta = r - mu + q_next - q_now;
    let mu = (1.0 - beta) * mu + beta * r;
    let beyond = linalg::add_scaled_checked(
        wt.as_mut_slice(),
        w.as_slice(),
        beta * delta,
        now.phi.as_slice(),
        DIVERGENCE_LIMIT,
    );
    let diverged = beyond > 0 || delta.is_nan() || delta.abs() > DIVERGENCE_LIMIT;
    TdStep {
        delta,
        mu,
        diverged,
    }
}

/// What a TD step gives back besides `wt`.
pub(crate) struct TdStep {
    pub delta: f64,
    pub mu: f64,
    /// Whether it left the sane range (non-finite or beyond [`DIVERGENCE_LIMIT`]).
    pub diverged: bool,
}

/// What the critic tells the actor about one transition.
pub(crate) struct Critique<'a> {
    /// The pre-consensus critic `w_t`.
    pub w: &'a DVector<f64>,
    /// The TD error of the transition.
    pub delta: f64,
}

/// Actor step (10) for agent `i` at learning step `t`, at the transition's point `now`
/// where the agent's action was `a_i` and its features were `psi = psi_i(now.s)`.
pub(crate) fn actor_step(
    model: &Model,
    t: u64,
    i: usize,
    theta: &mut Theta,
    now: &CriticPoint,
    (a_i, psi): (f64, &Theta),
    critique: Critique<'_>,
) {
    let Critique { w, delta } = critique;
    let cfg = &model.cfg;
    let beta = model.stepsizes(t).1;
    let eta = policy::mean(theta, psi);
    match cfg.actor {
        ActorKind::Epg => {
            let g = now.dq_da(i, eta, w, cfg.sigma);
            for (th, p) in theta.iter_mut().zip(psi) {
                *th += beta * g * p;
            }
        }
        ActorKind::Spg => {
            let g = delta * (a_i - eta) / (cfg.sigma * cfg.sigma);
            for (th, p) in theta.iter_mut().zip(psi) {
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

/// A received vector accepted for mixing.
#[derive(Clone, Copy, Debug)]
struct Used {
    id: usize,
    /// Its index in the received list.
    idx: usize,
    degree: usize,
}

/// Buffers a round reuses (sized for N at construction: no allocation in a round).
#[derive(Clone, Debug)]
struct Scratch {
    /// The vectors mixed, in sender-id order.
    used: Vec<Used>,
    /// What is known of each of them.
    heard: Vec<Heard>,
    /// Sum of `wt_i` and the mixed vectors (the neighbourhood mean times its size).
    sum: DVector<f64>,
    /// Clipped copies of received vectors (only with a norm cap) and their senders.
    clipped: Vec<DVector<f64>>,
    clipped_ids: Vec<usize>,
}

impl Scratch {
    /// Fills `used` (in sender order) and `heard` with the usable received vectors: this
    /// round's, of the critic's size `k`, from an intended neighbour, one per sender.
    /// Returns how many were ignored.
    fn select<'r>(
        &mut self,
        count: usize,
        get: &impl Fn(usize) -> Received<'r>,
        round: u64,
        k: usize,
        intended: &[usize],
    ) -> usize {
        let used = &mut self.used;
        used.clear();
        let mut ignored = 0;
        for idx in 0..count {
            let r = get(idx);
            let ok = r.round == round
                && r.wt.len() == k
                && intended.binary_search(&r.id).is_ok()
                && !used.iter().any(|u| u.id == r.id);
            if ok {
                used.push(Used {
                    id: r.id,
                    idx,
                    degree: r.degree,
                })
            } else {
                ignored += 1
            }
        }
        // Senders usually arrive in id order (the simulator lists them so): no sort then.
        if !used.is_sorted_by_key(|u| u.id) {
            used.sort_unstable_by_key(|u| u.id);
        }
        self.heard.clear();
        self.heard.extend(used.iter().map(|u| Heard {
            id: u.id,
            degree: u.degree,
        }));
        ignored
    }

    /// Clipped copies of the used vectors over the norm cap, by sender (none in a normal
    /// run, and none without a cap); the copies' buffers are reused.
    fn clip<'r>(&mut self, cap: Option<f64>, get: &impl Fn(usize) -> Received<'r>, k: usize) {
        self.clipped_ids.clear();
        let Some(c) = cap else { return };
        for u in &self.used {
            let r = get(u.idx);
            let norm = r.wt.norm();
            if norm > c {
                let slot = self.clipped_ids.len();
                if self.clipped.len() == slot {
                    self.clipped.push(DVector::zeros(k));
                }
                linalg::scale(self.clipped[slot].as_mut_slice(), c / norm, r.wt.as_slice());
                self.clipped_ids.push(r.id);
            }
        }
    }
}

/// `missing = intended \ heard` (both sorted: walked together).
fn missing_into(intended: &[usize], heard: &[Heard], missing: &mut Vec<usize>) {
    missing.clear();
    let mut h = heard.iter().map(|x| x.id).peekable();
    for &j in intended {
        while h.next_if(|&x| x < j).is_some() {}
        if h.next_if_eq(&j).is_none() {
            missing.push(j);
        }
    }
}

/// Consensus (8) with the weights `row` into `w`, in one fused pass; returns the squared
/// distance of `wt` to the neighbourhood mean. The row is in id order and so are the used
/// vectors (`used_vector(pos)` the pos-th): walk both. Rows of up to 16 vectors (degree
/// 15) are listed on the stack.
fn weighted_mix<'v>(
    w: &mut DVector<f64>,
    wt: &'v DVector<f64>,
    me: usize,
    row: &[(usize, f64)],
    used: &[Used],
    used_vector: &impl Fn(usize) -> &'v DVector<f64>,
    inv: f64,
) -> f64 {
    const ON_STACK: usize = 16;
    let mut own = 0;
    let mut next = 0;
    let mut term = |pos: usize, j: usize| -> &'v [f64] {
        if j == me {
            own = pos;
            wt.as_slice()
        } else {
            debug_assert_eq!(used[next].id, j, "row and used vectors in step");
            next += 1;
            used_vector(next - 1).as_slice()
        }
    };
    if row.len() <= ON_STACK {
        let mut terms: [(f64, &[f64]); ON_STACK] = [(0.0, &[]); ON_STACK];
        for (pos, &(j, c)) in row.iter().enumerate() {
            terms[pos] = (c, term(pos, j));
        }
        linalg::mix_fused(w.as_mut_slice(), &terms[..row.len()], own, inv)
    } else {
        let terms: Vec<(f64, &[f64])> = row
            .iter()
            .enumerate()
            .map(|(pos, &(j, c))| (c, term(pos, j)))
            .collect();
        linalg::mix_fused(w.as_mut_slice(), &terms, own, inv)
    }
}

/// One agent of the networked actor-critic.
///
/// A round allocates nothing: the vectors and lists it works on are owned by the agent and
/// reused (the robust mixing rules, trimmed mean and median, are the exception).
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
    /// `psi_i` at the state of the last action, keyed by that state's bits.
    psi_acted: Option<(u64, Theta)>,
    /// Transition awaiting its next joint action.
    prev: Option<Memory>,
    /// Local update awaiting consensus.
    pending: Option<Pending>,
    /// The last local update, sent or to send (kept after the consensus step, until the
    /// next observation, so that neighbours that mix later still read it).
    sent: Option<Pending>,
    /// `wt_i` of the last local update (the pending one while `pending` is set).
    wt: DVector<f64>,
    /// Intended neighbours of the pending round.
    intended: Vec<usize>,
    /// The last consensus step's report.
    report: MixReport,
    scratch: Scratch,
    last_td: f64,
    /// Received vectors clipped since this value was built (diagnostics, not state).
    clipped: u64,
}

impl Agent {
    /// Agent `id` of `model` with `theta = 0`, `w = 0`, `mu = 0`, fresh exploration stream.
    pub fn new(model: Arc<Model>, id: usize) -> Self {
        assert!(id < model.cfg.n, "agent id {id} out of range");
        let rng = rng::stream(model.cfg.seed, Stream::Exploration(id));
        let (n, k) = (model.cfg.n, model.k);
        Self {
            id,
            theta: [0.0; POLICY_FEATURES],
            w: DVector::zeros(k),
            mu: 0.0,
            t: 0,
            rng,
            s_now: None,
            psi_acted: None,
            prev: None,
            pending: None,
            sent: None,
            wt: DVector::zeros(k),
            intended: Vec::with_capacity(n),
            report: MixReport {
                weights: Vec::with_capacity(n),
                missing: Vec::with_capacity(n),
                ignored: 0,
                disagreement: 0.0,
                clipped: 0,
            },
            scratch: Scratch {
                used: Vec::with_capacity(n),
                heard: Vec::with_capacity(n),
                sum: DVector::zeros(k),
                clipped: Vec::new(),
                clipped_ids: Vec::new(),
            },
            last_td: 0.0,
            clipped: 0,
            model,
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
        self.sent = None;
    }

    /// Round 0: the initial state `s_0`.
    pub fn start(&mut self, s0: f64) {
        self.s_now = Some(s0);
        self.prev = None;
        self.pending = None;
        self.sent = None;
    }

    /// Samples this round's action at the current state (one draw of the exploration stream).
    pub fn act(&mut self) -> Result<Action, AgentError> {
        let s = self
            .s_now
            .ok_or(AgentError::OutOfSequence("act before any state is known"))?;
        let psi = policy::psi(&self.model.env, self.id, s);
        self.psi_acted = Some((s.to_bits(), psi));
        let eta = policy::mean(&self.theta, &psi);
        Ok(Action {
            a: policy::sample(eta, self.model.cfg.sigma, &mut self.rng),
            eta,
        })
    }

    /// Observation `obs` with this agent's private reward `r_{k+1}`; `point` must be
    /// `model.point(obs.s, &obs.actions, &obs.means)` and `intended` the intended graph of
    /// `obs.round`. Returns the gossip to send when a transition completed (also
    /// [`Self::gossip`] until the consensus step).
    pub fn observe(
        &mut self,
        obs: &Observation,
        reward: f64,
        point: Arc<CriticPoint>,
        intended: &Graph,
    ) -> Result<Option<Gossip<'_>>, AgentError> {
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
        self.pending = None;
        self.sent = None;
        if let Some(prev) = self.prev.take() {
            let t = self.t;
            let TdStep {
                delta,
                mu,
                diverged,
            } = td_step(
                &self.model,
                t,
                &self.w,
                self.mu,
                prev.reward,
                (&prev.point, &point),
                &mut self.wt,
            );
            if diverged {
                return Err(AgentError::Diverged(t));
            }
            actor_step(
                &self.model,
                t,
                self.id,
                &mut self.theta,
                &prev.point,
                (prev.a_i, &prev.psi),
                Critique { w: &self.w, delta },
            );
            self.mu = mu;
            self.last_td = delta;
            self.t += 1;
            self.intended.clear();
            self.intended
                .extend_from_slice(intended.neighbours(self.id));
            self.pending = Some(Pending {
                round: obs.round,
                degree: self.intended.len(),
            });
            self.sent = self.pending;
        }
        // psi_i at obs.s: the one `act` computed there, unless the agent did not act in it.
        let psi = match self.psi_acted {
            Some((bits, psi)) if bits == obs.s.to_bits() => psi,
            _ => policy::psi(&self.model.env, self.id, obs.s),
        };
        self.prev = Some(Memory {
            point,
            a_i: obs.actions[self.id],
            reward,
            psi,
        });
        self.s_now = Some(obs.s_next);
        Ok(self.gossip())
    }

    /// The gossip of the last local update: set by an observation that completed a
    /// transition, kept through the consensus step until the next observation.
    pub fn gossip(&self) -> Option<Gossip<'_>> {
        self.sent.map(|p| Gossip {
            round: p.round,
            degree: p.degree,
            wt: &self.wt,
        })
    }

    /// Consensus (8) over what was received this round. `N_i(t)` = intended neighbours ∩
    /// senders whose gossip for this round arrived; anything else is ignored, never mixed.
    /// Without a pending local update (round 0) there is nothing to mix: `None`.
    pub fn mix(&mut self, received: &[Received<'_>]) -> Option<&MixReport> {
        self.mix_with(received.len(), |k| received[k])
    }

    /// [`Self::mix`] over `count` received vectors, `get(k)` the k-th: the simulator
    /// passes its agents' buffers this way, without building a list.
    pub fn mix_with<'r>(
        &mut self,
        count: usize,
        get: impl Fn(usize) -> Received<'r>,
    ) -> Option<&MixReport> {
        let pending = self.pending.take()?;
        let Self {
            id: me,
            model,
            w,
            wt,
            intended,
            report,
            scratch,
            clipped: clipped_total,
            ..
        } = self;
        let me = *me;
        let k = model.k;
        let ignored = scratch.select(count, &get, pending.round, k, intended);
        let heard = &scratch.heard;
        missing_into(intended, heard, &mut report.missing);
        consensus::weights_into(
            model.cfg.weights,
            me,
            pending.degree,
            heard,
            &mut report.weights,
        );
        scratch.clip(model.cfg.clip_norm, &get, k);
        let used = &scratch.used;
        let (clipped, clipped_ids) = (&scratch.clipped, &scratch.clipped_ids);
        // The k-th used vector, clipped where it was over the cap.
        let used_vector = |pos: usize| -> &DVector<f64> {
            let r = get(used[pos].idx);
            match clipped_ids.iter().position(|&c| c == r.id) {
                Some(slot) => &clipped[slot],
                None => r.wt,
            }
        };
        let inv = 1.0 / (used.len() + 1) as f64;
        report.disagreement = match model.cfg.mixing {
            MixRule::Weighted => weighted_mix(w, wt, me, &report.weights, used, &used_vector, inv),
            MixRule::Trimmed(_) | MixRule::Median => {
                let others: Vec<&DVector<f64>> = (0..used.len()).map(used_vector).collect();
                let sum = &mut scratch.sum;
                sum.copy_from(wt);
                others
                    .iter()
                    .for_each(|v| linalg::add(sum.as_mut_slice(), v.as_slice()));
                *w = match model.cfg.mixing {
                    MixRule::Trimmed(f) => consensus::trimmed_mean(wt, &others, f),
                    _ => consensus::median(wt, &others),
                };
                linalg::dist2_scaled(wt.as_slice(), sum.as_slice(), inv)
            }
        }
        .sqrt();
        report.ignored = ignored;
        report.clipped = clipped_ids.len();
        *clipped_total += clipped_ids.len() as u64;
        Some(report)
    }

    /// Whether a local update awaits consensus this round.
    pub fn has_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Intended neighbours of the pending round (empty when nothing is pending).
    pub fn pending_neighbours(&self) -> &[usize] {
        if self.pending.is_some() {
            &self.intended
        } else {
            &[]
        }
    }

    /// The report of the last consensus step (empty before the first).
    pub fn last_mix(&self) -> &MixReport {
        &self.report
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
                        .map(|g| (g.round, g.degree, g.wt.clone()))
                })
                .collect();
            s = obs.s_next;
        }
        assert_eq!(last.len(), n);
        let received: Vec<Received<'_>> = last[1..]
            .iter()
            .enumerate()
            .map(|(k, (round, degree, wt))| Received {
                id: k + 1,
                round: *round,
                degree: *degree,
                wt,
            })
            .collect();
        let mean = (&last[0].2 + &last[1].2 + &last[2].2) / 3.0;
        let expected = (&last[0].2 - mean).norm();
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
