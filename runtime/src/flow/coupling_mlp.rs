//! Affine coupling with the MLP conditioner (`backbone='mlp'`): x1 = x[:, :F/2], x2 = x[:, F/2:];
//! s = tanh(scale_net(concat(x1, c))), t = shift_net(concat(x1, c)); forward y2 = x2 exp(s) + t with
//! log-det sum(s); inverse x2 = (y2 - t) exp(-s).

use super::convert::{gelu, layer_norm, layer_norm_back, linear, linear_back};
use crate::model;
use burn::nn::{LayerNorm, Linear};
use burn::prelude::*;

/// Linear -> LayerNorm -> GELU -> Linear -> LayerNorm -> GELU -> Linear (`MLP` in the reference).
#[derive(Module, Debug)]
pub struct MlpNet<B: Backend> {
    /// `net.0`: `Linear(half + cond_dim -> h)`.
    pub l0: Linear<B>,
    /// `net.1`: LayerNorm(h).
    pub n1: LayerNorm<B>,
    /// `net.3`: `Linear(h -> h)`.
    pub l3: Linear<B>,
    /// `net.4`: LayerNorm(h).
    pub n4: LayerNorm<B>,
    /// `net.6`: `Linear(h -> half)`.
    pub l6: Linear<B>,
}

impl<B: Backend> MlpNet<B> {
    /// Uploads a plain net's weights to `device`.
    pub fn new(m: &model::MlpNet, device: &B::Device) -> Self {
        MlpNet {
            l0: linear(&m.l0, device),
            n1: layer_norm(&m.n1, device),
            l3: linear(&m.l3, device),
            n4: layer_norm(&m.n4, device),
            l6: linear(&m.l6, device),
        }
    }

    /// The weights back as a plain [`model::MlpNet`].
    pub fn to_model(&self) -> model::MlpNet {
        model::MlpNet {
            l0: linear_back(&self.l0),
            n1: layer_norm_back(&self.n1),
            l3: linear_back(&self.l3),
            n4: layer_norm_back(&self.n4),
            l6: linear_back(&self.l6),
        }
    }

    /// The net on u = concat(x1, c) `[B, half + cond_dim]`, giving `[B, half]` (no tanh here).
    pub fn forward(&self, u: Tensor<B, 2>) -> Tensor<B, 2> {
        let a = gelu(self.n1.forward(self.l0.forward(u)));
        let b = gelu(self.n4.forward(self.l3.forward(a)));
        self.l6.forward(b)
    }
}

/// The MLP-conditioned affine coupling ([`model::MlpCoupling`]) as a burn module.
#[derive(Module, Debug)]
pub struct MlpCoupling<B: Backend> {
    /// Gives the raw log-scale; s = tanh of its output.
    pub scale_net: MlpNet<B>,
    /// Gives the shift t.
    pub shift_net: MlpNet<B>,
    /// F/2: x1 is the first `half` scalars of the flat chunk, x2 the rest.
    pub half: usize,
}

impl<B: Backend> MlpCoupling<B> {
    /// Uploads a plain coupling's nets to `device`; `half` is F/2.
    pub fn new(m: &model::MlpCoupling, half: usize, device: &B::Device) -> Self {
        MlpCoupling {
            scale_net: MlpNet::new(&m.scale_net, device),
            shift_net: MlpNet::new(&m.shift_net, device),
            half,
        }
    }

    /// The weights back as a plain [`model::MlpCoupling`].
    pub fn to_model(&self) -> model::MlpCoupling {
        model::MlpCoupling {
            scale_net: self.scale_net.to_model(),
            shift_net: self.shift_net.to_model(),
        }
    }

    fn st(&self, x1: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let u = Tensor::cat(vec![x1, c], 1);
        (
            self.scale_net.forward(u.clone()).tanh(),
            self.shift_net.forward(u),
        )
    }

    fn split(&self, x: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let f = x.dims()[1];
        (
            x.clone().narrow(1, 0, self.half),
            x.narrow(1, self.half, f - self.half),
        )
    }

    /// (y, log-det `[B]`); x: `[B, F]`, c: `[B, cond_dim]`.
    pub fn forward(&self, x: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let (x1, x2) = self.split(x);
        let (s, t) = self.st(x1.clone(), c);
        let y2 = x2 * s.clone().exp() + t;
        (Tensor::cat(vec![x1, y2], 1), s.sum_dim(1).squeeze_dim(1))
    }

    /// (x, log-det of the forward map at x `[B]`).
    pub fn inverse(&self, y: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let (y1, y2) = self.split(y);
        let (s, t) = self.st(y1.clone(), c);
        let x2 = (y2 - t) * s.clone().neg().exp();
        (Tensor::cat(vec![y1, x2], 1), s.sum_dim(1).squeeze_dim(1))
    }
}
