//! Criterion benchmarks: one networked-simulator step at N = 5, 20, 100 for both critic
//! presets, the replicate experiment as a whole (a reduced size, every job kind), and the
//! RBF exponential against the one it replaced (`wide`'s degree-13 polynomial).
//!
//! Run with `cargo bench -p marl-core`; CI runs `cargo bench -p marl-core -- --test`
//! (each benchmark once) so they cannot rot.

// criterion's macros generate undocumented public functions.
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use marl_core::config::{CriticPreset, RunConfig};
use marl_core::eval::{EvalSpec, SearchSpec};
use marl_core::experiment::{self, ExperimentSpec, Job};
use marl_core::{Model, NetworkedSim};

fn simulator_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("networked_sim_step");
    for critic in [CriticPreset::Paper, CriticPreset::Compat] {
        for n in [5, 20, 100] {
            let model = Model::new(RunConfig {
                n,
                critic,
                ..RunConfig::default()
            })
            .expect("valid");
            let mut sim = NetworkedSim::new(model.clone());
            for _ in 0..100 {
                sim.step().expect("warm-up");
            }
            // The paper critic can diverge at large N (its a'E(s)a feature grows like N^2):
            // a diverged run restarts, so the benchmark always measures real steps.
            group.bench_with_input(BenchmarkId::new(critic.to_string(), n), &n, |b, _| {
                b.iter(|| match sim.step() {
                    Ok(stats) => black_box(stats.mean_reward),
                    Err(_) => {
                        sim = NetworkedSim::new(model.clone());
                        0.0
                    }
                })
            });
        }
    }
    group.finish();
}

fn replicate_whole(c: &mut Criterion) {
    let mut spec = ExperimentSpec::paper(RunConfig::default());
    spec.seeds = 1;
    spec.steps = 2000;
    spec.eval = EvalSpec {
        rollouts: 2,
        steps: 500,
        burn_in: 50,
    };
    spec.search = SearchSpec {
        iterations: 10,
        ..SearchSpec::default()
    };
    let mut group = c.benchmark_group("replicate");
    group.sample_size(10);
    group.bench_function("1 seed x 2000 steps, both critics, all algorithms", |b| {
        b.iter(|| {
            for job in experiment::jobs(&spec) {
                match job {
                    Job::Baseline { seed } => {
                        black_box(experiment::run_baseline(&spec, seed));
                    }
                    Job::Learn {
                        critic,
                        algorithm,
                        seed,
                    } => {
                        black_box(experiment::run_learning(
                            &spec,
                            critic,
                            algorithm,
                            seed,
                            &|| false,
                            &mut |_| {},
                        ));
                    }
                }
            }
        })
    });
    group.finish();
}

/// The paper critic's E(s) at N = 100: 5,050 RBF arguments, exponentiated four lanes at
/// a time by marl-core's table-driven `exp` and by `wide`'s polynomial `exp`.
fn exponential(c: &mut Criterion) {
    let args: Vec<f64> = (0..5050)
        .map(|k| -5.0 * ((k as f64 * 0.37) % 3.0).powi(2))
        .collect();
    let mut group = c.benchmark_group("exp of 5050 RBF arguments");
    group.bench_function("marl-core (table, degree 4)", |b| {
        let mut xs = args.clone();
        b.iter(|| {
            xs.copy_from_slice(&args);
            marl_core::features::exp_in_place(black_box(&mut xs));
            black_box(xs[17])
        })
    });
    group.bench_function("wide f64x4::exp (degree 13)", |b| {
        let mut xs = args.clone();
        b.iter(|| {
            xs.copy_from_slice(&args);
            for x in black_box(&mut xs).chunks_exact_mut(4) {
                let e = wide::f64x4::from([x[0], x[1], x[2], x[3]]).exp().to_array();
                x.copy_from_slice(&e);
            }
            black_box(xs[17])
        })
    });
    group.finish();
}

criterion_group!(benches, simulator_step, replicate_whole, exponential);
criterion_main!(benches);
