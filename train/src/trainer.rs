//! The training loop on burn's Autodiff, generic over the backend: seeded batches (each step's batch,
//! noise and dropout come from a stream keyed by the step, so a resumed run is the same run),
//! two AdamW groups (decay / no decay), the tri-stage schedule, the EMA, checkpoints and resume.

use crate::data::{Dataset, Sample};
use crate::models::{Arch, Batch, Policy};
use crate::optim::{ema_decay, groups, AdamWParams, Ema, FusedAdamW, HostStep, TriStage};
use anyhow::{Context, Result};
use burn::module::{AutodiffModule, Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::adaptor::OptimizerAdaptor;
use burn::optim::{GradientsParams, Optimizer};
use burn::prelude::*;
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Hyperparameters of one run (the reference recipe's defaults; `lr` is the schedule's peak).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Hyper {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub sigma: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// NinA-Transformer conditioner dropout (attention, residual and head dropouts alike; the
    /// reference uses 0.1). Other kinds have none. Runs saved before this field default to 0.1.
    #[serde(default = "reference_dropout")]
    pub dropout: f64,
    /// The last `cooldown` steps anneal the learning rate linearly to zero (0: the reference's
    /// schedule, which ends at half its peak). Runs saved before this field have 0.
    #[serde(default)]
    pub cooldown: usize,
    /// Clamp the noised chunk to [-1, 1] before the likelihood, as the reference does (NinA only).
    /// Off, x + sigma eps is scored as it is: actions saturated at +-1 (a quarter to 70% of
    /// MetaWorld's) become Gaussian bumps instead of point masses the flow keeps sharpening.
    /// Runs saved before this field clamped.
    #[serde(default = "clamp_by_default")]
    pub noise_clamp: bool,
    /// Data-parallel shards per step: each step's batch is cut into this many contiguous row
    /// ranges, each shard's loss and gradients run on its own thread (on its own copy of the
    /// graph's leaves), and the gradients are averaged, weighted by rows, before one optimiser
    /// step. The same batch, noise and loss as one shard, up to the rounding of that average; a
    /// resumed run keeps its own count, so it stays the same run. Runs saved before this field: 1.
    #[serde(default = "one_shard")]
    pub threads: usize,
    /// Every this many steps, score the EMA weights (what is exported) on the held-out episodes
    /// (`Trainer::heldout_loss`) and record it in `State::heldout` (0: never).
    #[serde(default)]
    pub eval_every: usize,
    /// Stop when the held-out loss has not improved on its best for this many evaluations in a
    /// row (0: run every step). Needs `eval_every`.
    #[serde(default)]
    pub patience: usize,
}

/// The most data-parallel shards a step may use.
pub const MAX_THREADS: usize = 256;

fn one_shard() -> usize {
    1
}

fn clamp_by_default() -> bool {
    true
}

fn reference_dropout() -> f64 {
    nina_runtime::flow::TransDropout::REFERENCE.attn
}

impl Default for Hyper {
    fn default() -> Self {
        Hyper {
            steps: 50_000,
            batch: 80,
            lr: 2e-5,
            weight_decay: 0.05,
            sigma: 0.03,
            seed: 42,
            checkpoint_every: 1_000,
            dropout: reference_dropout(),
            cooldown: 0,
            noise_clamp: true,
            threads: 1,
            eval_every: 0,
            patience: 0,
        }
    }
}

/// What a checkpoint directory's `state.json` holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct State {
    pub arch: Arch,
    pub hyper: Hyper,
    pub data: String,
    pub step: usize,
    /// (step, mean training loss over the last logging window).
    pub losses: Vec<(usize, f64)>,
    pub samples_per_s: f64,
    /// Every resume that changed the run (`Reschedule`), with the step it applied from, so a model
    /// card can say which settings held over which steps (`hyper` holds the latest). Empty in
    /// runs saved before it existed.
    #[serde(default)]
    pub reschedules: Vec<(usize, Reschedule)>,
    /// The exported policy this run started from (`Trainer::from_export`): its file and what its
    /// model card says it is; `None` for a run from fresh weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<serde_json::Value>,
    /// (step, held-out loss of the EMA weights) at every `Hyper::eval_every` steps.
    #[serde(default)]
    pub heldout: Vec<(usize, f64)>,
    /// The step at which `Hyper::patience` stopped the run, if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_early: Option<usize>,
    /// Training wall time over every sitting of the run, in seconds (runs saved before it: 0).
    #[serde(default)]
    pub wall_s: f64,
}

type Opt<B> = OptimizerAdaptor<FusedAdamW, Policy<B>, B>;

/// `NINA_TRAIN_PLAIN_STEP=1`: the optimiser and the EMA as burn's tensor operations even on a host
/// backend (for A/B timing; [`Trainer::with_tensor_step`] does the same for one trainer).
fn plain_step() -> bool {
    std::env::var_os("NINA_TRAIN_PLAIN_STEP").is_some_and(|v| v == "1")
}

pub struct Trainer<B: AutodiffBackend> {
    pub state: State,
    pub model: Policy<B>,
    /// The tensor path's EMA (on a host backend only its module's shapes and ids are used: the
    /// values live in `host`); read the EMA with [`Trainer::valid_ema`].
    ema: Ema<B, Policy<B>>,
    opt_decay: Opt<B>,
    opt_nodecay: Opt<B>,
    /// On a host backend, the optimiser and the EMA as one pass ([`HostStep`]); `None`: the
    /// tensor path (`opt_decay`, `opt_nodecay`, `ema`).
    host: Option<HostStep>,
    decay_ids: Vec<ParamId>,
    nodecay_ids: Vec<ParamId>,
    sched: TriStage,
    data: Arc<Dataset>,
    train: Vec<Sample>,
    device: B::Device,
}

fn recorder() -> NamedMpkFileRecorder<FullPrecisionSettings> {
    NamedMpkFileRecorder::new()
}

impl<B: AutodiffBackend> Trainer<B> {
    pub fn new(
        arch: Arch,
        hyper: Hyper,
        data: Arc<Dataset>,
        data_path: &str,
        device: B::Device,
    ) -> Result<Self> {
        let model = Policy::<B>::init(&arch, hyper.seed, hyper.dropout, &device)?;
        Self::with_model(model, arch, hyper, data, data_path, device)
    }

    /// A new run that starts from an exported policy's weights (fine-tuning, or more training on
    /// more data): the architecture, observation normalization and weights are the file's; `hyper`
    /// is this run's (`hyper.dropout` applies to a NinA-Transformer's conditioner). The dataset must
    /// have the file's observation and action sizes and task count. The optimizer starts fresh, and
    /// the EMA starts at the file's weights.
    pub fn from_export(
        path: &Path,
        hyper: Hyper,
        data: Arc<Dataset>,
        data_path: &str,
        device: B::Device,
    ) -> Result<Self> {
        let (model, arch, card) =
            crate::export::load_for_training::<B>(path, hyper.dropout, &device)?;
        let e = &arch.encoder;
        let problems: Vec<String> = [
            ("observation size", e.state_dim, data.state_dim),
            ("action size", arch.action_dim, data.action_dim),
            ("task count", e.num_tasks, crate::encoder_tasks(&data)),
        ]
        .into_iter()
        .filter(|(_, a, b)| a != b)
        .map(|(what, a, b)| format!("{what} {a} (the dataset's: {b})"))
        .collect();
        anyhow::ensure!(
            problems.is_empty(),
            "{} does not fit this dataset: {}",
            path.display(),
            problems.join(", ")
        );
        let init = serde_json::json!({
            "file": path.display().to_string(),
            "name": card["name"],
            "kind": arch.kind.as_str(),
            "steps": card["training"]["steps"],
            "data": card["data"]["file"],
        });
        let mut t = Self::with_model(model, arch, hyper, data, data_path, device)?;
        t.state.init = Some(init);
        Ok(t)
    }

    fn with_model(
        model: Policy<B>,
        arch: Arch,
        hyper: Hyper,
        data: Arc<Dataset>,
        data_path: &str,
        device: B::Device,
    ) -> Result<Self> {
        let (decay_ids, nodecay_ids, _) = groups::<B, _>(&model);
        let adam_params = |wd: f64| AdamWParams {
            beta_1: 0.9,
            beta_2: 0.95,
            epsilon: 1e-8,
            weight_decay: wd as f32,
        };
        let adam = |wd: f64| Opt::<B>::from(FusedAdamW::new(adam_params(wd), false));
        let host = (crate::optim::host_backend::<B>(&device) && !plain_step()).then(|| {
            HostStep::new(
                adam_params(hyper.weight_decay),
                adam_params(0.0),
                &decay_ids,
                &model,
            )
        });
        let train = data.samples(false);
        anyhow::ensure!(!train.is_empty(), "the dataset has no training episodes");
        anyhow::ensure!(
            hyper.cooldown <= hyper.steps,
            "a cooldown of {} steps does not fit in a run of {} steps",
            hyper.cooldown,
            hyper.steps
        );
        anyhow::ensure!(
            (1..=MAX_THREADS).contains(&hyper.threads),
            "threads must be in [1, {MAX_THREADS}], got {}",
            hyper.threads
        );
        anyhow::ensure!(
            hyper.threads == 1
                || !(arch.kind == crate::Kind::NinaTransformer && hyper.dropout > 0.0),
            "--threads {} needs a NinA-Transformer without conditioner dropout (--dropout 0): the \
             shards' dropout masks would come from one shared generator in whatever order the \
             threads reach it, and the run could not be repeated or resumed exactly",
            hyper.threads
        );
        anyhow::ensure!(
            hyper.sigma.is_finite() && hyper.sigma >= 0.0,
            "the action noise sigma must be a finite number >= 0, got {}",
            hyper.sigma
        );
        Ok(Trainer {
            ema: Ema::new(&model),
            host,
            opt_decay: adam(hyper.weight_decay),
            opt_nodecay: adam(0.0),
            sched: TriStage::reference(hyper.lr, hyper.steps).with_cooldown(hyper.cooldown),
            state: State {
                arch,
                hyper,
                data: data_path.to_string(),
                step: 0,
                losses: Vec::new(),
                samples_per_s: 0.0,
                reschedules: Vec::new(),
                init: None,
                heldout: Vec::new(),
                stopped_early: None,
                wall_s: 0.0,
            },
            model,
            decay_ids,
            nodecay_ids,
            data,
            train,
            device,
        })
    }

    /// The seeded batch of step `k`.
    pub fn batch(&self, k: usize) -> Batch<B> {
        let host = self.host_batch(k);
        host.rows(0..host.n, &self.device)
    }

    /// The seeded batch of step `k`, on the host.
    fn host_batch(&self, k: usize) -> HostBatch {
        let (a, h) = (&self.state.arch, &self.state.hyper);
        let mut rng = ChaCha8Rng::seed_from_u64(h.seed);
        rng.set_stream(k as u64 + 1);
        let n = h.batch;
        let f = a.horizon * a.action_dim;
        let sd = self.data.state_dim;
        let mut states = Vec::with_capacity(n * sd);
        let mut tasks = Vec::with_capacity(n);
        let mut chunks = Vec::with_capacity(n * f);
        for _ in 0..n {
            let s = self.train[rng.random_range(0..self.train.len())];
            states.extend_from_slice(self.data.state(s));
            tasks.push(self.data.episodes[s.episode].task as i64);
            self.data.chunk(s, a.horizon, &mut chunks);
        }
        let noise: Vec<f32> = (0..n * f)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        // Stratified times: t_b = (u + b / n) mod (1 - 1e-5).
        let u: f32 = rng.random();
        let t: Vec<f32> = (0..n)
            .map(|b| (u + b as f32 / n as f32) % (1.0 - 1e-5))
            .collect();
        HostBatch {
            n,
            sd,
            f,
            states,
            tasks,
            chunks,
            noise,
            t,
        }
    }

    /// The training loss of the EMA weights (the exported ones) on the held-out episodes: at most
    /// `HELDOUT_SAMPLES` of their steps, evenly spaced, each with noise from one fixed stream, so
    /// every evaluation of a run scores the same chunks with the same noise; `None` when the
    /// dataset holds none out.
    pub fn heldout_loss(&self) -> Option<f64> {
        let all = self.data.samples(true);
        if all.is_empty() {
            return None;
        }
        let stride = all.len().div_ceil(HELDOUT_SAMPLES);
        let picked: Vec<Sample> = all.into_iter().step_by(stride).collect();
        let (a, h) = (&self.state.arch, &self.state.hyper);
        let f = a.horizon * a.action_dim;
        let mut rng = ChaCha8Rng::seed_from_u64(h.seed ^ 0x4e1d_0a7e);
        let model = &self.valid_ema();
        let device = &self.device;
        let (mut total, mut rows) = (0.0, 0usize);
        for part in picked.chunks(256) {
            let n = part.len();
            let mut host = HostBatch {
                n,
                sd: self.data.state_dim,
                f,
                states: Vec::with_capacity(n * self.data.state_dim),
                tasks: Vec::with_capacity(n),
                chunks: Vec::with_capacity(n * f),
                noise: (0..n * f)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect(),
                t: (0..n).map(|_| rng.random::<f32>() * (1.0 - 1e-5)).collect(),
            };
            for &s in part {
                host.states.extend_from_slice(self.data.state(s));
                host.tasks.push(self.data.episodes[s.episode].task as i64);
                self.data.chunk(s, a.horizon, &mut host.chunks);
            }
            let batch = host.rows::<B::InnerBackend>(0..n, device);
            total += scalar(&model.loss(&batch, h.sigma, h.noise_clamp)) * n as f64;
            rows += n;
        }
        Some(total / rows as f64)
    }

    /// One optimiser step; returns the loss.
    pub fn step(&mut self) -> f64 {
        let k = self.state.step;
        let h = &self.state.hyper;
        B::seed(
            &self.device,
            h.seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let prof = std::env::var_os("NINA_TRAIN_PROFILE").is_some();
        let t0 = Instant::now();
        let host = self.host_batch(k);
        let (sigma, clamp) = (h.sigma, h.noise_clamp);
        let shards = shard_ranges(host.n, h.threads);
        // (rows, loss, decay grads, no-decay grads) of each shard.
        let parts: Vec<(f64, f64, GradientsParams, GradientsParams)> = if shards.len() == 1 {
            let batch = host.rows(0..host.n, &self.device);
            let loss = self.model.loss(&batch, sigma, clamp);
            let value = scalar(&loss);
            let mut grads = loss.backward();
            let gd = GradientsParams::from_params(&mut grads, &self.model, &self.decay_ids);
            let gn = GradientsParams::from_params(&mut grads, &self.model, &self.nodecay_ids);
            vec![(host.n as f64, value, gd, gn)]
        } else {
            // Shard 0 on this thread with the model itself; the others each on a thread with a
            // copy whose parameters are fresh graph leaves (same ids, same values, no copy of
            // the data), so the shards' graphs never merge and their passes run apart.
            let (model, device) = (&self.model, &self.device);
            let (decay_ids, nodecay_ids) = (&self.decay_ids, &self.nodecay_ids);
            let run = |m: &Policy<B>, r: std::ops::Range<usize>| {
                let rows = r.len() as f64;
                let loss = m.loss(&host.rows(r, device), sigma, clamp);
                let value = scalar(&loss);
                let mut grads = loss.backward();
                let gd = GradientsParams::from_params(&mut grads, m, decay_ids);
                let gn = GradientsParams::from_params(&mut grads, m, nodecay_ids);
                (rows, value, gd, gn)
            };
            let parts: Vec<_> = std::thread::scope(|scope| {
                let handles: Vec<_> = shards[1..]
                    .iter()
                    .cloned()
                    .map(|r| {
                        scope.spawn(move || {
                            // The copy's leaves are made on the thread that backpropagates them
                            // (each thread keeps its own graphs: vendor/burn-autodiff).
                            let replica = model.clone().map(&mut FreshLeaves);
                            run(&replica, r)
                        })
                    })
                    .collect();
                let first = run(model, shards[0].clone());
                std::iter::once(first)
                    .chain(
                        handles
                            .into_iter()
                            .map(|h| h.join().expect("a shard's thread")),
                    )
                    .collect()
            });
            parts
        };
        let n = host.n as f64;
        let value = if parts.len() == 1 {
            parts[0].1
        } else {
            parts.iter().map(|(r, v, _, _)| r * v).sum::<f64>() / n
        };
        let t1 = Instant::now();
        let lr = self.sched.lr(k);
        let t2;
        if let Some(host) = &mut self.host {
            // The shards' gradients are averaged in the same pass (weights rows / n; one shard: 1).
            let one = parts.len() == 1;
            let (mut d, mut nd): (Vec<_>, Vec<_>) = (Vec::new(), Vec::new());
            for (rows, _, gd, gn) in parts {
                let w = if one { 1.0 } else { rows / n };
                d.push((w, gd));
                nd.push((w, gn));
            }
            d.extend(nd);
            self.model = host.step::<B, _>(self.model.clone(), lr, &mut d, ema_decay(k + 1));
            t2 = Instant::now();
            self.state.step += 1;
        } else {
            let (mut gd, mut gn) = if parts.len() == 1 {
                let (_, _, gd, gn) = parts.into_iter().next().expect("one shard");
                (gd, gn)
            } else {
                average_shards(parts, n, &self.model)
            };
            let m = self
                .opt_decay
                .step(lr, self.model.clone(), std::mem::take(&mut gd));
            self.model = self.opt_nodecay.step(lr, m, std::mem::take(&mut gn));
            t2 = Instant::now();
            self.state.step += 1;
            self.ema.update(&self.model, self.state.step);
        }
        if prof {
            eprintln!(
                "profile grads {:.3} optim {:.3} ema {:.3} ms",
                (t1 - t0).as_secs_f64() * 1e3,
                (t2 - t1).as_secs_f64() * 1e3,
                t2.elapsed().as_secs_f64() * 1e3
            );
        }
        value
    }

    /// Runs to `hyper.steps`, with a progress bar and checkpoints in `dir`.
    /// A run stopped early by `Hyper::patience` (`State::stopped_early`) returns at once.
    pub fn run(&mut self, dir: &Path, quiet: bool) -> Result<()> {
        let h = self.state.hyper.clone();
        anyhow::ensure!(
            h.patience == 0 || h.eval_every > 0,
            "--patience {} needs --eval-every: the held-out loss it watches is measured there",
            h.patience
        );
        if self.state.stopped_early.is_some() {
            return self.save(dir);
        }
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(h.steps as u64)
        };
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed}<{eta} {msg}")
                .expect("template"),
        );
        bar.set_position(self.state.step as u64);
        let (mut acc, mut n, mut t0, mut done) = (0.0, 0usize, Instant::now(), 0usize);
        let window = (h.steps / 50).clamp(1, 200);
        let mut sitting = Instant::now();
        let mut heldout = String::new();
        while self.state.step < h.steps {
            let l = self.step();
            anyhow::ensure!(
                l.is_finite(),
                "training diverged at step {}: loss {l}",
                self.state.step
            );
            acc += l;
            n += 1;
            done += 1;
            let at = self.state.step;
            if h.eval_every > 0 && (at % h.eval_every == 0 || at == h.steps) {
                if let Some(v) = self.heldout_loss() {
                    self.state.heldout.push((at, v));
                    heldout = format!("  held-out {v:.4}");
                    if stalled(&self.state.heldout, h.patience) {
                        self.state.stopped_early = Some(at);
                        self.state.wall_s += sitting.elapsed().as_secs_f64();
                        sitting = Instant::now();
                        bar.println(format!(
                            "step {at}: the held-out loss has not improved on its best for {} evaluations: stopping",
                            h.patience
                        ));
                        break;
                    }
                }
            }
            if at % window == 0 || at == h.steps {
                let sps = (done * h.batch) as f64 / t0.elapsed().as_secs_f64();
                self.state.samples_per_s = sps;
                self.state.losses.push((at, acc / n as f64));
                bar.set_message(format!(
                    "loss {:.4}{heldout}  {:.0} samples/s  lr {:.2e}",
                    acc / n as f64,
                    sps,
                    self.sched.lr(at)
                ));
                (acc, n, t0, done) = (0.0, 0, Instant::now(), 0);
            }
            bar.set_position(at as u64);
            if h.checkpoint_every > 0 && at % h.checkpoint_every == 0 && at < h.steps {
                self.state.wall_s += sitting.elapsed().as_secs_f64();
                sitting = Instant::now();
                self.save(dir)?;
            }
        }
        self.state.wall_s += sitting.elapsed().as_secs_f64();
        bar.finish_and_clear();
        self.save(dir)
    }

    /// Writes model, EMA, both optimiser states and `state.json` into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let r = recorder();
        self.model
            .clone()
            .save_file(dir.join("model"), &r)
            .context("saving the model")?;
        self.valid_ema()
            .save_file(dir.join("ema"), &r)
            .context("saving the EMA")?;
        let (decay, nodecay) = match &self.host {
            Some(host) => host.records::<B, _, _>(&self.model),
            None => (self.opt_decay.to_record(), self.opt_nodecay.to_record()),
        };
        r.record(decay, dir.join("optim_decay"))
            .context("saving the optimiser")?;
        r.record(nodecay, dir.join("optim_nodecay"))
            .context("saving the optimiser")?;
        std::fs::write(
            dir.join("state.json"),
            serde_json::to_string_pretty(&self.state)?,
        )?;
        Ok(())
    }

    /// Restores a run from a checkpoint directory.
    pub fn resume(dir: &Path, data: Arc<Dataset>, device: B::Device) -> Result<Self> {
        Self::resume_with(dir, data, device, Reschedule::default())
    }

    /// `resume`, with the schedule changed as `change` says (the optimiser moments and the EMA carry
    /// over either way).
    pub fn resume_with(
        dir: &Path,
        data: Arc<Dataset>,
        device: B::Device,
        change: Reschedule,
    ) -> Result<Self> {
        let mut state: State = serde_json::from_str(
            &std::fs::read_to_string(dir.join("state.json")).with_context(|| {
                format!("{} is not a checkpoint (no state.json)", dir.display())
            })?,
        )
        .context("reading state.json")?;
        if let Some(n) = change.extend_to {
            anyhow::ensure!(
                n >= state.step,
                "cannot extend {} to {n} steps: it is already at step {}",
                dir.display(),
                state.step
            );
            state.hyper.steps = n;
        }
        if let Some(n) = change.cooldown {
            state.hyper.cooldown = n;
        }
        if let Some(on) = change.noise_clamp {
            state.hyper.noise_clamp = on;
        }
        if let Some(sigma) = change.sigma {
            state.hyper.sigma = sigma;
        }
        if change != Reschedule::default() {
            state.reschedules.push((state.step, change));
        }
        let mut t = Self::new(
            state.arch.clone(),
            state.hyper.clone(),
            data,
            &state.data.clone(),
            device.clone(),
        )?;
        let r = recorder();
        t.model = t
            .model
            .clone()
            .load_file(dir.join("model"), &r, &device)
            .context("loading the model")?;
        t.ema.model = t
            .ema
            .model
            .clone()
            .load_file(dir.join("ema"), &r, &device)
            .context("loading the EMA")?;
        t.ema.refresh_ids();
        t.opt_decay = t.opt_decay.load_record(
            r.load(dir.join("optim_decay"), &device)
                .context("loading the optimiser")?,
        );
        t.opt_nodecay = t.opt_nodecay.load_record(
            r.load(dir.join("optim_nodecay"), &device)
                .context("loading the optimiser")?,
        );
        let (decay, nodecay, _) = groups::<B, _>(&t.model);
        t.decay_ids = decay;
        t.nodecay_ids = nodecay;
        if let Some(host) = &mut t.host {
            let mut records = t.opt_decay.to_record();
            records.extend(t.opt_nodecay.to_record());
            host.load::<B, _>(&t.model, &t.decay_ids, records, &t.ema.model);
        }
        t.state = state;
        Ok(t)
    }

    /// The learning rate the next step will use.
    pub fn lr(&self) -> f64 {
        self.sched.lr(self.state.step)
    }

    /// The EMA of the weights.
    pub fn valid_ema(&self) -> Policy<B::InnerBackend> {
        match &self.host {
            Some(host) => host.ema_module(self.ema.model.clone()),
            None => self.ema.model.clone(),
        }
    }

    /// The optimiser and the EMA as burn's tensor operations (the path GPU backends take) even on a
    /// host backend, for A/B timing and for tests that the one-pass step gives the same bits.
    /// Before the first step only.
    pub fn with_tensor_step(mut self) -> Self {
        assert_eq!(self.state.step, 0, "with_tensor_step before the first step");
        self.host = None;
        self
    }

    pub fn valid(&self) -> Policy<B::InnerBackend> {
        self.model.valid()
    }
}

/// How a resumed run changes: its schedule and its action noise (the amplitude, and whether the
/// noised chunks are clamped). `Default`: not at all.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Reschedule {
    /// Continue to this many steps in all, the learning-rate schedule becoming that of a run of
    /// this length from the saved step on (a warm restart when the saved run had finished). Must
    /// not be below the saved step.
    pub extend_to: Option<usize>,
    /// Replace the run's cooldown (`Hyper::cooldown`): e.g. anneal a finished, extended run to zero.
    pub cooldown: Option<usize>,
    /// Replace the run's `Hyper::noise_clamp` (fine-tune a clamped run without the clamp).
    pub noise_clamp: Option<bool>,
    /// Replace the run's `Hyper::sigma` from the saved step on (a noise-amplitude ablation over a
    /// fine-tune or a cooldown).
    pub sigma: Option<f64>,
}

/// The most held-out samples `Trainer::heldout_loss` scores.
pub const HELDOUT_SAMPLES: usize = 4096;

/// Whether the last `patience` evaluations all failed to improve on the best before them by more
/// than rounding (a relative 1e-6) (`patience` 0: never).
pub fn stalled(curve: &[(usize, f64)], patience: usize) -> bool {
    if patience == 0 || curve.len() <= patience {
        return false;
    }
    let (before, recent) = curve.split_at(curve.len() - patience);
    let best = before.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let margin = 1e-6 * best.abs().max(1.0);
    recent.iter().all(|p| p.1 > best - margin)
}

/// A step's batch on the host, before it is cut into shards and uploaded.
struct HostBatch {
    n: usize,
    sd: usize,
    f: usize,
    states: Vec<f32>,
    tasks: Vec<i64>,
    chunks: Vec<f32>,
    noise: Vec<f32>,
    t: Vec<f32>,
}

impl HostBatch {
    /// Rows `r` of the batch, on the device.
    fn rows<B: Backend>(&self, r: std::ops::Range<usize>, d: &B::Device) -> Batch<B> {
        let (n, sd, f) = (r.len(), self.sd, self.f);
        let rows = |v: &[f32], w: usize| v[r.start * w..r.end * w].to_vec();
        Batch {
            states: Tensor::from_data(TensorData::new(rows(&self.states, sd), [n, sd]), d),
            tasks: Tensor::from_data(TensorData::new(self.tasks[r.clone()].to_vec(), [n]), d),
            chunks: Tensor::from_data(TensorData::new(rows(&self.chunks, f), [n, f]), d),
            noise: Tensor::from_data(TensorData::new(rows(&self.noise, f), [n, f]), d),
            t: Tensor::from_data(TensorData::new(self.t[r].to_vec(), [n]), d),
        }
    }
}

/// `n` rows cut into at most `parts` contiguous, non-empty ranges whose sizes differ by at most one.
pub fn shard_ranges(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    let (base, extra) = (n / parts, n % parts);
    let mut start = 0;
    (0..parts)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let r = start..start + len;
            start += len;
            r
        })
        .collect()
}

fn scalar<B: Backend>(loss: &Tensor<B, 1>) -> f64 {
    loss.clone()
        .into_data()
        .convert::<f64>()
        .into_vec::<f64>()
        .map_or(f64::NAN, |v| v[0])
}

/// A module's parameters as new graph leaves: the same ids and values (no copy), so a shard's
/// graph shares no node with another's.
struct FreshLeaves;

impl<B: AutodiffBackend> ModuleMapper<B> for FreshLeaves {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, value, mapper) = p.consume();
        let leaf = if value.is_require_grad() {
            value.detach().require_grad()
        } else {
            value.detach()
        };
        Param::from_mapped_value(id, leaf, mapper)
    }
}

/// (decay grads, no-decay grads) of the whole batch from its shards': each shard's mean weighted
/// by its rows.
fn average_shards<B: AutodiffBackend>(
    parts: Vec<(f64, f64, GradientsParams, GradientsParams)>,
    n: f64,
    model: &Policy<B>,
) -> (GradientsParams, GradientsParams) {
    let (mut decay, mut nodecay): (Vec<_>, Vec<_>) = (Vec::new(), Vec::new());
    for (rows, _, gd, gn) in parts {
        decay.push((rows / n, gd));
        nodecay.push((rows / n, gn));
    }
    let mut sum = WeightedSum::<B> {
        parts: decay,
        out: GradientsParams::new(),
        _b: std::marker::PhantomData,
    };
    model.visit(&mut sum);
    let gd = std::mem::take(&mut sum.out);
    sum.parts = nodecay;
    model.visit(&mut sum);
    (gd, sum.out)
}

/// Visits a module's float parameters, registering in `out` the weighted sum of each one's
/// gradient over `parts` (the parameters that have one in every part).
struct WeightedSum<B: AutodiffBackend> {
    parts: Vec<(f64, GradientsParams)>,
    out: GradientsParams,
    _b: std::marker::PhantomData<B>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for WeightedSum<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let mut acc: Option<Tensor<B::InnerBackend, D>> = None;
        for (w, g) in self.parts.iter_mut() {
            let Some(t) = g.remove::<B::InnerBackend, D>(param.id) else {
                return;
            };
            let t = t * *w;
            acc = Some(match acc {
                Some(a) => a + t,
                None => t,
            });
        }
        if let Some(a) = acc {
            self.out.register::<B::InnerBackend, D>(param.id, a);
        }
    }
}

/// The directory layout of a run.
pub fn run_dir(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

#[cfg(test)]
mod tests {
    use super::{shard_ranges, Hyper};

    /// Shards cover every row once, in order, none empty, sizes within one of each other.
    #[test]
    fn shards_cover_the_batch_in_order() {
        for (n, parts) in [(80, 2), (80, 3), (7, 7), (5, 8), (1, 1), (29, 4)] {
            let r = shard_ranges(n, parts);
            assert_eq!(r.len(), parts.min(n), "{n} rows in {parts}");
            assert_eq!(r.first().unwrap().start, 0);
            assert_eq!(r.last().unwrap().end, n);
            assert!(r.windows(2).all(|w| w[0].end == w[1].start));
            let (lo, hi) = (
                r.iter().map(|x| x.len()).min().unwrap(),
                r.iter().map(|x| x.len()).max().unwrap(),
            );
            assert!(lo >= 1 && hi - lo <= 1, "{r:?}");
        }
    }

    /// A run saved before `dropout` existed resumes with the reference's dropout, which it trained
    /// with; a new one keeps what it was given.
    #[test]
    fn runs_saved_without_dropout_resume_with_the_reference_value() {
        let old = r#"{"steps":10,"batch":8,"lr":0.001,"weight_decay":0.05,"sigma":0.03,"seed":1,"checkpoint_every":5}"#;
        let h: Hyper = serde_json::from_str(old).expect("old state.json");
        assert_eq!((h.dropout, h.cooldown, h.noise_clamp), (0.1, 0, true));
        let new = Hyper {
            dropout: 0.0,
            cooldown: 7,
            noise_clamp: false,
            ..Hyper::default()
        };
        let back: Hyper = serde_json::from_str(&serde_json::to_string(&new).unwrap()).unwrap();
        assert_eq!(
            (back.dropout, back.cooldown, back.noise_clamp),
            (0.0, 7, false)
        );
    }
}
