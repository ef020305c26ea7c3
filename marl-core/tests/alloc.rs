//! A steady-state round allocates nothing: counted by a counting global allocator
//! (`allocation-counter`, test-only) on the thread that runs the round.

use allocation_counter::measure;
use marl_core::Model;
use marl_core::agent::{Agent, Observation, Received};
use marl_core::config::{ActorKind, CriticPreset, RunConfig, WeightRule};
use marl_core::critic::RoundPoints;
use marl_core::env::Plant;
use marl_core::sim::{CentralizedSim, NetworkedSim};
use marl_core::topology::Graph;
use nalgebra::DVector;

const WARMUP: u64 = 200;
const MEASURED: u64 = 500;

/// Every critic with every actor it allows, under both weight rules.
fn configs(n: usize) -> Vec<RunConfig> {
    let mut out = Vec::new();
    for critic in [CriticPreset::Paper, CriticPreset::Compat] {
        for actor in [ActorKind::Epg, ActorKind::Spg, ActorKind::Natural] {
            for weights in [WeightRule::Uniform, WeightRule::Metropolis] {
                let cfg = RunConfig {
                    n,
                    critic,
                    actor,
                    weights,
                    ..RunConfig::default()
                };
                if cfg.validate().is_ok() {
                    out.push(cfg);
                }
            }
        }
    }
    assert_eq!(
        out.len(),
        10,
        "paper x {{epg, spg}} and compat x 3 actors, 2 rules"
    );
    out
}

#[test]
fn a_simulated_round_allocates_nothing_after_warm_up() {
    for n in [5, 20] {
        for cfg in configs(n) {
            let what = format!("N = {n}, {} / {} / {}", cfg.critic, cfg.actor, cfg.weights);
            let model = Model::new(cfg).unwrap();
            let mut sim = NetworkedSim::new(model.clone());
            let mut central = CentralizedSim::new(model);
            for _ in 0..WARMUP {
                sim.step().unwrap();
                central.step().unwrap();
            }
            let mut rounds = 0;
            let info = measure(|| {
                for _ in 0..MEASURED {
                    sim.step().unwrap();
                    rounds += 1;
                }
            });
            assert_eq!(rounds, MEASURED);
            assert_eq!(info.count_total, 0, "{what}: {info:?} in {MEASURED} rounds");
            let info = measure(|| {
                for _ in 0..MEASURED {
                    central.step().unwrap();
                }
            });
            assert_eq!(info.count_total, 0, "{what}, centralized: {info:?}");
        }
    }
}

#[test]
fn the_counter_sees_an_allocation() {
    // The assertion above could not fail if nothing were counted.
    let info = measure(|| {
        let v = std::hint::black_box(vec![1.0f64; 64]);
        assert_eq!(v.len(), 64);
    });
    assert!(info.count_total >= 1, "{info:?}");
}

/// One agent driven as the agent daemon drives it: its own critic point and graph per
/// round, gossip out, neighbours' vectors in, mix, act. The plant and the neighbours are
/// played by this test; only the agent's calls are counted.
#[test]
fn an_agent_driven_as_the_daemon_drives_it_allocates_nothing_after_warm_up() {
    let n = 8;
    for cfg in configs(n) {
        let what = format!("{} / {} / {}", cfg.critic, cfg.actor, cfg.weights);
        let model = Model::new(cfg).unwrap();
        let me = 3;
        let mut agent = Agent::new(model.clone(), me);
        let mut plant = Plant::new(&model.cfg);
        let mut others: Vec<Agent> = (0..n).map(|i| Agent::new(model.clone(), i)).collect();
        let s0 = plant.state();
        agent.start(s0);
        others.iter_mut().for_each(|a| a.start(s0));
        let mut points = RoundPoints::new(model.cfg.critic, n);
        let mut graph = Graph::default();
        let mut obs = Observation {
            round: 0,
            s: 0.0,
            actions: vec![0.0; n],
            means: vec![0.0; n],
            s_next: 0.0,
        };
        let mut rewards = Vec::with_capacity(n);
        let mut inbox: Vec<(usize, u64, usize, DVector<f64>)> =
            (0..n).map(|j| (j, 0, 0, DVector::zeros(model.k))).collect();
        let mut counted = 0;
        for round in 0..WARMUP + MEASURED {
            // The plant's round (not counted): every agent's action, then the step.
            let mine = agent.act().unwrap();
            for (j, other) in others.iter_mut().enumerate() {
                let a = if j == me { mine } else { other.act().unwrap() };
                obs.actions[j] = a.a;
                obs.means[j] = a.eta;
            }
            obs.round = round;
            (obs.s, obs.s_next) = plant.step_into(&model.env, &obs.actions, &mut rewards);
            let mut step = |count: bool, f: &mut dyn FnMut()| {
                if count && round >= WARMUP {
                    counted += measure(&mut *f).count_total;
                } else {
                    f();
                }
            };
            // The daemon's calls, counted: the round's point and graph, observe, gossip.
            let mut point = None;
            step(true, &mut || {
                point = Some(points.at(&model, round, obs.s, &obs.actions, &obs.means));
                model.topology.graph_into(round, &mut graph);
            });
            let point = point.expect("computed");
            let mut sent = false;
            step(true, &mut || {
                sent = agent
                    .observe(&obs, rewards[me], point.clone(), &graph)
                    .unwrap()
                    .is_some();
            });
            // The neighbours' gossip (not counted: the daemon decodes it from the wire).
            for (j, other) in others.iter_mut().enumerate() {
                if j != me {
                    if let Some(g) = other
                        .observe(&obs, rewards[j], point.clone(), &graph)
                        .unwrap()
                    {
                        inbox[j].1 = g.round;
                        inbox[j].2 = g.degree;
                        inbox[j].3.copy_from(g.wt);
                    }
                }
            }
            drop(point);
            if !sent {
                continue;
            }
            let mut received: Vec<Received<'_>> = Vec::with_capacity(n);
            received.extend(agent.pending_neighbours().iter().map(|&j| Received {
                id: j,
                round: inbox[j].1,
                degree: inbox[j].2,
                wt: &inbox[j].3,
            }));
            step(true, &mut || {
                assert!(agent.mix(&received).is_some());
            });
            for other in others.iter_mut() {
                other.mix(&[]);
            }
        }
        assert!(agent.steps() >= MEASURED, "{what}: the agent learned");
        assert_eq!(counted, 0, "{what}: allocations in {MEASURED} rounds");
    }
}
