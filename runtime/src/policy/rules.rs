//! The two pure steps around an executor call, shared by every front end:
//!
//! - [`Rules::prepare`] validates a request and prepares its inputs, in an order that never spends
//!   work or memory on a request it will refuse: counts and limits (checked arithmetic), input
//!   lengths, finiteness, the encoder (raw state to h), then the noise;
//! - [`Rules::finish`] checks the executor's outputs (no NaN or infinity is ever a success), applies
//!   the final clamp, drops a log p the policy does not have, and records the backend.
//!
//! A `Rules` holds no executor: a server keeps one per process and prepares requests on its
//! connection tasks, then batches the prepared work on its model thread.

use super::limits::Limits;
use super::noise;
use super::request::{InputNames, Noise, Observation, Request, Work};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::BackendInfo;
pub use crate::io::PolicyKind;
use crate::model::encoder::ObsEncoder;
use rand_chacha::ChaCha8Rng;
use std::borrow::Cow;

/// The direction of the executor call a prepared request needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Sampling: x = flow^-1(z | h).
    Inverse,
    /// Density: z = flow(x | h).
    Forward,
}

/// What the caller gets back, beside the values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Returns {
    /// Sampled action chunks (from the inverse).
    Actions,
    /// Only log p of given chunks; the values are dropped.
    LogProb,
    /// The latents z of given chunks (from the forward), with log p.
    Latent,
}

/// A validated request with its inputs ready: h for every observation and the rows for the executor
/// (noise for sampling, chunks for density).
#[derive(Clone, Debug)]
pub struct Prepared<'a> {
    /// `[B, vlm_dim]` embeddings (raw states already through the encoder).
    pub h: Cow<'a, [f32]>,
    /// B, the number of observations.
    pub n_obs: usize,
    /// n, rows per observation (resolved, never `None`).
    pub n_samples: usize,
    /// Which executor call to make.
    pub direction: Direction,
    /// [B, n, T, D]: z for `Inverse`, x for `Forward`.
    pub input: Cow<'a, [f32]>,
    /// What the output's values are.
    pub returns: Returns,
    /// Whether `finish` clamps sampled actions to [-1, 1].
    pub clamp: bool,
    /// Whether log p is returned (always for density requests).
    pub log_prob: bool,
    /// Whether the noise was the caller's (for saying why an output overflowed).
    pub given_noise: bool,
    /// The request's input names, for error messages.
    pub names: InputNames,
}

impl Prepared<'_> {
    /// An owned copy, for sending to another thread.
    pub fn into_owned(self) -> Prepared<'static> {
        let mut p = self.with_data(
            Cow::Borrowed(&[]),
            Cow::Borrowed(&[]),
            self.n_obs,
            self.n_samples,
        );
        // Moved, not copied, when already owned (a large request's noise).
        p.h = Cow::Owned(self.h.into_owned());
        p.input = Cow::Owned(self.input.into_owned());
        p
    }

    /// This request's rules (direction, returns, clamp, log p, names) on other data.
    fn with_data<'b>(
        &self,
        h: Cow<'b, [f32]>,
        input: Cow<'b, [f32]>,
        n_obs: usize,
        n_samples: usize,
    ) -> Prepared<'b> {
        Prepared {
            h,
            input,
            n_obs,
            n_samples,
            direction: self.direction,
            returns: self.returns,
            clamp: self.clamp,
            log_prob: self.log_prob,
            given_noise: self.given_noise,
            names: self.names,
        }
    }

    /// Executor rows: B x n.
    pub fn rows(&self) -> usize {
        self.n_obs * self.n_samples
    }

    /// The part of this request that is `n_obs` observations from observation `obs`, each with
    /// `n_samples` of its rows from row `sample` within it (a whole observation: `sample` 0 and
    /// `n_samples == self.n_samples`; part of one: `n_obs` 1), borrowing this request's data. Each
    /// row's result depends only on its own input row and its observation, so running the parts
    /// gives the whole request's rows bit for bit (`Policy::run_slice`). `flat` is T x D.
    pub fn part(
        &self,
        obs: usize,
        n_obs: usize,
        sample: usize,
        n_samples: usize,
        flat: usize,
    ) -> Prepared<'_> {
        debug_assert!(n_obs == 1 || (sample == 0 && n_samples == self.n_samples));
        debug_assert!(obs + n_obs <= self.n_obs && sample + n_samples <= self.n_samples);
        let hd = self.h.len() / self.n_obs.max(1);
        let row = obs * self.n_samples + sample;
        self.with_data(
            Cow::Borrowed(&self.h[obs * hd..(obs + n_obs) * hd]),
            Cow::Borrowed(&self.input[row * flat..(row + n_obs * n_samples) * flat]),
            n_obs,
            n_samples,
        )
    }
}

/// An executor's raw result for one prepared request: [rows, T, D] values and one log p per row.
#[derive(Clone, Debug)]
pub struct Raw {
    /// `[rows, T, D]`: unclamped actions (inverse) or latents (forward).
    pub values: Vec<f32>,
    /// One log p per row, in nats (NaN for baselines without a density).
    pub log_prob: Vec<f32>,
}

/// A finished result.
#[derive(Clone, Debug, PartialEq)]
pub struct Output {
    /// Actions (clamped when asked) or latents, [B, n, T, D] row-major; empty for `log_prob` requests.
    pub values: Vec<f32>,
    /// log p in nats, [B, n]; `None` when not asked or the policy has no density.
    pub log_prob: Option<Vec<f32>>,
    /// B, the number of observations.
    pub n_obs: usize,
    /// n, the samples (or given chunks) per observation.
    pub n_samples: usize,
    /// What produced it.
    pub backend: BackendInfo,
}

/// Where a non-finite output value appeared, for the error message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NonFinite {
    /// Which output: `"action"`, `"latent"` or `"log p"`.
    pub what: &'static str,
    /// The observation index.
    pub obs: usize,
    /// The sample index within that observation.
    pub sample: usize,
    /// (t, d) within the chunk, for actions and latents.
    pub at: Option<(usize, usize)>,
}

/// One policy's rules: its shape, encoder, kind and limits.
#[derive(Clone, Debug)]
pub struct Rules {
    /// The chunk shape and conditioning width (T, D, vlm_dim); the flow fields for NinA models.
    pub shape: FlowConfig,
    /// The observation encoder that turns raw states into h, if the model has one.
    pub encoder: Option<ObsEncoder>,
    /// The policy kind, which decides whether log p exists.
    pub kind: PolicyKind,
    /// The request size bounds `prepare` enforces.
    pub limits: Limits,
}

fn len_of(n: usize, width: usize) -> Option<usize> {
    n.checked_mul(width)
}

fn expect_len(name: &str, got: usize, n: usize, what: &str, width: usize) -> Result<()> {
    match len_of(n, width) {
        Some(want) if want == got => Ok(()),
        Some(want) => Err(NinaError::input(
            name,
            format!("expected {n} x {width} = {want} values ({what}), got {got}"),
        )),
        None => Err(NinaError::input(name, "the declared sizes overflow")),
    }
}

impl Rules {
    /// Rules for a policy of `shape`, `encoder` and `kind`, with the default [`Limits`].
    pub fn new(shape: FlowConfig, encoder: Option<ObsEncoder>, kind: PolicyKind) -> Self {
        Rules {
            shape,
            encoder,
            kind,
            limits: Limits::default(),
        }
    }

    /// F = T x D.
    pub fn flat_dim(&self) -> usize {
        self.shape.flat_dim()
    }

    /// The base noise a request of `n_obs` observations x `n_samples` samples with `Noise::Seed(seed)`
    /// draws in `prepare`, for a caller that merges seeded requests into one call with given noise
    /// (a batching server): the same limits, memory and temperature checks first, then the same draw.
    pub fn base_noise(
        &self,
        seed: u64,
        n_obs: usize,
        n_samples: usize,
        temperature: f32,
        n: &InputNames,
    ) -> Result<Vec<f32>> {
        let f = self.flat_dim();
        let rows = self.limits.check(n_obs, n_samples, f, n.batch, n.samples)?;
        super::limits::check_memory(rows, f, n.samples)?;
        use rand::SeedableRng;
        noise::draw(
            &mut ChaCha8Rng::seed_from_u64(seed),
            rows * f,
            temperature,
            n.temperature,
        )
    }

    /// n of a request: the count it gives, or (`n_samples: None`) as many chunks per observation
    /// as its given noise or chunks hold, which must be a whole number.
    pub fn sample_count(&self, req: &Request<'_>) -> Result<usize> {
        if let Some(n) = req.n_samples {
            return Ok(n);
        }
        let names = req.names;
        let (name, len) = match &req.work {
            Work::Sample {
                noise: Noise::Given(z),
                ..
            } => (names.noise, z.len()),
            Work::LogProb { actions } | Work::Latent { actions } => (names.actions, actions.len()),
            Work::Sample { .. } => return Err(NinaError::input(
                names.samples,
                "missing: give the number of samples (only given noise or chunks count themselves)",
            )),
        };
        let (t, d) = (self.shape.act_window_size, self.shape.action_dim);
        match len_of(req.n_obs, self.flat_dim()) {
            Some(per) if per > 0 && len % per == 0 && len > 0 => Ok(len / per),
            _ => Err(NinaError::input(
                name,
                format!(
                    "expected a whole number of chunks of {t} x {d} values for each of {} observations, got {len} values",
                    req.n_obs
                ),
            )),
        }
    }

    /// Validates `req` and prepares its inputs. Nothing proportional to the request's declared
    /// sizes is allocated before they pass the limits and match the arrays actually given; the noise
    /// is drawn last, from `stream` for `Noise::Stream` (which is left untouched by a refusal).
    pub fn prepare<'a>(&self, req: Request<'a>, stream: &mut ChaCha8Rng) -> Result<Prepared<'a>> {
        let n = req.names;
        let f = self.flat_dim();
        let n_samples = self.sample_count(&req)?;
        let rows = self
            .limits
            .check(req.n_obs, n_samples, f, n.batch, n.samples)?;
        super::limits::check_memory(rows, f, n.samples)?;
        let needs_density = !matches!(
            req.work,
            Work::Sample {
                log_prob: false,
                ..
            }
        );
        if needs_density && !self.kind.has_density() {
            let name = match req.work {
                Work::Sample { .. } => n.log_prob,
                _ => n.actions,
            };
            return Err(NinaError::input(
                name,
                format!(
                    "a `{}` policy has no exact log-likelihood (only NinA flows do)",
                    self.kind.as_str()
                ),
            ));
        }
        // Check the given chunks before any encoder work.
        let chunk_what = |s: &str| {
            format!(
                "{} observations x {} samples x {} x {}{s}",
                req.n_obs, n_samples, self.shape.act_window_size, self.shape.action_dim
            )
        };
        let chunks = |name: &str, x: &[f32]| -> Result<()> {
            expect_len(name, x.len(), rows, &chunk_what(""), f)?;
            crate::error::check_finite(
                name,
                x,
                &[
                    req.n_obs,
                    n_samples,
                    self.shape.act_window_size,
                    self.shape.action_dim,
                ],
            )
        };
        match &req.work {
            Work::Sample {
                noise: Noise::Given(z),
                temperature,
                ..
            } => {
                noise::check_temperature(*temperature, n.temperature)?;
                chunks(n.noise, z)?;
            }
            Work::Sample { temperature, .. } => {
                noise::check_temperature(*temperature, n.temperature)?
            }
            Work::LogProb { actions } | Work::Latent { actions } => chunks(n.actions, actions)?,
        }
        let h = self.embeddings(req.obs, req.n_obs, &n)?;
        let (direction, input, returns, clamp, log_prob, given_noise) = match req.work {
            Work::Sample {
                noise: nz,
                temperature,
                clamp,
                log_prob,
            } => {
                let (z, given) = match nz {
                    Noise::Given(z) => (z, true),
                    Noise::Seed(s) => {
                        use rand::SeedableRng;
                        let mut rng = ChaCha8Rng::seed_from_u64(s);
                        (
                            Cow::Owned(noise::draw(
                                &mut rng,
                                rows * f,
                                temperature,
                                n.temperature,
                            )?),
                            false,
                        )
                    }
                    Noise::Stream => (
                        Cow::Owned(noise::draw(stream, rows * f, temperature, n.temperature)?),
                        false,
                    ),
                };
                (
                    Direction::Inverse,
                    z,
                    Returns::Actions,
                    clamp,
                    log_prob,
                    given,
                )
            }
            Work::LogProb { actions } => (
                Direction::Forward,
                actions,
                Returns::LogProb,
                false,
                true,
                false,
            ),
            Work::Latent { actions } => (
                Direction::Forward,
                actions,
                Returns::Latent,
                false,
                true,
                false,
            ),
        };
        Ok(Prepared {
            h,
            n_obs: req.n_obs,
            n_samples,
            direction,
            input,
            returns,
            clamp,
            log_prob,
            given_noise,
            names: n,
        })
    }

    /// h for the request's observations: the embeddings as given, or the raw states through the
    /// model's encoder (checked before and after).
    fn embeddings<'a>(
        &self,
        obs: Observation<'a>,
        n_obs: usize,
        n: &InputNames,
    ) -> Result<Cow<'a, [f32]>> {
        let v = self.shape.vlm_dim;
        match obs {
            Observation::H(h) => {
                expect_len(n.h, h.len(), n_obs, "observations x vlm_dim", v)?;
                crate::error::check_finite(n.h, &h, &[n_obs, v])?;
                Ok(h)
            }
            Observation::State { states, tasks } => {
                let enc = self.encoder.as_ref().ok_or_else(|| {
                    NinaError::input(
                        n.obs,
                        format!(
                            "this model has no observation encoder; send the embedding `{}` ({v} values per observation) instead",
                            n.h
                        ),
                    )
                })?;
                self.encode(enc, &states, &tasks, n_obs, n).map(Cow::Owned)
            }
            Observation::Either { values, tasks } => {
                let fits_state = self
                    .encoder
                    .as_ref()
                    .is_some_and(|e| len_of(n_obs, e.config.state_dim) == Some(values.len()));
                if let (true, Some(enc)) = (fits_state, &self.encoder) {
                    return self.encode(enc, &values, &tasks, n_obs, n).map(Cow::Owned);
                }
                if len_of(n_obs, v) == Some(values.len()) {
                    crate::error::check_finite(n.h, &values, &[n_obs, v])?;
                    return Ok(values);
                }
                let per = if n_obs == 1 {
                    String::new()
                } else {
                    format!(" per observation, {n_obs} observations")
                };
                Err(NinaError::input(
                    n.obs,
                    match &self.encoder {
                        Some(e) => format!(
                            "expected the state ({} values) or h ({v} values){per}, got {}",
                            e.config.state_dim,
                            values.len()
                        ),
                        None => format!("expected h ({v} values){per}, got {} (this model has no observation encoder)", values.len()),
                    },
                ))
            }
        }
    }

    fn encode(
        &self,
        enc: &ObsEncoder,
        states: &[f32],
        tasks: &[usize],
        n_obs: usize,
        n: &InputNames,
    ) -> Result<Vec<f32>> {
        let sd = enc.config.state_dim;
        expect_len(n.obs, states.len(), n_obs, "observations x state_dim", sd)?;
        if tasks.len() != n_obs {
            return Err(NinaError::input(
                n.task,
                format!("{} task ids for {n_obs} observations", tasks.len()),
            ));
        }
        if let Some((i, &t)) = tasks
            .iter()
            .enumerate()
            .find(|(_, &t)| t >= enc.config.num_tasks.max(1))
        {
            let known = if enc.config.num_tasks == 0 {
                "the model is single-task: use 0".to_string()
            } else {
                format!(
                    "the model knows {} tasks: 0..{}",
                    enc.config.num_tasks,
                    enc.config.num_tasks - 1
                )
            };
            return Err(NinaError::input(
                n.task,
                format!("task id {t} (observation {i}) is out of range ({known})"),
            ));
        }
        crate::error::check_finite(n.obs, states, &[n_obs, sd])?;
        let h = enc.encode(states, tasks)?;
        let v = self.shape.vlm_dim;
        if let Some(i) = h.iter().position(|x| !x.is_finite()) {
            return Err(NinaError::input(
                n.obs,
                format!(
                    "the observation encoder's output for observation {} is not finite: the state is so far outside the encoder's range that its layers overflow f32",
                    i / v
                ),
            ));
        }
        Ok(h)
    }

    /// Where the first non-finite value of a raw result is, if any.
    pub fn find_nonfinite(&self, p: &Prepared<'_>, raw: &Raw) -> Option<NonFinite> {
        let (t, d) = (self.shape.act_window_size, self.shape.action_dim);
        let f = t * d;
        let n = p.n_samples.max(1);
        let values_matter = p.returns != Returns::LogProb;
        if values_matter {
            if let Some(i) = raw.values.iter().position(|v| !v.is_finite()) {
                let row = i / f;
                return Some(NonFinite {
                    what: if p.returns == Returns::Actions {
                        "action"
                    } else {
                        "latent"
                    },
                    obs: row / n,
                    sample: row % n,
                    at: Some(((i % f) / d, i % d)),
                });
            }
        }
        if p.log_prob && self.kind.has_density() {
            if let Some(row) = raw.log_prob.iter().position(|v| !v.is_finite()) {
                return Some(NonFinite {
                    what: "log p",
                    obs: row / n,
                    sample: row % n,
                    at: None,
                });
            }
        }
        None
    }

    /// The error for a non-finite output; `step` names the flow step where it first appeared when
    /// the caller could trace it.
    pub fn nonfinite_error(
        &self,
        p: &Prepared<'_>,
        nf: &NonFinite,
        step: Option<String>,
    ) -> NinaError {
        let at = nf
            .at
            .map(|(t, d)| format!(" at t={t}, d={d}"))
            .unwrap_or_default();
        let why = if p.given_noise {
            format!(
                "the given noise `{}` is so large that the flow overflows f32",
                p.names.noise
            )
        } else if p.direction == Direction::Forward {
            format!(
                "the chunks `{}` drive the model's layers past the range of f32",
                p.names.actions
            )
        } else {
            "the model's weights overflow f32 on this input".to_string()
        };
        let step = step.map(|s| format!(", first at {s}")).unwrap_or_default();
        NinaError::NonFiniteOutput {
            reason: format!(
                "the {} of sample {} of observation {} is not finite{at}{step}: {why}",
                nf.what, nf.sample, nf.obs
            ),
        }
    }

    /// Checks and finishes one raw result: non-finite values are an error, the clamp is applied,
    /// log p kept only when asked and defined.
    pub fn finish(&self, p: &Prepared<'_>, raw: Raw, backend: &BackendInfo) -> Result<Output> {
        if let Some(nf) = self.find_nonfinite(p, &raw) {
            return Err(self.nonfinite_error(p, &nf, None));
        }
        Ok(self.finish_checked(p, raw, backend))
    }

    /// `finish` for a result already known to be finite.
    pub fn finish_checked(&self, p: &Prepared<'_>, raw: Raw, backend: &BackendInfo) -> Output {
        let mut values = raw.values;
        match p.returns {
            Returns::Actions if p.clamp => values.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0)),
            Returns::LogProb => values = Vec::new(),
            _ => {}
        }
        let log_prob = (p.log_prob && self.kind.has_density()).then_some(raw.log_prob);
        Output {
            values,
            log_prob,
            n_obs: p.n_obs,
            n_samples: p.n_samples,
            backend: backend.clone(),
        }
    }
}
