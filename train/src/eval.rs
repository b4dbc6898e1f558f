//! Evaluation a user of the field would trust: held-out negative log-likelihood per action dimension
//! (NinA only: the baselines have no exact likelihood) and, for LASA, closed-loop rollouts from every
//! held-out demonstration's start (re-planning every chunk, open loop within it, as the paper executes
//! chunks) scored by dynamic time warping against that demonstration, in millimetres.

use crate::data::{Dataset, Sample};
use crate::models::{Arch, Policy};
use anyhow::Result;
use burn::prelude::*;
use nina_runtime::policy::{Noise, Observation, Request};
use nina_runtime::NinaModel;
use rand::SeedableRng;
use serde::Serialize;

/// Draws one action chunk for a state.
pub trait Sampler {
    fn chunk(&mut self, state: &[f32], task: usize, seed: u64) -> Result<Vec<f32>>;
}

/// NinA through the runtime's policy layer on the CPU path, on the exported model: the same request a
/// user's `nina sample --seed` or `Policy::run` makes (encoder, seeded noise, clamp), one thread.
pub struct NinaSampler {
    pub policy: nina_runtime::Policy,
    /// Scale of the base noise (1 = the model's distribution; below 1 concentrates on the modes).
    pub temperature: f32,
}

impl NinaSampler {
    pub fn new(model: NinaModel) -> Self {
        NinaSampler {
            policy: on_cpu(model, 1).expect("a NinA model runs on the CPU path"),
            temperature: 1.0,
        }
    }
}

impl Sampler for NinaSampler {
    fn chunk(&mut self, state: &[f32], task: usize, seed: u64) -> Result<Vec<f32>> {
        let obs = Observation::State {
            states: state.into(),
            tasks: vec![task].into(),
        };
        let req = Request::sample(Vec::new(), 1, 1)
            .with_obs(obs)
            .with_noise(Noise::Seed(seed))
            .with_temperature(self.temperature)
            .with_log_prob(false);
        Ok(self.policy.run(req)?.values)
    }
}

/// The baselines (and NinA before export) through their burn modules.
pub struct BurnSampler<B: Backend> {
    pub policy: Policy<B>,
    pub arch: Arch,
    pub device: B::Device,
}

impl<B: Backend> Sampler for BurnSampler<B> {
    fn chunk(&mut self, state: &[f32], task: usize, seed: u64) -> Result<Vec<f32>> {
        let d = &self.device;
        let s = Tensor::<B, 2>::from_data(TensorData::new(state.to_vec(), [1, state.len()]), d);
        let t = Tensor::<B, 1, Int>::from_data(TensorData::new(vec![task as i64], [1]), d);
        let (hz, ad) = (self.arch.horizon, self.arch.action_dim);
        let mut z = vec![0.0; hz * ad];
        nina_runtime::policy::gaussian_noise(
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            &mut z,
            1.0,
        );
        let zt = Tensor::<B, 2>::from_data(TensorData::new(z, [1, hz * ad]), d);
        let out = match &self.policy {
            Policy::Nina(p) => {
                let h = p.head.encoder.as_ref().expect("encoder").forward(s, t);
                p.head.inverse(zt, h, None).0
            }
            Policy::Flower(p) => {
                let h = p.encoder.forward(s, t);
                let ctx = p.flower.context(h.unsqueeze_dim::<3>(1), 1);
                p.flower
                    .sample(zt.reshape([1, hz, ad]), &ctx)
                    .reshape([1, hz * ad])
            }
            Policy::Mse(p) => p.predict(s, t),
        };
        Ok(nina_runtime::flow::convert::to_vec(out.clamp(-1.0, 1.0)))
    }
}

/// Dynamic time warping with Euclidean point distance; the total cost divided by the longer length.
pub fn dtw(a: &[f32], b: &[f32], dim: usize) -> f64 {
    let (n, m) = (a.len() / dim, b.len() / dim);
    let dist = |i: usize, j: usize| -> f64 {
        (0..dim)
            .map(|k| (a[i * dim + k] as f64 - b[j * dim + k] as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut cur = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for i in 1..=n {
        cur[0] = f64::INFINITY;
        for j in 1..=m {
            cur[j] = dist(i - 1, j - 1) + prev[j].min(cur[j - 1]).min(prev[j - 1]);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[m] / n.max(m) as f64
}

#[derive(Clone, Debug, Serialize)]
pub struct TaskScore {
    pub task: String,
    pub multimodal: bool,
    pub dtw_mm: f64,
}

/// Which episodes an evaluation scores: the held-out ones (the metric), or the training ones (to
/// choose settings such as the sampling temperature without looking at the held-out demonstrations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    HeldOut,
    Train,
}

impl Split {
    pub fn held_out(self) -> bool {
        self == Split::HeldOut
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub kind: String,
    pub nll_per_dim: Option<f64>,
    pub dtw_mm: Option<f64>,
    pub dtw_mm_multimodal: Option<f64>,
    pub dtw_mm_single: Option<f64>,
    pub tasks: Vec<TaskScore>,
    pub held_out_episodes: usize,
    /// The episodes scored (NLL and rollouts).
    pub split: Split,
    /// How many episodes the rollouts scored.
    pub episodes: usize,
    /// Sampling temperature of the rollouts (NinA; 1 for the baselines).
    pub temperature: f32,
}

/// The runtime's two loading steps: the model as loaded, on the CPU path with `threads` threads.
fn on_cpu(model: NinaModel, threads: usize) -> nina_runtime::Result<nina_runtime::Policy> {
    let target = nina_runtime::policy::Target::Cpu {
        threads,
        fallback_reason: None,
    };
    nina_runtime::Policy::on(model, target)
}

/// NLL per dimension of a NinA model on a split's chunks (runtime forward pass, no training noise).
pub fn nll_per_dim(model: &NinaModel, data: &Dataset, horizon: usize, split: Split) -> Result<f64> {
    anyhow::ensure!(model.encoder.is_some(), "model has no encoder");
    let samples: Vec<Sample> = data.samples(split.held_out());
    anyhow::ensure!(!samples.is_empty(), "no {split:?} episodes in the dataset");
    let mut policy = on_cpu(model.clone(), nina_runtime::exec::cpu::default_threads())?;
    let mut total = 0.0;
    for chunk in samples.chunks(256) {
        let mut states = Vec::new();
        let mut tasks = Vec::new();
        let mut x = Vec::new();
        for &s in chunk {
            states.extend_from_slice(data.state(s));
            tasks.push(data.episodes[s.episode].task);
            data.chunk(s, horizon, &mut x);
        }
        let obs = Observation::State {
            states: states.into(),
            tasks: tasks.into(),
        };
        let req = Request::log_prob(Vec::new(), chunk.len(), x).with_obs(obs);
        let lp = policy.run(req)?.log_prob.unwrap_or_default();
        total += lp.iter().map(|&v| v as f64).sum::<f64>();
    }
    Ok(-total / (samples.len() * model.config.flat_dim()) as f64)
}

/// Closed-loop rollouts from each demonstration's first state in `split`, as long as the
/// demonstration, scored by DTW in millimetres (LASA: state units times `position_scale`).
pub fn rollouts(
    s: &mut dyn Sampler,
    data: &Dataset,
    horizon: usize,
    seed: u64,
    split: Split,
) -> Result<Vec<TaskScore>> {
    let a2s = data
        .meta_f64("action_to_state")
        .ok_or_else(|| anyhow::anyhow!("the dataset has no `action_to_state`: no rollout model"))?;
    let scale = data.meta_f64("position_scale").unwrap_or(1.0);
    let (sd, ad) = (data.state_dim, data.action_dim);
    anyhow::ensure!(
        sd == ad,
        "rollouts integrate actions as state velocities: state and action dims differ"
    );
    let mut scores = Vec::new();
    for (ei, e) in data
        .episodes
        .iter()
        .enumerate()
        .filter(|(_, e)| e.held_out == split.held_out())
    {
        let len = e.end - e.start;
        let demo = &data.states[e.start * sd..e.end * sd];
        let mut state = demo[..sd].to_vec();
        let mut traj = state.clone();
        let mut c = 0u64;
        while traj.len() / sd < len {
            let chunk = s.chunk(&state, e.task, seed ^ ((ei as u64) << 20) ^ c)?;
            c += 1;
            for k in 0..horizon {
                if traj.len() / sd >= len {
                    break;
                }
                for j in 0..sd {
                    state[j] += (a2s * chunk[k * ad + j] as f64) as f32;
                }
                traj.extend_from_slice(&state);
            }
        }
        let name = data
            .tasks
            .get(e.task)
            .cloned()
            .unwrap_or_else(|| e.task.to_string());
        scores.push(TaskScore {
            multimodal: data.multimodal.contains(&name),
            task: name,
            dtw_mm: dtw(&traj, demo, sd) * scale,
        });
    }
    Ok(scores)
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = v.collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

pub fn report(
    kind: &str,
    nll: Option<f64>,
    tasks: Vec<TaskScore>,
    data: &Dataset,
    split: Split,
) -> Report {
    Report {
        split,
        episodes: tasks.len(),
        kind: kind.to_string(),
        nll_per_dim: nll,
        dtw_mm: mean(tasks.iter().map(|t| t.dtw_mm)),
        dtw_mm_multimodal: mean(tasks.iter().filter(|t| t.multimodal).map(|t| t.dtw_mm)),
        dtw_mm_single: mean(tasks.iter().filter(|t| !t.multimodal).map(|t| t.dtw_mm)),
        held_out_episodes: data.episodes.iter().filter(|e| e.held_out).count(),
        tasks,
        temperature: 1.0,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn dtw_is_zero_on_identical_paths_and_warps_time() {
        let a = [0.0f32, 0.0, 1.0, 0.0, 2.0, 0.0];
        assert_eq!(super::dtw(&a, &a, 2), 0.0);
        // The same path sampled twice as densely warps onto it at no cost.
        let b = [
            0.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 2.0, 0.0, 2.0, 0.0,
        ];
        assert_eq!(super::dtw(&a, &b, 2), 0.0);
        let c = [0.0f32, 1.0, 1.0, 1.0, 2.0, 1.0];
        assert!((super::dtw(&a, &c, 2) - 1.0).abs() < 1e-12);
    }
}
