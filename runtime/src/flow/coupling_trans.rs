//! Affine coupling with the Transformer conditioner (`backbone='trans'`): tokens are timesteps
//! (D values each), x1 = tokens [0, T/2), x2 = tokens [T/2, T). `TransformerBlock`: input_proj, N pre-LN
//! sub-blocks (self-attention; cross-attention onto the single projected condition token), norm3,
//! and two heads Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D) giving raw s and t.
//! The cross-attention takes its exact shortcut out_proj(v_proj(k)) here too (as the fast paths do),
//! unless training applies attention dropout to its single weight: then it is computed in full.

use super::convert::{gelu, layer_norm, layer_norm_back, linear, linear_back, tensor2, to_vec};
use crate::model;
use burn::module::Param;
use burn::nn::{Dropout, DropoutConfig, LayerNorm, Linear};
use burn::prelude::*;
use burn::tensor::activation::softmax;

/// `nn.MultiheadAttention(h, heads, batch_first=True)` with q, k, v split out of `in_proj_weight`.
#[derive(Module, Debug)]
pub struct Attention<B: Backend> {
    /// Query projection `Linear(h -> h)` (rows `0..h` of `in_proj_weight`).
    pub q: Linear<B>,
    /// Key projection `Linear(h -> h)` (rows `h..2h`).
    pub k: Linear<B>,
    /// Value projection `Linear(h -> h)` (rows `2h..3h`).
    pub v: Linear<B>,
    /// Output projection `Linear(h -> h)` over the concatenated heads.
    pub out_proj: Linear<B>,
    /// Number of heads; each takes `h / heads` contiguous features.
    pub heads: usize,
    /// Dropout on the attention weights (the reference's `attn_pdrop`; active only in training).
    pub dropout: Dropout,
}

impl<B: Backend> Attention<B> {
    /// Uploads a plain attention layer with `heads` heads and attention dropout probability `dropout`.
    pub fn new(m: &model::Mha, heads: usize, dropout: f64, device: &B::Device) -> Self {
        Attention {
            q: linear(&m.projection(0), device),
            k: linear(&m.projection(1), device),
            v: linear(&m.projection(2), device),
            out_proj: linear(&m.out_proj, device),
            heads,
            dropout: DropoutConfig::new(dropout).init(),
        }
    }

    /// The weights back as a plain [`model::Mha`] (q, k, v joined into `in_proj_weight`).
    pub fn to_model(&self) -> model::Mha {
        let (q, k, v) = (
            linear_back(&self.q),
            linear_back(&self.k),
            linear_back(&self.v),
        );
        let dim = q.out_dim;
        let mut w = q.weight;
        w.extend(k.weight);
        w.extend(v.weight);
        let mut b = q.bias.unwrap_or_else(|| vec![0.0; dim]);
        b.extend(k.bias.unwrap_or_else(|| vec![0.0; dim]));
        b.extend(v.bias.unwrap_or_else(|| vec![0.0; dim]));
        model::Mha {
            in_proj_weight: w,
            in_proj_bias: b,
            out_proj: linear_back(&self.out_proj),
            dim,
        }
    }

    fn split_heads(&self, x: Tensor<B, 3>) -> Tensor<B, 4> {
        let [b, l, h] = x.dims();
        x.reshape([b, l, self.heads, h / self.heads])
            .swap_dims(1, 2)
    }

    /// q_in [B, Lq, h], kv_in [B, Lk, h] -> [B, Lq, h].
    ///
    /// With one key (the cross-attention onto the condition token) and no attention dropout this
    /// is `out_proj(v(kv_in))` for every query, computed once per sample and broadcast: the softmax
    /// of one score is exactly 1, so the full path gives the same values, and it gives the q and k
    /// projections exactly zero gradient. (With attention dropout the one weight is dropped or
    /// scaled, and the full path runs.)
    pub fn forward(&self, q_in: Tensor<B, 3>, kv_in: Tensor<B, 3>) -> Tensor<B, 3> {
        let [b, lq, h] = q_in.dims();
        if kv_in.dims()[1] == 1 && self.dropout.prob == 0.0 {
            return self
                .out_proj
                .forward(self.v.forward(kv_in))
                .expand([b, lq, h]);
        }
        let hd = h / self.heads;
        let q = self.split_heads(self.q.forward(q_in));
        let k = self.split_heads(self.k.forward(kv_in.clone()));
        let v = self.split_heads(self.v.forward(kv_in));
        let scores = q.matmul(k.swap_dims(2, 3)) / (hd as f64).sqrt();
        let p = self.dropout.forward(softmax(scores, 3));
        let o = p.matmul(v).swap_dims(1, 2).reshape([b, lq, h]);
        self.out_proj.forward(o)
    }
}

/// One pre-LN sub-block ([`model::SubBlock`]) as burn modules.
#[derive(Module, Debug)]
pub struct SubBlock<B: Backend> {
    /// Self-attention over the x1 tokens.
    pub self_attn: Attention<B>,
    /// Cross-attention onto the single projected condition token.
    pub cross_attn: Attention<B>,
    /// Pre-LN before the self-attention.
    pub norm1: LayerNorm<B>,
    /// Pre-LN before the cross-attention.
    pub norm2: LayerNorm<B>,
    /// `Linear(cond_dim -> h)`: c to the key/value token.
    pub cond_proj: Linear<B>,
    /// Dropout on both attention outputs before the residual add (`resid_pdrop`).
    pub resid_dropout: Dropout,
}

/// `Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D)`.
#[derive(Module, Debug)]
pub struct Head<B: Backend> {
    /// Index 0: `Linear(h -> 2h)`.
    pub l0: Linear<B>,
    /// Index 3: `Linear(2h -> D)`.
    pub l3: Linear<B>,
}

impl<B: Backend> Head<B> {
    fn forward(&self, x: Tensor<B, 3>, dropout: &Dropout) -> Tensor<B, 3> {
        self.l3.forward(dropout.forward(gelu(self.l0.forward(x))))
    }
}

/// The reference's `TransformerBlock`: the conditioner network of one Transformer coupling.
#[derive(Module, Debug)]
pub struct TransformerNet<B: Backend> {
    /// Per-token `Linear(D -> h)`.
    pub input_proj: Linear<B>,
    /// The N sub-blocks, in order.
    pub subblocks: Vec<SubBlock<B>>,
    /// LayerNorm(h) before the two heads.
    pub norm3: LayerNorm<B>,
    /// Head giving raw s (tanh applied after).
    pub ff_mult: Head<B>,
    /// Head giving t.
    pub ff_shift: Head<B>,
    /// `TransformerBlock.cond_proj`: unused by the reference's forward, kept for round trips.
    /// Its weight is `[h, cond_dim]` (the reference's `[out, in]` layout, not burn's).
    pub unused_cond_proj: Param<Tensor<B, 2>>,
    /// The unused `cond_proj`'s bias, `[h]`.
    pub unused_cond_proj_bias: Param<Tensor<B, 1>>,
    /// The heads' dropout between GELU and the second Linear, shared by both (`mlp_pdrop`).
    pub mlp_dropout: Dropout,
}

/// The Transformer-conditioned affine coupling ([`model::TransCoupling`]) as a burn module.
#[derive(Module, Debug)]
pub struct TransCoupling<B: Backend> {
    /// The conditioner network.
    pub net: TransformerNet<B>,
    /// T/2: x1 is the first `half_tokens` tokens, x2 the rest.
    pub half_tokens: usize,
    /// D, the values per token.
    pub action_dim: usize,
}

/// Dropout probabilities of the Transformer conditioner (reference: 0.1 each while training).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransDropout {
    /// Probability on the attention weights (`attn_pdrop`).
    pub attn: f64,
    /// Probability on the attention outputs before each residual add (`resid_pdrop`).
    pub resid: f64,
    /// Probability inside the two output heads (`mlp_pdrop`).
    pub mlp: f64,
}

impl TransDropout {
    /// No dropout (inference).
    pub const NONE: Self = TransDropout {
        attn: 0.0,
        resid: 0.0,
        mlp: 0.0,
    };
    /// The reference's training dropouts: 0.1 each.
    pub const REFERENCE: Self = TransDropout {
        attn: 0.1,
        resid: 0.1,
        mlp: 0.1,
    };
}

impl<B: Backend> TransCoupling<B> {
    /// Uploads a plain Transformer coupling for `cfg`'s heads and halves, with dropouts `dropout`.
    pub fn new(
        m: &model::TransCoupling,
        cfg: &crate::FlowConfig,
        dropout: TransDropout,
        device: &B::Device,
    ) -> Self {
        let heads = cfg.n_heads;
        let subblocks = m
            .subblocks
            .iter()
            .map(|sb| SubBlock {
                self_attn: Attention::new(&sb.self_attn, heads, dropout.attn, device),
                cross_attn: Attention::new(&sb.cross_attn, heads, dropout.attn, device),
                norm1: layer_norm(&sb.norm1, device),
                norm2: layer_norm(&sb.norm2, device),
                cond_proj: linear(&sb.cond_proj, device),
                resid_dropout: DropoutConfig::new(dropout.resid).init(),
            })
            .collect();
        let head = |h: &model::TransHead| Head {
            l0: linear(&h.l0, device),
            l3: linear(&h.l3, device),
        };
        let u = &m.unused_cond_proj;
        TransCoupling {
            net: TransformerNet {
                input_proj: linear(&m.input_proj, device),
                subblocks,
                norm3: layer_norm(&m.norm3, device),
                ff_mult: head(&m.ff_mult),
                ff_shift: head(&m.ff_shift),
                unused_cond_proj: Param::from_tensor(tensor2(
                    &u.weight, u.out_dim, u.in_dim, device,
                )),
                unused_cond_proj_bias: Param::from_tensor(super::convert::tensor1(
                    u.bias.as_deref().unwrap_or(&vec![0.0; u.out_dim]),
                    device,
                )),
                mlp_dropout: DropoutConfig::new(dropout.mlp).init(),
            },
            half_tokens: cfg.half_tokens(),
            action_dim: cfg.action_dim,
        }
    }

    /// The weights back as a plain [`model::TransCoupling`].
    pub fn to_model(&self) -> model::TransCoupling {
        let n = &self.net;
        let w = n.unused_cond_proj.val();
        let [out_dim, in_dim] = w.dims();
        model::TransCoupling {
            input_proj: linear_back(&n.input_proj),
            subblocks: n
                .subblocks
                .iter()
                .map(|sb| model::SubBlock {
                    self_attn: sb.self_attn.to_model(),
                    cross_attn: sb.cross_attn.to_model(),
                    norm1: layer_norm_back(&sb.norm1),
                    norm2: layer_norm_back(&sb.norm2),
                    cond_proj: linear_back(&sb.cond_proj),
                })
                .collect(),
            norm3: layer_norm_back(&n.norm3),
            ff_mult: model::TransHead {
                l0: linear_back(&n.ff_mult.l0),
                l3: linear_back(&n.ff_mult.l3),
            },
            ff_shift: model::TransHead {
                l0: linear_back(&n.ff_shift.l0),
                l3: linear_back(&n.ff_shift.l3),
            },
            unused_cond_proj: model::Linear {
                weight: to_vec(w),
                bias: Some(to_vec(n.unused_cond_proj_bias.val())),
                out_dim,
                in_dim,
            },
        }
    }

    /// Raw (s, t) for the x1 tokens [B, T/2, D] under condition c [B, cond_dim]: each [B, T/2, D].
    fn st(&self, x1: Tensor<B, 3>, c: Tensor<B, 2>) -> (Tensor<B, 3>, Tensor<B, 3>) {
        let n = &self.net;
        let mut x = n.input_proj.forward(x1);
        for sb in &n.subblocks {
            let a = sb.norm1.forward(x.clone());
            x = x + sb.resid_dropout.forward(sb.self_attn.forward(a.clone(), a));
            let kv = sb.cond_proj.forward(c.clone()).unsqueeze_dim::<3>(1);
            let a = sb.norm2.forward(x.clone());
            x = x + sb.resid_dropout.forward(sb.cross_attn.forward(a, kv));
        }
        let f = n.norm3.forward(x);
        let s = n.ff_mult.forward(f.clone(), &n.mlp_dropout).tanh();
        let t = n.ff_shift.forward(f, &n.mlp_dropout);
        (s, t)
    }

    fn split(&self, x: Tensor<B, 2>) -> (Tensor<B, 3>, Tensor<B, 3>) {
        let [b, f] = x.dims();
        let d = self.action_dim;
        let tokens = x.reshape([b, f / d, d]);
        let t = f / d;
        (
            tokens.clone().narrow(1, 0, self.half_tokens),
            tokens.narrow(1, self.half_tokens, t - self.half_tokens),
        )
    }

    fn join(a: Tensor<B, 3>, b: Tensor<B, 3>) -> Tensor<B, 2> {
        let [n, _, _] = a.dims();
        Tensor::cat(vec![a, b], 1).reshape([n as i64, -1])
    }

    /// (y, log-det `[B]`) on flat chunks x `[B, F]`.
    pub fn forward(&self, x: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let (x1, x2) = self.split(x);
        let (s, t) = self.st(x1.clone(), c);
        let y2 = x2 * s.clone().exp() + t;
        let ld = s.sum_dims_squeeze::<1, usize>(&[1, 2]);
        (Self::join(x1, y2), ld)
    }

    /// (x, log-det of the forward map at x `[B]`) for flat chunks y `[B, F]`.
    pub fn inverse(&self, y: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let (y1, y2) = self.split(y);
        let (s, t) = self.st(y1.clone(), c);
        let x2 = (y2 - t) * s.clone().neg().exp();
        let ld = s.sum_dims_squeeze::<1, usize>(&[1, 2]);
        (Self::join(y1, x2), ld)
    }
}
