//! `NinaModel`: the weights of one NinA head as plain f32 arrays, laid out exactly as the reference
//! stores them (PyTorch `[out, in]` Linear weights, row-major). Every execution path (burn modules,
//! the CPU fast path, the WGSL kernels) is built from this one struct, and every file format reads
//! into and writes out of it through the one walk of `walk.rs`.
//!
//! - `layers.rs`: Linear, LayerNorm, MultiheadAttention;
//! - `flow.rs`: the couplings (MLP and Transformer conditioners), PLU, the flow step;
//! - `walk.rs`: the traversal and its four uses (load, random init, save, count).

pub mod action_stats;
pub mod encoder;
pub mod file;
pub mod flops;
pub mod flow;
pub mod layers;
pub mod walk;

pub use action_stats::ActionStats;
pub use flow::{Coupling, FlowStep, MlpCoupling, MlpNet, Plu, SubBlock, TransCoupling, TransHead};
pub use layers::{LayerNorm, Linear, Mha, LN_EPS};

use crate::config::FlowConfig;
use crate::error::Result;
use crate::io::names;
use crate::io::tensors::{OutTensor, TensorFile};
use crate::model::encoder::ObsEncoder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use walk::{Counter, Initializer, Loader, Saver, Walker};

/// Where a loaded model came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    /// Our own self-describing file (config in `__metadata__`).
    Nina,
    /// A reference state_dict with the config given separately.
    Reference,
    /// Constructed in memory (seeded random weights or training).
    InMemory,
}

impl ModelFormat {
    /// A human-readable name of the format (`"nina/1"`, `"reference state_dict + config.json"`, `"in memory"`).
    pub fn as_str(self) -> &'static str {
        match self {
            ModelFormat::Nina => "nina/1",
            ModelFormat::Reference => "reference state_dict + config.json",
            ModelFormat::InMemory => "in memory",
        }
    }
}

/// Everything in a model file besides the flow weights.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelMeta {
    /// Which format the model was read from (or that it was built in memory).
    pub format: ModelFormat,
    /// The raw `nina.action_stats` JSON, if the file has it (parse with [`ActionStats::from_json`]).
    pub action_stats: Option<serde_json::Value>,
    /// The `nina.model_card` JSON, if the file has it.
    pub model_card: Option<serde_json::Value>,
    /// The `nina.source` text (for presets: the seed the random weights came from).
    pub source: Option<String>,
    /// Tensors in the file that no part of the model reads (e.g. `vlm.*` of a full checkpoint).
    pub unused_tensors: Vec<String>,
    /// Number of tensors in the file the model was read from (0 in memory).
    pub tensor_count: usize,
}

impl Default for ModelMeta {
    fn default() -> Self {
        ModelMeta {
            format: ModelFormat::InMemory,
            action_stats: None,
            model_card: None,
            source: None,
            unused_tensors: Vec::new(),
            tensor_count: 0,
        }
    }
}

/// A complete NinA head: `cond_proj` and the RealNVP steps (and, for our own trained models, the
/// observation encoder in front of them).
#[derive(Clone, Debug, PartialEq)]
pub struct NinaModel {
    /// The hyperparameters every shape below follows.
    pub config: FlowConfig,
    /// `Linear(vlm_dim -> cond_dim)` with bias: the pooled observation embedding h to the conditioning c.
    pub cond_proj: Linear,
    /// The K flow steps in forward (density) order; sampling runs them in reverse.
    pub steps: Vec<FlowStep>,
    /// The observation encoder in front of `cond_proj`, for our own trained models; `None` for a bare head.
    pub encoder: Option<ObsEncoder>,
    /// Everything the file carried besides the weights.
    pub meta: ModelMeta,
}

impl NinaModel {
    /// The model's shape from its config, every value still to be filled by a walk. The config is
    /// validated (its sizes bounded) first.
    pub fn skeleton(config: FlowConfig) -> Result<Self> {
        config.validate()?;
        Ok(NinaModel {
            cond_proj: Linear::new(config.cond_dim, config.vlm_dim, true),
            steps: (0..config.n_layers)
                .map(|_| FlowStep::new(&config))
                .collect(),
            config,
            encoder: None,
            meta: ModelMeta::default(),
        })
    }

    /// The one walk: `cond_proj`, every flow step in order, then the encoder.
    pub fn walk(&mut self, w: &mut dyn Walker) -> Result<()> {
        self.cond_proj.walk(w, names::COND_PROJ)?;
        for (k, st) in self.steps.iter_mut().enumerate() {
            st.walk(w, &self.config, k)?;
        }
        if let Some(e) = &mut self.encoder {
            e.walk(w)?;
        }
        Ok(())
    }

    /// Reads the head from a file holding the reference's state_dict names, given its config.
    pub fn from_tensors(f: &TensorFile, config: FlowConfig) -> Result<Self> {
        let mut m = Self::skeleton(config)?;
        m.walk(&mut Loader { file: f })?;
        m.meta = ModelMeta {
            format: ModelFormat::Reference,
            tensor_count: f.names().len(),
            ..ModelMeta::default()
        };
        Ok(m)
    }

    /// A preset at the paper's size (`nina-mlp`, `nina-transformer`: `FlowConfig::preset`) with
    /// seeded random weights, its source saying so; `None` for a name that is no preset. The one
    /// preset rule: `nina sample --model nina-mlp`, `nina bench`, the browser's `preset`.
    pub fn preset(name: &str, seed: u64) -> Option<Result<Self>> {
        let cfg = FlowConfig::preset(name)?;
        Some(Self::random(cfg, seed).map(|mut m| {
            m.meta.source = Some(format!(
                "preset {name}, seeded random weights (seed {seed})"
            ));
            m
        }))
    }

    /// The error for a name that is neither a file nor a preset.
    pub fn unknown_preset(name: &str) -> crate::NinaError {
        crate::NinaError::input(
            "model",
            format!("unknown preset `{name}` (nina-mlp, nina-transformer)"),
        )
    }

    /// Seeded random weights with the reference's initialisation (PyTorch defaults, orthogonal PLU,
    /// random permutations): for benchmarks at the paper's sizes and as the training start point.
    /// The config is validated first; the same `(config, seed)` always gives the same weights.
    pub fn random(config: FlowConfig, seed: u64) -> Result<Self> {
        let mut m = Self::skeleton(config)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        m.walk(&mut Initializer { rng: &mut rng })?;
        Ok(m)
    }

    /// Every tensor under the reference's names (the encoder's under `encoder.*`).
    pub fn tensors(&self) -> Vec<(String, OutTensor)> {
        let mut saver = Saver::default();
        self.clone()
            .walk(&mut saver)
            .expect("recording tensors cannot fail");
        saver.out
    }

    /// Parameter counts: (all float parameters incl. the frozen P/P_inv, trainable ones), from the
    /// shapes alone.
    pub fn param_counts(&self) -> (usize, usize) {
        let mut c = Counter::default();
        if let Ok(mut shape) = Self::skeleton(self.config.clone()) {
            shape.encoder = self.encoder.as_ref().map(|e| e.skeleton());
            let _ = shape.walk(&mut c);
        }
        (c.all, c.all - c.frozen)
    }
}
