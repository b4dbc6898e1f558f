//! Shared CLI plumbing: every command opens its model through the runtime's policy layer (one loader,
//! one backend-name parser, one set of limits for every front end).

use anyhow::{Context, Result};
use nina_runtime::policy::{BackendChoice, Loaded, Policy, Target};
use nina_runtime::NinaModel;
use std::path::{Path, PathBuf};

/// `--model` and `--config`, as every command that opens one model by flag names them (flattened into
/// `sample`, `infer`, `serve`, `convert`).
#[derive(clap::Args)]
pub struct ModelFlags {
    /// Model file (ours, a reference state_dict, or a nina-train baseline), or a preset name
    /// (nina-mlp, nina-transformer: the paper's sizes with seeded random weights).
    #[arg(long)]
    pub model: String,
    /// config.json for a reference state_dict without an embedded config.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl ModelFlags {
    /// The model, before a backend is chosen.
    pub fn loaded(&self) -> Result<Loaded> {
        loaded(&self.model, self.config.as_deref(), 0)
    }
}

/// `--backend` and `--adapter`, as every command that runs a model names them (flattened into
/// `sample`, `infer`, `serve`, `view`).
#[derive(clap::Args)]
pub struct BackendFlags {
    /// Execution path: auto (a hardware GPU's fused kernels if there is one, else the CPU path), cpu,
    /// wgpu, burn-ndarray, burn-wgpu.
    #[arg(long, default_value = "auto")]
    pub backend: String,
    /// Which GPU adapter (a substring of its name or API, or `#N` from `nina adapters`).
    #[arg(long)]
    pub adapter: Option<String>,
}

/// The policy the flags ask for: `--backend` parsed before any file is read, then the model opened on
/// it (`infer` and `serve`).
pub fn policy_of(m: &ModelFlags, run: &BackendFlags) -> Result<Policy> {
    let backend = run.choice()?;
    policy(
        &m.model,
        m.config.as_deref(),
        backend,
        run.adapter.as_deref(),
    )
}

impl BackendFlags {
    /// `--backend` parsed, before anything is read, so a typo costs nothing.
    pub fn choice(&self) -> Result<BackendChoice> {
        backend(&self.backend)
    }
}

/// Parses `--backend` before anything is read, so a typo costs nothing.
pub fn backend(name: &str) -> Result<BackendChoice> {
    Ok(name.parse()?)
}

/// `--model` as a file or a preset (`nina-mlp`, `nina-transformer`: seeded random weights), before a
/// backend is chosen.
pub fn loaded(spec: &str, config: Option<&Path>, seed: u64) -> Result<Loaded> {
    Loaded::open(spec, config, seed)
        .with_context(|| format!("loading model {spec}"))
        .map_err(hint)
}

/// A NinA model (a baseline file is refused naming its kind).
pub fn model(spec: &str, config: Option<&Path>, seed: u64) -> Result<NinaModel> {
    Ok(loaded(spec, config, seed)?
        .into_nina("this command")
        .with_context(|| format!("loading model {spec}"))?)
}

/// The policy for `--model` on `--backend`.
pub fn policy(
    spec: &str,
    config: Option<&Path>,
    backend: BackendChoice,
    adapter: Option<&str>,
) -> Result<Policy> {
    start(loaded(spec, config, 0)?, backend, adapter)
}

/// A loaded model on `--backend`.
pub fn start(l: Loaded, backend: BackendChoice, adapter: Option<&str>) -> Result<Policy> {
    let target = Target::Backend {
        backend,
        adapter: adapter.map(str::to_string),
    };
    Policy::on(l, target)
        .with_context(|| format!("starting backend {backend}"))
        .map_err(hint)
}

/// Adds how to get what a lean build lacks.
fn hint(e: anyhow::Error) -> anyhow::Error {
    let text = format!("{e:#}");
    if text.contains("without the cargo feature `burn`")
        || text.contains("not compiled into this build")
    {
        anyhow::anyhow!("{text}; build the nina that has it with `cargo build --release -p nina-cli --features burn`")
    } else {
        e
    }
}
