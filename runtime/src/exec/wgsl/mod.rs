//! The fused WGSL path (kernels in `shaders/`) on plain wgpu: on native on the same device as burn-wgpu,
//! in the browser on `navigator.gpu`. A call uploads h and the noise, records the context dispatch and
//! the flow dispatch(es) into one command buffer, submits once and reads back asynchronously
//! (`map_async`; native polls the device, the browser drives the callback itself).

pub mod gpu;
mod host;
mod mlp;
mod probe;
pub mod shaders;
mod trans;

pub use probe::Probe;

use super::pack::ContextPack;
use super::{assert_prepared, check_io, BackendInfo, ExecStats, ForwardOut, InverseOut, PathKind};
use crate::config::{Backbone, FlowConfig};
use crate::error::{NinaError, Result};
use crate::model::NinaModel;
use gpu::Gpu;
use host::{read, ContextKernel, Io, Params};
use std::sync::Arc;

enum Kernels {
    Mlp(mlp::MlpKernels),
    Trans(trans::TransKernels),
}

/// The fused-kernel executor.
pub struct WgslExec {
    gpu: Arc<Gpu>,
    cfg: FlowConfig,
    context: ContextKernel,
    kernels: Kernels,
    io: Io,
    info: BackendInfo,
    stats: ExecStats,
}

/// WebGPU's guaranteed limit on workgroups per dimension.
const MAX_ROWS_PER_DISPATCH: usize = 65535;

impl WgslExec {
    /// Uploads the model and compiles every pipeline (so the first call pays no compile).
    pub async fn new(model: &NinaModel, gpu: Arc<Gpu>) -> Result<Self> {
        let cfg = model.config.clone();
        let pack = ContextPack::new(model);
        let context = ContextKernel::new(&gpu, &pack).await?;
        let (kernels, scratch) = match cfg.backbone {
            Backbone::Mlp => (Kernels::Mlp(mlp::MlpKernels::new(&gpu, model).await?), 0),
            Backbone::Trans => {
                let k = trans::TransKernels::new(&gpu, model).await?;
                let s = k.scratch_per_row();
                (Kernels::Trans(k), s)
            }
        };
        let io = Io::new(&gpu, &cfg, pack.nctx, scratch, 1, 1);
        let info = BackendInfo {
            path: PathKind::Wgsl,
            adapter: Some(gpu.info.clone()),
            fallback_reason: None,
        };
        let mut exec = WgslExec {
            gpu,
            cfg,
            context,
            kernels,
            io,
            info,
            stats: ExecStats::default(),
        };
        // One tiny call so drivers that compile lazily (at first dispatch) do it now, not on the
        // first user request.
        let (v, f) = (exec.cfg.vlm_dim, exec.cfg.flat_dim());
        exec.inverse_async(&vec![0.0; v], 1, &vec![0.0; f], 1)
            .await?;
        Ok(exec)
    }

    /// Native: opens (or reuses) the adapter chosen by `filter` (any adapter, software included).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn new_blocking(model: &NinaModel, filter: Option<&str>) -> Result<Self> {
        let gpu = gpu::shared(filter, true)?;
        pollster::block_on(Self::new(model, gpu))
    }

    /// The adapter, device and queue this executor runs on.
    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    fn scratch_per_row(&self) -> usize {
        match &self.kernels {
            Kernels::Mlp(_) => 0,
            Kernels::Trans(k) => k.scratch_per_row(),
        }
    }

    fn ensure_io(&mut self, n_obs: usize, rows: usize) {
        if n_obs > self.io.cap_obs || rows > self.io.cap_rows {
            let scratch = self.scratch_per_row();
            let obs = n_obs.max(self.io.cap_obs).next_power_of_two();
            let r = rows.max(self.io.cap_rows).next_power_of_two();
            self.io = Io::new(&self.gpu, &self.cfg, self.context.nctx, scratch, obs, r);
        }
    }

    async fn run(
        &mut self,
        h: &[f32],
        n_obs: usize,
        input: &[f32],
        n_samples: usize,
        forward: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let f = self.cfg.flat_dim();
        let v = self.cfg.vlm_dim;
        // Split very large batches at observation boundaries so no dispatch exceeds the limit.
        let obs_per_call = (MAX_ROWS_PER_DISPATCH / n_samples).max(1);
        if n_samples > MAX_ROWS_PER_DISPATCH {
            return Err(NinaError::input(
                "n_samples",
                format!("at most {MAX_ROWS_PER_DISPATCH} samples per observation on the GPU path"),
            ));
        }
        let mut out = Vec::with_capacity(n_obs * n_samples * f);
        let mut lp = Vec::with_capacity(n_obs * n_samples);
        let mut o0 = 0;
        let mut stats = ExecStats::default();
        while o0 < n_obs {
            let o1 = (o0 + obs_per_call).min(n_obs);
            let (x, l) = self
                .run_chunk(
                    &h[o0 * v..o1 * v],
                    o1 - o0,
                    &input[o0 * n_samples * f..o1 * n_samples * f],
                    n_samples,
                    forward,
                    &mut stats,
                )
                .await?;
            out.extend_from_slice(&x);
            lp.extend_from_slice(&l);
            o0 = o1;
        }
        self.stats = stats;
        Ok((out, lp))
    }

    async fn run_chunk(
        &mut self,
        h: &[f32],
        n_obs: usize,
        input: &[f32],
        n_samples: usize,
        forward: bool,
        stats: &mut ExecStats,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let f = self.cfg.flat_dim();
        let rows = n_obs * n_samples;
        self.ensure_io(n_obs, rows);
        let gpu = self.gpu.clone();
        let q = &gpu.queue;
        let params = Params {
            n_obs: n_obs as u32,
            n_samples: n_samples as u32,
            rows: rows as u32,
            step: 0,
        };
        q.write_buffer(&self.io.params, 0, bytemuck::bytes_of(&params));
        q.write_buffer(&self.io.h, 0, bytemuck::cast_slice(h));
        q.write_buffer(&self.io.input, 0, bytemuck::cast_slice(input));
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        if matches!(self.kernels, Kernels::Trans(_)) {
            // The Transformer kernels update the state in place in `output`.
            enc.copy_buffer_to_buffer(&self.io.input, 0, &self.io.output, 0, (rows * f * 4) as u64);
        }
        let mut dispatches = 0;
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.context.record(&gpu, &mut pass, &self.io, n_obs);
            dispatches += 1;
            dispatches += match &self.kernels {
                Kernels::Mlp(k) => k.record(&gpu, &mut pass, &self.io, rows, forward, usize::MAX),
                Kernels::Trans(k) => k.record(
                    &gpu,
                    &mut pass,
                    &self.io,
                    rows,
                    n_samples,
                    n_obs,
                    forward,
                    usize::MAX,
                ),
            };
        }
        let xbytes = (rows * f * 4) as u64;
        enc.copy_buffer_to_buffer(&self.io.output, 0, &self.io.staging, 0, xbytes);
        enc.copy_buffer_to_buffer(
            &self.io.log_prob,
            0,
            &self.io.staging,
            xbytes,
            (rows * 4) as u64,
        );
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        q.submit(Some(enc.finish()));
        if let Some(e) = scope.pop().await {
            return Err(NinaError::backend(
                "wgsl",
                format!("submission failed on {}: {e}", gpu.info),
            ));
        }
        stats.dispatches += dispatches;
        stats.submissions += 1;
        let all = read(&gpu, &self.io.staging, xbytes + (rows * 4) as u64).await?;
        let (x, l) = all.split_at(rows * f);
        Ok((x.to_vec(), l.to_vec()))
    }

    /// Sampling, x = flow^-1(z | h), awaited: the same contract as [`Executor::inverse`](super::Executor::inverse).
    /// More than 65535 samples per observation is an input error on this path.
    pub async fn inverse_async(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut> {
        assert_prepared(&self.cfg, h, n_obs, "z", z, n_samples);
        let (actions, log_prob) = self.run(h, n_obs, z, n_samples, false).await?;
        Ok(InverseOut { actions, log_prob })
    }

    /// Density, z = flow(x | h) and log p(x | h), awaited: the same contract as
    /// [`Executor::forward`](super::Executor::forward).
    pub async fn forward_async(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut> {
        assert_prepared(&self.cfg, h, n_obs, "actions", x, n_samples);
        let (latent, log_prob) = self.run(h, n_obs, x, n_samples, true).await?;
        Ok(ForwardOut { latent, log_prob })
    }

    /// The path (`wgsl`) and adapter this executor reports.
    pub fn backend_info(&self) -> &BackendInfo {
        &self.info
    }

    /// One observation and one row through the context kernel and the first `flow_dispatches`
    /// dispatches of the flow kernels, every buffer read back: what the per-kernel tests
    /// (runtime/tests/kernels.rs) hold each kernel to its CPU reference with. Not a fast path.
    pub async fn run_partial(
        &mut self,
        h: &[f32],
        input: &[f32],
        forward: bool,
        flow_dispatches: usize,
    ) -> Result<Stage> {
        check_io(&self.cfg, h, 1, "input", input, 1)?;
        let f = self.cfg.flat_dim();
        self.ensure_io(1, 1);
        let gpu = self.gpu.clone();
        let q = &gpu.queue;
        let params = Params {
            n_obs: 1,
            n_samples: 1,
            rows: 1,
            step: 0,
        };
        q.write_buffer(&self.io.params, 0, bytemuck::bytes_of(&params));
        q.write_buffer(&self.io.h, 0, bytemuck::cast_slice(h));
        q.write_buffer(&self.io.input, 0, bytemuck::cast_slice(input));
        let scratch_floats = (self.io.scratch.size() / 4) as usize;
        let nctx = self.context.nctx;
        let sizes = [f, 1, nctx.max(1), scratch_floats];
        let total: usize = sizes.iter().sum();
        let staging = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("partial readback"),
            size: (total * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.io.input, 0, &self.io.output, 0, (f * 4) as u64);
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            self.context.record(&gpu, &mut pass, &self.io, 1);
            match &self.kernels {
                Kernels::Mlp(k) => k.record(&gpu, &mut pass, &self.io, 1, forward, flow_dispatches),
                Kernels::Trans(k) => {
                    k.record(&gpu, &mut pass, &self.io, 1, 1, 1, forward, flow_dispatches)
                }
            };
        }
        let mut off = 0u64;
        for (buf, floats) in [
            (&self.io.output, sizes[0]),
            (&self.io.log_prob, sizes[1]),
            (&self.io.ctx, sizes[2]),
            (&self.io.scratch, sizes[3]),
        ] {
            enc.copy_buffer_to_buffer(buf, 0, &staging, off, (floats * 4) as u64);
            off += (floats * 4) as u64;
        }
        q.submit(Some(enc.finish()));
        let all = read(&gpu, &staging, (total * 4) as u64).await?;
        let (x, rest) = all.split_at(sizes[0]);
        let (lp, rest) = rest.split_at(sizes[1]);
        let (ctx, scratch) = rest.split_at(sizes[2]);
        Ok(Stage {
            x: x.to_vec(),
            log_det: lp[0],
            ctx: ctx[..nctx].to_vec(),
            scratch: scratch.to_vec(),
        })
    }

    /// Dispatches and submissions of the last `inverse`/`forward` call (all its chunks together).
    pub fn last_stats(&self) -> ExecStats {
        self.stats
    }
}

/// One row's buffers after a partial call (`WgslExec::run_partial`).
#[derive(Clone, Debug)]
pub struct Stage {
    /// The state x `[F]` (the output once the flow kernels have run).
    pub x: Vec<f32>,
    /// The row's log-det accumulator (log p once the last step has run).
    pub log_det: f32,
    /// The context `[NCTX]` of the observation.
    pub ctx: Vec<f32>,
    /// The Transformer's scratch row (E, QKV, G at `pack::TransLayout`'s offsets); one element for
    /// the MLP.
    pub scratch: Vec<f32>,
}

/// Every kernel source as the host specialises it for `cfg` (name, WGSL): what the parity tests and
/// the shader validation test check.
pub fn specialised_sources(cfg: &FlowConfig) -> Result<Vec<(String, String)>> {
    let model_free = crate::exec::pack::ContextPack::sizes(cfg);
    let mut out = vec![(
        "context.wgsl".to_string(),
        shaders::specialize(
            "context.wgsl",
            shaders::CONTEXT,
            &ContextKernel::constants(&model_free),
        )?,
    )];
    match cfg.backbone {
        Backbone::Mlp => out.extend(mlp::sources(cfg)?),
        Backbone::Trans => out.extend(trans::sources(cfg)?),
    }
    Ok(out)
}

/// Runs a call to completion on native (polling the device); in the browser the device cannot be
/// blocked on, so the blocking calls refuse and the policy layer awaits the async ones.
fn blocking<T>(call: impl std::future::Future<Output = Result<T>>) -> Result<T> {
    #[cfg(not(target_arch = "wasm32"))]
    {
        pollster::block_on(call)
    }
    #[cfg(target_arch = "wasm32")]
    {
        drop(call);
        Err(NinaError::backend(
            "wgsl",
            "the browser cannot block on the GPU: await the async call",
        ))
    }
}

impl super::Executor for WgslExec {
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
        blocking(self.inverse_async(h, n_obs, z, n_samples))
    }

    fn forward(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut> {
        blocking(self.forward_async(h, n_obs, x, n_samples))
    }

    fn stats(&self) -> ExecStats {
        self.stats
    }

    /// The I/O buffers (device memory; host memory on a software adapter) for calls of at most
    /// `rows` rows: they grow to the next power of two of the largest call and are kept.
    fn working_bytes(&self, rows: usize) -> usize {
        let r = rows.max(1).next_power_of_two();
        let now = Io::sizes(
            &self.cfg,
            self.context.nctx,
            self.scratch_per_row(),
            self.io.cap_obs,
            self.io.cap_rows,
        );
        let then = Io::sizes(&self.cfg, self.context.nctx, self.scratch_per_row(), r, r);
        then.iter().sum::<usize>().max(now.iter().sum())
    }

    fn inverse_async<'a>(
        &'a mut self,
        h: &'a [f32],
        n_obs: usize,
        z: &'a [f32],
        n_samples: usize,
    ) -> super::LocalFuture<'a, Result<InverseOut>> {
        Box::pin(WgslExec::inverse_async(self, h, n_obs, z, n_samples))
    }

    fn forward_async<'a>(
        &'a mut self,
        h: &'a [f32],
        n_obs: usize,
        x: &'a [f32],
        n_samples: usize,
    ) -> super::LocalFuture<'a, Result<ForwardOut>> {
        Box::pin(WgslExec::forward_async(self, h, n_obs, x, n_samples))
    }
}
