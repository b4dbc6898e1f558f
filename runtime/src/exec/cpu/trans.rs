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
    pub kernel: &'static str,
    /// The sub-block, for the per-sub-block kernels.
    pub sub: Option<usize>,
    pub values: &'a [f32],
    /// The scratch E [T2][H] the embed kernel also writes (beside the state), else empty.
    pub extra: &'a [f32],
}

/// Where a step's snapshots go (a no-op on the fast path).
pub type Snap<'s> = &'s mut dyn FnMut(Snapshot<'_>);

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
    d: usize,
    half_tokens: usize,
}

impl TransStep {
    pub(super) fn new(st: &FlowStep, cfg: &FlowConfig) -> Self {
        let Coupling::Trans(t) = &st.coupling else {
            unreachable!("Transformer step built from a non-Transformer coupling")
        };
        let subs = t
            .subblocks
            .iter()
            .map(|sb| SubCpu {
                n1: Norm::from(&sb.norm1),
                qkv: Dense::from_rows(
                    &sb.self_attn.in_proj_weight,
                    Some(&sb.self_attn.in_proj_bias),
                    3 * cfg.affine_dim,
                    cfg.affine_dim,
                ),
                out: Dense::from_linear(&sb.self_attn.out_proj),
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

    /// Self-attention over each sample's `n` tokens: qkv [rows*n, 3h] -> att [rows*n, h].
    #[inline(always)]
    fn attention<const FMA: bool>(
        &self,
        qkv: &[f32],
        att: &mut [f32],
        samples: usize,
        sc_scores: &mut [f32],
    ) {
        let (h, n) = (self.h, self.half_tokens);
        let hd = h / self.heads;
        let scale = 1.0 / (hd as f32).sqrt();
        for r in 0..samples {
            let base = r * n;
            for hh in 0..self.heads {
                let off = hh * hd;
                for i in 0..n {
                    let q = &qkv[(base + i) * 3 * h + off..(base + i) * 3 * h + off + hd];
                    let scores = &mut sc_scores[..n];
                    let mut mx = f32::NEG_INFINITY;
                    for (j, sj) in scores.iter_mut().enumerate() {
                        let k =
                            &qkv[(base + j) * 3 * h + h + off..(base + j) * 3 * h + h + off + hd];
                        let dot: f32 = q
                            .iter()
                            .zip(k)
                            .fold(0.0, |acc, (a, b)| madd::<FMA>(*a, *b, acc));
                        *sj = dot * scale;
                        mx = mx.max(*sj);
                    }
                    let mut sum = 0.0;
                    for sj in scores.iter_mut() {
                        *sj = (*sj - mx).exp();
                        sum += *sj;
                    }
                    let o = &mut att[(base + i) * h + off..(base + i) * h + off + hd];
                    o.fill(0.0);
                    for (j, &p) in scores.iter().enumerate() {
                        let v = &qkv[(base + j) * 3 * h + 2 * h + off
                            ..(base + j) * 3 * h + 2 * h + off + hd];
                        let w = p / sum;
                        for (ov, vv) in o.iter_mut().zip(v) {
                            *ov = madd::<FMA>(w, *vv, *ov);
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
        });
        for (j, sb) in self.subs.iter().enumerate() {
            sb.n1.apply_to(&sc.e, &mut sc.a, h, m);
            sb.qkv.apply_on::<FMA>(team, &sc.a, h, m, &mut sc.b, 3 * h);
            snap(Snapshot {
                kernel: "trans_ln_linear.wgsl (qkv)",
                sub: Some(j),
                values: &sc.b[..m * 3 * h],
                extra: &[],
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
        ensure(&mut sc.scores, self.half_tokens);
        self.frame.inverse::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc, team, &mut *snap)
        });
        snap(Snapshot {
            kernel: "trans_out.wgsl",
            sub: None,
            values: &x[..rows * fdim],
            extra: &[],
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
        ensure(&mut sc.scores, self.half_tokens);
        self.frame.forward::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc, team, &mut *snap)
        });
        snap(Snapshot {
            kernel: "trans_out.wgsl",
            sub: None,
            values: &x[..rows * fdim],
            extra: &[],
        });
    }
}
