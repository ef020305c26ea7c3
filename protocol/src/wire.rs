//! Wire types and the one validating decode path.
//!
//! Every message carries the protocol version `v`. Decoders check: size cap, shape,
//! version, sender id in the key == id in the payload, addressee, dimensions from the run
//! spec, finiteness, and the round window (each decoder's exact order is in
//! docs/PLANT-PROTOCOL.md section 3.7). A failure is a [`Reject`] reason,
//! counted in [`RejectCounters`]; a rejected message is never used. Replies go the same
//! way: [`decode_spec`] (the plant's run spec, checked as a run: run id, configuration,
//! timing), [`decode_control_reply`], and [`crate::view::decode_state`] (an agent's state).
//!
//! Two encodings. The per-round messages ([`PlantMsg`], [`RewardMsg`], [`ActionMsg`],
//! [`GossipMsg`]) are binary ([`encode_round`], postcard: f64 as its 8 bytes, so exact
//! by construction): every agent decodes the joint action (2N floats) and its
//! neighbours' critics each round, and JSON float parsing was a quarter of a round's CPU.
//! Everything else (spec, telemetry, status, control, state) is JSON ([`encode`]), for
//! people and tools.

use std::sync::atomic::{AtomicU64, Ordering};

use marl_core::RunConfig;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Version of this contract; a message of another version is rejected.
pub const PROTOCOL_VERSION: u32 = 5;

/// Timing of a run (all in milliseconds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// How long an agent waits for its neighbours' gossip in a round.
    pub gossip_deadline_ms: u64,
    /// How long the plant waits for an agent's action in barrier rounds before it counts
    /// as missing (then held, see docs/PLANT-PROTOCOL.md section 8.4).
    pub action_deadline_ms: u64,
    /// Fixed control period; 0 = as fast as the barrier allows (training).
    pub period_ms: u64,
    /// How long the plant waits for every agent to be ready before round 0.
    pub start_timeout_ms: u64,
    /// Whether the deadlines above are waited out in full or adapt to each peer.
    #[serde(default)]
    pub deadlines: Deadlines,
}

/// How waits are set (a run spec's choice, `--deadlines`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Deadlines {
    /// Follow each peer's record (`runtime::deadline`), capped by the configured deadline.
    #[default]
    Adaptive,
    /// As `Adaptive`, and a message that comes after its round closed but within the
    /// clean floor counts as slow, not lost (`runtime::deadline`): for a host whose cores
    /// are all busy (N = 20 containers on two), where delays spread and retransmissions
    /// are rare; on lossy links `Adaptive` keeps the faster pace.
    Loaded,
    /// Always the configured deadline: every message that comes within it is used.
    Fixed,
}

impl std::str::FromStr for Deadlines {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "adaptive" => Ok(Self::Adaptive),
            "loaded" => Ok(Self::Loaded),
            "fixed" => Ok(Self::Fixed),
            other => Err(format!(
                "deadlines must be adaptive, loaded or fixed, not {other:?}"
            )),
        }
    }
}

impl std::fmt::Display for Deadlines {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Adaptive => "adaptive",
            Self::Loaded => "loaded",
            Self::Fixed => "fixed",
        })
    }
}

/// Longest deadline, period or start timeout a run spec may ask for (one hour): a larger
/// value is a typo, and it is added to clock readings.
pub const TIMING_MS_MAX: u64 = 3_600_000;

/// A [`Timing`] no run can keep.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum TimingError {
    /// Agents answer after their gossip wait, so the plant must wait longer.
    #[error(
        "action_deadline_ms ({action}) must exceed gossip_deadline_ms ({gossip}): agents answer after their gossip wait"
    )]
    ActionNotAfterGossip {
        /// The gossip deadline, ms.
        gossip: u64,
        /// The action deadline, ms.
        action: u64,
    },
    /// A value over [`TIMING_MS_MAX`].
    #[error("{field} = {value} is over {TIMING_MS_MAX} ms")]
    TooLong {
        /// The field.
        field: &'static str,
        /// Its value, ms.
        value: u64,
    },
}

impl Timing {
    /// Checks that a run can keep this timing.
    pub fn validate(&self) -> Result<(), TimingError> {
        for (field, value) in [
            ("gossip_deadline_ms", self.gossip_deadline_ms),
            ("action_deadline_ms", self.action_deadline_ms),
            ("period_ms", self.period_ms),
            ("start_timeout_ms", self.start_timeout_ms),
        ] {
            if value > TIMING_MS_MAX {
                return Err(TimingError::TooLong { field, value });
            }
        }
        if self.action_deadline_ms <= self.gossip_deadline_ms {
            return Err(TimingError::ActionNotAfterGossip {
                gossip: self.gossip_deadline_ms,
                action: self.action_deadline_ms,
            });
        }
        Ok(())
    }
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            gossip_deadline_ms: 400,
            action_deadline_ms: 1000,
            period_ms: 0,
            start_timeout_ms: 30_000,
            deadlines: Deadlines::Adaptive,
        }
    }
}

/// The run spec the plant serves: all an agent needs besides its id. On the wire it is
/// [`WireSpec`](crate::spec_form::WireSpec): the agents' part apart from the plant's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(
    try_from = "crate::spec_form::WireSpec",
    into = "crate::spec_form::WireSpec"
)]
pub struct RunSpec {
    /// Protocol version.
    pub v: u32,
    /// Run id (the key prefix).
    pub run: String,
    /// The algorithm's configuration (N, seed, presets, stepsizes, topology).
    pub config: RunConfig,
    /// Deadlines and pacing.
    pub timing: Timing,
    /// Agents checkpoint every this many rounds.
    pub checkpoint_every: u64,
}

impl From<RunSpec> for crate::spec_form::WireSpec {
    fn from(s: RunSpec) -> Self {
        Self::from_spec(s.v, &s.run, &s.config, &s.timing, s.checkpoint_every)
    }
}

impl TryFrom<crate::spec_form::WireSpec> for RunSpec {
    type Error = crate::spec_form::FormError;
    fn try_from(w: crate::spec_form::WireSpec) -> Result<Self, Self::Error> {
        Ok(RunSpec {
            config: w.config()?,
            v: w.v,
            run: w.run,
            timing: w.timing,
            checkpoint_every: w.checkpoint_every,
        })
    }
}

/// A run spec refused: the counted reason, and for people what exactly.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
#[error("{reason}: {detail}")]
pub struct BadSpec {
    /// The reason, as counted.
    pub reason: Reject,
    /// What exactly (`n = 1 is out of range: 2 <= n <= 1000`, ...).
    pub detail: String,
}

impl BadSpec {
    fn new(reason: Reject, detail: impl Into<String>) -> Self {
        Self {
            reason,
            detail: detail.into(),
        }
    }
}

impl RunSpec {
    /// Checks what a run needs beyond the shape: this protocol version, a run id usable
    /// as a key prefix, a valid configuration, a timing a run can keep, a checkpoint
    /// interval of at least one round.
    pub fn validate(&self) -> Result<(), BadSpec> {
        if self.v != PROTOCOL_VERSION {
            return Err(BadSpec::new(
                Reject::Version,
                format!(
                    "protocol version {} (this build speaks {PROTOCOL_VERSION})",
                    self.v
                ),
            ));
        }
        crate::Keys::new(&self.run).map_err(|e| BadSpec::new(Reject::Sender, e.to_string()))?;
        let invalid = |e: &dyn std::fmt::Display| BadSpec::new(Reject::Invalid, e.to_string());
        self.config.validate().map_err(|e| invalid(&e))?;
        self.timing.validate().map_err(|e| invalid(&e))?;
        if self.checkpoint_every == 0 {
            return Err(invalid(&"checkpoint_every must be at least 1"));
        }
        Ok(())
    }
}

/// What the plant publishes on its `plant` key.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum PlantMsg {
    /// "Act in state `s` for round `round`": bootstrapping, and after a plant restart.
    Prompt {
        /// Protocol version.
        v: u32,
        /// Round whose action is asked for.
        round: u64,
        /// The state.
        s: f64,
    },
    /// Round `round` was applied: `(s_k, a_k, m_k) -> s_{k+1}`. Agents answer with
    /// their action for round `round + 1`.
    Step {
        /// Protocol version.
        v: u32,
        /// Round k.
        round: u64,
        /// State `s_k`.
        s: f64,
        /// Joint action `a_k` as applied (a missing agent's is held for a few rounds,
        /// then 0).
        actions: Vec<f64>,
        /// Policy means `m_k` (held or 0 for a missing agent, as its action).
        means: Vec<f64>,
        /// Next state `s_{k+1}`.
        s_next: f64,
        /// Agents whose action was missing this round.
        missing: Vec<usize>,
    },
}

impl PlantMsg {
    /// Round of the message.
    pub fn round(&self) -> u64 {
        match self {
            Self::Prompt { round, .. } | Self::Step { round, .. } => *round,
        }
    }
}

/// Agent i's private reward `r_{k+1}^i` for round k.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardMsg {
    /// Protocol version.
    pub v: u32,
    /// Round k.
    pub round: u64,
    /// Agent id.
    pub agent: usize,
    /// The reward.
    pub reward: f64,
}

/// Agent i's action for a round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionMsg {
    /// Protocol version.
    pub v: u32,
    /// Round the action is for.
    pub round: u64,
    /// Agent id.
    pub agent: usize,
    /// Sampled action.
    pub a: f64,
    /// Policy mean it was drawn around.
    pub eta: f64,
    /// The agent's intended degree in its last closed gossip round (0 before the first).
    /// With `heard`, lets the plant, which sees no gossip, count the run's live edges.
    pub degree: usize,
    /// How many of those intended neighbours' critics it heard and mixed (≤ `degree`).
    pub heard: usize,
}

/// Agent `from`'s critic after its local TD step, for round `round`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GossipMsg {
    /// Protocol version.
    pub v: u32,
    /// Round.
    pub round: u64,
    /// Sender id.
    pub from: usize,
    /// Sender's intended degree this round (Metropolis weights).
    pub degree: usize,
    /// `wt_from`.
    pub w: Vec<f64>,
}

/// What an agent reports after each round: small, for dashboards and tools.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelemetryMsg {
    /// Protocol version.
    pub v: u32,
    /// Round whose action was just sent.
    pub round: u64,
    /// Agent id.
    pub agent: usize,
    /// Learning steps done.
    pub steps: u64,
    /// Average-reward estimate.
    pub mu: f64,
    /// Last TD error.
    pub td_error: f64,
    /// Intended degree this round.
    pub degree: usize,
    /// `N_i(t)`: neighbours heard and mixed this round.
    pub neighbours: Vec<usize>,
    /// Intended neighbours that missed the gossip deadline.
    pub missing: Vec<usize>,
    /// `||wt_i - mean of wt_j over N_i(t) and i||` before this round's mix.
    pub disagreement: f64,
    /// `Q(s*, a*; w_i)` at the fixed probe point of the paper's Fig. 1b.
    pub q_probe: f64,
    /// Time from observation to action this round, seconds.
    pub round_seconds: f64,
}

/// What the plant reports after each round: small, for dashboards and tools.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantStatusMsg {
    /// Protocol version.
    pub v: u32,
    /// The next round to be collected (rounds applied so far in the run).
    pub round: u64,
    /// State `s` after the last round.
    pub s: f64,
    /// Globally averaged reward `1/N sum_i r^i` of the last round.
    pub reward: f64,
    /// Averaged reward over the last 100 rounds.
    pub reward_window: f64,
    /// Averaged reward over every round of the run (kept across plant restarts).
    pub reward_running: f64,
    /// Rounds per second over the last 100 rounds.
    pub rounds_per_second: f64,
    /// Actions missing at the deadline in the last round.
    pub missing: usize,
    /// Agents whose liveliness the plant sees.
    pub alive: Vec<usize>,
    /// Whether the run is paused.
    pub paused: bool,
    /// The plant clock's period, ms (0: barrier rounds).
    #[serde(default)]
    pub period_ms: u64,
    /// Median tick-to-tick interval over the last ticks, ms (clock mode).
    #[serde(default)]
    pub tick_p50_ms: f64,
    /// 99th percentile tick-to-tick interval over the last ticks, ms (clock mode).
    #[serde(default)]
    pub tick_p99_ms: f64,
    /// Gossip edges the agents that acted in the last round heard in their last closed
    /// round (each reports its own with its action).
    #[serde(default)]
    pub edges_heard: u64,
    /// Gossip edges they intended in it (the sum of their degrees).
    #[serde(default)]
    pub edges_intended: u64,
}

/// A command for the plant's `control` queryable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    /// Hold the run before the next round.
    Pause,
    /// Continue a paused run.
    Resume,
    /// Only report the state.
    Status,
}

/// Request to the plant's `control` queryable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlRequest {
    /// Protocol version.
    pub v: u32,
    /// What to do.
    pub command: Command,
}

/// The plant's answer to a [`ControlRequest`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlReply {
    /// Protocol version.
    pub v: u32,
    /// Whether the run is paused now.
    pub paused: bool,
    /// The next round to be collected.
    pub round: u64,
}

/// Why a message was refused.
#[derive(Clone, Copy, Debug, Error, PartialEq, Eq)]
pub enum Reject {
    /// Larger than the cap for its kind.
    #[error("payload too large")]
    TooLarge,
    /// Not valid JSON of the expected shape.
    #[error("malformed payload")]
    Malformed,
    /// Another protocol version.
    #[error("wrong protocol version")]
    Version,
    /// Id in the key differs from the id in the payload, or names no agent of the run.
    #[error("sender id does not match its key")]
    Sender,
    /// Addressed to someone else.
    #[error("not addressed to this receiver")]
    Addressee,
    /// Wrong vector length or degree for the run.
    #[error("wrong dimension")]
    Dimension,
    /// NaN or infinite number.
    #[error("non-finite number")]
    NonFinite,
    /// Round older than the window.
    #[error("stale round")]
    Stale,
    /// Round ahead of the window.
    #[error("future round")]
    Future,
    /// A value out of its allowed range (a run spec's configuration or timing).
    #[error("invalid value")]
    Invalid,
}

impl Reject {
    /// Every reason, in counter order.
    pub const ALL: [Reject; 10] = [
        Reject::TooLarge,
        Reject::Malformed,
        Reject::Version,
        Reject::Sender,
        Reject::Addressee,
        Reject::Dimension,
        Reject::NonFinite,
        Reject::Stale,
        Reject::Future,
        Reject::Invalid,
    ];

    /// Metric label.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::TooLarge => "too_large",
            Self::Malformed => "malformed",
            Self::Version => "version",
            Self::Sender => "sender",
            Self::Addressee => "addressee",
            Self::Dimension => "dimension",
            Self::NonFinite => "non_finite",
            Self::Stale => "stale",
            Self::Future => "future",
            Self::Invalid => "invalid",
        }
    }

    fn index(self) -> usize {
        Self::ALL.iter().position(|r| *r == self).expect("listed")
    }
}

/// Rejections counted by reason (lock-free; shared between zenoh callbacks and readers).
#[derive(Debug, Default)]
pub struct RejectCounters([AtomicU64; Reject::ALL.len()]);

impl RejectCounters {
    /// Counts one rejection.
    pub fn count(&self, r: Reject) -> u64 {
        self.0[r.index()].fetch_add(1, Ordering::Relaxed) + 1
    }
    /// `(reason, count)` for every reason.
    pub fn snapshot(&self) -> Vec<(&'static str, u64)> {
        Reject::ALL
            .iter()
            .map(|r| (r.as_str(), self.0[r.index()].load(Ordering::Relaxed)))
            .collect()
    }
    /// Total rejections.
    pub fn total(&self) -> u64 {
        self.0.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }
}

/// Serialises a JSON wire message (spec, telemetry, status, control).
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    serde_json::to_vec(msg).expect("wire types always serialise")
}

/// Serialises a per-round message (plant, reward, action, gossip): binary.
pub fn encode_round<T: Serialize>(msg: &T) -> Vec<u8> {
    postcard::to_allocvec(msg).expect("wire types always serialise")
}

/// Bytes a binary float takes.
const BIN_FLOAT_BYTES: usize = 8;

/// Decodes a binary per-round message: size cap first, then the whole payload must be
/// exactly one message (trailing bytes are malformed).
fn parse_round<'a, T: Deserialize<'a>>(bytes: &'a [u8], cap: usize) -> Result<T, Reject> {
    if bytes.len() > cap {
        return Err(Reject::TooLarge);
    }
    match postcard::take_from_bytes(bytes) {
        Ok((msg, [])) => Ok(msg),
        _ => Err(Reject::Malformed),
    }
}

pub(crate) fn parse<'a, T: Deserialize<'a>>(bytes: &'a [u8], cap: usize) -> Result<T, Reject> {
    if bytes.len() > cap {
        return Err(Reject::TooLarge);
    }
    serde_json::from_slice(bytes).map_err(|e| {
        // JSON has no NaN or infinity: a sender that tries writes a token serde refuses,
        // or a number out of f64's range. Count those as what they are.
        let text = String::from_utf8_lossy(bytes);
        if e.to_string().contains("out of range")
            || text.contains("NaN")
            || text.contains("Infinity")
        {
            Reject::NonFinite
        } else {
            Reject::Malformed
        }
    })
}

pub(crate) fn version(v: u32) -> Result<(), Reject> {
    if v == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(Reject::Version)
    }
}

pub(crate) fn finite(xs: impl IntoIterator<Item = f64>) -> Result<(), Reject> {
    if xs.into_iter().all(f64::is_finite) {
        Ok(())
    } else {
        Err(Reject::NonFinite)
    }
}

/// Accepted rounds `[now - behind, now + ahead]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// Current round.
    pub now: u64,
    /// Rounds behind still accepted.
    pub behind: u64,
    /// Rounds ahead accepted.
    pub ahead: u64,
}

impl Window {
    fn check(self, round: u64) -> Result<(), Reject> {
        if round + self.behind < self.now {
            Err(Reject::Stale)
        } else if round > self.now + self.ahead {
            Err(Reject::Future)
        } else {
            Ok(())
        }
    }
}

/// Decodes gossip received on key `gossip/<key_from>/<key_to>` by agent `me` of a run with
/// `n` agents and critic dimension `k`.
pub fn decode_gossip(
    bytes: &[u8],
    key_from: usize,
    key_to: usize,
    me: usize,
    n: usize,
    k: usize,
    window: Window,
) -> Result<GossipMsg, Reject> {
    let msg: GossipMsg = parse_round(bytes, 64 + BIN_FLOAT_BYTES * k)?;
    version(msg.v)?;
    if msg.from != key_from || key_from >= n || key_from == me {
        return Err(Reject::Sender);
    }
    if key_to != me {
        return Err(Reject::Addressee);
    }
    if msg.w.len() != k || msg.degree >= n {
        return Err(Reject::Dimension);
    }
    finite(msg.w.iter().copied())?;
    window.check(msg.round)?;
    Ok(msg)
}

/// Decodes an action received on key `action/<key_agent>`.
pub fn decode_action(
    bytes: &[u8],
    key_agent: usize,
    n: usize,
    window: Window,
) -> Result<ActionMsg, Reject> {
    let msg: ActionMsg = parse_round(bytes, 64)?;
    version(msg.v)?;
    if msg.agent != key_agent || key_agent >= n {
        return Err(Reject::Sender);
    }
    finite([msg.a, msg.eta])?;
    if msg.degree >= n || msg.heard > msg.degree {
        return Err(Reject::Dimension);
    }
    window.check(msg.round)?;
    Ok(msg)
}

/// Decodes the plant's message for a run with `n` agents.
pub fn decode_plant(bytes: &[u8], n: usize) -> Result<PlantMsg, Reject> {
    let msg: PlantMsg = parse_round(bytes, 64 + 2 * BIN_FLOAT_BYTES * n + 10 * n)?;
    match &msg {
        PlantMsg::Prompt { v, s, .. } => {
            version(*v)?;
            finite([*s])?;
        }
        PlantMsg::Step {
            v,
            s,
            actions,
            means,
            s_next,
            missing,
            ..
        } => {
            version(*v)?;
            if actions.len() != n || means.len() != n || missing.iter().any(|&m| m >= n) {
                return Err(Reject::Dimension);
            }
            finite(actions.iter().chain(means).chain([s, s_next]).copied())?;
        }
    }
    Ok(msg)
}

/// Decodes telemetry received on key `telemetry/<key_agent>` in a run with `n` agents.
pub fn decode_telemetry(bytes: &[u8], key_agent: usize, n: usize) -> Result<TelemetryMsg, Reject> {
    let msg: TelemetryMsg = parse(bytes, 1024 + 16 * n)?;
    version(msg.v)?;
    if msg.agent != key_agent || key_agent >= n {
        return Err(Reject::Sender);
    }
    if msg.degree >= n || msg.neighbours.iter().chain(&msg.missing).any(|&j| j >= n) {
        return Err(Reject::Dimension);
    }
    finite([
        msg.mu,
        msg.td_error,
        msg.disagreement,
        msg.q_probe,
        msg.round_seconds,
    ])?;
    Ok(msg)
}

/// Decodes the plant's status in a run with `n` agents.
pub fn decode_plant_status(bytes: &[u8], n: usize) -> Result<PlantStatusMsg, Reject> {
    let msg: PlantStatusMsg = parse(bytes, 1024 + 8 * n)?;
    version(msg.v)?;
    if msg.missing > n || msg.alive.iter().any(|&j| j >= n) {
        return Err(Reject::Dimension);
    }
    finite([
        msg.s,
        msg.reward,
        msg.reward_window,
        msg.reward_running,
        msg.rounds_per_second,
        msg.tick_p50_ms,
        msg.tick_p99_ms,
    ])?;
    Ok(msg)
}

/// Decodes a control request.
pub fn decode_control(bytes: &[u8]) -> Result<ControlRequest, Reject> {
    let msg: ControlRequest = parse(bytes, 256)?;
    version(msg.v)?;
    Ok(msg)
}

/// Largest run spec accepted, bytes: zenoh's largest message (an explicit edge list of a
/// thousand agents fits).
pub const SPEC_BYTES_MAX: usize = 1 << 20;

/// Decodes the run spec the plant served for run `run`: size cap, shape, then
/// [`RunSpec::validate`], and the run id must be the one asked for.
pub fn decode_spec(bytes: &[u8], run: &str) -> Result<RunSpec, BadSpec> {
    let wire: crate::spec_form::WireSpec = parse(bytes, SPEC_BYTES_MAX).map_err(|r| {
        // A spec of another version has another shape: say which version it is.
        #[derive(Deserialize)]
        struct Versioned {
            v: u32,
        }
        let other = (r != Reject::TooLarge)
            .then(|| serde_json::from_slice::<Versioned>(bytes).ok())
            .flatten()
            .filter(|x| x.v != PROTOCOL_VERSION);
        match other {
            Some(x) => BadSpec::new(
                Reject::Version,
                format!(
                    "protocol version {} (this build speaks {PROTOCOL_VERSION})",
                    x.v
                ),
            ),
            None => BadSpec::new(
                r,
                match r {
                    Reject::TooLarge => format!("{} bytes, over {SPEC_BYTES_MAX}", bytes.len()),
                    _ => "not a run spec of this protocol".to_owned(),
                },
            ),
        }
    })?;
    let spec = RunSpec::try_from(wire).map_err(|e| BadSpec::new(Reject::Invalid, e.to_string()))?;
    spec.validate()?;
    if spec.run != run {
        return Err(BadSpec::new(
            Reject::Sender,
            format!("run {:?}, asked for {run:?}", spec.run),
        ));
    }
    Ok(spec)
}

/// Decodes the plant's answer to a control request.
pub fn decode_control_reply(bytes: &[u8]) -> Result<ControlReply, Reject> {
    let msg: ControlReply = parse(bytes, 256)?;
    version(msg.v)?;
    Ok(msg)
}

/// Decodes agent `me`'s reward received on key `reward/<key_agent>`.
pub fn decode_reward(bytes: &[u8], key_agent: usize, me: usize) -> Result<RewardMsg, Reject> {
    let msg: RewardMsg = parse_round(bytes, 64)?;
    version(msg.v)?;
    if msg.agent != key_agent || key_agent != me {
        return Err(Reject::Addressee);
    }
    finite([msg.reward])?;
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gossip(round: u64, from: usize, w: Vec<f64>) -> Vec<u8> {
        encode_round(&GossipMsg {
            v: PROTOCOL_VERSION,
            round,
            from,
            degree: 2,
            w,
        })
    }
    const W: Window = Window {
        now: 10,
        behind: 0,
        ahead: 1,
    };

    #[test]
    fn gossip_is_validated_field_by_field() {
        let ok = gossip(10, 1, vec![0.5, -1.25, 3.0]);
        assert_eq!(
            decode_gossip(&ok, 1, 0, 0, 4, 3, W).unwrap().w,
            vec![0.5, -1.25, 3.0]
        );
        assert_eq!(decode_gossip(&ok, 2, 0, 0, 4, 3, W), Err(Reject::Sender));
        assert_eq!(decode_gossip(&ok, 1, 3, 0, 4, 3, W), Err(Reject::Addressee));
        assert_eq!(decode_gossip(&ok, 1, 0, 0, 4, 4, W), Err(Reject::Dimension));
        assert_eq!(
            decode_gossip(&gossip(9, 1, vec![0.0; 3]), 1, 0, 0, 4, 3, W),
            Err(Reject::Stale)
        );
        assert_eq!(
            decode_gossip(&gossip(12, 1, vec![0.0; 3]), 1, 0, 0, 4, 3, W),
            Err(Reject::Future)
        );
        assert_eq!(
            decode_gossip(&gossip(11, 1, vec![0.0; 3]), 1, 0, 0, 4, 3, W)
                .unwrap()
                .round,
            11
        );
        let nan = gossip(10, 1, vec![f64::NAN, 0.0, 0.0]);
        assert_eq!(
            decode_gossip(&nan, 1, 0, 0, 4, 3, W),
            Err(Reject::NonFinite)
        );
        let inf = gossip(10, 1, vec![0.0, f64::NEG_INFINITY, 0.0]);
        assert_eq!(
            decode_gossip(&inf, 1, 0, 0, 4, 3, W),
            Err(Reject::NonFinite)
        );
        assert_eq!(
            decode_gossip(b"{not json", 1, 0, 0, 4, 3, W),
            Err(Reject::Malformed)
        );
        // Cut short, or with bytes after the message.
        assert_eq!(
            decode_gossip(&ok[..ok.len() - 1], 1, 0, 0, 4, 3, W),
            Err(Reject::Malformed)
        );
        let mut long = ok.clone();
        long.push(0);
        assert_eq!(
            decode_gossip(&long, 1, 0, 0, 4, 3, W),
            Err(Reject::Malformed)
        );
        assert_eq!(
            decode_gossip(&vec![b' '; 1 << 20], 1, 0, 0, 4, 3, W),
            Err(Reject::TooLarge)
        );
        let v2 = encode_round(&GossipMsg {
            v: PROTOCOL_VERSION + 1,
            round: 10,
            from: 1,
            degree: 2,
            w: vec![0.0; 3],
        });
        assert_eq!(decode_gossip(&v2, 1, 0, 0, 4, 3, W), Err(Reject::Version));
    }

    #[test]
    fn floats_round_trip_exactly() {
        let w: Vec<f64> = (0..2000)
            .map(|i| ((i as f64) * 0.7311).sin() / 3.0 + 1e-300 * i as f64)
            .collect();
        let back = decode_gossip(&gossip(10, 1, w.clone()), 1, 0, 0, 4, w.len(), W).unwrap();
        assert!(
            w.iter()
                .zip(&back.w)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
    }

    #[test]
    fn plant_and_action_messages_are_checked() {
        let step = PlantMsg::Step {
            v: PROTOCOL_VERSION,
            round: 3,
            s: 0.1,
            actions: vec![0.0; 2],
            means: vec![0.0; 2],
            s_next: 0.2,
            missing: vec![],
        };
        assert_eq!(decode_plant(&encode_round(&step), 2).unwrap(), step);
        assert_eq!(
            decode_plant(&encode_round(&step), 3),
            Err(Reject::Dimension)
        );
        let act = encode_round(&ActionMsg {
            v: PROTOCOL_VERSION,
            round: 5,
            agent: 1,
            a: 0.3,
            eta: 0.2,
            degree: 1,
            heard: 1,
        });
        assert!(
            decode_action(
                &act,
                1,
                2,
                Window {
                    now: 5,
                    behind: 0,
                    ahead: 0
                }
            )
            .is_ok()
        );
        assert_eq!(
            decode_action(
                &act,
                0,
                2,
                Window {
                    now: 5,
                    behind: 0,
                    ahead: 0
                }
            ),
            Err(Reject::Sender)
        );
        let counters = RejectCounters::default();
        counters.count(Reject::Stale);
        counters.count(Reject::Stale);
        assert_eq!(counters.total(), 2);
        assert!(counters.snapshot().contains(&("stale", 2)));
    }

    fn spec() -> RunSpec {
        RunSpec {
            v: PROTOCOL_VERSION,
            run: "r-1".into(),
            config: RunConfig {
                n: 4,
                ..RunConfig::default()
            },
            timing: Timing::default(),
            checkpoint_every: 10,
        }
    }

    fn spec_reason(edit: impl FnOnce(&mut RunSpec)) -> Option<Reject> {
        let mut s = spec();
        edit(&mut s);
        decode_spec(&encode(&s), "r-1").err().map(|e| e.reason)
    }

    #[test]
    fn a_run_spec_is_checked_as_a_run() {
        assert_eq!(decode_spec(&encode(&spec()), "r-1").unwrap(), spec());
        assert_eq!(spec_reason(|s| s.v += 1), Some(Reject::Version));
        assert_eq!(spec_reason(|s| s.run = "a/b".into()), Some(Reject::Sender));
        assert_eq!(spec_reason(|s| s.run = "r-2".into()), Some(Reject::Sender));
        assert_eq!(spec_reason(|s| s.config.n = 1), Some(Reject::Invalid));
        assert_eq!(
            spec_reason(|s| s.checkpoint_every = 0),
            Some(Reject::Invalid)
        );
        assert_eq!(
            spec_reason(|s| s.timing.action_deadline_ms = s.timing.gossip_deadline_ms),
            Some(Reject::Invalid)
        );
        assert_eq!(
            spec_reason(|s| s.timing.period_ms = TIMING_MS_MAX + 1),
            Some(Reject::Invalid)
        );
        let err = decode_spec(b"{}", "r-1").unwrap_err();
        assert_eq!(err.reason, Reject::Malformed);
        let err = decode_spec(&vec![b' '; SPEC_BYTES_MAX + 1], "r-1").unwrap_err();
        assert_eq!(err.reason, Reject::TooLarge);
        // What a person reads names the field.
        let mut bad = spec();
        bad.config.n = 1;
        let text = decode_spec(&encode(&bad), "r-1").unwrap_err().to_string();
        assert!(text.starts_with("invalid value: n = 1"), "{text}");
    }

    #[test]
    fn a_control_reply_is_versioned_and_capped() {
        let ok = ControlReply {
            v: PROTOCOL_VERSION,
            paused: true,
            round: 7,
        };
        assert_eq!(decode_control_reply(&encode(&ok)).unwrap(), ok);
        let old = ControlReply {
            v: PROTOCOL_VERSION - 1,
            ..ok.clone()
        };
        assert_eq!(decode_control_reply(&encode(&old)), Err(Reject::Version));
        assert_eq!(decode_control_reply(b"{\"v\":2}"), Err(Reject::Malformed));
        assert_eq!(decode_control_reply(&[b' '; 300]), Err(Reject::TooLarge));
    }
}
