//! The plant of Section V and the draw of its environment.
//!
//! Dynamics `s' = phi*|s| + B·a + sqrt(1 - phi^2)*xi`, rewards
//! `R_i = sign*(k0_i + ka_i*a_i^2 + ks_i*s^2)` observed as `r_i ~ U[R_i - 0.5, R_i + 0.5]`.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::config::{RewardSign, RunConfig};
use crate::rng::{self, Stream, StreamRng};

/// Policy features per agent (the paper's m_i = 5).
pub const POLICY_FEATURES: usize = 5;
/// Critic size of the paper preset (the paper's K = 5).
pub const PAPER_K: usize = 5;

/// What one environment seed draws, once: plant gains, reward coefficients, feature centres.
///
/// Draw order from [`Stream::Environment`] (all `U[0,1)`): `B[0..N]`; then per agent
/// `(k0, ka, ks)`; then per agent its 5 policy-RBF centres; then the paper critic's `E`
/// centres for the upper triangle row by row (`j <= k`); then `F`'s centres row by row.
/// The paper centres are drawn whatever the preset, so one seed is one environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Environment {
    /// Number of agents.
    pub n: usize,
    /// `phi` of the dynamics.
    pub phi: f64,
    /// Reward sign convention.
    pub reward: RewardSign,
    /// Actuator gains `B`, one per agent.
    pub b: Vec<f64>,
    /// Reward coefficients `(k0, ka, ks)` per agent.
    pub k: Vec<[f64; 3]>,
    /// Policy RBF centres per agent.
    pub policy_centres: Vec<[f64; POLICY_FEATURES]>,
    /// Paper critic: centres of `E(s)`, full symmetric `N×N`, row-major.
    pub e_centres: Vec<f64>,
    /// Paper critic: centres of `F(s)`, `N×(K-2)`, row-major.
    pub f_centres: Vec<f64>,
}

impl Environment {
    /// Draws the environment of `cfg.seed` (the config must be valid).
    pub fn draw(cfg: &RunConfig) -> Self {
        let n = cfg.n;
        let mut rng = rng::stream(cfg.seed, Stream::Environment);
        let b = (0..n).map(|_| rng.random::<f64>()).collect();
        let k = (0..n)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect();
        let policy_centres = (0..n)
            .map(|_| std::array::from_fn(|_| rng.random()))
            .collect();
        let mut e_centres = vec![0.0; n * n];
        for j in 0..n {
            for l in j..n {
                let c = rng.random();
                e_centres[j * n + l] = c;
                e_centres[l * n + j] = c;
            }
        }
        let f_centres = (0..n * (PAPER_K - 2)).map(|_| rng.random()).collect();
        Self {
            n,
            phi: cfg.phi,
            reward: cfg.reward,
            b,
            k,
            policy_centres,
            e_centres,
            f_centres,
        }
    }

    /// Expected reward `R_i(s, a)` of agent `i`.
    pub fn reward(&self, i: usize, s: f64, a_i: f64) -> f64 {
        let [k0, ka, ks] = self.k[i];
        self.reward.factor() * (k0 + ka * a_i * a_i + ks * s * s)
    }

    /// Globally averaged expected reward `R̄(s, a)`.
    pub fn mean_reward(&self, s: f64, a: &[f64]) -> f64 {
        (0..self.n).map(|i| self.reward(i, s, a[i])).sum::<f64>() / self.n as f64
    }

    /// Noise-free part of the next state, `phi*|s| + B·a`.
    pub fn drift(&self, s: f64, a: &[f64]) -> f64 {
        self.phi * s.abs() + self.b.iter().zip(a).map(|(b, a)| b * a).sum::<f64>()
    }

    /// Standard deviation of the state noise, `sqrt(1 - phi^2)`.
    pub fn noise_scale(&self) -> f64 {
        (1.0 - self.phi * self.phi).sqrt()
    }
}

/// Output of one plant step.
#[derive(Clone, Debug, PartialEq)]
pub struct PlantStep {
    /// State the joint action was applied in.
    pub s: f64,
    /// Observed private rewards `r_{t+1}^i`, one per agent.
    pub rewards: Vec<f64>,
    /// Next state `s_{t+1}`.
    pub s_next: f64,
}

/// The plant: current state and its noise stream. Sans-IO: the caller supplies the
/// joint action and carries the result wherever it must go.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plant {
    s: f64,
    rng: StreamRng,
}

impl Plant {
    /// A fresh plant for `cfg`: `s0 ~ N(0,1)` is the first draw of [`Stream::PlantNoise`].
    pub fn new(cfg: &RunConfig) -> Self {
        let mut rng = rng::stream(cfg.seed, Stream::PlantNoise);
        let s = StandardNormal.sample(&mut rng);
        Self { s, rng }
    }

    /// Current state.
    pub fn state(&self) -> f64 {
        self.s
    }

    /// Applies joint action `a` (one entry per agent). Draws, in order: one `U[-0.5,0.5)`
    /// reward noise per agent `0..N`, then `xi ~ N(0,1)`.
    pub fn step(&mut self, env: &Environment, a: &[f64]) -> PlantStep {
        let mut rewards = Vec::with_capacity(env.n);
        let (s, s_next) = self.step_into(env, a, &mut rewards);
        PlantStep { s, rewards, s_next }
    }

    /// [`Self::step`] writing the rewards into `rewards` (cleared first; no allocation
    /// once it has held N): returns `(s, s_next)`.
    pub fn step_into(
        &mut self,
        env: &Environment,
        a: &[f64],
        rewards: &mut Vec<f64>,
    ) -> (f64, f64) {
        assert_eq!(a.len(), env.n, "joint action has one entry per agent");
        let s = self.s;
        rewards.clear();
        rewards
            .extend((0..env.n).map(|i| env.reward(i, s, a[i]) + (self.rng.random::<f64>() - 0.5)));
        let xi: f64 = StandardNormal.sample(&mut self.rng);
        self.s = env.drift(s, a) + env.noise_scale() * xi;
        (s, self.s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn environment_is_a_pure_function_of_the_seed() {
        let c = RunConfig {
            n: 6,
            ..RunConfig::default()
        };
        let a = Environment::draw(&c);
        assert_eq!(a, Environment::draw(&c));
        assert_ne!(
            a,
            Environment::draw(&RunConfig {
                seed: 2,
                ..c.clone()
            })
        );
        assert!(a.b.iter().all(|b| (0.0..1.0).contains(b)));
        for j in 0..6 {
            for l in 0..6 {
                assert_eq!(a.e_centres[j * 6 + l], a.e_centres[l * 6 + j]);
            }
        }
    }

    #[test]
    fn rewards_follow_the_sign_and_noise_is_bounded() {
        let c = RunConfig {
            n: 4,
            ..RunConfig::default()
        };
        let env = Environment::draw(&c);
        let lit = Environment {
            reward: RewardSign::PaperLiteral,
            ..env.clone()
        };
        assert_eq!(env.reward(1, 0.5, 0.2), -lit.reward(1, 0.5, 0.2));
        let mut plant = Plant::new(&c);
        for _ in 0..1000 {
            let a = [0.1, -0.2, 0.0, 0.3];
            let step = plant.step(&env, &a);
            for i in 0..4 {
                assert!((step.rewards[i] - env.reward(i, step.s, a[i])).abs() <= 0.5);
            }
        }
    }

    #[test]
    fn uncontrolled_state_has_unit_second_moment() {
        // With a = 0, s' = phi|s| + sqrt(1-phi^2) xi has E[s^2] = 1 at stationarity.
        let c = RunConfig {
            n: 2,
            ..RunConfig::default()
        };
        let env = Environment::draw(&c);
        let mut plant = Plant::new(&c);
        let steps = 200_000;
        let m2 = (0..steps)
            .map(|_| plant.step(&env, &[0.0, 0.0]).s_next.powi(2))
            .sum::<f64>()
            / steps as f64;
        assert!((m2 - 1.0).abs() < 0.03, "E[s^2] = {m2}");
    }
}
