//! The whole system as its cores: env-sim's `PlantCore` and N agent-daemon `AgentCore`s on
//! an in-memory network with simulated time, no socket, no thread, no sleep (the raft-rs
//! way of testing a protocol). Every message goes through the same encode and validating
//! decode as on zenoh; each hop takes a fixed simulated latency; a seeded fault plan drops
//! messages, kills and restores cores from their checkpoints.
//!
//! - fault-free, the run equals marl-core's simulator bit for bit (uniform and metropolis);
//! - under loss of every kind of per-round message the run keeps going, each round bounded
//!   by the deadlines on the simulated clock, and the losses show in the counters;
//! - an agent killed and restored from its checkpoint rejoins and learns again;
//! - a plant restarted from its checkpoint prompts at the checkpointed round and state,
//!   and every agent starts a new chain there.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::sync::Arc;
use std::time::Duration;

use agent_daemon::{AgentCore, Restored};
use env_sim::core::{Event as PlantEvent, PlantCheckpoint, PlantCore};
use marl_core::{Agent, AgentSnapshot, Model, NetworkedSim, RunConfig, TopologySpec, WeightRule};
use protocol::wire::{self, Window};
use protocol::{Deadlines, PROTOCOL_VERSION, RunSpec, Timing};
use rand::{Rng, SeedableRng};
use runtime::{Core, Input};

/// One hop on the simulated network.
const HOP: Duration = Duration::from_micros(100);

/// Accepts any round: the cores judge rounds themselves.
const ANY_ROUND: Window = Window {
    now: 0,
    behind: 0,
    ahead: u64::MAX,
};

/// Who a message is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Node {
    Plant,
    Agent(usize),
}

/// A message in flight, as bytes where it crosses the wire in the real system.
#[derive(Debug)]
enum Wire {
    ToPlant(PlantEvent),
    ToAgent(agent_daemon::Event),
}

/// What may go wrong, drawn from a seeded stream.
#[derive(Clone, Copy, Debug, Default)]
struct Faults {
    /// Probability that a per-round message (Step, reward, gossip, action) is lost.
    loss: f64,
    /// Only messages to or from this agent are lost (all, if `None`).
    lossy: Option<usize>,
    /// Probability that a per-round message arrives [`LATE_BY`] late instead.
    late: f64,
    /// Each per-round message takes up to this much longer than a hop, drawn uniformly:
    /// delays that spread, as on a host whose cores are all busy.
    jitter: Duration,
}

/// How late a late message arrives: past every adaptive wait, within the fixed deadlines.
const LATE_BY: Duration = Duration::from_millis(120);

struct System {
    spec: RunSpec,
    model: Arc<Model>,
    plant: PlantCore,
    agents: Vec<Option<AgentCore>>,
    /// Each agent's newest checkpoint (as the executor would have saved it).
    agent_ckpt: Vec<Option<(u64, AgentSnapshot)>>,
    plant_ckpt: Option<PlantCheckpoint>,
    /// (deliver at, sequence number) → message; the sequence keeps FIFO order per time.
    queue: BinaryHeap<Reverse<(Duration, u64, Node, usize)>>,
    payloads: Vec<Option<Wire>>,
    seq: u64,
    now: Duration,
    faults: Faults,
    rng: rand_chacha::ChaCha8Rng,
    /// Per-round messages lost by the fault plan.
    lost: u64,
    /// Every Prompt the plant sent: (round, state).
    prompts: Vec<(u64, f64)>,
    finished: bool,
}

impl System {
    fn new(cfg: RunConfig, rounds: u64, faults: Faults) -> Self {
        Self::with_timing(cfg, rounds, faults, Timing::default())
    }

    fn with_timing(cfg: RunConfig, rounds: u64, faults: Faults, timing: Timing) -> Self {
        let spec = RunSpec {
            v: PROTOCOL_VERSION,
            run: "cores".into(),
            config: cfg.clone(),
            timing,
            checkpoint_every: 25,
        };
        let model = Model::new(cfg.clone()).unwrap();
        let agents = (0..cfg.n)
            .map(|i| {
                let agent = Agent::new(model.clone(), i);
                Some(AgentCore::new(agent, &spec, None, Duration::ZERO))
            })
            .collect();
        let mut sys = Self {
            plant: PlantCore::new(&spec, Some(rounds), None).unwrap(),
            spec,
            model,
            agents,
            agent_ckpt: vec![None; cfg.n],
            plant_ckpt: None,
            queue: BinaryHeap::new(),
            payloads: Vec::new(),
            seq: 0,
            now: Duration::ZERO,
            faults,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed),
            lost: 0,
            prompts: Vec::new(),
            finished: false,
        };
        // Liveliness: every agent sees every agent, the plant sees them alive and ready
        // only once they declare readiness.
        for to in 0..sys.n() {
            for agent in 0..sys.n() {
                sys.send_agent(
                    Node::Plant,
                    to,
                    agent_daemon::Event::Alive { agent, up: true },
                    false,
                );
            }
        }
        for agent in 0..sys.n() {
            sys.send_plant(Node::Plant, PlantEvent::Alive { agent, up: true }, false);
        }
        sys.send_plant(Node::Plant, PlantEvent::Start, false);
        sys
    }

    fn n(&self) -> usize {
        self.agents.len()
    }

    /// Queues `msg` from `from` to `to`; a `droppable` (per-round) one meets the fault plan.
    fn push(&mut self, from: Node, to: Node, msg: Wire, droppable: bool) {
        let f = self.faults;
        let exposed = f
            .lossy
            .is_none_or(|x| from == Node::Agent(x) || to == Node::Agent(x));
        if droppable && exposed && f.loss > 0.0 && self.rng.random_bool(f.loss) {
            self.lost += 1;
            return;
        }
        let mut at = self.now + HOP;
        if droppable && f.late > 0.0 && self.rng.random_bool(f.late) {
            at += LATE_BY;
        }
        if droppable && !f.jitter.is_zero() {
            at += f.jitter.mul_f64(self.rng.random::<f64>());
        }
        let id = self.payloads.len();
        self.payloads.push(Some(msg));
        self.seq += 1;
        self.queue.push(Reverse((at, self.seq, to, id)));
    }

    fn send_plant(&mut self, from: Node, ev: PlantEvent, droppable: bool) {
        self.push(from, Node::Plant, Wire::ToPlant(ev), droppable);
    }

    fn send_agent(&mut self, from: Node, to: usize, ev: agent_daemon::Event, droppable: bool) {
        self.push(from, Node::Agent(to), Wire::ToAgent(ev), droppable);
    }

    /// Carries out the plant's commands: what crosses the wire is encoded and decoded
    /// through protocol's validating decode path, as the real runtime does.
    fn plant_commands(&mut self, out: Vec<env_sim::core::Command>) {
        use env_sim::core::Command as C;
        for c in out {
            match c {
                C::Plant(msg) => {
                    if let protocol::PlantMsg::Prompt { round, s, .. } = msg {
                        self.prompts.push((round, s));
                    }
                    let bytes = protocol::encode_round(&msg);
                    for i in 0..self.n() {
                        let msg = wire::decode_plant(&bytes, self.n()).expect("valid plant");
                        self.send_agent(Node::Plant, i, agent_daemon::Event::Plant(msg), true);
                    }
                }
                C::Reward(r) => {
                    let bytes = protocol::encode_round(&r);
                    let msg = wire::decode_reward(&bytes, r.agent, r.agent).expect("valid");
                    self.send_agent(Node::Plant, r.agent, agent_daemon::Event::Reward(msg), true);
                }
                C::Checkpoint(ck) => self.plant_ckpt = Some(*ck),
                C::Finished => self.finished = true,
                C::Status(_) | C::Reply { .. } | C::View(_) | C::ActionWait(_) | C::Log(_) => {}
            }
        }
    }

    fn agent_commands(&mut self, from: usize, out: Vec<agent_daemon::Command>) {
        use agent_daemon::Command as C;
        for c in out {
            match c {
                C::Action(a) => {
                    let bytes = protocol::encode_round(&a);
                    let msg = wire::decode_action(&bytes, from, self.n(), ANY_ROUND).unwrap();
                    self.send_plant(Node::Agent(from), PlantEvent::Action(msg), true);
                }
                C::Gossip { to, payload } => {
                    let (n, k) = (self.n(), self.model.k);
                    let msg = wire::decode_gossip(&payload, from, to, to, n, k, ANY_ROUND)
                        .expect("valid gossip");
                    self.send_agent(
                        Node::Agent(from),
                        to,
                        agent_daemon::Event::Gossip(msg),
                        true,
                    );
                }
                C::DeclareReady => {
                    self.send_plant(
                        Node::Agent(from),
                        PlantEvent::Ready {
                            agent: from,
                            up: true,
                        },
                        false,
                    );
                }
                C::Checkpoint { round, snapshot } => {
                    self.agent_ckpt[from] = Some((round, *snapshot));
                }
                C::Fail(e) => panic!("agent {from} failed: {e}"),
                C::Telemetry(_) | C::View(_) | C::Log(..) => {}
            }
        }
    }

    fn deliver(&mut self, to: Node, msg: Wire) {
        let mut out = Vec::new();
        match (to, msg) {
            (Node::Plant, Wire::ToPlant(ev)) => {
                let mut pout = Vec::new();
                self.plant.handle(self.now, Input::Event(ev), &mut pout);
                self.plant_commands(pout);
            }
            (Node::Agent(i), Wire::ToAgent(ev)) => {
                // A killed agent receives nothing.
                if let Some(core) = self.agents[i].as_mut() {
                    core.handle(self.now, Input::Event(ev), &mut out);
                    self.agent_commands(i, out);
                }
            }
            _ => unreachable!("messages are addressed by kind"),
        }
    }

    /// The earliest armed deadline of any core.
    fn next_timer(&self) -> Option<Duration> {
        let agents = self.agents.iter().flatten().filter_map(Core::wake_at);
        agents.chain(self.plant.wake_at()).min()
    }

    /// Advances to the next message or deadline (messages first at equal times, as the
    /// runtime's loop does) and handles it. Returns false when nothing is left.
    fn tick(&mut self) -> bool {
        let next_msg = self.queue.peek().map(|Reverse((at, ..))| *at);
        let timer = self.next_timer();
        let message_first = match (next_msg, timer) {
            (Some(m), Some(t)) => m <= t,
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (None, None) => return false,
        };
        if message_first {
            let Reverse((at, _, to, id)) = self.queue.pop().expect("peeked");
            self.now = self.now.max(at);
            let msg = self.payloads[id].take().expect("delivered once");
            self.deliver(to, msg);
        } else {
            self.now = self.now.max(timer.expect("no message, so a timer"));
            self.fire_timers();
        }
        true
    }

    /// Hands `Input::Timer` to every core whose deadline has come.
    fn fire_timers(&mut self) {
        if self.plant.wake_at().is_some_and(|w| w <= self.now) {
            let mut out = Vec::new();
            self.plant.handle(self.now, Input::Timer, &mut out);
            self.plant_commands(out);
        }
        for i in 0..self.n() {
            let due = self.agents[i]
                .as_ref()
                .and_then(Core::wake_at)
                .is_some_and(|w| w <= self.now);
            if due {
                let mut out = Vec::new();
                let core = self.agents[i].as_mut().expect("due implies alive");
                core.handle(self.now, Input::Timer, &mut out);
                self.agent_commands(i, out);
            }
        }
    }

    /// Runs until the plant reports its round limit (bounded by `max_events`).
    fn run_to_end(&mut self, max_events: usize) {
        for _ in 0..max_events {
            if self.finished || !self.tick() {
                break;
            }
        }
        assert!(
            self.finished,
            "the plant finished its rounds by {:?}",
            self.now
        );
        // Let the last Step's round finish in every agent (gossip, mix, act).
        let until = self.now + Duration::from_millis(self.spec.timing.gossip_deadline_ms) * 2;
        while self.now < until && self.tick() {}
    }

    /// Runs until the plant has applied `round` rounds of this incarnation.
    fn run_until_round(&mut self, round: u64, max_events: usize) {
        for _ in 0..max_events {
            if self.plant.view().round >= round {
                return;
            }
            assert!(self.tick(), "stalled before round {round}");
        }
        panic!("round {round} not reached within {max_events} events");
    }

    fn kill_agent(&mut self, i: usize) {
        self.agents[i] = None;
        for to in 0..self.n() {
            self.send_agent(
                Node::Plant,
                to,
                agent_daemon::Event::Alive {
                    agent: i,
                    up: false,
                },
                false,
            );
        }
        self.send_plant(
            Node::Plant,
            PlantEvent::Alive {
                agent: i,
                up: false,
            },
            false,
        );
    }

    fn restore_agent(&mut self, i: usize) -> u64 {
        let (round, snapshot) = self.agent_ckpt[i].clone().expect("a checkpoint was saved");
        let agent = Agent::restore(self.model.clone(), snapshot).unwrap();
        let restored = Restored {
            round,
            from_previous: false,
        };
        self.agents[i] = Some(AgentCore::new(agent, &self.spec, Some(restored), self.now));
        for agent in 0..self.n() {
            self.send_agent(
                Node::Plant,
                i,
                agent_daemon::Event::Alive { agent, up: true },
                false,
            );
        }
        for to in 0..self.n() {
            let up = agent_daemon::Event::Alive { agent: i, up: true };
            self.send_agent(Node::Plant, to, up, false);
        }
        self.send_plant(Node::Plant, PlantEvent::Alive { agent: i, up: true }, false);
        round
    }

    fn agent(&self, i: usize) -> &AgentCore {
        self.agents[i].as_ref().expect("alive")
    }
}

fn bits(xs: impl IntoIterator<Item = f64>) -> Vec<u64> {
    xs.into_iter().map(f64::to_bits).collect()
}

fn config(n: usize, weights: WeightRule) -> RunConfig {
    RunConfig {
        n,
        weights,
        topology: TopologySpec::Random,
        ..RunConfig::default()
    }
}

#[test]
fn plant_and_agent_cores_equal_the_simulator_bit_for_bit() {
    let rounds = 300;
    for weights in [WeightRule::Uniform, WeightRule::Metropolis] {
        let cfg = config(6, weights);
        let mut sys = System::new(cfg.clone(), rounds, Faults::default());
        sys.run_to_end(1_000_000);
        assert_eq!(sys.plant.view().rounds_run, rounds);
        assert_eq!(sys.plant.view().missing_actions, 0, "{weights:?}");
        let mut sim = NetworkedSim::new(Model::new(cfg).unwrap());
        for _ in 0..rounds {
            sim.step().unwrap();
        }
        for (i, expected) in sim.agents().iter().enumerate() {
            let core = sys.agent(i);
            let v = core.view();
            assert_eq!(v.counters.gossip_timeouts, 0, "{weights:?} agent {i}");
            assert_eq!(v.steps, expected.steps(), "{weights:?} agent {i}");
            let got = core.agent();
            assert_eq!(
                bits(got.theta().iter().copied()),
                bits(expected.theta().iter().copied())
            );
            assert_eq!(
                bits(got.w().iter().copied()),
                bits(expected.w().iter().copied())
            );
            assert_eq!(
                got.mu().to_bits(),
                expected.mu().to_bits(),
                "{weights:?} agent {i}"
            );
        }
        // The run took what three hops a round take on the simulated clock: no deadline ran.
        assert!(sys.now < HOP * 4 * (rounds as u32 + 10), "{:?}", sys.now);
    }
}

#[test]
fn loss_of_every_kind_of_message_costs_deadlines_never_a_stall() {
    let rounds = 400;
    let cfg = config(6, WeightRule::Metropolis);
    let faults = Faults {
        loss: 0.02,
        ..Faults::default()
    };
    let mut sys = System::with_timing(cfg, rounds, faults, fixed());
    sys.run_to_end(2_000_000);
    let timing = &sys.spec.timing;
    let v = sys.plant.view();
    assert_eq!(v.rounds_run, rounds);
    assert!(sys.lost > 0);
    assert!(
        v.missing_actions > 0,
        "lost Steps, rewards and actions leave actions missing"
    );
    // Each round waits at most one action deadline on the simulated clock.
    let per_round = Duration::from_millis(timing.action_deadline_ms) + HOP * 4;
    assert!(sys.now <= per_round * (rounds as u32 + 2), "{:?}", sys.now);
    let timeouts: u64 = (0..sys.n())
        .map(|i| sys.agent(i).view().counters.gossip_timeouts)
        .sum();
    assert!(timeouts > 0, "lost gossip ends a wait at its deadline");
    for i in 0..sys.n() {
        let a = sys.agent(i);
        assert!(
            a.view().steps > rounds / 2,
            "agent {i} kept learning: {}",
            a.view().steps
        );
        assert!(a.agent().w().iter().all(|x| x.is_finite()));
    }
}

#[test]
fn a_killed_agent_rejoins_from_its_checkpoint_and_learns_again() {
    let cfg = config(5, WeightRule::Uniform);
    let mut sys = System::new(cfg, 400, Faults::default());
    sys.run_until_round(120, 1_000_000);
    sys.kill_agent(2);
    sys.run_until_round(160, 1_000_000);
    let checkpoint_round = sys.restore_agent(2);
    assert!(
        checkpoint_round >= 100,
        "checkpoint every 25 rounds: {checkpoint_round}"
    );
    let steps_at_restore = sys.agent(2).view().steps;
    sys.run_to_end(2_000_000);
    let v = sys.agent(2).view();
    // A restored agent holds no transition: its first Step starts a new chain, the next
    // one completes a transition, and it acts in every round to the end.
    assert!(v.round >= 400, "agent 2 acted to the end: {}", v.round);
    assert!(
        v.steps > steps_at_restore + 100,
        "{} after {}",
        v.steps,
        steps_at_restore
    );
    assert_eq!(v.restored.map(|r| r.0), Some(checkpoint_round));
    // While it was gone the plant read its actuator as 0.
    assert!(
        sys.plant
            .view()
            .missing_by_agent
            .get(&2)
            .copied()
            .unwrap_or(0)
            > 0
    );
}

#[test]
fn a_restarted_plant_prompts_at_its_checkpoint_and_every_agent_starts_there() {
    let cfg = config(4, WeightRule::Metropolis);
    let mut sys = System::new(cfg, 100, Faults::default());
    sys.run_until_round(80, 1_000_000);
    // The plant dies; what it left is its last periodic checkpoint.
    let ck = sys
        .plant_ckpt
        .clone()
        .expect("the plant checkpoints every 25 rounds");
    let (ck_round, ck_state) = (ck.round, ck.plant.state());
    assert!((50..=80).contains(&ck_round), "{ck_round}");
    sys.queue.clear();
    sys.plant = PlantCore::new(&sys.spec, Some(100), Some(ck)).unwrap();
    for agent in 0..sys.n() {
        sys.send_plant(Node::Plant, PlantEvent::Alive { agent, up: true }, false);
        sys.send_plant(Node::Plant, PlantEvent::Ready { agent, up: true }, false);
    }
    sys.send_plant(Node::Plant, PlantEvent::Start, false);
    sys.run_until_round(ck_round + 1, 1_000_000);
    assert_eq!(sys.plant.view().restored_round, Some(ck_round));
    for i in 0..sys.n() {
        let v = sys.agent(i).view();
        assert!(
            v.counters.resyncs >= 1,
            "agent {i} started a new chain at the Prompt"
        );
    }
    assert_eq!(
        sys.prompts.last(),
        Some(&(ck_round, ck_state)),
        "{:?}",
        sys.prompts
    );
    assert_eq!(sys.prompts.len(), 2, "round 0, then the restart");
    sys.run_to_end(1_000_000);
    assert_eq!(sys.plant.view().rounds_run, 100);
    assert_eq!(sys.plant.view().missing_actions, 0);
}

/// The configured deadlines, waited out in full.
fn fixed() -> Timing {
    Timing {
        deadlines: protocol::Deadlines::Fixed,
        ..Timing::default()
    }
}

/// Issue 13 on the cores: 20 % loss on every message to or from agent 0. With waits that
/// follow the network the run keeps a pace close to the fault-free one, agent 0's edges
/// show as missing, and the other agents mix each other every round; with fixed deadlines
/// the same faults cost full deadlines. Simulated time, so the comparison is exact.
#[test]
fn one_lossy_agent_is_missing_edges_not_the_pace_of_the_run() {
    let rounds = 400;
    let run = |timing: Timing, faults: Faults| {
        let mut sys =
            System::with_timing(config(6, WeightRule::Metropolis), rounds, faults, timing);
        sys.run_to_end(5_000_000);
        sys
    };
    let lossy = Faults {
        loss: 0.2,
        lossy: Some(0),
        ..Faults::default()
    };
    let clean = run(Timing::default(), Faults::default());
    let adaptive = run(Timing::default(), lossy);
    let fixed = run(fixed(), lossy);
    let secs = |s: &System| s.now.as_secs_f64();
    eprintln!(
        "simulated time for {rounds} rounds: fault-free {:.2} s, 20 % loss on agent 0 with adaptive waits {:.2} s, with fixed deadlines {:.2} s",
        secs(&clean),
        secs(&adaptive),
        secs(&fixed)
    );
    assert!(adaptive.lost > 0 && fixed.lost > 0);
    // Each lossy edge's first miss costs a clean floor once; after that a miss costs a
    // few milliseconds, against a full deadline each time when fixed.
    assert!(
        secs(&adaptive) * 10.0 < secs(&fixed),
        "adaptive waits cut the cost of loss"
    );
    assert!(
        secs(&adaptive) < secs(&clean) + 5.0,
        "{} vs {}",
        secs(&adaptive),
        secs(&clean)
    );
    for i in 1..6 {
        let v = adaptive.agent(i).view();
        let e0 = v.edges[&0];
        assert!(e0.missing > 0, "agent {i} misses agent 0's gossip: {e0:?}");
        assert!(e0.wait_ms < 50.0, "and waits little for it now: {e0:?}");
        for j in (1..6).filter(|&j| j != i) {
            let e = v.edges[&j];
            assert_eq!(e.missing, 0, "agent {i} heard agent {j} every round: {e:?}");
            assert!(e.delivered > 0);
        }
    }
}

/// Late messages (past every adaptive wait) are counted as late on their edge and in the
/// plant's record, and never used: every critic stays finite and the run goes on.
#[test]
fn late_messages_are_counted_per_edge_and_never_used() {
    let faults = Faults {
        loss: 0.0,
        late: 0.05,
        ..Faults::default()
    };
    let mut sys = System::new(config(5, WeightRule::Uniform), 300, faults);
    sys.run_to_end(5_000_000);
    let late: u64 = (0..sys.n())
        .map(|i| {
            sys.agent(i)
                .view()
                .edges
                .values()
                .map(|e| e.late)
                .sum::<u64>()
        })
        .sum();
    let missing: u64 = (0..sys.n())
        .map(|i| {
            sys.agent(i)
                .view()
                .edges
                .values()
                .map(|e| e.missing)
                .sum::<u64>()
        })
        .sum();
    let plant_late: u64 = sys.plant.view().actions.values().map(|e| e.late).sum();
    eprintln!("late gossip {late}, missing gossip {missing}, late actions {plant_late}");
    assert!(
        late > 0 && missing >= late,
        "a late message was missing when its round closed"
    );
    assert!(plant_late > 0);
    for i in 0..sys.n() {
        let a = sys.agent(i);
        let mixed: u64 = a.view().mixed_from.values().sum();
        let delivered: u64 = a.view().edges.values().map(|e| e.delivered).sum();
        assert_eq!(
            mixed, delivered,
            "agent {i} mixed exactly what came in time"
        );
        assert!(a.agent().w().iter().all(|x| x.is_finite()));
    }
}

/// Sums every agent's per-neighbour gossip counters: (delivered, missing, late).
fn edge_totals(sys: &System) -> (u64, u64, u64) {
    let mut t = (0, 0, 0);
    for i in 0..sys.n() {
        for e in sys.agent(i).view().edges.values() {
            t = (t.0 + e.delivered, t.1 + e.missing, t.2 + e.late);
        }
    }
    t
}

/// Issue 14 on the cores: links that deliver everything, but with delays that spread over
/// tens of milliseconds (22 containers on two cores delivered gossip that way, and lost
/// 11 to 50 % of it to closed rounds). A burst of loss first marks every record; once the
/// loss ends, under `--deadlines loaded` the waits come back to what the delays need, so
/// the run mixes every message again: a message late within the clean floor is evidence
/// of a slow link, not of a lossy one.
#[test]
fn spread_delays_cost_no_messages_once_a_loss_burst_ends_under_loaded_deadlines() {
    let after_burst = |deadlines| {
        let faults = Faults {
            loss: 0.2,
            jitter: Duration::from_millis(20),
            ..Faults::default()
        };
        // Every pair every round: each record sees a message a round.
        let cfg = RunConfig {
            topology: TopologySpec::Full,
            ..config(6, WeightRule::Metropolis)
        };
        let timing = Timing {
            deadlines,
            ..Timing::default()
        };
        let mut sys = System::with_timing(cfg, 1_000, faults, timing);
        sys.run_until_round(200, 5_000_000);
        let burst = edge_totals(&sys);
        assert!(
            burst.1 > 0 && burst.2 > 0,
            "the burst cost messages: {burst:?}"
        );
        sys.faults.loss = 0.0;
        // Settling: a record is clean again after PROBATION messages without a loss.
        sys.run_until_round(400, 5_000_000);
        let before = edge_totals(&sys);
        sys.run_to_end(5_000_000);
        let after = edge_totals(&sys);
        let d = (after.0 - before.0, after.1 - before.1, after.2 - before.2);
        eprintln!(
            "{deadlines}: after the burst (rounds 400 to the end) delivered {}, missing {}, late {}; during it {burst:?}",
            d.0, d.1, d.2
        );
        d
    };
    // For the record: under `adaptive` (where a late message marks the record) most of
    // them miss (2,073 delivered, 7,322 missing, 6,706 of those late when measured): every
    // record stays marked, each wait at the p90 of what came within it, which falls.
    after_burst(Deadlines::Adaptive);
    let (delivered, missing, late) = after_burst(Deadlines::Loaded);
    // At most the chaos suite's 1 %: a round can still close before a message that a
    // neighbour sent late (it finished its own previous round first).
    assert!(delivered > 0);
    assert!(
        (missing + late) * 100 <= delivered,
        "a link that loses nothing keeps its messages: {delivered} delivered, {missing} missing, {late} late"
    );
}
