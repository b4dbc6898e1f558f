//! NinA-MLP on the fused kernel shaders/mlp_flow.wgsl: one workgroup per chunk runs all K couplings.
//! Two pipelines from the one file (FORWARD false and true); 2 dispatches per call with the context.

use super::gpu::Gpu;
use super::host::{bind, pipeline, storage, storage_u32, workgroup_size, Io};
use super::shaders::{self, Value};
use crate::error::Result;
use crate::exec::pack::{MlpLayout, MlpPack};
use crate::model::NinaModel;

pub(crate) struct MlpKernels {
    inverse: wgpu::ComputePipeline,
    forward: wgpu::ComputePipeline,
    w: wgpu::Buffer,
    idx: wgpu::Buffer,
}

pub(crate) fn constants(
    cfg: &crate::FlowConfig,
    lay: &MlpLayout,
    forward: bool,
) -> Vec<(&'static str, Value)> {
    let (h, f) = (cfg.affine_dim, cfg.flat_dim());
    vec![
        ("K", Value::U32(cfg.n_layers)),
        ("H", Value::U32(h)),
        ("HALF", Value::U32(cfg.half_dim())),
        ("F", Value::U32(f)),
        ("WG", Value::U32(workgroup_size((2 * h).max(f)))),
        ("PLU", Value::Bool(cfg.use_plu)),
        ("FORWARD", Value::Bool(forward)),
        ("OFF_WX", Value::U32(lay.wx)),
        ("OFF_N1G", Value::U32(lay.n1g)),
        ("OFF_N1B", Value::U32(lay.n1b)),
        ("OFF_W3", Value::U32(lay.w3)),
        ("OFF_B3", Value::U32(lay.b3)),
        ("OFF_N4G", Value::U32(lay.n4g)),
        ("OFF_N4B", Value::U32(lay.n4b)),
        ("OFF_W6", Value::U32(lay.w6)),
        ("OFF_B6", Value::U32(lay.b6)),
        ("OFF_WINV", Value::U32(lay.winv)),
        ("OFF_WFWD", Value::U32(lay.wfwd)),
        ("BLK", Value::U32(lay.blk)),
        ("OFF_PLD", Value::U32(lay.pld)),
        ("LN_EPS", Value::F32(crate::model::LN_EPS)),
    ]
}

/// The specialised sources: (inverse, forward).
pub(crate) fn sources(cfg: &crate::FlowConfig) -> Result<Vec<(String, String)>> {
    let lay = MlpLayout::new(cfg);
    let src = |fwd| {
        shaders::specialize(
            "mlp_flow.wgsl",
            shaders::MLP_FLOW,
            &constants(cfg, &lay, fwd),
        )
    };
    Ok(vec![
        ("mlp_flow.wgsl (inverse)".to_string(), src(false)?),
        ("mlp_flow.wgsl (forward)".to_string(), src(true)?),
    ])
}

impl MlpKernels {
    pub(crate) async fn new(gpu: &Gpu, model: &NinaModel) -> Result<Self> {
        let pack = MlpPack::new(model);
        let mut src = sources(&model.config)?.into_iter();
        let (inv, fwd) = (src.next().unwrap(), src.next().unwrap());
        Ok(MlpKernels {
            inverse: pipeline(gpu, &inv.0, inv.1).await?,
            forward: pipeline(gpu, &fwd.0, fwd.1).await?,
            w: storage(&gpu.device, "mlp weights", &pack.w),
            idx: storage_u32(&gpu.device, "mlp permutations", &pack.idx),
        })
    }

    /// Records the flow dispatch; returns the number of dispatches recorded.
    pub(crate) fn record(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass,
        io: &Io,
        rows: usize,
        forward: bool,
        limit: usize,
    ) -> usize {
        if limit == 0 {
            return 0;
        }
        let p = if forward {
            &self.forward
        } else {
            &self.inverse
        };
        let bg = bind(
            gpu,
            p,
            &[
                &io.params,
                &self.w,
                &self.idx,
                &io.ctx,
                &io.input,
                &io.output,
                &io.log_prob,
            ],
        );
        pass.set_pipeline(p);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(rows as u32, 1, 1);
        1
    }
}
