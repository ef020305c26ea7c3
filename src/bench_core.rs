//! `netmarl bench-core`: the marl-core side of `bench/core.py`, which sets these timings
//! beside a vectorized numpy implementation of the same per-step math (`bench/numpy_sim.py`).
//!
//! - Simulator step: `NetworkedSim::step` (one round: plant, TD + actor step of every agent,
//!   gossip, consensus, the next actions, the round's statistics) for each critic preset
//!   and each N of `--n`, default `RunConfig` otherwise, after `--warmup` untimed rounds.
//! - Replicate workload ([`REPLICATE_DEFINITION`]): the networked learning jobs of
//!   `netmarl replicate`'s spec for one seed, each `--replicate-steps` learning steps.
//! - `--export-trace FILE`: a small run with every random draw it consumed and its
//!   per-round results, so that the numpy code can replay the same math and be checked.
//!
//! A run that diverges (the paper critic can, at large N) is restarted so that every timing
//! counts the rounds it claims; restarts are reported.

use std::fmt::Write as _;
use std::hint::black_box;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use marl_core::config::{ActorKind, CriticPreset, RunConfig, WeightRule};
use marl_core::experiment::{self, ExperimentSpec, Job, Scheme};
use marl_core::rng::{self, Stream, StreamRng};
use marl_core::{AgentError, Model, NetworkedSim, policy};
use rand::Rng;
use serde_json::json;

/// What "the replicate workload" is, printed with its timing.
pub const REPLICATE_DEFINITION: &str = "the networked learning jobs of `netmarl replicate`'s \
spec (ExperimentSpec::paper with replicate's defaults: N = 20, metropolis weights, random \
graph, cost reward, t0 = 1000) for one seed: critic paper x actor {epg, spg} and critic \
compat x actor {epg, spg, natural}, 5 jobs; each job builds its model and simulator and runs \
S learning steps (S + 1 rounds of NetworkedSim::step); no centralized jobs, no baselines, \
no J(theta) evaluation, no files";

/// Upper bound on `--steps` / `--replicate-steps` (a benchmark, not a training run).
const MAX_STEPS: u64 = 10_000_000;
/// Upper bound on the rounds of a trace (a trace stores every critic of every round).
const MAX_TRACE_ROUNDS: u64 = 100_000;

/// Arguments of `netmarl bench-core`.
#[derive(Debug, Args)]
pub struct BenchCoreArgs {
    /// Agent counts for the simulator-step timings (one value with --export-trace).
    #[arg(long, value_delimiter = ',', default_value = "5,20,100")]
    n: Vec<usize>,
    /// Timed rounds per (critic, N) (0: skip these timings); with --export-trace, the
    /// rounds of the trace.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Untimed rounds before each simulator-step timing.
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    /// Critic presets of the simulator-step timings (one value with --export-trace).
    #[arg(long, value_delimiter = ',', default_value = "compat,paper")]
    critic: Vec<CriticPreset>,
    /// Learning steps per job of the replicate workload (0: skip it).
    #[arg(long, default_value_t = 2000)]
    replicate_steps: u64,
    /// Run seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object per timing instead of the table.
    #[arg(long)]
    json: bool,
    /// Write the JSON trace of one small run to FILE instead of timing.
    #[arg(long, value_name = "FILE")]
    export_trace: Option<PathBuf>,
    /// Actor of the traced run.
    #[arg(long, default_value = "epg")]
    actor: ActorKind,
    /// Consensus weights of the traced run.
    #[arg(long, default_value = "uniform")]
    weights: WeightRule,
}

/// One timing.
struct Timing {
    workload: &'static str,
    critic: String,
    n: usize,
    rounds: u64,
    seconds: f64,
    restarts: u64,
    /// The replicate workload's jobs as `critic/actor/weights/N` (bench/core.py checks
    /// that numpy ran the same list).
    jobs: Vec<String>,
}

impl Timing {
    fn steps_per_s(&self) -> f64 {
        self.rounds as f64 / self.seconds
    }
    fn to_json(&self) -> serde_json::Value {
        let mut v = json!({
            "impl": "rust",
            "workload": self.workload,
            "critic": self.critic,
            "n": self.n,
            "rounds": self.rounds,
            "seconds": self.seconds,
            "steps_per_s": self.steps_per_s(),
            "restarts": self.restarts,
        });
        if self.workload == "replicate" {
            v["definition"] = json!(REPLICATE_DEFINITION);
            v["jobs"] = json!(self.jobs);
        }
        v
    }
}

/// Runs `netmarl bench-core`.
pub fn run(args: BenchCoreArgs) -> Result<ExitCode> {
    if args.steps > MAX_STEPS || args.replicate_steps > MAX_STEPS {
        bail!("--steps and --replicate-steps must be at most {MAX_STEPS}");
    }
    if let Some(path) = &args.export_trace {
        return export_trace(&args, path);
    }
    let mut timings = Vec::new();
    let step_critics: &[CriticPreset] = if args.steps > 0 { &args.critic } else { &[] };
    for &critic in step_critics {
        for &n in &args.n {
            let cfg = RunConfig {
                seed: args.seed,
                n,
                critic,
                ..RunConfig::default()
            };
            let t = time_steps(cfg, args.warmup, args.steps)
                .with_context(|| format!("simulator step, critic {critic}, N = {n}"))?;
            emit(&args, &t);
            timings.push(t);
        }
    }
    if args.replicate_steps > 0 {
        let t = time_replicate(args.seed, args.replicate_steps)?;
        emit(&args, &t);
        timings.push(t);
    }
    if !args.json {
        println!("{}", table(&timings));
        if args.replicate_steps > 0 {
            println!("replicate workload: {REPLICATE_DEFINITION}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn emit(args: &BenchCoreArgs, t: &Timing) {
    if args.json {
        println!("{}", t.to_json());
    }
}

fn table(timings: &[Timing]) -> String {
    let mut out = String::from(
        "| workload | critic | N | rounds | seconds | steps/s | us/step | restarts |\n\
         |---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for t in timings {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {:.3} | {:.0} | {:.2} | {} |",
            t.workload,
            t.critic,
            t.n,
            t.rounds,
            t.seconds,
            t.steps_per_s(),
            1e6 / t.steps_per_s(),
            t.restarts
        );
    }
    out
}

/// One round of `sim`, restarting it from scratch when it diverged.
fn step_or_restart(sim: &mut NetworkedSim, model: &Arc<Model>, restarts: &mut u64) -> Result<()> {
    match sim.step() {
        Ok(stats) => {
            black_box(stats);
            Ok(())
        }
        Err(AgentError::Diverged(_)) => {
            *restarts += 1;
            *sim = NetworkedSim::new(model.clone());
            Ok(())
        }
        Err(e) => Err(e).context("the simulator drove an agent out of sequence"),
    }
}

fn time_steps(cfg: RunConfig, warmup: u64, steps: u64) -> Result<Timing> {
    let (n, critic) = (cfg.n, cfg.critic);
    let model = Model::new(cfg).context("invalid run configuration")?;
    let mut sim = NetworkedSim::new(model.clone());
    let mut restarts = 0;
    for _ in 0..warmup {
        step_or_restart(&mut sim, &model, &mut restarts)?;
    }
    restarts = 0;
    let started = Instant::now();
    for _ in 0..steps {
        step_or_restart(&mut sim, &model, &mut restarts)?;
    }
    let seconds = started.elapsed().as_secs_f64();
    black_box(sim.agents());
    Ok(Timing {
        workload: "sim-step",
        critic: critic.to_string(),
        n,
        rounds: steps,
        seconds,
        restarts,
        jobs: Vec::new(),
    })
}

/// The base configuration of `netmarl replicate` with its default flags.
pub fn replicate_base(seed: u64) -> RunConfig {
    RunConfig {
        seed,
        n: 20,
        weights: WeightRule::Metropolis,
        ..RunConfig::default()
    }
}

/// The run configurations of the replicate workload, in job order.
pub fn replicate_configs(seed: u64, steps: u64) -> Vec<RunConfig> {
    let mut spec = ExperimentSpec::paper(replicate_base(seed));
    spec.seeds = 1;
    spec.steps = steps;
    experiment::jobs(&spec)
        .into_iter()
        .filter_map(|job| match job {
            Job::Learn {
                critic,
                algorithm,
                seed,
            } if algorithm.scheme == Scheme::Networked => Some(RunConfig {
                seed,
                critic,
                actor: algorithm.actor,
                ..spec.base.clone()
            }),
            _ => None,
        })
        .collect()
}

fn time_replicate(seed: u64, steps: u64) -> Result<Timing> {
    let configs = replicate_configs(seed, steps);
    let n = configs.first().map(|c| c.n).unwrap_or(0);
    let mut restarts = 0;
    let started = Instant::now();
    for cfg in &configs {
        let model = Model::new(cfg.clone()).context("invalid replicate configuration")?;
        let mut sim = NetworkedSim::new(model.clone());
        for _ in 0..=steps {
            step_or_restart(&mut sim, &model, &mut restarts)?;
        }
        black_box(sim.agents());
    }
    let seconds = started.elapsed().as_secs_f64();
    Ok(Timing {
        workload: "replicate",
        critic: "paper+compat".to_owned(),
        n,
        rounds: configs.len() as u64 * (steps + 1),
        seconds,
        restarts,
        jobs: configs
            .iter()
            .map(|c| format!("{}/{}/{}/{}", c.critic, c.actor, c.weights, c.n))
            .collect(),
    })
}

/// The configuration of the traced run (one N, one critic, a bounded number of rounds).
fn trace_config(args: &BenchCoreArgs) -> Result<RunConfig> {
    let (&[n], &[critic]) = (args.n.as_slice(), args.critic.as_slice()) else {
        bail!("--export-trace needs exactly one --n and one --critic");
    };
    if args.steps == 0 || args.steps > MAX_TRACE_ROUNDS {
        bail!(
            "a trace holds 1..={MAX_TRACE_ROUNDS} rounds (got --steps {})",
            args.steps
        );
    }
    Ok(RunConfig {
        seed: args.seed,
        n,
        critic,
        actor: args.actor,
        weights: args.weights,
        ..RunConfig::default()
    })
}

/// What round `round` of the trace records besides its draws: the graph, the round's
/// statistics and every agent's parameters after it.
fn round_record(
    sim: &NetworkedSim,
    model: &Model,
    round: u64,
    stats: &marl_core::RoundStats,
) -> serde_json::Value {
    let agents = sim.agents();
    let mix_disagreement: Vec<Option<f64>> =
        sim.last_mix().map(|m| m.map(|m| m.disagreement)).collect();
    json!({
        "round": round,
        "edges": model.topology.graph(round).edges(),
        "s": stats.s,
        "mean_reward": stats.mean_reward,
        "disagreement": stats.disagreement,
        "disagreement_max": stats.disagreement_max,
        "mix_disagreement": mix_disagreement,
        "theta": agents.iter().map(|a| a.theta().to_vec()).collect::<Vec<_>>(),
        "w": agents.iter().map(|a| a.w().iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>(),
        "mu": agents.iter().map(|a| a.mu()).collect::<Vec<_>>(),
    })
}

/// Writes the trace of one run: the model, the initial state, and per round the random
/// draws it consumed and its results (see `bench/numpy_sim.py` for the consumer).
///
/// The draws are read from copies of the run's named streams in the order the simulator
/// consumes them (documented in `marl_core::env` and `marl_core::agent`): the plant stream
/// gives `s0`, then per round one `U[0,1)` per agent (reward noise) and `xi ~ N(0,1)`;
/// agent i's exploration stream gives one `N(0,1)` per round (its action's noise, round 0's
/// draw at bootstrap). A misaligned draw would make the replay disagree, so the verifier
/// checks this order too.
fn export_trace(args: &BenchCoreArgs, path: &PathBuf) -> Result<ExitCode> {
    let cfg = trace_config(args)?;
    let (n, critic) = (cfg.n, cfg.critic);
    let model = Model::new(cfg.clone()).context("invalid run configuration")?;
    let mut sim = NetworkedSim::new(model.clone());
    let normal = |rng: &mut StreamRng| policy::sample(0.0, 1.0, rng);
    let mut plant = rng::stream(cfg.seed, Stream::PlantNoise);
    let s0 = normal(&mut plant);
    let mut exploration: Vec<StreamRng> = (0..n)
        .map(|i| rng::stream(cfg.seed, Stream::Exploration(i)))
        .collect();
    let z0: Vec<f64> = exploration.iter_mut().map(normal).collect();
    let mut rounds = Vec::with_capacity(args.steps as usize);
    for round in 0..args.steps {
        let stats = sim
            .step()
            .with_context(|| format!("the traced run stopped in round {round}"))?;
        if round == 0 && stats.s.to_bits() != s0.to_bits() {
            bail!("replayed plant stream disagrees with the simulator's s0");
        }
        let u: Vec<f64> = (0..n).map(|_| plant.random::<f64>()).collect();
        let xi = normal(&mut plant);
        let z: Vec<f64> = exploration.iter_mut().map(normal).collect();
        let mut record = round_record(&sim, &model, round, &stats);
        record["u"] = json!(u);
        record["xi"] = json!(xi);
        record["z"] = json!(z);
        rounds.push(record);
    }
    let trace = json!({
        "format": "netmarl-core-trace/1",
        "config": cfg,
        "k": model.k,
        "env": model.env,
        "s0": s0,
        "z0": z0,
        "rounds": rounds,
    });
    let text = serde_json::to_string(&trace).context("cannot serialise the trace")?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!(
        "trace: {} rounds, critic {critic}, actor {}, weights {}, N = {n}, K = {} -> {}",
        args.steps,
        cfg.actor,
        cfg.weights,
        model.k,
        path.display()
    );
    Ok(ExitCode::SUCCESS)
}
