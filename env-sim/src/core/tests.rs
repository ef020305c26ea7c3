//! PlantCore on simulated time: every branch of the round protocol, no socket, no sleep.

use super::*;
use marl_core::RunConfig;

const N: usize = 3;
const DEADLINE_MS: u64 = 100;
const START_TIMEOUT_MS: u64 = 1000;

fn ms(x: u64) -> Duration {
    Duration::from_millis(x)
}

fn spec(n: usize) -> RunSpec {
    RunSpec {
        v: PROTOCOL_VERSION,
        run: "t".into(),
        config: RunConfig {
            n,
            seed: 7,
            ..RunConfig::default()
        },
        timing: Timing {
            gossip_deadline_ms: 40,
            action_deadline_ms: DEADLINE_MS,
            period_ms: 0,
            start_timeout_ms: START_TIMEOUT_MS,
            // The protocol's branches with fixed waits; adaptive ones have their own tests.
            deadlines: protocol::Deadlines::Fixed,
        },
        checkpoint_every: 10,
    }
}

/// A deterministic action of `agent` for `round`.
fn action(round: u64, agent: usize) -> ActionMsg {
    let a = 0.01 * (agent as f64 + 1.0) * ((round % 7) as f64 - 3.0);
    ActionMsg {
        v: PROTOCOL_VERSION,
        round,
        agent,
        a,
        eta: a / 2.0,
        degree: N - 1,
        heard: (N - 1).min(agent),
    }
}

/// A core and the simulated time it is driven at.
struct Sim {
    core: PlantCore,
    now: Duration,
}

impl Sim {
    fn new(spec: &RunSpec, rounds: Option<u64>, restored: Option<PlantCheckpoint>) -> Self {
        Self {
            core: PlantCore::new(spec, rounds, restored).unwrap(),
            now: Duration::ZERO,
        }
    }

    /// Started with every agent of the run ready and alive (the Prompt is out).
    fn started(spec: &RunSpec) -> Self {
        let mut sim = Self::new(spec, None, None);
        sim.start_all();
        sim
    }

    fn start_all(&mut self) -> Vec<Command> {
        let n = self.core.n;
        let mut out = self.ev(Event::Start);
        for agent in 0..n {
            out.extend(self.ev(Event::Alive { agent, up: true }));
        }
        for agent in 0..n {
            out.extend(self.ev(Event::Ready { agent, up: true }));
        }
        assert_eq!(prompts(&out).len(), 1, "{out:?}");
        out
    }

    fn input(&mut self, input: Input<Event>) -> Vec<Command> {
        let mut out = Vec::new();
        self.core.handle(self.now, input, &mut out);
        out
    }

    fn ev(&mut self, ev: Event) -> Vec<Command> {
        self.input(Input::Event(ev))
    }

    /// Moves time to `at` and delivers the timer (as the runtime does once it is due).
    fn timer_at(&mut self, at: Duration) -> Vec<Command> {
        self.now = at;
        self.input(Input::Timer)
    }

    /// Moves time to the armed deadline and delivers the timer.
    fn fire(&mut self) -> Vec<Command> {
        let at = self.core.wake_at().expect("a deadline is armed");
        assert!(at >= self.now, "the armed time is not in the past");
        self.timer_at(at)
    }

    fn round(&self) -> u64 {
        self.core.view().round
    }

    /// The actions of the open round from `agents`.
    fn answer(&mut self, agents: &[usize]) -> Vec<Command> {
        let round = self.round();
        agents
            .iter()
            .flat_map(|&i| self.ev(Event::Action(action(round, i))))
            .collect()
    }

    /// One round answered by every agent.
    fn full_round(&mut self) -> Vec<Command> {
        let all: Vec<usize> = (0..self.core.n).collect();
        let out = self.answer(&all);
        assert_eq!(steps(&out).len(), 1, "{out:?}");
        out
    }

    fn control(&mut self, id: u64, command: protocol::Command) -> (ControlReply, Vec<Command>) {
        let out = self.ev(Event::Control { id, command });
        let replies: Vec<_> = out
            .iter()
            .filter_map(|c| match c {
                Command::Reply { id: got, reply } => Some((*got, reply.clone())),
                _ => None,
            })
            .collect();
        assert_eq!(replies.len(), 1, "one reply: {out:?}");
        assert_eq!(replies[0].0, id);
        (replies[0].1.clone(), out)
    }
}

fn prompts(out: &[Command]) -> Vec<(u64, f64)> {
    out.iter()
        .filter_map(|c| match c {
            Command::Plant(PlantMsg::Prompt { round, s, .. }) => Some((*round, *s)),
            _ => None,
        })
        .collect()
}

/// `(round, s, actions, means, s_next, missing)` of every Step.
type Step = (u64, f64, Vec<f64>, Vec<f64>, f64, Vec<usize>);

fn steps(out: &[Command]) -> Vec<Step> {
    out.iter()
        .filter_map(|c| match c {
            Command::Plant(PlantMsg::Step {
                round,
                s,
                actions,
                means,
                s_next,
                missing,
                ..
            }) => Some((
                *round,
                *s,
                actions.clone(),
                means.clone(),
                *s_next,
                missing.clone(),
            )),
            _ => None,
        })
        .collect()
}

fn checkpoints(out: &[Command]) -> Vec<PlantCheckpoint> {
    out.iter()
        .filter_map(|c| match c {
            Command::Checkpoint(ck) => Some((**ck).clone()),
            _ => None,
        })
        .collect()
}

fn statuses(out: &[Command]) -> Vec<PlantStatusMsg> {
    out.iter()
        .filter_map(|c| match c {
            Command::Status(s) => Some(s.clone()),
            _ => None,
        })
        .collect()
}

fn logs(out: &[Command]) -> Vec<LogLine> {
    out.iter()
        .filter_map(|c| match c {
            Command::Log(l) => Some(l.clone()),
            _ => None,
        })
        .collect()
}

fn last_view(out: &[Command]) -> Option<PlantSnapshot> {
    out.iter().rev().find_map(|c| match c {
        Command::View(v) => Some((**v).clone()),
        _ => None,
    })
}

#[test]
fn starts_with_a_prompt_once_every_agent_is_ready() {
    let spec = spec(N);
    let mut sim = Sim::new(&spec, None, None);
    assert_eq!(sim.core.wake_at(), None, "idle until the runtime is set up");
    for agent in 0..N - 1 {
        assert!(prompts(&sim.ev(Event::Ready { agent, up: true })).is_empty());
    }
    let out = sim.ev(Event::Start);
    assert!(prompts(&out).is_empty(), "{out:?}");
    assert_eq!(sim.core.wake_at(), Some(ms(START_TIMEOUT_MS)));
    // A readiness token that goes away does not count.
    sim.ev(Event::Ready {
        agent: 0,
        up: false,
    });
    sim.ev(Event::Ready {
        agent: N - 1,
        up: true,
    });
    assert_eq!(sim.core.phase(), Phase::Waiting { start_by: ms(1000) });
    sim.now = ms(30);
    let out = sim.ev(Event::Ready { agent: 0, up: true });
    let fresh = Plant::new(&spec.config);
    assert_eq!(prompts(&out), [(0, fresh.state())]);
    assert!(logs(&out).contains(&LogLine::Starting {
        ready: N,
        n: N,
        round: 0
    }));
    let Phase::Collecting(c) = sim.core.phase() else {
        panic!("collecting after the Prompt: {:?}", sim.core.phase());
    };
    assert_eq!((c.round, c.started, c.deadline), (0, ms(30), ms(130)));
}

#[test]
fn the_start_timeout_starts_with_fewer_agents_ready() {
    let mut sim = Sim::new(&spec(N), None, None);
    sim.now = ms(5);
    sim.ev(Event::Start);
    sim.ev(Event::Ready { agent: 1, up: true });
    // A timer delivered early changes nothing.
    assert!(prompts(&sim.timer_at(ms(1004))).is_empty());
    let out = sim.fire();
    assert_eq!(sim.now, ms(1005));
    assert_eq!(prompts(&out).len(), 1);
    assert!(logs(&out).contains(&LogLine::Starting {
        ready: 1,
        n: N,
        round: 0
    }));
}

#[test]
fn actions_heard_before_the_start_answer_no_prompt() {
    let mut sim = Sim::new(&spec(N), None, None);
    sim.ev(Event::Start);
    for agent in 0..N {
        sim.ev(Event::Alive { agent, up: true });
        sim.ev(Event::Action(action(0, agent)));
    }
    for agent in 0..N {
        sim.ev(Event::Ready { agent, up: true });
    }
    assert!(matches!(sim.core.phase(), Phase::Collecting(_)));
    // Still collecting round 0: the earlier actions were dropped at the Prompt.
    assert_eq!(sim.round(), 0);
    sim.full_round();
}

#[test]
fn a_round_closes_as_soon_as_every_live_agent_answered() {
    let mut sim = Sim::started(&spec(N));
    sim.now = ms(7);
    assert!(steps(&sim.answer(&[0, 1])).is_empty());
    let out = sim.answer(&[2]);
    let st = steps(&out);
    assert_eq!(st.len(), 1);
    let (round, _, actions, means, _, missing) = &st[0];
    assert_eq!(*round, 0);
    assert!(missing.is_empty());
    let want: Vec<f64> = (0..N).map(|i| action(0, i).a).collect();
    assert_eq!(actions, &want);
    assert_eq!(means, &want.iter().map(|a| a / 2.0).collect::<Vec<_>>());
    // No deadline wait: the round closed at the time of the last action.
    assert!(
        out.iter()
            .any(|c| matches!(c, Command::ActionWait(w) if *w == ms(7)))
    );
    let Phase::Collecting(c) = sim.core.phase() else {
        panic!("collecting round 1: {:?}", sim.core.phase());
    };
    assert_eq!((c.round, c.started, c.deadline), (1, ms(7), ms(107)));
    let v = sim.core.view();
    assert_eq!((v.round, v.rounds_run, v.missing_actions), (1, 1, 0));
}

#[test]
fn a_missing_action_never_heard_reads_zero_at_the_deadline_and_is_counted_per_agent() {
    let mut sim = Sim::started(&spec(N));
    for k in 0..2 {
        sim.answer(&[0, 1]);
        assert_eq!(sim.core.wake_at(), Some(ms(k * DEADLINE_MS + DEADLINE_MS)));
        assert!(steps(&sim.timer_at(ms(k * DEADLINE_MS + 99))).is_empty());
        let out = sim.fire();
        let st = steps(&out);
        let (round, _, actions, means, _, missing) = &st[0];
        assert_eq!(*round, k);
        assert_eq!(missing, &[2]);
        assert_eq!((actions[2], means[2]), (0.0, 0.0));
        assert_eq!(actions[1], action(k, 1).a);
        assert_eq!(statuses(&out)[0].missing, 1);
    }
    let v = sim.core.view();
    assert_eq!((v.missing_actions, v.last_missing), (2, 1));
    assert_eq!(v.missing_by_agent, BTreeMap::from([(2, 2)]));
    assert_eq!(v.rounds_over_deadline, 0);
    assert!((v.max_wait_ms - DEADLINE_MS as f64).abs() < 1e-9);
    sim.full_round();
    let v = sim.core.view();
    assert_eq!((v.missing_actions, v.last_missing), (2, 0));
}

#[test]
fn an_agent_going_down_mid_collection_no_longer_holds_the_round() {
    let mut sim = Sim::started(&spec(N));
    sim.now = ms(3);
    sim.answer(&[0, 1]);
    let out = sim.ev(Event::Alive {
        agent: 2,
        up: false,
    });
    let st = steps(&out);
    assert_eq!(st.len(), 1, "closed without waiting: {out:?}");
    assert_eq!(st[0].5, [2]);
    assert_eq!(sim.core.view().alive, [0, 1]);
    assert_eq!(statuses(&out)[0].alive, [0, 1]);
    // The next round closes on the two live agents alone.
    assert_eq!(steps(&sim.answer(&[0, 1])).len(), 1);
    assert_eq!(sim.core.view().missing_by_agent, BTreeMap::from([(2, 2)]));
}

#[test]
fn with_no_agent_alive_the_round_waits_for_its_deadline() {
    let mut sim = Sim::new(&spec(N), None, None);
    sim.ev(Event::Start);
    for agent in 0..N {
        sim.ev(Event::Ready { agent, up: true });
    }
    assert!(steps(&sim.answer(&[0, 1, 2])).is_empty());
    let out = sim.fire();
    assert_eq!(sim.now, ms(DEADLINE_MS));
    let st = steps(&out);
    assert!(st[0].5.is_empty(), "the actions that came are applied");
}

#[test]
fn stale_and_future_actions_are_counted_and_never_applied() {
    let mut sim = Sim::started(&spec(N));
    sim.full_round();
    let mut out = sim.ev(Event::Action(action(0, 2)));
    let mut future = action(5, 1);
    future.a = 9.0;
    out.extend(sim.ev(Event::Action(future)));
    out.extend(sim.ev(Event::Action(action(3, 1))));
    assert!(steps(&out).is_empty());
    assert_eq!(
        logs(&out),
        [
            LogLine::OutOfWindow {
                reason: Reject::Stale,
                count: 1
            },
            LogLine::OutOfWindow {
                reason: Reject::Future,
                count: 1
            },
            LogLine::OutOfWindow {
                reason: Reject::Future,
                count: 2
            },
        ]
    );
    let snap = last_view(&out).expect("the counts reach the snapshot");
    assert_eq!(
        snap.rejects,
        WindowRejects {
            stale: 1,
            future: 2
        }
    );
    sim.answer(&[0]);
    let st = steps(&sim.fire());
    let (round, _, actions, _, _, missing) = &st[0];
    assert_eq!(*round, 1);
    assert_eq!(missing, &[1, 2]);
    // Held at their round-0 values: the future 9.0 was never applied.
    assert_eq!(&actions[1..], &[action(0, 1).a, action(0, 2).a]);
}

#[test]
fn a_duplicate_action_is_not_another_agent_and_the_latest_wins() {
    let mut sim = Sim::started(&spec(N));
    let mut again = action(0, 0);
    again.a = 0.25;
    let mut out = sim.answer(&[0]);
    out.extend(sim.ev(Event::Action(again)));
    out.extend(sim.answer(&[1]));
    assert!(steps(&out).is_empty(), "agent 2 has not answered");
    let st = steps(&sim.answer(&[2]));
    assert_eq!(st[0].2[0], 0.25);
    assert!(st[0].5.is_empty());
}

#[test]
fn rewards_go_one_per_agent_on_their_own_key_before_the_step() {
    let mut sim = Sim::started(&spec(N));
    let out = sim.full_round();
    let kinds: Vec<&str> = out
        .iter()
        .map(|c| match c {
            Command::ActionWait(_) => "wait",
            Command::Reward(_) => "reward",
            Command::Plant(_) => "plant",
            Command::Status(_) => "status",
            Command::View(_) => "view",
            _ => "other",
        })
        .collect();
    assert_eq!(
        kinds,
        [
            "wait", "reward", "reward", "reward", "plant", "status", "view"
        ]
    );
    let rewards: Vec<(u64, usize)> = out
        .iter()
        .filter_map(|c| match c {
            Command::Reward(r) => Some((r.round, r.agent)),
            _ => None,
        })
        .collect();
    assert_eq!(rewards, [(0, 0), (0, 1), (0, 2)]);
}

#[test]
fn pause_finishes_the_round_holds_republishes_every_second_and_resume_goes_on() {
    let mut sim = Sim::started(&spec(N));
    sim.answer(&[0]);
    let (reply, _) = sim.control(1, protocol::Command::Pause);
    assert_eq!((reply.paused, reply.round), (true, 0));
    // The round in progress still closes; the run holds before round 1.
    sim.now = ms(10);
    let out = sim.answer(&[1, 2]);
    assert_eq!(steps(&out).len(), 1);
    assert!(logs(&out).contains(&LogLine::Paused { round: 1 }));
    let st = statuses(&out);
    assert_eq!(st.len(), 2, "the round's status and the paused one");
    assert!(st[1].paused && st[1].round == 1);
    assert_eq!(
        sim.core.phase(),
        Phase::Paused {
            status_at: ms(1010)
        }
    );
    // Actions of round 1 are kept, but nothing closes while paused.
    assert!(steps(&sim.answer(&[0, 1, 2])).is_empty());
    for t in [1010, 2010, 3010] {
        let out = sim.fire();
        assert_eq!(sim.now, ms(t));
        assert!(statuses(&out)[0].paused);
        assert!(steps(&out).is_empty());
    }
    sim.now = ms(3500);
    let (reply, out) = sim.control(2, protocol::Command::Resume);
    assert_eq!((reply.paused, reply.round), (false, 1));
    assert!(logs(&out).contains(&LogLine::Resumed { round: 1 }));
    assert_eq!(steps(&out)[0].0, 1, "round 1 closes on the kept actions");
    assert!(!sim.core.view().paused);
}

#[test]
fn control_replies_say_whether_paused_and_the_round_collected() {
    let mut sim = Sim::new(&spec(N), None, None);
    let (reply, out) = sim.control(7, protocol::Command::Status);
    assert_eq!(
        (reply.v, reply.paused, reply.round),
        (PROTOCOL_VERSION, false, 0)
    );
    assert_eq!(
        logs(&out),
        [LogLine::Control {
            command: protocol::Command::Status,
            paused: false
        }]
    );
    sim.start_all();
    for _ in 0..3 {
        sim.full_round();
    }
    assert_eq!(sim.control(8, protocol::Command::Status).0.round, 3);
    assert!(sim.control(9, protocol::Command::Pause).0.paused);
    assert!(sim.control(10, protocol::Command::Status).0.paused);
    assert!(sim.core.view().paused);
    // Resumed before the round closed: the pause never takes hold.
    assert!(!sim.control(11, protocol::Command::Resume).0.paused);
    let out = sim.full_round();
    assert!(!logs(&out).contains(&LogLine::Paused { round: 4 }));
    assert!(matches!(sim.core.phase(), Phase::Collecting(_)));
}

#[test]
fn checkpoints_every_n_rounds_missed_rounds_included_and_on_shutdown() {
    let mut sim = Sim::started(&spec(N));
    let mut saved = Vec::new();
    for k in 0..35u64 {
        let out = if k % 4 == 0 {
            sim.answer(&[0]);
            sim.fire()
        } else {
            sim.full_round()
        };
        saved.extend(checkpoints(&out).iter().map(|c| c.round));
    }
    assert_eq!(saved, [10, 20, 30]);
    let out = sim.ev(Event::Shutdown);
    let ck = checkpoints(&out);
    assert_eq!(ck.len(), 1);
    assert_eq!(ck[0].round, 35);
    assert_eq!(ck[0].reward_rounds, 35);
    assert_eq!(ck[0].plant.state(), sim.core.view().s);
    assert_eq!(sim.core.phase(), Phase::Stopped);
    assert_eq!(sim.core.wake_at(), None);
    assert!(checkpoints(&sim.ev(Event::Shutdown)).is_empty());
}

#[test]
fn a_restart_prompts_at_the_checkpointed_round_and_state_and_keeps_the_running_reward() {
    let spec = spec(N);
    let mut first = Sim::started(&spec);
    let mut ck = None;
    for _ in 0..20 {
        ck = checkpoints(&first.full_round()).pop().or(ck);
    }
    let ck = ck.expect("a checkpoint at round 20");
    assert_eq!(ck.round, 20);
    // The run goes on in the first process: round 20's Step is the reference.
    let reference = steps(&first.full_round());
    let running_before = first.core.view().mean_reward_running;

    let mut second = Sim::new(&spec, None, Some(ck.clone()));
    let v = second.core.view();
    assert_eq!(
        (v.round, v.restored_round, v.s),
        (20, Some(20), ck.plant.state())
    );
    assert_eq!(v.mean_reward_running, ck.reward_sum / 20.0);
    let out = second.start_all();
    assert_eq!(prompts(&out), [(20, ck.plant.state())]);
    let again = steps(&second.full_round());
    assert_eq!(again[0].0, 20);
    assert_eq!(again[0].4.to_bits(), reference[0].4.to_bits());
    let v = second.core.view();
    assert_eq!(v.mean_reward_running.to_bits(), running_before.to_bits());
    assert_eq!(v.rounds_run, 1, "rounds of this process");
}

#[test]
fn a_clock_plant_ticks_every_period_whatever_arrives() {
    let mut spec = spec(N);
    spec.timing.period_ms = 20;
    let mut sim = Sim::started(&spec);
    // Every action in early: the round still closes at its tick, not before.
    sim.now = ms(3);
    assert!(
        steps(&sim.answer(&[0, 1, 2])).is_empty(),
        "waits for the tick"
    );
    assert_eq!(sim.core.wake_at(), Some(ms(20)));
    let out = sim.fire();
    assert_eq!(steps(&out)[0].0, 0);
    // No action at all: the tick comes anyway, every action missing.
    assert_eq!(sim.core.wake_at(), Some(ms(40)));
    let out = sim.fire();
    let st = steps(&out);
    assert_eq!((st[0].0, st[0].5.clone()), (1, vec![0, 1, 2]));
    // A tick handled 5 ms late: the next stays on the grid.
    sim.timer_at(ms(65));
    assert_eq!(sim.core.wake_at(), Some(ms(80)));
    // One handled 2.5 periods late: the grid points it missed are skipped and counted.
    sim.timer_at(ms(130));
    assert_eq!(sim.core.wake_at(), Some(ms(140)));
    let v = sim.core.view();
    assert_eq!((v.rounds_run, v.overruns, v.period_ms), (4, 2, 20));
    // Intervals 20, 25, 65 ms.
    assert!((v.tick_p50_ms - 25.0).abs() < 1e-9, "{}", v.tick_p50_ms);
    assert!((v.tick_p99_ms - 65.0).abs() < 1e-9, "{}", v.tick_p99_ms);
    assert_eq!(v.rounds_over_deadline, 0, "a barrier-mode figure");
}

#[test]
fn a_paused_clock_plant_starts_its_clock_again_at_the_resume() {
    let mut spec = spec(N);
    spec.timing.period_ms = 20;
    let mut sim = Sim::started(&spec);
    sim.fire();
    sim.control(1, protocol::Command::Pause);
    sim.fire(); // the tick at 40 ms closes round 1 and holds
    assert!(matches!(sim.core.phase(), Phase::Paused { .. }));
    sim.now = ms(5000);
    sim.control(2, protocol::Command::Resume);
    assert_eq!(sim.core.wake_at(), Some(ms(5020)));
    sim.fire();
    let v = sim.core.view();
    assert!(
        (v.tick_p99_ms - 20.0).abs() < 1e-9,
        "the pause is no interval"
    );
}

#[test]
fn a_missing_action_of_a_live_agent_is_held_and_of_a_gone_one_reads_zero() {
    let mut sim = Sim::started(&spec(N));
    sim.full_round();
    let held = action(0, 2);
    // Round 1: agent 2's action is lost.
    sim.answer(&[0, 1]);
    let out = sim.fire();
    let (round, _, actions, means, _, missing) = steps(&out)[0].clone();
    assert_eq!((round, missing), (1, vec![2]));
    assert_eq!((actions[2], means[2]), (held.a, held.eta), "held");
    // Its late round-1 action: counted as late, not applied.
    let out = sim.ev(Event::Action(action(1, 2)));
    assert!(steps(&out).is_empty());
    let e = sim.core.view().actions[&2];
    assert_eq!((e.delivered, e.late, e.missing), (1, 1, 1));
    assert_eq!(sim.core.snapshot().rejects.stale, 1);
    // Round 2: agent 2 is gone: 0.
    sim.ev(Event::Alive {
        agent: 2,
        up: false,
    });
    let out = sim.answer(&[0, 1]);
    let (_, _, actions, means, _, missing) = steps(&out)[0].clone();
    assert_eq!(missing, [2]);
    assert_eq!((actions[2], means[2]), (0.0, 0.0));
}

#[test]
fn an_action_that_arrived_is_applied_even_while_its_agents_token_is_not_seen() {
    let mut sim = Sim::started(&spec(N));
    sim.full_round();
    // Agent 2's token is gone (a liveliness flap, a reconnect), yet its action arrives.
    sim.ev(Event::Alive {
        agent: 2,
        up: false,
    });
    let sent = action(1, 2);
    // Its action first: the round closes once the live agents 0 and 1 answered.
    let out = sim.answer(&[2, 0, 1]);
    let (round, _, actions, means, _, missing) = steps(&out)[0].clone();
    assert_eq!(round, 1);
    assert_eq!(
        missing,
        Vec::<usize>::new(),
        "its action was applied: not missing"
    );
    assert_eq!(
        (actions[2], means[2]),
        (sent.a, sent.eta),
        "applied as sent"
    );
}

#[test]
fn a_live_agents_missing_action_is_held_for_hold_rounds_then_reads_zero() {
    let mut sim = Sim::started(&spec(N));
    sim.full_round();
    let held = action(0, 2);
    let mut applied = Vec::new();
    for _ in 0..=HOLD_ROUNDS {
        sim.answer(&[0, 1]);
        let out = sim.fire();
        let (_, _, actions, means, _, missing) = steps(&out)[0].clone();
        assert_eq!(missing, [2]);
        applied.push((actions[2], means[2]));
    }
    let mut expected = vec![(held.a, held.eta); HOLD_ROUNDS as usize];
    expected.push((0.0, 0.0));
    assert_eq!(
        applied, expected,
        "held {HOLD_ROUNDS} rounds in a row, then 0"
    );
    // Its next action is applied, and a later dropout is held again.
    let out = sim.full_round();
    let (round, _, actions, _, _, missing) = steps(&out)[0].clone();
    assert!(missing.is_empty());
    let back = action(round, 2);
    assert_eq!(actions[2], back.a);
    sim.answer(&[0, 1]);
    let out = sim.fire();
    let (_, _, actions, _, _, _) = steps(&out)[0].clone();
    assert_eq!(actions[2], back.a, "held again");
}

#[test]
fn adaptive_waits_close_a_round_at_each_agents_own_wait() {
    use runtime::deadline::{PLANT_FLOOR_CLEAN, SLACK};
    let mut spec = spec(N);
    spec.timing.action_deadline_ms = 1000;
    spec.timing.deadlines = protocol::Deadlines::Adaptive;
    let mut sim = Sim::started(&spec);
    // Every agent answers 2 ms into each round.
    for _ in 0..5 {
        sim.now += ms(2);
        sim.full_round();
    }
    // Agent 2's action is lost: clean, it gets the plant's clean floor.
    let started = sim.now;
    sim.now += ms(2);
    sim.answer(&[0, 1]);
    assert_eq!(sim.core.wake_at(), Some(started + PLANT_FLOOR_CLEAN));
    sim.fire();
    // Then the p90 of its 2 ms delays plus the slack.
    let started = sim.now;
    sim.now += ms(2);
    sim.answer(&[0, 1]);
    assert_eq!(sim.core.wake_at(), Some(started + ms(2) + SLACK));
    let out = sim.fire();
    assert_eq!(steps(&out)[0].5, [2]);
    let v = sim.core.view();
    assert_eq!(v.actions[&2].missing, 2);
    assert!((v.actions[&2].wait_ms - (ms(2) + SLACK).as_secs_f64() * 1e3).abs() < 1e-9);
    assert!((v.actions[&0].wait_ms - PLANT_FLOOR_CLEAN.as_secs_f64() * 1e3).abs() < 1e-9);
    // An agent that answers ends the wait at once.
    sim.now += ms(1);
    assert_eq!(steps(&sim.answer(&[0, 1, 2])).len(), 1);
}

#[test]
fn the_round_limit_checkpoints_once_and_stops() {
    for (limit, every) in [(5, 10), (10, 10)] {
        let mut spec = spec(N);
        spec.checkpoint_every = every;
        let mut sim = Sim::new(&spec, Some(limit), None);
        sim.start_all();
        let mut out = Vec::new();
        for _ in 0..limit {
            out = sim.full_round();
        }
        let ck = checkpoints(&out);
        assert_eq!(ck.len(), 1, "limit {limit}: one final checkpoint");
        assert_eq!(ck[0].round, limit);
        assert!(matches!(out.last(), Some(Command::Finished)), "{out:?}");
        let snap = last_view(&out).unwrap();
        assert!(snap.view.finished);
        assert!(logs(&out).contains(&LogLine::Finished {
            round: limit,
            rounds_run: limit
        }));
        assert_eq!(sim.core.phase(), Phase::Finished);
        assert_eq!(sim.core.wake_at(), None);
        assert!(checkpoints(&sim.ev(Event::Shutdown)).is_empty());
    }
}

#[test]
fn rates_and_waits_come_from_the_simulated_time() {
    let mut sim = Sim::started(&spec(N));
    // 100 rounds every 10 ms, then 100 every 20 ms.
    for k in 1..=200u64 {
        sim.now = if k <= 100 {
            ms(10 * k)
        } else {
            ms(1000 + 20 * (k - 100))
        };
        sim.full_round();
        if k == 100 {
            let rps = sim.core.view().rounds_per_second;
            assert!((rps - 100.0).abs() < 1e-9, "{rps}");
        }
    }
    let v = sim.core.view();
    assert!(
        (v.rounds_per_second - 50.0).abs() < 1e-9,
        "{}",
        v.rounds_per_second
    );
    assert_eq!(v.elapsed_s, 3.0);
    assert!((v.wait_ms_sum - (100.0 * 10.0 + 100.0 * 20.0)).abs() < 1e-6);
    assert!((v.max_wait_ms - 20.0).abs() < 1e-9, "{}", v.max_wait_ms);
    // The timer handled late: a wait beyond deadline + slack is counted.
    sim.answer(&[0]);
    sim.timer_at(sim.now + ms(DEADLINE_MS) + DEADLINE_SLACK + ms(1));
    let v = sim.core.view();
    assert_eq!(v.rounds_over_deadline, 1);
    assert!((v.max_wait_ms - 151.0).abs() < 1e-9, "{}", v.max_wait_ms);
}

#[test]
fn the_progress_line_goes_out_once_a_second() {
    let mut sim = Sim::started(&spec(N));
    let mut lines = Vec::new();
    for k in 1..=25u64 {
        sim.now = ms(100 * k);
        lines.extend(logs(&sim.full_round()).into_iter().filter_map(|l| match l {
            LogLine::Progress {
                round, alive, n, ..
            } => Some((round, alive, n)),
            _ => None,
        }));
    }
    assert_eq!(lines, [(10, N, N), (20, N, N)]);
}

#[test]
fn the_view_and_the_status_agree_and_reach_the_snapshot() {
    let mut sim = Sim::started(&spec(N));
    let out = sim.full_round();
    let snap = last_view(&out).unwrap();
    assert_eq!(&snap.view, sim.core.view());
    let st = &statuses(&out)[0];
    let v = &snap.view;
    assert_eq!(
        (
            st.round,
            st.s,
            st.reward,
            st.reward_window,
            st.reward_running
        ),
        (
            v.round,
            v.s,
            v.mean_reward,
            v.mean_reward_window,
            v.mean_reward_running
        )
    );
    assert_eq!(st.alive, [0, 1, 2]);
    // An action of the open round changes no view: no snapshot is pushed.
    assert!(last_view(&sim.answer(&[0])).is_none());
    // Agents outside the run are ignored.
    assert!(sim.ev(Event::Alive { agent: N, up: true }).is_empty());
    assert_eq!(sim.core.view().alive, [0, 1, 2]);
}

#[test]
fn the_progress_line_counts_heard_edges_and_a_run_without_any_warns_once() {
    let mut sim = Sim::started(&spec(N));
    // Every agent reports degree N - 1 and heard min(N - 1, id): 0 + 1 + 2 = 3 of 6.
    let mut lines = Vec::new();
    // Rounds every 50 ms (under the 100 ms action deadline: nobody is missing).
    for _ in 0..50 {
        sim.now += ms(50);
        lines.extend(logs(&sim.full_round()));
    }
    let v = sim.core.view();
    assert_eq!((v.edges_heard, v.edges_intended), (3, 6));
    let progress: Vec<(u64, u64)> = lines
        .iter()
        .filter_map(|l| match l {
            LogLine::Progress {
                edges_heard,
                edges_intended,
                ..
            } => Some((*edges_heard, *edges_intended)),
            _ => None,
        })
        .collect();
    assert_eq!(progress.len(), 2, "{lines:?}");
    assert!(
        progress.iter().all(|&(h, d)| d >= 6 && 2 * h == d),
        "{progress:?}"
    );
    // From now on nobody hears anybody: the silent run of a mesh that reaches only the
    // plant. One warning once a whole window went unheard, however long it lasts.
    let silent = |sim: &mut Sim| {
        let round = sim.round();
        let out: Vec<Command> = (0..N)
            .flat_map(|i| {
                let msg = ActionMsg {
                    heard: 0,
                    ..action(round, i)
                };
                sim.ev(Event::Action(msg))
            })
            .collect();
        logs(&out)
    };
    let mut warned = Vec::new();
    for _ in 0..80 {
        sim.now += ms(50);
        let rounds_logs = silent(&mut sim);
        warned.extend(
            rounds_logs
                .into_iter()
                .filter(|l| matches!(l, LogLine::NoConsensus { .. }))
                .map(|_| sim.now),
        );
    }
    assert_eq!(warned.len(), 1, "{warned:?}");
    // The window of the first progress line after the switch still held heard edges.
    assert!(warned[0] >= ms(3500) && warned[0] <= ms(4100), "{warned:?}");
    assert_eq!(sim.core.view().edges_heard, 0);
    // Heard again, then silent again: warned again.
    for _ in 0..24 {
        sim.now += ms(50);
        sim.full_round();
    }
    let mut again = 0;
    for _ in 0..50 {
        sim.now += ms(50);
        again += silent(&mut sim)
            .iter()
            .filter(|l| matches!(l, LogLine::NoConsensus { .. }))
            .count();
    }
    assert_eq!(again, 1);
}
