//! `nina sample`: action chunks for one observation, printed or written as JSON. With `--json` the file
//! holds the observation, the exact base noise and the chunks, so another implementation (the browser
//! build, a PyTorch port) can be checked against this one on the same noise.

use anyhow::{bail, Context, Result};
use nina_runtime::policy::seeded_noise;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file, or a preset name.
    #[arg(long)]
    model: String,
    #[arg(long)]
    config: Option<PathBuf>,
    /// The observation: the raw state (models with an encoder) or h, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    obs: Vec<f32>,
    /// Task id for the encoder.
    #[arg(long, default_value_t = 0)]
    task: usize,
    /// Samples for the observation.
    #[arg(long, default_value_t = 1)]
    n: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 1.0)]
    temperature: f32,
    /// Return the raw inverse (no final clamp to [-1, 1]).
    #[arg(long)]
    no_clamp: bool,
    #[arg(long, default_value = "auto")]
    backend: String,
    #[arg(long)]
    adapter: Option<String>,
    /// Write {model, obs, task, z, expected, expected_log_prob, backend} here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The model's path as the JSON should name it (e.g. its URL path under web/www).
    #[arg(long)]
    model_url: Option<String>,
}

pub fn run(a: Args) -> Result<()> {
    let model = crate::load::model(&a.model, a.config.as_deref(), 0)?;
    let cfg = model.config.clone();
    let h = match &model.encoder {
        Some(enc) if a.obs.len() == enc.config.state_dim => enc.encode(&a.obs, &[a.task])?,
        _ if a.obs.len() == cfg.vlm_dim => a.obs.clone(),
        Some(enc) => bail!(
            "--obs: expected the state ({} values) or h ({}), got {}",
            enc.config.state_dim,
            cfg.vlm_dim,
            a.obs.len()
        ),
        None => bail!(
            "--obs: expected h ({} values), got {}",
            cfg.vlm_dim,
            a.obs.len()
        ),
    };
    let mut z = vec![0.0; a.n * cfg.flat_dim()];
    seeded_noise(a.seed, &mut z, a.temperature);
    let mut exec = crate::load::executor(&model, &a.backend, a.adapter.as_deref())?;
    let out = exec.inverse(&h, 1, &z, a.n).context("sampling")?;
    let mut actions = out.actions;
    if !a.no_clamp {
        actions.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
    }
    eprintln!("backend: {}", exec.info());
    let (t, d) = (cfg.act_window_size, cfg.action_dim);
    if let Some(p) = &a.json {
        let v = serde_json::json!({
            "model": a.model_url.clone().unwrap_or_else(|| a.model.clone()),
            "obs": a.obs, "task": a.task, "n": a.n, "seed": a.seed, "clamp": !a.no_clamp,
            "z": z, "expected": actions, "expected_log_prob": out.log_prob,
            "shape": [a.n, t, d], "backend": exec.info().to_string(),
        });
        std::fs::write(p, serde_json::to_string(&v)?)
            .with_context(|| format!("writing {}", p.display()))?;
        eprintln!("wrote {}", p.display());
        return Ok(());
    }
    for s in 0..a.n {
        println!("sample {s}: log p = {:.4}", out.log_prob[s]);
        for k in 0..t {
            let row: Vec<String> = actions[(s * t + k) * d..(s * t + k + 1) * d]
                .iter()
                .map(|v| format!("{v:+.4}"))
                .collect();
            println!("  t={k:<2} {}", row.join(" "));
        }
    }
    Ok(())
}
