//! [`Model`]: a validated run configuration with everything derived from it.

use std::sync::Arc;

use crate::config::{ConfigError, RunConfig};
use crate::critic::{self, CriticPoint};
use crate::env::Environment;
use crate::topology::Topology;

/// The fixed probe point of Fig. 1b: `s* = 0.5`, every `a*_j = 0.1`, means 0 (kept here,
/// beside [`Model::probe_point`], so the model does not depend on the experiment).
pub const Q_PROBE_STATE: f64 = 0.5;
/// See [`Q_PROBE_STATE`].
pub const Q_PROBE_ACTION: f64 = 0.1;

/// A validated [`RunConfig`] and what it determines: the environment, the graph schedule,
/// the critic dimension. Immutable and shared (`Arc`) by every agent of a process.
#[derive(Debug)]
pub struct Model {
    /// The configuration.
    pub cfg: RunConfig,
    /// The environment drawn from the seed.
    pub env: Environment,
    /// The intended graph schedule.
    pub topology: Topology,
    /// Critic dimension K.
    pub k: usize,
}

impl Model {
    /// Validates `cfg` and derives the model.
    pub fn new(cfg: RunConfig) -> Result<Arc<Self>, ConfigError> {
        cfg.validate()?;
        let env = Environment::draw(&cfg);
        let topology = Topology::new(cfg.n, cfg.seed, &cfg.topology);
        let k = critic::dim(cfg.critic, cfg.n);
        Ok(Arc::new(Self {
            cfg,
            env,
            topology,
            k,
        }))
    }

    /// The fixed probe point of the paper's Fig. 1b (`s*`, every `a*_j`, means 0), where
    /// `probe.q(w)` is the Q estimate tracked by `replicate` and the dashboard.
    pub fn probe_point(&self) -> CriticPoint {
        let n = self.cfg.n;
        self.point(Q_PROBE_STATE, &vec![Q_PROBE_ACTION; n], &vec![0.0; n])
    }

    /// The critic point at `(s, a, means)` for this run's preset.
    pub fn point(&self, s: f64, a: &[f64], means: &[f64]) -> CriticPoint {
        critic::point(&self.env, self.cfg.critic, self.cfg.sigma, s, a, means)
    }
}
