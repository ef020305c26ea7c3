//! PlantCore driven by scripted agents on simulated time equals stepping
//! `marl_core::env::Plant` directly with the same joint actions, bit for bit.

use std::time::Duration;

use env_sim::{Command, Event, PlantCore};
use marl_core::RunConfig;
use marl_core::env::{Environment, Plant};
use protocol::{ActionMsg, PROTOCOL_VERSION, PlantMsg, RunSpec, Timing};
use runtime::{Core, Input};

const N: usize = 4;
const ROUNDS: u64 = 300;

fn spec() -> RunSpec {
    RunSpec {
        v: PROTOCOL_VERSION,
        run: "harness".into(),
        config: RunConfig {
            n: N,
            seed: 11,
            ..RunConfig::default()
        },
        timing: Timing {
            gossip_deadline_ms: 40,
            action_deadline_ms: 25,
            period_ms: 0,
            start_timeout_ms: 500,
            deadlines: protocol::Deadlines::Fixed,
        },
        checkpoint_every: 50,
    }
}

/// Agent `i`'s scripted action in round `k` at state `s` (a feedback law, so a wrong
/// state anywhere changes every later action).
fn scripted(k: u64, i: usize, s: f64) -> (f64, f64) {
    let eta = -0.3 * s + 0.05 * (i as f64 - 1.5);
    (eta + 0.01 * ((k * 7 + i as u64) % 5) as f64, eta)
}

/// What one round looked like from outside: `(s, joint action, means, rewards, s_next)`.
type Round = (f64, Vec<f64>, Vec<f64>, Vec<f64>, f64);

/// Drives the core: every agent answers the Prompt/Step it saw, except where `skip` says
/// so (then the plant's deadline fires).
fn through_the_core(skip: impl Fn(u64, usize) -> bool) -> Vec<Round> {
    let mut core = PlantCore::new(&spec(), Some(ROUNDS), None).unwrap();
    let mut now = Duration::ZERO;
    let mut out = Vec::new();
    let feed = |core: &mut PlantCore, now: Duration, input, out: &mut Vec<Command>| {
        core.handle(now, input, out);
    };
    feed(&mut core, now, Input::Event(Event::Start), &mut out);
    for agent in 0..N {
        feed(
            &mut core,
            now,
            Input::Event(Event::Alive { agent, up: true }),
            &mut out,
        );
        feed(
            &mut core,
            now,
            Input::Event(Event::Ready { agent, up: true }),
            &mut out,
        );
    }
    let mut rounds = Vec::new();
    let mut rewards = Vec::new();
    let mut finished = false;
    let mut s = None;
    while !finished {
        // The round asked for (Prompt, or the Step just out) and its state.
        for c in out.drain(..) {
            match c {
                Command::Plant(PlantMsg::Prompt { round, s: s0, .. }) => s = Some((round, s0)),
                Command::Plant(PlantMsg::Step {
                    round,
                    s: s_k,
                    actions,
                    means,
                    s_next,
                    ..
                }) => {
                    assert_eq!(rewards.len(), N, "every reward before Step {round}");
                    rounds.push((s_k, actions, means, std::mem::take(&mut rewards), s_next));
                    s = Some((round + 1, s_next));
                }
                Command::Reward(r) => {
                    assert_eq!(r.agent, rewards.len());
                    rewards.push(r.reward);
                }
                Command::Finished => finished = true,
                _ => {}
            }
        }
        if finished {
            break;
        }
        let (k, sk) = s.expect("a round was asked for");
        now += Duration::from_millis(1);
        let answering: Vec<usize> = (0..N).filter(|&i| !skip(k, i)).collect();
        for &agent in &answering {
            let (a, eta) = scripted(k, agent, sk);
            let msg = ActionMsg {
                v: PROTOCOL_VERSION,
                round: k,
                agent,
                a,
                eta,
                degree: N - 1,
                heard: N - 1,
            };
            feed(&mut core, now, Input::Event(Event::Action(msg)), &mut out);
        }
        if answering.len() < N {
            now = core.wake_at().expect("the action deadline is armed");
            feed(&mut core, now, Input::Timer, &mut out);
        }
    }
    rounds
}

/// The same rounds on the plant alone.
fn directly(skip: impl Fn(u64, usize) -> bool) -> Vec<Round> {
    let cfg = spec().config;
    let env = Environment::draw(&cfg);
    let mut plant = Plant::new(&cfg);
    // A live agent's missing action is its last one held (0 before its first).
    let mut held = [(0.0, 0.0); N];
    (0..ROUNDS)
        .map(|k| {
            let s = plant.state();
            for i in (0..N).filter(|&i| !skip(k, i)) {
                held[i] = scripted(k, i, s);
            }
            let (actions, means): (Vec<f64>, Vec<f64>) = held.iter().copied().unzip();
            let step = plant.step(&env, &actions);
            (step.s, actions, means, step.rewards, step.s_next)
        })
        .collect()
}

fn bits(r: &Round) -> (u64, Vec<u64>, Vec<u64>, Vec<u64>, u64) {
    let v = |xs: &[f64]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    (r.0.to_bits(), v(&r.1), v(&r.2), v(&r.3), r.4.to_bits())
}

fn check(skip: impl Fn(u64, usize) -> bool + Copy) {
    let core = through_the_core(skip);
    let plant = directly(skip);
    assert_eq!(core.len(), ROUNDS as usize);
    for (k, (a, b)) in core.iter().zip(&plant).enumerate() {
        assert_eq!(bits(a), bits(b), "round {k}: core {a:?} vs plant {b:?}");
    }
}

#[test]
fn the_core_equals_the_plant_bit_for_bit() {
    check(|_, _| false);
}

#[test]
fn the_core_equals_the_plant_with_a_live_agents_missing_action_held() {
    // About one action in six missing, some rounds with several agents out.
    check(|k, i| (k * 31 + i as u64 * 17) % 6 == 0 || (k % 50 == 7 && i != 0));
}
