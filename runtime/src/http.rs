//! The status server of a daemon (`/healthz`, `/state`, `/metrics`), with graceful
//! shutdown: stopping it lets requests in flight finish, for a bounded time; and the
//! reader guard ([`ReaderAuth`], [`guard_reads`]) of a secure run's HTTP: every read but
//! `/healthz` needs the run's reader token.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use base64::Engine;
use prometheus_client::registry::Registry;
use subtle::ConstantTimeEq;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::error::RuntimeError;

/// How long a stopping server waits for requests in flight before it is cut.
pub const DRAIN: Duration = Duration::from_secs(2);

/// What a daemon shows on its status endpoints.
pub trait Status: Send + Sync + 'static {
    /// `/state`: the daemon's view as JSON.
    fn state_json(&self) -> String;
    /// `/metrics`: registers the daemon's metrics (rendered as OpenMetrics).
    fn metrics(&self, registry: &mut Registry);
}

/// `/healthz`, `/state` and `/metrics` over `status`; with `auth`, `/state` and
/// `/metrics` need the reader token ([`guard_reads`]).
pub fn status_router(status: Arc<dyn Status>, auth: Option<ReaderAuth>) -> Router {
    let app = Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/state", get(state))
        .route("/metrics", get(metrics))
        .with_state(status);
    guard_reads(app, auth)
}

/// Who may read a secure run's HTTP: the holders of its reader token, checked against
/// the token's SHA-256 (the only form a role holds, `protocol::secure::HTTP_DIGEST_FILE`).
#[derive(Clone)]
pub struct ReaderAuth {
    digest: [u8; 32],
}

impl std::fmt::Debug for ReaderAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ReaderAuth(..)")
    }
}

impl ReaderAuth {
    /// Readers presenting the token whose SHA-256 is `digest`.
    pub fn new(digest: [u8; 32]) -> Self {
        Self { digest }
    }

    /// Whether `headers` carry the token: `Authorization: Bearer <token>` (Prometheus,
    /// scripts) or `Basic` with the token as the password and any user name (a browser's
    /// own prompt). The presented token's digest is compared in constant time.
    pub fn allows(&self, headers: &HeaderMap) -> bool {
        let Some(value) = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
        else {
            return false;
        };
        let token = match value.split_once(' ') {
            Some((scheme, rest)) if scheme.eq_ignore_ascii_case("bearer") => {
                Some(rest.trim().to_string())
            }
            Some((scheme, rest)) if scheme.eq_ignore_ascii_case("basic") => {
                base64::engine::general_purpose::STANDARD
                    .decode(rest.trim())
                    .ok()
                    .and_then(|b| String::from_utf8(b).ok())
                    .and_then(|up| up.split_once(':').map(|(_, p)| p.to_string()))
            }
            _ => None,
        };
        match token {
            Some(t) if !t.is_empty() => {
                bool::from(protocol::secure::token_digest(&t).ct_eq(&self.digest))
            }
            _ => false,
        }
    }
}

/// `app` with every `GET` and `HEAD` but `/healthz` behind `auth` (none: unchanged).
/// Other methods pass: the dashboard's mutations have their own token. A refused read
/// gets 401 with a `Basic` challenge, so a browser asks for the token itself.
pub fn guard_reads(app: Router, auth: Option<ReaderAuth>) -> Router {
    match auth {
        None => app,
        Some(auth) => app.layer(axum::middleware::from_fn(
            move |req: Request, next: Next| {
                let auth = auth.clone();
                async move {
                    let read = req.method() == Method::GET || req.method() == Method::HEAD;
                    if !read || req.uri().path() == "/healthz" || auth.allows(req.headers()) {
                        next.run(req).await
                    } else {
                        unauthorized()
                    }
                }
            },
        )),
    }
}

fn unauthorized() -> Response {
    (
        StatusCode::UNAUTHORIZED,
        [
            (
                header::WWW_AUTHENTICATE,
                "Basic realm=\"netmarl\", charset=\"UTF-8\"",
            ),
            (header::CONTENT_TYPE, "text/plain; charset=utf-8"),
        ],
        "401: this run is secure; reading its HTTP needs the run's reader token \
         (`Authorization: Bearer <token>`, or any user name with the token as password), \
         the file http.token that `netmarl keys` wrote\n",
    )
        .into_response()
}

async fn state(State(st): State<Arc<dyn Status>>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        st.state_json(),
    )
}

async fn metrics(State(st): State<Arc<dyn Status>>) -> Response {
    let mut registry = Registry::default();
    st.metrics(&mut registry);
    crate::metrics::response(&registry)
}

/// A running HTTP server.
#[derive(Debug)]
pub struct Server {
    addr: SocketAddr,
    stop: oneshot::Sender<()>,
    task: JoinHandle<()>,
}

impl Server {
    /// Binds `addr` and serves `app` until [`Server::shutdown`].
    pub async fn bind(addr: SocketAddr, app: Router) -> Result<Self, RuntimeError> {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| RuntimeError::Http { addr, source })?;
        Self::serve(listener, app)
    }

    /// Serves `app` on a listener bound earlier (a daemon that binds first, so a port in
    /// use is reported before anything else happens, and builds its app later).
    pub fn serve(listener: tokio::net::TcpListener, app: Router) -> Result<Self, RuntimeError> {
        let addr = listener.local_addr().map_err(|source| RuntimeError::Http {
            addr: SocketAddr::from(([0, 0, 0, 0], 0)),
            source,
        })?;
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            let serve = axum::serve(listener, app).with_graceful_shutdown(async {
                let _ = stopped.await;
            });
            if let Err(e) = serve.await {
                tracing::warn!("http server on {addr} stopped: {e}");
            }
        });
        Ok(Self { addr, stop, task })
    }

    /// The bound address (port 0 resolved).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting, lets requests in flight finish (at most [`DRAIN`]), then returns.
    pub async fn shutdown(self) {
        let _ = self.stop.send(());
        let mut task = self.task;
        if tokio::time::timeout(DRAIN, &mut task).await.is_err() {
            task.abort();
        }
    }
}

/// Starts the status server of `status` on `addr`, if an address is configured, with
/// its reads behind `auth` when given.
pub async fn serve_status(
    addr: Option<SocketAddr>,
    status: Arc<dyn Status>,
    auth: Option<ReaderAuth>,
) -> Result<Option<Server>, RuntimeError> {
    match addr {
        Some(addr) => Ok(Some(Server::bind(addr, status_router(status, auth)).await?)),
        None => Ok(None),
    }
}

/// Stops an optional server.
pub async fn stop(server: Option<Server>) {
    if let Some(s) = server {
        s.shutdown().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    struct Fixed;
    impl Status for Fixed {
        fn state_json(&self) -> String {
            r#"{"ok":true}"#.into()
        }
        fn metrics(&self, registry: &mut Registry) {
            crate::metrics::counter(registry, "netmarl_test_things", "Things", 7);
        }
    }

    async fn get(addr: SocketAddr, path: &str) -> String {
        get_with(addr, path, "").await
    }

    async fn get_with(addr: SocketAddr, path: &str, extra: &str) -> String {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\n{extra}Connection: close\r\n\r\n");
        s.write_all(req.as_bytes()).await.unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).await.unwrap();
        out
    }

    #[tokio::test]
    async fn serves_the_three_routes_and_stops_gracefully() {
        let server = Server::bind(
            "127.0.0.1:0".parse().unwrap(),
            status_router(Arc::new(Fixed), None),
        )
        .await
        .unwrap();
        let addr = server.local_addr();
        assert!(get(addr, "/healthz").await.ends_with("ok\n"));
        assert!(get(addr, "/state").await.ends_with(r#"{"ok":true}"#));
        let m = get(addr, "/metrics").await;
        assert!(m.contains("netmarl_test_things_total 7"), "{m}");
        assert!(m.contains("application/openmetrics-text"), "{m}");
        tokio::time::timeout(Duration::from_secs(5), server.shutdown())
            .await
            .unwrap();
        assert!(tokio::net::TcpStream::connect(addr).await.is_err());
    }

    #[tokio::test]
    async fn a_guarded_server_reads_only_with_the_token_and_healthz_stays_open() {
        let token = "s3cret-token";
        let auth = ReaderAuth::new(protocol::secure::token_digest(token));
        let server = Server::bind(
            "127.0.0.1:0".parse().unwrap(),
            status_router(Arc::new(Fixed), Some(auth)),
        )
        .await
        .unwrap();
        let addr = server.local_addr();
        let status = |r: &str| r.split_whitespace().nth(1).unwrap_or("").to_string();
        assert_eq!(status(&get(addr, "/healthz").await), "200");
        let basic = |up: &str| {
            format!(
                "Authorization: Basic {}\r\n",
                base64::engine::general_purpose::STANDARD.encode(up)
            )
        };
        for path in ["/state", "/metrics"] {
            let refused = [
                String::new(),
                "Authorization: Bearer s3cret-tokeN\r\n".into(),
                "Authorization: Bearer \r\n".into(),
                "Authorization: Token s3cret-token\r\n".into(),
                basic("prometheus:wrong"),
                basic("s3cret-token"),
            ];
            for h in &refused {
                let r = get_with(addr, path, h).await;
                assert_eq!(status(&r), "401", "{path} with {h:?}: {r}");
                assert!(r.contains("Basic realm"), "{r}");
                assert!(
                    !r.contains("netmarl_test_things") && !r.contains("\"ok\""),
                    "{r}"
                );
            }
            for h in [
                "Authorization: Bearer s3cret-token\r\n".to_string(),
                "authorization: bearer s3cret-token\r\n".to_string(),
                basic("anyone:s3cret-token"),
            ] {
                let r = get_with(addr, path, &h).await;
                assert_eq!(status(&r), "200", "{path} with {h:?}: {r}");
            }
        }
        server.shutdown().await;
    }
}
