//! `nina view`'s command: its flags, opening the policy and the GPU device, and the headless
//! screenshot loop; the window loop is `window.rs`.

#[cfg(feature = "window")]
use super::window;
use super::{lasa_data, render, rollout, rollout::Params, View};
use crate::flags;
use crate::outln;
use anyhow::{bail, Context, Result};
use nina_runtime::policy::PathKind;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Model file, or a preset name.
    model: String,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Task id (LASA: the shape, 0-29; default 13, Multi_Models_2, the README's example; others 0).
    #[arg(long, allow_negative_numbers = true, value_parser = flags::count(0, crate::sample::MAX_TASK))]
    task: Option<usize>,
    /// Samples per rollout (1-16).
    #[arg(long, short = 'k', default_value_t = 8, allow_negative_numbers = true, value_parser = flags::count(1, 16))]
    k: usize,
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    seed: u64,
    /// Scale of the base noise, in [0, 1000].
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = flags::float32(0.0, crate::sample::MAX_TEMPERATURE))]
    temperature: f32,
    /// The start state, comma-separated (LASA default 0.5,-0.3, the README's example; other models: the
    /// encoder's state mean).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_parser = flags::float(-1e6, 1e6))]
    start: Vec<f64>,
    /// Chunks per sample at most, in [1, 1000].
    #[arg(long, default_value_t = rollout::MAX_CHUNKS, allow_negative_numbers = true, value_parser = flags::count(1, 1000))]
    max_chunks: usize,
    /// The path and adapter for the policy; the drawing uses the same adapter.
    #[command(flatten)]
    run: crate::load::BackendFlags,
    /// Render offscreen (no window system) and write this PNG.
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// Frames to draw: headless, each frame re-samples the rollouts and draws them (the cost of dragging
    /// the start); in the window, close after this many frames.
    #[arg(long, allow_negative_numbers = true, value_parser = flags::int(1u64, 10_000_000))]
    frames: Option<u64>,
    /// Write the rollouts (every chunk's observation, seed, actions, log p), the timings and the backend.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Leave the timings out of the picture (the PNG is then the same on every run).
    #[arg(long)]
    no_timing_text: bool,
    /// Picture size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "960x680")]
    size: String,
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .context("--size: expected WIDTHxHEIGHT, e.g. 960x680")?;
    let (w, h): (u32, u32) = (w.parse()?, h.parse()?);
    if !(200..=8192).contains(&w) || !(200..=8192).contains(&h) {
        bail!("--size: each side must be 200 to 8192 pixels");
    }
    Ok((w, h))
}

impl View {
    fn open(a: &Args) -> Result<(View, Arc<nina_runtime::exec::wgsl::gpu::Gpu>)> {
        let backend = a.run.choice()?;
        let loaded = crate::load::loaded(&a.model, a.config.as_deref(), 0)?;
        let policy = crate::load::start(loaded, backend, a.run.adapter.as_deref())?;
        // The runtime opens each adapter once per process: on the wgsl path this is the policy's own
        // device (checked below).
        let gpu = nina_runtime::exec::wgsl::gpu::shared(a.run.adapter.as_deref(), true)
            .map_err(|e| anyhow::anyhow!("no wgpu adapter to draw with: {e}"))?;
        let b = policy.backend();
        let shared = b.path == PathKind::Wgsl && b.adapter.as_ref() == Some(&gpu.info);
        let lasa = lasa_data(&policy)?;
        let n_tasks = policy.encoder().map_or(1, |e| e.config.num_tasks.max(1));
        let start = if !a.start.is_empty() {
            a.start.clone()
        } else if lasa.is_some() {
            vec![0.5, -0.3]
        } else {
            policy
                .encoder()
                .map(|e| e.config.state_mean.iter().map(|&v| f64::from(v)).collect())
                .unwrap_or_else(|| vec![0.0; policy.config().vlm_dim])
        };
        let task = a.task.unwrap_or(if lasa.is_some() { 13 } else { 0 });
        anyhow::ensure!(task < n_tasks, "--task: the model has {n_tasks} tasks");
        let params = Params {
            start,
            task,
            k: a.k,
            temperature: a.temperature,
            seed: a.seed,
            max_chunks: a.max_chunks,
        };
        Ok((
            View {
                policy,
                model: a.model.clone(),
                lasa,
                params,
                rollout: None,
                n_tasks,
                draw_adapter: gpu.info.to_string(),
                shared,
                timings: !a.no_timing_text,
                fps: None,
                draw_ms: None,
                error: None,
            },
            gpu,
        ))
    }
}

pub fn run(a: Args) -> Result<()> {
    let (w, h) = parse_size(&a.size)?;
    let (mut view, gpu) = View::open(&a)?;
    if a.screenshot.is_none() {
        #[cfg(feature = "window")]
        return window::run(view, gpu, w, h, a.frames, a.json.as_deref());
        #[cfg(not(feature = "window"))]
        bail!("this nina was built without the `window` feature; headless: nina view MODEL --screenshot FILE.png");
    }
    let out = a.screenshot.as_ref().expect("checked");
    let frames = a.frames.unwrap_or(1).max(1);
    let mut renderer = render::Renderer::new(&gpu.device, &gpu.adapter, render::OFFSCREEN_FORMAT);
    let target = render::Offscreen::new(&gpu.device, w, h);
    let (mut rollout_ms, mut draw_ms) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    let mut pixels = None;
    for f in 0..frames {
        let last = f + 1 == frames;
        let r0 = Instant::now();
        view.resample();
        rollout_ms.push(r0.elapsed().as_secs_f64() * 1e3);
        if last && f > 0 {
            view.fps = Some(f as f64 / t0.elapsed().as_secs_f64());
        }
        let d0 = Instant::now();
        let canvas = view.paint(w, h);
        pixels = target.frame(&mut renderer, &gpu.device, &gpu.queue, &canvas, last)?;
        draw_ms.push(d0.elapsed().as_secs_f64() * 1e3);
        view.draw_ms = draw_ms.last().copied();
    }
    let total = t0.elapsed().as_secs_f64();
    let px = pixels.context("no frame was read back")?;
    render::write_png(out, w, h, &px)?;
    view.print();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // Draw-only rate: the frames after the first (the first pays for pipeline warm-up).
    let steady = if draw_ms.len() > 1 {
        &draw_ms[1..]
    } else {
        &draw_ms[..]
    };
    outln!(
        "{frames} frames in {:.1} ms: {:.1} fps re-sampling every frame (rollout {:.1} ms + draw {:.1} ms a frame); draw only {:.1} fps; {}x{} px, {} vertices, MSAA {}x",
        total * 1e3,
        frames as f64 / total,
        mean(&rollout_ms),
        mean(&draw_ms),
        1e3 / mean(steady),
        w,
        h,
        view.paint(w, h).vertex_count(),
        renderer.samples
    );
    eprintln!("wrote {}", out.display());
    if let Some(j) = &a.json {
        let (l, t, s) = View::plot_rect(w, h);
        let v = view.report(serde_json::json!({
            "mode": "screenshot", "frames": frames, "size": [w, h],
            "plot_px": [l, t, s], "msaa": renderer.samples,
            "fps_resample": frames as f64 / total,
            "fps_draw": 1e3 / mean(steady),
            "rollout_ms_mean": mean(&rollout_ms), "draw_ms_mean": mean(&draw_ms),
            "screenshot": out.display().to_string(),
        }));
        std::fs::write(j, serde_json::to_string(&v)?)
            .with_context(|| format!("cannot write {}", j.display()))?;
    }
    Ok(())
}
