//! Opening a policy: a model file (ours, a reference state_dict with its config, or a baseline that
//! nina-train wrote) or a preset name, on the execution path a backend name asks for. The one loader
//! every front end uses, so `nina sample`, `nina serve`, the browser and Python accept the same files
//! and refuse the same ones with the same words.

use super::{Limits, Policy, PolicyKind};
use crate::error::{NinaError, Result};
use crate::exec::select::{self, BackendChoice};
use crate::io::{self, TensorFile};
use crate::model::NinaModel;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How to open a policy.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// A config.json for a reference state_dict (else the file's own, or one beside it).
    pub config: Option<PathBuf>,
    pub backend: BackendChoice,
    /// Which GPU adapter: a substring of its name or API, or `#N`.
    pub adapter: Option<String>,
    pub limits: Limits,
    /// Seed of a preset's random weights.
    pub seed: u64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            config: None,
            backend: BackendChoice::Auto,
            adapter: None,
            limits: Limits::default(),
            seed: 0,
        }
    }
}

/// A model a front end asked for, before an execution path is chosen.
pub enum Loaded {
    Nina(NinaModel),
    #[cfg(feature = "burn")]
    Baseline(Box<crate::baseline::BaselineFile>),
}

impl Loaded {
    pub fn kind(&self) -> PolicyKind {
        match self {
            Loaded::Nina(_) => PolicyKind::Nina,
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => b.kind.policy_kind(),
        }
    }

    /// The rules a policy of this model applies (so a front end can validate a request before it
    /// starts a device).
    pub fn rules(&self, limits: Limits) -> super::Rules {
        let mut r = match self {
            Loaded::Nina(m) => {
                super::Rules::new(m.config.clone(), m.encoder.clone(), PolicyKind::Nina)
            }
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => {
                super::Rules::new(b.shape.clone(), b.encoder.clone(), b.kind.policy_kind())
            }
        };
        r.limits = limits;
        r
    }

    /// The NinA model; a baseline is refused naming its kind and `what` needs a flow.
    pub fn into_nina(self, what: &str) -> Result<NinaModel> {
        let _ = what;
        match self {
            Loaded::Nina(m) => Ok(m),
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => Err(NinaError::Model {
                file: "model".into(),
                reason: format!(
                    "a `{}` policy (a trained baseline): {what} takes NinA flow models",
                    b.kind.as_str()
                ),
            }),
        }
    }
}

/// `spec` is a model file, or a preset name (`nina-mlp`, `nina-transformer`: the paper's sizes with
/// seeded random weights) when no such file exists.
pub fn load_model_spec(spec: &str, config: Option<&Path>, seed: u64) -> Result<Loaded> {
    let path = Path::new(spec);
    if !path.exists() {
        if let Some(m) = NinaModel::preset(spec, seed) {
            return Ok(Loaded::Nina(m?));
        }
    }
    let f = TensorFile::open(path)?;
    match io::policy_kind(&f)? {
        PolicyKind::Nina => Ok(Loaded::Nina(crate::NinaModel::from_path_file(path, &f, config)?)),
        #[cfg(feature = "burn")]
        _ => Ok(Loaded::Baseline(Box::new(
            crate::baseline::BaselineFile::from_file(&f)?
                .expect("a non-NinA kind is a baseline"),
        ))),
        #[cfg(not(feature = "burn"))]
        other => Err(NinaError::Model {
            file: f.label().to_string(),
            reason: format!(
                "a `{}` policy runs through burn, and this build was compiled without the cargo feature `burn`",
                other.as_str()
            ),
        }),
    }
}

impl Policy {
    /// Opens `spec` (a file or a preset) on the path `opts.backend` names.
    pub fn load(spec: &str, opts: &LoadOptions) -> Result<Policy> {
        let loaded = load_model_spec(spec, opts.config.as_deref(), opts.seed)?;
        let mut p = Self::from_loaded(loaded, opts.backend, opts.adapter.as_deref())?;
        p.set_limits(opts.limits.clone());
        Ok(p)
    }

    /// A loaded model on the path `backend` names.
    pub fn from_loaded(
        loaded: Loaded,
        backend: BackendChoice,
        adapter: Option<&str>,
    ) -> Result<Policy> {
        match loaded {
            Loaded::Nina(m) => Self::open(m, backend, adapter),
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => {
                let exec = b.executor_for(backend, adapter)?;
                let kind = b.kind.policy_kind();
                let info = super::info::PolicyInfo::of_baseline(&b);
                let rules = super::Rules::new(b.shape.clone(), b.encoder.clone(), kind);
                Ok(Self::assemble(rules, exec, None, info))
            }
        }
    }

    /// A NinA model on the path `backend` names (`auto`: a hardware GPU adapter through the fused
    /// kernels if there is one, else the CPU path with the reason).
    pub fn open(
        model: impl Into<Arc<NinaModel>>,
        backend: BackendChoice,
        adapter: Option<&str>,
    ) -> Result<Policy> {
        let model = model.into();
        let exec = select::build(&model, backend, adapter)?;
        Ok(Self::new(model, exec))
    }

    /// A NinA model on the CPU path with `threads` worker threads (the browser's fallback: one), and
    /// the reason a preferred path was not used.
    pub fn on_cpu(model: NinaModel, threads: usize, fallback_reason: Option<String>) -> Policy {
        let mut e = crate::exec::cpu::CpuExec::new(&model).with_threads(threads);
        if let Some(r) = fallback_reason {
            e = e.with_fallback_reason(r);
        }
        Self::new(Arc::new(model), Box::new(e))
    }

    /// A NinA model on the fused WGSL kernels of an opened device (the browser's WebGPU path: the
    /// pipelines compile and run once here, awaited).
    #[cfg(feature = "wgpu")]
    pub async fn on_gpu(model: NinaModel, gpu: Arc<crate::exec::wgsl::gpu::Gpu>) -> Result<Policy> {
        let e = crate::exec::wgsl::WgslExec::new(&model, gpu).await?;
        Ok(Self::new(Arc::new(model), Box::new(e)))
    }
}

/// Bytes of a model file (the browser's path: no file system), our format with the config embedded.
pub fn model_from_bytes(label: &str, bytes: Vec<u8>) -> Result<NinaModel> {
    let f = TensorFile::from_bytes(label, bytes)?;
    match io::policy_kind(&f)? {
        PolicyKind::Nina => crate::NinaModel::from_file(&f, None),
        other => Err(NinaError::Model {
            file: label.to_string(),
            reason: format!(
                "a `{}` policy is not supported here (only NinA flows run in this build)",
                other.as_str()
            ),
        }),
    }
}
