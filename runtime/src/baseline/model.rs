//! FLOWER's action expert as burn Modules (spec section 8.2), with the cheap fast paths that keep
//! the comparison fair to diffusion: the context (cond_norm + cond_linear) and every block's
//! cross-attention keys and values are computed once per call and reused by all Euler steps, as is the
//! constant frequency-embedder term.

use super::config::FlowerConfig;
use super::weights::{FlowerWeights, FREQ_DIM};
use crate::error::{NinaError, Result};
use crate::flow::convert::{gelu, linear, tensor1, tensor2, to_vec};
use crate::model;
use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation::{sigmoid, softmax};

const EPS: f64 = 1e-6;

fn silu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    x.clone() * sigmoid(x)
}

/// timm RmsNorm: x / sqrt(mean(x^2) + eps) * w over the last dimension.
fn rms_norm<B: Backend, const D: usize>(x: Tensor<B, D>, w: &Param<Tensor<B, 1>>) -> Tensor<B, D> {
    let ms = x.clone().powi_scalar(2).mean_dim(D - 1);
    let n = x.dims()[D - 1];
    let w = w.val().reshape({
        let mut s = [1usize; D];
        s[D - 1] = n;
        s
    });
    x / (ms + EPS).sqrt() * w
}

/// Stateless normalisation over the features: (v - mean) / sqrt(var + eps), biased variance.
fn stateless_norm<B: Backend>(v: Tensor<B, 2>) -> Tensor<B, 2> {
    let mean = v.clone().mean_dim(1);
    let c = v - mean;
    let var = c.clone().powi_scalar(2).mean_dim(1);
    c / (var + EPS).sqrt()
}

/// [cos(t f), sin(t f)] for the frequencies f (host-computed in f32, as the reference does).
fn sinusoid<B: Backend>(t: Tensor<B, 1>, freqs: &[f32], device: &B::Device) -> Tensor<B, 2> {
    let f = tensor1::<B>(freqs, device).unsqueeze_dim::<2>(0);
    let args = t.unsqueeze_dim::<2>(1) * f;
    Tensor::cat(vec![args.clone().cos(), args.sin()], 1)
}

fn time_freqs(scale: f32, base: f32) -> Vec<f32> {
    let half = FREQ_DIM / 2;
    (0..half)
        .map(|k| scale * (-(base.ln()) * k as f32 / half as f32).exp())
        .collect()
}

/// Linear -> SiLU -> Linear (timm-style `mlp.0` / `mlp.2`).
#[derive(Module, Debug)]
pub struct Embedder<B: Backend> {
    /// `mlp.0`: `Linear(256 -> d)` on the sinusoidal embedding.
    pub l0: Linear<B>,
    /// `mlp.2`: `Linear(d -> d)`.
    pub l2: Linear<B>,
}

impl<B: Backend> Embedder<B> {
    fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        self.l2.forward(silu(self.l0.forward(x)))
    }
}

/// A block's causal self-attention with RoPE and per-head RMSNorm on q and k.
#[derive(Module, Debug)]
pub struct SelfAttention<B: Backend> {
    /// `Linear(d -> 3d)`, no bias: q, k, v in that order.
    pub qkv: Linear<B>,
    /// Output projection `Linear(d -> d)`, no bias.
    pub proj: Linear<B>,
    /// RMSNorm weight on each head's queries, `[hd]`.
    pub q_norm: Param<Tensor<B, 1>>,
    /// RMSNorm weight on each head's keys, `[hd]`.
    pub k_norm: Param<Tensor<B, 1>>,
    /// RoPE tables [rope_max_len, hd/2].
    pub cos: Tensor<B, 2>,
    /// The sine RoPE table, `[rope_max_len, hd/2]`.
    pub sin: Tensor<B, 2>,
}

/// A block's cross-attention onto the context tokens (no RoPE, no mask), per-head RMSNorm on q and k.
#[derive(Module, Debug)]
pub struct CrossAttention<B: Backend> {
    /// Query projection `Linear(d -> d)` of the block's state, no bias.
    pub q_proj: Linear<B>,
    /// Key projection `Linear(d -> d)` of the context, no bias.
    pub k_proj: Linear<B>,
    /// Value projection `Linear(d -> d)` of the context, no bias.
    pub v_proj: Linear<B>,
    /// Output projection `Linear(d -> d)`, no bias.
    pub proj: Linear<B>,
    /// RMSNorm weight on each head's queries, `[hd]`.
    pub q_norm: Param<Tensor<B, 1>>,
    /// RMSNorm weight on each head's keys, `[hd]`.
    pub k_norm: Param<Tensor<B, 1>>,
}

/// SwiGLU feed-forward, `proj(SiLU(fc1 a) * fc2 a)`, all without bias.
#[derive(Module, Debug)]
pub struct SwiGlu<B: Backend> {
    /// Gate branch `Linear(d -> mlp_hidden)`.
    pub fc1: Linear<B>,
    /// Value branch `Linear(d -> mlp_hidden)`.
    pub fc2: Linear<B>,
    /// `Linear(mlp_hidden -> d)` back to the block width.
    pub proj: Linear<B>,
}

/// One DiT `FlowBlock`: adaLN-modulated self-attention, plain cross-attention, modulated SwiGLU.
#[derive(Module, Debug)]
pub struct FlowBlock<B: Backend> {
    /// RMSNorm weight before the self-attention, `[d]`.
    pub norm1: Param<Tensor<B, 1>>,
    /// RMSNorm weight before the cross-attention, `[d]`.
    pub norm2: Param<Tensor<B, 1>>,
    /// RMSNorm weight before the SwiGLU, `[d]`.
    pub norm3: Param<Tensor<B, 1>>,
    /// Causal RoPE self-attention over the T action tokens.
    pub self_attn: SelfAttention<B>,
    /// Cross-attention onto the VLM context tokens.
    pub cross_attn: CrossAttention<B>,
    /// The block's SwiGLU.
    pub mlp: SwiGlu<B>,
    /// `adaLN_modulation.1`: `Linear(d -> 256)` on SiLU(g).
    pub mod1: Linear<B>,
    /// `adaLN_modulation.2`: `Linear(256 -> 6d)`, the six shift/scale/gate chunks.
    pub mod2: Linear<B>,
}

/// FLOWER's action expert (the eef-delta path only) as burn modules.
#[derive(Module, Debug)]
pub struct Flower<B: Backend> {
    /// RMSNorm weight on the VLM features, `[vlm_dim]`.
    pub cond_norm: Param<Tensor<B, 1>>,
    /// `Linear(vlm_dim -> d)`, no bias: the context tokens.
    pub cond_linear: Linear<B>,
    /// The time embedder on the sinusoid of t.
    pub t_embedder: Embedder<B>,
    /// The frequency embedder, fed the constant 3 (its output is computed once per call, in the context).
    pub fe: Embedder<B>,
    /// Action encoder `action_encoders.eef_delta.fc1`: `Linear(D -> d)`.
    pub enc_fc1: Linear<B>,
    /// Action encoder `action_encoders.eef_delta.fc2`: `Linear(d -> d)`.
    pub enc_fc2: Linear<B>,
    /// Action decoder `action_decoders.eef_delta`: `Linear(d -> D)`, the velocity (no final norm).
    pub decoder: Linear<B>,
    /// The global AdaLN controller, Linear(d, 9d) without bias (chunks 0..6 used).
    pub adaln: Linear<B>,
    /// The `n_layers` DiT blocks, in order.
    pub blocks: Vec<FlowBlock<B>>,
    /// The hyperparameters the model was built with (not a module parameter).
    #[module(skip)]
    pub config: FlowerConfig,
}

/// Everything computed once per call from the VLM features: each block's cross-attention keys and
/// values, [rows, heads, S, hd] (already repeated for the samples of each observation).
pub struct FlowerContext<B: Backend> {
    /// Per block, the RMS-normalised keys and the values of its cross-attention.
    pub kv: Vec<(Tensor<B, 4>, Tensor<B, 4>)>,
    /// SN(frequency_embedder(3)), [1, d]: the same for every step and sample.
    pub freq: Tensor<B, 2>,
}

fn lin<B: Backend>(
    w: &FlowerWeights,
    name: &str,
    bias: bool,
    device: &B::Device,
) -> Result<Linear<B>> {
    let (shape, data) =
        w.tensors
            .get(&format!("{name}.weight"))
            .ok_or_else(|| NinaError::MissingTensor {
                file: "<flower weights>".into(),
                name: format!("{name}.weight"),
            })?;
    let b = if bias {
        Some(w.get(&format!("{name}.bias"))?.to_vec())
    } else {
        None
    };
    Ok(linear(
        &model::Linear {
            weight: data.clone(),
            bias: b,
            out_dim: shape[0],
            in_dim: shape[1],
        },
        device,
    ))
}

impl<B: Backend> Flower<B> {
    /// Uploads the weights to `device`; a missing tensor is an error naming it.
    pub fn new(w: &FlowerWeights, device: &B::Device) -> Result<Self> {
        let c = &w.config;
        let v1 = |n: &str| -> Result<Tensor<B, 1>> { Ok(tensor1(w.get(n)?, device)) };
        // The RMSNorm weights are parameters (trained, as the reference trains them), not constants.
        let n1 = |n: &str| -> Result<Param<Tensor<B, 1>>> { Ok(Param::from_tensor(v1(n)?)) };
        let (hd, r) = (c.head_dim(), c.rope_max_len);
        let mut blocks = Vec::with_capacity(c.n_layers);
        for i in 0..c.n_layers {
            let p = |n: &str| format!("dit.{i}.{n}");
            blocks.push(FlowBlock {
                norm1: n1(&p("norm1.weight"))?,
                norm2: n1(&p("norm2.weight"))?,
                norm3: n1(&p("norm3.weight"))?,
                self_attn: SelfAttention {
                    qkv: lin(w, &p("self_attn.qkv"), false, device)?,
                    proj: lin(w, &p("self_attn.proj"), false, device)?,
                    q_norm: n1(&p("self_attn.q_norm.weight"))?,
                    k_norm: n1(&p("self_attn.k_norm.weight"))?,
                    cos: tensor2(w.get(&p("self_attn.cos"))?, r, hd / 2, device),
                    sin: tensor2(w.get(&p("self_attn.sin"))?, r, hd / 2, device),
                },
                cross_attn: CrossAttention {
                    q_proj: lin(w, &p("cross_attn.q_proj"), false, device)?,
                    k_proj: lin(w, &p("cross_attn.k_proj"), false, device)?,
                    v_proj: lin(w, &p("cross_attn.v_proj"), false, device)?,
                    proj: lin(w, &p("cross_attn.proj"), false, device)?,
                    q_norm: n1(&p("cross_attn.q_norm.weight"))?,
                    k_norm: n1(&p("cross_attn.k_norm.weight"))?,
                },
                mlp: SwiGlu {
                    fc1: lin(w, &p("mlp.fc1"), false, device)?,
                    fc2: lin(w, &p("mlp.fc2"), false, device)?,
                    proj: lin(w, &p("mlp.proj"), false, device)?,
                },
                mod1: lin(w, &p("adaLN_modulation.1"), true, device)?,
                mod2: lin(w, &p("adaLN_modulation.2"), true, device)?,
            });
        }
        let fe = Embedder {
            l0: lin(w, "frequency_embedder.mlp.0", true, device)?,
            l2: lin(w, "frequency_embedder.mlp.2", true, device)?,
        };
        Ok(Flower {
            cond_norm: n1("cond_norm.weight")?,
            cond_linear: lin(w, "cond_linear", false, device)?,
            t_embedder: Embedder {
                l0: lin(w, "t_embedder.mlp.0", true, device)?,
                l2: lin(w, "t_embedder.mlp.2", true, device)?,
            },
            fe,
            enc_fc1: lin(w, "action_encoders.eef_delta.fc1", true, device)?,
            enc_fc2: lin(w, "action_encoders.eef_delta.fc2", true, device)?,
            decoder: lin(w, "action_decoders.eef_delta", true, device)?,
            adaln: lin(w, "adaln.eef_delta.modCX.1", false, device)?,
            blocks,
            config: c.clone(),
        })
    }

    fn heads(&self, x: Tensor<B, 3>) -> Tensor<B, 4> {
        let [b, l, d] = x.dims();
        let h = self.config.n_heads;
        x.reshape([b, l, h, d / h]).swap_dims(1, 2)
    }

    fn merge(&self, x: Tensor<B, 4>) -> Tensor<B, 3> {
        let [b, h, l, hd] = x.dims();
        x.swap_dims(1, 2).reshape([b, l, h * hd])
    }

    /// The per-call context: C = cond_linear(RMSNorm(features)) and each block's normalised keys and
    /// values. `features` [n_obs, S, vlm_dim]; each observation's entries are repeated `n_samples` times.
    pub fn context(&self, features: Tensor<B, 3>, n_samples: usize) -> FlowerContext<B> {
        let [n_obs, s, _] = features.dims();
        let cm = self
            .cond_linear
            .forward(rms_norm(features, &self.cond_norm));
        let kv = self
            .blocks
            .iter()
            .map(|b| {
                let ca = &b.cross_attn;
                let k = rms_norm(self.heads(ca.k_proj.forward(cm.clone())), &ca.k_norm);
                let v = self.heads(ca.v_proj.forward(cm.clone()));
                let rep = |t: Tensor<B, 4>| {
                    let [_, h, l, hd] = t.dims();
                    t.unsqueeze_dim::<5>(1).repeat_dim(1, n_samples).reshape([
                        n_obs * n_samples,
                        h,
                        l,
                        hd,
                    ])
                };
                let _ = s;
                (rep(k), rep(v))
            })
            .collect();
        // FE(3): frequencies exp(-ln(1000) k / 128), no x1000.
        let device = self.cond_norm.device();
        let three = Tensor::<B, 1>::from_data(TensorData::new(vec![3.0f32], [1]), &device);
        let freq = stateless_norm(self.fe.forward(sinusoid(
            three,
            &time_freqs(1.0, 1000.0),
            &device,
        )));
        FlowerContext { kv, freq }
    }

    fn rope(&self, x: Tensor<B, 4>, cos: &Tensor<B, 2>, sin: &Tensor<B, 2>) -> Tensor<B, 4> {
        let [_, _, t, hd] = x.dims();
        let half = hd / 2;
        let c = cos.clone().narrow(0, 0, t).unsqueeze_dims::<4>(&[0, 1]);
        let s = sin.clone().narrow(0, 0, t).unsqueeze_dims::<4>(&[0, 1]);
        let x1 = x.clone().narrow(3, 0, half);
        let x2 = x.narrow(3, half, half);
        Tensor::cat(
            vec![
                x1.clone() * c.clone() - x2.clone() * s.clone(),
                x2 * c + x1 * s,
            ],
            3,
        )
    }

    /// The predicted velocity v(z, t) `[rows, T, A]` for noise z `[rows, T, A]` at times t `[rows]`.
    pub fn velocity(
        &self,
        z: Tensor<B, 3>,
        t: Tensor<B, 1>,
        ctx: &FlowerContext<B>,
    ) -> Tensor<B, 3> {
        let device = z.device();
        let d = self.config.dit_dim;
        let tl = z.dims()[1];
        let mut cx = self.enc_fc2.forward(gelu(self.enc_fc1.forward(z)));
        let te = self
            .t_embedder
            .forward(sinusoid(t, &time_freqs(1000.0, 10000.0), &device));
        let g = stateless_norm(te) + ctx.freq.clone();
        let sg = silu(g);
        let global = self.adaln.forward(sg.clone());
        let scale = 1.0 / (self.config.head_dim() as f64).sqrt();
        // Causal mask: -inf above the diagonal.
        let mask: Vec<f32> = (0..tl * tl)
            .map(|i| {
                if i % tl > i / tl {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask = tensor2::<B>(&mask, tl, tl, &device).unsqueeze_dims::<4>(&[0, 1]);
        for (b, (k_ca, v_ca)) in self.blocks.iter().zip(&ctx.kv) {
            let m = b.mod2.forward(b.mod1.forward(sg.clone())) + global.clone().narrow(1, 0, 6 * d);
            let ch = |i: usize| m.clone().narrow(1, i * d, d).unsqueeze_dim::<3>(1);
            let (shift_msa, scale_msa, gate_msa) = (ch(0), ch(1), ch(2));
            let (shift_mlp, scale_mlp, gate_mlp) = (ch(3), ch(4), ch(5));
            // Self-attention with RoPE, causal.
            let sa = &b.self_attn;
            let a = rms_norm(cx.clone(), &b.norm1) * (scale_msa + 1.0) + shift_msa;
            let qkv = sa.qkv.forward(a);
            let q = self.rope(
                rms_norm(self.heads(qkv.clone().narrow(2, 0, d)), &sa.q_norm),
                &sa.cos,
                &sa.sin,
            );
            let k = self.rope(
                rms_norm(self.heads(qkv.clone().narrow(2, d, d)), &sa.k_norm),
                &sa.cos,
                &sa.sin,
            );
            let v = self.heads(qkv.narrow(2, 2 * d, d));
            let p = softmax(q.matmul(k.swap_dims(2, 3)) * scale + mask.clone(), 3);
            cx = cx + gate_msa * sa.proj.forward(self.merge(p.matmul(v)));
            // Cross-attention onto the cached context keys and values.
            let ca = &b.cross_attn;
            let q = rms_norm(
                self.heads(ca.q_proj.forward(rms_norm(cx.clone(), &b.norm2))),
                &ca.q_norm,
            );
            let p = softmax(q.matmul(k_ca.clone().swap_dims(2, 3)) * scale, 3);
            cx = cx + ca.proj.forward(self.merge(p.matmul(v_ca.clone())));
            // SwiGLU.
            let a = rms_norm(cx.clone(), &b.norm3) * (scale_mlp + 1.0) + shift_mlp;
            let h = silu(b.mlp.fc1.forward(a.clone())) * b.mlp.fc2.forward(a);
            cx = cx + gate_mlp * b.mlp.proj.forward(h);
        }
        self.decoder.forward(cx)
    }

    /// Rectified-flow sampling: z <- z - dt v(z, t) at t = 1, 1 - dt, ..., dt (dt = 1/steps); the
    /// result before the reference's final clamp.
    pub fn sample(&self, z: Tensor<B, 3>, ctx: &FlowerContext<B>) -> Tensor<B, 3> {
        let rows = z.dims()[0];
        let steps = self.config.num_sampling_steps;
        let dt = 1.0 / steps as f64;
        let device = z.device();
        let mut z = z;
        for i in 0..steps {
            let t = Tensor::<B, 1>::full([rows], 1.0 - i as f64 * dt, &device);
            let v = self.velocity(z.clone(), t, ctx);
            z = z - v * dt;
        }
        z
    }
}

/// The baseline as an executable unit for the benchmark and the tests: weights on a device, sampling
/// from host arrays.
pub struct FlowerRunner<B: Backend> {
    /// The model on `device`.
    pub model: Flower<B>,
    /// The device inputs are uploaded to.
    pub device: B::Device,
}

impl<B: Backend> FlowerRunner<B> {
    /// Builds the model from `w` on `device`.
    pub fn new(w: &FlowerWeights, device: B::Device) -> Result<Self> {
        Ok(FlowerRunner {
            model: Flower::new(w, &device)?,
            device,
        })
    }

    /// Samples for `n_obs` observations (features [n_obs, S, vlm_dim]) with `n_samples` noise rows
    /// each (z [n_obs * n_samples, T, A]); returns the unclamped chunks.
    pub fn sample(
        &self,
        features: &[f32],
        n_obs: usize,
        s: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<Vec<f32>> {
        let c = &self.model.config;
        let (v, t, a) = (c.vlm_dim, c.act_window_size, c.action_dim);
        if features.len() != n_obs * s * v {
            return Err(NinaError::input(
                "features",
                format!(
                    "expected {n_obs} x {s} x {v} values, got {}",
                    features.len()
                ),
            ));
        }
        let rows = n_obs * n_samples;
        if z.len() != rows * t * a {
            return Err(NinaError::input(
                "z",
                format!("expected {rows} x {t} x {a} values, got {}", z.len()),
            ));
        }
        crate::error::check_finite("features", features, &[n_obs, s, v])?;
        crate::error::check_finite("z", z, &[rows, t, a])?;
        let f = Tensor::<B, 3>::from_data(
            TensorData::new(features.to_vec(), [n_obs, s, v]),
            &self.device,
        );
        let ctx = self.model.context(f, n_samples);
        let z = Tensor::<B, 3>::from_data(TensorData::new(z.to_vec(), [rows, t, a]), &self.device);
        Ok(to_vec(self.model.sample(z, &ctx)))
    }

    /// One velocity evaluation (for parity tests).
    pub fn velocity(
        &self,
        features: &[f32],
        n_obs: usize,
        s: usize,
        z: &[f32],
        t: &[f32],
    ) -> Result<Vec<f32>> {
        let c = &self.model.config;
        let (v, tl, a) = (c.vlm_dim, c.act_window_size, c.action_dim);
        let f = Tensor::<B, 3>::from_data(
            TensorData::new(features.to_vec(), [n_obs, s, v]),
            &self.device,
        );
        let ctx = self.model.context(f, 1);
        let zt =
            Tensor::<B, 3>::from_data(TensorData::new(z.to_vec(), [n_obs, tl, a]), &self.device);
        let tt = Tensor::<B, 1>::from_data(TensorData::new(t.to_vec(), [n_obs]), &self.device);
        Ok(to_vec(self.model.velocity(zt, tt, &ctx)))
    }
}

impl<B: Backend> Flower<B> {
    /// The weights back under the reference's names (what `FlowerWeights::load` reads).
    pub fn to_weights(&self) -> FlowerWeights {
        use crate::flow::convert::linear_back;
        let mut t = std::collections::BTreeMap::new();
        let mut put_lin = |name: &str, l: &Linear<B>| {
            let m = linear_back(l);
            t.insert(
                format!("{name}.weight"),
                (vec![m.out_dim, m.in_dim], m.weight),
            );
            if let Some(b) = m.bias {
                t.insert(format!("{name}.bias"), (vec![m.out_dim], b));
            }
        };
        put_lin("cond_linear", &self.cond_linear);
        put_lin("t_embedder.mlp.0", &self.t_embedder.l0);
        put_lin("t_embedder.mlp.2", &self.t_embedder.l2);
        put_lin("frequency_embedder.mlp.0", &self.fe.l0);
        put_lin("frequency_embedder.mlp.2", &self.fe.l2);
        put_lin("action_encoders.eef_delta.fc1", &self.enc_fc1);
        put_lin("action_encoders.eef_delta.fc2", &self.enc_fc2);
        put_lin("action_decoders.eef_delta", &self.decoder);
        put_lin("adaln.eef_delta.modCX.1", &self.adaln);
        for (i, b) in self.blocks.iter().enumerate() {
            let p = |n: &str| format!("dit.{i}.{n}");
            put_lin(&p("self_attn.qkv"), &b.self_attn.qkv);
            put_lin(&p("self_attn.proj"), &b.self_attn.proj);
            put_lin(&p("cross_attn.q_proj"), &b.cross_attn.q_proj);
            put_lin(&p("cross_attn.k_proj"), &b.cross_attn.k_proj);
            put_lin(&p("cross_attn.v_proj"), &b.cross_attn.v_proj);
            put_lin(&p("cross_attn.proj"), &b.cross_attn.proj);
            put_lin(&p("mlp.fc1"), &b.mlp.fc1);
            put_lin(&p("mlp.fc2"), &b.mlp.fc2);
            put_lin(&p("mlp.proj"), &b.mlp.proj);
            put_lin(&p("adaLN_modulation.1"), &b.mod1);
            put_lin(&p("adaLN_modulation.2"), &b.mod2);
        }
        let mut put = |name: String, x: &Tensor<B, 1>| {
            let v = to_vec(x.clone());
            t.insert(name, (vec![v.len()], v));
        };
        put("cond_norm.weight".into(), &self.cond_norm);
        for (i, b) in self.blocks.iter().enumerate() {
            put(format!("dit.{i}.norm1.weight"), &b.norm1);
            put(format!("dit.{i}.norm2.weight"), &b.norm2);
            put(format!("dit.{i}.norm3.weight"), &b.norm3);
            put(
                format!("dit.{i}.self_attn.q_norm.weight"),
                &b.self_attn.q_norm,
            );
            put(
                format!("dit.{i}.self_attn.k_norm.weight"),
                &b.self_attn.k_norm,
            );
            put(
                format!("dit.{i}.cross_attn.q_norm.weight"),
                &b.cross_attn.q_norm,
            );
            put(
                format!("dit.{i}.cross_attn.k_norm.weight"),
                &b.cross_attn.k_norm,
            );
        }
        for (i, b) in self.blocks.iter().enumerate() {
            let [r, c] = b.self_attn.cos.dims();
            t.insert(
                format!("dit.{i}.self_attn.cos"),
                (vec![r, c], to_vec(b.self_attn.cos.clone())),
            );
            t.insert(
                format!("dit.{i}.self_attn.sin"),
                (vec![r, c], to_vec(b.self_attn.sin.clone())),
            );
        }
        FlowerWeights {
            config: self.config.clone(),
            tensors: t,
            unused: Vec::new(),
        }
    }
}
