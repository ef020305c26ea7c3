//! `netmarl replicate`: runs the experiment jobs of `marl_core::experiment` on every
//! core, shows progress, stops cleanly on Ctrl-C, and writes the summary, the table and
//! the figures.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use marl_core::config::{CriticPreset, RewardSign, RunConfig, StepRule, TopologySpec, WeightRule};
use marl_core::eval::{EvalSpec, SearchSpec};
use marl_core::experiment::{self, BaselineRecord, ExperimentSpec, Job, RunRecord, Summary};
use rayon::prelude::*;

mod figures;
mod sweep;

/// Arguments of `netmarl replicate`. Defaults are the paper's Section V setup.
#[derive(Debug, Args)]
pub struct ReplicateArgs {
    /// Directory for summary.json, table.md, runs.json and the figures.
    #[arg(long, default_value = "replicate-out")]
    out: PathBuf,
    /// Small version for smoke tests: 4 seeds × 5,000 steps, lighter evaluation.
    #[arg(long)]
    quick: bool,
    /// Critic presets to compare.
    #[arg(long, value_delimiter = ',', default_value = "paper,compat")]
    critic: Vec<CriticPreset>,
    /// Number of seeds (environments); default 20 (4 with --quick).
    #[arg(long)]
    seeds: Option<u64>,
    /// Learning steps per run; default 50,000 (5,000 with --quick).
    #[arg(long)]
    steps: Option<u64>,
    /// First run seed; the seeds are seed..seed+seeds.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of agents.
    #[arg(long, default_value_t = 20)]
    n: usize,
    /// Run the experiment at each of these N instead (`5,10,20,50,100`): every N's
    /// results go to `<out>/n<N>/`, and `scaling.json`, `scaling.md` and one
    /// `fig_scaling_<critic>` figure per critic compare them across N.
    #[arg(long, value_delimiter = ',', conflicts_with = "n")]
    n_sweep: Vec<usize>,
    /// Consensus weights: metropolis (the paper's doubly stochastic choice) or uniform.
    #[arg(long, default_value = "metropolis")]
    weights: WeightRule,
    /// Intended graph: random (the paper's, connectivity ratio 4/N), full, ring, or `0-1,1-2,...`.
    #[arg(long, default_value = "random")]
    topology: TopologySpec,
    /// Reward sign: cost (regulate the state) or paper-literal.
    #[arg(long, default_value = "cost")]
    reward: RewardSign,
    /// Stepsize offset t0 in (t + t0)^-x; 1 is the paper's literal schedule.
    #[arg(long, default_value_t = 1000.0)]
    t0: f64,
    /// How the stepsizes scale with N: scaled (the default: actor ÷ κ, critic offset
    /// t0·κ^(1/x), κ = max(1, N/20)) or paper.
    #[arg(long, default_value_t = StepRule::Scaled)]
    step_rule: StepRule,
    /// Plant coefficient phi.
    #[arg(long, default_value_t = 0.9)]
    phi: f64,
    /// Exploration standard deviation.
    #[arg(long, default_value_t = 0.1)]
    sigma: f64,
    /// Worker threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

impl ReplicateArgs {
    /// The worker pool (`--threads`, default every core).
    fn pool(&self) -> Result<rayon::ThreadPool> {
        let mut b = rayon::ThreadPoolBuilder::new();
        if let Some(t) = self.threads {
            b = b.num_threads(t);
        }
        b.build().context("cannot start worker threads")
    }

    /// The experiment these flags describe at `n` agents, validated.
    fn spec(&self, n: usize) -> Result<ExperimentSpec> {
        let base = RunConfig {
            seed: self.seed,
            n,
            phi: self.phi,
            sigma: self.sigma,
            reward: self.reward,
            weights: self.weights,
            topology: self.topology.clone(),
            t0: self.t0,
            step_rule: self.step_rule,
            ..RunConfig::default()
        };
        base.validate().context("invalid run configuration")?;
        if self.critic.is_empty() {
            bail!("--critic needs at least one preset");
        }
        let mut spec = ExperimentSpec::paper(base);
        let mut critics = self.critic.clone();
        critics.sort();
        critics.dedup();
        spec.critics = critics;
        if self.quick {
            spec.seeds = 4;
            spec.steps = 5_000;
            spec.eval = EvalSpec {
                rollouts: 8,
                steps: 1000,
                burn_in: 100,
            };
            spec.search = SearchSpec {
                iterations: 100,
                ..SearchSpec::default()
            };
            spec.curve_points = 100;
        }
        if let Some(s) = self.seeds {
            spec.seeds = s;
        }
        if let Some(s) = self.steps {
            spec.steps = s;
        }
        if spec.seeds == 0 || spec.steps < 10 {
            bail!(
                "need at least 1 seed and 10 steps (got {} seeds, {} steps)",
                spec.seeds,
                spec.steps
            );
        }
        Ok(spec)
    }
}

enum Done {
    Baseline(BaselineRecord),
    Run(Box<RunRecord>),
}

/// Runs the experiment (or, with `--n-sweep`, one experiment per N).
pub fn run(args: ReplicateArgs) -> Result<ExitCode> {
    if !args.n_sweep.is_empty() {
        return sweep::run(&args);
    }
    let spec = args.spec(args.n)?;
    let cancelled = cancel_on_ctrl_c()?;
    let pool = args.pool()?;
    Ok(match run_experiment(&pool, &spec, &args.out, &cancelled)? {
        Some(_) => ExitCode::SUCCESS,
        None => ExitCode::from(130),
    })
}

/// Runs the jobs of `spec` on `pool` and writes their results into `out`; `None` (and
/// nothing written) when an interrupt cut a job short.
fn run_experiment(
    pool: &rayon::ThreadPool,
    spec: &ExperimentSpec,
    out: &Path,
    cancelled: &AtomicBool,
) -> Result<Option<Summary>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let jobs = experiment::jobs(spec);
    print_header(spec, &jobs, out);
    let started = Instant::now();
    let results = pool.install(|| Progress::new(spec, &jobs, started).run_all(&jobs, cancelled));
    let wall = started.elapsed();
    if cancelled.load(Ordering::SeqCst) || results.iter().any(Option::is_none) {
        let done = results.iter().filter(|r| r.is_some()).count();
        eprintln!(
            "interrupted after {:.1} s: {done} of {} jobs finished; nothing written for {}",
            wall.as_secs_f64(),
            jobs.len(),
            out.display()
        );
        return Ok(None);
    }
    write_results(out, spec, results, wall.as_secs_f64()).map(Some)
}

/// The first Ctrl-C asks every run to stop after its current chunk; a second one exits.
fn cancel_on_ctrl_c() -> Result<Arc<AtomicBool>> {
    let cancelled = Arc::new(AtomicBool::new(false));
    let c = cancelled.clone();
    ctrlc::set_handler(move || {
        if c.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "\ninterrupt: stopping after the current chunk of every run (Ctrl-C again to abort now)"
        );
    })
    .context("cannot install the Ctrl-C handler")?;
    Ok(cancelled)
}

/// What one step of a rollout (the J evaluation's, the direct search's) costs, in steps
/// of a learning run at the same N, so that the progress bar's ETA holds. Measured on one
/// thread from `replicate --steps 10` (searches and evaluations only) against a full run:
/// a learning step at N = 20 averages ~5.6 µs over the ten algorithms, a search step
/// ~0.43 µs (0.077 of a learning step), an evaluation step ~0.32 µs (0.058). With both
/// cores busy a learning step slows more than a search step (they share the L3), and on
/// the default two-core run 0.10 kept the bar within 4.1 points of the elapsed time
/// throughout where 0.08 left it 6.3 points behind. With the kernels' AVX2 form the bar
/// strays up to 9.5 points on the 30 s default run, and no constant weights fitted to
/// those runs do better than 6.9 (docs/PERFORMANCE.md, "Progress").
const SEARCH_STEP: f64 = 0.10;
const EVAL_STEP: f64 = 0.06;

/// A J evaluation, in learning steps.
fn eval_cost(spec: &ExperimentSpec) -> u64 {
    let e = spec.eval;
    (e.rollouts as f64 * (e.burn_in + e.steps) as f64 * EVAL_STEP) as u64
}

/// A baseline job (the direct search and two evaluations), in learning steps.
fn baseline_cost(spec: &ExperimentSpec) -> u64 {
    let s = spec.search;
    let search = (s.iterations + 1) as f64 * s.rollouts as f64 * (s.burn_in + s.steps) as f64;
    (search * SEARCH_STEP) as u64 + 2 * eval_cost(spec)
}

fn learn_jobs(jobs: &[Job]) -> u64 {
    jobs.iter()
        .filter(|j| matches!(j, Job::Learn { .. }))
        .count() as u64
}

/// The two header lines (the second one is printed once the interrupt handler is
/// installed and work starts: tests wait for it).
fn print_header(spec: &ExperimentSpec, jobs: &[Job], out: &Path) {
    let critics: Vec<String> = spec.critics.iter().map(|c| c.to_string()).collect();
    println!(
        "netmarl replicate: seed {} (seeds {}..{}), N = {}, {} steps, critics {}, reward {}, weights {}, topology {}, t0 = {}, {}",
        spec.base.seed,
        spec.base.seed,
        spec.base.seed + spec.seeds - 1,
        spec.base.n,
        spec.steps,
        critics.join(","),
        spec.base.reward,
        spec.base.weights,
        spec.base.topology,
        spec.base.t0,
        step_rule_text(&spec.base),
    );
    println!(
        "{} learning runs + {} baseline searches -> {}",
        learn_jobs(jobs),
        spec.seeds,
        out.display()
    );
}

/// The rule and what it does at the run's N: ``step rule `scaled` (critic offset 11894, actor x0.200)``.
pub fn step_rule_text(c: &RunConfig) -> String {
    let r = c.step_rule;
    format!(
        "step rule `{r}` (critic offset {:.0}, actor x{:.3})",
        r.critic_t0(c.n, c.t0, c.critic_exponent),
        r.actor_factor(c.n)
    )
}

/// The progress bar, or one log line per finished job when there is no terminal.
struct Progress<'a> {
    spec: &'a ExperimentSpec,
    bar: ProgressBar,
    started: Instant,
    finished: AtomicUsize,
    job_count: usize,
    /// No terminal (the bar is hidden): one line per finished job instead.
    log_lines: bool,
}

impl<'a> Progress<'a> {
    fn new(spec: &'a ExperimentSpec, jobs: &[Job], started: Instant) -> Self {
        let total =
            learn_jobs(jobs) * (spec.steps + eval_cost(spec)) + spec.seeds * baseline_cost(spec);
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {percent:>3}% eta {eta} {msg}",
            )
            .expect("static template")
            .progress_chars("=> "),
        );
        Self {
            spec,
            log_lines: bar.is_hidden(),
            bar,
            started,
            finished: AtomicUsize::new(0),
            job_count: jobs.len(),
        }
    }

    /// Every job on the pool; `None` for a job cut short by `cancelled`.
    fn run_all(&self, jobs: &[Job], cancelled: &AtomicBool) -> Vec<Option<Done>> {
        // One job per task (`with_max_len(1)`): a core that runs out of work takes the next
        // job, never waits on a batch of long ones queued behind another core's.
        let results = jobs
            .par_iter()
            .with_max_len(1)
            .map(|job| {
                if cancelled.load(Ordering::SeqCst) {
                    return None;
                }
                self.run_one(*job, cancelled)
            })
            .collect();
        self.bar.finish_and_clear();
        results
    }

    fn run_one(&self, job: Job, cancelled: &AtomicBool) -> Option<Done> {
        let spec = self.spec;
        match job {
            Job::Baseline { seed } => {
                let rec = experiment::run_baseline(spec, seed);
                self.bar.inc(baseline_cost(spec));
                self.done(format!(
                    "baseline seed {seed}: J(0) = {:.4}, J* = {:.4}",
                    rec.j_zero, rec.j_star
                ));
                Some(Done::Baseline(rec))
            }
            Job::Learn {
                critic,
                algorithm,
                seed,
            } => {
                let is_cancelled = || cancelled.load(Ordering::SeqCst);
                let mut tick = |k| self.bar.inc(k);
                let rec = experiment::run_learning(
                    spec,
                    critic,
                    algorithm,
                    seed,
                    &is_cancelled,
                    &mut tick,
                )?;
                let what = match rec.diverged_at {
                    Some(t) => format!(
                        "{critic}/{} seed {seed}: diverged at step {t}",
                        algorithm.name()
                    ),
                    None => format!(
                        "{critic}/{} seed {seed}: J = {:.4}",
                        algorithm.name(),
                        rec.j_final
                    ),
                };
                self.bar.inc(eval_cost(spec));
                self.bar.set_message(what.clone());
                self.done(what);
                Some(Done::Run(Box::new(rec)))
            }
        }
    }

    fn done(&self, what: String) {
        let k = self.finished.fetch_add(1, Ordering::SeqCst) + 1;
        if self.log_lines {
            eprintln!(
                "[{k}/{} jobs, {:.0} s] {what}",
                self.job_count,
                self.started.elapsed().as_secs_f64()
            );
        }
    }
}

/// summary.json, runs.json, table.md and the figures; prints the table.
fn write_results(
    out: &Path,
    spec: &ExperimentSpec,
    results: Vec<Option<Done>>,
    wall_s: f64,
) -> Result<Summary> {
    let (mut baselines, mut runs) = (Vec::new(), Vec::new());
    for r in results.into_iter().flatten() {
        match r {
            Done::Baseline(b) => baselines.push(b),
            Done::Run(r) => runs.push(*r),
        }
    }
    let summary = experiment::summarize(spec, &baselines, &runs);
    let table = table(&summary, wall_s);
    write_json(&out.join("summary.json"), &summary)?;
    write_json(
        &out.join("runs.json"),
        &serde_json::json!({ "baselines": baselines, "runs": runs }),
    )?;
    std::fs::write(out.join("table.md"), &table).context("cannot write table.md")?;
    let figures = figures::write_figures(out, &summary, &runs)?;
    println!("{table}");
    println!(
        "wall time {wall_s:.1} s; wrote summary.json, runs.json, table.md and {} figure files to {}",
        figures.len(),
        out.display()
    );
    Ok(summary)
}

/// Writes JSON through a temporary file and a rename, so a crash never leaves half a file.
fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(value).context("serialising results")?;
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot rename into {}", path.display()))
}

fn fmt_pm(mean: f64, std: f64) -> String {
    if mean.is_nan() {
        "n/a".into()
    } else {
        format!("{mean:.4} ± {std:.4}")
    }
}

/// The markdown table of the numbers.
pub fn table(s: &Summary, wall_s: f64) -> String {
    let c = &s.config;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "## netmarl replicate — seed {}, {} seeds × {} steps, N = {}, reward `{}`, weights `{}`, topology `{}`, t0 = {}, {}\n",
        s.seed,
        c.seeds,
        c.steps,
        c.base.n,
        c.base.reward,
        c.base.weights,
        c.base.topology,
        c.base.t0,
        step_rule_text(&c.base)
    );
    let _ = writeln!(
        out,
        "J(θ = 0) mean: {:.4}; best linear policy J* (direct search) mean: {:.4}; wall time {:.1} s\n",
        s.j_zero_mean, s.j_star_mean, wall_s
    );
    for (preset, algos) in &s.presets {
        let k = algos.values().next().map(|a| a.critic_dim).unwrap_or(0);
        let _ = writeln!(out, "### critic `{preset}` (K = {k})\n");
        let _ = writeln!(
            out,
            "| algorithm | J final (mean ± std) | tail reward (mean ± std) | improved over J(0) | diverged | disagreement final |"
        );
        let _ = writeln!(out, "|---|---|---|---|---|---|");
        for (name, a) in algos {
            let _ = writeln!(
                out,
                "| {name} | {} | {} | {:.0}% | {}/{} | {:.3e} |",
                fmt_pm(a.j_final_mean, a.j_final_std),
                fmt_pm(a.tail_reward_mean, a.tail_reward_std),
                100.0 * a.improved_fraction,
                a.diverged,
                a.seeds,
                a.disagreement_final
            );
        }
        let _ = writeln!(out);
    }
    out
}
