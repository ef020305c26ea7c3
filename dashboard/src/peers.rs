//! The dashboard's side of the network: what it asks the run's peers (an agent's state,
//! the plant's control queryable, the state poll) and what it listens to (telemetry,
//! plant status, liveliness). Every payload goes through protocol's decode path; a
//! refused one is counted in the hub by reason and dropped.
//!
//! The HTTP handlers only see [`Peers`], so tests serve the router with a fake and no
//! network.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use protocol::zenoh::Session;
use protocol::zenoh::handlers::FifoChannelHandler;
use protocol::zenoh::pubsub::Subscriber;
use protocol::zenoh::query::Reply;
use protocol::zenoh::sample::{Sample, SampleKind};
use protocol::{AgentView, Command, ControlReply, ControlRequest, Keys, PROTOCOL_VERSION, wire};
use runtime::{RuntimeError, ZenohResult};
use thiserror::Error;

use crate::hub::Hub;

/// What a peer query resolves to.
pub type PeerFuture<'a, T> = Pin<Box<dyn Future<Output = Result<T, PeerError>> + Send + 'a>>;

/// Why a peer gave no usable answer.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum PeerError {
    /// Nobody answered in time, or there is no network (HTTP 503).
    #[error("{0}")]
    Unavailable(String),
    /// The peer answered with an error (HTTP 502).
    #[error("{0}")]
    Refused(String),
}

/// The live queries the HTTP API makes.
pub trait Peers: Send + Sync + 'static {
    /// Agent `i`'s state from its `state/<i>` queryable, decoded.
    fn state(&self, i: usize) -> PeerFuture<'_, AgentView>;
    /// The plant's answer to `command` on its `control` queryable, decoded.
    fn control(&self, command: Command) -> PeerFuture<'_, ControlReply>;
}

/// No network: every query is unavailable (a picture served without a run).
#[derive(Debug, Default)]
pub struct Offline;

impl Peers for Offline {
    fn state(&self, _: usize) -> PeerFuture<'_, AgentView> {
        Box::pin(async { Err(offline()) })
    }
    fn control(&self, _: Command) -> PeerFuture<'_, ControlReply> {
        Box::pin(async { Err(offline()) })
    }
}

fn offline() -> PeerError {
    PeerError::Unavailable("this dashboard has no zenoh session".into())
}

/// The run's peers over zenoh.
pub struct ZenohPeers {
    /// The dashboard's session (its own or the embedded run's).
    session: Session,
    /// The run's key layout.
    keys: Keys,
    /// How long a query may take.
    timeout: Duration,
    /// Where refusals are counted, and the run's N and K the replies are checked against.
    hub: Arc<Hub>,
}

impl ZenohPeers {
    /// Queries of the run `hub` shows, on `session`, each answered within `timeout`.
    pub fn new(session: Session, keys: Keys, timeout: Duration, hub: Arc<Hub>) -> Self {
        Self {
            session,
            keys,
            timeout,
            hub,
        }
    }

    async fn ask(
        &self,
        key: String,
        payload: Option<Vec<u8>>,
    ) -> Result<FifoChannelHandler<Reply>, PeerError> {
        let get = self.session.get(key).timeout(self.timeout);
        let get = match payload {
            Some(p) => get.payload(p),
            None => get,
        };
        get.await
            .map_err(|e| PeerError::Unavailable(format!("query failed: {e}")))
    }

    /// A state reply: the agent id from the key, then protocol's decode path.
    fn decode_state(&self, sample: &Sample) -> Option<AgentView> {
        let Some(i) = self.keys.parse_agent("state", sample.key_expr().as_str()) else {
            self.hub.rejects.count(protocol::Reject::Sender);
            return None;
        };
        let bytes = sample.payload().to_bytes();
        protocol::decode_state(&bytes, i, self.hub.n(), self.hub.k())
            .map_err(|r| self.hub.rejects.count(r))
            .ok()
    }

    /// Asks every agent's state queryable at once: the states that answered in time.
    pub async fn poll(&self) -> Result<Vec<AgentView>, PeerError> {
        let replies = self.ask(self.keys.states(), None).await?;
        let mut views = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                views.extend(self.decode_state(sample));
            }
        }
        Ok(views)
    }

    async fn state_of(&self, i: usize) -> Result<AgentView, PeerError> {
        let replies = self.ask(self.keys.state(i), None).await?;
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result()
                && let Some(view) = self.decode_state(sample)
                && view.id == i
            {
                return Ok(view);
            }
        }
        Err(PeerError::Unavailable(format!(
            "agent {i} did not answer within {:?}",
            self.timeout
        )))
    }

    async fn control_reply(&self, command: Command) -> Result<ControlReply, PeerError> {
        let request = protocol::encode(&ControlRequest {
            v: PROTOCOL_VERSION,
            command,
        });
        let replies = self.ask(self.keys.control(), Some(request)).await?;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => match wire::decode_control_reply(&sample.payload().to_bytes()) {
                    Ok(r) => return Ok(r),
                    Err(r) => {
                        self.hub.rejects.count(r);
                    }
                },
                Err(e) => {
                    return Err(PeerError::Refused(format!(
                        "the plant refused: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    )));
                }
            }
        }
        Err(PeerError::Unavailable(format!(
            "the plant did not answer within {:?}",
            self.timeout
        )))
    }
}

impl Peers for ZenohPeers {
    fn state(&self, i: usize) -> PeerFuture<'_, AgentView> {
        Box::pin(self.state_of(i))
    }
    fn control(&self, command: Command) -> PeerFuture<'_, ControlReply> {
        Box::pin(self.control_reply(command))
    }
}

/// The dashboard's subscribers (telemetry, plant status, agents' and plant's liveliness).
pub struct Subscriptions(Vec<Subscriber<()>>);

impl Subscriptions {
    /// Declares the subscribers that feed `hub` from the run `keys` names.
    pub async fn declare(
        session: &Session,
        keys: &Keys,
        hub: &Arc<Hub>,
    ) -> Result<Self, RuntimeError> {
        let n = hub.n();
        let (h, k) = (hub.clone(), keys.clone());
        let telemetry = session
            .declare_subscriber(keys.telemetries())
            .callback(move |s| {
                let Some(i) = k.parse_agent("telemetry", s.key_expr().as_str()) else {
                    h.rejects.count(protocol::Reject::Sender);
                    return;
                };
                match wire::decode_telemetry(&s.payload().to_bytes(), i, n) {
                    Ok(m) => h.on_telemetry(m),
                    Err(r) => {
                        h.rejects.count(r);
                    }
                }
            });
        let h = hub.clone();
        let status = session
            .declare_subscriber(keys.plant_status())
            .callback(
                move |s| match wire::decode_plant_status(&s.payload().to_bytes(), n) {
                    Ok(m) => h.on_plant_status(m),
                    Err(r) => {
                        h.rejects.count(r);
                    }
                },
            );
        let mut subs = vec![
            telemetry.await.zenoh("declare subscriber telemetry")?,
            status.await.zenoh("declare subscriber plant status")?,
        ];
        let (h, k) = (hub.clone(), keys.clone());
        let agents = session.liveliness().declare_subscriber(keys.alive_agents());
        let agents = agents.history(true).callback(move |s| {
            let up = s.kind() == SampleKind::Put;
            if let Some(i) = k.parse_agent("alive/agent", s.key_expr().as_str()) {
                h.on_agent_alive(i, up);
            }
        });
        subs.push(agents.await.zenoh("declare liveliness subscriber agents")?);
        let h = hub.clone();
        let plant = session.liveliness().declare_subscriber(keys.alive_plant());
        let plant = plant
            .history(true)
            .callback(move |s| h.on_plant_alive(s.kind() == SampleKind::Put));
        subs.push(plant.await.zenoh("declare liveliness subscriber plant")?);
        Ok(Self(subs))
    }

    /// Undeclares every subscriber (before the session closes).
    pub async fn undeclare(self) -> Result<(), RuntimeError> {
        for s in self.0 {
            s.undeclare().await.zenoh("undeclare a subscriber")?;
        }
        Ok(())
    }
}
