//! What the plant shows on `/state` (the view as JSON) and `/metrics` (OpenMetrics),
//! served by `runtime::http`.

use std::sync::Mutex;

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
            "Actions missing at the deadline (actuator read 0)",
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
        reg.register(
            "netmarl_plant_action_wait_seconds",
            "Time spent collecting a round's actions",
            self.wait_seconds.clone(),
        );
    }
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
        ]
        .into_iter()
        .filter(|line| !text.contains(line))
        .collect();
        assert!(absent.is_empty(), "{absent:?} not in\n{text}");
        let state: PlantView = serde_json::from_str(&status.state_json()).unwrap();
        assert_eq!(state.rounds_run, 7);
    }
}
