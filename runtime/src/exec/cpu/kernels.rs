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
        let mean = lane_sum(row, |v| v) / n;
        let var = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + LN_EPS).sqrt();
        for ((v, g), b) in row.iter_mut().zip(&self.g).zip(&self.b) {
            *v = (*v - mean) * inv * g + b;
        }
    }
}

/// Sum of f(v) over `x` in 16 interleaved partial sums combined pairwise, then the tail in order: a
/// fixed order (the same bits on every target), which the compiler turns into two 8-wide vector adds
/// per 16 values instead of one serial chain of scalar adds (LayerNorm's mean and variance were 44%
/// of NinA-MLP's batch-64 time as serial chains: docs/performance.md).
#[inline(always)]
pub fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    const L: usize = 16;
    let mut acc = [0.0f32; L];
    let mut chunks = x.chunks_exact(L);
    for c in &mut chunks {
        for k in 0..L {
            acc[k] += f(c[k]);
        }
    }
    let mut w = L;
    while w > 1 {
        w /= 2;
        for k in 0..w {
            acc[k] += acc[k + w];
        }
    }
    chunks.remainder().iter().fold(acc[0], |a, &v| a + f(v))
}

/// One affine coupling on a row's second half x2 with scales `s` (already tanh-bounded) and shifts
/// `t`: forward x2 = x2 e^s + t, inverse x2 = (x2 - t) e^-s. Returns sum(s), the forward log-det of
/// the coupling, in f64 (four partial sums, so it vectorises).
#[inline(always)]
pub fn affine_row<const FMA: bool>(x2: &mut [f32], s: &[f32], t: &[f32], inverse: bool) -> f64 {
    if inverse {
        for ((xv, &sv), &tv) in x2.iter_mut().zip(s).zip(t) {
            *xv = (*xv - tv) * fastmath::exp_unit::<FMA>(-sv);
        }
    } else {
        for ((xv, &sv), &tv) in x2.iter_mut().zip(s).zip(t) {
            *xv = fastmath::madd::<FMA>(*xv, fastmath::exp_unit::<FMA>(sv), tv);
        }
    }
    let mut acc = [0.0f64; 4];
    let mut chunks = s.chunks_exact(4);
    for c in &mut chunks {
        for k in 0..4 {
            acc[k] += c[k] as f64;
        }
    }
    chunks
        .remainder()
        .iter()
        .fold((acc[0] + acc[2]) + (acc[1] + acc[3]), |a, &v| a + v as f64)
}

/// The coupling on `rows` rows of `x` ([rows, fdim]): each row's values from `k` on are transformed
/// by `affine_row` with that row's `k` scales and shifts from `s` and `t` ([rows, k]); `ld[r]` gains
/// the coupling's log-det plus `extra_ld` (the step's PLU log-det). Shared by the MLP and Transformer
/// steps.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn couple_rows<const FMA: bool>(
    x: &mut [f32],
    fdim: usize,
    k: usize,
    rows: usize,
    s: &[f32],
    t: &[f32],
    ld: &mut [f64],
    extra_ld: f64,
    inverse: bool,
) {
    for r in 0..rows {
        let x2 = &mut x[r * fdim + k..(r + 1) * fdim];
        let (sr, tr) = (&s[r * k..(r + 1) * k], &t[r * k..(r + 1) * k]);
        ld[r] += affine_row::<FMA>(x2, sr, tr, inverse) + extra_ld;
    }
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
        // Exactly what is needed (resize alone may double the capacity): `working_bytes` counts it.
        buf.reserve_exact(n - buf.len());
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
        if group == 1 {
            // One value per index (the MLP's feature permutation): a plain gather, not a
            // one-element copy per index (measured: 15-20% of NinA-MLP at batch 64 when the group
            // was not a constant the compiler could see).
            for (d, &i) in dst.iter_mut().zip(idx) {
                *d = src[i];
            }
            continue;
        }
        for (j, &i) in idx.iter().enumerate() {
            dst[j * group..(j + 1) * group].copy_from_slice(&src[i * group..(i + 1) * group]);
        }
    }
    x[..rows * n].copy_from_slice(&tmp[..rows * n]);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 250.0 - 2.0)
            .collect()
    }

    /// Every length (below, at and across the 16 lanes) sums to the f64 sum, and so does a mapped sum.
    #[test]
    fn lane_sum_matches_the_f64_sum_at_every_length() {
        for n in 0..70 {
            let x = values(n, 7);
            let want: f64 = x.iter().map(|&v| v as f64).sum();
            let got = lane_sum(&x, |v| v) as f64;
            assert!(
                (got - want).abs() < 1e-5 * (1.0 + want.abs()),
                "n={n}: {got} vs {want}"
            );
            let want_sq: f64 = x.iter().map(|&v| (v as f64) * (v as f64)).sum();
            let got_sq = lane_sum(&x, |v| v * v) as f64;
            assert!(
                (got_sq - want_sq).abs() < 1e-5 * want_sq.max(1.0),
                "n={n} squares"
            );
        }
    }

    /// LayerNorm rows come out with mean b and spread g (unit gain, zero bias: mean 0, variance 1).
    #[test]
    fn norm_rows_have_zero_mean_and_unit_variance() {
        for n in [2usize, 15, 16, 17, 64, 65, 256] {
            let norm = Norm {
                g: vec![1.0; n],
                b: vec![0.0; n],
            };
            let mut x = values(2 * n, 3);
            norm.apply(&mut x, n, 2);
            for r in 0..2 {
                let row = &x[r * n..(r + 1) * n];
                let mean: f64 = row.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
                let var: f64 =
                    row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
                assert!(mean.abs() < 1e-5, "n={n} row {r}: mean {mean}");
                assert!((var - 1.0).abs() < 1e-3, "n={n} row {r}: variance {var}");
            }
        }
    }

    /// The inverse coupling undoes the forward one, and both return sum(s) (the forward log-det).
    #[test]
    fn affine_row_inverse_undoes_forward_and_returns_the_log_det() {
        for n in [1usize, 3, 4, 5, 35, 64] {
            let s: Vec<f32> = values(n, 11).iter().map(|v| v.tanh()).collect();
            let t = values(n, 5);
            let x0 = values(n, 9);
            let mut x = x0.clone();
            let want: f64 = s.iter().map(|&v| v as f64).sum();
            let fwd = affine_row::<false>(&mut x, &s, &t, false);
            for i in 0..n {
                let y = x0[i] as f64 * (s[i] as f64).exp() + t[i] as f64;
                assert!(
                    (x[i] as f64 - y).abs() < 1e-5 * (1.0 + y.abs()),
                    "forward n={n} i={i}"
                );
            }
            let inv = affine_row::<false>(&mut x, &s, &t, true);
            for i in 0..n {
                assert!(
                    (x[i] - x0[i]).abs() < 1e-5 * (1.0 + x0[i].abs()),
                    "round trip n={n} i={i}"
                );
            }
            assert!(
                (fwd - want).abs() < 1e-12 && (inv - want).abs() < 1e-12,
                "log-det n={n}"
            );
        }
    }
}
