//! `NinaHead`: cond_proj (Linear vlm_dim -> cond_dim) followed by the RealNVP, with the standard normal
//! base; plus, for our own trained models, the observation encoder in front.

use super::convert::{linear, linear_back};
use super::coupling_trans::TransDropout;
use super::encoder::Encoder;
use super::realnvp::{log_normal, InverseCache, RealNvp};
use crate::config::FlowConfig;
use crate::model::{self, NinaModel};
use burn::nn::Linear;
use burn::prelude::*;

/// A complete NinA head as burn modules (the counterpart of [`NinaModel`]).
#[derive(Module, Debug)]
pub struct NinaHead<B: Backend> {
    /// `Linear(vlm_dim -> cond_dim)`: h to the conditioning c.
    pub cond_proj: Linear<B>,
    /// The RealNVP flow conditioned on c.
    pub nf: RealNvp<B>,
    /// The observation encoder in front of `cond_proj`, for our own trained models.
    pub encoder: Option<Encoder<B>>,
    /// The hyperparameters the head was built with (not a module parameter).
    #[module(skip)]
    pub config: FlowConfig,
}

impl<B: Backend> NinaHead<B> {
    /// Builds the burn modules from loaded weights (no dropout: inference).
    pub fn new(m: &NinaModel, device: &B::Device) -> Self {
        Self::with_dropout(m, TransDropout::NONE, device)
    }

    /// With the Transformer conditioner's dropouts (active only under autodiff, i.e. training).
    pub fn with_dropout(m: &NinaModel, dropout: TransDropout, device: &B::Device) -> Self {
        NinaHead {
            cond_proj: linear(&m.cond_proj, device),
            nf: RealNvp::new(m, dropout, device),
            encoder: m.encoder.as_ref().map(|e| Encoder::new(e, device)),
            config: m.config.clone(),
        }
    }

    /// The weights back as a plain model (for export and for the fast paths).
    pub fn to_model(&self) -> NinaModel {
        NinaModel {
            config: self.config.clone(),
            cond_proj: linear_back(&self.cond_proj),
            steps: self.nf.to_steps(),
            encoder: self.encoder.as_ref().map(Encoder::to_model),
            meta: model::ModelMeta::default(),
        }
    }

    /// c = cond_proj(h): `[B, vlm_dim]` to `[B, cond_dim]`.
    pub fn condition(&self, h: Tensor<B, 2>) -> Tensor<B, 2> {
        self.cond_proj.forward(h)
    }

    /// (latent `[B, F]`, log p(x | h) `[B]`) for flat chunks x `[B, F]` and embeddings h `[B, vlm_dim]`.
    pub fn forward(&self, x: Tensor<B, 2>, h: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let c = self.condition(h);
        let (z, ld) = self.nf.forward(x, c);
        let lp = log_normal(z.clone()) + ld;
        (z, lp)
    }

    /// log p(x | h) `[B]` in nats for flat chunks x `[B, F]` (the forward pass without the latent).
    pub fn log_prob(&self, x: Tensor<B, 2>, h: Tensor<B, 2>) -> Tensor<B, 1> {
        self.forward(x, h).1
    }

    /// (x `[B, F]` unclamped, log p(x | h) `[B]`) for base noise z `[B, F]`.
    pub fn inverse(
        &self,
        z: Tensor<B, 2>,
        h: Tensor<B, 2>,
        cache: Option<&InverseCache<B>>,
    ) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let c = self.condition(h);
        let (x, ld) = self.nf.inverse(z.clone(), c, cache);
        (x, log_normal(z) + ld)
    }
}
