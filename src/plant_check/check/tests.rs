use super::*;
use protocol::{PROTOCOL_VERSION, Timing};

fn spec(n: usize) -> RunSpec {
    RunSpec {
        v: PROTOCOL_VERSION,
        run: "t".into(),
        config: marl_core::RunConfig {
            n,
            ..Default::default()
        },
        timing: Timing::default(),
        checkpoint_every: 100,
    }
}

/// How the fake plant misbehaves.
#[derive(Clone, Copy, PartialEq)]
enum Fault {
    None,
    /// Round 12's Step (script round 5) is sent twice.
    RepeatStep,
    /// Agent 0's reward goes out on agent 1's key.
    RewardToWrongKey,
    /// Keeps the latest action of an agent, whatever round it names.
    IgnoresWindow,
    /// Takes the agent named in the payload, whatever the key.
    TrustsPayloadSender,
    /// Closes round 10 (script round 3) before agent 1's action arrives (a short wait).
    ClosesEarly,
}

/// What the fake plant takes from the probes' messages of round `r`.
fn received(n: usize, r: u64, sends: &[Send], fault: Fault) -> Vec<Option<(f64, f64)>> {
    let mut got = vec![None; n];
    for m in sends {
        match *m {
            Send::Action {
                agent,
                round: mr,
                a,
                eta,
            } if mr == r || fault == Fault::IgnoresWindow => {
                got[agent] = Some((a, eta));
            }
            Send::WrongSender {
                claims, round: mr, ..
            } if fault == Fault::TrustsPayloadSender && mr == r => {
                got[claims] = Some((9.0, 9.0));
            }
            _ => {}
        }
    }
    got
}

/// A plant driven by the script: applies the in-window actions (latest wins), holds a
/// missing one, then feeds the checker what a plant would send.
fn drive(n: usize, fault: Fault) -> Vec<Verdict> {
    let mut c = Checker::new(&spec(n));
    let ms = Duration::from_millis;
    let (mut s, mut round) = (0.25, 7u64);
    let mut held = vec![(0.0, 0.0); n];
    let mut clock = ms(0);
    let mut next = c.plant(
        clock,
        &PlantMsg::Prompt {
            v: PROTOCOL_VERSION,
            round,
            s,
        },
    );
    while let Some(r) = next {
        if c.answered() >= SCRIPT_ROUNDS {
            break;
        }
        assert_eq!(r, round);
        let sends = script(n, c.answered(), r);
        c.sent(r, clock, &sends);
        let mut got = received(n, r, &sends, fault);
        if fault == Fault::ClosesEarly && round == 10 {
            got[1] = None;
        }
        let missing: Vec<usize> = (0..n).filter(|&i| got[i].is_none()).collect();
        for i in 0..n {
            if let Some(x) = got[i] {
                held[i] = x;
            }
        }
        for i in 0..n {
            let key = if fault == Fault::RewardToWrongKey && i == 0 {
                1
            } else {
                i
            };
            // Decoded as the probes decode it: the agents' own decoder, addressed to the key.
            let bytes = protocol::encode_round(&RewardMsg {
                v: PROTOCOL_VERSION,
                round,
                agent: i,
                reward: -1.0,
            });
            c.reward(key, protocol::decode_reward(&bytes, key, key));
        }
        clock += ms(3);
        let s_next = s * 0.5 + 0.1;
        let step = PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round,
            s,
            actions: held.iter().map(|h| h.0).collect(),
            means: held.iter().map(|h| h.1).collect(),
            s_next,
            missing,
        };
        if fault == Fault::RepeatStep && round == 12 {
            c.plant(clock, &step);
        }
        next = c.plant(clock, &step);
        s = s_next;
        round += 1;
    }
    c.verdicts()
}

fn failed(v: &[Verdict]) -> Vec<&'static str> {
    v.iter().filter(|v| !v.pass).map(|v| v.check).collect()
}

#[test]
fn a_plant_that_follows_the_protocol_passes_every_check() {
    for n in [2, 5] {
        let v = drive(n, Fault::None);
        assert_eq!(failed(&v), Vec::<&str>::new(), "{v:#?}");
        assert_eq!(v.len(), 10, "every check is reported");
        let privacy = v.iter().find(|v| v.check == "reward privacy").unwrap();
        assert!(privacy.skipped, "one shared session checks no privacy");
    }
}

#[test]
fn a_round_closed_before_an_action_arrived_is_conformant_and_counted() {
    let v = drive(4, Fault::ClosesEarly);
    assert_eq!(failed(&v), Vec::<&str>::new(), "{v:#?}");
    let joint = v.iter().find(|v| v.check == "joint action").unwrap();
    assert!(
        joint.detail.contains("(1 sent in time but closed out"),
        "{}",
        joint.detail
    );
}

#[test]
fn a_lost_step_fails_the_order_and_the_probes_go_on_from_the_next() {
    let mut c = Checker::new(&spec(2));
    let step = |round, s: f64| PlantMsg::Step {
        v: PROTOCOL_VERSION,
        round,
        s,
        actions: vec![0.0, 0.0],
        means: vec![0.0, 0.0],
        s_next: s + 1.0,
        missing: vec![0, 1],
    };
    let t = Duration::ZERO;
    assert_eq!(
        c.plant(
            t,
            &PlantMsg::Prompt {
                v: PROTOCOL_VERSION,
                round: 0,
                s: 0.0
            }
        ),
        Some(0)
    );
    assert_eq!(c.plant(t, &step(0, 0.0)), Some(1));
    // Step 1 is lost: Step 2 arrives, counted out of order, and round 3 is answered.
    assert_eq!(c.plant(t, &step(2, 2.0)), Some(3));
    // A repeated old Step is not answered: the due one is still to come.
    assert_eq!(c.plant(t, &step(2, 2.0)), None);
    assert_eq!(c.plant(t, &step(3, 3.0)), Some(4));
    let v = c.verdicts();
    let order = v.iter().find(|v| v.check == "round order").unwrap();
    assert!(
        !order.pass
            && order
                .detail
                .contains("Step of round 2 where round 1 was due"),
        "{order:?}"
    );
}

#[test]
fn a_plant_that_ran_before_the_probes_fails_the_prompt_check_and_is_followed() {
    let mut c = Checker::new(&spec(2));
    let step = PlantMsg::Step {
        v: PROTOCOL_VERSION,
        round: 40,
        s: 0.5,
        actions: vec![0.0, 0.0],
        means: vec![0.0, 0.0],
        s_next: 0.25,
        missing: vec![0, 1],
    };
    assert_eq!(c.plant(Duration::ZERO, &step), Some(41));
    let v = c.verdicts();
    assert!(!v[0].pass && v[0].detail.contains("a Step"), "{:?}", v[0]);
}

#[test]
fn each_fault_fails_its_own_check_with_a_clear_message() {
    let cases = [
        (
            Fault::RepeatStep,
            "round order",
            "Step of round 12 where round 13 was due",
        ),
        (
            Fault::RewardToWrongKey,
            "rewards",
            "a reward for another agent on agent 1's key",
        ),
        (
            Fault::IgnoresWindow,
            "out-of-window actions",
            "agent 0's action applied as (0.888",
        ),
        (
            Fault::TrustsPayloadSender,
            "malformed actions",
            "agent 0's action applied as (9.0",
        ),
    ];
    for (fault, check, says) in cases {
        let v = drive(4, fault);
        let bad = v.iter().find(|v| v.check == check).unwrap();
        assert!(!bad.pass, "{check} passed under its fault: {v:#?}");
        assert!(bad.detail.contains(says), "{check}: {}", bad.detail);
    }
}

#[test]
fn a_plant_that_never_prompts_fails_without_a_table_of_passes() {
    let c = Checker::new(&spec(3));
    let v = c.verdicts();
    assert!(v.iter().all(|v| !v.pass || v.skipped), "{v:#?}");
    assert!(v.iter().filter(|v| !v.skipped).count() >= 9, "{v:#?}");
    assert!(v[0].detail.contains("no plant message"));
}

#[test]
fn the_script_exercises_each_fault_once_and_keeps_actions_distinct() {
    let n = 4;
    let sends: Vec<Vec<Send>> = (0..SCRIPT_ROUNDS).map(|j| script(n, j, 100 + j)).collect();
    let reals = |j: usize| {
        sends[j]
            .iter()
            .filter(|s| matches!(s, Send::Action { round, .. } if *round == 100 + j as u64))
            .count()
    };
    assert_eq!(reals(0), n);
    assert_eq!(reals(WITHHOLD as usize), n - 1);
    assert_eq!(reals(MALFORMED as usize), n - 1);
    assert_eq!(sends[OUT_OF_WINDOW as usize].len(), n + 2);
    assert_eq!(reals(FUTURE_DUE as usize), n - 1);
    // Held, zero and fresh values differ, so the checker can tell which was applied.
    assert_ne!(probe_action(0, 10).0, probe_action(0, 11).0);
    assert_ne!(probe_action(0, 10).0, probe_action(1, 10).0);
    assert!(probe_action(0, 0).0 != 0.0);
}

#[test]
fn secure_probes_catch_a_reward_that_reaches_another_agent() {
    let mut c = Checker::new(&spec(3));
    c.set_secure();
    let reward = |agent| {
        let bytes = protocol::encode_round(&RewardMsg {
            v: PROTOCOL_VERSION,
            round: 4,
            agent,
            reward: -1.0,
        });
        protocol::decode_reward(&bytes, agent, agent)
    };
    c.reward_to(0, 0, reward(0));
    c.reward_to(1, 1, reward(1));
    let ok = c.verdicts();
    let row = ok.iter().find(|v| v.check == "reward privacy").unwrap();
    assert!(row.pass && !row.skipped, "{row:?}");
    c.reward_to(2, 0, reward(0));
    let v = c.verdicts();
    let row = v.iter().find(|v| v.check == "reward privacy").unwrap();
    assert!(!row.pass, "{row:?}");
    assert!(
        row.detail
            .contains("probe 2 (agent-2's credentials) received agent 0's reward of round 4"),
        "{}",
        row.detail
    );
}
