//! The plant's command executor: carries out what [`PlantCore`](crate::PlantCore) asks,
//! against zenoh, the checkpoint writer, the HTTP snapshot and the log.

use std::sync::Arc;

use protocol::zenoh::Wait;
use protocol::zenoh::pubsub::Publisher;
use protocol::{PlantMsg, checkpoint};
use runtime::{Executor, Flow, RuntimeError, ZenohResult};
use tracing::{debug, info, warn};

use crate::core::{Command, LogLine};
use crate::declare::{Pending, Publishers};
use crate::http::PlantStatus;

/// The handles the plant's commands act on.
pub(crate) struct Exec {
    pub(crate) pubs: Publishers,
    pub(crate) pending: Arc<Pending>,
    pub(crate) status: Arc<PlantStatus>,
    pub(crate) control_key: String,
    /// Checkpoints are written off the loop (a slow disk never delays a tick).
    pub(crate) writer: checkpoint::Writer,
}

impl Executor<Command> for Exec {
    type Error = RuntimeError;

    fn execute(&mut self, command: Command) -> Result<Flow, RuntimeError> {
        match command {
            Command::Plant(msg) => {
                let publisher = match msg {
                    PlantMsg::Prompt { .. } => &self.pubs.prompt,
                    PlantMsg::Step { .. } => &self.pubs.plant,
                };
                put(publisher, protocol::encode_round(&msg), "plant")?
            }
            Command::Reward(msg) => {
                let publisher = &self.pubs.rewards[msg.agent];
                put(publisher, protocol::encode_round(&msg), "reward")?
            }
            Command::Status(msg) => put(&self.pubs.status, protocol::encode(&msg), "status")?,
            Command::Checkpoint(ck) => self.writer.submit(ck.round, &*ck)?,
            Command::Reply { id, reply } => {
                // A query the bounded map already dropped has ended unanswered.
                if let Some(q) = self.pending.take(id) {
                    if let Err(e) = q
                        .reply(self.control_key.clone(), protocol::encode(&reply))
                        .wait()
                    {
                        warn!("control reply failed: {e}");
                    }
                }
            }
            Command::View(mut snapshot) => {
                let (on_disk, superseded) = self.writer.progress();
                snapshot.view.checkpoint_on_disk = on_disk.or(snapshot.view.restored_round);
                snapshot.view.checkpoints_superseded = superseded;
                self.status.replace(*snapshot)
            }
            Command::ActionWait(waited) => self.status.wait_seconds.observe(waited.as_secs_f64()),
            Command::Log(line) => log(line),
            Command::Finished => return Ok(Flow::Stop),
        }
        Ok(Flow::Continue)
    }
}

/// One put on a declared publisher (`what`: which, for the error).
fn put(publisher: &Publisher<'static>, bytes: Vec<u8>, what: &str) -> Result<(), RuntimeError> {
    publisher
        .put(bytes)
        .wait()
        .zenoh(format!("publish on the {what} key"))
}

fn log(line: LogLine) {
    match line {
        LogLine::Starting { ready, n, round } => info!(ready, n, round, "plant starting"),
        LogLine::Paused { round } => info!(round, "paused"),
        LogLine::Resumed { round } => info!(round, "resumed"),
        LogLine::Control { command, paused } => info!(?command, paused, "control request"),
        LogLine::Progress {
            round,
            rounds_per_second,
            reward_window,
            missing_actions,
            alive,
            n,
            edges_heard,
            edges_intended,
        } => info!(
            "round {round}: {rounds_per_second:.0} rounds/s, averaged reward {reward_window:.4} (last 100 rounds), missing actions {missing_actions}, agents alive {alive}/{n}, gossip edges heard {edges_heard} of {edges_intended} intended (last second)"
        ),
        LogLine::NoConsensus {
            round,
            edges_intended,
        } => warn!(
            round,
            "agents act but none hears a neighbour: 0 of {edges_intended} intended gossip edges delivered in the last second, so consensus is not running. Each pair of agents needs a zenoh path (a direct session: peers do not relay; scouting; or a router); see each agent's `unreachable`"
        ),
        // Expected right after a restart (agents and plant resyncing): not a warning.
        LogLine::OutOfWindow { reason, count } => debug!(
            reason = reason.as_str(),
            count, "action outside the round window: {reason}"
        ),
        LogLine::Finished { round, rounds_run } => {
            info!(round, rounds_run, "plant finished its rounds")
        }
    }
}
