//! NinA-Transformer on the CPU. The cross-attention onto the single condition token is exactly
//! out_proj(v_proj(cond_proj_j(c))) (softmax over one key is 1), so it becomes a per-sub-block bias
//! computed once per observation (folded into one matrix by `exec::pack::ContextPack`); LN2 and the Q/K
//! projections of the cross-attention drop out.
//! Precomputed at load: transposed weights, the two heads' first layers fused into [h -> 4h].

use super::fastmath::madd;
use super::kernels::{ensure, gelu_rows, tanh_all, Dense, Norm};
use super::step::{Scratch, StepFrame};
use super::team::Team;
use crate::config::FlowConfig;
use crate::model::{Coupling, FlowStep};

/// One row's values after one of the WGSL path's Transformer kernels, as the CPU path computes them:
/// what the per-kernel tests hold each kernel to (runtime/tests/kernels.rs). `values` is the state x
/// for `trans_embed` and `trans_out`, else the kernel's scratch output (E, QKV or G).
pub struct Snapshot<'a> {
    /// The WGSL kernel this snapshot stands for (e.g. `trans_embed`, `trans_out`).
    pub kernel: &'static str,
    /// The sub-block, for the per-sub-block kernels.
    pub sub: Option<usize>,
    /// The state or scratch output after the kernel, in the CPU path's layout (see `order`).
    pub values: &'a [f32],
    /// The scratch E `[T2][H]` the embed kernel also writes (beside the state), else empty.
    pub extra: &'a [f32],
    /// For the QKV snapshot: `values` is in blocks of `order.len()` in the head-minor order
    /// (`head_minor`), position p holding the reference's index `order[p]` of its block.
    pub order: Option<&'a [usize]>,
}

impl Snapshot<'_> {
    /// `values` in the reference's order.
    pub fn reference_values(&self) -> Vec<f32> {
        let Some(order) = self.order else {
            return self.values.to_vec();
        };
        let mut out = vec![0.0; self.values.len()];
        for (src, dst) in self
            .values
            .chunks_exact(order.len())
            .zip(out.chunks_exact_mut(order.len()))
        {
            for (&v, &o) in src.iter().zip(order) {
                dst[o] = v;
            }
        }
        out
    }
}

/// Where a step's snapshots go (a no-op on the fast path).
pub type Snap<'s> = &'s mut dyn FnMut(Snapshot<'_>);

/// The head-minor order of an `h`-wide attention vector of `heads` heads: position d * heads + j
/// holds the reference's h-index j * (h / heads) + d (feature d of head j). `order[p]` is the
/// reference index at position p.
pub(crate) fn head_minor(h: usize, heads: usize) -> Vec<usize> {
    let hd = h / heads;
    (0..h).map(|p| (p % heads) * hd + p / heads).collect()
}

struct SubCpu {
    n1: Norm,
    /// [h -> 3h]: q, k, v of the self-attention.
    qkv: Dense,
    out: Dense,
}

pub(super) struct TransStep {
    frame: StepFrame,
    input_proj: Dense,
    subs: Vec<SubCpu>,
    norm3: Norm,
    /// [h -> 4h]: ff_mult.0 (first 2h) and ff_shift.0.
    heads0: Dense,
    mult3: Dense,
    shift3: Dense,
    h: usize,
    heads: usize,
    /// `head_minor(h, heads)`: the layout of q, k, v and the attention's output.
    order: Vec<usize>,
    d: usize,
    half_tokens: usize,
}

impl TransStep {
    /// f32 values of scratch one row needs in a call (`conditioner`'s x1, e, a, b, s, t for each of
    /// its tokens and the frame's tmp of `fdim`), and the fixed part (the attention scores), for
    /// `CpuExec::working_bytes`.
    pub(super) fn scratch_per_row(&self, fdim: usize) -> (usize, usize) {
        let (h, d) = (self.h, self.d);
        (
            self.half_tokens * (3 * d + 8 * h) + fdim,
            (self.half_tokens + 2) * self.heads,
        )
    }

    pub(super) fn new(st: &FlowStep, cfg: &FlowConfig) -> Self {
        let Coupling::Trans(t) = &st.coupling else {
            unreachable!("Transformer step built from a non-Transformer coupling")
        };
        let subs = t
            .subblocks
            .iter()
            .map(|sb| {
                let (h, order) = (cfg.affine_dim, head_minor(cfg.affine_dim, cfg.n_heads));
                // q, k and v each in the head-minor order: output rows of in_proj permuted.
                let (w, b) = (&sb.self_attn.in_proj_weight, &sb.self_attn.in_proj_bias);
                let mut qkv_w = Vec::with_capacity(w.len());
                let mut qkv_b = Vec::with_capacity(b.len());
                for part in 0..3 {
                    for &o in &order {
                        let src = part * h + o;
                        qkv_w.extend_from_slice(&w[src * h..(src + 1) * h]);
                        qkv_b.push(b[src]);
                    }
                }
                // out_proj reads the attention in the head-minor order: its input columns permuted.
                let op = &sb.self_attn.out_proj;
                let out_w: Vec<f32> = (0..op.out_dim)
                    .flat_map(|r| order.iter().map(move |&c| op.weight[r * op.in_dim + c]))
                    .collect();
                SubCpu {
                    n1: Norm::from(&sb.norm1),
                    qkv: Dense::from_rows(&qkv_w, Some(&qkv_b), 3 * h, h),
                    out: Dense::from_rows(&out_w, op.bias.as_deref(), op.out_dim, op.in_dim),
                }
            })
            .collect();
        TransStep {
            frame: StepFrame::new(st, cfg.action_dim, cfg.half_tokens() * cfg.action_dim),
            input_proj: Dense::from_linear(&t.input_proj),
            subs,
            norm3: Norm::from(&t.norm3),
            heads0: Dense::concat_outputs(&[
                Dense::from_linear(&t.ff_mult.l0),
                Dense::from_linear(&t.ff_shift.l0),
            ]),
            mult3: Dense::from_linear(&t.ff_mult.l3),
            shift3: Dense::from_linear(&t.ff_shift.l3),
            h: cfg.affine_dim,
            heads: cfg.n_heads,
            order: head_minor(cfg.affine_dim, cfg.n_heads),
            d: cfg.action_dim,
            half_tokens: cfg.half_tokens(),
        }
    }

    /// The largest product of a one-sample call (multiply-adds).
    pub(super) fn largest_product(&self) -> usize {
        let n = self.half_tokens;
        self.subs
            .iter()
            .map(|s| n * s.qkv.inp * s.qkv.ws)
            .fold(n * self.heads0.inp * self.heads0.ws, usize::max)
    }

    /// Self-attention over each sample's `n` tokens: qkv [rows*n, 3h] -> att [rows*n, h], both in
    /// the head-minor layout (`head_minor`: feature d of head j at d * heads + j), so every
    /// step below runs across the heads in vector lanes. Per head the arithmetic is the scalar
    /// reference's, in its order: each score a dot over d from 0, the softmax's max, exp and sum
    /// over the keys in order, each output a sum over the keys from 0. (One head's 16-value dot as a
    /// serial chain of scalar FMAs was 20% of the paper-size Transformer's batch-64 call.)
    #[inline(always)]
    fn attention<const FMA: bool>(
        &self,
        qkv: &[f32],
        att: &mut [f32],
        samples: usize,
        sc_scores: &mut [f32],
    ) {
        let (h, n, heads) = (self.h, self.half_tokens, self.heads);
        let hd = h / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let (scores, rest) = sc_scores.split_at_mut(n * heads);
        let (mx, sum) = rest[..2 * heads].split_at_mut(heads);
        for r in 0..samples {
            let base = r * n;
            let key = |j: usize, part: usize, d: usize| {
                let o = (base + j) * 3 * h + part * h + d * heads;
                &qkv[o..o + heads]
            };
            for i in 0..n {
                scores.fill(0.0);
                for d in 0..hd {
                    let q = key(i, 0, d);
                    for (j, s) in scores.chunks_exact_mut(heads).enumerate() {
                        for ((sv, &qv), &kv) in s.iter_mut().zip(q).zip(key(j, 1, d)) {
                            *sv = madd::<FMA>(qv, kv, *sv);
                        }
                    }
                }
                mx.fill(f32::NEG_INFINITY);
                for s in scores.chunks_exact_mut(heads) {
                    for (sv, m) in s.iter_mut().zip(mx.iter_mut()) {
                        *sv *= scale;
                        *m = m.max(*sv);
                    }
                }
                sum.fill(0.0);
                for s in scores.chunks_exact_mut(heads) {
                    for ((sv, &m), t) in s.iter_mut().zip(mx.iter()).zip(sum.iter_mut()) {
                        *sv = (*sv - m).exp();
                        *t += *sv;
                    }
                }
                for s in scores.chunks_exact_mut(heads) {
                    for (sv, &t) in s.iter_mut().zip(sum.iter()) {
                        *sv /= t;
                    }
                }
                let o = &mut att[(base + i) * h..(base + i + 1) * h];
                o.fill(0.0);
                for (j, w) in scores.chunks_exact(heads).enumerate() {
                    for (d, od) in o.chunks_exact_mut(heads).enumerate() {
                        for ((ov, &wv), &vv) in od.iter_mut().zip(w).zip(key(j, 2, d)) {
                            *ov = madd::<FMA>(wv, vv, *ov);
                        }
                    }
                }
            }
        }
    }

    /// s = tanh(ff_mult(...)) into sc.s and t = ff_shift(...) into sc.t, [rows*n, D] each.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn conditioner<const FMA: bool>(
        &self,
        x: &[f32],
        fdim: usize,
        samples: usize,
        ctx: &[f32],
        sc: &mut Scratch,
        team: Option<&Team>,
        snap: Snap<'_>,
    ) {
        let (h, n, d) = (self.h, self.half_tokens, self.d);
        let m = samples * n;
        ensure(&mut sc.x1, m * d);
        ensure(&mut sc.e, m * h);
        ensure(&mut sc.a, m * 4 * h);
        ensure(&mut sc.b, m * 3 * h);
        ensure(&mut sc.s, m * d);
        ensure(&mut sc.t, m * d);
        for r in 0..samples {
            sc.x1[r * n * d..(r + 1) * n * d].copy_from_slice(&x[r * fdim..r * fdim + n * d]);
        }
        self.input_proj
            .apply_on::<FMA>(team, &sc.x1, d, m, &mut sc.e, h);
        snap(Snapshot {
            kernel: "trans_embed.wgsl",
            sub: None,
            values: &x[..samples * fdim],
            extra: &sc.e[..m * h],
            order: None,
        });
        for (j, sb) in self.subs.iter().enumerate() {
            sb.n1.apply_to(&sc.e, &mut sc.a, h, m);
            sb.qkv.apply_on::<FMA>(team, &sc.a, h, m, &mut sc.b, 3 * h);
            snap(Snapshot {
                kernel: "trans_ln_linear.wgsl (qkv)",
                sub: Some(j),
                values: &sc.b[..m * 3 * h],
                extra: &[],
                order: Some(&self.order),
            });
            self.attention::<FMA>(&sc.b, &mut sc.a, samples, &mut sc.scores);
            // e += out_proj(att) + cross-attention bias, accumulated in place.
            let bias = &ctx[j * h..(j + 1) * h];
            sb.out.apply_acc_on::<FMA>(team, &sc.a, h, m, &mut sc.e, h);
            for r in 0..m {
                for ((ev, bv), ob) in sc.e[r * h..(r + 1) * h].iter_mut().zip(bias).zip(&sb.out.b) {
                    *ev += bv + ob;
                }
            }
            snap(Snapshot {
                kernel: "trans_attn.wgsl",
                sub: Some(j),
                values: &sc.e[..m * h],
                extra: &[],
                order: None,
            });
        }
        self.norm3.apply(&mut sc.e, h, m);
        self.heads0
            .apply_on::<FMA>(team, &sc.e, h, m, &mut sc.a, 4 * h);
        gelu_rows::<FMA>(&mut sc.a, 4 * h, m, 4 * h);
        snap(Snapshot {
            kernel: "trans_ln_linear.wgsl (ffn)",
            sub: None,
            values: &sc.a[..m * 4 * h],
            extra: &[],
            order: None,
        });
        self.mult3
            .apply_on::<FMA>(team, &sc.a, 4 * h, m, &mut sc.s, d);
        self.shift3
            .apply_on::<FMA>(team, &sc.a[2 * h..], 4 * h, m, &mut sc.t, d);
        tanh_all::<FMA>(&mut sc.s[..m * d]);
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn inverse<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ctx: &[f32],
        ld: &mut [f64],
        sc: &mut Scratch,
        team: Option<&Team>,
        snap: Snap<'_>,
    ) {
        ensure(&mut sc.scores, (self.half_tokens + 2) * self.heads);
        self.frame.inverse::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc, team, &mut *snap)
        });
        snap(Snapshot {
            kernel: "trans_out.wgsl",
            sub: None,
            values: &x[..rows * fdim],
            extra: &[],
            order: None,
        });
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn forward<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ctx: &[f32],
        ld: &mut [f64],
        sc: &mut Scratch,
        team: Option<&Team>,
        snap: Snap<'_>,
    ) {
        ensure(&mut sc.scores, (self.half_tokens + 2) * self.heads);
        self.frame.forward::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc, team, &mut *snap)
        });
        snap(Snapshot {
            kernel: "trans_out.wgsl",
            sub: None,
            values: &x[..rows * fdim],
            extra: &[],
            order: None,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::{head_minor, Snapshot};

    /// The head-minor order is a permutation (feature d of head j at d * heads + j), and a snapshot
    /// in it reads back in the reference's order, block by block.
    #[test]
    fn head_minor_is_a_permutation_that_snapshots_undo() {
        let (h, heads) = (12, 3);
        let order = head_minor(h, heads);
        let mut seen = order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..h).collect::<Vec<_>>());
        // Position 1 * 3 + 2 (feature 1 of head 2) holds the reference's 2 * 4 + 1.
        assert_eq!(order[5], 9);
        let reference: Vec<f32> = (0..2 * h).map(|v| v as f32).collect();
        let minor: Vec<f32> = (0..2 * h)
            .map(|p| reference[(p / h) * h + order[p % h]])
            .collect();
        let snap = Snapshot {
            kernel: "trans_ln_linear.wgsl (qkv)",
            sub: Some(0),
            values: &minor,
            extra: &[],
            order: Some(&order),
        };
        assert_eq!(snap.reference_values(), reference);
    }
}
