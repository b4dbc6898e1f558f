//! The observation encoder of our own trained models: it maps a task's raw state (and task id) into the
//! head's `vlm_dim` input, standing in for the VLM of the paper. Part of the model file:
//! tensors `encoder.task_embedding.weight` [num_tasks, task_dim] (when num_tasks > 0) and
//! `encoder.net.{2i}.weight/bias` (Linear layers with exact GELU between them, none after the last),
//! described by the `nina.encoder` metadata (below).

use crate::error::{NinaError, Result};
use crate::io::tensors::{OutTensor, TensorFile};
use crate::model::Linear;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    pub state_dim: usize,
    /// 0 for single-task data (no embedding table).
    pub num_tasks: usize,
    pub task_dim: usize,
    /// Hidden widths; the output width is the head's `vlm_dim`.
    pub hidden: Vec<usize>,
    /// Per-dimension normalisation applied before the network: (state - mean) / std.
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ObsEncoder {
    pub config: EncoderConfig,
    pub task_embedding: Option<Vec<f32>>,
    pub layers: Vec<Linear>,
}

pub const PREFIX: &str = "encoder";

impl EncoderConfig {
    /// Widths of each Linear layer as (in, out), ending at `out_dim`.
    pub fn layer_dims(&self, out_dim: usize) -> Vec<(usize, usize)> {
        let mut dims = Vec::new();
        let mut inp = self.state_dim + if self.num_tasks > 0 { self.task_dim } else { 0 };
        for &w in self.hidden.iter().chain(std::iter::once(&out_dim)) {
            dims.push((inp, w));
            inp = w;
        }
        dims
    }

    pub fn validate(&self) -> Result<()> {
        let bounds = [
            ("encoder.state_dim", self.state_dim, 65536),
            ("encoder.num_tasks", self.num_tasks, 1 << 20),
            ("encoder.task_dim", self.task_dim, 65536),
            ("encoder.hidden", self.hidden.len(), 64),
        ];
        for (field, v, max) in bounds {
            if v > max {
                return Err(NinaError::config(
                    field,
                    format!("{v} is past the bound of {max} (docs/formats.md)"),
                ));
            }
        }
        if let Some(w) = self.hidden.iter().find(|&&w| w == 0 || w > 65536) {
            return Err(NinaError::config(
                "encoder.hidden",
                format!("a hidden width of {w} is outside 1..=65536 (docs/formats.md)"),
            ));
        }
        if self.state_dim == 0 {
            return Err(NinaError::config("encoder.state_dim", "must be positive"));
        }
        if self.state_mean.len() != self.state_dim || self.state_std.len() != self.state_dim {
            return Err(NinaError::config(
                "encoder.state_mean",
                format!(
                    "state_mean/state_std must have state_dim = {} entries",
                    self.state_dim
                ),
            ));
        }
        if self.state_std.iter().any(|&s| !(s > 0.0) || !s.is_finite()) {
            return Err(NinaError::config(
                "encoder.state_std",
                "entries must be positive and finite",
            ));
        }
        Ok(())
    }
}

impl ObsEncoder {
    /// PyTorch-style initialisation: N(0, 1) task embeddings, fan-in uniform Linear layers.
    pub fn random(config: EncoderConfig, out_dim: usize, seed: u64) -> Result<Self> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        config.validate()?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let task_embedding = (config.num_tasks > 0).then(|| {
            (0..config.num_tasks * config.task_dim)
                .map(|_| StandardNormal.sample(&mut rng))
                .collect()
        });
        let layers = config
            .layer_dims(out_dim)
            .iter()
            .map(|&(inp, out)| Linear::random(&mut rng, out, inp, true))
            .collect();
        Ok(ObsEncoder {
            config,
            task_embedding,
            layers,
        })
    }

    pub fn load(f: &TensorFile, config: EncoderConfig, out_dim: usize) -> Result<Self> {
        config.validate()?;
        let task_embedding = if config.num_tasks > 0 {
            Some(f.f32(
                &format!("{PREFIX}.task_embedding.weight"),
                &[config.num_tasks, config.task_dim],
            )?)
        } else {
            None
        };
        let layers = config
            .layer_dims(out_dim)
            .iter()
            .enumerate()
            .map(|(i, &(inp, out))| {
                Linear::load(f, &format!("{PREFIX}.net.{}", 2 * i), out, inp, true)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ObsEncoder {
            config,
            task_embedding,
            layers,
        })
    }

    pub fn push(&self, out: &mut Vec<(String, OutTensor)>) {
        if let Some(e) = &self.task_embedding {
            out.push((
                format!("{PREFIX}.task_embedding.weight"),
                OutTensor::f32(&[self.config.num_tasks, self.config.task_dim], e),
            ));
        }
        for (i, l) in self.layers.iter().enumerate() {
            l.push(&format!("{PREFIX}.net.{}", 2 * i), out);
        }
    }

    pub fn n_params(&self) -> usize {
        self.task_embedding.as_ref().map_or(0, Vec::len)
            + self.layers.iter().map(Linear::n_params).sum::<usize>()
    }

    /// The network input for one observation: normalised state, then the task embedding.
    pub fn input(&self, state: &[f32], task: usize) -> Result<Vec<f32>> {
        let c = &self.config;
        if state.len() != c.state_dim {
            return Err(NinaError::input(
                "obs",
                format!("expected {} values, got {}", c.state_dim, state.len()),
            ));
        }
        crate::error::check_finite("obs", state, &[c.state_dim])?;
        let mut x: Vec<f32> = state
            .iter()
            .zip(c.state_mean.iter().zip(&c.state_std))
            .map(|(s, (m, sd))| (s - m) / sd)
            .collect();
        if let Some(e) = &self.task_embedding {
            if task >= c.num_tasks {
                return Err(NinaError::input(
                    "task",
                    format!(
                        "task id {task} out of range (the model knows {} tasks)",
                        c.num_tasks
                    ),
                ));
            }
            x.extend_from_slice(&e[task * c.task_dim..(task + 1) * c.task_dim]);
        }
        Ok(x)
    }

    /// h = encoder(state, task) for a batch of observations ([n, state_dim] row-major).
    pub fn encode(&self, states: &[f32], tasks: &[usize]) -> Result<Vec<f32>> {
        let sd = self.config.state_dim;
        if states.len() != tasks.len() * sd {
            return Err(NinaError::input(
                "obs",
                format!(
                    "expected {} x {sd} values for {} tasks, got {}",
                    tasks.len(),
                    tasks.len(),
                    states.len()
                ),
            ));
        }
        let mut out = Vec::new();
        for (i, &task) in tasks.iter().enumerate() {
            let x = self.input(&states[i * sd..(i + 1) * sd], task)?;
            out.extend_from_slice(&Linear::apply_mlp(&self.layers, &x));
        }
        Ok(out)
    }
}
