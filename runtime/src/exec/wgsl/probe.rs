//! A bare submit-and-readback on a device, to measure what one fused call costs beyond the GPU's own
//! round trip (the browser demo and `nina bench`).

use super::gpu::Gpu;
use super::host::{bind, pipeline, read};
use super::shaders::{self, Value};
use crate::error::{NinaError, Result};
use std::sync::Arc;

/// A bare submit-and-readback on a device (shaders/probe.wgsl): upload `n` floats, one trivial
/// dispatch, copy, map, read. What one call of the fused kernels costs beyond the GPU's own round
/// trip is measured against it (the browser demo and `nina bench`).
pub struct Probe {
    gpu: Arc<Gpu>,
    pipeline: wgpu::ComputePipeline,
    x: wgpu::Buffer,
    y: wgpu::Buffer,
    staging: wgpu::Buffer,
    bind: wgpu::BindGroup,
    n: usize,
    wg: usize,
}

impl Probe {
    /// `n` floats each way (e.g. a chunk's T x D).
    pub async fn new(gpu: Arc<Gpu>, n: usize) -> Result<Self> {
        let n = n.max(1);
        let wg = 64;
        let src = shaders::specialize(
            "probe.wgsl",
            shaders::PROBE,
            &[("N", Value::U32(n)), ("WG", Value::U32(wg))],
        )?;
        let pipeline = pipeline(&gpu, "probe.wgsl", src).await?;
        let bytes = (n * 4) as u64;
        let buf = |label: &str, usage| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes,
                usage,
                mapped_at_creation: false,
            })
        };
        use wgpu::BufferUsages as U;
        let x = buf("probe.x", U::STORAGE | U::COPY_DST);
        let y = buf("probe.y", U::STORAGE | U::COPY_SRC);
        let staging = buf("probe.staging", U::MAP_READ | U::COPY_DST);
        let bind = bind(&gpu, &pipeline, &[&x, &y]);
        Ok(Probe {
            gpu,
            pipeline,
            x,
            y,
            staging,
            bind,
            n,
            wg,
        })
    }

    /// One round trip: returns x + 1, computed on the GPU.
    pub async fn run(&self, x: &[f32]) -> Result<Vec<f32>> {
        if x.len() != self.n {
            return Err(NinaError::input(
                "x",
                format!("expected {} values, got {}", self.n, x.len()),
            ));
        }
        let g = &self.gpu;
        g.queue.write_buffer(&self.x, 0, bytemuck::cast_slice(x));
        let mut enc = g.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.bind, &[]);
            pass.dispatch_workgroups(self.n.div_ceil(self.wg) as u32, 1, 1);
        }
        let bytes = (self.n * 4) as u64;
        enc.copy_buffer_to_buffer(&self.y, 0, &self.staging, 0, bytes);
        g.queue.submit(Some(enc.finish()));
        read(g, &self.staging, bytes).await
    }
}
