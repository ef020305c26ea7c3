//! The reply of an agent's `state/<i>` queryable (and its `/state` HTTP endpoint): the
//! agent's full state, JSON. Part of the contract because dashboards and tools read it,
//! and [`decode_state`] is its validating decode path.

use std::collections::BTreeMap;

use marl_core::env::POLICY_FEATURES;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::wire::{Reject, finite, parse};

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
    /// Intended neighbours the plant hears act whose gossip has not reached this agent
    /// for a lease and several rounds in a row: no working path between the two (a wiring
    /// or network fault, not a dead agent).
    #[serde(default)]
    pub unreachable: Vec<usize>,
    /// Agents whose liveliness token this agent sees (direct sessions).
    pub peers_alive: Vec<usize>,
    /// Gossip messages mixed, per sender.
    pub mixed_from: BTreeMap<usize, u64>,
    /// Per intended neighbour, how its gossip fared (delivered / late / missing) and how
    /// long this agent waits for it now.
    #[serde(default)]
    pub edges: BTreeMap<usize, EdgeCounters>,
    /// Counters.
    pub counters: Counters,
    /// Round of the last checkpoint taken (handed to the writer; see `checkpoint_on_disk`).
    pub checkpoint_round: Option<u64>,
    /// Round of the newest checkpoint on disk (written and synced): what a kill -9 resumes
    /// from. It trails `checkpoint_round` while a write is under way, by at most one
    /// checkpoint (an agent waits for the previous write before handing over the next).
    #[serde(default)]
    pub checkpoint_on_disk: Option<u64>,
    /// Round and learning steps restored from a checkpoint at start.
    #[schema(value_type = Option<Vec<u64>>)]
    pub restored: Option<(u64, u64)>,
    /// The newest checkpoint was unusable (torn) and the previous generation was loaded.
    pub restored_from_previous: bool,
}

/// How one peer's per-round messages fared at their receiver: an agent's record of a
/// neighbour's gossip, or the plant's of an agent's actions.
///
/// A round closes with or without the message: `delivered` counts rounds it came in time
/// (and was used), `missing` rounds that closed without it. A message that comes after its
/// round closed is counted in `late` as well (it was missing when the round closed) and is
/// never used.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EdgeCounters {
    /// Rounds whose message came in time.
    pub delivered: u64,
    /// Messages that came after their round closed.
    pub late: u64,
    /// Rounds that closed without the message.
    pub missing: u64,
    /// The wait armed for this peer now, milliseconds (the configured deadline, or less
    /// when deadlines adapt).
    pub wait_ms: f64,
    /// The 90th percentile of the peer's recent in-time arrival delays, milliseconds.
    pub delay_p90_ms: f64,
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
    /// Rounds the agent did not learn from because its own action was missing from the
    /// plant's step (lost or late): the chain restarts at the step's next state.
    #[serde(default)]
    pub skipped_rounds: u64,
}

/// Most rejection reasons a state may list (an agent of a newer build may count a few
/// more than [`Reject::ALL`]; anything near this is not an agent).
pub const REJECT_REASONS_MAX: usize = 32;

/// Bytes a state of a run with `n` agents and critic dimension `k` may take: a float of
/// JSON takes at most 25 bytes; per agent, a weight pair, an entry of each id list and
/// a per-sender count take under 96 bytes together, an edge record under 192; 4 KiB for
/// the rest.
fn state_bytes_max(n: usize, k: usize) -> usize {
    4096 + 32 * (k + POLICY_FEATURES) + 288 * n
}

/// Decodes the reply of agent `key_agent`'s `state/<i>` queryable in a run with `n`
/// agents and critic dimension `k`: size cap, shape, the id in the payload is the id in
/// the key, vectors of the run's dimensions, every id an agent of the run, every count
/// bounded by N, every number finite.
pub fn decode_state(
    bytes: &[u8],
    key_agent: usize,
    n: usize,
    k: usize,
) -> Result<AgentView, Reject> {
    let v: AgentView = parse(bytes, state_bytes_max(n, k))?;
    if v.id != key_agent || key_agent >= n {
        return Err(Reject::Sender);
    }
    let ids = |list: &[usize]| list.len() <= n && list.iter().all(|&j| j < n);
    let weight_ids: Vec<usize> = v.weights.iter().map(|(j, _)| *j).collect();
    let mixed_ids: Vec<usize> = v.mixed_from.keys().copied().collect();
    let edge_ids: Vec<usize> = v.edges.keys().copied().collect();
    let shaped = v.w.len() == k
        && v.theta.len() == POLICY_FEATURES
        && v.degree < n
        && ids(&v.neighbours)
        && ids(&v.missing)
        && ids(&v.peers_alive)
        && ids(&weight_ids)
        && ids(&mixed_ids)
        && ids(&edge_ids)
        && v.counters.rejected.len() <= REJECT_REASONS_MAX;
    if !shaped {
        return Err(Reject::Dimension);
    }
    finite(
        v.w.iter()
            .chain(&v.theta)
            .chain(v.weights.iter().map(|(_, c)| c))
            .chain([
                &v.mu,
                &v.td_error,
                &v.disagreement,
                &v.q_probe,
                &v.counters.round_ms_sum,
                &v.counters.gossip_ms_sum,
            ])
            .copied()
            .chain(v.edges.values().flat_map(|e| [e.wait_ms, e.delay_p90_ms])),
    )?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::encode;

    const N: usize = 4;
    const K: usize = 7;

    fn view() -> AgentView {
        AgentView {
            id: 2,
            run: "r".into(),
            theta: vec![0.5; POLICY_FEATURES],
            w: vec![-1.25; K],
            degree: 2,
            neighbours: vec![1, 3],
            weights: vec![(1, 0.25), (2, 0.5), (3, 0.25)],
            peers_alive: vec![0, 1, 3],
            mixed_from: [(1, 10), (3, 9)].into_iter().collect(),
            ..AgentView::default()
        }
    }

    fn check(edit: impl FnOnce(&mut AgentView)) -> Result<AgentView, Reject> {
        let mut v = view();
        edit(&mut v);
        decode_state(&encode(&v), 2, N, K)
    }

    #[test]
    fn a_state_is_checked_against_its_key_and_the_run() {
        assert_eq!(check(|_| {}).unwrap(), view());
        assert_eq!(decode_state(&encode(&view()), 1, N, K), Err(Reject::Sender));
        assert_eq!(decode_state(&encode(&view()), 2, 2, K), Err(Reject::Sender));
        assert_eq!(check(|v| v.w.push(0.0)), Err(Reject::Dimension));
        assert_eq!(
            check(|v| v.theta.pop().map(drop).unwrap()),
            Err(Reject::Dimension)
        );
        assert_eq!(check(|v| v.degree = N), Err(Reject::Dimension));
        assert_eq!(check(|v| v.neighbours.push(N)), Err(Reject::Dimension));
        assert_eq!(
            check(|v| v.peers_alive = vec![0; N + 1]),
            Err(Reject::Dimension)
        );
        assert_eq!(check(|v| v.weights.push((9, 0.0))), Err(Reject::Dimension));
        assert_eq!(
            check(|v| {
                v.edges.insert(N, EdgeCounters::default());
            }),
            Err(Reject::Dimension)
        );
        assert_eq!(
            check(|v| {
                v.mixed_from.insert(N, 1);
            }),
            Err(Reject::Dimension)
        );
        assert_eq!(
            check(|v| {
                v.counters.rejected = (0..=REJECT_REASONS_MAX)
                    .map(|i| (i.to_string(), 1))
                    .collect();
            }),
            Err(Reject::Dimension)
        );
        // JSON has no infinity: a number out of f64's range is what a sender can write.
        for edit in [
            (|v: &mut AgentView| v.weights[0].1 = 123.5) as fn(&mut AgentView),
            |v| v.mu = 123.5,
            |v| v.w[3] = 123.5,
            |v| v.counters.gossip_ms_sum = 123.5,
        ] {
            let mut v = view();
            edit(&mut v);
            let text = String::from_utf8(encode(&v))
                .unwrap()
                .replace("123.5", "1e400");
            assert_eq!(
                decode_state(text.as_bytes(), 2, N, K),
                Err(Reject::NonFinite)
            );
        }
        assert_eq!(decode_state(b"{\"id\":2}", 2, N, K), Err(Reject::Malformed));
        let huge = vec![b' '; state_bytes_max(N, K) + 1];
        assert_eq!(decode_state(&huge, 2, N, K), Err(Reject::TooLarge));
    }

    #[test]
    fn the_largest_honest_state_fits_the_cap() {
        let n = marl_core::config::MAX_AGENTS;
        let k = marl_core::critic::dim(marl_core::CriticPreset::Compat, n);
        let worst = -1.234_567_890_123_456_7e-300;
        let v = AgentView {
            id: n - 1,
            run: "r".repeat(64),
            theta: vec![worst; POLICY_FEATURES],
            w: vec![worst; k],
            degree: n - 1,
            neighbours: (0..n).collect(),
            missing: (0..n).collect(),
            peers_alive: (0..n).collect(),
            weights: (0..n).map(|j| (j, worst)).collect(),
            mixed_from: (0..n).map(|j| (j, u64::MAX)).collect(),
            edges: (0..n)
                .map(|j| {
                    let e = EdgeCounters {
                        delivered: u64::MAX,
                        late: u64::MAX,
                        missing: u64::MAX,
                        wait_ms: worst,
                        delay_p90_ms: worst,
                    };
                    (j, e)
                })
                .collect(),
            counters: Counters {
                rejected: Reject::ALL
                    .iter()
                    .map(|r| (r.as_str().to_owned(), u64::MAX))
                    .collect(),
                ..Counters::default()
            },
            ..AgentView::default()
        };
        assert!(decode_state(&encode(&v), n - 1, n, k).is_ok());
    }
}
