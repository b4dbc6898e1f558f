use anyhow::{bail, Context, Result};
use nina_runtime::io::{tensors, OutTensor, TensorFile};
use nina_runtime::policy::{InputNames, Noise, Request};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    m: crate::load::ModelFlags,
    /// safetensors with `h` [B, vlm_dim], `z` [B, T, D] and `actions` [B, T, D] (either of the last
    /// two may be absent).
    #[arg(long)]
    input: PathBuf,
    /// Output safetensors: `sample` (inverse of z, unclamped), `latent`, `log_prob` (of `actions`).
    #[arg(long)]
    output: PathBuf,
    #[command(flatten)]
    run: crate::load::BackendFlags,
}

/// How `nina infer`'s errors name the tensors of its input file.
const NAMES: InputNames = InputNames {
    h: "h (in --input)",
    obs: "h (in --input)",
    task: "task",
    batch: "h (in --input)",
    samples: "samples",
    temperature: "temperature",
    noise: "z (in --input)",
    actions: "actions (in --input)",
    log_prob: "log p",
};

pub fn run(a: Args) -> Result<()> {
    let t0 = Instant::now();
    let mut policy = crate::load::policy_of(&a.m, &a.run)?;
    let setup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let cfg = policy.config().clone();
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
    let mut out: Vec<(String, OutTensor)> = Vec::new();
    let t1 = Instant::now();
    let mut info = policy.backend().clone();
    if let Some(z) = &z {
        let req = Request::sample(&h[..], b, 1)
            .with_noise(Noise::Given(z.as_slice().into()))
            .with_clamp(false)
            .with_log_prob(false)
            .with_names(NAMES);
        let inv = policy.run(req).context("inverse (sampling) pass")?;
        info = inv.backend;
        out.push(("sample".into(), OutTensor::f32(&chunk, &inv.values)));
    }
    if let Some(x) = &actions {
        let req = Request::latent(&h[..], b, x.as_slice()).with_names(NAMES);
        let fwd = policy.run(req).context("forward (density) pass")?;
        info = fwd.backend;
        out.push(("latent".into(), OutTensor::f32(&chunk, &fwd.values)));
        let lp = fwd.log_prob.unwrap_or_default();
        out.push(("log_prob".into(), OutTensor::f32(&[b], &lp)));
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
