//! Trained comparison policies as executors, so that `nina serve` and the benchmarks run them exactly
//! like a NinA model. nina-train writes them in our container with `nina.kind` = `flower` (the
//! diffusion baseline: FLOWER's action expert with the observation encoder's output as its one context
//! token) or `mse` (a regression head: Linear, GELU, Linear, GELU, Linear on the encoder output, one
//! deterministic chunk). Their `nina.arch` metadata gives the chunk shape.
//!
//! Neither has an exact likelihood: `forward` is an error naming the kind, and the inverse returns NaN
//! in place of log p. FLOWER's inverse takes the caller's noise as the initial state of its 4 Euler
//! steps (so seeds and explicit noise mean the same as for NinA); the MSE head ignores the noise.

use super::{FlowerConfig, FlowerRunner, FlowerWeights};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::select::BackendChoice;
use crate::exec::{assert_prepared, BackendInfo, Executor, ForwardOut, InverseOut, PathKind};
use crate::io::names::meta;
use crate::io::TensorFile;
use crate::model::encoder::{EncoderConfig, ObsEncoder};
use crate::model::Linear;
use crate::policy::PolicyKind;
use burn::backend::NdArray;
use burn::prelude::Backend;
use std::path::Path;

/// Metadata key naming the policy kind (absent or `nina` for NinA models).
pub const KIND: &str = meta::KIND;

/// Which comparison baseline a file holds (`nina.kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BaselineKind {
    /// FLOWER's diffusion action expert, sampled with Euler steps from the caller's noise.
    Flower,
    /// The MSE regression head: one deterministic chunk, noise ignored.
    Mse,
}

impl BaselineKind {
    /// The kind's `nina.kind` value (`"flower"` or `"mse"`).
    pub fn as_str(self) -> &'static str {
        self.policy_kind().as_str()
    }

    /// The same kind as a [`PolicyKind`].
    pub fn policy_kind(self) -> PolicyKind {
        match self {
            BaselineKind::Flower => PolicyKind::Flower,
            BaselineKind::Mse => PolicyKind::Mse,
        }
    }
}

enum Weights {
    Flower(FlowerWeights),
    Mse([Linear; 3]),
}

/// A trained baseline file, loaded on the host.
pub struct BaselineFile {
    /// FLOWER or the MSE head.
    pub kind: BaselineKind,
    /// The chunk shape and conditioning width (the flow fields are unused).
    pub shape: FlowConfig,
    /// The observation encoder in front of the head (`nina.encoder`), if the file has one.
    pub encoder: Option<ObsEncoder>,
    /// The `nina.model_card` JSON, if any.
    pub model_card: Option<serde_json::Value>,
    /// The raw `nina.action_stats` JSON, if any.
    pub action_stats: Option<serde_json::Value>,
    weights: Weights,
}

/// The policy kind stored in an open file: `None` for NinA models.
pub fn kind(f: &TensorFile) -> Result<Option<BaselineKind>> {
    Ok(match crate::io::policy_kind(f)? {
        PolicyKind::Nina => None,
        PolicyKind::Flower => Some(BaselineKind::Flower),
        PolicyKind::Mse => Some(BaselineKind::Mse),
    })
}

fn json_field<T: serde::de::DeserializeOwned>(f: &TensorFile, key: &str) -> Result<Option<T>> {
    f.metadata()
        .get(key)
        .map(|s| {
            serde_json::from_str(s).map_err(|e| NinaError::Model {
                file: f.label().to_string(),
                reason: format!("metadata `{key}`: {e}"),
            })
        })
        .transpose()
}

impl BaselineFile {
    /// Loads `path` if it holds a baseline; `Ok(None)` for a NinA model.
    pub fn open(path: &Path) -> Result<Option<Self>> {
        let f = TensorFile::open(path)?;
        Self::from_file(&f)
    }

    /// [`BaselineFile::open`] for an already opened file: `Ok(None)` for a NinA model; missing or
    /// inconsistent `nina.arch` / `nina.flower_config` metadata is a [`NinaError::Model`].
    pub fn from_file(f: &TensorFile) -> Result<Option<Self>> {
        let Some(kind) = kind(f)? else {
            return Ok(None);
        };
        let bad = |reason: String| NinaError::Model {
            file: f.label().to_string(),
            reason,
        };
        let arch: serde_json::Value = json_field(f, "nina.arch")?
            .ok_or_else(|| bad(format!("a `{}` policy without `nina.arch`", kind.as_str())))?;
        let dim = |k: &str| -> Result<usize> {
            arch.get(k)
                .and_then(|v| v.as_u64())
                .filter(|&v| v > 0)
                .map(|v| v as usize)
                .ok_or_else(|| bad(format!("`nina.arch` has no positive `{k}`")))
        };
        let (t, d, v) = (dim("horizon")?, dim("action_dim")?, dim("vlm_dim")?);
        let shape = FlowConfig {
            act_window_size: t,
            action_dim: d,
            vlm_dim: v,
            ..FlowConfig::nina_mlp()
        };
        // The same bounds as a NinA config, named as `nina.arch` names them.
        shape.check_bounds().map_err(|e| {
            bad(format!(
                "`nina.arch`: {}",
                e.to_string().replace("act_window_size", "horizon")
            ))
        })?;
        let encoder = match json_field::<EncoderConfig>(f, meta::ENCODER)? {
            Some(ec) => Some(ObsEncoder::load(f, ec, v)?),
            None => None,
        };
        let weights = match kind {
            BaselineKind::Flower => {
                let cfg: FlowerConfig = json_field(f, "nina.flower_config")?
                    .ok_or_else(|| bad("a `flower` policy without `nina.flower_config`".into()))?;
                if (
                    cfg.act_window_size,
                    cfg.action_dim,
                    cfg.vlm_dim,
                    cfg.context_len,
                ) != (t, d, v, 1)
                {
                    return Err(bad(format!(
                        "`nina.flower_config` (T {}, D {}, vlm {}, context {}) disagrees with `nina.arch` (T {t}, D {d}, vlm {v}, context 1)",
                        cfg.act_window_size, cfg.action_dim, cfg.vlm_dim, cfg.context_len
                    )));
                }
                Weights::Flower(FlowerWeights::load(f, cfg)?)
            }
            BaselineKind::Mse => {
                let hidden = f
                    .shape("mse.net.0.weight")
                    .and_then(|s| s.first().copied())
                    .ok_or_else(|| bad("missing tensor `mse.net.0.weight`".into()))?;
                Weights::Mse([
                    Linear::load(f, "mse.net.0", hidden, v, true)?,
                    Linear::load(f, "mse.net.2", hidden, hidden, true)?,
                    Linear::load(f, "mse.net.4", t * d, hidden, true)?,
                ])
            }
        };
        Ok(Some(BaselineFile {
            kind,
            shape,
            encoder,
            model_card: json_field(f, meta::MODEL_CARD)?,
            action_stats: json_field(f, meta::ACTION_STATS)?,
            weights,
        }))
    }

    /// FLOWER on weights held in memory (the paper-size presets `nina bench` times, `FlowerWeights::
    /// random`): its observation is the context's `context_len` tokens of `vlm_dim` features, so a
    /// policy's h is `context_len * vlm_dim` values per observation (a trained file's context is one
    /// token).
    pub fn flower(weights: FlowerWeights) -> Result<Self> {
        let c = &weights.config;
        c.validate()?;
        let shape = FlowConfig {
            act_window_size: c.act_window_size,
            action_dim: c.action_dim,
            vlm_dim: c.context_len.saturating_mul(c.vlm_dim),
            ..FlowConfig::nina_mlp()
        };
        Ok(BaselineFile {
            kind: BaselineKind::Flower,
            shape,
            encoder: None,
            model_card: None,
            action_stats: None,
            weights: Weights::Flower(weights),
        })
    }

    /// Parameters of the action head (without the encoder).
    pub fn head_params(&self) -> usize {
        match &self.weights {
            Weights::Flower(w) => w.n_params(),
            Weights::Mse(l) => l.iter().map(Linear::n_params).sum(),
        }
    }

    /// Parameters of the observation encoder (0 without one).
    pub fn encoder_params(&self) -> usize {
        self.encoder.as_ref().map_or(0, ObsEncoder::n_params)
    }

    /// The executor for `backend` (`auto`, `cpu`, `burn-ndarray`, `burn-wgpu`), parsed by the one
    /// backend-name parser ([`BackendChoice`]).
    pub fn executor(&self, backend: &str, adapter: Option<&str>) -> Result<Box<dyn Executor>> {
        self.executor_for(backend.parse()?, adapter)
    }

    /// The MSE head is a few matrix-vector products and always runs in plain Rust on the CPU; FLOWER
    /// runs op by op through burn, on burn-wgpu for `burn-wgpu` (or `auto` with a hardware adapter),
    /// else burn-ndarray.
    pub fn executor_for(
        &self,
        choice: BackendChoice,
        adapter: Option<&str>,
    ) -> Result<Box<dyn Executor>> {
        let bad_backend = |why: &str| NinaError::backend(choice.to_string(), why.to_string());
        match &self.weights {
            Weights::Mse(l) => {
                let mut info = BackendInfo::cpu();
                match choice {
                    BackendChoice::Path(PathKind::Cpu) => {}
                    BackendChoice::Auto => {
                        info.fallback_reason = Some(
                            "the MSE head runs on the CPU path only (three small Linear layers)"
                                .into(),
                        )
                    }
                    _ => {
                        return Err(bad_backend(
                            "the MSE head runs on the CPU path only: use --backend cpu or auto",
                        ))
                    }
                }
                Ok(Box::new(MseExec {
                    layers: l.clone(),
                    shape: self.shape.clone(),
                    info,
                }))
            }
            Weights::Flower(w) => {
                let ndarray = |reason: Option<String>| -> Result<Box<dyn Executor>> {
                    Ok(Box::new(FlowerExec {
                        runner: FlowerRunner::<NdArray>::new(w, Default::default())?,
                        context: w.config.context_len,
                        shape: self.shape.clone(),
                        info: BackendInfo {
                            path: PathKind::BurnNdarray,
                            adapter: None,
                            fallback_reason: reason,
                        },
                    }))
                };
                match choice {
                    BackendChoice::Path(PathKind::BurnNdarray) => ndarray(None),
                    BackendChoice::Path(PathKind::Cpu) => ndarray(Some(
                        "FLOWER has no hand-written CPU path; it runs op by op on burn-ndarray"
                            .into(),
                    )),
                    #[cfg(feature = "wgpu")]
                    BackendChoice::Path(PathKind::BurnWgpu) => self.flower_wgpu(w, adapter, true),
                    #[cfg(feature = "wgpu")]
                    BackendChoice::Auto => match self.flower_wgpu(w, adapter, false) {
                        Ok(e) => Ok(e),
                        Err(e) => {
                            ndarray(Some(format!("no hardware GPU adapter for burn-wgpu: {e}")))
                        }
                    },
                    #[cfg(not(feature = "wgpu"))]
                    BackendChoice::Auto => ndarray(Some("this build has no wgpu".into())),
                    _ => {
                        let _ = adapter;
                        Err(bad_backend(
                            "FLOWER runs through burn: use --backend auto, burn-ndarray or burn-wgpu",
                        ))
                    }
                }
            }
        }
    }

    #[cfg(feature = "wgpu")]
    fn flower_wgpu(
        &self,
        w: &FlowerWeights,
        adapter: Option<&str>,
        allow_software: bool,
    ) -> Result<Box<dyn Executor>> {
        let gpu = crate::exec::wgsl::gpu::shared(adapter, allow_software)?;
        Ok(Box::new(FlowerExec {
            runner: FlowerRunner::<burn::backend::Wgpu>::new(w, gpu.burn_device())?,
            context: w.config.context_len,
            shape: self.shape.clone(),
            info: BackendInfo {
                path: PathKind::BurnWgpu,
                adapter: Some(gpu.info.clone()),
                fallback_reason: None,
            },
        }))
    }
}

fn no_density(kind: BaselineKind) -> NinaError {
    NinaError::backend(
        kind.as_str(),
        format!(
            "a `{}` policy has no exact log-likelihood (only NinA flows do)",
            kind.as_str()
        ),
    )
}

struct FlowerExec<B: Backend> {
    runner: FlowerRunner<B>,
    /// Context tokens per observation (h is `context * vlm_dim` features).
    context: usize,
    shape: FlowConfig,
    info: BackendInfo,
}

impl<B: Backend> Executor for FlowerExec<B>
where
    B::Device: Send,
{
    fn info(&self) -> &BackendInfo {
        &self.info
    }
    fn config(&self) -> &FlowConfig {
        &self.shape
    }
    fn inverse(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut> {
        assert_prepared(&self.shape, h, n_obs, "z", z, n_samples);
        let actions = self.runner.sample(h, n_obs, self.context, z, n_samples)?;
        Ok(InverseOut {
            actions,
            log_prob: vec![f32::NAN; n_obs * n_samples],
        })
    }
    fn forward(&mut self, _: &[f32], _: usize, _: &[f32], _: usize) -> Result<ForwardOut> {
        Err(no_density(BaselineKind::Flower))
    }
}

struct MseExec {
    layers: [Linear; 3],
    shape: FlowConfig,
    info: BackendInfo,
}

impl Executor for MseExec {
    fn info(&self) -> &BackendInfo {
        &self.info
    }
    fn config(&self) -> &FlowConfig {
        &self.shape
    }
    fn inverse(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut> {
        assert_prepared(&self.shape, h, n_obs, "z", z, n_samples);
        let v = self.shape.vlm_dim;
        let mut actions = Vec::with_capacity(z.len());
        for o in 0..n_obs {
            let x = Linear::apply_mlp(&self.layers, &h[o * v..(o + 1) * v]);
            for _ in 0..n_samples {
                actions.extend_from_slice(&x);
            }
        }
        Ok(InverseOut {
            actions,
            log_prob: vec![f32::NAN; n_obs * n_samples],
        })
    }
    fn forward(&mut self, _: &[f32], _: usize, _: &[f32], _: usize) -> Result<ForwardOut> {
        Err(no_density(BaselineKind::Mse))
    }
}
