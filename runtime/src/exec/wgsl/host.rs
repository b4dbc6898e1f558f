//! The host side every fused kernel shares: the uniform they read, storage buffers, compiling a
//! specialised pipeline, bind groups, the context kernel, the per-call buffers, and the readback.

use super::gpu::Gpu;
use super::shaders::{self, Value};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::pack::ContextPack;
use wgpu::util::DeviceExt;

/// The uniform every kernel reads (16 bytes; `step` selects a layer in multi-dispatch kernels).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct Params {
    pub n_obs: u32,
    pub n_samples: u32,
    pub rows: u32,
    pub step: u32,
}

pub(crate) fn storage(device: &wgpu::Device, label: &str, data: &[f32]) -> wgpu::Buffer {
    // Zero-length bindings are invalid; keep at least one element.
    let data: &[f32] = if data.is_empty() { &[0.0] } else { data };
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(data),
        usage: wgpu::BufferUsages::STORAGE,
    })
}

pub(crate) fn storage_u32(device: &wgpu::Device, label: &str, data: &[u32]) -> wgpu::Buffer {
    let data: &[u32] = if data.is_empty() { &[0] } else { data };
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(data),
        usage: wgpu::BufferUsages::STORAGE,
    })
}

/// Compiles one specialised kernel, capturing validation errors instead of panicking.
pub(crate) async fn pipeline(
    gpu: &Gpu,
    name: &str,
    source: String,
) -> Result<wgpu::ComputePipeline> {
    let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = gpu
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
    let p = gpu
        .device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
    if let Some(e) = scope.pop().await {
        return Err(NinaError::backend(
            "wgsl",
            format!("{name} failed to compile on {}: {e}", gpu.info),
        ));
    }
    Ok(p)
}

/// Invocations per workgroup for a kernel whose widest layer has `n` outputs: a multiple of 32,
/// at most 256 (the WebGPU default limit).
pub(crate) fn workgroup_size(n: usize) -> usize {
    n.div_ceil(32).clamp(1, 8) * 32
}

pub(crate) fn bind(
    gpu: &Gpu,
    p: &wgpu::ComputePipeline,
    buffers: &[&wgpu::Buffer],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &p.get_bind_group_layout(0),
        entries: &entries,
    })
}

/// The context kernel (shaders/context.wgsl) and its weights.
pub(crate) struct ContextKernel {
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) wp: wgpu::Buffer,
    pub(crate) m: wgpu::Buffer,
    pub nctx: usize,
    pub(crate) wg: usize,
}

impl ContextKernel {
    const WG: usize = 256;

    pub(crate) fn constants(sizes: &(usize, usize, usize)) -> Vec<(&'static str, Value)> {
        let (v, c, nctx) = *sizes;
        vec![
            ("V", Value::U32(v)),
            ("C", Value::U32(c)),
            ("NCTX", Value::U32(nctx)),
            ("WG", Value::U32(Self::WG)),
        ]
    }

    pub(crate) async fn new(gpu: &Gpu, pack: &ContextPack) -> Result<Self> {
        let wg = Self::WG;
        let src = shaders::specialize(
            "context.wgsl",
            shaders::CONTEXT,
            &Self::constants(&(pack.v, pack.c, pack.nctx)),
        )?;
        Ok(ContextKernel {
            pipeline: pipeline(gpu, "context.wgsl", src).await?,
            wp: storage(&gpu.device, "cond_proj", &pack.wp),
            m: storage(&gpu.device, "context matrix", &pack.m),
            nctx: pack.nctx,
            wg,
        })
    }

    pub(crate) fn record(&self, gpu: &Gpu, pass: &mut wgpu::ComputePass, io: &Io, n_obs: usize) {
        let bg = bind(
            gpu,
            &self.pipeline,
            &[&io.params, &self.wp, &self.m, &io.h, &io.ctx],
        );
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bg, &[]);
        pass.dispatch_workgroups(self.nctx.div_ceil(self.wg) as u32, n_obs as u32, 1);
    }
}

/// Per-call buffers, grown when a bigger batch arrives.
pub(crate) struct Io {
    pub params: wgpu::Buffer,
    pub h: wgpu::Buffer,
    pub input: wgpu::Buffer,
    pub output: wgpu::Buffer,
    pub log_prob: wgpu::Buffer,
    pub ctx: wgpu::Buffer,
    pub staging: wgpu::Buffer,
    /// Scratch for multi-dispatch kernels (the Transformer's activations), per row.
    pub scratch: wgpu::Buffer,
    pub(crate) cap_obs: usize,
    pub(crate) cap_rows: usize,
}

impl Io {
    /// Bytes of the buffers `new` makes for `obs` observations and `rows` rows: the one rule for
    /// their sizes, which `new` allocates and `WgslExec::working_bytes` reports.
    pub(crate) fn sizes(
        cfg: &FlowConfig,
        nctx: usize,
        scratch_per_row: usize,
        obs: usize,
        rows: usize,
    ) -> [usize; 8] {
        let f = cfg.flat_dim();
        [
            4,
            obs * cfg.vlm_dim,
            rows * f,
            rows * f,
            rows,
            obs * nctx,
            rows * (f + 1),
            rows * scratch_per_row,
        ]
        .map(|floats| floats.max(1) * 4)
    }

    pub(crate) fn new(
        gpu: &Gpu,
        cfg: &FlowConfig,
        nctx: usize,
        scratch_per_row: usize,
        obs: usize,
        rows: usize,
    ) -> Self {
        let b = Self::sizes(cfg, nctx, scratch_per_row, obs, rows);
        let mk = |label: &str, bytes: usize, usage: wgpu::BufferUsages| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes as u64,
                usage,
                mapped_at_creation: false,
            })
        };
        use wgpu::BufferUsages as U;
        Io {
            params: mk("params", b[0], U::UNIFORM | U::COPY_DST),
            h: mk("h", b[1], U::STORAGE | U::COPY_DST),
            input: mk("input", b[2], U::STORAGE | U::COPY_DST | U::COPY_SRC),
            output: mk("output", b[3], U::STORAGE | U::COPY_SRC | U::COPY_DST),
            log_prob: mk("log_prob", b[4], U::STORAGE | U::COPY_SRC),
            ctx: mk("ctx", b[5], U::STORAGE | U::COPY_SRC),
            staging: mk("staging", b[6], U::MAP_READ | U::COPY_DST),
            scratch: mk("scratch", b[7], U::STORAGE | U::COPY_SRC),
            cap_obs: obs,
            cap_rows: rows,
        }
    }
}

/// Maps `bytes` of a MAP_READ buffer and copies them out as f32.
pub(crate) async fn read(gpu: &Gpu, buf: &wgpu::Buffer, bytes: u64) -> Result<Vec<f32>> {
    let slice = buf.slice(..bytes);
    let (tx, rx) = futures_channel::oneshot::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    #[cfg(target_arch = "wasm32")]
    let _ = gpu;
    #[cfg(not(target_arch = "wasm32"))]
    gpu.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| NinaError::backend("wgsl", format!("waiting for {}: {e}", gpu.info)))?;
    rx.await
        .map_err(|_| NinaError::backend("wgsl", "readback was cancelled"))?
        .map_err(|e| NinaError::backend("wgsl", format!("readback failed: {e}")))?;
    let out = {
        let view = slice.get_mapped_range();
        bytemuck::cast_slice::<u8, f32>(&view).to_vec()
    };
    buf.unmap();
    Ok(out)
}
