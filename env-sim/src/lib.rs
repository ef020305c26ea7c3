//! The plant service standing in for the hardware. It serves the run spec, drives the
//! rounds (ARCHITECTURE.md, "The networked round protocol") with
//! `marl_core::env::Plant`, sends each agent its private reward on its own key, and
//! applies a live agent's last action when its action is missing (0 for an agent gone;
//! both counted).
//!
//! Round k: publish rewards `r_{k+1}` and `Step k` (`s_k, a_k, m_k, s_{k+1}`); collect
//! the actions of round k+1 until every live agent answered or the action deadline
//! passed; step the dynamics; repeat. Round 0 starts with a `Prompt` once every agent
//! is ready (or the start timeout passed); a restarted plant resumes from its checkpoint
//! with a `Prompt` at the checkpointed state.
//!
//! A core and a runtime (ARCHITECTURE.md, "Cores and runtimes"): every rule above lives
//! in [`PlantCore`] ([`core`]), a sans-IO state machine tested on simulated time. This
//! file is the runtime: claim the data directory, load the checkpoint, open the session,
//! declare ([`declare`](crate::declare)), run [`runtime::drive`] with the executor
//! ([`exec`](crate::exec)), then tear down in order (final checkpoint, publishers,
//! subscribers, queryables, token, HTTP, session).

// Long functions hide round logic (clippy.toml sets the threshold at 80 lines).
#![warn(clippy::too_many_lines)]

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use protocol::checkpoint::{self, Loaded};
use protocol::{Keys, RunSpec};
use runtime::data_dir::DataDir;
use runtime::session::{Network, SessionHandle};
use runtime::{Clock, Core, Ended, Executor, Flow, Input, RuntimeError};
use thiserror::Error;
use tracing::info;

pub mod core;
mod declare;
mod exec;
mod http;

pub use crate::core::{
    Command, Event, LogLine, Phase, PlantCheckpoint, PlantCore, PlantSnapshot, PlantView,
    WindowRejects,
};
use crate::declare::{Declared, Pending, Publishers, Wiring};
use crate::exec::Exec;
use crate::http::PlantStatus;

/// The plant's role name in a data directory (`plant.ckpt`, `plant.spec.json`).
pub const ROLE: &str = "plant";

/// Format tag of plant checkpoints.
pub const CHECKPOINT_FORMAT: &str = "netmarl-plant";

/// How to run the plant.
#[derive(Clone, Debug)]
pub struct PlantOptions {
    /// The run it serves.
    pub spec: RunSpec,
    /// Its zenoh session: its own (the plant listens, agents dial it) or an embedded run's.
    pub network: Network,
    /// Where its checkpoint lives (`fresh`: discard another run's).
    pub data: DataDir,
    /// Address of `/healthz`, `/metrics`, `/state`.
    pub http: Option<SocketAddr>,
    /// Who may read `/state` and `/metrics` (a secure run's reader token; none: anyone).
    pub http_auth: Option<runtime::http::ReaderAuth>,
    /// Stop after this many rounds (none: run until shutdown).
    pub rounds: Option<u64>,
}

/// Why the plant stopped with an error.
#[derive(Debug, Error)]
pub enum PlantError {
    /// Talking to the outside world failed (zenoh, the data directory, the checkpoint,
    /// HTTP).
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// Invalid run configuration.
    #[error("invalid run configuration: {0}")]
    Config(#[from] marl_core::ConfigError),
}

/// Events the loop's queue holds: a round's actions from every agent many times over,
/// plus liveliness history and control requests.
fn queue_capacity(n: usize) -> usize {
    1024 + 16 * n
}

/// Runs the plant until `shutdown` or the round limit; checkpoints on the way out.
pub async fn run(
    opts: PlantOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<PlantView, PlantError> {
    let keys = Keys::new(&opts.spec.run).map_err(RuntimeError::from)?;
    opts.data
        .claim(ROLE, &opts.spec)
        .map_err(RuntimeError::from)?;
    let ckpt_path = opts.data.file("plant.ckpt");
    let mut core = PlantCore::new(&opts.spec, opts.rounds, restore(&ckpt_path)?)?;
    let status = Arc::new(PlantStatus::new(core.snapshot()));
    let http =
        runtime::http::serve_status(opts.http, status.clone(), opts.http_auth.clone()).await?;
    let session = match SessionHandle::connect(&opts.network).await {
        Ok(s) => s,
        Err(e) => {
            runtime::http::stop(http).await;
            return Err(e.into());
        }
    };
    let served = serve(
        &mut core, &opts.spec, &keys, &session, status, ckpt_path, shutdown,
    )
    .await;
    runtime::http::stop(http).await;
    // A shared session belongs to the embedded run, which closes it.
    let closed = session.close().await;
    let (on_disk, superseded) = served?;
    closed?;
    let mut view = core.view().clone();
    view.checkpoint_on_disk = on_disk.or(view.restored_round);
    view.checkpoints_superseded = superseded;
    Ok(view)
}

fn restore(path: &Path) -> Result<Option<PlantCheckpoint>, RuntimeError> {
    Ok(
        match checkpoint::load::<PlantCheckpoint>(path, crate::CHECKPOINT_FORMAT)? {
            Loaded::Fresh => None,
            Loaded::Found {
                body,
                from_previous,
                ..
            } => {
                info!(
                    round = body.round,
                    from_previous, "plant resumed from checkpoint"
                );
                Some(body)
            }
        },
    )
}

/// Declares, runs the core, then undeclares (publishers, subscribers, queryables, token),
/// pending control queries ended first.
async fn serve(
    core: &mut PlantCore,
    spec: &RunSpec,
    keys: &Keys,
    session: &SessionHandle,
    status: Arc<PlantStatus>,
    ckpt_path: PathBuf,
    shutdown: impl Future<Output = ()>,
) -> Result<(Option<u64>, u64), RuntimeError> {
    let writer = checkpoint::Writer::spawn(ckpt_path, CHECKPOINT_FORMAT)?;
    let (events, mut rx) = runtime::events::channel(queue_capacity(spec.config.n));
    let pending = Arc::new(Pending::default());
    let wiring = Wiring {
        session: session.session(),
        keys,
        spec,
        events,
        status: status.clone(),
        pending: pending.clone(),
    };
    let declared = Declared::declare(&wiring).await?;
    drop(wiring);
    let pubs = match Publishers::declare(session.session(), keys, spec.config.n).await {
        Ok(p) => p,
        Err(e) => {
            let _ = declared.undeclare().await;
            return Err(e);
        }
    };
    let mut exec = Exec {
        pubs,
        pending,
        status,
        control_key: keys.control(),
        writer,
    };
    let ran = drive(core, &mut exec, &mut rx, shutdown).await;
    // The last checkpoint is on disk before the plant reports its end.
    let ran = ran.and(exec.writer.flush().map_err(RuntimeError::from));
    exec.pending.clear();
    let publishers = exec.pubs.undeclare().await;
    let rest = declared.undeclare().await;
    // What is on disk now that every checkpoint is: for the final view.
    let progress = exec.writer.progress();
    ran.and(publishers).and(rest).map(|()| progress)
}

/// Starts the core, runs [`runtime::drive`], then checkpoints where the run stands
/// (unless the round limit already did), even after an executor error.
async fn drive(
    core: &mut PlantCore,
    exec: &mut Exec,
    rx: &mut runtime::events::EventReceiver<Event>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    // A plant on a clock wakes at its ticks to the OS timer's precision, not tokio's
    // millisecond (runtime::PRECISE_LEAD); barrier rounds close on events.
    let clock = if core.view().period_ms > 0 {
        Clock::precise()
    } else {
        Clock::new()
    };
    let mut out = Vec::new();
    core.handle(clock.now(), Input::Event(Event::Start), &mut out);
    let ended = match execute(exec, &mut out) {
        Ok(Flow::Stop) => Ok(Ended::Finished),
        Ok(Flow::Continue) => runtime::drive(core, exec, rx, clock, shutdown).await,
        Err(e) => Err(e),
    };
    if ended.as_ref().is_ok_and(|e| *e == Ended::Finished) {
        return Ok(());
    }
    core.handle(clock.now(), Input::Event(Event::Shutdown), &mut out);
    let saved = execute(exec, &mut out);
    ended?;
    saved.map(|_| ())
}

/// Carries out `out` in order, up to a [`Flow::Stop`].
fn execute(exec: &mut Exec, out: &mut Vec<Command>) -> Result<Flow, RuntimeError> {
    for command in out.drain(..) {
        if exec.execute(command)? == Flow::Stop {
            return Ok(Flow::Stop);
        }
    }
    Ok(Flow::Continue)
}
