//! The model thread: one policy, fed by a queue of requests the connections have already prepared
//! (validated, encoded, noise drawn: `Rules::prepare`). Requests that arrive together, from any
//! clients, run as one batch through `Policy::execute_batch`; each gets its own finished result.

use nina_runtime::policy::{Output, Prepared};
use nina_runtime::Policy;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

/// What the model thread is doing, for `/health` and the watchdog.
pub struct State {
    started: Instant,
    busy_since: Mutex<Option<Instant>>,
    last_success: Mutex<Option<Instant>>,
    pub calls: AtomicU64,
    alive: AtomicBool,
}

impl State {
    pub fn new() -> Arc<Self> {
        Arc::new(State {
            started: Instant::now(),
            busy_since: Mutex::new(None),
            last_success: Mutex::new(None),
            calls: AtomicU64::new(0),
            alive: AtomicBool::new(true),
        })
    }

    /// How long the current executor call has run, if one is running.
    pub fn busy_for(&self) -> Option<Duration> {
        self.busy_since
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .map(|t| t.elapsed())
    }

    /// Seconds since the last successful call (None: none yet).
    pub fn since_success(&self) -> Option<Duration> {
        self.last_success
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .map(|t| t.elapsed())
    }

    pub fn alive(&self) -> bool {
        self.alive.load(Ordering::Relaxed)
    }

    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
    }

    fn set_busy(&self, on: bool) {
        *self.busy_since.lock().unwrap_or_else(|p| p.into_inner()) = on.then(Instant::now);
    }

    fn succeeded(&self) {
        *self.last_success.lock().unwrap_or_else(|p| p.into_inner()) = Some(Instant::now());
    }
}

/// Marks the model thread gone however it ends (a panic included).
struct Alive(Arc<State>);

impl Drop for Alive {
    fn drop(&mut self) {
        self.0.alive.store(false, Ordering::Relaxed);
        self.0.set_busy(false);
    }
}

pub struct Job {
    pub prepared: Prepared<'static>,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<Done, String>>,
}

pub struct Done {
    pub out: Output,
    pub compute_ms: f64,
    pub queue_ms: f64,
    /// Jobs in the executor call that served this one.
    pub batched_with: usize,
}

pub struct Options {
    pub max_batch: usize,
    /// Extra time to wait for more jobs after the first (0: take what is already queued).
    pub window: Duration,
}

/// Runs until every sender is dropped.
pub fn run(mut policy: Policy, mut rx: mpsc::Receiver<Job>, opt: Options, state: Arc<State>) {
    let _alive = Alive(state.clone());
    while let Some(first) = rx.blocking_recv() {
        let mut jobs = vec![first];
        let deadline = Instant::now() + opt.window;
        while jobs.len() < opt.max_batch {
            match rx.try_recv() {
                Ok(j) => jobs.push(j),
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_micros(50))
                }
                Err(_) => break,
            }
        }
        let started = Instant::now();
        let (prepared, replies): (Vec<_>, Vec<_>) = jobs
            .into_iter()
            .map(|j| (j.prepared, (j.reply, j.enqueued)))
            .unzip();
        state.set_busy(true);
        let results = policy.execute_batch(&prepared);
        state.set_busy(false);
        state.calls.fetch_add(1, Ordering::Relaxed);
        if results.iter().any(|(r, _)| r.is_ok()) {
            state.succeeded();
        }
        let compute_ms = started.elapsed().as_secs_f64() * 1e3;
        for ((result, batched_with), (reply, enqueued)) in results.into_iter().zip(replies) {
            let done = result
                .map(|out| Done {
                    out,
                    compute_ms,
                    queue_ms: (started - enqueued).as_secs_f64() * 1e3,
                    batched_with,
                })
                .map_err(|e| e.to_string());
            // A client that went away mid-request just does not get its reply.
            let _ = reply.send(done);
        }
    }
}
