//! The model thread: one executor, fed by a queue. Requests that arrive together (from any clients)
//! are run as one batch: jobs with the same samples-per-observation become one executor call with
//! their observations stacked; each job gets its own rows back.

use nina_runtime::Executor;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

pub enum Work {
    /// Sampling: z is [n_obs * n_samples, T, D] (noise already drawn by the connection).
    Inverse { z: Vec<f32>, clamp: bool },
    /// Density of the given chunks.
    Forward { x: Vec<f32> },
}

pub struct Job {
    pub h: Vec<f32>,
    pub n_obs: usize,
    pub n_samples: usize,
    pub work: Work,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<Done, String>>,
}

pub struct Done {
    /// Actions (inverse) or latents (forward), [n_obs * n_samples, T, D].
    pub data: Vec<f32>,
    pub log_prob: Vec<f32>,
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
pub fn run(mut exec: Box<dyn Executor>, mut rx: mpsc::Receiver<Job>, opt: Options) {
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
        // Group compatible jobs: same direction and samples per observation.
        while !jobs.is_empty() {
            let fwd = matches!(jobs[0].work, Work::Forward { .. });
            let n = jobs[0].n_samples;
            let (group, rest): (Vec<Job>, Vec<Job>) = jobs
                .into_iter()
                .partition(|j| j.n_samples == n && matches!(j.work, Work::Forward { .. }) == fwd);
            jobs = rest;
            serve(exec.as_mut(), group, n, fwd);
        }
    }
}

fn serve(exec: &mut dyn Executor, group: Vec<Job>, n_samples: usize, forward: bool) {
    let started = Instant::now();
    let n_obs: usize = group.iter().map(|j| j.n_obs).sum();
    let mut h = Vec::new();
    let mut input = Vec::new();
    for j in &group {
        h.extend_from_slice(&j.h);
        match &j.work {
            Work::Inverse { z, .. } => input.extend_from_slice(z),
            Work::Forward { x } => input.extend_from_slice(x),
        }
    }
    let result = if forward {
        exec.forward(&h, n_obs, &input, n_samples)
            .map(|o| (o.latent, o.log_prob))
    } else {
        exec.inverse(&h, n_obs, &input, n_samples)
            .map(|o| (o.actions, o.log_prob))
    };
    let compute_ms = started.elapsed().as_secs_f64() * 1e3;
    let count = group.len();
    match result {
        Ok((data, lp)) => {
            let per_row = data.len() / (n_obs * n_samples).max(1);
            let mut row = 0;
            for j in group {
                let rows = j.n_obs * n_samples;
                let mut d = data[row * per_row..(row + rows) * per_row].to_vec();
                if let Work::Inverse { clamp: true, .. } = j.work {
                    d.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
                }
                let done = Done {
                    data: d,
                    log_prob: lp[row..row + rows].to_vec(),
                    compute_ms,
                    queue_ms: (started - j.enqueued).as_secs_f64() * 1e3,
                    batched_with: count,
                };
                // A client that went away mid-request just does not get its reply.
                let _ = j.reply.send(Ok(done));
                row += rows;
            }
        }
        Err(e) => {
            for j in group {
                let _ = j.reply.send(Err(e.to_string()));
            }
        }
    }
}
