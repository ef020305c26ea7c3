//! [`Model`]: a validated run configuration with everything derived from it.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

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
    /// The stepsizes of the last learning step asked for.
    memo: StepMemo,
}

/// A one-entry memo of `(beta_w(t), beta_theta(t))`: every agent of a process asks for the
/// same `t` in a round, and each is two `powf`s. A sequence lock over atomics: a reader
/// that races a writer computes the values itself, so the result is always the pure
/// function's.
#[derive(Debug, Default)]
struct StepMemo {
    /// Even when the entry is consistent; odd while it is being written.
    seq: AtomicU64,
    t: AtomicU64,
    beta_w: AtomicU64,
    beta_theta: AtomicU64,
}

impl StepMemo {
    fn get(&self, t: u64) -> Option<(f64, f64)> {
        let s1 = self.seq.load(Ordering::Acquire);
        if s1 % 2 == 1 || self.t.load(Ordering::Acquire) != t {
            return None;
        }
        let w = f64::from_bits(self.beta_w.load(Ordering::Acquire));
        let th = f64::from_bits(self.beta_theta.load(Ordering::Acquire));
        (self.seq.load(Ordering::Acquire) == s1).then_some((w, th))
    }

    fn put(&self, t: u64, (w, th): (f64, f64)) {
        let s = self.seq.load(Ordering::Acquire);
        if s % 2 == 1
            || self
                .seq
                .compare_exchange(s, s + 1, Ordering::AcqRel, Ordering::Relaxed)
                .is_err()
        {
            return; // another writer is at it
        }
        self.t.store(t, Ordering::Release);
        self.beta_w.store(w.to_bits(), Ordering::Release);
        self.beta_theta.store(th.to_bits(), Ordering::Release);
        self.seq.store(s + 2, Ordering::Release);
    }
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
            memo: StepMemo {
                t: AtomicU64::new(u64::MAX),
                ..StepMemo::default()
            },
        }))
    }

    /// `(beta_w(t), beta_theta(t))` of learning step `t` (memoised; the same values as
    /// [`RunConfig::beta_w`] and [`RunConfig::beta_theta`]).
    pub fn stepsizes(&self, t: u64) -> (f64, f64) {
        if let Some(b) = self.memo.get(t) {
            return b;
        }
        let b = (self.cfg.beta_w(t), self.cfg.beta_theta(t));
        self.memo.put(t, b);
        b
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
