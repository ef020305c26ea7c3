//! The paper's Section V experiment as pure computation: the list of jobs, one job's
//! run, and the aggregation into the summary. The CLI (`netmarl replicate`) runs the jobs
//! in parallel, shows progress and writes files; nothing here does I/O.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::agent::AgentError;
use crate::config::{ActorKind, CriticPreset, RunConfig};
use crate::critic;
use crate::env::{Environment, POLICY_FEATURES};
use crate::eval::{self, EvalSpec, SearchSpec};
use crate::model::Model;
use crate::policy::Theta;
use crate::rng::{self, Stream};
use crate::sim::{CentralizedSim, NetworkedSim, RoundStats};

/// Networked (consensus over a graph) or centralized (one critic on the averaged reward).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scheme {
    /// Algorithm 1 of the paper.
    Networked,
    /// The centralized baseline.
    Centralized,
}

/// One algorithm of the comparison, e.g. `networked-epg`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct Algorithm {
    /// Networked or centralized.
    pub scheme: Scheme,
    /// Actor step.
    pub actor: ActorKind,
}

impl Algorithm {
    /// `networked-epg`, `centralized-spg`, ...
    pub fn name(&self) -> String {
        let scheme = match self.scheme {
            Scheme::Networked => "networked",
            Scheme::Centralized => "centralized",
        };
        format!("{scheme}-{}", self.actor)
    }
}

/// The algorithms compared for a critic preset: EPG and SPG, plus natural for `compat`.
pub fn algorithms(critic: CriticPreset) -> Vec<Algorithm> {
    let mut actors = vec![ActorKind::Epg, ActorKind::Spg];
    if critic == CriticPreset::Compat {
        actors.push(ActorKind::Natural);
    }
    actors
        .into_iter()
        .flat_map(|actor| {
            [Scheme::Networked, Scheme::Centralized].map(|scheme| Algorithm { scheme, actor })
        })
        .collect()
}

/// Everything that defines the experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExperimentSpec {
    /// Base configuration; `seed` is the first seed, `critic` and `actor` are overridden per job.
    pub base: RunConfig,
    /// Number of seeds (environments): `base.seed .. base.seed + seeds`.
    pub seeds: u64,
    /// Learning steps per run.
    pub steps: u64,
    /// Critic presets compared.
    pub critics: Vec<CriticPreset>,
    /// How `J(theta)` is estimated.
    pub eval: EvalSpec,
    /// How the best linear policy is searched.
    pub search: SearchSpec,
    /// Points per learning curve.
    pub curve_points: usize,
    /// Agents whose Q estimates are tracked (Fig. 1b).
    pub q_agents: usize,
}

impl ExperimentSpec {
    /// The paper's setup: N = 20, 20 seeds, 50,000 steps, both critics.
    pub fn paper(base: RunConfig) -> Self {
        Self {
            base,
            seeds: 20,
            steps: 50_000,
            critics: vec![CriticPreset::Paper, CriticPreset::Compat],
            eval: EvalSpec::default(),
            search: SearchSpec::default(),
            curve_points: 200,
            q_agents: 5,
        }
    }

    /// The run seeds.
    pub fn seed_list(&self) -> Vec<u64> {
        (0..self.seeds).map(|k| self.base.seed + k).collect()
    }
}

/// One unit of parallel work.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Job {
    /// `J(0)` and the direct-search `J*` of one environment.
    Baseline {
        /// Run seed.
        seed: u64,
    },
    /// One learning run.
    Learn {
        /// Critic preset.
        critic: CriticPreset,
        /// Algorithm.
        algorithm: Algorithm,
        /// Run seed.
        seed: u64,
    },
}

/// All jobs, baselines first (they are short).
pub fn jobs(spec: &ExperimentSpec) -> Vec<Job> {
    let mut out: Vec<Job> = spec
        .seed_list()
        .into_iter()
        .map(|seed| Job::Baseline { seed })
        .collect();
    for &critic in &spec.critics {
        for algorithm in algorithms(critic) {
            out.extend(spec.seed_list().into_iter().map(|seed| Job::Learn {
                critic,
                algorithm,
                seed,
            }));
        }
    }
    out
}

/// Result of a baseline job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaselineRecord {
    /// Run seed.
    pub seed: u64,
    /// `J(theta = 0)`.
    pub j_zero: f64,
    /// `J` of the best linear policy found by direct search (evaluation noise).
    pub j_star: f64,
}

/// Result of a learning job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// Critic preset.
    pub critic: CriticPreset,
    /// Algorithm.
    pub algorithm: Algorithm,
    /// Run seed.
    pub seed: u64,
    /// Learning step at which the critic left the finite numbers, if it did.
    pub diverged_at: Option<u64>,
    /// Monte-Carlo `J` of the final policy.
    pub j_final: f64,
    /// Mean averaged reward over the last 10 % of steps.
    pub tail_reward: f64,
    /// `max_i ||w_i - mean w||` at the end (0 for centralized).
    pub disagreement_final: f64,
    /// Averaged reward, mean per curve bucket.
    pub reward_curve: Vec<f64>,
    /// Consensus disagreement (RMS) at the end of each bucket.
    pub disagreement_curve: Vec<f64>,
    /// `Q(s*, a*; w_i)` at the end of each bucket, for the tracked agents (networked)
    /// or the one critic (centralized).
    pub q_curves: Vec<Vec<f64>>,
    /// Which agents `q_curves` tracks.
    pub q_agents: Vec<usize>,
}

/// Runs the baseline job of `seed`.
pub fn run_baseline(spec: &ExperimentSpec, seed: u64) -> BaselineRecord {
    let cfg = RunConfig {
        seed,
        ..spec.base.clone()
    };
    let env = Environment::draw(&cfg);
    let zero = vec![[0.0; POLICY_FEATURES]; cfg.n];
    let j_zero = eval::evaluate(&env, cfg.sigma, seed, &zero, spec.eval);
    let found = eval::best_linear_policy(&env, cfg.sigma, cfg.theta_max, seed, spec.search);
    let j_star = eval::evaluate(&env, cfg.sigma, seed, &found.thetas, spec.eval).max(j_zero);
    BaselineRecord {
        seed,
        j_zero,
        j_star,
    }
}

/// Which agents Fig. 1b follows: `count` distinct ids drawn from [`Stream::Pick`].
pub fn pick_agents(seed: u64, n: usize, count: usize) -> Vec<usize> {
    let mut rng = rng::stream(seed, Stream::Pick);
    let mut picked = rand::seq::index::sample(&mut rng, n, count.min(n)).into_vec();
    picked.sort_unstable();
    picked
}

/// The simulator one learning job runs: the networked agents or the centralized controller.
enum Runner {
    Net(Box<NetworkedSim>),
    Cent(Box<CentralizedSim>),
}

impl Runner {
    fn new(scheme: Scheme, model: &Arc<Model>) -> Self {
        match scheme {
            Scheme::Networked => Runner::Net(Box::new(NetworkedSim::new(model.clone()))),
            Scheme::Centralized => Runner::Cent(Box::new(CentralizedSim::new(model.clone()))),
        }
    }

    fn step(&mut self) -> Result<RoundStats, AgentError> {
        match self {
            Runner::Net(sim) => sim.step(),
            Runner::Cent(sim) => sim.step(),
        }
    }

    /// Appends the probe's Q to each followed curve: the followed agents' critics
    /// (networked), or the controller's (centralized, one curve).
    fn push_q(&self, probe: &critic::CriticPoint, q_agents: &[usize], curves: &mut [Vec<f64>]) {
        match self {
            Runner::Net(sim) => {
                for (c, &i) in curves.iter_mut().zip(q_agents) {
                    c.push(probe.q(sim.agents()[i].w()));
                }
            }
            Runner::Cent(sim) => curves[0].push(probe.q(sim.controller().w())),
        }
    }

    fn thetas(&self) -> Vec<Theta> {
        match self {
            Runner::Net(sim) => sim.agents().iter().map(|a| *a.theta()).collect(),
            Runner::Cent(sim) => sim.controller().thetas().to_vec(),
        }
    }
}

/// Running sums of one job's averaged reward: over the last tenth of its steps (the tail)
/// and over the current curve bucket.
struct RewardSums {
    tail_from: u64,
    tail: (f64, u64),
    bucket: (f64, u64),
}

impl RewardSums {
    fn add(&mut self, round: u64, r: f64) {
        if round > self.tail_from {
            self.tail.0 += r;
            self.tail.1 += 1;
        }
        self.bucket.0 += r;
        self.bucket.1 += 1;
    }

    /// The bucket's mean, starting a new bucket.
    fn take_bucket(&mut self) -> f64 {
        let mean = self.bucket.0 / self.bucket.1 as f64;
        self.bucket = (0.0, 0);
        mean
    }

    fn tail_mean(&self) -> f64 {
        self.tail.0 / self.tail.1.max(1) as f64
    }
}

/// Runs one learning job. `tick(steps)` is called every 1,000 steps with the steps done
/// since the last call; when `cancelled()` turns true the run stops and returns `None`.
pub fn run_learning(
    spec: &ExperimentSpec,
    critic: CriticPreset,
    algorithm: Algorithm,
    seed: u64,
    cancelled: &(dyn Fn() -> bool + Sync),
    tick: &mut dyn FnMut(u64),
) -> Option<RunRecord> {
    let cfg = RunConfig {
        seed,
        critic,
        actor: algorithm.actor,
        ..spec.base.clone()
    };
    let model = Model::new(cfg.clone()).expect("experiment configs are validated up front");
    let probe = model.probe_point();
    let q_agents = match algorithm.scheme {
        Scheme::Networked => pick_agents(seed, cfg.n, spec.q_agents),
        Scheme::Centralized => Vec::new(),
    };
    let mut runner = Runner::new(algorithm.scheme, &model);
    let bucket = (spec.steps / spec.curve_points as u64).max(1);
    let mut sums = RewardSums {
        tail_from: spec.steps - spec.steps / 10,
        tail: (0.0, 0),
        bucket: (0.0, 0),
    };
    let mut rec = RunRecord {
        critic,
        algorithm,
        seed,
        diverged_at: None,
        j_final: f64::NAN,
        tail_reward: f64::NAN,
        disagreement_final: 0.0,
        reward_curve: Vec::new(),
        disagreement_curve: Vec::new(),
        q_curves: vec![Vec::new(); q_agents.len().max(1)],
        q_agents: q_agents.clone(),
    };
    let mut since_tick = 0;
    // Round 0 only bootstraps (no learning step), so `steps` learning steps take `steps + 1` rounds.
    for round in 0..=spec.steps {
        let stats = match runner.step() {
            Ok(s) => s,
            Err(AgentError::Diverged(t)) => {
                rec.diverged_at = Some(t);
                tick(since_tick + spec.steps - round);
                return Some(rec);
            }
            Err(e) => panic!("simulator drove an agent out of sequence: {e}"),
        };
        if round == 0 {
            continue;
        }
        sums.add(round, stats.mean_reward);
        if round % bucket == 0 || round == spec.steps {
            rec.reward_curve.push(sums.take_bucket());
            rec.disagreement_curve.push(stats.disagreement);
            runner.push_q(&probe, &q_agents, &mut rec.q_curves);
        }
        since_tick += 1;
        if since_tick == 1000 {
            tick(since_tick);
            since_tick = 0;
            if cancelled() {
                return None;
            }
        }
        rec.disagreement_final = stats.disagreement_max;
    }
    tick(since_tick);
    rec.j_final = eval::evaluate(&model.env, cfg.sigma, seed, &runner.thetas(), spec.eval);
    rec.tail_reward = sums.tail_mean();
    Some(rec)
}

/// Mean and sample standard deviation (0 for fewer than two values, NaN for none).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// One algorithm's row of the summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlgorithmSummary {
    /// Mean over non-diverged seeds of the final policy's J.
    pub j_final_mean: f64,
    /// Its standard deviation across seeds.
    pub j_final_std: f64,
    /// Mean over non-diverged seeds of the tail averaged reward.
    pub tail_reward_mean: f64,
    /// Its standard deviation.
    pub tail_reward_std: f64,
    /// Fraction of all seeds whose final J beat `J(theta = 0)` (a diverged seed did not).
    pub improved_fraction: f64,
    /// Seeds that diverged (excluded from the means).
    pub diverged: usize,
    /// Mean over non-diverged seeds of `max_i ||w_i - mean w||` at the end.
    pub disagreement_final: f64,
    /// Seeds run.
    pub seeds: usize,
    /// Critic dimension K.
    pub critic_dim: usize,
}

/// The experiment's `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The experiment spec.
    pub config: ExperimentSpec,
    /// First run seed.
    pub seed: u64,
    /// Mean `J(theta = 0)` over the environments.
    pub j_zero_mean: f64,
    /// Mean direct-search best linear `J*` over the environments.
    pub j_star_mean: f64,
    /// Per critic preset, per algorithm name.
    pub presets: BTreeMap<CriticPreset, BTreeMap<String, AlgorithmSummary>>,
}

/// Aggregates finished jobs into the summary.
pub fn summarize(
    spec: &ExperimentSpec,
    baselines: &[BaselineRecord],
    runs: &[RunRecord],
) -> Summary {
    let j_zero: BTreeMap<u64, f64> = baselines.iter().map(|b| (b.seed, b.j_zero)).collect();
    let mut presets = BTreeMap::new();
    for &critic in &spec.critics {
        let mut algos = BTreeMap::new();
        for algorithm in algorithms(critic) {
            let mine: Vec<&RunRecord> = runs
                .iter()
                .filter(|r| r.critic == critic && r.algorithm == algorithm)
                .collect();
            let ok: Vec<&&RunRecord> = mine.iter().filter(|r| r.diverged_at.is_none()).collect();
            let (j_final_mean, j_final_std) =
                mean_std(&ok.iter().map(|r| r.j_final).collect::<Vec<_>>());
            let (tail_reward_mean, tail_reward_std) =
                mean_std(&ok.iter().map(|r| r.tail_reward).collect::<Vec<_>>());
            let improved = ok
                .iter()
                .filter(|r| j_zero.get(&r.seed).is_some_and(|j0| r.j_final > *j0))
                .count();
            let disagreement_final =
                mean_std(&ok.iter().map(|r| r.disagreement_final).collect::<Vec<_>>()).0;
            algos.insert(
                algorithm.name(),
                AlgorithmSummary {
                    j_final_mean,
                    j_final_std,
                    tail_reward_mean,
                    tail_reward_std,
                    improved_fraction: improved as f64 / mine.len().max(1) as f64,
                    diverged: mine.len() - ok.len(),
                    disagreement_final,
                    seeds: mine.len(),
                    critic_dim: critic::dim(critic, spec.base.n),
                },
            );
        }
        presets.insert(critic, algos);
    }
    Summary {
        config: spec.clone(),
        seed: spec.base.seed,
        j_zero_mean: mean_std(&baselines.iter().map(|b| b.j_zero).collect::<Vec<_>>()).0,
        j_star_mean: mean_std(&baselines.iter().map(|b| b.j_star).collect::<Vec<_>>()).0,
        presets,
    }
}

impl Summary {
    /// The fraction of the `J(0) -> J*` gap that `row`'s mean final J closed: 1 is the
    /// best linear policy, 0 is no better than `theta = 0`, negative is worse (NaN when
    /// every seed diverged).
    pub fn gap_closed(&self, row: &AlgorithmSummary) -> f64 {
        (row.j_final_mean - self.j_zero_mean) / (self.j_star_mean - self.j_zero_mean)
    }
}

/// `|mean_a - mean_b|` in units of the two rows' pooled seed-to-seed standard deviation
/// `sqrt((std_a^2 + std_b^2) / 2)`: how far apart two algorithms ended, against the
/// spread of either (0 when both are equal, infinite when they differ with no spread).
pub fn separation(a: &AlgorithmSummary, b: &AlgorithmSummary) -> f64 {
    let diff = (a.j_final_mean - b.j_final_mean).abs();
    let pooled = ((a.j_final_std.powi(2) + b.j_final_std.powi(2)) / 2.0).sqrt();
    if diff == 0.0 { 0.0 } else { diff / pooled }
}

#[cfg(test)]
mod summary_tests {
    use super::*;

    fn row(mean: f64, std: f64) -> AlgorithmSummary {
        AlgorithmSummary {
            j_final_mean: mean,
            j_final_std: std,
            tail_reward_mean: mean,
            tail_reward_std: std,
            improved_fraction: 1.0,
            diverged: 0,
            disagreement_final: 0.0,
            seeds: 4,
            critic_dim: 109,
        }
    }

    #[test]
    fn the_gap_closed_runs_from_j_zero_to_j_star() {
        let s = Summary {
            config: ExperimentSpec::paper(RunConfig::default()),
            seed: 1,
            j_zero_mean: -2.0,
            j_star_mean: -1.0,
            presets: BTreeMap::new(),
        };
        assert_eq!(s.gap_closed(&row(-2.0, 0.1)), 0.0);
        assert_eq!(s.gap_closed(&row(-1.0, 0.1)), 1.0);
        assert!((s.gap_closed(&row(-1.2, 0.1)) - 0.8).abs() < 1e-12);
        assert!(s.gap_closed(&row(-3.0, 0.1)) < 0.0);
    }

    #[test]
    fn separation_is_in_pooled_standard_deviations() {
        assert_eq!(separation(&row(-1.0, 0.2), &row(-1.0, 0.1)), 0.0);
        let s = separation(&row(-1.0, 0.3), &row(-1.4, 0.4));
        assert!((s - 0.4 / (0.125f64).sqrt()).abs() < 1e-12, "{s}");
        assert!(separation(&row(-1.0, 0.0), &row(-1.1, 0.0)).is_infinite());
    }
}
