//! The one event loop every daemon runs around its core.

use std::future::Future;
use std::time::Duration;

use tokio::time::Instant;

use crate::events::{EventReceiver, Stamped};

/// What reaches a core: an event of its own closed enum, or its armed deadline.
#[derive(Debug, Clone, PartialEq)]
pub enum Input<E> {
    /// Something happened (a decoded message, a liveliness change, a control request).
    Event(E),
    /// The time the core armed (see [`Core::wake_at`]) was reached.
    Timer,
}

/// A sans-IO state machine: no clock, no socket, no lock, no `await`.
///
/// The runtime calls [`handle`](Core::handle) with the current time (a [`Duration`] since
/// the daemon started, so tests pass simulated time) and carries out the commands pushed
/// onto `out`, in order. After every call it asks [`wake_at`](Core::wake_at) for the one
/// deadline the core has armed and delivers [`Input::Timer`] once that time has come.
pub trait Core {
    /// The closed set of events the core reacts to.
    type Event;
    /// What the core asks its runtime to do.
    type Command;
    /// Reacts to one input at time `now`.
    fn handle(&mut self, now: Duration, input: Input<Self::Event>, out: &mut Vec<Self::Command>);
    /// The armed deadline (none: wait for events only). A time in the past fires at once.
    fn wake_at(&self) -> Option<Duration>;
}

/// Whether the loop goes on after a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Keep going.
    Continue,
    /// Stop the loop (the core finished its work).
    Stop,
}

/// Carries out a core's commands against the outside world (zenoh, files, the shared
/// snapshot HTTP reads). Synchronous: zenoh's puts and declarations resolve at once, and
/// a checkpoint is handed to a writer thread (`protocol::checkpoint::Writer`): the fsync
/// that can take 100 ms behind other writes never runs on the loop.
pub trait Executor<C> {
    /// The runtime's error.
    type Error;
    /// Carries out one command.
    fn execute(&mut self, command: C) -> Result<Flow, Self::Error>;
}

/// How far ahead of a deadline the loop of a [`Clock::precise`] clock leaves tokio's timer
/// to sleep the rest on the OS thread. tokio's timer counts whole milliseconds and fires a
/// deadline 0-2 ms late (measured here on a 20 ms grid: median 1.5 ms, p99 2.3 ms, so tick
/// intervals spread to p99 21.0 ms on an idle machine), while the OS's sleep ends within
/// tens of microseconds of its time (same grid: median 0.07 ms late, intervals p99 20.5 ms).
pub const PRECISE_LEAD: Duration = Duration::from_millis(2);

/// The daemon's time origin: `now()` is the [`Duration`] since it started. It reads
/// tokio's clock, the one the loop's timer sleeps on (so a paused test clock pauses it).
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    epoch: Instant,
    precise: bool,
}

impl Default for Clock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock {
    /// A clock starting now; the loop wakes on tokio's timer (millisecond resolution).
    pub fn new() -> Self {
        Self {
            epoch: Instant::now(),
            precise: false,
        }
    }
    /// A clock starting now whose loop wakes at a deadline to within the OS's timer
    /// resolution rather than tokio's: [`PRECISE_LEAD`] before it, tokio's timer hands
    /// over to a blocking sleep of the rest on the worker thread (`block_in_place`), so it
    /// is for a core whose deadlines are ticks (a plant on a clock), not for every wait.
    /// On a current-thread runtime (a paused test clock) it behaves as [`Clock::new`].
    pub fn precise() -> Self {
        Self {
            precise: true,
            ..Self::new()
        }
    }
    /// Time since the start.
    pub fn now(&self) -> Duration {
        self.epoch.elapsed()
    }
    /// The instant `at` after the start.
    pub fn instant(&self, at: Duration) -> Instant {
        self.epoch + at
    }
    /// The time since the start at instant `at` (zero before the start).
    pub fn since(&self, at: Instant) -> Duration {
        at.saturating_duration_since(self.epoch)
    }
}

/// Why [`drive`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The shutdown future resolved.
    Shutdown,
    /// A command returned [`Flow::Stop`].
    Finished,
    /// Every event sender is gone.
    Closed,
}

/// Runs `core` until `shutdown` resolves, a command stops the loop, or the event channel
/// closes. Events are handled one at a time in arrival order, each at the time it was
/// queued (its stamp, kept monotone). The core's armed deadline is handled once it has
/// come and no queued event was stamped before it: events that arrived in time go first
/// however late the loop gets to them, and events stamped after the deadline (however many)
/// never hold it back.
pub async fn drive<C, X>(
    core: &mut C,
    exec: &mut X,
    events: &mut EventReceiver<C::Event>,
    clock: Clock,
    shutdown: impl Future<Output = ()>,
) -> Result<Ended, X::Error>
where
    C: Core,
    X: Executor<C::Command>,
{
    tokio::pin!(shutdown);
    let lead = precise_lead(&clock);
    let mut out = Vec::new();
    // An event taken off the queue to compare with a due deadline, handled next.
    let mut held: Option<Stamped<C::Event>> = None;
    let mut last = Duration::ZERO;
    loop {
        let wake = core.wake_at();
        let next = if let Some(w) = wake.filter(|&t| t <= clock.now()) {
            if held.is_none() {
                held = events.try_recv().ok();
            }
            match held.take() {
                Some(ev) if clock.since(ev.at) < w => Some(ev),
                other => {
                    held = other;
                    None
                }
            }
        } else if let Some(ev) = held.take() {
            Some(ev)
        } else {
            tokio::select! {
                biased;
                () = &mut shutdown => return Ok(Ended::Shutdown),
                ev = events.recv() => match ev {
                    Some(ev) => Some(ev),
                    None => return Ok(Ended::Closed),
                },
                () = sleep_until(wake.map(|t| early(clock.instant(t), lead))) => {
                    if let Some(t) = wake.filter(|_| !lead.is_zero()) {
                        sleep_rest(clock.instant(t));
                    }
                    // The deadline has come: the top of the loop hands it over, after any
                    // event queued before it.
                    continue;
                }
            }
        };
        if futures_ready(&mut shutdown).await {
            return Ok(Ended::Shutdown);
        }
        let (now, input) = match next {
            Some(ev) => (clock.since(ev.at).max(last), Input::Event(ev.event)),
            None => (clock.now().max(last), Input::Timer),
        };
        last = now;
        core.handle(now, input, &mut out);
        for command in out.drain(..) {
            if exec.execute(command)? == Flow::Stop {
                return Ok(Ended::Finished);
            }
        }
    }
}

/// How early the loop leaves tokio's timer for a blocking sleep: [`PRECISE_LEAD`] for a
/// precise clock on a multi-threaded runtime (where `block_in_place` may run), else zero.
fn precise_lead(clock: &Clock) -> Duration {
    use tokio::runtime::{Handle, RuntimeFlavor};
    let multi =
        Handle::try_current().is_ok_and(|h| h.runtime_flavor() == RuntimeFlavor::MultiThread);
    if clock.precise && multi {
        PRECISE_LEAD
    } else {
        Duration::ZERO
    }
}

/// `at`, `lead` earlier (`at` itself if that is not representable).
fn early(at: Instant, lead: Duration) -> Instant {
    at.checked_sub(lead).unwrap_or(at)
}

/// Sleeps on the worker thread until `at` (a precise clock's last stretch).
fn sleep_rest(at: Instant) {
    let rest = at.saturating_duration_since(Instant::now());
    if !rest.is_zero() {
        tokio::task::block_in_place(|| std::thread::sleep(rest));
    }
}

/// Whether `f` is ready now (polled once, without waiting).
async fn futures_ready(f: &mut std::pin::Pin<&mut impl Future<Output = ()>>) -> bool {
    tokio::select! {
        biased;
        () = f.as_mut() => true,
        () = std::future::ready(()) => false,
    }
}

async fn sleep_until(at: Option<tokio::time::Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Counts events; arms a deadline 5 ms after each; stops at the third timer.
    #[derive(Default)]
    struct Counter {
        seen: Vec<u32>,
        timers: u32,
        armed: Option<Duration>,
    }

    impl Core for Counter {
        type Event = u32;
        type Command = &'static str;
        fn handle(&mut self, now: Duration, input: Input<u32>, out: &mut Vec<&'static str>) {
            match input {
                Input::Event(e) => {
                    self.seen.push(e);
                    self.armed = Some(now + Duration::from_millis(5));
                    out.push("event");
                }
                Input::Timer => {
                    self.timers += 1;
                    self.armed = None;
                    out.push(if self.timers == 1 { "stop" } else { "timer" });
                }
            }
        }
        fn wake_at(&self) -> Option<Duration> {
            self.armed
        }
    }

    struct Log(Vec<&'static str>);
    impl Executor<&'static str> for Log {
        type Error = std::convert::Infallible;
        fn execute(&mut self, c: &'static str) -> Result<Flow, Self::Error> {
            self.0.push(c);
            Ok(if c == "stop" {
                Flow::Stop
            } else {
                Flow::Continue
            })
        }
    }

    #[tokio::test(start_paused = true)]
    async fn events_then_the_armed_deadline_then_stop() {
        let (tx, mut rx) = crate::events::channel(4);
        tx.send(1);
        tx.send(2);
        let mut core = Counter::default();
        let mut log = Log(Vec::new());
        let ended = drive(
            &mut core,
            &mut log,
            &mut rx,
            Clock::new(),
            std::future::pending(),
        )
        .await
        .unwrap();
        assert_eq!(ended, Ended::Finished);
        assert_eq!(core.seen, [1, 2]);
        assert_eq!(log.0, ["event", "event", "stop"]);
    }

    /// Arms a deadline at 1 ms on its first event; records the order of inputs.
    #[derive(Default)]
    struct Order {
        inputs: Vec<Option<u32>>,
        armed: Option<Duration>,
    }

    impl Core for Order {
        type Event = u32;
        type Command = &'static str;
        fn handle(&mut self, _now: Duration, input: Input<u32>, out: &mut Vec<&'static str>) {
            match input {
                Input::Event(e) => {
                    if self.inputs.is_empty() {
                        self.armed = Some(Duration::from_millis(1));
                    }
                    self.inputs.push(Some(e));
                }
                Input::Timer => {
                    self.armed = None;
                    self.inputs.push(None);
                    out.push("stop");
                }
            }
        }
        fn wake_at(&self) -> Option<Duration> {
            self.armed
        }
    }

    #[tokio::test(start_paused = true)]
    async fn events_stamped_before_a_due_deadline_go_first_and_later_ones_after_it() {
        let (tx, mut rx) = crate::events::channel(8);
        let clock = Clock::new();
        for i in 0..5 {
            tx.send(i);
        }
        // The first event arms 1 ms; by the time the loop runs, 2 ms have passed, and one
        // more event came after the deadline.
        tokio::time::advance(Duration::from_millis(2)).await;
        tx.send(5);
        let mut core = Order::default();
        let mut log = Log(Vec::new());
        let ended = drive(&mut core, &mut log, &mut rx, clock, std::future::pending())
            .await
            .unwrap();
        assert_eq!(ended, Ended::Finished);
        assert_eq!(
            core.inputs,
            [Some(0), Some(1), Some(2), Some(3), Some(4), None],
            "events 1 to 4 arrived before the deadline, event 5 after it"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn shutdown_wins_and_a_closed_channel_ends_the_loop() {
        let (tx, mut rx) = crate::events::channel::<u32>(4);
        let mut core = Counter::default();
        let mut log = Log(Vec::new());
        let ended = drive(&mut core, &mut log, &mut rx, Clock::new(), async {})
            .await
            .unwrap();
        assert_eq!(ended, Ended::Shutdown);
        drop(tx);
        let ended = drive(
            &mut core,
            &mut log,
            &mut rx,
            Clock::new(),
            std::future::pending(),
        )
        .await
        .unwrap();
        assert_eq!(ended, Ended::Closed);
        assert!(log.0.is_empty());
    }

    /// Arms a deadline 3 ms after each timer; records (armed, delivered) for ten timers.
    #[derive(Default)]
    struct Ticker {
        armed: Option<Duration>,
        fired: Vec<(Duration, Duration)>,
    }

    impl Core for Ticker {
        type Event = u32;
        type Command = &'static str;
        fn handle(&mut self, now: Duration, input: Input<u32>, out: &mut Vec<&'static str>) {
            if input == Input::Timer {
                self.fired.push((self.armed.unwrap_or_default(), now));
            }
            if self.fired.len() == 10 {
                self.armed = None;
                out.push("stop");
            } else {
                self.armed = Some(now + Duration::from_millis(3));
            }
        }
        fn wake_at(&self) -> Option<Duration> {
            self.armed
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_precise_clock_never_hands_a_deadline_over_before_its_time() {
        let (tx, mut rx) = crate::events::channel::<u32>(4);
        tx.send(0);
        let mut core = Ticker::default();
        let mut log = Log(Vec::new());
        let ended = drive(
            &mut core,
            &mut log,
            &mut rx,
            Clock::precise(),
            std::future::pending(),
        )
        .await
        .unwrap();
        assert_eq!(ended, Ended::Finished);
        assert_eq!(core.fired.len(), 10);
        for (armed, delivered) in &core.fired {
            assert!(
                delivered >= armed,
                "timer for {armed:?} delivered at {delivered:?}"
            );
        }
    }
}
