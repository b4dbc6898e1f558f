// trans_ln_linear.wgsl: a LayerNorm of the residual stream followed by one Linear layer, for the T2
// tokens of each chunk: Y[t] = act(LN(E[t]) W + b), written to scratch at S_OUT. Two pipelines from
// this file (NinA-Transformer couplings):
//   - qkv (PER_SUB = true, OUT = 3H, GELU = false): LN1 and the self-attention q, k, v projections
//     of sub-block j of coupling k;
//   - ffn (PER_SUB = false, OUT = 4H, GELU = true): norm3 and the first layers of both output heads
//     (ff_mult and ff_shift fused into one [H][4H] matrix).
// Bindings (group 0): 0 params (uniform, dynamic offset), 1 w (blocks of BLK per coupling, or per
//   (coupling, sub-block) when PER_SUB: LNG [H] | LNB [H] | W [H][OUT] | BIAS [OUT]),
//   2 scratch [rows][SCR] (reads E at 0).
// Workgroups: (ceil(OUT / WG), rows); each normalises its chunk's T2 rows into workgroup memory and
//   writes WG output columns for all T2 tokens. Workgroup memory: T2 * H + 2 * T2 floats.
// CPU reference: the LN1 + qkv and norm3 + heads0 parts of TransStep::conditioner
//   (runtime/src/exec/cpu/trans.rs).

// @constants (rewritten by the host for each model; defaults: the paper's NinA-Transformer)
const N: u32 = 3u;
const H: u32 = 256u;
const T2: u32 = 5u;
const OUT: u32 = 1024u;
const PER_SUB: bool = false;
const GELU: bool = true;
const WG: u32 = 64u;
const BLK: u32 = 263680u;
const O_G: u32 = 0u;
const O_B: u32 = 256u;
const O_W: u32 = 512u;
const O_BIAS: u32 = 262656u;
const SCR: u32 = 10240u;
const S_OUT: u32 = 5120u;
const LN_EPS: f32 = 1e-5;
// @end-constants

// Params, params (binding 0) and w (binding 1): trans_common.wgsl, prepended by the host.
@group(0) @binding(2) var<storage, read_write> scratch: array<f32>;

var<workgroup> a: array<f32, T2 * H>;
var<workgroup> stats: array<f32, 2 * T2>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y;
    if (row >= params.rows) {
        return;
    }
    let blk = select(params.k, params.k * N + params.j, PER_SUB) * BLK;
    let base = row * SCR;
    for (var i = lid; i < T2 * H; i += WG) { a[i] = scratch[base + i]; }
    workgroupBarrier();
    if (lid < T2) {
        var mean = 0.0;
        for (var i = 0u; i < H; i++) { mean += a[lid * H + i]; }
        mean /= f32(H);
        var v = 0.0;
        for (var i = 0u; i < H; i++) { let d = a[lid * H + i] - mean; v += d * d; }
        stats[2u * lid] = mean;
        stats[2u * lid + 1u] = 1.0 / sqrt(v / f32(H) + LN_EPS);
    }
    workgroupBarrier();
    for (var i = lid; i < T2 * H; i += WG) {
        let t = i / H;
        let c = i % H;
        a[i] = (a[i] - stats[2u * t]) * stats[2u * t + 1u] * w[blk + O_G + c] + w[blk + O_B + c];
    }
    workgroupBarrier();
    let col = wid.x * WG + lid;
    if (col < OUT) {
        var acc: array<f32, T2>;
        for (var t = 0u; t < T2; t++) { acc[t] = w[blk + O_BIAS + col]; }
        for (var i = 0u; i < H; i++) {
            let wv = w[blk + O_W + i * OUT + col];
            for (var t = 0u; t < T2; t++) { acc[t] += a[t * H + i] * wv; }
        }
        for (var t = 0u; t < T2; t++) {
            let y = acc[t];
            scratch[base + S_OUT + t * OUT + col] = select(y, gelu(y), GELU);
        }
    }
}
