//! Waits that follow the network: how long a core waits for one peer's message of a
//! round, from that peer's recent record. Pure (no clock): the cores feed it the delays
//! they measure on the times handed to them, so it runs the same on simulated time.
//!
//! The rule, per peer (an agent's neighbour for gossip, an agent for the plant's actions):
//!
//! ```text
//! wait = min(cap, max(floor, p90 of the peer's last WINDOW in-time arrival delays + SLACK))
//! floor = the clean floor  if none of the peer's last PROBATION messages missed its round
//!         FLOOR_LOSSY      otherwise
//! ```
//!
//! `cap` is the run's configured deadline. The clean floor is [`FLOOR_CLEAN`] for an
//! agent's neighbours and [`PLANT_FLOOR_CLEAN`] for the plant's agents (longer, so that an
//! agent waiting out a neighbour's first miss still answers the plant in time). A peer with
//! a clean record is waited for at least its clean floor: a fault-free run keeps every message of its round (and so equals
//! the simulator) unless one comes more than that late, which on a loaded host is rare;
//! the first miss of a link that turned lossy costs that much once. Once a peer has
//! missed, waiting beyond its usual delay mostly waits for a message the link dropped (a
//! best-effort link never retransmits), so the wait tightens to its delays' p90 plus
//! [`SLACK`], floored at [`FLOOR_LOSSY`] for scheduling noise.
//!
//! A late message (one that arrived after its round closed) marks the record as a miss
//! does, and is no sample ([`PeerRecord::late`] says why). Under [`Deadlines::Loaded`] one
//! that a clean record's wait would have caught was slow, not lost: the miss its round
//! recorded is taken back and its delay is a sample, so a link that delivers everything,
//! only with delays that spread (a host whose cores are all busy), keeps a clean record
//! and its waits follow its delays. A link slower than its wait shows as late edges,
//! never as a stall.

use std::collections::VecDeque;
use std::time::Duration;

pub use protocol::Deadlines;

/// Arrival delays kept per peer.
pub const WINDOW: usize = 128;
/// The quantile of the delays the wait is built on.
pub const QUANTILE: f64 = 0.9;
/// Added to the quantile: scheduling noise.
pub const SLACK: Duration = Duration::from_millis(1);
/// Least wait of an agent for a neighbour with a clean record.
pub const FLOOR_CLEAN: Duration = Duration::from_millis(50);
/// Least wait of the plant for an agent with a clean record: twice an agent's, which the
/// agent's answer includes when one of its neighbours just turned lossy.
pub const PLANT_FLOOR_CLEAN: Duration = Duration::from_millis(100);
/// Least wait for a peer that missed recently.
pub const FLOOR_LOSSY: Duration = Duration::from_millis(2);
/// Messages in time, in a row, after which a peer's record is clean again.
pub const PROBATION: u64 = 64;

/// The last durations of something (at most a capacity, [`WINDOW`] by default), with
/// quantiles. Allocation-free once full.
#[derive(Clone, Debug)]
pub struct DelayWindow {
    samples: VecDeque<Duration>,
    scratch: Vec<Duration>,
    capacity: usize,
}

impl Default for DelayWindow {
    fn default() -> Self {
        Self::new(WINDOW)
    }
}

impl DelayWindow {
    /// A window of the last `capacity` samples (at least one).
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: VecDeque::new(),
            scratch: Vec::new(),
            capacity: capacity.max(1),
        }
    }
    /// Forgets every sample.
    pub fn clear(&mut self) {
        self.samples.clear();
    }
    /// Adds a sample, dropping the oldest beyond the capacity.
    pub fn push(&mut self, d: Duration) {
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(d);
    }
    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }
    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
    /// The `q` quantile (nearest rank) of the samples held; zero when there are none.
    pub fn quantile(&mut self, q: f64) -> Duration {
        if self.samples.is_empty() {
            return Duration::ZERO;
        }
        self.scratch.clear();
        self.scratch.extend(self.samples.iter().copied());
        let n = self.scratch.len();
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as usize).clamp(1, n) - 1;
        *self.scratch.select_nth_unstable(rank).1
    }
}

/// One peer's record: its recent arrival delays and how long since it last missed.
#[derive(Clone, Debug, Default)]
pub struct PeerRecord {
    delays: DelayWindow,
    /// Messages in time since the last miss; `None`: it never missed.
    since_miss: Option<u64>,
    /// The record's count before the latest round's miss, until the next round's
    /// outcome: restored if that message comes late but within the clean floor.
    pending: Option<Option<u64>>,
    /// The wait the record gives, refreshed on every change.
    p_hi: Duration,
}

impl PeerRecord {
    /// Its message came in time, `delay` after the round's wait began.
    pub fn arrived(&mut self, delay: Duration) {
        self.pending = None;
        self.delays.push(delay);
        if let Some(n) = &mut self.since_miss {
            *n += 1;
        }
        self.p_hi = self.delays.quantile(QUANTILE);
    }
    /// Its message came after the latest round closed without it (the round recorded a
    /// [`missed`](Self::missed)), `delay` after the round's wait began.
    ///
    /// Under [`Deadlines::Loaded`], within `clean_floor` (what a clean record is waited
    /// for) it was slow, not lost: the miss is taken back and the delay is a sample. On the
    /// N = 20 compose stack (22 containers on two cores, delays spread over tens of
    /// milliseconds) the rule below kept every record marked, each wait at the p90 of the
    /// delays that had come within it, below the delays themselves, and 11 to 50 % of the
    /// gossip reached closed rounds; with this one none of that.
    ///
    /// Otherwise (and later than `clean_floor`) it marks the record and is no sample. On a
    /// reliable link a dropped packet comes back as a retransmission: taking those back
    /// kept a lossy link's record clean, and each retransmission cost the clean floor (at
    /// N = 8, 10 and 20 % loss on one agent held the run to 42 and 35 % of its pace, against
    /// 50 % asked). And the waits of a round's peers are coupled (an agent that waited
    /// longer answers the plant later, and the plant's next round starts later for
    /// everyone), so feeding whole late delays back made each late message raise the next
    /// wait by the margin, until every wait sat at its cap (measured: 20 % loss on one of 8
    /// agents, waits of 400 ms and 3 % of the fault-free pace).
    pub fn late(&mut self, delay: Duration, clean_floor: Duration, mode: Deadlines) {
        match self.pending.take() {
            Some(before) if mode == Deadlines::Loaded && delay <= clean_floor => {
                self.since_miss = before;
                self.delays.push(delay);
                self.p_hi = self.delays.quantile(QUANTILE);
            }
            _ => self.since_miss = Some(0),
        }
    }
    /// A round closed without its message.
    pub fn missed(&mut self) {
        self.pending = Some(self.since_miss);
        self.since_miss = Some(0);
    }
    /// None of its last [`PROBATION`] messages missed.
    pub fn clean(&self) -> bool {
        self.since_miss.is_none_or(|n| n >= PROBATION)
    }
    /// The [`QUANTILE`] of its recent in-time delays (p90).
    pub fn p90(&self) -> Duration {
        self.p_hi
    }
    /// How long to wait for it (the module doc), `cap` being the configured deadline and
    /// `clean_floor` the least wait while its record is clean.
    pub fn wait(&self, mode: Deadlines, cap: Duration, clean_floor: Duration) -> Duration {
        match mode {
            Deadlines::Fixed => cap,
            Deadlines::Adaptive | Deadlines::Loaded => {
                let floor = if self.clean() {
                    clean_floor
                } else {
                    FLOOR_LOSSY
                };
                (self.p_hi + SLACK).max(floor).min(cap)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(x: u64) -> Duration {
        Duration::from_millis(x)
    }

    #[test]
    fn quantiles_are_nearest_rank_over_the_last_window() {
        let mut w = DelayWindow::default();
        assert_eq!(w.quantile(0.99), Duration::ZERO);
        for i in 1..=100 {
            w.push(ms(i));
        }
        assert_eq!(w.quantile(0.5), ms(50));
        assert_eq!(w.quantile(0.99), ms(99));
        assert_eq!(w.quantile(1.0), ms(100));
        // Older samples leave the window.
        for _ in 0..WINDOW {
            w.push(ms(1));
        }
        assert_eq!(w.len(), WINDOW);
        assert_eq!(w.quantile(1.0), ms(1));
    }

    #[test]
    fn a_clean_peer_is_waited_for_at_least_the_clean_floor_and_a_lossy_one_tightly() {
        let cap = ms(400);
        let mut p = PeerRecord::default();
        for _ in 0..10 {
            p.arrived(Duration::from_micros(300));
        }
        assert!(p.clean());
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), FLOOR_CLEAN);
        assert_eq!(p.wait(Deadlines::Fixed, cap, FLOOR_CLEAN), cap);
        p.missed();
        assert!(!p.clean());
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), FLOOR_LOSSY);
        // Slow deliveries raise the wait, up to the cap.
        for _ in 0..10 {
            p.arrived(ms(5));
        }
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), ms(5) + SLACK);
        // Under Adaptive a late message marks the record but is not a sample, even one
        // within the clean floor: the wait stays.
        p.missed();
        p.late(ms(30), FLOOR_CLEAN, Deadlines::Adaptive);
        assert!(!p.clean());
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), ms(5) + SLACK);
        // PROBATION messages in time make the record clean again.
        for _ in 0..PROBATION {
            p.arrived(ms(1));
        }
        assert!(p.clean());
    }

    #[test]
    fn under_loaded_a_message_late_within_the_clean_floor_takes_its_miss_back_and_is_a_sample() {
        let cap = ms(400);
        let mut p = PeerRecord::default();
        for _ in 0..WINDOW {
            p.arrived(ms(1));
        }
        // Missed, then it came 30 ms in: slow, not lost. The record is as clean as before.
        p.missed();
        assert!(!p.clean());
        p.late(ms(30), FLOOR_CLEAN, Deadlines::Loaded);
        assert!(p.clean());
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), FLOOR_CLEAN);
        // A late message with no miss of its round to take back (its sender was not
        // expected when the round closed) marks the record, as under Adaptive.
        p.arrived(ms(1));
        p.late(ms(30), FLOOR_CLEAN, Deadlines::Loaded);
        assert!(!p.clean());
        // Missed, then it came 200 ms in (a retransmission): it stays a miss, no sample.
        p.missed();
        p.late(ms(200), FLOOR_CLEAN, Deadlines::Loaded);
        assert!(!p.clean());
        assert_eq!(p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN), ms(1) + SLACK);
        // A marked record whose late messages come within the clean floor: the wait
        // follows them up to their p90, and they take no miss back but their own, so
        // PROBATION messages after the real one it is clean.
        for _ in 0..WINDOW {
            p.missed();
            p.late(ms(20), FLOOR_CLEAN, Deadlines::Loaded);
        }
        assert!(!p.clean());
        assert_eq!(
            p.wait(Deadlines::Adaptive, cap, FLOOR_CLEAN),
            ms(20) + SLACK
        );
        for _ in 0..PROBATION {
            p.arrived(ms(1));
        }
        assert!(p.clean());
    }
}
