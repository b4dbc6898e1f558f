//! The reference's building blocks as plain f32 arrays, PyTorch layout (`[out, in]` Linear weights,
//! row-major), each with the one walk that names its tensors (`walk.rs`).

use super::walk::{Init, Walker};
use crate::error::Result;
use crate::io::names::join;

/// Exact (erf) GELU, as PyTorch's default `nn.GELU()`, with libm's erff (one value at a time): the
/// scalar reference the CPU path's vectorised GELU (`exec/cpu/fastmath.rs`) is checked against.
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// `nn.Linear`: y = x W^T + b, `weight` is [out, in] row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    /// `[out_dim, in_dim]` row-major weights.
    pub weight: Vec<f32>,
    /// `[out_dim]` bias, or `None` for a bias-free layer.
    pub bias: Option<Vec<f32>>,
    /// Number of outputs (rows of `weight`).
    pub out_dim: usize,
    /// Number of inputs (columns of `weight`).
    pub in_dim: usize,
}

impl Linear {
    /// The layer's shape, its values filled by a walk.
    pub fn new(out_dim: usize, in_dim: usize, bias: bool) -> Self {
        Linear {
            weight: Vec::new(),
            bias: bias.then(Vec::new),
            out_dim,
            in_dim,
        }
    }

    /// `weight` and `bias`; PyTorch's default init, both uniform in +-1/sqrt(in).
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        self.walk_with(w, prefix, None)
    }

    /// `walk` with the bias's init replaced (MultiheadAttention's zeroed `out_proj` bias).
    pub(crate) fn walk_with(
        &mut self,
        w: &mut dyn Walker,
        prefix: &str,
        bias_init: Option<Init>,
    ) -> Result<()> {
        let k = 1.0 / (self.in_dim as f32).sqrt();
        let shape = [self.out_dim, self.in_dim];
        w.floats(
            &join(prefix, "weight"),
            &shape,
            Init::Uniform(k),
            &mut self.weight,
        )?;
        if let Some(b) = &mut self.bias {
            let init = bias_init.unwrap_or(Init::Uniform(k));
            w.floats(&join(prefix, "bias"), &[self.out_dim], init, b)?;
        }
        Ok(())
    }

    /// Reads `prefix.weight` (and `prefix.bias`) of exactly this shape from a file.
    pub fn load(
        f: &crate::io::TensorFile,
        prefix: &str,
        out_dim: usize,
        in_dim: usize,
        bias: bool,
    ) -> Result<Self> {
        let mut l = Linear::new(out_dim, in_dim, bias);
        l.walk(&mut super::walk::Loader { file: f }, prefix)?;
        Ok(l)
    }

    /// PyTorch's default init from `rng`.
    pub fn random(
        rng: &mut rand_chacha::ChaCha8Rng,
        out_dim: usize,
        in_dim: usize,
        bias: bool,
    ) -> Self {
        let mut l = Linear::new(out_dim, in_dim, bias);
        l.walk(&mut super::walk::Initializer { rng }, "")
            .expect("initialising cannot fail");
        l
    }

    /// Records `prefix.weight` (and `prefix.bias`) for writing, through the walk.
    pub fn push(&self, prefix: &str, out: &mut Vec<(String, crate::io::OutTensor)>) {
        let mut saver = super::walk::Saver::default();
        self.clone()
            .walk(&mut saver, prefix)
            .expect("recording tensors cannot fail");
        out.extend(saver.out);
    }

    /// y = x W^T + b for one row (reference arithmetic, used by tests and small host-side work).
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        (0..self.out_dim)
            .map(|o| {
                let row = &self.weight[o * self.in_dim..(o + 1) * self.in_dim];
                let dot: f64 = row.iter().zip(x).map(|(w, v)| *w as f64 * *v as f64).sum();
                (dot + self.bias.as_ref().map_or(0.0, |b| b[o] as f64)) as f32
            })
            .collect()
    }

    /// Number of stored floats: weight plus bias.
    pub fn n_params(&self) -> usize {
        self.weight.len() + self.bias.as_ref().map_or(0, Vec::len)
    }

    /// An MLP on one row: the layers in order with exact GELU between them and none after the last
    /// (the observation encoder and the MSE regression head).
    pub fn apply_mlp(layers: &[Linear], x: &[f32]) -> Vec<f32> {
        let mut x = x.to_vec();
        for (i, l) in layers.iter().enumerate() {
            x = l.apply(&x);
            if i + 1 < layers.len() {
                x.iter_mut().for_each(|v| *v = gelu(*v));
            }
        }
        x
    }
}

/// `nn.LayerNorm(dim)` with affine weight and bias, eps 1e-5.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    /// `[dim]` elementwise scale (gamma).
    pub weight: Vec<f32>,
    /// `[dim]` elementwise shift (beta).
    pub bias: Vec<f32>,
}

/// The epsilon added to the variance in every NinA LayerNorm (PyTorch's default, 1e-5).
pub const LN_EPS: f32 = 1e-5;

impl LayerNorm {
    /// PyTorch's init (weight ones, bias zeros); the walk reads or keeps them.
    pub fn new(dim: usize) -> Self {
        LayerNorm {
            weight: vec![1.0; dim],
            bias: vec![0.0; dim],
        }
    }

    /// `prefix.weight` (init ones) and `prefix.bias` (init zeros), both `[dim]`.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        let d = [self.weight.len()];
        w.floats(&join(prefix, "weight"), &d, Init::Ones, &mut self.weight)?;
        w.floats(&join(prefix, "bias"), &d, Init::Zeros, &mut self.bias)
    }
}

/// `nn.MultiheadAttention(h, heads, batch_first=True)`: `in_proj_weight` rows are [W_q; W_k; W_v].
#[derive(Clone, Debug, PartialEq)]
pub struct Mha {
    /// `[3h, h]` row-major: rows `0..h` are W_q, `h..2h` W_k, `2h..3h` W_v.
    pub in_proj_weight: Vec<f32>,
    /// `[3h]`: the q, k and v biases in that order.
    pub in_proj_bias: Vec<f32>,
    /// `Linear(h -> h)` applied to the concatenated heads.
    pub out_proj: Linear,
    /// The embedding width h (all heads together).
    pub dim: usize,
}

impl Mha {
    /// The layer's shape for width `h`, its values filled by a walk.
    pub fn new(h: usize) -> Self {
        Mha {
            in_proj_weight: Vec::new(),
            in_proj_bias: Vec::new(),
            out_proj: Linear::new(h, h, true),
            dim: h,
        }
    }

    /// PyTorch: `out_proj` is built (and drawn) first, then its bias is zeroed; `in_proj_weight`
    /// xavier-uniform, `in_proj_bias` zero. The walk keeps that order, so seeded weights stay the same.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        let h = self.dim;
        let k = 1.0 / (h as f32).sqrt();
        self.out_proj
            .walk_with(w, &join(prefix, "out_proj"), Some(Init::DrawnThenZero(k)))?;
        let xavier = (6.0 / (h + 3 * h) as f32).sqrt();
        w.floats(
            &join(prefix, "in_proj_weight"),
            &[3 * h, h],
            Init::Uniform(xavier),
            &mut self.in_proj_weight,
        )?;
        w.floats(
            &join(prefix, "in_proj_bias"),
            &[3 * h],
            Init::Zeros,
            &mut self.in_proj_bias,
        )
    }

    /// The q (0), k (1) or v (2) projection as a Linear.
    pub fn projection(&self, which: usize) -> Linear {
        let h = self.dim;
        Linear {
            weight: self.in_proj_weight[which * h * h..(which + 1) * h * h].to_vec(),
            bias: Some(self.in_proj_bias[which * h..(which + 1) * h].to_vec()),
            out_dim: h,
            in_dim: h,
        }
    }
}
