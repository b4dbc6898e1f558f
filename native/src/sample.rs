//! `nina sample`: action chunks for one observation, printed or written as JSON. With `--json` the file
//! holds the observation, the exact base noise and the chunks, so another implementation (the browser
//! build, a PyTorch port) can be checked against this one on the same noise.

use crate::{flags, outln};
use anyhow::{Context, Result};
use nina_runtime::policy::{InputNames, Limits, Noise, Observation, Request, Work};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

/// Task ids past this are refused by the parser (a model's own bound is checked when it is loaded).
pub const MAX_TASK: usize = 1 << 20;
/// The largest `--temperature` (1 samples the model's distribution; 3e38 would overflow the noise).
pub const MAX_TEMPERATURE: f32 = 1000.0;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    m: crate::load::ModelFlags,
    /// The observation: the raw state (models with an encoder) or h, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    obs: Vec<f32>,
    /// Task id for the encoder.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::count(0, MAX_TASK))]
    task: usize,
    /// Samples for the observation (at most the policy layer's default limit, 4096).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = flags::count(1, Limits::default().max_samples))]
    n: usize,
    /// Seed of the base noise (any u64).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    seed: u64,
    /// Scale of the base noise (finite, in [0, 1000]; 0 gives the mode of the base distribution).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true, value_parser = flags::float32(0.0, MAX_TEMPERATURE))]
    temperature: f32,
    /// Return the raw inverse (no final clamp to [-1, 1]).
    #[arg(long)]
    no_clamp: bool,
    #[command(flatten)]
    run: crate::load::BackendFlags,
    /// Write {model, obs, task, z, expected, expected_log_prob, backend} here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The model's path as the JSON should name it (e.g. its URL path under web/www).
    #[arg(long)]
    model_url: Option<String>,
}

pub fn run(a: Args) -> Result<()> {
    let backend = a.run.choice()?;
    let loaded = a.m.loaded()?;
    // The request is validated (and its noise drawn) before any device is started.
    let rules = loaded.rules(Limits::default());
    let density = rules.kind.has_density();
    let req = Request {
        obs: Observation::Either {
            values: a.obs.as_slice().into(),
            tasks: vec![a.task].into(),
        },
        n_obs: 1,
        n_samples: Some(a.n),
        work: Work::Sample {
            noise: Noise::Seed(a.seed),
            temperature: a.temperature,
            clamp: !a.no_clamp,
            log_prob: density,
        },
        names: InputNames::CLI,
    };
    let prepared = rules.prepare(req, &mut ChaCha8Rng::seed_from_u64(0))?;
    let mut policy = crate::load::start(loaded, backend, a.run.adapter.as_deref())?;
    let out = policy.execute(&prepared).context("sampling")?;
    eprintln!("backend: {}", out.backend);
    let cfg = policy.config();
    let (t, d) = (cfg.act_window_size, cfg.action_dim);
    if let Some(p) = &a.json {
        let v = serde_json::json!({
            "model": a.model_url.clone().unwrap_or_else(|| a.m.model.clone()),
            "kind": policy.kind().as_str(),
            "obs": a.obs, "task": a.task, "n": a.n, "seed": a.seed, "clamp": !a.no_clamp,
            "temperature": a.temperature,
            "z": &prepared.input[..], "expected": out.values, "expected_log_prob": out.log_prob,
            "shape": [a.n, t, d], "backend": out.backend.to_string(),
        });
        std::fs::write(p, serde_json::to_string(&v)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
        eprintln!("wrote {}", p.display());
        return Ok(());
    }
    for s in 0..a.n {
        match &out.log_prob {
            Some(lp) => outln!("sample {s}: log p = {:.4}", lp[s]),
            None => outln!(
                "sample {s}: (a `{}` policy has no log-likelihood)",
                policy.kind().as_str()
            ),
        }
        for k in 0..t {
            let row: Vec<String> = out.values[(s * t + k) * d..(s * t + k + 1) * d]
                .iter()
                .map(|v| format!("{v:+.4}"))
                .collect();
            outln!("  t={k:<2} {}", row.join(" "));
        }
    }
    Ok(())
}
