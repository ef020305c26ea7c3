//! `/healthz`, `/metrics` (Prometheus text) and `/state` (JSON) of the plant.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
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
            tracing::warn!("plant http server stopped: {e}");
        }
    }))
}

async fn state(State(sh): State<Arc<Shared>>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], sh.view_json())
}

async fn metrics(State(sh): State<Arc<Shared>>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        render(&sh),
    )
}

fn render(sh: &Shared) -> (StatusCode, String) {
    let v = sh.view.lock().expect("view lock").clone();
    let mut reg = Registry::default();
    let rounds = Counter::<u64>::default();
    rounds.inc_by(v.rounds_run);
    reg.register(
        "netmarl_plant_rounds",
        "Rounds applied by this process",
        rounds,
    );
    let missing = Counter::<u64>::default();
    missing.inc_by(v.missing_actions);
    reg.register(
        "netmarl_plant_missing_actions",
        "Actions missing at the deadline (actuator read 0)",
        missing,
    );
    let rejected = Counter::<u64>::default();
    rejected.inc_by(sh.rejects.total());
    reg.register(
        "netmarl_plant_rejected_messages",
        "Action messages rejected",
        rejected,
    );
    let round = Gauge::<i64>::default();
    round.set(v.round as i64);
    reg.register("netmarl_plant_round", "Round being collected", round);
    reg.register(
        "netmarl_plant_action_wait_seconds",
        "Time spent collecting a round's actions",
        sh.wait_seconds.clone(),
    );
    let mut out = String::new();
    if encode(&mut out, &reg).is_err() {
        return (
            StatusCode::INTERNAL_SERVER_ERROR,
            String::from("encoding failed\n"),
        );
    }
    (StatusCode::OK, out)
}
