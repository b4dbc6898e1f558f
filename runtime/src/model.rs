//! `NinaModel`: the weights of one NinA head as plain f32 arrays, laid out exactly as the reference
//! stores them (PyTorch `[out, in]` Linear weights, row-major). Every execution path (burn modules,
//! the CPU fast path, the WGSL kernels) is built from this one struct, and every file format reads
//! into and writes out of it.

use crate::config::{Backbone, FlowConfig};
use crate::encoder::ObsEncoder;
use crate::error::{NinaError, Result};
use crate::io::names::{self, join};
use crate::io::tensors::{OutTensor, TensorFile};
use crate::linalg;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `nn.Linear`: y = x W^T + b, `weight` is [out, in] row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
    pub out_dim: usize,
    pub in_dim: usize,
}

impl Linear {
    pub fn load(
        f: &TensorFile,
        prefix: &str,
        out_dim: usize,
        in_dim: usize,
        bias: bool,
    ) -> Result<Self> {
        Ok(Linear {
            weight: f.f32(&join(prefix, "weight"), &[out_dim, in_dim])?,
            bias: if bias {
                Some(f.f32(&join(prefix, "bias"), &[out_dim])?)
            } else {
                None
            },
            out_dim,
            in_dim,
        })
    }

    /// PyTorch's default init: weight and bias uniform in +-1/sqrt(in).
    pub fn random(rng: &mut ChaCha8Rng, out_dim: usize, in_dim: usize, bias: bool) -> Self {
        let k = 1.0 / (in_dim as f32).sqrt();
        Linear {
            weight: uniform(rng, out_dim * in_dim, k),
            bias: bias.then(|| uniform(rng, out_dim, k)),
            out_dim,
            in_dim,
        }
    }

    pub fn push(&self, prefix: &str, out: &mut Vec<(String, OutTensor)>) {
        out.push((
            join(prefix, "weight"),
            OutTensor::f32(&[self.out_dim, self.in_dim], &self.weight),
        ));
        if let Some(b) = &self.bias {
            out.push((join(prefix, "bias"), OutTensor::f32(&[self.out_dim], b)));
        }
    }

    /// y = x W^T + b for one row (reference arithmetic, used by tests and small host-side work).
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        (0..self.out_dim)
            .map(|o| {
                let row = &self.weight[o * self.in_dim..(o + 1) * self.in_dim];
                let dot: f64 = row.iter().zip(x).map(|(w, v)| *w as f64 * *v as f64).sum();
                (dot + self.bias.as_ref().map_or(0.0, |b| b[o] as f64)) as f32
            })
            .collect()
    }

    pub fn n_params(&self) -> usize {
        self.weight.len() + self.bias.as_ref().map_or(0, Vec::len)
    }

    /// An MLP on one row: the layers in order with exact GELU between them and none after the last
    /// (the observation encoder and the MSE regression head).
    pub fn apply_mlp(layers: &[Linear], x: &[f32]) -> Vec<f32> {
        let mut x = x.to_vec();
        for (i, l) in layers.iter().enumerate() {
            x = l.apply(&x);
            if i + 1 < layers.len() {
                x.iter_mut().for_each(|v| *v = crate::exec::cpu::gelu(*v));
            }
        }
        x
    }
}

/// `nn.LayerNorm(dim)` with affine weight and bias, eps 1e-5.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

pub const LN_EPS: f32 = 1e-5;

impl LayerNorm {
    pub fn load(f: &TensorFile, prefix: &str, dim: usize) -> Result<Self> {
        Ok(LayerNorm {
            weight: f.f32(&join(prefix, "weight"), &[dim])?,
            bias: f.f32(&join(prefix, "bias"), &[dim])?,
        })
    }
    pub fn new(dim: usize) -> Self {
        LayerNorm {
            weight: vec![1.0; dim],
            bias: vec![0.0; dim],
        }
    }
    pub fn push(&self, prefix: &str, out: &mut Vec<(String, OutTensor)>) {
        let d = self.weight.len();
        out.push((join(prefix, "weight"), OutTensor::f32(&[d], &self.weight)));
        out.push((join(prefix, "bias"), OutTensor::f32(&[d], &self.bias)));
    }
    pub fn n_params(&self) -> usize {
        2 * self.weight.len()
    }
}

/// The MLP conditioner net: Linear -> LayerNorm -> GELU -> Linear -> LayerNorm -> GELU -> Linear.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpNet {
    pub l0: Linear,
    pub n1: LayerNorm,
    pub l3: Linear,
    pub n4: LayerNorm,
    pub l6: Linear,
}

impl MlpNet {
    fn load(f: &TensorFile, prefix: &str, inp: usize, h: usize, out: usize) -> Result<Self> {
        let p = |i: usize| format!("{prefix}.net.{i}");
        Ok(MlpNet {
            l0: Linear::load(f, &p(0), h, inp, true)?,
            n1: LayerNorm::load(f, &p(1), h)?,
            l3: Linear::load(f, &p(3), h, h, true)?,
            n4: LayerNorm::load(f, &p(4), h)?,
            l6: Linear::load(f, &p(6), out, h, true)?,
        })
    }
    fn random(rng: &mut ChaCha8Rng, inp: usize, h: usize, out: usize) -> Self {
        MlpNet {
            l0: Linear::random(rng, h, inp, true),
            n1: LayerNorm::new(h),
            l3: Linear::random(rng, h, h, true),
            n4: LayerNorm::new(h),
            l6: Linear::random(rng, out, h, true),
        }
    }
    fn push(&self, prefix: &str, out: &mut Vec<(String, OutTensor)>) {
        let p = |i: usize| format!("{prefix}.net.{i}");
        self.l0.push(&p(0), out);
        self.n1.push(&p(1), out);
        self.l3.push(&p(3), out);
        self.n4.push(&p(4), out);
        self.l6.push(&p(6), out);
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MlpCoupling {
    pub scale_net: MlpNet,
    pub shift_net: MlpNet,
}

/// `nn.MultiheadAttention(h, heads, batch_first=True)`: `in_proj_weight` rows are [W_q; W_k; W_v].
#[derive(Clone, Debug, PartialEq)]
pub struct Mha {
    pub in_proj_weight: Vec<f32>,
    pub in_proj_bias: Vec<f32>,
    pub out_proj: Linear,
    pub dim: usize,
}

impl Mha {
    fn load(f: &TensorFile, prefix: &str, h: usize) -> Result<Self> {
        Ok(Mha {
            in_proj_weight: f.f32(&join(prefix, "in_proj_weight"), &[3 * h, h])?,
            in_proj_bias: f.f32(&join(prefix, "in_proj_bias"), &[3 * h])?,
            out_proj: Linear::load(f, &join(prefix, "out_proj"), h, h, true)?,
            dim: h,
        })
    }
    fn random(rng: &mut ChaCha8Rng, h: usize) -> Self {
        // PyTorch: xavier_uniform in_proj, zero biases, default Linear init for out_proj.
        let bound = (6.0 / (h + 3 * h) as f32).sqrt();
        let mut out_proj = Linear::random(rng, h, h, true);
        out_proj.bias = Some(vec![0.0; h]);
        Mha {
            in_proj_weight: uniform(rng, 3 * h * h, bound),
            in_proj_bias: vec![0.0; 3 * h],
            out_proj,
            dim: h,
        }
    }
    fn push(&self, prefix: &str, out: &mut Vec<(String, OutTensor)>) {
        let h = self.dim;
        out.push((
            join(prefix, "in_proj_weight"),
            OutTensor::f32(&[3 * h, h], &self.in_proj_weight),
        ));
        out.push((
            join(prefix, "in_proj_bias"),
            OutTensor::f32(&[3 * h], &self.in_proj_bias),
        ));
        self.out_proj.push(&join(prefix, "out_proj"), out);
    }
    /// The q (0), k (1) or v (2) projection as a Linear.
    pub fn projection(&self, which: usize) -> Linear {
        let h = self.dim;
        Linear {
            weight: self.in_proj_weight[which * h * h..(which + 1) * h * h].to_vec(),
            bias: Some(self.in_proj_bias[which * h..(which + 1) * h].to_vec()),
            out_dim: h,
            in_dim: h,
        }
    }
    fn n_params(&self) -> usize {
        self.in_proj_weight.len() + self.in_proj_bias.len() + self.out_proj.n_params()
    }
}

/// One pre-LN Transformer sub-block: self-attention, then cross-attention onto the projected condition.
#[derive(Clone, Debug, PartialEq)]
pub struct SubBlock {
    pub self_attn: Mha,
    pub cross_attn: Mha,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    /// Linear(cond_dim -> h): the single key/value token.
    pub cond_proj: Linear,
}

/// `Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D)` (`ff_mult` / `ff_shift`).
#[derive(Clone, Debug, PartialEq)]
pub struct TransHead {
    pub l0: Linear,
    pub l3: Linear,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TransCoupling {
    pub input_proj: Linear,
    pub subblocks: Vec<SubBlock>,
    pub norm3: LayerNorm,
    pub ff_mult: TransHead,
    pub ff_shift: TransHead,
    /// `TransformerBlock.cond_proj`: constructed by the reference, never used; kept for round trips.
    pub unused_cond_proj: Linear,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Coupling {
    Mlp(MlpCoupling),
    Trans(TransCoupling),
}

/// `InvertiblePLU(F)`: W = P (strict_lower(L) + I) (strict_upper(U) + diag(s)), F x F row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Plu {
    pub s: Vec<f32>,
    pub l: Vec<f32>,
    pub u: Vec<f32>,
    pub p: Vec<f32>,
    pub p_inv: Vec<f32>,
    pub dim: usize,
}

impl Plu {
    fn lower_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..i {
                m[i * n + j] = self.l[i * n + j] as f64;
            }
            m[i * n + i] = 1.0;
        }
        m
    }
    fn upper_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            m[i * n + i] = self.s[i] as f64;
            for j in (i + 1)..n {
                m[i * n + j] = self.u[i * n + j] as f64;
            }
        }
        m
    }
    /// W (forward: z = x W), in f64.
    pub fn weight_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let p: Vec<f64> = self.p.iter().map(|&v| v as f64).collect();
        linalg::matmul(
            &p,
            &linalg::matmul(&self.lower_f64(), &self.upper_f64(), n),
            n,
        )
    }
    /// W^-1 = U~^-1 L~^-1 P_inv (inverse: x = z W^-1), in f64, exactly the reference's formula.
    pub fn inverse_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let p_inv: Vec<f64> = self.p_inv.iter().map(|&v| v as f64).collect();
        let u_inv = linalg::invert_upper(&self.upper_f64(), n);
        let l_inv = linalg::invert_lower(&self.lower_f64(), n);
        linalg::matmul(&u_inv, &linalg::matmul(&l_inv, &p_inv, n), n)
    }
    /// sum log|s|: the log-determinant of the forward map, the same for every input.
    pub fn log_det(&self) -> f64 {
        self.s.iter().map(|&v| (v as f64).abs().ln()).sum()
    }
    fn random(rng: &mut ChaCha8Rng, n: usize) -> Self {
        let g: Vec<f64> = (0..n * n).map(|_| gaussian(rng)).collect();
        let w0 = linalg::orthogonalize(g, n);
        let (p, l, u) = linalg::lu(&w0, n);
        let s: Vec<f32> = (0..n).map(|i| u[i * n + i] as f32).collect();
        let mut u_strict: Vec<f32> = u.iter().map(|&v| v as f32).collect();
        for i in 0..n {
            u_strict[i * n + i] = 0.0;
        }
        let p_inv = linalg::transpose(&p, n);
        Plu {
            s,
            l: l.iter().map(|&v| v as f32).collect(),
            u: u_strict,
            p: p.iter().map(|&v| v as f32).collect(),
            p_inv: p_inv.iter().map(|&v| v as f32).collect(),
            dim: n,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct FlowStep {
    pub perm: Vec<usize>,
    pub inv_perm: Vec<usize>,
    pub coupling: Coupling,
    pub plu: Option<Plu>,
}

/// Where a loaded model came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelFormat {
    /// Our own self-describing file (config in `__metadata__`).
    Nina,
    /// A reference state_dict with the config given separately.
    Reference,
    /// Constructed in memory (seeded random weights or training).
    InMemory,
}

impl ModelFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            ModelFormat::Nina => "nina/1",
            ModelFormat::Reference => "reference state_dict + config.json",
            ModelFormat::InMemory => "in memory",
        }
    }
}

/// Everything in a model file besides the flow weights.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelMeta {
    pub format: ModelFormat,
    pub action_stats: Option<serde_json::Value>,
    pub model_card: Option<serde_json::Value>,
    pub source: Option<String>,
    /// Tensors in the file that no part of the model reads (e.g. `vlm.*` of a full checkpoint).
    pub unused_tensors: Vec<String>,
    pub tensor_count: usize,
}

impl Default for ModelMeta {
    fn default() -> Self {
        ModelMeta {
            format: ModelFormat::InMemory,
            action_stats: None,
            model_card: None,
            source: None,
            unused_tensors: Vec::new(),
            tensor_count: 0,
        }
    }
}

/// A complete NinA head: `cond_proj` and the RealNVP steps (and, for our own trained models, the
/// observation encoder in front of them).
#[derive(Clone, Debug, PartialEq)]
pub struct NinaModel {
    pub config: FlowConfig,
    pub cond_proj: Linear,
    pub steps: Vec<FlowStep>,
    pub encoder: Option<ObsEncoder>,
    pub meta: ModelMeta,
}

fn load_perm(f: &TensorFile, prefix: &str, n: usize) -> Result<(Vec<usize>, Vec<usize>)> {
    let read = |name: &str| -> Result<Vec<usize>> {
        let full = join(prefix, name);
        let v = f.i64(&full, &[n])?;
        let mut seen = vec![false; n];
        let mut out = Vec::with_capacity(n);
        for (i, &x) in v.iter().enumerate() {
            if x < 0 || x as usize >= n || seen[x as usize] {
                return Err(NinaError::Permutation {
                    file: f.label().to_string(),
                    name: full,
                    reason: format!("entry {i} is {x}: not a permutation of 0..{n}"),
                });
            }
            seen[x as usize] = true;
            out.push(x as usize);
        }
        Ok(out)
    };
    let perm = read("perm")?;
    let inv = read("inv_perm")?;
    if let Some(i) = (0..n).find(|&i| inv[perm[i]] != i) {
        return Err(NinaError::Permutation {
            file: f.label().to_string(),
            name: join(prefix, "inv_perm"),
            reason: format!("inv_perm is not the inverse of perm (at {i})"),
        });
    }
    Ok((perm, inv))
}

impl NinaModel {
    /// Reads the head from a file holding the reference's state_dict names, given its config.
    pub fn from_tensors(f: &TensorFile, config: FlowConfig) -> Result<Self> {
        config.validate()?;
        let cfg = &config;
        let (h, c, half) = (cfg.affine_dim, cfg.cond_dim, cfg.half_dim());
        let fdim = cfg.flat_dim();
        let cond_proj = Linear::load(f, names::COND_PROJ, c, cfg.vlm_dim, true)?;
        let mut steps = Vec::with_capacity(cfg.n_layers);
        for k in 0..cfg.n_layers {
            let (perm, inv_perm) = load_perm(f, &names::perm_layer(cfg, k), cfg.perm_dim())?;
            let cp = names::coupling_layer(cfg, k);
            let coupling = match cfg.backbone {
                Backbone::Mlp => Coupling::Mlp(MlpCoupling {
                    scale_net: MlpNet::load(f, &join(&cp, "scale_net"), half + c, h, half)?,
                    shift_net: MlpNet::load(f, &join(&cp, "shift_net"), half + c, h, half)?,
                }),
                Backbone::Trans => {
                    let net = names::trans_net(cfg, k);
                    let d = cfg.action_dim;
                    let mut subblocks = Vec::with_capacity(cfg.block_depth);
                    for j in 0..cfg.block_depth {
                        let sb = format!("{net}.subblocks.{j}");
                        subblocks.push(SubBlock {
                            self_attn: Mha::load(f, &join(&sb, "self_attn"), h)?,
                            cross_attn: Mha::load(f, &join(&sb, "cross_attn"), h)?,
                            norm1: LayerNorm::load(f, &join(&sb, "norm1"), h)?,
                            norm2: LayerNorm::load(f, &join(&sb, "norm2"), h)?,
                            cond_proj: Linear::load(f, &join(&sb, "cond_proj"), h, c, true)?,
                        });
                    }
                    let head = |name: &str| -> Result<TransHead> {
                        Ok(TransHead {
                            l0: Linear::load(f, &format!("{net}.{name}.0"), 2 * h, h, true)?,
                            l3: Linear::load(f, &format!("{net}.{name}.3"), d, 2 * h, true)?,
                        })
                    };
                    Coupling::Trans(TransCoupling {
                        input_proj: Linear::load(f, &join(&net, "input_proj"), h, d, true)?,
                        subblocks,
                        norm3: LayerNorm::load(f, &join(&net, "norm3"), h)?,
                        ff_mult: head("ff_mult")?,
                        ff_shift: head("ff_shift")?,
                        unused_cond_proj: Linear::load(f, &join(&net, "cond_proj"), h, c, true)?,
                    })
                }
            };
            let plu = if cfg.use_plu {
                let pp = names::plu_layer(cfg, k);
                let sq = [fdim, fdim];
                let plu = Plu {
                    s: f.f32(&join(&pp, "s"), &[fdim])?,
                    l: f.f32(&join(&pp, "L"), &sq)?,
                    u: f.f32(&join(&pp, "U"), &sq)?,
                    p: f.f32(&join(&pp, "P"), &sq)?,
                    p_inv: f.f32(&join(&pp, "P_inv"), &sq)?,
                    dim: fdim,
                };
                if let Some(i) = plu.s.iter().position(|&v| v == 0.0) {
                    return Err(NinaError::Model {
                        file: f.label().to_string(),
                        reason: format!(
                            "tensor `{pp}.s` has a zero at {i}: the PLU layer is not invertible"
                        ),
                    });
                }
                Some(plu)
            } else {
                None
            };
            steps.push(FlowStep {
                perm,
                inv_perm,
                coupling,
                plu,
            });
        }
        Ok(NinaModel {
            config,
            cond_proj,
            steps,
            encoder: None,
            meta: ModelMeta {
                format: ModelFormat::Reference,
                tensor_count: f.names().len(),
                ..ModelMeta::default()
            },
        })
    }

    /// Seeded random weights with the reference's initialisation (PyTorch defaults, orthogonal PLU,
    /// random permutations): for benchmarks at the paper's sizes and as the training start point.
    pub fn random(config: FlowConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let cfg = &config;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (h, c, half, d) = (cfg.affine_dim, cfg.cond_dim, cfg.half_dim(), cfg.action_dim);
        let cond_proj = Linear::random(&mut rng, c, cfg.vlm_dim, true);
        let mut steps = Vec::new();
        for _ in 0..cfg.n_layers {
            let n = cfg.perm_dim();
            let mut perm: Vec<usize> = (0..n).collect();
            for i in (1..n).rev() {
                let j = rng.random_range(0..=i);
                perm.swap(i, j);
            }
            let mut inv_perm = vec![0; n];
            for (i, &p) in perm.iter().enumerate() {
                inv_perm[p] = i;
            }
            let coupling = match cfg.backbone {
                Backbone::Mlp => Coupling::Mlp(MlpCoupling {
                    scale_net: MlpNet::random(&mut rng, half + c, h, half),
                    shift_net: MlpNet::random(&mut rng, half + c, h, half),
                }),
                Backbone::Trans => {
                    let subblocks = (0..cfg.block_depth)
                        .map(|_| SubBlock {
                            self_attn: Mha::random(&mut rng, h),
                            cross_attn: Mha::random(&mut rng, h),
                            norm1: LayerNorm::new(h),
                            norm2: LayerNorm::new(h),
                            cond_proj: Linear::random(&mut rng, h, c, true),
                        })
                        .collect();
                    let mut head = || TransHead {
                        l0: Linear::random(&mut rng, 2 * h, h, true),
                        l3: Linear::random(&mut rng, d, 2 * h, true),
                    };
                    let (ff_mult, ff_shift) = (head(), head());
                    Coupling::Trans(TransCoupling {
                        input_proj: Linear::random(&mut rng, h, d, true),
                        subblocks,
                        norm3: LayerNorm::new(h),
                        ff_mult,
                        ff_shift,
                        unused_cond_proj: Linear::random(&mut rng, h, c, true),
                    })
                }
            };
            let plu = cfg.use_plu.then(|| Plu::random(&mut rng, cfg.flat_dim()));
            steps.push(FlowStep {
                perm,
                inv_perm,
                coupling,
                plu,
            });
        }
        Ok(NinaModel {
            config,
            cond_proj,
            steps,
            encoder: None,
            meta: ModelMeta::default(),
        })
    }

    /// Every tensor under the reference's names (the encoder's under `encoder.*`), in layer order.
    pub fn tensors(&self) -> Vec<(String, OutTensor)> {
        let cfg = &self.config;
        let mut out = Vec::new();
        self.cond_proj.push(names::COND_PROJ, &mut out);
        for (k, st) in self.steps.iter().enumerate() {
            let pp = names::perm_layer(cfg, k);
            let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<_>>();
            out.push((
                join(&pp, "perm"),
                OutTensor::i64(&[st.perm.len()], &as_i64(&st.perm)),
            ));
            out.push((
                join(&pp, "inv_perm"),
                OutTensor::i64(&[st.inv_perm.len()], &as_i64(&st.inv_perm)),
            ));
            let cp = names::coupling_layer(cfg, k);
            match &st.coupling {
                Coupling::Mlp(m) => {
                    m.scale_net.push(&join(&cp, "scale_net"), &mut out);
                    m.shift_net.push(&join(&cp, "shift_net"), &mut out);
                }
                Coupling::Trans(t) => {
                    let net = names::trans_net(cfg, k);
                    t.input_proj.push(&join(&net, "input_proj"), &mut out);
                    for (j, sb) in t.subblocks.iter().enumerate() {
                        let p = format!("{net}.subblocks.{j}");
                        sb.self_attn.push(&join(&p, "self_attn"), &mut out);
                        sb.cross_attn.push(&join(&p, "cross_attn"), &mut out);
                        sb.norm1.push(&join(&p, "norm1"), &mut out);
                        sb.norm2.push(&join(&p, "norm2"), &mut out);
                        sb.cond_proj.push(&join(&p, "cond_proj"), &mut out);
                    }
                    t.norm3.push(&join(&net, "norm3"), &mut out);
                    for (name, hd) in [("ff_mult", &t.ff_mult), ("ff_shift", &t.ff_shift)] {
                        hd.l0.push(&format!("{net}.{name}.0"), &mut out);
                        hd.l3.push(&format!("{net}.{name}.3"), &mut out);
                    }
                    t.unused_cond_proj.push(&join(&net, "cond_proj"), &mut out);
                }
            }
            if let Some(plu) = &st.plu {
                let pl = names::plu_layer(cfg, k);
                let n = plu.dim;
                out.push((join(&pl, "s"), OutTensor::f32(&[n], &plu.s)));
                out.push((join(&pl, "U"), OutTensor::f32(&[n, n], &plu.u)));
                out.push((join(&pl, "L"), OutTensor::f32(&[n, n], &plu.l)));
                out.push((join(&pl, "P"), OutTensor::f32(&[n, n], &plu.p)));
                out.push((join(&pl, "P_inv"), OutTensor::f32(&[n, n], &plu.p_inv)));
            }
        }
        if let Some(enc) = &self.encoder {
            enc.push(&mut out);
        }
        out
    }

    /// Parameter counts: (all float parameters incl. the frozen P/P_inv, trainable ones).
    pub fn param_counts(&self) -> (usize, usize) {
        let mut all = self.cond_proj.n_params();
        let mut frozen = 0;
        for st in &self.steps {
            all += match &st.coupling {
                Coupling::Mlp(m) => [&m.scale_net, &m.shift_net]
                    .iter()
                    .map(|n| {
                        n.l0.n_params()
                            + n.n1.n_params()
                            + n.l3.n_params()
                            + n.n4.n_params()
                            + n.l6.n_params()
                    })
                    .sum::<usize>(),
                Coupling::Trans(t) => {
                    t.input_proj.n_params()
                        + t.subblocks
                            .iter()
                            .map(|sb| {
                                sb.self_attn.n_params()
                                    + sb.cross_attn.n_params()
                                    + sb.norm1.n_params()
                                    + sb.norm2.n_params()
                                    + sb.cond_proj.n_params()
                            })
                            .sum::<usize>()
                        + t.norm3.n_params()
                        + [&t.ff_mult, &t.ff_shift]
                            .iter()
                            .map(|hd| hd.l0.n_params() + hd.l3.n_params())
                            .sum::<usize>()
                        + t.unused_cond_proj.n_params()
                }
            };
            if let Some(p) = &st.plu {
                all += p.s.len() + p.l.len() + p.u.len() + p.p.len() + p.p_inv.len();
                frozen += p.p.len() + p.p_inv.len();
            }
        }
        if let Some(e) = &self.encoder {
            all += e.n_params();
        }
        (all, all - frozen)
    }

    /// Checks that an observation batch `h` has the right length and finite values.
    pub fn check_h(&self, h: &[f32], n_obs: usize) -> Result<()> {
        let v = self.config.vlm_dim;
        if h.len() != n_obs * v {
            return Err(NinaError::input(
                "h",
                format!(
                    "expected {n_obs} x {v} = {} values, got {}",
                    n_obs * v,
                    h.len()
                ),
            ));
        }
        crate::error::check_finite("h", h, &[n_obs, v])
    }

    /// Checks a batch of chunks ([rows, T, D]) for length and finite values.
    pub fn check_chunks(&self, name: &str, x: &[f32], rows: usize) -> Result<()> {
        let (t, d) = (self.config.act_window_size, self.config.action_dim);
        if x.len() != rows * t * d {
            return Err(NinaError::input(
                name,
                format!(
                    "expected {rows} x {t} x {d} = {} values, got {}",
                    rows * t * d,
                    x.len()
                ),
            ));
        }
        crate::error::check_finite(name, x, &[rows, t, d])
    }
}

fn uniform(rng: &mut ChaCha8Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n)
        .map(|_| (rng.random::<f32>() * 2.0 - 1.0) * bound)
        .collect()
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}
