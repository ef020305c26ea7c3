//! The centralized baseline: one controller sees the averaged reward `r̄ = mean_i r_i`,
//! keeps one critic `w` (no consensus) and runs the same actor step for every agent.
//! It uses the agents' own exploration streams, so against the networked run it shares
//! every random number (common random numbers).

use std::sync::Arc;

use nalgebra::DVector;

use crate::agent::{Action, AgentError, Critique, Observation, TdStep, actor_step, td_step};
use crate::critic::CriticPoint;
use crate::env::POLICY_FEATURES;
use crate::features;
use crate::model::Model;
use crate::policy::{self, Theta};
use crate::rng::{self, Stream, StreamRng};

/// Centralized actor-critic over all N policies.
#[derive(Clone, Debug)]
pub struct Centralized {
    model: Arc<Model>,
    thetas: Vec<Theta>,
    w: DVector<f64>,
    /// `wt` of the TD step (swapped with `w`).
    wt: DVector<f64>,
    mu: f64,
    t: u64,
    rngs: Vec<StreamRng>,
    s_now: Option<f64>,
    /// `psi_i` of every agent at the state of the last action, keyed by its bits.
    psi_acted: (Option<u64>, Vec<Theta>),
    /// Transition awaiting its next joint action: point, averaged reward; its joint
    /// action and features are `prev_a` and `prev_psi`.
    prev: Option<(Arc<CriticPoint>, f64)>,
    prev_a: Vec<f64>,
    prev_psi: Vec<Theta>,
}

impl Centralized {
    /// A fresh controller: all thetas 0, w 0, mu 0.
    pub fn new(model: Arc<Model>) -> Self {
        let n = model.cfg.n;
        let rngs = (0..n)
            .map(|i| rng::stream(model.cfg.seed, Stream::Exploration(i)))
            .collect();
        Self {
            thetas: vec![[0.0; POLICY_FEATURES]; n],
            w: DVector::zeros(model.k),
            wt: DVector::zeros(model.k),
            mu: 0.0,
            t: 0,
            rngs,
            s_now: None,
            psi_acted: (None, vec![[0.0; POLICY_FEATURES]; n]),
            prev: None,
            prev_a: Vec::with_capacity(n),
            prev_psi: vec![[0.0; POLICY_FEATURES]; n],
            model,
        }
    }

    /// Round 0: the initial state.
    pub fn start(&mut self, s0: f64) {
        self.s_now = Some(s0);
        self.prev = None;
    }

    /// Samples the joint action at the current state.
    pub fn act(&mut self) -> Result<Vec<Action>, AgentError> {
        let mut out = Vec::with_capacity(self.model.cfg.n);
        self.act_into(&mut out)?;
        Ok(out)
    }

    /// [`Self::act`] into `out` (cleared first).
    pub fn act_into(&mut self, out: &mut Vec<Action>) -> Result<(), AgentError> {
        let s = self
            .s_now
            .ok_or(AgentError::OutOfSequence("act before any state is known"))?;
        let (env, sigma) = (&self.model.env, self.model.cfg.sigma);
        let (key, psis) = &mut self.psi_acted;
        features::rbf_into(
            s,
            env.policy_centres.as_flattened(),
            psis.as_flattened_mut(),
        );
        *key = Some(s.to_bits());
        out.clear();
        out.extend((0..self.model.cfg.n).map(|i| {
            let eta = policy::mean(&self.thetas[i], &psis[i]);
            Action {
                a: policy::sample(eta, sigma, &mut self.rngs[i]),
                eta,
            }
        }));
        Ok(())
    }

    /// Observation with every agent's reward (the controller sees them all).
    pub fn observe(
        &mut self,
        obs: &Observation,
        rewards: &[f64],
        point: Arc<CriticPoint>,
    ) -> Result<(), AgentError> {
        let rbar = rewards.iter().sum::<f64>() / rewards.len() as f64;
        if let Some((now, r)) = self.prev.take() {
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
                r,
                (&now, &point),
                &mut self.wt,
            );
            if diverged {
                return Err(AgentError::Diverged(t));
            }
            for i in 0..self.model.cfg.n {
                actor_step(
                    &self.model,
                    t,
                    i,
                    &mut self.thetas[i],
                    &now,
                    (self.prev_a[i], &self.prev_psi[i]),
                    Critique { w: &self.w, delta },
                );
            }
            self.mu = mu;
            std::mem::swap(&mut self.w, &mut self.wt);
            self.t += 1;
        }
        self.prev_a.clear();
        self.prev_a.extend_from_slice(&obs.actions);
        match self.psi_acted {
            (Some(bits), ref psis) if bits == obs.s.to_bits() => {
                self.prev_psi.copy_from_slice(psis)
            }
            _ => features::rbf_into(
                obs.s,
                self.model.env.policy_centres.as_flattened(),
                self.prev_psi.as_flattened_mut(),
            ),
        }
        self.prev = Some((point, rbar));
        self.s_now = Some(obs.s_next);
        Ok(())
    }

    /// Every agent's policy parameters.
    pub fn thetas(&self) -> &[Theta] {
        &self.thetas
    }
    /// The critic.
    pub fn w(&self) -> &DVector<f64> {
        &self.w
    }
    /// Average-reward estimate.
    pub fn mu(&self) -> f64 {
        self.mu
    }
}
