//! Choosing an execution path by name: the one backend-name parser (`--backend` on every `nina`
//! command, the server, the browser's `load(bytes, backend)` and the Python `backend=`).

use super::cpu::CpuExec;
use super::{Executor, PathKind};
use crate::error::{NinaError, Result};
use crate::model::NinaModel;
use std::fmt;
use std::str::FromStr;

/// What the user asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    /// A GPU adapter through the fused WGSL kernels if there is one, else the CPU path (with the reason).
    Auto,
    Path(PathKind),
}

impl FromStr for BackendChoice {
    type Err = NinaError;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "auto" => BackendChoice::Auto,
            "cpu" => BackendChoice::Path(PathKind::Cpu),
            // `webgpu` is the browser's word for the same fused kernels.
            "wgpu" | "wgsl" | "webgpu" => BackendChoice::Path(PathKind::Wgsl),
            "burn-ndarray" | "ndarray" => BackendChoice::Path(PathKind::BurnNdarray),
            "burn-wgpu" => BackendChoice::Path(PathKind::BurnWgpu),
            other => {
                return Err(NinaError::config(
                    "backend",
                    format!("unknown backend `{other}` (expected auto, cpu, wgpu, burn-ndarray or burn-wgpu)"),
                ))
            }
        })
    }
}

impl fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BackendChoice::Auto => f.write_str("auto"),
            BackendChoice::Path(p) => f.write_str(match p {
                PathKind::Wgsl => "wgpu",
                other => other.as_str(),
            }),
        }
    }
}

/// Builds the executor for `choice` on the adapter matching `adapter` (a name substring or `#N`).
/// Explicit GPU choices fail with the adapter error; `auto` falls back to the CPU path and records why.
pub fn build(
    model: &NinaModel,
    choice: BackendChoice,
    adapter: Option<&str>,
) -> Result<Box<dyn Executor>> {
    #[cfg(not(all(feature = "wgpu", not(target_arch = "wasm32"))))]
    let _ = adapter;
    match choice {
        BackendChoice::Path(PathKind::Cpu) => Ok(Box::new(CpuExec::new(model))),
        #[cfg(feature = "burn")]
        BackendChoice::Path(PathKind::BurnNdarray) => {
            Ok(Box::new(super::burn::BurnExec::ndarray(model)))
        }
        #[cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]
        BackendChoice::Path(PathKind::Wgsl) => Ok(Box::new(super::wgsl::WgslExec::new_blocking(
            model, adapter,
        )?)),
        #[cfg(all(feature = "burn", feature = "wgpu", not(target_arch = "wasm32")))]
        BackendChoice::Path(PathKind::BurnWgpu) => {
            Ok(Box::new(super::burn::BurnExec::wgpu(model, adapter)?))
        }
        #[cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]
        BackendChoice::Auto => {
            // A hardware adapter through the fused kernels; otherwise the CPU path, saying why.
            let gpu = match super::wgsl::gpu::shared(adapter, false) {
                Ok(g) => g,
                Err(e) => {
                    return Ok(Box::new(
                        CpuExec::new(model).with_fallback_reason(reason(&e)),
                    ))
                }
            };
            match pollster::block_on(super::wgsl::WgslExec::new(model, gpu)) {
                Ok(e) => Ok(Box::new(e)),
                Err(e) => Ok(Box::new(
                    CpuExec::new(model).with_fallback_reason(reason(&e)),
                )),
            }
        }
        #[cfg(not(all(feature = "wgpu", not(target_arch = "wasm32"))))]
        BackendChoice::Auto => Ok(Box::new(CpuExec::new(model).with_fallback_reason(
            "this build has no blocking GPU path (feature `wgpu` off, or wasm: use the async API)",
        ))),
        #[allow(unreachable_patterns)]
        BackendChoice::Path(p) => Err(NinaError::backend(
            p.as_str(),
            "not compiled into this build",
        )),
    }
}

#[cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]
fn reason(e: &NinaError) -> String {
    match e {
        NinaError::Backend { reason, .. } => reason.clone(),
        other => other.to_string(),
    }
}
