//! Carries out the core's commands against zenoh, the checkpoint writer and the shared
//! status; and, at the end, undeclares what it declared.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use protocol::Keys;
use protocol::checkpoint;
use protocol::zenoh::liveliness::LivelinessToken;
use protocol::zenoh::pubsub::Publisher;
use protocol::zenoh::qos::{CongestionControl, Reliability};
use protocol::zenoh::{self, Wait};
use runtime::{Executor, Flow, RuntimeError, ZenohResult};
use tracing::Level;

use crate::core::Command;
use crate::status::AgentStatus;
use crate::{CHECKPOINT_FORMAT, DaemonError};

/// The agent's handles to the outside world, used by one command at a time.
pub(crate) struct AgentExec {
    me: usize,
    session: zenoh::Session,
    keys: Keys,
    action_pub: Publisher<'static>,
    telemetry_pub: Publisher<'static>,
    /// Declared on first use, per neighbour (zenoh caches a declared key's routes).
    gossip_pubs: BTreeMap<usize, Publisher<'static>>,
    /// Held from readiness to the end.
    ready: Option<LivelinessToken>,
    /// Checkpoints are written off the loop (a slow disk never delays a round).
    writer: checkpoint::Writer,
    status: Arc<AgentStatus>,
}

/// Per-round messages: dropped rather than queued behind a congested link (the round's
/// deadlines cover a lost one), sent at once, not batched, and best-effort, so they ride
/// the lossy lane where there is one (`protocol::net`): a lost packet is one missing
/// message, not a retransmission that holds back every later message of the link.
fn per_round(
    session: &zenoh::Session,
    key: String,
    what: &str,
) -> Result<Publisher<'static>, RuntimeError> {
    session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Drop)
        .reliability(Reliability::BestEffort)
        .express(true)
        .wait()
        .zenoh(format!("declare the {what} publisher"))
}

impl AgentExec {
    /// Declares the action and telemetry publishers.
    pub(crate) fn new(
        session: &zenoh::Session,
        keys: &Keys,
        me: usize,
        ckpt_path: PathBuf,
        status: Arc<AgentStatus>,
    ) -> Result<Self, RuntimeError> {
        let action_pub = per_round(session, keys.action(me), "action")?;
        // Telemetry is per round too (dashboards; the next round's replaces a lost one).
        let telemetry_pub = session
            .declare_publisher(keys.telemetry(me))
            .congestion_control(CongestionControl::Drop)
            .reliability(Reliability::BestEffort)
            .wait()
            .zenoh("declare the telemetry publisher")?;
        Ok(Self {
            me,
            session: session.clone(),
            keys: keys.clone(),
            action_pub,
            telemetry_pub,
            gossip_pubs: BTreeMap::new(),
            ready: None,
            writer: checkpoint::Writer::spawn(ckpt_path, CHECKPOINT_FORMAT)?,
            status,
        })
    }

    fn gossip(&mut self, to: usize, payload: Vec<u8>) -> Result<(), RuntimeError> {
        let publisher = match self.gossip_pubs.entry(to) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => e.insert(per_round(
                &self.session,
                self.keys.gossip(self.me, to),
                "gossip",
            )?),
        };
        publisher.put(payload).wait().zenoh("publish gossip")
    }

    /// Waits for the last checkpoint to be on disk, undeclares the publishers (first in
    /// the teardown: nothing is sent after this) and hands back the readiness token,
    /// undeclared later with the other tokens.
    pub(crate) async fn close(self) -> (Result<(), RuntimeError>, Option<LivelinessToken>) {
        let mut first = self.writer.flush().map_err(RuntimeError::from);
        // Every checkpoint is on disk now: the final view says which is newest.
        self.status.set_checkpoint_on_disk(self.writer.progress().0);
        for p in self.gossip_pubs.into_values() {
            keep_first(
                &mut first,
                p.undeclare().await.zenoh("undeclare a gossip publisher"),
            );
        }
        keep_first(
            &mut first,
            self.action_pub
                .undeclare()
                .await
                .zenoh("undeclare the action publisher"),
        );
        keep_first(
            &mut first,
            self.telemetry_pub
                .undeclare()
                .await
                .zenoh("undeclare the telemetry publisher"),
        );
        (first, self.ready)
    }
}

/// Keeps the first error of a teardown, which goes on past it.
pub(crate) fn keep_first<E>(first: &mut Result<(), E>, next: Result<(), E>) {
    if first.is_ok() {
        *first = next;
    }
}

impl Executor<Command> for AgentExec {
    type Error = DaemonError;

    fn execute(&mut self, command: Command) -> Result<Flow, DaemonError> {
        match command {
            Command::Action(msg) => self
                .action_pub
                .put(protocol::encode_round(&msg))
                .wait()
                .zenoh("publish the action")?,
            Command::Gossip { to, payload } => self.gossip(to, payload)?,
            Command::Telemetry(msg) => {
                self.status.observe_round(msg.round_seconds);
                self.telemetry_pub
                    .put(protocol::encode(&msg))
                    .wait()
                    .zenoh("publish telemetry")?;
            }
            Command::Checkpoint { round, snapshot } => {
                // In order: a killed agent loses fewer than two checkpoint intervals.
                self.writer
                    .submit_in_order(round, &*snapshot)
                    .map_err(RuntimeError::from)?;
            }
            Command::DeclareReady => {
                let token = self
                    .session
                    .liveliness()
                    .declare_token(self.keys.ready_agent(self.me))
                    .wait()
                    .zenoh("declare readiness")?;
                self.ready = Some(token);
            }
            Command::View(mut view) => {
                view.checkpoint_on_disk = self.writer.progress().0.or(view.restored.map(|r| r.0));
                self.status.set(*view)
            }
            Command::Fail(e) => return Err(DaemonError::Agent(e)),
            Command::Log(level, line) => log(self.me, level, &line),
        }
        Ok(Flow::Continue)
    }
}

fn log(agent: usize, level: Level, line: &str) {
    match level {
        Level::ERROR => tracing::error!(agent, "{line}"),
        Level::WARN => tracing::warn!(agent, "{line}"),
        Level::INFO => tracing::info!(agent, "{line}"),
        Level::DEBUG => tracing::debug!(agent, "{line}"),
        _ => tracing::trace!(agent, "{line}"),
    }
}
