//! The router without a server or a network: a hub fed messages by hand, requests sent
//! with `tower::ServiceExt::oneshot`.

use std::sync::Arc;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use dashboard::db::History;
use dashboard::{Hub, router};
use marl_core::RunConfig;
use protocol::{PROTOCOL_VERSION, PlantStatusMsg, RunSpec, TelemetryMsg, Timing};
use tower::ServiceExt;

const N: usize = 5;
const TOKEN: &str = "0123456789abcdef0123456789abcdef";

fn spec() -> RunSpec {
    RunSpec {
        v: PROTOCOL_VERSION,
        run: "t".into(),
        config: RunConfig {
            n: N,
            ..RunConfig::default()
        },
        timing: Timing::default(),
        checkpoint_every: 10,
    }
}

fn telemetry(agent: usize, round: u64) -> TelemetryMsg {
    TelemetryMsg {
        v: PROTOCOL_VERSION,
        round,
        agent,
        steps: round - 1,
        mu: -0.5,
        td_error: 0.1,
        degree: 2,
        neighbours: vec![(agent + 1) % N],
        missing: vec![(agent + N - 1) % N],
        disagreement: 0.01 * agent as f64,
        q_probe: 1.0 + agent as f64,
        round_seconds: 0.002,
    }
}

fn status(round: u64) -> PlantStatusMsg {
    PlantStatusMsg {
        v: PROTOCOL_VERSION,
        round,
        s: 0.25,
        reward: -0.7,
        reward_window: -0.75,
        reward_running: -0.8,
        rounds_per_second: 500.0,
        missing: 0,
        alive: (0..N).collect(),
        paused: false,
    }
}

fn hub(history: Option<History>) -> Arc<Hub> {
    let hub = Hub::new(spec(), history, Some(TOKEN.into()));
    for i in 0..N {
        hub.on_agent_alive(i, true);
        hub.on_telemetry(telemetry(i, 11));
    }
    hub.on_plant_status(status(11));
    hub
}

async fn call(hub: &Arc<Hub>, req: Request<Body>) -> (StatusCode, String) {
    let resp = router(hub.clone()).oneshot(req).await.unwrap();
    let status = resp.status();
    let body = axum::body::to_bytes(resp.into_body(), 1 << 24)
        .await
        .unwrap();
    (status, String::from_utf8(body.to_vec()).unwrap())
}

fn get(path: &str) -> Request<Body> {
    Request::get(path).body(Body::empty()).unwrap()
}

fn post(path: &str, token: Option<&str>, body: Vec<u8>) -> Request<Body> {
    let mut b = Request::post(path).header(header::CONTENT_LENGTH, body.len());
    if let Some(t) = token {
        b = b.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    b.body(Body::from(body)).unwrap()
}

#[tokio::test]
async fn run_agents_and_topology_reflect_what_was_fed() {
    let hub = hub(None);
    let (s, body) = call(&hub, get("/api/v1/run")).await;
    assert_eq!(s, StatusCode::OK);
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(run["round"], 11);
    assert_eq!(run["agents_alive"], N);
    assert_eq!(run["reward"]["window"], -0.75);
    assert_eq!(run["spec"]["config"]["n"], N);

    let (_, body) = call(&hub, get("/api/v1/agents")).await;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
    assert_eq!(rows.len(), N);
    assert_eq!(rows[3]["q_probe"], 4.0);
    assert_eq!(rows[3]["neighbours"], serde_json::json!([4]));

    // Agent i heard i+1 and missed i-1: on the ring every edge is heard one way only.
    let (_, body) = call(&hub, get("/api/v1/topology")).await;
    let topo: serde_json::Value = serde_json::from_str(&body).unwrap();
    let edges = topo["edges"].as_array().unwrap();
    assert_eq!(edges.len(), N);
    assert!(edges.iter().all(|e| e["state"] == "partial"), "{edges:?}");
    // Round 12: agent 0 hears nobody, agent 1 misses agent 0: the 0-1 edge is cut. The
    // graph waits until every live agent reported round 12.
    hub.on_telemetry(TelemetryMsg {
        neighbours: vec![],
        missing: vec![1],
        ..telemetry(0, 12)
    });
    hub.on_telemetry(TelemetryMsg {
        neighbours: vec![2],
        missing: vec![0],
        ..telemetry(1, 12)
    });
    let (_, body) = call(&hub, get("/api/v1/topology")).await;
    let topo: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(topo["round"], 10, "agents 2..4 are still at round 11");
    for i in 2..N {
        hub.on_telemetry(telemetry(i, 12));
    }
    let (_, body) = call(&hub, get("/api/v1/topology")).await;
    let topo: serde_json::Value = serde_json::from_str(&body).unwrap();
    let e01 = topo["edges"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["a"] == 0 && e["b"] == 1)
        .unwrap()
        .clone();
    assert_eq!(e01["state"], "cut");
    assert_eq!(topo["round"], 11);
    assert!(!topo["intended"].as_array().unwrap().is_empty());
}

#[tokio::test]
async fn unknown_agents_are_404_with_a_json_error_and_no_session_is_503() {
    let hub = hub(None);
    for path in ["/api/v1/agents/5", "/api/v1/agents/x", "/api/v1/agents/-1"] {
        let (s, body) = call(&hub, get(path)).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{path}");
        let e: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert!(e["error"].as_str().unwrap().contains("no agent"), "{body}");
    }
    let (s, _) = call(&hub, get("/api/v1/agents/2")).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
}

#[tokio::test]
async fn mutations_need_the_token_and_bodies_are_capped() {
    let hub = hub(None);
    let (s, _) = call(&hub, post("/api/v1/run/pause", None, vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _) = call(&hub, post("/api/v1/run/pause", Some("wrong"), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let almost = format!("{}x", &TOKEN[..TOKEN.len() - 1]);
    let (s, _) = call(&hub, post("/api/v1/run/resume", Some(&almost), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _) = call(
        &hub,
        post("/api/v1/run/pause", Some(TOKEN), vec![b'x'; 1 << 20]),
    )
    .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE);
    // The right token gets through auth; with no zenoh session the plant is unreachable.
    let (s, _) = call(&hub, post("/api/v1/run/pause", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
    // A dashboard without a token refuses every mutation.
    let open = Hub::new(spec(), None, None);
    let (s, body) = call(&open, post("/api/v1/run/pause", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    assert!(body.contains("no token configured"), "{body}");
}

#[tokio::test]
async fn every_route_is_in_the_openapi_document_and_answers() {
    let hub = hub(None);
    let (s, body) = call(&hub, get("/api/v1/openapi.json")).await;
    assert_eq!(s, StatusCode::OK);
    let doc: serde_json::Value = serde_json::from_str(&body).unwrap();
    let paths = doc["paths"].as_object().unwrap();
    for (path, item) in paths {
        for method in item.as_object().unwrap().keys() {
            let concrete = path.replace("{id}", "1");
            let req = match method.as_str() {
                "get" => get(&concrete),
                "post" => post(&concrete, None, vec![]),
                m => panic!("unexpected method {m}"),
            };
            let (s, _) = call(&hub, req).await;
            assert!(
                s != StatusCode::NOT_FOUND && s != StatusCode::METHOD_NOT_ALLOWED,
                "{method} {path}: {s}"
            );
        }
    }
    for p in [
        "/",
        "/assets/app.js",
        "/healthz",
        "/metrics",
        "/api/v1/run",
        "/api/v1/agents",
        "/api/v1/agents/{id}",
        "/api/v1/topology",
        "/api/v1/history",
        "/api/v1/run/pause",
        "/api/v1/run/resume",
        "/api/v1/openapi.json",
    ] {
        assert!(
            paths.contains_key(p),
            "{p} missing from the OpenAPI document"
        );
    }
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
    // A route that is not served is not a silent 200.
    let (s, _) = call(&hub, get("/api/v1/nope")).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn history_is_served_from_the_database_and_validated() {
    let dir = tempfile::tempdir().unwrap();
    let db = History::open(&dir.path().join("h.sqlite"), "t", 1000).unwrap();
    let hub = hub(Some(db));
    for r in 12..40 {
        hub.on_plant_status(status(r));
        for i in 0..N {
            hub.on_telemetry(telemetry(i, r));
        }
        let samples = hub.take_samples();
        // Nothing new without progress.
        assert!(hub.take_samples().is_empty());
        hub.history().unwrap().insert(&samples).unwrap();
    }
    let (s, body) = call(
        &hub,
        get("/api/v1/history?series=reward_window,q&points=10"),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    let series = h["series"].as_array().unwrap();
    assert_eq!(series.len(), 1 + N);
    assert_eq!(series[0]["name"], "reward_window");
    assert_eq!(series[0]["stored"], 28);
    assert_eq!(series[0]["points"].as_array().unwrap().len(), 10);
    assert_eq!(series[1]["name"], "q/0");
    let (s, body) = call(&hub, get("/api/v1/history?series=bogus")).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(body.contains("unknown series"), "{body}");
    let (s, _) = call(&hub, get("/api/v1/history?from=30&to=20")).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (s, body) = call(&hub, get("/api/v1/history?from=20&to=25")).await;
    assert_eq!(s, StatusCode::OK);
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    let pts = h["series"][0]["points"].as_array().unwrap();
    assert_eq!(pts.first().unwrap()[0], 20.0);
    assert_eq!(pts.last().unwrap()[0], 25.0);
}

#[tokio::test]
async fn metrics_carry_per_agent_series() {
    let hub = hub(None);
    let (s, body) = call(&hub, get("/metrics")).await;
    assert_eq!(s, StatusCode::OK);
    for i in 0..N {
        assert!(
            body.contains(&format!("netmarl_agent_round{{agent=\"{i}\"}} 11")),
            "{body}"
        );
        assert!(body.contains(&format!(
            "netmarl_agent_round_duration_seconds_count{{agent=\"{i}\"}} 1"
        )));
    }
    assert!(body.contains("netmarl_run_agents_alive 5"));
    assert!(body.ends_with("# EOF\n"));
}
