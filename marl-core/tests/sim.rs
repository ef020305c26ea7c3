//! Simulator-level tests: determinism, networked vs centralized, faults and recovery.

use marl_core::config::{ActorKind, CriticPreset, RunConfig, TopologySpec, WeightRule};
use marl_core::sim::{CentralizedSim, NetworkedSim};
use marl_core::{Model, RoundStats};
use nalgebra::DVector;

fn cfg(n: usize, critic: CriticPreset, topology: TopologySpec) -> RunConfig {
    RunConfig {
        n,
        critic,
        topology,
        ..RunConfig::default()
    }
}

fn run(sim: &mut NetworkedSim, rounds: u64) -> Vec<RoundStats> {
    (0..rounds)
        .map(|_| sim.step().expect("no divergence"))
        .collect()
}

fn fingerprint(sim: &NetworkedSim) -> Vec<u64> {
    sim.agents()
        .iter()
        .flat_map(|a| {
            a.theta()
                .iter()
                .chain(a.w().iter())
                .chain([a.mu()].iter())
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn same_seed_is_bit_identical_and_different_seeds_differ() {
    for critic in [CriticPreset::Paper, CriticPreset::Compat] {
        let c = cfg(6, critic, TopologySpec::Random);
        let mut a = NetworkedSim::new(Model::new(c.clone()).unwrap());
        let mut b = NetworkedSim::new(Model::new(c.clone()).unwrap());
        let mut d = NetworkedSim::new(Model::new(RunConfig { seed: 99, ..c }).unwrap());
        let (sa, sb, sd) = (run(&mut a, 500), run(&mut b, 500), run(&mut d, 500));
        assert_eq!(fingerprint(&a), fingerprint(&b), "{critic}");
        assert_eq!(sa, sb);
        assert_ne!(fingerprint(&a), fingerprint(&d));
        assert_ne!(
            sa.last().unwrap().mean_reward,
            sd.last().unwrap().mean_reward
        );
    }
}

fn tail_mean(stats: &[RoundStats], from: usize) -> f64 {
    let t = &stats[from..];
    t.iter().map(|s| s.mean_reward).sum::<f64>() / t.len() as f64
}

#[test]
fn networked_mean_return_tracks_the_centralized_one_with_all_links_up() {
    for critic in [CriticPreset::Compat, CriticPreset::Paper] {
        let c = RunConfig {
            weights: WeightRule::Metropolis,
            ..cfg(10, critic, TopologySpec::Random)
        };
        let model = Model::new(c).unwrap();
        let mut net = NetworkedSim::new(model.clone());
        let mut cen = CentralizedSim::new(model);
        let rounds = 20_000;
        let net_stats = run(&mut net, rounds);
        let cen_stats: Vec<RoundStats> = (0..rounds).map(|_| cen.step().unwrap()).collect();
        let (n_tail, c_tail) = (tail_mean(&net_stats, 15_000), tail_mean(&cen_stats, 15_000));
        let start = tail_mean(&cen_stats[..1000], 0);
        eprintln!(
            "{critic}: networked tail {n_tail}, centralized tail {c_tail}, first 1000 rounds {start}"
        );
        // Same noise, same plant: the two averaged returns must agree far more closely than
        // either differs from the start of learning's level variability.
        assert!(
            (n_tail - c_tail).abs() < 0.02 * c_tail.abs().max(1.0),
            "{critic}: networked {n_tail} vs centralized {c_tail} (start {start})"
        );
    }
}

fn cluster_gap(sim: &NetworkedSim, a: &[usize], b: &[usize]) -> f64 {
    let mean = |ids: &[usize]| {
        ids.iter()
            .map(|&i| sim.agents()[i].w().clone())
            .fold(DVector::zeros(sim.model().k), |acc, w| acc + w)
            / ids.len() as f64
    };
    (mean(a) - mean(b)).norm()
}

fn average_gap(sim: &mut NetworkedSim, rounds: u64, a: &[usize], b: &[usize]) -> f64 {
    (0..rounds)
        .map(|_| {
            sim.step().unwrap();
            cluster_gap(sim, a, b)
        })
        .sum::<f64>()
        / rounds as f64
}

#[test]
fn a_cut_link_lets_disagreement_grow_and_the_heal_brings_it_back() {
    // Two 4-cliques joined by the single bridge 3 -- 4.
    let left = [0, 1, 2, 3];
    let right = [4, 5, 6, 7];
    let mut edges = vec![(3, 4)];
    for g in [&left, &right] {
        for x in 0..4 {
            for y in x + 1..4 {
                edges.push((g[x], g[y]));
            }
        }
    }
    let c = cfg(8, CriticPreset::Compat, TopologySpec::Edges(edges));
    let mut sim = NetworkedSim::new(Model::new(c).unwrap());
    run(&mut sim, 3000);
    let before = average_gap(&mut sim, 1000, &left, &right);
    sim.network_mut().cut(3, 4);
    run(&mut sim, 3000);
    let during = average_gap(&mut sim, 1000, &left, &right);
    let lost: usize = (0..10).map(|_| sim.step().unwrap().lost).sum();
    assert_eq!(
        lost, 20,
        "both directions of the bridge are dropped every round"
    );
    sim.network_mut().heal(3, 4);
    run(&mut sim, 3000);
    let after = average_gap(&mut sim, 1000, &left, &right);
    eprintln!("bridge gap: before {before}, during cut {during}, after heal {after}");
    assert!(
        during > 3.0 * before,
        "gap across the cut: before {before}, during {during}"
    );
    assert!(
        after < 1.5 * before,
        "gap after the heal {after} vs before {before}"
    );
}

#[test]
fn a_partition_keeps_each_half_in_consensus() {
    let c = RunConfig {
        actor: ActorKind::Epg,
        ..cfg(8, CriticPreset::Compat, TopologySpec::Full)
    };
    let mut sim = NetworkedSim::new(Model::new(c).unwrap());
    let (left, right) = ([0, 1, 2, 3], [4, 5, 6, 7]);
    run(&mut sim, 3000);
    let spread = |sim: &NetworkedSim, ids: &[usize]| {
        let ws: Vec<&DVector<f64>> = ids.iter().map(|&i| sim.agents()[i].w()).collect();
        marl_core::consensus::disagreement(&ws).0
    };
    let within_before = (spread(&sim, &left) + spread(&sim, &right)) / 2.0;
    let across_before = cluster_gap(&sim, &left, &right);
    sim.network_mut().partition(&[&left, &right], 8);
    run(&mut sim, 4000);
    let within_during = (spread(&sim, &left) + spread(&sim, &right)) / 2.0;
    let across_during = cluster_gap(&sim, &left, &right);
    eprintln!(
        "partition: within {within_before} -> {within_during}, across {across_before} -> {across_during}"
    );
    assert!(
        across_during > 10.0 * across_before,
        "halves drift apart: {across_before} -> {across_during}"
    );
    assert!(
        within_during < 0.1 * across_during,
        "each half stays in consensus: within {within_during}, across {across_during}"
    );
    assert!(
        within_during < 3.0 * within_before.max(1e-9) + 1e-6,
        "within-half spread {within_before} -> {within_during}"
    );
    sim.network_mut().heal_all();
    run(&mut sim, 3000);
    assert!(cluster_gap(&sim, &left, &right) < 0.1 * across_during);
}

#[test]
fn random_message_loss_is_counted_and_the_run_goes_on() {
    let c = cfg(8, CriticPreset::Compat, TopologySpec::Random);
    let mut sim = NetworkedSim::new(Model::new(c).unwrap());
    sim.network_mut().set_drop_probability(0.3);
    let stats = run(&mut sim, 2000);
    let (d, l): (usize, usize) = stats
        .iter()
        .fold((0, 0), |(d, l), s| (d + s.delivered, l + s.lost));
    let p = l as f64 / (d + l) as f64;
    assert!((p - 0.3).abs() < 0.03, "measured loss {p}");
    assert!(
        sim.agents()
            .iter()
            .all(|a| a.w().iter().all(|x| x.is_finite()))
    );
}
