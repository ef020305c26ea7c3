//! The conformance checks of `netmarl plant-check`, as a sans-IO state machine: the probe
//! script says what the probe agents send each round, [`Checker`] is fed every plant
//! message and reward (with the time it arrived) and turns them into a table of verdicts.
//! Nothing here touches the network or a clock.

use std::collections::BTreeMap;
use std::time::Duration;

use protocol::{PlantMsg, Reject, RewardMsg, RunSpec};

/// What probe `agent` sends for a round: its real action, or a fault.
#[derive(Clone, Debug, PartialEq)]
pub enum Send {
    /// An action `(a, eta)` for `round` on its own key (stale or future when `round` is
    /// not the round being answered).
    Action {
        /// The probe.
        agent: usize,
        /// The round named in the message.
        round: u64,
        /// Action.
        a: f64,
        /// Policy mean.
        eta: f64,
    },
    /// Bytes that are no action message, on `agent`'s key.
    Garbage {
        /// The key's agent.
        agent: usize,
    },
    /// An action on `key_agent`'s key claiming to be `claims`'s.
    WrongSender {
        /// The key's agent.
        key_agent: usize,
        /// The agent named in the payload.
        claims: usize,
        /// The round.
        round: u64,
    },
    /// An action whose `a` is NaN, on `agent`'s own key.
    NonFinite {
        /// The probe.
        agent: usize,
        /// The round.
        round: u64,
    },
}

impl Send {
    /// The agent whose key the message goes on (whose session sends it).
    pub fn key_agent(&self) -> usize {
        match *self {
            Send::Action { agent, .. }
            | Send::Garbage { agent }
            | Send::NonFinite { agent, .. } => agent,
            Send::WrongSender { key_agent, .. } => key_agent,
        }
    }
}

/// Script rounds (counted from the first round the probes answer).
const WITHHOLD: u64 = 10;
const OUT_OF_WINDOW: u64 = 11;
const MALFORMED: u64 = 12;
/// The round the future action of [`OUT_OF_WINDOW`] names: probe 0 sends nothing else.
const FUTURE_DUE: u64 = OUT_OF_WINDOW + 2;
/// Rounds the script needs: the faults and a few normal rounds after them.
pub const SCRIPT_ROUNDS: u64 = 16;
/// Slack over a deadline before a round counts as closed late (scheduling, a busy host).
pub const SLACK: Duration = Duration::from_millis(1000);

/// The action probe `agent` takes in `round`: distinct per agent and per round, so that
/// a held, a zeroed, a stale and a forged value can all be told apart.
pub fn probe_action(agent: usize, round: u64) -> (f64, f64) {
    let a = 0.01 * (agent as f64 + 1.0) * (1.0 + (round % 7) as f64 / 10.0);
    (a, a / 2.0)
}

/// What the probes send when the plant asks for `round`, script round `j`.
pub fn script(n: usize, j: u64, round: u64) -> Vec<Send> {
    let real = |agent| {
        let (a, eta) = probe_action(agent, round);
        Send::Action {
            agent,
            round,
            a,
            eta,
        }
    };
    let mut out = Vec::new();
    match j {
        // Probe 0 stays silent: the plant must close the round at its deadline.
        WITHHOLD => out.extend((1..n).map(real)),
        // Probe 0 sends its real action, then a stale and a future one (last, so a plant
        // that ignores the round field and keeps the latest applies one of them).
        OUT_OF_WINDOW => {
            out.extend((0..n).map(real));
            out.push(Send::Action {
                agent: 0,
                round: round.saturating_sub(1),
                a: 0.777,
                eta: 0.0,
            });
            out.push(Send::Action {
                agent: 0,
                round: round + 2,
                a: 0.888,
                eta: 0.0,
            });
        }
        // Probe 0 sends nothing for the round its future action named: a plant that kept
        // that action for its round applies it here.
        FUTURE_DUE => out.extend((1..n).map(real)),
        // Probe 1 sends only bad messages, one of them claiming to be probe 0 (after
        // probe 0's real action, so a plant that took it would apply it).
        MALFORMED => {
            out.extend((0..n).filter(|&i| i != 1).map(real));
            out.push(Send::Garbage { agent: 1 });
            out.push(Send::NonFinite { agent: 1, round });
            out.push(Send::WrongSender {
                key_agent: 1,
                claims: 0,
                round,
            });
        }
        _ => out.extend((0..n).map(real)),
    }
    out
}

/// One line of the verdict table.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Verdict {
    /// The check.
    pub check: &'static str,
    /// Whether it passed (a skipped check counts as passed).
    pub pass: bool,
    /// Not checked in this run (said why in `detail`).
    pub skipped: bool,
    /// What was seen.
    pub detail: String,
}

/// A round the probes answered: what they sent and when.
#[derive(Clone, Debug)]
struct Answered {
    j: u64,
    sent_at: Duration,
    /// The applied value each probe should see: its in-window action.
    expect: Vec<Option<(f64, f64)>>,
}

/// Bit-for-bit equal action and mean.
fn same(a: (f64, f64), b: (f64, f64)) -> bool {
    a.0.to_bits() == b.0.to_bits() && a.1.to_bits() == b.1.to_bits()
}

/// Failures of one check, kept to the first few.
#[derive(Clone, Debug, Default)]
struct Findings {
    seen: u64,
    bad: Vec<String>,
}

impl Findings {
    fn ok(&mut self) {
        self.seen += 1;
    }
    fn fail(&mut self, what: String) {
        self.seen += 1;
        if self.bad.len() < 5 {
            self.bad.push(what);
        }
    }
}

/// The plant's messages checked against the protocol and against what the probes sent.
#[derive(Debug)]
pub struct Checker {
    n: usize,
    period: Option<Duration>,
    deadline: Duration,
    prompt: Option<(u64, f64)>,
    first: Option<&'static str>,
    undecodable: BTreeMap<&'static str, u64>,
    /// Plant messages that decoded.
    decoded: u64,
    /// The next Step's round and state, once the chain started.
    next: Option<(u64, f64)>,
    answered: BTreeMap<u64, Answered>,
    steps: Vec<(u64, Duration)>,
    rewards: BTreeMap<u64, Vec<u32>>,
    order: Findings,
    continuity: Findings,
    joint: Findings,
    reward_keys: Findings,
    /// Whether each probe has its own session with its agent's credentials (`--keys`).
    secure: bool,
    privacy: Findings,
    withheld: Findings,
    window: Findings,
    malformed: Findings,
    /// Actions sent in time for their round that the plant listed missing anyway.
    closed_early: u64,
}

impl Checker {
    /// A checker for the run `spec` describes.
    pub fn new(spec: &RunSpec) -> Self {
        let t = &spec.timing;
        Self {
            n: spec.config.n,
            period: (t.period_ms > 0).then(|| Duration::from_millis(t.period_ms)),
            deadline: Duration::from_millis(t.action_deadline_ms),
            prompt: None,
            first: None,
            undecodable: BTreeMap::new(),
            decoded: 0,
            next: None,
            answered: BTreeMap::new(),
            steps: Vec::new(),
            rewards: BTreeMap::new(),
            order: Findings::default(),
            continuity: Findings::default(),
            joint: Findings::default(),
            reward_keys: Findings::default(),
            secure: false,
            privacy: Findings::default(),
            withheld: Findings::default(),
            window: Findings::default(),
            malformed: Findings::default(),
            closed_early: 0,
        }
    }

    /// Rounds the probes answered so far.
    pub fn answered(&self) -> u64 {
        self.answered.len() as u64
    }

    /// Steps checked so far.
    pub fn steps(&self) -> usize {
        self.steps.len()
    }

    /// A plant message that did not decode.
    pub fn undecodable(&mut self, what: &'static str, r: Reject) {
        *self.undecodable.entry(what).or_default() += 1;
        let _ = r;
    }

    /// A decoded plant message at `at`; returns the round the probes answer now, if any.
    pub fn plant(&mut self, at: Duration, msg: &PlantMsg) -> Option<u64> {
        self.decoded += 1;
        match msg {
            PlantMsg::Prompt { round, s, .. } => {
                self.first.get_or_insert("prompt");
                if self.next.is_none() {
                    self.prompt = Some((*round, *s));
                    self.next = Some((*round, *s));
                    return Some(*round);
                }
                // A later Prompt (a plant restart) restarts the chain where it says.
                self.next = Some((*round, *s));
                Some(*round)
            }
            PlantMsg::Step {
                round,
                s,
                actions,
                means,
                s_next,
                missing,
                ..
            } => {
                self.first.get_or_insert("step");
                let Some((want_round, want_s)) = self.next else {
                    // No Prompt seen (the plant ran before the probes): the chain starts here.
                    self.next = Some((round + 1, *s_next));
                    return Some(round + 1);
                };
                if *round != want_round {
                    self.order.fail(format!(
                        "Step of round {round} where round {want_round} was due"
                    ));
                    if *round < want_round {
                        // A repeated or late old Step: the due one is still to come.
                        return None;
                    }
                    // Rounds skipped (a Step lost, or a plant that jumps): go on from here.
                    self.next = Some((round + 1, *s_next));
                    return Some(round + 1);
                }
                self.order.ok();
                if s.to_bits() == want_s.to_bits() {
                    self.continuity.ok();
                } else {
                    self.continuity.fail(format!(
                        "round {round}: s = {s}, the previous message said {want_s}"
                    ));
                }
                self.steps.push((*round, at));
                self.next = Some((round + 1, *s_next));
                if let Some(ans) = self.answered.get(round).cloned() {
                    self.check_step(*round, at, &ans, actions, means, missing);
                }
                Some(round + 1)
            }
        }
    }

    /// The probes answered `round` (script round `j`) at `at`, sending `sends`.
    pub fn sent(&mut self, round: u64, at: Duration, sends: &[Send]) {
        let j = self.answered.len() as u64;
        let mut expect = vec![None; self.n];
        for s in sends {
            if let Send::Action {
                agent,
                round: r,
                a,
                eta,
            } = s
                && *r == round
            {
                expect[*agent] = Some((*a, *eta));
            }
        }
        self.answered.insert(
            round,
            Answered {
                j,
                sent_at: at,
                expect,
            },
        );
    }

    fn check_step(
        &mut self,
        round: u64,
        at: Duration,
        ans: &Answered,
        actions: &[f64],
        means: &[f64],
        missing: &[usize],
    ) {
        for i in 0..self.n {
            let applied = (actions[i], means[i]);
            let listed = missing.contains(&i);
            match (ans.expect[i], listed) {
                (Some(want), false) => {
                    let f = self.findings_for(ans.j, i);
                    if same(applied, want) {
                        f.ok();
                    } else {
                        f.fail(format!(
                            "round {round}: agent {i}'s action applied as {applied:?}, it sent {want:?}"
                        ));
                    }
                }
                // Sent, but the round closed before it arrived (the plant's wait for the
                // agent, or its clock, was shorter than the probe's answer): conformant if
                // the plant applied what it applies to a missing action.
                (Some(_), true) => {
                    self.closed_early += 1;
                    self.check_missing(round, i, applied, ans);
                }
                (None, true) => self.check_missing(round, i, applied, ans),
                (None, false) => self.findings_for(ans.j, i).fail(format!(
                    "round {round}: agent {i} sent nothing valid, yet it is not listed missing (applied {applied:?})"
                )),
            }
        }
        if ans.j == WITHHOLD {
            let cap = self.period.unwrap_or(self.deadline) + SLACK;
            let waited = at.saturating_sub(ans.sent_at);
            if waited > cap {
                self.withheld.fail(format!(
                    "round {round} closed {:.0} ms after the other actions, over the deadline {:.0} ms + slack",
                    waited.as_secs_f64() * 1e3,
                    (cap - SLACK).as_secs_f64() * 1e3
                ));
            }
        }
    }

    /// Where what happened to agent `i`'s action in script round `j` is counted.
    fn findings_for(&mut self, j: u64, i: usize) -> &mut Findings {
        match j {
            WITHHOLD => &mut self.withheld,
            OUT_OF_WINDOW | FUTURE_DUE if i == 0 => &mut self.window,
            MALFORMED if i <= 1 => &mut self.malformed,
            _ => &mut self.joint,
        }
    }

    /// A probe that sent nothing in-window: the plant may hold its last applied action
    /// (the previous round's) or apply 0; anything else came from a bad message.
    fn check_missing(&mut self, round: u64, i: usize, applied: (f64, f64), ans: &Answered) {
        let held = round
            .checked_sub(1)
            .and_then(|r| self.answered.get(&r))
            .and_then(|prev| prev.expect[i]);
        let zero = applied == (0.0, 0.0);
        let is_held = held.is_some_and(|h| same(applied, h));
        let f = self.findings_for(ans.j, i);
        if zero || is_held {
            f.ok();
        } else {
            f.fail(format!(
                "round {round}: agent {i} sent nothing valid, yet {applied:?} was applied"
            ));
        }
    }

    /// Each probe has a session of its own with its agent's credentials: rewards are
    /// reported with the probe that received them ([`Self::reward_to`]).
    pub fn set_secure(&mut self) {
        self.secure = true;
    }

    /// A reward on key `reward/<key_agent>` received by probe `probe`'s own session
    /// (secure probes): one for another agent is a privacy breach.
    pub fn reward_to(&mut self, probe: usize, key_agent: usize, msg: Result<RewardMsg, Reject>) {
        if probe == key_agent {
            self.privacy.ok();
            self.reward(key_agent, msg);
        } else {
            let round = msg.map_or_else(|_| "?".to_owned(), |m| m.round.to_string());
            self.privacy.fail(format!(
                "probe {probe} (agent-{probe}'s credentials) received agent {key_agent}'s reward of round {round}"
            ));
        }
    }

    /// A reward on key `reward/<key_agent>`, decoded (or refused).
    pub fn reward(&mut self, key_agent: usize, msg: Result<RewardMsg, Reject>) {
        match msg {
            Ok(r) if r.agent == key_agent && key_agent < self.n => {
                self.reward_keys.ok();
                self.rewards
                    .entry(r.round)
                    .or_insert_with(|| vec![0; self.n])[key_agent] += 1;
            }
            Ok(r) => self.reward_keys.fail(format!(
                "agent {}'s reward for round {} on agent {key_agent}'s key",
                r.agent, r.round
            )),
            Err(Reject::Addressee) => self.reward_keys.fail(format!(
                "a reward for another agent on agent {key_agent}'s key"
            )),
            Err(e) => self.undecodable("reward", e),
        }
    }

    /// The verdict table.
    pub fn verdicts(&self) -> Vec<Verdict> {
        let mut out = vec![self.first_verdict()];
        let bad: Vec<String> = self
            .undecodable
            .iter()
            .map(|(what, n)| format!("{n} {what} message(s) refused by the agents' decoder"))
            .collect();
        out.push(Verdict {
            skipped: false,
            check: "decode",
            pass: bad.is_empty() && self.decoded > 0,
            detail: if !bad.is_empty() {
                bad.join("; ")
            } else if self.decoded == 0 {
                "no plant message to decode".into()
            } else {
                format!(
                    "every plant message ({}) and reward decodes (size, shape, version, dimensions, finite)",
                    self.decoded
                )
            },
        });
        out.push(verdict(
            "round order",
            &self.order,
            "Steps, each the round after the last",
        ));
        out.push(verdict(
            "state continuity",
            &self.continuity,
            "Steps whose s is the previous message's state",
        ));
        let joint = format!(
            "actions applied as sent ({} sent in time but closed out: held or 0 applied, listed missing)",
            self.closed_early
        );
        out.push(verdict("joint action", &self.joint, &joint));
        out.push(self.reward_verdict());
        out.push(if self.secure {
            verdict(
                "reward privacy",
                &self.privacy,
                "each probe, on its agent's credentials, received its own rewards only",
            )
        } else {
            Verdict {
                check: "reward privacy",
                pass: true,
                skipped: true,
                detail: "not checked: without --keys every probe shares one session, and without the run's ACL any session may read every reward key".into(),
            }
        });
        out.push(verdict(
            "missing action",
            &self.withheld,
            "withheld action: listed missing, held or 0, round closed by its deadline",
        ));
        out.push(verdict(
            "out-of-window actions",
            &self.window,
            "a stale and a future action sent after the real one: neither applied, nor the future one in its round",
        ));
        out.push(verdict(
            "malformed actions",
            &self.malformed,
            "checks with garbage, NaN and forged-sender actions: none applied",
        ));
        if let Some(p) = self.period {
            out.push(self.clock_verdict(p));
        }
        out
    }

    fn first_verdict(&self) -> Verdict {
        match (self.first, self.prompt) {
            (Some("prompt"), Some((round, s))) => Verdict {
                skipped: false,
                check: "prompt",
                pass: true,
                detail: format!("the first plant message is a Prompt: round {round}, s = {s}"),
            },
            (Some(_), _) => Verdict {
                skipped: false,
                check: "prompt",
                pass: false,
                detail: "the first plant message is a Step: the plant ran before the probes were ready (check a plant nobody else drives)".into(),
            },
            (None, _) => Verdict {
                skipped: false,
                check: "prompt",
                pass: false,
                detail: "no plant message arrived".into(),
            },
        }
    }

    fn reward_verdict(&self) -> Verdict {
        let mut bad = self.reward_keys.bad.clone();
        for (round, _) in &self.steps {
            match self.rewards.get(round) {
                Some(c) if c.iter().all(|&k| k == 1) => {}
                Some(c) => bad.push(format!("round {round}: rewards per agent {c:?}")),
                None => bad.push(format!("round {round}: no reward")),
            }
        }
        Verdict {
            skipped: false,
            check: "rewards",
            pass: bad.is_empty() && !self.steps.is_empty(),
            detail: if bad.is_empty() {
                format!(
                    "one reward per agent per round on its own key, {} rounds",
                    self.steps.len()
                )
            } else {
                bad.truncate(5);
                bad.join("; ")
            },
        }
    }

    fn clock_verdict(&self, p: Duration) -> Verdict {
        let mut gaps: Vec<f64> = self
            .steps
            .windows(2)
            .map(|w| w[1].1.saturating_sub(w[0].1).as_secs_f64())
            .collect();
        gaps.sort_by(f64::total_cmp);
        let median = gaps.get(gaps.len() / 2).copied().unwrap_or(f64::NAN);
        let want = p.as_secs_f64();
        Verdict {
            skipped: false,
            check: "clock period",
            pass: (0.5 * want..=1.5 * want).contains(&median),
            detail: format!(
                "median Step interval {:.1} ms, period {:.0} ms (within ±50 % asked)",
                median * 1e3,
                want * 1e3
            ),
        }
    }
}

fn verdict(check: &'static str, f: &Findings, what: &str) -> Verdict {
    Verdict {
        skipped: false,
        check,
        pass: f.bad.is_empty() && f.seen > 0,
        detail: if !f.bad.is_empty() {
            f.bad.join("; ")
        } else if f.seen == 0 {
            "not exercised: the plant stopped before this part of the script".into()
        } else {
            format!("{what} ({} checked)", f.seen)
        },
    }
}

#[cfg(test)]
mod tests;
