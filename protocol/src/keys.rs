//! Key expressions. Everything of run `R` lives under `netmarl/R/`:
//!
//! | key | who publishes | what |
//! |---|---|---|
//! | `spec` | plant (queryable) | [`crate::RunSpec`] |
//! | `plant` | plant | [`crate::PlantMsg`]: prompts and observations |
//! | `reward/<i>` | plant | agent i's private [`crate::RewardMsg`] |
//! | `action/<i>` | agent i | [`crate::ActionMsg`] |
//! | `gossip/<from>/<to>` | agent `from` | [`crate::GossipMsg`], addressed per edge so a receiver decodes only its neighbours' vectors |
//! | `alive/plant`, `alive/agent/<i>` | each process | liveliness tokens (presence) |
//! | `ready/agent/<i>` | agent i | liveliness token: it sees every other agent |
//! | `state/<i>` | agent i (queryable) | its full state, JSON |
//! | `telemetry/<i>` | agent i | [`crate::wire::TelemetryMsg`] after every round (for dashboards) |
//! | `status/plant` | plant | [`crate::wire::PlantStatusMsg`] after every round (for dashboards) |
//! | `control` | plant (queryable) | [`crate::wire::ControlRequest`] → [`crate::wire::ControlReply`]: pause / resume |
//!
//! The sender's id is in the key; decoders check it against the payload.

use thiserror::Error;

/// The key-expression layout of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

/// A run id that cannot be used in a key expression.
#[derive(Debug, Error, PartialEq, Eq)]
#[error("run id {0:?} must be 1-64 characters of [A-Za-z0-9_-]")]
pub struct BadRunId(pub String);

impl Keys {
    /// The layout of run `run`.
    pub fn new(run: &str) -> Result<Self, BadRunId> {
        let ok = !run.is_empty()
            && run.len() <= 64
            && run
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !ok {
            return Err(BadRunId(run.to_owned()));
        }
        Ok(Self {
            prefix: format!("netmarl/{run}"),
        })
    }

    /// `netmarl/<run>`.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
    /// The run spec queryable.
    pub fn spec(&self) -> String {
        format!("{}/spec", self.prefix)
    }
    /// Plant prompts and observations.
    pub fn plant(&self) -> String {
        format!("{}/plant", self.prefix)
    }
    /// Agent i's private reward.
    pub fn reward(&self, i: usize) -> String {
        format!("{}/reward/{i}", self.prefix)
    }
    /// Agent i's action.
    pub fn action(&self, i: usize) -> String {
        format!("{}/action/{i}", self.prefix)
    }
    /// Every agent's action.
    pub fn actions(&self) -> String {
        format!("{}/action/*", self.prefix)
    }
    /// Gossip from `from` addressed to `to`.
    pub fn gossip(&self, from: usize, to: usize) -> String {
        format!("{}/gossip/{from}/{to}", self.prefix)
    }
    /// Every gossip message addressed to `to`.
    pub fn gossip_to(&self, to: usize) -> String {
        format!("{}/gossip/*/{to}", self.prefix)
    }
    /// The plant's liveliness token.
    pub fn alive_plant(&self) -> String {
        format!("{}/alive/plant", self.prefix)
    }
    /// Agent i's liveliness token.
    pub fn alive_agent(&self, i: usize) -> String {
        format!("{}/alive/agent/{i}", self.prefix)
    }
    /// Every agent's liveliness token.
    pub fn alive_agents(&self) -> String {
        format!("{}/alive/agent/*", self.prefix)
    }
    /// Agent i's readiness token (it sees every other agent of the run).
    pub fn ready_agent(&self, i: usize) -> String {
        format!("{}/ready/agent/{i}", self.prefix)
    }
    /// Every agent's readiness token.
    pub fn ready_agents(&self) -> String {
        format!("{}/ready/agent/*", self.prefix)
    }
    /// Agent i's per-round telemetry.
    pub fn telemetry(&self, i: usize) -> String {
        format!("{}/telemetry/{i}", self.prefix)
    }
    /// Every agent's telemetry.
    pub fn telemetries(&self) -> String {
        format!("{}/telemetry/*", self.prefix)
    }
    /// The plant's per-round status (round, state, averaged reward).
    pub fn plant_status(&self) -> String {
        format!("{}/status/plant", self.prefix)
    }
    /// The plant's control queryable (pause / resume).
    pub fn control(&self) -> String {
        format!("{}/control", self.prefix)
    }
    /// Every agent's state queryable.
    pub fn states(&self) -> String {
        format!("{}/state/*", self.prefix)
    }
    /// Agent i's state queryable.
    pub fn state(&self, i: usize) -> String {
        format!("{}/state/{i}", self.prefix)
    }

    fn tail<'a>(&self, key: &'a str, kind: &str) -> Option<&'a str> {
        key.strip_prefix(self.prefix.as_str())?
            .strip_prefix('/')?
            .strip_prefix(kind)?
            .strip_prefix('/')
    }

    /// The agent id of `<prefix>/<kind>/<i>` keys (`action`, `reward`, `alive/agent`, `state`).
    pub fn parse_agent(&self, kind: &str, key: &str) -> Option<usize> {
        let id = self.tail(key, kind)?;
        if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) || id.len() > 6 {
            return None;
        }
        id.parse().ok()
    }

    /// `(from, to)` of a gossip key.
    pub fn parse_gossip(&self, key: &str) -> Option<(usize, usize)> {
        let rest = self.tail(key, "gossip")?;
        let (from, to) = rest.split_once('/')?;
        let num = |s: &str| {
            if !s.is_empty() && s.len() <= 6 && s.bytes().all(|b| b.is_ascii_digit()) {
                s.parse().ok()
            } else {
                None
            }
        };
        Some((num(from)?, num(to)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_refuse_garbage() {
        let k = Keys::new("run-1").unwrap();
        assert_eq!(k.gossip(3, 7), "netmarl/run-1/gossip/3/7");
        assert_eq!(k.parse_gossip(&k.gossip(3, 7)), Some((3, 7)));
        assert_eq!(k.parse_agent("action", &k.action(12)), Some(12));
        assert_eq!(k.parse_agent("alive/agent", &k.alive_agent(4)), Some(4));
        assert_eq!(k.parse_agent("action", "netmarl/run-1/action/x"), None);
        assert_eq!(k.parse_agent("action", "netmarl/other/action/1"), None);
        assert_eq!(k.parse_gossip("netmarl/run-1/gossip/3"), None);
        assert_eq!(k.parse_gossip("netmarl/run-1/gossip/3/-1"), None);
        assert!(Keys::new("a/b").is_err());
        assert!(Keys::new("").is_err());
        assert!(Keys::new("*").is_err());
    }
}
