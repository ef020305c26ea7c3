//! The centralized baseline: one controller sees the averaged reward `r̄ = mean_i r_i`,
//! keeps one critic `w` (no consensus) and runs the same actor step for every agent.
//! It uses the agents' own exploration streams, so against the networked run it shares
//! every random number (common random numbers).

use std::sync::Arc;

use nalgebra::DVector;

use crate::agent::{Action, AgentError, Critique, Observation, actor_step, diverged, td_step};
use crate::critic::CriticPoint;
use crate::env::POLICY_FEATURES;
use crate::model::Model;
use crate::policy::{self, Theta};
use crate::rng::{self, Stream, StreamRng};

/// Centralized actor-critic over all N policies.
#[derive(Clone, Debug)]
pub struct Centralized {
    model: Arc<Model>,
    thetas: Vec<Theta>,
    w: DVector<f64>,
    mu: f64,
    t: u64,
    rngs: Vec<StreamRng>,
    s_now: Option<f64>,
    /// Transition awaiting its next joint action: point, joint action, averaged reward.
    prev: Option<(Arc<CriticPoint>, Vec<f64>, f64)>,
}

impl Centralized {
    /// A fresh controller: all thetas 0, w 0, mu 0.
    pub fn new(model: Arc<Model>) -> Self {
        let n = model.cfg.n;
        let rngs = (0..n)
            .map(|i| rng::stream(model.cfg.seed, Stream::Exploration(i)))
            .collect();
        let w = DVector::zeros(model.k);
        Self {
            model,
            thetas: vec![[0.0; POLICY_FEATURES]; n],
            w,
            mu: 0.0,
            t: 0,
            rngs,
            s_now: None,
            prev: None,
        }
    }

    /// Round 0: the initial state.
    pub fn start(&mut self, s0: f64) {
        self.s_now = Some(s0);
        self.prev = None;
    }

    /// Samples the joint action at the current state.
    pub fn act(&mut self) -> Result<Vec<Action>, AgentError> {
        let s = self
            .s_now
            .ok_or(AgentError::OutOfSequence("act before any state is known"))?;
        let (env, sigma) = (&self.model.env, self.model.cfg.sigma);
        Ok((0..self.model.cfg.n)
            .map(|i| {
                let eta = policy::mean(&self.thetas[i], &policy::psi(env, i, s));
                Action {
                    a: policy::sample(eta, sigma, &mut self.rngs[i]),
                    eta,
                }
            })
            .collect())
    }

    /// Observation with every agent's reward (the controller sees them all).
    pub fn observe(
        &mut self,
        obs: &Observation,
        rewards: &[f64],
        point: Arc<CriticPoint>,
    ) -> Result<(), AgentError> {
        let rbar = rewards.iter().sum::<f64>() / rewards.len() as f64;
        if let Some((now, a, r)) = self.prev.take() {
            let t = self.t;
            let td = td_step(&self.model, t, &self.w, self.mu, r, &now, &point);
            if diverged(&td) {
                return Err(AgentError::Diverged(t));
            }
            for i in 0..self.model.cfg.n {
                actor_step(
                    &self.model,
                    t,
                    i,
                    &mut self.thetas[i],
                    &now,
                    a[i],
                    Critique {
                        w: &self.w,
                        delta: td.delta,
                    },
                );
            }
            self.mu = td.mu;
            self.w = td.wt;
            self.t += 1;
        }
        self.prev = Some((point, obs.actions.clone(), rbar));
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
