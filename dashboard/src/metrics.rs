//! `/metrics`: OpenMetrics text (prometheus-client), built per scrape from the picture
//! and the I/O counters. Per-agent series carry an `agent` label, per-edge series `from`
//! and `to` (the sender and the receiving agent); units are the last name part.

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;
use protocol::TelemetryMsg;
use runtime::metrics::{counter, gauge, gauge_f64};

use crate::app::Io;
use crate::hub::{Hub, MetricsSnapshot};

type Labels = Vec<(String, String)>;
type FGauge = Family<Labels, Gauge<f64, std::sync::atomic::AtomicU64>>;
type FCounter = Family<Labels, Counter<u64>>;

fn agent(i: usize) -> Labels {
    vec![("agent".to_owned(), i.to_string())]
}

/// The metrics of `hub` and `io`.
pub fn registry(hub: &Hub, io: &Io) -> Registry {
    let mut reg = Registry::default();
    let snap = hub.metrics_snapshot();
    run_gauges(&mut reg, hub, &snap);
    telemetry_series(&mut reg, &snap.telemetry);
    polled_series(&mut reg, &snap);
    edge_series(&mut reg, hub);
    reg.register(
        "netmarl_agent_round_duration_seconds",
        "Time from observation to action, per round (from telemetry)",
        hub.round_seconds.clone(),
    );
    dashboard_counters(&mut reg, hub, io, &snap);
    reg
}

fn run_gauges(reg: &mut Registry, hub: &Hub, snap: &MetricsSnapshot) {
    let run = hub.run_status();
    let gauges = [
        (
            "netmarl_run_round",
            "Next round the plant collects",
            run.round.unwrap_or(0) as f64,
        ),
        (
            "netmarl_run_rounds_per_second",
            "Rounds per second over the last 100 rounds",
            run.rounds_per_second,
        ),
        (
            "netmarl_run_reward_window",
            "Globally averaged reward, mean of the last 100 rounds",
            run.reward.window.unwrap_or(f64::NAN),
        ),
        (
            "netmarl_run_reward_running",
            "Globally averaged reward, mean since round 0",
            run.reward.running.unwrap_or(f64::NAN),
        ),
        (
            "netmarl_run_disagreement",
            "Network disagreement sqrt(1/N sum ||w_i - mean w||^2) at the last state poll",
            snap.network_disagreement.map_or(f64::NAN, |d| d.0),
        ),
        (
            "netmarl_run_agents_alive",
            "Agents whose liveliness token the dashboard sees",
            run.agents_alive as f64,
        ),
        (
            "netmarl_run_agents_expected",
            "Agents in the run",
            run.agents_expected as f64,
        ),
        (
            "netmarl_run_paused",
            "1 while the run is paused",
            f64::from(u8::from(run.paused)),
        ),
    ];
    for (name, help, value) in gauges {
        gauge_f64(reg, name, help, value);
    }
    plant_clock(reg, snap.plant.as_ref());
    let alive = FGauge::default();
    for i in 0..hub.n() {
        alive
            .get_or_create(&agent(i))
            .set(f64::from(u8::from(snap.alive.contains(&i))));
    }
    reg.register(
        "netmarl_agent_alive",
        "1 while the agent's liveliness token is seen",
        alive,
    );
}

/// The plant's clock as its status reports it (the plant's own `/metrics` has the same
/// figures as `netmarl_plant_period_seconds` and `netmarl_plant_tick_interval_seconds`):
/// period 0 in barrier rounds; NaN before a status.
fn plant_clock(reg: &mut Registry, plant: Option<&protocol::PlantStatusMsg>) {
    gauge_f64(
        reg,
        "netmarl_run_period_seconds",
        "The plant clock's period (0: barrier rounds)",
        plant.map_or(f64::NAN, |p| p.period_ms as f64 / 1e3),
    );
    let ticks = FGauge::default();
    for (q, value) in [
        ("0.5", plant.map(|p| p.tick_p50_ms)),
        ("0.99", plant.map(|p| p.tick_p99_ms)),
    ] {
        ticks
            .get_or_create(&vec![("quantile".to_owned(), q.to_owned())])
            .set(value.map_or(f64::NAN, |ms| ms / 1e3));
    }
    reg.register(
        "netmarl_run_tick_interval_seconds",
        "The plant's tick-to-tick interval quantiles over its last ticks (clock mode; 0 in barrier rounds)",
        ticks,
    );
}

/// A family per field of the agents' telemetry.
fn telemetry_series(reg: &mut Registry, telemetry: &[TelemetryMsg]) {
    type Field = fn(&TelemetryMsg) -> f64;
    let gauges: [(&str, &str, Field); 6] = [
        (
            "netmarl_agent_round",
            "Last round whose action the agent sent",
            |t| t.round as f64,
        ),
        ("netmarl_agent_degree", "Intended degree last round", |t| {
            t.degree as f64
        }),
        (
            "netmarl_agent_neighbours_heard",
            "Neighbours heard and mixed last round, |N_i(t)|",
            |t| t.neighbours.len() as f64,
        ),
        (
            "netmarl_agent_disagreement",
            "Distance of the critic to its neighbourhood mean before the last mix",
            |t| t.disagreement,
        ),
        ("netmarl_agent_mu", "Average-reward estimate", |t| t.mu),
        (
            "netmarl_agent_q_probe",
            "Q(s*, a*) of the agent's critic",
            |t| t.q_probe,
        ),
    ];
    for (name, help, value) in gauges {
        let family = FGauge::default();
        for t in telemetry {
            family.get_or_create(&agent(t.agent)).set(value(t));
        }
        reg.register(name, help, family);
    }
    let steps = FCounter::default();
    for t in telemetry {
        steps.get_or_create(&agent(t.agent)).inc_by(t.steps);
    }
    reg.register("netmarl_agent_learning_steps", "Learning steps done", steps);
}

/// The counters of the agents' last polled states.
fn polled_series(reg: &mut Registry, snap: &MetricsSnapshot) {
    type Field = fn(&protocol::Counters) -> u64;
    let counters: [(&str, &str, Field); 4] = [
        (
            "netmarl_agent_rounds",
            "Rounds the agent completed since its process started (last state poll)",
            |c| c.rounds,
        ),
        (
            "netmarl_agent_gossip_sent_messages",
            "Gossip messages sent (last state poll)",
            |c| c.gossip_sent,
        ),
        (
            "netmarl_agent_gossip_received_messages",
            "Gossip messages accepted (last state poll)",
            |c| c.gossip_received,
        ),
        (
            "netmarl_agent_gossip_timeouts",
            "Rounds whose gossip wait hit the deadline (last state poll)",
            |c| c.gossip_timeouts,
        ),
    ];
    for (name, help, value) in counters {
        let family = FCounter::default();
        for v in &snap.views {
            family
                .get_or_create(&agent(v.view.id))
                .inc_by(value(&v.view.counters));
        }
        reg.register(name, help, family);
    }
    let rejected = FCounter::default();
    for v in snap.views.iter().map(|s| &s.view) {
        for reason in protocol::Reject::ALL {
            let c = v.counters.rejected.get(reason.as_str()).copied();
            let mut labels = agent(v.id);
            labels.push(("reason".to_owned(), reason.as_str().to_owned()));
            rejected.get_or_create(&labels).inc_by(c.unwrap_or(0));
        }
    }
    reg.register(
        "netmarl_agent_rejected_messages",
        "Messages the agent rejected, by reason (last state poll)",
        rejected,
    );
}

/// Per directed edge `from -> to` (as the receiver `to` counted it): the agents' totals
/// from the last poll, and the dashboard's figures over the recent polls.
fn edge_series(reg: &mut Registry, hub: &Hub) {
    let view = hub.edges();
    let edge = |from: usize, to: usize| {
        vec![
            ("from".to_owned(), from.to_string()),
            ("to".to_owned(), to.to_string()),
        ]
    };
    let totals = FCounter::default();
    let (missing, late, rounds) = (FGauge::default(), FGauge::default(), FGauge::default());
    let mut lossy = 0i64;
    for e in &view.edges {
        // The agent's own /metrics names these netmarl_agent_edge_gossip{agent, from, outcome}.
        for (outcome, n) in [
            ("delivered", e.total.delivered),
            ("late", e.total.late),
            ("missing", e.total.missing),
        ] {
            let labels = vec![
                ("agent".to_owned(), e.to.to_string()),
                ("from".to_owned(), e.from.to_string()),
                ("outcome".to_owned(), outcome.to_owned()),
            ];
            totals.get_or_create(&labels).inc_by(n);
        }
        rounds
            .get_or_create(&edge(e.from, e.to))
            .set(e.window.rounds() as f64);
        // An edge without a round in the window has no ratio: no series rather than NaN.
        if let (Some(m), Some(l)) = (e.missing_ratio, e.late_ratio) {
            missing.get_or_create(&edge(e.from, e.to)).set(m);
            late.get_or_create(&edge(e.from, e.to)).set(l);
        }
        lossy += i64::from(e.lossy);
    }
    reg.register(
        "netmarl_agent_edge_gossip",
        "A neighbour's gossip at the agent by outcome: delivered in its round, late (after the round closed; also counted missing), missing (last state poll)",
        totals,
    );
    reg.register(
        "netmarl_dashboard_edge_window_rounds",
        "Rounds of the edge from -> to in the recent state polls' window",
        rounds,
    );
    reg.register(
        "netmarl_dashboard_edge_missing_ratio",
        "Fraction of the edge's rounds in the window that closed without from's gossip at to (late ones included)",
        missing,
    );
    reg.register(
        "netmarl_dashboard_edge_late_ratio",
        "Fraction of the edge's rounds in the window whose gossip came after the round closed",
        late,
    );
    gauge(
        reg,
        "netmarl_dashboard_lossy_edges",
        "Directed edges chronically lossy over the window (enough rounds, missing ratio at least the threshold)",
        lossy,
    );
}

/// What the dashboard itself accepted, refused and asked.
fn dashboard_counters(reg: &mut Registry, hub: &Hub, io: &Io, snap: &MetricsSnapshot) {
    counter(
        reg,
        "netmarl_dashboard_telemetry_messages",
        "Telemetry messages the dashboard accepted",
        snap.telemetry_received,
    );
    let rejected = FCounter::default();
    for (reason, c) in hub.rejects.snapshot() {
        rejected
            .get_or_create(&vec![("reason".to_owned(), reason.to_owned())])
            .inc_by(c);
    }
    reg.register(
        "netmarl_dashboard_rejected_messages",
        "Peer payloads the dashboard rejected, by reason",
        rejected,
    );
    let q = io.states().totals();
    let state_counters = [
        (
            "netmarl_dashboard_state_requests",
            "GET /api/v1/agents/{id} requests for a known agent",
            q.requests,
        ),
        (
            "netmarl_dashboard_state_requests_from_picture",
            "State requests served from the picture (a state young enough)",
            q.from_picture,
        ),
        (
            "netmarl_dashboard_state_requests_joined",
            "State requests that waited for a query in flight for the same agent",
            q.joined,
        ),
        (
            "netmarl_dashboard_state_queries",
            "State queries the dashboard sent to agents on behalf of requests",
            q.queries,
        ),
        (
            "netmarl_dashboard_state_query_failures",
            "State queries that got no usable answer",
            q.failed,
        ),
    ];
    for (name, help, value) in state_counters {
        counter(reg, name, help, value);
    }
}
