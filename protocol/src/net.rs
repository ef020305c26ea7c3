//! The zenoh configuration shared by every process; the comment at each value says what
//! was measured here that chose it.
//!
//! Precedence: zenoh defaults < `--config FILE` < the settings below < explicit
//! `listen` / `connect` endpoints. The plant, the agents and the dashboard are **peers**
//! (peers never relay in zenoh 1.10: without a router, "who I heard from" is "who I have
//! a direct session with"); `netmarl router` is a zenoh **router** ([`router_config`]),
//! which forwards between the peers of its site and the other routers (not between two
//! of its own peers), so a message heard from another site has crossed the routers:
//! heard is still heard.
//!
//! **The lossy lane** ([`NetOptions::lossy_lane`], off by default: zenoh 1.10's UDP
//! listener can stop reading for good after a process stall; ARCHITECTURE.md, "What
//! rides which link"): every session to a peer also gets a best-effort link, and the
//! per-round publishers (declared best-effort by the daemons) ride it, while
//! declarations, liveliness, queries and the plant's `Prompt` stay on the reliable link
//! (zenoh picks a link by each message's reliability). A lost per-round message is then a
//! missing message, which the round's deadlines already cover, instead of a TCP
//! retransmission that holds later messages of the link back. [`lane_endpoints`] derives
//! the companions, so users configure nothing:
//!
//! | endpoint | with the lane |
//! |---|---|
//! | `tcp/H:P` (P ≠ 0) | also `udp/H:P`: same port number (UDP and TCP ports are separate), same `#config` (`bind=…` included), no `?metadata`; `transport/unicast/max_links` 2 |
//! | `quic/…` | `quic/…?mixed_rel=auto`: the QUIC connection also carries unreliable datagrams (zenoh's "mixed reliability" companion), same TLS session, certificates, password and ACL; no extra port |
//! | `tcp/H:0` | unchanged: the OS picks the TCP port, so no peer could derive the UDP one |
//! | anything else | unchanged |

use std::path::PathBuf;

use thiserror::Error;

/// Network options of one process.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetOptions {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to dial. One dialer per edge: of two agents only the lower id dials.
    pub connect: Vec<String>,
    /// How a process finds peers beyond the endpoints it dials.
    pub discovery: Discovery,
    /// Optional zenoh JSON5 config file, applied before these settings.
    pub config_file: Option<PathBuf>,
    /// Link lease, the failure-detection time.
    pub lease_ms: u64,
    /// A best-effort companion link beside every reliable one ([`lane_endpoints`]);
    /// off: every message rides the reliable link, as before the lane existed.
    pub lossy_lane: bool,
}

impl Default for NetOptions {
    fn default() -> Self {
        Self {
            listen: Vec::new(),
            connect: Vec::new(),
            discovery: Discovery::Off,
            config_file: None,
            lease_ms: 1000,
            lossy_lane: false,
        }
    }
}

/// The endpoints a process listens on or dials for `list`: with `lossy_lane`, each
/// endpoint with its best-effort companion (see the module doc), duplicates removed;
/// without, `list` itself. The port preflight checks what this returns.
pub fn lane_endpoints(list: &[String], lossy_lane: bool) -> Vec<String> {
    let mut out: Vec<String> = Vec::with_capacity(2 * list.len());
    let mut push = |e: String| {
        if !out.contains(&e) {
            out.push(e);
        }
    };
    for e in list {
        if !lossy_lane {
            push(e.clone());
            continue;
        }
        match companion(e) {
            Companion::Udp(udp) => {
                push(e.clone());
                push(udp);
            }
            Companion::Replace(mixed) => push(mixed),
            Companion::None => push(e.clone()),
        }
    }
    out
}

/// What the lane does with one endpoint.
enum Companion {
    /// Keep the endpoint and add this best-effort one.
    Udp(String),
    /// Use this one instead (the same link, carrying both reliabilities).
    Replace(String),
    /// Leave it alone.
    None,
}

fn companion(endpoint: &str) -> Companion {
    let (locator, config) = match endpoint.split_once('#') {
        Some((l, c)) => (l, Some(c)),
        None => (endpoint, None),
    };
    let (address, metadata) = match locator.split_once('?') {
        Some((a, m)) => (a, Some(m)),
        None => (locator, None),
    };
    let Some((proto, addr)) = address.split_once('/') else {
        return Companion::None;
    };
    match proto {
        "tcp" => {
            let port = addr
                .rsplit_once(':')
                .and_then(|(_, p)| p.parse::<u16>().ok());
            if port.is_none_or(|p| p == 0) {
                return Companion::None;
            }
            let config = config.map(|c| format!("#{c}")).unwrap_or_default();
            Companion::Udp(format!("udp/{addr}{config}"))
        }
        "quic" => {
            let has = metadata.is_some_and(|m| m.split(';').any(|kv| kv.starts_with("mixed_rel=")));
            if has {
                return Companion::None;
            }
            let metadata = match metadata {
                Some(m) if !m.is_empty() => format!("?{m};mixed_rel=auto"),
                _ => "?mixed_rel=auto".to_owned(),
            };
            let config = config.map(|c| format!("#{c}")).unwrap_or_default();
            Companion::Replace(format!("{address}{metadata}{config}"))
        }
        _ => Companion::None,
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

/// Builds the zenoh config of one process (a peer: plant, agent, dashboard).
pub fn zenoh_config(opts: &NetOptions) -> Result<zenoh::Config, NetError> {
    config(opts, "peer")
}

/// Builds the config of `netmarl router`: a zenoh **router**, the one kind of node that
/// forwards other nodes' messages. Same lease, queues and endpoints as a peer; it never
/// dials a node it only heard of through gossip (`scouting/gossip/autoconnect` of a router
/// is empty by zenoh's default and stays so), so the routers of two sites meet only
/// through their explicit `connect` endpoints, while the peers dialing one router learn
/// each other's locators from it when they run with discovery.
pub fn router_config(opts: &NetOptions) -> Result<zenoh::Config, NetError> {
    config(opts, "router")
}

fn config(opts: &NetOptions, mode: &str) -> Result<zenoh::Config, NetError> {
    let mut c = match &opts.config_file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| NetError {
            key: path.display().to_string(),
            reason: e.to_string(),
        })?,
        None => zenoh::Config::default(),
    };
    set(&mut c, "mode", &format!("{mode:?}"))?;
    transport(&mut c, opts.lease_ms)?;
    scouting(&mut c, opts.discovery)?;
    links(&mut c, opts)?;
    Ok(c)
}

/// Lease, timeouts, retry and queues: how a link is kept, and what a busy or cut one does.
fn transport(c: &mut zenoh::Config, lease_ms: u64) -> Result<(), NetError> {
    // One lease everywhere: each side times out on the remote's announced lease.
    set(c, "transport/link/tx/lease", &lease_ms.to_string())?;
    set(c, "transport/link/tx/keep_alive", "4")?;
    // Default 10 s, and connects are serialised: one dead peer would stall the others.
    set(c, "transport/unicast/open_timeout", "1000")?;
    set(c, "transport/unicast/accept_timeout", "1000")?;
    set(
        c,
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
    set(c, "transport/link/tx/queue/size/data", "16")?;
    set(
        c,
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        "20000",
    )?;
    // A message that must not be dropped (declarations, liveliness, queries) waits this
    // long for room on its link before zenoh closes the link: a lease, like any other sign
    // of a dead link. zenoh's 5 s default, measured on the two-site stack: with the WAN
    // cut, router-a's forwarding to router-b blocked for 5 s, stalling what router-a
    // relays for every other node too, and the plant saw site b gone only after 9.8 s.
    set(
        c,
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        &(lease_ms * 1000).to_string(),
    )?;
    // Nothing legitimate is near this size; the 1 GiB default invites memory exhaustion.
    set(c, "transport/link/rx/max_message_size", "1048576")
}

/// How a process finds its peers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Discovery {
    /// Only the endpoints it dials and those that dial it.
    #[default]
    Off,
    /// Also every peer its sessions tell it about (zenoh's gossip scouting): agents given
    /// one rendezvous locator (the plant's) learn each other's locators from it and
    /// connect directly. No multicast: nothing outside the rendezvous's peers is found.
    Gossip,
    /// Gossip, and multicast scouting on the LAN (no locator needed where multicast
    /// reaches: one docker bridge, not host loopback).
    Multicast,
}

/// Multicast and gossip scouting: with discovery on, each pair is dialed by one side only
/// (`greater-zid`); off, only the explicit endpoints.
fn scouting(c: &mut zenoh::Config, discovery: Discovery) -> Result<(), NetError> {
    let multicast = discovery == Discovery::Multicast;
    set(
        c,
        "scouting/multicast/enabled",
        if multicast { "true" } else { "false" },
    )?;
    // Do not hold `open` for scouting: sessions come up at once, neighbours connect
    // in the background, and readiness is tracked with liveliness tokens instead.
    set(c, "open/return_conditions/connect_scouted", "false")?;
    if discovery != Discovery::Off {
        // Only one side of each pair dials (mutual dialing + a cut stalls unrelated peers).
        set(
            c,
            "scouting/multicast/autoconnect_strategy",
            r#"{peer: {to_router: "always", to_peer: "greater-zid"}}"#,
        )?;
        set(
            c,
            "scouting/gossip/autoconnect_strategy",
            r#"{peer: {to_router: "always", to_peer: "greater-zid"}}"#,
        )?;
        // Peers learned by gossip are dialed, routers are not: a site's agents dial their
        // own router by its endpoint, and a router of another site that gossip names is
        // for that router to reach (zenoh's default would have every agent try it).
        set(
            c,
            "scouting/gossip/autoconnect",
            r#"{router: [], peer: ["peer"]}"#,
        )?;
    } else {
        // Gossip stays on (zenoh warns without it) but connects to nobody: endpoints are explicit.
        set(c, "scouting/gossip/autoconnect", "{router: [], peer: []}")?;
    }
    Ok(())
}

/// The endpoints to listen on and dial, each with its lossy-lane companion.
fn links(c: &mut zenoh::Config, opts: &NetOptions) -> Result<(), NetError> {
    let listen = lane_endpoints(&opts.listen, opts.lossy_lane);
    let connect = lane_endpoints(&opts.connect, opts.lossy_lane);
    if listen.iter().chain(&connect).any(|e| e.starts_with("udp/")) {
        // A TCP and a UDP link to the same peer. zenoh accepts one link per peer by
        // default and refuses the second as "max num of links reached".
        set(c, "transport/unicast/max_links", "2")?;
    }
    if !listen.is_empty() {
        set(c, "listen/endpoints", &endpoints(&listen))?;
    }
    if !connect.is_empty() {
        set(c, "connect/endpoints", &endpoints(&connect))?;
    }
    Ok(())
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

    #[test]
    fn discovery_sets_multicast_and_gossip_autoconnect() {
        let get = |d: Discovery, key: &str| {
            let c = zenoh_config(&NetOptions {
                discovery: d,
                ..NetOptions::default()
            })
            .unwrap();
            c.get_json(key).unwrap().replace(char::is_whitespace, "")
        };
        let multicast = "scouting/multicast/enabled";
        let gossip = "scouting/gossip/autoconnect";
        let strategy = "scouting/gossip/autoconnect_strategy";
        // Off: explicit endpoints only, gossip connects to nobody.
        assert_eq!(get(Discovery::Off, multicast), "false");
        assert!(get(Discovery::Off, gossip).contains("\"peer\":[]"));
        // Gossip: no multicast; peers learned through a session are dialed, by one side.
        assert_eq!(get(Discovery::Gossip, multicast), "false");
        assert!(get(Discovery::Gossip, gossip).contains("\"peer\":[\"peer\"]"));
        assert!(get(Discovery::Gossip, strategy).contains("greater-zid"));
        assert_eq!(get(Discovery::Multicast, multicast), "true");
        assert!(get(Discovery::Multicast, strategy).contains("greater-zid"));
    }

    #[test]
    fn a_router_config_is_a_router_that_dials_only_its_endpoints() {
        for discovery in [Discovery::Off, Discovery::Gossip] {
            let c = router_config(&NetOptions {
                listen: vec!["tcp/127.0.0.1:0".into()],
                connect: vec!["tcp/127.0.0.1:7447".into()],
                discovery,
                ..NetOptions::default()
            })
            .unwrap();
            let get = |key: &str| c.get_json(key).unwrap().replace(char::is_whitespace, "");
            assert_eq!(get("mode"), "\"router\"");
            assert!(get("connect/endpoints").contains("tcp/127.0.0.1:7447"));
            // A router learns the other sites' peers through gossip but never dials them.
            assert!(get("scouting/gossip/autoconnect").contains("\"router\":[]"));
            assert_eq!(get("transport/link/tx/lease"), "1000");
            // A link blocked for a lease is closed, like one whose lease expired.
            assert_eq!(
                get("transport/link/tx/queue/congestion_control/block/wait_before_close"),
                "1000000"
            );
        }
    }

    fn lane(list: &[&str]) -> Vec<String> {
        let list: Vec<String> = list.iter().map(|e| e.to_string()).collect();
        lane_endpoints(&list, true)
    }

    #[test]
    fn the_lane_adds_a_udp_companion_on_the_same_port_and_mixes_quic() {
        assert_eq!(
            lane(&["tcp/127.0.0.1:7447"]),
            ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7447"]
        );
        // The source address of a dialer stays; metadata (priorities, reliability) goes.
        assert_eq!(
            lane(&["tcp/127.0.0.1:7447?prio=1-7#bind=127.0.0.12:0"]),
            [
                "tcp/127.0.0.1:7447?prio=1-7#bind=127.0.0.12:0",
                "udp/127.0.0.1:7447#bind=127.0.0.12:0"
            ]
        );
        assert_eq!(
            lane(&["tcp/plant:7447", "tcp/[::1]:7448"]),
            [
                "tcp/plant:7447",
                "udp/plant:7447",
                "tcp/[::1]:7448",
                "udp/[::1]:7448"
            ]
        );
        // No derivable port, other protocols, an explicit companion listed twice.
        assert_eq!(lane(&["tcp/127.0.0.1:0"]), ["tcp/127.0.0.1:0"]);
        assert_eq!(lane(&["ws/127.0.0.1:80"]), ["ws/127.0.0.1:80"]);
        assert_eq!(
            lane(&["tcp/127.0.0.1:1", "udp/127.0.0.1:1"]),
            ["tcp/127.0.0.1:1", "udp/127.0.0.1:1"]
        );
        assert_eq!(
            lane(&[
                "quic/127.0.0.1:7447",
                "quic/h:1?multistream=0#bind=1.2.3.4:0"
            ]),
            [
                "quic/127.0.0.1:7447?mixed_rel=auto",
                "quic/h:1?multistream=0;mixed_rel=auto#bind=1.2.3.4:0"
            ]
        );
        assert_eq!(
            lane(&["quic/127.0.0.1:7447?mixed_rel=0"]),
            ["quic/127.0.0.1:7447?mixed_rel=0"]
        );
        let off = vec!["tcp/127.0.0.1:7447".to_owned()];
        assert_eq!(lane_endpoints(&off, false), off);
    }

    #[test]
    fn the_lane_sets_two_links_per_peer_only_when_there_is_a_udp_one() {
        let max_links = |opts: &NetOptions| {
            let c = zenoh_config(opts).unwrap();
            c.get_json("transport/unicast/max_links").unwrap()
        };
        let on = NetOptions {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            lossy_lane: true,
            ..NetOptions::default()
        };
        assert_eq!(max_links(&on), "2");
        let c = zenoh_config(&on).unwrap();
        let listen = c.get_json("listen/endpoints").unwrap();
        assert!(listen.contains("udp/127.0.0.1:7447"), "{listen}");
        let off = NetOptions {
            lossy_lane: false,
            ..on.clone()
        };
        assert_eq!(max_links(&off), "1");
        let quic = NetOptions {
            connect: vec!["quic/127.0.0.1:7447".into()],
            lossy_lane: true,
            ..NetOptions::default()
        };
        assert_eq!(max_links(&quic), "1");
        let c = zenoh_config(&quic).unwrap();
        let connect = c.get_json("connect/endpoints").unwrap();
        assert!(connect.contains("mixed_rel=auto"), "{connect}");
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
