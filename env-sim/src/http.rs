//! What the plant shows on `/state` (the view as JSON) and `/metrics` (OpenMetrics),
//! served by `runtime::http`.

use std::sync::Mutex;

use std::sync::atomic::AtomicU64;

use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use protocol::RejectCounters;
use runtime::metrics::{counter, gauge, seconds_histogram};

use crate::core::PlantSnapshot;

/// The plant's status: the core's last snapshot (replaced by the executor), the
/// decoder's rejections (counted by the action callback) and the wait histogram.
#[derive(Debug)]
pub(crate) struct PlantStatus {
    snapshot: Mutex<PlantSnapshot>,
    /// Actions the decoder refused (size, shape, version, sender, finiteness).
    pub(crate) rejects: RejectCounters,
    /// Time spent collecting a round's actions.
    pub(crate) wait_seconds: Histogram,
}

impl PlantStatus {
    pub(crate) fn new(snapshot: PlantSnapshot) -> Self {
        Self {
            snapshot: Mutex::new(snapshot),
            rejects: RejectCounters::default(),
            wait_seconds: seconds_histogram(),
        }
    }

    pub(crate) fn snapshot(&self) -> PlantSnapshot {
        self.snapshot.lock().expect("snapshot lock").clone()
    }

    pub(crate) fn replace(&self, snapshot: PlantSnapshot) {
        *self.snapshot.lock().expect("snapshot lock") = snapshot;
    }
}

impl runtime::http::Status for PlantStatus {
    fn state_json(&self) -> String {
        serde_json::to_string(&self.snapshot().view).expect("view serialises")
    }

    fn metrics(&self, reg: &mut Registry) {
        let s = self.snapshot();
        let v = &s.view;
        counter(
            reg,
            "netmarl_plant_rounds",
            "Rounds applied by this process",
            v.rounds_run,
        );
        counter(
            reg,
            "netmarl_plant_missing_actions",
            "Actions missing when their round closed (the last applied one held)",
            v.missing_actions,
        );
        counter(
            reg,
            "netmarl_plant_rejected_messages",
            "Action messages rejected",
            self.rejects.total() + s.rejects.total(),
        );
        gauge(
            reg,
            "netmarl_plant_round",
            "Round being collected",
            v.round as i64,
        );
        if let Some(round) = v.checkpoint_on_disk {
            gauge(
                reg,
                "netmarl_plant_checkpoint_on_disk_round",
                "Round of the newest checkpoint on disk (what a kill -9 resumes from)",
                round as i64,
            );
        }
        counter(
            reg,
            "netmarl_plant_checkpoints_superseded",
            "Checkpoints replaced by a newer one before the writer reached them (a slow disk)",
            v.checkpoints_superseded,
        );
        reg.register(
            "netmarl_plant_action_wait_seconds",
            "Time spent collecting a round's actions",
            self.wait_seconds.clone(),
        );
        clock_metrics(reg, v);
        action_metrics(reg, v);
    }
}

type Labels = Vec<(String, String)>;
type FloatGauge = Gauge<f64, AtomicU64>;

/// The clock's period and its tick-to-tick intervals (zero in barrier mode).
fn clock_metrics(reg: &mut Registry, v: &crate::core::PlantView) {
    let period = FloatGauge::default();
    period.set(v.period_ms as f64 / 1e3);
    reg.register(
        "netmarl_plant_period_seconds",
        "The plant clock's period (0: barrier rounds)",
        period,
    );
    let ticks = Family::<Labels, FloatGauge>::default();
    for (q, ms) in [("0.5", v.tick_p50_ms), ("0.99", v.tick_p99_ms)] {
        ticks
            .get_or_create(&vec![("quantile".to_owned(), q.to_owned())])
            .set(ms / 1e3);
    }
    reg.register(
        "netmarl_plant_tick_interval_seconds",
        "Tick-to-tick interval quantiles over the last ticks (clock mode)",
        ticks,
    );
    counter(
        reg,
        "netmarl_plant_overruns",
        "Ticks that came more than a period late (grid points skipped)",
        v.overruns,
    );
}

/// Per agent: its actions by outcome and the wait armed for it.
fn action_metrics(reg: &mut Registry, v: &crate::core::PlantView) {
    runtime::metrics::edges(
        reg,
        "agent",
        &v.actions,
        (
            "netmarl_plant_agent_actions",
            "An agent's actions by outcome: delivered in their round, late (after it closed; also counted missing), missing",
        ),
        (
            "netmarl_plant_agent_wait_seconds",
            "How long the plant waits for an agent's action now",
        ),
        None,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::{PlantView, WindowRejects};
    use runtime::http::Status;

    fn scrape(status: &PlantStatus) -> String {
        let mut reg = Registry::default();
        status.metrics(&mut reg);
        runtime::metrics::render(&reg).expect("renders")
    }

    #[test]
    fn metrics_keep_their_names_and_merge_both_rejection_counts() {
        let status = PlantStatus::new(PlantSnapshot {
            view: PlantView {
                rounds_run: 7,
                missing_actions: 2,
                round: 9,
                period_ms: 20,
                tick_p50_ms: 20.0,
                tick_p99_ms: 21.5,
                overruns: 1,
                checkpoint_on_disk: Some(5),
                checkpoints_superseded: 2,
                actions: [(
                    1,
                    protocol::EdgeCounters {
                        delivered: 6,
                        late: 1,
                        missing: 1,
                        wait_ms: 4.0,
                        delay_p90_ms: 1.0,
                    },
                )]
                .into_iter()
                .collect(),
                ..PlantView::default()
            },
            rejects: WindowRejects {
                stale: 3,
                future: 1,
            },
        });
        status.rejects.count(protocol::Reject::Malformed);
        status.wait_seconds.observe(0.01);
        let text = scrape(&status);
        let absent: Vec<&str> = [
            "netmarl_plant_rounds_total 7",
            "netmarl_plant_missing_actions_total 2",
            "netmarl_plant_rejected_messages_total 5",
            "netmarl_plant_round 9",
            "netmarl_plant_action_wait_seconds_count 1",
            "netmarl_plant_period_seconds 0.02",
            r#"netmarl_plant_tick_interval_seconds{quantile="0.5"} 0.02"#,
            r#"netmarl_plant_tick_interval_seconds{quantile="0.99"} 0.0215"#,
            "netmarl_plant_overruns_total 1",
            "netmarl_plant_checkpoint_on_disk_round 5",
            "netmarl_plant_checkpoints_superseded_total 2",
            r#"netmarl_plant_agent_actions_total{agent="1",outcome="late"} 1"#,
            r#"netmarl_plant_agent_actions_total{agent="1",outcome="delivered"} 6"#,
            r#"netmarl_plant_agent_wait_seconds{agent="1"} 0.004"#,
        ]
        .into_iter()
        .filter(|line| !text.contains(line))
        .collect();
        assert!(absent.is_empty(), "{absent:?} not in\n{text}");
        let state: PlantView = serde_json::from_str(&status.state_json()).unwrap();
        assert_eq!(state.rounds_run, 7);
    }
}
