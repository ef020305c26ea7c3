//! The bounded queue between zenoh callbacks (which must never block) and the loop.
//!
//! Every event is stamped with its arrival time as it is queued, and the loop hands the
//! core that time, not the time it got round to the event: a message that arrived before
//! a deadline counts as in time even when the loop was busy (or the process starved) when
//! the deadline came.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use tokio::sync::mpsc;
use tokio::time::Instant;

/// An event and when it was queued.
#[derive(Debug)]
pub struct Stamped<E> {
    /// When the event was queued.
    pub at: Instant,
    /// The event.
    pub event: E,
}

/// The loop's side of the queue.
pub type EventReceiver<E> = mpsc::Receiver<Stamped<E>>;

/// The sending side handed to callbacks: `send` never blocks; an event that finds the
/// queue full is dropped and counted (the core's deadlines cover what it carried).
#[derive(Debug)]
pub struct EventSender<E> {
    tx: mpsc::Sender<Stamped<E>>,
    dropped: Arc<AtomicU64>,
}

impl<E> Clone for EventSender<E> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            dropped: self.dropped.clone(),
        }
    }
}

impl<E> EventSender<E> {
    /// Queues `ev` stamped with the time now, or counts it as dropped when the queue is
    /// full or closed.
    pub fn send(&self, ev: E) {
        let stamped = Stamped {
            at: Instant::now(),
            event: ev,
        };
        if self.tx.try_send(stamped).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
    /// Events dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
    /// The shared drop counter (for views and metrics).
    pub fn dropped_counter(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }
}

/// A queue of `capacity` events.
pub fn channel<E>(capacity: usize) -> (EventSender<E>, EventReceiver<E>) {
    assert!(capacity > 0, "an event queue holds at least one event");
    let (tx, rx) = mpsc::channel(capacity);
    (
        EventSender {
            tx,
            dropped: Arc::new(AtomicU64::new(0)),
        },
        rx,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_queue_drops_and_counts() {
        let (tx, mut rx) = channel::<u8>(2);
        for i in 0..5 {
            tx.send(i);
        }
        assert_eq!(tx.dropped(), 3);
        assert_eq!(rx.try_recv().unwrap().event, 0);
        assert_eq!(rx.try_recv().unwrap().event, 1);
        assert!(rx.try_recv().is_err());
    }
}
