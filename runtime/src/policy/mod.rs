//! The policy layer: the one way in for every front end (the CLI, the server, the browser binding,
//! the Python package). A [`Policy`] owns a model's [`Rules`] and one execution path:
//!
//! 1. [`Rules::prepare`] validates a [`Request`] and prepares its inputs (the encoder rule, the
//!    noise rule, the temperature rule, every length, finiteness check and [`Limits`] bound);
//! 2. the executor runs the prepared rows ([`Policy::execute`], [`Policy::execute_batch`] for a
//!    server's merged requests, [`Policy::execute_async`] where the device must be awaited);
//! 3. [`Rules::finish`] checks the outputs (never a NaN or infinity as a success), clamps, and says
//!    which backend produced them.
//!
//! Shapes: `h` is [B, vlm_dim]; actions, latents and noise are [B, n, T, D] flattened row-major (B
//! observations, n samples per observation), with T and D from the model's config.

pub mod auto;
pub mod info;
pub mod limits;
pub mod load;
pub mod noise;
pub mod request;
pub mod rules;

/// What a front end needs of the execution layer, named here so front ends import the policy layer
/// only: the backend a result came from, the path names and the backend choice.
pub use crate::exec::select::BackendChoice;
pub use crate::exec::{AdapterInfo, BackendInfo, ExecStats, PathKind};
pub use info::PolicyInfo;
pub use limits::Limits;
pub use load::{Loaded, Target};
/// The noise rule's generator, for the training crate's evaluation and for tests that reproduce a
/// request's noise; front ends draw noise through `Rules::prepare`.
pub use noise::{gaussian_noise, seeded_noise};
pub use request::{InputNames, Noise, Observation, Request, Work};
pub use rules::{Direction, Output, PolicyKind, Prepared, Raw, Returns, Rules};

use crate::config::FlowConfig;
use crate::error::Result;
use crate::exec::Executor;
use crate::model::encoder::ObsEncoder;
use crate::model::NinaModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::borrow::Cow;
use std::sync::Arc;

/// Sampled action chunks with their log-likelihoods (the convenience API's result).
#[derive(Clone, Debug, PartialEq)]
pub struct Samples {
    /// [B, n, T, D] flattened; clamped to [-1, 1] (the reference's final clamp; `Request::with_clamp(false)` for the raw inverse).
    pub actions: Vec<f32>,
    /// log p(x | h) of the unclamped sample x, [B, n], in nats.
    pub log_prob: Vec<f32>,
    /// B, the number of observations.
    pub n_obs: usize,
    /// n, the samples drawn per observation.
    pub n_samples: usize,
}

/// A loaded policy: its rules, one execution path, and its own noise stream.
pub struct Policy {
    rules: Arc<Rules>,
    exec: Box<dyn Executor>,
    /// The NinA model, for tracing where a non-finite output first appeared; `None` for baselines.
    model: Option<Arc<NinaModel>>,
    info: PolicyInfo,
    rng: ChaCha8Rng,
}

impl Policy {
    /// A NinA model on a given executor.
    pub fn new(model: Arc<NinaModel>, exec: Box<dyn Executor>) -> Self {
        let rules = Rules::new(
            model.config.clone(),
            model.encoder.clone(),
            PolicyKind::Nina,
        );
        let info = PolicyInfo::of_model(&model);
        Self::assemble(rules, exec, Some(model), info)
    }

    pub(crate) fn assemble(
        rules: Rules,
        exec: Box<dyn Executor>,
        model: Option<Arc<NinaModel>>,
        info: PolicyInfo,
    ) -> Self {
        Policy {
            rules: Arc::new(rules),
            exec,
            model,
            info,
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// The rules, shared: a server prepares requests with them on other threads.
    pub fn rules(&self) -> &Arc<Rules> {
        &self.rules
    }

    /// Replaces the request limits.
    pub fn set_limits(&mut self, limits: Limits) {
        Arc::make_mut(&mut self.rules).limits = limits;
    }

    /// What kind of policy this is (a NinA flow or one of the baselines).
    pub fn kind(&self) -> PolicyKind {
        self.rules.kind
    }

    /// The chunk shape (and, for NinA models, the flow's hyperparameters).
    pub fn config(&self) -> &FlowConfig {
        &self.rules.shape
    }

    /// The observation encoder the model carries, if any (it maps raw states to h).
    pub fn encoder(&self) -> Option<&ObsEncoder> {
        self.rules.encoder.as_ref()
    }

    /// The NinA model (`None` for the trained baselines).
    pub fn model(&self) -> Option<&Arc<NinaModel>> {
        self.model.as_ref()
    }

    /// The model's action statistics (`nina.action_stats`) for this head's action dimension, `None`
    /// when the file has none; malformed statistics are an error naming the field.
    pub fn action_stats(&self) -> Result<Option<crate::model::ActionStats>> {
        let d = self.config().action_dim;
        self.info()
            .action_stats
            .as_ref()
            .map(|v| crate::model::ActionStats::from_json(v, d))
            .transpose()
    }

    /// Parameters, format, card and provenance.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// The one description of the policy (`PolicyInfo::describe`: its info, config and encoder)
    /// that every front end starts from.
    pub fn describe(&self) -> serde_json::Value {
        self.info
            .describe(self.config(), self.encoder().map(|e| &e.config))
    }

    /// The path and adapter that produce this policy's results.
    pub fn backend(&self) -> &BackendInfo {
        self.exec.info()
    }

    /// Bytes of working memory the executor may hold after calls of at most `rows` rows
    /// ([`Executor::working_bytes`]): what a server reserves in its memory budget for the largest
    /// call it will make.
    pub fn working_bytes(&self, rows: usize) -> usize {
        self.exec.working_bytes(rows)
    }

    /// Device work of the last call (dispatches and submissions on the fused GPU path).
    pub fn stats(&self) -> ExecStats {
        self.exec.stats()
    }

    /// Restarts the policy's own noise stream (`Noise::Stream`).
    pub fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// The base noise a request of `n_obs` x `n_samples` with `Noise::Seed(seed)` draws, for a front end
    /// that merges seeded requests into one call with given noise (`Rules::base_noise`).
    pub fn base_noise(
        &self,
        seed: u64,
        n_obs: usize,
        n_samples: usize,
        temperature: f32,
        names: &InputNames,
    ) -> Result<Vec<f32>> {
        self.rules
            .base_noise(seed, n_obs, n_samples, temperature, names)
    }

    /// Validates and prepares a request with this policy's noise stream.
    pub fn prepare<'a>(&mut self, req: Request<'a>) -> Result<Prepared<'a>> {
        self.rules.prepare(req, &mut self.rng)
    }

    /// prepare, execute, finish.
    pub fn run(&mut self, req: Request<'_>) -> Result<Output> {
        let p = self.prepare(req)?;
        self.execute(&p)
    }

    /// The executor call for one prepared request, then `finish`.
    pub fn execute(&mut self, p: &Prepared<'_>) -> Result<Output> {
        let raw = self.call(p)?;
        self.finish(p, raw)
    }

    fn call(&mut self, p: &Prepared<'_>) -> Result<Raw> {
        Ok(match p.direction {
            Direction::Inverse => {
                let o = self.exec.inverse(&p.h, p.n_obs, &p.input, p.n_samples)?;
                Raw {
                    values: o.actions,
                    log_prob: o.log_prob,
                }
            }
            Direction::Forward => {
                let o = self.exec.forward(&p.h, p.n_obs, &p.input, p.n_samples)?;
                Raw {
                    values: o.latent,
                    log_prob: o.log_prob,
                }
            }
        })
    }

    /// Runs the next slice of `call`: at most `max_rows` of its rows (at least one), in order; a slice
    /// is whole observations, or part of one observation's samples when one observation has more
    /// rows than that. Returns the rows it ran. Between two slices the caller may run anything else
    /// on this policy (`nina serve` runs waiting small requests there); the finished call
    /// (`finish_sliced`) has the same values and log p as `execute` of the whole request, bit for bit.
    pub fn run_slice(&mut self, call: &mut SlicedCall<'_>, max_rows: usize) -> Result<usize> {
        let p = &call.prepared;
        let n = p.n_samples.max(1);
        let (obs, sample) = (call.done / n, call.done % n);
        let max_rows = max_rows.max(1);
        let (n_obs, n_samples) = if sample != 0 || max_rows < n {
            (1, (n - sample).min(max_rows))
        } else {
            ((max_rows / n).min(p.n_obs - obs), n)
        };
        let part = p.part(obs, n_obs, sample, n_samples, self.rules.flat_dim());
        let raw = self.call(&part)?;
        call.values.extend_from_slice(&raw.values);
        call.log_prob.extend_from_slice(&raw.log_prob);
        let rows = n_obs * n_samples;
        call.done += rows;
        Ok(rows)
    }

    /// The output of a call whose slices have all run (the same checks and finishing as
    /// `execute`); an error when rows are still to run.
    pub fn finish_sliced(&mut self, call: SlicedCall<'_>) -> Result<Output> {
        if !call.is_done() {
            return Err(crate::error::NinaError::Input {
                name: "sliced call".into(),
                reason: format!(
                    "finished after {} of its {} rows (run_slice until is_done)",
                    call.done,
                    call.rows()
                ),
            });
        }
        let raw = Raw {
            values: call.values,
            log_prob: call.log_prob,
        };
        self.finish(&call.prepared, raw)
    }

    /// `execute` where the device is awaited (the browser's WebGPU path); the CPU paths run at once.
    pub async fn execute_async(&mut self, p: &Prepared<'_>) -> Result<Output> {
        let raw = match p.direction {
            Direction::Inverse => {
                let o = self
                    .exec
                    .inverse_async(&p.h, p.n_obs, &p.input, p.n_samples)
                    .await?;
                Raw {
                    values: o.actions,
                    log_prob: o.log_prob,
                }
            }
            Direction::Forward => {
                let o = self
                    .exec
                    .forward_async(&p.h, p.n_obs, &p.input, p.n_samples)
                    .await?;
                Raw {
                    values: o.latent,
                    log_prob: o.log_prob,
                }
            }
        };
        self.finish(p, raw)
    }

    /// `run` with the device awaited.
    pub async fn run_async(&mut self, req: Request<'_>) -> Result<Output> {
        let p = self.prepare(req)?;
        self.execute_async(&p).await
    }

    /// `Rules::finish`, tracing a non-finite value back to the flow step where it first appeared.
    fn finish(&self, p: &Prepared<'_>, raw: Raw) -> Result<Output> {
        match self.rules.find_nonfinite(p, &raw) {
            None => Ok(self.rules.finish_checked(p, raw, self.exec.info())),
            Some(nf) => Err(self.rules.nonfinite_error(p, &nf, self.trace(p, &nf))),
        }
    }

    fn trace(&self, p: &Prepared<'_>, nf: &rules::NonFinite) -> Option<String> {
        let model = self.model.as_ref()?;
        let (v, f) = (self.rules.shape.vlm_dim, self.rules.flat_dim());
        let row = nf.obs * p.n_samples + nf.sample;
        let h = p.h.get(nf.obs * v..(nf.obs + 1) * v)?;
        let x = p.input.get(row * f..(row + 1) * f)?;
        crate::exec::cpu::CpuExec::new(model).trace_nonfinite(
            h,
            x,
            p.direction == Direction::Inverse,
        )
    }

    /// Runs several prepared requests (from any clients) with as few executor calls as possible:
    /// requests with the same direction and samples per observation become one call with their
    /// observations stacked. Each gets its own result in order, with the number of requests its
    /// executor call served; when a merged call fails, its requests run again one by one, so each
    /// gets the error of its own call only.
    pub fn execute_batch(&mut self, prepared: &[Prepared<'_>]) -> Vec<(Result<Output>, usize)> {
        let mut results: Vec<Option<(Result<Output>, usize)>> =
            (0..prepared.len()).map(|_| None).collect();
        let mut pending: Vec<usize> = (0..prepared.len()).collect();
        while let Some(&first) = pending.first() {
            let key = (prepared[first].direction, prepared[first].n_samples);
            let (group, rest): (Vec<usize>, Vec<usize>) = pending
                .into_iter()
                .partition(|&i| (prepared[i].direction, prepared[i].n_samples) == key);
            pending = rest;
            if group.len() == 1 {
                results[first] = Some((self.execute(&prepared[first]), 1));
                continue;
            }
            let count = group.len();
            let n_obs: usize = group.iter().map(|&i| prepared[i].n_obs).sum();
            let mut h = Vec::new();
            let mut input = Vec::new();
            for &i in &group {
                h.extend_from_slice(&prepared[i].h);
                input.extend_from_slice(&prepared[i].input);
            }
            let merged = Prepared {
                h: Cow::Owned(h),
                input: Cow::Owned(input),
                n_obs,
                ..prepared[first].clone()
            };
            match self.call(&merged) {
                Ok(raw) => {
                    let f = self.rules.flat_dim();
                    let mut row = 0;
                    for &i in &group {
                        let rows = prepared[i].rows();
                        let part = Raw {
                            values: raw.values[row * f..(row + rows) * f].to_vec(),
                            log_prob: raw.log_prob[row..row + rows].to_vec(),
                        };
                        row += rows;
                        results[i] = Some((self.finish(&prepared[i], part), count));
                    }
                }
                // A merged call that failed is run again one request at a time, so a request fails
                // only for what it asked, never because another client's work was merged with it.
                Err(_) => {
                    for &i in &group {
                        results[i] = Some((self.execute(&prepared[i]), 1));
                    }
                }
            }
        }
        results
            .into_iter()
            .map(|r| r.expect("every request is in one group"))
            .collect()
    }

    // The convenience API (tests, examples): h-in, Samples-out.

    fn samples(&mut self, req: Request<'_>) -> Result<Samples> {
        let o = self.run(req)?;
        Ok(Samples {
            actions: o.values,
            log_prob: o.log_prob.unwrap_or_default(),
            n_obs: o.n_obs,
            n_samples: o.n_samples,
        })
    }

    /// `n_samples` chunks per observation, z ~ N(0, temperature^2 I) from a fresh stream for
    /// `seed`, else from the policy's stream.
    pub fn sample(
        &mut self,
        h: &[f32],
        n_obs: usize,
        n_samples: usize,
        temperature: f32,
        seed: Option<u64>,
    ) -> Result<Samples> {
        let noise = seed.map_or(Noise::Stream, Noise::Seed);
        let req = Request::sample(h, n_obs, n_samples)
            .with_noise(noise)
            .with_temperature(temperature)
            .with_log_prob(self.kind().has_density());
        self.samples(req)
    }

    /// Runs the model's observation encoder: states `[B, state_dim]` and task ids `[B]` to h
    /// [B, vlm_dim], under the same checks as a request.
    pub fn encode(&self, states: &[f32], tasks: &[usize]) -> Result<Vec<f32>> {
        let req = Request::sample(Vec::new(), tasks.len(), 1).with_obs(Observation::State {
            states: states.into(),
            tasks: tasks.into(),
        });
        // The encoder runs in prepare; the throwaway stream keeps the policy's own untouched.
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        Ok(self
            .rules
            .prepare(
                req.with_noise(Noise::Seed(0)).with_log_prob(false),
                &mut rng,
            )?
            .h
            .into_owned())
    }
}

/// A prepared request run a slice of rows at a time (`Policy::run_slice`): the rows done so far and
/// their raw results.
pub struct SlicedCall<'a> {
    prepared: Prepared<'a>,
    done: usize,
    values: Vec<f32>,
    log_prob: Vec<f32>,
}

impl<'a> SlicedCall<'a> {
    /// A call of `prepared` with no rows run yet.
    pub fn new(prepared: Prepared<'a>) -> Self {
        SlicedCall {
            prepared,
            done: 0,
            values: Vec::new(),
            log_prob: Vec::new(),
        }
    }

    /// The request.
    pub fn prepared(&self) -> &Prepared<'a> {
        &self.prepared
    }

    /// All its rows (B x n).
    pub fn rows(&self) -> usize {
        self.prepared.rows()
    }

    /// The rows run so far.
    pub fn rows_done(&self) -> usize {
        self.done
    }

    /// Whether every row has run.
    pub fn is_done(&self) -> bool {
        self.done >= self.rows()
    }
}
