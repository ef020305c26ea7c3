//! N agent cores and an in-memory plant on simulated time, no network: a fault-free run
//! equals marl-core's simulator bit for bit, and a lost gossip message takes the
//! deadline path without stopping the run.
//!
//! The plant does what env-sim does with `marl_core::env::Plant`: a `Prompt` at `s_0`,
//! then per round the actions of the round (a missing one reads 0, its mean 0), one
//! plant step, each agent's reward, then the `Step`. Gossip goes to the intended
//! neighbour it is addressed to, decoded by protocol's decode path.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use agent_daemon::{AgentCore, AgentView, Command, Event};
use marl_core::env::Plant;
use marl_core::{Agent, Model, NetworkedSim, RunConfig, WeightRule};
use protocol::wire::{self, Window};
use protocol::{ActionMsg, PROTOCOL_VERSION, PlantMsg, RewardMsg, RunSpec, Timing};
use runtime::{Core, Input};

const ANY_ROUND: Window = Window {
    now: 0,
    behind: 0,
    ahead: u64::MAX,
};

/// What to do with the gossip message that is number `index` of the run.
type Fault = Box<dyn FnMut(usize, usize, usize) -> bool>;

struct Harness {
    model: Arc<Model>,
    cores: Vec<AgentCore>,
    plant: Plant,
    /// The round whose actions the plant collects.
    round: u64,
    actions: BTreeMap<usize, ActionMsg>,
    /// Deliveries in flight, in order: (to, event).
    wire: VecDeque<(usize, Event)>,
    now: Duration,
    gossip_sent: usize,
    /// Whether to deliver gossip message number `i` from `from` to `to`.
    delivers: Fault,
}

impl Harness {
    fn new(cfg: RunConfig, delivers: Fault) -> Self {
        let spec = RunSpec {
            v: PROTOCOL_VERSION,
            run: "h".into(),
            config: cfg.clone(),
            timing: Timing::default(),
            checkpoint_every: 50,
        };
        let model = Model::new(cfg.clone()).unwrap();
        let cores = (0..cfg.n)
            .map(|i| AgentCore::new(Agent::new(model.clone(), i), &spec, None, Duration::ZERO))
            .collect();
        let mut h = Self {
            model,
            cores,
            plant: Plant::new(&cfg),
            round: 0,
            actions: BTreeMap::new(),
            wire: VecDeque::new(),
            now: Duration::ZERO,
            gossip_sent: 0,
            delivers,
        };
        for to in 0..cfg.n {
            for agent in 0..cfg.n {
                h.wire.push_back((to, Event::Alive { agent, up: true }));
            }
        }
        h.settle();
        assert!(h.cores.iter().all(AgentCore::is_ready));
        h.broadcast(PlantMsg::Prompt {
            v: PROTOCOL_VERSION,
            round: 0,
            s: h.plant.state(),
        });
        h
    }

    fn n(&self) -> usize {
        self.cores.len()
    }

    fn broadcast(&mut self, msg: PlantMsg) {
        for to in 0..self.n() {
            self.wire.push_back((to, Event::Plant(msg.clone())));
        }
    }

    fn carry_out(&mut self, from: usize, out: Vec<Command>) {
        for command in out {
            match command {
                // The plant's window: only the round it collects.
                Command::Action(a) if a.round == self.round => {
                    self.actions.insert(a.agent, a);
                }
                Command::Gossip { to, payload } => {
                    let index = self.gossip_sent;
                    self.gossip_sent += 1;
                    if (self.delivers)(index, from, to) {
                        let k = self.model.k;
                        let msg =
                            wire::decode_gossip(&payload, from, to, to, self.n(), k, ANY_ROUND)
                                .expect("a well-formed message");
                        self.wire.push_back((to, Event::Gossip(msg)));
                    }
                }
                Command::Fail(e) => panic!("agent {from} failed: {e}"),
                _ => {}
            }
        }
    }

    /// Delivers everything in flight, then every deadline that comes due, until the
    /// cores have nothing left to do.
    fn settle(&mut self) {
        loop {
            while let Some((to, ev)) = self.wire.pop_front() {
                let mut out = Vec::new();
                self.cores[to].handle(self.now, Input::Event(ev), &mut out);
                self.carry_out(to, out);
            }
            if self.actions.len() == self.n() {
                return;
            }
            let Some(next) = self.cores.iter().filter_map(Core::wake_at).min() else {
                return;
            };
            self.now = self.now.max(next);
            for i in 0..self.n() {
                if self.cores[i].wake_at().is_some_and(|t| t <= self.now) {
                    let mut out = Vec::new();
                    self.cores[i].handle(self.now, Input::Timer, &mut out);
                    self.carry_out(i, out);
                }
            }
        }
    }

    /// One plant round, as env-sim runs it.
    fn step(&mut self) {
        self.settle();
        let n = self.n();
        let mut actions = vec![0.0; n];
        let mut means = vec![0.0; n];
        let mut missing = Vec::new();
        for i in 0..n {
            match self.actions.get(&i) {
                Some(a) => (actions[i], means[i]) = (a.a, a.eta),
                None => missing.push(i),
            }
        }
        assert!(
            missing.is_empty(),
            "round {}: missing {missing:?}",
            self.round
        );
        self.actions.clear();
        let out = self.plant.step(&self.model.env, &actions);
        let round = self.round;
        self.round += 1;
        for (i, &reward) in out.rewards.iter().enumerate() {
            let msg = RewardMsg {
                v: PROTOCOL_VERSION,
                round,
                agent: i,
                reward,
            };
            self.wire.push_back((i, Event::Reward(msg)));
        }
        self.broadcast(PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round,
            s: out.s,
            actions,
            means,
            s_next: out.s_next,
            missing,
        });
        // A millisecond per round on the simulated clock.
        self.now += Duration::from_millis(1);
    }

    fn run(&mut self, rounds: u64) {
        for _ in 0..rounds {
            self.step();
        }
        self.settle();
    }
}

fn bits(xs: impl IntoIterator<Item = f64>) -> Vec<u64> {
    xs.into_iter().map(f64::to_bits).collect()
}

fn config(weights: WeightRule) -> RunConfig {
    RunConfig {
        n: 5,
        weights,
        ..RunConfig::default()
    }
}

#[test]
fn cores_on_an_in_memory_network_equal_the_simulator_bit_for_bit() {
    let rounds = 300;
    for weights in [WeightRule::Uniform, WeightRule::Metropolis] {
        let cfg = config(weights);
        let mut h = Harness::new(cfg.clone(), Box::new(|_, _, _| true));
        h.run(rounds);
        let mut sim = NetworkedSim::new(Model::new(cfg).unwrap());
        for _ in 0..rounds {
            sim.step().unwrap();
        }
        for (i, (core, agent)) in h.cores.iter().zip(sim.agents()).enumerate() {
            let v: &AgentView = core.view();
            assert_eq!(v.round, rounds, "{weights:?} agent {i}");
            assert_eq!(v.steps, rounds - 1, "{weights:?} agent {i}");
            assert_eq!(v.counters.gossip_timeouts, 0, "{weights:?} agent {i}");
            assert_eq!(bits(v.theta.clone()), bits(agent.theta().iter().copied()));
            assert_eq!(bits(v.w.clone()), bits(agent.w().iter().copied()));
            assert_eq!(
                v.mu.to_bits(),
                agent.mu().to_bits(),
                "{weights:?} agent {i}"
            );
            let mine = core.agent();
            assert_eq!(
                bits(mine.w().iter().copied()),
                bits(agent.w().iter().copied())
            );
        }
        assert!(h.gossip_sent > 0);
    }
}

#[test]
fn a_lost_gossip_message_takes_the_deadline_path_and_the_run_completes() {
    let rounds = 200;
    let cfg = config(WeightRule::Metropolis);
    let lost = std::rc::Rc::new(std::cell::Cell::new(None));
    let seen = lost.clone();
    let mut h = Harness::new(
        cfg.clone(),
        Box::new(move |index, from, to| {
            // Drop message 40 of the run (a round past the start).
            if index == 40 {
                seen.set(Some((from, to)));
                return false;
            }
            true
        }),
    );
    h.run(rounds);
    let (from, to) = lost.get().expect("message 40 was sent");
    // The receiver waited for the lost message as long as the sender's clean record
    // justified (adaptive deadlines, the default): the clean floor, well inside the
    // configured gossip deadline, on the simulated clock.
    let deadline = Duration::from_millis(Timing::default().gossip_deadline_ms);
    assert!(
        h.now >= runtime::deadline::FLOOR_CLEAN && h.now < deadline,
        "the wait ran on the simulated clock: {:?}",
        h.now
    );
    for (i, core) in h.cores.iter().enumerate() {
        let v = core.view();
        assert_eq!(v.round, rounds, "agent {i} kept going");
        let expected = u64::from(i == to);
        assert_eq!(
            v.counters.gossip_timeouts, expected,
            "agent {i} (lost {from} -> {to})"
        );
    }
    // The receiver mixed without it, so it now differs from the fault-free run.
    let mut sim = NetworkedSim::new(Model::new(cfg).unwrap());
    for _ in 0..rounds {
        sim.step().unwrap();
    }
    assert_ne!(
        bits(h.cores[to].agent().w().iter().copied()),
        bits(sim.agents()[to].w().iter().copied())
    );
}
