//! The window: winit (X11 on Linux; XWayland serves Wayland desktops) and a wgpu surface created from
//! the policy's own instance and adapter, so the frame is drawn on the device the kernels run on.
//! Redraws continuously (FIFO present: the display's frame rate); re-samples only when a parameter or
//! the start changed, at most once a frame (dragging re-samples every frame).
//!
//! Keys: left/right task (the start moves to the shape's demonstration start, as on the page), up/down
//! K, `[` `]` temperature -/+ 0.1, `,` `.` seed -/+ 1, `d` start at the demonstration, `q`/Esc quit.
//! Mouse: click or drag in the plot moves the start.

use super::render::Renderer;
use super::View;
use anyhow::{Context, Result};
use nina_runtime::exec::wgsl::gpu::Gpu;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;
use winit::application::ApplicationHandler;
use winit::dpi::{PhysicalPosition, PhysicalSize};
use winit::event::{ElementState, MouseButton, WindowEvent};
use winit::event_loop::{ActiveEventLoop, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Window, WindowId};

struct Shown {
    window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    config: wgpu::SurfaceConfiguration,
    renderer: Renderer,
}

struct App {
    view: View,
    gpu: Arc<Gpu>,
    size: (u32, u32),
    shown: Option<Shown>,
    dirty: bool,
    frames: u64,
    max_frames: Option<u64>,
    /// Frame times in the last second, for the fps figure.
    recent: Vec<Instant>,
    started: Option<Instant>,
    cursor: PhysicalPosition<f64>,
    dragging: bool,
    error: Option<anyhow::Error>,
}

impl App {
    fn open(&mut self, el: &ActiveEventLoop) -> Result<()> {
        let attrs = Window::default_attributes()
            .with_title(format!("nina view {}", self.view.model))
            .with_inner_size(PhysicalSize::new(self.size.0, self.size.1));
        let window = Arc::new(el.create_window(attrs).context("creating the window")?);
        let surface = self
            .gpu
            .instance
            .create_surface(window.clone())
            .context("creating the wgpu surface")?;
        let caps = surface.get_capabilities(&self.gpu.adapter);
        let format = *caps.formats.first().with_context(|| {
            format!(
                "the policy's adapter ({}) cannot present to this window",
                self.gpu.info
            )
        })?;
        let sz = window.inner_size();
        let config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            format,
            width: sz.width.max(1),
            height: sz.height.max(1),
            present_mode: wgpu::PresentMode::Fifo,
            desired_maximum_frame_latency: 2,
            alpha_mode: caps.alpha_modes[0],
            view_formats: vec![],
        };
        surface.configure(&self.gpu.device, &config);
        let renderer = Renderer::new(&self.gpu.device, &self.gpu.adapter, format);
        window.request_redraw();
        self.shown = Some(Shown {
            window,
            surface,
            config,
            renderer,
        });
        self.started = Some(Instant::now());
        Ok(())
    }

    fn redraw(&mut self, el: &ActiveEventLoop) -> Result<()> {
        if self.dirty {
            self.view.resample();
            self.dirty = false;
        }
        let Some(s) = self.shown.as_mut() else {
            return Ok(());
        };
        let (w, h) = (s.config.width, s.config.height);
        let d0 = Instant::now();
        let frame = match s.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(f)
            | wgpu::CurrentSurfaceTexture::Suboptimal(f) => f,
            wgpu::CurrentSurfaceTexture::Outdated | wgpu::CurrentSurfaceTexture::Lost => {
                s.surface.configure(&self.gpu.device, &s.config);
                s.window.request_redraw();
                return Ok(());
            }
            _ => {
                s.window.request_redraw();
                return Ok(());
            }
        };
        let canvas = self.view.paint(w, h);
        let view = frame.texture.create_view(&Default::default());
        let mut enc = self.gpu.device.create_command_encoder(&Default::default());
        s.renderer
            .record(&self.gpu.device, &self.gpu.queue, &mut enc, &canvas, &view);
        self.gpu.queue.submit(Some(enc.finish()));
        s.window.pre_present_notify();
        frame.present();
        self.view.draw_ms = Some(d0.elapsed().as_secs_f64() * 1e3);
        let now = Instant::now();
        self.recent.push(now);
        self.recent
            .retain(|t| now.duration_since(*t).as_secs_f64() < 1.0);
        if self.recent.len() > 1 {
            let span = now.duration_since(self.recent[0]).as_secs_f64();
            self.view.fps = Some((self.recent.len() - 1) as f64 / span.max(1e-9));
        }
        self.frames += 1;
        if self.max_frames.is_some_and(|m| self.frames >= m) {
            el.exit();
        } else {
            s.window.request_redraw();
        }
        Ok(())
    }

    fn key(&mut self, el: &ActiveEventLoop, key: &Key) {
        let tasks = self.view.tasks();
        match key {
            Key::Named(NamedKey::ArrowRight) | Key::Named(NamedKey::ArrowLeft) => {
                let p = &mut self.view.params;
                p.task = if matches!(key, Key::Named(NamedKey::ArrowRight)) {
                    (p.task + 1) % tasks
                } else {
                    (p.task + tasks - 1) % tasks
                };
                self.view.demo_start();
                self.dirty = true;
                return;
            }
            _ => {}
        }
        let p = &mut self.view.params;
        match key {
            Key::Named(NamedKey::Escape) => el.exit(),
            Key::Named(NamedKey::ArrowUp) => p.k = (p.k + 1).min(16),
            Key::Named(NamedKey::ArrowDown) => p.k = p.k.saturating_sub(1).max(1),
            Key::Character(c) => match c.as_str() {
                "q" => el.exit(),
                "]" => p.temperature = ((p.temperature + 0.1) * 10.0).round() / 10.0,
                "[" => p.temperature = (((p.temperature - 0.1) * 10.0).round() / 10.0).max(0.0),
                "." => p.seed = p.seed.wrapping_add(1),
                "," => p.seed = p.seed.saturating_sub(1),
                "d" => {
                    self.view.demo_start();
                }
                _ => return,
            },
            _ => return,
        }
        self.dirty = true;
    }

    fn move_start(&mut self) {
        let Some(s) = &self.shown else { return };
        if !self.view.is_lasa() {
            return;
        }
        let (w, h) = (s.config.width, s.config.height);
        let (l, t, size) = View::plot_rect(w, h);
        let (x, y) = (self.cursor.x, self.cursor.y);
        if x < l - 10.0 || y < t - 10.0 || x > l + size + 10.0 || y > t + size + 10.0 {
            return;
        }
        let st = View::state_at(w, h, x, y);
        self.view.params.start = st.to_vec();
        self.dirty = true;
    }
}

impl ApplicationHandler for App {
    fn resumed(&mut self, el: &ActiveEventLoop) {
        if self.shown.is_none() {
            if let Err(e) = self.open(el) {
                self.error = Some(e);
                el.exit();
            }
        }
    }

    fn window_event(&mut self, el: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        match event {
            WindowEvent::CloseRequested => el.exit(),
            WindowEvent::Resized(sz) => {
                if let Some(s) = self.shown.as_mut() {
                    s.config.width = sz.width.max(1);
                    s.config.height = sz.height.max(1);
                    s.surface.configure(&self.gpu.device, &s.config);
                    s.window.request_redraw();
                }
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.redraw(el) {
                    self.error = Some(e);
                    el.exit();
                }
            }
            WindowEvent::KeyboardInput { event, .. } if event.state == ElementState::Pressed => {
                self.key(el, &event.logical_key)
            }
            WindowEvent::CursorMoved { position, .. } => {
                self.cursor = position;
                if self.dragging {
                    self.move_start();
                }
            }
            WindowEvent::MouseInput {
                state,
                button: MouseButton::Left,
                ..
            } => {
                self.dragging = state == ElementState::Pressed;
                if self.dragging {
                    self.move_start();
                }
            }
            _ => {}
        }
    }
}

pub fn run(
    view: View,
    gpu: Arc<Gpu>,
    w: u32,
    h: u32,
    max_frames: Option<u64>,
    json: Option<&Path>,
) -> Result<()> {
    let el = EventLoop::new().map_err(|e| {
        anyhow::anyhow!(
            "cannot open a window ({e}); headless: nina view MODEL --screenshot FILE.png"
        )
    })?;
    let mut app = App {
        view,
        gpu,
        size: (w, h),
        shown: None,
        dirty: true,
        frames: 0,
        max_frames,
        recent: Vec::new(),
        started: None,
        cursor: PhysicalPosition::new(0.0, 0.0),
        dragging: false,
        error: None,
    };
    el.run_app(&mut app).context("the window's event loop")?;
    if let Some(e) = app.error.take() {
        return Err(e);
    }
    let secs = app.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
    app.view.print();
    outln_frames(app.frames, secs);
    if let Some(j) = json {
        let v = app.view.report(serde_json::json!({
            "mode": "window", "frames": app.frames, "seconds": secs,
            "fps": if secs > 0.0 { app.frames as f64 / secs } else { 0.0 },
            "surface_format": app.shown.as_ref().map(|s| format!("{:?}", s.config.format)),
            "size": app.shown.as_ref().map(|s| [s.config.width, s.config.height]),
        }));
        std::fs::write(j, serde_json::to_string(&v)?)
            .with_context(|| format!("cannot write {}", j.display()))?;
    }
    Ok(())
}

fn outln_frames(frames: u64, secs: f64) {
    crate::outln!(
        "window: {frames} frames in {:.2} s ({:.1} fps)",
        secs,
        if secs > 0.0 {
            frames as f64 / secs
        } else {
            0.0
        }
    );
}
