//! `RealNVP`: K steps of (Permutation, affine coupling, optional PLU) on flat chunks [B, F].
//! Forward = density (actions -> latent, with log-det); inverse = sampling, steps in reverse order.

use super::coupling_mlp::MlpCoupling;
use super::coupling_trans::{TransCoupling, TransDropout};
use super::permutation::Permutation;
use super::plu::Plu;
use crate::config::Backbone;
use crate::model;
use burn::prelude::*;

/// A flow step's affine coupling as a burn module, by backbone.
#[derive(Module, Debug)]
pub enum Coupling<B: Backend> {
    /// MLP conditioner on the flat chunk.
    Mlp(MlpCoupling<B>),
    /// Transformer conditioner on the tokens.
    Trans(TransCoupling<B>),
}

impl<B: Backend> Coupling<B> {
    /// (y, log-det `[B]`) for x `[B, F]` under condition c `[B, cond_dim]`.
    pub fn forward(&self, x: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        match self {
            Coupling::Mlp(m) => m.forward(x, c),
            Coupling::Trans(t) => t.forward(x, c),
        }
    }
    /// (x, log-det of the forward map at x `[B]`) for y `[B, F]`.
    pub fn inverse(&self, y: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        match self {
            Coupling::Mlp(m) => m.inverse(y, c),
            Coupling::Trans(t) => t.inverse(y, c),
        }
    }
}

/// One flow step as burn modules: Permutation, coupling, optional PLU.
#[derive(Module, Debug)]
pub struct FlowStep<B: Backend> {
    /// The step's stored permutation.
    pub perm: Permutation<B>,
    /// The step's affine coupling.
    pub coupling: Coupling<B>,
    /// The step's PLU layer, `None` without `use_plu`.
    pub plu: Option<Plu<B>>,
}

/// The whole flow: K steps in density order.
#[derive(Module, Debug)]
pub struct RealNvp<B: Backend> {
    /// The K steps, forward order (sampling runs them in reverse).
    pub steps: Vec<FlowStep<B>>,
}

/// W^-1 of every PLU, computed once for repeated sampling with fixed weights.
pub struct InverseCache<B: Backend> {
    /// Per step, the PLU's W^-1 `[F, F]` (`None` for a step without PLU).
    pub w_inv: Vec<Option<Tensor<B, 2>>>,
}

impl<B: Backend> RealNvp<B> {
    /// Uploads `m`'s flow steps to `device`, with the Transformer dropouts `dropout` (ignored by the MLP).
    pub fn new(m: &model::NinaModel, dropout: TransDropout, device: &B::Device) -> Self {
        let cfg = &m.config;
        let group = match cfg.backbone {
            Backbone::Mlp => 1,
            Backbone::Trans => cfg.action_dim,
        };
        let steps = m
            .steps
            .iter()
            .map(|st| FlowStep {
                perm: Permutation::new(&st.perm, &st.inv_perm, group, device),
                coupling: match &st.coupling {
                    model::Coupling::Mlp(c) => {
                        Coupling::Mlp(MlpCoupling::new(c, cfg.half_dim(), device))
                    }
                    model::Coupling::Trans(c) => {
                        Coupling::Trans(TransCoupling::new(c, cfg, dropout, device))
                    }
                },
                plu: st.plu.as_ref().map(|p| Plu::new(p, device)),
            })
            .collect();
        RealNvp { steps }
    }

    /// The steps back as plain [`model::FlowStep`]s.
    pub fn to_steps(&self) -> Vec<model::FlowStep> {
        self.steps
            .iter()
            .map(|st| model::FlowStep {
                perm: st.perm.perm_host.clone(),
                inv_perm: st.perm.inv_perm_host.clone(),
                coupling: match &st.coupling {
                    Coupling::Mlp(c) => model::Coupling::Mlp(c.to_model()),
                    Coupling::Trans(c) => model::Coupling::Trans(c.to_model()),
                },
                plu: st.plu.as_ref().map(Plu::to_model),
            })
            .collect()
    }

    /// (z, sum of log-dets `[B]`) for x `[B, F]` under condition c `[B, cond_dim]`.
    pub fn forward(&self, x: Tensor<B, 2>, c: Tensor<B, 2>) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let b = x.dims()[0];
        let mut ld = Tensor::<B, 1>::zeros([b], &x.device());
        let mut x = x;
        for st in &self.steps {
            x = st.perm.forward(x);
            let (y, l) = st.coupling.forward(x, c.clone());
            ld = ld + l;
            x = y;
            if let Some(p) = &st.plu {
                let (y, l) = p.forward(x);
                ld = ld + l;
                x = y;
            }
        }
        (x, ld)
    }

    /// Computes every PLU's W^-1 once (on the host, f64), for repeated sampling with these weights.
    pub fn inverse_cache(&self) -> InverseCache<B> {
        InverseCache {
            w_inv: self
                .steps
                .iter()
                .map(|st| st.plu.as_ref().map(Plu::inverse_matrix))
                .collect(),
        }
    }

    /// (x, sum of the forward log-dets at x `[B]`) for z `[B, F]`; W^-1 from `cache`, or recomputed
    /// per call like the reference when `cache` is None.
    pub fn inverse(
        &self,
        z: Tensor<B, 2>,
        c: Tensor<B, 2>,
        cache: Option<&InverseCache<B>>,
    ) -> (Tensor<B, 2>, Tensor<B, 1>) {
        let b = z.dims()[0];
        let mut ld = Tensor::<B, 1>::zeros([b], &z.device());
        let mut x = z;
        for (k, st) in self.steps.iter().enumerate().rev() {
            if let Some(p) = &st.plu {
                let w_inv = match cache {
                    Some(cache) => cache.w_inv[k].clone().expect("cache built from this flow"),
                    None => p.inverse_matrix(),
                };
                x = x.matmul(w_inv);
                ld = ld + p.log_det();
            }
            let (y, l) = st.coupling.inverse(x, c.clone());
            ld = ld + l;
            x = st.perm.inverse(y);
        }
        (x, ld)
    }
}

/// log N(z; 0, I) per row of z [B, F].
pub fn log_normal<B: Backend>(z: Tensor<B, 2>) -> Tensor<B, 1> {
    let f = z.dims()[1] as f64;
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    (z.powi_scalar(2).sum_dim(1).squeeze_dim::<1>(1) + f * ln2pi) * -0.5
}
