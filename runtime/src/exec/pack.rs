//! Load-time packing shared by the CPU path and the WGSL kernels: everything that depends only on the
//! observation folded into one matrix (the "context"), and the flat weight blocks the fused kernels
//! read. One place owns each layout; the kernels get the offsets as constants from here.

use crate::config::{Backbone, FlowConfig};
use crate::linalg::transpose;
use crate::model::{Coupling, Linear, NinaModel};

/// C = A B for row-major A [n][m], B [m][p], accumulated in f32 (i-k-j order, vectorisable).
fn matmul(a: &[f32], b: &[f32], n: usize, m: usize, p: usize) -> Vec<f32> {
    let mut c = vec![0.0f32; n * p];
    for i in 0..n {
        let crow = &mut c[i * p..(i + 1) * p];
        for k in 0..m {
            let aik = a[i * m + k];
            for (cv, bv) in crow.iter_mut().zip(&b[k * p..(k + 1) * p]) {
                *cv += aik * bv;
            }
        }
    }
    c
}

/// y = W x + b for a PyTorch-layout Linear, f64 accumulation.
fn linear_vec(l: &Linear, x: &[f32]) -> Vec<f32> {
    l.apply(x)
}

/// The per-observation context: `c = cond_proj(h)`, then `ctx = M^T c + m_bias` with `NCTX` outputs:
/// - NinA-MLP: for each coupling k, the conditioning columns of both nets' first layers (with their
///   biases): 2h values per coupling;
/// - NinA-Transformer: for each coupling k and sub-block j, the cross-attention output
///   out_proj(v_proj(cond_proj_kj(c))): h values, with the three maps folded into one [h, C] matrix
///   (single-key attention is exactly this affine map).
#[derive(Clone, Debug)]
pub struct ContextPack {
    /// V, the observation embedding width (`vlm_dim`).
    pub v: usize,
    /// C, the conditioning width (`cond_dim`).
    pub c: usize,
    /// Per-step context width (2h or N*h).
    pub per_step: usize,
    /// NCTX, the total context width: `per_step` x K.
    pub nctx: usize,
    /// cond_proj^T `[V][C]` followed by its bias `[C]`.
    pub wp: Vec<f32>,
    /// M `[C][NCTX]` followed by the bias `[NCTX]`.
    pub m: Vec<f32>,
}

impl ContextPack {
    /// Folds `cond_proj` and every coupling's conditioning term of `model` into `wp` and `m`.
    pub fn new(model: &NinaModel) -> Self {
        let cfg = &model.config;
        let (v, c, h) = (cfg.vlm_dim, cfg.cond_dim, cfg.affine_dim);
        let mut wp = transpose(&model.cond_proj.weight, c, v);
        wp.extend_from_slice(model.cond_proj.bias.as_deref().unwrap_or(&vec![0.0; c]));
        // Rows of M^T (one per context output, [C] each) and their biases, built step by step.
        let mut rows: Vec<f32> = Vec::new();
        let mut bias: Vec<f32> = Vec::new();
        let half = cfg.half_dim();
        for st in &model.steps {
            match &st.coupling {
                Coupling::Mlp(m) => {
                    for net in [&m.scale_net, &m.shift_net] {
                        let l = &net.l0;
                        for o in 0..h {
                            rows.extend_from_slice(
                                &l.weight[o * l.in_dim + half..(o + 1) * l.in_dim],
                            );
                        }
                        bias.extend_from_slice(l.bias.as_deref().unwrap_or(&vec![0.0; h]));
                    }
                }
                Coupling::Trans(t) => {
                    for sb in &t.subblocks {
                        let wv = sb.cross_attn.projection(2);
                        let wo = &sb.cross_attn.out_proj;
                        // Wo Wv Wcp: [h,h] [h,h] [h,C]; bias Wo (Wv b_cp + b_v) + b_o.
                        let wvc = matmul(&wv.weight, &sb.cond_proj.weight, h, h, c);
                        rows.extend_from_slice(&matmul(&wo.weight, &wvc, h, h, c));
                        let zero = vec![0.0; h];
                        let kv_bias = sb.cond_proj.bias.as_deref().unwrap_or(&zero);
                        bias.extend_from_slice(&linear_vec(wo, &linear_vec(&wv, kv_bias)));
                    }
                }
            }
        }
        let nctx = bias.len();
        let mut m = transpose(&rows, nctx, c);
        m.extend_from_slice(&bias);
        ContextPack {
            v,
            c,
            per_step: if model.steps.is_empty() {
                0
            } else {
                nctx / model.steps.len()
            },
            nctx,
            wp,
            m,
        }
    }

    /// (V, C, NCTX) for a config, without building the matrices (for specialising the kernel).
    pub fn sizes(cfg: &FlowConfig) -> (usize, usize, usize) {
        let per_step = match cfg.backbone {
            Backbone::Mlp => 2 * cfg.affine_dim,
            Backbone::Trans => cfg.block_depth * cfg.affine_dim,
        };
        (cfg.vlm_dim, cfg.cond_dim, per_step * cfg.n_layers)
    }
}

/// Offsets (in f32) of one NinA-MLP coupling block for `mlp_flow.wgsl`; every matrix is `[in][out]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpLayout {
    /// First layers' x1 columns of both nets, `[half][2h]` (scale net in columns `0..h`, shift net in `h..2h`).
    pub wx: usize,
    /// LN1 weights of both nets, `[2h]`.
    pub n1g: usize,
    /// LN1 biases of both nets, `[2h]`.
    pub n1b: usize,
    /// Second Linear of both nets, `[2][h][h]`.
    pub w3: usize,
    /// Second Linear biases of both nets, `[2h]`.
    pub b3: usize,
    /// LN4 weights of both nets, `[2h]`.
    pub n4g: usize,
    /// LN4 biases of both nets, `[2h]`.
    pub n4b: usize,
    /// Last Linear of both nets, `[2][h][half]`.
    pub w6: usize,
    /// Last Linear biases of both nets, `[2][half]` (F values).
    pub b6: usize,
    /// The PLU's W^-1, `[F][F]` (absent, zero length, without PLU).
    pub winv: usize,
    /// The PLU's W, `[F][F]` (absent, zero length, without PLU).
    pub wfwd: usize,
    /// Length of one coupling block, the stride from coupling k to k + 1.
    pub blk: usize,
    /// Start of the K PLU log-dets after the K blocks.
    pub pld: usize,
}

impl MlpLayout {
    /// The offsets for `cfg`'s sizes (h, F, `use_plu`, K).
    pub fn new(cfg: &FlowConfig) -> Self {
        let (h, half, f) = (cfg.affine_dim, cfg.half_dim(), cfg.flat_dim());
        let wx = 0;
        let n1g = wx + half * 2 * h;
        let n1b = n1g + 2 * h;
        let w3 = n1b + 2 * h;
        let b3 = w3 + 2 * h * h;
        let n4g = b3 + 2 * h;
        let n4b = n4g + 2 * h;
        let w6 = n4b + 2 * h;
        let b6 = w6 + 2 * h * half;
        let winv = b6 + f;
        let plu = if cfg.use_plu { f * f } else { 0 };
        let wfwd = winv + plu;
        let blk = wfwd + plu;
        MlpLayout {
            wx,
            n1g,
            n1b,
            w3,
            b3,
            n4g,
            n4b,
            w6,
            b6,
            winv,
            wfwd,
            blk,
            pld: blk * cfg.n_layers,
        }
    }
}

/// The NinA-MLP weights for `mlp_flow.wgsl`: K blocks then the PLU log-dets; and the index table
/// (inv_perm `[K][F]` then perm `[K][F]`).
pub struct MlpPack {
    /// Where each block and matrix starts in `w`.
    pub layout: MlpLayout,
    /// The K coupling blocks followed by K PLU log-dets (0 without PLU).
    pub w: Vec<f32>,
    /// `inv_perm` `[K][F]` then `perm` `[K][F]`.
    pub idx: Vec<u32>,
}

impl MlpPack {
    /// Packs an MLP-backbone model; panics if `model` is a Transformer.
    pub fn new(model: &NinaModel) -> Self {
        let cfg = &model.config;
        assert_eq!(cfg.backbone, Backbone::Mlp);
        let lay = MlpLayout::new(cfg);
        let (h, half, f) = (cfg.affine_dim, cfg.half_dim(), cfg.flat_dim());
        let mut w = vec![0.0f32; lay.blk * cfg.n_layers + cfg.n_layers];
        let mut idx = vec![0u32; 2 * cfg.n_layers * f];
        for (k, st) in model.steps.iter().enumerate() {
            let Coupling::Mlp(m) = &st.coupling else {
                unreachable!()
            };
            let b = &mut w[k * lay.blk..(k + 1) * lay.blk];
            for (j, net) in [&m.scale_net, &m.shift_net].into_iter().enumerate() {
                // First layer, x1 columns: [half][2h], net j in columns j*h..
                for i in 0..half {
                    for o in 0..h {
                        b[lay.wx + i * 2 * h + j * h + o] = net.l0.weight[o * net.l0.in_dim + i];
                    }
                }
                b[lay.n1g + j * h..lay.n1g + (j + 1) * h].copy_from_slice(&net.n1.weight);
                b[lay.n1b + j * h..lay.n1b + (j + 1) * h].copy_from_slice(&net.n1.bias);
                b[lay.w3 + j * h * h..lay.w3 + (j + 1) * h * h].copy_from_slice(&transpose(
                    &net.l3.weight,
                    h,
                    h,
                ));
                b[lay.b3 + j * h..lay.b3 + (j + 1) * h]
                    .copy_from_slice(net.l3.bias.as_deref().unwrap_or(&vec![0.0; h]));
                b[lay.n4g + j * h..lay.n4g + (j + 1) * h].copy_from_slice(&net.n4.weight);
                b[lay.n4b + j * h..lay.n4b + (j + 1) * h].copy_from_slice(&net.n4.bias);
                b[lay.w6 + j * h * half..lay.w6 + (j + 1) * h * half].copy_from_slice(&transpose(
                    &net.l6.weight,
                    half,
                    h,
                ));
                b[lay.b6 + j * half..lay.b6 + (j + 1) * half]
                    .copy_from_slice(net.l6.bias.as_deref().unwrap_or(&vec![0.0; half]));
            }
            if let Some(p) = &st.plu {
                let inv: Vec<f32> = p.inverse_f64().iter().map(|&v| v as f32).collect();
                let fwd: Vec<f32> = p.weight_f64().iter().map(|&v| v as f32).collect();
                b[lay.winv..lay.winv + f * f].copy_from_slice(&inv);
                b[lay.wfwd..lay.wfwd + f * f].copy_from_slice(&fwd);
                w[lay.pld + k] = p.log_det() as f32;
            }
            for j in 0..f {
                idx[k * f + j] = st.inv_perm[j] as u32;
                idx[cfg.n_layers * f + k * f + j] = st.perm[j] as u32;
            }
        }
        MlpPack {
            layout: lay,
            w,
            idx,
        }
    }
}

/// Offsets (in f32) of the NinA-Transformer kernels' weight blocks and per-row scratch
/// (`trans_*.wgsl`); every matrix is `[in][out]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransLayout {
    /// trans_embed: per coupling, WIN `[D][H]` | BIN `[H]` | WINV `[F][F]` (PLU only).
    pub eblk: usize,
    /// Offset of WIN (`input_proj^T`) in an embed block.
    pub e_win: usize,
    /// Offset of BIN (`input_proj` bias) in an embed block.
    pub e_bin: usize,
    /// Offset of WINV (the PLU's W^-1) in an embed block.
    pub e_winv: usize,
    /// trans_ln_linear (qkv): per (coupling, sub-block), LN1G | LN1B | WQKV `[H][3H]` | BQKV `[3H]`.
    pub qblk: usize,
    /// trans_attn: per (coupling, sub-block), WOUT `[H][H]` | BOUT `[H]`.
    pub ablk: usize,
    /// Offset of WOUT (self-attention `out_proj^T`) in an attention block.
    pub a_w: usize,
    /// Offset of BOUT (its bias) in an attention block.
    pub a_b: usize,
    /// trans_ln_linear (ffn): per coupling, LN3G | LN3B | W0 `[H][4H]` | B0 `[4H]`.
    pub fblk: usize,
    /// trans_out: per coupling, WM `[2H][D]` | BM `[D]` | WS `[2H][D]` | BS `[D]` | WFWD `[F][F]` (PLU only);
    /// then the K PLU log-dets at `o_pld`.
    pub oblk: usize,
    /// Offset of WM (`ff_mult.3^T`, `[2H][D]`) in an out block.
    pub o_wm: usize,
    /// Offset of BM (`ff_mult.3` bias) in an out block.
    pub o_bm: usize,
    /// Offset of WS (`ff_shift.3^T`, `[2H][D]`) in an out block.
    pub o_ws: usize,
    /// Offset of BS (`ff_shift.3` bias) in an out block.
    pub o_bs: usize,
    /// Offset of WFWD (the PLU's W) in an out block.
    pub o_wfwd: usize,
    /// Start of the K PLU log-dets in the out buffer, after the K out blocks.
    pub o_pld: usize,
    /// Scratch per row: E `[T2][H]` at 0, QKV `[T2][3H]` at s_qkv, G `[T2][4H]` at s_g.
    pub scr: usize,
    /// Offset of QKV `[T2][3H]` in a row's scratch.
    pub s_qkv: usize,
    /// Offset of G `[T2][4H]` (the heads' hidden layer) in a row's scratch.
    pub s_g: usize,
}

/// Offsets of an LN + Linear block (LNG `[H]` | LNB `[H]` | W `[H][out]` | BIAS `[out]`), and the block's
/// total length as the fifth value.
pub fn ln_linear_offsets(h: usize, out: usize) -> (usize, usize, usize, usize, usize) {
    (0, h, 2 * h, 2 * h + h * out, 2 * h + h * out + out)
}

impl TransLayout {
    /// The offsets for `cfg`'s sizes (h, D, F, T/2, `use_plu`, K).
    pub fn new(cfg: &FlowConfig) -> Self {
        let (h, d, f, t2) = (
            cfg.affine_dim,
            cfg.action_dim,
            cfg.flat_dim(),
            cfg.half_tokens(),
        );
        let plu = if cfg.use_plu { f * f } else { 0 };
        let e_bin = d * h;
        let e_winv = e_bin + h;
        let o_bm = 2 * h * d;
        let o_ws = o_bm + d;
        let o_bs = o_ws + 2 * h * d;
        let o_wfwd = o_bs + d;
        let oblk = o_wfwd + plu;
        TransLayout {
            eblk: e_winv + plu,
            e_win: 0,
            e_bin,
            e_winv,
            qblk: ln_linear_offsets(h, 3 * h).4,
            ablk: h * h + h,
            a_w: 0,
            a_b: h * h,
            fblk: ln_linear_offsets(h, 4 * h).4,
            oblk,
            o_wm: 0,
            o_bm,
            o_ws,
            o_bs,
            o_wfwd,
            o_pld: oblk * cfg.n_layers,
            scr: 8 * t2 * h,
            s_qkv: t2 * h,
            s_g: 4 * t2 * h,
        }
    }
}

/// The NinA-Transformer weights for the `trans_*.wgsl` kernels, one buffer per kernel.
pub struct TransPack {
    /// Where each block and matrix starts in the buffers.
    pub layout: TransLayout,
    /// `trans_embed`'s K blocks of `eblk`.
    pub embed: Vec<f32>,
    /// The qkv `trans_ln_linear`'s K x N blocks of `qblk`.
    pub qkv: Vec<f32>,
    /// `trans_attn`'s K x N blocks of `ablk`.
    pub attn: Vec<f32>,
    /// The ffn `trans_ln_linear`'s K blocks of `fblk`.
    pub ffn: Vec<f32>,
    /// `trans_out`'s K blocks of `oblk`, then the K PLU log-dets.
    pub out: Vec<f32>,
    /// inv_perm `[K][T]` then perm `[K][T]`.
    pub idx: Vec<u32>,
}

fn ln_linear_block(
    ln: &crate::model::LayerNorm,
    w: &[f32],
    b: &[f32],
    h: usize,
    out: usize,
) -> Vec<f32> {
    let mut v = Vec::with_capacity(ln_linear_offsets(h, out).4);
    v.extend_from_slice(&ln.weight);
    v.extend_from_slice(&ln.bias);
    v.extend_from_slice(&transpose(w, out, h));
    v.extend_from_slice(b);
    v
}

impl TransPack {
    /// Packs a Transformer-backbone model; panics if `model` is an MLP.
    pub fn new(model: &NinaModel) -> Self {
        let cfg = &model.config;
        assert_eq!(cfg.backbone, Backbone::Trans);
        let lay = TransLayout::new(cfg);
        let (h, d, t) = (cfg.affine_dim, cfg.action_dim, cfg.act_window_size);
        let k_n = cfg.n_layers;
        let mut p = TransPack {
            layout: lay,
            embed: Vec::with_capacity(lay.eblk * k_n),
            qkv: Vec::new(),
            attn: Vec::new(),
            ffn: Vec::new(),
            out: Vec::with_capacity(lay.oblk * k_n + k_n),
            idx: vec![0; 2 * k_n * t],
        };
        let mut plds = Vec::with_capacity(k_n);
        for (k, st) in model.steps.iter().enumerate() {
            let Coupling::Trans(tc) = &st.coupling else {
                unreachable!()
            };
            let zero = |n: usize| vec![0.0f32; n];
            p.embed
                .extend_from_slice(&transpose(&tc.input_proj.weight, h, d));
            p.embed
                .extend_from_slice(tc.input_proj.bias.as_deref().unwrap_or(&zero(h)));
            for sb in &tc.subblocks {
                let a = &sb.self_attn;
                p.qkv.extend(ln_linear_block(
                    &sb.norm1,
                    &a.in_proj_weight,
                    &a.in_proj_bias,
                    h,
                    3 * h,
                ));
                p.attn
                    .extend_from_slice(&transpose(&a.out_proj.weight, h, h));
                p.attn
                    .extend_from_slice(a.out_proj.bias.as_deref().unwrap_or(&zero(h)));
            }
            // Both heads' first layers as one [4h, h] matrix (mult rows first).
            let mut w0 = tc.ff_mult.l0.weight.clone();
            w0.extend_from_slice(&tc.ff_shift.l0.weight);
            let mut b0 = tc.ff_mult.l0.bias.clone().unwrap_or_else(|| zero(2 * h));
            b0.extend(tc.ff_shift.l0.bias.clone().unwrap_or_else(|| zero(2 * h)));
            p.ffn.extend(ln_linear_block(&tc.norm3, &w0, &b0, h, 4 * h));
            p.out
                .extend_from_slice(&transpose(&tc.ff_mult.l3.weight, d, 2 * h));
            p.out
                .extend_from_slice(tc.ff_mult.l3.bias.as_deref().unwrap_or(&zero(d)));
            p.out
                .extend_from_slice(&transpose(&tc.ff_shift.l3.weight, d, 2 * h));
            p.out
                .extend_from_slice(tc.ff_shift.l3.bias.as_deref().unwrap_or(&zero(d)));
            match &st.plu {
                Some(plu) => {
                    p.embed.extend(plu.inverse_f64().iter().map(|&v| v as f32));
                    p.out.extend(plu.weight_f64().iter().map(|&v| v as f32));
                    plds.push(plu.log_det() as f32);
                }
                None => plds.push(0.0),
            }
            for j in 0..t {
                p.idx[k * t + j] = st.inv_perm[j] as u32;
                p.idx[k_n * t + k * t + j] = st.perm[j] as u32;
            }
        }
        p.out.extend(plds);
        p
    }
}
