//! The observation encoder of our own trained models: it maps a task's raw state (and task id) into the
//! head's `vlm_dim` input, standing in for the VLM of the paper. Part of the model file:
//! tensors `encoder.task_embedding.weight` [num_tasks, task_dim] (when num_tasks > 0) and
//! `encoder.net.{2i}.weight/bias` (Linear layers with exact GELU between them, none after the last),
//! described by the `nina.encoder` metadata (below).

use crate::error::{NinaError, Result};
use crate::io::names;
use crate::io::names::join;
use crate::io::tensors::{OutTensor, TensorFile};
use crate::model::walk::{Counter, Init, Initializer, Loader, Saver, Walker};
use crate::model::Linear;
use serde::{Deserialize, Serialize};

/// The `nina.encoder` metadata: the encoder's input widths, hidden layers and state normalisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    /// Width of one raw observation state.
    pub state_dim: usize,
    /// 0 for single-task data (no embedding table).
    pub num_tasks: usize,
    /// Width of one task embedding, appended to the normalised state (ignored when `num_tasks` is 0).
    pub task_dim: usize,
    /// Hidden widths; the output width is the head's `vlm_dim`.
    pub hidden: Vec<usize>,
    /// Per-dimension normalisation applied before the network: (state - mean) / std.
    pub state_mean: Vec<f32>,
    /// The per-dimension divisor of that normalisation (`state_dim` positive, finite entries).
    pub state_std: Vec<f32>,
}

/// The encoder's weights: an optional task-embedding table and an MLP (Linear, exact GELU between).
#[derive(Clone, Debug, PartialEq)]
pub struct ObsEncoder {
    /// The shape and normalisation this encoder was built from.
    pub config: EncoderConfig,
    /// `[num_tasks, task_dim]` row-major embedding table; `None` for single-task encoders.
    pub task_embedding: Option<Vec<f32>>,
    /// The Linear layers in order (`encoder.net.{2i}`), the last one producing `vlm_dim` outputs.
    pub layers: Vec<Linear>,
}

/// The tensor-name prefix of every encoder weight (`encoder`).
pub const PREFIX: &str = names::ENCODER;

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

    /// Checks the sizes against the docs/formats.md bounds, a positive `state_dim`, and
    /// `state_mean`/`state_std` of `state_dim` entries with positive, finite stds; errors name the field.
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
    /// The encoder's shape, its values to be filled by a walk.
    pub fn new(config: EncoderConfig, out_dim: usize) -> Result<Self> {
        config.validate()?;
        let layers = config
            .layer_dims(out_dim)
            .iter()
            .map(|&(inp, out)| Linear::new(out, inp, true))
            .collect();
        Ok(ObsEncoder {
            task_embedding: (config.num_tasks > 0).then(Vec::new),
            config,
            layers,
        })
    }

    /// This encoder's shape without its values (for counting).
    pub fn skeleton(&self) -> Self {
        let out = self.layers.last().map_or(0, |l| l.out_dim);
        ObsEncoder::new(self.config.clone(), out).unwrap_or_else(|_| self.clone())
    }

    /// `encoder.task_embedding.weight` (N(0, 1), as `nn.Embedding`), then `encoder.net.{2i}`.
    pub fn walk(&mut self, w: &mut dyn Walker) -> Result<()> {
        let c = &self.config;
        if let Some(e) = &mut self.task_embedding {
            w.floats(
                &join(PREFIX, names::TASK_EMBEDDING),
                &[c.num_tasks, c.task_dim],
                Init::Normal,
                e,
            )?;
        }
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.walk(w, &names::mlp_layer(PREFIX, 2 * i))?;
        }
        Ok(())
    }

    /// PyTorch-style initialisation: N(0, 1) task embeddings, fan-in uniform Linear layers.
    pub fn random(config: EncoderConfig, out_dim: usize, seed: u64) -> Result<Self> {
        use rand::SeedableRng;
        let mut e = Self::new(config, out_dim)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        e.walk(&mut Initializer { rng: &mut rng })?;
        Ok(e)
    }

    /// Reads the encoder's `encoder.*` tensors from `f` for `config`, the last layer `out_dim` wide.
    pub fn load(f: &TensorFile, config: EncoderConfig, out_dim: usize) -> Result<Self> {
        let mut e = Self::new(config, out_dim)?;
        e.walk(&mut Loader { file: f })?;
        Ok(e)
    }

    /// Appends every encoder tensor, under its `encoder.*` name, to `out` (for saving).
    pub fn push(&self, out: &mut Vec<(String, OutTensor)>) {
        let mut saver = Saver::default();
        self.clone()
            .walk(&mut saver)
            .expect("recording tensors cannot fail");
        out.extend(saver.out);
    }

    /// Number of float parameters (embedding table and all Linear weights and biases).
    pub fn n_params(&self) -> usize {
        let mut c = Counter::default();
        let _ = self.skeleton().walk(&mut c);
        c.all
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
