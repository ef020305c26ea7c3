//! The router without a server or a network: a hub fed messages by hand, a fake peer
//! that counts and holds its queries, requests sent with `tower::ServiceExt::oneshot`.
//! Every wait is under a timeout; nothing sleeps.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use dashboard::db::History;
use dashboard::edges::{LOSSY_RATIO, MIN_ROUNDS, WINDOW_POLLS};
use dashboard::peers::{Offline, PeerError, PeerFuture, Peers};
use dashboard::states::{MAX_INFLIGHT_QUERIES, MAX_STATE_AGE};
use dashboard::{AppState, Hub, Io, router};
use marl_core::RunConfig;
use protocol::{
    AgentView, Command, ControlReply, EdgeCounters, PROTOCOL_VERSION, PlantStatusMsg, RunSpec,
    TelemetryMsg, Timing,
};
use tokio::sync::Semaphore;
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
        period_ms: 0,
        tick_p50_ms: 0.0,
        tick_p99_ms: 0.0,
        edges_heard: 8,
        edges_intended: 10,
    }
}

fn fed_hub() -> Arc<Hub> {
    let hub = Hub::new(spec()).unwrap();
    for i in 0..N {
        hub.on_agent_alive(i, true);
        hub.on_telemetry(telemetry(i, 11));
    }
    hub.on_plant_status(status(11));
    hub
}

/// A fed hub with a token, no network, and `history`.
fn hub(history: Option<History>) -> AppState {
    let hub = fed_hub();
    let io = Io::new(N, Arc::new(Offline), history, Some(TOKEN.into()));
    AppState::new(hub, io)
}

async fn respond(st: &AppState, req: Request<Body>) -> (StatusCode, header::HeaderMap, String) {
    let resp = router(st.clone()).oneshot(req).await.unwrap();
    let (status, headers) = (resp.status(), resp.headers().clone());
    let body = axum::body::to_bytes(resp.into_body(), 1 << 24)
        .await
        .unwrap();
    (status, headers, String::from_utf8(body.to_vec()).unwrap())
}

async fn call(st: &AppState, req: Request<Body>) -> (StatusCode, String) {
    let (status, _, body) = respond(st, req).await;
    (status, body)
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
    let st = hub(None);
    let hub = &st.hub;
    let (s, body) = call(&st, get("/api/v1/run")).await;
    assert_eq!(s, StatusCode::OK);
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(run["round"], 11);
    assert_eq!(run["agents_alive"], N);
    assert_eq!(run["reward"]["window"], -0.75);
    assert_eq!(run["spec"]["agents"]["n"], N);

    let (_, body) = call(&st, get("/api/v1/agents")).await;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
    assert_eq!(rows.len(), N);
    assert_eq!(rows[3]["q_probe"], 4.0);
    assert_eq!(rows[3]["neighbours"], serde_json::json!([4]));

    // Agent i heard i+1 and missed i-1: on the ring every edge is heard one way only.
    let (_, body) = call(&st, get("/api/v1/topology")).await;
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
    let (_, body) = call(&st, get("/api/v1/topology")).await;
    let topo: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(topo["round"], 10, "agents 2..4 are still at round 11");
    for i in 2..N {
        hub.on_telemetry(telemetry(i, 12));
    }
    let (_, body) = call(&st, get("/api/v1/topology")).await;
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
    let st = hub(None);
    for path in ["/api/v1/agents/5", "/api/v1/agents/x", "/api/v1/agents/-1"] {
        let (s, body) = call(&st, get(path)).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{path}");
        let e: serde_json::Value = serde_json::from_str(&body).unwrap();
        assert!(e["error"].as_str().unwrap().contains("no agent"), "{body}");
    }
    let (s, _) = call(&st, get("/api/v1/agents/2")).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
}

#[tokio::test]
async fn mutations_need_the_token_and_bodies_are_capped() {
    let st = hub(None);
    let (s, _) = call(&st, post("/api/v1/run/pause", None, vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _) = call(&st, post("/api/v1/run/pause", Some("wrong"), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let almost = format!("{}x", &TOKEN[..TOKEN.len() - 1]);
    let (s, _) = call(&st, post("/api/v1/run/resume", Some(&almost), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _) = call(
        &st,
        post("/api/v1/run/pause", Some(TOKEN), vec![b'x'; 1 << 20]),
    )
    .await;
    assert_eq!(s, StatusCode::PAYLOAD_TOO_LARGE);
    // The right token gets through auth; with no zenoh session the plant is unreachable.
    let (s, _) = call(&st, post("/api/v1/run/pause", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
    // A dashboard without a token refuses every mutation.
    let open = AppState::new(fed_hub(), Io::new(N, Arc::new(Offline), None, None));
    let (s, body) = call(&open, post("/api/v1/run/pause", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    assert!(body.contains("no token configured"), "{body}");
}

#[tokio::test]
async fn every_route_is_in_the_openapi_document_and_answers() {
    let st = hub(None);
    let (s, body) = call(&st, get("/api/v1/openapi.json")).await;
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
            let (s, _) = call(&st, req).await;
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
        "/api/v1/edges",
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
    let (s, _) = call(&st, get("/api/v1/nope")).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn history_is_served_from_the_database_and_validated() {
    let dir = tempfile::tempdir().unwrap();
    let db = History::open(&dir.path().join("h.sqlite"), "t", 1000).unwrap();
    let st = hub(Some(db));
    let hub = &st.hub;
    for r in 12..40 {
        hub.on_plant_status(status(r));
        for i in 0..N {
            hub.on_telemetry(telemetry(i, r));
        }
        let samples = hub.take_samples();
        // Nothing new without progress.
        assert!(hub.take_samples().is_empty());
        st.io.history().unwrap().insert(&samples).unwrap();
    }
    let (s, body) = call(&st, get("/api/v1/history?series=reward_window,q&points=10")).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    let series = h["series"].as_array().unwrap();
    assert_eq!(series.len(), 1 + N);
    assert_eq!(series[0]["name"], "reward_window");
    assert_eq!(series[0]["stored"], 28);
    assert_eq!(series[0]["points"].as_array().unwrap().len(), 10);
    assert_eq!(series[1]["name"], "q/0");
    let (s, body) = call(&st, get("/api/v1/history?series=bogus")).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(body.contains("unknown series"), "{body}");
    let (s, _) = call(&st, get("/api/v1/history?from=30&to=20")).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (s, body) = call(&st, get("/api/v1/history?from=20&to=25")).await;
    assert_eq!(s, StatusCode::OK);
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    let pts = h["series"][0]["points"].as_array().unwrap();
    assert_eq!(pts.first().unwrap()[0], 20.0);
    assert_eq!(pts.last().unwrap()[0], 25.0);
}

#[tokio::test]
async fn metrics_carry_per_agent_series() {
    let st = hub(None);
    let (s, body) = call(&st, get("/metrics")).await;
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

/// A peer whose state queries wait at a gate the test opens, counting what it is asked.
struct Held {
    /// No permits until the test opens it.
    gate: Semaphore,
    /// Critic dimension of the run.
    k: usize,
    /// Answer every query with this failure instead of a state.
    fail: Option<PeerError>,
    asked: AtomicUsize,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
}

impl Held {
    fn new(k: usize, fail: Option<PeerError>) -> Arc<Self> {
        Arc::new(Self {
            gate: Semaphore::new(0),
            k,
            fail,
            asked: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
        })
    }
    fn open(&self) {
        self.gate.add_permits(1 << 20);
    }
    fn asked(&self) -> usize {
        self.asked.load(Ordering::SeqCst)
    }
}

/// Agent `i`'s state, numbered by the query that fetched it.
fn view(i: usize, k: usize, query: usize) -> AgentView {
    AgentView {
        id: i,
        run: "t".into(),
        round: 11,
        theta: vec![0.25; 5],
        w: vec![query as f64; k],
        ..AgentView::default()
    }
}

impl Peers for Held {
    fn state(&self, i: usize) -> PeerFuture<'_, AgentView> {
        Box::pin(async move {
            let query = self.asked.fetch_add(1, Ordering::SeqCst) + 1;
            let now = self.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
            self.max_in_flight.fetch_max(now, Ordering::SeqCst);
            self.gate.acquire().await.unwrap().forget();
            self.in_flight.fetch_sub(1, Ordering::SeqCst);
            match &self.fail {
                Some(e) => Err(e.clone()),
                None => Ok(view(i, self.k, query)),
            }
        })
    }
    fn control(&self, command: Command) -> PeerFuture<'_, ControlReply> {
        Box::pin(async move {
            match command {
                Command::Resume => Err(PeerError::Refused("the plant refused: no".into())),
                _ => Ok(ControlReply {
                    v: PROTOCOL_VERSION,
                    paused: command == Command::Pause,
                    round: 11,
                }),
            }
        })
    }
}

/// A fed hub served with `peers`, states up to `max_age` old.
fn served_by(peers: &Arc<Held>, max_age: Duration) -> AppState {
    let hub = fed_hub();
    let io = Io::new(N, peers.clone(), None, Some(TOKEN.into())).with_max_state_age(max_age);
    AppState::new(hub, io)
}

const HOUR: Duration = Duration::from_secs(3600);

/// Yields until `done()`, for at most ten seconds (tasks of this runtime progress meanwhile).
async fn until(what: &str, done: impl Fn() -> bool) {
    let wait = async {
        while !done() {
            tokio::task::yield_now().await;
        }
    };
    if tokio::time::timeout(Duration::from_secs(10), wait)
        .await
        .is_err()
    {
        panic!("timed out waiting for {what}");
    }
}

/// `count` concurrent `GET path`s, each with its status, headers and body.
fn spawn_gets(
    st: &AppState,
    paths: impl IntoIterator<Item = String>,
) -> tokio::task::JoinSet<(StatusCode, header::HeaderMap, String)> {
    let mut set = tokio::task::JoinSet::new();
    for path in paths {
        let st = st.clone();
        set.spawn(async move { respond(&st, get(&path)).await });
    }
    set
}

fn age_ms(headers: &header::HeaderMap) -> u64 {
    let ms: u64 = headers["x-netmarl-age-ms"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let s: u64 = headers[header::AGE].to_str().unwrap().parse().unwrap();
    assert_eq!(s, ms / 1000, "Age is the same age in whole seconds");
    ms
}

#[tokio::test]
async fn concurrent_requests_for_one_agent_share_one_query() {
    let held = Held::new(fed_hub().k(), None);
    let st = served_by(&held, HOUR);
    let mut set = spawn_gets(&st, (0..16).map(|_| "/api/v1/agents/2".to_owned()));
    until("one query and fifteen waiters", || {
        held.asked() == 1 && st.io.states().totals().joined == 15
    })
    .await;
    held.open();
    let mut bodies = Vec::new();
    while let Some(r) = set.join_next().await {
        let (s, headers, body) = r.unwrap();
        assert_eq!(s, StatusCode::OK, "{body}");
        assert!(age_ms(&headers) <= HOUR.as_millis() as u64);
        bodies.push(body);
    }
    assert_eq!(held.asked(), 1, "sixteen requests, one query");
    assert!(bodies.iter().all(|b| *b == bodies[0]));
    let v: AgentView = serde_json::from_str(&bodies[0]).unwrap();
    assert_eq!((v.id, v.w[0]), (2, 1.0), "the body is the agent's state");
    let (_, metrics) = call(&st, get("/metrics")).await;
    assert!(
        metrics.contains("netmarl_dashboard_state_queries_total 1\n"),
        "{metrics}"
    );
    assert!(metrics.contains("netmarl_dashboard_state_requests_joined_total 15\n"));
}

#[tokio::test]
async fn a_young_state_is_served_with_its_age_and_an_old_one_is_asked_again() {
    let held = Held::new(fed_hub().k(), None);
    held.open();
    let st = served_by(&held, HOUR);
    let (s, _, first) = respond(&st, get("/api/v1/agents/2")).await;
    assert_eq!((s, held.asked()), (StatusCode::OK, 1));
    // Within the bound: the same state, from the picture, with its age.
    let (s, headers, again) = respond(&st, get("/api/v1/agents/2")).await;
    assert_eq!((s, held.asked()), (StatusCode::OK, 1));
    assert_eq!(again, first);
    assert!(age_ms(&headers) <= HOUR.as_millis() as u64);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    // The poll's states count as young too.
    st.hub.on_poll(vec![view(3, st.hub.k(), 99)]);
    let (_, _, polled) = respond(&st, get("/api/v1/agents/3")).await;
    assert_eq!(held.asked(), 1);
    assert_eq!(
        serde_json::from_str::<AgentView>(&polled).unwrap().w[0],
        99.0
    );
    // With no age allowed, every request asks.
    let strict = served_by(&held, Duration::ZERO);
    for expected in [2, 3] {
        let (s, _, _) = respond(&strict, get("/api/v1/agents/2")).await;
        assert_eq!((s, held.asked()), (StatusCode::OK, expected));
    }
}

#[tokio::test]
async fn queries_in_flight_are_bounded() {
    const { assert!(N > MAX_INFLIGHT_QUERIES) };
    let held = Held::new(fed_hub().k(), None);
    let st = served_by(&held, HOUR);
    let mut set = spawn_gets(&st, (0..N).map(|i| format!("/api/v1/agents/{i}")));
    until("the bound of queries in flight", || {
        held.in_flight.load(Ordering::SeqCst) == MAX_INFLIGHT_QUERIES
    })
    .await;
    // The other request waits for a permit, however long the held ones take.
    for _ in 0..1000 {
        tokio::task::yield_now().await;
    }
    assert_eq!(held.asked(), MAX_INFLIGHT_QUERIES);
    held.open();
    while let Some(r) = set.join_next().await {
        assert_eq!(r.unwrap().0, StatusCode::OK);
    }
    assert_eq!(held.asked(), N);
    assert_eq!(
        held.max_in_flight.load(Ordering::SeqCst),
        MAX_INFLIGHT_QUERIES
    );
}

#[tokio::test]
async fn a_failed_query_is_shared_by_its_waiters_and_control_reaches_the_plant() {
    let why = PeerError::Unavailable("agent 1 did not answer within 1s".into());
    let held = Held::new(fed_hub().k(), Some(why));
    let st = served_by(&held, HOUR);
    let mut set = spawn_gets(&st, (0..8).map(|_| "/api/v1/agents/1".to_owned()));
    until("one query and seven waiters", || {
        held.asked() == 1 && st.io.states().totals().joined == 7
    })
    .await;
    held.open();
    while let Some(r) = set.join_next().await {
        let (s, _, body) = r.unwrap();
        assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
        assert!(body.contains("did not answer"), "{body}");
    }
    assert_eq!(held.asked(), 1, "the waiters share the failure");
    let (s, body) = call(&st, post("/api/v1/run/pause", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let reply: ControlReply = serde_json::from_str(&body).unwrap();
    assert!(reply.paused);
    let (s, body) = call(&st, post("/api/v1/run/resume", Some(TOKEN), vec![])).await;
    assert_eq!(s, StatusCode::BAD_GATEWAY);
    assert!(body.contains("the plant refused"), "{body}");
}

#[tokio::test]
async fn the_openapi_document_states_the_age_bound_and_headers() {
    let (_, body) = call(&hub(None), get("/api/v1/openapi.json")).await;
    let doc: serde_json::Value = serde_json::from_str(&body).unwrap();
    let op = &doc["paths"]["/api/v1/agents/{id}"]["get"];
    let text = op["description"].as_str().unwrap();
    assert!(
        text.contains(&format!("at most {} ms old", MAX_STATE_AGE.as_millis())),
        "{text}"
    );
    assert!(
        text.contains(&format!("at most {MAX_INFLIGHT_QUERIES} queries")),
        "{text}"
    );
    let headers = &op["responses"]["200"]["headers"];
    assert!(
        headers["Age"].is_object() && headers["x-netmarl-age-ms"].is_object(),
        "{op}"
    );
}

/// Agent `i`'s polled state after `polls` polls, receiving from each `(j, delivered,
/// late, missing)` that many per poll.
fn polled(i: usize, k: usize, polls: u64, per_poll: &[(usize, u64, u64, u64)]) -> AgentView {
    let mut v = view(i, k, 0);
    v.counters.rounds = 20 * polls;
    for &(j, delivered, late, missing) in per_poll {
        let e = EdgeCounters {
            delivered: delivered * polls,
            late: late * polls,
            missing: missing * polls,
            wait_ms: 12.5,
            delay_p90_ms: 3.25,
        };
        v.edges.insert(j, e);
    }
    v
}

fn edge(edges: &serde_json::Value, from: usize, to: usize) -> serde_json::Value {
    edges["edges"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["from"] == from && e["to"] == to)
        .unwrap_or_else(|| panic!("no edge {from} -> {to} in {edges}"))
        .clone()
}

#[tokio::test]
async fn a_chronically_lossy_edge_is_flagged_over_the_recent_polls_only() {
    let st = hub(None);
    let k = st.hub.k();
    // Agent 0 gets 20 of 20 rounds from agent 1, 14 of 20 from agent 2 (6 missing, 3 of
    // them late); agent 1 gets 99 of 100 from agent 0 (1 %: under the threshold).
    let lossy = [(1, 20, 0, 0), (2, 14, 3, 6)];
    let healthy = [(0, 99, 0, 1)];
    for p in 1..=6 {
        st.hub
            .on_poll(vec![polled(0, k, p, &lossy), polled(1, k, p, &healthy)]);
    }
    let (s, body) = call(&st, get("/api/v1/edges")).await;
    assert_eq!(s, StatusCode::OK, "{body}");
    let edges: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(edges["window_polls"], WINDOW_POLLS);
    assert_eq!(edges["polls"], 6);
    assert_eq!(edges["edges"].as_array().unwrap().len(), 3);
    // Five differences between six polls.
    let bad = edge(&edges, 2, 0);
    assert_eq!(
        bad["window"],
        serde_json::json!({"delivered": 70, "late": 15, "missing": 30})
    );
    assert_eq!(bad["missing_ratio"], 0.3);
    assert_eq!(bad["late_ratio"], 0.15);
    assert_eq!(bad["lossy"], true);
    assert_eq!(
        bad["total"],
        serde_json::json!({"delivered": 84, "late": 18, "missing": 36})
    );
    assert_eq!(
        (bad["wait_ms"].as_f64(), bad["delay_p90_ms"].as_f64()),
        (Some(12.5), Some(3.25))
    );
    let good = edge(&edges, 1, 0);
    assert_eq!(
        (good["missing_ratio"].as_f64(), good["lossy"].as_bool()),
        (Some(0.0), Some(false))
    );
    let almost = edge(&edges, 0, 1);
    assert_eq!(almost["missing_ratio"], 0.01);
    assert_eq!(almost["lossy"], false, "1 % is under {LOSSY_RATIO}");

    let (_, metrics) = call(&st, get("/metrics")).await;
    for line in [
        r#"netmarl_dashboard_edge_missing_ratio{from="2",to="0"} 0.3"#,
        r#"netmarl_dashboard_edge_late_ratio{from="2",to="0"} 0.15"#,
        r#"netmarl_dashboard_edge_missing_ratio{from="1",to="0"} 0.0"#,
        r#"netmarl_dashboard_edge_missing_ratio{from="0",to="1"} 0.01"#,
        r#"netmarl_dashboard_edge_window_rounds{from="2",to="0"} 100.0"#,
        r#"netmarl_agent_edge_gossip_total{agent="0",from="2",outcome="missing"} 36"#,
        r#"netmarl_agent_edge_gossip_total{agent="0",from="2",outcome="late"} 18"#,
        r#"netmarl_agent_edge_gossip_total{agent="1",from="0",outcome="delivered"} 594"#,
        "netmarl_dashboard_lossy_edges 1\n",
    ] {
        assert!(metrics.contains(line), "{line} missing from\n{metrics}");
    }

    // Agent 2's gossip now reaches agent 0 every round: once the lossy polls are older
    // than the window, the edge is healthy again, though its totals keep the losses.
    for p in 1..=WINDOW_POLLS {
        let mut now = polled(0, k, 6 + p, &[(1, 20, 0, 0), (2, 20, 0, 0)]);
        let e = now.edges.get_mut(&2).unwrap();
        (e.delivered, e.late, e.missing) = (84 + 20 * p, 18, 36);
        st.hub.on_poll(vec![now, polled(1, k, 6 + p, &healthy)]);
    }
    let (_, body) = call(&st, get("/api/v1/edges")).await;
    let edges: serde_json::Value = serde_json::from_str(&body).unwrap();
    let healed = edge(&edges, 2, 0);
    assert_eq!(healed["missing_ratio"], 0.0, "{healed}");
    assert_eq!(healed["lossy"], false);
    assert_eq!(healed["total"]["missing"], 36);
    let (_, metrics) = call(&st, get("/metrics")).await;
    assert!(
        metrics.contains("netmarl_dashboard_lossy_edges 0\n"),
        "{metrics}"
    );
    assert!(metrics.contains(r#"netmarl_dashboard_edge_missing_ratio{from="2",to="0"} 0.0"#));
}

#[tokio::test]
async fn an_edge_with_too_few_rounds_in_the_window_is_not_judged() {
    let st = hub(None);
    let k = st.hub.k();
    // Half of agent 3's rounds from agent 4 missing, but only MIN_ROUNDS - 2 rounds.
    let few = (MIN_ROUNDS - 2) / 2;
    for p in 1..=2 {
        st.hub.on_poll(vec![polled(3, k, p, &[(4, few, 0, few)])]);
    }
    let (_, body) = call(&st, get("/api/v1/edges")).await;
    let edges: serde_json::Value = serde_json::from_str(&body).unwrap();
    let e = edge(&edges, 4, 3);
    assert_eq!(
        (e["missing_ratio"].as_f64(), e["lossy"].as_bool()),
        (Some(0.5), Some(false))
    );
    // One poll only: the edge is known, with no round counted and no ratio.
    let st = hub(None);
    st.hub.on_poll(vec![polled(3, k, 1, &[(4, 5, 0, 5)])]);
    let (_, body) = call(&st, get("/api/v1/edges")).await;
    let edges: serde_json::Value = serde_json::from_str(&body).unwrap();
    let e = edge(&edges, 4, 3);
    assert!(e["missing_ratio"].is_null(), "{e}");
    let (_, metrics) = call(&st, get("/metrics")).await;
    assert!(
        !metrics.contains("netmarl_dashboard_edge_missing_ratio{"),
        "{metrics}"
    );
    assert!(metrics.contains(r#"netmarl_dashboard_edge_window_rounds{from="4",to="3"} 0.0"#));
}

#[tokio::test]
async fn the_plant_clock_is_shown_in_clock_mode_only() {
    let st = hub(None);
    let (_, body) = call(&st, get("/api/v1/run")).await;
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(
        run["clock"].is_null(),
        "barrier rounds have no clock: {run}"
    );
    let (_, metrics) = call(&st, get("/metrics")).await;
    assert!(
        metrics.contains("netmarl_run_period_seconds 0.0\n"),
        "{metrics}"
    );
    st.hub.on_plant_status(PlantStatusMsg {
        period_ms: 50,
        rounds_per_second: 19.75,
        tick_p50_ms: 50.5,
        tick_p99_ms: 62.0,
        ..status(12)
    });
    let (_, body) = call(&st, get("/api/v1/run")).await;
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(
        run["clock"],
        serde_json::json!({"period_ms": 50, "ticks_per_second": 19.75, "tick_p50_ms": 50.5, "tick_p99_ms": 62.0})
    );
    let (_, metrics) = call(&st, get("/metrics")).await;
    for line in [
        "netmarl_run_period_seconds 0.05\n",
        "netmarl_run_tick_interval_seconds{quantile=\"0.5\"} 0.0505\n",
        "netmarl_run_tick_interval_seconds{quantile=\"0.99\"} 0.062\n",
        "netmarl_run_rounds_per_second 19.75\n",
    ] {
        assert!(metrics.contains(line), "{line} missing from\n{metrics}");
    }
    // The page has the places the script fills.
    let (_, page) = call(&st, get("/")).await;
    for id in [
        "st-clock",
        "st-period",
        "st-tps",
        "st-p50",
        "st-p99",
        "edges",
        "graph",
    ] {
        assert!(page.contains(&format!("id=\"{id}\"")), "{id}");
    }
}

#[tokio::test]
async fn the_openapi_document_states_the_edge_window_and_threshold() {
    let (_, body) = call(&hub(None), get("/api/v1/openapi.json")).await;
    let doc: serde_json::Value = serde_json::from_str(&body).unwrap();
    let op = &doc["paths"]["/api/v1/edges"]["get"];
    let text = op["description"].as_str().unwrap();
    let percent = format!("{} %", LOSSY_RATIO * 100.0);
    for figure in [
        format!("last {WINDOW_POLLS} state polls"),
        format!("at least {MIN_ROUNDS} of its rounds"),
        format!("at least {percent}"),
    ] {
        assert!(text.contains(&figure), "{figure:?} not in {text}");
    }
    let schema = &doc["components"]["schemas"]["EdgeLoss"]["properties"];
    for field in [
        "from",
        "to",
        "window",
        "missing_ratio",
        "late_ratio",
        "lossy",
        "total",
    ] {
        assert!(schema[field].is_object(), "EdgeLoss.{field}: {schema}");
    }
    let run = &doc["components"]["schemas"]["RunStatus"]["properties"];
    assert!(run["clock"].is_object(), "{run}");
}

#[tokio::test]
async fn roles_the_plant_hears_but_the_dashboard_cannot_are_named() {
    // A dashboard that reaches the plant but only agents 0-2 (no session to 3 and 4):
    // the plant's status says all five act.
    let hub = Hub::new(spec()).unwrap();
    for i in 0..3 {
        hub.on_agent_alive(i, true);
        hub.on_telemetry(telemetry(i, 11));
    }
    hub.on_plant_alive(true);
    hub.on_plant_status(PlantStatusMsg {
        edges_heard: 0,
        edges_intended: 20,
        ..status(11)
    });
    hub.on_poll(vec![AgentView {
        unreachable: vec![3, 4],
        ..view(0, hub.k(), 1)
    }]);
    let st = AppState::new(hub, Io::new(N, Arc::new(Offline), None, Some(TOKEN.into())));
    let (_, body) = call(&st, get("/api/v1/run")).await;
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(
        run["unreachable"],
        serde_json::json!(["agent-3", "agent-4"]),
        "{run}"
    );
    assert_eq!(
        (run["edges_heard"].as_u64(), run["edges_intended"].as_u64()),
        (Some(0), Some(20))
    );
    let (_, body) = call(&st, get("/api/v1/agents")).await;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
    let flags: Vec<(bool, bool)> = rows
        .iter()
        .map(|r| {
            (
                r["alive"].as_bool().unwrap(),
                r["unreachable"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        flags,
        [
            (true, false),
            (true, false),
            (true, false),
            (false, true),
            (false, true)
        ]
    );
    assert_eq!(rows[0]["unreachable_neighbours"], serde_json::json!([3, 4]));
    assert_eq!(rows[1]["unreachable_neighbours"], serde_json::json!([]));
    // An agent the plant does not hear either is down, not unreachable; a plant neither
    // alive nor reporting is named.
    let hub = Hub::new(spec()).unwrap();
    let st = AppState::new(hub, Io::new(N, Arc::new(Offline), None, Some(TOKEN.into())));
    let (_, body) = call(&st, get("/api/v1/run")).await;
    let run: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(run["unreachable"], serde_json::json!(["plant"]), "{run}");
    let (_, body) = call(&st, get("/api/v1/agents")).await;
    assert!(!body.contains("\"unreachable\":true"), "{body}");
    let (_, page) = call(&st, get("/")).await;
    for id in [
        "st-unreachable",
        "st-unreachable-list",
        "st-silent",
        "st-edges",
    ] {
        assert!(page.contains(&format!("id=\"{id}\"")), "{id}");
    }
}
