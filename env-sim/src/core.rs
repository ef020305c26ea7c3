//! The plant's round logic as a sans-IO state machine, [`PlantCore`].
//!
//! The runtime (`lib.rs`, `exec.rs`) turns zenoh callbacks into [`Event`]s, calls
//! [`Core::handle`] with the time since it started, and carries out the [`Command`]s in
//! order. Everything a round depends on lives here and nowhere else: readiness and the
//! start timeout, the action window, the deadline, missing actions, the plant step, the
//! checkpoint cadence, pause and resume, pacing, the round limit and every figure of
//! [`PlantView`].
//!
//! The plant is always in one [`Phase`]:
//!
//! ```text
//! Idle --Start--> Waiting --all ready | start timeout--> (Prompt) --+
//!                                                                   v
//!        +--> Paused --Resume--> Collecting{round k until T} --close (below)-->
//!        |                            ^                                    |
//!        +-------- paused? <----------+---- step, rewards, Step, status ---+
//!                                                     |
//!                                          round limit: Finished
//! ```
//!
//! Two ways to close a round, by `timing.period_ms`:
//! - **barrier** (`period_ms = 0`, training): as soon as every live agent answered, or
//!   once each one that did not has had its own wait (its record, `runtime::deadline`,
//!   capped by `action_deadline_ms`);
//! - **clock** (`period_ms = P > 0`, a field plant): at ticks P ms apart on the plant's
//!   clock, whatever arrived. A tick that comes more than a period late skips the grid
//!   points it missed (counted as overruns), so the plant never runs rounds back to back.
//!
//! **A missing action is held, briefly**: for a live agent whose action was lost or late,
//! the plant applies its last applied action and policy mean (zero-order hold, what an
//! actuator does when a command does not come; 0 if none was applied since this process
//! started) for up to [`HOLD_ROUNDS`] rounds in a row, then 0; for an agent whose
//! liveliness is gone, 0 at once (a controller's actuator goes to its rest value rather
//! than holding a stale command indefinitely: the state moves on, and a command computed
//! for a state many rounds old is no longer one the policy would give). The Step lists
//! both as missing.
//!
//! **Invariant: an action is applied only in the round it names.** The window is
//! `[round, round]` for the round being (or next to be) collected; anything else is
//! counted as stale or future and dropped. Stale and future actions are expected right
//! after a restart, so they are logged at debug level, not as warnings.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

use marl_core::ConfigError;
use marl_core::env::{Environment, Plant};
use protocol::{
    ActionMsg, ControlReply, EdgeCounters, PROTOCOL_VERSION, PlantMsg, PlantStatusMsg, Reject,
    RewardMsg, RunSpec, Timing,
};
use runtime::deadline::{DelayWindow, PLANT_FLOOR_CLEAN, PeerRecord};
use runtime::{Core, Input};
use serde::{Deserialize, Serialize};

#[cfg(test)]
mod tests;

/// Rounds in the moving windows (rounds/s, averaged reward).
pub const WINDOW_ROUNDS: usize = 100;
/// Rounds in a row a live agent's missing action is held at its last applied value
/// before the plant applies 0 instead (a dropout of a few rounds is bridged; a command
/// stale for longer is not applied).
pub const HOLD_ROUNDS: u32 = 3;
/// How often a paused plant republishes its status.
pub const PAUSED_STATUS_EVERY: Duration = Duration::from_secs(1);
/// How often the progress line is logged.
pub const PROGRESS_EVERY: Duration = Duration::from_secs(1);
/// Scheduling slack past the action deadline before a round counts as over it.
pub const DEADLINE_SLACK: Duration = Duration::from_millis(50);
/// Tick-to-tick intervals the percentiles of a clock-driven plant are taken over.
pub const TICK_WINDOW: usize = 1000;

/// What the plant checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlantCheckpoint {
    /// The next round to collect actions for.
    pub round: u64,
    /// State and noise stream.
    pub plant: Plant,
    /// Sum of the averaged rewards of every round so far (the running average's numerator).
    #[serde(default)]
    pub reward_sum: f64,
    /// Rounds in `reward_sum`.
    #[serde(default)]
    pub reward_rounds: u64,
}

/// What the plant exposes on `/state`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlantView {
    /// Run id.
    pub run: String,
    /// Agents in the run.
    pub n: usize,
    /// Round being collected.
    pub round: u64,
    /// Current state s.
    pub s: f64,
    /// Rounds applied since this process started.
    pub rounds_run: u64,
    /// Rounds per second over the last 100 rounds.
    pub rounds_per_second: f64,
    /// Averaged reward of the last round.
    pub mean_reward: f64,
    /// Averaged reward over the last 100 rounds.
    pub mean_reward_window: f64,
    /// Averaged reward over every round of the run (kept across plant restarts).
    pub mean_reward_running: f64,
    /// Whether the run is paused (`control` queryable).
    pub paused: bool,
    /// Missing actions (the last applied one held), total.
    pub missing_actions: u64,
    /// Missing actions in the last round.
    pub last_missing: usize,
    /// Missing actions per agent.
    pub missing_by_agent: BTreeMap<usize, u64>,
    /// Agents whose liveliness the plant sees.
    pub alive: Vec<usize>,
    /// Sum of the waits for actions, milliseconds (mean = sum / rounds_run).
    pub wait_ms_sum: f64,
    /// Wall time since round 0 of this process started, seconds.
    pub elapsed_s: f64,
    /// Longest wait for actions in a round, milliseconds.
    pub max_wait_ms: f64,
    /// Rounds where the wait went past the deadline (should stay 0).
    pub rounds_over_deadline: u64,
    /// Round restored from a checkpoint at start.
    pub restored_round: Option<u64>,
    /// Whether `rounds` were all run.
    pub finished: bool,
    /// Per agent, how its actions fared (delivered / late / missing) and how long the
    /// plant waits for it now.
    #[serde(default)]
    pub actions: BTreeMap<usize, EdgeCounters>,
    /// The clock's period, ms (0: barrier rounds).
    #[serde(default)]
    pub period_ms: u64,
    /// Median tick-to-tick interval over the last ticks, ms (clock mode).
    #[serde(default)]
    pub tick_p50_ms: f64,
    /// 99th percentile tick-to-tick interval over the last ticks, ms (clock mode).
    #[serde(default)]
    pub tick_p99_ms: f64,
    /// Ticks that came more than a period late (grid points skipped).
    #[serde(default)]
    pub overruns: u64,
    /// Gossip edges heard in the agents' last closed rounds, summed over the actions of
    /// the last round applied (each agent reports its own; the plant sees no gossip).
    #[serde(default)]
    pub edges_heard: u64,
    /// Gossip edges intended in the same rounds (the sum of the agents' degrees).
    #[serde(default)]
    pub edges_intended: u64,
    /// Round of the newest checkpoint on disk (written and synced). The plant hands its
    /// checkpoints to a writer thread and never waits for it, so under a slow disk this
    /// trails the cadence; a kill -9 resumes from here. Filled in by the executor, which
    /// owns the writer.
    #[serde(default)]
    pub checkpoint_on_disk: Option<u64>,
    /// Checkpoints replaced by a newer one before the writer got to them (a slow disk).
    #[serde(default)]
    pub checkpoints_superseded: u64,
}

/// Actions the core refused because of their round (the decoder's own rejections are
/// counted by the runtime, before an action becomes an [`Event`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WindowRejects {
    /// Actions for a round already closed.
    pub stale: u64,
    /// Actions for a round not open yet.
    pub future: u64,
}

impl WindowRejects {
    /// Both counts.
    pub fn total(&self) -> u64 {
        self.stale + self.future
    }
}

/// What HTTP shows: the view and the core's window rejections.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlantSnapshot {
    /// The view (`/state`).
    pub view: PlantView,
    /// Out-of-window actions (merged into `/metrics`).
    pub rejects: WindowRejects,
}

/// Everything the plant reacts to.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// The runtime is set up (queryables, subscribers, publishers declared): wait for the
    /// agents, then prompt.
    Start,
    /// A decoded action (sender id checked against its key, finite numbers).
    Action(ActionMsg),
    /// Agent `agent`'s liveliness token appeared (`up`) or went away.
    Alive {
        /// The agent.
        agent: usize,
        /// Whether its token is present.
        up: bool,
    },
    /// Agent `agent`'s readiness token appeared (`up`) or went away.
    Ready {
        /// The agent.
        agent: usize,
        /// Whether its token is present.
        up: bool,
    },
    /// A decoded control request; the runtime holds the query under `id` until the core
    /// answers with [`Command::Reply`].
    Control {
        /// The runtime's handle on the pending query.
        id: u64,
        /// What is asked.
        command: protocol::Command,
    },
    /// The process is stopping: checkpoint where the run stands.
    Shutdown,
}

/// A line of the plant's log that belongs to the round logic.
#[derive(Clone, Debug, PartialEq)]
pub enum LogLine {
    /// Round logic starts (every agent ready, or the start timeout passed).
    Starting {
        /// Agents ready.
        ready: usize,
        /// Agents in the run.
        n: usize,
        /// First round of this incarnation.
        round: u64,
    },
    /// The run holds before collecting `round`.
    Paused {
        /// The round on hold.
        round: u64,
    },
    /// The run goes on with `round`.
    Resumed {
        /// The round collected next.
        round: u64,
    },
    /// A control request was answered.
    Control {
        /// The request.
        command: protocol::Command,
        /// Whether the run is paused now.
        paused: bool,
    },
    /// The once-a-second progress line.
    Progress {
        /// Next round.
        round: u64,
        /// Rounds/s over the window.
        rounds_per_second: f64,
        /// Averaged reward over the window.
        reward_window: f64,
        /// Missing actions so far.
        missing_actions: u64,
        /// Agents alive.
        alive: usize,
        /// Agents in the run.
        n: usize,
        /// Gossip edges heard and intended over the window, as the agents' actions
        /// reported them.
        edges_heard: u64,
        /// See `edges_heard`.
        edges_intended: u64,
    },
    /// Agents act, but over a whole progress window not one of them heard any intended
    /// neighbour's gossip: consensus is not running (logged once until an edge is heard).
    NoConsensus {
        /// Next round.
        round: u64,
        /// Intended edges over the window.
        edges_intended: u64,
    },
    /// An action outside the window (`count`: so far for this reason; logged on powers of
    /// two).
    OutOfWindow {
        /// [`Reject::Stale`] or [`Reject::Future`].
        reason: Reject,
        /// Rejections for this reason so far.
        count: u64,
    },
    /// The round limit was reached.
    Finished {
        /// Next round.
        round: u64,
        /// Rounds applied by this process.
        rounds_run: u64,
    },
}

/// What the plant asks its runtime to do, in order.
#[derive(Clone, Debug)]
pub enum Command {
    /// Publish on the `plant` key (Prompt or Step).
    Plant(PlantMsg),
    /// Publish agent `agent`'s private reward on its own key.
    Reward(RewardMsg),
    /// Publish the status message for dashboards.
    Status(PlantStatusMsg),
    /// Save the checkpoint.
    Checkpoint(Box<PlantCheckpoint>),
    /// Answer the pending control query `id`.
    Reply {
        /// The query's handle (see [`Event::Control`]).
        id: u64,
        /// The answer.
        reply: ControlReply,
    },
    /// The view changed: replace the snapshot HTTP reads.
    View(Box<PlantSnapshot>),
    /// A round's wait for actions (for the wait histogram).
    ActionWait(Duration),
    /// Log a line.
    Log(LogLine),
    /// The round limit was reached and checkpointed: stop the loop.
    Finished,
}

/// "Collecting the actions of round `round` until `deadline`".
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Collecting {
    /// The round whose actions are collected.
    pub round: u64,
    /// When collection began (the round's start; action delays count from here).
    pub started: Duration,
    /// The latest the round closes: `started + action_deadline_ms` (barrier), the tick
    /// (clock). Under adaptive deadlines a barrier round closes earlier, once every live
    /// agent answered or had its own wait.
    pub deadline: Duration,
}

/// Where the plant stands.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Phase {
    /// Before [`Event::Start`].
    Idle,
    /// Waiting for every agent to be ready, at most until `start_by`.
    Waiting {
        /// The start timeout.
        start_by: Duration,
    },
    /// Holding before the next round; the status goes out again at `status_at`.
    Paused {
        /// Next status republication.
        status_at: Duration,
    },
    /// Collecting a round's actions.
    Collecting(Collecting),
    /// The round limit was reached (checkpointed).
    Finished,
    /// Stopped by [`Event::Shutdown`] (checkpointed).
    Stopped,
}

/// The moving windows and clocks behind the view's rates.
#[derive(Clone, Debug, Default)]
struct Windows {
    /// Averaged rewards of the last rounds.
    rewards: VecDeque<f64>,
    /// When the last rounds closed.
    closes: VecDeque<Duration>,
    /// When round logic started (`elapsed_s`).
    run_started: Duration,
    /// When the progress line was last logged.
    last_log: Duration,
    /// Gossip edges the agents that acted since the last progress line heard on, and
    /// intended (summed over their actions).
    edges_heard: u64,
    edges_intended: u64,
    /// A progress window with intended edges and not one heard was reported, and no edge
    /// was heard since.
    warned_no_consensus: bool,
}

fn push_bounded<T>(q: &mut VecDeque<T>, x: T) {
    if q.len() == WINDOW_ROUNDS {
        q.pop_front();
    }
    q.push_back(x);
}

/// The plant's round logic (see the module doc).
#[derive(Clone, Debug)]
pub struct PlantCore {
    n: usize,
    env: Environment,
    timing: Timing,
    checkpoint_every: u64,
    /// Stop after this many rounds of this process.
    rounds_limit: Option<u64>,
    plant: Plant,
    /// The round being, or next to be, collected (the action window).
    round: u64,
    reward_sum: f64,
    reward_rounds: u64,
    phase: Phase,
    paused: bool,
    alive: BTreeSet<usize>,
    ready: BTreeSet<usize>,
    /// The actions of `round`, by agent (latest wins), with when each arrived.
    actions: Vec<Option<(ActionMsg, Duration)>>,
    /// Each agent's last applied action and mean (held when its action is missing).
    held: Vec<(f64, f64)>,
    /// Each agent's rounds in a row without its own action applied.
    missed_in_a_row: Vec<u32>,
    /// Each agent's record of action delays.
    records: Vec<PeerRecord>,
    /// When the wait for each agent's action ends in the open round (barrier mode).
    until: Vec<Duration>,
    /// The last closed round and when it began (a late action for it goes to its agent's
    /// record).
    closed: Option<(u64, Duration)>,
    /// Clock mode: the next tick, and when the last one fired (none after a pause).
    next_tick: Option<Duration>,
    last_tick: Option<Duration>,
    ticks: DelayWindow,
    windows: Windows,
    view: PlantView,
    rejects: WindowRejects,
    /// The round of the last checkpoint written, so the round limit does not save twice.
    saved_round: Option<u64>,
    /// The view changed since the last snapshot.
    dirty: bool,
}

impl PlantCore {
    /// The plant of `spec`, fresh or resumed from `restored`, stopping after `rounds`
    /// rounds of this process if given.
    pub fn new(
        spec: &RunSpec,
        rounds: Option<u64>,
        restored: Option<PlantCheckpoint>,
    ) -> Result<Self, ConfigError> {
        spec.config.validate()?;
        let n = spec.config.n;
        let restored_round = restored.as_ref().map(|c| c.round);
        let ck = restored.unwrap_or_else(|| PlantCheckpoint {
            round: 0,
            plant: Plant::new(&spec.config),
            reward_sum: 0.0,
            reward_rounds: 0,
        });
        let view = PlantView {
            run: spec.run.clone(),
            n,
            period_ms: spec.timing.period_ms,
            round: ck.round,
            s: ck.plant.state(),
            restored_round,
            mean_reward_running: if ck.reward_rounds > 0 {
                ck.reward_sum / ck.reward_rounds as f64
            } else {
                0.0
            },
            ..PlantView::default()
        };
        Ok(Self {
            n,
            env: Environment::draw(&spec.config),
            timing: spec.timing.clone(),
            checkpoint_every: spec.checkpoint_every.max(1),
            rounds_limit: rounds,
            plant: ck.plant,
            round: ck.round,
            reward_sum: ck.reward_sum,
            reward_rounds: ck.reward_rounds,
            phase: Phase::Idle,
            paused: false,
            alive: BTreeSet::new(),
            ready: BTreeSet::new(),
            actions: vec![None; n],
            held: vec![(0.0, 0.0); n],
            missed_in_a_row: vec![0; n],
            records: vec![PeerRecord::default(); n],
            until: vec![Duration::ZERO; n],
            closed: None,
            next_tick: None,
            last_tick: None,
            ticks: DelayWindow::new(TICK_WINDOW),
            windows: Windows::default(),
            view,
            rejects: WindowRejects::default(),
            saved_round: None,
            dirty: true,
        })
    }

    /// Where the plant stands.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The view as HTTP shows it.
    pub fn view(&self) -> &PlantView {
        &self.view
    }

    /// The view and the window rejections.
    pub fn snapshot(&self) -> PlantSnapshot {
        PlantSnapshot {
            view: self.view.clone(),
            rejects: self.rejects,
        }
    }

    /// What a checkpoint taken now holds.
    pub fn checkpoint(&self) -> PlantCheckpoint {
        PlantCheckpoint {
            round: self.round,
            plant: self.plant.clone(),
            reward_sum: self.reward_sum,
            reward_rounds: self.reward_rounds,
        }
    }

    fn save(&mut self, out: &mut Vec<Command>) {
        self.saved_round = Some(self.round);
        out.push(Command::Checkpoint(Box::new(self.checkpoint())));
    }

    fn on_event(&mut self, now: Duration, ev: Event, out: &mut Vec<Command>) {
        match ev {
            Event::Start => self.on_start(now, out),
            Event::Action(msg) => self.on_action(now, msg, out),
            Event::Alive { agent, up } => self.on_alive(now, agent, up, out),
            Event::Ready { agent, up } => {
                if agent < self.n {
                    set(&mut self.ready, agent, up);
                    self.check_start(now, out);
                }
            }
            Event::Control { id, command } => self.on_control(now, id, command, out),
            Event::Shutdown => {
                if !matches!(self.phase, Phase::Finished | Phase::Stopped) {
                    self.save(out);
                }
                self.phase = Phase::Stopped;
            }
        }
    }

    fn on_timer(&mut self, now: Duration, out: &mut Vec<Command>) {
        match self.phase {
            Phase::Waiting { .. } => self.check_start(now, out),
            Phase::Collecting(c) if self.close_at(&c).is_some_and(|t| now >= t) => {
                self.close_round(now, c, out);
            }
            Phase::Paused { status_at } if now >= status_at => {
                out.push(Command::Status(self.status()));
                self.phase = Phase::Paused {
                    status_at: now + PAUSED_STATUS_EVERY,
                };
            }
            // Early or spurious: the armed time is asked again.
            _ => {}
        }
    }

    fn on_start(&mut self, now: Duration, out: &mut Vec<Command>) {
        if self.phase != Phase::Idle {
            return;
        }
        self.phase = Phase::Waiting {
            start_by: now + Duration::from_millis(self.timing.start_timeout_ms),
        };
        self.check_start(now, out);
    }

    /// Starts round logic once every agent is ready or the start timeout passed: asks
    /// for the first actions of this incarnation with a Prompt at the (restored) round.
    fn check_start(&mut self, now: Duration, out: &mut Vec<Command>) {
        let Phase::Waiting { start_by } = self.phase else {
            return;
        };
        if self.ready.len() < self.n && now < start_by {
            return;
        }
        out.push(Command::Log(LogLine::Starting {
            ready: self.ready.len(),
            n: self.n,
            round: self.round,
        }));
        self.windows.run_started = now;
        self.windows.last_log = now;
        // Actions heard before the start answer no Prompt of this incarnation.
        self.actions.fill(None);
        out.push(Command::Plant(PlantMsg::Prompt {
            v: PROTOCOL_VERSION,
            round: self.round,
            s: self.plant.state(),
        }));
        self.begin_round(now, out);
    }

    /// The top of a round: hold if paused, else collect `self.round`.
    fn begin_round(&mut self, now: Duration, out: &mut Vec<Command>) {
        if self.paused {
            self.view.paused = true;
            self.dirty = true;
            out.push(Command::Log(LogLine::Paused { round: self.round }));
            out.push(Command::Status(self.status()));
            self.phase = Phase::Paused {
                status_at: now + PAUSED_STATUS_EVERY,
            };
            // The clock starts again at the resume: the pause is not a tick interval.
            self.next_tick = None;
            self.last_tick = None;
            return;
        }
        let deadline = match self.period() {
            Some(p) => *self.next_tick.get_or_insert(now + p),
            None => now + Duration::from_millis(self.timing.action_deadline_ms),
        };
        let cap = Duration::from_millis(self.timing.action_deadline_ms);
        for (until, rec) in self.until.iter_mut().zip(&self.records) {
            *until = (now + rec.wait(self.timing.deadlines, cap, PLANT_FLOOR_CLEAN)).min(deadline);
        }
        let c = Collecting {
            round: self.round,
            started: now,
            deadline,
        };
        self.phase = Phase::Collecting(c);
        // Actions that came while paused may complete the round at once.
        self.close_if_complete(now, out);
    }

    /// The clock's period (clock mode), or `None` (barrier rounds).
    fn period(&self) -> Option<Duration> {
        (self.timing.period_ms > 0).then(|| Duration::from_millis(self.timing.period_ms))
    }

    /// When the round `c` closes if no further action comes: the tick (clock); else the
    /// latest wait among the live agents that have not answered, or the round's deadline
    /// while no agent is alive; `None` once every live agent answered.
    fn close_at(&self, c: &Collecting) -> Option<Duration> {
        if self.period().is_some() || self.alive.is_empty() {
            return Some(c.deadline);
        }
        self.alive
            .iter()
            .filter(|&&j| self.actions[j].is_none())
            .map(|&j| self.until[j])
            .max()
    }

    fn on_action(&mut self, now: Duration, msg: ActionMsg, out: &mut Vec<Command>) {
        if msg.agent >= self.n || matches!(self.phase, Phase::Finished | Phase::Stopped) {
            return;
        }
        let reason = if msg.round < self.round {
            Reject::Stale
        } else if msg.round > self.round {
            Reject::Future
        } else {
            let agent = msg.agent;
            self.actions[agent] = Some((msg, now));
            self.close_if_complete(now, out);
            return;
        };
        if reason == Reject::Stale {
            self.late(now, &msg);
        }
        let count = match reason {
            Reject::Stale => &mut self.rejects.stale,
            _ => &mut self.rejects.future,
        };
        *count += 1;
        let count = *count;
        self.dirty = true;
        if count.is_power_of_two() {
            out.push(Command::Log(LogLine::OutOfWindow { reason, count }));
        }
    }

    fn on_alive(&mut self, now: Duration, agent: usize, up: bool, out: &mut Vec<Command>) {
        if agent >= self.n {
            return;
        }
        set(&mut self.alive, agent, up);
        self.view.alive = self.alive.iter().copied().collect();
        self.dirty = true;
        // An agent that went away no longer holds the round up.
        self.close_if_complete(now, out);
    }

    fn on_control(
        &mut self,
        now: Duration,
        id: u64,
        command: protocol::Command,
        out: &mut Vec<Command>,
    ) {
        match command {
            protocol::Command::Pause => self.paused = true,
            protocol::Command::Resume => self.paused = false,
            protocol::Command::Status => {}
        }
        self.view.paused = self.paused;
        self.dirty = true;
        out.push(Command::Log(LogLine::Control {
            command,
            paused: self.paused,
        }));
        out.push(Command::Reply {
            id,
            reply: ControlReply {
                v: PROTOCOL_VERSION,
                paused: self.paused,
                round: self.round,
            },
        });
        if !self.paused && matches!(self.phase, Phase::Paused { .. }) {
            out.push(Command::Log(LogLine::Resumed { round: self.round }));
            self.begin_round(now, out);
        }
    }

    /// An action for the round just closed (or an older one): late on its agent's edge,
    /// and in its record when it is for the round just closed.
    fn late(&mut self, now: Duration, msg: &ActionMsg) {
        self.view.actions.entry(msg.agent).or_default().late += 1;
        if let Some((round, started)) = self.closed
            && round == msg.round
        {
            self.records[msg.agent].late(
                now.saturating_sub(started),
                PLANT_FLOOR_CLEAN,
                self.timing.deadlines,
            );
        }
    }

    /// Closes the round being collected once it is due (barrier mode: every live agent
    /// answered or had its wait; a clock-driven round waits for its tick).
    fn close_if_complete(&mut self, now: Duration, out: &mut Vec<Command>) {
        let Phase::Collecting(c) = self.phase else {
            return;
        };
        if self.period().is_none() && self.close_at(&c).is_none_or(|t| now >= t) {
            self.close_round(now, c, out);
        }
    }

    /// The joint action of round `c`: every agent's action, the held one for a missing
    /// agent, and who was missing; feeds each agent's record and counters.
    fn joint_action(&mut self, c: &Collecting) -> (Vec<f64>, Vec<f64>, Vec<usize>) {
        let mut actions = vec![0.0; self.n];
        let mut means = vec![0.0; self.n];
        let mut missing = Vec::new();
        let cap = Duration::from_millis(self.timing.action_deadline_ms);
        self.view.edges_heard = 0;
        self.view.edges_intended = 0;
        for i in 0..self.n {
            let edge = self.view.actions.entry(i).or_default();
            let rec = &mut self.records[i];
            match self.actions[i].take() {
                Some((m, at)) => {
                    self.view.edges_heard += m.heard as u64;
                    self.view.edges_intended += m.degree as u64;
                    self.windows.edges_heard += m.heard as u64;
                    self.windows.edges_intended += m.degree as u64;
                    self.held[i] = (m.a, m.eta);
                    self.missed_in_a_row[i] = 0;
                    edge.delivered += 1;
                    rec.arrived(at.saturating_sub(c.started));
                }
                None => {
                    missing.push(i);
                    edge.missing += 1;
                    // An agent known gone is not a lossy link; its record is kept.
                    if self.alive.contains(&i) {
                        rec.missed();
                    }
                }
            }
            // Lost or late from a live agent: hold, for a few rounds; from one gone, or
            // missing for longer: its safe value, 0. An action that arrived is applied
            // whatever the liveliness view says (the token may lag a reconnect): applying
            // anything else would teach the agent from an action it did not take.
            if missing.last() == Some(&i) {
                self.missed_in_a_row[i] = self.missed_in_a_row[i].saturating_add(1);
                if !self.alive.contains(&i) || self.missed_in_a_row[i] > HOLD_ROUNDS {
                    self.held[i] = (0.0, 0.0);
                }
            }
            (actions[i], means[i]) = self.held[i];
            edge.wait_ms = millis(rec.wait(self.timing.deadlines, cap, PLANT_FLOOR_CLEAN));
            edge.delay_p90_ms = millis(rec.p90());
        }
        (actions, means, missing)
    }

    /// Applies round `c.round`: steps the plant, sends every agent its reward then the
    /// Step, updates the view, checkpoints on the cadence, then finishes, paces or goes on.
    fn close_round(&mut self, now: Duration, c: Collecting, out: &mut Vec<Command>) {
        debug_assert_eq!(c.round, self.round, "collecting the open round");
        let waited = now.saturating_sub(c.started);
        out.push(Command::ActionWait(waited));
        self.closed = Some((c.round, c.started));
        let (actions, means, missing) = self.joint_action(&c);
        let step = self.plant.step(&self.env, &actions);
        let rbar = step.rewards.iter().sum::<f64>() / self.n as f64;
        self.reward_sum += rbar;
        self.reward_rounds += 1;
        // The next round's actions may arrive as soon as Step is out: the window moves now.
        let round = self.round;
        self.round += 1;
        for (agent, &reward) in step.rewards.iter().enumerate() {
            out.push(Command::Reward(RewardMsg {
                v: PROTOCOL_VERSION,
                round,
                agent,
                reward,
            }));
        }
        out.push(Command::Plant(PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round,
            s: step.s,
            actions,
            means,
            s_next: step.s_next,
            missing: missing.clone(),
        }));
        self.record(now, rbar, waited, &missing, step.s_next);
        out.push(Command::Status(self.status()));
        self.progress(now, out);
        if self.round % self.checkpoint_every == 0 {
            self.save(out);
        }
        if self.rounds_limit.is_some_and(|l| self.view.rounds_run >= l) {
            self.finish(out);
            return;
        }
        if let Some(p) = self.period() {
            self.tick(now, c.deadline, p);
        }
        self.begin_round(now, out);
    }

    /// Clock mode, after the tick due at `due` fired at `now`: the interval since the last
    /// tick, and the next tick on the grid (skipping the points already past).
    fn tick(&mut self, now: Duration, due: Duration, p: Duration) {
        if let Some(last) = self.last_tick {
            self.ticks.push(now.saturating_sub(last));
            self.view.tick_p50_ms = millis(self.ticks.quantile(0.5));
            self.view.tick_p99_ms = millis(self.ticks.quantile(0.99));
        }
        self.last_tick = Some(now);
        let mut next = due + p;
        if next <= now {
            let behind = (now - due).as_nanos() / p.as_nanos().max(1);
            let skipped = behind as u32;
            self.view.overruns += u64::from(skipped);
            next = due + p * (skipped + 1);
        }
        self.next_tick = Some(next);
    }

    /// The view after a round (the round counter already moved on).
    fn record(&mut self, now: Duration, rbar: f64, waited: Duration, missing: &[usize], s: f64) {
        let w = &mut self.windows;
        push_bounded(&mut w.rewards, rbar);
        push_bounded(&mut w.closes, now);
        let v = &mut self.view;
        v.round = self.round;
        v.s = s;
        v.rounds_run += 1;
        v.mean_reward = rbar;
        v.mean_reward_window = w.rewards.iter().sum::<f64>() / w.rewards.len() as f64;
        v.mean_reward_running = self.reward_sum / self.reward_rounds as f64;
        v.last_missing = missing.len();
        v.paused = self.paused;
        if let (Some(first), Some(last), true) =
            (w.closes.front(), w.closes.back(), w.closes.len() > 1)
        {
            let span = last.saturating_sub(*first);
            v.rounds_per_second = (w.closes.len() - 1) as f64 / span.as_secs_f64().max(1e-9);
        }
        v.missing_actions += missing.len() as u64;
        for &i in missing {
            *v.missing_by_agent.entry(i).or_default() += 1;
        }
        let waited_ms = waited.as_secs_f64() * 1e3;
        v.max_wait_ms = v.max_wait_ms.max(waited_ms);
        v.wait_ms_sum += waited_ms;
        v.elapsed_s = now.saturating_sub(w.run_started).as_secs_f64();
        // A small slack covers scheduling; anything beyond it is a bug worth seeing.
        let barrier = self.timing.period_ms == 0;
        if barrier
            && waited > Duration::from_millis(self.timing.action_deadline_ms) + DEADLINE_SLACK
        {
            v.rounds_over_deadline += 1;
        }
        self.dirty = true;
    }

    fn progress(&mut self, now: Duration, out: &mut Vec<Command>) {
        if now.saturating_sub(self.windows.last_log) < PROGRESS_EVERY {
            return;
        }
        self.windows.last_log = now;
        let w = &mut self.windows;
        let (heard, intended) = (
            std::mem::take(&mut w.edges_heard),
            std::mem::take(&mut w.edges_intended),
        );
        out.push(Command::Log(LogLine::Progress {
            round: self.round,
            rounds_per_second: self.view.rounds_per_second,
            reward_window: self.view.mean_reward_window,
            missing_actions: self.view.missing_actions,
            alive: self.alive.len(),
            n: self.n,
            edges_heard: heard,
            edges_intended: intended,
        }));
        if heard > 0 {
            w.warned_no_consensus = false;
        } else if intended > 0 && !w.warned_no_consensus {
            w.warned_no_consensus = true;
            out.push(Command::Log(LogLine::NoConsensus {
                round: self.round,
                edges_intended: intended,
            }));
        }
    }

    fn finish(&mut self, out: &mut Vec<Command>) {
        self.view.finished = true;
        self.dirty = true;
        out.push(Command::Log(LogLine::Finished {
            round: self.round,
            rounds_run: self.view.rounds_run,
        }));
        if self.saved_round != Some(self.round) {
            self.save(out);
        }
        self.phase = Phase::Finished;
        // `Finished` stops the loop: nothing after it is carried out, so the last view
        // goes first.
        self.dirty = false;
        out.push(Command::View(Box::new(self.snapshot())));
        out.push(Command::Finished);
    }

    /// The per-round status message for dashboards.
    fn status(&self) -> PlantStatusMsg {
        let v = &self.view;
        PlantStatusMsg {
            v: PROTOCOL_VERSION,
            round: v.round,
            s: v.s,
            reward: v.mean_reward,
            reward_window: v.mean_reward_window,
            reward_running: v.mean_reward_running,
            rounds_per_second: v.rounds_per_second,
            missing: v.last_missing,
            alive: v.alive.clone(),
            paused: v.paused,
            period_ms: v.period_ms,
            tick_p50_ms: v.tick_p50_ms,
            tick_p99_ms: v.tick_p99_ms,
            edges_heard: v.edges_heard,
            edges_intended: v.edges_intended,
        }
    }
}

fn millis(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn set(s: &mut BTreeSet<usize>, agent: usize, up: bool) {
    if up {
        s.insert(agent);
    } else {
        s.remove(&agent);
    }
}

impl Core for PlantCore {
    type Event = Event;
    type Command = Command;

    fn handle(&mut self, now: Duration, input: Input<Event>, out: &mut Vec<Command>) {
        match input {
            Input::Event(ev) => self.on_event(now, ev, out),
            Input::Timer => self.on_timer(now, out),
        }
        if std::mem::take(&mut self.dirty) {
            out.push(Command::View(Box::new(self.snapshot())));
        }
    }

    fn wake_at(&self) -> Option<Duration> {
        match self.phase {
            Phase::Waiting { start_by } => Some(start_by),
            Phase::Paused { status_at } => Some(status_at),
            Phase::Collecting(c) => self.close_at(&c),
            Phase::Idle | Phase::Finished | Phase::Stopped => None,
        }
    }
}
