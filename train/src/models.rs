//! The four policies trained on the same data: NinA-MLP and NinA-Transformer (the runtime's burn
//! definitions, loss = -log p of the noised chunk), the FLOWER diffusion baseline (rectified-flow loss)
//! and a plain regression head (MSE on the chunk). Each has the runtime's observation encoder in front.

use burn::nn::Linear;
use burn::prelude::*;
use nina_runtime::baseline::{Flower, FlowerConfig, FlowerWeights};
use nina_runtime::flow::convert::{gelu, linear};
use nina_runtime::flow::encoder::Encoder;
use nina_runtime::flow::{NinaHead, TransDropout};
use nina_runtime::model::encoder::{EncoderConfig, ObsEncoder};
use nina_runtime::{Backbone, FlowConfig, NinaModel};
use serde::{Deserialize, Serialize};

/// Which policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    NinaMlp,
    NinaTransformer,
    Flower,
    Mse,
}

impl Kind {
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::NinaMlp => "nina-mlp",
            Kind::NinaTransformer => "nina-transformer",
            Kind::Flower => "flower",
            Kind::Mse => "mse",
        }
    }
    pub fn is_nina(self) -> bool {
        matches!(self, Kind::NinaMlp | Kind::NinaTransformer)
    }
}

/// Model sizes: `small` for the 2-D and MetaWorld tasks (committable files), `paper` for the paper's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Size {
    Small,
    Paper,
}

/// Everything that fixes a policy's architecture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Arch {
    pub kind: Kind,
    pub size: Size,
    pub horizon: usize,
    pub action_dim: usize,
    pub encoder: EncoderConfig,
    /// Width of the encoder output (the head's `vlm_dim`).
    pub vlm_dim: usize,
    /// NinA kinds: coupling steps (`n_layers`) instead of the size preset's. Runs saved before this
    /// field existed have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_steps: Option<usize>,
}

impl Arch {
    pub fn flow_config(&self) -> FlowConfig {
        let base = FlowConfig {
            act_window_size: self.horizon,
            action_dim: self.action_dim,
            vlm_dim: self.vlm_dim,
            ..FlowConfig::nina_mlp()
        };
        let cfg = match (self.kind, self.size) {
            (Kind::NinaMlp, Size::Paper) => base,
            (Kind::NinaMlp, Size::Small) => FlowConfig {
                n_layers: 12,
                affine_dim: 64,
                cond_dim: 64,
                ..base
            },
            (Kind::NinaTransformer, Size::Paper) => FlowConfig {
                backbone: Backbone::Trans,
                n_layers: 18,
                affine_dim: 256,
                block_depth: 3,
                n_heads: 16,
                ..base
            },
            (Kind::NinaTransformer, Size::Small) => FlowConfig {
                backbone: Backbone::Trans,
                n_layers: 6,
                affine_dim: 64,
                block_depth: 2,
                n_heads: 4,
                cond_dim: 64,
                ..base
            },
            _ => base,
        };
        FlowConfig {
            n_layers: self.flow_steps.unwrap_or(cfg.n_layers),
            ..cfg
        }
    }

    pub fn flower_config(&self) -> FlowerConfig {
        let base = match self.size {
            Size::Paper => FlowerConfig::flower_31m(),
            Size::Small => FlowerConfig::new(64, 2, 4),
        };
        FlowerConfig {
            act_window_size: self.horizon,
            action_dim: self.action_dim,
            vlm_dim: self.vlm_dim,
            context_len: 1,
            ..base
        }
    }

    pub fn mse_hidden(&self) -> usize {
        match self.size {
            Size::Small => 256,
            Size::Paper => 1024,
        }
    }
}

/// One training batch on the device: observations, target chunks and the noise the losses need
/// (drawn on the host from the step's seeded stream, so training is reproducible).
pub struct Batch<B: Backend> {
    pub states: Tensor<B, 2>,
    pub tasks: Tensor<B, 1, Int>,
    /// [N, T * D] clean chunks.
    pub chunks: Tensor<B, 2>,
    /// [N, T * D] standard normal noise.
    pub noise: Tensor<B, 2>,
    /// [N] flow-matching times (stratified; FLOWER only).
    pub t: Tensor<B, 1>,
}

#[derive(Module, Debug)]
pub struct NinaPolicy<B: Backend> {
    pub head: NinaHead<B>,
}

#[derive(Module, Debug)]
pub struct FlowerPolicy<B: Backend> {
    pub encoder: Encoder<B>,
    pub flower: Flower<B>,
}

#[derive(Module, Debug)]
pub struct MsePolicy<B: Backend> {
    pub encoder: Encoder<B>,
    pub l0: Linear<B>,
    pub l1: Linear<B>,
    pub l2: Linear<B>,
}

/// The dropouts of a NinA head: `p` on the Transformer conditioner's attention, residual and head
/// dropouts alike (`Hyper::dropout`); none for the MLP backbone.
pub fn conditioner_dropout(transformer: bool, p: f64) -> TransDropout {
    if transformer {
        TransDropout {
            attn: p,
            resid: p,
            mlp: p,
        }
    } else {
        TransDropout::NONE
    }
}

/// The trained policy, whichever kind.
#[derive(Module, Debug)]
pub enum Policy<B: Backend> {
    Nina(NinaPolicy<B>),
    Flower(FlowerPolicy<B>),
    Mse(MsePolicy<B>),
}

impl<B: Backend> Policy<B> {
    /// Fresh weights with the reference's initialisation, seeded.
    /// `dropout` applies to the NinA-Transformer conditioner only (see `Hyper::dropout`).
    pub fn init(arch: &Arch, seed: u64, dropout: f64, device: &B::Device) -> anyhow::Result<Self> {
        let enc = ObsEncoder::random(arch.encoder.clone(), arch.vlm_dim, seed ^ 0x5eed)?;
        if let (Some(_), Kind::Flower | Kind::Mse) = (arch.flow_steps, arch.kind) {
            anyhow::bail!(
                "flow steps (--flow-steps) apply to nina-mlp and nina-transformer, not {}",
                arch.kind.as_str()
            );
        }
        Ok(match arch.kind {
            Kind::NinaMlp | Kind::NinaTransformer => {
                let mut m = NinaModel::random(arch.flow_config(), seed)?;
                m.encoder = Some(enc);
                let dropout = conditioner_dropout(arch.kind == Kind::NinaTransformer, dropout);
                Policy::Nina(NinaPolicy {
                    head: NinaHead::with_dropout(&m, dropout, device),
                })
            }
            Kind::Flower => {
                let w = FlowerWeights::random(arch.flower_config(), seed)?;
                Policy::Flower(FlowerPolicy {
                    encoder: Encoder::new(&enc, device),
                    flower: Flower::new(&w, device)?,
                })
            }
            Kind::Mse => {
                use rand::SeedableRng;
                let (h, out) = (arch.mse_hidden(), arch.horizon * arch.action_dim);
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                let mut l = |o: usize, i: usize| {
                    linear(
                        &nina_runtime::model::Linear::random(&mut rng, o, i, true),
                        device,
                    )
                };
                Policy::Mse(MsePolicy {
                    encoder: Encoder::new(&enc, device),
                    l0: l(h, arch.vlm_dim),
                    l1: l(h, h),
                    l2: l(out, h),
                })
            }
        })
    }

    /// The training loss (a scalar, [1]); `sigma` and `clamp` are NinA's action noise (`Hyper`).
    pub fn loss(&self, b: &Batch<B>, sigma: f64, clamp: bool) -> Tensor<B, 1> {
        match self {
            Policy::Nina(p) => {
                // Reference: x~ = clamp(x + sigma eps, -1, 1), loss = -mean log p(x~ | c) in nats.
                let noised = b.chunks.clone() + b.noise.clone() * sigma;
                let x = if clamp {
                    noised.clamp(-1.0, 1.0)
                } else {
                    noised
                };
                let h = p
                    .head
                    .encoder
                    .as_ref()
                    .expect("NinA policies carry an encoder")
                    .forward(b.states.clone(), b.tasks.clone());
                p.head.log_prob(x, h).mean().neg()
            }
            Policy::Flower(p) => {
                // Rectified flow: z_t = (1 - t) a + t eps, target eps - a.
                let h = p.encoder.forward(b.states.clone(), b.tasks.clone());
                let [n, f] = b.chunks.dims();
                let c = &p.flower.config;
                let ctx = p.flower.context(h.unsqueeze_dim::<3>(1), 1);
                let t = b.t.clone().unsqueeze_dim::<2>(1);
                let zt = b.chunks.clone() * (t.clone().neg() + 1.0) + b.noise.clone() * t;
                let v = p.flower.velocity(
                    zt.reshape([n, c.act_window_size, c.action_dim]),
                    b.t.clone(),
                    &ctx,
                );
                let target = b.noise.clone() - b.chunks.clone();
                (v.reshape([n, f]) - target)
                    .powi_scalar(2)
                    .mean()
                    .reshape([1])
            }
            Policy::Mse(p) => (p.predict(b.states.clone(), b.tasks.clone()) - b.chunks.clone())
                .powi_scalar(2)
                .mean()
                .reshape([1]),
        }
    }
}

impl<B: Backend> MsePolicy<B> {
    pub fn predict(&self, states: Tensor<B, 2>, tasks: Tensor<B, 1, Int>) -> Tensor<B, 2> {
        let h = self.encoder.forward(states, tasks);
        self.l2
            .forward(gelu(self.l1.forward(gelu(self.l0.forward(h)))))
    }
}
