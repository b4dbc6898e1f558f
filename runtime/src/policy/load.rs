//! Opening a policy, in two steps every front end takes: a model file (ours, a reference state_dict
//! with its config, or a baseline that nina-train wrote) or a preset name, as a path
//! ([`Loaded::open`]) or as bytes ([`Loaded::from_bytes`]: the browser has no file system), becomes a
//! [`Loaded`] model; then [`Policy::on`] puts it on the execution path a [`Target`] names
//! ([`Policy::on_device`] on a GPU device a page or window already opened). So `nina sample`, `nina
//! serve`, the browser and Python accept the same files and refuse the same ones with the same words.

use super::{Policy, PolicyKind};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::select::{self, BackendChoice};
use crate::io::{self, TensorFile};
use crate::model::NinaModel;
use std::path::Path;
use std::sync::Arc;

/// A model a front end asked for, before an execution path is chosen (step one).
pub enum Loaded {
    /// A NinA flow (from our format, a reference state_dict or a preset).
    Nina(Arc<NinaModel>),
    /// A trained comparison baseline (FLOWER or the MSE head) that nina-train wrote.
    #[cfg(feature = "burn")]
    Baseline(Arc<crate::baseline::BaselineFile>),
}

/// Where a loaded model runs (step two).
#[derive(Clone, Debug)]
pub enum Target {
    /// A backend by name (`auto`: a hardware GPU adapter through the fused kernels if there is one,
    /// else the CPU path with the reason), on the adapter `adapter` names (a substring of its name or
    /// API, or `#N`).
    Backend {
        /// The backend asked for (`auto` or an explicit path).
        backend: BackendChoice,
        /// Which adapter to use for a GPU path; `None` for the best one.
        adapter: Option<String>,
    },
    /// The CPU path with `threads` worker threads (the browser's: one), and the reason a preferred
    /// path was not used.
    Cpu {
        /// Worker threads (0 counts as 1).
        threads: usize,
        /// Why the CPU path was chosen over a preferred one, reported in the backend info.
        fallback_reason: Option<String>,
    },
}

impl From<BackendChoice> for Target {
    fn from(backend: BackendChoice) -> Self {
        Target::Backend {
            backend,
            adapter: None,
        }
    }
}

impl From<NinaModel> for Loaded {
    fn from(m: NinaModel) -> Self {
        Loaded::Nina(Arc::new(m))
    }
}

impl From<Arc<NinaModel>> for Loaded {
    fn from(m: Arc<NinaModel>) -> Self {
        Loaded::Nina(m)
    }
}

impl Loaded {
    /// `spec` is a model file, or a preset name (`nina-mlp`, `nina-transformer`: the paper's sizes
    /// with `seed`'s random weights) when no such file exists. `config`: a config.json for a reference
    /// state_dict (else the file's own, or one beside it).
    pub fn open(spec: &str, config: Option<&Path>, seed: u64) -> Result<Loaded> {
        let path = Path::new(spec);
        if !path.exists() {
            if let Some(m) = NinaModel::preset(spec, seed) {
                return Ok(m?.into());
            }
        }
        let f = TensorFile::open(path)?;
        match io::policy_kind(&f)? {
            PolicyKind::Nina => Ok(NinaModel::from_path_file(path, &f, config)?.into()),
            _ => Self::baseline(&f),
        }
    }

    /// The bytes of a model file labelled `label` in messages; `config` for a reference state_dict
    /// (else the embedded one).
    pub fn from_bytes(label: &str, bytes: Vec<u8>, config: Option<FlowConfig>) -> Result<Loaded> {
        let f = TensorFile::from_bytes(label, bytes)?;
        match io::policy_kind(&f)? {
            PolicyKind::Nina => Ok(NinaModel::from_file(&f, config)?.into()),
            _ => Self::baseline(&f),
        }
    }

    #[cfg(feature = "burn")]
    fn baseline(f: &TensorFile) -> Result<Loaded> {
        Ok(Loaded::Baseline(Arc::new(
            crate::baseline::BaselineFile::from_file(f)?.expect("a non-NinA kind is a baseline"),
        )))
    }

    #[cfg(not(feature = "burn"))]
    fn baseline(f: &TensorFile) -> Result<Loaded> {
        Err(NinaError::Model {
            file: f.label().to_string(),
            reason: format!(
                "a `{}` policy runs through burn, and this build was compiled without the cargo feature `burn`",
                io::policy_kind(f)?.as_str()
            ),
        })
    }

    /// What kind of policy the loaded model is.
    pub fn kind(&self) -> PolicyKind {
        match self {
            Loaded::Nina(_) => PolicyKind::Nina,
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => b.kind.policy_kind(),
        }
    }

    /// The rules a policy of this model applies (so a front end can validate a request before it
    /// starts a device).
    pub fn rules(&self, limits: super::Limits) -> super::Rules {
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
            Loaded::Nina(m) => Ok(Arc::try_unwrap(m).unwrap_or_else(|m| (*m).clone())),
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

impl Policy {
    /// A loaded model on the path `target` names.
    pub fn on(loaded: impl Into<Loaded>, target: impl Into<Target>) -> Result<Policy> {
        let target = target.into();
        match loaded.into() {
            Loaded::Nina(model) => match target {
                Target::Backend {
                    backend: BackendChoice::Auto,
                    adapter,
                } => super::auto::native(model, adapter.as_deref()),
                Target::Backend {
                    backend: BackendChoice::Path(path),
                    adapter,
                } => {
                    let exec = select::build(&model, path, adapter.as_deref())?;
                    Ok(Self::new(model, exec))
                }
                Target::Cpu {
                    threads,
                    fallback_reason,
                } => Ok(super::auto::cpu(model, Some(threads), fallback_reason)),
            },
            #[cfg(feature = "burn")]
            Loaded::Baseline(b) => {
                let exec = match target {
                    Target::Backend { backend, adapter } => {
                        b.executor_for(backend, adapter.as_deref())?
                    }
                    Target::Cpu { .. } => {
                        return Err(NinaError::backend(
                            "cpu".to_string(),
                            format!(
                                "a `{}` policy (a trained baseline) takes a backend by name, not the CPU path with a thread count",
                                b.kind.as_str()
                            ),
                        ))
                    }
                };
                let kind = b.kind.policy_kind();
                let info = super::info::PolicyInfo::of_baseline(&b);
                let rules = super::Rules::new(b.shape.clone(), b.encoder.clone(), kind);
                Ok(Self::assemble(rules, exec, None, info))
            }
        }
    }

    /// A NinA model on the fused WGSL kernels of a device already opened (the browser's WebGPU path:
    /// the pipelines compile and run once here, awaited).
    #[cfg(feature = "wgpu")]
    pub async fn on_device(
        loaded: impl Into<Loaded>,
        gpu: Arc<crate::exec::wgsl::gpu::Gpu>,
    ) -> Result<Policy> {
        let model = Arc::new(loaded.into().into_nina("a GPU device")?);
        let e = crate::exec::wgsl::WgslExec::new(&model, gpu).await?;
        Ok(Self::new(model, Box::new(e)))
    }
}
