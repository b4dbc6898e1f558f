//! The model thread: one policy, fed by a queue of requests the connections have already prepared
//! (validated, encoded, noise drawn: `Rules::prepare`). Requests that arrive together, from any
//! clients, run as one batch through `Policy::execute_batch`; each gets its own finished result.

use nina_runtime::policy::{Output, Prepared};
use nina_runtime::Policy;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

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
pub fn run(mut policy: Policy, mut rx: mpsc::Receiver<Job>, opt: Options) {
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
        let results = policy.execute_batch(&prepared);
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
