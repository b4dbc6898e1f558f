//! FLOWER action-expert hyperparameters (spec section 8.1) and the two presets of the comparison.

use crate::error::{NinaError, Result};
use serde::{Deserialize, Serialize};

/// Hyperparameters of one FLOWER action expert (the `nina.flower_config` metadata).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlowerConfig {
    /// d, the DiT width.
    pub dit_dim: usize,
    /// Number of DiT `FlowBlock`s.
    pub n_layers: usize,
    /// Attention heads per block (`dit_dim / n_heads` must be even, for RoPE).
    pub n_heads: usize,
    /// T, the chunk length.
    pub act_window_size: usize,
    /// D, the action dimension.
    pub action_dim: usize,
    /// Florence hidden size (the width of the context tokens).
    pub vlm_dim: usize,
    /// SwiGLU hidden width: round-up-to-256 of floor(2 * 4d / 3).
    pub mlp_hidden: usize,
    /// RoPE base (the reference: 32).
    pub rope_theta: f64,
    /// Rows of the RoPE tables (`query_seq_len`).
    pub rope_max_len: usize,
    /// Euler steps of the rectified-flow sampler (the reference: 4).
    pub num_sampling_steps: usize,
    /// Context tokens used by benchmarks and random inputs (the VLM's sequence length).
    #[serde(default = "default_context")]
    pub context_len: usize,
}

fn default_context() -> usize {
    80
}

impl FlowerConfig {
    /// A config of width `dit_dim`, `n_layers` blocks and `n_heads` heads, the rest as the reference
    /// (T 10, D 7, vlm 1024, SwiGLU hidden from the width, RoPE theta 32 over 100 rows, 4 steps, 80 context tokens).
    pub fn new(dit_dim: usize, n_layers: usize, n_heads: usize) -> Self {
        let h = 2 * 4 * dit_dim / 3;
        FlowerConfig {
            dit_dim,
            n_layers,
            n_heads,
            act_window_size: 10,
            action_dim: 7,
            vlm_dim: 1024,
            mlp_hidden: h.div_ceil(256) * 256,
            rope_theta: 32.0,
            rope_max_len: 100,
            num_sampling_steps: 4,
            context_len: 80,
        }
    }

    /// The original FLOWER expert: width 1024, 18 blocks, 16 heads (354M parameters on the eef path).
    pub fn flower_330m() -> Self {
        Self::new(1024, 18, 16)
    }

    /// The paper's downscaled FLOWER (31M): width 512, 4 blocks, 8 heads.
    pub fn flower_31m() -> Self {
        Self::new(512, 4, 8)
    }

    /// A preset by name (`flower-330m`, `flower-31m`); `None` for any other name.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "flower-330m" => Some(Self::flower_330m()),
            "flower-31m" => Some(Self::flower_31m()),
            _ => None,
        }
    }

    /// Width of one attention head, `dit_dim / n_heads`.
    pub fn head_dim(&self) -> usize {
        self.dit_dim / self.n_heads
    }

    /// Parses and validates a JSON FLOWER config (`context_len` defaults to 80).
    pub fn from_json(text: &str) -> Result<Self> {
        let c: FlowerConfig = serde_json::from_str(text).map_err(|e| {
            NinaError::config(
                "<flower config>",
                format!("invalid FLOWER config JSON: {e}"),
            )
        })?;
        c.validate()?;
        Ok(c)
    }

    /// Rejects sizes past the docs/formats.md bounds, a non-positive or non-finite `rope_theta`, heads
    /// that do not divide `dit_dim` or give an odd head width, a chunk longer than the RoPE table and
    /// zero sampling steps; errors name the field.
    pub fn validate(&self) -> Result<()> {
        // Bounds far above the paper's presets (width 1024, 18 blocks, 16 heads, 4 steps, RoPE 100),
        // checked before any of them sizes a table, a loop or an allocation (docs/formats.md).
        let bounds = [
            ("dit_dim", self.dit_dim, 16384),
            ("n_layers", self.n_layers, 256),
            ("n_heads", self.n_heads, 1024),
            ("act_window_size", self.act_window_size, 4096),
            ("action_dim", self.action_dim, 4096),
            ("vlm_dim", self.vlm_dim, 65536),
            ("mlp_hidden", self.mlp_hidden, 262144),
            ("rope_max_len", self.rope_max_len, 8192),
            ("num_sampling_steps", self.num_sampling_steps, 1000),
            ("context_len", self.context_len, 65536),
        ];
        for (field, v, max) in bounds {
            if v > max {
                return Err(NinaError::config(
                    field,
                    format!("{v} is past the bound of {max} (docs/formats.md: FLOWER's presets are far inside it)"),
                ));
            }
        }
        if !(self.rope_theta.is_finite() && self.rope_theta > 0.0) {
            return Err(NinaError::config(
                "rope_theta",
                format!("must be positive and finite, got {}", self.rope_theta),
            ));
        }
        if self.dit_dim == 0 || self.n_heads == 0 || self.dit_dim % self.n_heads != 0 {
            return Err(NinaError::config(
                "n_heads",
                format!(
                    "{} heads do not divide dit_dim {}",
                    self.n_heads, self.dit_dim
                ),
            ));
        }
        if self.head_dim() % 2 != 0 {
            return Err(NinaError::config(
                "n_heads",
                "RoPE needs an even head dimension",
            ));
        }
        if self.act_window_size > self.rope_max_len {
            return Err(NinaError::config(
                "rope_max_len",
                "shorter than the action chunk",
            ));
        }
        if self.num_sampling_steps == 0 {
            return Err(NinaError::config("num_sampling_steps", "must be positive"));
        }
        Ok(())
    }
}
