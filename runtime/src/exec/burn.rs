//! The burn path: the NinA head's burn Modules run op by op on any burn backend (burn-ndarray on the
//! CPU, burn-wgpu on a GPU adapter). It is the reference the fast paths are checked against.

use super::{assert_prepared, BackendInfo, Executor, ForwardOut, InverseOut, PathKind};
use crate::config::FlowConfig;
use crate::error::Result;
use crate::flow::convert::{tensor2, to_vec};
use crate::flow::{InverseCache, NinaHead};
use crate::model::NinaModel;
use burn::prelude::*;

/// burn's CPU backend (ndarray), f32.
pub type NdArray = burn::backend::NdArray<f32>;
/// burn's wgpu backend, f32.
pub type Wgpu = burn::backend::Wgpu<f32>;

/// An [`Executor`] running the head's burn Modules op by op on backend `B`, with the PLU inverses cached.
pub struct BurnExec<B: Backend> {
    head: NinaHead<B>,
    cache: InverseCache<B>,
    device: B::Device,
    cfg: FlowConfig,
    info: BackendInfo,
}

impl<B: Backend> BurnExec<B> {
    /// Builds the burn head from `model` on `device`; `info` is what [`Executor::info`] reports.
    pub fn new(model: &NinaModel, device: B::Device, info: BackendInfo) -> Self {
        let head = NinaHead::new(model, &device);
        let cache = head.nf.inverse_cache();
        BurnExec {
            head,
            cache,
            device,
            cfg: model.config.clone(),
            info,
        }
    }

    /// The burn head this executor runs.
    pub fn head(&self) -> &NinaHead<B> {
        &self.head
    }

    fn inputs(
        &self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> (Tensor<B, 2>, Tensor<B, 2>) {
        let (v, f) = (self.cfg.vlm_dim, self.cfg.flat_dim());
        let rows = n_obs * n_samples;
        let h = tensor2::<B>(h, n_obs, v, &self.device);
        // Each observation's embedding repeated for its samples (observation-major rows).
        let h = h
            .unsqueeze_dim::<3>(1)
            .repeat_dim(1, n_samples)
            .reshape([rows, v]);
        (h, tensor2::<B>(x, rows, f, &self.device))
    }
}

impl BurnExec<NdArray> {
    /// The burn path on burn-ndarray (the CPU), on its default device.
    pub fn ndarray(model: &NinaModel) -> Self {
        let info = BackendInfo {
            path: PathKind::BurnNdarray,
            adapter: None,
            fallback_reason: None,
        };
        Self::new(model, Default::default(), info)
    }
}

#[cfg(feature = "wgpu")]
impl BurnExec<Wgpu> {
    /// burn-wgpu on the adapter chosen by `filter` (the same wgpu device the fused kernels use).
    pub fn wgpu(model: &NinaModel, filter: Option<&str>) -> Result<Self> {
        let gpu = super::wgsl::gpu::shared(filter, true)?;
        let info = BackendInfo {
            path: PathKind::BurnWgpu,
            adapter: Some(gpu.info.clone()),
            fallback_reason: None,
        };
        Ok(Self::new(model, gpu.burn_device(), info))
    }
}

impl<B: Backend> Executor for BurnExec<B>
where
    B::Device: Send,
{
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
        assert_prepared(&self.cfg, h, n_obs, "z", z, n_samples);
        let (h, z) = self.inputs(h, n_obs, z, n_samples);
        let (x, lp) = self.head.inverse(z, h, Some(&self.cache));
        Ok(InverseOut {
            actions: to_vec(x),
            log_prob: to_vec(lp),
        })
    }

    fn forward(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut> {
        assert_prepared(&self.cfg, h, n_obs, "actions", x, n_samples);
        let (h, x) = self.inputs(h, n_obs, x, n_samples);
        let (z, lp) = self.head.forward(x, h);
        Ok(ForwardOut {
            latent: to_vec(z),
            log_prob: to_vec(lp),
        })
    }
}
