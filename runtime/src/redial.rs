//! Dialing a gossip-found peer again after its session was lost.
//!
//! zenoh 1.10 dials a peer it learns through gossip once, when a link-state message naming
//! it arrives, and the public API cannot ask for a dial once a session is open. So when a
//! pair of agents that found each other through the plant loses its session (a cut link,
//! a lease expired) while both keep their session to the plant, nothing new is gossiped
//! and the pair stays apart for good. This module closes that gap from outside zenoh:
//!
//! - [`Redial`], a pure state machine on time passed in: fed the session's links once a
//!   lease, it remembers, for every peer this process dialed itself, the listeners it
//!   reached, and says which remembered peers have no session any more and should be
//!   dialed again;
//! - [`run`], the loop around it: reads `session.info().links()`, dials through the
//!   runtime's `connect_peer` (zenoh's own dial, bounded by the 1 s open timeout), one
//!   attempt in flight per peer.
//!
//! Only the side that dialed re-dials. With `greater-zid` autoconnect that is the greater
//! zid, so a pair is never dialed from both ends (a mutual dial with a lease expiring on
//! one side only can leave a session split: zenoh issue #2806). Endpoints from
//! `connect/endpoints` are left alone: zenoh retries those itself.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::time::Duration;

/// How long a peer without a session is dialed again before it is forgotten.
pub const FORGET_AFTER: Duration = Duration::from_secs(600);
/// At most this many peers are remembered (the least recently seen go first).
pub const MAX_PEERS: usize = 4096;
/// At most this many listeners are remembered per peer (a TCP link and its lossy lane).
pub const MAX_LISTENERS: usize = 4;

/// A locator without zenoh's `?metadata` and `#config` parts, for comparing the ends of a
/// link with configured endpoints and listeners.
pub fn bare(locator: &str) -> &str {
    locator.split(['?', '#']).next().unwrap_or(locator)
}

/// One link of the session: the peer's id, this process's end, the peer's end.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LinkSeen<K> {
    /// The peer.
    pub peer: K,
    /// This process's end (one of its listeners when the peer dialed).
    pub src: String,
    /// The peer's end (one of its listeners when this process dialed).
    pub dst: String,
}

#[derive(Debug)]
struct Remembered {
    listeners: Vec<String>,
    last_seen: Duration,
    dialing: bool,
}

/// Which gossip-found peers to dial again: pure, bounded, on time passed in.
#[derive(Debug)]
pub struct Redial<K> {
    peers: BTreeMap<K, Remembered>,
    configured: HashSet<String>,
    forget_after: Duration,
    cap: usize,
}

impl<K: Ord + Clone> Redial<K> {
    /// `configured`: the `connect/endpoints` zenoh retries itself; `forget_after` and
    /// `cap` bound what is remembered.
    pub fn new(configured: &[String], forget_after: Duration, cap: usize) -> Self {
        Self {
            peers: BTreeMap::new(),
            configured: configured.iter().map(|e| bare(e).to_owned()).collect(),
            forget_after,
            cap: cap.max(1),
        }
    }

    /// One look at the session at time `now`: `ours` are this process's listeners,
    /// `links` every link it has. Returns the peers to dial, each with the listeners it
    /// was reached on, in peer order; each stays marked as being dialed until
    /// [`Self::dialed`].
    pub fn look(
        &mut self,
        now: Duration,
        ours: &[String],
        links: &[LinkSeen<K>],
    ) -> Vec<(K, Vec<String>)> {
        let ours: HashSet<&str> = ours.iter().map(|l| bare(l)).collect();
        let connected: BTreeSet<&K> = links.iter().map(|l| &l.peer).collect();
        for link in links {
            if ours.contains(bare(&link.src)) || self.configured.contains(bare(&link.dst)) {
                continue; // the peer dialed us, or zenoh retries this endpoint itself
            }
            let p = self
                .peers
                .entry(link.peer.clone())
                .or_insert_with(|| Remembered {
                    listeners: Vec::new(),
                    last_seen: now,
                    dialing: false,
                });
            if !p.listeners.contains(&link.dst) && p.listeners.len() < MAX_LISTENERS {
                p.listeners.push(link.dst.clone());
            }
        }
        // An address another peer now answers on (a restart under a new id) is not the
        // remembered peer's any more.
        let taken: HashSet<&str> = links.iter().map(|l| bare(&l.dst)).collect();
        let forget_after = self.forget_after;
        self.peers.retain(|k, p| {
            if connected.contains(k) {
                p.last_seen = now;
                return true;
            }
            let moved = p.listeners.iter().any(|l| taken.contains(bare(l)));
            !moved && now.saturating_sub(p.last_seen) <= forget_after
        });
        while self.peers.len() > self.cap {
            let oldest = self
                .peers
                .iter()
                .min_by_key(|(_, p)| p.last_seen)
                .map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                self.peers.remove(&k);
            }
        }
        let mut dial = Vec::new();
        for (k, p) in &mut self.peers {
            if !connected.contains(k) && !p.dialing {
                p.dialing = true;
                dial.push((k.clone(), p.listeners.clone()));
            }
        }
        dial
    }

    /// The dial of `peer` ended (whatever its outcome): it may be dialed again.
    pub fn dialed(&mut self, peer: &K) {
        if let Some(p) = self.peers.get_mut(peer) {
            p.dialing = false;
        }
    }

    /// How many peers are remembered.
    pub fn remembered(&self) -> usize {
        self.peers.len()
    }
}

/// The loop: once a `lease`, reads `session`'s links and dials again, through `runtime`,
/// every peer [`Redial`] names. Runs until aborted (the session handle aborts it before
/// closing the session).
pub async fn run(
    session: protocol::zenoh::Session,
    runtime: protocol::zenoh::internal::runtime::Runtime,
    configured: Vec<String>,
    lease: Duration,
) {
    use protocol::zenoh::config::{Locator, ZenohId};
    let start = tokio::time::Instant::now();
    let mut redial: Redial<ZenohId> = Redial::new(&configured, FORGET_AFTER, MAX_PEERS);
    let mut tick = tokio::time::interval(lease);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut dials = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            Some(done) = dials.join_next() => {
                if let Ok(peer) = done {
                    redial.dialed(&peer);
                }
                continue;
            }
        }
        let ours: Vec<String> = runtime
            .get_locators()
            .iter()
            .map(ToString::to_string)
            .collect();
        let links: Vec<LinkSeen<ZenohId>> = session
            .info()
            .links()
            .await
            .map(|l| LinkSeen {
                peer: *l.zid(),
                src: l.src().to_string(),
                dst: l.dst().to_string(),
            })
            .collect();
        for (peer, listeners) in redial.look(start.elapsed(), &ours, &links) {
            let locators: Vec<Locator> = listeners.iter().filter_map(|l| l.parse().ok()).collect();
            let runtime = runtime.clone();
            tracing::debug!(%peer, ?listeners, "dialing a lost gossip peer again");
            dials.spawn(async move {
                let back = runtime.connect_peer(&peer.into(), &locators).await;
                if back {
                    tracing::info!(%peer, "a lost gossip peer is back");
                }
                peer
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OURS: &str = "tcp/127.0.0.1:7001";
    const PLANT: &str = "tcp/127.0.0.1:7000";

    fn link(peer: u8, src: &str, dst: &str) -> LinkSeen<u8> {
        LinkSeen {
            peer,
            src: src.to_owned(),
            dst: dst.to_owned(),
        }
    }

    fn at(s: u64) -> Duration {
        Duration::from_secs(s)
    }

    fn redial() -> Redial<u8> {
        Redial::new(&[PLANT.to_owned()], at(600), 16)
    }

    /// A redial that has seen this side's link to peer 2's listener 7002 at time 0.
    fn dialed_2_at_7002() -> (Redial<u8>, [String; 1]) {
        let mut r = redial();
        let ours = [OURS.to_owned()];
        r.look(
            at(0),
            &ours,
            &[link(2, "tcp/127.0.0.1:50001", "tcp/127.0.0.1:7002")],
        );
        (r, ours)
    }

    #[test]
    fn a_peer_this_side_dialed_is_dialed_again_once_its_session_is_gone() {
        let mut r = redial();
        let ours = [OURS.to_owned()];
        let up = [
            link(0, "tcp/127.0.0.1:50000", PLANT),
            link(2, "tcp/127.0.0.1:50001", "tcp/127.0.0.1:7002?prio=1-7"),
            link(2, "udp/127.0.0.1:50002", "udp/127.0.0.1:7002"),
        ];
        assert!(
            r.look(at(0), &ours, &up).is_empty(),
            "every peer is connected"
        );
        let cut = [link(0, "tcp/127.0.0.1:50000", PLANT)];
        let dial = r.look(at(1), &ours, &cut);
        assert_eq!(
            dial,
            vec![(
                2,
                vec![
                    "tcp/127.0.0.1:7002?prio=1-7".to_owned(),
                    "udp/127.0.0.1:7002".to_owned()
                ]
            )],
            "both listeners, metadata kept for the dial"
        );
        assert!(
            r.look(at(2), &ours, &cut).is_empty(),
            "one dial in flight per peer"
        );
        r.dialed(&2);
        assert_eq!(r.look(at(3), &ours, &cut).len(), 1, "dialed again");
        r.dialed(&2);
        assert!(r.look(at(4), &ours, &up).is_empty(), "back");
        assert_eq!(
            r.remembered(),
            1,
            "the plant is configured: zenoh's to retry"
        );
    }

    #[test]
    fn a_peer_that_dialed_us_is_left_to_redial_itself() {
        let mut r = redial();
        let ours = [format!("{OURS}#iface=lo")];
        r.look(at(0), &ours, &[link(3, OURS, "tcp/127.0.0.1:51000")]);
        assert!(r.look(at(1), &ours, &[]).is_empty());
        assert_eq!(r.remembered(), 0);
    }

    #[test]
    fn a_peer_lost_for_longer_than_forget_after_is_forgotten() {
        let (mut r, ours) = dialed_2_at_7002();
        for s in 1..=600 {
            r.dialed(&2);
            assert_eq!(r.look(at(s), &ours, &[]).len(), 1, "still dialed at {s} s");
        }
        r.dialed(&2);
        assert!(r.look(at(601), &ours, &[]).is_empty());
        assert_eq!(r.remembered(), 0);
    }

    #[test]
    fn an_address_another_peer_answers_on_is_not_the_lost_peers_any_more() {
        let (mut r, ours) = dialed_2_at_7002();
        // Agent 2 restarted on the same port under a new zid (9).
        let restarted = [link(9, "tcp/127.0.0.1:50009", "tcp/127.0.0.1:7002")];
        assert!(r.look(at(1), &ours, &restarted).is_empty());
        assert_eq!(r.remembered(), 1, "only the new zid");
    }

    #[test]
    fn at_most_cap_peers_are_remembered_the_least_recently_seen_go_first() {
        let mut r: Redial<u8> = Redial::new(&[], at(600), 3);
        let ours = [OURS.to_owned()];
        for p in 0..5u8 {
            let dst = format!("tcp/127.0.0.1:{}", 7100 + u16::from(p));
            r.look(
                at(u64::from(p)),
                &ours,
                &[link(p, "tcp/127.0.0.1:50000", &dst)],
            );
        }
        assert_eq!(r.remembered(), 3);
        (0..5).for_each(|p| r.dialed(&p));
        let dial: Vec<u8> = r.look(at(9), &ours, &[]).into_iter().map(|d| d.0).collect();
        assert_eq!(dial, vec![2, 3, 4]);
    }
}
