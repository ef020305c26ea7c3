//! `netmarl replicate --n-sweep 5,10,20,50,100`: the experiment at every N, then the
//! comparison across N (`scaling.json`, `scaling.md`, `fig_scaling_<critic>`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use marl_core::CriticPreset;
use marl_core::experiment::{self, ExperimentSpec, Summary};
use serde::{Deserialize, Serialize};

use super::{ReplicateArgs, cancel_on_ctrl_c, figures, run_experiment, write_json};

/// One algorithm at one N.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Mean final J over the non-diverged seeds.
    pub j_final_mean: f64,
    /// Its seed-to-seed standard deviation.
    pub j_final_std: f64,
    /// Fraction of the seeds whose final J beat `J(theta = 0)`.
    pub improved_fraction: f64,
    /// Fraction of the `J(0) -> J*` gap closed by the mean final J.
    pub gap_closed: f64,
    /// Seeds that diverged.
    pub diverged: usize,
    /// Seeds run.
    pub seeds: usize,
}

/// The experiment at one N.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Number of agents.
    pub n: usize,
    /// The step rule's `kappa` at this N.
    pub kappa: f64,
    /// The critic schedule's offset at this N (t0 up to N = 20).
    pub critic_t0: f64,
    /// The factor of the actor schedule at this N (1 up to N = 20).
    pub actor_factor: f64,
    /// Mean `J(theta = 0)`.
    pub j_zero_mean: f64,
    /// Mean best linear `J*` (direct search).
    pub j_star_mean: f64,
    /// Critic dimension K per critic.
    pub critic_dim: BTreeMap<CriticPreset, usize>,
    /// Per critic, per algorithm name.
    pub cells: BTreeMap<CriticPreset, BTreeMap<String, Cell>>,
    /// Per critic, per actor: `|networked - centralized|` in pooled standard deviations.
    pub separation: BTreeMap<CriticPreset, BTreeMap<String, f64>>,
}

/// `scaling.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scaling {
    /// Seeds per N.
    pub seeds: u64,
    /// Learning steps per run.
    pub steps: u64,
    /// The step rule.
    pub step_rule: String,
    /// One row per N, in the order run.
    pub rows: Vec<Row>,
    /// Wall time of this invocation, seconds (the sizes in `reused` cost nothing here).
    pub wall_s: f64,
    /// The sizes taken from an earlier, finished run instead of run again.
    #[serde(default)]
    pub reused: Vec<usize>,
}

impl Row {
    /// The row of one N's summary.
    pub fn of(summary: &Summary) -> Self {
        let base = &summary.config.base;
        let mut cells = BTreeMap::new();
        let mut separation = BTreeMap::new();
        let mut critic_dim = BTreeMap::new();
        for (&critic, algos) in &summary.presets {
            if let Some(a) = algos.values().next() {
                critic_dim.insert(critic, a.critic_dim);
            }
            let row: BTreeMap<String, Cell> = algos
                .iter()
                .map(|(name, a)| {
                    let cell = Cell {
                        j_final_mean: a.j_final_mean,
                        j_final_std: a.j_final_std,
                        improved_fraction: a.improved_fraction,
                        gap_closed: summary.gap_closed(a),
                        diverged: a.diverged,
                        seeds: a.seeds,
                    };
                    (name.clone(), cell)
                })
                .collect();
            let sep: BTreeMap<String, f64> = algos
                .iter()
                .filter_map(|(name, net)| {
                    let actor = name.strip_prefix("networked-")?;
                    let cen = algos.get(&format!("centralized-{actor}"))?;
                    Some((actor.to_owned(), experiment::separation(net, cen)))
                })
                .collect();
            cells.insert(critic, row);
            separation.insert(critic, sep);
        }
        Self {
            n: base.n,
            kappa: base.step_rule.kappa(base.n),
            critic_t0: base
                .step_rule
                .critic_t0(base.n, base.t0, base.critic_exponent),
            actor_factor: base.step_rule.actor_factor(base.n),
            j_zero_mean: summary.j_zero_mean,
            j_star_mean: summary.j_star_mean,
            critic_dim,
            cells,
            separation,
        }
    }
}

/// Checks the list of N: at least two, distinct, each a valid run size.
fn check_sizes(sizes: &[usize]) -> Result<Vec<usize>> {
    let mut sorted = sizes.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != sizes.len() {
        bail!("--n-sweep lists an N twice: {sizes:?}");
    }
    if sizes.len() < 2 {
        bail!("--n-sweep needs at least two sizes (use --n for one)");
    }
    Ok(sorted)
}

/// The summary in `out` when it is the finished experiment of exactly `spec` (a sweep
/// interrupted or killed after some sizes resumes from them; anything else is rerun).
fn finished(out: &Path, spec: &ExperimentSpec) -> Option<Summary> {
    let bytes = std::fs::read(out.join("summary.json")).ok()?;
    let summary: Summary = serde_json::from_slice(&bytes).ok()?;
    (summary.config == *spec).then_some(summary)
}

/// Runs the sweep.
pub fn run(args: &ReplicateArgs) -> Result<ExitCode> {
    let sizes = check_sizes(&args.n_sweep)?;
    // Every N's spec is validated before anything runs.
    let specs = sizes
        .iter()
        .map(|&n| args.spec(n).with_context(|| format!("N = {n}")))
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let cancelled = cancel_on_ctrl_c()?;
    let pool = args.pool()?;
    let started = Instant::now();
    let mut rows = Vec::new();
    let mut reused = Vec::new();
    for (k, spec) in specs.iter().enumerate() {
        println!(
            "\n== sweep {}/{}: N = {} ({:.0} s so far)",
            k + 1,
            specs.len(),
            spec.base.n,
            started.elapsed().as_secs_f64()
        );
        let out = args.out.join(format!("n{}", spec.base.n));
        if let Some(summary) = finished(&out, spec) {
            println!(
                "reusing {}: it holds this N's finished experiment with the same spec",
                out.display()
            );
            rows.push(Row::of(&summary));
            reused.push(spec.base.n);
            continue;
        }
        match run_experiment(&pool, spec, &out, &cancelled)? {
            Some(summary) => rows.push(Row::of(&summary)),
            None => {
                eprintln!(
                    "sweep interrupted at N = {}: the finished sizes are kept; the same command again resumes from them",
                    spec.base.n
                );
                return Ok(ExitCode::from(130));
            }
        }
    }
    let first = &specs[0];
    let scaling = Scaling {
        seeds: first.seeds,
        steps: first.steps,
        step_rule: first.base.step_rule.to_string(),
        rows,
        wall_s: started.elapsed().as_secs_f64(),
        reused,
    };
    write_json(&args.out.join("scaling.json"), &scaling)?;
    let md = markdown(&scaling);
    std::fs::write(args.out.join("scaling.md"), &md).context("cannot write scaling.md")?;
    let written = figures::write_scaling_figures(&args.out, &scaling)?;
    println!("\n{md}");
    println!(
        "sweep wall time {:.1} s; wrote scaling.json, scaling.md and {} figure files to {}",
        scaling.wall_s,
        written.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `scaling.md`: one table per critic (a line per N and algorithm), then the
/// networked-vs-centralized separations.
pub fn markdown(s: &Scaling) -> String {
    let mut out = String::new();
    out.push_str(&header(s));
    let critics: Vec<CriticPreset> = s
        .rows
        .first()
        .map(|r| r.cells.keys().copied().collect())
        .unwrap_or_default();
    for critic in &critics {
        let _ = writeln!(out, "### critic `{critic}`\n");
        let _ = writeln!(
            out,
            "gap closed = (J − J(0)) / (J* − J(0)) of the mean final J; improved = seeds whose final J beat J(0).\n"
        );
        let _ = writeln!(
            out,
            "| N | κ | critic offset, actor factor | J(θ = 0) | J* | algorithm | J final (mean ± std) | gap closed | improved | diverged | K |"
        );
        let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|");
        for r in &s.rows {
            let Some(cells) = r.cells.get(critic) else {
                continue;
            };
            let k = r.critic_dim.get(critic).copied().unwrap_or(0);
            for (name, c) in cells {
                let _ = writeln!(
                    out,
                    "| {} | {:.2} | {:.0}, {:.3} | {:.4} | {:.4} | {name} | {:.4} ± {:.4} | {:.0}% | {:.0}% | {}/{} | {k} |",
                    r.n,
                    r.kappa,
                    r.critic_t0,
                    r.actor_factor,
                    r.j_zero_mean,
                    r.j_star_mean,
                    c.j_final_mean,
                    c.j_final_std,
                    100.0 * c.gap_closed,
                    100.0 * c.improved_fraction,
                    c.diverged,
                    c.seeds
                );
            }
        }
        separation_table(&mut out, s, *critic);
        let _ = writeln!(out);
    }
    out
}

/// The first line of `scaling.md`, naming the sizes a resumed sweep reused.
fn header(s: &Scaling) -> String {
    let reused = if s.reused.is_empty() {
        String::new()
    } else {
        let ns: Vec<String> = s.reused.iter().map(usize::to_string).collect();
        format!(
            " (N = {} reused from an earlier run: each n<N>/table.md has its own wall time)",
            ns.join(", ")
        )
    };
    format!(
        "## netmarl replicate --n-sweep — {} seeds × {} steps per N, step rule `{}`, wall time {:.0} s{reused}\n\n",
        s.seeds, s.steps, s.step_rule, s.wall_s
    )
}

/// The networked-vs-centralized separations of `critic`, one line per N.
fn separation_table(out: &mut String, s: &Scaling, critic: CriticPreset) {
    let actors: Vec<String> = s
        .rows
        .first()
        .and_then(|r| r.separation.get(&critic))
        .map(|m| m.keys().cloned().collect())
        .unwrap_or_default();
    let _ = writeln!(
        out,
        "\n|networked − centralized| mean final J, in units of their pooled seed-to-seed std:\n"
    );
    let _ = writeln!(out, "| N | {} |", actors.join(" | "));
    let _ = writeln!(out, "|---|{}", "---|".repeat(actors.len()));
    for r in &s.rows {
        let sep = r.separation.get(&critic);
        let cols: Vec<String> = actors
            .iter()
            .map(|a| match sep.and_then(|m| m.get(a)) {
                Some(v) => format!("{v:.2} σ"),
                None => "n/a".into(),
            })
            .collect();
        let _ = writeln!(out, "| {} | {} |", r.n, cols.join(" | "));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_must_be_distinct_and_at_least_two() {
        assert_eq!(check_sizes(&[20, 5]).unwrap(), vec![5, 20]);
        assert!(
            check_sizes(&[5, 5])
                .unwrap_err()
                .to_string()
                .contains("twice")
        );
        assert!(check_sizes(&[5]).unwrap_err().to_string().contains("two"));
    }
}
