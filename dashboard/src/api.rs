//! The HTTP surface: REST JSON under `/api/v1`, `/metrics`, the page at `/`. Every route
//! is registered through `utoipa_axum::routes!`, so the OpenAPI document at
//! `/api/v1/openapi.json` lists exactly the routes the router serves.

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use protocol::{AgentView, Command, ControlReply, ControlRequest, PROTOCOL_VERSION};
use serde::{Deserialize, Serialize};
use subtle::ConstantTimeEq;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{IntoParams, Modify, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::hub::{AgentRow, Hub, RunStatus, TopologyView, series_catalogue};

/// Largest request body accepted, bytes (larger: 413).
pub const BODY_LIMIT: usize = 16 * 1024;
/// Longest a request may take (longer: 408).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
/// Most points one history series returns.
pub const MAX_POINTS: u64 = 2000;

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

type Hs = State<Arc<Hub>>;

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
pub fn router(hub: Arc<Hub>) -> axum::Router {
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
        .routes(routes!(get_history))
        .routes(routes!(pause))
        .routes(routes!(resume))
        .routes(routes!(openapi_json))
        .with_state(hub)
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

/// Prometheus metrics (OpenMetrics text): run gauges and per-agent series labelled by `agent`.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "OpenMetrics 1.0 text exposition", content_type = "application/openmetrics-text")))]
async fn metrics(State(hub): Hs) -> Result<Response, ApiError> {
    let text = crate::metrics::render(&hub)
        .map_err(|_| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "metrics encoding failed"))?;
    Ok((
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

/// Run status: spec, round, rounds/s, state, averaged reward, agents alive.
#[utoipa::path(get, path = "/api/v1/run", responses((status = 200, body = RunStatus)))]
async fn get_run(State(hub): Hs) -> Json<RunStatus> {
    Json(hub.run_status())
}

/// One row per agent, from its telemetry and the last state poll.
#[utoipa::path(get, path = "/api/v1/agents", responses((status = 200, body = Vec<AgentRow>)))]
async fn get_agents(State(hub): Hs) -> Json<Vec<AgentRow>> {
    Json(hub.agents())
}

/// The full state of one agent, fetched live from its `state/<id>` queryable.
#[utoipa::path(
    get,
    path = "/api/v1/agents/{id}",
    params(("id" = String, Path, description = "Agent id, 0..N-1")),
    responses(
        (status = 200, body = AgentView),
        (status = 404, body = ErrorBody, description = "No such agent in this run"),
        (status = 503, body = ErrorBody, description = "The agent did not answer in time")
    )
)]
async fn get_agent(State(hub): Hs, Path(id): Path<String>) -> Result<Json<AgentView>, ApiError> {
    let n = hub.n();
    let i = id.parse::<usize>().ok().filter(|i| *i < n).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no agent {id:?} in this run (ids 0..{})", n - 1),
        )
    })?;
    let Some(session) = &hub.session else {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "this dashboard has no zenoh session",
        ));
    };
    let unavailable = |why: String| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, why);
    let replies = session
        .get(hub.keys.state(i))
        .timeout(hub.state_timeout)
        .await
        .map_err(|e| unavailable(format!("query failed: {e}")))?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result()
            && let Ok(view) = serde_json::from_slice::<AgentView>(&sample.payload().to_bytes())
            && view.id == i
        {
            hub.on_poll(vec![view.clone()]);
            return Ok(Json(view));
        }
    }
    Err(unavailable(format!(
        "agent {i} did not answer within {:?}",
        hub.state_timeout
    )))
}

/// The communication graph: edges as used last round and the intended graph.
#[utoipa::path(get, path = "/api/v1/topology", responses((status = 200, body = TopologyView)))]
async fn get_topology(State(hub): Hs) -> Json<TopologyView> {
    Json(hub.topology())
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
    State(hub): Hs,
    Query(q): Query<HistoryQuery>,
) -> Result<Json<HistoryResponse>, ApiError> {
    let catalogue = series_catalogue(&hub.tracked());
    let wanted: Vec<(String, &'static str)> = match &q.series {
        None => catalogue.clone(),
        Some(list) => {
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
            out
        }
    };
    if let (Some(a), Some(b)) = (q.from, q.to)
        && a > b
    {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("from ({a}) is after to ({b})"),
        ));
    }
    let points = q.points.unwrap_or(400).clamp(1, MAX_POINTS);
    let hub2 = hub.clone();
    let series = tokio::task::spawn_blocking(move || {
        let Some(db) = &hub2.history else {
            return Err(ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "this dashboard keeps no history (started without a database)",
            ));
        };
        let db_err =
            |e: crate::db::DbError| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string());
        let mut out = Vec::new();
        for (name, unit) in wanted {
            let span = db.span(&name).map_err(db_err)?;
            let rows = match span {
                Some((lo, hi)) => db
                    .query(&name, q.from.unwrap_or(lo), q.to.unwrap_or(hi), points)
                    .map_err(db_err)?,
                None => Vec::new(),
            };
            out.push(SeriesData {
                stored: db.count(&name).map_err(db_err)?,
                name,
                unit: unit.to_owned(),
                points: rows.into_iter().map(|(r, v)| [r as f64, v]).collect(),
            });
        }
        Ok(out)
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    Ok(Json(HistoryResponse {
        run: hub.spec.run.clone(),
        points,
        series,
    }))
}

fn authorize(hub: &Hub, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &hub.token else {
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

async fn control(hub: &Hub, command: Command) -> Result<Json<ControlReply>, ApiError> {
    let Some(session) = &hub.session else {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "this dashboard has no zenoh session",
        ));
    };
    let unavailable = |why: String| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, why);
    let replies = session
        .get(hub.keys.control())
        .payload(protocol::encode(&ControlRequest {
            v: PROTOCOL_VERSION,
            command,
        }))
        .timeout(hub.state_timeout)
        .await
        .map_err(|e| unavailable(format!("query failed: {e}")))?;
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => {
                if let Ok(r) = serde_json::from_slice::<ControlReply>(&sample.payload().to_bytes())
                {
                    tracing::info!(?command, paused = r.paused, round = r.round, "control");
                    return Ok(Json(r));
                }
            }
            Err(e) => {
                return Err(ApiError::new(
                    StatusCode::BAD_GATEWAY,
                    format!(
                        "the plant refused: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    ),
                ));
            }
        }
    }
    Err(unavailable(format!(
        "the plant did not answer within {:?}",
        hub.state_timeout
    )))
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
        (status = 503, body = ErrorBody, description = "The plant did not answer")
    )
)]
async fn pause(State(hub): Hs, headers: HeaderMap) -> Result<Json<ControlReply>, ApiError> {
    authorize(&hub, &headers)?;
    control(&hub, Command::Pause).await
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
        (status = 503, body = ErrorBody, description = "The plant did not answer")
    )
)]
async fn resume(State(hub): Hs, headers: HeaderMap) -> Result<Json<ControlReply>, ApiError> {
    authorize(&hub, &headers)?;
    control(&hub, Command::Resume).await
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
