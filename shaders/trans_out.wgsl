// trans_out.wgsl: the end of one NinA-Transformer coupling step, one workgroup per chunk.
// The second layers of both heads give raw s and t for the T2 x1 tokens (s = tanh(.)); the coupling
// updates the x2 tokens (inverse: x2 <- (x2 - t) exp(-s); forward: x2 <- x2 exp(s) + t) and adds the
// step's log-det (sum s + log|det W|) to the row's accumulator. Then inverse: x <- x[inv_perm_k]
// (tokens of D values); forward: x <- x W_k (PLU). On the last step of a call it adds log N(z).
// Bindings (group 0): 0 params (uniform, dynamic offset), 1 w (per-k blocks of OBLK: WM [2H][D] |
//   BM [D] | WS [2H][D] | BS [D] | WFWD [F][F] (PLU only); then the K PLU log-dets at O_PLD),
//   2 idx (inv_perm [K][T] then perm [K][T], u32), 3 x [rows][F] (in place), 4 scratch [rows][SCR]
//   (reads G at S_G), 5 log_prob [rows] (accumulator), 6 input [rows][F] (z when sampling).
// Workgroups: (rows, 1, 1), WG invocations. Workgroup memory: 3F floats.
// CPU reference: TransStep::couple and the end of TransStep::inverse / forward.

// @constants (rewritten by the host for each model; defaults: the paper's NinA-Transformer)
const K: u32 = 18u;
const H: u32 = 256u;
const T: u32 = 10u;
const T2: u32 = 5u;
const D: u32 = 7u;
const F: u32 = 70u;
const WG: u32 = 128u;
const PLU: bool = true;
const FORWARD: bool = false;
const OBLK: u32 = 12082u;
const O_WM: u32 = 0u;
const O_BM: u32 = 3584u;
const O_WS: u32 = 3591u;
const O_BS: u32 = 7175u;
const O_WFWD: u32 = 7182u;
const O_PLD: u32 = 217476u;
const SCR: u32 = 10240u;
const S_G: u32 = 5120u;
// @end-constants

// Params, params (binding 0) and w (binding 1): trans_common.wgsl, prepended by the host.
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> scratch: array<f32>;
@group(0) @binding(5) var<storage, read_write> ld: array<f32>;
@group(0) @binding(6) var<storage, read> input: array<f32>;

var<workgroup> xs: array<f32, F>;
var<workgroup> st: array<f32, F>;
var<workgroup> tmp: array<f32, F>;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.x;
    if (row >= params.rows) {
        return;
    }
    let k = params.k;
    let blk = k * OBLK;
    let g = row * SCR + S_G;
    let nd = T2 * D;
    for (var i = lid; i < F; i += WG) { xs[i] = x[row * F + i]; }
    // st[0..nd) = s (tanh applied), st[nd..2nd) = t; entry (token tt, dim d) at tt * D + d.
    for (var o = lid; o < 2u * nd; o += WG) {
        let shift = o >= nd;
        let q = o % nd;
        let tt = q / D;
        let d = q % D;
        let wo = select(O_WM, O_WS, shift);
        var acc = w[blk + select(O_BM, O_BS, shift) + d];
        let gin = g + tt * 4u * H + select(0u, 2u * H, shift);
        for (var i = 0u; i < 2u * H; i++) { acc += scratch[gin + i] * w[blk + wo + i * D + d]; }
        st[o] = select(safe_tanh(acc), acc, shift);
    }
    workgroupBarrier();
    for (var q = lid; q < nd; q += WG) {
        if (FORWARD) {
            xs[nd + q] = xs[nd + q] * safe_exp(st[q]) + st[nd + q];
        } else {
            xs[nd + q] = (xs[nd + q] - st[nd + q]) * safe_exp(-st[q]);
        }
    }
    if (lid == 0u) {
        var s = 0.0;
        for (var q = 0u; q < nd; q++) { s += st[q]; }
        if (PLU) { s += w[O_PLD + k]; }
        ld[row] += s;
    }
    workgroupBarrier();
    if (FORWARD) {
        if (PLU) {
            for (var jj = lid; jj < F; jj += WG) {
                var acc = 0.0;
                for (var i = 0u; i < F; i++) { acc += xs[i] * w[blk + O_WFWD + i * F + jj]; }
                tmp[jj] = acc;
            }
        } else {
            for (var i = lid; i < F; i += WG) { tmp[i] = xs[i]; }
        }
    } else {
        for (var i = lid; i < F; i += WG) {
            tmp[i] = xs[idx[k * T + i / D] * D + i % D];
        }
    }
    workgroupBarrier();
    for (var i = lid; i < F; i += WG) { x[row * F + i] = tmp[i]; }
    if (lid == 0u && params.last != 0u) {
        var sq = 0.0;
        for (var i = 0u; i < F; i++) {
            let v = select(input[row * F + i], tmp[i], FORWARD);
            sq += v * v;
        }
        ld[row] += -0.5 * (sq + f32(F) * 1.8378770664093453);
    }
}
