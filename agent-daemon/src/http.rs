//! `/healthz`, `/metrics` (Prometheus text) and `/state` (JSON) of one agent.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;

use crate::Shared;

pub(crate) async fn serve(
    addr: SocketAddr,
    shared: Arc<Shared>,
) -> std::io::Result<tokio::task::JoinHandle<()>> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let app = Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/state", get(state))
        .route("/metrics", get(metrics))
        .with_state(shared);
    Ok(tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::warn!("agent http server stopped: {e}");
        }
    }))
}

async fn state(State(sh): State<Arc<Shared>>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], sh.view_json())
}

async fn metrics(State(sh): State<Arc<Shared>>) -> impl IntoResponse {
    let (id, rounds, steps, sent, sent_bytes, received, clipped, resyncs, timeouts, degree) = {
        let v = sh.view.lock().expect("view lock");
        (
            v.id,
            v.counters.rounds,
            v.steps,
            v.counters.gossip_sent,
            v.counters.gossip_bytes_sent,
            v.counters.gossip_received,
            v.counters.clipped,
            v.counters.resyncs,
            v.counters.gossip_timeouts,
            v.degree,
        )
    };
    let mut reg = Registry::with_labels([("agent".into(), id.to_string().into())].into_iter());
    let counter = |reg: &mut Registry, name: &str, help: &str, value: u64| {
        let c = Counter::<u64>::default();
        c.inc_by(value);
        reg.register(name, help, c);
    };
    counter(
        &mut reg,
        "netmarl_agent_rounds",
        "Rounds completed (action sent)",
        rounds,
    );
    counter(
        &mut reg,
        "netmarl_agent_learning_steps",
        "Learning steps done",
        steps,
    );
    counter(
        &mut reg,
        "netmarl_agent_gossip_sent",
        "Gossip messages sent",
        sent,
    );
    counter(
        &mut reg,
        "netmarl_agent_gossip_sent_bytes",
        "Gossip payload bytes sent",
        sent_bytes,
    );
    counter(
        &mut reg,
        "netmarl_agent_gossip_received",
        "Gossip messages accepted",
        received,
    );
    counter(
        &mut reg,
        "netmarl_agent_clipped_vectors",
        "Received critic vectors scaled down to the run's clip norm before mixing",
        clipped,
    );
    counter(
        &mut reg,
        "netmarl_agent_resyncs",
        "Transition chain restarts",
        resyncs,
    );
    counter(
        &mut reg,
        "netmarl_agent_gossip_timeouts",
        "Rounds cut short by the gossip deadline",
        timeouts,
    );
    counter(
        &mut reg,
        "netmarl_agent_events_dropped",
        "Events dropped on a full queue",
        sh.events_dropped.load(Ordering::Relaxed),
    );
    let g = Gauge::<i64>::default();
    g.set(degree as i64);
    reg.register("netmarl_agent_degree", "Intended degree last round", g);
    let rejected = Family::<Vec<(String, String)>, Counter<u64>>::default();
    for (reason, count) in sh.rejects.snapshot() {
        rejected
            .get_or_create(&vec![("reason".to_owned(), reason.to_owned())])
            .inc_by(count);
    }
    reg.register(
        "netmarl_agent_rejected_messages",
        "Messages rejected, by reason",
        rejected,
    );
    reg.register(
        "netmarl_agent_round_duration_seconds",
        "Round processing time (observation to action)",
        sh.round_seconds.clone(),
    );
    let mut out = String::new();
    if encode(&mut out, &reg).is_err() {
        return (
            axum::http::StatusCode::INTERNAL_SERVER_ERROR,
            [(header::CONTENT_TYPE, "text/plain")],
            String::from("encoding failed\n"),
        );
    }
    (
        axum::http::StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        out,
    )
}
