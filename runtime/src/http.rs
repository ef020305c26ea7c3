//! The status server of a daemon (`/healthz`, `/state`, `/metrics`), with graceful
//! shutdown: stopping it lets requests in flight finish, for a bounded time.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use prometheus_client::registry::Registry;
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

/// `/healthz`, `/state` and `/metrics` over `status`.
pub fn status_router(status: Arc<dyn Status>) -> Router {
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/state", get(state))
        .route("/metrics", get(metrics))
        .with_state(status)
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

/// Starts the status server of `status` on `addr`, if an address is configured.
pub async fn serve_status(
    addr: Option<SocketAddr>,
    status: Arc<dyn Status>,
) -> Result<Option<Server>, RuntimeError> {
    match addr {
        Some(addr) => Ok(Some(Server::bind(addr, status_router(status)).await?)),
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
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        s.write_all(req.as_bytes()).await.unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).await.unwrap();
        out
    }

    #[tokio::test]
    async fn serves_the_three_routes_and_stops_gracefully() {
        let server = Server::bind(
            "127.0.0.1:0".parse().unwrap(),
            status_router(Arc::new(Fixed)),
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
}
