//! The ways to run a loaded model. Each implements [`Executor`]; [`crate::policy::Policy`] wraps one
//! and is what front ends call.
//!
//! - [`cpu`]: hand-written f32, no framework, no allocation per call after warm-up; native default
//!   and the browser's fallback.
//! - `wgsl` (feature `wgpu`): the fused WGSL kernels in `shaders/`.
//! - `burn` (feature `burn`): the burn Modules op by op on any burn backend; the reference path.

#[cfg(feature = "burn")]
pub mod burn;
pub mod cpu;
pub mod pack;
pub mod select;
#[cfg(feature = "wgpu")]
pub mod wgsl;

use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Which execution path produced a result.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PathKind {
    /// The hand-written CPU fast path.
    Cpu,
    /// The fused WGSL kernels on a wgpu adapter.
    Wgsl,
    /// burn op by op on burn-ndarray.
    BurnNdarray,
    /// burn op by op on burn-wgpu.
    BurnWgpu,
}

impl PathKind {
    /// The path's name as the backend parser and reports spell it (`cpu`, `wgsl`, `burn-ndarray`, `burn-wgpu`).
    pub fn as_str(self) -> &'static str {
        match self {
            PathKind::Cpu => "cpu",
            PathKind::Wgsl => "wgsl",
            PathKind::BurnNdarray => "burn-ndarray",
            PathKind::BurnWgpu => "burn-wgpu",
        }
    }
}

impl fmt::Display for PathKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A GPU adapter as wgpu reports it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdapterInfo {
    /// The adapter's name as the driver reports it (e.g. the GPU model).
    pub name: String,
    /// Vulkan, Metal, Dx12, Gl, BrowserWebGpu.
    pub backend: String,
    /// DiscreteGpu, IntegratedGpu, VirtualGpu, Cpu, Other.
    pub device_type: String,
    /// The driver name and version, empty where wgpu does not report one.
    pub driver: String,
}

impl fmt::Display for AdapterInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({}, {}", self.name, self.backend, self.device_type)?;
        if !self.driver.is_empty() {
            write!(f, ", driver {}", self.driver)?;
        }
        write!(f, ")")
    }
}

/// What ran a result, said in plain words: the path, the adapter if any, and why a fallback happened.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BackendInfo {
    /// The execution path that ran.
    pub path: PathKind,
    /// The GPU adapter it ran on; `None` for the CPU paths.
    pub adapter: Option<AdapterInfo>,
    /// Set when this path was chosen because a preferred one was unavailable.
    pub fallback_reason: Option<String>,
}

impl BackendInfo {
    /// The CPU fast path, with no adapter and no fallback reason.
    pub fn cpu() -> Self {
        BackendInfo {
            path: PathKind::Cpu,
            adapter: None,
            fallback_reason: None,
        }
    }

    /// The adapter's name, or `cpu` for the CPU paths.
    pub fn adapter_name(&self) -> String {
        self.adapter
            .as_ref()
            .map_or_else(|| "cpu".to_string(), |a| a.name.clone())
    }
}

impl fmt::Display for BackendInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path)?;
        match &self.adapter {
            Some(a) => write!(f, " on {a}")?,
            None => write!(f, " on the CPU")?,
        }
        if let Some(r) = &self.fallback_reason {
            write!(f, " (fallback: {r})")?;
        }
        Ok(())
    }
}

/// Counters a path keeps about its device work, for the benchmark.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ExecStats {
    /// Compute dispatches (GPU) recorded by the last call.
    pub dispatches: usize,
    /// Queue submissions made by the last call.
    pub submissions: usize,
}

/// The result of one inverse pass: the unclamped actions and their exact log-likelihood.
#[derive(Clone, Debug, PartialEq)]
pub struct InverseOut {
    /// [rows, T, D] row-major, before the final clamp.
    pub actions: Vec<f32>,
    /// log p(actions | h) in nats, one per row (log N(z) plus the forward log-dets, accumulated along
    /// the inverse: the coupling log-det depends only on the untouched half, so it is exact).
    pub log_prob: Vec<f32>,
}

/// The result of one forward (density) pass.
#[derive(Clone, Debug, PartialEq)]
pub struct ForwardOut {
    /// [rows, T, D] row-major.
    pub latent: Vec<f32>,
    /// log p(x | h) in nats, one per row (log N(z) plus the summed log-dets).
    pub log_prob: Vec<f32>,
}

/// One way to run a NinA head. Rows are observation-major: the samples of observation `o` are rows
/// `o * n_samples .. (o + 1) * n_samples`. Inputs are the policy layer's prepared ones
/// (`Rules::prepare` has checked every length and value): an executor asserts the lengths
/// ([`assert_prepared`]) and does not check them again.
pub trait Executor: MaybeSend {
    /// Which path and adapter this executor runs on.
    fn info(&self) -> &BackendInfo;
    /// The config of the model it was built from.
    fn config(&self) -> &FlowConfig;
    /// x = flow^-1(z | h) for `n_obs` observations and `n_samples` noise rows each.
    fn inverse(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut>;
    /// z = flow(x | h) and log p(x | h).
    fn forward(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut>;
    /// Device work of the last call.
    fn stats(&self) -> ExecStats {
        ExecStats::default()
    }
    /// Bytes of working memory (scratch and staging buffers, beside a call's inputs and result) this
    /// executor may hold after any calls of at most `rows` rows (observations x samples, in any mix):
    /// what a server charges to its memory budget before such calls run. The CPU and fused WGSL paths
    /// compute it from the model's layout (their buffers grow to the largest call and are kept); the
    /// default, for paths that allocate per operation (burn), is an estimate: eight rows' worth of
    /// the widest layer live at once, with the flat input and the conditioning.
    fn working_bytes(&self, rows: usize) -> usize {
        let c = self.config();
        let widest = c.affine_dim.max(c.cond_dim).max(c.flat_dim());
        rows.saturating_mul(c.flat_dim() + c.vlm_dim + 8 * widest)
            .saturating_mul(4)
    }
    /// `inverse` where the device is awaited instead of blocked on (the browser cannot block); the
    /// CPU paths compute at once.
    fn inverse_async<'a>(
        &'a mut self,
        h: &'a [f32],
        n_obs: usize,
        z: &'a [f32],
        n_samples: usize,
    ) -> LocalFuture<'a, Result<InverseOut>> {
        Box::pin(std::future::ready(self.inverse(h, n_obs, z, n_samples)))
    }
    /// `forward`, awaited.
    fn forward_async<'a>(
        &'a mut self,
        h: &'a [f32],
        n_obs: usize,
        x: &'a [f32],
        n_samples: usize,
    ) -> LocalFuture<'a, Result<ForwardOut>> {
        Box::pin(std::future::ready(self.forward(h, n_obs, x, n_samples)))
    }
}

/// `Send` on native (the server's model thread owns its executor); nothing in the browser, whose
/// WebGPU handles live on the page's one thread.
#[cfg(not(target_arch = "wasm32"))]
pub trait MaybeSend: Send {}
#[cfg(not(target_arch = "wasm32"))]
impl<T: Send> MaybeSend for T {}
/// Nothing in the browser (wasm32), whose WebGPU handles are not `Send`.
#[cfg(target_arch = "wasm32")]
pub trait MaybeSend {}
#[cfg(target_arch = "wasm32")]
impl<T> MaybeSend for T {}

/// A boxed future that need not be `Send` (wasm's WebGPU futures are not).
pub type LocalFuture<'a, T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + 'a>>;

/// What an executor asserts of its inputs, which `Rules::prepare` has already checked: the lengths
/// always (an O(1) guard in front of the unchecked SIMD loads), finiteness in debug builds only. A
/// failure is a caller that went around the front door, so it panics naming it.
#[track_caller]
pub fn assert_prepared(
    cfg: &FlowConfig,
    h: &[f32],
    n_obs: usize,
    x_name: &str,
    x: &[f32],
    n_samples: usize,
) {
    let (v, f) = (cfg.vlm_dim, cfg.flat_dim());
    let lengths_ok = n_obs > 0
        && n_samples > 0
        && n_obs.checked_mul(v) == Some(h.len())
        && n_obs.checked_mul(n_samples).and_then(|r| r.checked_mul(f)) == Some(x.len());
    if !lengths_ok || (cfg!(debug_assertions) && !(finite(h) && finite(x))) {
        let why = check_io(cfg, h, n_obs, x_name, x, n_samples)
            .err()
            .map_or_else(|| "lengths disagree".to_string(), |e| e.to_string());
        panic!("an executor was given inputs `Rules::prepare` did not prepare ({why}): run requests through `Policy`");
    }
}

fn finite(x: &[f32]) -> bool {
    x.iter().all(|v| v.is_finite())
}

/// Shape and finiteness checks, as errors: for the diagnostic hooks that take a caller's arrays
/// directly (`WgslExec::run_partial`) and for [`assert_prepared`]'s message.
pub fn check_io(
    cfg: &FlowConfig,
    h: &[f32],
    n_obs: usize,
    x_name: &str,
    x: &[f32],
    n_samples: usize,
) -> Result<()> {
    if n_obs == 0 || n_samples == 0 {
        return Err(NinaError::input(
            x_name,
            "batch and sample counts must be positive",
        ));
    }
    let v = cfg.vlm_dim;
    if n_obs.checked_mul(v) != Some(h.len()) {
        return Err(NinaError::input(
            "h",
            format!(
                "expected {n_obs} x {v} = {} values, got {}",
                n_obs.saturating_mul(v),
                h.len()
            ),
        ));
    }
    crate::error::check_finite("h", h, &[n_obs, v])?;
    let (t, d) = (cfg.act_window_size, cfg.action_dim);
    let rows = n_obs.saturating_mul(n_samples);
    if rows.checked_mul(t * d) != Some(x.len()) {
        return Err(NinaError::input(
            x_name,
            format!(
                "expected {rows} x {t} x {d} = {} values ({n_obs} observations x {n_samples} samples), got {}",
                rows.saturating_mul(t * d),
                x.len()
            ),
        ));
    }
    crate::error::check_finite(x_name, x, &[rows, t, d])
}

/// log N(z; 0, I) over one row of F values, in f64.
pub fn log_normal(z: &[f32]) -> f64 {
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    -0.5 * z
        .iter()
        .map(|&v| (v as f64) * (v as f64) + ln2pi)
        .sum::<f64>()
}
