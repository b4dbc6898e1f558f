//! Shared CLI plumbing: loading a model (a file, or a named preset with seeded random weights) and
//! choosing the execution path.

use anyhow::{Context, Result};
use nina_runtime::exec::select::{self, BackendChoice};
use nina_runtime::{io, Executor, FlowConfig, NinaModel};
use std::path::{Path, PathBuf};

/// `--model` accepts a file or one of the presets `nina-mlp`, `nina-transformer` (seeded random weights).
pub fn model(spec: &str, config: Option<&Path>, seed: u64) -> Result<NinaModel> {
    let path = PathBuf::from(spec);
    if !path.exists() {
        if let Some(cfg) = FlowConfig::preset(spec) {
            let mut m = NinaModel::random(cfg, seed)?;
            m.meta.source = Some(format!(
                "preset {spec}, seeded random weights (seed {seed})"
            ));
            return Ok(m);
        }
    }
    io::load_model(&path, config).with_context(|| format!("loading model {spec}"))
}

pub fn executor(
    model: &NinaModel,
    backend: &str,
    adapter: Option<&str>,
) -> Result<Box<dyn Executor>> {
    let choice: BackendChoice = backend.parse()?;
    let exec = select::build(model, choice, adapter)
        .with_context(|| format!("starting backend {choice}"))?;
    Ok(exec)
}
