//! `netmarl router`: a zenoh router in the netmarl binary (the zenoh crate opened in
//! router mode: no separate program to install), for agents at more than one site: each
//! site's roles dial their site's router, and the routers dial each other. Peers never
//! relay in zenoh 1.10; a router forwards between the peers of its site and the other
//! routers, so gossip reaches a neighbour at the other site through both routers, and what
//! arrives is counted as heard, relayed or not. It does not forward between two peers of
//! its own site: a site's roles still need direct sessions, which they make with
//! `--discovery gossip` and the router as the rendezvous (ARCHITECTURE.md, "Routers and
//! sites").
//!
//! It runs no round and holds no run state: it serves `/healthz`, `/metrics` (sessions by
//! kind of node, links, sessions opened and closed) and `/state` (its zenoh id and every
//! session with its links), and closes its session on SIGTERM or Ctrl-C.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use clap::Args;
use protocol::zenoh;
use protocol::zenoh::sample::SampleKind;
use runtime::ZenohResult;
use runtime::http::{self, Status};
use runtime::metrics::{Registry, counter, gauge, gauges_by};
use serde::Serialize;
use tracing::info;

use super::{runtime as tokio_runtime, shutdown_signal};
use crate::args::{HttpAuthArgs, NetArgs};

/// `netmarl router`.
#[derive(Debug, Args)]
pub struct RouterArgs {
    #[command(flatten)]
    net: NetArgs,
    /// Address of /healthz, /metrics, /state.
    #[arg(long)]
    http: Option<SocketAddr>,
    #[command(flatten)]
    http_auth: HttpAuthArgs,
}

/// One session of the router: the node at its other end and the links it rides.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SessionRow {
    /// `router`, `peer` or `client`.
    pub whatami: String,
    /// Each link as `source -> destination` locators.
    pub links: Vec<String>,
}

/// What `/state` shows and the router prints as its last line.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RouterView {
    /// The router's zenoh id.
    pub zid: String,
    /// Open sessions by the remote node's zenoh id.
    pub sessions: BTreeMap<String, SessionRow>,
    /// Sessions opened since the start (the ones open at start included).
    pub sessions_opened: u64,
    /// Sessions closed since the start.
    pub sessions_closed: u64,
}

/// How often the router's view is read from zenoh: `/state` and `/metrics` are at most
/// this old.
const REFRESH: std::time::Duration = std::time::Duration::from_millis(250);

/// The view (re-read from zenoh's list of transports and links every [`REFRESH`]; kept
/// by event callbacks it went wrong: a late close event of a replaced session removed its
/// successor) and the session counters (from zenoh's transport events).
#[derive(Debug, Default)]
struct Tracker {
    view: Mutex<RouterView>,
    opened: AtomicU64,
    closed: AtomicU64,
}

impl Tracker {
    fn snapshot(&self) -> RouterView {
        let mut v = self.view.lock().unwrap_or_else(|p| p.into_inner()).clone();
        v.sessions_opened = self.opened.load(Ordering::Relaxed);
        v.sessions_closed = self.closed.load(Ordering::Relaxed);
        v
    }

    fn count(&self, e: &zenoh::session::TransportEvent) {
        let counter = match e.kind() {
            SampleKind::Put => &self.opened,
            SampleKind::Delete => &self.closed,
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }

    async fn refresh(&self, session: &zenoh::Session) {
        let mut sessions: BTreeMap<String, SessionRow> = BTreeMap::new();
        for t in session.info().transports().await {
            let row = SessionRow {
                whatami: t.whatami().to_string(),
                links: Vec::new(),
            };
            sessions.insert(t.zid().to_string(), row);
        }
        for l in session.info().links().await {
            if let Some(row) = sessions.get_mut(&l.zid().to_string()) {
                row.links.push(format!("{} -> {}", l.src(), l.dst()));
            }
        }
        self.view.lock().unwrap_or_else(|p| p.into_inner()).sessions = sessions;
    }
}

impl Status for Tracker {
    fn state_json(&self) -> String {
        serde_json::to_string(&self.snapshot()).unwrap_or_else(|_| "{}".into())
    }

    fn metrics(&self, registry: &mut Registry) {
        let v = self.snapshot();
        let open = |kind: &str| v.sessions.values().filter(|s| s.whatami == kind).count() as i64;
        gauges_by(
            registry,
            "netmarl_router_sessions",
            "Open sessions, by the kind of node at the other end",
            "kind",
            &[
                ("router", open("router")),
                ("peer", open("peer")),
                ("client", open("client")),
            ],
        );
        let links: usize = v.sessions.values().map(|s| s.links.len()).sum();
        gauge(
            registry,
            "netmarl_router_links",
            "Open links over all sessions",
            links as i64,
        );
        counter(
            registry,
            "netmarl_router_sessions_opened",
            "Sessions opened since the start",
            v.sessions_opened,
        );
        counter(
            registry,
            "netmarl_router_sessions_closed",
            "Sessions closed since the start",
            v.sessions_closed,
        );
    }
}

/// Runs the router until a shutdown signal; prints its final view as one JSON line.
pub fn router(args: RouterArgs) -> Result<ExitCode> {
    let view = tokio_runtime()?.block_on(serve(
        args.net.options(),
        args.http,
        args.http_auth.reader(&args.net)?,
    ))?;
    println!("{}", serde_json::to_string(&view).context("router view")?);
    Ok(ExitCode::SUCCESS)
}

async fn serve(
    opts: protocol::NetOptions,
    http_addr: Option<SocketAddr>,
    auth: Option<http::ReaderAuth>,
) -> Result<RouterView> {
    // The same preflight as the other roles': each listen endpoint and its lane companion.
    for endpoint in protocol::net::lane_endpoints(&opts.listen, opts.lossy_lane) {
        runtime::session::check_free(&endpoint)?;
    }
    // The status server first: /healthz answers from the start.
    let tracker = Arc::new(Tracker::default());
    let server = http::serve_status(http_addr, tracker.clone(), auth).await?;
    let session = zenoh::open(protocol::router_config(&opts)?)
        .await
        .zenoh("open the router session")?;
    tracker.view.lock().unwrap_or_else(|p| p.into_inner()).zid =
        session.info().zid().await.to_string();
    let t = tracker.clone();
    let events = session
        .info()
        .transport_events_listener()
        .history(true)
        .callback(move |e| t.count(&e))
        .await
        .zenoh("follow the router's sessions")?;
    tracker.refresh(&session).await;
    let (t, s) = (tracker.clone(), session.clone());
    let refresher = tokio::spawn(async move {
        loop {
            tokio::time::sleep(REFRESH).await;
            t.refresh(&s).await;
        }
    });
    info!(
        zid = %tracker.snapshot().zid,
        listen = ?opts.listen,
        connect = ?opts.connect,
        http = ?server.as_ref().map(|s| s.local_addr()),
        "router up"
    );
    shutdown_signal().await;
    info!("router stopping");
    http::stop(server).await;
    refresher.abort();
    let view = tracker.snapshot();
    let _ = events.undeclare().await;
    session.close().await.zenoh("close the router session")?;
    Ok(view)
}
