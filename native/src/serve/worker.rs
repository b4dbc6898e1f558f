//! The model thread: one policy, fed by a fair queue of requests the connections have already
//! prepared (validated, encoded, noise drawn: `Rules::prepare`). Requests that arrive together, from
//! any clients, run as one batch through `Policy::execute_batch`; each gets its own finished result.
//!
//! Isolation between clients:
//! - **Turns.** The queue keeps one line per connection and a batch takes one request from each line
//!   in turn, so a client with many requests in flight cannot starve one with few.
//! - **Small requests do not queue behind large ones.** Each job carries its predicted cost (rows
//!   plus observations, times a per-row time measured at start-up and kept up to date from every call:
//!   `Cost`). A job predicted within `Options::small` is small. Whenever small jobs wait at the front of
//!   their lines, every other batch is made of small jobs only (in turn, within `Options::small_batch`),
//!   so a small request waits for at most the one call running when it arrived, however many large
//!   ones are queued; large jobs get the turns between.
//! - **Batches that fit the watchdog.** Other batches grow only while their predicted time stays
//!   within `Options::batch_budget` (at most a quarter of `--max-compute-ms`); a job that alone is
//!   predicted past the limit never gets here (the connection refuses it, naming the cost).
//! - **Cancelled work.** A job whose connection has gone (its reply channel is closed) is dropped
//!   when its turn comes, without computing it.

use nina_runtime::policy::{Output, Prepared, SlicedCall};
use nina_runtime::Policy;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// What the model thread is doing, for `/health` and the watchdog.
pub struct State {
    started: Instant,
    busy_since: Mutex<Option<Instant>>,
    last_success: Mutex<Option<Instant>>,
    pub calls: AtomicU64,
    /// Jobs dropped unrun because their connection had gone.
    pub cancelled: AtomicU64,
    /// Slices run of requests too large for one call (`Options::slice`).
    pub slices: AtomicU64,
    /// Slices of such requests dropped unrun because their connection had gone (or their request
    /// had already failed) mid-request.
    pub cancelled_slices: AtomicU64,
    alive: AtomicBool,
}

impl State {
    pub fn new() -> Arc<Self> {
        Arc::new(State {
            started: Instant::now(),
            busy_since: Mutex::new(None),
            last_success: Mutex::new(None),
            calls: AtomicU64::new(0),
            cancelled: AtomicU64::new(0),
            slices: AtomicU64::new(0),
            cancelled_slices: AtomicU64::new(0),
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

/// Marks the model thread gone however it ends (a panic included), and fails what is queued.
struct Alive(Arc<State>, Arc<Queue>);

impl Drop for Alive {
    fn drop(&mut self) {
        self.0.alive.store(false, Ordering::Relaxed);
        self.0.set_busy(false);
        self.1.close();
    }
}

/// The predicted time of a call: `units` (rows plus observations) times a per-unit time, in
/// microseconds as f64 bits so connections read it without a lock.
pub struct Cost {
    per_unit_us: AtomicU64,
    /// Given by `--row-cost-us`: never updated from measurements.
    fixed: bool,
}

impl Cost {
    pub fn new(per_unit_us: f64, fixed: bool) -> Arc<Self> {
        Arc::new(Cost {
            per_unit_us: AtomicU64::new(per_unit_us.to_bits()),
            fixed,
        })
    }

    pub fn per_unit_us(&self) -> f64 {
        f64::from_bits(self.per_unit_us.load(Ordering::Relaxed))
    }

    /// The units of a request of `n_obs` observations and `rows` chunks.
    pub fn units(n_obs: usize, rows: usize) -> u64 {
        (rows as u64).saturating_add(n_obs as u64)
    }

    /// Predicted milliseconds for `units`.
    pub fn predict_ms(&self, units: u64) -> f64 {
        units as f64 * self.per_unit_us() / 1e3
    }

    /// Folds in a measured call: `ms` for `units`. Small calls say more about fixed overheads than
    /// per-row time, so only calls of 32 units or more count; the estimate moves a fifth of the way
    /// down and half of the way up (a slower machine must be noticed fast).
    fn observe(&self, units: u64, ms: f64) {
        if self.fixed || units < 32 || !ms.is_finite() {
            return;
        }
        let seen = ms * 1e3 / units as f64;
        let old = self.per_unit_us();
        let w = if seen > old { 0.5 } else { 0.2 };
        let new = old + w * (seen - old);
        self.per_unit_us.store(new.to_bits(), Ordering::Relaxed);
    }
}

pub struct Job {
    pub prepared: Prepared<'static>,
    /// Rows plus observations (`Cost::units`).
    pub units: u64,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<Done, String>>,
}

impl Job {
    /// Its rows (observations x samples).
    pub fn rows(&self) -> usize {
        self.prepared.n_obs.saturating_mul(self.prepared.n_samples)
    }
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
    /// A batch grows only while its predicted time stays within this.
    pub batch_budget: Duration,
    /// A job predicted within this is small (see the module's notes).
    pub small: Duration,
    /// A batch of small jobs grows only while its predicted time stays within this.
    pub small_batch: Duration,
    /// The slice budget (`--slice-ms`; zero: off). No executor call is planned past it: batches
    /// grow only within it, and a request predicted past it alone runs as slices of rows predicted
    /// within it, with the waiting requests' batches between its slices.
    pub slice: Duration,
    /// Most rows (chunks) of one executor call: batches grow only within it, and slices are never
    /// larger, so the executor's working memory stays within what was reserved for it in the memory
    /// budget at start-up (`Policy::working_bytes` of this many rows).
    pub max_call_rows: usize,
}

impl Options {
    /// The budgets with the slice budget applied (every planned call within it).
    fn sliced(mut self) -> Self {
        if !self.slice.is_zero() {
            self.batch_budget = self.batch_budget.min(self.slice);
            self.small = self.small.min(self.slice);
            self.small_batch = self.small_batch.min(self.slice);
        }
        self
    }
}

/// One line of jobs per connection, served in turn.
pub struct Queue {
    inner: Mutex<Lines>,
    ready: Condvar,
}

#[derive(Default)]
struct Lines {
    lines: VecDeque<(u64, VecDeque<Job>)>,
    jobs: usize,
    closed: bool,
    /// The last batch was small jobs only (the next one gives large jobs their turn).
    last_small: bool,
}

impl Queue {
    pub fn new() -> Arc<Self> {
        Arc::new(Queue {
            inner: Mutex::new(Lines::default()),
            ready: Condvar::new(),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Lines> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues a job of connection `conn`; false when the model thread has stopped.
    pub fn push(&self, conn: u64, job: Job) -> bool {
        let mut q = self.lock();
        if q.closed {
            return false;
        }
        match q.lines.iter_mut().find(|(c, _)| *c == conn) {
            Some((_, line)) => line.push_back(job),
            None => q.lines.push_back((conn, VecDeque::from([job]))),
        }
        q.jobs += 1;
        drop(q);
        self.ready.notify_one();
        true
    }

    /// Jobs queued now.
    pub fn len(&self) -> usize {
        self.lock().jobs
    }

    pub fn close(&self) {
        let mut q = self.lock();
        q.closed = true;
        q.lines.clear();
        q.jobs = 0;
        drop(q);
        self.ready.notify_all();
    }

    /// The next batch: waits for a first job, then takes one job from each connection in turn while
    /// the batch is predicted to fit its budget (the first job always fits), skipping cancelled ones.
    /// While small jobs wait at the front of their lines, every other batch takes small jobs only.
    /// None once closed.
    ///
    /// With `wait` false (the model thread has sliced calls to go on with) it neither waits for a
    /// first job nor for more: an empty batch when nothing is queued.
    fn next_batch(
        &self,
        opt: &Options,
        cost: &Cost,
        state: &State,
        wait: bool,
    ) -> Option<Vec<Job>> {
        let mut q = self.lock();
        while q.jobs == 0 {
            if q.closed {
                return None;
            }
            if !wait {
                return Some(Vec::new());
            }
            q = self.ready.wait(q).unwrap_or_else(|p| p.into_inner());
        }
        let small_ms = opt.small.as_secs_f64() * 1e3;
        let is_small = |j: &Job| cost.predict_ms(j.units) <= small_ms;
        let fronts = |q: &Lines, small: bool| {
            q.lines
                .iter()
                .any(|(_, l)| l.front().is_some_and(|j| is_small(j) == small))
        };
        let small_only = fronts(&q, true) && (!q.last_small || !fronts(&q, false));
        q.last_small = small_only;
        let (filter, budget) = if small_only {
            (Some(small_ms), opt.small_batch)
        } else {
            (None, opt.batch_budget)
        };
        let budget_ms = budget.as_secs_f64() * 1e3;
        let deadline = Instant::now() + if wait { opt.window } else { Duration::ZERO };
        let mut batch: Vec<Job> = Vec::new();
        let mut units = 0u64;
        let mut rows = 0usize;
        loop {
            let full = take_turns(
                &mut q,
                &mut batch,
                (&mut units, &mut rows),
                (opt.max_batch, budget_ms, filter, opt.max_call_rows),
                cost,
                state,
            );
            let now = Instant::now();
            if full || now >= deadline || q.closed {
                break;
            }
            q = self
                .ready
                .wait_timeout(q, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        drop(q);
        Some(batch)
    }
}

/// Takes jobs into `batch`, one per connection in turn (with `only_within`, only jobs predicted
/// within that many ms: the others keep their place), while the batch's rows stay within
/// `max_rows`; true when the batch can take no more.
fn take_turns(
    q: &mut Lines,
    batch: &mut Vec<Job>,
    (units, rows): (&mut u64, &mut usize),
    (max_batch, budget_ms, only_within, max_rows): (usize, f64, Option<f64>, usize),
    cost: &Cost,
    state: &State,
) -> bool {
    let mut i = 0;
    while i < q.lines.len() {
        if batch.len() >= max_batch {
            return true;
        }
        let line = &mut q.lines[i].1;
        let mut dropped = 0;
        while line.front().is_some_and(|j| j.reply.is_closed()) {
            line.pop_front();
            dropped += 1;
        }
        q.jobs -= dropped;
        state.cancelled.fetch_add(dropped as u64, Ordering::Relaxed);
        let Some(job) = q.lines[i].1.front() else {
            q.lines.remove(i);
            continue;
        };
        if only_within.is_some_and(|ms| cost.predict_ms(job.units) > ms) {
            i += 1;
            continue;
        }
        let next = units.saturating_add(job.units);
        let next_rows = rows.saturating_add(job.rows());
        if !batch.is_empty() && (cost.predict_ms(next) > budget_ms || next_rows > max_rows) {
            // Its turn stays where it is for the next batch.
            return true;
        }
        *units = next;
        *rows = next_rows;
        let (conn, mut line) = q.lines.remove(i).expect("index in range");
        batch.push(line.pop_front().expect("a front job"));
        q.jobs -= 1;
        if !line.is_empty() {
            // Its turn is taken: to the back of the turns.
            q.lines.push_back((conn, line));
        }
    }
    false
}

/// A request too large for one call, run a slice at a time between the other requests' batches.
struct Sliced {
    call: SlicedCall<'static>,
    reply: oneshot::Sender<Result<Done, String>>,
    enqueued: Instant,
    first_slice: Option<Instant>,
    compute_ms: f64,
}

/// Runs until the queue is closed. Each turn runs one batch of waiting requests (every batch
/// predicted within the budgets), then one slice of the next request too large for one call (in
/// turn, when there are several), so a waiting request waits for at most one slice of them.
pub fn run(
    mut policy: Policy,
    queue: Arc<Queue>,
    opt: Options,
    state: Arc<State>,
    cost: Arc<Cost>,
) {
    let _alive = Alive(state.clone(), queue.clone());
    let opt = opt.sliced();
    let slice_ms = opt.slice.as_secs_f64() * 1e3;
    let mut sliced: VecDeque<Sliced> = VecDeque::new();
    while let Some(jobs) = queue.next_batch(&opt, &cost, &state, sliced.is_empty()) {
        // Jobs whose connection went while the batch was formed.
        let mut jobs: Vec<Job> = jobs
            .into_iter()
            .filter(|j| {
                let gone = j.reply.is_closed();
                if gone {
                    state.cancelled.fetch_add(1, Ordering::Relaxed);
                }
                !gone
            })
            .collect();
        // A request predicted past the slice budget, or larger than a call may be, comes alone
        // (batches grow only within both) and runs as slices from the next turn on.
        if jobs.len() == 1
            && slice_ms > 0.0
            && (cost.predict_ms(jobs[0].units) > slice_ms || jobs[0].rows() > opt.max_call_rows)
        {
            let j = jobs.pop().expect("one job");
            sliced.push_back(Sliced {
                call: SlicedCall::new(j.prepared),
                reply: j.reply,
                enqueued: j.enqueued,
                first_slice: None,
                compute_ms: 0.0,
            });
        }
        if !jobs.is_empty() {
            run_batch(&mut policy, jobs, &state, &cost);
        }
        if let Some(s) = sliced.pop_front() {
            if let Some(s) = run_slice(&mut policy, s, (slice_ms, opt.max_call_rows), &state, &cost)
            {
                sliced.push_back(s);
            }
        }
    }
}

/// One executor call for a batch of jobs, and their replies.
fn run_batch(policy: &mut Policy, jobs: Vec<Job>, state: &State, cost: &Cost) {
    let units: u64 = jobs.iter().map(|j| j.units).sum();
    let started = Instant::now();
    let (prepared, replies): (Vec<_>, Vec<_>) = jobs
        .into_iter()
        .map(|j| (j.prepared, (j.reply, j.enqueued)))
        .unzip();
    state.set_busy(true);
    let results = policy.execute_batch(&prepared);
    state.set_busy(false);
    drop(prepared);
    state.calls.fetch_add(1, Ordering::Relaxed);
    if results.iter().any(|(r, _)| r.is_ok()) {
        state.succeeded();
    }
    let compute_ms = started.elapsed().as_secs_f64() * 1e3;
    cost.observe(units, compute_ms);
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

/// The next slice of a sliced request (rows predicted within `slice_ms`); the request back when
/// rows remain, None when it has been answered or dropped. A request whose connection has gone
/// (or which has already failed at the connection, on the compute limit) is dropped with the rest
/// of its slices unrun.
fn run_slice(
    policy: &mut Policy,
    mut s: Sliced,
    (slice_ms, max_call_rows): (f64, usize),
    state: &State,
    cost: &Cost,
) -> Option<Sliced> {
    let rows_left = s.call.rows() - s.call.rows_done();
    let n = s.call.prepared().n_samples.max(1);
    if s.reply.is_closed() {
        // Slices of at most the rows one would take now, at least one.
        let per = slice_rows(cost, slice_ms, n).min(max_call_rows.max(1));
        state
            .cancelled_slices
            .fetch_add(rows_left.div_ceil(per) as u64, Ordering::Relaxed);
        state.cancelled.fetch_add(1, Ordering::Relaxed);
        return None;
    }
    let max_rows = slice_rows(cost, slice_ms, n).min(max_call_rows.max(1));
    let started = Instant::now();
    s.first_slice.get_or_insert(started);
    state.set_busy(true);
    let ran = policy.run_slice(&mut s.call, max_rows);
    state.set_busy(false);
    let ms = started.elapsed().as_secs_f64() * 1e3;
    state.calls.fetch_add(1, Ordering::Relaxed);
    state.slices.fetch_add(1, Ordering::Relaxed);
    s.compute_ms += ms;
    match ran {
        Ok(rows) => {
            state.succeeded();
            cost.observe(Cost::units(rows.div_ceil(n), rows), ms);
            if !s.call.is_done() {
                return Some(s);
            }
            let first = s.first_slice.unwrap_or(started);
            let done = policy
                .finish_sliced(s.call)
                .map(|out| Done {
                    out,
                    compute_ms: s.compute_ms,
                    queue_ms: (first - s.enqueued).as_secs_f64() * 1e3,
                    batched_with: 1,
                })
                .map_err(|e| e.to_string());
            let _ = s.reply.send(done);
        }
        Err(e) => {
            let _ = s.reply.send(Err(e.to_string()));
        }
    }
    None
}

/// Rows of a slice predicted within `slice_ms` (at least one): whole observations of `n` rows
/// when one fits, else part of one.
fn slice_rows(cost: &Cost, slice_ms: f64, n: usize) -> usize {
    let per_row_ms = cost.per_unit_us() / 1e3;
    let rows = (slice_ms / per_row_ms.max(1e-9)).floor() as usize;
    // Each observation in a slice costs a unit too.
    let rows = rows.saturating_sub(rows.div_ceil(n.max(1)));
    rows.max(1)
}

/// Measures the per-unit time of this policy on this machine: a few calls of `rows` chunks for one
/// observation of zeros (the first one warms up), the fastest kept.
pub fn measure(policy: &mut Policy, rows: usize) -> nina_runtime::Result<f64> {
    use nina_runtime::policy::{Noise, Request};
    let rules = policy.rules().clone();
    let req = || -> Request<'static> {
        let h = vec![0.0f32; rules.shape.vlm_dim];
        // Without log p: a baseline (FLOWER, MSE) has none, and for a flow it costs little more.
        let r = Request::sample(h, 1, rows)
            .with_noise(Noise::Seed(0))
            .with_log_prob(false);
        match &rules.encoder {
            Some(e) => r.with_obs(nina_runtime::policy::Observation::State {
                states: vec![0.0f32; e.config.state_dim].into(),
                tasks: vec![0usize].into(),
            }),
            None => r,
        }
    };
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        policy.run(req())?;
        best = best.min(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(best / Cost::units(1, rows) as f64)
}
