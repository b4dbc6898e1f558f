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
    /// Exactly this path; failing to build it is an error, not a fallback.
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

/// Builds the executor for an explicit path on the adapter matching `adapter` (a name substring or
/// `#N`); a GPU path fails with the adapter error. `auto` is the policy layer's rule
/// (`policy::auto`), which comes here only for the paths it settles on.
pub fn build(
    model: &NinaModel,
    path: PathKind,
    adapter: Option<&str>,
) -> Result<Box<dyn Executor>> {
    #[cfg(not(all(feature = "wgpu", not(target_arch = "wasm32"))))]
    let _ = adapter;
    match path {
        PathKind::Cpu => Ok(Box::new(CpuExec::new(model))),
        #[cfg(feature = "burn")]
        PathKind::BurnNdarray => Ok(Box::new(super::burn::BurnExec::ndarray(model))),
        #[cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]
        PathKind::Wgsl => Ok(Box::new(super::wgsl::WgslExec::new_blocking(
            model, adapter,
        )?)),
        #[cfg(all(feature = "burn", feature = "wgpu", not(target_arch = "wasm32")))]
        PathKind::BurnWgpu => Ok(Box::new(super::burn::BurnExec::wgpu(model, adapter)?)),
        #[allow(unreachable_patterns)]
        p => Err(NinaError::backend(
            p.as_str(),
            "not compiled into this build",
        )),
    }
}
