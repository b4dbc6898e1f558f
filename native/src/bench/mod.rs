//! `nina bench`: the same work on every available (path, adapter) pair, timed, with every result
//! checked against the reference path (burn-ndarray) on the same inputs. NinA models run on the CPU
//! fast path, the fused WGSL kernels and burn op by op; the FLOWER diffusion baseline runs on burn
//! (ndarray on the CPU, wgpu on each adapter) with its context K/V cached across the Euler steps.
//! Records keep stable names (docs/benchmarks.md) so files from several machines merge.
//!
//! About 580 lines: the flags, the subjects, the runners and the run loop with its merge; the record
//! and file format are records.rs, the printed table table.rs, the FMA peak runtime/src/exec/cpu/peak.rs.

pub mod records;
mod table;

use crate::flags;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
#[cfg(feature = "burn")]
use nina_runtime::baseline::{BaselineFile, FlowerConfig, FlowerWeights};
use nina_runtime::policy::BackendChoice;
use nina_runtime::policy::PathKind;
use nina_runtime::policy::{Limits, Loaded, Noise, Policy, Request, Target};
use nina_runtime::NinaModel;
use rand::SeedableRng;
pub use records::{machine, now, versions, BenchFile, PeakRecord, Record};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use table::{short, table};

/// At most this many `--batch` sizes.
const MAX_BATCHES: usize = 64;

#[derive(clap::Args)]
pub struct Args {
    /// Models: nina-mlp, nina-transformer (NinA at the paper's sizes), flower-330m, flower-31m (the
    /// diffusion baseline); seeded random weights.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "nina-mlp,nina-transformer,flower-31m,flower-330m"
    )]
    models: Vec<String>,
    /// Benchmark a NinA model file instead of the presets (named by its file stem).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Paths: cpu, wgsl, burn-ndarray, burn-wgpu (FLOWER runs on the burn paths only).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cpu,wgsl,burn-ndarray,burn-wgpu"
    )]
    paths: Vec<String>,
    /// Samples of one observation per call: at most 64 sizes, each in [1, 4096] (the policy layer's
    /// default limit).
    #[arg(long, value_delimiter = ',', default_value = "1,64", allow_negative_numbers = true, value_parser = flags::count(1, Limits::default().max_samples))]
    batch: Vec<usize>,
    /// Timed runs per record (after warm-up), at most 100000; 0 = as many as fit in --seconds (at
    /// least 10, or 3 for calls slower than a quarter of the budget).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = flags::count(0, 100_000))]
    runs: usize,
    /// Time budget per record when --runs is 0, in seconds: finite, in [0.001, 3600].
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = flags::seconds(0.001, 3600.0))]
    seconds: f64,
    /// Only adapters matching this (substring of name/API/type, or #N from `nina adapters`).
    #[arg(long)]
    adapter: Option<String>,
    /// Write every figure as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a plot (latency per model, one group per adapter and path, log scale).
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Merge result files (from several machines or versions) into one table and plot; runs nothing.
    #[arg(long, num_args = 1..)]
    merge: Vec<PathBuf>,
    /// Seed of the random weights and inputs (any u64).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    seed: u64,
}

/// One measured (model, path, adapter, batch).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// A seeded standard-normal vector (benchmark inputs; the policy layer draws a request's noise).
pub fn noise(n: usize, seed: u64) -> Vec<f32> {
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| rand_distr::StandardNormal.sample(&mut rng))
        .collect()
}

/// Times `f` after warm-up: `runs` runs, or until `budget` (at least 10 runs; 3 when one call takes
/// more than a quarter of the budget). Returns the times in ms sorted, and in the order run.
pub fn time_runs(
    mut f: impl FnMut() -> Result<()>,
    runs: usize,
    budget: Duration,
    first_ms: f64,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let slow = first_ms > budget.as_secs_f64() * 250.0;
    for _ in 0..if slow { 1 } else { 3 } {
        f()?;
    }
    let min_runs = if slow { 3 } else { 10 };
    let mut t = Vec::new();
    let start = Instant::now();
    loop {
        let t0 = Instant::now();
        f()?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        let done = if runs > 0 {
            t.len() >= runs
        } else {
            (start.elapsed() >= budget && t.len() >= min_runs) || t.len() >= 1000
        };
        if done {
            break;
        }
    }
    let raw = t.clone();
    t.sort_by(f64::total_cmp);
    Ok((t, raw))
}

/// What a model is benchmarked as.
enum Subject {
    Nina(Arc<NinaModel>),
    #[cfg(feature = "burn")]
    Flower(Arc<BaselineFile>),
}

/// The path every other path is checked against: burn op by op, or (in a build without burn) the
/// CPU fast path, which the parity tests hold to the PyTorch reference.
const REFERENCE: PathKind = if cfg!(feature = "burn") {
    PathKind::BurnNdarray
} else {
    PathKind::Cpu
};

impl Subject {
    fn build(name: &str, file: Option<&PathBuf>, seed: u64) -> Result<(String, Subject)> {
        if let Some(f) = file {
            let m = Loaded::open(&f.to_string_lossy(), None, seed)
                .and_then(|l| l.into_nina("nina bench --model"))
                .with_context(|| format!("loading {}", f.display()))?;
            let stem = f
                .file_stem()
                .map_or("model".into(), |s| s.to_string_lossy().into_owned());
            return Ok((stem, Subject::Nina(Arc::new(m))));
        }
        if let Some(m) = NinaModel::preset(name, seed) {
            return Ok((name.to_string(), Subject::Nina(Arc::new(m?))));
        }
        #[cfg(feature = "burn")]
        if let Some(cfg) = FlowerConfig::preset(name) {
            return Ok((
                name.to_string(),
                Subject::Flower(Arc::new(BaselineFile::flower(FlowerWeights::random(
                    cfg, seed,
                )?)?)),
            ));
        }
        bail!("unknown model `{name}` (nina-mlp, nina-transformer, flower-330m, flower-31m)")
    }

    fn chunk(&self) -> usize {
        match self {
            Subject::Nina(m) => m.config.flat_dim(),
            #[cfg(feature = "burn")]
            Subject::Flower(b) => b.shape.flat_dim(),
        }
    }

    /// The observation input: h [vlm_dim] for NinA, features [S, vlm_dim] for FLOWER.
    fn observation(&self, seed: u64) -> Vec<f32> {
        match self {
            Subject::Nina(m) => noise(m.config.vlm_dim, seed),
            #[cfg(feature = "burn")]
            Subject::Flower(b) => noise(b.shape.vlm_dim, seed),
        }
    }

    /// GFLOP of one call of `batch` samples (0: not counted, FLOWER).
    fn gflop(&self, batch: usize) -> f64 {
        match self {
            Subject::Nina(m) => m.sampling_flops(1, batch) / 1e9,
            #[cfg(feature = "burn")]
            Subject::Flower(_) => 0.0,
        }
    }

    fn runs_on(&self, kind: PathKind) -> bool {
        let _ = kind;
        match self {
            Subject::Nina(_) => true,
            #[cfg(feature = "burn")]
            Subject::Flower(_) => matches!(kind, PathKind::BurnNdarray | PathKind::BurnWgpu),
        }
    }

    /// A callable that runs one chunk call and returns its output.
    fn runner(
        &self,
        kind: PathKind,
        filter: Option<&str>,
        obs: Vec<f32>,
        z: Vec<f32>,
        batch: usize,
    ) -> Result<Box<dyn Runner>> {
        let loaded = match self {
            Subject::Nina(m) => Loaded::Nina(m.clone()),
            #[cfg(feature = "burn")]
            Subject::Flower(b) => Loaded::Baseline(b.clone()),
        };
        let target = Target::Backend {
            backend: BackendChoice::Path(kind),
            adapter: filter.map(str::to_string),
        };
        let policy = Policy::on(loaded, target)?;
        if policy.backend().path != kind {
            bail!("{} ran on {} instead", kind, policy.backend().path);
        }
        Ok(Box::new(PolicyRun {
            log_prob: policy.kind().has_density(),
            policy,
            h: obs,
            z,
            batch,
        }))
    }
}

trait Runner {
    fn call(&mut self) -> Result<Vec<f32>>;
    fn stats(&self) -> (usize, usize) {
        (0, 0)
    }
}

/// A chunk call through the front door (the policy layer's checks included), unclamped so the raw
/// inverse is compared; with log p where the policy has one (NinA: the call users make).
struct PolicyRun {
    policy: Policy,
    log_prob: bool,
    h: Vec<f32>,
    z: Vec<f32>,
    batch: usize,
}

impl Runner for PolicyRun {
    fn call(&mut self) -> Result<Vec<f32>> {
        let req = Request::sample(&self.h[..], 1, self.batch)
            .with_noise(Noise::Given(self.z.as_slice().into()))
            .with_clamp(false)
            .with_log_prob(self.log_prob);
        Ok(self.policy.run(req)?.values)
    }
    fn stats(&self) -> (usize, usize) {
        let s = self.policy.stats();
        (s.dispatches, s.submissions)
    }
}

/// (path, adapter filter, adapter name, api) pairs for the requested paths: the CPU paths once, the GPU
/// paths once per matching adapter.
fn targets(
    paths: &[String],
    filter: Option<&str>,
) -> Result<Vec<(PathKind, Option<String>, String, String)>> {
    use nina_runtime::exec::wgsl::gpu;
    let (_inst, adapters) = gpu::enumerate();
    let gpus: Vec<(String, String, String)> = adapters
        .iter()
        .enumerate()
        .filter(|(i, a)| filter.is_none_or(|f| gpu::matches(a, *i, f)))
        .map(|(i, a)| {
            let info = gpu::adapter_info(a);
            (format!("#{i}"), info.name, info.backend)
        })
        .collect();
    let mut out = Vec::new();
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

/// Without burn, the op-by-op paths and the diffusion presets are left out, saying so.
fn lean_filter(a: &mut Args) {
    if cfg!(feature = "burn") {
        return;
    }
    let burn_paths: Vec<String> = a
        .paths
        .iter()
        .filter(|p| p.starts_with("burn") || p.as_str() == "ndarray")
        .cloned()
        .collect();
    let flower: Vec<String> = a
        .models
        .iter()
        .filter(|m| m.starts_with("flower"))
        .cloned()
        .collect();
    if !burn_paths.is_empty() || !flower.is_empty() {
        eprintln!(
            "note: this nina was built without burn, so the op-by-op rows ({}) and the diffusion rows ({}) are not run, and each path is checked against the CPU path; `cargo build --release -p nina-cli --features burn` builds the nina that runs them",
            if burn_paths.is_empty() { "none asked".into() } else { burn_paths.join(", ") },
            if flower.is_empty() { "none asked".into() } else { flower.join(", ") },
        );
    }
    a.paths.retain(|p| !burn_paths.contains(p));
    a.models.retain(|m| !flower.contains(m));
}

pub fn run(mut a: Args) -> Result<()> {
    if a.batch.len() > MAX_BATCHES {
        bail!(
            "invalid value for --batch: at most {MAX_BATCHES} sizes, got {}",
            a.batch.len()
        );
    }
    if !a.merge.is_empty() {
        return merge(&a);
    }
    lean_filter(&mut a);
    let subjects: Vec<(String, Subject)> = match &a.model {
        Some(f) => vec![Subject::build("", Some(f), a.seed)?],
        None => a
            .models
            .iter()
            .map(|m| Subject::build(m, None, a.seed))
            .collect::<Result<_>>()?,
    };
    let targets = targets(&a.paths, a.adapter.as_deref())?;
    let total: usize = subjects
        .iter()
        .map(|(_, s)| targets.iter().filter(|t| s.runs_on(t.0)).count() * a.batch.len())
        .sum();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed} {msg}").expect("template"),
    );
    let budget = Duration::from_secs_f64(a.seconds);
    let host = machine().hostname;
    let cpu_threads = nina_runtime::exec::cpu::default_threads();
    bar.set_message("the FMA peak");
    let fma_peak = peaks(&host, cpu_threads);
    let mut results = Vec::new();
    for (mname, subject) in &subjects {
        let obs = subject.observation(a.seed + 1);
        for &batch in &a.batch {
            let z = noise(batch * subject.chunk(), a.seed + 2);
            bar.set_message(format!(
                "{mname} batch {batch}: reference output ({REFERENCE})"
            ));
            let mut reference = subject.runner(REFERENCE, None, obs.clone(), z.clone(), batch)?;
            let x_ref = reference.call()?;
            drop(reference);
            let scale = x_ref.iter().fold(1.0f32, |m, v| m.max(v.abs())) as f64;
            for (kind, filter, adapter, api) in targets.iter().filter(|t| subject.runs_on(t.0)) {
                bar.set_message(format!("{mname} {kind} on {adapter} ({api}) batch {batch}"));
                let mut rec = Record {
                    model: mname.clone(),
                    path: kind.as_str().to_string(),
                    adapter: adapter.clone(),
                    api: api.clone(),
                    machine: host.clone(),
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
                    samples_ms: Vec::new(),
                    reference: REFERENCE.as_str().into(),
                    gflop: subject.gflop(batch),
                    threads: if *kind == PathKind::Cpu {
                        cpu_threads
                    } else {
                        0
                    },
                };
                if let Err(e) = measure(
                    &mut rec,
                    subject,
                    *kind,
                    filter.as_deref(),
                    &obs,
                    &z,
                    &x_ref,
                    scale,
                    a.runs,
                    budget,
                ) {
                    rec.status = format!("failed: {e:#}");
                }
                bar.println(format!(
                    "{:<17} {:<13} {:<26} {:<6} batch {:>3}: {}",
                    mname,
                    kind.as_str(),
                    short(adapter, 26),
                    api,
                    batch,
                    if rec.status == "ok" || rec.status == "mismatch" {
                        format!(
                            "median {:.4} ms, p90 {:.4} ms, max diff {:.1e}{}",
                            rec.median_ms,
                            rec.p90_ms,
                            rec.max_abs_diff,
                            if rec.status == "mismatch" {
                                "  MISMATCH"
                            } else {
                                ""
                            }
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
        revision: env!("NINA_REVISION").to_string(),
        runner: format!("nina bench ({})", std::env::consts::OS),
        fma_peak,
        results,
    };
    output(&file, &a)
}

/// The FMA peak on one thread and on the CPU path's `threads` (0.2 s each, best of 3 rounds).
fn peaks(host: &str, threads: usize) -> Vec<PeakRecord> {
    use nina_runtime::exec::cpu::peak::fma_peak;
    let mut counts = vec![1];
    if threads > 1 {
        counts.push(threads);
    }
    counts
        .into_iter()
        .map(|t| {
            let p = fma_peak(t, Duration::from_millis(200));
            PeakRecord {
                machine: host.to_string(),
                threads: p.threads,
                gflops: p.gflops,
                kernel: p.kernel,
            }
        })
        .collect()
}

fn output(file: &BenchFile, a: &Args) -> Result<()> {
    crate::outln!("{}", table(file));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(file)?)
            .with_context(|| format!("writing {}", p.display()))?;
        eprintln!("wrote {}", p.display());
    }
    if let Some(p) = &a.svg {
        crate::plot::latency_svg(&file.results, p)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

/// Merges result files: the adapters and records of all, machines named in each record.
fn merge(a: &Args) -> Result<()> {
    let mut files = Vec::new();
    for p in &a.merge {
        // A regular file of at most 64 MiB (a FIFO or /dev/zero is refused before it is read).
        let text = nina_runtime::io::read_text(p, nina_runtime::io::MAX_JSON_FILE_BYTES)?;
        let mut f: BenchFile = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a nina bench JSON file", p.display()))?;
        for r in &mut f.results {
            if r.machine.is_empty() {
                r.machine = f.machine.hostname.clone();
            }
        }
        for p in &mut f.fma_peak {
            if p.machine.is_empty() {
                p.machine = f.machine.hostname.clone();
            }
        }
        files.push(f);
    }
    let mut merged = files[0].clone();
    for f in &files[1..] {
        merged.adapters.extend(f.adapters.iter().cloned());
        merged.fma_peak.extend(f.fma_peak.iter().cloned());
        merged.results.extend(f.results.iter().cloned());
    }
    // One name per distinct machine (files from the same machine merge into one).
    let distinct = |field: fn(&BenchFile) -> &String| {
        let mut seen: Vec<&str> = Vec::new();
        for f in &files {
            if !seen.contains(&field(f).as_str()) {
                seen.push(field(f));
            }
        }
        seen.join(" + ")
    };
    merged.machine.hostname = distinct(|f| &f.machine.hostname);
    merged.machine.cpu = distinct(|f| &f.machine.cpu);
    output(&merged, a)
}

pub fn adapters_list() -> Vec<nina_runtime::policy::AdapterInfo> {
    use nina_runtime::exec::wgsl::gpu;
    gpu::enumerate().1.iter().map(gpu::adapter_info).collect()
}

#[allow(clippy::too_many_arguments)]
fn measure(
    rec: &mut Record,
    subject: &Subject,
    kind: PathKind,
    filter: Option<&str>,
    obs: &[f32],
    z: &[f32],
    x_ref: &[f32],
    scale: f64,
    runs: usize,
    budget: Duration,
) -> Result<()> {
    let t0 = Instant::now();
    let mut r = subject.runner(kind, filter, obs.to_vec(), z.to_vec(), rec.batch)?;
    rec.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let first = r.call()?;
    rec.first_call_ms = t1.elapsed().as_secs_f64() * 1e3;
    rec.max_abs_diff = first
        .iter()
        .zip(x_ref)
        .map(|(a, b)| (a - b).abs() as f64)
        .fold(0.0, f64::max);
    let (times, raw) = time_runs(|| r.call().map(|_| ()), runs, budget, rec.first_call_ms)?;
    rec.samples_ms = raw;
    rec.runs = times.len();
    rec.median_ms = percentile(&times, 0.5);
    rec.p10_ms = percentile(&times, 0.1);
    rec.p90_ms = percentile(&times, 0.9);
    rec.per_sample_us = rec.median_ms * 1e3 / rec.batch as f64;
    (rec.dispatches, rec.submissions) = r.stats();
    // Agreement: the parity tolerance (1e-4 relative to max(1, |x|)) with headroom for deep random
    // flows' f32 rounding; a path beyond it is marked, not silently timed.
    if rec.max_abs_diff > 1e-3 * scale {
        rec.status = "mismatch".into();
    }
    Ok(())
}
