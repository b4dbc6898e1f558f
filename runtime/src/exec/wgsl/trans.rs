//! NinA-Transformer on the `trans_*.wgsl` kernels. WGSL has no grid-wide barrier, so each layer that
//! needs a whole row of the previous one is its own dispatch; all of them (1 + K (3 + 2N)) go into one
//! compute pass and one submission. Each dispatch reads its (coupling, sub-block) from a slot of one
//! uniform buffer through a dynamic offset.

use super::gpu::Gpu;
use super::host::{storage, storage_u32, workgroup_size, Io};
use super::shaders::{self, Value};
use crate::config::FlowConfig;
use crate::error::{NinaError, Result};
use crate::exec::pack::{ln_linear_offsets, TransLayout, TransPack};
use crate::model::NinaModel;

/// The per-dispatch uniform of the Transformer kernels (32 bytes): `Params` of
/// shaders/trans_common.wgsl, field for field (runtime/tests/wgsl.rs compares the two).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct StepParams {
    n_obs: u32,
    n_samples: u32,
    rows: u32,
    k: u32,
    j: u32,
    first: u32,
    last: u32,
    pad: u32,
}

/// Binding kinds after the dynamic uniform at binding 0.
#[derive(Clone, Copy)]
enum B {
    Read,
    ReadWrite,
}

struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    wg: usize,
}

async fn kernel(
    gpu: &Gpu,
    name: &str,
    src: &str,
    consts: Vec<(&'static str, Value)>,
    bindings: &[B],
) -> Result<Kernel> {
    let wg = consts
        .iter()
        .find_map(|(n, v)| match (n, v) {
            (&"WG", Value::U32(w)) => Some(*w),
            _ => None,
        })
        .unwrap_or(64);
    let source = shaders::specialize(name, src, &consts)?;
    let mut entries = vec![wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: true,
            min_binding_size: wgpu::BufferSize::new(std::mem::size_of::<StepParams>() as u64),
        },
        count: None,
    }];
    for (i, b) in bindings.iter().enumerate() {
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: i as u32 + 1,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage {
                    read_only: matches!(b, B::Read),
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
    }
    let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let layout = gpu
        .device
        .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(name),
            entries: &entries,
        });
    let pl = gpu
        .device
        .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
    let module = gpu
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
    let pipeline = gpu
        .device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
    if let Some(e) = scope.pop().await {
        return Err(NinaError::backend(
            "wgsl",
            format!("{name} failed to compile on {}: {e}", gpu.info),
        ));
    }
    Ok(Kernel {
        pipeline,
        layout,
        wg,
    })
}

/// One kernel to build: its file, its constants and the kinds of its bindings after the uniform.
struct Spec {
    name: &'static str,
    src: &'static str,
    consts: Vec<(&'static str, Value)>,
    bindings: Vec<B>,
}

/// The seven pipelines, in the order `TransKernels::new` takes them: embed (inverse, forward), qkv,
/// attention, ffn, out (inverse, forward).
fn specs(cfg: &FlowConfig) -> Vec<Spec> {
    let lay = TransLayout::new(cfg);
    let (h, t, t2, d, f) = (
        cfg.affine_dim,
        cfg.act_window_size,
        cfg.half_tokens(),
        cfg.action_dim,
        cfg.flat_dim(),
    );
    let u = Value::U32;
    let row_wg = workgroup_size(f.max(t2 * h));
    let embed = |fwd: bool| Spec {
        name: if fwd {
            "trans_embed.wgsl (forward)"
        } else {
            "trans_embed.wgsl (inverse)"
        },
        src: shaders::TRANS_EMBED,
        consts: vec![
            ("K", u(cfg.n_layers)),
            ("H", u(h)),
            ("T", u(t)),
            ("T2", u(t2)),
            ("D", u(d)),
            ("F", u(f)),
            ("WG", u(row_wg)),
            ("PLU", Value::Bool(cfg.use_plu)),
            ("FORWARD", Value::Bool(fwd)),
            ("EBLK", u(lay.eblk)),
            ("E_WIN", u(lay.e_win)),
            ("E_BIN", u(lay.e_bin)),
            ("E_WINV", u(lay.e_winv)),
            ("SCR", u(lay.scr)),
        ],
        bindings: vec![B::Read, B::Read, B::ReadWrite, B::ReadWrite, B::ReadWrite],
    };
    let ln_linear = |name: &'static str, out: usize, per_sub: bool, gelu: bool, s_out: usize| {
        let (g, b, w, bias, blk) = ln_linear_offsets(h, out);
        Spec {
            name,
            src: shaders::TRANS_LN_LINEAR,
            consts: vec![
                ("N", u(cfg.block_depth)),
                ("H", u(h)),
                ("T2", u(t2)),
                ("OUT", u(out)),
                ("PER_SUB", Value::Bool(per_sub)),
                ("GELU", Value::Bool(gelu)),
                ("WG", u(TILE)),
                ("BLK", u(blk)),
                ("O_G", u(g)),
                ("O_B", u(b)),
                ("O_W", u(w)),
                ("O_BIAS", u(bias)),
                ("SCR", u(lay.scr)),
                ("S_OUT", u(s_out)),
                ("LN_EPS", Value::F32(crate::model::LN_EPS)),
            ],
            bindings: vec![B::Read, B::ReadWrite],
        }
    };
    let attn = Spec {
        name: "trans_attn.wgsl",
        src: shaders::TRANS_ATTN,
        consts: vec![
            ("K", u(cfg.n_layers)),
            ("N", u(cfg.block_depth)),
            ("H", u(h)),
            ("T2", u(t2)),
            ("HEADS", u(cfg.n_heads)),
            ("HD", u(cfg.head_dim())),
            ("WG", u(TILE)),
            ("ABLK", u(lay.ablk)),
            ("A_W", u(lay.a_w)),
            ("A_B", u(lay.a_b)),
            ("SCR", u(lay.scr)),
            ("S_QKV", u(lay.s_qkv)),
        ],
        bindings: vec![B::Read, B::Read, B::ReadWrite],
    };
    let out = |fwd: bool| Spec {
        name: if fwd {
            "trans_out.wgsl (forward)"
        } else {
            "trans_out.wgsl (inverse)"
        },
        src: shaders::TRANS_OUT,
        consts: vec![
            ("K", u(cfg.n_layers)),
            ("H", u(h)),
            ("T", u(t)),
            ("T2", u(t2)),
            ("D", u(d)),
            ("F", u(f)),
            ("WG", u(workgroup_size(f))),
            ("PLU", Value::Bool(cfg.use_plu)),
            ("FORWARD", Value::Bool(fwd)),
            ("OBLK", u(lay.oblk)),
            ("O_WM", u(lay.o_wm)),
            ("O_BM", u(lay.o_bm)),
            ("O_WS", u(lay.o_ws)),
            ("O_BS", u(lay.o_bs)),
            ("O_WFWD", u(lay.o_wfwd)),
            ("O_PLD", u(lay.o_pld)),
            ("SCR", u(lay.scr)),
            ("S_G", u(lay.s_g)),
        ],
        bindings: vec![
            B::Read,
            B::Read,
            B::ReadWrite,
            B::ReadWrite,
            B::ReadWrite,
            B::Read,
        ],
    };
    vec![
        embed(false),
        embed(true),
        ln_linear("trans_ln_linear.wgsl (qkv)", 3 * h, true, false, lay.s_qkv),
        attn,
        ln_linear("trans_ln_linear.wgsl (ffn)", 4 * h, false, true, lay.s_g),
        out(false),
        out(true),
    ]
}

/// The specialised sources of every Transformer kernel.
pub(crate) fn sources(cfg: &FlowConfig) -> Result<Vec<(String, String)>> {
    specs(cfg)
        .into_iter()
        .map(|s| {
            Ok((
                s.name.to_string(),
                shaders::specialize(s.name, s.src, &s.consts)?,
            ))
        })
        .collect()
}

pub(crate) struct TransKernels {
    cfg: FlowConfig,
    lay: TransLayout,
    embed: [Kernel; 2],
    qkv: Kernel,
    attn: Kernel,
    ffn: Kernel,
    out: [Kernel; 2],
    w_embed: wgpu::Buffer,
    w_qkv: wgpu::Buffer,
    w_attn: wgpu::Buffer,
    w_ffn: wgpu::Buffer,
    w_out: wgpu::Buffer,
    idx: wgpu::Buffer,
    /// One slot per dispatch, `align` bytes apart.
    slots: wgpu::Buffer,
    align: usize,
}

const TILE: usize = 64;

impl TransKernels {
    fn n_dispatches(cfg: &FlowConfig) -> usize {
        cfg.n_layers * (3 + 2 * cfg.block_depth)
    }

    pub(crate) async fn new(gpu: &Gpu, model: &NinaModel) -> Result<Self> {
        let cfg = model.config.clone();
        let pack = TransPack::new(model);
        let lay = pack.layout;
        let mut ks = Vec::new();
        for s in specs(&cfg) {
            ks.push(kernel(gpu, s.name, s.src, s.consts, &s.bindings).await?);
        }
        let mut ks = ks.into_iter();
        let mut next = || ks.next().expect("seven kernels");
        let align = gpu
            .device
            .limits()
            .min_uniform_buffer_offset_alignment
            .max(32) as usize;
        let slots = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("transformer step params"),
            size: (align * Self::n_dispatches(&cfg)) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dev = &gpu.device;
        Ok(TransKernels {
            embed: [next(), next()],
            qkv: next(),
            attn: next(),
            ffn: next(),
            out: [next(), next()],
            w_embed: storage(dev, "transformer embed weights", &pack.embed),
            w_qkv: storage(dev, "transformer qkv weights", &pack.qkv),
            w_attn: storage(dev, "transformer attention weights", &pack.attn),
            w_ffn: storage(dev, "transformer head weights", &pack.ffn),
            w_out: storage(dev, "transformer output weights", &pack.out),
            idx: storage_u32(dev, "transformer permutations", &pack.idx),
            slots,
            align,
            cfg,
            lay,
        })
    }

    pub(crate) fn scratch_per_row(&self) -> usize {
        self.lay.scr
    }

    fn bind(&self, gpu: &Gpu, k: &Kernel, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.slots,
                offset: 0,
                size: wgpu::BufferSize::new(std::mem::size_of::<StepParams>() as u64),
            }),
        }];
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &k.layout,
            entries: &entries,
        })
    }

    /// Records every dispatch of one call (at most `limit` of them: the per-kernel tests stop after
    /// one); returns how many. `io.output` is the state x, updated in place (it starts as a copy of
    /// the input, recorded by the caller).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn record(
        &self,
        gpu: &Gpu,
        pass: &mut wgpu::ComputePass,
        io: &Io,
        rows: usize,
        n_samples: usize,
        n_obs: usize,
        forward: bool,
        limit: usize,
    ) -> usize {
        let cfg = &self.cfg;
        let (kk, n, h) = (cfg.n_layers, cfg.block_depth, cfg.affine_dim);
        let dir = forward as usize;
        // Slot contents for this call, in dispatch order.
        let mut slot_data = vec![0u8; self.align * Self::n_dispatches(cfg)];
        let mut slot = 0usize;
        let mut push = |k: usize, j: usize, first: bool, last: bool| -> u32 {
            let p = StepParams {
                n_obs: n_obs as u32,
                n_samples: n_samples as u32,
                rows: rows as u32,
                k: k as u32,
                j: j as u32,
                first: first as u32,
                last: last as u32,
                pad: 0,
            };
            let off = slot * self.align;
            slot_data[off..off + std::mem::size_of::<StepParams>()]
                .copy_from_slice(bytemuck::bytes_of(&p));
            slot += 1;
            off as u32
        };
        let emb = &self.embed[dir];
        let out = &self.out[dir];
        let bg_embed = self.bind(
            gpu,
            emb,
            &[
                &self.w_embed,
                &self.idx,
                &io.output,
                &io.scratch,
                &io.log_prob,
            ],
        );
        let bg_qkv = self.bind(gpu, &self.qkv, &[&self.w_qkv, &io.scratch]);
        let bg_attn = self.bind(gpu, &self.attn, &[&self.w_attn, &io.ctx, &io.scratch]);
        let bg_ffn = self.bind(gpu, &self.ffn, &[&self.w_ffn, &io.scratch]);
        let bg_out = self.bind(
            gpu,
            out,
            &[
                &self.w_out,
                &self.idx,
                &io.output,
                &io.scratch,
                &io.log_prob,
                &io.input,
            ],
        );
        let r = rows as u32;
        let mut count = 0;
        let mut dispatch = |pass: &mut wgpu::ComputePass,
                            k: &Kernel,
                            bg: &wgpu::BindGroup,
                            slot: u32,
                            groups: (u32, u32)| {
            if count < limit {
                pass.set_pipeline(&k.pipeline);
                pass.set_bind_group(0, bg, &[slot]);
                pass.dispatch_workgroups(groups.0, groups.1, 1);
                count += 1;
            }
        };
        for step in 0..kk {
            let k = if forward { step } else { kk - 1 - step };
            let (first, last) = (step == 0, step + 1 == kk);
            dispatch(pass, emb, &bg_embed, push(k, 0, first, false), (r, 1));
            for j in 0..n {
                let g = ((3 * h).div_ceil(self.qkv.wg) as u32, r);
                dispatch(pass, &self.qkv, &bg_qkv, push(k, j, false, false), g);
                let g = (h.div_ceil(self.attn.wg) as u32, r);
                dispatch(pass, &self.attn, &bg_attn, push(k, j, false, false), g);
            }
            let g = ((4 * h).div_ceil(self.ffn.wg) as u32, r);
            dispatch(pass, &self.ffn, &bg_ffn, push(k, 0, false, false), g);
            dispatch(pass, out, &bg_out, push(k, 0, false, last), (r, 1));
        }
        // The slots are uploaded before the pass executes (queue writes land before the submission).
        gpu.queue.write_buffer(&self.slots, 0, &slot_data);
        count
    }
}
