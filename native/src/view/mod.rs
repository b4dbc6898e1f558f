//! `nina view MODEL`: what the browser demo shows, drawn natively with wgpu: K sampled closed-loop
//! rollouts from a start point, the held-out demonstration, the goal, each sample's log p, and a status
//! line with the backend, the adapter and the latency per call. In a window (winit) with keys and the
//! mouse, or headless (`--screenshot FILE.png --frames N`: offscreen, no window system, a PNG).
//! About 560 lines: the scene, its drawing and the window's event loop share one state struct; the
//! command line is view/command.rs, the window glue window.rs, the rollout rollout.rs, the drawing
//! paint.rs and render.rs.
//!
//! # Design
//!
//! * **Same numbers as `nina sample`.** The policy opens through the CLI's front door
//!   (`crate::load::start`, `--backend`/`--adapter` as every command) and every chunk is one
//!   `Policy::prepare` + `Policy::execute` with `Noise::Seed` (rollout.rs): the first call of a rollout is
//!   exactly `nina sample --obs START --task T --n K --seed S --temperature TEMP`, and the re-plans use the
//!   demo page's `mixSeed`, so the paths are the browser's too.
//! * **One device.** The drawing device is `nina_runtime::exec::wgsl::gpu::shared(adapter, true)`: the
//!   runtime opens each adapter once per process and hands every caller the same `Arc<Gpu>`, so on the
//!   wgsl path the policy's fused kernels (`WgslExec`, built by the same call) and the view's render
//!   pipeline share one `wgpu::Device` and `wgpu::Queue`. The view checks that the policy's adapter is
//!   the drawing adapter and says so in the status line (`same device`); on the CPU path the device only
//!   draws. The window's surface is created from that device's instance and adapter.
//! * **Buffers and passes, per frame.** The fused kernels run as they do for `nina sample`: a context
//!   dispatch and one flow dispatch (NinA-MLP) into the executor's own storage buffers, copied to its
//!   staging buffer and mapped, because the closed loop needs the state on the CPU anyway: each re-plan's
//!   observation is the integrated state, which the encoder (CPU) and the stop rule read. So the chunk is
//!   *not* integrated on the GPU and the actions do not go from the compute output buffer to the vertex
//!   buffer directly: that would need the executor to expose its output buffer and a GPU encoder, i.e.
//!   runtime changes, and it would break the guarantee that these are `nina sample`'s numbers. The view
//!   then integrates on the CPU (f64, as the page), builds triangles (paint.rs: a few thousand vertices:
//!   lines, discs, rings, 6x13 bitmap text) and uploads them with one `queue.write_buffer` into one
//!   vertex buffer, plus a 80-byte uniform (glam's orthographic matrix); one render pass (4x MSAA
//!   resolved into the surface or the offscreen RGBA8 texture), two draws (the plot under a scissor
//!   rectangle, then the panel), one submission. Headless adds a texture-to-buffer copy for the PNG.
//! * **Text** is drawn with the misc-fixed 6x13 bitmap font (public domain, font.rs); everything drawn is
//!   also printed to stdout and written with `--json`.
//! * **Models without a 2-D picture** (MetaWorld: state 39, action 4) get one plot per action dimension:
//!   the K sampled chunks' values over the T steps, for the observation `--start` (default: the
//!   encoder's state mean).

// Without the window the keys' helpers go unused.
#![cfg_attr(not(feature = "window"), allow(dead_code))]

mod command;
mod font;
mod paint;
mod render;
mod rollout;
#[cfg(feature = "window")]
mod window;

use crate::outln;
use anyhow::{Context, Result};
pub use command::{run, Args};
use glam::{DAffine2, DVec2, Vec2};
use nina_runtime::policy::BackendInfo;
use nina_runtime::policy::Policy;
use paint::{hex, sample_color, to_px, Canvas};
use rollout::{Params, Rollout};

/// The LASA plot shows the square [-PLOT_EXTENT, PLOT_EXTENT]^2 of states.
const PLOT_EXTENT: f64 = 1.0;

/// The held-out demonstrations the page draws (web/tools/export_demos.py), built in.
const LASA_DEMOS: &str = include_str!("lasa_demos.json");

/// A LASA shape's held-out demonstration.
struct Shape {
    index: usize,
    name: String,
    multimodal: bool,
    demo: Vec<[f64; 2]>,
}

/// What the 2-D picture needs.
struct Lasa {
    shapes: Vec<Shape>,
    a2s: f64,
    a2s_source: &'static str,
}

/// Everything a frame is drawn from.
pub(crate) struct View {
    pub policy: Policy,
    pub model: String,
    lasa: Option<Lasa>,
    pub params: Params,
    pub rollout: Option<Rollout>,
    pub n_tasks: usize,
    /// The drawing adapter, and whether the policy runs on that same device.
    pub draw_adapter: String,
    pub shared: bool,
    pub timings: bool,
    /// Frames per second as last measured, and the last frame's draw time.
    pub fps: Option<f64>,
    pub draw_ms: Option<f64>,
    pub error: Option<String>,
}

fn lasa_data(policy: &Policy) -> Result<Option<Lasa>> {
    let cfg = policy.config();
    let state_dim = policy.encoder().map(|e| e.config.state_dim);
    if cfg.action_dim != 2 || state_dim != Some(2) {
        return Ok(None);
    }
    let v: serde_json::Value = serde_json::from_str(LASA_DEMOS).context("lasa_demos.json")?;
    let mut shapes = Vec::new();
    for s in v["shapes"].as_array().context("lasa_demos.json: shapes")? {
        let demo = s["demo"]
            .as_array()
            .context("lasa_demos.json: demo")?
            .iter()
            .map(|p| [p[0].as_f64().unwrap_or(0.0), p[1].as_f64().unwrap_or(0.0)])
            .collect();
        shapes.push(Shape {
            index: s["index"].as_u64().unwrap_or(shapes.len() as u64) as usize,
            name: s["name"].as_str().unwrap_or("?").to_string(),
            multimodal: s["multimodal"].as_bool().unwrap_or(false),
            demo,
        });
    }
    // The page's rule (app.js actionToState): the model card's data.action_to_state, else the file's.
    let card = policy
        .info()
        .model_card
        .as_ref()
        .and_then(|c| c["data"]["action_to_state"].as_f64())
        .filter(|&a| a > 0.0);
    let (a2s, a2s_source) = match card {
        Some(a) => (a, "model card"),
        None => (
            v["action_to_state"]
                .as_f64()
                .context("lasa_demos.json: action_to_state")?,
            "lasa_demos.json",
        ),
    };
    Ok(Some(Lasa {
        shapes,
        a2s,
        a2s_source,
    }))
}

impl View {
    /// Samples the rollouts for the current parameters (an error is kept and shown, not fatal).
    pub fn resample(&mut self) {
        let r = match &self.lasa {
            Some(l) => rollout::lasa(&mut self.policy, &self.params, l.a2s),
            None => rollout::chunks(&mut self.policy, &self.params),
        };
        match r {
            Ok(r) => {
                self.rollout = Some(r);
                self.error = None;
            }
            Err(e) => {
                self.rollout = None;
                self.error = Some(format!("{e:#}"));
            }
        }
    }

    pub fn is_lasa(&self) -> bool {
        self.lasa.is_some()
    }

    /// The LASA shape count (tasks), for the keys.
    pub fn tasks(&self) -> usize {
        self.lasa
            .as_ref()
            .map_or(self.n_tasks, |l| l.shapes.len().min(self.n_tasks))
    }

    /// The start at the held-out demonstration's first point.
    pub fn demo_start(&mut self) {
        if let Some(l) = &self.lasa {
            if let Some(p) = l.shapes.get(self.params.task).and_then(|s| s.demo.first()) {
                self.params.start = vec![p[0], p[1]];
            }
        }
    }

    /// The plot's square (left, top, size) in a w x h picture.
    pub fn plot_rect(w: u32, h: u32) -> (f64, f64, f64) {
        let m = 20.0;
        let panel = 320.0_f64.min(f64::from(w) * 0.4);
        let size = (f64::from(w) - panel - 2.0 * m)
            .min(f64::from(h) - 2.0 * m - 36.0)
            .max(50.0);
        (m, m, size)
    }

    pub fn transform(w: u32, h: u32) -> DAffine2 {
        let (l, t, s) = Self::plot_rect(w, h);
        paint::plot_transform(l, t, s)
    }

    /// The state under pixel (x, y), kept inside the plotted square [-1, 1]^2 (the page's
    /// fromEvent).
    pub fn state_at(w: u32, h: u32, x: f64, y: f64) -> [f64; 2] {
        let from_px = DAffine2::inverse(&Self::transform(w, h));
        let p = from_px.transform_point2(DVec2::new(x, y));
        let inside = |v: f64| v.clamp(-PLOT_EXTENT, PLOT_EXTENT);
        [inside(p.x), inside(p.y)]
    }

    fn backend_text(b: &BackendInfo) -> String {
        match &b.adapter {
            Some(a) => format!(
                "{} on {} ({}, {})",
                b.path, a.name, a.backend, a.device_type
            ),
            None => format!("{} on the CPU", b.path),
        }
    }

    /// The status line, in two parts: the backend, adapter and drawing device; the latency per call
    /// and the frame rate.
    pub fn status(&self) -> (String, String) {
        let b = self.policy.backend();
        let mut dev = Self::backend_text(b);
        if self.shared {
            dev += ", drawn on the same wgpu device";
        } else {
            dev += &format!(", drawn on {}", self.draw_adapter);
        }
        let mut t = String::new();
        if let Some(r) = &self.rollout {
            if self.timings {
                t += "per call:";
                if let Some(m) = rollout::median_ms(&r.calls, true) {
                    t += &format!(" n={} {m:.2} ms", self.params.k);
                }
                if let Some(m) = rollout::median_ms(&r.calls, false) {
                    t += &format!(", n=1 {m:.2} ms (median)");
                }
                t += &format!(" | rollout {} calls {:.1} ms", r.calls.len(), r.ms);
                if let Some(f) = self.fps {
                    t += &format!(" | {f:.1} fps");
                }
                if let Some(d) = self.draw_ms {
                    t += &format!(" | draw {d:.1} ms");
                }
            } else {
                t += &format!("rollout {} calls (timings left out)", r.calls.len());
            }
        }
        (dev, t)
    }

    pub fn status_line(&self) -> String {
        let (a, b) = self.status();
        if b.is_empty() {
            a
        } else {
            format!("{a} | {b}")
        }
    }

    /// One frame's geometry.
    pub fn paint(&self, w: u32, h: u32) -> Canvas {
        let mut c = Canvas::new(w, h);
        let (l, t, size) = Self::plot_rect(w, h);
        match &self.lasa {
            Some(lasa) => self.paint_lasa(&mut c, lasa, w, h),
            None => self.paint_chunks(&mut c, l, t, size),
        }
        c.end_clipped([0, 0, (l + size + 20.0) as u32, (t + size + 20.0) as u32]);
        self.paint_panel(&mut c, (l + size + 30.0) as f32, t as f32, w, h);
        c
    }

    fn paint_lasa(&self, c: &mut Canvas, lasa: &Lasa, w: u32, h: u32) {
        let g = Self::transform(w, h);
        let px = |x: f64, y: f64| to_px(&g, [x, y]);
        let (_, _, size) = Self::plot_rect(w, h);
        let u = (size / 600.0) as f32;
        // grid and the [-1, 1]^2 box (app.js draw())
        let mut v = -1.0;
        while v <= 1.0001 {
            c.line(px(v, -1.0), px(v, 1.0), u, hex(0xeeeeea));
            c.line(px(-1.0, v), px(1.0, v), u, hex(0xeeeeea));
            v += 0.25;
        }
        c.line(px(0.0, -1.0), px(0.0, 1.0), u, hex(0xd0d0ca));
        c.line(px(-1.0, 0.0), px(1.0, 0.0), u, hex(0xd0d0ca));
        let tl = px(-1.0, 1.0);
        c.rect_stroke(tl.x, tl.y, size as f32, size as f32, u, hex(0xb8b8b0));
        let label = hex(0x9a9a94);
        c.text(
            px(-1.0, 0.0).x + 2.0 * u,
            px(0.0, 0.0).y - 15.0 * u,
            "-1",
            1.0,
            label,
        );
        c.text(
            px(1.0, 0.0).x - 9.0 * u,
            px(0.0, 0.0).y - 15.0 * u,
            "1",
            1.0,
            label,
        );
        c.text(
            px(0.0, 0.0).x + 3.0 * u,
            px(0.0, 1.0).y + 2.0 * u,
            "1",
            1.0,
            label,
        );
        // the held-out demonstration, faint: rgba(60,60,60,0.22) over white, opaque
        if let Some(shape) = lasa.shapes.get(self.params.task) {
            let pts: Vec<Vec2> = shape.demo.iter().map(|p| to_px(&g, *p)).collect();
            c.polyline(&pts, 6.0 * u, hex(0xd4d4d4));
            let mm = if shape.multimodal {
                " (multimodal)"
            } else {
                ""
            };
            let title = format!("{}: {}{mm}", shape.index, shape.name);
            c.text(tl.x + 6.0 * u, tl.y + 6.0 * u, &title, 1.0, hex(0x55554f));
        }
        // the goal: the origin, drawn at the "near" radius
        let goal_r = (3.0 * u).max((rollout::NEAR / 2.0 * size) as f32);
        c.ring(px(0.0, 0.0), goal_r, 1.2 * u, hex(0x444444));
        if let Some(r) = &self.rollout {
            for (i, s) in r.samples.iter().enumerate() {
                let col = sample_color(i);
                let pts: Vec<Vec2> = s
                    .states
                    .iter()
                    .filter(|p| p[0].is_finite() && p[1].is_finite())
                    .map(|p| to_px(&g, *p))
                    .collect();
                c.polyline(&pts, 2.0 * u, col);
                for &k in &s.replans {
                    if k > 0 && k + 1 < s.states.len() && s.states[k][0].is_finite() {
                        c.disc(to_px(&g, s.states[k]), 2.0 * u, col);
                    }
                }
                if let Some(last) = pts.last() {
                    c.disc(*last, 4.0 * u, col);
                }
            }
        }
        let st = &self.params.start;
        c.ring(px(st[0], st[1]), 7.0 * u, 2.0 * u, hex(0x111111));
    }

    fn paint_chunks(&self, c: &mut Canvas, l: f64, t: f64, size: f64) {
        let cfg = self.policy.config();
        let (tt, d) = (cfg.act_window_size, cfg.action_dim);
        let gap = 14.0;
        let hgt = (size - gap * (d as f64 - 1.0)) / d as f64;
        for dim in 0..d {
            let top = t + dim as f64 * (hgt + gap);
            // x: step 0..T-1 across the square; y: [-1, 1] up.
            let g = DAffine2::from_translation(DVec2::new(l, top + hgt / 2.0))
                * DAffine2::from_scale(DVec2::new(size / (tt.max(2) - 1) as f64, -hgt / 2.0));
            let p = |x: f64, y: f64| to_px(&g, [x, y]);
            c.rect(l as f32, top as f32, size as f32, hgt as f32, hex(0xfbfbf9));
            c.line(p(0.0, 0.0), p((tt - 1) as f64, 0.0), 1.0, hex(0xd0d0ca));
            for k in 0..tt {
                c.line(p(k as f64, -1.0), p(k as f64, 1.0), 1.0, hex(0xeeeeea));
            }
            c.rect_stroke(
                l as f32,
                top as f32,
                size as f32,
                hgt as f32,
                1.0,
                hex(0xb8b8b0),
            );
            if let Some(r) = &self.rollout {
                for (i, s) in r.samples.iter().enumerate() {
                    let col = sample_color(i);
                    let pts: Vec<Vec2> = (0..tt)
                        .map(|k| p(k as f64, f64::from(s.chunks[0][k * d + dim])))
                        .collect();
                    c.polyline(&pts, 2.0, col);
                    for q in &pts {
                        c.disc(*q, 2.5, col);
                    }
                }
            }
            let label = format!("action[{dim}]  (+1 top, -1 bottom; steps 0-{})", tt - 1);
            c.rect(
                l as f32 + 2.0,
                top as f32 + 2.0,
                label.len() as f32 * 6.0 + 6.0,
                15.0,
                hex(0xfbfbf9),
            );
            c.text(l as f32 + 5.0, top as f32 + 3.0, &label, 1.0, hex(0x55554f));
        }
    }

    fn paint_panel(&self, c: &mut Canvas, x: f32, y: f32, w: u32, h: u32) {
        let ink = hex(0x222222);
        let soft = hex(0x666660);
        let mut yy = y;
        let line = |c: &mut Canvas, yy: &mut f32, s: &str, col| {
            c.text(x, *yy, s, 1.0, col);
            *yy += 16.0;
        };
        c.text(x, yy, "nina view", 2.0, ink);
        yy += 32.0;
        let name = std::path::Path::new(&self.model)
            .file_name()
            .map_or(self.model.clone(), |f| f.to_string_lossy().into_owned());
        line(c, &mut yy, &name, soft);
        let p = &self.params;
        match &self.lasa {
            Some(l) => {
                if let Some(s) = l.shapes.get(p.task) {
                    let mm = if s.multimodal { " (multimodal)" } else { "" };
                    line(
                        c,
                        &mut yy,
                        &format!("task {}: {}{mm}", s.index, s.name),
                        ink,
                    );
                }
                line(
                    c,
                    &mut yy,
                    &format!("start ({:+.3}, {:+.3})", p.start[0], p.start[1]),
                    ink,
                );
            }
            None => {
                line(c, &mut yy, &format!("task {}", p.task), ink);
                line(
                    c,
                    &mut yy,
                    &format!("observation: {} values", p.start.len()),
                    ink,
                );
            }
        }
        line(
            c,
            &mut yy,
            &format!(
                "K {}  temperature {:.2}  seed {}",
                p.k, p.temperature, p.seed
            ),
            ink,
        );
        yy += 8.0;
        if let Some(e) = &self.error {
            for chunk in e.as_bytes().chunks(48) {
                line(c, &mut yy, &String::from_utf8_lossy(chunk), hex(0xb00020));
            }
        }
        if let Some(r) = &self.rollout {
            let head = if self.is_lasa() {
                "     log p: 1st chunk  mean  chunks"
            } else {
                "     log p of the chunk"
            };
            line(c, &mut yy, head, soft);
            for (i, s) in r.samples.iter().enumerate() {
                let col = sample_color(i);
                c.rect(x, yy + 2.0, 10.0, 9.0, col);
                let first = s.logps.first().copied().unwrap_or(f32::NAN);
                let text = if self.is_lasa() {
                    let mean = s.logps.iter().map(|&v| f64::from(v)).sum::<f64>()
                        / s.logps.len().max(1) as f64;
                    format!(
                        "s{i:<2}  {first:+8.2}  {mean:+7.2}  {:>2} {}",
                        s.logps.len(),
                        s.status
                    )
                } else {
                    format!("s{i:<2}  {first:+8.2}")
                };
                c.text(x + 16.0, yy, &text, 1.0, ink);
                yy += 16.0;
            }
        }
        yy += 8.0;
        let keys: &[&str] = if self.is_lasa() {
            &[
                "left/right  task      up/down  K",
                "[ ]  temperature      , .  seed",
                "d  start at the demo  click/drag  start",
                "q / Esc  quit",
            ]
        } else {
            &[
                "left/right  task      up/down  K",
                "[ ]  temperature      , .  seed",
                "q / Esc  quit",
            ]
        };
        for k in keys {
            line(c, &mut yy, k, soft);
        }
        // status line across the bottom
        let (dev, times) = self.status();
        let sy = h as f32 - 34.0;
        c.rect(0.0, sy - 4.0, w as f32, 38.0, hex(0xf3f3ef));
        c.text(8.0, sy, &dev, 1.0, ink);
        c.text(8.0, sy + 16.0, &times, 1.0, ink);
    }

    /// What was drawn, for stdout and --json.
    pub fn report(&self, extra: serde_json::Value) -> serde_json::Value {
        let b = self.policy.backend();
        let cfg = self.policy.config();
        let mut v = serde_json::json!({
            "model": self.model,
            "kind": self.policy.kind().as_str(),
            "picture": if self.is_lasa() { "lasa" } else { "chunks" },
            "task": self.params.task, "k": self.params.k, "seed": self.params.seed,
            "temperature": self.params.temperature, "start": self.params.start,
            "max_chunks": self.params.max_chunks,
            "shape": [cfg.act_window_size, cfg.action_dim],
            "backend": b.to_string(), "path": b.path.as_str(),
            "adapter": b.adapter.as_ref().map(|a| a.to_string()),
            "draw_adapter": self.draw_adapter, "shared_device": self.shared,
            "status_line": self.status_line(),
        });
        if let Some(l) = &self.lasa {
            v["action_to_state"] = l.a2s.into();
            v["action_to_state_source"] = l.a2s_source.into();
        }
        if let Some(r) = &self.rollout {
            v["rollout"] = serde_json::to_value(r).unwrap_or_default();
            v["median_call_ms"] = serde_json::json!({
                "n_k": rollout::median_ms(&r.calls, true),
                "n_1": rollout::median_ms(&r.calls, false),
            });
        }
        if let serde_json::Value::Object(m) = extra {
            for (k, x) in m {
                v[k] = x;
            }
        }
        v
    }

    /// The samples on stdout, as `nina sample` prints them.
    pub fn print(&self) {
        outln!("{}", self.status_line());
        if let Some(e) = &self.error {
            outln!("error: {e}");
        }
        if let Some(r) = &self.rollout {
            for (i, s) in r.samples.iter().enumerate() {
                let lps: Vec<String> = s.logps.iter().map(|v| format!("{v:.4}")).collect();
                match s.states.last() {
                    Some(end) => outln!(
                        "sample {i}: {} chunks, {}, ends at ({:+.4}, {:+.4}), log p per chunk: {}",
                        s.logps.len(),
                        s.status,
                        end[0],
                        end[1],
                        lps.join(" ")
                    ),
                    None => outln!("sample {i}: log p = {}", lps.join(" ")),
                }
            }
        }
    }
}
