//! The embedded run: the plant, every agent and the dashboard as tasks of this process,
//! each on its own zenoh session over loopback or all on one shared session.

use std::future::Future;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use env_sim::PlantView;
use protocol::{AgentView, RunSpec};
use runtime::data_dir::DataDir;
use runtime::session::{Network, SessionHandle};
use tokio::sync::watch;
use tokio::task::JoinHandle;

use super::Sessions;
use super::layout::Layout;

/// What an embedded run runs.
#[derive(Debug)]
pub struct EmbeddedRun {
    /// The run spec the plant serves.
    pub spec: RunSpec,
    /// One session per role, or one for all.
    pub sessions: Sessions,
    /// Endpoints and HTTP addresses.
    pub layout: Layout,
    /// Every role's checkpoints.
    pub data_dir: PathBuf,
    /// Discard the plant's and the agents' files of another run in `data_dir` (the
    /// dashboard's options say for its history).
    pub fresh: bool,
    /// Stop after this many rounds (none: until `stop`).
    pub rounds: Option<u64>,
    /// Serve every role's `/healthz`, `/state`, `/metrics` on the layout's addresses.
    pub http: bool,
    /// The dashboard, if it runs (its session is set here).
    pub dashboard: Option<dashboard::DashboardOptions>,
}

/// How every role of an embedded run ended.
#[derive(Debug)]
pub struct Outcome {
    /// The plant's final state.
    pub plant: Result<PlantView>,
    /// Agent i's final state.
    pub agents: Vec<Result<AgentView>>,
    /// The dashboard's end, if it ran.
    pub dashboard: Option<Result<()>>,
}

/// The tasks of a started run and the one switch that stops them all.
struct Started {
    plant: JoinHandle<Result<PlantView>>,
    agents: Vec<JoinHandle<Result<AgentView>>>,
    dashboard: Option<JoinHandle<Result<()>>>,
    stop: watch::Sender<bool>,
}

/// Runs the plant, every agent and the dashboard in this process until the plant has run
/// its rounds or `stop` resolves; returns how each ended.
pub async fn run_embedded(run: EmbeddedRun, stop: impl Future<Output = ()>) -> Outcome {
    let shared = match open_shared(&run).await {
        Ok(s) => s,
        Err(e) => {
            return Outcome {
                plant: Err(e),
                agents: Vec::new(),
                dashboard: None,
            };
        }
    };
    // When the plant has run its rounds, its last Step still starts one agent round
    // (TD step, gossip, mix, action). Stopping the agents at once would cut that round in
    // some and not others, and a neighbour that left is mixed without: final states
    // would depend on who stopped first. Each round ends within the gossip deadline.
    let last_round_grace = Duration::from_millis(run.spec.timing.gossip_deadline_ms + 200);
    // A secure run's HTTP reads need its reader token (the key set's digest).
    let reader = match run.layout.reader() {
        Ok(r) => r,
        Err(e) => {
            return Outcome {
                plant: Err(e),
                agents: Vec::new(),
                dashboard: None,
            };
        }
    };
    let session = shared.as_ref().map(|s| s.session().clone());
    let mut started = start(run, session, reader);
    let plant = wait_plant(&mut started, last_round_grace, stop).await;
    let outcome = finish(started, plant).await;
    if let Some(s) = shared
        && let Err(e) = s.close().await
    {
        eprintln!("error: closing the shared session: {e:#}");
    }
    outcome
}

/// The run's one session when `--sessions shared`: it listens on the plant's endpoint.
async fn open_shared(run: &EmbeddedRun) -> Result<Option<SessionHandle>> {
    match run.sessions {
        Sessions::PerRole => Ok(None),
        Sessions::Shared => {
            let net = protocol::NetOptions {
                listen: vec![run.layout.plant_listen.clone()],
                lossy_lane: run.layout.lossy_lane,
                ..protocol::NetOptions::default()
            };
            SessionHandle::open(&net, None)
                .await
                .map(Some)
                .context("the embedded run's shared session")
        }
    }
}

/// A role's own session from `net`, or the run's shared one.
fn network(net: protocol::NetOptions, shared: &Option<protocol::zenoh::Session>) -> Network {
    match shared {
        Some(s) => Network::Shared(s.clone()),
        None => Network::Own(net),
    }
}

/// Spawns every role; they all stop when `Started::stop` is set.
fn start(
    run: EmbeddedRun,
    shared: Option<protocol::zenoh::Session>,
    reader: Option<runtime::http::ReaderAuth>,
) -> Started {
    let (stop, stop_rx) = watch::channel(false);
    let stopped = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let l = &run.layout;
    let data = DataDir {
        path: run.data_dir.clone(),
        fresh: run.fresh,
    };
    let agents = (0..run.spec.config.n)
        .map(|i| {
            let opts = agent_daemon::AgentOptions {
                id: i,
                run: run.spec.run.clone(),
                network: network(l.agent_net(i), &shared),
                data: data.clone(),
                http: run.http.then_some(l.agent_http[i]),
                http_auth: reader.clone(),
                spec_timeout: Duration::from_secs(60),
            };
            let stopped = stopped(stop_rx.clone());
            tokio::spawn(async move { Ok(agent_daemon::run(opts, stopped).await?) })
        })
        .collect();
    let plant_opts = env_sim::PlantOptions {
        network: network(l.plant_net(), &shared),
        data,
        http: run.http.then_some(l.plant_http),
        http_auth: reader.clone(),
        rounds: run.rounds,
        spec: run.spec,
    };
    let plant_stopped = stopped(stop_rx.clone());
    let plant = tokio::spawn(async move { Ok(env_sim::run(plant_opts, plant_stopped).await?) });
    let dashboard = run.dashboard.map(|mut opts| {
        opts.shared_session = shared.clone();
        opts.reader = reader.clone();
        let stopped = stopped(stop_rx.clone());
        tokio::spawn(async move { Ok(dashboard::run(opts, stopped).await?) })
    });
    Started {
        plant,
        agents,
        dashboard,
        stop,
    }
}

/// Waits for the plant to end (then one last round's grace) or for `stop`, then stops
/// every role.
async fn wait_plant(
    started: &mut Started,
    last_round_grace: Duration,
    stop: impl Future<Output = ()>,
) -> Result<PlantView> {
    tokio::pin!(stop);
    let plant = &mut started.plant;
    let ended = tokio::select! {
        r = &mut *plant => {
            tokio::select! {
                () = tokio::time::sleep(last_round_grace) => {}
                () = &mut stop => {}
            }
            r
        }
        () = &mut stop => {
            eprintln!("stopping: checkpointing every agent and the plant");
            let _ = started.stop.send(true);
            plant.await
        }
    };
    let _ = started.stop.send(true);
    match ended {
        Ok(r) => r.context("plant"),
        Err(e) => Err(anyhow!("plant task: {e}")),
    }
}

/// Collects how the dashboard and every agent ended (all of them have been told to stop).
async fn finish(started: Started, plant: Result<PlantView>) -> Outcome {
    let dashboard = match started.dashboard {
        Some(d) => Some(match d.await {
            Ok(r) => r.context("dashboard"),
            Err(e) => Err(anyhow!("dashboard task: {e}")),
        }),
        None => None,
    };
    let mut agents = Vec::with_capacity(started.agents.len());
    for (i, a) in started.agents.into_iter().enumerate() {
        agents.push(match a.await {
            Ok(r) => r.with_context(|| format!("agent {i}")),
            Err(e) => Err(anyhow!("agent {i} task: {e}")),
        });
    }
    Outcome {
        plant,
        agents,
        dashboard,
    }
}
