//! Drawing a [`Canvas`] with wgpu: one render pipeline (position + colour vertices, a glam orthographic
//! matrix in a uniform buffer), 4x MSAA where the format allows it, resolved into the target (a window's
//! surface texture, or an offscreen RGBA8 texture read back for `--screenshot`). One render pass and
//! one submission per frame, with two draws: the plot's vertices under its scissor rectangle, then the
//! panel's.

use super::paint::Canvas;
use anyhow::{Context, Result};
use glam::Mat4;
use std::path::Path;

const SHADER: &str = r#"
struct U { m: mat4x4<f32>, srgb: vec4<f32> };
@group(0) @binding(0) var<uniform> u: U;
struct VOut { @builtin(position) p: vec4<f32>, @location(0) c: vec4<f32> };
@vertex fn vs(@location(0) pos: vec2<f32>, @location(1) col: vec4<f32>) -> VOut {
    var o: VOut;
    o.p = u.m * vec4<f32>(pos, 0.0, 1.0);
    o.c = col;
    return o;
}
fn lin(c: f32) -> f32 {
    if c <= 0.04045 { return c / 12.92; }
    return pow((c + 0.055) / 1.055, 2.4);
}
@fragment fn fs(i: VOut) -> @location(0) vec4<f32> {
    // Colours are sRGB bytes; an sRGB target encodes on write, so decode them first.
    if u.srgb.x > 0.5 { return vec4<f32>(lin(i.c.r), lin(i.c.g), lin(i.c.b), i.c.a); }
    return i.c;
}
"#;

pub const BACKGROUND: wgpu::Color = wgpu::Color::WHITE;

pub struct Renderer {
    pub format: wgpu::TextureFormat,
    pub samples: u32,
    pipeline: wgpu::RenderPipeline,
    uniform: wgpu::Buffer,
    bind: wgpu::BindGroup,
    vbuf: wgpu::Buffer,
    vcap: u64,
    msaa: Option<(wgpu::TextureView, u32, u32)>,
}

impl Renderer {
    pub fn new(
        device: &wgpu::Device,
        adapter: &wgpu::Adapter,
        format: wgpu::TextureFormat,
    ) -> Self {
        let samples = if adapter
            .get_texture_format_features(format)
            .flags
            .sample_count_supported(4)
        {
            4
        } else {
            1
        };
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("nina view"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("nina view uniforms"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("nina view"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let attrs = [
            wgpu::VertexAttribute {
                format: wgpu::VertexFormat::Float32x2,
                offset: 0,
                shader_location: 0,
            },
            wgpu::VertexAttribute {
                format: wgpu::VertexFormat::Float32x4,
                offset: 8,
                shader_location: 1,
            },
        ];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("nina view"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[wgpu::VertexBufferLayout {
                    array_stride: 24,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attrs,
                }],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState {
                count: samples,
                ..Default::default()
            },
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format,
                    blend: Some(wgpu::BlendState::ALPHA_BLENDING),
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let uniform = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("nina view uniforms"),
            size: 80,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("nina view uniforms"),
            layout: &bgl,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: uniform.as_entire_binding(),
            }],
        });
        let vcap = 1 << 20;
        let vbuf = Self::vertex_buffer(device, vcap);
        Renderer {
            format,
            samples,
            pipeline,
            uniform,
            bind,
            vbuf,
            vcap,
            msaa: None,
        }
    }

    fn vertex_buffer(device: &wgpu::Device, size: u64) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("nina view vertices"),
            size,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Records the frame into `enc`: uploads the vertices and the matrix, one render pass into `target`.
    pub fn record(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        enc: &mut wgpu::CommandEncoder,
        canvas: &Canvas,
        target: &wgpu::TextureView,
    ) {
        let (w, h) = (canvas.w, canvas.h);
        let bytes: Vec<u8> = canvas.verts.iter().flat_map(|f| f.to_le_bytes()).collect();
        if bytes.len() as u64 > self.vcap {
            self.vcap = (bytes.len() as u64).next_power_of_two();
            self.vbuf = Self::vertex_buffer(device, self.vcap);
        }
        if !bytes.is_empty() {
            queue.write_buffer(&self.vbuf, 0, &bytes);
        }
        // Pixels (y down) to clip space.
        let m = Mat4::orthographic_rh(0.0, w as f32, h as f32, 0.0, -1.0, 1.0);
        let mut u = [0f32; 20];
        u[..16].copy_from_slice(&m.to_cols_array());
        u[16] = if self.format.is_srgb() { 1.0 } else { 0.0 };
        let ub: Vec<u8> = u.iter().flat_map(|f| f.to_le_bytes()).collect();
        queue.write_buffer(&self.uniform, 0, &ub);
        if self.samples > 1 && !matches!(&self.msaa, Some((_, mw, mh)) if *mw == w && *mh == h) {
            let t = device.create_texture(&wgpu::TextureDescriptor {
                label: Some("nina view msaa"),
                size: wgpu::Extent3d {
                    width: w,
                    height: h,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: self.samples,
                dimension: wgpu::TextureDimension::D2,
                format: self.format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                view_formats: &[],
            });
            self.msaa = Some((t.create_view(&Default::default()), w, h));
        }
        let (view, resolve) = match &self.msaa {
            Some((v, _, _)) if self.samples > 1 => (v, Some(target)),
            _ => (target, None),
        };
        let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("nina view"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view,
                depth_slice: None,
                resolve_target: resolve,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(BACKGROUND),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: None,
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind, &[]);
        pass.set_vertex_buffer(0, self.vbuf.slice(..));
        let [cx, cy, cw, ch] = canvas.clip;
        let (cx, cy) = (cx.min(w), cy.min(h));
        let (cw, ch) = (cw.min(w - cx), ch.min(h - cy));
        if canvas.clipped > 0 && cw > 0 && ch > 0 {
            pass.set_scissor_rect(cx, cy, cw, ch);
            pass.draw(0..canvas.clipped, 0..1);
        }
        pass.set_scissor_rect(0, 0, w, h);
        let n = canvas.vertex_count();
        if n > canvas.clipped {
            pass.draw(canvas.clipped..n, 0..1);
        }
    }
}

/// An offscreen RGBA8 target and its readback buffer.
pub struct Offscreen {
    pub w: u32,
    pub h: u32,
    tex: wgpu::Texture,
    view: wgpu::TextureView,
    readback: wgpu::Buffer,
    row: u32,
}

pub const OFFSCREEN_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

impl Offscreen {
    pub fn new(device: &wgpu::Device, w: u32, h: u32) -> Self {
        let tex = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("nina view offscreen"),
            size: wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: OFFSCREEN_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let view = tex.create_view(&Default::default());
        let row = (w * 4).div_ceil(256) * 256;
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("nina view readback"),
            size: u64::from(row) * u64::from(h),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Offscreen {
            w,
            h,
            tex,
            view,
            readback,
            row,
        }
    }

    /// Draws one frame and waits for the device (so the frame's time is the GPU's too).
    pub fn frame(
        &self,
        r: &mut Renderer,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        canvas: &Canvas,
        read: bool,
    ) -> Result<Option<Vec<u8>>> {
        let mut enc = device.create_command_encoder(&Default::default());
        r.record(device, queue, &mut enc, canvas, &self.view);
        if read {
            enc.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.tex,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(self.row),
                        rows_per_image: Some(self.h),
                    },
                },
                wgpu::Extent3d {
                    width: self.w,
                    height: self.h,
                    depth_or_array_layers: 1,
                },
            );
        }
        queue.submit(Some(enc.finish()));
        if !read {
            device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| anyhow::anyhow!("waiting for the frame: {e}"))?;
            return Ok(None);
        }
        let slice = self.readback.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow::anyhow!("waiting for the frame: {e}"))?;
        rx.recv()
            .context("readback callback dropped")?
            .map_err(|e| anyhow::anyhow!("mapping the readback buffer: {e}"))?;
        let data = slice.get_mapped_range();
        let mut px = Vec::with_capacity((self.w * self.h * 4) as usize);
        for y in 0..self.h as usize {
            let o = y * self.row as usize;
            px.extend_from_slice(&data[o..o + self.w as usize * 4]);
        }
        drop(data);
        self.readback.unmap();
        Ok(Some(px))
    }
}

pub fn write_png(path: &Path, w: u32, h: u32, rgba: &[u8]) -> Result<()> {
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    e.set_color(png::ColorType::Rgb);
    e.set_depth(png::BitDepth::Eight);
    let mut wr = e.write_header().context("writing the PNG header")?;
    let rgb: Vec<u8> = rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    wr.write_image_data(&rgb).context("writing the PNG")?;
    wr.finish().context("finishing the PNG")?;
    Ok(())
}
