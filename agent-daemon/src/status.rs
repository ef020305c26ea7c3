//! What `/state`, `/metrics` and the `state/<i>` queryable show: the view the core
//! published last, with the rejections and queue drops the runtime counted itself.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use protocol::{AgentView, Reject, RejectCounters};
use runtime::metrics::{counter, gauge, seconds_histogram};

/// Shared between the executor (which writes the view), zenoh callbacks (which count
/// decode rejections) and the HTTP handlers and the state queryable (which read).
#[derive(Debug)]
pub(crate) struct AgentStatus {
    /// The core's last view.
    view: Mutex<AgentView>,
    /// Messages the callbacks' decoders refused (the core counts stale and future gossip
    /// in its view; both are merged here).
    pub(crate) rejects: RejectCounters,
    /// Events dropped on a full queue (the event sender's counter).
    dropped: Arc<AtomicU64>,
    /// Round durations, one observation per round.
    round_seconds: Histogram,
}

impl AgentStatus {
    pub(crate) fn new(view: AgentView, dropped: Arc<AtomicU64>) -> Self {
        Self {
            view: Mutex::new(view),
            rejects: RejectCounters::default(),
            dropped,
            round_seconds: seconds_histogram(),
        }
    }

    /// Replaces the view with the core's newest.
    pub(crate) fn set(&self, view: AgentView) {
        *self.view.lock().expect("view lock") = view;
    }

    /// The newest checkpoint round on disk, into the stored view (the final view, once
    /// the writer has flushed; during the run the executor sets it with each view).
    pub(crate) fn set_checkpoint_on_disk(&self, round: Option<u64>) {
        if round.is_some() {
            self.view.lock().expect("view lock").checkpoint_on_disk = round;
        }
    }

    /// One round's duration.
    pub(crate) fn observe_round(&self, seconds: f64) {
        self.round_seconds.observe(seconds);
    }

    /// Rejections by reason: the callbacks' and the core's, every reason listed.
    fn rejected(&self, view: &AgentView) -> Vec<(&'static str, u64)> {
        self.rejects
            .snapshot()
            .into_iter()
            .map(|(reason, c)| {
                let core = view.counters.rejected.get(reason).copied().unwrap_or(0);
                (reason, c + core)
            })
            .collect()
    }

    /// The core's last view, as it published it.
    fn core_view(&self) -> AgentView {
        self.view.lock().expect("view lock").clone()
    }

    /// The full view.
    pub(crate) fn view(&self) -> AgentView {
        self.merged(self.core_view())
    }

    fn merged(&self, mut v: AgentView) -> AgentView {
        v.counters.rejected = self
            .rejected(&v)
            .into_iter()
            .filter(|(_, c)| *c > 0)
            .map(|(r, c)| (r.to_owned(), c))
            .collect();
        v.counters.events_dropped += self.dropped.load(Ordering::Relaxed);
        v
    }
}

/// The agent's gauges: its degree, its unreachable neighbours, its checkpoint on disk.
fn gauges(reg: &mut Registry, v: &AgentView) {
    gauge(
        reg,
        "netmarl_agent_degree",
        "Intended degree last round",
        v.degree as i64,
    );
    gauge(
        reg,
        "netmarl_agent_unreachable_neighbours",
        "Intended neighbours the plant hears act whose gossip does not reach this agent",
        v.unreachable.len() as i64,
    );
    if let Some(round) = v.checkpoint_on_disk {
        gauge(
            reg,
            "netmarl_agent_checkpoint_on_disk_round",
            "Round of the newest checkpoint on disk (what a kill -9 resumes from)",
            round as i64,
        );
    }
}

impl runtime::http::Status for AgentStatus {
    fn state_json(&self) -> String {
        serde_json::to_string(&self.view()).expect("view serialises")
    }

    fn metrics(&self, registry: &mut Registry) {
        let core = self.core_view();
        let rejected_by_reason = self.rejected(&core);
        let v = self.merged(core);
        let reg = registry.sub_registry_with_label(("agent".into(), v.id.to_string().into()));
        let c = &v.counters;
        for (name, help, value) in [
            ("rounds", "Rounds completed (action sent)", c.rounds),
            ("learning_steps", "Learning steps done", v.steps),
            ("gossip_sent", "Gossip messages sent", c.gossip_sent),
            (
                "gossip_sent_bytes",
                "Gossip payload bytes sent",
                c.gossip_bytes_sent,
            ),
            (
                "gossip_received",
                "Gossip messages accepted",
                c.gossip_received,
            ),
            (
                "clipped_vectors",
                "Received critic vectors scaled down to the run's clip norm before mixing",
                c.clipped,
            ),
            ("resyncs", "Transition chain restarts", c.resyncs),
            (
                "skipped_rounds",
                "Rounds not learned from: this agent's action was missing at the plant",
                c.skipped_rounds,
            ),
            (
                "gossip_timeouts",
                "Rounds cut short by the gossip deadline",
                c.gossip_timeouts,
            ),
            (
                "events_dropped",
                "Events dropped on a full queue",
                c.events_dropped,
            ),
        ] {
            counter(reg, &format!("netmarl_agent_{name}"), help, value);
        }
        gauges(reg, &v);
        let rejected = Family::<Vec<(String, String)>, Counter<u64>>::default();
        for (reason, count) in rejected_by_reason {
            rejected
                .get_or_create(&vec![("reason".to_owned(), reason.to_owned())])
                .inc_by(count);
        }
        reg.register(
            "netmarl_agent_rejected_messages",
            "Messages rejected, by reason",
            rejected,
        );
        edge_metrics(reg, &v);
        reg.register(
            "netmarl_agent_round_duration_seconds",
            "Round processing time (observation to action)",
            self.round_seconds.clone(),
        );
    }
}

/// Per intended neighbour: its gossip by outcome, the wait armed for it and the 90th
/// percentile of its in-time arrival delays.
fn edge_metrics(reg: &mut Registry, v: &AgentView) {
    runtime::metrics::edges(
        reg,
        "from",
        &v.edges,
        (
            "netmarl_agent_edge_gossip",
            "A neighbour's gossip by outcome: delivered in its round, late (after the round closed; also counted missing), missing",
        ),
        (
            "netmarl_agent_edge_wait_seconds",
            "How long this agent waits for a neighbour's gossip now",
        ),
        Some((
            "netmarl_agent_edge_delay_p90_seconds",
            "90th percentile of a neighbour's recent in-time gossip arrival delays",
        )),
    );
}

/// Counts a message a callback's decoder refused. A malformed or forged message is for
/// the user to look at: a warning, once per burst (the first, then every power of two).
/// Stale and future rounds, expected right after a restart, are debug.
pub(crate) fn reject(status: &AgentStatus, r: Reject, what: &str) {
    let count = status.rejects.count(r);
    if count.is_power_of_two() {
        match r {
            Reject::Stale | Reject::Future => {
                tracing::debug!(reason = r.as_str(), count, "rejected {what} message: {r}");
            }
            _ => tracing::warn!(reason = r.as_str(), count, "rejected {what} message: {r}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::http::Status;

    #[test]
    fn metrics_keep_every_name_and_merge_the_core_and_callback_rejections() {
        let dropped = Arc::new(AtomicU64::new(3));
        let mut view = AgentView {
            id: 2,
            ..AgentView::default()
        };
        view.counters.rounds = 7;
        view.counters.events_dropped = 1;
        view.counters.rejected.insert("stale".into(), 4);
        view.edges.insert(
            1,
            protocol::EdgeCounters {
                delivered: 5,
                late: 1,
                missing: 2,
                wait_ms: 3.0,
                delay_p90_ms: 1.0,
            },
        );
        let status = AgentStatus::new(view, dropped);
        status.rejects.count(Reject::Stale);
        status.rejects.count(Reject::Malformed);
        status.observe_round(0.01);
        let v = status.view();
        assert_eq!(v.counters.rejected.get("stale"), Some(&5));
        assert_eq!(v.counters.rejected.get("malformed"), Some(&1));
        assert_eq!(
            v.counters.rejected.get("future"),
            None,
            "zero counts are left out"
        );
        assert_eq!(v.counters.events_dropped, 4);
        let mut reg = Registry::default();
        status.metrics(&mut reg);
        let text = runtime::metrics::render(&reg).unwrap();
        for name in [
            "rounds_total",
            "learning_steps_total",
            "gossip_sent_total",
            "gossip_sent_bytes_total",
            "gossip_received_total",
            "clipped_vectors_total",
            "resyncs_total",
            "gossip_timeouts_total",
            "events_dropped_total",
            "skipped_rounds_total",
            "degree",
            "round_duration_seconds_count",
        ] {
            assert!(
                text.contains(&format!("netmarl_agent_{name}{{agent=\"2\"")),
                "{name}: {text}"
            );
        }
        assert!(
            text.contains("netmarl_agent_rounds_total{agent=\"2\"} 7"),
            "{text}"
        );
        for line in [
            r#"netmarl_agent_edge_gossip_total{agent="2",from="1",outcome="delivered"} 5"#,
            r#"netmarl_agent_edge_gossip_total{agent="2",from="1",outcome="late"} 1"#,
            r#"netmarl_agent_edge_gossip_total{agent="2",from="1",outcome="missing"} 2"#,
            r#"netmarl_agent_edge_wait_seconds{agent="2",from="1"} 0.003"#,
            r#"netmarl_agent_edge_delay_p90_seconds{agent="2",from="1"} 0.001"#,
        ] {
            assert!(text.contains(line), "{line}: {text}");
        }
        assert!(
            text.contains(r#"netmarl_agent_rejected_messages_total{agent="2",reason="stale"} 5"#)
                && text.contains(r#"reason="future"} 0"#),
            "every reason is listed: {text}"
        );
    }
}
