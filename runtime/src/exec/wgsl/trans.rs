//! NinA-Transformer on the fused kernels (not written yet in this commit).

use super::gpu::Gpu;
use super::Io;
use crate::error::{NinaError, Result};
use crate::model::NinaModel;

pub(crate) struct TransKernels;

impl TransKernels {
    pub(crate) async fn new(_gpu: &Gpu, _model: &NinaModel) -> Result<Self> {
        Err(NinaError::backend(
            "wgsl",
            "the fused NinA-Transformer kernels are not in this build yet",
        ))
    }
    pub(crate) fn scratch_per_row(&self) -> usize {
        0
    }
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn record(
        &self,
        _gpu: &Gpu,
        _pass: &mut wgpu::ComputePass,
        _io: &Io,
        _rows: usize,
        _n_samples: usize,
        _n_obs: usize,
        _forward: bool,
    ) -> usize {
        0
    }
}
