//! The dashboard's axum state, [`AppState`]: the live picture ([`Hub`], no I/O) and the
//! I/O handles ([`Io`]: history, token, peers and the state-query machinery). It sits
//! apart from the routes (`api.rs`) and `/metrics` (`metrics.rs`), which both read it.

use std::sync::Arc;
use std::time::Duration;

use crate::db::History;
use crate::hub::Hub;
use crate::peers::Peers;
use crate::states::StateQueries;

/// The dashboard's I/O handles: what the handlers reach outside the picture.
pub struct Io {
    /// The history database (none: `/api/v1/history` answers 503).
    pub(crate) history: Option<History>,
    /// The bearer token of the mutating endpoints (none: they answer 401).
    pub(crate) token: Option<String>,
    /// The run's peers (zenoh, or a test's fake).
    pub(crate) peers: Arc<dyn Peers>,
    /// Single-flight, age-bounded agent state queries over `peers`.
    pub(crate) states: StateQueries,
}

impl Io {
    /// The handles of a run with `n` agents.
    pub fn new(
        n: usize,
        peers: Arc<dyn Peers>,
        history: Option<History>,
        token: Option<String>,
    ) -> Self {
        Self {
            history,
            token: token.filter(|t| !t.is_empty()),
            states: StateQueries::new(n, peers.clone()),
            peers,
        }
    }

    /// The same, serving agent states up to `max_age` old (tests: zero, or an hour).
    pub fn with_max_state_age(mut self, max_age: Duration) -> Self {
        self.states = self.states.with_max_age(max_age);
        self
    }

    /// The history database, if any.
    pub fn history(&self) -> Option<&History> {
        self.history.as_ref()
    }

    /// The state-query machinery.
    pub fn states(&self) -> &StateQueries {
        &self.states
    }
}

/// The axum state: the picture and the I/O handles.
#[derive(Clone)]
pub struct AppState {
    /// The live picture.
    pub hub: Arc<Hub>,
    /// The I/O handles.
    pub io: Arc<Io>,
}

impl AppState {
    /// The state of `hub` served with `io`.
    pub fn new(hub: Arc<Hub>, io: Io) -> Self {
        Self {
            hub,
            io: Arc::new(io),
        }
    }
}
