use anyhow::{bail, Context, Result};
use nina_runtime::io::{tensors, OutTensor, TensorFile};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Model file, or a preset name.
    #[arg(long)]
    model: String,
    /// config.json for a reference state_dict without embedded config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// safetensors with `h` [B, vlm_dim], `z` [B, T, D] and `actions` [B, T, D] (either of the last
    /// two may be absent).
    #[arg(long)]
    input: PathBuf,
    /// Output safetensors: `sample` (inverse of z, unclamped), `latent`, `log_prob` (of `actions`).
    #[arg(long)]
    output: PathBuf,
    /// Execution path: auto, cpu, wgpu, burn-ndarray, burn-wgpu.
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Which GPU adapter (a substring of its name or API, or `#N` from `nina adapters`).
    #[arg(long)]
    adapter: Option<String>,
}

pub fn run(a: Args) -> Result<()> {
    // Reject a bad --backend before any file is read.
    let _: nina_runtime::exec::select::BackendChoice = a.backend.parse()?;
    let model = crate::load::model(&a.model, a.config.as_deref(), 0)?;
    let cfg = model.config.clone();
    let vectors = TensorFile::open(&a.input)?;
    let b = match vectors.shape("h") {
        Some(s) if s.len() == 2 => s[0],
        Some(s) => bail!(
            "{}: tensor `h` has shape {s:?}, expected [B, {}]",
            a.input.display(),
            cfg.vlm_dim
        ),
        None => bail!("{}: missing tensor `h`", a.input.display()),
    };
    let h = vectors.f32("h", &[b, cfg.vlm_dim])?;
    let chunk = [b, cfg.act_window_size, cfg.action_dim];
    let z = vectors
        .contains("z")
        .then(|| vectors.f32("z", &chunk))
        .transpose()?;
    let actions = vectors
        .contains("actions")
        .then(|| vectors.f32("actions", &chunk))
        .transpose()?;
    if z.is_none() && actions.is_none() {
        bail!(
            "{}: neither `z` nor `actions` present; nothing to compute",
            a.input.display()
        );
    }
    let t0 = Instant::now();
    let mut exec = crate::load::executor(&model, &a.backend, a.adapter.as_deref())?;
    let setup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let info = exec.info().clone();
    let mut out: Vec<(String, OutTensor)> = Vec::new();
    let t1 = Instant::now();
    if let Some(z) = &z {
        let inv = exec
            .inverse(&h, b, z, 1)
            .context("inverse (sampling) pass")?;
        out.push(("sample".into(), OutTensor::f32(&chunk, &inv.actions)));
    }
    if let Some(x) = &actions {
        let fwd = exec
            .forward(&h, b, x, 1)
            .context("forward (density) pass")?;
        out.push(("latent".into(), OutTensor::f32(&chunk, &fwd.latent)));
        out.push(("log_prob".into(), OutTensor::f32(&[b], &fwd.log_prob)));
    }
    let run_ms = t1.elapsed().as_secs_f64() * 1e3;
    let mut md = HashMap::new();
    md.insert("nina.backend".to_string(), info.to_string());
    md.insert("nina.path".to_string(), info.path.as_str().to_string());
    md.insert("nina.adapter".to_string(), info.adapter_name());
    tensors::write_file(&a.output, &tensors::serialize(&out, md)?)?;
    eprintln!("backend: {info}");
    eprintln!(
        "{} observations: setup {setup_ms:.1} ms, run {run_ms:.2} ms; wrote {}",
        b,
        a.output.display()
    );
    Ok(())
}
