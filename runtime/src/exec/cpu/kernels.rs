//! The CPU path's building blocks: a dense layer with transposed weights (the inner loop runs along the
//! output, contiguous, so it vectorises), LayerNorm, exact GELU. Plain f32, no allocation.

use super::fastmath;
use super::gemm::{self, Weights};
use super::team::Team;
use crate::model::{LayerNorm, Linear, LN_EPS};

/// y = x W^T + b with W stored transposed, padded and in panels: `wt` holds [inp][ws] in
/// `gemm`'s panel layout (`gemm::panel_index`), `ws` = `out` rounded up to a multiple of 16 (zeros
/// beyond `out`), so the register-blocked kernel in `gemm.rs` never needs a ragged edge.
#[derive(Clone, Debug)]
pub struct Dense {
    pub wt: Vec<f32>,
    /// [ws], zeros beyond `out`.
    pub b: Vec<f32>,
    pub inp: usize,
    pub out: usize,
    pub ws: usize,
}

impl Dense {
    /// From a PyTorch-layout weight [out, inp] (and optional bias).
    pub fn from_rows(w: &[f32], b: Option<&[f32]>, out: usize, inp: usize) -> Self {
        let ws = gemm::padded(out);
        let mut wt = vec![0.0; inp * ws];
        for o in 0..out {
            for i in 0..inp {
                wt[i * ws + o] = w[o * inp + i];
            }
        }
        Self::from_padded(wt, b, inp, out)
    }

    /// From a row-major, padded [inp][ws] matrix.
    fn from_padded(row_major: Vec<f32>, b: Option<&[f32]>, inp: usize, out: usize) -> Self {
        let ws = gemm::padded(out);
        let mut bias = vec![0.0; ws];
        if let Some(b) = b {
            bias[..out].copy_from_slice(b);
        }
        Dense {
            wt: gemm::to_panels(&row_major, inp, ws),
            b: bias,
            inp,
            out,
            ws,
        }
    }

    /// W^T[i, o] (input i, output o).
    fn at(&self, i: usize, o: usize) -> f32 {
        self.wt[gemm::panel_index(self.inp, i, o)]
    }

    /// From a matrix already in [inp][out] layout (and optional bias).
    pub fn from_cols(w: &[f32], b: Option<&[f32]>, inp: usize, out: usize) -> Self {
        let ws = gemm::padded(out);
        let mut wt = vec![0.0; inp * ws];
        for i in 0..inp {
            wt[i * ws..i * ws + out].copy_from_slice(&w[i * out..(i + 1) * out]);
        }
        Self::from_padded(wt, b, inp, out)
    }

    pub fn from_linear(l: &Linear) -> Self {
        Self::from_rows(&l.weight, l.bias.as_deref(), l.out_dim, l.in_dim)
    }

    /// The columns `[from, from + n)` of the input side of `l` (e.g. the x1 part of the first
    /// conditioner layer), with or without the bias.
    pub fn from_linear_cols(l: &Linear, from: usize, n: usize, bias: bool) -> Self {
        let mut w = Vec::with_capacity(l.out_dim * n);
        for o in 0..l.out_dim {
            w.extend_from_slice(&l.weight[o * l.in_dim + from..o * l.in_dim + from + n]);
        }
        let b = if bias { l.bias.as_deref() } else { None };
        Self::from_rows(&w, b, l.out_dim, n)
    }

    /// Concatenates the outputs of several layers with the same input width: [inp] -> [sum outs].
    pub fn concat_outputs(parts: &[Dense]) -> Self {
        let inp = parts[0].inp;
        let out: usize = parts.iter().map(|p| p.out).sum();
        let mut w = vec![0.0; inp * out];
        let mut b = Vec::with_capacity(out);
        let mut off = 0;
        for p in parts {
            assert_eq!(p.inp, inp, "concat_outputs: input widths differ");
            for i in 0..inp {
                for o in 0..p.out {
                    w[i * out + off + o] = p.at(i, o);
                }
            }
            b.extend_from_slice(&p.b[..p.out]);
            off += p.out;
        }
        Self::from_cols(&w, Some(&b), inp, out)
    }

    fn weights(&self) -> Weights<'_> {
        Weights {
            w: &self.wt,
            ws: self.ws,
            inp: self.inp,
            out: self.out,
        }
    }

    /// `rows` rows: y[r, 0..out] = b + x[r, 0..inp] W^T, with row strides `xs` and `ys`.
    #[inline(always)]
    pub fn apply<const FMA: bool>(
        &self,
        x: &[f32],
        xs: usize,
        rows: usize,
        y: &mut [f32],
        ys: usize,
    ) {
        self.apply_on::<FMA>(None, x, xs, rows, y, ys)
    }

    /// `apply`, split across `team` when the product is large.
    #[inline(always)]
    pub fn apply_on<const FMA: bool>(
        &self,
        team: Option<&Team>,
        x: &[f32],
        xs: usize,
        rows: usize,
        y: &mut [f32],
        ys: usize,
    ) {
        gemm::gemm_on::<FMA>(
            team,
            x,
            xs,
            rows,
            self.weights(),
            Some(&self.b),
            y,
            ys,
            false,
        );
    }

    /// y[r] += x[r] W^T (no bias), for accumulating into a residual stream; split across `team`
    /// when the product is large.
    #[inline(always)]
    pub fn apply_acc_on<const FMA: bool>(
        &self,
        team: Option<&Team>,
        x: &[f32],
        xs: usize,
        rows: usize,
        y: &mut [f32],
        ys: usize,
    ) {
        gemm::gemm_on::<FMA>(team, x, xs, rows, self.weights(), None, y, ys, true);
    }
}

/// LayerNorm parameters in a flat form.
#[derive(Clone, Debug)]
pub struct Norm {
    pub g: Vec<f32>,
    pub b: Vec<f32>,
}

impl Norm {
    pub fn from(ln: &LayerNorm) -> Self {
        Norm {
            g: ln.weight.clone(),
            b: ln.bias.clone(),
        }
    }

    /// In place over `rows` rows of width `g.len()` at stride `s`.
    #[inline(always)]
    pub fn apply(&self, x: &mut [f32], s: usize, rows: usize) {
        let n = self.g.len();
        for r in 0..rows {
            let row = &mut x[r * s..r * s + n];
            self.apply_row(row);
        }
    }

    /// Normalises `src` into `dst` (same width), leaving `src` unchanged.
    #[inline(always)]
    pub fn apply_to(&self, src: &[f32], dst: &mut [f32], s: usize, rows: usize) {
        let n = self.g.len();
        for r in 0..rows {
            dst[r * s..r * s + n].copy_from_slice(&src[r * s..r * s + n]);
            self.apply_row(&mut dst[r * s..r * s + n]);
        }
    }

    #[inline(always)]
    fn apply_row(&self, row: &mut [f32]) {
        let n = row.len() as f32;
        let mean = row.iter().sum::<f32>() / n;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + LN_EPS).sqrt();
        for ((v, g), b) in row.iter_mut().zip(&self.g).zip(&self.b) {
            *v = (*v - mean) * inv * g + b;
        }
    }
}

/// Exact (erf) GELU, as PyTorch's default `nn.GELU()`, with libm's erff (one value at a time).
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// GELU in place over `rows` rows of `n` values at stride `s` (vectorisable approximation).
#[inline(always)]
pub fn gelu_rows<const FMA: bool>(x: &mut [f32], s: usize, rows: usize, n: usize) {
    for r in 0..rows {
        for v in &mut x[r * s..r * s + n] {
            *v = fastmath::gelu::<FMA>(*v);
        }
    }
}

/// tanh in place.
#[inline(always)]
pub fn tanh_all<const FMA: bool>(x: &mut [f32]) {
    for v in x {
        *v = fastmath::tanh::<FMA>(*v);
    }
}

/// Grows a scratch buffer to at least `n` values (allocates only when a bigger batch first arrives).
#[inline(always)]
pub fn ensure(buf: &mut Vec<f32>, n: usize) {
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
}

/// x[r, :] = x[r, :] W for an F x F matrix held as a Dense (no bias), through `tmp`.
#[inline(always)]
pub fn matvec_rows<const FMA: bool>(
    x: &mut [f32],
    tmp: &mut [f32],
    w: &Dense,
    n: usize,
    rows: usize,
) {
    w.apply::<FMA>(x, n, rows, tmp, n);
    x[..rows * n].copy_from_slice(&tmp[..rows * n]);
}

/// Gathers each row's `group`-sized blocks by `idx`: out[r, j] = x[r, idx[j]] (blocks of `group`
/// scalars: 1 for the MLP's flat permutation, D for the Transformer's token permutation).
#[inline(always)]
pub fn permute_rows(x: &mut [f32], tmp: &mut [f32], idx: &[usize], group: usize, rows: usize) {
    let n = idx.len() * group;
    for r in 0..rows {
        let src = &x[r * n..(r + 1) * n];
        let dst = &mut tmp[r * n..(r + 1) * n];
        for (j, &i) in idx.iter().enumerate() {
            dst[j * group..(j + 1) * group].copy_from_slice(&src[i * group..(i + 1) * group]);
        }
    }
    x[..rows * n].copy_from_slice(&tmp[..rows * n]);
}
