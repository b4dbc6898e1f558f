//! `nina bench`: the same work on every available (path, adapter) pair, timed, with every result checked
//! against the reference path (burn-ndarray) on the same inputs. Records keep stable names (see
//! docs/benchmarks.md) so files from different machines can be merged.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use nina_runtime::exec::select::{self, BackendChoice};
use nina_runtime::exec::{Executor, PathKind};
use nina_runtime::{FlowConfig, NinaModel};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// Models: presets nina-mlp, nina-transformer (seeded random weights at the paper's sizes).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "nina-mlp,nina-transformer"
    )]
    models: Vec<String>,
    /// Benchmark a model file instead of the presets (named by its file stem).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Paths: cpu, wgsl, burn-ndarray, burn-wgpu.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cpu,wgsl,burn-ndarray,burn-wgpu"
    )]
    paths: Vec<String>,
    /// Samples of one observation per call.
    #[arg(long, value_delimiter = ',', default_value = "1,64")]
    batch: Vec<usize>,
    /// Timed runs per record (after 3 warm-up calls); 0 = as many as fit in --seconds (10..1000).
    #[arg(long, default_value_t = 0)]
    runs: usize,
    /// Time budget per record when --runs is 0.
    #[arg(long, default_value_t = 1.0)]
    seconds: f64,
    /// Only adapters matching this (substring of name/API/type, or #N).
    #[arg(long)]
    adapter: Option<String>,
    /// Write every figure as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seed of the random weights and inputs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// One measured (model, path, adapter, batch).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Record {
    pub model: String,
    pub path: String,
    pub adapter: String,
    /// Vulkan, Metal, Dx12, Gl, BrowserWebGpu, or cpu.
    pub api: String,
    pub batch: usize,
    /// Building the executor: weight upload, pipeline compile.
    pub setup_ms: f64,
    /// The first call after setup.
    pub first_call_ms: f64,
    pub median_ms: f64,
    pub p10_ms: f64,
    pub p90_ms: f64,
    /// median / batch.
    pub per_sample_us: f64,
    pub runs: usize,
    pub dispatches: usize,
    pub submissions: usize,
    /// max |output - reference output| on the same inputs (reference: burn-ndarray).
    pub max_abs_diff: f64,
    /// "ok", "mismatch" (outputs disagree with the reference), or why it did not run.
    pub status: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub os: String,
    pub hostname: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BenchFile {
    pub machine: Machine,
    pub adapters: Vec<nina_runtime::exec::AdapterInfo>,
    pub versions: serde_json::Value,
    pub date: String,
    pub results: Vec<Record>,
}

pub fn machine() -> Machine {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    Machine {
        cpu,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        os: format!("{} {}", std::env::consts::OS, std::env::consts::ARCH),
        hostname: std::fs::read_to_string("/etc/hostname")
            .map(|s| s.trim().to_string())
            .unwrap_or_default(),
    }
}

pub fn versions() -> serde_json::Value {
    serde_json::json!({
        "nina": env!("CARGO_PKG_VERSION"),
        "burn": "0.21.0",
        "wgpu": "29.0.4",
        "profile": if cfg!(debug_assertions) { "debug" } else { "release" },
    })
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// A seeded standard-normal vector.
pub fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut z = vec![0.0; n];
    nina_runtime::policy::gaussian_noise(
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        &mut z,
        1.0,
    );
    z
}

/// Times `f` for `runs` runs (or until `budget` when runs is 0), after 3 warm-up calls.
pub fn time_runs(
    mut f: impl FnMut() -> Result<()>,
    runs: usize,
    budget: Duration,
) -> Result<Vec<f64>> {
    for _ in 0..3 {
        f()?;
    }
    let mut t = Vec::new();
    let start = Instant::now();
    loop {
        let t0 = Instant::now();
        f()?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        let done = if runs > 0 {
            t.len() >= runs
        } else {
            (start.elapsed() >= budget && t.len() >= 10) || t.len() >= 1000
        };
        if done {
            break;
        }
    }
    t.sort_by(f64::total_cmp);
    Ok(t)
}

/// (path, adapter filter, adapter name, api) pairs to run for the requested paths.
fn targets(
    paths: &[String],
    filter: Option<&str>,
) -> Result<Vec<(PathKind, Option<String>, String, String)>> {
    let mut out = Vec::new();
    #[allow(unused_mut)]
    let mut gpus: Vec<(String, String, String)> = Vec::new();
    {
        use nina_runtime::exec::wgsl::gpu;
        let (_inst, adapters) = gpu::enumerate();
        for (i, a) in adapters.iter().enumerate() {
            if filter.is_none_or(|f| gpu::matches(a, i, f)) {
                let info = gpu::adapter_info(a);
                gpus.push((format!("#{i}"), info.name, info.backend));
            }
        }
    }
    for p in paths {
        let kind = match p.parse::<BackendChoice>()? {
            BackendChoice::Path(k) => k,
            BackendChoice::Auto => {
                bail!("--paths takes explicit paths (cpu, wgsl, burn-ndarray, burn-wgpu), not auto")
            }
        };
        match kind {
            PathKind::Cpu | PathKind::BurnNdarray => {
                out.push((kind, None, "cpu".to_string(), "cpu".to_string()))
            }
            PathKind::Wgsl | PathKind::BurnWgpu => {
                for (f, name, api) in &gpus {
                    out.push((kind, Some(f.clone()), name.clone(), api.clone()));
                }
            }
        }
    }
    Ok(out)
}

pub fn model_for(name: &str, file: Option<&PathBuf>, seed: u64) -> Result<(String, NinaModel)> {
    if let Some(f) = file {
        let m = nina_runtime::io::load_model(f, None)
            .with_context(|| format!("loading {}", f.display()))?;
        let stem = f
            .file_stem()
            .map_or("model".into(), |s| s.to_string_lossy().into_owned());
        return Ok((stem, m));
    }
    let cfg = FlowConfig::preset(name)
        .with_context(|| format!("unknown model `{name}` (nina-mlp, nina-transformer)"))?;
    Ok((name.to_string(), NinaModel::random(cfg, seed)?))
}

pub fn run(a: Args) -> Result<()> {
    let models: Vec<(String, NinaModel)> = match &a.model {
        Some(f) => vec![model_for("", Some(f), a.seed)?],
        None => a
            .models
            .iter()
            .map(|m| model_for(m, None, a.seed))
            .collect::<Result<_>>()?,
    };
    let targets = targets(&a.paths, a.adapter.as_deref())?;
    let total = models.len() * targets.len() * a.batch.len();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").expect("template"));
    let budget = Duration::from_secs_f64(a.seconds);
    let mut results = Vec::new();
    for (mname, model) in &models {
        let cfg = &model.config;
        let h = noise(cfg.vlm_dim, a.seed + 1);
        for &batch in &a.batch {
            let z = noise(batch * cfg.flat_dim(), a.seed + 2);
            bar.set_message(format!("{mname} batch {batch}: reference (burn-ndarray)"));
            let mut reference =
                select::build(model, BackendChoice::Path(PathKind::BurnNdarray), None)?;
            let x_ref = reference.inverse(&h, 1, &z, batch)?.actions;
            let scale = x_ref.iter().fold(1.0f32, |m, v| m.max(v.abs())) as f64;
            for (kind, filter, adapter, api) in &targets {
                bar.set_message(format!("{mname} {kind} on {adapter} batch {batch}"));
                let rec = measure(
                    model,
                    mname,
                    *kind,
                    filter.as_deref(),
                    adapter,
                    api,
                    batch,
                    &h,
                    &z,
                    &x_ref,
                    scale,
                    a.runs,
                    budget,
                );
                bar.println(format!(
                    "{:<17} {:<13} {:<34} batch {:>3}: {}",
                    mname,
                    kind.as_str(),
                    short(adapter),
                    batch,
                    if rec.status == "ok" {
                        format!(
                            "median {:.4} ms, p90 {:.4} ms, diff {:.1e}",
                            rec.median_ms, rec.p90_ms, rec.max_abs_diff
                        )
                    } else {
                        rec.status.clone()
                    }
                ));
                results.push(rec);
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    let file = BenchFile {
        machine: machine(),
        adapters: adapters_list(),
        versions: versions(),
        date: now(),
        results,
    };
    print!("{}", table(&file));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&file)?)
            .with_context(|| format!("writing {}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn short(s: &str) -> String {
    if s.len() > 34 {
        format!("{}...", &s[..31])
    } else {
        s.to_string()
    }
}

pub fn now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format!("unix {secs}")
}

pub fn adapters_list() -> Vec<nina_runtime::exec::AdapterInfo> {
    use nina_runtime::exec::wgsl::gpu;
    gpu::enumerate().1.iter().map(gpu::adapter_info).collect()
}

#[allow(clippy::too_many_arguments)]
fn measure(
    model: &NinaModel,
    mname: &str,
    kind: PathKind,
    filter: Option<&str>,
    adapter: &str,
    api: &str,
    batch: usize,
    h: &[f32],
    z: &[f32],
    x_ref: &[f32],
    scale: f64,
    runs: usize,
    budget: Duration,
) -> Record {
    let mut rec = Record {
        model: mname.to_string(),
        path: kind.as_str().to_string(),
        adapter: adapter.to_string(),
        api: api.to_string(),
        batch,
        setup_ms: 0.0,
        first_call_ms: 0.0,
        median_ms: 0.0,
        p10_ms: 0.0,
        p90_ms: 0.0,
        per_sample_us: 0.0,
        runs: 0,
        dispatches: 0,
        submissions: 0,
        max_abs_diff: 0.0,
        status: "ok".into(),
    };
    let t0 = Instant::now();
    let mut exec: Box<dyn Executor> = match select::build(model, BackendChoice::Path(kind), filter)
    {
        Ok(e) => e,
        Err(e) => {
            rec.status = format!("unavailable: {e}");
            return rec;
        }
    };
    rec.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let first = match exec.inverse(h, 1, z, batch) {
        Ok(o) => o,
        Err(e) => {
            rec.status = format!("failed: {e}");
            return rec;
        }
    };
    rec.first_call_ms = t1.elapsed().as_secs_f64() * 1e3;
    rec.max_abs_diff = first
        .actions
        .iter()
        .zip(x_ref)
        .map(|(a, b)| (a - b).abs() as f64)
        .fold(0.0, f64::max);
    let times = match time_runs(
        || exec.inverse(h, 1, z, batch).map(|_| ()).map_err(Into::into),
        runs,
        budget,
    ) {
        Ok(t) => t,
        Err(e) => {
            rec.status = format!("failed: {e}");
            return rec;
        }
    };
    rec.runs = times.len();
    rec.median_ms = percentile(&times, 0.5);
    rec.p10_ms = percentile(&times, 0.1);
    rec.p90_ms = percentile(&times, 0.9);
    rec.per_sample_us = rec.median_ms * 1e3 / batch as f64;
    let st = exec.stats();
    rec.dispatches = st.dispatches;
    rec.submissions = st.submissions;
    // Agreement: the parity tolerance (1e-4 relative to max(1, |x|)), with headroom for 28 layers
    // of f32 rounding on random weights.
    if rec.max_abs_diff > 1e-3 * scale {
        rec.status = "mismatch".into();
    }
    rec
}

/// The Markdown table: one row per record, then per-path speed-ups against burn op by op.
pub fn table(f: &BenchFile) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "\nmachine: {} ({} cores, {}), nina {} ({} build)\n\n",
        f.machine.cpu,
        f.machine.cores,
        f.machine.os,
        f.versions["nina"],
        f.versions["profile"].as_str().unwrap_or("?")
    ));
    s.push_str("| model | path | adapter | batch | setup ms | first call ms | median ms | p10 ms | p90 ms | per sample us | dispatches | submissions | max abs diff | status |\n");
    s.push_str("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n");
    for r in &f.results {
        if r.status.starts_with("unavailable") || r.status.starts_with("failed") {
            s.push_str(&format!(
                "| {} | {} | {} | {} | | | | | | | | | | {} |\n",
                r.model, r.path, r.adapter, r.batch, r.status
            ));
            continue;
        }
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} | {:.2} | {:.4} | {:.4} | {:.4} | {:.1} | {} | {} | {:.1e} | {} |\n",
            r.model, r.path, r.adapter, r.batch, r.setup_ms, r.first_call_ms, r.median_ms, r.p10_ms, r.p90_ms, r.per_sample_us, r.dispatches, r.submissions, r.max_abs_diff, r.status
        ));
    }
    // Speed-ups of the fast paths over burn op by op on the same adapter.
    let mut lines = Vec::new();
    for r in &f.results {
        let base = match r.path.as_str() {
            "cpu" => "burn-ndarray",
            "wgsl" => "burn-wgpu",
            _ => continue,
        };
        if let Some(b) = f.results.iter().find(|b| {
            b.path == base
                && b.model == r.model
                && b.batch == r.batch
                && b.adapter == r.adapter
                && b.status == "ok"
        }) {
            if r.status == "ok" && r.median_ms > 0.0 {
                lines.push(format!(
                    "| {} | {} | {} | {} | {:.1}x |\n",
                    r.model,
                    r.batch,
                    r.path,
                    b.path,
                    b.median_ms / r.median_ms
                ));
            }
        }
    }
    if !lines.is_empty() {
        s.push_str("\n| model | batch | path | vs | speed-up |\n|---|---:|---|---|---:|\n");
        for l in lines {
            s.push_str(&l);
        }
    }
    s
}
