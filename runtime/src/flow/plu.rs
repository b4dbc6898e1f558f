//! `InvertiblePLU(F)`: W = P (strict_lower(L) + I) (strict_upper(U) + diag(s)); forward z = x W with
//! log-det sum log|s|; inverse x = z W^-1. P and P_inv are frozen (constants here, Parameters in the
//! reference). W^-1 is computed on the host in f64 by the reference's formula U~^-1 L~^-1 P_inv.

use super::convert::{tensor1, tensor2, to_vec};
use crate::model;
use burn::module::Param;
use burn::prelude::*;

/// The PLU layer ([`model::Plu`]) as a burn module: s, L, U trainable, P and P_inv constant.
#[derive(Module, Debug)]
pub struct Plu<B: Backend> {
    /// `[F]` diagonal of the upper factor (trainable).
    pub s: Param<Tensor<B, 1>>,
    /// `[F, F]` lower factor; only the strict lower triangle is used (trainable).
    pub l: Param<Tensor<B, 2>>,
    /// `[F, F]` upper factor; only the strict upper triangle is used (trainable).
    pub u: Param<Tensor<B, 2>>,
    /// `[F, F]` permutation matrix (constant).
    pub p: Tensor<B, 2>,
    /// `[F, F]` inverse permutation matrix (constant).
    pub p_inv: Tensor<B, 2>,
}

impl<B: Backend> Plu<B> {
    /// Uploads a plain PLU layer's tensors to `device`.
    pub fn new(m: &model::Plu, device: &B::Device) -> Self {
        let n = m.dim;
        Plu {
            s: Param::from_tensor(tensor1(&m.s, device)),
            l: Param::from_tensor(tensor2(&m.l, n, n, device)),
            u: Param::from_tensor(tensor2(&m.u, n, n, device)),
            p: tensor2(&m.p, n, n, device),
            p_inv: tensor2(&m.p_inv, n, n, device),
        }
    }

    /// The tensors back as a plain [`model::Plu`].
    pub fn to_model(&self) -> model::Plu {
        let n = self.s.val().dims()[0];
        model::Plu {
            s: to_vec(self.s.val()),
            l: to_vec(self.l.val()),
            u: to_vec(self.u.val()),
            p: to_vec(self.p.clone()),
            p_inv: to_vec(self.p_inv.clone()),
            dim: n,
        }
    }

    /// W, differentiable in s, L and U.
    pub fn weight(&self) -> Tensor<B, 2> {
        let s = self.s.val();
        let n = s.dims()[0];
        let device = s.device();
        let eye = Tensor::<B, 2>::eye(n, &device);
        let lower = self.l.val().tril(-1) + eye.clone();
        let upper = self.u.val().triu(1) + eye * s.unsqueeze_dim::<2>(0);
        self.p.clone().matmul(lower.matmul(upper))
    }

    /// sum log|s| (a scalar tensor, `[1]`).
    pub fn log_det(&self) -> Tensor<B, 1> {
        self.s.val().abs().log().sum()
    }

    /// (x W, log-det `[1]`); x: `[B, F]`.
    pub fn forward(&self, x: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        (x.matmul(self.weight()), self.log_det())
    }

    /// W^-1 on the host (f64), uploaded: the same math as the reference's two triangular solves.
    pub fn inverse_matrix(&self) -> Tensor<B, 2> {
        let m = self.to_model();
        let inv: Vec<f32> = m.inverse_f64().iter().map(|&v| v as f32).collect();
        tensor2(&inv, m.dim, m.dim, &self.s.device())
    }
}
