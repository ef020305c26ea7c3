//! `GET /api/v1/agents/{id}` without REST load reaching the agents.
//!
//! Measured on main at N = 8, one live zenoh query per request cut the run to 27 % of its
//! rounds/s under 16 clients. So a request is answered, in order of preference:
//!
//! 1. from the picture, when the agent's newest state (from the poll or an earlier query)
//!    is at most [`MAX_STATE_AGE`] old;
//! 2. by joining the query already in flight for that agent (single flight: one lock per
//!    agent; whoever holds it asks, the others wait and take its answer, or its failure);
//! 3. by a new query, at most [`MAX_INFLIGHT_QUERIES`] at once over all agents.
//!
//! So each agent sees at most one query per [`MAX_STATE_AGE`] whatever the request rate.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{Mutex, Semaphore};

use crate::hub::{AgentState, Hub};
use crate::peers::{PeerError, Peers};

/// An agent's state up to this old is served without asking the agent again.
pub const MAX_STATE_AGE: Duration = Duration::from_millis(250);
/// State queries in flight at once, over all agents.
pub const MAX_INFLIGHT_QUERIES: usize = 4;

/// An answer and its age.
#[derive(Clone, Debug)]
pub struct Served {
    /// The agent's state.
    pub state: Arc<AgentState>,
    /// Time since the agent answered.
    pub age: Duration,
}

/// What happened to the requests so far (for `/metrics` and tests).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct QueryTotals {
    /// Requests for an agent's state.
    pub requests: u64,
    /// Requests served from the picture without waiting.
    pub from_picture: u64,
    /// Requests that waited for a query already in flight for the same agent.
    pub joined: u64,
    /// Queries sent to agents.
    pub queries: u64,
    /// Queries that got no usable answer.
    pub failed: u64,
}

/// [`QueryTotals`] as they are counted, lock-free.
#[derive(Debug, Default)]
struct Counts([AtomicU64; 5]);

/// Indices into [`Counts`].
#[derive(Clone, Copy)]
enum Count {
    Requests,
    FromPicture,
    Joined,
    Queries,
    Failed,
}

impl Counts {
    fn inc(&self, c: Count) {
        self.0[c as usize].fetch_add(1, Ordering::Relaxed);
    }
    fn totals(&self) -> QueryTotals {
        let get = |c: Count| self.0[c as usize].load(Ordering::Relaxed);
        QueryTotals {
            requests: get(Count::Requests),
            from_picture: get(Count::FromPicture),
            joined: get(Count::Joined),
            queries: get(Count::Queries),
            failed: get(Count::Failed),
        }
    }
}

/// The last failed query of one agent and when it failed: waiters share it instead of
/// each waiting out a timeout of its own.
type LastFailure = Option<(PeerError, Instant)>;

/// The state-query machinery of one dashboard.
pub struct StateQueries {
    /// Where states come from.
    peers: Arc<dyn Peers>,
    /// How old a served state may be.
    max_age: Duration,
    /// One lock per agent: held by the request that asks.
    agents: Vec<Mutex<LastFailure>>,
    /// The bound on queries in flight.
    permits: Semaphore,
    /// What happened.
    counts: Counts,
}

impl StateQueries {
    /// Queries of `n` agents through `peers`, serving states up to [`MAX_STATE_AGE`] old.
    pub fn new(n: usize, peers: Arc<dyn Peers>) -> Self {
        Self {
            peers,
            max_age: MAX_STATE_AGE,
            agents: (0..n).map(|_| Mutex::new(None)).collect(),
            permits: Semaphore::new(MAX_INFLIGHT_QUERIES),
            counts: Counts::default(),
        }
    }

    /// The same, with another bound on the age (tests: zero, or an hour).
    pub fn with_max_age(mut self, max_age: Duration) -> Self {
        self.max_age = max_age;
        self
    }

    /// What happened so far.
    pub fn totals(&self) -> QueryTotals {
        self.counts.totals()
    }

    /// How old a served state may be.
    pub fn max_age(&self) -> Duration {
        self.max_age
    }

    fn fresh(&self, hub: &Hub, i: usize) -> Option<Served> {
        let (state, age) = hub.state(i)?;
        (age < self.max_age).then_some(Served { state, age })
    }

    /// Agent `i`'s state (`i < n`), at most `max_age` old.
    pub async fn get(&self, hub: &Hub, i: usize) -> Result<Served, PeerError> {
        self.counts.inc(Count::Requests);
        if let Some(s) = self.fresh(hub, i) {
            self.counts.inc(Count::FromPicture);
            return Ok(s);
        }
        let slot = &self.agents[i];
        let mut last_failure = match slot.try_lock() {
            Ok(guard) => guard,
            Err(_) => {
                self.counts.inc(Count::Joined);
                slot.lock().await
            }
        };
        // The query this request waited for may have answered, or failed, just now.
        if let Some(s) = self.fresh(hub, i) {
            return Ok(s);
        }
        if let Some((e, at)) = &*last_failure
            && at.elapsed() < self.max_age
        {
            return Err(e.clone());
        }
        let _permit = self.permits.acquire().await.expect("never closed");
        self.counts.inc(Count::Queries);
        match self.peers.state(i).await {
            Ok(view) => {
                *last_failure = None;
                Ok(Served {
                    state: hub.on_state(view),
                    age: Duration::ZERO,
                })
            }
            Err(e) => {
                self.counts.inc(Count::Failed);
                *last_failure = Some((e.clone(), Instant::now()));
                Err(e)
            }
        }
    }
}
