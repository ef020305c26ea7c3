//! The zenoh configuration shared by every process (ZENOH.md has the measurements
//! behind each value).
//!
//! Precedence: zenoh defaults < `--config FILE` < the settings below < explicit
//! `listen` / `connect` endpoints. Every process is a **peer** (peers never relay in
//! zenoh 1.10, so "who I heard from" is "who I have a direct session with").

use std::path::PathBuf;

use thiserror::Error;

/// Network options of one process.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetOptions {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to dial. One dialer per edge: of two agents only the lower id dials.
    pub connect: Vec<String>,
    /// Multicast + gossip scouting (compose); off for tests and explicit endpoints.
    pub scouting: bool,
    /// Optional zenoh JSON5 config file, applied before these settings.
    pub config_file: Option<PathBuf>,
    /// Link lease, the failure-detection time.
    pub lease_ms: u64,
}

impl Default for NetOptions {
    fn default() -> Self {
        Self {
            listen: Vec::new(),
            connect: Vec::new(),
            scouting: false,
            config_file: None,
            lease_ms: 1000,
        }
    }
}

/// A configuration zenoh refused.
#[derive(Debug, Error)]
#[error("zenoh config {key}: {reason}")]
pub struct NetError {
    key: String,
    reason: String,
}

fn set(c: &mut zenoh::Config, key: &str, json5: &str) -> Result<(), NetError> {
    c.insert_json5(key, json5).map_err(|e| NetError {
        key: key.to_owned(),
        reason: e.to_string(),
    })
}

fn endpoints(list: &[String]) -> String {
    let quoted: Vec<String> = list.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// Builds the zenoh config of one process.
pub fn zenoh_config(opts: &NetOptions) -> Result<zenoh::Config, NetError> {
    let mut c = match &opts.config_file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| NetError {
            key: path.display().to_string(),
            reason: e.to_string(),
        })?,
        None => zenoh::Config::default(),
    };
    set(&mut c, "mode", r#""peer""#)?;
    // One lease everywhere: each side times out on the remote's announced lease.
    set(
        &mut c,
        "transport/link/tx/lease",
        &opts.lease_ms.to_string(),
    )?;
    set(&mut c, "transport/link/tx/keep_alive", "4")?;
    // Default 10 s, and connects are serialised: one dead peer would stall the others.
    set(&mut c, "transport/unicast/open_timeout", "1000")?;
    set(&mut c, "transport/unicast/accept_timeout", "1000")?;
    set(
        &mut c,
        "connect/retry",
        "{period_init_ms: 100, period_max_ms: 500, period_increase_factor: 2}",
    )?;
    // Per-round messages are express and droppable (a cut link must not stall the sender),
    // so each takes a batch of its link's queue. zenoh's defaults (2 batches, drop after
    // waiting 1 ms for one) dropped a plant or agent message when the sender's TX thread
    // was starved for over a millisecond (CI: one missing action in a fault-free run while
    // the machine was busy, costing a full action deadline). 16 batches (the maximum,
    // allocated lazily) and 20 ms keep a busy host lossless; a cut link still drops after
    // 20 ms per message until its lease expires.
    set(&mut c, "transport/link/tx/queue/size/data", "16")?;
    set(
        &mut c,
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        "20000",
    )?;
    // Nothing legitimate is near this size; the 1 GiB default invites memory exhaustion.
    set(&mut c, "transport/link/rx/max_message_size", "1048576")?;
    set(
        &mut c,
        "scouting/multicast/enabled",
        if opts.scouting { "true" } else { "false" },
    )?;
    // Do not hold `open` for scouting: sessions come up at once, neighbours connect
    // in the background, and readiness is tracked with liveliness tokens instead.
    set(&mut c, "open/return_conditions/connect_scouted", "false")?;
    if opts.scouting {
        // Only one side of each pair dials (mutual dialing + a cut stalls unrelated peers).
        set(
            &mut c,
            "scouting/multicast/autoconnect_strategy",
            r#"{peer: {to_router: "always", to_peer: "greater-zid"}}"#,
        )?;
        set(
            &mut c,
            "scouting/gossip/autoconnect_strategy",
            r#"{peer: {to_router: "always", to_peer: "greater-zid"}}"#,
        )?;
    } else {
        // Gossip stays on (zenoh warns without it) but connects to nobody: endpoints are explicit.
        set(
            &mut c,
            "scouting/gossip/autoconnect",
            "{router: [], peer: []}",
        )?;
    }
    if !opts.listen.is_empty() {
        set(&mut c, "listen/endpoints", &endpoints(&opts.listen))?;
    }
    if !opts.connect.is_empty() {
        set(&mut c, "connect/endpoints", &endpoints(&opts.connect))?;
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builds_a_peer_config_and_refuses_bad_endpoints() {
        let ok = NetOptions {
            listen: vec!["tcp/127.0.0.1:0".into()],
            ..NetOptions::default()
        };
        let c = zenoh_config(&ok).unwrap();
        let text = format!("{c}");
        assert!(text.contains("\"peer\""), "{text}");
        let bad = NetOptions {
            connect: vec!["nonsense".into()],
            ..NetOptions::default()
        };
        assert!(zenoh_config(&bad).is_err());
    }
}

/// Why no run spec could be fetched.
#[derive(Debug, Error)]
pub enum SpecError {
    /// Zenoh refused the query.
    #[error("zenoh: cannot query the run spec")]
    Zenoh(#[source] zenoh::Error),
    /// A reply that is not a valid run spec of this protocol version for this run.
    #[error("run spec: {0}")]
    Invalid(#[from] crate::BadSpec),
    /// Nobody answered in time.
    #[error("no plant answered on {key} within {timeout:?}")]
    Timeout {
        /// The spec key asked.
        key: String,
        /// How long it was asked.
        timeout: std::time::Duration,
    },
}

/// Fetches the run spec from the plant's queryable, retrying until `timeout`. The first
/// reply goes through [`crate::decode_spec`]: a refused spec ends the wait at once (a
/// plant of another version or run will not change its mind).
pub async fn fetch_spec(
    session: &zenoh::Session,
    keys: &crate::Keys,
    timeout: std::time::Duration,
) -> Result<crate::RunSpec, SpecError> {
    use std::time::{Duration, Instant};
    let started = Instant::now();
    let run = keys
        .prefix()
        .strip_prefix("netmarl/")
        .expect("keys are under netmarl/");
    loop {
        let replies = session
            .get(keys.spec())
            .timeout(Duration::from_millis(500))
            .await
            .map_err(SpecError::Zenoh)?;
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                return Ok(crate::decode_spec(&sample.payload().to_bytes(), run)?);
            }
        }
        if started.elapsed() > timeout {
            return Err(SpecError::Timeout {
                key: keys.spec(),
                timeout,
            });
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}
