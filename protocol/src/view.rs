//! The reply of an agent's `state/<i>` queryable (and its `/state` HTTP endpoint): the
//! agent's full state, JSON. Part of the contract because dashboards and tools read it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// What the agent exposes on `/state` and its `state/<i>` queryable.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentView {
    /// Agent id.
    pub id: usize,
    /// Run id.
    pub run: String,
    /// Last round whose action was sent.
    pub round: u64,
    /// Learning steps done.
    pub steps: u64,
    /// Policy parameters.
    pub theta: Vec<f64>,
    /// Critic parameters.
    pub w: Vec<f64>,
    /// Average-reward estimate.
    pub mu: f64,
    /// TD error of the last step.
    pub td_error: f64,
    /// `||wt_i - neighbourhood mean||` before the last mix.
    pub disagreement: f64,
    /// `Q(s*, a*; w)` at the fixed probe point of the paper's Fig. 1b.
    pub q_probe: f64,
    /// Intended degree last round.
    pub degree: usize,
    /// `N_i(t)` last round (heard and mixed).
    pub neighbours: Vec<usize>,
    /// Consensus weights last round, `(j, c_ij)`.
    #[schema(value_type = Vec<Vec<f64>>)]
    pub weights: Vec<(usize, f64)>,
    /// Intended neighbours whose gossip missed the deadline last round.
    pub missing: Vec<usize>,
    /// Agents whose liveliness token this agent sees (direct sessions).
    pub peers_alive: Vec<usize>,
    /// Gossip messages mixed, per sender.
    pub mixed_from: BTreeMap<usize, u64>,
    /// Counters.
    pub counters: Counters,
    /// Round of the last checkpoint written.
    pub checkpoint_round: Option<u64>,
    /// Round and learning steps restored from a checkpoint at start.
    #[schema(value_type = Option<Vec<u64>>)]
    pub restored: Option<(u64, u64)>,
    /// The newest checkpoint was unusable (torn) and the previous generation was loaded.
    pub restored_from_previous: bool,
}

/// Event counters of one agent.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Counters {
    /// Rounds completed (action sent).
    pub rounds: u64,
    /// Gossip messages sent.
    pub gossip_sent: u64,
    /// Gossip payload bytes sent (all edges).
    #[serde(default)]
    pub gossip_bytes_sent: u64,
    /// Gossip messages accepted by the decoder.
    pub gossip_received: u64,
    /// Received critic vectors scaled down to the run's `clip_norm` before mixing.
    #[serde(default)]
    pub clipped: u64,
    /// Rejections by reason (gossip, plant, reward).
    pub rejected: BTreeMap<String, u64>,
    /// Times the transition chain was restarted (missed rounds, restarts).
    pub resyncs: u64,
    /// Rounds where the gossip deadline passed before every expected neighbour delivered.
    pub gossip_timeouts: u64,
    /// Events dropped because the event queue was full.
    pub events_dropped: u64,
    /// Sum over learning rounds of the time from observation to action, ms.
    pub round_ms_sum: f64,
    /// Sum over learning rounds of the gossip phase (send to mix), ms.
    pub gossip_ms_sum: f64,
    /// Learning rounds timed.
    pub timed_rounds: u64,
}
