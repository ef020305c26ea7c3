//! `/metrics`: Prometheus text exposition (prometheus-client), rendered per scrape from
//! the hub. Per-agent series carry an `agent` label; units are the last name part.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;

use crate::hub::Hub;

type Labels = Vec<(String, String)>;
type FGauge = Family<Labels, Gauge<f64, std::sync::atomic::AtomicU64>>;
type FCounter = Family<Labels, Counter<u64>>;

fn agent(i: usize) -> Labels {
    vec![("agent".to_owned(), i.to_string())]
}

fn gauge(reg: &mut Registry, name: &str, help: &str, value: f64) {
    let g = Gauge::<f64, std::sync::atomic::AtomicU64>::default();
    g.set(value);
    reg.register(name, help, g);
}

/// Renders the metrics of `hub`.
pub fn render(hub: &Hub) -> Result<String, std::fmt::Error> {
    let mut reg = Registry::default();
    let run = hub.run_status();
    let snap = hub.metrics_snapshot();
    gauge(
        &mut reg,
        "netmarl_run_round",
        "Next round the plant collects",
        run.round.unwrap_or(0) as f64,
    );
    gauge(
        &mut reg,
        "netmarl_run_rounds_per_second",
        "Rounds per second over the last 100 rounds",
        run.rounds_per_second,
    );
    gauge(
        &mut reg,
        "netmarl_run_reward_window",
        "Globally averaged reward, mean of the last 100 rounds",
        run.reward.window.unwrap_or(f64::NAN),
    );
    gauge(
        &mut reg,
        "netmarl_run_reward_running",
        "Globally averaged reward, mean since round 0",
        run.reward.running.unwrap_or(f64::NAN),
    );
    gauge(
        &mut reg,
        "netmarl_run_disagreement",
        "Network disagreement sqrt(1/N sum ||w_i - mean w||^2) at the last state poll",
        snap.network_disagreement.map_or(f64::NAN, |d| d.0),
    );
    gauge(
        &mut reg,
        "netmarl_run_agents_alive",
        "Agents whose liveliness token the dashboard sees",
        run.agents_alive as f64,
    );
    gauge(
        &mut reg,
        "netmarl_run_agents_expected",
        "Agents in the run",
        run.agents_expected as f64,
    );
    gauge(
        &mut reg,
        "netmarl_run_paused",
        "1 while the run is paused",
        f64::from(u8::from(run.paused)),
    );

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
    let round = FGauge::default();
    let degree = FGauge::default();
    let heard = FGauge::default();
    let disagreement = FGauge::default();
    let mu = FGauge::default();
    let q = FGauge::default();
    let steps = FCounter::default();
    for t in &snap.telemetry {
        let l = agent(t.agent);
        round.get_or_create(&l).set(t.round as f64);
        degree.get_or_create(&l).set(t.degree as f64);
        heard.get_or_create(&l).set(t.neighbours.len() as f64);
        disagreement.get_or_create(&l).set(t.disagreement);
        mu.get_or_create(&l).set(t.mu);
        q.get_or_create(&l).set(t.q_probe);
        steps.get_or_create(&l).inc_by(t.steps);
    }
    reg.register(
        "netmarl_agent_round",
        "Last round whose action the agent sent",
        round,
    );
    reg.register("netmarl_agent_degree", "Intended degree last round", degree);
    reg.register(
        "netmarl_agent_neighbours_heard",
        "Neighbours heard and mixed last round, |N_i(t)|",
        heard,
    );
    reg.register(
        "netmarl_agent_disagreement",
        "Distance of the critic to its neighbourhood mean before the last mix",
        disagreement,
    );
    reg.register("netmarl_agent_mu", "Average-reward estimate", mu);
    reg.register(
        "netmarl_agent_q_probe",
        "Q(s*, a*) of the agent's critic",
        q,
    );
    reg.register("netmarl_agent_learning_steps", "Learning steps done", steps);

    let rounds = FCounter::default();
    let sent = FCounter::default();
    let received = FCounter::default();
    let rejected = FCounter::default();
    let timeouts = FCounter::default();
    for v in &snap.views {
        let l = agent(v.id);
        rounds.get_or_create(&l).inc_by(v.counters.rounds);
        sent.get_or_create(&l).inc_by(v.counters.gossip_sent);
        received
            .get_or_create(&l)
            .inc_by(v.counters.gossip_received);
        timeouts
            .get_or_create(&l)
            .inc_by(v.counters.gossip_timeouts);
        for reason in protocol::Reject::ALL {
            let c = v
                .counters
                .rejected
                .get(reason.as_str())
                .copied()
                .unwrap_or(0);
            let mut lr = l.clone();
            lr.push(("reason".to_owned(), reason.as_str().to_owned()));
            rejected.get_or_create(&lr).inc_by(c);
        }
    }
    reg.register(
        "netmarl_agent_rounds",
        "Rounds the agent completed since its process started (last state poll)",
        rounds,
    );
    reg.register(
        "netmarl_agent_gossip_sent_messages",
        "Gossip messages sent (last state poll)",
        sent,
    );
    reg.register(
        "netmarl_agent_gossip_received_messages",
        "Gossip messages accepted (last state poll)",
        received,
    );
    reg.register(
        "netmarl_agent_gossip_timeouts",
        "Rounds whose gossip wait hit the deadline (last state poll)",
        timeouts,
    );
    reg.register(
        "netmarl_agent_rejected_messages",
        "Messages the agent rejected, by reason (last state poll)",
        rejected,
    );
    reg.register(
        "netmarl_agent_round_duration_seconds",
        "Time from observation to action, per round (from telemetry)",
        hub.round_seconds.clone(),
    );
    let tel = Counter::<u64>::default();
    tel.inc_by(snap.telemetry_received);
    reg.register(
        "netmarl_dashboard_telemetry_messages",
        "Telemetry messages the dashboard accepted",
        tel,
    );
    let drej = FCounter::default();
    for (reason, c) in hub.rejects.snapshot() {
        drej.get_or_create(&vec![("reason".to_owned(), reason.to_owned())])
            .inc_by(c);
    }
    reg.register(
        "netmarl_dashboard_rejected_messages",
        "Messages the dashboard rejected, by reason",
        drej,
    );
    let mut out = String::new();
    encode(&mut out, &reg)?;
    Ok(out)
}
