//! `nina-train`: train, evaluate and export NinA policies and the baselines.

// The bounded flag parsers of `nina` (one file, no dependency on the CLI crate: src/flags.rs is a
// link to native/src/flags.rs, which cargo packages as a file).
mod flags;

use anyhow::{bail, Context, Result};
use burn::tensor::backend::AutodiffBackend;
use clap::{Parser, Subcommand, ValueEnum};
use nina_train::eval::{self, BurnSampler, NinaSampler, Sampler};
use nina_train::{export, Arch, Dataset, Hyper, Kind, Size, Trainer};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "nina-train",
    version,
    about = "Train NinA flow policies and their baselines on burn"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum Device {
    /// burn-flex on the CPU (the default).
    Cpu,
    /// burn-ndarray on the CPU (the backend before flex).
    Ndarray,
    /// burn-wgpu on the default adapter.
    Wgpu,
    /// burn-cuda (build with --features cuda).
    Cuda,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train a policy on a dataset (docs/formats.md), checkpointing to OUT/checkpoint, and export it.
    Train(TrainArgs),
    /// Evaluate an exported policy: held-out NLL per dimension (NinA) and rollout DTW (LASA).
    Eval(EvalArgs),
    /// Training throughput (samples/s) on random data at a model's size.
    Throughput(ThroughputArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
    #[arg(long)]
    data: PathBuf,
    #[arg(long, value_enum)]
    kind: Kind,
    #[arg(long, value_enum, default_value = "small")]
    size: Size,
    /// Optimizer steps, in [1, 100000000].
    #[arg(long, default_value_t = 4000, allow_negative_numbers = true, value_parser = flags::count(1, MAX_STEPS))]
    steps: usize,
    /// Samples per step, in [1, 65536].
    #[arg(long, default_value_t = 80, allow_negative_numbers = true, value_parser = flags::count(1, MAX_BATCH))]
    batch: usize,
    /// Peak learning rate of the tri-stage schedule (the reference fine-tunes at 2e-5; from scratch on
    /// small data 1e-3 works); finite, in [0, 10].
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true, value_parser = flags::float(0.0, 10.0))]
    lr: f64,
    /// AdamW weight decay, finite, in [0, 10].
    #[arg(long, default_value_t = 0.05, allow_negative_numbers = true, value_parser = flags::float(0.0, 10.0))]
    weight_decay: f64,
    /// Training noise on the actions (NinA): x + sigma eps, then clamp (see --no-noise-clamp).
    /// Default 0.03 (the paper's); with --resume, given, it replaces the run's own from the saved
    /// step on. Finite, in [0, 10].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::float(0.0, 10.0))]
    sigma: Option<f64>,
    /// NinA: score x + sigma eps without the reference's clamp to [-1, 1] (saturated actions then
    /// stay Gaussian bumps, not point masses: docs/training.md). With --resume it applies from the
    /// saved step on.
    #[arg(long)]
    no_noise_clamp: bool,
    /// Seed of the weights, the batches and the noise (any u64).
    #[arg(long, default_value_t = 42, allow_negative_numbers = true)]
    seed: u64,
    /// NinA-Transformer conditioner dropout: attention, residual and head dropouts (the reference
    /// uses 0.1; with small data and small widths 0 trains better: docs/training.md); in [0, 1).
    #[arg(long, default_value_t = nina_runtime::flow::TransDropout::REFERENCE.attn, allow_negative_numbers = true, value_parser = flags::fraction())]
    dropout: f64,
    /// Chunk length T, in [1, 1024].
    #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = flags::count(1, 1024))]
    horizon: usize,
    /// Encoder output width (the head's vlm_dim), in [1, 8192].
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = flags::count(1, MAX_WIDTH))]
    vlm_dim: usize,
    /// Width of the task embedding, in [1, 1024].
    #[arg(long, default_value_t = 16, allow_negative_numbers = true, value_parser = flags::count(1, 1024))]
    task_dim: usize,
    /// Hidden width of the observation encoder, in [1, 8192].
    #[arg(long, default_value_t = 128, allow_negative_numbers = true, value_parser = flags::count(1, MAX_WIDTH))]
    encoder_hidden: usize,
    /// Run directory (checkpoints, logs).
    #[arg(long)]
    out: PathBuf,
    /// NinA kinds: coupling steps (the flow's n_layers) instead of the size preset's (small: 12 for
    /// nina-mlp, 6 for nina-transformer; paper: 28 and 18), in [1, 1024]. A resumed run keeps its own.
    #[arg(long, conflicts_with = "resume", allow_negative_numbers = true, value_parser = flags::count(1, 1024))]
    flow_steps: Option<usize>,
    /// Continue the run in OUT/checkpoint, to the total steps it was started with (--steps is
    /// ignored; see --extend-to).
    #[arg(long)]
    resume: bool,
    /// Start from an exported policy's weights instead of fresh ones (more training, or fine-tuning
    /// on new data): architecture and observation normalization are the file's, so the
    /// architecture flags are refused with it; --kind must name the file's kind. A fresh optimizer
    /// and schedule (--steps, --lr, ...); the card records the file as `training.init`.
    #[arg(long, conflicts_with_all = ["resume", "flow_steps", "size", "horizon", "vlm_dim", "task_dim", "encoder_hidden"])]
    init: Option<PathBuf>,
    /// With --resume: continue to this many steps in all, the learning-rate schedule becoming that
    /// of a run of this length from the saved step on (a warm restart of a finished run); in [1,
    /// 100000000].
    #[arg(long, requires = "resume", allow_negative_numbers = true, value_parser = flags::count(1, MAX_STEPS))]
    extend_to: Option<usize>,
    /// Anneal the learning rate linearly to zero over the last N steps, from where the tri-stage
    /// schedule is at that point (the reference's schedule ends at half its peak; default 0 = off).
    /// With --resume it replaces the run's own: `--resume --extend-to 30000 --cooldown 4000` gives
    /// a finished 26000-step run a 4000-step anneal. In [0, 100000000].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(0, MAX_STEPS))]
    cooldown: Option<usize>,
    /// Steps between checkpoints, in [0, 100000000] (0: none before the end).
    #[arg(long, default_value_t = 1000, allow_negative_numbers = true, value_parser = flags::count(0, MAX_STEPS))]
    checkpoint_every: usize,
    /// Every N steps, score the EMA weights on the held-out episodes and record the held-out loss
    /// (the model card's curve; 0: never). With --resume, given, it replaces the run's own. In [0,
    /// 100000000].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(0, MAX_STEPS))]
    eval_every: Option<usize>,
    /// Stop when the held-out loss has not improved on its best for N evaluations in a row (0:
    /// run every step; needs --eval-every). With --resume, given, it replaces the run's own. In
    /// [0, 100000].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(0, 100_000))]
    patience: Option<usize>,
    /// Data-parallel threads: each step's batch is cut into this many shards whose losses and
    /// gradients run on their own threads, then averaged into one optimiser step (docs/training.md).
    /// Default: the cores this process may use (at most 8). A resumed run keeps its own. In [1, 256].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(1, 256))]
    threads: Option<usize>,
    #[arg(long, value_enum, default_value = "cpu")]
    device: Device,
    /// Where to write the exported model (default OUT/model.safetensors).
    #[arg(long)]
    export: Option<PathBuf>,
    /// Model name for the card.
    #[arg(long)]
    name: Option<String>,
    /// Evaluate on the held-out split after training and put the metrics in the model card.
    #[arg(long)]
    eval: bool,
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct EvalArgs {
    #[arg(long)]
    data: PathBuf,
    /// An exported policy (any kind).
    #[arg(long)]
    model: PathBuf,
    /// Seed of the rollouts' noise (any u64).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    seed: u64,
    /// Scale of the base noise in rollouts (NinA only; 1 samples the model's distribution); finite,
    /// in [0, 1000].
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = flags::float32(0.0, 1000.0))]
    temperature: f32,
    /// Episodes to score: the held-out ones, or the training ones (to pick a temperature without
    /// looking at the held-out demonstrations)
    #[arg(long, value_enum, default_value_t = eval::Split::HeldOut)]
    split: eval::Split,
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(clap::Args)]
struct ThroughputArgs {
    #[arg(long, value_enum, default_value = "nina-mlp")]
    kind: Kind,
    #[arg(long, value_enum, default_value = "paper")]
    size: Size,
    /// Samples per step, in [1, 65536].
    #[arg(long, default_value_t = 80, allow_negative_numbers = true, value_parser = flags::count(1, MAX_BATCH))]
    batch: usize,
    /// Steps timed (the first is a warm-up), in [2, 1000000].
    #[arg(long, default_value_t = 20, allow_negative_numbers = true, value_parser = flags::count(2, 1_000_000))]
    steps: usize,
    /// Data-parallel threads: each step's batch is cut into this many shards whose losses and
    /// gradients run on their own threads, then averaged into one optimiser step (docs/training.md).
    /// Default: the cores this process may use (at most 8). A resumed run keeps its own. In [1, 256].
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(1, 256))]
    threads: Option<usize>,
    #[arg(long, value_enum, default_value = "cpu")]
    device: Device,
    /// Train on this dataset with `nina-train train`'s default shapes for it (chunk 10, vlm_dim 64,
    /// task embedding 16, encoder hidden 128) instead of random data at the paper's encoder size.
    #[arg(long)]
    data: Option<PathBuf>,
    /// NinA-Transformer conditioner dropout, in [0, 1).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true, value_parser = flags::fraction())]
    dropout: f64,
    /// Write one JSON record (kind, shapes, parameters, samples/s, first and last loss, backend).
    #[arg(long)]
    json: Option<PathBuf>,
}

/// `--threads`' default: on a CPU device the cores this process may use (at most 8); 1 on a GPU
/// (one device, one stream) and for a NinA-Transformer with conditioner dropout (whose shards
/// could not share one dropout stream reproducibly).
fn threads_for(kind: Kind, dropout: f64, device: Device) -> usize {
    if (kind == Kind::NinaTransformer && dropout > 0.0)
        || matches!(device, Device::Wgpu | Device::Cuda)
    {
        return 1;
    }
    std::thread::available_parallelism().map_or(1, |n| n.get().min(8))
}

/// The most steps a run (or `--extend-to`, `--cooldown`, `--checkpoint-every`) may give.
const MAX_STEPS: usize = 100_000_000;
/// The largest batch.
const MAX_BATCH: usize = 1 << 16;
/// The widest encoder layer (`--vlm-dim`, `--encoder-hidden`): 8192 x 8192 f32 weights are 256 MiB.
const MAX_WIDTH: usize = 8192;

fn main() -> Result<()> {
    // A flag's value out of its range is one `error:` line and exit code 1.
    let cli: Cli = flags::parse();
    match cli.cmd {
        Cmd::Train(a) => match a.device {
            Device::Cpu => train::<nina_train::CpuBackend>(a, Default::default()),
            Device::Ndarray => train::<nina_train::NdarrayBackend>(a, Default::default()),
            Device::Wgpu => train::<nina_train::WgpuBackend>(a, Default::default()),
            Device::Cuda => cuda(|| train::<cuda_backend::B>(a, Default::default())),
        },
        Cmd::Eval(a) => evaluate(a),
        Cmd::Throughput(a) => match a.device {
            Device::Cpu => throughput::<nina_train::CpuBackend>(a, Default::default()),
            Device::Ndarray => throughput::<nina_train::NdarrayBackend>(a, Default::default()),
            Device::Wgpu => throughput::<nina_train::WgpuBackend>(a, Default::default()),
            Device::Cuda => cuda(|| throughput::<cuda_backend::B>(a, Default::default())),
        },
    }
}

#[cfg(feature = "cuda")]
mod cuda_backend {
    pub type B = nina_train::CudaBackend;
}
#[cfg(not(feature = "cuda"))]
mod cuda_backend {
    pub type B = nina_train::CpuBackend;
}

fn cuda(f: impl FnOnce() -> Result<()>) -> Result<()> {
    if cfg!(feature = "cuda") {
        f()
    } else {
        bail!("this nina-train was built without CUDA: cargo build --release -p nina-train --features cuda")
    }
}

fn card(
    a: &TrainArgs,
    arch: &Arch,
    data: &Dataset,
    state: &nina_train::trainer::State,
    wall_s: f64,
    metrics: Option<&eval::Report>,
    backend: &str,
) -> serde_json::Value {
    let m = &data.meta;
    // The run's own hyperparameters: on --resume the command line's defaults are not what it used.
    let h = &state.hyper;
    serde_json::json!({
        "name": a.name.clone().unwrap_or_else(|| format!("{}-{}", data.name, arch.kind.as_str())),
        "kind": arch.kind.as_str(),
        "data": {
            "name": data.name, "file": a.data.display().to_string(), "source": m["source"], "license": m["license"],
            "tasks": data.tasks, "multimodal_tasks": data.multimodal,
            "action_to_state": m["action_to_state"], "position_scale": m["position_scale"], "dt": m["dt"],
            "train_episodes": data.episodes.iter().filter(|e| !e.held_out).count(),
            "held_out_episodes": data.episodes.iter().filter(|e| e.held_out).count(),
        },
        "training": {
            "steps": state.step, "batch": h.batch, "peak_lr": h.lr, "schedule": "tri-stage (0.05, 0.1, 0.85), cosine",
            "cooldown_steps": h.cooldown,
            "optimizer": "AdamW (0.9, 0.95), eps 1e-8", "weight_decay": h.weight_decay, "sigma": h.sigma,
            "noise_clamp": h.noise_clamp,
            // The settings above are the run's last; these say from which step each resume changed them.
            "reschedules": state.reschedules.iter()
                .map(|(step, r)| serde_json::json!({ "from_step": step, "changes": r }))
                .collect::<Vec<_>>(),
            "init": state.init,
            "dropout": if arch.kind == Kind::NinaTransformer { Some(h.dropout) } else { None },
            "ema": "decay 1 - (1 + k)^(-2/3), max 0.9999 (exported weights)", "seed": h.seed,
            "samples_per_s": state.samples_per_s, "wall_s": wall_s, "backend": backend,
            "threads": h.threads, "train_wall_s": state.wall_s,
            "epochs": state.step as f64 * h.batch as f64 / data.samples(false).len().max(1) as f64,
            "samples_seen": state.step * h.batch,
            "eval_every": h.eval_every, "patience": h.patience, "stopped_early_at": state.stopped_early,
        },
        "heldout_losses": state.heldout,
        "final_loss": state.losses.last().map(|l| l.1),
        "losses": state.losses,
        "metrics": metrics,
    })
}

fn train<B: AutodiffBackend>(a: TrainArgs, device: B::Device) -> Result<()> {
    let data =
        Arc::new(Dataset::open(&a.data).with_context(|| format!("loading {}", a.data.display()))?);
    let ckpt = nina_train::trainer::run_dir(&a.out);
    let mut t = if a.resume {
        let change = nina_train::Reschedule {
            extend_to: a.extend_to,
            cooldown: a.cooldown,
            noise_clamp: a.no_noise_clamp.then_some(false),
            sigma: a.sigma,
        };
        let t = Trainer::<B>::resume_with(&ckpt, data.clone(), device.clone(), change)?;
        let mut t = t;
        if let Some(n) = a.eval_every {
            t.state.hyper.eval_every = n;
        }
        if let Some(n) = a.patience {
            t.state.hyper.patience = n;
        }
        if let Some(n) = a.threads.filter(|&n| n != t.state.hyper.threads) {
            bail!(
                "--threads {n}: a resumed run keeps its own shard count ({}), so that it stays the same run",
                t.state.hyper.threads
            );
        }
        eprintln!(
            "resumed {} at step {}/{}{}{}{} (action noise sigma {}, learning rate now {:.3e})",
            ckpt.display(),
            t.state.step,
            t.state.hyper.steps,
            if a.extend_to.is_some() {
                ", extended"
            } else {
                ""
            },
            match t.state.hyper.cooldown {
                0 => String::new(),
                n => format!(", cooldown over the last {n} steps"),
            },
            if t.state.hyper.noise_clamp {
                ""
            } else {
                ", noised chunks not clamped"
            },
            t.state.hyper.sigma,
            t.lr()
        );
        t
    } else {
        let hyper = Hyper {
            steps: a.steps,
            batch: a.batch,
            lr: a.lr,
            weight_decay: a.weight_decay,
            sigma: a.sigma.unwrap_or(Hyper::default().sigma),
            seed: a.seed,
            checkpoint_every: a.checkpoint_every,
            dropout: a.dropout,
            cooldown: a.cooldown.unwrap_or(0),
            noise_clamp: !a.no_noise_clamp,
            threads: a
                .threads
                .unwrap_or_else(|| threads_for(a.kind, a.dropout, a.device)),
            eval_every: a.eval_every.unwrap_or(0),
            patience: a.patience.unwrap_or(0),
        };
        let data_path = a.data.display().to_string();
        match &a.init {
            None => {
                // Fresh weights: the architecture from the command line (with --init, the file's).
                let arch = Arch {
                    kind: a.kind,
                    size: a.size,
                    horizon: a.horizon,
                    action_dim: data.action_dim,
                    encoder: nina_train::encoder_for(&data, a.task_dim, a.encoder_hidden),
                    vlm_dim: a.vlm_dim,
                    flow_steps: a.flow_steps,
                };
                Trainer::<B>::new(arch, hyper, data.clone(), &data_path, device.clone())?
            }
            Some(init) => {
                let t = Trainer::<B>::from_export(
                    init,
                    hyper,
                    data.clone(),
                    &data_path,
                    device.clone(),
                )
                .with_context(|| format!("--init {}", init.display()))?;
                if t.state.arch.kind != a.kind {
                    bail!(
                        "--kind {} but --init {} is a {} policy",
                        a.kind.as_str(),
                        init.display(),
                        t.state.arch.kind.as_str()
                    );
                }
                if let Some(i) = &t.state.init {
                    eprintln!("starting from {i}");
                }
                t
            }
        }
    };
    let arch = t.state.arch.clone();
    eprintln!(
        "training {} ({:?}) on {} ({} training samples)",
        arch.kind.as_str(),
        arch.size,
        data.name,
        data.samples(false).len()
    );
    let t0 = Instant::now();
    t.run(&ckpt, a.quiet)?;
    let wall = t0.elapsed().as_secs_f64();
    let ema = t.valid_ema();
    let out = a
        .export
        .clone()
        .unwrap_or_else(|| a.out.join("model.safetensors"));
    // Export, then (optionally) evaluate the exported file exactly as users load it.
    let backend = std::any::type_name::<B>();
    let provisional = card(&a, &arch, &data, &t.state, wall, None, backend);
    export::save(&ema, &arch, provisional, None, &out)?;
    let metrics = if a.eval {
        Some(evaluate_file(&out, &data, 0, 1.0, eval::Split::HeldOut)?)
    } else {
        None
    };
    export::save(
        &ema,
        &arch,
        card(&a, &arch, &data, &t.state, wall, metrics.as_ref(), backend),
        None,
        &out,
    )?;
    eprintln!(
        "done: {} steps in {wall:.1} s ({:.0} samples/s), final loss {:.4}; wrote {}",
        t.state.step,
        t.state.samples_per_s,
        t.state.losses.last().map_or(f64::NAN, |l| l.1),
        out.display()
    );
    if let Some(m) = metrics {
        println!("{}", serde_json::to_string_pretty(&m)?);
    }
    Ok(())
}

fn evaluate_file(
    path: &PathBuf,
    data: &Dataset,
    seed: u64,
    temperature: f32,
    split: eval::Split,
) -> Result<eval::Report> {
    type Inner = burn::backend::NdArray<f32>;
    let device = Default::default();
    let (policy, arch, nina) = export::load::<Inner>(path, &device)?;
    let horizon = match (&nina, &arch) {
        (Some(m), _) => m.config.act_window_size,
        (None, Some(a)) => a.horizon,
        _ => bail!("cannot tell the chunk length of {}", path.display()),
    };
    let kind = arch
        .as_ref()
        .map_or("nina".to_string(), |a| a.kind.as_str().to_string());
    let nll = match &nina {
        Some(m) => Some(eval::nll_per_dim(m, data, horizon, split)?),
        None => None,
    };
    let mut sampler: Box<dyn Sampler> = match nina {
        Some(m) => Box::new(NinaSampler {
            temperature,
            ..NinaSampler::new(m)
        }),
        None if temperature != 1.0 => {
            bail!("--temperature applies to NinA models only (this is a `{kind}` policy)")
        }
        None => Box::new(BurnSampler {
            policy,
            arch: arch.clone().expect("checked"),
            device,
        }),
    };
    let tasks = if data.meta_f64("action_to_state").is_some() {
        eval::rollouts(sampler.as_mut(), data, horizon, seed, split)?
    } else {
        Vec::new()
    };
    Ok(eval::Report {
        temperature,
        ..eval::report(&kind, nll, tasks, data, split)
    })
}

fn evaluate(a: EvalArgs) -> Result<()> {
    let data = Dataset::open(&a.data)?;
    let r = evaluate_file(&a.model, &data, a.seed, a.temperature, a.split)?;
    let text = serde_json::to_string_pretty(&r)?;
    println!("{text}");
    if let Some(p) = &a.json {
        std::fs::write(p, &text)?;
    }
    Ok(())
}

fn throughput<B: AutodiffBackend>(a: ThroughputArgs, device: B::Device) -> Result<()> {
    let (data, arch, label) = match &a.data {
        Some(p) => {
            let data = Dataset::open(p)?;
            let arch = Arch {
                kind: a.kind,
                size: a.size,
                horizon: 10,
                action_dim: data.action_dim,
                encoder: nina_train::encoder_for(&data, 16, 128),
                vlm_dim: 64,
                flow_steps: None,
            };
            (data, arch, p.display().to_string())
        }
        None => {
            let data = nina_train::data::synthetic(1024, 7, 10, 400, 1);
            let arch = Arch {
                kind: a.kind,
                size: a.size,
                horizon: 10,
                action_dim: 7,
                encoder: nina_train::encoder_for(&data, 16, 1024),
                vlm_dim: 1024,
                flow_steps: None,
            };
            (
                data,
                arch,
                "synthetic (a 1024->1024->1024 encoder)".to_string(),
            )
        }
    };
    let hyper = Hyper {
        steps: a.steps,
        batch: a.batch,
        lr: 1e-3,
        dropout: a.dropout,
        checkpoint_every: 0,
        threads: a
            .threads
            .unwrap_or_else(|| threads_for(a.kind, a.dropout, a.device)),
        ..Hyper::default()
    };
    let mut t = Trainer::<B>::new(arch.clone(), hyper, Arc::new(data), &label, device)?;
    let first = t.step();
    let t0 = Instant::now();
    let mut last = first;
    for _ in 1..a.steps {
        last = t.step();
    }
    let wall = t0.elapsed().as_secs_f64();
    let sps = ((a.steps - 1) * a.batch) as f64 / wall;
    let params = burn::module::Module::num_params(&t.valid());
    let backend = std::any::type_name::<B>();
    println!(
        "{} ({:?}, {params} parameters, data {label}), batch {}: {:.1} samples/s ({:.2} ms/step) on {backend}; loss {first:.4} -> {last:.4} over {} steps",
        a.kind.as_str(),
        a.size,
        a.batch,
        sps,
        a.batch as f64 / sps * 1e3,
        a.steps
    );
    anyhow::ensure!(
        first.is_finite() && last.is_finite(),
        "the loss is not finite ({first} -> {last})"
    );
    if let Some(p) = &a.json {
        let rec = serde_json::json!({
            "kind": a.kind.as_str(), "size": a.size, "data": label, "batch": a.batch,
            "steps": a.steps, "params": params, "samples_per_s": sps, "ms_per_step": a.batch as f64 / sps * 1e3,
            "loss_first": first, "loss_last": last, "backend": backend,
            "threads": t.state.hyper.threads,
        });
        std::fs::write(p, serde_json::to_string_pretty(&rec)?)?;
    }
    Ok(())
}
