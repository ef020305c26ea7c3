//! The plant's zenoh declarations: what it serves (spec, control), what it announces
//! (its liveliness token), what it listens to (liveliness, readiness, actions) and what
//! it publishes. Callbacks only decode and queue [`Event`]s; the core decides.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use protocol::zenoh::pubsub::{Publisher, Subscriber};
use protocol::zenoh::query::{Query, Queryable};
use protocol::zenoh::sample::SampleKind;
use protocol::zenoh::{self, Wait, liveliness::LivelinessToken};
use protocol::{Keys, RunSpec, Window, wire};
use runtime::events::EventSender;
use runtime::{RuntimeError, ZenohResult};
use tracing::warn;

use crate::core::Event;
use crate::http::PlantStatus;

/// Control queries waiting for the core's answer, at most this many.
pub(crate) const PENDING_QUERIES: usize = 64;

/// The window the callback decodes actions with: every round. The core owns the round
/// window (stale and future are decided there, on the round it is collecting).
const ANY_ROUND: Window = Window {
    now: 0,
    behind: 0,
    ahead: u64::MAX,
};

/// Control queries handed to the core as [`Event::Control`] and not answered yet.
/// Bounded: a full map drops its oldest query (dropping a zenoh query ends it without a
/// reply; its requester times out), which also covers a request whose event a full
/// queue dropped.
#[derive(Default)]
pub(crate) struct Pending {
    queries: Mutex<(u64, BTreeMap<u64, Query>)>,
}

impl Pending {
    fn insert(&self, q: Query) -> u64 {
        let mut g = self.queries.lock().expect("pending lock");
        let (next, map) = &mut *g;
        let id = *next;
        *next += 1;
        if map.len() >= PENDING_QUERIES {
            map.pop_first();
        }
        map.insert(id, q);
        id
    }

    /// The query `id`, if it is still pending.
    pub(crate) fn take(&self, id: u64) -> Option<Query> {
        self.queries.lock().expect("pending lock").1.remove(&id)
    }

    /// Ends every pending query (before the control queryable goes).
    pub(crate) fn clear(&self) {
        self.queries.lock().expect("pending lock").1.clear();
    }
}

/// The plant's publishers, declared once (zenoh then resolves each key and caches its
/// routes once, instead of on every put). Per-round ones are best-effort (the lossy lane,
/// `protocol::net`); the `Prompt`, which starts every agent's chain, is reliable.
pub(crate) struct Publishers {
    /// `Step` on the `plant` key, every round: best-effort.
    pub(crate) plant: Publisher<'static>,
    /// `Prompt` on the `plant` key, at a start: reliable.
    pub(crate) prompt: Publisher<'static>,
    pub(crate) status: Publisher<'static>,
    /// Agent i's reward publisher at index i.
    pub(crate) rewards: Vec<Publisher<'static>>,
}

impl Publishers {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        keys: &Keys,
        n: usize,
    ) -> Result<Self, RuntimeError> {
        let declare = |key: String| {
            session
                .declare_publisher(key)
                .congestion_control(zenoh::qos::CongestionControl::Drop)
                .reliability(zenoh::qos::Reliability::BestEffort)
                .express(true)
        };
        let plant = declare(keys.plant())
            .await
            .zenoh("declare publisher plant")?;
        // Reliable, and still never blocking the plant on a congested link: a Prompt
        // dropped after 20 ms of full queues costs one action deadline, as a lost Step.
        let prompt = session
            .declare_publisher(keys.plant())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .reliability(zenoh::qos::Reliability::Reliable)
            .express(true)
            .await
            .zenoh("declare publisher plant (prompt)")?;
        let status = declare(keys.plant_status())
            .await
            .zenoh("declare publisher plant status")?;
        let mut rewards = Vec::with_capacity(n);
        for i in 0..n {
            rewards.push(
                declare(keys.reward(i))
                    .await
                    .zenoh(format!("declare publisher reward {i}"))?,
            );
        }
        Ok(Self {
            plant,
            prompt,
            status,
            rewards,
        })
    }

    pub(crate) async fn undeclare(self) -> Result<(), RuntimeError> {
        self.plant
            .undeclare()
            .await
            .zenoh("undeclare publisher plant")?;
        self.prompt
            .undeclare()
            .await
            .zenoh("undeclare publisher plant (prompt)")?;
        self.status
            .undeclare()
            .await
            .zenoh("undeclare publisher plant status")?;
        for p in self.rewards {
            p.undeclare().await.zenoh("undeclare publisher reward")?;
        }
        Ok(())
    }
}

/// Everything the plant declares besides its publishers.
pub(crate) struct Declared {
    spec: Queryable<()>,
    control: Queryable<()>,
    token: LivelinessToken,
    alive: Subscriber<()>,
    ready: Subscriber<()>,
    actions: Subscriber<()>,
}

/// What the callbacks share with the runtime.
pub(crate) struct Wiring<'a> {
    pub(crate) session: &'a zenoh::Session,
    pub(crate) keys: &'a Keys,
    pub(crate) spec: &'a RunSpec,
    pub(crate) events: EventSender<Event>,
    pub(crate) status: Arc<PlantStatus>,
    pub(crate) pending: Arc<Pending>,
}

impl Declared {
    /// Declares, in order: the spec and control queryables, the plant's liveliness token,
    /// the agents' liveliness and readiness subscribers (with history) and the action
    /// subscriber.
    pub(crate) async fn declare(w: &Wiring<'_>) -> Result<Self, RuntimeError> {
        let spec = spec_queryable(w).await?;
        let control = control_queryable(w).await?;
        let token = w
            .session
            .liveliness()
            .declare_token(w.keys.alive_plant())
            .await
            .zenoh("declare the plant's liveliness token")?;
        let alive = track(w, w.keys.alive_agents(), "alive/agent", |agent, up| {
            Event::Alive { agent, up }
        })
        .await?;
        let ready = track(w, w.keys.ready_agents(), "ready/agent", |agent, up| {
            Event::Ready { agent, up }
        })
        .await?;
        let actions = action_subscriber(w).await?;
        Ok(Self {
            spec,
            control,
            token,
            alive,
            ready,
            actions,
        })
    }

    /// Undeclares subscribers, then queryables, then the token.
    pub(crate) async fn undeclare(self) -> Result<(), RuntimeError> {
        self.actions
            .undeclare()
            .await
            .zenoh("undeclare subscriber action")?;
        self.ready
            .undeclare()
            .await
            .zenoh("undeclare subscriber ready")?;
        self.alive
            .undeclare()
            .await
            .zenoh("undeclare subscriber alive")?;
        self.control
            .undeclare()
            .await
            .zenoh("undeclare queryable control")?;
        self.spec
            .undeclare()
            .await
            .zenoh("undeclare queryable spec")?;
        self.token
            .undeclare()
            .await
            .zenoh("undeclare the plant's liveliness token")
    }
}

async fn spec_queryable(w: &Wiring<'_>) -> Result<Queryable<()>, RuntimeError> {
    let spec_json = serde_json::to_vec(w.spec).expect("spec serialises");
    let key = w.keys.spec();
    let reply_key = key.clone();
    w.session
        .declare_queryable(key)
        .callback(move |q| {
            if let Err(e) = q.reply(reply_key.clone(), spec_json.clone()).wait() {
                warn!("spec reply failed: {e}");
            }
        })
        .await
        .zenoh("declare queryable spec")
}

async fn control_queryable(w: &Wiring<'_>) -> Result<Queryable<()>, RuntimeError> {
    let events = w.events.clone();
    let status = w.status.clone();
    let pending = w.pending.clone();
    w.session
        .declare_queryable(w.keys.control())
        .callback(move |q| {
            let bytes = q
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            match wire::decode_control(&bytes) {
                Ok(req) => {
                    let id = pending.insert(q);
                    events.send(Event::Control {
                        id,
                        command: req.command,
                    });
                }
                Err(r) => {
                    status.rejects.count(r);
                    if let Err(e) = q.reply_err(r.to_string()).wait() {
                        warn!("control reply failed: {e}");
                    }
                }
            }
        })
        .await
        .zenoh("declare queryable control")
}

/// Turns the liveliness tokens under `key` into events (`make(agent, present)`).
async fn track(
    w: &Wiring<'_>,
    key: String,
    kind: &'static str,
    make: fn(usize, bool) -> Event,
) -> Result<Subscriber<()>, RuntimeError> {
    let events = w.events.clone();
    let keys = w.keys.clone();
    w.session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .callback(move |sample| {
            if let Some(j) = keys.parse_agent(kind, sample.key_expr().as_str()) {
                events.send(make(j, sample.kind() == SampleKind::Put));
            }
        })
        .await
        .zenoh(format!("declare liveliness subscriber {kind}"))
}

async fn action_subscriber(w: &Wiring<'_>) -> Result<Subscriber<()>, RuntimeError> {
    let events = w.events.clone();
    let status = w.status.clone();
    let keys = w.keys.clone();
    let n = w.spec.config.n;
    w.session
        .declare_subscriber(w.keys.actions())
        .callback(move |sample| {
            let Some(agent) = keys.parse_agent("action", sample.key_expr().as_str()) else {
                return;
            };
            match wire::decode_action(&sample.payload().to_bytes(), agent, n, ANY_ROUND) {
                Ok(msg) => events.send(Event::Action(msg)),
                Err(r) => {
                    let c = status.rejects.count(r);
                    if c.is_power_of_two() {
                        warn!(reason = r.as_str(), count = c, "rejected action: {r}");
                    }
                }
            }
        })
        .await
        .zenoh("declare subscriber action")
}
