// trans_attn.wgsl: the rest of sub-block j of coupling k for each chunk: softmax self-attention over
// its T2 tokens (HEADS heads of HD features, no mask, scale 1/sqrt(HD)), out_proj, the residual, and
// the cross-attention onto the condition token, which is exactly the per-observation bias
// ctx[obs][k][j] (context.wgsl): E[t] += att[t] W_out + b_out + ctx.
// Bindings (group 0): 0 params (uniform, dynamic offset), 1 w (per (k, j) blocks of ABLK:
//   WOUT [H][H] | BOUT [H]), 2 ctx [n_obs][K][N][H], 3 scratch [rows][SCR] (reads QKV at S_QKV,
//   updates E at 0).
// Workgroups: (ceil(H / WG), rows); each recomputes the (cheap) attention of its chunk into
//   workgroup memory, then updates WG columns of E. Workgroup memory: T2 * H + T2 floats per lane.
// CPU reference: TransStep::attention and the residual updates in TransStep::conditioner.

// @constants (rewritten by the host for each model; defaults: the paper's NinA-Transformer)
const K: u32 = 18u;
const N: u32 = 3u;
const H: u32 = 256u;
const T2: u32 = 5u;
const HEADS: u32 = 16u;
const HD: u32 = 16u;
const WG: u32 = 64u;
const ABLK: u32 = 65792u;
const A_W: u32 = 0u;
const A_B: u32 = 65536u;
const SCR: u32 = 10240u;
const S_QKV: u32 = 1280u;
// @end-constants

// Params, params (binding 0) and w (binding 1): trans_common.wgsl, prepended by the host.
@group(0) @binding(2) var<storage, read> ctx: array<f32>;
@group(0) @binding(3) var<storage, read_write> scratch: array<f32>;

var<workgroup> att: array<f32, T2 * H>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y;
    if (row >= params.rows) {
        return;
    }
    let k = params.k;
    let j = params.j;
    let base = row * SCR;
    let qkv = base + S_QKV;
    let scale = 1.0 / sqrt(f32(HD));
    // One (query token, head) pair per iteration.
    for (var p = lid; p < T2 * HEADS; p += WG) {
        let t = p / HEADS;
        let hh = p % HEADS;
        let off = hh * HD;
        var sc: array<f32, T2>;
        var mx = -3.0e38;
        for (var s = 0u; s < T2; s++) {
            var dot = 0.0;
            for (var e = 0u; e < HD; e++) {
                dot += scratch[qkv + t * 3u * H + off + e] * scratch[qkv + s * 3u * H + H + off + e];
            }
            sc[s] = dot * scale;
            mx = max(mx, sc[s]);
        }
        var sum = 0.0;
        for (var s = 0u; s < T2; s++) { sc[s] = exp(sc[s] - mx); sum += sc[s]; }
        for (var e = 0u; e < HD; e++) {
            var o = 0.0;
            for (var s = 0u; s < T2; s++) { o += sc[s] * scratch[qkv + s * 3u * H + 2u * H + off + e]; }
            att[t * H + off + e] = o / sum;
        }
    }
    workgroupBarrier();
    let col = wid.x * WG + lid;
    if (col < H) {
        let blk = (k * N + j) * ABLK;
        let obs = row / params.n_samples;
        let bias = w[blk + A_B + col] + ctx[((obs * K + k) * N + j) * H + col];
        var acc: array<f32, T2>;
        for (var t = 0u; t < T2; t++) { acc[t] = bias; }
        for (var i = 0u; i < H; i++) {
            let wv = w[blk + A_W + i * H + col];
            for (var t = 0u; t < T2; t++) { acc[t] += att[t * H + i] * wv; }
        }
        for (var t = 0u; t < T2; t++) { scratch[base + t * H + col] += acc[t]; }
    }
}
