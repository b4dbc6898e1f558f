//! The CPU path's building blocks: a dense layer with transposed weights (the inner loop runs along the
//! output, contiguous, so it vectorises), LayerNorm, exact GELU. Plain f32, no allocation.

use crate::model::{LayerNorm, Linear, LN_EPS};

/// Rows of the activation matrix processed together, so each weight row is loaded once per tile.
const ROW_TILE: usize = 8;

/// y = x W^T + b with W stored transposed: `wt` is [inp][out].
#[derive(Clone, Debug)]
pub struct Dense {
    pub wt: Vec<f32>,
    pub b: Vec<f32>,
    pub inp: usize,
    pub out: usize,
}

impl Dense {
    /// From a PyTorch-layout weight [out, inp] (and optional bias).
    pub fn from_rows(w: &[f32], b: Option<&[f32]>, out: usize, inp: usize) -> Self {
        let mut wt = vec![0.0; inp * out];
        for o in 0..out {
            for i in 0..inp {
                wt[i * out + o] = w[o * inp + i];
            }
        }
        Dense {
            wt,
            b: b.map_or_else(|| vec![0.0; out], |b| b.to_vec()),
            inp,
            out,
        }
    }

    pub fn from_linear(l: &Linear) -> Self {
        Self::from_rows(&l.weight, l.bias.as_deref(), l.out_dim, l.in_dim)
    }

    /// The columns `[from, from + n)` of the input side of `l` (e.g. the x1 or the c part of the
    /// first conditioner layer), with or without the bias.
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
        let mut wt = vec![0.0; inp * out];
        let mut b = Vec::with_capacity(out);
        let mut off = 0;
        for p in parts {
            assert_eq!(p.inp, inp, "concat_outputs: input widths differ");
            for i in 0..inp {
                wt[i * out + off..i * out + off + p.out]
                    .copy_from_slice(&p.wt[i * p.out..(i + 1) * p.out]);
            }
            b.extend_from_slice(&p.b);
            off += p.out;
        }
        Dense { wt, b, inp, out }
    }

    /// `rows` rows: y[r, 0..out] = b + x[r, 0..inp] W^T, with row strides `xs` and `ys`.
    #[inline]
    pub fn apply(&self, x: &[f32], xs: usize, rows: usize, y: &mut [f32], ys: usize) {
        let (inp, out) = (self.inp, self.out);
        let mut r0 = 0;
        while r0 < rows {
            let r1 = (r0 + ROW_TILE).min(rows);
            for r in r0..r1 {
                y[r * ys..r * ys + out].copy_from_slice(&self.b);
            }
            for i in 0..inp {
                let w = &self.wt[i * out..(i + 1) * out];
                for r in r0..r1 {
                    let xi = x[r * xs + i];
                    let yr = &mut y[r * ys..r * ys + out];
                    for (yo, wo) in yr.iter_mut().zip(w) {
                        *yo += xi * wo;
                    }
                }
            }
            r0 = r1;
        }
    }

    /// y[r] += x[r] W^T (no bias), for accumulating a second input part.
    #[inline]
    pub fn apply_acc(&self, x: &[f32], xs: usize, rows: usize, y: &mut [f32], ys: usize) {
        let out = self.out;
        for i in 0..self.inp {
            let w = &self.wt[i * out..(i + 1) * out];
            for r in 0..rows {
                let xi = x[r * xs + i];
                let yr = &mut y[r * ys..r * ys + out];
                for (yo, wo) in yr.iter_mut().zip(w) {
                    *yo += xi * wo;
                }
            }
        }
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
    #[inline]
    pub fn apply(&self, x: &mut [f32], s: usize, rows: usize) {
        let n = self.g.len();
        for r in 0..rows {
            let row = &mut x[r * s..r * s + n];
            self.apply_row(row);
        }
    }

    /// Normalises `src` into `dst` (same width), leaving `src` unchanged.
    #[inline]
    pub fn apply_to(&self, src: &[f32], dst: &mut [f32], s: usize, rows: usize) {
        let n = self.g.len();
        for r in 0..rows {
            dst[r * s..r * s + n].copy_from_slice(&src[r * s..r * s + n]);
            self.apply_row(&mut dst[r * s..r * s + n]);
        }
    }

    #[inline]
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

/// Exact (erf) GELU, as PyTorch's default `nn.GELU()`.
#[inline]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline]
pub fn gelu_rows(x: &mut [f32], s: usize, rows: usize, n: usize) {
    for r in 0..rows {
        for v in &mut x[r * s..r * s + n] {
            *v = gelu(*v);
        }
    }
}

/// Grows a scratch buffer to at least `n` values (allocates only when a bigger batch first arrives).
#[inline]
pub fn ensure(buf: &mut Vec<f32>, n: usize) {
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
}

/// x[r, :] = x[r, :] W (row vector times an F x F row-major matrix), through `tmp`.
#[inline]
pub fn matvec_rows(x: &mut [f32], tmp: &mut [f32], w: &[f32], n: usize, rows: usize) {
    for r in 0..rows {
        let xr = &x[r * n..(r + 1) * n];
        let tr = &mut tmp[r * n..(r + 1) * n];
        tr.fill(0.0);
        for (i, &xi) in xr.iter().enumerate() {
            let wr = &w[i * n..(i + 1) * n];
            for (t, &wv) in tr.iter_mut().zip(wr) {
                *t += xi * wv;
            }
        }
    }
    x[..rows * n].copy_from_slice(&tmp[..rows * n]);
}

/// Gathers each row's `group`-sized blocks by `idx`: out[r, j] = x[r, idx[j]] (blocks of `group`
/// scalars: 1 for the MLP's flat permutation, D for the Transformer's token permutation).
#[inline]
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
