//! Per-edge gossip loss over the recent state polls: which links are chronically lossy.
//!
//! Every agent's state carries, per intended neighbour `j`, how `j`'s gossip fared at it
//! since the agent's process started (`delivered`, `late`, `missing`). Those totals say
//! nothing about *now*: a link that lost a burst an hour ago and one that loses every
//! fifth round look alike. So the hub keeps, per receiving agent, the counters of its
//! last [`WINDOW_POLLS`] polled states, and an edge's figures are the sums of the
//! differences between consecutive ones: what happened over the recent polls only. A
//! receiver that stops answering falls out of the window after [`WINDOW_POLLS`] polls.
//!
//! A round closes with or without `j`'s message, so the rounds of an edge in the window
//! are `delivered + missing`; a late message was counted missing when its round closed,
//! so `missing` includes the late ones and `late` says how many of them came at all. (Not
//! strictly: a message for a round the receiver skipped, jumping ahead after a stall, is
//! late without that round ever closing at it, so `late` may exceed `missing`; the late
//! ratio is capped at 1.)
//!
//! No I/O: fed by [`crate::Hub::on_poll`], read by the API and `/metrics`.

use std::collections::{BTreeMap, VecDeque};

use protocol::{AgentView, EdgeCounters};
use serde::Serialize;
use utoipa::ToSchema;

/// State polls the window covers (one a second by default: the last 30 s).
pub const WINDOW_POLLS: u64 = 30;
/// An edge is chronically lossy when at least this fraction of its rounds in the window
/// closed without the sender's gossip (late or never).
pub const LOSSY_RATIO: f64 = 0.05;
/// Fewest rounds of an edge in the window before it is judged lossy.
pub const MIN_ROUNDS: u64 = 10;

/// Counts of one edge's rounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, ToSchema)]
pub struct Tally {
    /// Rounds whose gossip came in time and was mixed.
    pub delivered: u64,
    /// Messages that came after their round closed (counted in `missing` too).
    pub late: u64,
    /// Rounds that closed without the gossip (late ones included).
    pub missing: u64,
}

impl Tally {
    fn of(e: &EdgeCounters) -> Self {
        Self {
            delivered: e.delivered,
            late: e.late,
            missing: e.missing,
        }
    }

    /// Rounds of the edge: each closed with the message or without it.
    pub fn rounds(&self) -> u64 {
        self.delivered + self.missing
    }

    /// `self - earlier`, or `self` when a counter went back (the agent restarted and
    /// counts from zero again).
    fn since(&self, earlier: &Self) -> Self {
        if self.delivered < earlier.delivered
            || self.late < earlier.late
            || self.missing < earlier.missing
        {
            return *self;
        }
        Self {
            delivered: self.delivered - earlier.delivered,
            late: self.late - earlier.late,
            missing: self.missing - earlier.missing,
        }
    }

    fn add(&mut self, other: &Self) {
        self.delivered += other.delivered;
        self.late += other.late;
        self.missing += other.missing;
    }
}

/// One receiver's counters as one poll found them.
#[derive(Clone, Debug)]
struct Snapshot {
    /// The poll's number.
    poll: u64,
    /// Rounds the agent completed since its process started (it went back: a restart).
    rounds: u64,
    /// Per sender.
    edges: BTreeMap<usize, Tally>,
}

/// The recent polls' counters, per receiving agent.
#[derive(Debug, Default)]
pub(crate) struct EdgeWindow {
    snaps: BTreeMap<usize, VecDeque<Snapshot>>,
}

/// One direction of an edge over the window: `from`'s gossip as `to` received it.
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct EdgeLoss {
    /// The sender.
    pub from: usize,
    /// The receiving agent (whose state these counts come from).
    pub to: usize,
    /// Over the recent polls.
    pub window: Tally,
    /// `window.missing / window.rounds()`: the fraction of the edge's recent rounds that
    /// closed without the gossip (none: no round in the window).
    pub missing_ratio: Option<f64>,
    /// `window.late / window.rounds()` (capped at 1): how much of it came too late.
    pub late_ratio: Option<f64>,
    /// Chronically lossy: at least `min_rounds` rounds in the window and a missing ratio
    /// of at least `lossy_ratio`.
    pub lossy: bool,
    /// Since the receiver's process started (its newest polled state).
    pub total: Tally,
    /// The wait the receiver arms for the sender now, ms.
    pub wait_ms: f64,
    /// 90th percentile of the sender's recent in-time arrival delays at the receiver, ms.
    pub delay_p90_ms: f64,
}

/// `GET /api/v1/edges`.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct EdgesView {
    /// Polls the window covers at most.
    pub window_polls: u64,
    /// State polls so far.
    pub polls: u64,
    /// The missing ratio from which an edge is chronically lossy.
    pub lossy_ratio: f64,
    /// Rounds an edge needs in the window to be judged.
    pub min_rounds: u64,
    /// Directed edges `from -> to`, by receiver then sender.
    pub edges: Vec<EdgeLoss>,
}

impl EdgeWindow {
    /// The states poll number `poll` brought; forgets snapshots older than the window.
    pub(crate) fn record<'a>(&mut self, poll: u64, views: impl IntoIterator<Item = &'a AgentView>) {
        for v in views {
            let snap = Snapshot {
                poll,
                rounds: v.counters.rounds,
                edges: v.edges.iter().map(|(j, e)| (*j, Tally::of(e))).collect(),
            };
            self.snaps.entry(v.id).or_default().push_back(snap);
        }
        let oldest = poll.saturating_sub(WINDOW_POLLS);
        self.snaps.retain(|_, q| {
            while q.front().is_some_and(|s| s.poll < oldest) {
                q.pop_front();
            }
            !q.is_empty()
        });
    }

    /// Each receiver's per-sender sums over the window.
    fn sums(&self) -> BTreeMap<usize, BTreeMap<usize, Tally>> {
        let mut out = BTreeMap::new();
        for (&to, q) in &self.snaps {
            let mut sums: BTreeMap<usize, Tally> = BTreeMap::new();
            for (a, b) in q.iter().zip(q.iter().skip(1)) {
                let restarted = b.rounds < a.rounds;
                for (&from, now) in &b.edges {
                    let before = a.edges.get(&from).filter(|_| !restarted);
                    let d = before.map_or(*now, |e| now.since(e));
                    sums.entry(from).or_default().add(&d);
                }
            }
            // The first snapshot is the baseline: its senders have an edge, no rounds yet.
            if let Some(first) = q.front() {
                for from in first.edges.keys() {
                    sums.entry(*from).or_default();
                }
            }
            out.insert(to, sums);
        }
        out
    }

    /// Every directed edge the window or the newest states know, with its figures;
    /// `newest` gives the receiver's newest state (totals, waits).
    pub(crate) fn view<'a>(
        &self,
        polls: u64,
        newest: impl Fn(usize) -> Option<&'a AgentView>,
    ) -> EdgesView {
        let sums = self.sums();
        let mut edges = Vec::new();
        for (to, per_sender) in sums {
            let current = newest(to);
            for (from, window) in per_sender {
                let now = current.and_then(|v| v.edges.get(&from));
                let rounds = window.rounds();
                let ratio = |x: u64| (rounds > 0).then(|| (x as f64 / rounds as f64).min(1.0));
                let missing_ratio = ratio(window.missing);
                edges.push(EdgeLoss {
                    from,
                    to,
                    window,
                    missing_ratio,
                    late_ratio: ratio(window.late),
                    lossy: rounds >= MIN_ROUNDS && missing_ratio.is_some_and(|r| r >= LOSSY_RATIO),
                    total: now.map(Tally::of).unwrap_or_default(),
                    wait_ms: now.map_or(0.0, |e| e.wait_ms),
                    delay_p90_ms: now.map_or(0.0, |e| e.delay_p90_ms),
                });
            }
        }
        EdgesView {
            window_polls: WINDOW_POLLS,
            polls,
            lossy_ratio: LOSSY_RATIO,
            min_rounds: MIN_ROUNDS,
            edges,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(id: usize, rounds: u64, edges: &[(usize, u64, u64, u64)]) -> AgentView {
        let mut v = AgentView {
            id,
            ..AgentView::default()
        };
        v.counters.rounds = rounds;
        for &(j, delivered, late, missing) in edges {
            v.edges.insert(
                j,
                EdgeCounters {
                    delivered,
                    late,
                    missing,
                    wait_ms: 1.0,
                    delay_p90_ms: 0.5,
                },
            );
        }
        v
    }

    fn figures(w: &EdgeWindow, polls: u64, views: &[AgentView]) -> Vec<EdgeLoss> {
        w.view(polls, |i| views.iter().find(|v| v.id == i)).edges
    }

    #[test]
    fn only_the_recent_polls_count() {
        let mut w = EdgeWindow::default();
        // An old burst: 50 of 100 rounds from agent 1 missing at agent 0.
        w.record(1, &[state(0, 0, &[(1, 0, 0, 0)])]);
        w.record(2, &[state(0, 100, &[(1, 50, 5, 50)])]);
        let e = &figures(&w, 2, &[])[0];
        assert_eq!(
            (e.from, e.to, e.window.missing, e.window.late),
            (1, 0, 50, 5)
        );
        assert!(e.lossy);
        // Then clean polls: once the burst is older than the window, the edge is healthy.
        let mut last = state(0, 100, &[(1, 50, 5, 50)]);
        for p in 3..3 + WINDOW_POLLS {
            last = state(0, 100 + (p - 2) * 100, &[(1, 50 + (p - 2) * 100, 5, 50)]);
            w.record(p, std::slice::from_ref(&last));
        }
        let e = &figures(&w, 2 + WINDOW_POLLS, std::slice::from_ref(&last))[0];
        assert_eq!(e.window.missing, 0);
        assert_eq!(e.missing_ratio, Some(0.0));
        assert!(!e.lossy);
        assert_eq!(e.total.missing, 50, "the totals are the agent's own");
    }

    #[test]
    fn a_restart_counts_from_zero_and_a_silent_receiver_leaves_the_window() {
        let mut w = EdgeWindow::default();
        w.record(1, &[state(2, 500, &[(3, 480, 0, 20)])]);
        // Restarted: its counters start again; the new ones are the window's.
        w.record(2, &[state(2, 30, &[(3, 20, 0, 10)])]);
        let e = &figures(&w, 2, &[])[0];
        assert_eq!((e.window.delivered, e.window.missing), (20, 10));
        // Agent 2 stops answering; other agents' polls go on.
        for p in 3..=2 + WINDOW_POLLS + 1 {
            w.record(p, &[state(4, p, &[])]);
        }
        assert!(figures(&w, 3 + WINDOW_POLLS, &[]).iter().all(|e| e.to != 2));
    }

    #[test]
    fn too_few_rounds_are_no_verdict() {
        let mut w = EdgeWindow::default();
        w.record(1, &[state(0, 0, &[(1, 0, 0, 0)])]);
        w.record(2, &[state(0, 4, &[(1, 2, 0, 2)])]);
        let e = &figures(&w, 2, &[])[0];
        assert_eq!(e.missing_ratio, Some(0.5));
        assert!(!e.lossy, "4 rounds are under MIN_ROUNDS");
        // A single snapshot: the edge is known, with no rounds yet.
        let mut w = EdgeWindow::default();
        w.record(1, &[state(0, 9, &[(1, 9, 0, 0)])]);
        let e = &figures(&w, 1, &[])[0];
        assert_eq!((e.window.rounds(), e.missing_ratio), (0, None));
    }
}
