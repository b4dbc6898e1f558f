//! The CPU fast path: hand-written f32 with load-time precomputation (transposed weights, W and W^-1 of
//! every PLU computed once in f64, fused first layers) and per-observation context (cond_proj and every
//! coupling's conditioning term), batched over samples. Scratch buffers live in the executor, so a call
//! allocates nothing once a batch size has been seen. Builds for wasm32 (the browser fallback).

mod kernels;
mod mlp;
mod trans;

pub use kernels::gelu;

use super::pack::ContextPack;
use super::{check_io, log_normal, BackendInfo, Executor, ForwardOut, InverseOut};
use crate::config::{Backbone, FlowConfig};
use crate::error::Result;
use crate::model::{NinaModel, Plu};

/// A PLU layer's matrices in f32, computed once in f64.
pub(crate) struct PluCpu {
    pub w: Vec<f32>,
    pub w_inv: Vec<f32>,
    pub log_det: f64,
}

impl PluCpu {
    fn new(p: &Plu) -> Self {
        PluCpu {
            w: p.weight_f64().iter().map(|&v| v as f32).collect(),
            w_inv: p.inverse_f64().iter().map(|&v| v as f32).collect(),
            log_det: p.log_det(),
        }
    }
}

/// Working memory, grown on demand and reused.
#[derive(Default)]
pub(crate) struct Scratch {
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub e: Vec<f32>,
    pub s: Vec<f32>,
    pub t: Vec<f32>,
    pub x1: Vec<f32>,
    pub tmp: Vec<f32>,
    pub scores: Vec<f32>,
    pub ctx: Vec<f32>,
    pub c: Vec<f32>,
    pub x: Vec<f32>,
    pub ld: Vec<f64>,
}

enum Steps {
    Mlp(Vec<mlp::MlpStep>),
    Trans(Vec<trans::TransStep>),
}

/// The CPU executor.
pub struct CpuExec {
    cfg: FlowConfig,
    context: ContextPack,
    steps: Steps,
    ctx_len: usize,
    scratch: Scratch,
    info: BackendInfo,
}

impl CpuExec {
    pub fn new(model: &NinaModel) -> Self {
        let cfg = model.config.clone();
        let steps = match cfg.backbone {
            Backbone::Mlp => Steps::Mlp(
                model
                    .steps
                    .iter()
                    .map(|s| mlp::MlpStep::new(s, cfg.half_dim(), cfg.affine_dim))
                    .collect(),
            ),
            Backbone::Trans => Steps::Trans(
                model
                    .steps
                    .iter()
                    .map(|s| trans::TransStep::new(s, &cfg))
                    .collect(),
            ),
        };
        let context = ContextPack::new(model);
        CpuExec {
            ctx_len: context.per_step,
            context,
            cfg,
            steps,
            scratch: Scratch::default(),
            info: BackendInfo::cpu(),
        }
    }

    /// Records why this path was chosen over a preferred one.
    pub fn with_fallback_reason(mut self, reason: impl Into<String>) -> Self {
        self.info.fallback_reason = Some(reason.into());
        self
    }

    /// Per-observation context for every step: [K, ctx_len], into scratch.ctx.
    fn context(&mut self, h: &[f32]) {
        kernels::ensure(&mut self.scratch.ctx, self.context.nctx);
        self.context
            .apply(h, &mut self.scratch.c, &mut self.scratch.ctx);
    }

    fn run(
        &mut self,
        h: &[f32],
        n_obs: usize,
        input: &[f32],
        n_samples: usize,
        inverse: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let fdim = self.cfg.flat_dim();
        let v = self.cfg.vlm_dim;
        let rows_total = n_obs * n_samples;
        let mut out = vec![0.0f32; rows_total * fdim];
        let mut lp = vec![0.0f32; rows_total];
        for o in 0..n_obs {
            self.context(&h[o * v..(o + 1) * v]);
            let rows = n_samples;
            let sc = &mut self.scratch;
            kernels::ensure(&mut sc.x, rows * fdim);
            sc.x[..rows * fdim].copy_from_slice(&input[o * rows * fdim..(o + 1) * rows * fdim]);
            sc.ld.clear();
            sc.ld.resize(rows, 0.0);
            let mut x = std::mem::take(&mut sc.x);
            let mut ld = std::mem::take(&mut sc.ld);
            let ctx = std::mem::take(&mut sc.ctx);
            let n = self.ctx_len;
            match &self.steps {
                Steps::Mlp(steps) => {
                    if inverse {
                        for (k, s) in steps.iter().enumerate().rev() {
                            s.inverse(&mut x, fdim, rows, &ctx[k * n..(k + 1) * n], &mut ld, sc);
                        }
                    } else {
                        for (k, s) in steps.iter().enumerate() {
                            s.forward(&mut x, fdim, rows, &ctx[k * n..(k + 1) * n], &mut ld, sc);
                        }
                    }
                }
                Steps::Trans(steps) => {
                    if inverse {
                        for (k, s) in steps.iter().enumerate().rev() {
                            s.inverse(&mut x, fdim, rows, &ctx[k * n..(k + 1) * n], &mut ld, sc);
                        }
                    } else {
                        for (k, s) in steps.iter().enumerate() {
                            s.forward(&mut x, fdim, rows, &ctx[k * n..(k + 1) * n], &mut ld, sc);
                        }
                    }
                }
            }
            for r in 0..rows {
                let row = o * rows + r;
                let z = if inverse {
                    &input[row * fdim..(row + 1) * fdim]
                } else {
                    &x[r * fdim..(r + 1) * fdim]
                };
                lp[row] = (log_normal(z) + ld[r]) as f32;
            }
            out[o * rows * fdim..(o + 1) * rows * fdim].copy_from_slice(&x[..rows * fdim]);
            sc.x = x;
            sc.ld = ld;
            sc.ctx = ctx;
        }
        (out, lp)
    }
}

impl Executor for CpuExec {
    fn info(&self) -> &BackendInfo {
        &self.info
    }

    fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    fn inverse(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut> {
        check_io(&self.cfg, h, n_obs, "z", z, n_samples)?;
        let (actions, log_prob) = self.run(h, n_obs, z, n_samples, true);
        Ok(InverseOut { actions, log_prob })
    }

    fn forward(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut> {
        check_io(&self.cfg, h, n_obs, "actions", x, n_samples)?;
        let (latent, log_prob) = self.run(h, n_obs, x, n_samples, false);
        Ok(ForwardOut { latent, log_prob })
    }
}
