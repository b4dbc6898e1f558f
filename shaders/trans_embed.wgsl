// trans_embed.wgsl: the start of one NinA-Transformer coupling step, one workgroup per chunk.
// Inverse (FORWARD = false): x <- x W_k^-1 (the PLU inverse that precedes the coupling inverse).
// Forward (FORWARD = true):  x <- x[perm_k] (token permutation, D values per token).
// Then the first layer of the conditioner on the x1 tokens: E[t] = x1[t] W_in + b_in (t < T2).
// On the first step of a call it also zeroes the row's log-det accumulator.
// Bindings (group 0): 0 params (uniform, dynamic offset: n_obs, n_samples, rows, k, j, first, last),
//   1 w (per-step blocks of EBLK: WIN [D][H] | BIN [H] | WINV [F][F] (PLU only)), 2 idx (inv_perm
//   [K][T] then perm [K][T], u32), 3 x [rows][F] (in place), 4 scratch [rows][SCR] (E at 0),
//   5 log_prob [rows] (the log-det accumulator).
// Workgroups: (rows, 1, 1), WG invocations. Workgroup memory: 2F floats.
// CPU reference: TransStep::inverse / TransStep::forward and the start of TransStep::conditioner
//   (runtime/src/exec/cpu/trans.rs).

// @constants (rewritten by the host for each model; defaults: the paper's NinA-Transformer)
const K: u32 = 18u;
const H: u32 = 256u;
const T: u32 = 10u;
const T2: u32 = 5u;
const D: u32 = 7u;
const F: u32 = 70u;
const WG: u32 = 256u;
const PLU: bool = true;
const FORWARD: bool = false;
const EBLK: u32 = 6748u;
const E_WIN: u32 = 0u;
const E_BIN: u32 = 1792u;
const E_WINV: u32 = 2048u;
const SCR: u32 = 10240u;
// @end-constants

// Params, params (binding 0) and w (binding 1): trans_common.wgsl, prepended by the host.
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> scratch: array<f32>;
@group(0) @binding(5) var<storage, read_write> ld: array<f32>;

var<workgroup> xs: array<f32, F>;
var<workgroup> tmp: array<f32, F>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x;
    if (row >= params.rows) {
        return;
    }
    let k = params.k;
    let blk = k * EBLK;
    for (var i = lid; i < F; i += WG) { xs[i] = x[row * F + i]; }
    if (lid == 0u && params.first != 0u) { ld[row] = 0.0; }
    workgroupBarrier();
    if (FORWARD) {
        for (var i = lid; i < F; i += WG) {
            let t = i / D;
            tmp[i] = xs[idx[K * T + k * T + t] * D + i % D];
        }
    } else if (PLU) {
        for (var jj = lid; jj < F; jj += WG) {
            var acc = 0.0;
            for (var i = 0u; i < F; i++) { acc += xs[i] * w[blk + E_WINV + i * F + jj]; }
            tmp[jj] = acc;
        }
    } else {
        for (var i = lid; i < F; i += WG) { tmp[i] = xs[i]; }
    }
    workgroupBarrier();
    for (var i = lid; i < F; i += WG) { x[row * F + i] = tmp[i]; }
    for (var o = lid; o < T2 * H; o += WG) {
        let t = o / H;
        let c = o % H;
        var acc = w[blk + E_BIN + c];
        for (var d = 0u; d < D; d++) { acc += tmp[t * D + d] * w[blk + E_WIN + d * H + c]; }
        scratch[row * SCR + o] = acc;
    }
}
