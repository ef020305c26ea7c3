//! The HTTP surface: REST JSON under `/api/v1`, `/metrics`, the page at `/`. Every route
//! is registered through `utoipa_axum::routes!`, so the OpenAPI document at
//! `/api/v1/openapi.json` lists exactly the routes the router serves.
//!
//! The axum state is [`AppState`] (`app.rs`): the picture and the I/O handles, so the
//! router runs in tests on a hand-fed hub and a fake [`Peers`](crate::peers::Peers).

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use protocol::{AgentView, Command, ControlReply};
use serde::{Deserialize, Serialize};
use subtle::ConstantTimeEq;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{IntoParams, Modify, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub use crate::app::{AppState, Io};
use crate::db::History;
use crate::edges::EdgesView;
use crate::hub::{AgentRow, RunStatus, TopologyView, series_catalogue};
use crate::peers::PeerError;

/// Largest request body accepted, bytes (larger: 413).
pub const BODY_LIMIT: usize = 16 * 1024;
/// Longest a request may take (longer: 408).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
/// Most points one history series returns.
pub const MAX_POINTS: u64 = 2000;
/// The header with the age of a served agent state in milliseconds (`Age` has seconds).
pub const AGE_MS: &str = "x-netmarl-age-ms";

/// A JSON error body: `{"error": "..."}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    /// What went wrong.
    pub error: String,
}

/// An error with its HTTP status.
#[derive(Debug)]
pub struct ApiError(StatusCode, String);

impl ApiError {
    fn new(status: StatusCode, msg: impl Into<String>) -> Self {
        Self(status, msg.into())
    }
}

impl From<PeerError> for ApiError {
    fn from(e: PeerError) -> Self {
        match e {
            PeerError::Unavailable(why) => Self::new(StatusCode::SERVICE_UNAVAILABLE, why),
            PeerError::Refused(why) => Self::new(StatusCode::BAD_GATEWAY, why),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (self.0, Json(ErrorBody { error: self.1 })).into_response();
        if self.0 == StatusCode::UNAUTHORIZED {
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
        }
        r
    }
}

type Hs = State<AppState>;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "netmarl dashboard",
        description = "Live status, agent state, topology, history and control of one netmarl run."
    ),
    modifiers(&BearerAuth)
)]
struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The dashboard's router: every route, the OpenAPI document, body limit and timeout.
pub fn router(state: AppState) -> axum::Router {
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(page))
        .routes(routes!(app_js))
        .routes(routes!(style_css))
        .routes(routes!(healthz))
        .routes(routes!(metrics))
        .routes(routes!(get_run))
        .routes(routes!(get_agents))
        .routes(routes!(get_agent))
        .routes(routes!(get_topology))
        .routes(routes!(get_edges))
        .routes(routes!(get_history))
        .routes(routes!(pause))
        .routes(routes!(resume))
        .routes(routes!(openapi_json))
        .with_state(state)
        .split_for_parts();
    let doc = Arc::new(
        api.to_pretty_json()
            .expect("the OpenAPI document serialises"),
    );
    router
        .layer(axum::Extension(doc))
        .layer(RequestBodyLimitLayer::new(BODY_LIMIT))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            REQUEST_TIMEOUT,
        ))
}

/// The live page.
#[utoipa::path(get, path = "/", responses((status = 200, description = "The live page", content_type = "text/html")))]
async fn page() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        include_str!("../assets/index.html"),
    )
}

/// The page's script.
#[utoipa::path(get, path = "/assets/app.js", responses((status = 200, description = "The page's script", content_type = "text/javascript")))]
async fn app_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        include_str!("../assets/app.js"),
    )
}

/// The page's style sheet.
#[utoipa::path(get, path = "/assets/style.css", responses((status = 200, description = "The page's style sheet", content_type = "text/css")))]
async fn style_css() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        include_str!("../assets/style.css"),
    )
}

/// Liveness of the dashboard itself.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "ok", content_type = "text/plain")))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Prometheus metrics (OpenMetrics text): run gauges, per-agent series labelled by `agent`, per-edge series labelled by `from` and `to`.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "OpenMetrics 1.0 text exposition", content_type = "application/openmetrics-text")))]
async fn metrics(State(st): Hs) -> Response {
    runtime::metrics::response(&crate::metrics::registry(&st.hub, &st.io))
}

/// Run status: spec, round, rounds/s, state, averaged reward, agents alive.
#[utoipa::path(get, path = "/api/v1/run", responses((status = 200, body = RunStatus)))]
async fn get_run(State(st): Hs) -> Json<RunStatus> {
    Json(st.hub.run_status())
}

/// One row per agent, from its telemetry and the last state poll.
#[utoipa::path(get, path = "/api/v1/agents", responses((status = 200, body = Vec<AgentRow>)))]
async fn get_agents(State(st): Hs) -> Json<Vec<AgentRow>> {
    Json(st.hub.agents())
}

/// The full state of one agent, from its `state/<id>` queryable.
///
/// REST load does not reach the agents: a state at most 250 ms old (the poll's, or an
/// earlier request's) is served without asking the agent again, concurrent requests for
/// one agent share one query, and at most 4 queries are in flight at once. `Age`
/// (seconds) and `x-netmarl-age-ms` say how long ago the agent answered.
#[utoipa::path(
    get,
    path = "/api/v1/agents/{id}",
    params(("id" = String, Path, description = "Agent id, 0..N-1")),
    responses(
        (status = 200, body = AgentView, headers(
            ("Age" = u64, description = "Whole seconds since the agent answered"),
            ("x-netmarl-age-ms" = u64, description = "Milliseconds since the agent answered (at most 250)")
        )),
        (status = 404, body = ErrorBody, description = "No such agent in this run"),
        (status = 503, body = ErrorBody, description = "The agent did not answer in time")
    )
)]
async fn get_agent(State(st): Hs, Path(id): Path<String>) -> Result<Response, ApiError> {
    let n = st.hub.n();
    let i = id.parse::<usize>().ok().filter(|i| *i < n).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no agent {id:?} in this run (ids 0..{})", n - 1),
        )
    })?;
    let served = st.io.states.get(&st.hub, i).await?;
    let mut r = (
        [(header::CONTENT_TYPE, "application/json")],
        served.state.json.clone(),
    )
        .into_response();
    let h = r.headers_mut();
    h.insert(header::AGE, HeaderValue::from(served.age.as_secs()));
    let ms = u64::try_from(served.age.as_millis()).unwrap_or(u64::MAX);
    h.insert(AGE_MS, HeaderValue::from(ms));
    Ok(r)
}

/// The communication graph: edges as used last round and the intended graph.
#[utoipa::path(get, path = "/api/v1/topology", responses((status = 200, body = TopologyView)))]
async fn get_topology(State(st): Hs) -> Json<TopologyView> {
    Json(st.hub.topology())
}

/// Gossip loss per directed edge `from -> to`, as the receiving agent `to` counted it:
/// over the recent state polls (`window`, `missing_ratio`, `late_ratio`, `lossy`) and
/// since the receiver's process started (`total`).
///
/// The window is the last 30 state polls (one a second): an edge is chronically lossy
/// when at least 10 of its rounds fall in the window and at least 5 % of them closed
/// without the sender's gossip. A late message was counted missing when its round closed,
/// so `missing` includes the late ones (a message for a round the receiver skipped is late
/// with no round closed, so `late` may exceed `missing`).
#[utoipa::path(get, path = "/api/v1/edges", responses((status = 200, body = EdgesView)))]
async fn get_edges(State(st): Hs) -> Json<EdgesView> {
    Json(st.hub.edges())
}

/// Query of `GET /api/v1/history`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct HistoryQuery {
    /// Comma-separated series (default: all); `q` means every `q/<i>`.
    pub series: Option<String>,
    /// First round (default: the first stored).
    pub from: Option<u64>,
    /// Last round (default: the last stored).
    pub to: Option<u64>,
    /// Most points per series (default 400, at most 2000).
    pub points: Option<u64>,
}

/// One series of `GET /api/v1/history`.
#[derive(Debug, Serialize, ToSchema)]
pub struct SeriesData {
    /// Series name.
    pub name: String,
    /// What the values are.
    pub unit: String,
    /// `[round, value]` pairs, ascending rounds (bucket means when downsampled).
    pub points: Vec<[f64; 2]>,
    /// Rows stored for this series.
    pub stored: u64,
}

/// `GET /api/v1/history`.
#[derive(Debug, Serialize, ToSchema)]
pub struct HistoryResponse {
    /// Run id.
    pub run: String,
    /// Most points per series.
    pub points: u64,
    /// The series asked for.
    pub series: Vec<SeriesData>,
}

/// Learning curves from the history database, downsampled to a bounded number of points.
#[utoipa::path(
    get,
    path = "/api/v1/history",
    params(HistoryQuery),
    responses(
        (status = 200, body = HistoryResponse),
        (status = 400, body = ErrorBody, description = "Unknown series or bad range"),
        (status = 503, body = ErrorBody, description = "History is disabled")
    )
)]
async fn get_history(
    State(st): Hs,
    Query(q): Query<HistoryQuery>,
) -> Result<Json<HistoryResponse>, ApiError> {
    let wanted = wanted_series(&series_catalogue(&st.hub.tracked()), q.series.as_deref())?;
    if let (Some(a), Some(b)) = (q.from, q.to)
        && a > b
    {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("from ({a}) is after to ({b})"),
        ));
    }
    let points = q.points.unwrap_or(400).clamp(1, MAX_POINTS);
    let io = st.io.clone();
    let series = tokio::task::spawn_blocking(move || {
        let Some(db) = &io.history else {
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "this dashboard keeps no history (started without a database)",
            ));
        };
        wanted
            .into_iter()
            .map(|(name, unit)| read_series(db, name, unit, q.from, q.to, points))
            .collect::<Result<Vec<_>, _>>()
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    Ok(Json(HistoryResponse {
        run: st.hub.spec.run.clone(),
        points,
        series,
    }))
}

/// The series of `catalogue` a comma-separated `list` names (none: all; `q`: every `q/<i>`).
fn wanted_series(
    catalogue: &[(String, &'static str)],
    list: Option<&str>,
) -> Result<Vec<(String, &'static str)>, ApiError> {
    let Some(list) = list else {
        return Ok(catalogue.to_vec());
    };
    let mut out = Vec::new();
    for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let matched: Vec<_> = catalogue
            .iter()
            .filter(|(c, _)| c == name || (name == "q" && c.starts_with("q/")))
            .cloned()
            .collect();
        if matched.is_empty() {
            let names: Vec<&str> = catalogue.iter().map(|(c, _)| c.as_str()).collect();
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                format!("unknown series {name:?}; known: q, {}", names.join(", ")),
            ));
        }
        out.extend(matched);
    }
    Ok(out)
}

/// One series between `from` and `to` (default: what is stored), at most `points` points.
fn read_series(
    db: &History,
    name: String,
    unit: &str,
    from: Option<u64>,
    to: Option<u64>,
    points: u64,
) -> Result<SeriesData, ApiError> {
    let db_err =
        |e: crate::db::DbError| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string());
    let rows = match db.span(&name).map_err(db_err)? {
        Some((lo, hi)) => db
            .query(&name, from.unwrap_or(lo), to.unwrap_or(hi), points)
            .map_err(db_err)?,
        None => Vec::new(),
    };
    Ok(SeriesData {
        stored: db.count(&name).map_err(db_err)?,
        name,
        unit: unit.to_owned(),
        points: rows.into_iter().map(|(r, v)| [r as f64, v]).collect(),
    })
}

fn authorize(io: &Io, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &io.token else {
        return Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "this dashboard has no token configured (NETMARL_DASHBOARD_TOKEN or --token-file): mutations are disabled",
        ));
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::UNAUTHORIZED,
                "missing `Authorization: Bearer <token>`",
            )
        })?;
    // Constant time in the token's content (a length mismatch returns at once).
    if bool::from(given.as_bytes().ct_eq(token.as_bytes())) {
        Ok(())
    } else {
        Err(ApiError::new(StatusCode::UNAUTHORIZED, "wrong token"))
    }
}

async fn control(
    st: &AppState,
    headers: &HeaderMap,
    command: Command,
) -> Result<Json<ControlReply>, ApiError> {
    authorize(&st.io, headers)?;
    let r = st.io.peers.control(command).await?;
    tracing::info!(?command, paused = r.paused, round = r.round, "control");
    Ok(Json(r))
}

/// Pause the run before its next round (agents wait; nothing is lost).
#[utoipa::path(
    post,
    path = "/api/v1/run/pause",
    security(("bearer" = [])),
    responses(
        (status = 200, body = ControlReplyDoc),
        (status = 401, body = ErrorBody, description = "Missing or wrong bearer token"),
        (status = 413, description = "Request body over the limit"),
        (status = 502, body = ErrorBody, description = "The plant refused"),
        (status = 503, body = ErrorBody, description = "The plant did not answer")
    )
)]
async fn pause(State(st): Hs, headers: HeaderMap) -> Result<Json<ControlReply>, ApiError> {
    control(&st, &headers, Command::Pause).await
}

/// Resume a paused run.
#[utoipa::path(
    post,
    path = "/api/v1/run/resume",
    security(("bearer" = [])),
    responses(
        (status = 200, body = ControlReplyDoc),
        (status = 401, body = ErrorBody, description = "Missing or wrong bearer token"),
        (status = 413, description = "Request body over the limit"),
        (status = 502, body = ErrorBody, description = "The plant refused"),
        (status = 503, body = ErrorBody, description = "The plant did not answer")
    )
)]
async fn resume(State(st): Hs, headers: HeaderMap) -> Result<Json<ControlReply>, ApiError> {
    control(&st, &headers, Command::Resume).await
}

/// The plant's answer to a control request (documentation of [`ControlReply`]).
#[derive(Debug, Serialize, ToSchema)]
pub struct ControlReplyDoc {
    /// Protocol version.
    pub v: u32,
    /// Whether the run is paused now.
    pub paused: bool,
    /// The next round to be collected.
    pub round: u64,
}

/// This document.
#[utoipa::path(get, path = "/api/v1/openapi.json", responses((status = 200, description = "The OpenAPI 3.1 document", content_type = "application/json")))]
async fn openapi_json(axum::Extension(doc): axum::Extension<Arc<String>>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        doc.as_str().to_owned(),
    )
}
