//! The observation encoder as burn modules (see [`crate::model::encoder`]): normalised state and task
//! embedding -> Linear, GELU, ..., Linear -> h.

use super::convert::{gelu, linear, linear_back, tensor1, tensor2, to_vec};
use crate::model::encoder::{EncoderConfig, ObsEncoder};
use burn::module::Param;
use burn::nn::Linear;
use burn::prelude::*;

/// The observation encoder ([`ObsEncoder`]) as a burn module.
#[derive(Module, Debug)]
pub struct Encoder<B: Backend> {
    /// `[num_tasks, task_dim]` trainable embedding table; `None` for single-task encoders.
    pub task_embedding: Option<Param<Tensor<B, 2>>>,
    /// The Linear layers, exact GELU between them.
    pub layers: Vec<Linear<B>>,
    /// `[state_dim]` state mean subtracted before the network (constant).
    pub mean: Tensor<B, 1>,
    /// `[state_dim]` state std divided by before the network (constant).
    pub std: Tensor<B, 1>,
    /// The shape and normalisation it was built from (not a module parameter).
    #[module(skip)]
    pub config: EncoderConfig,
}

impl<B: Backend> Encoder<B> {
    /// Uploads a plain encoder's weights and normalisation to `device`.
    pub fn new(e: &ObsEncoder, device: &B::Device) -> Self {
        let c = &e.config;
        Encoder {
            task_embedding: e
                .task_embedding
                .as_ref()
                .map(|t| Param::from_tensor(tensor2(t, c.num_tasks, c.task_dim, device))),
            layers: e.layers.iter().map(|l| linear(l, device)).collect(),
            mean: tensor1(&c.state_mean, device),
            std: tensor1(&c.state_std, device),
            config: c.clone(),
        }
    }

    /// The weights back as a plain [`ObsEncoder`].
    pub fn to_model(&self) -> ObsEncoder {
        ObsEncoder {
            config: self.config.clone(),
            task_embedding: self.task_embedding.as_ref().map(|t| to_vec(t.val())),
            layers: self.layers.iter().map(linear_back).collect(),
        }
    }

    /// states `[B, state_dim]`, tasks `[B]` -> h `[B, vlm_dim]`.
    pub fn forward(&self, states: Tensor<B, 2>, tasks: Tensor<B, 1, Int>) -> Tensor<B, 2> {
        let x = (states - self.mean.clone().unsqueeze_dim(0)) / self.std.clone().unsqueeze_dim(0);
        let mut x = match &self.task_embedding {
            Some(t) => Tensor::cat(vec![x, t.val().select(0, tasks)], 1),
            None => x,
        };
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i + 1 < n {
                x = gelu(x);
            }
        }
        x
    }
}
