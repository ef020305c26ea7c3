//! The dashboard's background loops: the state poll (every agent's state once a period,
//! for the counters and the network disagreement) and the history sampler. Both stop on
//! one signal and are awaited, so teardown knows they no longer touch zenoh or SQLite.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;
use tracing::warn;

use crate::app::Io;
use crate::hub::Hub;
use crate::peers::ZenohPeers;

/// How often the history's retention is enforced.
const RETENTION_EVERY: Duration = Duration::from_secs(60);

/// The running loops.
pub(crate) struct Tasks {
    /// Set to true to stop them.
    stop: watch::Sender<bool>,
    /// Awaited on stop.
    handles: Vec<JoinHandle<()>>,
}

impl Tasks {
    /// Starts the poll (every `poll_every`) and the sampler (every `sample_every`).
    pub(crate) fn start(
        hub: &Arc<Hub>,
        io: &Arc<Io>,
        peers: Arc<ZenohPeers>,
        poll_every: Duration,
        sample_every: Duration,
    ) -> Self {
        let (stop, stopped) = watch::channel(false);
        let handles = vec![
            tokio::spawn(poll_states(hub.clone(), peers, poll_every, stopped.clone())),
            tokio::spawn(sample_history(
                hub.clone(),
                io.clone(),
                sample_every,
                stopped,
            )),
        ];
        Self { stop, handles }
    }

    /// Stops both loops and waits until they have.
    pub(crate) async fn stop(self) {
        let _ = self.stop.send(true);
        for h in self.handles {
            if let Err(e) = h.await {
                warn!("dashboard task ended abnormally: {e}");
            }
        }
    }
}

/// Resolves once the stop signal is set (or its sender is gone).
async fn stopping(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|stop| *stop).await;
}

fn interval(every: Duration) -> tokio::time::Interval {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    tick
}

/// Every `every`, asks every agent's state queryable at once and hands the answers over.
async fn poll_states(
    hub: Arc<Hub>,
    peers: Arc<ZenohPeers>,
    every: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let mut tick = interval(every);
    loop {
        // A poll in flight is never cut short: dropping its reply channel while agents
        // still answer makes zenoh log an ERROR per late reply, and the poll is bounded
        // by its query timeout anyway.
        let polled = tokio::select! {
            () = stopping(&mut stop) => return,
            _ = tick.tick() => peers.poll().await,
        };
        match polled {
            Ok(views) => hub.on_poll(views),
            Err(e) => warn!("state poll failed: {e}"),
        }
    }
}

/// Writes the history samples due now (none without a database or without progress).
pub(crate) async fn write_samples(hub: &Arc<Hub>, io: &Arc<Io>) {
    if io.history().is_none() {
        return;
    }
    let samples = hub.take_samples();
    if samples.is_empty() {
        return;
    }
    let io = io.clone();
    let written =
        tokio::task::spawn_blocking(move || io.history().map(|db| db.insert(&samples))).await;
    if let Ok(Some(Err(e))) = written {
        warn!("history write failed: {e}");
    }
}

/// Every `every`, writes the due history samples; enforces the retention every minute.
async fn sample_history(
    hub: Arc<Hub>,
    io: Arc<Io>,
    every: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let mut tick = interval(every);
    let mut last_retention = tokio::time::Instant::now();
    loop {
        tokio::select! {
            () = stopping(&mut stop) => return,
            _ = tick.tick() => {}
        }
        write_samples(&hub, &io).await;
        if last_retention.elapsed() >= RETENTION_EVERY {
            last_retention = tokio::time::Instant::now();
            let io = io.clone();
            let _ = tokio::task::spawn_blocking(move || {
                if let Some(db) = io.history()
                    && let Err(e) = db.enforce_retention()
                {
                    warn!("history retention failed: {e}");
                }
            })
            .await;
        }
    }
}
