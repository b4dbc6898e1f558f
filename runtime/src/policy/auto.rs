//! `auto`, the one rule every front end's `auto` backend follows: never a software adapter (the CPU
//! path beats a CPU rasteriser); a hardware adapter's fused kernels when they build; otherwise the CPU
//! path, saying why. [`AutoRule::Faster`] is the browser's named option of the same rule: with a
//! hardware adapter it also times both paths and keeps the faster (in a page, WebGPU's per-call cost
//! often outweighs what an integrated GPU gains on a small head).
//!
//! The front end says which device there is, because only it can see the adapter: native code asks
//! wgpu (`gpu::shared(adapter, false)` refuses software), a page reads `GPUAdapter.info`.

use super::{Noise, Policy, Request};
use crate::error::Result;
use crate::exec::cpu::CpuExec;
use crate::model::NinaModel;
use std::sync::Arc;

/// The named options of the rule.
#[derive(Clone, Copy, Debug)]
pub enum AutoRule {
    /// Keep a hardware adapter's fused kernels when they build (`nina --backend auto`, Python,
    /// the server).
    Hardware,
    /// Time `calls` warm 8-sample calls of each path (after one untimed call) and keep the faster
    /// (the browser's `auto`). `now_ms` is the clock: a page has no `std::time`.
    Faster {
        /// Timed calls per path.
        calls: usize,
        /// The clock, in milliseconds.
        now_ms: fn() -> f64,
    },
}

/// The GPU device a front end opened for `auto`, or why there is none.
pub enum Device {
    /// An opened hardware adapter.
    #[cfg(feature = "wgpu")]
    Gpu(Arc<crate::exec::wgsl::gpu::Gpu>),
    /// No usable adapter; the reason becomes the CPU path's fallback reason.
    Absent(String),
}

/// What `auto` chose: the policy and, when it timed both paths and kept the GPU, what it measured (a
/// CPU path it fell back to says why in its backend's fallback reason).
pub struct AutoChoice {
    /// The policy on the chosen path.
    pub policy: Policy,
    /// With [`AutoRule::Faster`] keeping the GPU, the timings that decided it; else `None`.
    pub note: Option<String>,
}

/// The CPU path with `threads` worker threads (`None`: the CPU path's default) and the reason a
/// preferred path was not used: `auto`'s fallback and `Target::Cpu`.
pub(super) fn cpu(model: Arc<NinaModel>, threads: Option<usize>, reason: Option<String>) -> Policy {
    let mut e = CpuExec::new(&model);
    if let Some(n) = threads {
        e = e.with_threads(n);
    }
    if let Some(r) = reason {
        e = e.with_fallback_reason(r);
    }
    Policy::new(model, Box::new(e))
}

/// The rule on `model`, given the front end's device; the CPU path gets `cpu_threads`.
pub async fn choose(
    model: Arc<NinaModel>,
    device: Device,
    cpu_threads: Option<usize>,
    rule: AutoRule,
) -> Result<AutoChoice> {
    let gpu = match device {
        Device::Absent(why) => {
            return Ok(AutoChoice {
                policy: cpu(model, cpu_threads, Some(why)),
                note: None,
            })
        }
        #[cfg(feature = "wgpu")]
        Device::Gpu(g) => g,
    };
    #[cfg(feature = "wgpu")]
    {
        let mut on_gpu = match crate::exec::wgsl::WgslExec::new(&model, gpu).await {
            Ok(e) => Policy::new(model.clone(), Box::new(e)),
            Err(e) => {
                let why = format!("a kernel failed to compile: {}", reason(&e));
                return Ok(AutoChoice {
                    policy: cpu(model, cpu_threads, Some(why)),
                    note: None,
                });
            }
        };
        let AutoRule::Faster { calls, now_ms } = rule else {
            return Ok(AutoChoice {
                policy: on_gpu,
                note: None,
            });
        };
        let mut on_cpu = cpu(model.clone(), cpu_threads, None);
        let g = median_call_ms(&mut on_gpu, calls, now_ms).await?;
        let c = median_call_ms(&mut on_cpu, calls, now_ms).await?;
        let timing = format!(
            "auto timed {calls} warm 8-sample calls of each: WebGPU {g:.3} ms, CPU {c:.3} ms"
        );
        if g <= c {
            Ok(AutoChoice {
                policy: on_gpu,
                note: Some(format!("{timing}; kept WebGPU")),
            })
        } else {
            let why = format!("{timing}; the CPU path was faster");
            Ok(AutoChoice {
                policy: cpu(model, cpu_threads, Some(why)),
                note: None,
            })
        }
    }
    #[cfg(not(feature = "wgpu"))]
    {
        let _ = (gpu, rule);
        unreachable!("a build without wgpu has no Device::Gpu")
    }
}

/// The rule as native front ends take it: the best hardware adapter matching `adapter` (wgpu refuses
/// software ones), blocking until the kernels are built.
pub(crate) fn native(model: Arc<NinaModel>, adapter: Option<&str>) -> Result<Policy> {
    #[cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]
    let device = match crate::exec::wgsl::gpu::shared(adapter, false) {
        Ok(g) => Device::Gpu(g),
        Err(e) => Device::Absent(reason(&e)),
    };
    #[cfg(not(all(feature = "wgpu", not(target_arch = "wasm32"))))]
    let device = {
        let _ = adapter;
        Device::Absent(
            "this build has no blocking GPU path (feature `wgpu` off, or wasm: use the async API)"
                .into(),
        )
    };
    match device {
        Device::Absent(why) => Ok(cpu(model, None, Some(why))),
        #[cfg(feature = "wgpu")]
        d => Ok(pollster::block_on(choose(model, d, None, AutoRule::Hardware))?.policy),
    }
}

/// The median of `calls` warm 8-sample calls (after one untimed call) of `p`, on a constant
/// observation of the width its encoder or embedding takes.
#[cfg(feature = "wgpu")]
async fn median_call_ms(p: &mut Policy, calls: usize, now_ms: fn() -> f64) -> Result<f64> {
    let width = p
        .encoder()
        .map_or(p.config().vlm_dim, |e| e.config.state_dim);
    let obs = vec![0.1f32; width];
    let mut t = Vec::with_capacity(calls);
    for i in 0..calls + 1 {
        let req = Request::sample(&obs[..], 1, 8)
            .with_obs(super::Observation::Either {
                values: obs[..].into(),
                tasks: vec![0].into(),
            })
            .with_noise(Noise::Seed(i as u64));
        let t0 = now_ms();
        p.run_async(req).await?;
        if i > 0 {
            t.push(now_ms() - t0);
        }
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

#[cfg(feature = "wgpu")]
fn reason(e: &crate::error::NinaError) -> String {
    match e {
        crate::error::NinaError::Backend { reason, .. } => reason.clone(),
        other => other.to_string(),
    }
}
